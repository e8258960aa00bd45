//! `speaker-service`: serves a speaker checkpoint as `vln.v1.Speaker` (flags → settings →
//! `speaker_service::serve`); `speaker-service speak --endpoint URL` is its small client.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use proto::v1;

#[derive(Debug, Parser)]
#[command(
    name = "speaker-service",
    version,
    about = "Serve a speaker checkpoint as vln.v1.Speaker (gRPC): instructions for routes under environmental dropout, batched across callers",
    subcommand_negates_reqs = true,
    args_conflicts_with_subcommands = true
)]
struct Cli {
    #[command(subcommand)]
    client: Option<Client>,
    #[command(flatten)]
    serve: ServeArgs,
}

#[derive(Debug, Args)]
struct ServeArgs {
    /// Speaker checkpoint folder (e.g. runs/speaker/best).
    #[arg(long, value_name = "DIR", required = true)]
    checkpoint: Option<PathBuf>,
    #[arg(long, value_name = "DIR", required = true)]
    data_dir: Option<PathBuf>,
    /// Address to serve on (loopback unless another is given; port 0 picks one).
    #[arg(long, default_value = "127.0.0.1:50052")]
    listen: SocketAddr,
    #[command(flatten)]
    service: serving::ServiceArgs,
    /// Stop when the process that started this one is gone (a learner's own service).
    #[arg(long, hide = true)]
    exit_with_parent: bool,
}

#[derive(Debug, Subcommand)]
enum Client {
    /// Write a split's instructions through a running service (the R2R-format file and
    /// BLEU-4 of `evaluator speak`).
    Speak(SpeakArgs),
    /// Exit 0 when a service's grpc.health.v1.Health reports SERVING (container probes).
    Health(serving::security::HealthArgs),
}

use serving::DecodingKind;

#[derive(Debug, Args)]
struct SpeakArgs {
    /// The service, e.g. http://127.0.0.1:50052.
    #[arg(long, value_name = "URL")]
    endpoint: String,
    #[arg(long, value_name = "DIR")]
    data_dir: PathBuf,
    #[arg(long)]
    split: String,
    #[arg(long, value_enum, default_value_t = DecodingKind::Greedy)]
    decoding: DecodingKind,
    #[arg(long, default_value_t = 5)]
    beam: u32,
    #[arg(long, default_value_t = 1.0)]
    temperature: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Show the speaker an environment dropped out with this seed (a TIED draw).
    #[arg(long)]
    envdrop_seed: Option<u64>,
    #[arg(long, default_value_t = 0.4)]
    envdrop_p: f64,
    /// Routes per request.
    #[arg(long, default_value_t = 16)]
    per_request: usize,
    /// Ask for isolated decodes (bit for bit the in-process speaker's log-probabilities).
    #[arg(long)]
    isolated: bool,
    /// R2R-format output file [default: ./R2R_<split>_speaker.json].
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    security: serving::security::ClientSecurityArgs,
}

fn main() -> std::process::ExitCode {
    cli::exit(run(Cli::parse()))
}

fn run(cli: Cli) -> Result<()> {
    cli::init_tracing();
    match cli.client {
        Some(Client::Speak(a)) => speak(a),
        Some(Client::Health(a)) => serving::security::probe(&a),
        None => serve(cli.serve),
    }
}

fn serve(a: ServeArgs) -> Result<()> {
    let service = a.service;
    tch::set_num_threads(service.threads);
    anyhow::ensure!(service.max_batch >= 1, "--max-batch must be at least 1");
    let security = serving::security::ServerSecurity::load(&service.security, a.listen, "speaker-service")?;
    speaker_service::serve(speaker_service::ServeSettings {
        checkpoint: a.checkpoint.expect("required"),
        data_dir: a.data_dir.expect("required"),
        features: service.features.clone(),
        listen: a.listen,
        max_batch: service.max_batch,
        max_wait: service.max_wait(),
        queue: service.queue(),
        device: model::parse_device(&service.device).map_err(anyhow::Error::msg)?,
        metrics_addr: service.metrics_addr,
        exit_with_parent: a.exit_with_parent,
        kill_model_after: service.test_kill_model_after,
        security,
    })
}

fn speak(a: SpeakArgs) -> Result<()> {
    let decoding = match a.decoding {
        DecodingKind::Greedy => v1::SpeakDecoding::Greedy,
        DecodingKind::Sample => v1::SpeakDecoding::Sample,
        DecodingKind::Beam => v1::SpeakDecoding::Beam,
    };
    let template = v1::SpeakRequest {
        routes: Vec::new(),
        draw: a.envdrop_seed.map(|seed| v1::EnvironmentDraw {
            kind: v1::EnvDropKind::Tied as i32,
            seed,
            p: a.envdrop_p,
        }),
        decoding: decoding as i32,
        temperature: a.temperature,
        seed: a.seed,
        beam: a.beam,
        isolated: a.isolated,
    };
    let job = speaker_service::client::SpeakSplit {
        out: a
            .out
            .unwrap_or_else(|| speaker_service::client::default_out(&a.split)),
        data_dir: a.data_dir,
        split: a.split.clone(),
        template,
        per_request: a.per_request,
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let (bleu, paths) = runtime.block_on(async {
        let security = serving::security::ClientSecurity::load(&a.security)?;
        let client = speaker_service::client::connect(&a.endpoint, &security).await?;
        speaker_service::client::speak_split(&client, &job).await
    })?;
    if a.json {
        println!(
            "{}",
            serde_json::json!({ a.split.clone(): { "bleu": bleu, "paths": paths } })
        );
    } else {
        println!("{:<14} {:>7} {:>6}", "split", "bleu", "paths");
        println!("{:<14} {bleu:>7.4} {paths:>6}   {}", a.split, job.out.display());
    }
    Ok(())
}
