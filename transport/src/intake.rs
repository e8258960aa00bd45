//! The learner's side of every transport: registration (hashes checked), the newest
//! snapshot, the queue of work orders, and the records that come back. Each order is
//! applied once: the first record for it is an [`Arrival`], later ones are duplicates. An
//! order whose actor has been silent for the timeout goes back to the queue with the same
//! seeds, so whoever takes it computes the same record.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use actor::Trajectory;
use proto::WorkOrder;

use crate::link::{Hello, LinkError, Welcome};
use crate::snapshot::Snapshot;

/// What every actor of a run must share with the learner, and what it is told.
#[derive(Debug, Clone)]
pub struct RunInfo {
    /// Changes whenever the learner process starts.
    pub run: String,
    pub dataset_hash: String,
    pub feature_hash: String,
    /// JSON: the follower's sizes and the environment's settings.
    pub config_json: String,
}

/// A record for an order not yet applied.
#[derive(Debug)]
pub struct Arrival {
    pub order: WorkOrder,
    /// The process that sent it.
    pub actor: u32,
    pub trajectory: Trajectory,
}

/// Counters, for logs and metrics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct IntakeStats {
    pub registered: u64,
    pub refused: u64,
    /// Requests of another run, or of an actor this intake does not know (registered
    /// with a learner before a restart): refused with NOT_FOUND, so the actor registers again.
    pub stale: u64,
    /// Wire bytes of the submissions received (records as `vln.v1.Submission`).
    pub record_bytes: u64,
    /// Time spent taking them in (decoding, checking, queueing), nanoseconds.
    pub intake_nanos: u64,
    pub received: u64,
    pub duplicates: u64,
    pub reassigned: u64,
    pub queued: usize,
    pub assigned: usize,
    pub actors_alive: usize,
}

#[derive(Debug)]
struct ActorState {
    name: String,
    last_seen: Instant,
}

#[derive(Debug)]
struct Assignment {
    order: WorkOrder,
    actor: u32,
    since: Instant,
}

#[derive(Debug, Default)]
struct Inner {
    next_actor: u32,
    actors: BTreeMap<u32, ActorState>,
    snapshot: Option<Snapshot>,
    queue: VecDeque<WorkOrder>,
    assigned: HashMap<u64, Assignment>,
    /// Orders dispatched and not yet answered (queued or assigned).
    open: HashSet<u64>,
    arrivals: VecDeque<Arrival>,
    stats: IntakeStats,
    closed: bool,
}

#[derive(Debug)]
pub struct Intake {
    info: RunInfo,
    inner: Mutex<Inner>,
    /// Raised when an arrival comes in.
    arrived: Condvar,
    /// Raised when orders or a snapshot are published (blocking takers).
    published: Condvar,
    /// The same, for async takers (the gRPC server).
    published_async: tokio::sync::Notify,
    /// How long an actor may be silent before it counts as gone.
    pub actor_timeout: Duration,
}

impl Intake {
    pub fn new(info: RunInfo, actor_timeout: Duration) -> Intake {
        Intake {
            info,
            inner: Mutex::new(Inner::default()),
            arrived: Condvar::new(),
            published: Condvar::new(),
            published_async: tokio::sync::Notify::new(),
            actor_timeout,
        }
    }

    pub fn info(&self) -> &RunInfo {
        &self.info
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    // ---- the actors' side ------------------------------------------------------------

    /// Registers an actor whose data matches the learner's.
    pub fn register(&self, hello: &Hello) -> Result<Welcome, LinkError> {
        let mut inner = self.lock();
        if inner.closed {
            return Err(LinkError::Finished);
        }
        for (field, actor, learner) in [
            ("dataset_hash", &hello.dataset_hash, &self.info.dataset_hash),
            ("feature_hash", &hello.feature_hash, &self.info.feature_hash),
        ] {
            if actor != learner {
                inner.stats.refused += 1;
                tracing::warn!(actor = %hello.name, "refusing an actor: {field} {actor} ≠ the learner's {learner}");
                return Err(LinkError::Refused(format!(
                    "{field} mismatch: the actor has {actor}, the learner {learner}"
                )));
            }
        }
        let id = inner.next_actor;
        inner.next_actor += 1;
        inner.actors.insert(
            id,
            ActorState {
                name: hello.name.clone(),
                last_seen: Instant::now(),
            },
        );
        inner.stats.registered += 1;
        tracing::info!(actor = id, name = %hello.name, threads = hello.threads, "actor registered");
        Ok(Welcome {
            actor_id: id,
            run: self.info.run.clone(),
            config_json: self.info.config_json.clone(),
        })
    }

    fn check(&self, inner: &mut Inner, actor: u32, run: &str) -> Result<(), LinkError> {
        if inner.closed {
            return Err(LinkError::Finished);
        }
        match inner.actors.get_mut(&actor) {
            Some(a) if run == self.info.run => {
                a.last_seen = Instant::now();
                Ok(())
            }
            _ => {
                inner.stats.stale += 1;
                Err(LinkError::StaleRun)
            }
        }
    }

    /// The newest snapshot published (for transports that push it).
    pub fn newest_snapshot(&self) -> Option<Snapshot> {
        self.lock().snapshot.clone()
    }

    /// The newest snapshot if it is at least `min_version`.
    pub fn snapshot(&self, actor: u32, run: &str, min_version: u64) -> Result<Option<Snapshot>, LinkError> {
        let mut inner = self.lock();
        self.check(&mut inner, actor, run)?;
        Ok(inner.snapshot.clone().filter(|s| s.version >= min_version))
    }

    /// The next queued order, now assigned to `actor`.
    pub fn take(&self, actor: u32, run: &str) -> Result<Option<WorkOrder>, LinkError> {
        let mut inner = self.lock();
        self.take_locked(&mut inner, actor, run)
    }

    fn take_locked(&self, inner: &mut Inner, actor: u32, run: &str) -> Result<Option<WorkOrder>, LinkError> {
        self.check(inner, actor, run)?;
        let Some(order) = inner.queue.pop_front() else {
            return Ok(None);
        };
        inner.assigned.insert(
            order.id,
            Assignment {
                order: order.clone(),
                actor,
                since: Instant::now(),
            },
        );
        Ok(Some(order))
    }

    /// [`Intake::take`], waiting up to `wait` for an order (blocking).
    pub fn take_blocking(
        &self,
        actor: u32,
        run: &str,
        wait: Duration,
    ) -> Result<Option<WorkOrder>, LinkError> {
        let deadline = Instant::now() + wait;
        let mut inner = self.lock();
        loop {
            if let Some(order) = self.take_locked(&mut inner, actor, run)? {
                return Ok(Some(order));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            inner = self
                .published
                .wait_timeout(inner, deadline - now)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    /// [`Intake::take`], waiting up to `wait` for an order (async).
    pub async fn take_async(
        &self,
        actor: u32,
        run: &str,
        wait: Duration,
    ) -> Result<Option<WorkOrder>, LinkError> {
        let deadline = tokio::time::Instant::now() + wait;
        loop {
            let notified = self.published_async.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            if let Some(order) = self.take(actor, run)? {
                return Ok(Some(order));
            }
            if tokio::time::timeout_at(deadline, notified).await.is_err() {
                return Ok(None);
            }
        }
    }

    /// A record for order `order_id`. Returns whether it was a duplicate (already
    /// answered); a record for an order never dispatched is refused.
    pub fn submit(
        &self,
        actor: u32,
        run: &str,
        order_id: u64,
        trajectory: Trajectory,
    ) -> Result<bool, LinkError> {
        let mut inner = self.lock();
        self.check(&mut inner, actor, run)?;
        inner.stats.received += 1;
        if !inner.open.contains(&order_id) {
            inner.stats.duplicates += 1;
            tracing::debug!(actor, order_id, "duplicate or unknown submission");
            return Ok(true);
        }
        let order = match inner.assigned.remove(&order_id) {
            Some(a) => a.order,
            None => {
                // Answered by an actor whose assignment had been given to another.
                let at = inner.queue.iter().position(|o| o.id == order_id);
                match at {
                    Some(i) => inner.queue.remove(i).expect("position"),
                    None => return Err(LinkError::Invalid(format!("order {order_id} is not open"))),
                }
            }
        };
        inner.open.remove(&order_id);
        inner.arrivals.push_back(Arrival {
            order,
            actor,
            trajectory,
        });
        drop(inner);
        self.arrived.notify_all();
        Ok(false)
    }

    /// [`Intake::submit`] of a submission as it came over a wire: its record converted
    /// (and checked) first.
    pub fn submit_wire(&self, s: proto::v1::Submission) -> Result<bool, LinkError> {
        let start = Instant::now();
        let bytes = prost::Message::encoded_len(&s) as u64;
        let result = match s.trajectory {
            None => Err(LinkError::Invalid("trajectory: missing".into())),
            Some(wire) => Trajectory::try_from(wire)
                .map_err(|e| LinkError::Invalid(e.to_string()))
                .and_then(|t| self.submit(s.actor_id, &s.run, s.order_id, t)),
        };
        let mut inner = self.lock();
        inner.stats.record_bytes += bytes;
        inner.stats.intake_nanos += start.elapsed().as_nanos() as u64;
        result
    }

    // ---- the learner's side ----------------------------------------------------------

    /// Makes `snapshot` the one actors fetch.
    pub fn publish(&self, snapshot: Snapshot) {
        self.lock().snapshot = Some(snapshot);
        self.published.notify_all();
        self.published_async.notify_waiters();
    }

    /// Queues orders for whichever actor asks first.
    pub fn dispatch(&self, orders: impl IntoIterator<Item = WorkOrder>) {
        let mut inner = self.lock();
        for o in orders {
            inner.open.insert(o.id);
            inner.queue.push_back(o);
        }
        drop(inner);
        self.published.notify_all();
        self.published_async.notify_waiters();
    }

    /// Queues an order again (its record was bad): first in line.
    pub fn retry(&self, order: WorkOrder) {
        let mut inner = self.lock();
        inner.open.insert(order.id);
        inner.queue.push_front(order);
        drop(inner);
        self.published.notify_all();
        self.published_async.notify_waiters();
    }

    /// The next arrival, waiting up to `wait`.
    pub fn next_arrival(&self, wait: Duration) -> Option<Arrival> {
        let deadline = Instant::now() + wait;
        let mut inner = self.lock();
        loop {
            if let Some(a) = inner.arrivals.pop_front() {
                return Some(a);
            }
            let now = Instant::now();
            if now >= deadline {
                return None;
            }
            inner = self
                .arrived
                .wait_timeout(inner, deadline - now)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    /// Puts back in the queue every order assigned longer than `actor_timeout` ago;
    /// returns the (order, actor) pairs reassigned. (Its actor may still answer first.)
    pub fn reassign_expired(&self) -> Vec<(u64, u32)> {
        let mut inner = self.lock();
        let now = Instant::now();
        let expired: Vec<u64> = inner
            .assigned
            .iter()
            .filter(|(_, a)| now.duration_since(a.since) >= self.actor_timeout)
            .map(|(&id, _)| id)
            .collect();
        let mut out = Vec::new();
        for id in expired {
            let a = inner.assigned.remove(&id).expect("expired assignment");
            let name = inner.actors.get(&a.actor).map_or("?", |s| s.name.as_str());
            tracing::warn!(
                order = id,
                actor = a.actor,
                name,
                "work order reassigned after {:?}",
                self.actor_timeout
            );
            out.push((id, a.actor));
            inner.queue.push_front(a.order);
            inner.stats.reassigned += 1;
        }
        drop(inner);
        if !out.is_empty() {
            self.published.notify_all();
            self.published_async.notify_waiters();
        }
        out
    }

    /// Ends the run: every actor is told so at its next call.
    pub fn close(&self) {
        self.lock().closed = true;
        self.published.notify_all();
        self.published_async.notify_waiters();
    }

    pub fn stats(&self) -> IntakeStats {
        let inner = self.lock();
        let now = Instant::now();
        IntakeStats {
            queued: inner.queue.len(),
            assigned: inner.assigned.len(),
            actors_alive: inner
                .actors
                .values()
                .filter(|a| now.duration_since(a.last_seen) < self.actor_timeout)
                .count(),
            ..inner.stats
        }
    }
}
