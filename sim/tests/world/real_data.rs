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

/// Two training buildings of the real folder: object, caption and concatenated stores
/// from the released annotations, every viewpoint a row, every REVERIE name mapped.
#[test]
fn semantic_features_of_two_training_buildings() {
    let Some(data) = shared_data() else { return };
    let semantics = data.join("semantics");
    let scans: Vec<String> =
        Split::scans_in(&data.join("R2R_devtrain.json")).expect("devtrain")[..2].to_vec();
    let world = World::load_scans(&data, &scans).expect("scans load");
    let dir = tempfile::tempdir().unwrap();
    let objects = dir.path().join("objects.r2rf");
    let options = sim::semantic::ObjectsOptions {
        classes: sim::semantic::Classes::Mpcat40,
        combine: sim::semantic::Combine::Union,
        transform: sim::semantic::Transform::Share,
        training_scans: scans.clone(),
        classes_from: None,
        dtype: sim::Dtype::F16,
    };
    let report = sim::semantic::write_objects(
        &world,
        &semantics.join("reverie_bbox"),
        &semantics.join("category_mapping.tsv"),
        &objects,
        &options,
    )
    .expect("objects");
    assert_eq!(report.viewpoints, world.keys().len());
    assert_eq!(report.missing_files, 0, "the release has a file per viewpoint");
    assert_eq!(report.unmapped_objects, 0, "{:?}", report.unmapped_names);
    assert!(report.objects > 100, "{} objects", report.objects);
    assert_eq!(report.dim, 42, "void, 40 classes, unlabeled");
    let store = sim::FeatureStore::open(&objects).unwrap();
    let chair = report.classes.iter().position(|c| c == "chair").unwrap();
    let mut row = vec![0.0f32; 36 * report.dim];
    let mut chairs = 0;
    for (scan, vp) in world.keys() {
        store.read_row(store.row_of(&scan, &vp).unwrap(), &mut row);
        assert!(row.iter().all(|&x| (0.0..=1.0).contains(&x)));
        chairs += row
            .iter()
            .skip(chair)
            .step_by(report.dim)
            .filter(|&&x| x > 0.0)
            .count();
    }
    assert!(chairs > 0, "no view of either building shows a chair");

    let observations = semantics.join("navgpt/observations_list");
    let vocab = sim::semantic::caption_vocab(&observations, &scans, 128).expect("vocab");
    assert_eq!(vocab.len(), 128);
    let captions = dir.path().join("captions.r2rf");
    let report =
        sim::semantic::write_captions(&world, &observations, vocab, &captions, sim::Dtype::F16).unwrap();
    assert_eq!(report.missing_viewpoints, 0);
    assert!(report.word_coverage > 0.8, "coverage {}", report.word_coverage);

    let geometry = dir.path().join("geometry.r2rf");
    sim::geometry::write_geometry_store(&world, &geometry, 16, sim::Dtype::F32).unwrap();
    let all = dir.path().join("all.r2rf");
    sim::semantic::concat(
        &[geometry, objects, captions],
        &all,
        &["geometry".into()],
        sim::Dtype::F16,
    )
    .unwrap();
    let store = sim::FeatureStore::open(&all).unwrap();
    assert_eq!(store.dim(), 16 + 42 + 128);
    assert_eq!(store.kept_channels(), (0..16).collect::<Vec<_>>());
    let names: Vec<&str> = store
        .channels()
        .unwrap()
        .groups
        .iter()
        .map(|g| g.name.as_str())
        .collect();
    assert_eq!(names, ["geometry", "objects", "captions"]);
}

/// The view → caption-sector mapping agrees with REVERIE's view indices: an object that
/// NavGPT's objects list puts in sector s is, in REVERIE's file of the same viewpoint, seen
/// from a view that the mapping sends to s (and a mirrored mapping, counter-clockwise,
/// does not agree).
#[test]
fn caption_sectors_agree_with_reverie_views() {
    let Some(data) = shared_data() else { return };
    let semantics = data.join("semantics");
    let scans: Vec<String> =
        Split::scans_in(&data.join("R2R_devtrain.json")).expect("devtrain")[..2].to_vec();
    let (mut total, mut agree, mut mirrored) = (0usize, 0usize, 0usize);
    for scan in &scans {
        let path = semantics.join(format!("navgpt/objects_list/{scan}.json"));
        let list: HashMap<String, Vec<HashMap<String, serde_json::Value>>> =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        for (vp, sectors) in &list {
            let file = sim::semantic::bbox_path(&semantics.join("reverie_bbox"), scan, vp);
            let Some(objects) = sim::semantic::read_objects(&file, vp).unwrap() else {
                continue;
            };
            let mut seen: HashMap<String, Vec<usize>> = HashMap::new();
            for o in objects {
                let sectors = seen.entry(sim::semantic::normalise_name(&o.name)).or_default();
                sectors.extend(o.boxes.iter().map(|(v, _)| sim::semantic::caption_of_view(*v).0));
            }
            for (s, names) in sectors.iter().enumerate() {
                for name in names.keys() {
                    if let Some(from) = seen.get(&sim::semantic::normalise_name(name)) {
                        total += 1;
                        agree += usize::from(from.contains(&s));
                        mirrored += usize::from(from.contains(&((8 - s) % 8)));
                    }
                }
            }
        }
    }
    assert!(total > 100, "{total} objects both releases name");
    let (agree, mirrored) = (agree as f64 / total as f64, mirrored as f64 / total as f64);
    eprintln!("caption sectors: {total} objects, {agree:.3} agree, {mirrored:.3} with a mirrored mapping");
    assert!(
        agree > 0.95 && mirrored < 0.7,
        "agree {agree}, mirrored {mirrored}"
    );
}
