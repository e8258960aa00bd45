//! What every gRPC service shares: TLS, mutual TLS and bearer tokens for servers and
//! clients ([`security`], also the learner's `vln.v1.Rollout` and the actors); and, for
//! both model services (`evaluator serve`'s `vln.v1.Navigator` and `speaker-service`'s
//! `vln.v1.Speaker`), binding and serving a tonic server with
//! `grpc.health.v1.Health`, raised message limits and a drain on SIGTERM/SIGINT; request
//! metrics (by status, batch sizes, queue depth, latency) in Prometheus text on a scrape
//! endpoint; and the model's version string.
//!
//! The model itself lives on its own threads (tch tensors are not `Sync`), tied to the
//! service's health by [`worker`]; the services talk to it through [`worker::Admission`].
//! This crate knows nothing of models, the world or the wire's messages: it must not
//! depend on `sim`, `model` or `proto`.

pub mod exporter;
pub mod security;
pub mod worker;

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

/// The flags both model services take (flattened into `evaluator serve` and
/// `speaker-service`).
#[derive(Debug, Clone, clap::Args)]
pub struct ServiceArgs {
    /// Feature store (default: the folder's own).
    #[arg(long, value_name = "FILE")]
    pub features: Option<std::path::PathBuf>,
    /// Most rows (episodes or routes) in one batched model step.
    #[arg(long, default_value_t = 64)]
    pub max_batch: usize,
    /// How long a request arriving at an idle model waits for others, milliseconds.
    #[arg(long, default_value_t = 5)]
    pub max_wait_ms: u64,
    /// Most requests waiting for the model [default: 4 × --max-batch]; beyond it,
    /// RESOURCE_EXHAUSTED.
    #[arg(long)]
    pub queue: Option<usize>,
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// libtorch threads.
    #[arg(long, default_value_t = 2)]
    pub threads: i32,
    /// Prometheus metrics at http://ADDR/metrics.
    #[arg(long, value_name = "ADDR")]
    pub metrics_addr: Option<SocketAddr>,
    /// Test hook: the model thread panics once it has answered this many requests.
    #[arg(long, hide = true, value_name = "N")]
    pub test_kill_model_after: Option<u64>,
    #[command(flatten)]
    pub security: security::ServerSecurityArgs,
}

impl ServiceArgs {
    /// The queue's length: `--queue`, or 4 × `--max-batch`.
    pub fn queue(&self) -> usize {
        self.queue.unwrap_or(4 * self.max_batch)
    }

    pub fn max_wait(&self) -> std::time::Duration {
        std::time::Duration::from_millis(self.max_wait_ms)
    }
}

/// How a speaker decodes, as a flag (`--decoding greedy|sample|beam`) of the commands
/// that write instructions, locally or through a service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DecodingKind {
    Greedy,
    Sample,
    Beam,
}

/// Largest message a service takes or sends (tonic's default is 4 MB).
pub const MAX_MESSAGE: usize = 16 << 20;

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct CodeLabel {
    pub code: String,
}

/// A service's request metrics, named `<prefix>_requests_total{code}`,
/// `<prefix>_batch_size`, `<prefix>_queue_depth`, `<prefix>_request_seconds`,
/// `<prefix>_model_step_seconds`.
#[derive(Debug)]
pub struct ServiceMetrics {
    registry: Registry,
    pub requests: Family<CodeLabel, Counter>,
    pub batch_size: Histogram,
    pub queue_depth: Gauge,
    pub latency: Histogram,
    /// Seconds of each batched model step (a decoder step of every running episode, or
    /// one decode of a batch of routes).
    pub step: Histogram,
}

impl ServiceMetrics {
    pub fn new(prefix: &str) -> Arc<ServiceMetrics> {
        let mut registry = Registry::with_prefix(prefix);
        let requests = Family::<CodeLabel, Counter>::default();
        let batch_size = Histogram::new(exponential_buckets(1.0, 2.0, 10));
        let queue_depth = Gauge::default();
        let latency = Histogram::new(exponential_buckets(0.0005, 2.0, 16));
        let step = Histogram::new(exponential_buckets(0.0001, 2.0, 16));
        registry.register(
            "requests",
            "Requests answered, by gRPC status code",
            requests.clone(),
        );
        registry.register(
            "batch_size",
            "Rows (episodes or routes) in each batched model step",
            batch_size.clone(),
        );
        registry.register(
            "queue_depth",
            "Requests admitted and waiting for the model",
            queue_depth.clone(),
        );
        registry.register(
            "request_seconds",
            "Time from a request's arrival to its answer",
            latency.clone(),
        );
        registry.register(
            "model_step_seconds",
            "Time of each batched model step (navigator: one decoder step; speaker: one decode)",
            step.clone(),
        );
        Arc::new(ServiceMetrics {
            registry,
            requests,
            batch_size,
            queue_depth,
            latency,
            step,
        })
    }

    /// Counts an answer and its latency since `start`.
    pub fn answered(&self, start: Instant, code: tonic::Code) {
        self.requests
            .get_or_create(&CodeLabel {
                code: format!("{code:?}"),
            })
            .inc();
        self.latency.observe(start.elapsed().as_secs_f64());
    }

    pub fn render(&self) -> String {
        let mut out = String::new();
        encode(&mut out, &self.registry).expect("writing to a String");
        out
    }

    /// Serves these metrics at `http://ADDR/metrics`.
    pub fn export(self: &Arc<Self>, addr: SocketAddr) -> anyhow::Result<SocketAddr> {
        let me = self.clone();
        exporter::serve(addr, Arc::new(move || me.render()))
    }
}

/// A checkpoint's version as services report it: `<iteration>-<xxh3 of its weights>`.
pub fn model_version(dir: &Path, iteration: u64) -> anyhow::Result<String> {
    let weights = dir.join("model.safetensors");
    let bytes = std::fs::read(&weights).with_context(|| format!("reading {}", weights.display()))?;
    Ok(format!("{iteration}-{:016x}", xxhash_rust::xxh3::xxh3_64(&bytes)))
}

/// Resolves when the process gets SIGTERM or SIGINT.
pub async fn shutdown_signal() {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate()).expect("installing a SIGTERM handler");
    tokio::select! {
        _ = term.recv() => tracing::info!("SIGTERM: draining in-flight requests"),
        _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT: draining in-flight requests"),
    }
}

/// Resolves when the process that started this one is gone (a service started by a
/// learner, which may be killed without a chance to stop it).
pub async fn parent_gone() {
    let parent = std::os::unix::process::parent_id();
    while std::os::unix::process::parent_id() == parent {
        tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    }
    tracing::info!("the parent process is gone: draining in-flight requests");
}

/// Resolves on SIGTERM or SIGINT, or (with `with_parent`) when the parent process is gone.
pub async fn shutdown(with_parent: bool) {
    if with_parent {
        tokio::select! {
            _ = shutdown_signal() => {}
            _ = parent_gone() => {}
        }
    } else {
        shutdown_signal().await;
    }
}

/// How often a server pings an idle HTTP/2 connection, and how long it waits for the
/// answer: a peer cut off without a FIN (a host gone, a network cut) is dropped.
pub const KEEPALIVE: (std::time::Duration, std::time::Duration) = (
    std::time::Duration::from_secs(5),
    std::time::Duration::from_secs(5),
);

/// Binds `addr` and prints `listening on ADDR` (the line scripts and tests wait for).
pub async fn bind(addr: SocketAddr, what: &str) -> anyhow::Result<(tokio::net::TcpListener, SocketAddr)> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("--listen {addr}"))?;
    let addr = listener.local_addr()?;
    tracing::info!("{what} listening on {addr}");
    println!("listening on {addr}");
    Ok((listener, addr))
}

/// A tonic server as every service runs it: HTTP/2 keepalive ([`KEEPALIVE`]) and
/// `security`'s token check (connections come from [`security::ServerSecurity::incoming`],
/// which sets `TCP_NODELAY` and runs the TLS handshakes).
pub fn server(
    security: &security::ServerSecurity,
) -> tonic::transport::Server<tower_layer::Stack<security::AuthLayer, tower_layer::Identity>> {
    tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(KEEPALIVE.0))
        .http2_keepalive_timeout(Some(KEEPALIVE.1))
        .layer(security.layer())
}

/// Serves `routes` (one model service, its message limits set) on `listen`, with
/// `grpc.health.v1.Health` reporting `name` as serving while the model's `life` lasts, on
/// a runtime of its own, until SIGTERM/SIGINT (or, with `with_parent`, the parent process
/// gone): then health turns NOT_SERVING, no connection is taken and in-flight requests
/// finish. A model that dies turns health NOT_SERVING at once (the server stays up, so
/// probes and callers learn it). `what` names the service in the log line `<what>
/// listening on ADDR`. `security` says who may call (TLS, token); health needs no token.
pub fn serve(
    listen: SocketAddr,
    what: &str,
    name: &'static str,
    routes: tonic::service::Routes,
    with_parent: bool,
    life: &Arc<worker::Life>,
    security: &security::ServerSecurity,
) -> anyhow::Result<()> {
    use tonic_health::ServingStatus;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let security = security.clone();
    runtime.block_on(async move {
        let (listener, _) = bind(listen, what).await?;
        let (reporter, health) = tonic_health::server::health_reporter();
        reporter.set_service_status(name, ServingStatus::Serving).await;
        let watcher = reporter.clone();
        let life = Arc::clone(life);
        tokio::spawn(async move {
            life.ended().await;
            watcher.set_service_status(name, ServingStatus::NotServing).await;
            watcher.set_service_status("", ServingStatus::NotServing).await;
        });
        server(&security)
            .add_routes(routes.add_service(health))
            .serve_with_incoming_shutdown(security.incoming(listener), async move {
                shutdown(with_parent).await;
                reporter.set_service_status(name, ServingStatus::NotServing).await;
            })
            .await
            .with_context(|| format!("serving {name}"))
    })
}
