//! The speaker and environmental dropout on tiny synthetic worlds, one libtorch thread.

use actor::DrawNoise;
use actor::speak::{back_translate, split_bleu, write_instructions};
use actor::{
    EnvDropKind, EnvironmentDraw, Feedback, Graph, Policy, RolloutSeeds, RolloutSpec, RolloutTimings,
    Trajectory, replay, rollout,
};
use model::adam::Adam;
use model::batch::{EnvDropMask, FeatureNoise, Featurizer, Noise, NoiseState, pad_tokens};
use model::checkpoint::{self, SpeakerManifest};
use model::speaker::{Decoding, RouteWalk, Speaker, SpeakerConfig};
use model::{Follower, FollowerConfig, Vocab, speaker};
use sim::World;
use sim::dataset::Split;
use sim::env::EnvConfig;
use sim::features::{Dtype, FeatureStore};
use sim::synth::{SynthConfig, write_world};
use tch::{Device, Kind, Tensor, nn};

struct Tiny {
    dir: tempfile::TempDir,
    world: World,
    store: FeatureStore,
    split: Split,
    vocab: Vocab,
}

fn tiny(routes: usize) -> Tiny {
    tch::set_num_threads(1);
    tch::manual_seed(0);
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig {
        seed: 5,
        buildings: 1,
        unseen_buildings: 0,
        feature_dim: 16,
        train_routes_per_building: routes,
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
        dir,
        world,
        store,
        split,
        vocab,
    }
}

fn small(vocab: &Vocab, dropout: f64) -> SpeakerConfig {
    SpeakerConfig {
        vocab_size: vocab.len() as i64,
        word_embedding: 32,
        hidden: 64,
        feature_dim: 16,
        orientation: 16,
        dropout,
        feature_dropout: dropout / 2.0,
        max_words: 40,
    }
}

/// Every route of the split with its instruction (one per episode): the speaker's input,
/// the padded tokens and each instruction's length.
fn teacher_batch(
    t: &Tiny,
    featurizer: &Featurizer,
    noise: &FeatureNoise,
) -> (speaker::RouteInput, Tensor, Vec<usize>) {
    let walks: Vec<RouteWalk> = t
        .split
        .episodes
        .iter()
        .map(|e| RouteWalk::from(t.split.route_of(e)))
        .collect();
    let input = featurizer
        .route_input(&t.world, &walks, &mut featurizer.noise(noise))
        .unwrap();
    let encoded: Vec<Vec<i64>> = t
        .split
        .episodes
        .iter()
        .map(|e| t.vocab.encode(&e.instruction).tokens)
        .collect();
    let (tokens, _) = pad_tokens(&encoded, Device::Cpu);
    (input, tokens, encoded.iter().map(Vec::len).collect())
}

/// The teacher-forced loss on every instruction of the split.
fn teacher_loss(
    t: &Tiny,
    speaker: &Speaker,
    featurizer: &Featurizer,
    features: &FeatureNoise,
    noise: Option<&Noise>,
) -> Tensor {
    let (input, tokens, _) = teacher_batch(t, featurizer, features);
    let context = speaker.encode(&input, noise);
    speaker.loss(&context, &tokens, noise).0
}

#[test]
fn one_teacher_forced_step_lowers_the_loss_on_a_fixed_batch() {
    let t = tiny(6);
    let vs = nn::VarStore::new(Device::Cpu);
    let speaker = Speaker::new(&vs.root(), small(&t.vocab, 0.0));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let mut optimizer = Adam::new(vs.variables(), 1e-3);
    let before = teacher_loss(&t, &speaker, &featurizer, &FeatureNoise::Clean, None);
    optimizer.zero_grad();
    before.backward();
    speaker::clip_gradients(&mut optimizer, 40.0);
    optimizer.step();
    let after = teacher_loss(&t, &speaker, &featurizer, &FeatureNoise::Clean, None).double_value(&[]);
    let before = before.double_value(&[]);
    // Untrained, the loss is about ln V per word.
    assert!(
        (before - (t.vocab.len() as f64).ln()).abs() < 1.0,
        "initial loss {before}"
    );
    assert!(after < before, "loss {before} → {after}");
}

/// The training loss, its head computed at the real tokens' rows only, equals the
/// cross-entropy of the padded teacher-forced logits, and so do its gradients, for
/// instructions of different lengths in one batch.
#[test]
fn the_loss_at_real_tokens_equals_the_padded_teacher_forced_one() {
    let t = tiny(6);
    let vs = nn::VarStore::new(Device::Cpu);
    let speaker = Speaker::new(&vs.root(), small(&t.vocab, 0.0));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let (input, tokens, lengths) = teacher_batch(&t, &featurizer, &FeatureNoise::Clean);
    assert!(lengths.iter().min() < lengths.iter().max(), "lengths {lengths:?}");
    let gradients = |loss: &Tensor| -> Vec<Tensor> {
        for v in vs.trainable_variables() {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        loss.backward();
        vs.trainable_variables().iter().map(|v| v.grad().copy()).collect()
    };
    let (loss, correct, real) = speaker.loss(&speaker.encode(&input, None), &tokens, None);
    let fast = gradients(&loss);
    let logits = speaker.teacher_forced(&speaker.encode(&input, None), &tokens, None);
    let flat = tokens.reshape([-1]);
    let padded = logits.reshape([flat.size()[0], -1]).cross_entropy_loss::<Tensor>(
        &flat,
        None,
        tch::Reduction::Mean,
        model::vocab::PAD,
        0.0,
    );
    let slow = gradients(&padded);
    assert_eq!(real as usize, lengths.iter().sum::<usize>());
    let argmax = logits.argmax(2, false).reshape([-1]);
    let hits = argmax.eq_tensor(&flat).logical_and(&flat.ne(model::vocab::PAD));
    assert_eq!(correct, hits.sum(Kind::Int64).int64_value(&[]));
    let (a, b) = (loss.double_value(&[]), padded.double_value(&[]));
    assert!((a - b).abs() < 1e-5, "loss {a} against {b}");
    for (f, s) in fast.iter().zip(&slow) {
        assert!(
            f.allclose(s, 1e-4, 1e-6, false),
            "gradient differs by {}",
            (f - s).abs().max()
        );
    }
}

/// The same words, and log-probabilities equal up to the rounding of another batch
/// composition (a beam's batch shrinks as routes finish; greedy decoding keeps all rows).
fn same_words(a: &[model::speaker::Written], b: &[model::speaker::Written]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert_eq!(x.tokens, y.tokens);
        assert!(
            (x.log_prob - y.log_prob).abs() < 1e-5,
            "{} vs {}",
            x.log_prob,
            y.log_prob
        );
    }
}

/// Trained on a tiny world's instructions, greedy decoding writes them back.
/// An f16 store's route panoramas reach the speaker as f16 (`model::rows`): under an
/// environment mask, its teacher-forced loss and every gradient equal those from an f32
/// store of the same values.
#[test]
fn an_f16_store_gives_the_f32_stores_speaker_loss_and_gradients() {
    let t = tiny(6);
    let f16_store = t.store.converted(Dtype::F16);
    let f32_store = f16_store.converted(Dtype::F32);
    let vs = nn::VarStore::new(Device::Cpu);
    let speaker = Speaker::new(&vs.root(), small(&t.vocab, 0.3));
    let mut adam = Adam::new(vs.variables(), 1e-4);
    let mut outcome = |store: &FeatureStore, half: bool| {
        let featurizer = Featurizer::new(store, &t.world, 16, Device::Cpu).unwrap();
        let mask = FeatureNoise::Mask(EnvDropMask::new(5, 0.4, 16));
        let (input, _, _) = teacher_batch(&t, &featurizer, &mask);
        assert_eq!(matches!(input.panorama.0, model::rows::Visual::Rows(_)), half);
        adam.zero_grad();
        let loss = teacher_loss(&t, &speaker, &featurizer, &mask, Some(&Noise::new(3)));
        loss.backward();
        let mut grads: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .map(|(name, v)| (name, v.grad().copy()))
            .collect();
        grads.sort_by(|a, b| a.0.cmp(&b.0));
        (loss.double_value(&[]), grads)
    };
    let (half_loss, half_grads) = outcome(&f16_store, true);
    let (full_loss, full_grads) = outcome(&f32_store, false);
    assert!(
        (half_loss - full_loss).abs() <= 1e-5 * full_loss.abs(),
        "{half_loss} vs {full_loss}"
    );
    for ((name, a), (_, b)) in half_grads.iter().zip(&full_grads) {
        let scale = a.abs().max().double_value(&[]);
        let diff = (a - b).abs().max().double_value(&[]);
        assert!(
            diff <= 1e-5 * scale.max(1e-6),
            "{name}: max |Δ| {diff} against max |g| {scale}"
        );
    }
}

#[test]
fn the_speaker_reproduces_a_tiny_worlds_training_instructions() {
    let t = tiny(6);
    let vs = nn::VarStore::new(Device::Cpu);
    let speaker = Speaker::new(&vs.root(), small(&t.vocab, 0.1));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let mut optimizer = Adam::new(vs.variables(), 5e-3);
    let routes: Vec<RouteWalk> = t.split.routes.iter().map(RouteWalk::from).collect();
    // At most 250 iterations, checked every 50: the test is that it gets there, not when.
    let mut written = Vec::new();
    for i in 0..250 {
        let loss = teacher_loss(
            &t,
            &speaker,
            &featurizer,
            &FeatureNoise::Clean,
            Some(&Noise::new(i)),
        );
        optimizer.zero_grad();
        loss.backward();
        speaker::clip_gradients(&mut optimizer, 40.0);
        optimizer.step();
        if (i + 1) % 50 == 0 {
            written = clean(&speaker, &featurizer, &t.world, &routes, Decoding::Greedy, 4);
            if split_bleu(&t.vocab, &t.split, &written).bleu >= 0.9 {
                break;
            }
        }
    }
    let bleu = split_bleu(&t.vocab, &t.split, &written);
    assert!(bleu.bleu >= 0.9, "BLEU {bleu:?}");
    // Beam search of width 1 is greedy decoding, word for word.
    let beam = clean(&speaker, &featurizer, &t.world, &routes, Decoding::Beam(1), 4);
    same_words(&beam, &written);
    // A wider beam finds hypotheses at least as likely as greedy's (up to the rounding of
    // another batch composition).
    let wide = clean(&speaker, &featurizer, &t.world, &routes, Decoding::Beam(4), 3);
    for (w, g) in wide.iter().zip(&written) {
        assert!(w.log_prob >= g.log_prob - 1e-4, "{} < {}", w.log_prob, g.log_prob);
    }
    // Sampling is a pure function of its seed, whatever the batching.
    let sample = |batch| {
        let d = Decoding::Sample {
            temperature: 1.0,
            seed: 3,
        };
        clean(&speaker, &featurizer, &t.world, &routes, d, batch)
    };
    assert_eq!(sample(2), sample(2));
}

/// The instructions `speaker` writes for `routes` on clean features.
fn clean(
    speaker: &Speaker,
    featurizer: &Featurizer,
    world: &sim::World,
    routes: &[RouteWalk],
    decoding: Decoding,
    batch: usize,
) -> Vec<model::speaker::Written> {
    write_instructions(
        speaker,
        featurizer,
        world,
        routes,
        &FeatureNoise::Clean,
        decoding,
        batch,
    )
    .unwrap()
}

#[test]
fn beam_of_width_one_equals_greedy_on_an_untrained_speaker() {
    let t = tiny(6);
    let vs = nn::VarStore::new(Device::Cpu);
    let speaker = Speaker::new(&vs.root(), small(&t.vocab, 0.0));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let routes: Vec<RouteWalk> = t.split.routes.iter().map(RouteWalk::from).collect();
    let greedy = clean(&speaker, &featurizer, &t.world, &routes, Decoding::Greedy, 8);
    let beam = clean(&speaker, &featurizer, &t.world, &routes, Decoding::Beam(1), 8);
    same_words(&greedy, &beam);
    assert!(greedy.iter().all(|w| w.tokens.len() <= 40));
}

/// One mask per draw: every view, viewpoint, step and episode's visual features are
/// multiplied by the same D values (0 or 1/(1 − p)); orientation features are untouched;
/// the mask is rebuilt identically from its seed.
#[test]
fn the_environment_mask_is_shared_by_all_views_and_episodes_and_spares_orientation() {
    let t = tiny(8);
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let mask = EnvDropMask::new(77, 0.4, 16);
    assert_eq!(mask, EnvDropMask::new(77, 0.4, 16), "rebuilt from (seed, p, D)");
    assert_ne!(mask.values(), EnvDropMask::new(78, 0.4, 16).values());
    let scale = (1.0 / 0.6) as f32;
    assert!(mask.values().iter().all(|&m| m == 0.0 || m == scale));
    assert!(mask.values().contains(&0.0) && mask.values().contains(&scale));
    let mut env = sim::BatchEnv::new(&t.world, EnvConfig::default());
    env.reset(t.split.episodes.iter().map(sim::env::EpisodeStart::from))
        .unwrap();
    let alive: Vec<usize> = (0..t.split.episodes.len()).collect();
    let (plain, _) = featurizer.step_input(&env, &alive, &mut NoiseState::clean());
    let mut noise = featurizer.noise(&FeatureNoise::Mask(mask.clone()));
    let (dropped, _) = featurizer.step_input(&env, &alive, &mut noise);
    let walks: Vec<RouteWalk> = t.split.routes.iter().map(RouteWalk::from).collect();
    let route = featurizer.route_input(&t.world, &walks, &mut noise).unwrap();
    let plain_route = featurizer
        .route_input(&t.world, &walks, &mut NoiseState::clean())
        .unwrap();
    let m = Tensor::from_slice(mask.values());
    assert!(dropped.panorama.0.dense().equal(&(plain.panorama.0.dense() * &m)));
    assert!(
        dropped
            .candidates
            .0
            .dense()
            .equal(&(plain.candidates.0.dense() * &m))
    );
    assert!(dropped.panorama.1.equal(&plain.panorama.1));
    assert!(dropped.candidates.1.equal(&plain.candidates.1));
    assert!(
        route
            .panorama
            .0
            .dense()
            .equal(&(plain_route.panorama.0.dense() * &m))
    );
    assert!(route.actions.0.equal(&(&plain_route.actions.0 * &m)));
    assert!(route.panorama.1.equal(&plain_route.panorama.1));
    assert!(route.dropout_applied && !plain_route.dropout_applied);
    // The mask zeroes whole dimensions: a dropped dimension is zero in every row.
    let zero_dims: Vec<i64> = (0..16).filter(|&d| mask.values()[d as usize] == 0.0).collect();
    for d in zero_dims {
        let column = dropped.panorama.0.dense().select(2, d);
        assert_eq!(column.abs().sum(Kind::Float).double_value(&[]), 0.0);
    }
}

#[test]
fn a_route_that_is_not_a_walk_is_refused_by_name() {
    let t = tiny(4);
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let route = &t.split.routes[0];
    let scan = t.world.scan(route.scan);
    let far = (0..scan.len() as u32)
        .find(|&v| v != route.path[0] && !scan.is_edge(route.path[0], v))
        .unwrap();
    let bad = RouteWalk {
        scan: route.scan,
        path: vec![route.path[0], far],
        heading: 0.0,
    };
    let e = featurizer
        .route_input(&t.world, &[bad], &mut NoiseState::clean())
        .unwrap_err()
        .to_string();
    assert!(e.contains(scan.viewpoint_id(far)) && e.contains("walk"), "{e}");
    assert!(
        featurizer
            .route_input(&t.world, &[], &mut NoiseState::clean())
            .is_err()
    );
}

/// A speaker checkpoint whose feature size or vocabulary does not fit is refused, naming
/// the checkpoint's manifest.
#[test]
fn a_speaker_checkpoint_that_does_not_fit_is_refused_naming_the_file() {
    let t = tiny(4);
    let vs = nn::VarStore::new(Device::Cpu);
    let config = small(&t.vocab, 0.0);
    let _speaker = Speaker::new(&vs.root(), config.clone());
    let dir = t.dir.path().join("speaker");
    let manifest = SpeakerManifest {
        format: 1,
        speaker: config,
        vocab: t.vocab.clone(),
        dataset_hash: "0".into(),
        feature_store: "features/default.r2rf".into(),
        iteration: 1,
        seed: 0,
        lr: 1e-4,
        training: serde_json::Value::Null,
    };
    checkpoint::save(&dir, &vs, &[], &manifest).unwrap();
    assert!(checkpoint::load_speaker(&dir, 16, Device::Cpu, Some(&t.vocab)).is_ok());
    let wrong_dim = checkpoint::load_speaker(&dir, 32, Device::Cpu, None)
        .unwrap_err()
        .to_string();
    assert!(
        wrong_dim.contains("manifest.json") && wrong_dim.contains("32"),
        "{wrong_dim}"
    );
    let other = Vocab::from_words(vec![
        "<PAD>".into(),
        "<UNK>".into(),
        "<BOS>".into(),
        "<EOS>".into(),
    ]);
    let wrong_vocab = checkpoint::load_speaker(&dir, 16, Device::Cpu, Some(&other))
        .unwrap_err()
        .to_string();
    assert!(
        wrong_vocab.contains("manifest.json") && wrong_vocab.contains("vocabulary"),
        "{wrong_vocab}"
    );
}

fn small_follower(vocab: &Vocab) -> FollowerConfig {
    FollowerConfig {
        vocab_size: vocab.len() as i64,
        word_embedding: 32,
        encoder_hidden: 32,
        hidden: 64,
        action_embedding: 16,
        feature_dim: 16,
        orientation: 16,
        dropout: 0.3,
        feature_dropout: 0.2,
        grounding: None,
        projection: None,
    }
}

/// The multiplier of each visual dimension in `dropped` against `plain` (the same
/// rows), where it is one value for the whole tensor; None where values disagree.
fn shared_mask(dropped: &Tensor, plain: &Tensor) -> Option<Vec<f32>> {
    let d = plain.size().last().copied().unwrap();
    let dropped = Vec::<f32>::try_from(dropped.reshape([-1])).unwrap();
    let plain = Vec::<f32>::try_from(plain.reshape([-1])).unwrap();
    let mut mask: Vec<Option<f32>> = vec![None; d as usize];
    for (i, (x, y)) in dropped.iter().zip(&plain).enumerate() {
        if *y == 0.0 {
            continue;
        }
        let m = x / y;
        let slot = &mut mask[i % d as usize];
        match slot {
            None => *slot = Some(m),
            Some(v) if (*v - m).abs() > 1e-5 => return None,
            _ => {}
        }
    }
    mask.into_iter().collect()
}

/// With `tied` the speaker's features and the follower's carry the same mask, with
/// `untied` different ones, with `feat` no shared mask at all: tested on the features
/// each is shown.
#[test]
fn tied_draws_show_speaker_and_follower_one_mask_and_untied_two() {
    let t = tiny(8);
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let walks: Vec<RouteWalk> = t.split.routes.iter().map(RouteWalk::from).collect();
    let mut env = sim::BatchEnv::new(&t.world, EnvConfig::default());
    env.reset(t.split.episodes.iter().map(sim::env::EpisodeStart::from))
        .unwrap();
    let alive: Vec<usize> = (0..t.split.episodes.len()).collect();
    let plain_route = featurizer
        .route_input(&t.world, &walks, &mut NoiseState::clean())
        .unwrap();
    let (plain_step, _) = featurizer.step_input(&env, &alive, &mut NoiseState::clean());
    let shown = |draw: &EnvironmentDraw| {
        let mut speaker_noise = featurizer.noise(&draw.speaker_noise(16));
        let route = featurizer
            .route_input(&t.world, &walks, &mut speaker_noise)
            .unwrap();
        let mut follower_noise = featurizer.noise(&draw.follower_noise(123, 0.2, 16));
        let (step, _) = featurizer.step_input(&env, &alive, &mut follower_noise);
        (
            shared_mask(&route.panorama.0.dense(), &plain_route.panorama.0.dense()),
            shared_mask(&step.panorama.0.dense(), &plain_step.panorama.0.dense()),
        )
    };
    let draw = |kind| EnvironmentDraw {
        kind,
        seed: 31,
        p: 0.4,
    };
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    let (speaker, follower) = shown(&draw(EnvDropKind::Tied));
    let (speaker, follower) = (speaker.unwrap(), follower.unwrap());
    assert!(close(&speaker, &follower), "tied: one mask");
    assert!(close(&speaker, EnvDropMask::new(31, 0.4, 16).values()));
    let (speaker, follower) = shown(&draw(EnvDropKind::Untied));
    assert!(!close(&speaker.unwrap(), &follower.unwrap()), "untied: two masks");
    let (speaker, follower) = shown(&draw(EnvDropKind::Feat));
    assert!(
        speaker.is_none() && follower.is_none(),
        "feat: values dropped one by one"
    );
}

/// A back-translation rollout's record (instructions written by the speaker, its
/// environment draw) replays in a fresh process's model with the same log-probabilities,
/// bit for bit, for every kind of draw.
#[test]
fn a_back_translation_record_replays_bit_exactly() {
    let t = tiny(6);
    let speaker_vs = nn::VarStore::new(Device::Cpu);
    let speaker = Speaker::new(&speaker_vs.root(), small(&t.vocab, 0.0));
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(&vs.root(), small_follower(&t.vocab));
    let featurizer = Featurizer::new(&t.store, &t.world, 16, Device::Cpu).unwrap();
    let policy = Policy {
        follower: &follower,
        featurizer: &featurizer,
        vocab: &t.vocab,
    };
    let routes: Vec<&sim::dataset::Route> = t.split.routes.iter().collect();
    for kind in [
        EnvDropKind::Tied,
        EnvDropKind::Untied,
        EnvDropKind::Feat,
        EnvDropKind::None,
    ] {
        let draw = EnvironmentDraw {
            kind,
            seed: 9,
            p: 0.4,
        };
        let inputs = back_translate(&speaker, &featurizer, &t.world, &[(&routes, &draw)])
            .unwrap()
            .remove(0);
        assert_eq!(inputs.len(), routes.len());
        // Decoded together with another draw's shorter routes (their context padded to
        // this group's length), each group gets the words it gets alone.
        let other = EnvironmentDraw { seed: 10, ..draw };
        let longest = routes.iter().map(|r| r.path.len()).max().unwrap();
        let short: Vec<&sim::dataset::Route> = routes
            .iter()
            .copied()
            .filter(|r| r.path.len() < longest)
            .collect();
        assert!(!short.is_empty() && short.len() < routes.len());
        let both = back_translate(
            &speaker,
            &featurizer,
            &t.world,
            &[(&short, &other), (&routes, &draw)],
        )
        .unwrap();
        let alone = back_translate(&speaker, &featurizer, &t.world, &[(&short, &other)]).unwrap();
        assert_eq!(both[0], alone[0]);
        assert_eq!(both[1], inputs);
        assert!(inputs.iter().all(|e| e.tokens.last() == Some(&model::vocab::EOS)));
        let spec = RolloutSpec {
            feedback: Feedback::Sample,
            train: true,
            seeds: RolloutSeeds::derive(4),
            actor: 2,
            policy_version: 0,
            environment: Some(draw),
        };
        let mut env = sim::BatchEnv::new(&t.world, EnvConfig::default());
        let live = rollout(policy, &mut env, &inputs, spec, &mut RolloutTimings::default());
        let record: Trajectory =
            serde_json::from_str(&serde_json::to_string(&live.trajectory).unwrap()).unwrap();
        assert_eq!(record.environment, Some(draw));
        // A fresh model with the same weights, in its own environment.
        let mut fresh_vs = nn::VarStore::new(Device::Cpu);
        let fresh = Follower::new(&fresh_vs.root(), small_follower(&t.vocab));
        fresh_vs.copy(&vs).unwrap();
        let fresh_policy = Policy {
            follower: &fresh,
            ..policy
        };
        let mut env = sim::BatchEnv::new(&t.world, EnvConfig::default());
        let again = replay(fresh_policy, &mut env, &record, &mut RolloutTimings::default()).unwrap();
        let a = Graph::stack(&live.graph.log_probs);
        let b = Graph::stack(&again.graph.log_probs);
        assert!(a.equal(&b), "{kind:?}: replayed log-probs differ");
        assert!(Graph::stack(&live.graph.values).equal(&Graph::stack(&again.graph.values)));
        assert_eq!(again.trajectory, record);
        // A draw whose rate is not a probability is refused before anything runs.
        let mut bad = record.clone();
        bad.environment = Some(EnvironmentDraw { p: 1.5, ..draw });
        let mut env = sim::BatchEnv::new(&t.world, EnvConfig::default());
        let e = replay(fresh_policy, &mut env, &bad, &mut RolloutTimings::default()).unwrap_err();
        assert!(e.to_string().contains("rate 1.5"), "{e}");
    }
}
