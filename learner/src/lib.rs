//! The learner: trains the paper's follower with imitation (IL), A2C (RL) or their
//! mixture L = L_RL + λ·L_IL (§3.2), the IL and RL rollouts each on its own batch, and
//! back translation's augmented rollouts (§3.3). An iteration's rollouts come through a
//! [`source::RolloutSource`]: in-process actors, whose forward pass is the loss's forward
//! pass, or actor processes ([`remote`]), whose records are replayed (V-trace for those
//! acted by an older policy). Evaluates on the validation splits, keeps `best/` (by
//! success on the selection split) and `last/` checkpoints, writes `metrics.jsonl` and
//! `curve.png`, resumes bit-exactly, and stops cleanly on SIGINT/SIGTERM after finishing
//! the iteration (or, waiting for actors, the wait) and writing `last/`.
//!
//! Modules: [`trainer`] (one iteration: plan, losses, step), [`source`] (where rollouts
//! come from), [`remote`] (actor processes), [`run`] (a whole run: set-up, the loop,
//! checkpoints, evaluation), [`settings`], [`speaker`] (the speaker's training), [`bench`],
//! [`ablation`], [`metrics`], [`curve`].
//!
//! Depends on `sim`, `records`, `model`, `actor` and, for actor processes, `transport`
//! (iceoryx2 and gRPC live there, not here); never on the services.

pub mod ablation;
pub mod bench;
pub mod compare;
pub mod curve;
pub mod metrics;
pub mod remote;
pub mod run;
pub mod settings;
pub mod source;
pub mod speaker;
pub mod trainer;

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use actor::derive_seed;
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use sim::features::FeatureStore;

pub use run::{resolve_data, train};
pub use settings::{Mode, Options, RunRecord, Settings};
pub use trainer::{BackTranslation, IlWeights, IterationReport, Learning, LossPart, Mix, Trainer};

pub const GAMMA: f32 = 0.9;
pub const ORIENTATION: usize = 128;
pub const GRAD_CLIP: f64 = 40.0;

/// One line of `metrics.jsonl`: the iteration and, per split, the official metrics
/// (`nl, ne, sr, osr, spl, ndtw`, with `episodes` and `sdtw`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalRecord {
    pub iter: u64,
    /// V-trace's corrections over the iterations since the previous line.
    #[serde(default)]
    pub vtrace: VtraceSummary,
    #[serde(flatten)]
    pub splits: BTreeMap<String, sim::metrics::Summary>,
}

/// What V-trace corrected over some iterations: the RL steps of records acted by an
/// older policy (asynchronous actors), the mean importance ratio ρ = π/μ of their actions
/// before clipping, and the share clipped at ρ̄ = 1. Steps 0 (and the rest 0) when every
/// record was acted by the policy being trained.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct VtraceSummary {
    pub steps: u64,
    pub rho_mean: f64,
    pub rho_clipped: f64,
}

/// Running sums behind a [`VtraceSummary`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct VtraceTally {
    pub steps: u64,
    pub rho_sum: f64,
    pub clipped: u64,
}

impl VtraceTally {
    /// Counts the valid steps' `log_rho` (`[T][B]`, `valid` 1 while an episode acts).
    pub fn count(&mut self, log_rho: &[Vec<f32>], valid: &[Vec<f32>]) {
        for (rho, valid) in log_rho.iter().zip(valid) {
            for (&l, &v) in rho.iter().zip(valid) {
                if v > 0.0 {
                    // Bounded, so that an absurd μ keeps the summary a number.
                    let rho = f64::from(l).min(700.0).exp();
                    self.steps += 1;
                    self.rho_sum += rho;
                    self.clipped += u64::from(rho > 1.0);
                }
            }
        }
    }

    pub fn add(&mut self, other: VtraceTally) {
        self.steps += other.steps;
        self.rho_sum += other.rho_sum;
        self.clipped += other.clipped;
    }

    pub fn summary(&self) -> VtraceSummary {
        if self.steps == 0 {
            return VtraceSummary::default();
        }
        VtraceSummary {
            steps: self.steps,
            rho_mean: self.rho_sum / self.steps as f64,
            rho_clipped: self.clipped as f64 / self.steps as f64,
        }
    }
}

/// The checkpoints a run kept (`--keep-evaluated`: `<run>/ckpt/<iteration>`) with
/// `from ≤ iteration ≤ to`, by iteration.
pub fn kept_checkpoints(run: &Path, from: u64, to: u64) -> Result<Vec<std::path::PathBuf>> {
    let kept = run.join(run::KEPT);
    let entries = std::fs::read_dir(&kept)
        .with_context(|| format!("{}: no kept checkpoints (--keep-evaluated)", kept.display()))?;
    let mut found = Vec::new();
    for entry in entries {
        let path = entry
            .with_context(|| format!("reading {}", kept.display()))?
            .path();
        let iteration = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.parse::<u64>().ok());
        if let Some(i) = iteration.filter(|i| (from..=to).contains(i))
            && path.join("manifest.json").is_file()
        {
            found.push((i, path));
        }
    }
    found.sort();
    Ok(found.into_iter().map(|(_, p)| p).collect())
}

/// Seed of iteration `iter` of a run: every random draw of that iteration comes from it.
pub fn iteration_seed(run_seed: u64, iter: u64) -> u64 {
    derive_seed(run_seed, iter)
}

pub(crate) fn dataset_hash(train_file: &Path, store: &FeatureStore) -> Result<String> {
    let bytes = std::fs::read(train_file).with_context(|| format!("reading {}", train_file.display()))?;
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    h.update(&bytes);
    h.update(&(store.dim() as u64).to_le_bytes());
    for (s, v) in store.keys() {
        h.update(s.as_bytes());
        h.update(v.as_bytes());
    }
    Ok(format!("{:016x}", h.digest()))
}

/// Exit status of a process ended by a second SIGINT or SIGTERM (128 + SIGINT, as a
/// shell reports an interrupted program).
pub const SECOND_SIGNAL_EXIT: i32 = 130;

/// Installs SIGINT/SIGTERM handlers that raise the returned flag; a second signal while
/// the flag is up ends the process at once with [`SECOND_SIGNAL_EXIT`].
pub fn stop_flag() -> Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // Runs before the flag is raised: on the first signal it finds the flag down.
        signal_hook::flag::register_conditional_shutdown(signal, SECOND_SIGNAL_EXIT, Arc::clone(&flag))
            .context("installing the signal handler")?;
        signal_hook::flag::register(signal, Arc::clone(&flag)).context("installing the signal handler")?;
    }
    Ok(flag)
}
