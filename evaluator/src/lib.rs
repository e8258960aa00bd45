//! The evaluator: loads a follower checkpoint, runs greedy (argmax) navigation on
//! R2R-format splits, scores them with `sim`'s scorer and writes official result files
//! that `r2r score` reproduces exactly.
//!
//! Depends on `sim` and `model`; serving (`Navigate`) and beam search come later.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use model::batch::Featurizer;
use model::checkpoint::{Manifest, load_weights, read_manifest};
use model::{Follower, Vocab};
use sim::World;
use sim::dataset::Split;
use sim::features::{FeatureStore, default_store_path};
use sim::metrics::Summary;
use tch::{Device, nn};

/// A checkpoint loaded for inference.
#[derive(Debug)]
pub struct Agent {
    pub manifest: Manifest,
    pub follower: Follower,
    _vs: nn::VarStore,
}

impl Agent {
    pub fn vocab(&self) -> &Vocab {
        &self.manifest.vocab
    }
}

/// Loads `dir` (a checkpoint folder) for a store of `feature_dim`-d features.
pub fn load_agent(dir: &Path, feature_dim: usize, device: Device) -> Result<Agent> {
    let manifest = read_manifest(dir)?;
    let mut vs = nn::VarStore::new(device);
    let follower = Follower::new(&vs.root(), manifest.follower.clone());
    load_weights(dir, &mut vs, &manifest, feature_dim as i64)?;
    Ok(Agent {
        manifest,
        follower,
        _vs: vs,
    })
}

/// What `evaluator run` does, as a value.
#[derive(Debug, Clone)]
pub struct RunSettings {
    pub checkpoint: PathBuf,
    pub data_dir: PathBuf,
    pub features: Option<PathBuf>,
    pub splits: Vec<String>,
    /// Result file (one split) or folder (several); default: the checkpoint folder.
    pub results: Option<PathBuf>,
    pub device: Device,
    pub batch: usize,
    /// Step limit per episode; default: the checkpoint's training run's (35 if it has none).
    pub max_steps: Option<u16>,
}

/// Evaluates every split; returns (split, summary, result file) in order.
pub fn run(settings: &RunSettings) -> Result<Vec<(String, Summary, PathBuf)>> {
    let store_path = match &settings.features {
        Some(f) => f.clone(),
        None => default_store_path(&settings.data_dir).with_context(|| {
            format!(
                "{}: no feature store in features/ and no --features",
                settings.data_dir.display()
            )
        })?,
    };
    let store = FeatureStore::open(&store_path)?;
    let agent = load_agent(&settings.checkpoint, store.dim(), settings.device)
        .with_context(|| format!("loading checkpoint {}", settings.checkpoint.display()))?;
    let mut scans = Vec::new();
    for s in &settings.splits {
        scans.extend(Split::scans_in(&sim::world::split_path(&settings.data_dir, s))?);
    }
    scans.sort();
    scans.dedup();
    let world = World::load_scans(&settings.data_dir, &scans)?;
    let orientation = agent.manifest.follower.orientation as usize;
    let max_steps = settings
        .max_steps
        .or_else(|| {
            let saved = agent.manifest.training.get("max_steps")?.as_u64()?;
            u16::try_from(saved).ok()
        })
        .unwrap_or(sim::env::EnvConfig::default().max_steps);
    anyhow::ensure!(max_steps >= 1, "--max-steps must be at least 1");
    let featurizer = Featurizer::new(&store, &world, orientation, settings.device)?;
    let mut out = Vec::new();
    for name in &settings.splits {
        let split = Split::load(&settings.data_dir, name, &world)?;
        let policy = actor::Policy {
            follower: &agent.follower,
            featurizer: &featurizer,
            vocab: agent.vocab(),
        };
        let env_config = sim::env::EnvConfig {
            max_steps,
            ..Default::default()
        };
        let (results, report) = actor::eval::evaluate(policy, &world, &split, settings.batch, env_config)?;
        let file = match &settings.results {
            Some(p) if settings.splits.len() == 1 && p.extension().is_some_and(|e| e == "json") => p.clone(),
            Some(dir) => dir.join(format!("results_{name}.json")),
            None => settings.checkpoint.join(format!("results_{name}.json")),
        };
        if let Some(parent) = file.parent() {
            std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
        }
        sim::metrics::write_results(&file, &results)?;
        out.push((name.clone(), report.summary, file));
    }
    Ok(out)
}
