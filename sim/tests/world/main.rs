//! Integration tests of the R2R world: one binary, one module per capability. None of
//! them needs `../shared` except `real_data`, which says why it skips when it is absent (a failure under `CI=true`).

mod candidates;

mod env;
mod features;
mod fixture;
mod graph;
mod malformed;
mod metrics;
mod real_data;
mod routes;
mod semantic;
mod synth;
