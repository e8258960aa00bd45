//! Actors in their own processes. The learner side is one [`Intake`]: it holds the newest
//! policy [`Snapshot`], hands out work orders (one batched rollout each), takes records
//! back exactly once, and reassigns an order whose actor went silent. The actor side is
//! one trait, [`ActorLink`] (register, fetch a snapshot, take an order, submit a record),
//! with one implementation per transport: in-process ([`inproc`]), iceoryx2 shared memory
//! ([`iox`]), gRPC ([`grpc`]) — the
//! server half of each exposes the same `Intake`. [`worker`] is the actor process's loop
//! over any link.
//!
//! What training computes does not depend on the transport: an order names its episodes,
//! seeds and policy version; a record answers it; the learner replays records with its
//! own weights (`actor::replay`).
//!
//! Depends on `actor`, `model`, `sim`, `proto`, tokio, tonic and iceoryx2; must not depend on the
//! learner.

pub use serving::exporter;
pub mod fingerprint;
pub mod grpc;
pub mod inproc;
pub mod intake;
pub mod iox;
pub mod link;
pub mod snapshot;
pub mod speaker;
pub mod worker;

pub use intake::{Arrival, Intake, IntakeStats, RunInfo};
pub use link::{ActorLink, Hello, LinkError, Welcome};
pub use proto::{OrderEpisode, WorkOrder};
pub use snapshot::{Snapshot, SnapshotError, SnapshotView};
