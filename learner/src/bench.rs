//! `learner bench`: seconds per training iteration with the split between environment,
//! featurisation, forward and backward time, and peak memory. The median of 20 timed
//! iterations after 3 warm-up ones, freshly initialised policy, seed 0.

use std::path::{Path, PathBuf};
use std::time::Instant;

use actor::RolloutTimings;
use anyhow::{Context, Result};
use model::adam::Adam;
use model::batch::{Featurizer, Noise, pad_tokens};
use model::rmsprop::RmsProp;
use model::speaker::{RouteWalk, Speaker, SpeakerConfig};
use model::{Follower, FollowerConfig, Vocab};
use serde::Serialize;
use sim::World;
use sim::dataset::Split;
use sim::env::EnvConfig;
use sim::features::FeatureStore;
use tch::{Device, nn};

use crate::{Mix, Mode, ORIENTATION, Trainer};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The paper's configuration: batch 64, 2048 + 128 features, hidden 512, 35 actions,
    /// IL+RL, on the real training buildings (a random 2048-d store).
    Paper,
    /// The default synthetic world and its features.
    Synth,
}

/// What one benchmarked iteration trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BenchMode {
    /// The follower's IL+RL iteration.
    Ilrl,
    /// The speaker's teacher-forced iteration (batch 64).
    Speaker,
    /// A back-translation iteration with tied environmental dropout: IL+RL on annotated
    /// episodes and on augmentation routes (the training split's routes, instructions
    /// unread) written by a freshly initialised speaker, one optimizer step.
    Bt,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub preset: Preset,
    pub mode: BenchMode,
    /// Share of the iteration in the speaker writing back-translation instructions.
    pub speaker_share: f64,
    pub s_per_iter: f64,
    pub env_share: f64,
    pub featurize_share: f64,
    pub forward_share: f64,
    pub backward_share: f64,
    pub peak_rss_mb: f64,
    pub data: String,
    pub episodes: usize,
    /// Mean decoder steps per timed iteration (the follower's rollouts; the speaker's
    /// longest instruction).
    pub decoder_steps: f64,
    pub batch: usize,
    pub feature_dim: usize,
    pub hidden: i64,
    pub threads: i32,
    pub timed_iterations: usize,
}

const WARMUP: usize = 3;
const TIMED: usize = 20;

/// Runs the benchmark. `shared_data` is the real dataset folder when there is one.
pub fn run(preset: Preset, mode: BenchMode, shared_data: Option<&Path>, threads: i32) -> Result<BenchReport> {
    tch::set_num_threads(threads);
    tch::manual_seed(0);
    let scratch = std::env::temp_dir().join(format!("learner-bench-{}", std::process::id()));
    let (data_dir, data): (PathBuf, String) = match (preset, shared_data) {
        (Preset::Paper, Some(d)) => (
            d.to_owned(),
            format!("{} (train), random 2048-d f16 features", d.display()),
        ),
        _ => {
            sim::synth::write_world(&sim::synth::SynthConfig::default(), &scratch)
                .context("generating the synthetic world")?;
            let what = match preset {
                Preset::Paper => "synthetic default world (no real data), random 2048-d f16 features",
                Preset::Synth => "synthetic default world and its features",
            };
            (scratch.clone(), what.to_owned())
        }
    };
    let world = World::load(&data_dir)?;
    let store = match preset {
        Preset::Paper => sim::bench::random_store(&world, 2048, 0),
        Preset::Synth => FeatureStore::open(&data_dir.join("features/default.r2rf"))?,
    };
    let split = Split::load(&data_dir, "train", &world)?;
    let vocab = Vocab::build(split.episodes.iter().map(|e| e.instruction.as_str()), 5);
    let featurizer = Featurizer::new(&store, &world, ORIENTATION, Device::Cpu)?;
    let measured = match mode {
        BenchMode::Speaker => speaker_iterations(&world, &split, &vocab, &store, featurizer)?,
        _ => follower_iterations(&world, &split, &vocab, &store, featurizer, mode)?,
    };
    let _ = std::fs::remove_dir_all(&scratch);
    let Measured {
        mut per_iter,
        total,
        parts,
        backward,
        speak,
        steps,
    } = measured;
    per_iter.sort_by(f64::total_cmp);
    let share = |x: f64| x / total;
    Ok(BenchReport {
        preset,
        mode,
        speaker_share: share(speak),
        s_per_iter: per_iter[per_iter.len() / 2],
        env_share: share(parts.env),
        featurize_share: share(parts.featurize),
        forward_share: share(parts.forward),
        backward_share: share(backward),
        peak_rss_mb: sim::bench::peak_rss_mb(),
        data,
        episodes: split.episodes.len(),
        decoder_steps: steps as f64 / TIMED as f64,
        batch: 64,
        feature_dim: store.dim(),
        hidden: 512,
        threads,
        timed_iterations: TIMED,
    })
}

/// What the timed iterations took.
#[derive(Debug)]
struct Measured {
    per_iter: Vec<f64>,
    total: f64,
    /// Environment, featurisation and forward time over the timed iterations.
    parts: RolloutTimings,
    backward: f64,
    speak: f64,
    steps: usize,
}

fn follower_iterations(
    world: &World,
    split: &Split,
    vocab: &Vocab,
    store: &FeatureStore,
    featurizer: Featurizer,
    mode: BenchMode,
) -> Result<Measured> {
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(
        &vs.root(),
        FollowerConfig::paper(vocab.len() as i64, store.dim() as i64),
    );
    let mut optimizer = RmsProp::new(vs.variables(), 1e-4);
    let train_mode = if mode == BenchMode::Bt {
        Mode::Bt
    } else {
        Mode::Ilrl
    };
    let mut trainer = Trainer::new(
        world,
        featurizer,
        follower,
        vocab,
        EnvConfig::default(),
        train_mode,
        split.episodes.len(),
        0,
    );
    if mode == BenchMode::Bt {
        let speaker_vs = nn::VarStore::new(Device::Cpu);
        let speaker = Speaker::new(
            &speaker_vs.root(),
            SpeakerConfig::paper(vocab.len() as i64, store.dim() as i64),
        );
        trainer = trainer.with_back_translation(
            world,
            (speaker, speaker_vs),
            split.routes.clone(),
            actor::EnvDropKind::Tied,
            0.4,
            EnvConfig::default(),
            0,
        );
    }
    let speak_seconds = |t: &Trainer| t.back_translation.as_ref().map_or(0.0, |b| b.speak_seconds);
    let mut per_iter = Vec::with_capacity(TIMED);
    let (mut total, mut backward) = (0.0, 0.0);
    let (mut timed_backward, mut speak_at_start) = (0.0, 0.0);
    let mut timings_at_start = RolloutTimings::default();
    let mut steps = 0usize;
    for i in 0..WARMUP + TIMED {
        if i == WARMUP {
            timings_at_start = trainer.timings();
            timed_backward = backward;
            speak_at_start = speak_seconds(&trainer);
        }
        let clock = Instant::now();
        let mix = Mix {
            mode: train_mode,
            batch: 64,
            lambda: 0.2,
            aug_lambda: 0.6,
        };
        let report = trainer.iteration(&mut optimizer, split, mix, i as u64 + 1, 0, &mut backward)?;
        let seconds = clock.elapsed().as_secs_f64();
        if i >= WARMUP {
            per_iter.push(seconds);
            steps += report.steps;
            total += seconds;
        }
    }
    let t = trainer.timings();
    Ok(Measured {
        per_iter,
        total,
        parts: RolloutTimings {
            env: t.env - timings_at_start.env,
            featurize: t.featurize - timings_at_start.featurize,
            forward: t.forward - timings_at_start.forward,
        },
        backward: backward - timed_backward,
        speak: speak_seconds(&trainer) - speak_at_start,
        steps,
    })
}

fn speaker_iterations(
    world: &World,
    split: &Split,
    vocab: &Vocab,
    store: &FeatureStore,
    featurizer: Featurizer,
) -> Result<Measured> {
    let vs = nn::VarStore::new(Device::Cpu);
    let speaker = Speaker::new(
        &vs.root(),
        SpeakerConfig::paper(vocab.len() as i64, store.dim() as i64),
    );
    let mut optimizer = Adam::new(vs.variables(), 1e-4);
    let mut stream = actor::EpisodeStream::new(split.episodes.len(), 0);
    let mut per_iter = Vec::with_capacity(TIMED);
    let mut parts = RolloutTimings::default();
    let (mut total, mut backward, mut steps) = (0.0, 0.0, 0usize);
    for i in 0..WARMUP + TIMED {
        let timed = i >= WARMUP;
        let clock = Instant::now();
        let chosen: Vec<&sim::dataset::Episode> = stream
            .next_batch(64)
            .into_iter()
            .map(|k| &split.episodes[k])
            .collect();
        let walks: Vec<RouteWalk> = chosen
            .iter()
            .map(|e| RouteWalk::from(split.route_of(e)))
            .collect();
        let input = featurizer.route_input(world, &walks)?;
        let encoded: Vec<Vec<i64>> = chosen
            .iter()
            .map(|e| vocab.encode(&e.instruction).tokens)
            .collect();
        let (tokens, _) = pad_tokens(&encoded, Device::Cpu);
        let featurized = clock.elapsed().as_secs_f64();
        let noise = Noise::new(i as u64);
        let context = speaker.encode(&input, Some(&noise));
        let (loss, _, _) = speaker.loss(&context, &tokens, Some(&noise));
        let forward = clock.elapsed().as_secs_f64() - featurized;
        optimizer.zero_grad();
        loss.backward();
        model::speaker::clip_gradients(&mut optimizer, crate::speaker::SPEAKER_CLIP);
        optimizer.step();
        let seconds = clock.elapsed().as_secs_f64();
        if timed {
            per_iter.push(seconds);
            total += seconds;
            parts.featurize += featurized;
            parts.forward += forward;
            backward += seconds - featurized - forward;
            steps += tokens.size()[1] as usize;
        }
    }
    Ok(Measured {
        per_iter,
        total,
        parts,
        backward,
        speak: 0.0,
        steps,
    })
}
