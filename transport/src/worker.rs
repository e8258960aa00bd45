//! The actor process's loop over any [`ActorLink`]: register (with the hashes of its
//! data), build the follower the learner describes, then take orders, fetch the snapshot
//! each names, roll out, submit. A learner that is unreachable or restarted is waited for
//! with backoff and joined again; a refusal (other data) ends the actor with its reason.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use actor::{EpisodeInput, Policy, RolloutSeeds, RolloutSpec, RolloutTimings};
use anyhow::{Context, Result, bail};
use model::batch::Featurizer;
use model::{Follower, FollowerConfig, Vocab};
use proto::WorkOrder;
use serde::{Deserialize, Serialize};
use sim::env::{EnvConfig, EpisodeStart, RewardKind};
use sim::features::FeatureStore;
use sim::{BatchEnv, World};
use tch::{Device, nn};

use crate::link::{ActorLink, Hello, LinkError};

/// What the learner tells an actor to build (`RegisterReply.config_json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActorConfig {
    pub follower: FollowerConfig,
    pub orientation: usize,
    pub max_steps: u16,
    pub reward: RewardKind,
    pub success_radius: f64,
    /// Back translation across processes: the speaker service to ask.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speaker: Option<crate::speaker::SpeakerUse>,
}

impl ActorConfig {
    pub fn env(&self) -> EnvConfig {
        EnvConfig {
            max_steps: self.max_steps,
            reward: self.reward,
            success_radius: self.success_radius,
        }
    }
}

#[derive(Debug, Clone)]
pub struct WorkerOptions {
    pub name: String,
    pub threads: u32,
    /// How long one request for an order waits.
    pub wait: Duration,
    /// Stop after this many submitted records (tests).
    pub max_orders: Option<u64>,
    /// The longest wait between two attempts to reach a learner that went away (the wait
    /// doubles from 100 ms up to this).
    pub retry_max: Duration,
    /// TLS and the token for the speaker service (the learner's link has its own).
    pub security: serving::security::ClientSecurity,
}

/// What a worker did.
#[derive(Debug, Clone, Copy, Default)]
pub struct WorkerReport {
    pub registrations: u64,
    pub submitted: u64,
    pub duplicates: u64,
    pub snapshots: u64,
    pub episode_steps: u64,
}

/// The episodes of `order` in `world`.
pub fn order_inputs(world: &World, order: &WorkOrder) -> Result<Vec<EpisodeInput>> {
    order
        .episodes
        .iter()
        .map(|e| {
            let scan = world.scan_index(&e.scan).with_context(|| {
                format!(
                    "order {}: episode {}: unknown scan {}",
                    order.id, e.instr_id, e.scan
                )
            })?;
            let local = |v: &str| {
                world.scan(scan).index_of(v).with_context(|| {
                    format!(
                        "order {}: episode {}: viewpoint {v} not in scan {}",
                        order.id, e.instr_id, e.scan
                    )
                })
            };
            Ok(EpisodeInput {
                instr_id: e.instr_id.clone(),
                start: EpisodeStart {
                    scan,
                    start: local(&e.start)?,
                    goal: local(&e.goal)?,
                    heading: e.heading,
                },
                tokens: e.tokens.clone(),
            })
        })
        .collect()
}

/// The spec an order asks for, acted with snapshot `version`.
pub fn order_spec(order: &WorkOrder, version: u64) -> RolloutSpec {
    RolloutSpec {
        feedback: order.feedback,
        train: true,
        seeds: RolloutSeeds::derive(order.seed),
        actor: order.slot,
        policy_version: version,
        environment: order.environment,
    }
}

fn backoff_sleep(backoff: &mut Duration, max: Duration, stop: &AtomicBool) {
    let until = std::time::Instant::now() + *backoff;
    while std::time::Instant::now() < until && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(20));
    }
    *backoff = (*backoff * 2).min(max);
}

/// Runs orders from `link` until `stop` is raised (or `max_orders` are done).
pub fn run(
    link: &mut dyn ActorLink,
    world: &World,
    store: &FeatureStore,
    options: &WorkerOptions,
    stop: &AtomicBool,
) -> Result<WorkerReport> {
    tch::set_num_threads(options.threads as i32);
    let hello = Hello {
        name: options.name.clone(),
        threads: options.threads,
        capabilities: vec!["il".into(), "rl".into(), "bt".into()],
        dataset_hash: crate::fingerprint::world_hash(world),
        feature_hash: crate::fingerprint::store_hash(store),
    };
    let mut report = WorkerReport::default();
    let first_backoff = Duration::from_millis(100).min(options.retry_max);
    let mut backoff = first_backoff;
    let vocab = Vocab::from_words(Vec::new());
    let mut timings = RolloutTimings::default();
    'session: while !stop.load(Ordering::Relaxed) {
        let welcome = match link.register(&hello) {
            Ok(w) => w,
            Err(LinkError::Refused(reason)) => bail!("the learner refused this actor: {reason}"),
            Err(LinkError::Finished) => break,
            Err(e) => {
                tracing::info!("waiting for the learner: {e}");
                backoff_sleep(&mut backoff, options.retry_max, stop);
                continue;
            }
        };
        backoff = first_backoff;
        report.registrations += 1;
        let config: ActorConfig =
            serde_json::from_str(&welcome.config_json).context("the learner's actor configuration")?;
        tracing::info!(actor = welcome.actor_id, run = %welcome.run, "registered");
        let vs = nn::VarStore::new(Device::Cpu);
        let follower = Follower::new(&vs.root(), config.follower.clone());
        let featurizer = Featurizer::new(store, world, config.orientation, Device::Cpu)?;
        let mut env = BatchEnv::new(world, config.env());
        let mut version: Option<u64> = None;
        let mut speaker: Option<crate::speaker::SpeakerLink> = None;
        loop {
            if stop.load(Ordering::Relaxed) || options.max_orders.is_some_and(|m| report.submitted >= m) {
                break 'session;
            }
            let order = match link.next_order(options.wait) {
                Ok(Some(o)) => {
                    tracing::debug!(order = o.id, "took");
                    o
                }
                Ok(None) => continue,
                Err(LinkError::Finished) => break 'session,
                Err(LinkError::StaleRun) => continue 'session,
                Err(e) => {
                    tracing::warn!("lost the learner: {e}");
                    backoff_sleep(&mut backoff, options.retry_max, stop);
                    continue 'session;
                }
            };
            if version.is_none_or(|v| v < order.policy_version) {
                match link.snapshot(order.policy_version) {
                    Ok(Some(s)) => {
                        s.load_into(&vs).context("loading the learner's snapshot")?;
                        version = Some(s.version);
                        report.snapshots += 1;
                    }
                    Ok(None) => {
                        tracing::warn!(order = order.id, "no snapshot {} yet", order.policy_version);
                        continue;
                    }
                    Err(LinkError::Finished) => break 'session,
                    Err(LinkError::StaleRun) => continue 'session,
                    Err(e) => {
                        tracing::warn!("snapshot: {e}");
                        backoff_sleep(&mut backoff, options.retry_max, stop);
                        continue 'session;
                    }
                }
            }
            let mut order = order;
            if order.speak {
                // Back translation: the instructions come from the speaker service.
                let spoken = match (&mut speaker, &config.speaker) {
                    (Some(link), _) => link.speak(&order),
                    (None, Some(to)) => {
                        crate::speaker::SpeakerLink::connect(to, &options.security).and_then(|mut link| {
                            let spoken = link.speak(&order);
                            speaker = Some(link);
                            spoken
                        })
                    }
                    (None, None) => Err(anyhow::anyhow!(
                        "order {}: back translation, but the learner named no speaker service",
                        order.id
                    )),
                };
                match spoken {
                    Ok(tokens) => {
                        for (e, t) in order.episodes.iter_mut().zip(tokens) {
                            e.tokens = t;
                        }
                    }
                    Err(e) => {
                        // The order is reassigned after --actor-timeout; the service may be back by then.
                        tracing::error!("{e:#}");
                        speaker = None;
                        continue;
                    }
                }
            }
            let inputs = match order_inputs(world, &order) {
                Ok(i) => i,
                Err(e) => {
                    // Cannot happen with matching hashes; the order is reassigned later.
                    tracing::error!("{e:#}");
                    continue;
                }
            };
            let policy = Policy {
                follower: &follower,
                featurizer: &featurizer,
                vocab: &vocab,
            };
            let spec = order_spec(&order, version.expect("a snapshot is loaded"));
            let rollout = tch::no_grad(|| actor::rollout(policy, &mut env, &inputs, spec, &mut timings));
            report.episode_steps += rollout
                .trajectory
                .episodes
                .iter()
                .map(|e| e.actions.len() as u64)
                .sum::<u64>();
            match link.submit(order.id, &rollout.trajectory) {
                Ok(duplicate) => {
                    report.submitted += 1;
                    report.duplicates += u64::from(duplicate);
                    tracing::debug!(order = order.id, duplicate, "submitted");
                }
                Err(LinkError::Finished) => break 'session,
                Err(LinkError::StaleRun) => continue 'session,
                Err(e) => {
                    tracing::warn!(order = order.id, "submitting: {e}");
                    backoff_sleep(&mut backoff, options.retry_max, stop);
                    continue 'session;
                }
            }
        }
    }
    Ok(report)
}

/// The `actor` binary's flags (also `learner actor`).
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "actor",
    version,
    about = "A rollout actor: runs the learner's work orders and submits the records"
)]
pub struct ActorOptions {
    /// The learner: iox://NAME (shared memory, same host) or grpc://HOST:PORT.
    #[arg(long, value_name = "URL")]
    pub learner: String,
    /// Dataset folder: the same navigation graphs as the learner's.
    #[arg(long, value_name = "DIR")]
    pub data_dir: std::path::PathBuf,
    /// Feature store (default: the one in DIR/features/).
    #[arg(long, value_name = "FILE")]
    pub features: Option<std::path::PathBuf>,
    /// libtorch threads.
    #[arg(long, default_value_t = 1)]
    pub threads: u32,
    /// Name in the learner's logs (default: host:pid).
    #[arg(long)]
    pub name: Option<String>,
    /// The longest wait, in seconds, between two attempts to reach a learner that went
    /// away or is not up yet (the wait doubles from 0.1 s up to this).
    #[arg(long, value_name = "SECONDS", default_value_t = 5.0)]
    pub retry_max: f64,
    /// Exit when the process that started this one is gone (local actors of a learner).
    #[arg(long, hide = true)]
    pub exit_with_parent: bool,
    /// TLS and the token, for the learner and the speaker service alike.
    #[command(flatten)]
    pub security: serving::security::ClientSecurityArgs,
}

/// Runs an actor process until SIGTERM/SIGINT.
pub fn main(options: &ActorOptions) -> Result<()> {
    cli::init_tracing();
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, std::sync::Arc::clone(&stop))
            .context("installing the signal handler")?;
    }
    if options.exit_with_parent {
        let parent = std::os::unix::process::parent_id();
        let stop = std::sync::Arc::clone(&stop);
        std::thread::spawn(move || {
            while std::os::unix::process::parent_id() == parent {
                std::thread::sleep(Duration::from_millis(200));
            }
            stop.store(true, Ordering::Relaxed);
        });
    }
    if !(options.retry_max > 0.0 && options.retry_max <= 3600.0) {
        bail!("--retry-max must be a number of seconds in (0, 3600]");
    }
    let security = serving::security::ClientSecurity::load(&options.security)?;
    let world = World::load(&options.data_dir)?;
    let features = sim::features::store_path(options.features.as_deref(), &options.data_dir)?;
    let store = FeatureStore::open(&features)?;
    let name = options
        .name
        .clone()
        .unwrap_or_else(|| format!("{}:{}", hostname(), std::process::id()));
    let mut link: Box<dyn ActorLink> = if let Some(name) = options.learner.strip_prefix("iox://") {
        Box::new(crate::iox::IoxLink::new(name)?)
    } else if ["grpc://", "grpcs://", "http://", "https://"]
        .iter()
        .any(|p| options.learner.starts_with(p))
    {
        Box::new(crate::grpc::GrpcLink::new(&options.learner, &security)?)
    } else {
        bail!(
            "--learner {}: expected iox://NAME, grpc://HOST:PORT or grpcs://HOST:PORT",
            options.learner
        );
    };
    let worker = WorkerOptions {
        name,
        threads: options.threads,
        wait: Duration::from_secs(1),
        max_orders: None,
        retry_max: Duration::from_secs_f64(options.retry_max),
        security,
    };
    let report = run(link.as_mut(), &world, &store, &worker, &stop)?;
    tracing::info!(
        submitted = report.submitted,
        duplicates = report.duplicates,
        registrations = report.registrations,
        episode_steps = report.episode_steps,
        "actor stopping"
    );
    Ok(())
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_owned())
        .unwrap_or_else(|_| "actor".into())
}
