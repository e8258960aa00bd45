//! Route sampler for augmentation: shortest-path routes filtered like R2R's (number of
//! edges, minimum length), deterministic by seed, as R2R JSON without instructions.

use std::collections::HashSet;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};

use crate::dataset::{PathId, R2rPath};
use crate::world::World;

#[derive(Debug, Clone, PartialEq)]
pub struct RouteFilter {
    pub min_edges: usize,
    pub max_edges: usize,
    /// Metres along the path.
    pub min_length: f64,
    pub max_length: f64,
    /// Routes per scan (all qualifying routes when `None`).
    pub per_scan: Option<usize>,
    pub seed: u64,
    /// `path_id` of the first route; later ones count up.
    pub first_path_id: i64,
    /// Routes never sampled, as (scan, start viewpoint, goal viewpoint): a route is the
    /// shortest path between its ends, so this leaves out e.g. a split's evaluation paths.
    /// Removed before `per_scan` is applied; the other routes keep their order.
    pub exclude: HashSet<(String, String, String)>,
}

impl Default for RouteFilter {
    fn default() -> Self {
        RouteFilter {
            min_edges: 4,
            max_edges: 6,
            min_length: 5.0,
            max_length: f64::INFINITY,
            per_scan: Some(100),
            seed: 0,
            first_path_id: 1_000_000,
            exclude: HashSet::new(),
        }
    }
}

/// Samples routes in `scans` (indices into `world`), in the given order.
pub fn sample_routes(world: &World, scans: &[u32], filter: &RouteFilter) -> Vec<R2rPath> {
    sample_routes_counting(world, scans, filter).0
}

/// [`sample_routes`], with the number of qualifying routes that `filter.exclude` left out.
pub fn sample_routes_counting(world: &World, scans: &[u32], filter: &RouteFilter) -> (Vec<R2rPath>, usize) {
    let mut out = Vec::new();
    let mut removed = 0;
    let mut next_id = filter.first_path_id;
    for &scan_index in scans {
        let scan = world.scan(scan_index);
        // Per-scan stream: a scan's routes do not change when other scans are added.
        let scan_seed = filter.seed ^ xxhash_rust::xxh3::xxh3_64(scan.name().as_bytes());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(scan_seed);
        let n = scan.len() as u32;
        let mut pairs = Vec::new();
        for a in 0..n {
            for b in 0..n {
                if a == b || !scan.distance(a, b).is_finite() {
                    continue;
                }
                let path = scan.shortest_path(a, b).expect("reachable");
                let edges = path.len() - 1;
                let length = scan.distance(a, b);
                if (filter.min_edges..=filter.max_edges).contains(&edges)
                    && length >= filter.min_length
                    && length <= filter.max_length
                {
                    pairs.push((a, b));
                }
            }
        }
        pairs.shuffle(&mut rng);
        // This scan's excluded pairs as viewpoint indices (ids it does not have match nothing).
        let excluded: HashSet<(u32, u32)> = filter
            .exclude
            .iter()
            .filter(|(s, _, _)| s == scan.name())
            .filter_map(|(_, a, b)| Some((scan.index_of(a)?, scan.index_of(b)?)))
            .collect();
        if !excluded.is_empty() {
            let before = pairs.len();
            pairs.retain(|pair| !excluded.contains(pair));
            removed += before - pairs.len();
        }
        if let Some(k) = filter.per_scan {
            pairs.truncate(k);
        }
        for (a, b) in pairs {
            let path = scan.shortest_path(a, b).expect("reachable");
            out.push(R2rPath {
                distance: Some((scan.path_length(&path) * 100.0).round() / 100.0),
                scan: scan.name().to_owned(),
                path_id: PathId::Int(next_id),
                path: path.iter().map(|&v| scan.viewpoint_id(v).to_owned()).collect(),
                heading: (rng.random::<f64>() * std::f64::consts::TAU * 1000.0).round() / 1000.0,
                instructions: Vec::new(),
            });
            next_id += 1;
        }
    }
    (out, removed)
}
