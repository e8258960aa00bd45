//! The model worker's life and its admission queue, as both services use them.
//!
//! A service's model lives on its own threads (tch tensors are not `Sync`). Each such
//! thread is started with [`spawn`], which ties it to the service's [`Life`]: when any of
//! them ends — returning early or panicking — the service is dead. Its health turns
//! NOT_SERVING ([`crate::serve`] watches the life) and [`Admission::admit`] answers
//! UNAVAILABLE, instead of a healthy-looking server whose requests wait forever.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;

use crate::ServiceMetrics;

/// Whether a service's model threads are all still running.
#[derive(Debug, Default)]
pub struct Life {
    dead: AtomicBool,
    notify: tokio::sync::Notify,
}

impl Life {
    pub fn new() -> Arc<Life> {
        Arc::new(Life::default())
    }

    pub fn is_alive(&self) -> bool {
        !self.dead.load(Ordering::SeqCst)
    }

    /// Marks the service dead (once) and wakes whoever waits in [`Life::ended`].
    pub fn end(&self) {
        self.dead.store(true, Ordering::SeqCst);
        self.notify.notify_waiters();
    }

    /// Resolves once the service is dead.
    pub async fn ended(&self) {
        loop {
            // Registered before the check, so an `end` between the two is not missed.
            let notified = self.notify.notified();
            if !self.is_alive() {
                return;
            }
            notified.await;
        }
    }
}

/// Held by a model thread while it runs; its drop (a return or a panic) ends the life.
#[derive(Debug)]
struct Running {
    life: Arc<Life>,
    name: String,
}

impl Drop for Running {
    fn drop(&mut self) {
        if std::thread::panicking() {
            tracing::error!(thread = %self.name, "the model thread panicked: the service is NOT_SERVING");
        } else {
            tracing::info!(thread = %self.name, "the model thread ended");
        }
        self.life.end();
    }
}

/// Starts the model thread `name` in `scope`, tied to `life`.
pub fn spawn<'scope, 'env, F>(
    scope: &'scope std::thread::Scope<'scope, 'env>,
    name: &str,
    life: &Arc<Life>,
    f: F,
) -> std::io::Result<std::thread::ScopedJoinHandle<'scope, ()>>
where
    F: FnOnce() + Send + 'scope,
{
    let running = Running {
        life: Arc::clone(life),
        name: name.to_owned(),
    };
    std::thread::Builder::new()
        .name(name.into())
        .spawn_scoped(scope, move || {
            let _running = running;
            f()
        })
}

/// The network side's way into the model: a bounded queue, the queue-depth gauge kept
/// with it, and the model's life.
#[derive(Debug)]
pub struct Admission<J> {
    queue: mpsc::SyncSender<J>,
    metrics: Arc<ServiceMetrics>,
    life: Arc<Life>,
    /// The service, for messages ("navigator", "speaker").
    what: &'static str,
}

impl<J> Clone for Admission<J> {
    fn clone(&self) -> Self {
        Admission {
            queue: self.queue.clone(),
            metrics: Arc::clone(&self.metrics),
            life: Arc::clone(&self.life),
            what: self.what,
        }
    }
}

impl<J> Admission<J> {
    /// A queue of `capacity` jobs (at least one) and the model's end of it.
    pub fn new(
        capacity: usize,
        metrics: Arc<ServiceMetrics>,
        life: Arc<Life>,
        what: &'static str,
    ) -> (Admission<J>, mpsc::Receiver<J>) {
        let (queue, jobs) = mpsc::sync_channel(capacity.max(1));
        (
            Admission {
                queue,
                metrics,
                life,
                what,
            },
            jobs,
        )
    }

    /// Queues `job`: RESOURCE_EXHAUSTED when the queue is full, UNAVAILABLE when the model
    /// is gone (stopped by a signal, or dead).
    pub fn admit(&self, job: J) -> Result<(), tonic::Status> {
        if !self.life.is_alive() {
            return Err(tonic::Status::unavailable(format!(
                "the {}'s model thread has stopped",
                self.what
            )));
        }
        // Counted before it can be taken, so the gauge never goes below zero.
        self.metrics.queue_depth.inc();
        let sent = self.queue.try_send(job);
        if sent.is_err() {
            self.metrics.queue_depth.dec();
        }
        match sent {
            Ok(()) => Ok(()),
            Err(mpsc::TrySendError::Full(_)) => Err(tonic::Status::resource_exhausted(format!(
                "the {}'s queue is full: retry later",
                self.what
            ))),
            Err(mpsc::TrySendError::Disconnected(_)) => Err(tonic::Status::unavailable(format!(
                "the {} is shutting down",
                self.what
            ))),
        }
    }
}
