//! The synthetic world: deterministic, valid under the real-data loaders and invariants,
//! shaped like R2R, and in need of both language and vision.

use std::collections::{BTreeMap, HashSet};
use std::path::Path;

use sim::dataset::Split;
use sim::env::{Action, BatchEnv, EnvConfig, EpisodeStart};
use sim::features::FeatureStore;
use sim::synth::{Embeddings, SynthConfig, generate, stop_landmark, turn_only_uniqueness, write_world};
use sim::{ViewIndex, World};

fn tiny() -> SynthConfig {
    SynthConfig {
        seed: 3,
        buildings: 3,
        unseen_buildings: 1,
        feature_dim: 16,
        train_routes_per_building: 10,
        val_seen_routes_per_building: 2,
        val_unseen_routes_per_building: 5,
        aug_routes_per_building: 5,
        ..Default::default()
    }
}

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(dir).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

#[test]
fn same_seed_same_bytes_other_seed_other_world() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    write_world(&tiny(), a.path()).unwrap();
    write_world(&tiny(), b.path()).unwrap();
    write_world(&SynthConfig { seed: 4, ..tiny() }, c.path()).unwrap();
    let (fa, fb, fc) = (files(a.path()), files(b.path()), files(c.path()));
    assert!(fa.contains_key("features/default.r2rf") && fa.contains_key("R2R_aug.json"));
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (name, bytes) in &fa {
        assert!(
            bytes == &fb[name],
            "{name} differs between two runs with the same seed"
        );
        let text = String::from_utf8_lossy(bytes);
        assert!(
            !text.contains(&a.path().display().to_string()),
            "{name} holds an absolute path"
        );
    }
    assert_ne!(fa["R2R_train.json"], fc["R2R_train.json"]);
}

/// Every file passes the real-data loaders and the real-data invariants: paths are walks,
/// next steps are candidates, distances match, the teacher reaches every goal.
#[test]
fn written_world_passes_the_real_data_loaders_and_invariants() {
    let dir = tempfile::tempdir().unwrap();
    write_world(&tiny(), dir.path()).unwrap();
    let world = World::load(dir.path()).unwrap();
    let store = FeatureStore::open(&sim::features::default_store_path(dir.path()).unwrap()).unwrap();
    assert_eq!(store.dim(), 16);
    store.rows_for(&world).expect("a feature for every viewpoint");
    let semantic = FeatureStore::open(&dir.path().join("features/semantic.r2rf")).unwrap();
    semantic.rows_for(&world).unwrap();
    let mut scans_by_split = BTreeMap::new();
    for name in ["train", "val_seen", "val_unseen", "aug"] {
        let split = Split::load(dir.path(), name, &world).unwrap();
        let stats = sim::stats::split_stats(&world, &split);
        assert!(
            stats.distance_mismatches.is_empty(),
            "{name}: {:?}",
            stats.distance_mismatches
        );
        for r in &split.routes {
            for w in r.path.windows(2) {
                assert!(world.candidates(r.scan, w[0]).iter().any(|c| c.to == w[1]));
            }
            assert_eq!(r.instructions.len(), if name == "aug" { 0 } else { 3 });
        }
        let starts: Vec<EpisodeStart> = split.routes.iter().map(EpisodeStart::from).collect();
        let mut env = BatchEnv::new(&world, EnvConfig::default());
        env.reset(starts.iter().copied()).unwrap();
        while !env.all_done() {
            let a: Vec<Action> = env.observations().iter().map(|o| o.teacher_action()).collect();
            env.step(&a).unwrap();
        }
        for (i, r) in split.routes.iter().enumerate() {
            assert!(env.stopped(i));
            assert_eq!(
                env.trajectory(i).len(),
                r.path.len(),
                "shortest paths: the teacher retraces them"
            );
        }
        let scans: HashSet<u32> = split.routes.iter().map(|r| r.scan).collect();
        scans_by_split.insert(name, scans);
    }
    assert!(
        scans_by_split["train"].is_disjoint(&scans_by_split["val_unseen"]),
        "val_unseen buildings are new"
    );
    assert!(scans_by_split["val_seen"].is_subset(&scans_by_split["train"]));
    assert!(scans_by_split["aug"].is_subset(&scans_by_split["train"]));
}

/// The default world has R2R's shape.
#[test]
fn default_world_is_shaped_like_r2r() {
    let synth = generate(&SynthConfig::default()).unwrap();
    let world = synth.world();
    let graph = sim::stats::graph_stats(&world);
    let n = graph.neighbours_per_viewpoint;
    assert!(
        (3.0..=5.5).contains(&n.mean) && n.min >= 1.0 && n.max <= 13.0,
        "neighbours {n:?}"
    );
    let splits: BTreeMap<&str, Split> = synth
        .splits
        .iter()
        .map(|(name, raw)| {
            (
                name.as_str(),
                Split::from_raw(name, Path::new("<synthetic>"), raw, &world).unwrap(),
            )
        })
        .collect();
    let train = sim::stats::split_stats(&world, &splits["train"]);
    assert!(train.path_edges.min >= 4.0 && train.path_edges.max <= 6.0);
    assert!(
        (8.0..=12.0).contains(&train.path_length_m.mean),
        "{:?}",
        train.path_length_m
    );
    assert!(
        (12.0..=50.0).contains(&train.instruction_words.mean),
        "{:?}",
        train.instruction_words
    );
    assert!(train.vocabulary >= 150, "vocabulary {}", train.vocabulary);
    // Every route's three instructions are not all the same.
    for r in &splits["train"].routes {
        let distinct: HashSet<&String> = r.instructions.iter().collect();
        assert!(distinct.len() >= 2, "path {}: {:?}", r.path_id, r.instructions);
    }
    // Directions alone rarely pin down the goal in unseen buildings.
    let unseen: Vec<(u32, Vec<u32>, f64)> = splits["val_unseen"]
        .routes
        .iter()
        .map(|r| (r.scan, r.path.clone(), r.heading))
        .collect();
    let unique = turn_only_uniqueness(&world, &unseen);
    eprintln!(
        "val_unseen: goal unique given only the turns in {:.1} % of episodes",
        100.0 * unique
    );
    assert!(
        unique < 0.5,
        "turns alone identify {:.0} % of goals",
        100.0 * unique
    );
}

/// The object an instruction stops at is visible in the goal viewpoint's features: in
/// the semantic store its channel is lit in the view facing it, and in the dense store the
/// view facing it carries more of its class embedding than the view facing away.
#[test]
fn stop_landmarks_are_visible_from_the_goal() {
    let dir = tempfile::tempdir().unwrap();
    let config = tiny();
    let synth = write_world(&config, dir.path()).unwrap();
    let world = World::load(dir.path()).unwrap();
    let semantic = FeatureStore::open(&dir.path().join("features/semantic.r2rf")).unwrap();
    let dense = FeatureStore::open(&dir.path().join("features/default.r2rf")).unwrap();
    let emb = Embeddings::new(config.feature_dim);
    let mut checked = 0;
    let mut dense_agree = 0;
    for (name, raw) in &synth.splits {
        let split = Split::from_raw(name, Path::new("<synthetic>"), raw, &world).unwrap();
        for r in split.routes.iter().filter(|r| !r.instructions.is_empty()) {
            let scan = world.scan(r.scan);
            let building = synth.building(scan.name()).unwrap();
            let Some(object) = stop_landmark(building, scan, &r.path) else {
                continue;
            };
            assert!(
                r.instructions.iter().any(|i| i.contains(&object.class)),
                "{:?} names {}",
                r.instructions,
                object.class
            );
            let p = scan.position(r.goal());
            let (dx, dy, dz) = (
                object.position[0] - p[0],
                object.position[1] - p[1],
                object.position[2] - p[2],
            );
            let elevation = dz.atan2(dx.hypot(dy)).to_degrees();
            let level = if elevation < -15.0 {
                0
            } else if elevation > 15.0 {
                2
            } else {
                1
            };
            let facing = ViewIndex((ViewIndex::start(dx.atan2(dy)).heading_step() + 12 * level) as u8);
            let away = ViewIndex((12 * level + (facing.heading_step() + 6) % 12) as u8);
            let channel = emb.class_channel(&object.class);
            let row = semantic.row_of(scan.name(), scan.viewpoint_id(r.goal())).unwrap();
            let mut values = vec![0.0; semantic.dim()];
            semantic.read_view(row, facing.index(), &mut values);
            assert!(
                values[channel] > 0.1,
                "path {}: {} channel {}",
                r.path_id,
                object.class,
                values[channel]
            );
            let project = |view: ViewIndex| {
                let mut v = vec![0.0; dense.dim()];
                dense.read_view(
                    dense.row_of(scan.name(), scan.viewpoint_id(r.goal())).unwrap(),
                    view.index(),
                    &mut v,
                );
                let mut e = vec![0.0; config.feature_dim];
                let mut one_hot = vec![0.0; emb.channels()];
                one_hot[channel] = 1.0;
                sim::synth::embed(&emb, &one_hot, &mut e);
                v.iter().zip(&e).map(|(a, b)| a * b).sum::<f32>()
            };
            if project(facing) > project(away) {
                dense_agree += 1;
            }
            checked += 1;
        }
    }
    assert!(checked > 20, "only {checked} routes stop at an object");
    assert!(
        dense_agree as f64 >= 0.9 * checked as f64,
        "dense features show the landmark in {dense_agree}/{checked}"
    );
}

#[test]
fn tiny_worlds_build_in_memory() {
    let synth = generate(&SynthConfig {
        buildings: 1,
        unseen_buildings: 0,
        ..tiny()
    })
    .unwrap();
    let world = synth.world();
    assert_eq!(world.scans().len(), 1);
    assert!(world.total_viewpoints() >= 15);
    assert!(
        generate(&SynthConfig {
            buildings: 0,
            ..tiny()
        })
        .is_err()
    );
}

/// `object_style` gives each building its own look of every channel: the offset from the
/// shared vector has the shared vector's norm times the amount, is the same for the same
/// seed and another for another; the dense features change, the semantic ones and the
/// rest of the world do not, and 0 is the world as before, `synth/config.json` included.
#[test]
fn object_style_gives_each_building_its_own_look() {
    let emb = Embeddings::new(16);
    let (a, b) = (emb.styled(7, 1.5), emb.styled(8, 1.5));
    assert_eq!(emb.styled(7, 0.0).vector(0), emb.vector(0));
    assert_eq!(emb.styled(7, 1.5).vector(3), a.vector(3));
    for c in 0..emb.channels() {
        let offset: f32 = a
            .vector(c)
            .iter()
            .zip(emb.vector(c))
            .map(|(x, e)| (x - e) * (x - e))
            .sum::<f32>()
            .sqrt();
        assert!((offset - 1.5 * 2.0).abs() < 1e-4, "channel {c}: offset {offset}");
        assert_ne!(a.vector(c), b.vector(c));
    }
    let (plain, styled) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    write_world(&tiny(), plain.path()).unwrap();
    write_world(
        &SynthConfig {
            object_style: 1.0,
            ..tiny()
        },
        styled.path(),
    )
    .unwrap();
    let (fp, fs) = (files(plain.path()), files(styled.path()));
    for (name, bytes) in &fp {
        let same = &fs[name] == bytes;
        match name.as_str() {
            "features/default.r2rf" | "synth/config.json" => assert!(!same, "{name} unchanged"),
            _ => assert!(same, "{name} changed"),
        }
    }
    assert!(!String::from_utf8_lossy(&fp["synth/config.json"]).contains("object_style"));
}
