//! The learner: trains the paper's follower with imitation (IL), A2C (RL) or their
//! mixture L = L_RL + λ·L_IL (§3.2), the IL and RL rollouts each on its own batch, on
//! in-process rollouts whose forward pass is the loss's forward pass. Evaluates on the
//! validation splits, keeps `best/` (by success on the selection split) and `last/`
//! checkpoints, writes `metrics.jsonl` and `curve.png`, resumes bit-exactly, and stops
//! cleanly on SIGINT/SIGTERM after finishing the iteration and writing `last/`.
//!
//! Depends on `sim` and `model`; must not depend on gRPC or shared memory (transports
//! arrive with the distributed actor–learner).

pub mod bench;
pub mod curve;
pub mod settings;

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use model::batch::{Featurizer, encode_instructions};
use model::checkpoint::{self, Manifest};
use model::losses::{a2c_loss, discounted_returns, il_loss};
use model::rmsprop::RmsProp;
use model::rollout::{Feedback, RolloutOutput, RolloutTimings, rollout_timed};
use model::{Follower, FollowerConfig, Vocab};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use sim::dataset::{Episode, Split};
use sim::env::{EnvConfig, EpisodeStart};
use sim::features::{FeatureStore, default_store_path};
use sim::{BatchEnv, World};
use tch::{Device, Tensor, nn};

pub use settings::{Mode, Options, RunRecord, Settings};

pub const GAMMA: f32 = 0.9;
pub const ORIENTATION: usize = 128;
pub const GRAD_CLIP: f64 = 40.0;

/// One line of `metrics.jsonl`: the iteration and, per split, the official metrics
/// (`nl, ne, sr, osr, spl, ndtw`, with `episodes` and `sdtw`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalRecord {
    pub iter: u64,
    #[serde(flatten)]
    pub splits: BTreeMap<String, sim::metrics::Summary>,
}

/// Seed of iteration `iter` of a run: every random draw of that iteration comes from it.
pub fn iteration_seed(run_seed: u64, iter: u64) -> u64 {
    xxhash_rust::xxh3::xxh3_64(&[run_seed.to_le_bytes(), iter.to_le_bytes()].concat())
}

/// An endless, seeded stream of training episodes: a fresh permutation per epoch. Its
/// position after n batches depends only on (seed, batch size, n), so a resumed run
/// replays it.
#[derive(Debug)]
pub struct EpisodeStream {
    order: Vec<usize>,
    position: usize,
    epoch: u64,
    seed: u64,
}

impl EpisodeStream {
    pub fn new(len: usize, seed: u64) -> EpisodeStream {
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
    pub fn next_batch(&mut self, n: usize) -> Vec<usize> {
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

/// The follower with what its rollouts need.
#[derive(Debug)]
pub struct Trainer<'a> {
    pub world: &'a World,
    pub featurizer: Featurizer,
    pub follower: Follower,
    pub vocab: &'a Vocab,
    pub device: Device,
    pub env_config: EnvConfig,
    pub timings: RolloutTimings,
}

/// What one iteration trains on: which losses, batch size per rollout, λ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mix {
    pub mode: Mode,
    pub batch: usize,
    pub lambda: f64,
}

/// What one training iteration did.
#[derive(Debug, Clone, Copy)]
pub struct IterationReport {
    pub loss: f64,
    /// Success rate of the sampled (RL) rollout; NaN without one.
    pub sampled_sr: f64,
    pub episodes: usize,
}

impl Trainer<'_> {
    fn rollout(&mut self, episodes: &[&Episode], feedback: Feedback) -> RolloutOutput {
        let clock = Instant::now();
        let starts: Vec<EpisodeStart> = episodes.iter().map(|e| EpisodeStart::from(*e)).collect();
        let (tokens, lengths) = encode_instructions(
            self.vocab,
            episodes.iter().map(|e| e.instruction.as_str()),
            self.device,
        );
        self.timings.featurize += clock.elapsed().as_secs_f64();
        let mut env = BatchEnv::new(self.world, self.env_config);
        rollout_timed(
            &self.follower,
            &mut env,
            &starts,
            &tokens,
            &lengths,
            &self.featurizer,
            feedback,
            true,
            &mut self.timings,
        )
    }

    /// L_IL on a batch (teacher forcing).
    pub fn il(&mut self, episodes: &[&Episode]) -> Tensor {
        let out = self.rollout(episodes, Feedback::Teacher);
        il_loss(
            &RolloutOutput::stack(&out.teacher_log_probs),
            &out.valid_tensor(self.device),
            episodes.len() as i64,
        )
    }

    /// L_RL (A2C on sampled actions) on a batch, and the batch's success rate.
    pub fn rl(&mut self, episodes: &[&Episode]) -> (Tensor, f64) {
        let out = self.rollout(episodes, Feedback::Sample);
        let returns = discounted_returns(&out.rewards, &out.bootstrap, GAMMA);
        let (t, b) = (returns.len() as i64, episodes.len() as i64);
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
        let successes = out.success.iter().filter(|&&s| s).count();
        (loss, successes as f64 / episodes.len() as f64)
    }

    /// One iteration: rollouts (whose forward pass is the loss's), backward, clip, step.
    pub fn iteration(
        &mut self,
        optimizer: &mut RmsProp,
        stream: &mut EpisodeStream,
        split: &Split,
        mix: Mix,
        backward_seconds: &mut f64,
    ) -> IterationReport {
        let Mix { mode, batch, lambda } = mix;
        let mut loss = Tensor::zeros([], (tch::Kind::Float, self.device));
        let mut sampled_sr = f64::NAN;
        let mut episodes = 0;
        if matches!(mode, Mode::Il | Mode::Ilrl) {
            let b: Vec<&Episode> = stream
                .next_batch(batch)
                .into_iter()
                .map(|i| &split.episodes[i])
                .collect();
            let weight = if mode == Mode::Ilrl { lambda } else { 1.0 };
            loss += self.il(&b) * weight;
            episodes += b.len();
        }
        if matches!(mode, Mode::Rl | Mode::Ilrl) {
            let b: Vec<&Episode> = stream
                .next_batch(batch)
                .into_iter()
                .map(|i| &split.episodes[i])
                .collect();
            let (rl, sr) = self.rl(&b);
            loss += rl;
            sampled_sr = sr;
            episodes += b.len();
        }
        let clock = Instant::now();
        optimizer.zero_grad();
        loss.backward();
        optimizer.clip_grad_norm(GRAD_CLIP);
        optimizer.step();
        *backward_seconds += clock.elapsed().as_secs_f64();
        IterationReport {
            loss: loss.double_value(&[]),
            sampled_sr,
            episodes,
        }
    }
}

fn remove_run(out: &Path) -> Result<()> {
    for stale in ["metrics.jsonl", "curve.png", "last", "best"] {
        let p = out.join(stale);
        if p.is_dir() {
            std::fs::remove_dir_all(&p).with_context(|| format!("removing {}", p.display()))?;
        } else if p.exists() {
            std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    Ok(())
}

fn read_metrics(path: &Path) -> Result<Vec<EvalRecord>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).with_context(|| format!("{}:{}: bad metrics line", path.display(), i + 1))
        })
        .collect()
}

/// Installs SIGINT/SIGTERM handlers that raise the returned flag.
pub fn stop_flag() -> Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, Arc::clone(&flag)).context("installing the signal handler")?;
    }
    Ok(flag)
}

/// Trains as `settings` say until done or `stop` is raised; returns the last evaluation.
pub fn train(settings: &Settings, stop: &AtomicBool) -> Result<Option<EvalRecord>> {
    tch::set_num_threads(settings.threads);
    let out = &settings.out;
    let existing = out.join("metrics.jsonl").exists() || out.join("last").exists();
    let resumed: Option<Manifest> = if settings.resume {
        let manifest = checkpoint::read_manifest(&out.join("last"))
            .with_context(|| format!("--resume: no run to continue in {}", out.display()))?;
        Some(manifest)
    } else {
        if existing && !settings.force {
            bail!(
                "{}: a run is already there (use --resume to continue it or --force to overwrite it)",
                out.display()
            );
        }
        remove_run(out)?;
        None
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;

    // The run's settings: from the flags, or from the checkpoint being continued.
    let record: RunRecord = match &resumed {
        Some(m) => serde_json::from_value(m.training.clone())
            .context("--resume: the checkpoint lacks its run settings")?,
        None => {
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
            let features = match &settings.features {
                Some(f) => f.clone(),
                None => default_store_path(&data_dir).with_context(|| {
                    format!("{}: no feature store in features/ (make one with `r2r features geometry`) and no --features", data_dir.display())
                })?,
            };
            let eval_splits: Vec<String> = if settings.eval_splits.is_empty() {
                ["val_seen", "val_unseen"]
                    .iter()
                    .filter(|s| sim::world::split_path(&data_dir, s).is_file())
                    .map(|s| (*s).to_owned())
                    .collect()
            } else {
                settings.eval_splits.clone()
            };
            let select_split = settings
                .select_split
                .clone()
                .or_else(|| eval_splits.iter().find(|s| *s == "val_unseen").cloned())
                .or_else(|| eval_splits.first().cloned());
            if let Some(s) = &select_split
                && !eval_splits.contains(s)
            {
                bail!("--select-split {s} is not among the evaluation splits {eval_splits:?}");
            }
            RunRecord {
                data_dir,
                features,
                train_split: settings.train_split.clone(),
                mode: settings.mode,
                batch: settings.batch,
                lambda: settings.lambda,
                lr: settings.lr,
                eval_every: settings.eval_every,
                eval_splits,
                select_split,
                seed: settings.seed,
                min_count: settings.min_count,
                max_steps: settings.max_steps,
            }
        }
    };

    let world = World::load(&record.data_dir)?;
    let store = FeatureStore::open(&record.features)?;
    let train_file = sim::world::split_path(&record.data_dir, &record.train_split);
    let train_split = Split::load(&record.data_dir, &record.train_split, &world)?;
    if train_split.episodes.is_empty() {
        bail!("{}: no episodes to train on", train_file.display());
    }
    let evals: Vec<Split> = record
        .eval_splits
        .iter()
        .map(|s| Split::load(&record.data_dir, s, &world))
        .collect::<Result<_, _>>()?;
    let hash = dataset_hash(&train_file, &store)?;
    let vocab = match &resumed {
        Some(m) => {
            if m.dataset_hash != hash {
                bail!(
                    "--resume: the training split or feature store changed since the checkpoint (dataset hash {} ≠ {hash})",
                    m.dataset_hash
                );
            }
            m.vocab.clone()
        }
        None => Vocab::build(
            train_split.episodes.iter().map(|e| e.instruction.as_str()),
            record.min_count,
        ),
    };
    let config = FollowerConfig::paper(vocab.len() as i64, store.dim() as i64);
    let mut vs = nn::VarStore::new(settings.device);
    tch::manual_seed(record.seed as i64);
    let follower = Follower::new(&vs.root(), config.clone());
    let mut optimizer = RmsProp::new(vs.variables(), record.lr);
    let mut stream = EpisodeStream::new(train_split.episodes.len(), record.seed);
    let per_iteration = if record.mode == Mode::Ilrl { 2 } else { 1 };
    let mut metrics: Vec<EvalRecord> = Vec::new();
    let mut start_iter = 1;
    if let Some(m) = &resumed {
        let last = out.join("last");
        checkpoint::load_weights(&last, &mut vs, m, store.dim() as i64)?;
        optimizer
            .load_state(&checkpoint::load_optimizer(&last)?)
            .map_err(|reason| anyhow::anyhow!("{}: {reason}", last.display()))?;
        for _ in 0..m.iteration * per_iteration {
            stream.next_batch(record.batch);
        }
        start_iter = m.iteration + 1;
        metrics = read_metrics(&out.join("metrics.jsonl"))?
            .into_iter()
            .filter(|r| r.iter <= m.iteration)
            .collect();
        tracing::info!("resuming {} at iteration {start_iter}", out.display());
    }
    let featurizer = Featurizer::new(&store, &world, ORIENTATION, settings.device)?;
    let env_config = EnvConfig {
        max_steps: record.max_steps,
        ..Default::default()
    };
    let mut trainer = Trainer {
        world: &world,
        featurizer,
        follower,
        vocab: &vocab,
        device: settings.device,
        env_config,
        timings: RolloutTimings::default(),
    };
    let manifest_for = |iteration: u64| Manifest {
        format: 1,
        follower: config.clone(),
        vocab: vocab.clone(),
        dataset_hash: hash.clone(),
        feature_store: record.features.display().to_string(),
        iteration,
        seed: record.seed,
        mode: format!("{:?}", record.mode).to_lowercase(),
        lr: record.lr,
        training: serde_json::to_value(&record).expect("serialisable"),
    };
    // metrics.jsonl is rewritten from what the checkpoint covers, so nothing is counted twice.
    let mut metrics_file = std::fs::File::create(out.join("metrics.jsonl"))?;
    for r in &metrics {
        writeln!(metrics_file, "{}", serde_json::to_string(r)?)?;
    }
    let select = record.select_split.clone();
    let mut best_sr = select
        .as_ref()
        .map(|s| {
            metrics
                .iter()
                .filter_map(|r| r.splits.get(s).map(|m| m.sr))
                .fold(f64::NEG_INFINITY, f64::max)
        })
        .unwrap_or(f64::NEG_INFINITY);
    tracing::info!(
        episodes = train_split.episodes.len(),
        vocab = vocab.len(),
        feature_dim = store.dim(),
        mode = ?record.mode,
        "training on {}",
        record.data_dir.display()
    );
    let bar = indicatif::ProgressBar::new(settings.iters);
    bar.set_position(start_iter - 1);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
        )
        .expect("valid template"),
    );
    let interactive = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mix = Mix {
        mode: record.mode,
        batch: record.batch,
        lambda: record.lambda,
    };
    let started = Instant::now();
    let mut episodes_done = 0usize;
    let mut backward = 0.0;
    let mut last_eval = metrics.last().cloned();
    let mut completed = start_iter - 1;
    for iter in start_iter..=settings.iters {
        tch::manual_seed(iteration_seed(record.seed, iter) as i64);
        let report = trainer.iteration(&mut optimizer, &mut stream, &train_split, mix, &mut backward);
        completed = iter;
        episodes_done += report.episodes;
        let rate = episodes_done as f64 / started.elapsed().as_secs_f64();
        let last_sr = last_eval
            .as_ref()
            .and_then(|r| select.as_ref().and_then(|s| r.splits.get(s)))
            .map_or(String::from("-"), |m| format!("{:.1}%", 100.0 * m.sr));
        // IL-only runs have no sampled rollout to report.
        let sampled = if report.sampled_sr.is_nan() {
            String::new()
        } else {
            format!("  sampled SR {:.1}%", 100.0 * report.sampled_sr)
        };
        let message = format!(
            "loss {:.3}{sampled}  eval SR {last_sr}  {rate:.0} ep/s",
            report.loss
        );
        bar.set_position(iter);
        bar.set_message(message.clone());
        if !interactive && (iter % 50 == 0 || iter == start_iter) {
            eprintln!("iter {iter}/{}  {message}", settings.iters);
        }
        if iter % record.eval_every == 0 || iter == settings.iters {
            let mut evaluation = EvalRecord {
                iter,
                splits: BTreeMap::new(),
            };
            for split in &evals {
                let (_, r) = model::eval::evaluate(
                    &trainer.follower,
                    &vocab,
                    &world,
                    &trainer.featurizer,
                    split,
                    64,
                    settings.device,
                )?;
                let s = r.summary;
                evaluation.splits.insert(split.name.clone(), s);
                bar.suspend(|| tracing::info!(iter, split = %split.name, sr = s.sr, spl = s.spl, ne = s.ne, "evaluation"));
            }
            writeln!(metrics_file, "{}", serde_json::to_string(&evaluation)?)?;
            metrics_file.flush()?;
            metrics.push(evaluation.clone());
            if let Err(e) = curve::plot(&out.join("curve.png"), &metrics) {
                tracing::warn!("curve.png not drawn: {e}");
            }
            if let Some(sel) = &select {
                let sr = evaluation.splits[sel].sr;
                if sr > best_sr {
                    best_sr = sr;
                    checkpoint::save(&out.join("best"), &vs, &optimizer.state(), &manifest_for(iter))?;
                }
            }
            // last/ always matches the newest metrics line, so a resume never repeats one.
            checkpoint::save(&out.join("last"), &vs, &optimizer.state(), &manifest_for(iter))?;
            last_eval = Some(evaluation);
        }
        if stop.load(Ordering::Relaxed) {
            bar.suspend(|| tracing::info!("stopping after iteration {iter} as asked"));
            break;
        }
    }
    bar.finish_and_clear();
    checkpoint::save(
        &out.join("last"),
        &vs,
        &optimizer.state(),
        &manifest_for(completed),
    )?;
    if select.is_none() {
        checkpoint::save(
            &out.join("best"),
            &vs,
            &optimizer.state(),
            &manifest_for(completed),
        )?;
    }
    // Evaluations after the checkpointed iteration are dropped from metrics on resume.
    Ok(last_eval)
}
