//! The learner: trains the paper's follower with imitation (IL), A2C (RL) or their
//! mixture L = L_RL + λ·L_IL (§3.2), each of the IL and RL rollouts on its own batch, on
//! in-process rollouts whose forward pass is the loss's forward pass. Evaluates on the
//! validation splits, keeps `best/` (by success on the selection split) and `last/`
//! checkpoints, and writes `metrics.jsonl`.
//!
//! Depends on `sim` and `model`; must not depend on gRPC or shared memory (transports
//! arrive with the distributed actor–learner).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use model::batch::{Featurizer, encode_instructions};
use model::checkpoint::{self, Manifest};
use model::losses::{a2c_loss, discounted_returns, il_loss};
use model::rmsprop::RmsProp;
use model::rollout::{Feedback, RolloutOutput, rollout};
use model::{Follower, FollowerConfig, Vocab};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::Serialize;
use sim::dataset::{Episode, Split};
use sim::env::{EnvConfig, EpisodeStart};
use sim::features::{FeatureStore, PanoramaGather, default_store_path};
use sim::{BatchEnv, World};
use tch::{Device, Tensor, nn};

pub const GAMMA: f32 = 0.9;
pub const ORIENTATION: usize = 128;
pub const GRAD_CLIP: f64 = 40.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    Il,
    Rl,
    Ilrl,
}

/// Validated training settings.
#[derive(Debug, Clone)]
pub struct Settings {
    pub data_dir: Option<PathBuf>,
    pub features: Option<PathBuf>,
    pub train_split: String,
    pub mode: Mode,
    pub iters: u64,
    pub batch: usize,
    pub lambda: f64,
    pub lr: f64,
    pub eval_every: u64,
    pub eval_splits: Vec<String>,
    pub select_split: Option<String>,
    pub device: Device,
    pub out: PathBuf,
    pub force: bool,
    pub seed: u64,
    pub threads: i32,
    pub min_count: usize,
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize)]
pub struct EvalRecord {
    pub iter: u64,
    #[serde(flatten)]
    pub splits: std::collections::BTreeMap<String, SplitMetrics>,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct SplitMetrics {
    pub nl: f64,
    pub ne: f64,
    pub sr: f64,
    pub osr: f64,
    pub spl: f64,
    pub ndtw: f64,
}

/// Seed of iteration `iter` of a run: every random draw of that iteration comes from it.
pub fn iteration_seed(run_seed: u64, iter: u64) -> u64 {
    xxhash_rust::xxh3::xxh3_64(&[run_seed.to_le_bytes(), iter.to_le_bytes()].concat())
}

/// An endless, seeded stream of training episodes: a fresh permutation per epoch.
struct EpisodeStream {
    order: Vec<usize>,
    position: usize,
    epoch: u64,
    seed: u64,
}

impl EpisodeStream {
    fn new(len: usize, seed: u64) -> EpisodeStream {
        let mut s = EpisodeStream {
            order: (0..len).collect(),
            position: 0,
            epoch: 0,
            seed,
        };
        s.shuffle();
        s
    }
    fn shuffle(&mut self) {
        let mut rng =
            rand_chacha::ChaCha8Rng::seed_from_u64(iteration_seed(self.seed, u64::MAX - self.epoch));
        self.order.sort_unstable();
        self.order.shuffle(&mut rng);
    }
    fn next_batch(&mut self, n: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(n);
        while out.len() < n {
            if self.position == self.order.len() {
                self.epoch += 1;
                self.position = 0;
                self.shuffle();
            }
            out.push(self.order[self.position]);
            self.position += 1;
        }
        out
    }
}

fn dataset_hash(train_file: &Path, store: &FeatureStore) -> Result<String> {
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

struct Trainer<'a> {
    world: &'a World,
    store: &'a FeatureStore,
    featurizer: Featurizer,
    follower: Follower,
    vocab: &'a Vocab,
    device: Device,
}

impl Trainer<'_> {
    fn rollout(&mut self, episodes: &[&Episode], feedback: Feedback) -> RolloutOutput {
        let starts: Vec<EpisodeStart> = episodes.iter().map(|e| EpisodeStart::from(*e)).collect();
        let (tokens, lengths) = encode_instructions(
            self.vocab,
            episodes.iter().map(|e| e.instruction.as_str()),
            self.device,
        );
        let mut env = BatchEnv::new(self.world, EnvConfig::default());
        rollout(
            &self.follower,
            &mut env,
            &starts,
            &tokens,
            &lengths,
            &mut self.featurizer,
            self.store,
            feedback,
            true,
        )
    }

    fn il(&mut self, episodes: &[&Episode]) -> Tensor {
        let out = self.rollout(episodes, Feedback::Teacher);
        il_loss(
            &RolloutOutput::stack(&out.teacher_log_probs),
            &out.valid_tensor(self.device),
            episodes.len() as i64,
        )
    }

    /// A2C loss and the batch's success rate under sampling.
    fn rl(&mut self, episodes: &[&Episode]) -> (Tensor, f64) {
        let out = self.rollout(episodes, Feedback::Sample);
        let returns = discounted_returns(&out.rewards, &out.bootstrap, GAMMA);
        let t = returns.len() as i64;
        let b = episodes.len() as i64;
        let returns = Tensor::from_slice(&returns.concat())
            .view([t, b])
            .to_device(self.device);
        let loss = a2c_loss(
            &RolloutOutput::stack(&out.log_probs),
            &RolloutOutput::stack(&out.values),
            &RolloutOutput::stack(&out.entropies),
            &returns,
            &out.valid_tensor(self.device),
        );
        // A positive final reward means the stop was within the success radius.
        let successes = (0..episodes.len())
            .filter(|&i| {
                out.rewards
                    .iter()
                    .rev()
                    .find(|r| r[i] != 0.0)
                    .is_some_and(|r| r[i] >= 2.0)
            })
            .count();
        (loss, successes as f64 / episodes.len() as f64)
    }
}

/// Trains as `settings` say; returns the last evaluation.
pub fn train(settings: &Settings) -> Result<Option<EvalRecord>> {
    tch::set_num_threads(settings.threads);
    let out = &settings.out;
    if out.join("metrics.jsonl").exists() || out.join("last").exists() {
        if !settings.force {
            bail!(
                "{}: a run is already there (use --force to overwrite it)",
                out.display()
            );
        }
        for stale in ["metrics.jsonl", "last", "best"] {
            let p = out.join(stale);
            if p.is_dir() {
                std::fs::remove_dir_all(&p)?;
            } else if p.exists() {
                std::fs::remove_file(&p)?;
            }
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let data_dir = match &settings.data_dir {
        Some(d) => d.clone(),
        None => {
            let d = out.join("world");
            if !d.join("R2R_train.json").is_file() {
                tracing::info!("generating the default synthetic world into {}", d.display());
                sim::synth::write_world(&sim::synth::SynthConfig::default(), &d)?;
            }
            d
        }
    };
    let world = World::load(&data_dir)?;
    let store_path = match &settings.features {
        Some(f) => f.clone(),
        None => default_store_path(&data_dir).with_context(|| {
            format!(
                "{}: no feature store in features/ (make one with `r2r features geometry`) and no --features",
                data_dir.display()
            )
        })?,
    };
    let store = FeatureStore::open(&store_path)?;
    let train_file = sim::world::split_path(&data_dir, &settings.train_split);
    let train_split = Split::load(&data_dir, &settings.train_split, &world)?;
    if train_split.episodes.is_empty() {
        bail!("{}: no episodes to train on", train_file.display());
    }
    let eval_splits: Vec<String> = if settings.eval_splits.is_empty() {
        ["val_seen", "val_unseen"]
            .iter()
            .filter(|s| sim::world::split_path(&data_dir, s).is_file())
            .map(|s| (*s).to_owned())
            .collect()
    } else {
        settings.eval_splits.clone()
    };
    let evals: Vec<Split> = eval_splits
        .iter()
        .map(|s| Split::load(&data_dir, s, &world))
        .collect::<Result<_, _>>()?;
    let select = settings
        .select_split
        .clone()
        .or_else(|| eval_splits.iter().find(|s| *s == "val_unseen").cloned())
        .or_else(|| eval_splits.first().cloned());
    if let Some(s) = &select
        && !eval_splits.contains(s)
    {
        bail!("--select-split {s} is not among the evaluation splits {eval_splits:?}");
    }
    let vocab = Vocab::build(
        train_split.episodes.iter().map(|e| e.instruction.as_str()),
        settings.min_count,
    );
    let config = FollowerConfig::paper(vocab.len() as i64, store.dim() as i64);
    let vs = nn::VarStore::new(settings.device);
    tch::manual_seed(settings.seed as i64);
    let follower = Follower::new(&vs.root(), config.clone());
    let mut optimizer = RmsProp::new(vs.variables(), settings.lr);
    let featurizer = Featurizer::new(PanoramaGather::new(&store, &world, ORIENTATION)?, ORIENTATION);
    let mut trainer = Trainer {
        world: &world,
        store: &store,
        featurizer,
        follower,
        vocab: &vocab,
        device: settings.device,
    };
    let manifest_for = |iteration: u64| Manifest {
        format: 1,
        follower: config.clone(),
        vocab: vocab.clone(),
        dataset_hash: String::new(),
        feature_store: store_path.display().to_string(),
        iteration,
        seed: settings.seed,
        mode: format!("{:?}", settings.mode).to_lowercase(),
        lr: settings.lr,
    };
    let hash = dataset_hash(&train_file, &store)?;
    let mut stream = EpisodeStream::new(train_split.episodes.len(), settings.seed);
    let mut metrics_file = std::fs::File::create(out.join("metrics.jsonl"))?;
    let mut best_sr = f64::NEG_INFINITY;
    let mut last_eval = None;
    let started = Instant::now();
    let mut episodes_done = 0usize;
    tracing::info!(
        episodes = train_split.episodes.len(),
        vocab = vocab.len(),
        feature_dim = store.dim(),
        mode = ?settings.mode,
        "training on {}",
        data_dir.display()
    );
    for iter in 1..=settings.iters {
        tch::manual_seed(iteration_seed(settings.seed, iter) as i64);
        let mut loss = Tensor::zeros([], (tch::Kind::Float, settings.device));
        let mut sampled_sr = f64::NAN;
        if matches!(settings.mode, Mode::Il | Mode::Ilrl) {
            let batch: Vec<&Episode> = stream
                .next_batch(settings.batch)
                .into_iter()
                .map(|i| &train_split.episodes[i])
                .collect();
            let weight = if settings.mode == Mode::Ilrl {
                settings.lambda
            } else {
                1.0
            };
            loss = loss + trainer.il(&batch) * weight;
            episodes_done += batch.len();
        }
        if matches!(settings.mode, Mode::Rl | Mode::Ilrl) {
            let batch: Vec<&Episode> = stream
                .next_batch(settings.batch)
                .into_iter()
                .map(|i| &train_split.episodes[i])
                .collect();
            let (rl, sr) = trainer.rl(&batch);
            loss = loss + rl;
            sampled_sr = sr;
            episodes_done += batch.len();
        }
        optimizer.zero_grad();
        loss.backward();
        optimizer.clip_grad_norm(GRAD_CLIP);
        optimizer.step();
        if iter % 10 == 0 || iter == 1 {
            let rate = episodes_done as f64 / started.elapsed().as_secs_f64();
            eprintln!(
                "iter {iter:>6}/{}  loss {:>8.4}  sampled SR {:>5.1}%  {rate:>6.1} episodes/s",
                settings.iters,
                loss.double_value(&[]),
                100.0 * sampled_sr
            );
        }
        if iter % settings.eval_every.max(1) == 0 || iter == settings.iters {
            let mut record = EvalRecord {
                iter,
                splits: Default::default(),
            };
            for split in &evals {
                let (_, report) = model::eval::evaluate(
                    &trainer.follower,
                    &vocab,
                    &world,
                    &store,
                    &mut trainer.featurizer,
                    split,
                    64,
                    settings.device,
                )?;
                let s = report.summary;
                record.splits.insert(
                    split.name.clone(),
                    SplitMetrics {
                        nl: s.nl,
                        ne: s.ne,
                        sr: s.sr,
                        osr: s.osr,
                        spl: s.spl,
                        ndtw: s.ndtw,
                    },
                );
                tracing::info!(iter, split = %split.name, sr = s.sr, spl = s.spl, ne = s.ne, "evaluation");
            }
            writeln!(metrics_file, "{}", serde_json::to_string(&record)?)?;
            metrics_file.flush()?;
            let manifest = Manifest {
                dataset_hash: hash.clone(),
                ..manifest_for(iter)
            };
            if let Some(sel) = &select {
                let sr = record.splits[sel].sr;
                if sr > best_sr {
                    best_sr = sr;
                    checkpoint::save(&out.join("best"), &vs, &optimizer.state(), &manifest)?;
                }
            }
            last_eval = Some(record);
        }
    }
    let manifest = Manifest {
        dataset_hash: hash,
        ..manifest_for(settings.iters)
    };
    checkpoint::save(&out.join("last"), &vs, &optimizer.state(), &manifest)?;
    if select.is_none() {
        checkpoint::save(&out.join("best"), &vs, &optimizer.state(), &manifest)?;
    }
    Ok(last_eval)
}
