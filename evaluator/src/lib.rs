//! The evaluator: loads a follower checkpoint, runs greedy (argmax) navigation on
//! R2R-format splits, scores them with `sim`'s scorer and writes official result files
//! that `r2r score` reproduces exactly.
//!
//! `evaluator speak` loads a speaker checkpoint and writes instructions for a split's
//! paths (R2R-format files), scored with BLEU-4 against the human ones.
//!
//! `evaluator serve` serves the follower as `vln.v1.Navigator` (continuous batching on
//! one model thread; see [`navigator`]).
//!
//! Depends on `sim`, `model`, `actor`, `proto` and `serving`; never on the learner.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use model::batch::Featurizer;
use model::checkpoint::{Manifest, load_weights, read_manifest};
use model::{Follower, Vocab};
use sim::World;
use sim::dataset::Split;
use sim::features::{FeatureStore, store_path};
use sim::metrics::Summary;
use tch::{Device, nn};

pub mod beam;
pub mod bench;
pub mod client;
mod navigator;

pub use navigator::{NavigatorService, ServeSettings, serve};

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

    /// A second copy of the weights, for another thread (tch tensors are not `Sync`).
    pub fn duplicate(&self) -> Result<Agent> {
        let mut vs = nn::VarStore::new(self._vs.device());
        let follower = Follower::new(&vs.root(), self.manifest.follower.clone());
        vs.copy(&self._vs)?;
        Ok(Agent {
            manifest: self.manifest.clone(),
            follower,
            _vs: vs,
        })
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

/// The step limit of the checkpoint's training run (35 if it has none).
pub fn checkpoint_max_steps(manifest: &Manifest) -> u16 {
    manifest
        .training
        .get("max_steps")
        .and_then(|v| v.as_u64())
        .and_then(|v| u16::try_from(v).ok())
        .unwrap_or(sim::env::EnvConfig::default().max_steps)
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
    /// Navigate through this `vln.v1.Navigator` service instead of a local model.
    pub endpoint: Option<String>,
    /// TLS and the token for the endpoint.
    pub client_security: serving::security::ClientSecurity,
    /// Requests in flight at once through the endpoint.
    pub concurrency: usize,
    /// Beam search with this many finished routes per instruction (see [`beam`]).
    pub beam: Option<usize>,
    /// The speaker that rescores the beam's routes, and its weight.
    pub speaker: Option<PathBuf>,
    pub speaker_weight: f64,
    /// Channels the follower is shown every view without: groups or named channels of the
    /// store's metadata (`objects`, `objects:chair`; [`sim::features::Channels::resolve`]).
    pub remove: Vec<String>,
    /// Navigate in the environment dropped out with (seed, p), the store's kept channels
    /// spared, as a back-translation rollout of that draw sees it.
    pub envdrop: Option<(u64, f64)>,
}

/// One draw of environmental dropout over `store`'s channels at rate `p`, its kept
/// channels spared (what a back-translation rollout of that draw is shown).
pub fn envdrop_draw(store: &FeatureStore, seed: u64, p: f64) -> Result<model::batch::EnvDropMask> {
    anyhow::ensure!((0.0..1.0).contains(&p), "--envdrop-p {p}: must be in [0, 1)");
    Ok(model::batch::EnvDropMask::new(seed, p, store.dim()).sparing(&store.kept_channels()))
}

/// The environment `remove` and `envdrop` make of `store`, if they make one: refused where
/// a name is not in the store's metadata. Kept channels, which no draw touches, can be
/// removed (how much the follower leans on the geometry is a question too).
pub fn fixed_environment(
    store: &FeatureStore,
    remove: &[String],
    envdrop: Option<(u64, f64)>,
) -> Result<Option<model::batch::EnvDropMask>> {
    let draw = envdrop
        .map(|(seed, p)| envdrop_draw(store, seed, p))
        .transpose()?;
    if remove.is_empty() {
        return Ok(draw);
    }
    let channels = store.channels().with_context(|| {
        format!(
            "--remove: {} names no channels (a store from `r2r features objects|captions|concat` does)",
            store.origin().display()
        )
    })?;
    let mut removed = Vec::new();
    for spec in remove {
        let found = channels
            .resolve(spec)
            .map_err(|e| anyhow::anyhow!("--remove {spec}: {e} in {}", store.origin().display()))?;
        removed.extend(found);
    }
    let removal = model::batch::EnvDropMask::removing(store.dim(), &removed);
    Ok(Some(match draw {
        Some(d) => d.then(&removal),
        None => removal,
    }))
}

/// Where a split's result file goes.
fn result_file(settings: &RunSettings, name: &str) -> PathBuf {
    match &settings.results {
        Some(p) if settings.splits.len() == 1 && p.extension().is_some_and(|e| e == "json") => p.clone(),
        Some(dir) => dir.join(format!("results_{name}.json")),
        None => settings.checkpoint.join(format!("results_{name}.json")),
    }
}

/// Writes a split's results and scores them (unless the score is known already).
fn write_and_score(
    settings: &RunSettings,
    world: &World,
    split: &Split,
    results: &[sim::metrics::ResultEntry],
    scored: Option<Summary>,
) -> Result<(Summary, PathBuf)> {
    let file = result_file(settings, &split.name);
    if let Some(parent) = file.parent() {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    sim::metrics::write_results(&file, results)?;
    let summary = match scored {
        Some(s) => s,
        None => sim::metrics::score_results(world, split, results, false, false)?.summary,
    };
    Ok((summary, file))
}

/// `evaluator run --endpoint`: every split through the service, written and scored as
/// the local run writes and scores them.
fn run_remote(settings: &RunSettings, endpoint: &str) -> Result<Vec<(String, Summary, PathBuf)>> {
    anyhow::ensure!(
        settings.beam.is_none() && settings.speaker.is_none(),
        "--beam and --speaker run locally: the Navigator serves greedy decoding"
    );
    let world = world_of(&settings.data_dir, &settings.splits)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let client = client::connect(endpoint, &settings.client_security).await?;
        let mut out = Vec::new();
        for name in &settings.splits {
            let split = Split::load(&settings.data_dir, name, &world)?;
            let results =
                client::navigate_split(&client, &world, &split, settings.max_steps, settings.concurrency)
                    .await?;
            let (summary, file) = write_and_score(settings, &world, &split, &results, None)?;
            out.push((name.clone(), summary, file));
        }
        Ok(out)
    })
}

/// Evaluates every split; returns (split, summary, result file) in order.
pub fn run(settings: &RunSettings) -> Result<Vec<(String, Summary, PathBuf)>> {
    if let Some(endpoint) = &settings.endpoint {
        anyhow::ensure!(
            settings.remove.is_empty() && settings.envdrop.is_none(),
            "--remove and --envdrop-seed change what a local follower sees: not with --endpoint"
        );
        return run_remote(settings, endpoint);
    }
    Evaluation::load(settings)?.evaluate(settings)
}

/// A follower loaded with its store, buildings and featurizer (and the beam's speaker), for
/// evaluations that differ only in what is removed from the views: `--remove-each` loads
/// once and evaluates once per channel.
#[derive(Debug)]
pub struct Evaluation {
    store: FeatureStore,
    agent: Agent,
    world: World,
    featurizer: Featurizer,
    rescorer: Option<(model::checkpoint::LoadedSpeaker, Featurizer)>,
    max_steps: u16,
}

impl Evaluation {
    /// Loads what `settings` names (checkpoint, store, the buildings of its splits); local
    /// evaluation only.
    pub fn load(settings: &RunSettings) -> Result<Evaluation> {
        anyhow::ensure!(settings.endpoint.is_none(), "a loaded evaluation runs locally");
        let store = FeatureStore::open(&store_path(settings.features.as_deref(), &settings.data_dir)?)?;
        // Names are checked before the checkpoint loads.
        fixed_environment(&store, &settings.remove, settings.envdrop)?;
        let agent = load_agent(&settings.checkpoint, store.dim(), settings.device)
            .with_context(|| format!("loading checkpoint {}", settings.checkpoint.display()))?;
        let world = world_of(&settings.data_dir, &settings.splits)?;
        let orientation = agent.manifest.follower.orientation as usize;
        let max_steps = settings
            .max_steps
            .unwrap_or_else(|| checkpoint_max_steps(&agent.manifest));
        anyhow::ensure!(max_steps >= 1, "--max-steps must be at least 1");
        let featurizer = Featurizer::new(&store, &world, orientation, settings.device)?;
        anyhow::ensure!(
            (0.0..=1.0).contains(&settings.speaker_weight),
            "--speaker-weight {}: must be in [0, 1]",
            settings.speaker_weight
        );
        anyhow::ensure!(
            settings.speaker.is_none() || settings.beam.is_some(),
            "--speaker rescores a beam: give --beam K too"
        );
        let rescorer = settings
            .speaker
            .as_deref()
            .map(|dir| load_rescorer(dir, &store, &world, settings.device, agent.vocab()))
            .transpose()?;
        Ok(Evaluation {
            store,
            agent,
            world,
            featurizer,
            rescorer,
            max_steps,
        })
    }

    /// The feature store the follower is shown.
    pub fn store(&self) -> &FeatureStore {
        &self.store
    }

    /// Evaluates every split of `settings` in the environment its `remove` and `envdrop`
    /// make (the loaded checkpoint, store and buildings stay those of [`Evaluation::load`]).
    pub fn evaluate(&mut self, settings: &RunSettings) -> Result<Vec<(String, Summary, PathBuf)>> {
        let environment = fixed_environment(&self.store, &settings.remove, settings.envdrop)?;
        self.featurizer.set_environment(environment);
        let mut out = Vec::new();
        for name in &settings.splits {
            let split = Split::load(&settings.data_dir, name, &self.world)?;
            let policy = actor::Policy {
                follower: &self.agent.follower,
                featurizer: &self.featurizer,
                vocab: self.agent.vocab(),
            };
            let env_config = sim::env::EnvConfig {
                max_steps: self.max_steps,
                ..Default::default()
            };
            let (results, scored) = match settings.beam {
                Some(k) => {
                    let r = self.rescorer.as_ref().map(|(loaded, featurizer)| beam::Rescorer {
                        speaker: &loaded.speaker,
                        featurizer,
                        weight: settings.speaker_weight,
                    });
                    let results = beam::evaluate(policy, &self.world, &split, settings.batch, k, r.as_ref());
                    (results, None)
                }
                None => {
                    let (results, report) =
                        actor::eval::evaluate(policy, &self.world, &split, settings.batch, env_config)?;
                    (results, Some(report.summary))
                }
            };
            let (summary, file) = write_and_score(settings, &self.world, &split, &results, scored)?;
            out.push((name.clone(), summary, file));
        }
        Ok(out)
    }
}

/// What `evaluator speak` does, as a value.
#[derive(Debug, Clone)]
pub struct SpeakSettings {
    pub checkpoint: PathBuf,
    pub data_dir: PathBuf,
    pub features: Option<PathBuf>,
    pub splits: Vec<String>,
    pub decoding: model::speaker::Decoding,
    /// Environmental dropout of the features the speaker is shown: (seed, p).
    pub envdrop: Option<(u64, f64)>,
    /// R2R-format file (one split) or folder (several); default: the checkpoint folder.
    pub out: Option<PathBuf>,
    pub device: Device,
    pub batch: usize,
}

/// What the speaker wrote for one split.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Spoken {
    pub bleu: f64,
    pub paths: usize,
    #[serde(skip)]
    pub file: PathBuf,
}

/// The scans that `splits` of `data_dir` use, loaded.
pub fn world_of(data_dir: &Path, splits: &[String]) -> Result<World> {
    let mut scans = Vec::new();
    for s in splits {
        scans.extend(Split::scans_in(&sim::world::split_path(data_dir, s))?);
    }
    scans.sort();
    scans.dedup();
    Ok(World::load_scans(data_dir, &scans)?)
}

/// The speaker checkpoint in `dir` that rescores a follower's beam searches (`--speaker`),
/// with its features; its vocabulary must be the follower's `vocab`.
pub fn load_rescorer(
    dir: &Path,
    store: &FeatureStore,
    world: &World,
    device: Device,
    vocab: &Vocab,
) -> Result<(model::checkpoint::LoadedSpeaker, Featurizer)> {
    let loaded = model::checkpoint::load_speaker(dir, store.dim() as i64, device, Some(vocab))
        .with_context(|| format!("--speaker {}", dir.display()))?;
    let featurizer = loaded.featurizer(store, world, device)?;
    Ok((loaded, featurizer))
}

/// Writes one instruction per path of every split with the speaker of
/// `settings.checkpoint`, into R2R-format files, and scores them with BLEU-4 against the
/// split's human instructions.
pub fn speak(settings: &SpeakSettings) -> Result<Vec<(String, Spoken)>> {
    let store = FeatureStore::open(&store_path(settings.features.as_deref(), &settings.data_dir)?)?;
    let loaded =
        model::checkpoint::load_speaker(&settings.checkpoint, store.dim() as i64, settings.device, None)
            .with_context(|| format!("loading speaker checkpoint {}", settings.checkpoint.display()))?;
    let world = world_of(&settings.data_dir, &settings.splits)?;
    let featurizer = loaded.featurizer(&store, &world, settings.device)?;
    let noise = match settings.envdrop {
        Some((seed, p)) => model::batch::FeatureNoise::Mask(envdrop_draw(&store, seed, p)?),
        None => model::batch::FeatureNoise::Clean,
    };
    let vocab = &loaded.manifest.vocab;
    let mut out = Vec::new();
    for name in &settings.splits {
        let split = Split::load(&settings.data_dir, name, &world)?;
        let routes: Vec<model::speaker::RouteWalk> = split.routes.iter().map(Into::into).collect();
        let written = actor::speak::write_instructions(
            &loaded.speaker,
            &featurizer,
            &world,
            &routes,
            &noise,
            settings.decoding,
            settings.batch,
        )?;
        let bleu = actor::speak::split_bleu(vocab, &split, &written);
        let file = match &settings.out {
            Some(p) if settings.splits.len() == 1 && p.extension().is_some_and(|e| e == "json") => p.clone(),
            Some(dir) => dir.join(format!("R2R_{name}_speaker.json")),
            None => settings.checkpoint.join(format!("R2R_{name}_speaker.json")),
        };
        let texts = written
            .iter()
            .map(|w| actor::speak::text(vocab, &w.tokens))
            .collect();
        sim::dataset::write_with_instructions(
            &sim::world::split_path(&settings.data_dir, name),
            &file,
            texts,
        )?;
        out.push((
            name.clone(),
            Spoken {
                bleu: bleu.bleu,
                paths: written.len(),
                file,
            },
        ));
    }
    Ok(out)
}
