//! The R2R world, pure and synchronous: Matterport navigation graphs with all shortest
//! paths, the 36-view panorama, candidates exactly as the Matterport3D simulator reports
//! them, feature stores (the community's ResNet TSV and our memory-mapped binary format),
//! geometry features, R2R annotations, the batch environment with teacher and rewards, the
//! official metrics and scorer, the route sampler, and semantic view features from public
//! annotations (object boxes, captions).
//!
//! Must not depend on tch, tokio or any global state: every function is deterministic for
//! its inputs and seed, so actors, learner, evaluator and tests can rebuild the same world.
//! Viewpoints are dense `u32` indices; string ids live only at the edges (files, CLI).

pub mod bench;
pub mod candidates;
pub mod dataset;
pub mod env;
pub mod features;
pub mod fixture;
pub mod geometry;
pub mod graph;
pub mod metrics;
pub mod panorama;
pub mod routes;
pub mod semantic;
pub mod stats;
pub mod synth;
pub mod toy;
pub mod world;

pub use candidates::Candidate;
pub use dataset::{Episode, Split};
pub use env::{Action, BatchEnv, EnvConfig, Observation, RewardKind};
pub use features::{Dtype, FeatureStore};
pub use graph::Scan;
pub use panorama::ViewIndex;
pub use world::World;
