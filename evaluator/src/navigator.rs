//! `evaluator serve`: `vln.v1.Navigator` over one follower, with continuous batching.
//!
//! The follower lives on three model threads (each with its own copy of the weights: tch
//! tensors are not `Sync`). Requests are checked on the network threads (scan, viewpoint,
//! heading, instruction, step limit) and queued; the encoding thread encodes whatever has
//! arrived, together, while the stepping thread runs one batched decoder step after
//! another over every running episode. An encoded request joins the running batch at the
//! next step and leaves it when it stops, reaches its step limit, or its caller goes away
//! (deadline, cancellation): a late request never waits for a whole batch. When no
//! episode runs, the first arrival waits up to `--max-wait-ms` for others to start with.
//! Beam-search requests go to a lane of their own, the search thread (with the speaker
//! that rescores them), so a search never stalls the greedy episodes' steps. The threads
//! are tied to the service's health: if one dies, health turns NOT_SERVING and new
//! requests are UNAVAILABLE.
//!
//! Decoding is greedy, as `evaluator run` decodes, so the service's trajectories are the
//! local run's (`evaluator run --endpoint` checks it).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::mpsc as channel;
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use model::Vocab;
use model::batch::{Featurizer, pad_tokens};
use model::follower::{Context, DecoderState};
use proto::v1;
use proto::v1::navigator_server::{Navigator, NavigatorServer};
use serving::ServiceMetrics;
use serving::worker::{Admission, Life};
use sim::World;
use sim::env::{Action, BatchEnv, EnvConfig, EpisodeStart};
use sim::features::FeatureStore;
use tch::{Device, Kind, Tensor};
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};
use tracing::Instrument;

/// What `evaluator serve` does, as a value.
#[derive(Debug, Clone)]
pub struct ServeSettings {
    pub checkpoint: PathBuf,
    pub data_dir: PathBuf,
    pub features: Option<PathBuf>,
    pub listen: SocketAddr,
    /// Most episodes in one model step.
    pub max_batch: usize,
    /// How long an arrival at an idle server waits for company.
    pub max_wait: Duration,
    /// Most requests admitted and waiting; beyond, RESOURCE_EXHAUSTED.
    pub queue: usize,
    /// Largest `max_steps` a request may ask for.
    pub max_steps_cap: u16,
    pub device: Device,
    pub metrics_addr: Option<SocketAddr>,
    /// The speaker that rescores beam-search requests, and its weight.
    pub speaker: Option<PathBuf>,
    pub speaker_weight: f64,
    /// Test hook: the stepping thread panics once this many episodes have ended.
    pub kill_model_after: Option<u64>,
    /// Test hook: each beam search first waits this long (a long search that holds no core).
    pub search_pause: Option<Duration>,
    /// Who may call: TLS and the token.
    pub security: serving::security::ServerSecurity,
}

/// One admitted episode, checked: indices into the world and the vocabulary.
#[derive(Debug)]
struct Job {
    start: EpisodeStart,
    tokens: Vec<i64>,
    max_steps: u16,
    /// Beam search with this many finished routes instead of greedy steps.
    beam: Option<usize>,
    request_id: String,
    events: mpsc::Sender<Result<v1::NavigateStep, Status>>,
}

/// What the network threads need: the world and vocabulary to check requests against,
/// and the queue to the model thread.
#[derive(Debug, Clone)]
pub struct NavigatorService {
    world: Arc<World>,
    vocab: Arc<Vocab>,
    default_max_steps: u16,
    max_steps_cap: u16,
    /// Greedy requests, to the encoding thread.
    queue: Admission<Job>,
    /// Beam-search requests, to the search thread: their own lane from admission on.
    searches: Admission<Job>,
    metrics: Arc<ServiceMetrics>,
}

impl NavigatorService {
    /// Checks a request; every refusal names the field.
    #[allow(clippy::type_complexity)]
    fn check(&self, r: &v1::NavigateRequest) -> Result<(EpisodeStart, Vec<i64>, u16, Option<usize>), Status> {
        let scan_index = self
            .world
            .scan_index(&r.scan)
            .ok_or_else(|| Status::not_found(format!("scan {:?} is not served", r.scan)))?;
        let scan = self.world.scan(scan_index);
        let start = scan.index_of(&r.start_viewpoint).ok_or_else(|| {
            Status::not_found(format!(
                "start_viewpoint {:?} is not in scan {}",
                r.start_viewpoint, r.scan
            ))
        })?;
        if !r.heading.is_finite() {
            return Err(Status::invalid_argument(format!(
                "heading {}: must be a finite number of radians",
                r.heading
            )));
        }
        let encoded = self.vocab.encode(&r.instruction);
        let words = encoded.tokens.len() - 1; // without <EOS>
        if words == 0 {
            return Err(Status::invalid_argument("instruction: empty"));
        }
        if encoded.unknown == words {
            return Err(Status::invalid_argument(format!(
                "instruction: none of its {words} words is in the model's vocabulary"
            )));
        }
        let max_steps = match r.max_steps {
            None => self.default_max_steps,
            Some(n) if n >= 1 && n <= u32::from(self.max_steps_cap) => n as u16,
            Some(n) => {
                return Err(Status::invalid_argument(format!(
                    "max_steps {n}: must be in 1..={}",
                    self.max_steps_cap
                )));
            }
        };
        let beam = match v1::NavigateDecoding::try_from(r.decoding) {
            Ok(v1::NavigateDecoding::Unspecified | v1::NavigateDecoding::Greedy) => None,
            Ok(v1::NavigateDecoding::Beam) => match r.beam {
                0 => Some(crate::beam::DEFAULT_WIDTH),
                k if k <= crate::beam::MAX_WIDTH => Some(k as usize),
                k => {
                    return Err(Status::invalid_argument(format!(
                        "beam {k}: must be in 1..={} (0: {})",
                        crate::beam::MAX_WIDTH,
                        crate::beam::DEFAULT_WIDTH
                    )));
                }
            },
            Err(_) => {
                return Err(Status::invalid_argument(format!(
                    "decoding {}: unknown value",
                    r.decoding
                )));
            }
        };
        let start = EpisodeStart {
            scan: scan_index,
            start,
            goal: start,
            heading: r.heading,
        };
        Ok((start, encoded.tokens, max_steps, beam))
    }

    /// Checks and queues a request; the receiver gets one message per step.
    fn admit(
        &self,
        r: &v1::NavigateRequest,
    ) -> Result<mpsc::Receiver<Result<v1::NavigateStep, Status>>, Status> {
        let (start, tokens, max_steps, beam) = self.check(r)?;
        // Room for every step an episode can take: the model thread never waits on a reader.
        let (events, receiver) = mpsc::channel(max_steps as usize + 1);
        let job = Job {
            start,
            tokens,
            max_steps,
            beam,
            request_id: r.request_id.clone(),
            events,
        };
        match job.beam {
            Some(_) => self.searches.admit(job)?,
            None => self.queue.admit(job)?,
        }
        Ok(receiver)
    }
}

type StepStream = Pin<Box<dyn Stream<Item = Result<v1::NavigateStep, Status>> + Send>>;

/// Collects an episode's steps into the unary reply.
async fn collect(
    mut steps: mpsc::Receiver<Result<v1::NavigateStep, Status>>,
) -> Result<v1::NavigateReply, Status> {
    let mut reply = v1::NavigateReply::default();
    while let Some(step) = steps.recv().await {
        let step = step?;
        reply.trajectory.extend(step.points);
        reply.steps.extend(step.decision);
        reply.model_version = step.model_version;
        if step.stop_reason != v1::StopReason::Unspecified as i32 {
            reply.stop_reason = step.stop_reason;
            return Ok(reply);
        }
    }
    Err(Status::unavailable(
        "the navigator stopped before the episode ended",
    ))
}

#[tonic::async_trait]
impl Navigator for NavigatorService {
    async fn navigate(
        &self,
        request: Request<v1::NavigateRequest>,
    ) -> Result<Response<v1::NavigateReply>, Status> {
        let arrived = Instant::now();
        let r = request.into_inner();
        let span = tracing::info_span!("navigate", request_id = %r.request_id, scan = %r.scan);
        // The span is entered for each poll, never held across an await.
        async move {
            let answer = match self.admit(&r) {
                Ok(steps) => collect(steps).await.map(|mut reply| {
                    reply.request_id = r.request_id.clone();
                    reply
                }),
                Err(e) => Err(e),
            };
            let code = answer.as_ref().map_or_else(|s| s.code(), |_| tonic::Code::Ok);
            self.metrics.answered(arrived, code);
            match &answer {
                Ok(reply) => tracing::debug!(steps = reply.steps.len(), "answered"),
                Err(s) => tracing::info!(code = ?s.code(), "refused: {}", s.message()),
            }
            answer.map(Response::new)
        }
        .instrument(span)
        .await
    }

    type NavigateStreamStream = StepStream;

    async fn navigate_stream(
        &self,
        request: Request<v1::NavigateRequest>,
    ) -> Result<Response<StepStream>, Status> {
        let arrived = Instant::now();
        let r = request.into_inner();
        let steps = self.admit(&r).inspect_err(|s| {
            self.metrics.answered(arrived, s.code());
            tracing::info!(request_id = %r.request_id, code = ?s.code(), "refused: {}", s.message());
        })?;
        let metrics = self.metrics.clone();
        let (out, stream) = mpsc::channel(16);
        // Forwards each step as it comes; counted when the last has gone out. A caller
        // that leaves closes `out`, and with it the model's channel, at the next step.
        tokio::spawn(async move {
            let mut steps = steps;
            while let Some(step) = steps.recv().await {
                if out.send(step).await.is_err() {
                    break;
                }
            }
            metrics.answered(arrived, tonic::Code::Ok);
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(stream),
        )))
    }
}

/// The follower on the stepping thread, and what it needs to step episodes.
struct Model {
    agent: crate::Agent,
    featurizer: Featurizer,
    version: String,
}

/// The follower on the search thread, with the speaker that rescores its searches (its
/// features and weight).
struct Searcher {
    agent: crate::Agent,
    featurizer: Featurizer,
    version: String,
    speaker: Option<(model::checkpoint::LoadedSpeaker, Featurizer, f64)>,
}

/// The search thread: the beam-search requests queued so far (at most `--max-batch`),
/// searched together, until the service is gone.
fn run_searches(
    searcher: Searcher,
    world: &World,
    jobs: channel::Receiver<Job>,
    max_batch: usize,
    pause: Option<Duration>,
    metrics: &ServiceMetrics,
) {
    let rescorer = searcher
        .speaker
        .as_ref()
        .map(|(loaded, f, weight)| crate::beam::Rescorer {
            speaker: &loaded.speaker,
            featurizer: f,
            weight: *weight,
        });
    while let Ok(first) = jobs.recv() {
        let mut batch = vec![first];
        while batch.len() < max_batch {
            match jobs.try_recv() {
                Ok(j) => batch.push(j),
                Err(_) => break,
            }
        }
        metrics.queue_depth.dec_by(batch.len() as i64);
        // Callers gone while queued are not searched.
        batch.retain(|j| !j.events.is_closed());
        if let Some(pause) = pause {
            std::thread::sleep(pause);
        }
        search(
            &searcher.agent,
            &searcher.featurizer,
            rescorer.as_ref(),
            world,
            &batch,
            &searcher.version,
        );
    }
}

/// Beam-search requests, searched together; each answered with one message: the whole
/// walk as its points, no step decisions (a search has no single sequence of them).
fn search(
    agent: &crate::Agent,
    featurizer: &Featurizer,
    rescorer: Option<&crate::beam::Rescorer<'_>>,
    world: &World,
    jobs: &[Job],
    version: &str,
) {
    let policy = actor::Policy {
        follower: &agent.follower,
        featurizer,
        vocab: agent.vocab(),
    };
    let mut widths: Vec<usize> = jobs.iter().filter_map(|j| j.beam).collect();
    widths.sort_unstable();
    widths.dedup();
    let mut env = BatchEnv::new(world, EnvConfig::default());
    for k in widths {
        let mine: Vec<&Job> = jobs
            .iter()
            .filter(|j| j.beam == Some(k) && !j.events.is_closed())
            .collect();
        let episodes: Vec<actor::EpisodeInput> = mine
            .iter()
            .map(|j| actor::EpisodeInput {
                instr_id: j.request_id.clone(),
                start: j.start,
                tokens: j.tokens.clone(),
            })
            .collect();
        let results = crate::beam::search(policy, world, &mut env, &episodes, k, rescorer);
        for (job, result) in mine.into_iter().zip(results) {
            let message = v1::NavigateStep {
                step: 0,
                decision: None,
                points: result
                    .trajectory
                    .into_iter()
                    .map(|(viewpoint, heading, elevation)| v1::TrajectoryPoint {
                        viewpoint,
                        heading,
                        elevation,
                    })
                    .collect(),
                stop_reason: v1::StopReason::Stop as i32,
                model_version: version.to_owned(),
            };
            let _ = job.events.try_send(Ok(message));
        }
    }
}

/// An episode in the running batch.
struct Running {
    job: Job,
    steps: u16,
    started: bool,
}

/// Arrivals encoded together, waiting to join the running batch.
struct Encoded {
    jobs: Vec<Job>,
    context: Context,
    state: DecoderState,
}

impl Encoded {
    /// Splits off the first `n` rows (as a batch of their own).
    fn split_first(&mut self, n: usize) -> Encoded {
        let device = self.context.words.device();
        let rows = |r: std::ops::Range<usize>| {
            Tensor::from_slice(&r.map(|i| i as i64).collect::<Vec<_>>()).to_device(device)
        };
        let (head, tail) = (rows(0..n), rows(n..self.jobs.len()));
        let first = Encoded {
            jobs: self.jobs.drain(..n).collect(),
            context: self.context.select(&head),
            state: self.state.select(&head),
        };
        self.context = self.context.select(&tail);
        self.state = self.state.select(&tail);
        first
    }
}

fn point(scan: &sim::graph::Scan, p: &sim::env::TrajectoryPoint) -> v1::TrajectoryPoint {
    v1::TrajectoryPoint {
        viewpoint: scan.viewpoint_id(p.viewpoint).to_owned(),
        heading: p.heading,
        elevation: p.elevation,
    }
}

/// The encoding thread: takes what has been queued (at most `--max-batch`; at an idle
/// server, waiting up to `--max-wait-ms` for company), encodes the instructions together
/// and hands them to the stepping thread. The Bi-LSTM's cost is its sequential length
/// more than its batch, so it runs beside the steps, and its batches grow by themselves
/// while one is being encoded.
fn run_encoder(
    agent: crate::Agent,
    jobs: channel::Receiver<Job>,
    encoded: channel::SyncSender<Encoded>,
    settings: &ServeSettings,
    running: &AtomicI64,
    metrics: &ServiceMetrics,
) {
    let device = settings.device;
    while let Ok(first) = jobs.recv() {
        let mut arrivals = vec![first];
        let idle = running.load(Ordering::SeqCst) == 0;
        let deadline = Instant::now() + if idle { settings.max_wait } else { Duration::ZERO };
        while arrivals.len() < settings.max_batch {
            match jobs.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(j) => arrivals.push(j),
                Err(_) => break,
            }
        }
        metrics.queue_depth.dec_by(arrivals.len() as i64);
        // Callers gone while queued (deadline, cancellation) are not encoded.
        arrivals.retain(|j| !j.events.is_closed());
        if arrivals.is_empty() {
            continue;
        }
        let tokens: Vec<&[i64]> = arrivals.iter().map(|j| j.tokens.as_slice()).collect();
        let (tokens, lengths) = pad_tokens(&tokens, device);
        let (context, state) = tch::no_grad(|| agent.follower.encode(&tokens, &lengths, None));
        let batch = Encoded {
            jobs: arrivals,
            context,
            state,
        };
        if encoded.send(batch).is_err() {
            return;
        }
    }
}

/// The stepping thread: joins encoded arrivals to the running batch, steps every running
/// episode, answers, until the encoder is gone and the last episode has ended.
fn run_steps(
    model: Model,
    world: &World,
    encoded: channel::Receiver<Encoded>,
    settings: &ServeSettings,
    running_count: &AtomicI64,
    metrics: &ServiceMetrics,
) {
    let Model {
        agent,
        featurizer,
        version,
    } = model;
    // Episodes answered to their end (for the test hook).
    let mut ended = 0u64;
    let device = featurizer.device();
    let mut env = BatchEnv::new(
        world,
        EnvConfig {
            max_steps: settings.max_steps_cap,
            ..Default::default()
        },
    );
    let mut running: Vec<Running> = Vec::new();
    let mut context: Option<Context> = None;
    let mut state: Option<DecoderState> = None;
    let mut waiting: Option<Encoded> = None;
    let mut open = true;
    loop {
        // Admission: block when idle, else take what the encoder has ready, up to the
        // batch's room.
        if running.is_empty() && waiting.is_none() {
            if !open {
                return;
            }
            match encoded.recv() {
                Ok(e) => waiting = Some(e),
                Err(_) => return,
            }
        }
        let mut joining: Vec<Encoded> = Vec::new();
        let mut room = settings.max_batch - running.len();
        while room > 0 {
            let mut next = match waiting.take() {
                Some(e) => e,
                None => match encoded.try_recv() {
                    Ok(e) => e,
                    Err(channel::TryRecvError::Empty) => break,
                    Err(channel::TryRecvError::Disconnected) => {
                        open = false;
                        break;
                    }
                },
            };
            if next.jobs.len() > room {
                let first = next.split_first(room);
                waiting = Some(next);
                next = first;
            }
            room -= next.jobs.len();
            joining.push(next);
        }
        for batch in joining {
            // Callers gone while being encoded never start.
            let live: Vec<i64> = (0..batch.jobs.len() as i64)
                .filter(|&i| !batch.jobs[i as usize].events.is_closed())
                .collect();
            let (c, s, jobs) = if live.len() == batch.jobs.len() {
                (batch.context, batch.state, batch.jobs)
            } else {
                let index = Tensor::from_slice(&live).to_device(device);
                let jobs = batch
                    .jobs
                    .into_iter()
                    .enumerate()
                    .filter(|(i, _)| live.contains(&(*i as i64)))
                    .map(|(_, j)| j)
                    .collect();
                (batch.context.select(&index), batch.state.select(&index), jobs)
            };
            if jobs.is_empty() {
                continue;
            }
            for j in &jobs {
                env.join(j.start).expect("checked on admission");
            }
            context = Some(match context.take() {
                Some(old) => Context::cat(&[&old, &c]),
                None => c,
            });
            state = Some(match state.take() {
                Some(old) => DecoderState::cat(&[&old, &s]),
                None => s,
            });
            running.extend(jobs.into_iter().map(|job| Running {
                job,
                steps: 0,
                started: false,
            }));
        }
        running_count.store(running.len() as i64, Ordering::SeqCst);
        let (Some(c), Some(s)) = (&context, &state) else {
            continue;
        };
        // One step of every running episode.
        let b = running.len();
        metrics.batch_size.observe(b as f64);
        let alive: Vec<usize> = (0..b).collect();
        let clock = Instant::now();
        let (input, _) = featurizer.step_input(&env, &alive, &mut model::batch::NoiseState::clean());
        let (next, logits) = tch::no_grad(|| agent.follower.step(c, s, &input, None));
        let k = logits.size()[1] as usize;
        let chosen = Vec::<i64>::try_from(logits.argmax(1, false).to_device(Device::Cpu)).expect("argmax");
        let probs = Vec::<f32>::try_from(logits.softmax(1, Kind::Float).to_device(Device::Cpu).view([-1]))
            .expect("probabilities");
        let mut actions = Vec::with_capacity(b);
        let mut decisions = Vec::with_capacity(b);
        for i in 0..b {
            let o = env.observations()[i];
            let count = o.candidate_count as usize;
            let scan = world.scan(o.scan);
            let mut candidates: Vec<String> = env
                .candidates(i)
                .iter()
                .map(|c| scan.viewpoint_id(c.to).to_owned())
                .collect();
            candidates.push(String::new());
            decisions.push(v1::StepDecision {
                candidates,
                probabilities: probs[i * k..i * k + count + 1].to_vec(),
                chosen: chosen[i] as u32,
            });
            actions.push(Action::from_index(chosen[i] as usize, count).unwrap_or(Action::Stop));
        }
        env.step(&actions)
            .expect("actions are the model's own candidates");
        metrics.step.observe(clock.elapsed().as_secs_f64());
        let mut keep = Vec::with_capacity(b);
        for (i, (r, decision)) in running.iter_mut().zip(decisions).enumerate() {
            let o = env.observations()[i];
            let scan = world.scan(o.scan);
            let trajectory = env.trajectory(i);
            let mut points = Vec::new();
            if !r.started {
                points.push(point(scan, &trajectory[0]));
                r.started = true;
            }
            let moved = matches!(actions[i], Action::Move(_));
            if moved {
                points.push(point(scan, trajectory.last().expect("a start")));
            }
            r.steps += 1;
            let stop = if !moved {
                v1::StopReason::Stop
            } else if r.steps >= r.job.max_steps || o.done {
                v1::StopReason::MaxSteps
            } else {
                v1::StopReason::Unspecified
            };
            let message = v1::NavigateStep {
                step: u32::from(r.steps - 1),
                decision: Some(decision),
                points,
                stop_reason: stop as i32,
                model_version: version.clone(),
            };
            let delivered = r.job.events.try_send(Ok(message)).is_ok();
            if delivered && stop == v1::StopReason::Unspecified {
                keep.push(i);
            } else {
                ended += 1;
            }
        }
        if settings.kill_model_after.is_some_and(|n| ended >= n) {
            panic!("test hook: the stepping thread is killed after {ended} episodes");
        }
        if keep.len() < b {
            env.retain(&keep);
            let survivors: Vec<Running> = running
                .drain(..)
                .enumerate()
                .filter(|(i, _)| keep.binary_search(i).is_ok())
                .map(|(_, r)| r)
                .collect();
            running = survivors;
            running_count.store(running.len() as i64, Ordering::SeqCst);
            if keep.is_empty() {
                context = None;
                state = None;
                continue;
            }
            let index =
                Tensor::from_slice(&keep.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(device);
            context = Some(c.select(&index));
            state = Some(next.select(&index));
        } else {
            state = Some(next);
        }
    }
}

/// Loads the checkpoint and serves until SIGTERM or SIGINT, then drains: the server stops
/// taking connections, in-flight episodes finish, and the model thread ends last.
pub fn serve(settings: ServeSettings) -> Result<()> {
    let store = FeatureStore::open(&sim::features::store_path(
        settings.features.as_deref(),
        &settings.data_dir,
    )?)?;
    let world = Arc::new(World::load(&settings.data_dir)?);
    let agent = crate::load_agent(&settings.checkpoint, store.dim(), settings.device)
        .with_context(|| format!("loading checkpoint {}", settings.checkpoint.display()))?;
    let orientation = agent.manifest.follower.orientation as usize;
    let featurizer = Featurizer::new(&store, &world, orientation, settings.device)?;
    let search_featurizer = Featurizer::new(&store, &world, orientation, settings.device)?;
    let speaker = match &settings.speaker {
        Some(dir) => {
            let (loaded, featurizer) =
                crate::load_rescorer(dir, &store, &world, settings.device, agent.vocab())?;
            Some((loaded, featurizer, settings.speaker_weight))
        }
        None => None,
    };
    drop(store);
    let default_max_steps = crate::checkpoint_max_steps(&agent.manifest);
    anyhow::ensure!(
        default_max_steps <= settings.max_steps_cap,
        "the checkpoint's step limit {default_max_steps} is above --max-steps-cap {}",
        settings.max_steps_cap
    );
    let version = serving::model_version(&settings.checkpoint, agent.manifest.iteration)?;
    let vocab = Arc::new(agent.manifest.vocab.clone());
    let metrics = ServiceMetrics::new("envdrop_navigator");
    if let Some(addr) = settings.metrics_addr {
        metrics.export(addr)?;
    }
    let life = Life::new();
    let (queue, jobs) = Admission::new(settings.queue, metrics.clone(), Arc::clone(&life), "navigator");
    let (searches, search_jobs) = Admission::new(
        settings.queue,
        metrics.clone(),
        Arc::clone(&life),
        "navigator's search",
    );
    let service = NavigatorService {
        world: world.clone(),
        vocab,
        default_max_steps,
        max_steps_cap: settings.max_steps_cap,
        queue,
        searches,
        metrics: metrics.clone(),
    };
    tracing::info!(%version, scans = world.scans().len(), "navigator model loaded");
    // Three copies of the follower: one encodes arrivals while another steps, and a third
    // searches beams.
    let encoder_agent = agent.duplicate()?;
    let searcher = Searcher {
        agent: agent.duplicate()?,
        featurizer: search_featurizer,
        version: version.clone(),
        speaker,
    };
    let model = Model {
        agent,
        featurizer,
        version,
    };
    let running = AtomicI64::new(0);
    std::thread::scope(|scope| -> Result<()> {
        let (encoded_tx, encoded_rx) = channel::sync_channel(2);
        let (encoder_settings, step_settings) = (settings.clone(), settings.clone());
        let (step_world, search_world) = (world.clone(), world.clone());
        let (encoder_metrics, step_metrics, search_metrics) =
            (metrics.clone(), metrics.clone(), metrics.clone());
        let running = &running;
        let encoder_thread = serving::worker::spawn(scope, "navigator-encode", &life, move || {
            run_encoder(
                encoder_agent,
                jobs,
                encoded_tx,
                &encoder_settings,
                running,
                &encoder_metrics,
            )
        })?;
        let model_thread = serving::worker::spawn(scope, "navigator-step", &life, move || {
            run_steps(
                model,
                &step_world,
                encoded_rx,
                &step_settings,
                running,
                &step_metrics,
            )
        })?;
        let (search_batch, search_pause) = (settings.max_batch, settings.search_pause);
        let search_thread = serving::worker::spawn(scope, "navigator-search", &life, move || {
            run_searches(
                searcher,
                &search_world,
                search_jobs,
                search_batch,
                search_pause,
                &search_metrics,
            )
        })?;
        let navigator = NavigatorServer::new(service)
            .max_decoding_message_size(serving::MAX_MESSAGE)
            .max_encoding_message_size(serving::MAX_MESSAGE);
        let served = serving::serve(
            settings.listen,
            "navigator",
            "vln.v1.Navigator",
            tonic::service::Routes::new(navigator),
            false,
            &life,
            &settings.security,
        );
        // The service (and with it the queue's last sender) is gone: the encoder ends,
        // then the stepping thread finishes what is running and ends.
        encoder_thread
            .join()
            .map_err(|_| anyhow::anyhow!("the encoding thread panicked"))?;
        model_thread
            .join()
            .map_err(|_| anyhow::anyhow!("the stepping thread panicked"))?;
        search_thread
            .join()
            .map_err(|_| anyhow::anyhow!("the search thread panicked"))?;
        tracing::info!("navigator stopped");
        served
    })
}
