//! The tests that start the workspace's release binaries as real processes, one module per
//! file; the helpers they share are the `e2e` library (`lib.rs`).

mod beam;
mod distributed;
#[path = "e2e.rs"]
mod runs;
mod serve;
mod service;
