//! The follower on tiny synthetic worlds, one libtorch thread.

use model::batch::{Featurizer, encode_instructions};
use model::losses::il_loss;
use model::rmsprop::RmsProp;
use model::rollout::{Feedback, RolloutOutput, rollout};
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
    let (context, state) = follower.encode(&tokens, &lengths, false);
    let (input, _) = featurizer.step_input(&env, &(0..env.observations().len()).collect::<Vec<_>>());
    let (_, logits) = follower.step(&context, &state, &input, false);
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
    let (a, sa) = follower.encode(&alone, &alone_len, false);
    let (b, sb) = follower.encode(&both, &both_len, false);
    let n = alone.size()[1];
    assert!(
        a.words
            .get(0)
            .allclose(&b.words.get(0).narrow(0, 0, n), 1e-5, 1e-6, false)
    );
    assert!(sa.h_tilde.get(0).allclose(&sb.h_tilde.get(0), 1e-5, 1e-6, false));
}

fn il_rollout(
    t: &Tiny,
    follower: &Follower,
    featurizer: &Featurizer,
    train: bool,
) -> (Tensor, RolloutOutput) {
    let mut env = BatchEnv::new(&t.world, EnvConfig::default());
    let (tokens, lengths) = encode_instructions(
        &t.vocab,
        t.split.episodes.iter().map(|e| e.instruction.as_str()),
        Device::Cpu,
    );
    let out = rollout(
        follower,
        &mut env,
        &starts(&t.split),
        &tokens,
        &lengths,
        featurizer,
        Feedback::Teacher,
        train,
    );
    let loss = il_loss(
        &RolloutOutput::stack(&out.teacher_log_probs),
        &out.valid_tensor(Device::Cpu),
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
    let (batch_context, batch_state) = follower.encode(&tokens, &lengths, false);
    for (i, text) in texts.iter().enumerate() {
        let (one, one_len) = encode_instructions(&t.vocab, [*text], Device::Cpu);
        let (context, state) = follower.encode(&one, &one_len, false);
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
    let (before, _) = il_rollout(&t, &follower, &featurizer, false);
    optimizer.zero_grad();
    before.backward();
    optimizer.clip_grad_norm(40.0);
    optimizer.step();
    let (after, _) = il_rollout(&t, &follower, &featurizer, false);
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
    for _ in 0..150 {
        let (loss, _) = il_rollout(&t, &follower, &featurizer, true);
        optimizer.zero_grad();
        loss.backward();
        optimizer.clip_grad_norm(40.0);
        optimizer.step();
    }
    let mut env = BatchEnv::new(&t.world, EnvConfig::default());
    let (tokens, lengths) = encode_instructions(
        &t.vocab,
        t.split.episodes.iter().map(|e| e.instruction.as_str()),
        Device::Cpu,
    );
    tch::no_grad(|| {
        rollout(
            &follower,
            &mut env,
            &starts(&t.split),
            &tokens,
            &lengths,
            &featurizer,
            Feedback::Argmax,
            false,
        )
    });
    let mut successes = 0;
    for (i, e) in t.split.episodes.iter().enumerate() {
        let scan = t.world.scan(e.scan);
        let visited: Vec<u32> = env.trajectory(i).iter().map(|p| p.viewpoint).collect();
        let m = sim::metrics::score_path(scan, &t.split.route_of(e).path, &visited);
        successes += usize::from(m.success);
    }
    assert_eq!(
        successes,
        t.split.episodes.len(),
        "greedy success on the training episodes"
    );
}
