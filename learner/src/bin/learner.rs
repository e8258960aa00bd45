//! `learner`: flags (over an optional TOML config) → settings → `learner::train`;
//! `learner bench` → `learner::bench::run`.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use learner::Options;
use learner::bench::{BenchMode, Preset};

#[derive(Debug, Parser)]
#[command(
    name = "learner",
    version,
    about = "Train the follower (IL, RL, IL+RL, back translation) or the speaker on in-process rollouts"
)]
#[command(args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    /// TOML file with any of the options below (flags override it).
    #[arg(long, value_name = "FILE", global = true)]
    config: Option<PathBuf>,
    #[command(flatten)]
    options: Options,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Write ablation.md and ablation.png from a folder of runs made by scripts/paper.sh.
    Ablation {
        #[arg(long, value_name = "DIR")]
        dir: PathBuf,
    },
    /// A table (OUT.md, OUT.json) and SR curves (OUT.png) of runs side by side, each run's
    /// best evaluation chosen on --select.
    Compare {
        /// A run: LABEL=DIR (its metrics.jsonl), or DIR, optionally with ,after=N (only
        /// its evaluations after iteration N) and ,from=N (its iterations shown as N + k:
        /// a back-translation run from a follower at iteration N) and ,group=NAME (one
        /// seed of an arm: the arms are then summed up over their seeds); repeat for each.
        #[arg(long = "run", value_name = "LABEL=DIR", required = true)]
        runs: Vec<learner::compare::Arm>,
        /// Splits of the table, seen first (the gap is the first minus the second).
        #[arg(long, value_delimiter = ',', default_value = "val_seen,val_unseen")]
        splits: Vec<String>,
        #[arg(long, default_value = "val_unseen")]
        select: String,
        /// Output path without extension.
        #[arg(long, value_name = "PATH")]
        out: PathBuf,
        #[arg(long, default_value = "Runs compared")]
        title: String,
    },
    /// Average the weights of several follower checkpoints into one (the mean of each
    /// weight; the manifest and optimizer state of the latest): e.g. a run's kept
    /// checkpoints over its plateau.
    Average {
        /// A checkpoint folder; repeat for each.
        #[arg(long = "checkpoint", value_name = "DIR")]
        checkpoints: Vec<PathBuf>,
        /// A run folder whose kept checkpoints (`ckpt/<iteration>`, `--keep-evaluated`)
        /// between --from and --to are averaged.
        #[arg(long, value_name = "DIR")]
        run: Option<PathBuf>,
        #[arg(long, value_name = "N", requires = "run")]
        from: Option<u64>,
        #[arg(long, value_name = "N", requires = "run")]
        to: Option<u64>,
        /// The averaged checkpoint's folder.
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
    },
    /// Run as a rollout actor of a learner elsewhere (the `actor` binary's flags).
    Actor(transport::worker::ActorOptions),
    /// Exit 0 when a service's grpc.health.v1.Health reports SERVING (container probes).
    Health(serving::security::HealthArgs),
    /// Train the speaker (paper §3.3.3) with teacher forcing.
    Speaker(learner::speaker::SpeakerOptions),
    /// Seconds per training iteration and where they go.
    Bench {
        #[arg(long, value_enum, default_value_t = Preset::Paper)]
        preset: Preset,
        /// What an iteration trains.
        #[arg(long, value_enum, default_value_t = BenchMode::Ilrl)]
        mode: BenchMode,
        /// Real dataset folder for the paper preset (default: ../shared/data or
        /// $ENVDROP_SHARED/data when present).
        #[arg(long, value_name = "DIR")]
        data_dir: Option<PathBuf>,
        /// The paper preset on this feature store of the real folder instead of random
        /// 2048-d features (e.g. a semantic store against the geometry store).
        #[arg(long, value_name = "FILE")]
        features: Option<PathBuf>,
        #[arg(long, default_value_t = 2)]
        threads: i32,
        /// Rollouts in N local actor processes (0: in-process).
        #[arg(long, default_value_t = 0)]
        actors: usize,
        /// inproc, or iox or grpc with --actors [default: iox with --actors, else inproc].
        #[arg(long, value_enum)]
        transport: Option<learner::bench::BenchTransport>,
        /// Asynchronous actors with this lag bound.
        #[arg(long)]
        max_lag: Option<u64>,
        /// The follower with `learner --view-projection P` (its store's dropped channels
        /// projected to P values).
        #[arg(long, value_name = "P")]
        view_projection: Option<i64>,
        /// The model's sizes (`learner --model`).
        #[arg(long, value_enum, default_value_t = learner::settings::ModelSize::Paper)]
        model: learner::settings::ModelSize,
        #[arg(long)]
        json: bool,
    },
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match &cli.command {
        Some(Command::Actor(options)) => return cli::exit(transport::worker::main(options)),
        Some(Command::Health(args)) => return cli::exit(serving::security::probe(args)),
        _ => {}
    }
    cli::exit(run(cli))
}

fn run(cli: Cli) -> Result<()> {
    cli::init_tracing();
    if let Some(Command::Compare {
        runs,
        splits,
        select,
        out,
        title,
    }) = &cli.command
    {
        print!("{}", learner::compare::write(runs, splits, select, out, title)?);
        return Ok(());
    }
    if let Some(Command::Average {
        checkpoints,
        run,
        from,
        to,
        out,
    }) = &cli.command
    {
        let mut dirs = checkpoints.clone();
        if let Some(run) = run {
            dirs.extend(learner::kept_checkpoints(
                run,
                from.unwrap_or(0),
                to.unwrap_or(u64::MAX),
            )?);
        }
        if dirs.len() < 2 {
            anyhow::bail!(
                "learner average needs at least two checkpoints (--checkpoint DIR, or --run DIR with kept checkpoints between --from and --to); got {}",
                dirs.len()
            );
        }
        let manifest = model::checkpoint::average(&dirs, out)?;
        println!(
            "{}",
            serde_json::json!({
                "out": out,
                "iteration": manifest.iteration,
                "averaged": manifest.averaged,
            })
        );
        return Ok(());
    }
    if let Some(Command::Ablation { dir }) = &cli.command {
        print!("{}", learner::ablation::write(dir)?);
        return Ok(());
    }
    if let Some(Command::Speaker(options)) = &cli.command {
        let stop = learner::stop_flag()?;
        if let Some(last) = learner::speaker::train(options, &stop)? {
            eprintln!("{}", serde_json::to_string(&last)?);
        }
        return Ok(());
    }
    if let Some(Command::Bench {
        preset,
        mode,
        data_dir,
        features,
        threads,
        actors,
        transport,
        max_lag,
        view_projection,
        model,
        json,
    }) = cli.command
    {
        use learner::bench::BenchTransport;
        let transport = transport.unwrap_or(if actors > 0 {
            BenchTransport::Iox
        } else {
            BenchTransport::Inproc
        });
        if (transport == BenchTransport::Inproc) != (actors == 0) {
            anyhow::bail!("--transport inproc runs without --actors; iox and grpc need --actors N");
        }
        let actors = learner::bench::BenchActors {
            actors,
            transport,
            max_lag,
        };
        let shared = data_dir.or_else(|| {
            let base = std::env::var_os("ENVDROP_SHARED")
                .map(PathBuf::from)
                .unwrap_or_else(|| PathBuf::from("../shared"));
            Some(base.join("data")).filter(|d| d.join("connectivity").is_dir())
        });
        if shared.is_none() && preset == Preset::Paper {
            tracing::warn!(
                "no real dataset folder (../shared/data): benchmarking on the synthetic world instead"
            );
        }
        let report = learner::bench::run(
            preset,
            mode,
            shared.as_deref(),
            features.as_deref(),
            threads,
            actors,
            learner::bench::BenchModel {
                model,
                view_projection,
            },
        )?;
        let text = serde_json::to_string(&report)?;
        if json {
            println!("{text}");
        } else {
            println!("{}", serde_json::to_string_pretty(&report)?);
        }
        return Ok(());
    }
    let options = match &cli.config {
        Some(path) => cli.options.over(Options::from_file(path)?),
        None => cli.options,
    };
    let settings = options.resolve()?;
    let stop = learner::stop_flag()?;
    if let Some(last) = learner::train(&settings, &stop)? {
        eprintln!("{}", serde_json::to_string(&last)?);
    }
    Ok(())
}
