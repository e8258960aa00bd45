//! The hand-made building of `sim::fixture`, and helpers over it that only tests need.

pub use sim::fixture::*;

/// Writes the fixture as a dataset folder (connectivity + R2R_val_seen.json).
pub fn write_dataset(dir: &std::path::Path) {
    sim::fixture::write_dataset(dir).unwrap();
}

/// A temporary dataset folder with the fixture and its loaded world.
pub fn dataset() -> (tempfile::TempDir, sim::World) {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path());
    let world = sim::World::load(dir.path()).unwrap();
    (dir, world)
}

pub fn local(world: &sim::World, id: &str) -> u32 {
    world.scan(0).index_of(id).unwrap()
}

pub fn ids(world: &sim::World, locals: &[u32]) -> Vec<String> {
    locals
        .iter()
        .map(|&v| world.scan(0).viewpoint_id(v).to_owned())
        .collect()
}
