//! A whole training run: its settings and data resolved, the follower and trainer set up
//! (fresh, resumed or, for back translation, initialised from a checkpoint), the loop of
//! iterations with evaluations, `metrics.jsonl`, `curve.png`, `best/` and `last/`, and a
//! clean stop on a signal or the time budget.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};
use model::batch::Featurizer;
use model::checkpoint::{self, Manifest};
use model::rmsprop::RmsProp;
use model::{Follower, FollowerConfig, Vocab};
use serde::Serialize;
use sim::World;
use sim::dataset::Split;
use sim::env::EnvConfig;
use sim::features::FeatureStore;
use tch::{Tensor, nn};

use crate::settings::{self, ModelSize, RunRecord, Settings};
use crate::trainer::{IterationReport, Mix, Trainer};
use crate::{EvalRecord, ORIENTATION, curve, dataset_hash, metrics, remote};

/// Nanoseconds since the epoch, for run ids.
fn started_nanos() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos())
}

/// `metrics.jsonl` rewritten with the evaluations a checkpoint covers (so a resumed run
/// counts nothing twice), open for the next ones.
pub(crate) fn rewrite_metrics<T: Serialize>(path: &Path, records: &[T]) -> Result<std::fs::File> {
    let mut file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    for r in records {
        writeln!(file, "{}", serde_json::to_string(r)?)?;
    }
    Ok(file)
}

/// A run's `best/` (written when the selection score improves, or at the end when there
/// is no selection split), `last/` (after every evaluation, so it always matches the
/// newest metrics line, and at the end) and, when kept, `ckpt/<iteration>/` (each
/// evaluated checkpoint, for forking the run from any evaluation later).
pub(crate) struct Checkpoints<'a> {
    out: &'a Path,
    selecting: bool,
    best: f64,
    keep: bool,
}

impl<'a> Checkpoints<'a> {
    /// With the selection scores of the evaluations a resumed run already has.
    pub(crate) fn new(out: &'a Path, selecting: bool, earlier: impl Iterator<Item = f64>) -> Checkpoints<'a> {
        Checkpoints {
            out,
            selecting,
            best: earlier.fold(f64::NEG_INFINITY, f64::max),
            keep: false,
        }
    }

    /// Also keeps each evaluated checkpoint as `ckpt/<iteration>/`.
    pub(crate) fn keeping(self, keep: bool) -> Checkpoints<'a> {
        Checkpoints { keep, ..self }
    }

    /// After the evaluation of iteration `iter` with selection score `score`; `save`
    /// writes a folder.
    pub(crate) fn evaluated(
        &mut self,
        score: Option<f64>,
        iter: u64,
        save: impl Fn(&Path) -> Result<(), checkpoint::CheckpointError>,
    ) -> Result<()> {
        if let Some(score) = score
            && score > self.best
        {
            self.best = score;
            save(&self.out.join("best"))?;
        }
        if self.keep {
            // `checkpoint::save` creates the folder and its parents.
            save(&self.out.join(KEPT).join(iter.to_string()))?;
        }
        Ok(save(&self.out.join("last"))?)
    }

    /// When the run stops.
    pub(crate) fn finished(
        &self,
        save: impl Fn(&Path) -> Result<(), checkpoint::CheckpointError>,
    ) -> Result<()> {
        save(&self.out.join("last"))?;
        if !self.selecting {
            save(&self.out.join("best"))?;
        }
        Ok(())
    }
}

/// The training progress bar, at `done` of `iters`.
pub(crate) fn progress_bar(iters: u64, done: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(iters);
    bar.set_position(done);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
        )
        .expect("valid template"),
    );
    bar
}

/// Makes `out` ready for a run: kept as it is to resume one, emptied of an old run only
/// with `force`.
pub(crate) fn prepare_run_dir(out: &Path, resume: bool, force: bool) -> Result<()> {
    let existing = out.join("metrics.jsonl").exists() || out.join("last").exists();
    if !resume {
        if existing && !force {
            bail!(
                "{}: a run is already there (use --resume to continue it or --force to overwrite it)",
                out.display()
            );
        }
        remove_run(out)?;
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))
}

/// The folder of `--keep-evaluated`'s checkpoints in a run, one `<iteration>/` each.
pub(crate) const KEPT: &str = "ckpt";

fn remove_run(out: &Path) -> Result<()> {
    for stale in ["metrics.jsonl", "curve.png", "last", "best", KEPT] {
        let p = out.join(stale);
        if p.is_dir() {
            std::fs::remove_dir_all(&p).with_context(|| format!("removing {}", p.display()))?;
        } else if p.exists() {
            std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    Ok(())
}

/// The lines of a `metrics.jsonl`, each naming its line when it does not parse.
pub(crate) fn read_metrics<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).with_context(|| format!("{}:{}: bad metrics line", path.display(), i + 1))
        })
        .collect()
}

/// A run's data: the dataset folder (default: the built-in synthetic world, generated
/// into `out/world`), its feature store, the evaluation splits (default: val_seen and
/// val_unseen where present) and the selection split (default: val_unseen, else the
/// first).
pub fn resolve_data(
    out: &Path,
    data_dir: Option<&Path>,
    features: Option<&Path>,
    eval_splits: &[String],
    select_split: Option<&str>,
) -> Result<(
    std::path::PathBuf,
    std::path::PathBuf,
    Vec<String>,
    Option<String>,
)> {
    let data_dir = match data_dir {
        Some(d) => d.to_owned(),
        None => {
            let d = out.join("world");
            if !d.join("R2R_train.json").is_file() {
                tracing::info!("generating the default synthetic world into {}", d.display());
                sim::synth::write_world(&sim::synth::SynthConfig::default(), &d)?;
            }
            d
        }
    };
    let features = sim::features::store_path(features, &data_dir)?;
    let eval_splits: Vec<String> = if eval_splits.is_empty() {
        ["val_seen", "val_unseen"]
            .iter()
            .filter(|s| sim::world::split_path(&data_dir, s).is_file())
            .map(|s| (*s).to_owned())
            .collect()
    } else {
        eval_splits.to_vec()
    };
    let select_split = select_split
        .map(str::to_owned)
        .or_else(|| eval_splits.iter().find(|s| *s == "val_unseen").cloned())
        .or_else(|| eval_splits.first().cloned());
    if let Some(s) = &select_split
        && !eval_splits.contains(s)
    {
        bail!("--select-split {s} is not among the evaluation splits {eval_splits:?}");
    }
    Ok((data_dir, features, eval_splits, select_split))
}

/// The progress bar (or, without a terminal, a line every 50 iterations) and the rates
/// the metrics exporter serves.
struct Progress {
    bar: indicatif::ProgressBar,
    interactive: bool,
    started: Instant,
    iters: u64,
    episodes: usize,
    episode_steps: usize,
}

impl Progress {
    fn new(iters: u64, done: u64) -> Progress {
        Progress {
            bar: progress_bar(iters, done),
            interactive: std::io::IsTerminal::is_terminal(&std::io::stderr()),
            started: Instant::now(),
            iters,
            episodes: 0,
            episode_steps: 0,
        }
    }

    /// Iteration `iter` is done (`first`: the first of this invocation); `eval_sr`: the
    /// selection split's success rate at the last evaluation.
    fn iteration(
        &mut self,
        iter: u64,
        first: bool,
        report: &IterationReport,
        eval_sr: Option<f64>,
        exported: &metrics::LearnerMetrics,
    ) {
        self.episodes += report.episodes;
        self.episode_steps += report.episode_steps;
        let seconds = self.started.elapsed().as_secs_f64();
        exported.iterations.inc();
        exported
            .episode_steps_per_second
            .set(self.episode_steps as f64 / seconds);
        let rate = self.episodes as f64 / seconds;
        let eval_sr = eval_sr.map_or(String::from("-"), |sr| format!("{:.1}%", 100.0 * sr));
        // IL-only runs have no sampled rollout to report.
        let sampled = if report.sampled_sr.is_nan() {
            String::new()
        } else {
            format!("  sampled SR {:.1}%", 100.0 * report.sampled_sr)
        };
        let message = format!(
            "loss {:.3}{sampled}  eval SR {eval_sr}  {rate:.0} ep/s",
            report.loss
        );
        self.bar.set_position(iter);
        self.bar.set_message(message.clone());
        if !self.interactive && (iter % 50 == 0 || first) {
            eprintln!("iter {iter}/{}  {message}", self.iters);
        }
    }
}

/// What a run reads before it trains: the world, its features, the splits, the
/// vocabulary and the follower's configuration (a checkpoint's, when there is one).
struct Inputs {
    world: World,
    store: FeatureStore,
    train_split: Split,
    evals: Vec<Split>,
    hash: String,
    vocab: Vocab,
    config: FollowerConfig,
}

fn load_inputs(
    record: &RunRecord,
    explicit: &settings::Options,
    resumed: Option<&Manifest>,
    init: Option<&Manifest>,
) -> Result<Inputs> {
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
    let vocab = match (resumed, init) {
        (None, Some(m)) => m.vocab.clone(),
        (Some(m), _) => {
            if m.dataset_hash != hash {
                bail!(
                    "--resume: the training split or feature store changed since the checkpoint (dataset hash {} ≠ {hash})",
                    m.dataset_hash
                );
            }
            m.vocab.clone()
        }
        (None, None) => Vocab::build(
            train_split.episodes.iter().map(|e| e.instruction.as_str()),
            record.min_count,
        ),
    };
    let saved = resumed.or(init).map(|m| m.follower.clone());
    let mut new = explicit
        .model
        .unwrap_or_default()
        .follower(vocab.len() as i64, store.dim() as i64);
    // --model names sizes: a checkpoint's dropout rates are not part of the comparison.
    if let Some(saved) = &saved {
        (new.feature_dropout, new.dropout) = (saved.feature_dropout, saved.dropout);
    }
    let mut config = ModelSize::sizes(explicit.model, saved, new, "follower")?;
    settings::set_dropouts(
        &mut config,
        explicit.feature_dropout,
        explicit.dropout,
        resumed.is_some(),
    )?;
    if let Some(groups) = &explicit.ground {
        if resumed.is_some() || init.is_some() {
            bail!(
                "--ground {}: a checkpoint's follower keeps its own grounding; --ground builds a new follower",
                groups.join(",")
            );
        }
        let channels = store.channels().with_context(|| {
            format!(
                "--ground: {} has no channel metadata (a store made by `r2r features objects|captions|concat`)",
                record.features.display()
            )
        })?;
        let (grounding, grounded, total) = model::Grounding::of_channels(channels, groups, &vocab)
            .map_err(|e| anyhow!("{}: {e}", record.features.display()))?;
        tracing::info!(
            "--ground {}: {grounded} of {total} channels name vocabulary words ({} channel-word pairs)",
            groups.join(","),
            grounding.tokens.len()
        );
        config.grounding = Some(grounding);
    }
    if let Some(size) = explicit.view_projection {
        if resumed.is_some() || init.is_some() {
            bail!(
                "--view-projection {size}: a checkpoint's follower keeps its own projection; --view-projection builds a new follower"
            );
        }
        let projection = model::ViewProjection::of_channels(store.channels(), store.dim() as i64, size)
            .map_err(|e| anyhow!("{}: {e}", record.features.display()))?;
        tracing::info!(
            "--view-projection {size}: channels {}..{} projected to {size}, the {} before them kept",
            projection.from,
            store.dim(),
            projection.from
        );
        config.projection = Some(projection);
    }
    Ok(Inputs {
        world,
        store,
        train_split,
        evals,
        hash,
        vocab,
        config,
    })
}

/// Trains as `settings` say until done or `stop` is raised; returns the last evaluation.
pub fn train(settings: &Settings, stop: &Arc<AtomicBool>) -> Result<Option<EvalRecord>> {
    tch::set_num_threads(settings.threads);
    let out = &settings.out;
    prepare_run_dir(out, settings.resume, settings.force)?;
    let resumed: Option<Manifest> = if settings.resume {
        let manifest = checkpoint::read_manifest(&out.join("last"))
            .with_context(|| format!("--resume: no run to continue in {}", out.display()))?;
        Some(manifest)
    } else {
        None
    };
    let mut record = run_record(settings, resumed.as_ref())?;
    // Back translation fine-tunes a follower: its weights, vocabulary and optimizer state.
    let init: Option<Manifest> = match (&record.back_translation, &resumed) {
        (Some(bt), None) => Some(
            checkpoint::read_manifest(&bt.init).with_context(|| format!("--init {}", bt.init.display()))?,
        ),
        _ => None,
    };
    // ... and, unless --lr says otherwise, its learning rate, as a resumed run keeps its own.
    if let (Some(m), None) = (&init, settings.explicit.lr) {
        match serde_json::from_value::<RunRecord>(m.training.clone()) {
            Ok(trained) => record.inherit_rate(&trained, m.iteration, settings.explicit.lr_decay.is_some()),
            Err(_) => record.lr = m.lr,
        }
        tracing::info!(
            "--init at iteration {}: back translation's iteration 1 trains at {:e} ({:?})",
            m.iteration,
            record.lr_at(1),
            record.lr_decay
        );
    }
    let inputs = load_inputs(&record, &settings.explicit, resumed.as_ref(), init.as_ref())?;
    let mut vs = nn::VarStore::new(settings.device);
    tch::manual_seed(record.seed as i64);
    let follower = Follower::new(&vs.root(), inputs.config.clone());
    let mut optimizer = RmsProp::new(vs.variables(), record.lr);
    let (start_iter, metrics) = restore(
        out,
        init.as_ref(),
        resumed.as_ref(),
        &record,
        &mut vs,
        &mut optimizer,
        inputs.store.dim() as i64,
    )?;
    let parts = RunParts {
        settings,
        record: &record,
        config: &inputs.config,
        env_config: record.env_config(),
        world: &inputs.world,
        store: &inputs.store,
    };
    let mut trainer = build_trainer(
        &parts,
        &inputs.vocab,
        inputs.train_split.episodes.len(),
        follower,
        &vs,
    )?;
    trainer.skip(start_iter - 1, record.batch);
    if let Some(remote) = trainer.remote_mut() {
        remote.stop_on(Arc::clone(stop));
    }
    tracing::info!(
        episodes = inputs.train_split.episodes.len(),
        vocab = inputs.vocab.len(),
        feature_dim = inputs.store.dim(),
        mode = ?record.mode,
        "training on {}",
        record.data_dir.display()
    );
    let mut session = Session::start(&parts, &inputs, metrics, start_iter)?;
    let completed = session.run(&mut trainer, &mut optimizer, &vs, start_iter, stop)?;
    session.progress.bar.finish_and_clear();
    if let Some(r) = trainer.remote() {
        r.log_summary();
    }
    let manifest = session.manifest(completed);
    session
        .checkpoints
        .finished(|dir| checkpoint::save(dir, &vs, &optimizer.state(), &manifest))?;
    // Evaluations after the checkpointed iteration are dropped from metrics on resume.
    Ok(session.last_eval)
}

/// The trainer of a run: its features, actors (in process or, with `--actors`/`--listen`,
/// in actor processes) and back translation.
fn build_trainer<'a>(
    run: &RunParts<'a>,
    vocab: &'a Vocab,
    episodes: usize,
    follower: Follower,
    vs: &nn::VarStore,
) -> Result<Trainer<'a>> {
    let (settings, record) = (run.settings, run.record);
    let featurizer = Featurizer::new(run.store, run.world, ORIENTATION, settings.device)?;
    let mut trainer = Trainer::new(
        run.world,
        featurizer,
        follower,
        vocab,
        run.env_config,
        record.mode,
        episodes,
        record.seed,
    );
    if let Some(bt) = &record.back_translation {
        trainer = with_back_translation(trainer, bt, record, run.world, run.store, vocab, settings.device)?;
    }
    if let Some(d) = &settings.distributed {
        trainer.use_remote(start_remote(d, run, vs)?);
    }
    Ok(trainer)
}

/// A run under way: what it writes (metrics, checkpoints, progress, the exporter) and
/// what it knows of its evaluations.
struct Session<'r> {
    settings: &'r Settings,
    record: &'r RunRecord,
    inputs: &'r Inputs,
    metrics: Vec<EvalRecord>,
    metrics_file: std::fs::File,
    checkpoints: Checkpoints<'r>,
    progress: Progress,
    exported: Arc<metrics::LearnerMetrics>,
    last_eval: Option<EvalRecord>,
}

impl<'r> Session<'r> {
    fn start(
        run: &RunParts<'r>,
        inputs: &'r Inputs,
        metrics: Vec<EvalRecord>,
        start_iter: u64,
    ) -> Result<Session<'r>> {
        let (settings, record) = (run.settings, run.record);
        let out = &settings.out;
        let metrics_file = rewrite_metrics(&out.join("metrics.jsonl"), &metrics)?;
        let select = record.select_split.as_ref();
        let earlier = metrics
            .iter()
            .filter_map(|r| select.and_then(|s| r.splits.get(s)).map(|m| m.sr));
        let checkpoints = Checkpoints::new(out, select.is_some(), earlier).keeping(settings.keep_evaluated);
        let exported = Arc::new(metrics::LearnerMetrics::default());
        if let Some(addr) = settings.metrics_addr {
            exported.serve(addr)?;
        }
        Ok(Session {
            settings,
            record,
            inputs,
            last_eval: metrics.last().cloned(),
            metrics,
            metrics_file,
            checkpoints,
            progress: Progress::new(settings.iters, start_iter - 1),
            exported,
        })
    }

    /// The checkpoint manifest of iteration `iteration`.
    fn manifest(&self, iteration: u64) -> Manifest {
        let record = self.record;
        Manifest {
            format: 1,
            follower: self.inputs.config.clone(),
            vocab: self.inputs.vocab.clone(),
            dataset_hash: self.inputs.hash.clone(),
            feature_store: record.features.display().to_string(),
            iteration,
            seed: record.seed,
            mode: format!("{:?}", record.mode).to_lowercase(),
            lr: record.lr,
            training: serde_json::to_value(record).expect("serialisable"),
            averaged: Vec::new(),
        }
    }

    /// The selection split's success rate in the last evaluation.
    fn last_sr(&self) -> Option<f64> {
        let select = self.record.select_split.as_ref()?;
        self.last_eval.as_ref()?.splits.get(select).map(|m| m.sr)
    }

    /// Iterations from `start_iter` until the run's end, a stop or its time budget;
    /// returns the last one completed.
    fn run(
        &mut self,
        trainer: &mut Trainer<'_>,
        optimizer: &mut RmsProp,
        vs: &nn::VarStore,
        start_iter: u64,
        stop: &AtomicBool,
    ) -> Result<u64> {
        let record = self.record;
        let mix = Mix {
            mode: record.mode,
            batch: record.batch,
            lambda: record.lambda,
            aug_lambda: record.back_translation.as_ref().map_or(0.0, |b| b.aug_lambda),
        };
        let mut backward = 0.0;
        let mut completed = start_iter - 1;
        for iter in start_iter..=self.settings.iters {
            let lr = record.lr_at(iter);
            if lr != optimizer.lr {
                if iter != start_iter {
                    self.log(&format!("iteration {iter}: learning rate {lr:e}"));
                }
                optimizer.lr = lr;
            }
            let split = &self.inputs.train_split;
            let report = match trainer.iteration(optimizer, split, mix, iter, record.seed, &mut backward) {
                Ok(report) => report,
                Err(e) if e.is::<remote::Interrupted>() => {
                    // Nothing of this iteration was applied: `last/` is the one before.
                    self.log(&format!(
                        "stopping during iteration {iter} as asked: {e}; keeping iteration {completed}"
                    ));
                    break;
                }
                Err(e) => return Err(e),
            };
            completed = iter;
            let last_sr = self.last_sr();
            self.progress
                .iteration(iter, iter == start_iter, &report, last_sr, &self.exported);
            if let Some(r) = trainer.remote_mut() {
                r.export(&self.exported);
            }
            let out_of_time = self
                .settings
                .minutes
                .is_some_and(|m| self.progress.started.elapsed().as_secs_f64() >= 60.0 * m);
            self.save(trainer, optimizer, vs, iter, out_of_time)?;
            if stop.load(Ordering::Relaxed) {
                self.log(&format!("stopping after iteration {iter} as asked"));
                break;
            }
            if out_of_time {
                self.log(&format!(
                    "stopping after iteration {iter}: the --minutes budget is spent"
                ));
                break;
            }
        }
        Ok(completed)
    }

    fn log(&self, message: &str) {
        self.progress.bar.suspend(|| tracing::info!("{message}"));
    }

    /// After iteration `iter`: an evaluation (every `--eval-every`, at the end, or when
    /// time is up) with its metrics line, curve and checkpoints, else `last/` every
    /// `--save-every`.
    fn save(
        &mut self,
        trainer: &mut Trainer<'_>,
        optimizer: &RmsProp,
        vs: &nn::VarStore,
        iter: u64,
        out_of_time: bool,
    ) -> Result<()> {
        let (settings, out) = (self.settings, &self.settings.out);
        if iter % self.record.eval_every == 0 || iter == settings.iters || out_of_time {
            let inputs = self.inputs;
            let evaluation = evaluate(
                trainer,
                &inputs.world,
                &inputs.evals,
                self.record.env_config(),
                iter,
                &self.progress.bar,
            )?;
            writeln!(self.metrics_file, "{}", serde_json::to_string(&evaluation)?)?;
            self.metrics_file.flush()?;
            self.metrics.push(evaluation.clone());
            if let Err(e) = curve::plot(&out.join("curve.png"), &self.metrics) {
                tracing::warn!("curve.png not drawn: {e}");
            }
            let score = self
                .record
                .select_split
                .as_ref()
                .map(|sel| evaluation.splits[sel].sr);
            let manifest = self.manifest(iter);
            self.checkpoints.evaluated(score, iter, |dir| {
                checkpoint::save(dir, vs, &optimizer.state(), &manifest)
            })?;
            self.last_eval = Some(evaluation);
        } else if iter % settings.save_every == 0 {
            checkpoint::save(&out.join("last"), vs, &optimizer.state(), &self.manifest(iter))?;
        }
        Ok(())
    }
}

/// The run's settings: from the flags, or from the checkpoint being continued (whose
/// settings a contradicting flag may not change).
fn run_record(settings: &Settings, resumed: Option<&Manifest>) -> Result<RunRecord> {
    let out = &settings.out;
    Ok(match resumed {
        Some(m) => {
            let mut record: RunRecord = serde_json::from_value(m.training.clone())
                .context("--resume: the checkpoint lacks its run settings")?;
            record
                .check_resume(&settings.explicit)
                .with_context(|| format!("continuing {}", out.display()))?;
            if let Some(seed) = settings.explicit.seed
                && seed != record.seed
            {
                tracing::info!(
                    "continuing {} with --seed {seed} (the run had {}): iterations after {} draw from the new seed",
                    out.display(),
                    record.seed,
                    m.iteration
                );
                record.seed = seed;
            }
            // A schedule given with --resume forks the run too: the iterations after the
            // checkpoint train at the new schedule's rates (counted from iteration 1). The
            // run's own factor and period given again change nothing (a back-translation run
            // keeps the iterations of its follower's schedule it continues).
            let same = |a: Option<settings::LrDecay>, b: Option<settings::LrDecay>| {
                a.map(|d| (d.factor, d.every)) == b.map(|d| (d.factor, d.every))
            };
            if settings.explicit.lr_decay.is_some() && !same(settings.lr_decay, record.lr_decay) {
                let had = std::mem::replace(&mut record.lr_decay, settings.lr_decay);
                tracing::info!(
                    "continuing {} with the learning-rate schedule {:?} (the run had {had:?}): iteration {} trains at {:e}",
                    out.display(),
                    record.lr_decay,
                    m.iteration + 1,
                    record.lr_at(m.iteration + 1)
                );
            }
            record
        }
        None => {
            let (data_dir, features, eval_splits, select_split) = resolve_data(
                out,
                settings.data_dir.as_deref(),
                settings.features.as_deref(),
                &settings.eval_splits,
                settings.select_split.as_deref(),
            )?;
            RunRecord {
                data_dir,
                features,
                train_split: settings.train_split.clone(),
                mode: settings.mode,
                batch: settings.batch,
                lambda: settings.lambda,
                lr: settings.lr,
                lr_decay: settings.lr_decay,
                eval_every: settings.eval_every,
                eval_splits,
                select_split,
                seed: settings.seed,
                min_count: settings.min_count,
                max_steps: settings.max_steps,
                reward: settings.reward,
                back_translation: settings.back_translation.clone(),
            }
        }
    })
}

/// The weights and optimizer state a run starts from — those of `--init` for back
/// translation, of `last/` on resume — and, on resume, the next iteration and the
/// evaluations the checkpoint covers. A fresh run starts at iteration 1 with none.
fn restore(
    out: &Path,
    init: Option<&Manifest>,
    resumed: Option<&Manifest>,
    record: &RunRecord,
    vs: &mut nn::VarStore,
    optimizer: &mut RmsProp,
    feature_dim: i64,
) -> Result<(u64, Vec<EvalRecord>)> {
    let mut metrics: Vec<EvalRecord> = Vec::new();
    let mut start_iter = 1;
    if let (Some(m), Some(bt)) = (init, &record.back_translation) {
        checkpoint::load_weights(&bt.init, vs, m, feature_dim)?;
        // The released code continues the optimizer it loads with the weights.
        match checkpoint::load_optimizer(&bt.init)
            .map_err(anyhow::Error::from)
            .and_then(|state| {
                optimizer
                    .load_state(&state)
                    .map_err(|reason| anyhow::anyhow!("{}: {reason}", bt.init.display()))
            }) {
            Ok(()) => {}
            Err(e) => tracing::warn!("--init: starting RMSprop afresh: {e:#}"),
        }
        tracing::info!(
            "fine-tuning {} (iteration {}) with back translation",
            bt.init.display(),
            m.iteration
        );
    }
    if let Some(m) = resumed {
        let last = out.join("last");
        checkpoint::load_weights(&last, vs, m, feature_dim)?;
        optimizer
            .load_state(&checkpoint::load_optimizer(&last)?)
            .map_err(|reason| anyhow::anyhow!("{}: {reason}", last.display()))?;
        start_iter = m.iteration + 1;
        metrics = read_metrics::<EvalRecord>(&out.join("metrics.jsonl"))?
            .into_iter()
            .filter(|r| r.iter <= m.iteration)
            .collect();
        tracing::info!("resuming {} at iteration {start_iter}", out.display());
    }
    Ok((start_iter, metrics))
}

/// Adds back translation to `trainer`: the speaker of `bt` (sharing the follower's
/// vocabulary) and the augmentation routes (a split of the folder by name, or any
/// R2R-format file by path).
fn with_back_translation<'a>(
    trainer: Trainer<'a>,
    bt: &settings::BackTranslationRecord,
    record: &RunRecord,
    world: &'a World,
    store: &FeatureStore,
    vocab: &Vocab,
    device: tch::Device,
) -> Result<Trainer<'a>> {
    let speaker = checkpoint::load_speaker(&bt.speaker, store.dim() as i64, device, Some(vocab))
        .with_context(|| format!("--speaker {}", bt.speaker.display()))?;
    let aug_file = sim::world::split_or_file(&record.data_dir, &bt.aug_split);
    let aug = Split::load_file(&aug_file, &bt.aug_split, world)?;
    if aug.routes.is_empty() {
        bail!("{}: no augmentation routes", aug_file.display());
    }
    tracing::info!(routes = aug.routes.len(), envdrop = ?bt.envdrop, p = bt.envdrop_p, "back translation on {}", bt.aug_split);
    Ok(trainer.with_back_translation(
        world,
        (speaker.speaker, speaker.vs),
        aug.routes,
        bt.envdrop.kind(),
        bt.envdrop_p,
        record.env_config(),
        record.seed,
    ))
}

/// What the learner's helpers read of a run being set up.
struct RunParts<'r> {
    settings: &'r Settings,
    record: &'r RunRecord,
    config: &'r FollowerConfig,
    env_config: EnvConfig,
    world: &'r World,
    store: &'r FeatureStore,
}

/// Actor processes for the run: the intake served, local actors started, and for back
/// translation the speaker service they ask (the one named, else one started here).
fn start_remote(d: &settings::Distributed, run: &RunParts<'_>, vs: &nn::VarStore) -> Result<remote::Remote> {
    let RunParts {
        settings,
        record,
        config,
        env_config,
        world,
        store,
    } = run;
    let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    variables.sort_by(|a, b| a.0.cmp(&b.0));
    // Back translation with actor processes: they ask a speaker service for the
    // instructions (the one named, else one this learner starts).
    let mut speaker_process = None;
    let speaker = match &record.back_translation {
        Some(bt) if d.actors > 0 || d.listen_given => {
            let endpoint = match &d.speaker_endpoint {
                Some(url) => url.clone(),
                None => {
                    let (process, url) = remote::start_speaker(
                        &bt.speaker,
                        &record.data_dir,
                        &record.features,
                        settings.threads.max(1) as usize,
                        record.batch.max(64),
                    )?;
                    speaker_process = Some(process);
                    url
                }
            };
            let iteration = checkpoint::read_speaker_manifest(&bt.speaker)?.iteration;
            Some(transport::speaker::SpeakerUse {
                endpoint,
                version: serving::model_version(&bt.speaker, iteration)?,
            })
        }
        _ => None,
    };
    let actor_config = transport::worker::ActorConfig {
        follower: (*config).clone(),
        orientation: ORIENTATION,
        max_steps: env_config.max_steps,
        reward: env_config.reward,
        success_radius: env_config.success_radius,
        speaker: speaker.clone(),
    };
    let info = transport::RunInfo {
        run: format!("{:x}-{:x}", std::process::id(), started_nanos()),
        dataset_hash: transport::fingerprint::world_hash(world),
        feature_hash: transport::fingerprint::store_hash(store),
        config_json: serde_json::to_string(&actor_config)?,
    };
    let mut remote = remote::Remote::start(d, info, variables, &record.data_dir, &record.features)?;
    if speaker.is_some() {
        remote.speak_through(speaker_process.unwrap_or_default());
    }
    Ok(remote)
}

/// Evaluates the current policy on every split (greedy), logging each.
fn evaluate(
    trainer: &mut Trainer<'_>,
    world: &World,
    evals: &[Split],
    env_config: EnvConfig,
    iter: u64,
    bar: &indicatif::ProgressBar,
) -> Result<EvalRecord> {
    let vtrace = trainer.take_vtrace();
    let mut evaluation = EvalRecord {
        iter,
        vtrace,
        splits: BTreeMap::new(),
    };
    for split in evals {
        let (_, r) = actor::eval::evaluate(trainer.policy(), world, split, 64, env_config)?;
        let s = r.summary;
        evaluation.splits.insert(split.name.clone(), s);
        bar.suspend(
            || tracing::info!(iter, split = %split.name, sr = s.sr, spl = s.spl, ne = s.ne, "evaluation"),
        );
    }
    Ok(evaluation)
}
