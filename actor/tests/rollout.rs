//! The follower and its rollouts on tiny synthetic worlds, one libtorch thread.

use actor::{
    EpisodeInput, Feedback, Graph, Policy, RecordError, Rollout, RolloutSeeds, RolloutSpec, RolloutTimings,
    Trajectory, replay, rollout,
};
use model::batch::{Featurizer, encode_instructions};
use model::losses::il_loss;
use model::rmsprop::RmsProp;
use model::{Follower, FollowerConfig, Vocab};
use sim::dataset::Split;
use sim::env::{EnvConfig, EpisodeStart};
use sim::features::FeatureStore;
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
    let (input, _) = featurizer.step_input(&env, &(0..env.observations().len()).collect::<Vec<_>>());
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
        for part in [&input.candidates.0, &input.candidates.1] {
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

/// Large batches are encoded in length-sorted groups: each instruction's encoding must
/// equal its encoding alone.
#[test]
fn grouped_encoding_of_a_large_batch_equals_encoding_each_alone() {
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
    assert!(texts.len() > 16, "the batch must be large enough to be grouped");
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
    before.backward();
    optimizer.clip_grad_norm(40.0);
    optimizer.step();
    let (after, _) = il_rollout(&t, &follower, &featurizer, false, 0);
    let (b, a) = (before.double_value(&[]), after.double_value(&[]));
    assert!(a < b, "loss {b} → {a}");
}

#[test]
fn il_on_a_tiny_world_reaches_full_success_on_its_training_episodes() {
    let t = tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_config(&t.vocab, 0.1));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let mut optimizer = RmsProp::new(vs.variables(), 3e-3);
    for i in 0..150 {
        let (loss, _) = il_rollout(&t, &follower, &featurizer, true, i);
        optimizer.zero_grad();
        loss.backward();
        optimizer.clip_grad_norm(40.0);
        optimizer.step();
    }
    let mut env = BatchEnv::new(&t.world, EnvConfig::default());
    let policy = Policy {
        follower: &follower,
        featurizer: &featurizer,
        vocab: &t.vocab,
    };
    let out = tch::no_grad(|| {
        rollout(
            policy,
            &mut env,
            &inputs(&t),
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
    assert_eq!(
        successes,
        t.split.episodes.len(),
        "greedy success on the training episodes"
    );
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
