//! Hashes that say whether two processes read the same data: the navigation graphs of a
//! world and the bytes of a feature store.

use sim::World;
use sim::features::FeatureStore;

/// Hash of a world's scans, viewpoint ids, positions and navigable edges.
pub fn world_hash(world: &World) -> String {
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    for scan in world.scans() {
        h.update(scan.name().as_bytes());
        h.update(&[0]);
        for (local, id) in scan.viewpoint_ids().iter().enumerate() {
            let local = local as u32;
            h.update(id.as_bytes());
            for x in scan.position(local) {
                h.update(&x.to_le_bytes());
            }
            for n in scan.navigable(local) {
                h.update(&n.to_le_bytes());
            }
        }
    }
    format!("{:016x}", h.digest())
}

/// Hash of a feature store's dimension, keys, values and channel metadata (which says
/// which channels dropout may touch: processes must agree on it).
pub fn store_hash(store: &FeatureStore) -> String {
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    h.update(&(store.dim() as u64).to_le_bytes());
    if let Some(channels) = store.channels() {
        h.update(&serde_json::to_vec(channels).expect("serialisable"));
    }
    for (scan, viewpoint) in store.keys() {
        h.update(scan.as_bytes());
        h.update(viewpoint.as_bytes());
    }
    if let Some(v) = store.as_f32() {
        h.update(bytemuck::cast_slice(v));
    } else if let Some(v) = store.as_f16() {
        h.update(bytemuck::cast_slice(v));
    }
    format!("{:016x}", h.digest())
}
