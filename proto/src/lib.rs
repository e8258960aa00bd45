//! The wire between processes, package `vln.v1`: the code tonic and prost generate from
//! `proto/vln/v1/*.proto` (protoc vendored: nothing from the system), and the conversions
//! between its messages and the records of `records` (the trajectory record, work
//! orders). A message from another process is untrusted: converting it checks every
//! enum and required field and names the one that is wrong; what the record means (ids,
//! lengths, actions against the world) is checked by the learner.
//!
//! Depends on `records`, prost and tonic; must not depend on libtorch (it builds without
//! it), the learner, iceoryx2 or a runtime.

#[allow(clippy::all, missing_debug_implementations)]
pub mod vln {
    pub mod v1 {
        tonic::include_proto!("vln.v1");
    }
}

mod convert;

pub use convert::{WireError, draw_from_wire, draw_to_wire};
pub use records::{OrderEpisode, WorkOrder};
pub use vln::v1;
