//! `speaker-service`: the speaker as `vln.v1.Speaker/Speak`, for back translation on
//! demand. Routes arrive with an environment draw (environmental dropout) and a decoding;
//! one instruction per route goes back, with its log-probability and the model version.
//!
//! The speaker lives on one model thread. Requests are checked on the network threads
//! (scans, viewpoints, walks, headings, the draw, the decoding) and queued; the model
//! thread takes what has arrived within `--max-wait-ms` of the first (up to
//! `--max-batch` routes), joins requests that can share a decode — same draw, greedy or
//! the same beam width — and decodes them together, `--max-batch` routes at a time.
//! Rows of a greedy or beam decode do not depend on each other, so a joined request gets
//! the words the in-process speaker writes for its routes; its log-probabilities may
//! differ in their last bits, as libtorch's kernels sum in an order that depends on the
//! batch's shape. An `isolated` request, a sampled one, or one under a FEAT draw (dropout
//! independent per value, so its draws depend on the batch's layout) is decoded on its
//! own, chunked as `actor::speak::write_instructions` chunks at `--max-batch`: its
//! answer is bit for bit the in-process speaker's.
//!
//! Depends on `sim`, `model`, `actor` (the speaker's batching and draws), `proto` and
//! `serving`; never on the learner.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::mpsc as channel;
use std::time::{Duration, Instant};

use actor::{DrawNoise, EnvDropKind, EnvironmentDraw};
use anyhow::{Context as _, Result};
use model::Vocab;
use model::batch::{FeatureNoise, Featurizer};
use model::speaker::{Decoding, RouteWalk, Written};
use proto::v1;
use proto::v1::speaker_server::{Speaker, SpeakerServer};
use serving::ServiceMetrics;
use serving::worker::{Admission, Life};
use sim::World;
use sim::features::FeatureStore;
use tch::Device;
use tokio::sync::oneshot;
use tonic::{Request, Response, Status};

pub mod client;

/// Longest route (viewpoints) a request may send.
pub const MAX_ROUTE_LEN: usize = 64;
/// Widest beam a request may ask for.
pub const MAX_BEAM: u32 = 32;

/// What `speaker-service` does, as a value.
#[derive(Debug, Clone)]
pub struct ServeSettings {
    pub checkpoint: PathBuf,
    pub data_dir: PathBuf,
    pub features: Option<PathBuf>,
    pub listen: SocketAddr,
    /// Most routes in one decode; a request may carry up to 4× as many.
    pub max_batch: usize,
    pub max_wait: Duration,
    /// Most requests waiting for the model; beyond, RESOURCE_EXHAUSTED.
    pub queue: usize,
    pub device: Device,
    pub metrics_addr: Option<SocketAddr>,
    /// Stop (draining) when the process that started this one is gone.
    pub exit_with_parent: bool,
    /// Test hook: the model thread panics once it has answered this many requests.
    pub kill_model_after: Option<u64>,
    /// Who may call: TLS and the token.
    pub security: serving::security::ServerSecurity,
}

/// A checked request.
#[derive(Debug)]
struct Job {
    isolated: bool,
    routes: Vec<RouteWalk>,
    draw: Option<EnvironmentDraw>,
    decoding: Decoding,
    reply: oneshot::Sender<Vec<Written>>,
}

/// The speaker's features (kind, seed, p) and beam width (0: greedy) of a decode.
type BatchKey = (u8, u64, u64, usize);

/// Which jobs may share a decode: same speaker-side features and decoding. `None` for a
/// job decoded alone.
fn batch_key(job: &Job) -> Option<BatchKey> {
    if job.isolated {
        return None;
    }
    let width = match job.decoding {
        Decoding::Greedy => 0,
        Decoding::Beam(w) => w,
        Decoding::Sample { .. } => return None,
    };
    match job.draw {
        None => Some((0, 0, 0, width)),
        Some(d) => match d.kind {
            EnvDropKind::None => Some((0, 0, 0, width)),
            EnvDropKind::Tied => Some((1, d.seed, d.p.to_bits(), width)),
            EnvDropKind::Untied => Some((2, d.seed, d.p.to_bits(), width)),
            EnvDropKind::Feat => None,
        },
    }
}

/// The network side: checks requests against the world and queues them.
#[derive(Debug, Clone)]
pub struct SpeakerService {
    world: Arc<World>,
    vocab: Arc<Vocab>,
    max_batch: usize,
    version: String,
    queue: Admission<Job>,
    metrics: Arc<ServiceMetrics>,
}

/// Checks one route; errors name it by index.
fn check_route(world: &World, i: usize, r: &v1::Route) -> Result<RouteWalk, Status> {
    let scan_index = world
        .scan_index(&r.scan)
        .ok_or_else(|| Status::not_found(format!("routes[{i}].scan {:?} is not served", r.scan)))?;
    let scan = world.scan(scan_index);
    if r.path.is_empty() {
        return Err(Status::invalid_argument(format!("routes[{i}].path: empty")));
    }
    if r.path.len() > MAX_ROUTE_LEN {
        return Err(Status::invalid_argument(format!(
            "routes[{i}].path: {} viewpoints, more than {MAX_ROUTE_LEN}",
            r.path.len()
        )));
    }
    let mut path = Vec::with_capacity(r.path.len());
    for (j, v) in r.path.iter().enumerate() {
        let local = scan.index_of(v).ok_or_else(|| {
            Status::not_found(format!("routes[{i}].path[{j}] {v:?} is not in scan {}", r.scan))
        })?;
        if let Some(&from) = path.last() {
            let step = world.candidates(scan_index, from).iter().any(|c| c.to == local);
            if !step && !scan.is_edge(from, local) {
                return Err(Status::invalid_argument(format!(
                    "routes[{i}].path[{j}]: {v} is not reachable in one step from {} (the path must be a walk)",
                    r.path[j - 1]
                )));
            }
        }
        path.push(local);
    }
    if !r.heading.is_finite() {
        return Err(Status::invalid_argument(format!(
            "routes[{i}].heading {}: must be a finite number of radians",
            r.heading
        )));
    }
    Ok(RouteWalk {
        scan: scan_index,
        path,
        heading: r.heading,
    })
}

impl SpeakerService {
    fn check(
        &self,
        r: &v1::SpeakRequest,
    ) -> Result<(Vec<RouteWalk>, Option<EnvironmentDraw>, Decoding), Status> {
        if r.routes.is_empty() {
            return Err(Status::invalid_argument("routes: empty request"));
        }
        let most = 4 * self.max_batch;
        if r.routes.len() > most {
            return Err(Status::invalid_argument(format!(
                "routes: {} routes, more than --max-batch × 4 = {most}",
                r.routes.len()
            )));
        }
        let routes = r
            .routes
            .iter()
            .enumerate()
            .map(|(i, route)| check_route(&self.world, i, route))
            .collect::<Result<Vec<_>, _>>()?;
        let draw = match &r.draw {
            None => None,
            Some(d) => {
                let draw = proto::draw_from_wire(d, "draw.kind")
                    .map_err(|e| Status::invalid_argument(e.to_string()))?;
                if !(0.0..1.0).contains(&draw.p) {
                    return Err(Status::invalid_argument(format!(
                        "draw.p {}: must be in [0, 1)",
                        draw.p
                    )));
                }
                Some(draw)
            }
        };
        let decoding = match v1::SpeakDecoding::try_from(r.decoding) {
            Ok(v1::SpeakDecoding::Unspecified | v1::SpeakDecoding::Greedy) => Decoding::Greedy,
            Ok(v1::SpeakDecoding::Sample) => {
                if !(r.temperature.is_finite() && r.temperature > 0.0) {
                    return Err(Status::invalid_argument(format!(
                        "temperature {}: sampling needs a finite positive temperature",
                        r.temperature
                    )));
                }
                Decoding::Sample {
                    temperature: r.temperature,
                    seed: r.seed,
                }
            }
            Ok(v1::SpeakDecoding::Beam) => {
                if !(1..=MAX_BEAM).contains(&r.beam) {
                    return Err(Status::invalid_argument(format!(
                        "beam {}: must be in 1..={MAX_BEAM}",
                        r.beam
                    )));
                }
                Decoding::Beam(r.beam as usize)
            }
            Err(_) => {
                return Err(Status::invalid_argument(format!(
                    "decoding {}: unknown value",
                    r.decoding
                )));
            }
        };
        Ok((routes, draw, decoding))
    }

    async fn answer(&self, r: v1::SpeakRequest) -> Result<v1::SpeakReply, Status> {
        let (routes, draw, decoding) = self.check(&r)?;
        let (reply, written) = oneshot::channel();
        let job = Job {
            isolated: r.isolated,
            routes,
            draw,
            decoding,
            reply,
        };
        self.queue.admit(job)?;
        let written = written
            .await
            .map_err(|_| Status::internal("the speaker failed on this request (see its log)"))?;
        Ok(v1::SpeakReply {
            instructions: written
                .into_iter()
                .map(|w| v1::Instruction {
                    text: actor::speak::text(&self.vocab, &w.tokens),
                    tokens: w.tokens,
                    log_prob: w.log_prob,
                })
                .collect(),
            model_version: self.version.clone(),
        })
    }
}

#[tonic::async_trait]
impl Speaker for SpeakerService {
    async fn speak(&self, request: Request<v1::SpeakRequest>) -> Result<Response<v1::SpeakReply>, Status> {
        let arrived = Instant::now();
        let r = request.into_inner();
        let span = tracing::info_span!("speak", routes = r.routes.len());
        let answer = {
            let _guard = span.enter();
            tracing::debug!("request");
            drop(_guard);
            self.answer(r).await
        };
        let code = answer.as_ref().map_or_else(|s| s.code(), |_| tonic::Code::Ok);
        self.metrics.answered(arrived, code);
        if let Err(s) = &answer {
            let _guard = span.enter();
            tracing::info!(code = ?s.code(), "refused: {}", s.message());
        }
        answer.map(Response::new)
    }
}

/// The speaker on its thread.
struct Model {
    speaker: model::checkpoint::LoadedSpeaker,
    featurizer: Featurizer,
}

/// Decodes one group of jobs that share a decode, `max_batch` routes at a time, and
/// answers each.
fn decode_group(model: &Model, world: &World, group: Vec<Job>, max_batch: usize, metrics: &ServiceMetrics) {
    let first = &group[0];
    let noise = first
        .draw
        .map_or(FeatureNoise::Clean, |d| d.speaker_noise(model.featurizer.dim()));
    let decoding = first.decoding;
    let routes: Vec<RouteWalk> = group.iter().flat_map(|j| j.routes.iter().cloned()).collect();
    for chunk in routes.chunks(max_batch) {
        metrics.batch_size.observe(chunk.len() as f64);
    }
    let clock = Instant::now();
    let written = actor::speak::write_instructions(
        &model.speaker.speaker,
        &model.featurizer,
        world,
        &routes,
        &noise,
        decoding,
        max_batch,
    );
    metrics.step.observe(clock.elapsed().as_secs_f64());
    let mut written = match written {
        Ok(w) => w.into_iter(),
        Err(e) => {
            // Checked on admission: dropping the senders answers INTERNAL.
            tracing::error!("a checked request failed to featurize: {e}");
            return;
        }
    };
    for job in group {
        let mine: Vec<Written> = written.by_ref().take(job.routes.len()).collect();
        let _ = job.reply.send(mine);
    }
}

fn run_model(
    model: Model,
    world: &World,
    jobs: channel::Receiver<Job>,
    settings: &ServeSettings,
    metrics: &ServiceMetrics,
) {
    let mut answered = 0u64;
    while let Ok(first) = jobs.recv() {
        let mut arrived = vec![first];
        let mut routes = arrived[0].routes.len();
        let deadline = Instant::now() + settings.max_wait;
        while routes < settings.max_batch {
            match jobs.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(j) => {
                    routes += j.routes.len();
                    arrived.push(j);
                }
                Err(_) => break,
            }
        }
        metrics.queue_depth.dec_by(arrived.len() as i64);
        // Callers gone while queued are not decoded.
        arrived.retain(|j| !j.reply.is_closed());
        // Groups in order of their first arrival.
        let mut groups: Vec<(Option<BatchKey>, Vec<Job>)> = Vec::new();
        for job in arrived {
            let key = batch_key(&job);
            match groups.iter_mut().find(|(k, _)| key.is_some() && *k == key) {
                Some((_, g)) => g.push(job),
                None => groups.push((key, vec![job])),
            }
        }
        for (_, group) in groups {
            answered += group.len() as u64;
            decode_group(&model, world, group, settings.max_batch, metrics);
        }
        if settings.kill_model_after.is_some_and(|n| answered >= n) {
            panic!("test hook: the model thread is killed after {answered} requests");
        }
    }
}

/// Loads the speaker checkpoint and serves until SIGTERM or SIGINT, then drains.
pub fn serve(settings: ServeSettings) -> Result<()> {
    let store = FeatureStore::open(&sim::features::store_path(
        settings.features.as_deref(),
        &settings.data_dir,
    )?)?;
    let world = Arc::new(World::load(&settings.data_dir)?);
    let speaker =
        model::checkpoint::load_speaker(&settings.checkpoint, store.dim() as i64, settings.device, None)
            .with_context(|| format!("loading speaker checkpoint {}", settings.checkpoint.display()))?;
    let featurizer = speaker.featurizer(&store, &world, settings.device)?;
    drop(store);
    let version = serving::model_version(&settings.checkpoint, speaker.manifest.iteration)?;
    let metrics = ServiceMetrics::new("envdrop_speaker");
    if let Some(addr) = settings.metrics_addr {
        metrics.export(addr)?;
    }
    let life = Life::new();
    let (queue, jobs) = Admission::new(settings.queue, metrics.clone(), Arc::clone(&life), "speaker");
    let service = SpeakerService {
        world: world.clone(),
        vocab: Arc::new(speaker.manifest.vocab.clone()),
        max_batch: settings.max_batch,
        version: version.clone(),
        queue,
        metrics: metrics.clone(),
    };
    tracing::info!(%version, scans = world.scans().len(), "speaker model loaded");
    let model = Model { speaker, featurizer };
    std::thread::scope(|scope| -> Result<()> {
        let model_settings = settings.clone();
        let model_world = world.clone();
        let model_metrics = metrics.clone();
        let model_thread = serving::worker::spawn(scope, "speaker-model", &life, move || {
            run_model(model, &model_world, jobs, &model_settings, &model_metrics)
        })?;
        let speaker = SpeakerServer::new(service)
            .max_decoding_message_size(serving::MAX_MESSAGE)
            .max_encoding_message_size(serving::MAX_MESSAGE);
        let served = serving::serve(
            settings.listen,
            "speaker",
            "vln.v1.Speaker",
            tonic::service::Routes::new(speaker),
            settings.exit_with_parent,
            &life,
            &settings.security,
        );
        model_thread
            .join()
            .map_err(|_| anyhow::anyhow!("the model thread panicked"))?;
        tracing::info!("speaker stopped");
        served
    })
}
