//! tch models and losses of the paper: the R2R vocabulary, the follower (§3.2) with its
//! critic, the IL and A2C losses and their mixture (§3.2, eq. 10–12), RMSprop with saved
//! state and checkpoints. The rollout that drives the follower lives in `actor`.
//!
//! Depends on `sim` for the world and on libtorch through tch; must not depend on tokio,
//! gRPC or any process-level state (the device and seeds are arguments).

pub mod adam;
pub mod batch;
pub mod bleu;
pub mod checkpoint;
pub mod follower;
mod layers;
pub mod losses;
mod params;
pub mod rmsprop;
pub mod rows;
pub mod speaker;
pub mod vocab;

pub use follower::{Follower, FollowerConfig, Grounding, ViewProjection};
pub use vocab::Vocab;

/// `cpu` or `cuda` (the first CUDA device, when libtorch sees one).
pub fn parse_device(name: &str) -> Result<tch::Device, String> {
    match name {
        "cpu" => Ok(tch::Device::Cpu),
        "cuda" if tch::Cuda::is_available() => Ok(tch::Device::Cuda(0)),
        "cuda" => Err("--device cuda: no CUDA device is available to libtorch".into()),
        other => Err(format!("--device {other}: expected cpu or cuda")),
    }
}
