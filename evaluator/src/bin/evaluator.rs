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
}

/// What both subcommands read and how they run.
#[derive(Debug, Args)]
struct Common {
    /// Checkpoint folder (e.g. runs/latest/best, runs/speaker/best).
    #[arg(long, value_name = "DIR")]
    checkpoint: PathBuf,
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
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum DecodingKind {
    Greedy,
    Sample,
    Beam,
}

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
}

/// Prints one JSON object keyed by split.
fn print_json<T: serde::Serialize>(rows: impl Iterator<Item = (String, T)>) {
    let map: serde_json::Map<String, serde_json::Value> = rows
        .map(|(name, v)| (name, serde_json::to_value(v).expect("serialisable")))
        .collect();
    println!("{}", serde_json::Value::Object(map));
}

fn main() -> std::process::ExitCode {
    sim::cli::exit(run(Cli::parse()))
}

fn run(cli: Cli) -> Result<()> {
    sim::cli::init_tracing();
    match cli.command {
        Command::Run(args) => navigate(args),
        Command::Speak(args) => speak(args),
    }
}

fn navigate(a: RunArgs) -> Result<()> {
    let c = a.common;
    tch::set_num_threads(c.threads);
    let settings = evaluator::RunSettings {
        checkpoint: c.checkpoint,
        data_dir: c.data_dir,
        features: c.features,
        splits: c.splits,
        results: a.results,
        device: model::parse_device(&c.device).map_err(anyhow::Error::msg)?,
        batch: c.batch,
        max_steps: a.max_steps,
    };
    let scored = evaluator::run(&settings)?;
    if c.json {
        print_json(scored.iter().map(|(name, s, _)| (name.clone(), s)));
    } else {
        println!("{}", sim::cli::SUMMARY_HEADER);
        for (name, summary, file) in &scored {
            println!("{}   {}", sim::cli::summary_text(name, summary), file.display());
        }
    }
    Ok(())
}

fn speak(a: SpeakArgs) -> Result<()> {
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
        checkpoint: c.checkpoint,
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
