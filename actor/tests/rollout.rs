//! The follower and its rollouts on tiny synthetic worlds, one libtorch thread.

use actor::{
    EpisodeInput, Feedback, Graph, Policy, RecordError, Rollout, RolloutSeeds, RolloutSpec, RolloutTimings,
    Trajectory, replay, rollout,
};
use model::batch::{Featurizer, NoiseState, encode_instructions};
use model::losses::il_loss;
use model::rmsprop::RmsProp;
use model::{Follower, FollowerConfig, Vocab};
use sim::dataset::Split;
use sim::env::{EnvConfig, EpisodeStart};
use sim::features::{Dtype, FeatureStore};
use sim::synth::{SynthConfig, write_world};
use sim::{BatchEnv, World};
use tch::{Device, Kind, Tensor, nn};

struct Tiny {
    _dir: tempfile::TempDir,
    world: World,
    store: FeatureStore,
    split: Split,
    vocab: Vocab,
}

fn tiny() -> Tiny {
    tch::set_num_threads(1);
    tch::manual_seed(0);
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig {
        seed: 11,
        buildings: 1,
        unseen_buildings: 0,
        feature_dim: 16,
        train_routes_per_building: 8,
        val_seen_routes_per_building: 0,
        val_unseen_routes_per_building: 0,
        aug_routes_per_building: 0,
        ..Default::default()
    };
    write_world(&config, dir.path()).unwrap();
    let world = World::load(dir.path()).unwrap();
    let store = FeatureStore::open(&dir.path().join("features/default.r2rf")).unwrap();
    let split = Split::load(dir.path(), "train", &world).unwrap();
    let vocab = Vocab::build(split.episodes.iter().map(|e| e.instruction.as_str()), 1);
    Tiny {
        _dir: dir,
        world,
        store,
        split,
        vocab,
    }
}

fn small_config(vocab: &Vocab, dropout: f64) -> FollowerConfig {
    FollowerConfig {
        vocab_size: vocab.len() as i64,
        word_embedding: 32,
        encoder_hidden: 32,
        hidden: 64,
        action_embedding: 16,
        feature_dim: 16,
        orientation: 16,
        dropout,
        feature_dropout: dropout * 0.6,
        grounding: None,
        projection: None,
    }
}

fn starts(split: &Split) -> Vec<EpisodeStart> {
    split.episodes.iter().map(EpisodeStart::from).collect()
}

#[test]
fn masking_makes_non_candidates_impossible() {
    let t = tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.0));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let mut env = BatchEnv::new(&t.world, EnvConfig::default());
    let starts = starts(&t.split);
    env.reset(starts.iter().copied()).unwrap();
    let (tokens, lengths) = encode_instructions(
        &t.vocab,
        t.split.episodes.iter().map(|e| e.instruction.as_str()),
        Device::Cpu,
    );
    let (context, state) = follower.encode(&tokens, &lengths, None);
    let (input, _) = featurizer.step_input(
        &env,
        &(0..env.observations().len()).collect::<Vec<_>>(),
        &mut NoiseState::clean(),
    );
    let (_, logits) = follower.step(&context, &state, &input, None);
    let probs = logits.softmax(1, Kind::Float);
    let masked = probs.masked_select(&input.candidate_mask.logical_not());
    assert_eq!(
        masked.numel(),
        masked.eq(0.0).sum(Kind::Int64).int64_value(&[]) as usize,
        "all masked probabilities are 0"
    );
    let totals = probs.sum_dim_intlist(1, false, Kind::Float);
    assert!(totals.allclose(&totals.ones_like(), 1e-5, 1e-6, false));
    // The stop candidate is real and carries an all-zero feature.
    for (i, o) in env.observations().iter().enumerate() {
        assert!(bool::try_from(input.candidate_mask.get(i as i64).get(o.candidate_count as i64)).unwrap());
        for part in [&input.candidates.0.dense(), &input.candidates.1] {
            let stop = part.get(i as i64).get(o.candidate_count as i64);
            assert_eq!(stop.abs().sum(Kind::Float).double_value(&[]), 0.0);
        }
    }
}

#[test]
fn padding_does_not_change_an_instructions_encoding() {
    let t = tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.0));
    let short = "turn left and stop next to the sink .";
    let long = t.split.episodes[0].instruction.as_str();
    let (alone, alone_len) = encode_instructions(&t.vocab, [short], Device::Cpu);
    let (both, both_len) = encode_instructions(&t.vocab, [short, long], Device::Cpu);
    assert!(both.size()[1] > alone.size()[1]);
    let (a, sa) = follower.encode(&alone, &alone_len, None);
    let (b, sb) = follower.encode(&both, &both_len, None);
    let n = alone.size()[1];
    assert!(
        a.words
            .get(0)
            .allclose(&b.words.get(0).narrow(0, 0, n), 1e-5, 1e-6, false)
    );
    assert!(sa.h_tilde.get(0).allclose(&sb.h_tilde.get(0), 1e-5, 1e-6, false));
    assert!(sa.cell.get(0).allclose(&sb.cell.get(0), 1e-5, 1e-6, false));
}

fn inputs(t: &Tiny) -> Vec<EpisodeInput> {
    t.split
        .episodes
        .iter()
        .map(|e| EpisodeInput::new(e, &t.vocab))
        .collect()
}

fn spec(feedback: Feedback, train: bool, seed: u64) -> RolloutSpec {
    RolloutSpec {
        feedback,
        train,
        seeds: RolloutSeeds::derive(seed),
        actor: 3,
        policy_version: 9,
        environment: None,
    }
}

fn run(t: &Tiny, follower: &Follower, featurizer: &Featurizer, spec: RolloutSpec) -> Rollout {
    let mut env = BatchEnv::new(&t.world, EnvConfig::default());
    let policy = Policy {
        follower,
        featurizer,
        vocab: &t.vocab,
    };
    rollout(policy, &mut env, &inputs(t), spec, &mut RolloutTimings::default())
}

fn il_rollout(
    t: &Tiny,
    follower: &Follower,
    featurizer: &Featurizer,
    train: bool,
    seed: u64,
) -> (Tensor, Rollout) {
    let out = run(t, follower, featurizer, spec(Feedback::Teacher, train, seed));
    let loss = il_loss(
        &Graph::stack(&out.graph.teacher_log_probs),
        &out.valid(Device::Cpu),
        t.split.episodes.len() as i64,
    );
    (loss, out)
}

/// A batch is encoded as packed sequences: each instruction's encoding and decoder start
/// must equal its encoding alone.
#[test]
fn packed_encoding_of_a_batch_equals_encoding_each_alone() {
    let t = tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.0));
    let texts: Vec<&str> = t
        .split
        .episodes
        .iter()
        .map(|e| e.instruction.as_str())
        .take(20)
        .collect();
    let (tokens, lengths) = encode_instructions(&t.vocab, texts.iter().copied(), Device::Cpu);
    let (batch_context, batch_state) = follower.encode(&tokens, &lengths, None);
    for (i, text) in texts.iter().enumerate() {
        let (one, one_len) = encode_instructions(&t.vocab, [*text], Device::Cpu);
        let (context, state) = follower.encode(&one, &one_len, None);
        let n = one.size()[1];
        let i = i as i64;
        assert!(
            batch_context
                .words
                .get(i)
                .narrow(0, 0, n)
                .allclose(&context.words.get(0), 1e-5, 1e-6, false),
            "words of {i}"
        );
        assert!(
            batch_state
                .h_tilde
                .get(i)
                .allclose(&state.h_tilde.get(0), 1e-5, 1e-6, false),
            "state of {i}"
        );
        assert!(
            batch_state
                .cell
                .get(i)
                .allclose(&state.cell.get(0), 1e-5, 1e-6, false),
            "cell of {i}"
        );
        let padding = Vec::<bool>::try_from(batch_context.padding.get(i)).unwrap();
        assert_eq!(padding.iter().filter(|p| !**p).count() as i64, n);
    }
}

#[test]
fn one_il_update_lowers_the_loss_on_a_fixed_batch() {
    let t = tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.0));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let mut optimizer = RmsProp::new(vs.variables(), 1e-4);
    let (before, _) = il_rollout(&t, &follower, &featurizer, false, 0);
    optimizer.zero_grad();
    follower.backward(&before);
    model::follower::clip_gradients(&mut optimizer, 40.0);
    optimizer.step();
    let (after, _) = il_rollout(&t, &follower, &featurizer, false, 0);
    let (b, a) = (before.double_value(&[]), after.double_value(&[]));
    assert!(a < b, "loss {b} → {a}");
}

/// The decoder step's weight gradients taken after the backward pass (the tape) equal
/// autograd's own, for every parameter, over two rollouts accumulated (two backward
/// passes, as an IL+RL iteration) with dropout on.
#[test]
fn deferred_step_gradients_equal_autograds() {
    let t = tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.3));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let mut optimizer = RmsProp::new(vs.variables(), 1e-4);
    let mut gradients = |defer: bool| {
        follower.defer_step_gradients(defer);
        optimizer.zero_grad();
        for seed in [3, 4] {
            let (loss, _) = il_rollout(&t, &follower, &featurizer, true, seed);
            follower.backward(&loss);
        }
        let mut named: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .map(|(name, v)| {
                let g = v.grad();
                (name, if g.defined() { g.copy() } else { g })
            })
            .collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        named
    };
    let by_autograd = gradients(false);
    let by_tape = gradients(true);
    let mut checked = Vec::new();
    for ((name, a), (_, b)) in by_autograd.iter().zip(&by_tape) {
        assert_eq!(a.defined(), b.defined(), "{name}");
        if !a.defined() {
            continue; // the critic: an IL loss does not reach it
        }
        let scale = a.abs().max().double_value(&[]);
        assert!(scale > 0.0, "{name}: zero gradient");
        let diff = (a - b).abs().max().double_value(&[]);
        assert!(
            diff <= 1e-5 * scale,
            "{name}: max |Δ| {diff} against max |g| {scale}"
        );
        checked.push(name.as_str());
    }
    for taped in [
        "decoder.weight_ih_l0",
        "decoder.weight_hh_l0",
        "view_attention.weight",
        "word_attention.weight",
        "attention_out.weight",
        "candidate_attention.weight",
    ] {
        assert!(checked.contains(&taped), "{taped} not among {checked:?}");
    }
}

#[test]
fn il_on_a_tiny_world_reaches_full_success_on_its_training_episodes() {
    let t = tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.1));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let mut optimizer = RmsProp::new(vs.variables(), 3e-3);
    // At most 150 iterations, checked every 10: the test is that IL gets there, not when.
    let mut successes = 0;
    for i in 0..150 {
        let (loss, _) = il_rollout(&t, &follower, &featurizer, true, i);
        optimizer.zero_grad();
        follower.backward(&loss);
        model::follower::clip_gradients(&mut optimizer, 40.0);
        optimizer.step();
        if (i + 1) % 10 == 0 {
            successes = greedy_successes(&t, &follower, &featurizer);
            if successes == t.split.episodes.len() {
                break;
            }
        }
    }
    assert_eq!(
        successes,
        t.split.episodes.len(),
        "greedy success on the training episodes"
    );
}

/// How many training episodes a greedy rollout ends at its goal, by the official scorer;
/// the rollout's own record must agree with it episode by episode.
fn greedy_successes(t: &Tiny, follower: &Follower, featurizer: &Featurizer) -> usize {
    let mut env = BatchEnv::new(&t.world, EnvConfig::default());
    let policy = Policy {
        follower,
        featurizer,
        vocab: &t.vocab,
    };
    let out = tch::no_grad(|| {
        rollout(
            policy,
            &mut env,
            &inputs(t),
            RolloutSpec::greedy(),
            &mut RolloutTimings::default(),
        )
    });
    let mut successes = 0;
    for (i, e) in t.split.episodes.iter().enumerate() {
        let scan = t.world.scan(e.scan);
        let visited: Vec<u32> = env.trajectory(i).iter().map(|p| p.viewpoint).collect();
        let m = sim::metrics::score_path(scan, &t.split.route_of(e).path, &visited);
        successes += usize::from(m.success);
        assert_eq!(
            out.trajectory.episodes[i].success, m.success,
            "the record agrees with the scorer"
        );
    }
    successes
}

/// A sampled training rollout (dropout and feature dropout on), sent as JSON and replayed
/// by a model loaded from the saved weights, gives back the same log-probabilities, now
/// with gradients, and the same rewards.
#[test]
fn a_record_replayed_by_a_fresh_model_gives_the_same_log_probs() {
    let t = tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.5));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let live = run(&t, &follower, &featurizer, spec(Feedback::Sample, true, 5));
    let again = run(&t, &follower, &featurizer, spec(Feedback::Sample, true, 5));
    assert_eq!(live.trajectory, again.trajectory, "same seeds, same rollout");
    let other = run(&t, &follower, &featurizer, spec(Feedback::Sample, true, 6));
    assert_ne!(live.trajectory, other.trajectory, "another seed, another rollout");
    assert!(live.trajectory.episodes.iter().any(|e| e.actions.len() > 1));

    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("model.safetensors");
    vs.save(&weights).unwrap();
    let wire = serde_json::to_string(&live.trajectory).unwrap();
    let record: Trajectory = serde_json::from_str(&wire).unwrap();
    assert_eq!(record, live.trajectory);

    let mut fresh = nn::VarStore::new(Device::Cpu);
    tch::manual_seed(1234); // different initial weights, replaced by the loaded ones
    let replica = Follower::new(&fresh.root(), small_config(&t.vocab, 0.5));
    fresh.load(&weights).unwrap();
    let policy = Policy {
        follower: &replica,
        featurizer: &featurizer,
        vocab: &t.vocab,
    };
    let mut env = BatchEnv::new(&t.world, EnvConfig::default());
    let replayed = replay(policy, &mut env, &record, &mut RolloutTimings::default()).unwrap();
    assert_eq!(
        replayed.trajectory, record,
        "actions, log-probs, rewards and success"
    );
    for (a, b) in replayed.graph.log_probs.iter().zip(&live.graph.log_probs) {
        assert!(a.requires_grad());
        assert!(a.equal(b), "log-probs bit-exact");
    }
    for (a, b) in replayed.graph.values.iter().zip(&live.graph.values) {
        assert!(a.equal(b), "values bit-exact");
    }
}

#[test]
fn a_record_that_does_not_fit_the_world_is_refused_by_name() {
    let t = tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.0));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let mut record = run(&t, &follower, &featurizer, spec(Feedback::Teacher, false, 1)).trajectory;
    let policy = Policy {
        follower: &follower,
        featurizer: &featurizer,
        vocab: &t.vocab,
    };
    let mut env = BatchEnv::new(&t.world, EnvConfig::default());
    let mut timings = RolloutTimings::default();
    let mut bad = record.clone();
    bad.episodes[1].start = "nowhere".into();
    let err = replay(policy, &mut env, &bad, &mut timings).unwrap_err();
    assert!(matches!(err, RecordError::UnknownViewpoint { ref viewpoint, .. } if viewpoint == "nowhere"));
    assert!(err.to_string().contains(&bad.episodes[1].instr_id));
    record.episodes[0].rewards.pop();
    let err = replay(policy, &mut env, &record, &mut timings).unwrap_err();
    assert!(
        matches!(err, RecordError::Length { field: "rewards", .. }),
        "{err}"
    );
}

/// On the CPU the featurizer gathers, converts and drops out features in one host pass;
/// the accelerator's path (a device table, masks multiplied in the model) must give the
/// same rollout bit for bit.
#[test]
fn the_host_and_device_feature_paths_give_the_same_rollout() {
    let t = tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.5));
    let host = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let device = Featurizer::new(&t.store, &t.world, 16, Device::Cpu)
        .unwrap()
        .on_device_table();
    for (feedback, train) in [
        (Feedback::Sample, true),
        (Feedback::Teacher, true),
        (Feedback::Argmax, false),
    ] {
        let a = run(&t, &follower, &host, spec(feedback, train, 21));
        let b = run(&t, &follower, &device, spec(feedback, train, 21));
        assert_eq!(a.trajectory, b.trajectory, "{feedback:?}");
        for (x, y) in a.graph.teacher_log_probs.iter().zip(&b.graph.teacher_log_probs) {
            assert!(x.equal(y), "{feedback:?}: teacher log-probs bit-exact");
        }
    }
}

/// An f16 store keeps its features f16 into the model (the attention's products read them
/// through `model::rows`): the rollout, its log-probabilities and every gradient equal
/// those from an f32 store of the same values, with the featurizer's dropout applied.
#[test]
fn an_f16_store_gives_the_f32_stores_rollout_and_gradients() {
    let t = tiny();
    let f16_store = t.store.converted(Dtype::F16);
    let f32_store = f16_store.converted(Dtype::F32);
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.3));
    let mut optimizer = RmsProp::new(vs.variables(), 1e-4);
    let mut outcome = |store: &FeatureStore| {
        let featurizer = Featurizer::new(store, &t.world, 16, Device::Cpu).unwrap();
        optimizer.zero_grad();
        let (loss, out) = il_rollout(&t, &follower, &featurizer, true, 5);
        follower.backward(&loss);
        let mut grads: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, v)| v.grad().defined())
            .map(|(name, v)| (name, v.grad().copy()))
            .collect();
        grads.sort_by(|a, b| a.0.cmp(&b.0));
        (out, grads)
    };
    // The f16 store's features reach the model as f16, the f32 store's as f32.
    let mut env = BatchEnv::new(&t.world, EnvConfig::default());
    env.reset(starts(&t.split)).unwrap();
    let alive: Vec<usize> = (0..t.split.episodes.len()).collect();
    for (store, half) in [(&f16_store, true), (&f32_store, false)] {
        let (input, _) = Featurizer::new(store, &t.world, 16, Device::Cpu)
            .unwrap()
            .step_input(&env, &alive, &mut NoiseState::clean());
        for visual in [&input.panorama.0, &input.candidates.0] {
            assert_eq!(matches!(visual, model::rows::Visual::Rows(_)), half);
        }
    }
    let (half, half_grads) = outcome(&f16_store);
    let (full, full_grads) = outcome(&f32_store);
    // The same actions and rewards; log-probabilities equal up to rounding (the products'
    // sums run in another order).
    for (a, b) in half.trajectory.episodes.iter().zip(&full.trajectory.episodes) {
        assert_eq!(
            (&a.actions, &a.rewards),
            (&b.actions, &b.rewards),
            "{}",
            a.instr_id
        );
        let close = a
            .log_probs
            .iter()
            .zip(&b.log_probs)
            .all(|(x, y)| (x - y).abs() <= 1e-5);
        assert!(close, "{}: {:?} vs {:?}", a.instr_id, a.log_probs, b.log_probs);
    }
    for (x, y) in half
        .graph
        .teacher_log_probs
        .iter()
        .zip(&full.graph.teacher_log_probs)
    {
        assert!(x.allclose(y, 1e-5, 1e-6, false), "teacher log-probs");
    }
    assert_eq!(half_grads.len(), full_grads.len());
    assert!(half_grads.iter().any(|(n, _)| n == "view_attention.weight"));
    for ((name, a), (_, b)) in half_grads.iter().zip(&full_grads) {
        let scale = a.abs().max().double_value(&[]);
        let diff = (a - b).abs().max().double_value(&[]);
        assert!(
            diff <= 1e-5 * scale.max(1e-6),
            "{name}: max |Δ| {diff} against max |g| {scale}"
        );
    }
}

/// An episode cut at the step limit is bootstrapped with the critic of one more decoder
/// step on the observation after its last action (the released code's `last_h_`), not
/// with the value of the state its last action was taken from; a stopped one with 0.
#[test]
fn a_cut_episode_bootstraps_from_the_state_after_its_last_action() {
    let t = tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.0));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let config = EnvConfig {
        max_steps: 2,
        ..Default::default()
    };
    let policy = Policy {
        follower: &follower,
        featurizer: &featurizer,
        vocab: &t.vocab,
    };
    let episodes = inputs(&t);
    let mut env = BatchEnv::new(&t.world, config);
    let out = rollout(
        policy,
        &mut env,
        &episodes,
        spec(Feedback::Sample, false, 5),
        &mut RolloutTimings::default(),
    );
    // The same two steps by hand, every episode in the batch throughout, then one more.
    let mut by_hand = BatchEnv::new(&t.world, config);
    by_hand.reset(episodes.iter().map(|e| e.start)).unwrap();
    let tokens: Vec<&[i64]> = episodes.iter().map(|e| e.tokens.as_slice()).collect();
    let (tokens, lengths) = model::batch::pad_tokens(&tokens, Device::Cpu);
    let (context, mut state) = follower.encode(&tokens, &lengths, None);
    let all: Vec<usize> = (0..episodes.len()).collect();
    for step in 0..2 {
        let (input, _) = featurizer.step_input(&by_hand, &all, &mut NoiseState::clean());
        state = follower.step(&context, &state, &input, None).0;
        let actions: Vec<sim::env::Action> = out
            .trajectory
            .episodes
            .iter()
            .enumerate()
            .map(|(i, e)| match e.actions.get(step) {
                Some(&a) => sim::env::Action::from_index(
                    a as usize,
                    by_hand.observations()[i].candidate_count as usize,
                )
                .unwrap_or(sim::env::Action::Stop),
                None => sim::env::Action::Stop,
            })
            .collect();
        by_hand.step(&actions).unwrap();
    }
    let before = Vec::<f32>::try_from(follower.value(&state.output, None)).unwrap();
    let (input, _) = featurizer.step_input(&by_hand, &all, &mut NoiseState::clean());
    let after_step = follower.step(&context, &state, &input, None).0;
    let after = Vec::<f32>::try_from(follower.value(&after_step.output, None)).unwrap();
    let mut cut = 0;
    for (i, e) in out.trajectory.episodes.iter().enumerate() {
        if env.stopped(i) {
            assert_eq!(e.bootstrap, 0.0, "episode {i} stopped");
        } else {
            cut += 1;
            assert_eq!(e.actions.len(), 2);
            assert!(
                (e.bootstrap - after[i]).abs() < 1e-5,
                "episode {i}: {} vs {}",
                e.bootstrap,
                after[i]
            );
            assert!(
                (e.bootstrap - before[i]).abs() > 1e-6,
                "episode {i}: the value before the last action"
            );
        }
    }
    assert!(cut > 0, "some episode must reach the step limit");
}
