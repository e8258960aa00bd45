//! Tiny procedural buildings for tests, property tests and the demo: a jittered grid of
//! viewpoints with random corridors, written as real Matterport connectivity entries so
//! that everything downstream goes through the real loaders. (The full synthetic world,
//! with rooms, objects and instructions, is a separate module.)

use rand::{Rng, SeedableRng};

use crate::graph::ConnectivityEntry;

/// A `side × side` grid, 2 m apart with ±0.4 m jitter, edges between grid neighbours
/// (each kept with probability `keep`, a spanning tree always kept), diagonals now and
/// then; everything within 8 m is visible. One extra entry, marked `included: false` and
/// listed as unobstructed from viewpoint 0, must be ignored by the loader.
pub fn grid_building(seed: u64, side: usize, keep: f64) -> Vec<ConnectivityEntry> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n = side * side;
    let mut positions = Vec::with_capacity(n);
    for i in 0..n {
        let (gx, gy) = ((i % side) as f64, (i / side) as f64);
        positions.push([
            gx * 2.0 + rng.random_range(-0.4..0.4),
            gy * 2.0 + rng.random_range(-0.4..0.4),
            1.5 + rng.random_range(-0.05..0.05),
        ]);
    }
    let mut adjacency = vec![vec![false; n]; n];
    let mut link = |a: usize, b: usize| {
        adjacency[a][b] = true;
        adjacency[b][a] = true;
    };
    // A random spanning tree over the grid (randomised DFS) keeps the building connected.
    let mut visited = vec![false; n];
    let mut stack = vec![0usize];
    visited[0] = true;
    while let Some(&at) = stack.last() {
        let (x, y) = (at % side, at / side);
        let mut next: Vec<usize> = Vec::new();
        if x > 0 {
            next.push(at - 1)
        }
        if x + 1 < side {
            next.push(at + 1)
        }
        if y > 0 {
            next.push(at - side)
        }
        if y + 1 < side {
            next.push(at + side)
        }
        next.retain(|&v| !visited[v]);
        if next.is_empty() {
            stack.pop();
            continue;
        }
        let v = next[rng.random_range(0..next.len())];
        visited[v] = true;
        link(at, v);
        stack.push(v);
    }
    for at in 0..n {
        let (x, y) = (at % side, at / side);
        if x + 1 < side && rng.random_bool(keep) {
            link(at, at + 1);
        }
        if y + 1 < side && rng.random_bool(keep) {
            link(at, at + side);
        }
        if x + 1 < side && y + 1 < side && rng.random_bool(keep / 4.0) {
            link(at, at + side + 1);
        }
    }
    let ids: Vec<String> = (0..=n).map(|i| format!("{:016x}{:016x}", seed, i)).collect();
    positions.push([positions[0][0] + 1.0, positions[0][1], positions[0][2]]);
    for row in adjacency.iter_mut() {
        row.push(false);
    }
    adjacency[0][n] = true;
    adjacency.push(vec![false; n + 1]);
    adjacency[n][0] = true;
    (0..=n)
        .map(|i| {
            let p = positions[i];
            let visible = (0..=n)
                .map(|j| {
                    let q = positions[j];
                    i != j && ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() < 8.0
                })
                .collect();
            let mut pose = vec![0.0; 16];
            pose[0] = 1.0;
            pose[5] = 1.0;
            pose[10] = 1.0;
            pose[15] = 1.0;
            pose[3] = p[0];
            pose[7] = p[1];
            pose[11] = p[2];
            ConnectivityEntry {
                image_id: ids[i].clone(),
                pose,
                included: i < n,
                visible,
                unobstructed: adjacency[i].clone(),
                height: Some(1.5),
            }
        })
        .collect()
}
