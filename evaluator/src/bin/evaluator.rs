//! `evaluator`: flags → settings → `evaluator::run`.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "evaluator",
    version,
    about = "Evaluate follower checkpoints on R2R splits"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Greedy navigation on one or more splits: metrics table (or JSON) and result files.
    Run {
        /// Checkpoint folder (e.g. runs/latest/best).
        #[arg(long, value_name = "DIR")]
        checkpoint: PathBuf,
        #[arg(long, value_name = "DIR")]
        data_dir: PathBuf,
        /// Feature store (default: the folder's own).
        #[arg(long, value_name = "FILE")]
        features: Option<PathBuf>,
        /// Splits to evaluate (repeatable).
        #[arg(long = "split", required = true)]
        splits: Vec<String>,
        /// Result file (one split) or folder (default: the checkpoint folder).
        #[arg(long, value_name = "PATH")]
        results: Option<PathBuf>,
        #[arg(long)]
        json: bool,
        #[arg(long, default_value = "cpu")]
        device: String,
        #[arg(long, default_value_t = 64)]
        batch: usize,
        #[arg(long, default_value_t = 2)]
        threads: i32,
        /// Step limit per episode [default: the checkpoint's training run's].
        #[arg(long)]
        max_steps: Option<u16>,
    },
}

fn main() -> std::process::ExitCode {
    sim::cli::exit(run(Cli::parse()))
}

fn run(cli: Cli) -> Result<()> {
    sim::cli::init_tracing();
    let Command::Run {
        checkpoint,
        data_dir,
        features,
        splits,
        results,
        json,
        device,
        batch,
        threads,
        max_steps,
    } = cli.command;
    tch::set_num_threads(threads);
    let device = model::parse_device(&device).map_err(anyhow::Error::msg)?;
    let settings = evaluator::RunSettings {
        checkpoint,
        data_dir,
        features,
        splits,
        results,
        device,
        batch,
        max_steps,
    };
    let scored = evaluator::run(&settings)?;
    if json {
        let map: serde_json::Map<String, serde_json::Value> = scored
            .iter()
            .map(|(name, s, _)| (name.clone(), serde_json::to_value(s).expect("serialisable")))
            .collect();
        println!("{}", serde_json::Value::Object(map));
    } else {
        println!("{}", sim::cli::SUMMARY_HEADER);
        for (name, summary, file) in &scored {
            println!("{}   {}", sim::cli::summary_text(name, summary), file.display());
        }
    }
    Ok(())
}
