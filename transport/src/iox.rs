//! The iceoryx2 transport, for actors on the learner's host: shared memory, no sockets.
//! Three publish–subscribe services of byte slices under `envdrop/NAME/`:
//!
//! - `snapshot`: the learner publishes each snapshot once (history 1, so an actor that
//!   joins late still gets the newest); every actor reads the same shared-memory sample
//!   in place, holding it until a newer one arrives (no copy out of shared memory).
//! - `requests`: actors → learner. `replies`: learner → actors, each addressed by the
//!   requesting actor's token.
//!
//! Every request and reply is a fixed header — magic `EDRP`, kind (u8), token (u64),
//! body length (u32), little-endian — then the body, a `vln.v1` message (the same
//! messages the gRPC service carries). The learner's side is a pump thread over the same
//! [`Intake`] the gRPC server uses. On start, both sides remove the resources of dead
//! iceoryx2 nodes (a process killed with kill -9), so a stale service never blocks a
//! restart.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use actor::Trajectory;
use anyhow::{Context, anyhow};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use prost::Message;
use proto::{WorkOrder, v1};

use crate::intake::Intake;
use crate::link::{ActorLink, Hello, LinkError, Welcome};
use crate::snapshot::{Snapshot, SnapshotView};

const MAGIC: [u8; 4] = *b"EDRP";
/// Bytes before a frame's body: magic, kind, token, body length.
pub const HEADER: usize = 4 + 1 + 8 + 4;
const MAX_ACTORS: usize = 64;

/// Message kinds.
pub mod kind {
    pub const REGISTER: u8 = 1;
    pub const NEXT_ORDER: u8 = 2;
    pub const SUBMIT: u8 = 3;
    pub const SNAPSHOT: u8 = 4;
    /// Reply: the snapshot of the version in the body (u64) is published.
    pub const SNAPSHOT_READY: u8 = 5;
    /// Reply: an error, body = code (u8) + UTF-8 message.
    pub const ERROR: u8 = 0xff;
}

/// One message on the iceoryx2 link: magic, kind, token (little endian), body length, body.
pub fn frame(kind: u8, token: u64, body: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER + body.len());
    out.extend_from_slice(&MAGIC);
    out.push(kind);
    out.extend_from_slice(&token.to_le_bytes());
    out.extend_from_slice(&(body.len() as u32).to_le_bytes());
    out.extend_from_slice(body);
    out
}

/// (kind, token, body) of a framed message, or why it is not one.
pub fn unframe(bytes: &[u8]) -> Result<(u8, u64, &[u8]), String> {
    if bytes.len() < HEADER || bytes[..4] != MAGIC {
        return Err(format!("not a framed message ({} bytes)", bytes.len()));
    }
    let token = u64::from_le_bytes(bytes[5..13].try_into().expect("8 bytes"));
    let len = u32::from_le_bytes(bytes[13..17].try_into().expect("4 bytes")) as usize;
    let body = bytes
        .get(HEADER..HEADER + len)
        .ok_or_else(|| format!("body of {len} bytes past the end ({} bytes)", bytes.len()))?;
    Ok((bytes[4], token, body))
}

/// The body of an ERROR reply: the error's code and its message.
pub fn error_body(e: &LinkError) -> Vec<u8> {
    let (code, message) = match e {
        LinkError::Refused(m) => (1u8, m.clone()),
        LinkError::StaleRun => (2, String::new()),
        LinkError::Unavailable(m) => (3, m.clone()),
        LinkError::Invalid(m) => (4, m.clone()),
        LinkError::Finished => (5, String::new()),
    };
    let mut body = vec![code];
    body.extend_from_slice(message.as_bytes());
    body
}

/// The error an ERROR reply's body carries (an unknown code reads as unavailable).
pub fn error_of(body: &[u8]) -> LinkError {
    let message = String::from_utf8_lossy(body.get(1..).unwrap_or_default()).into_owned();
    match body.first() {
        Some(1) => LinkError::Refused(message),
        Some(2) => LinkError::StaleRun,
        Some(4) => LinkError::Invalid(message),
        Some(5) => LinkError::Finished,
        _ => LinkError::Unavailable(message),
    }
}

fn service_name(name: &str, part: &str) -> anyhow::Result<ServiceName> {
    ServiceName::new(&format!("envdrop/{name}/{part}"))
        .map_err(|e| anyhow!("iceoryx2 service name {name}: {e:?}"))
}

fn node() -> anyhow::Result<Node<ipc::Service>> {
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow!("creating an iceoryx2 node: {e:?}"))?;
    // Whatever a killed process left behind.
    let _ = node.try_cleanup_dead_nodes();
    Ok(node)
}

type BytesPublisher = Publisher<ipc::Service, [u8], ()>;
type BytesSubscriber = Subscriber<ipc::Service, [u8], ()>;
type BytesSample = Sample<ipc::Service, [u8], ()>;

struct Ports {
    snapshot_pub: Option<BytesPublisher>,
    snapshot_sub: Option<BytesSubscriber>,
    requests_pub: Option<BytesPublisher>,
    requests_sub: Option<BytesSubscriber>,
    replies_pub: Option<BytesPublisher>,
    replies_sub: Option<BytesSubscriber>,
}

fn ports(node: &Node<ipc::Service>, name: &str, learner: bool) -> anyhow::Result<Ports> {
    let open = |part: &str, publishers: usize, subscribers: usize, buffer: usize, history: usize| {
        node.service_builder(&service_name(name, part)?)
            .publish_subscribe::<[u8]>()
            .max_publishers(publishers)
            .max_subscribers(subscribers)
            .subscriber_max_buffer_size(buffer)
            .history_size(history)
            .max_nodes(MAX_ACTORS + 2)
            .open_or_create()
            .map_err(|e| anyhow!("iceoryx2 service envdrop/{name}/{part}: {e:?}"))
    };
    let snapshot = open("snapshot", 1, MAX_ACTORS, 1, 1)?;
    let requests = open("requests", MAX_ACTORS, 1, 256, 0)?;
    let replies = open("replies", 1, MAX_ACTORS, 256, 0)?;
    let publisher =
        |s: &iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>,
         initial: usize| {
            s.publisher_builder()
                .initial_max_slice_len(initial)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                // A reader that died (or stalls) must never block the others.
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .create()
                .map_err(|e| anyhow!("iceoryx2 publisher: {e:?}"))
        };
    let subscriber =
        |s: &iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ()>| {
            s.subscriber_builder()
                .create()
                .map_err(|e| anyhow!("iceoryx2 subscriber: {e:?}"))
        };
    Ok(if learner {
        Ports {
            snapshot_pub: Some(publisher(&snapshot, 1 << 20)?),
            snapshot_sub: None,
            requests_pub: None,
            requests_sub: Some(subscriber(&requests)?),
            replies_pub: Some(publisher(&replies, 1 << 16)?),
            replies_sub: None,
        }
    } else {
        Ports {
            snapshot_pub: None,
            snapshot_sub: Some(subscriber(&snapshot)?),
            requests_pub: Some(publisher(&requests, 1 << 20)?),
            requests_sub: None,
            replies_pub: None,
            replies_sub: Some(subscriber(&replies)?),
        }
    })
}

fn send(publisher: &BytesPublisher, bytes: &[u8]) -> anyhow::Result<()> {
    let sample = publisher
        .loan_slice_uninit(bytes.len())
        .map_err(|e| anyhow!("iceoryx2 loan of {} bytes: {e:?}", bytes.len()))?;
    sample
        .write_from_slice(bytes)
        .send()
        .map_err(|e| anyhow!("iceoryx2 send: {e:?}"))?;
    Ok(())
}

/// Puts `s`'s blob into shared memory once (its header carries the version).
fn publish(publisher: &BytesPublisher, s: &Snapshot) -> anyhow::Result<()> {
    send(publisher, &s.blob)
}

/// The learner's side: a pump thread between the iceoryx2 services and an [`Intake`].
/// Stops when dropped.
#[derive(Debug)]
pub struct IoxServer {
    pub name: String,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for IoxServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

struct Waiter {
    token: u64,
    actor: u32,
    run: String,
    deadline: Instant,
}

/// Serves `intake` on the iceoryx2 services `envdrop/NAME/…`.
pub fn serve(intake: Arc<Intake>, name: &str) -> anyhow::Result<IoxServer> {
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<anyhow::Result<()>>();
    let thread = {
        let stop = Arc::clone(&stop);
        let name = name.to_owned();
        std::thread::Builder::new()
            .name("rollout-iox".into())
            .spawn(move || {
                let setup = node().and_then(|n| ports(&n, &name, true).map(|p| (n, p)));
                let (node, ports) = match setup {
                    Ok(x) => {
                        let _ = ready_tx.send(Ok(()));
                        x
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                if let Err(e) = pump(&node, &intake, &ports, &stop) {
                    tracing::error!("iceoryx2 transport: {e:#}");
                }
                drop(ports);
                drop(node);
            })?
    };
    ready_rx
        .recv()
        .context("the iceoryx2 thread ended before starting")??;
    tracing::info!("serving vln.v1.Rollout over iceoryx2 as iox://{name}");
    Ok(IoxServer {
        name: name.to_owned(),
        stop,
        thread: Some(thread),
    })
}

fn pump(node: &Node<ipc::Service>, intake: &Intake, ports: &Ports, stop: &AtomicBool) -> anyhow::Result<()> {
    let requests = ports.requests_sub.as_ref().expect("learner ports");
    let replies = ports.replies_pub.as_ref().expect("learner ports");
    let snapshots = ports.snapshot_pub.as_ref().expect("learner ports");
    let mut published: Option<u64> = None;
    let mut waiters: VecDeque<Waiter> = VecDeque::new();
    let reply = |kind: u8, token: u64, body: &[u8]| send(replies, &frame(kind, token, body));
    let fail = |token: u64, e: &LinkError| send(replies, &frame(kind::ERROR, token, &error_body(e)));
    let mut cleaned = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let mut busy = false;
        if cleaned.elapsed() > Duration::from_millis(500) {
            // The ports of actors killed since are removed.
            let _ = node.try_cleanup_dead_nodes();
            cleaned = Instant::now();
        }
        // A newer snapshot goes into shared memory once.
        if let Some(s) = intake.newest_snapshot()
            && published != Some(s.version)
        {
            publish(snapshots, &s)?;
            published = Some(s.version);
            busy = true;
        }
        while let Some(sample) = requests
            .receive()
            .map_err(|e| anyhow!("iceoryx2 receive: {e:?}"))?
        {
            busy = true;
            let (k, token, body) = match unframe(sample.payload()) {
                Ok(x) => x,
                Err(e) => {
                    tracing::warn!("iceoryx2: dropping a request: {e}");
                    continue;
                }
            };
            match k {
                kind::REGISTER => {
                    let Ok(r) = v1::RegisterRequest::decode(body) else {
                        fail(token, &LinkError::Invalid("RegisterRequest".into()))?;
                        continue;
                    };
                    let hello = Hello::from(r);
                    match intake.register(&hello) {
                        Ok(w) => reply(kind::REGISTER, token, &v1::RegisterReply::from(w).encode_to_vec())?,
                        Err(e) => fail(token, &e)?,
                    }
                }
                kind::NEXT_ORDER => {
                    let Ok(r) = v1::OrderRequest::decode(body) else {
                        fail(token, &LinkError::Invalid("OrderRequest".into()))?;
                        continue;
                    };
                    waiters.push_back(Waiter {
                        token,
                        actor: r.actor_id,
                        run: r.run,
                        deadline: Instant::now() + Duration::from_millis(u64::from(r.wait_ms.min(10_000))),
                    });
                }
                kind::SUBMIT => {
                    let submitted = v1::Submission::decode(body)
                        .map_err(|e| LinkError::Invalid(format!("Submission: {e}")))
                        .and_then(|s| intake.submit_wire(s));
                    match submitted {
                        Ok(duplicate) => reply(
                            kind::SUBMIT,
                            token,
                            &v1::SubmitReply { duplicate }.encode_to_vec(),
                        )?,
                        Err(e) => fail(token, &e)?,
                    }
                }
                kind::SNAPSHOT => {
                    let Ok(r) = v1::SnapshotRequest::decode(body) else {
                        fail(token, &LinkError::Invalid("SnapshotRequest".into()))?;
                        continue;
                    };
                    match intake.snapshot(r.actor_id, &r.run, r.min_version) {
                        Ok(Some(s)) => {
                            if published != Some(s.version) {
                                publish(snapshots, &s)?;
                                published = Some(s.version);
                            } else {
                                // A subscriber that joined after the send gets the history
                                // sample (the newest snapshot) now.
                                snapshots
                                    .update_connections()
                                    .map_err(|e| anyhow!("iceoryx2 connections: {e:?}"))?;
                            }
                            reply(kind::SNAPSHOT_READY, token, &s.version.to_le_bytes())?;
                        }
                        Ok(None) => fail(token, &LinkError::Unavailable("no snapshot yet".into()))?,
                        Err(e) => fail(token, &e)?,
                    }
                }
                other => tracing::warn!("iceoryx2: unknown request kind {other}"),
            }
        }
        // Orders for the actors waiting on one; an empty answer at their deadline.
        let now = Instant::now();
        let mut still = VecDeque::with_capacity(waiters.len());
        while let Some(w) = waiters.pop_front() {
            match intake.take(w.actor, &w.run) {
                Ok(Some(order)) => {
                    busy = true;
                    let body = v1::OrderReply {
                        order: Some(v1::WorkOrder::from(&order)),
                    }
                    .encode_to_vec();
                    reply(kind::NEXT_ORDER, w.token, &body)?;
                }
                Ok(None) if now >= w.deadline => {
                    reply(
                        kind::NEXT_ORDER,
                        w.token,
                        &v1::OrderReply { order: None }.encode_to_vec(),
                    )?;
                }
                Ok(None) => still.push_back(w),
                Err(e) => fail(w.token, &e)?,
            }
        }
        waiters = still;
        if !busy {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    Ok(())
}

/// The actor's iceoryx2 link (same host as the learner).
pub struct IoxLink {
    _node: Node<ipc::Service>,
    ports: Ports,
    token: u64,
    session: Option<(u32, String)>,
    /// The newest snapshot seen on the service: its version and the shared-memory sample
    /// itself, read in place (no copy out of shared memory).
    latest: Option<(u64, BytesSample)>,
}

impl std::fmt::Debug for IoxLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IoxLink").field("token", &self.token).finish()
    }
}

impl IoxLink {
    /// `name`: the learner's iceoryx2 name (`iox://NAME` without the scheme).
    pub fn new(name: &str) -> anyhow::Result<IoxLink> {
        let node = node()?;
        let ports = ports(&node, name, false)?;
        let token = xxhash_rust::xxh3::xxh3_64(
            format!(
                "{}-{:?}",
                std::process::id(),
                std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH)
            )
            .as_bytes(),
        );
        Ok(IoxLink {
            _node: node,
            ports,
            token,
            session: None,
            latest: None,
        })
    }

    fn call(&mut self, kind: u8, body: &[u8], wait: Duration) -> Result<(u8, Vec<u8>), LinkError> {
        let unavailable = |e: anyhow::Error| LinkError::Unavailable(format!("{e:#}"));
        let requests = self.ports.requests_pub.as_ref().expect("actor ports");
        // Replies to earlier, abandoned requests are not this one's.
        self.token = self.token.wrapping_add(1);
        send(requests, &frame(kind, self.token, body)).map_err(unavailable)?;
        let replies = self.ports.replies_sub.as_ref().expect("actor ports");
        let deadline = Instant::now() + wait + Duration::from_secs(5);
        loop {
            while let Some(sample) = replies
                .receive()
                .map_err(|e| LinkError::Unavailable(format!("iceoryx2 receive: {e:?}")))?
            {
                let Ok((k, token, body)) = unframe(sample.payload()) else {
                    continue;
                };
                if token != self.token {
                    continue;
                }
                if k == kind::ERROR {
                    return Err(error_of(body));
                }
                return Ok((k, body.to_vec()));
            }
            if Instant::now() >= deadline {
                return Err(LinkError::Unavailable(
                    "no answer from the learner over iceoryx2".into(),
                ));
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }

    fn session(&self) -> Result<(u32, String), LinkError> {
        self.session.clone().ok_or(LinkError::StaleRun)
    }
}

fn invalid(e: prost::DecodeError) -> LinkError {
    LinkError::Invalid(format!("reply: {e}"))
}

impl ActorLink for IoxLink {
    fn register(&mut self, hello: &Hello) -> Result<Welcome, LinkError> {
        let body = v1::RegisterRequest::from(hello).encode_to_vec();
        let (_, reply) = self.call(kind::REGISTER, &body, Duration::ZERO)?;
        let r = v1::RegisterReply::decode(reply.as_slice()).map_err(invalid)?;
        self.session = Some((r.actor_id, r.run.clone()));
        Ok(Welcome::from(r))
    }

    fn snapshot(&mut self, min_version: u64) -> Result<Option<SnapshotView<'_>>, LinkError> {
        let (actor_id, run) = self.session()?;
        let body = v1::SnapshotRequest {
            actor_id,
            min_version,
            run,
        }
        .encode_to_vec();
        let version = match self.call(kind::SNAPSHOT, &body, Duration::ZERO) {
            Ok((_, v)) => u64::from_le_bytes(v.try_into().map_err(|_| LinkError::Invalid("version".into()))?),
            Err(LinkError::Unavailable(m)) if m == "no snapshot yet" => return Ok(None),
            Err(e) => return Err(e),
        };
        let subscriber = self.ports.snapshot_sub.as_ref().expect("actor ports");
        let deadline = Instant::now() + Duration::from_secs(10);
        while self.latest.as_ref().is_none_or(|(v, _)| *v < version) {
            match subscriber
                .receive()
                .map_err(|e| LinkError::Unavailable(format!("iceoryx2 receive: {e:?}")))?
            {
                Some(sample) => {
                    let v = SnapshotView::parse(sample.payload())
                        .map_err(|e| LinkError::Invalid(e.to_string()))?
                        .version;
                    // The sample held before goes back to the publisher here.
                    self.latest = Some((v, sample));
                }
                None if Instant::now() >= deadline => {
                    return Err(LinkError::Unavailable(format!(
                        "snapshot {version} never arrived"
                    )));
                }
                None => std::thread::sleep(Duration::from_micros(200)),
            }
        }
        Ok(self.latest.as_ref().map(|(version, sample)| SnapshotView {
            version: *version,
            bytes: sample.payload(),
        }))
    }

    fn next_order(&mut self, wait: Duration) -> Result<Option<WorkOrder>, LinkError> {
        let (actor_id, run) = self.session()?;
        let body = v1::OrderRequest {
            actor_id,
            run,
            wait_ms: wait.as_millis().min(10_000) as u32,
        }
        .encode_to_vec();
        let (_, reply) = self.call(kind::NEXT_ORDER, &body, wait)?;
        let r = v1::OrderReply::decode(reply.as_slice()).map_err(invalid)?;
        r.order
            .map(WorkOrder::try_from)
            .transpose()
            .map_err(|e| LinkError::Invalid(e.to_string()))
    }

    fn submit(&mut self, order_id: u64, trajectory: &Trajectory) -> Result<bool, LinkError> {
        let (actor_id, run) = self.session()?;
        let body = v1::Submission {
            actor_id,
            run,
            order_id,
            trajectory: Some(v1::Trajectory::from(trajectory)),
        }
        .encode_to_vec();
        let (_, reply) = self.call(kind::SUBMIT, &body, Duration::ZERO)?;
        Ok(v1::SubmitReply::decode(reply.as_slice())
            .map_err(invalid)?
            .duplicate)
    }
}
