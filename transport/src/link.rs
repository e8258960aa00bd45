//! The actor's side of a transport: one trait, one implementation per transport.

use std::time::Duration;

use actor::Trajectory;
use proto::WorkOrder;

use crate::snapshot::SnapshotView;

/// What an actor says when it joins.
#[derive(Debug, Clone, PartialEq)]
pub struct Hello {
    pub name: String,
    pub threads: u32,
    pub capabilities: Vec<String>,
    pub dataset_hash: String,
    pub feature_hash: String,
}

/// What the learner answers.
#[derive(Debug, Clone, PartialEq)]
pub struct Welcome {
    pub actor_id: u32,
    pub run: String,
    pub config_json: String,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LinkError {
    /// The learner will not take this actor (data mismatch): do not retry.
    #[error("refused: {0}")]
    Refused(String),
    /// The learner does not know this actor or run (it restarted): register again.
    #[error("the learner does not know this actor (it restarted): register again")]
    StaleRun,
    /// The learner cannot be reached now: retry with backoff.
    #[error("learner unavailable: {0}")]
    Unavailable(String),
    /// The learner has finished its run: stop.
    #[error("the learner's run is over")]
    Finished,
    /// A message the other side would not take.
    #[error("invalid: {0}")]
    Invalid(String),
}

impl From<&Hello> for proto::v1::RegisterRequest {
    fn from(h: &Hello) -> Self {
        proto::v1::RegisterRequest {
            name: h.name.clone(),
            threads: h.threads,
            capabilities: h.capabilities.clone(),
            dataset_hash: h.dataset_hash.clone(),
            feature_hash: h.feature_hash.clone(),
        }
    }
}

impl From<proto::v1::RegisterRequest> for Hello {
    fn from(r: proto::v1::RegisterRequest) -> Self {
        Hello {
            name: r.name,
            threads: r.threads,
            capabilities: r.capabilities,
            dataset_hash: r.dataset_hash,
            feature_hash: r.feature_hash,
        }
    }
}

impl From<Welcome> for proto::v1::RegisterReply {
    fn from(w: Welcome) -> Self {
        proto::v1::RegisterReply {
            actor_id: w.actor_id,
            run: w.run,
            config_json: w.config_json,
        }
    }
}

impl From<proto::v1::RegisterReply> for Welcome {
    fn from(r: proto::v1::RegisterReply) -> Self {
        Welcome {
            actor_id: r.actor_id,
            run: r.run,
            config_json: r.config_json,
        }
    }
}

/// An actor's connection to the learner.
pub trait ActorLink {
    fn register(&mut self, hello: &Hello) -> Result<Welcome, LinkError>;
    /// The newest snapshot at or after `min_version`; `None` if the learner has none yet.
    /// The link keeps it (over iceoryx2: the shared-memory sample itself) until the next call.
    fn snapshot(&mut self, min_version: u64) -> Result<Option<SnapshotView<'_>>, LinkError>;
    /// The next work order, waiting up to `wait`.
    fn next_order(&mut self, wait: Duration) -> Result<Option<WorkOrder>, LinkError>;
    /// Submits the record of order `order_id`; returns whether it was a duplicate.
    fn submit(&mut self, order_id: u64, trajectory: &Trajectory) -> Result<bool, LinkError>;
}
