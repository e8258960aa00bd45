//! The Navigator's clients: `evaluator run --endpoint URL` (a split evaluated through the
//! service, written and scored exactly as the local run) and `evaluator load` (a load
//! generator: throughput and latency percentiles at a given concurrency).

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use proto::v1;
use proto::v1::navigator_client::NavigatorClient;
use serving::security::{ClientSecurity, SecureChannel};
use sim::World;
use sim::dataset::{Episode, Split};
use sim::metrics::ResultEntry;

/// The Navigator's client, through TLS and with the token where asked.
pub type Client = NavigatorClient<SecureChannel>;

/// Connects to `endpoint` (`grpc://HOST:PORT`, `grpcs://` for TLS, or `http(s)://`),
/// waiting up to 10 s for it to answer.
pub async fn connect(endpoint: &str, security: &ClientSecurity) -> Result<Client> {
    let channel = security
        .endpoint(endpoint)
        .with_context(|| format!("--endpoint {endpoint}: not a URL like grpc://127.0.0.1:50051"))?
        .connect_timeout(Duration::from_secs(10))
        .connect()
        .await
        .with_context(|| format!("--endpoint {endpoint}: cannot connect"))?;
    Ok(NavigatorClient::new(security.wrap(channel))
        .max_decoding_message_size(serving::MAX_MESSAGE)
        .max_encoding_message_size(serving::MAX_MESSAGE))
}

/// The request for one episode of a split.
pub fn request(world: &World, e: &Episode, max_steps: Option<u16>) -> v1::NavigateRequest {
    let scan = world.scan(e.scan);
    v1::NavigateRequest {
        scan: scan.name().to_owned(),
        start_viewpoint: scan.viewpoint_id(e.start).to_owned(),
        heading: e.heading,
        instruction: e.instruction.clone(),
        max_steps: max_steps.map(u32::from),
        decoding: v1::NavigateDecoding::Greedy as i32,
        beam: 0,
        request_id: e.instr_id.clone(),
    }
}

/// Runs every episode of `split` through the service, `concurrency` at a time; the
/// result entries in the split's order.
pub async fn navigate_split(
    client: &Client,
    world: &World,
    split: &Split,
    max_steps: Option<u16>,
    concurrency: usize,
) -> Result<Vec<ResultEntry>> {
    let semaphore = Arc::new(tokio::sync::Semaphore::new(concurrency.max(1)));
    let mut tasks = Vec::with_capacity(split.episodes.len());
    for e in &split.episodes {
        let mut client = client.clone();
        let req = request(world, e, max_steps);
        let permit = semaphore.clone().acquire_owned().await?;
        tasks.push(tokio::spawn(async move {
            let _permit = permit;
            let id = req.request_id.clone();
            let reply = client
                .navigate(req)
                .await
                .with_context(|| format!("episode {id}"))?
                .into_inner();
            anyhow::Ok(ResultEntry {
                instr_id: id,
                trajectory: reply
                    .trajectory
                    .into_iter()
                    .map(|p| (p.viewpoint, p.heading, p.elevation))
                    .collect(),
            })
        }));
    }
    let mut out = Vec::with_capacity(tasks.len());
    for t in tasks {
        out.push(t.await??);
    }
    Ok(out)
}

/// What `evaluator load` measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LoadReport {
    pub qps: f64,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
    pub errors: usize,
    pub requests: usize,
    pub concurrency: usize,
    /// Mean steps per answered episode.
    pub mean_steps: f64,
}

/// The `q`-quantile of sorted values (nearest rank).
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

/// Sends `requests` navigations (cycling over `split`'s episodes) from `concurrency`
/// clients, each sending its next as soon as its last is answered.
pub async fn load(
    client: &Client,
    world: &World,
    split: &Split,
    concurrency: usize,
    requests: usize,
) -> Result<LoadReport> {
    anyhow::ensure!(!split.episodes.is_empty(), "split {}: no episodes", split.name);
    let concurrency = concurrency.max(1);
    let all: Arc<Vec<v1::NavigateRequest>> =
        Arc::new(split.episodes.iter().map(|e| request(world, e, None)).collect());
    let next = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let clock = Instant::now();
    let mut workers = Vec::new();
    for _ in 0..concurrency {
        let (mut client, all, next) = (client.clone(), all.clone(), next.clone());
        workers.push(tokio::spawn(async move {
            let mut latencies = Vec::new();
            let (mut errors, mut steps) = (0usize, 0usize);
            loop {
                let k = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                if k >= requests {
                    break;
                }
                let sent = Instant::now();
                match client.navigate(all[k % all.len()].clone()).await {
                    Ok(reply) => {
                        latencies.push(sent.elapsed().as_secs_f64() * 1e3);
                        steps += reply.into_inner().steps.len();
                    }
                    Err(_) => errors += 1,
                }
            }
            (latencies, errors, steps)
        }));
    }
    let (mut latencies, mut errors, mut steps) = (Vec::new(), 0, 0);
    for w in workers {
        let (l, e, s) = w.await?;
        latencies.extend(l);
        errors += e;
        steps += s;
    }
    let elapsed = clock.elapsed().as_secs_f64();
    latencies.sort_by(f64::total_cmp);
    Ok(LoadReport {
        qps: latencies.len() as f64 / elapsed,
        p50_ms: quantile(&latencies, 0.50),
        p95_ms: quantile(&latencies, 0.95),
        p99_ms: quantile(&latencies, 0.99),
        errors,
        requests,
        concurrency,
        mean_steps: steps as f64 / latencies.len().max(1) as f64,
    })
}

/// The world and split a client needs to name episodes.
pub fn split_of(data_dir: &Path, name: &str) -> Result<(World, Split)> {
    let world = crate::world_of(data_dir, &[name.to_owned()])?;
    let split = Split::load(data_dir, name, &world)?;
    Ok((world, split))
}
