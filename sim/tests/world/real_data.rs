//! Opt-in tests on the real dataset folder (`../shared/data` beside the workspace, or
//! `$ENVDROP_SHARED/data`). Where the folder is absent each test says why it skips; under
//! `CI=true` (CI always has the folder) that is a failure.

use std::collections::HashMap;
use std::path::PathBuf;

use sim::dataset::Split;
use sim::env::{Action, BatchEnv, EnvConfig, EpisodeStart};
use sim::{ViewIndex, World};

fn shared_data() -> Option<PathBuf> {
    let shared = std::env::var_os("ENVDROP_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared"));
    let data = shared.join("data");
    if data.join("connectivity").is_dir() {
        return Some(data);
    }
    let why = format!(
        "real-data test: {} is absent (set ENVDROP_SHARED)",
        data.display()
    );
    assert!(std::env::var("CI").as_deref() != Ok("true"), "CI=true: {why}");
    eprintln!("SKIPPED: {why}");
    None
}

#[derive(serde::Deserialize)]
struct SimCandidate {
    viewpoint: String,
    view: usize,
    heading: f64,
    elevation: f64,
}

fn angle_diff(a: f64, b: f64) -> f64 {
    sim::panorama::wrap_pi(a - b).abs()
}

/// The candidate set, order and view index match what the Matterport3D simulator itself
/// reported, angles within 1e-3 rad.
#[test]
fn candidates_match_the_matterport_simulator() {
    let Some(data) = shared_data() else { return };
    let text = std::fs::read_to_string(data.join("mattersim/candidates.json")).expect("candidates.json");
    let reference: HashMap<String, HashMap<String, Vec<SimCandidate>>> =
        serde_json::from_str(&text).expect("parses");
    let scans: Vec<String> = reference.keys().cloned().collect();
    let world = World::load_scans(&data, &scans).expect("scans load");
    let mut checked = 0;
    let mut failures = Vec::new();
    for (scan_name, viewpoints) in &reference {
        let s = world.scan_index(scan_name).unwrap();
        let scan = world.scan(s);
        for (vp, expected) in viewpoints {
            let local = scan
                .index_of(vp)
                .unwrap_or_else(|| panic!("{scan_name}/{vp} not in graph"));
            let ours = world.candidates(s, local);
            let ours_ids: Vec<(&str, usize)> = ours
                .iter()
                .map(|c| (scan.viewpoint_id(c.to), c.view.index()))
                .collect();
            let theirs: Vec<(&str, usize)> =
                expected.iter().map(|c| (c.viewpoint.as_str(), c.view)).collect();
            if ours_ids != theirs {
                failures.push(format!(
                    "{scan_name}/{vp}: ours {ours_ids:?}\n   simulator {theirs:?}"
                ));
                continue;
            }
            for (c, e) in ours.iter().zip(expected) {
                if angle_diff(c.heading, e.heading) > 1e-3 || (c.elevation - e.elevation).abs() > 1e-3 {
                    failures.push(format!(
                        "{scan_name}/{vp} -> {}: heading {} vs {}, elevation {} vs {}",
                        e.viewpoint, c.heading, e.heading, c.elevation, e.elevation
                    ));
                }
            }
            checked += 1;
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} viewpoints differ:\n{}",
        failures.len(),
        checked + failures.len(),
        failures.join("\n")
    );
    assert!(checked > 100, "checked only {checked} viewpoints");
}

/// Every annotated path is a walk whose steps are candidates, its distance is its
/// length (one known defect listed), and the teacher reaches every goal in the
/// annotated number of steps.
#[test]
fn real_annotations_are_consistent_with_the_graphs() {
    let Some(data) = shared_data() else { return };
    let world = World::load(&data).expect("61 training buildings load");
    assert_eq!(world.scans().len(), 61);
    const KNOWN_DISTANCE_DEFECTS: &[&str] = &["4554"];
    for split_name in ["train", "val_seen"] {
        let split = Split::load(&data, split_name, &world).expect("split validates: every path is a walk");
        assert!(!split.episodes.is_empty());
        for route in &split.routes {
            let scan = world.scan(route.scan);
            for w in route.path.windows(2) {
                let candidates = world.candidates(route.scan, w[0]);
                assert!(
                    candidates.iter().any(|c| c.to == w[1]),
                    "{split_name} path {}: step {} -> {} is not a candidate",
                    route.path_id,
                    scan.viewpoint_id(w[0]),
                    scan.viewpoint_id(w[1])
                );
            }
            let length = scan.path_length(&route.path);
            let annotated = route.distance.expect("R2R paths carry a distance");
            if KNOWN_DISTANCE_DEFECTS.contains(&route.path_id.as_str()) && split_name == "val_seen" {
                assert!(
                    (annotated - length).abs() > 1.0,
                    "known defect {} seems fixed",
                    route.path_id
                );
            } else {
                assert!(
                    (annotated - length).abs() <= 0.005,
                    "{split_name} path {}: distance {annotated} but length {length}",
                    route.path_id
                );
            }
        }
        // The teacher, stepped in the batch environment, reaches every goal in exactly
        // the annotated number of moves and then stops.
        let episodes: Vec<EpisodeStart> = split.routes.iter().map(EpisodeStart::from).collect();
        for (chunk_index, chunk) in episodes.chunks(64).enumerate() {
            let mut env = BatchEnv::new(&world, EnvConfig::default());
            env.reset(chunk.iter().copied()).unwrap();
            while !env.all_done() {
                let actions: Vec<Action> = env.observations().iter().map(|o| o.teacher_action()).collect();
                env.step(&actions).unwrap();
            }
            for i in 0..chunk.len() {
                let route = &split.routes[chunk_index * 64 + i];
                assert!(env.stopped(i), "path {}: teacher did not stop", route.path_id);
                let visited: Vec<u32> = env.trajectory(i).iter().map(|p| p.viewpoint).collect();
                assert_eq!(
                    visited.len(),
                    route.path.len(),
                    "path {}: teacher took {} moves, annotated {}",
                    route.path_id,
                    visited.len() - 1,
                    route.path.len() - 1
                );
                assert_eq!(visited.last(), route.path.last());
            }
        }
    }
    let _ = ViewIndex::start(0.0);
}
