//! `learner`: flags → settings → `learner::train`.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Parser;
use learner::{Mode, Settings};

#[derive(Debug, Parser)]
#[command(
    name = "learner",
    version,
    about = "Train the follower (IL, RL or IL+RL) on in-process rollouts"
)]
struct Cli {
    /// Dataset folder (default: the built-in synthetic world, generated into OUT/world).
    #[arg(long, value_name = "DIR")]
    data_dir: Option<PathBuf>,
    /// Feature store (default: the folder's own).
    #[arg(long, value_name = "FILE")]
    features: Option<PathBuf>,
    #[arg(long, default_value = "train")]
    train_split: String,
    #[arg(long, value_enum, default_value_t = Mode::Ilrl)]
    mode: Mode,
    #[arg(long, default_value_t = 2000)]
    iters: u64,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Weight of the IL loss in IL+RL.
    #[arg(long, default_value_t = 0.2)]
    lambda: f64,
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    #[arg(long, default_value_t = 200)]
    eval_every: u64,
    /// Evaluation splits (default: val_seen,val_unseen where present).
    #[arg(long, value_delimiter = ',')]
    eval_splits: Vec<String>,
    /// Split whose success rate picks `best/` (default: val_unseen where present).
    #[arg(long)]
    select_split: Option<String>,
    #[arg(long, default_value = "cpu")]
    device: String,
    #[arg(long, default_value = "runs/latest")]
    out: PathBuf,
    /// Overwrite an existing run in --out.
    #[arg(long)]
    force: bool,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// libtorch threads.
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// Minimum count of a word to enter the vocabulary.
    #[arg(long, default_value_t = 5)]
    min_count: usize,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    let device = match cli.device.as_str() {
        "cpu" => tch::Device::Cpu,
        "cuda" if tch::Cuda::is_available() => tch::Device::Cuda(0),
        "cuda" => bail!("--device cuda: no CUDA device is available to libtorch"),
        other => bail!("--device {other}: expected cpu or cuda"),
    };
    if cli.batch == 0 || cli.iters == 0 {
        bail!("--batch and --iters must be at least 1");
    }
    let settings = Settings {
        data_dir: cli.data_dir,
        features: cli.features,
        train_split: cli.train_split,
        mode: cli.mode,
        iters: cli.iters,
        batch: cli.batch,
        lambda: cli.lambda,
        lr: cli.lr,
        eval_every: cli.eval_every,
        eval_splits: cli.eval_splits,
        select_split: cli.select_split,
        device,
        out: cli.out,
        force: cli.force,
        seed: cli.seed,
        threads: cli.threads,
        min_count: cli.min_count,
    };
    if let Some(last) = learner::train(&settings)? {
        eprintln!("{}", serde_json::to_string(&last)?);
    }
    Ok(())
}
