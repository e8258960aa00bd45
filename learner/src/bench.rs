//! `learner bench`: seconds per training iteration with the split between environment,
//! featurisation, forward and backward time, and peak memory. The median of 20 timed
//! iterations after 3 warm-up ones, freshly initialised policy, seed 0.

use std::path::{Path, PathBuf};
use std::time::Instant;

use actor::RolloutTimings;
use anyhow::{Context, Result};
use model::batch::Featurizer;
use model::rmsprop::RmsProp;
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

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub preset: Preset,
    pub s_per_iter: f64,
    pub env_share: f64,
    pub featurize_share: f64,
    pub forward_share: f64,
    pub backward_share: f64,
    pub peak_rss_mb: f64,
    pub data: String,
    pub episodes: usize,
    /// Mean decoder steps per timed iteration (IL rollout + RL rollout).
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
pub fn run(preset: Preset, shared_data: Option<&Path>, threads: i32) -> Result<BenchReport> {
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
    let vs = nn::VarStore::new(Device::Cpu);
    let follower = Follower::new(
        &vs.root(),
        FollowerConfig::paper(vocab.len() as i64, store.dim() as i64),
    );
    let mut optimizer = RmsProp::new(vs.variables(), 1e-4);
    let mut trainer = Trainer::new(
        &world,
        Featurizer::new(&store, &world, ORIENTATION, Device::Cpu)?,
        follower,
        &vocab,
        EnvConfig::default(),
        Mode::Ilrl,
        split.episodes.len(),
        0,
    );
    let mut per_iter = Vec::with_capacity(TIMED);
    let (mut total, mut backward) = (0.0, 0.0);
    let mut timed_backward = 0.0;
    let mut timings_at_start = RolloutTimings::default();
    let mut steps = 0usize;
    for i in 0..WARMUP + TIMED {
        if i == WARMUP {
            timings_at_start = trainer.timings();
            timed_backward = backward;
        }
        let clock = Instant::now();
        let report = trainer.iteration(
            &mut optimizer,
            &split,
            Mix {
                mode: Mode::Ilrl,
                batch: 64,
                lambda: 0.2,
            },
            i as u64 + 1,
            0,
            &mut backward,
        )?;
        let seconds = clock.elapsed().as_secs_f64();
        if i >= WARMUP {
            per_iter.push(seconds);
            steps += report.steps;
            total += seconds;
        }
    }
    let _ = std::fs::remove_dir_all(&scratch);
    per_iter.sort_by(f64::total_cmp);
    let t = trainer.timings();
    let share = |x: f64| x / total;
    Ok(BenchReport {
        preset,
        s_per_iter: per_iter[per_iter.len() / 2],
        env_share: share(t.env - timings_at_start.env),
        featurize_share: share(t.featurize - timings_at_start.featurize),
        forward_share: share(t.forward - timings_at_start.forward),
        backward_share: share(backward - timed_backward),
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
