//! `learner speaker`: trains the speaker (paper §3.3.3) with teacher forcing on a split's
//! human instructions. Adam 1e-4, encoder and decoder gradients each clipped to norm 40,
//! batches of 64 instructions. Evaluates loss, word accuracy and BLEU-4 (greedy decoding,
//! one instruction per path against all of its human ones) on the evaluation splits,
//! keeps `best/` (by BLEU on the selection split) and `last/`, writes `metrics.jsonl` and
//! `curve.png`, resumes bit-exactly and stops cleanly on SIGINT/SIGTERM.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use actor::{EpisodeStream, derive_seed};
use anyhow::{Context, Result, bail};
use model::adam::Adam;
use model::batch::{FeatureNoise, Featurizer, Noise, NoiseState, pad_tokens};
use model::checkpoint::{self, SpeakerManifest};
use model::speaker::{Decoding, RouteWalk, Speaker};
use model::vocab::Vocab;
use serde::{Deserialize, Serialize};
use sim::World;
use sim::dataset::{Episode, Split};
use sim::features::FeatureStore;
use tch::nn;

use crate::run::{Checkpoints, prepare_run_dir, progress_bar, read_metrics, resolve_data, rewrite_metrics};
use crate::{ORIENTATION, dataset_hash, iteration_seed};

/// Gradient norm limit of the encoder and of the decoder.
pub const SPEAKER_CLIP: f64 = 40.0;

/// `learner speaker` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct SpeakerOptions {
    /// Dataset folder (default: the built-in synthetic world, generated into OUT/world).
    #[arg(long, value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
    /// Feature store (default: the folder's own).
    #[arg(long, value_name = "FILE")]
    pub features: Option<PathBuf>,
    #[arg(long, default_value = "train")]
    pub train_split: String,
    #[arg(long, default_value_t = 2000)]
    pub iters: u64,
    /// Evaluate every N iterations, and after the last.
    #[arg(long, default_value_t = 200)]
    pub eval_every: u64,
    /// Evaluation splits, comma-separated [default: val_seen,val_unseen where present].
    #[arg(long, value_delimiter = ',')]
    pub eval_splits: Vec<String>,
    /// Split whose BLEU picks best/ [default: val_unseen where present, else the first].
    #[arg(long)]
    pub select_split: Option<String>,
    /// Run folder: best/, last/, metrics.jsonl, curve.png.
    #[arg(long, value_name = "DIR", default_value = "runs/speaker")]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 2)]
    pub threads: i32,
    /// Instructions per batch.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Minimum count of a training word to enter the vocabulary (as the follower's, so
    /// that both share one vocabulary).
    #[arg(long, default_value_t = 5)]
    pub min_count: usize,
    /// cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Sizes of a new speaker: paper (256-d words, 512-d LSTM), small (32, 64: tests and
    /// quick trials) or large (256, 1,024). --resume keeps the checkpoint's [default: paper].
    #[arg(long, value_enum)]
    pub model: Option<crate::settings::ModelSize>,
    /// Continue the run in --out from its last/ checkpoint.
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Overwrite an existing run in --out.
    #[arg(long)]
    pub force: bool,
}

/// What a speaker checkpoint records of its run, so `--resume` continues the same one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpeakerRun {
    pub data_dir: PathBuf,
    pub features: PathBuf,
    pub train_split: String,
    pub batch: usize,
    pub lr: f64,
    pub eval_every: u64,
    pub eval_splits: Vec<String>,
    pub select_split: Option<String>,
    pub seed: u64,
    pub min_count: usize,
}

/// A speaker's scores on one split.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SpeakerScores {
    /// Corpus BLEU-4 of greedy instructions, one per path.
    pub bleu: f64,
    /// Teacher-forced cross-entropy per word.
    pub loss: f64,
    /// Share of words the teacher-forced argmax gets right.
    pub word_accuracy: f64,
    pub paths: usize,
}

/// One line of the speaker's `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SpeakerRecord {
    pub iter: u64,
    #[serde(flatten)]
    pub splits: BTreeMap<String, SpeakerScores>,
}

/// The walks of episodes' routes.
fn walks(split: &Split, episodes: &[&Episode]) -> Vec<RouteWalk> {
    episodes
        .iter()
        .map(|e| RouteWalk::from(split.route_of(e)))
        .collect()
}

/// Teacher-forced loss, word accuracy and greedy BLEU of `speaker` on `split`.
pub fn evaluate(
    speaker: &Speaker,
    featurizer: &Featurizer,
    world: &World,
    vocab: &Vocab,
    split: &Split,
    batch: usize,
) -> Result<SpeakerScores> {
    let (mut loss, mut correct, mut words) = (0.0, 0i64, 0i64);
    let device = featurizer.device();
    let episodes: Vec<&Episode> = split.episodes.iter().collect();
    for chunk in episodes.chunks(batch) {
        let input = featurizer.route_input(world, &walks(split, chunk), &mut NoiseState::clean())?;
        let encoded: Vec<Vec<i64>> = chunk
            .iter()
            .map(|e| vocab.encode(&e.instruction).tokens)
            .collect();
        let (tokens, _) = pad_tokens(&encoded, device);
        let (l, c, n) = tch::no_grad(|| {
            let context = speaker.encode(&input, None);
            speaker.loss(&context, &tokens, None)
        });
        loss += l.double_value(&[]) * n as f64;
        correct += c;
        words += n;
    }
    let routes: Vec<RouteWalk> = split.routes.iter().map(RouteWalk::from).collect();
    let written = actor::speak::write_instructions(
        speaker,
        featurizer,
        world,
        &routes,
        &FeatureNoise::Clean,
        Decoding::Greedy,
        batch,
    )?;
    let bleu = actor::speak::split_bleu(vocab, split, &written);
    Ok(SpeakerScores {
        bleu: bleu.bleu,
        loss: loss / words.max(1) as f64,
        word_accuracy: correct as f64 / words.max(1) as f64,
        paths: split.routes.len(),
    })
}

/// The speaker's training input for `routes`, with its feature dropout (rate `p`, drawn
/// from `seed`) applied by the featurizer as it gathers the features: the same
/// independent per-value dropout the speaker would draw itself, without a mask, a copy
/// and a product the size of the routes' panoramas (150 MB for 64 R2R routes of 2048-d
/// features).
pub(crate) fn training_route_input(
    featurizer: &Featurizer,
    world: &World,
    routes: &[RouteWalk],
    p: f64,
    seed: u64,
) -> Result<model::speaker::RouteInput> {
    let mut noise = featurizer.noise(&FeatureNoise::Elementwise {
        seed: derive_seed(seed, 2),
        p,
    });
    Ok(featurizer.route_input(world, routes, &mut noise)?)
}

/// One teacher-forced iteration on the next `batch` instructions; returns the loss.
#[allow(clippy::too_many_arguments)]
fn iteration(
    speaker: &Speaker,
    optimizer: &mut Adam,
    featurizer: &Featurizer,
    world: &World,
    vocab: &Vocab,
    split: &Split,
    stream: &mut EpisodeStream,
    batch: usize,
    seed: u64,
) -> Result<f64> {
    let chosen: Vec<&Episode> = stream
        .next_batch(batch)
        .into_iter()
        .map(|i| &split.episodes[i])
        .collect();
    let dropout = speaker.config().feature_dropout;
    let input = training_route_input(featurizer, world, &walks(split, &chosen), dropout, seed)?;
    let encoded: Vec<Vec<i64>> = chosen
        .iter()
        .map(|e| vocab.encode(&e.instruction).tokens)
        .collect();
    let (tokens, _) = pad_tokens(&encoded, featurizer.device());
    let noise = Noise::new(derive_seed(seed, 1));
    let context = speaker.encode(&input, Some(&noise));
    let (loss, _, _) = speaker.loss(&context, &tokens, Some(&noise));
    optimizer.zero_grad();
    loss.backward();
    model::speaker::clip_gradients(optimizer, SPEAKER_CLIP);
    optimizer.step();
    Ok(loss.double_value(&[]))
}

/// Trains as `options` say until done or `stop` is raised; returns the last evaluation.
pub fn train(options: &SpeakerOptions, stop: &AtomicBool) -> Result<Option<SpeakerRecord>> {
    if options.batch == 0 || options.iters == 0 || options.eval_every == 0 {
        bail!("--batch, --iters and --eval-every must be at least 1");
    }
    if options.lr.is_nan() || options.lr <= 0.0 {
        bail!("--lr must be positive");
    }
    tch::set_num_threads(options.threads.max(1));
    let device = model::parse_device(&options.device).map_err(anyhow::Error::msg)?;
    let out = &options.out;
    prepare_run_dir(out, options.resume, options.force)?;
    let resumed = if options.resume {
        Some(
            checkpoint::read_speaker_manifest(&out.join("last"))
                .with_context(|| format!("--resume: no speaker run to continue in {}", out.display()))?,
        )
    } else {
        None
    };
    let run = speaker_run(options, resumed.as_ref())?;
    let data = SpeakerData::load(&run, resumed.as_ref())?;
    let config = crate::settings::ModelSize::sizes(
        options.model,
        resumed.as_ref().map(|m| m.speaker.clone()),
        options
            .model
            .unwrap_or_default()
            .speaker(data.vocab.len() as i64, data.store.dim() as i64),
        "speaker",
    )?;
    let mut vs = nn::VarStore::new(device);
    tch::manual_seed(run.seed as i64);
    let speaker = Speaker::new(&vs.root(), config.clone());
    let mut optimizer = Adam::new(vs.variables(), run.lr);
    let (start_iter, metrics) = match &resumed {
        Some(m) => resume(out, m, &mut vs, &mut optimizer, data.store.dim() as i64)?,
        None => (1, Vec::new()),
    };
    let featurizer = Featurizer::new(&data.store, &data.world, ORIENTATION, device)?;
    let mut stream = EpisodeStream::new(data.split.episodes.len(), derive_seed(run.seed, 0));
    for _ in 1..start_iter {
        stream.next_batch(run.batch);
    }
    let manifest_for = |iteration: u64| SpeakerManifest {
        format: 1,
        speaker: config.clone(),
        vocab: data.vocab.clone(),
        dataset_hash: data.hash.clone(),
        feature_store: run.features.display().to_string(),
        iteration,
        seed: run.seed,
        lr: run.lr,
        training: serde_json::to_value(&run).expect("serialisable"),
    };
    tracing::info!(
        instructions = data.split.episodes.len(),
        vocab = data.vocab.len(),
        feature_dim = data.store.dim(),
        "training the speaker on {}",
        run.data_dir.display()
    );
    let mut log = SpeakerLog::start(out, &run, metrics, options.iters, start_iter)?;
    let mut completed = start_iter - 1;
    for iter in start_iter..=options.iters {
        let seed = iteration_seed(run.seed, iter);
        let loss = iteration(
            &speaker,
            &mut optimizer,
            &featurizer,
            &data.world,
            &data.vocab,
            &data.split,
            &mut stream,
            run.batch,
            seed,
        )?;
        completed = iter;
        log.progress(iter, iter == start_iter, loss, options.iters);
        if iter % run.eval_every == 0 || iter == options.iters {
            let record = log.evaluate(&speaker, &featurizer, &data, iter)?;
            let score = log.select.as_ref().map(|sel| record.splits[sel].bleu);
            log.checkpoints.evaluated(score, iter, |dir| {
                checkpoint::save(dir, &vs, &optimizer.state(), &manifest_for(iter))
            })?;
        }
        if stop.load(Ordering::Relaxed) {
            log.bar
                .suspend(|| tracing::info!("stopping after iteration {iter} as asked"));
            break;
        }
    }
    log.bar.finish_and_clear();
    log.checkpoints
        .finished(|dir| checkpoint::save(dir, &vs, &optimizer.state(), &manifest_for(completed)))?;
    Ok(log.metrics.last().cloned())
}

/// The run's settings: the checkpoint's when resuming, else from the options.
fn speaker_run(options: &SpeakerOptions, resumed: Option<&SpeakerManifest>) -> Result<SpeakerRun> {
    if let Some(m) = resumed {
        return serde_json::from_value(m.training.clone())
            .context("--resume: the checkpoint lacks its run settings");
    }
    let (data_dir, features, eval_splits, select_split) = resolve_data(
        &options.out,
        options.data_dir.as_deref(),
        options.features.as_deref(),
        &options.eval_splits,
        options.select_split.as_deref(),
    )?;
    Ok(SpeakerRun {
        data_dir,
        features,
        train_split: options.train_split.clone(),
        batch: options.batch,
        lr: options.lr,
        eval_every: options.eval_every,
        eval_splits,
        select_split,
        seed: options.seed,
        min_count: options.min_count,
    })
}

/// What a speaker run reads: the world, its features, the training and evaluation
/// splits, the dataset's hash and the vocabulary (the checkpoint's when resuming).
struct SpeakerData {
    world: World,
    store: FeatureStore,
    split: Split,
    evals: Vec<Split>,
    hash: String,
    vocab: Vocab,
}

impl SpeakerData {
    fn load(run: &SpeakerRun, resumed: Option<&SpeakerManifest>) -> Result<SpeakerData> {
        let world = World::load(&run.data_dir)?;
        let store = FeatureStore::open(&run.features)?;
        let train_file = sim::world::split_path(&run.data_dir, &run.train_split);
        let split = Split::load(&run.data_dir, &run.train_split, &world)?;
        if split.episodes.is_empty() {
            bail!(
                "{}: no instructions to train the speaker on",
                train_file.display()
            );
        }
        let evals: Vec<Split> = run
            .eval_splits
            .iter()
            .map(|s| Split::load(&run.data_dir, s, &world))
            .collect::<Result<_, _>>()?;
        let hash = dataset_hash(&train_file, &store)?;
        let vocab = match resumed {
            Some(m) if m.dataset_hash != hash => bail!(
                "--resume: the training split or feature store changed since the checkpoint (dataset hash {} ≠ {hash})",
                m.dataset_hash
            ),
            Some(m) => m.vocab.clone(),
            None => Vocab::build(
                split.episodes.iter().map(|e| e.instruction.as_str()),
                run.min_count,
            ),
        };
        Ok(SpeakerData {
            world,
            store,
            split,
            evals,
            hash,
            vocab,
        })
    }
}

/// Weights and optimizer state from `out/last`, the next iteration and the evaluations
/// the checkpoint covers.
fn resume(
    out: &Path,
    m: &SpeakerManifest,
    vs: &mut nn::VarStore,
    optimizer: &mut Adam,
    dim: i64,
) -> Result<(u64, Vec<SpeakerRecord>)> {
    let last = out.join("last");
    checkpoint::load_speaker_weights(&last, vs, m, dim, None)?;
    optimizer
        .load_state(&checkpoint::load_optimizer(&last)?)
        .map_err(|reason| anyhow::anyhow!("{}: {reason}", last.display()))?;
    let start_iter = m.iteration + 1;
    let metrics = read_metrics::<SpeakerRecord>(&out.join("metrics.jsonl"))?
        .into_iter()
        .filter(|r| r.iter <= m.iteration)
        .collect();
    tracing::info!("resuming {} at iteration {start_iter}", out.display());
    Ok((start_iter, metrics))
}

/// What a speaker run writes as it goes: the progress, `metrics.jsonl`, `curve.png` and
/// the checkpoints.
struct SpeakerLog<'r> {
    out: &'r Path,
    select: Option<String>,
    metrics: Vec<SpeakerRecord>,
    metrics_file: std::fs::File,
    checkpoints: Checkpoints<'r>,
    bar: indicatif::ProgressBar,
    interactive: bool,
}

impl<'r> SpeakerLog<'r> {
    fn start(
        out: &'r Path,
        run: &SpeakerRun,
        metrics: Vec<SpeakerRecord>,
        iters: u64,
        start_iter: u64,
    ) -> Result<SpeakerLog<'r>> {
        let metrics_file = rewrite_metrics(&out.join("metrics.jsonl"), &metrics)?;
        let select = run.select_split.clone();
        let earlier = metrics
            .iter()
            .filter_map(|r| select.as_ref().and_then(|s| r.splits.get(s)).map(|m| m.bleu));
        let checkpoints = Checkpoints::new(out, select.is_some(), earlier);
        Ok(SpeakerLog {
            out,
            select,
            metrics,
            metrics_file,
            checkpoints,
            bar: progress_bar(iters, start_iter - 1),
            interactive: std::io::IsTerminal::is_terminal(&std::io::stderr()),
        })
    }

    fn progress(&self, iter: u64, first: bool, loss: f64, iters: u64) {
        let last_bleu = self
            .metrics
            .last()
            .and_then(|r| self.select.as_ref().and_then(|s| r.splits.get(s)))
            .map_or(String::from("-"), |m| format!("{:.3}", m.bleu));
        let message = format!("loss {loss:.3}  eval BLEU {last_bleu}");
        self.bar.set_position(iter);
        self.bar.set_message(message.clone());
        if !self.interactive && (iter % 50 == 0 || first) {
            eprintln!("iter {iter}/{iters}  {message}");
        }
    }

    /// Evaluates on every split, writes the metrics line and the curve.
    fn evaluate(
        &mut self,
        speaker: &Speaker,
        featurizer: &Featurizer,
        data: &SpeakerData,
        iter: u64,
    ) -> Result<SpeakerRecord> {
        let mut record = SpeakerRecord {
            iter,
            splits: BTreeMap::new(),
        };
        for s in &data.evals {
            let scores = evaluate(speaker, featurizer, &data.world, &data.vocab, s, 64)?;
            self.bar.suspend(|| tracing::info!(iter, split = %s.name, bleu = scores.bleu, loss = scores.loss, accuracy = scores.word_accuracy, "speaker evaluation"));
            record.splits.insert(s.name.clone(), scores);
        }
        writeln!(self.metrics_file, "{}", serde_json::to_string(&record)?)?;
        self.metrics_file.flush()?;
        self.metrics.push(record.clone());
        plot(&self.out.join("curve.png"), &self.metrics);
        Ok(record)
    }
}

/// `curve.png`: BLEU-4 (×100) per evaluation split.
fn plot(path: &Path, metrics: &[SpeakerRecord]) {
    let splits: Vec<String> = metrics
        .first()
        .map(|r| r.splits.keys().cloned().collect())
        .unwrap_or_default();
    let series: Vec<(String, Vec<(f64, f64)>)> = splits
        .into_iter()
        .map(|s| {
            let points = metrics
                .iter()
                .filter_map(|r| r.splits.get(&s).map(|m| (r.iter as f64, 100.0 * m.bleu)))
                .collect();
            (s, points)
        })
        .collect();
    if let Err(e) = crate::curve::plot_series(path, "speaker BLEU-4", "BLEU (×100)", &series) {
        tracing::warn!("curve.png not drawn: {e}");
    }
}
