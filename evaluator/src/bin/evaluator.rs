//! `evaluator`: flags → settings → `evaluator::run` (navigation) or `evaluator::speak`
//! (instructions from a speaker).

use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "evaluator",
    version,
    about = "Evaluate follower checkpoints on R2R splits; write instructions with a speaker"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Greedy navigation on one or more splits: metrics table (or JSON) and result files.
    Run(RunArgs),
    /// Write instructions for a split's paths with a speaker checkpoint; BLEU-4 per split.
    Speak(SpeakArgs),
    /// Serve the follower as vln.v1.Navigator (gRPC), with continuous batching.
    Serve(ServeArgs),
    /// Load an `evaluator serve`: qps and latency percentiles at a concurrency.
    Load(LoadArgs),
    /// The model's time per decoder step at each batch size and a split's mean steps:
    /// the bound on what `evaluator serve` can answer (run it on an idle machine).
    Bench(BenchArgs),
    /// Exit 0 when a service's grpc.health.v1.Health reports SERVING (container probes).
    Health(serving::security::HealthArgs),
}

#[derive(Debug, Args)]
struct BenchArgs {
    /// Follower checkpoint folder.
    #[arg(long, value_name = "DIR")]
    checkpoint: PathBuf,
    #[arg(long, value_name = "DIR")]
    data_dir: PathBuf,
    /// Feature store (default: the folder's own).
    #[arg(long, value_name = "FILE")]
    features: Option<PathBuf>,
    #[arg(long)]
    split: String,
    /// Batch sizes, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,64")]
    batch: Vec<usize>,
    /// Timed repetitions per batch size (the median is reported, every one listed).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    #[arg(long, default_value = "cpu")]
    device: String,
    #[arg(long, default_value_t = 2)]
    threads: i32,
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
struct ServeArgs {
    /// Follower checkpoint folder (e.g. runs/latest/best).
    #[arg(long, value_name = "DIR")]
    checkpoint: PathBuf,
    #[arg(long, value_name = "DIR")]
    data_dir: PathBuf,
    /// Address to serve on (loopback unless another is given; port 0 picks one).
    #[arg(long, default_value = "127.0.0.1:50051")]
    listen: std::net::SocketAddr,
    #[command(flatten)]
    service: serving::ServiceArgs,
    /// Largest max_steps a request may ask for.
    #[arg(long, default_value_t = 100)]
    max_steps_cap: u16,
    /// Test hook: each beam search first waits this many milliseconds.
    #[arg(long, hide = true, value_name = "MS")]
    test_search_pause_ms: Option<u64>,
    /// Speaker checkpoint that rescores beam-search requests.
    #[arg(long, value_name = "DIR")]
    speaker: Option<PathBuf>,
    /// Weight of the speaker's score in beam-search requests [default: 0.5 with --speaker].
    #[arg(long)]
    speaker_weight: Option<f64>,
}

/// What both subcommands read and how they run.
#[derive(Debug, Args)]
struct Common {
    /// Checkpoint folder (e.g. runs/latest/best, runs/speaker/best); `run --endpoint`
    /// needs none (results then go to the current folder unless --results says).
    #[arg(long, value_name = "DIR")]
    checkpoint: Option<PathBuf>,
    #[arg(long, value_name = "DIR")]
    data_dir: PathBuf,
    /// Feature store (default: the folder's own).
    #[arg(long, value_name = "FILE")]
    features: Option<PathBuf>,
    /// Splits (repeatable).
    #[arg(long = "split", required = true)]
    splits: Vec<String>,
    #[arg(long)]
    json: bool,
    #[arg(long, default_value = "cpu")]
    device: String,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    #[arg(long, default_value_t = 2)]
    threads: i32,
}

#[derive(Debug, Args)]
struct RunArgs {
    #[command(flatten)]
    common: Common,
    /// Result file (one split) or folder (default: the checkpoint folder).
    #[arg(long, value_name = "PATH")]
    results: Option<PathBuf>,
    /// Step limit per episode [default: the checkpoint's training run's].
    #[arg(long)]
    max_steps: Option<u16>,
    /// Navigate through a `evaluator serve` at this URL (e.g. http://127.0.0.1:50051)
    /// instead of loading the checkpoint here.
    #[arg(long, value_name = "URL")]
    endpoint: Option<String>,
    /// Requests in flight at once with --endpoint.
    #[arg(long, default_value_t = 64)]
    concurrency: usize,
    #[command(flatten)]
    client_security: serving::security::ClientSecurityArgs,
    /// Beam search (state-factored, as Speaker-Follower): K finished routes per
    /// instruction, the best by --speaker-weight; the result file holds every viewpoint
    /// the search visited.
    #[arg(long, value_name = "K")]
    beam: Option<usize>,
    /// Speaker checkpoint that rescores the beam's routes.
    #[arg(long, value_name = "DIR")]
    speaker: Option<PathBuf>,
    /// w in w · log P_S(instruction | route) + (1 − w) · log P_F(route | instruction),
    /// both averaged per word and per step [default: 0.5 with --speaker, else 0].
    #[arg(long)]
    speaker_weight: Option<f64>,
    /// Show the follower every view without these channels: a group of the store's
    /// metadata (objects, captions) or one named channel (objects:chair); repeatable.
    #[arg(long, value_name = "CHANNELS")]
    remove: Vec<String>,
    /// Evaluate as given, then once more with each channel of this group removed in turn
    /// (--remove's channels removed throughout): each split's SR and SPL and their change;
    /// the result files go to <results or checkpoint>/remove-each/<channel>/.
    #[arg(long, value_name = "GROUP")]
    remove_each: Option<String>,
    /// Navigate in the environment environmental dropout draws with this seed (the
    /// store's kept channels spared), as back translation's follower sees it.
    #[arg(long)]
    envdrop_seed: Option<u64>,
    /// Environmental dropout rate with --envdrop-seed.
    #[arg(long, default_value_t = 0.4)]
    envdrop_p: f64,
}

#[derive(Debug, Args)]
struct LoadArgs {
    /// The `evaluator serve` to load, e.g. http://127.0.0.1:50051.
    #[arg(long, value_name = "URL")]
    endpoint: String,
    #[arg(long, value_name = "DIR")]
    data_dir: PathBuf,
    /// Split whose episodes are sent (cycled).
    #[arg(long)]
    split: String,
    /// Clients sending at once, each its next request when its last is answered.
    #[arg(long, default_value_t = 64)]
    concurrency: usize,
    /// Requests in all [default: 4 × --concurrency, at least 64].
    #[arg(long)]
    requests: Option<usize>,
    #[command(flatten)]
    client_security: serving::security::ClientSecurityArgs,
    #[arg(long)]
    json: bool,
}

use serving::DecodingKind;

#[derive(Debug, Args)]
struct SpeakArgs {
    #[command(flatten)]
    common: Common,
    #[arg(long, value_enum, default_value_t = DecodingKind::Greedy)]
    decoding: DecodingKind,
    /// Beam width for --decoding beam.
    #[arg(long, default_value_t = 5)]
    beam: usize,
    /// Sampling temperature for --decoding sample.
    #[arg(long, default_value_t = 1.0)]
    temperature: f64,
    /// Sampling seed for --decoding sample.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Show the speaker an environment dropped out with this seed (see --envdrop-p).
    #[arg(long)]
    envdrop_seed: Option<u64>,
    /// Environmental dropout rate with --envdrop-seed.
    #[arg(long, default_value_t = 0.4)]
    envdrop_p: f64,
    /// R2R-format output file (one split) or folder [default: the checkpoint folder].
    #[arg(long, value_name = "PATH")]
    out: Option<PathBuf>,
    /// No speaker: for each route, a random human instruction of this split (the
    /// random-training-instruction baseline; --seed draws them; no --checkpoint needed).
    #[arg(long, value_name = "SPLIT")]
    random_from: Option<String>,
}

/// Prints one JSON object keyed by split.
fn print_json<T: serde::Serialize>(rows: impl Iterator<Item = (String, T)>) {
    let map: serde_json::Map<String, serde_json::Value> = rows
        .map(|(name, v)| (name, serde_json::to_value(v).expect("serialisable")))
        .collect();
    println!("{}", serde_json::Value::Object(map));
}

fn main() -> std::process::ExitCode {
    cli::exit(run(Cli::parse()))
}

fn run(cli: Cli) -> Result<()> {
    cli::init_tracing();
    match cli.command {
        Command::Run(args) => navigate(args),
        Command::Speak(args) => speak(args),
        Command::Serve(args) => serve(args),
        Command::Load(args) => load(args),
        Command::Bench(args) => bench(args),
        Command::Health(args) => serving::security::probe(&args),
    }
}

fn load(a: LoadArgs) -> Result<()> {
    let (world, split) = evaluator::client::split_of(&a.data_dir, &a.split)?;
    let requests = a.requests.unwrap_or((4 * a.concurrency).max(64));
    let security = serving::security::ClientSecurity::load(&a.client_security)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let report = runtime.block_on(async {
        let client = evaluator::client::connect(&a.endpoint, &security).await?;
        evaluator::client::load(&client, &world, &split, a.concurrency, requests).await
    })?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "concurrency {}  requests {}  qps {:.1}  p50 {:.1} ms  p95 {:.1} ms  p99 {:.1} ms  errors {}  mean steps {:.2}",
            report.concurrency,
            report.requests,
            report.qps,
            report.p50_ms,
            report.p95_ms,
            report.p99_ms,
            report.errors,
            report.mean_steps
        );
    }
    Ok(())
}

fn bench(a: BenchArgs) -> Result<()> {
    tch::set_num_threads(a.threads);
    let report = evaluator::bench::bench(&evaluator::bench::BenchSettings {
        checkpoint: a.checkpoint,
        data_dir: a.data_dir,
        features: a.features,
        split: a.split,
        batches: a.batch,
        device: model::parse_device(&a.device).map_err(anyhow::Error::msg)?,
        repeats: a.repeats,
    })?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    println!(
        "{}: {} episodes, {:.2} decoder steps each on average ({} threads)",
        report.split, report.episodes, report.mean_steps, report.threads
    );
    for (b, ms) in &report.step_ms {
        let bound = b.parse::<f64>().unwrap_or(1.0) * 1000.0 / (report.mean_steps * ms);
        println!("batch {b:>4}: {ms:.3} ms per step, bound {bound:.1} episodes/s");
    }
    Ok(())
}

fn serve(a: ServeArgs) -> Result<()> {
    let service = a.service;
    tch::set_num_threads(service.threads);
    anyhow::ensure!(service.max_batch >= 1, "--max-batch must be at least 1");
    if let Some(w) = a.speaker_weight {
        anyhow::ensure!(
            (0.0..=1.0).contains(&w),
            "--speaker-weight {w}: must be in [0, 1]"
        );
    }
    let security = serving::security::ServerSecurity::load(&service.security, a.listen, "evaluator serve")?;
    evaluator::serve(evaluator::ServeSettings {
        security,
        checkpoint: a.checkpoint,
        data_dir: a.data_dir,
        features: service.features.clone(),
        listen: a.listen,
        max_batch: service.max_batch,
        max_wait: service.max_wait(),
        queue: service.queue(),
        max_steps_cap: a.max_steps_cap,
        device: model::parse_device(&service.device).map_err(anyhow::Error::msg)?,
        metrics_addr: service.metrics_addr,
        kill_model_after: service.test_kill_model_after,
        search_pause: a.test_search_pause_ms.map(std::time::Duration::from_millis),
        speaker_weight: a
            .speaker_weight
            .unwrap_or(if a.speaker.is_some() { 0.5 } else { 0.0 }),
        speaker: a.speaker,
    })
}

fn navigate(a: RunArgs) -> Result<()> {
    let c = a.common;
    tch::set_num_threads(c.threads);
    anyhow::ensure!(
        c.checkpoint.is_some() || a.endpoint.is_some(),
        "--checkpoint is required (or --endpoint URL to navigate through a service)"
    );
    let settings = evaluator::RunSettings {
        checkpoint: c.checkpoint.unwrap_or_else(|| PathBuf::from(".")),
        data_dir: c.data_dir,
        features: c.features,
        splits: c.splits,
        results: a.results,
        device: model::parse_device(&c.device).map_err(anyhow::Error::msg)?,
        batch: c.batch,
        max_steps: a.max_steps,
        endpoint: a.endpoint,
        client_security: serving::security::ClientSecurity::load(&a.client_security)?,
        concurrency: a.concurrency,
        speaker_weight: a
            .speaker_weight
            .unwrap_or(if a.speaker.is_some() { 0.5 } else { 0.0 }),
        beam: a.beam,
        speaker: a.speaker,
        remove: a.remove,
        envdrop: a.envdrop_seed.map(|seed| (seed, a.envdrop_p)),
    };
    if let Some(group) = &a.remove_each {
        return remove_each(settings, group, c.json);
    }
    let scored = evaluator::run(&settings)?;
    if c.json {
        print_json(scored.iter().map(|(name, s, _)| (name.clone(), s)));
    } else {
        println!("{}", sim::metrics::SUMMARY_HEADER);
        for (name, summary, file) in &scored {
            println!(
                "{}   {}",
                sim::metrics::summary_text(name, summary),
                file.display()
            );
        }
    }
    Ok(())
}

/// One evaluation per channel of `group`, that channel removed (after one as given).
fn remove_each(settings: evaluator::RunSettings, group: &str, json: bool) -> Result<()> {
    anyhow::ensure!(
        settings.endpoint.is_none(),
        "--remove-each changes what a local follower sees: not with --endpoint"
    );
    // Loaded once; each evaluation only changes the featurizer's fixed environment.
    let mut evaluation = evaluator::Evaluation::load(&settings)?;
    let store = evaluation.store();
    let channels = store
        .channels()
        .ok_or_else(|| anyhow::anyhow!("--remove-each: {} names no channels", store.origin().display()))?;
    let labels: Vec<String> = channels
        .resolve(group)
        .map_err(|e| anyhow::anyhow!("--remove-each {group}: {e}"))?
        .into_iter()
        .map(|k| channels.label(k).unwrap_or_default())
        .collect();
    anyhow::ensure!(
        settings
            .results
            .as_ref()
            .is_none_or(|p| p.extension().is_none_or(|e| e != "json")),
        "--remove-each writes a folder per channel: --results must name a folder"
    );
    let base = settings
        .results
        .clone()
        .unwrap_or_else(|| settings.checkpoint.clone())
        .join("remove-each");
    let mut rows: Vec<(String, Vec<(String, sim::metrics::Summary)>)> = Vec::new();
    for label in std::iter::once(String::new()).chain(labels) {
        let mut s = settings.clone();
        if !label.is_empty() {
            s.remove.push(label.clone());
        }
        let folder = if label.is_empty() {
            "none".to_owned()
        } else {
            label.replace([':', '/'], "-")
        };
        s.results = Some(base.join(folder));
        let scored = evaluation.evaluate(&s)?;
        let name = if label.is_empty() {
            "none".to_owned()
        } else {
            label
        };
        tracing::info!(removed = %name, "evaluated");
        rows.push((
            name,
            scored
                .into_iter()
                .map(|(split, summary, _)| (split, summary))
                .collect(),
        ));
    }
    if json {
        let list: Vec<serde_json::Value> = rows
            .iter()
            .map(|(name, splits)| {
                let map: serde_json::Map<String, serde_json::Value> = splits
                    .iter()
                    .map(|(split, s)| (split.clone(), serde_json::to_value(s).expect("serialisable")))
                    .collect();
                serde_json::json!({ "removed": name, "splits": map })
            })
            .collect();
        println!("{}", serde_json::json!({ "group": group, "rows": list }));
        return Ok(());
    }
    let baseline = rows[0].1.clone();
    let mut header = format!("{:<28}", "removed");
    for (split, _) in &baseline {
        header += &format!(" {:>16} {:>7} {:>7}", format!("{split} SR"), "ΔSR", "SPL");
    }
    println!("{header}");
    for (name, splits) in &rows {
        let mut line = format!("{name:<28}");
        for ((_, s), (_, b)) in splits.iter().zip(&baseline) {
            line += &format!(
                " {:>16.1} {:>+7.1} {:>7.1}",
                100.0 * s.sr,
                100.0 * (s.sr - b.sr),
                100.0 * s.spl
            );
        }
        println!("{line}");
    }
    Ok(())
}

/// BLEU-4 of random human instructions of `from` against each split's routes.
fn random_baseline(c: &Common, from: &str, seed: u64) -> Result<()> {
    let mut names = vec![from.to_owned()];
    names.extend(c.splits.iter().cloned());
    let world = evaluator::world_of(&c.data_dir, &names)?;
    let pool: Vec<String> = sim::dataset::Split::load(&c.data_dir, from, &world)?
        .routes
        .into_iter()
        .flat_map(|r| r.instructions)
        .collect();
    anyhow::ensure!(
        !pool.is_empty(),
        "--random-from {from}: the split has no instructions"
    );
    let mut state = seed;
    let mut rows = Vec::new();
    for name in &c.splits {
        let split = sim::dataset::Split::load(&c.data_dir, name, &world)?;
        let candidates: Vec<Vec<String>> = split
            .routes
            .iter()
            .map(|_| {
                let pick = (model::batch::splitmix(&mut state) % pool.len() as u64) as usize;
                sim::dataset::words(&pool[pick]).collect()
            })
            .collect();
        let bleu = actor::speak::bleu_against(&split, &candidates);
        rows.push((name.clone(), serde_json::json!({"bleu": bleu.bleu, "paths": split.routes.len(), "baseline": format!("a random instruction of {from}")})));
    }
    if c.json {
        print_json(rows.into_iter());
    } else {
        for (name, v) in rows {
            println!(
                "{name:<14} {:>7.4} {:>6}   random instructions of {from}",
                v["bleu"].as_f64().unwrap_or(0.0),
                v["paths"]
            );
        }
    }
    Ok(())
}

fn speak(a: SpeakArgs) -> Result<()> {
    if let Some(from) = &a.random_from {
        return random_baseline(&a.common, from, a.seed);
    }
    let c = a.common;
    tch::set_num_threads(c.threads);
    anyhow::ensure!(a.temperature > 0.0, "--temperature must be positive");
    let decoding = match a.decoding {
        DecodingKind::Greedy => model::speaker::Decoding::Greedy,
        DecodingKind::Sample => model::speaker::Decoding::Sample {
            temperature: a.temperature,
            seed: a.seed,
        },
        DecodingKind::Beam => model::speaker::Decoding::Beam(a.beam.max(1)),
    };
    let settings = evaluator::SpeakSettings {
        checkpoint: c
            .checkpoint
            .ok_or_else(|| anyhow::anyhow!("--checkpoint is required"))?,
        data_dir: c.data_dir,
        features: c.features,
        splits: c.splits,
        decoding,
        envdrop: a.envdrop_seed.map(|s| (s, a.envdrop_p)),
        out: a.out,
        device: model::parse_device(&c.device).map_err(anyhow::Error::msg)?,
        batch: c.batch,
    };
    let spoken = evaluator::speak(&settings)?;
    if c.json {
        print_json(spoken.iter().map(|(name, s)| (name.clone(), s)));
    } else {
        println!("{:<14} {:>7} {:>6}", "split", "bleu", "paths");
        for (name, s) in &spoken {
            println!("{name:<14} {:>7.4} {:>6}   {}", s.bleu, s.paths, s.file.display());
        }
    }
    Ok(())
}
