//! Dataset and graph statistics, the same for real R2R and synthetic folders.

use std::collections::HashSet;

use serde::Serialize;

use crate::dataset::{Split, words};
use crate::world::World;

#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Range {
    pub min: f64,
    pub mean: f64,
    pub max: f64,
}

impl Range {
    pub fn of(values: impl IntoIterator<Item = f64>) -> Range {
        let (mut min, mut max, mut sum, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0.0, 0usize);
        for v in values {
            min = min.min(v);
            max = max.max(v);
            sum += v;
            n += 1;
        }
        if n == 0 {
            return Range {
                min: 0.0,
                mean: 0.0,
                max: 0.0,
            };
        }
        Range {
            min,
            mean: sum / n as f64,
            max,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct GraphStats {
    pub scans: usize,
    pub viewpoints: usize,
    /// Undirected navigable edges.
    pub edges: usize,
    pub viewpoints_per_scan: Range,
    /// Navigable neighbours per viewpoint (graph degree).
    pub neighbours_per_viewpoint: Range,
    /// Candidates per viewpoint, as the simulator reports them (stop not counted).
    pub candidates_per_viewpoint: Range,
    pub edge_length_m: Range,
}

pub fn graph_stats(world: &World) -> GraphStats {
    let mut degrees = Vec::new();
    let mut lengths = Vec::new();
    let mut edges = 0;
    for scan in world.scans() {
        for a in 0..scan.len() as u32 {
            let mut degree = 0;
            for b in 0..scan.len() as u32 {
                if a != b && scan.is_edge(a, b) {
                    degree += 1;
                    if a < b {
                        edges += 1;
                        lengths.push(scan.euclidean(a, b));
                    }
                }
            }
            degrees.push(degree as f64);
        }
    }
    let table = world.candidate_table();
    GraphStats {
        scans: world.scans().len(),
        viewpoints: world.total_viewpoints(),
        edges,
        viewpoints_per_scan: Range::of(world.scans().iter().map(|s| s.len() as f64)),
        neighbours_per_viewpoint: Range::of(degrees),
        candidates_per_viewpoint: Range::of(
            (0..world.total_viewpoints() as u32).map(|g| table.of(g).len() as f64),
        ),
        edge_length_m: Range::of(lengths),
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct SplitStats {
    pub split: String,
    pub paths: usize,
    pub episodes: usize,
    pub scans: usize,
    pub path_edges: Range,
    pub path_length_m: Range,
    pub instruction_words: Range,
    pub vocabulary: usize,
    /// Paths whose annotated `distance` differs from their length by more than 5 mm.
    pub distance_mismatches: Vec<String>,
}

pub fn split_stats(world: &World, split: &Split) -> SplitStats {
    let mut vocabulary = HashSet::new();
    let mut lengths = Vec::new();
    for e in &split.episodes {
        let mut n = 0;
        for w in words(&e.instruction) {
            vocabulary.insert(w);
            n += 1;
        }
        lengths.push(n as f64);
    }
    let scans: HashSet<u32> = split.routes.iter().map(|r| r.scan).collect();
    let mut distance_mismatches = Vec::new();
    for r in &split.routes {
        let length = world.scan(r.scan).path_length(&r.path);
        if r.distance.is_some_and(|d| (d - length).abs() > 0.005) {
            distance_mismatches.push(r.path_id.clone());
        }
    }
    SplitStats {
        split: split.name.clone(),
        paths: split.routes.len(),
        episodes: split.episodes.len(),
        scans: scans.len(),
        path_edges: Range::of(split.routes.iter().map(|r| (r.path.len() - 1) as f64)),
        path_length_m: Range::of(
            split
                .routes
                .iter()
                .map(|r| world.scan(r.scan).path_length(&r.path)),
        ),
        instruction_words: Range::of(lengths),
        vocabulary: vocabulary.len(),
        distance_mismatches,
    }
}
