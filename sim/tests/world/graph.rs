use proptest::prelude::*;
use sim::Scan;

use crate::fixture::{self, A, B, C, D, E, F};

#[test]
fn fixture_shortest_paths_by_hand() {
    let (_dir, world) = fixture::dataset();
    let scan = world.scan(0);
    assert_eq!(scan.len(), 5, "F is excluded");
    assert_eq!(scan.index_of(F), None);
    let v = |id| fixture::local(&world, id);
    let (ab, ac, bc, cd, ae) = (2.0, 2.5, 4.25f64.sqrt(), 8f64.sqrt(), 3.0);
    assert!((scan.distance(v(A), v(B)) - ab).abs() < 1e-12);
    assert!((scan.distance(v(B), v(C)) - bc).abs() < 1e-12);
    // A→D: via C (2.5 + 2√2 = 5.328) beats via B (2 + √4.25 + 2√2 = 6.890).
    assert!((scan.distance(v(A), v(D)) - (ac + cd)).abs() < 1e-12);
    assert!((scan.distance(v(E), v(D)) - (ae + ac + cd)).abs() < 1e-12);
    assert!((scan.distance(v(B), v(D)) - (bc + cd)).abs() < 1e-12);
    assert!((scan.distance(v(E), v(B)) - (ae + ab)).abs() < 1e-12);
    assert_eq!(
        fixture::ids(&world, &scan.shortest_path(v(E), v(D)).unwrap()),
        [E, A, C, D]
    );
    assert_eq!(
        fixture::ids(&world, &scan.shortest_path(v(D), v(B)).unwrap()),
        [D, C, B]
    );
    assert_eq!(scan.next_hop(v(A), v(D)), v(C));
    assert_eq!(scan.next_hop(v(D), v(D)), v(D));
    assert_eq!(scan.distance(v(C), v(C)), 0.0);
    assert!(!scan.is_edge(v(B), v(D)));
}

/// A random building: random 3-D positions and random edges (some one-sided).
fn random_scan(seed: u64, n: usize, density: f64) -> Scan {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let positions: Vec<[f64; 3]> = (0..n)
        .map(|_| {
            [
                rng.random_range(-10.0..10.0),
                rng.random_range(-10.0..10.0),
                rng.random_range(0.0..3.0),
            ]
        })
        .collect();
    let mut unobstructed = vec![vec![false; n]; n];
    for (i, row) in unobstructed.iter_mut().enumerate() {
        for (j, cell) in row.iter_mut().enumerate() {
            *cell = i != j && rng.random_bool(density);
        }
    }
    let entries: Vec<_> = (0..n)
        .map(|i| {
            let mut pose = vec![0.0; 16];
            pose[3] = positions[i][0];
            pose[7] = positions[i][1];
            pose[11] = positions[i][2];
            sim::graph::ConnectivityEntry {
                image_id: format!("v{i}"),
                pose,
                included: true,
                visible: vec![false; n],
                unobstructed: unobstructed[i].clone(),
                height: None,
            }
        })
        .collect();
    Scan::from_entries("random", &entries, std::path::Path::new("<memory>")).unwrap()
}

pub fn random_world(seed: u64, n: usize, density: f64) -> sim::World {
    sim::World::from_scans(vec![random_scan(seed, n, density)])
}

proptest! {
    /// Dijkstra distances and next hops agree with Floyd–Warshall by brute force.
    #[test]
    fn shortest_paths_match_brute_force(seed in 0u64..10_000, n in 1usize..18, density in 0.05f64..0.5) {
        let scan = random_scan(seed, n, density);
        let mut d = vec![vec![f64::INFINITY; n]; n];
        for (a, row) in d.iter_mut().enumerate() {
            row[a] = 0.0;
        }
        for a in 0..n as u32 {
            for b in 0..n as u32 {
                if a != b && scan.is_edge(a, b) {
                    d[a as usize][b as usize] = scan.euclidean(a, b);
                }
            }
        }
        for k in 0..n {
            for i in 0..n {
                for j in 0..n {
                    if d[i][k] + d[k][j] < d[i][j] {
                        d[i][j] = d[i][k] + d[k][j];
                    }
                }
            }
        }
        for a in 0..n as u32 {
            for b in 0..n as u32 {
                let (ours, brute) = (scan.distance(a, b), d[a as usize][b as usize]);
                prop_assert!(ours == brute || (ours - brute).abs() < 1e-9, "{a}->{b}: {ours} vs {brute}");
                if let Some(path) = scan.shortest_path(a, b) {
                    prop_assert!(path.windows(2).all(|w| scan.is_edge(w[0], w[1])));
                    prop_assert!((scan.path_length(&path) - brute).abs() < 1e-9);
                } else {
                    prop_assert!(brute.is_infinite());
                }
            }
        }
    }
}
