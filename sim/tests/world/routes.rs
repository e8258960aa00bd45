use sim::routes::{RouteFilter, sample_routes};

#[test]
fn sampled_routes_are_filtered_shortest_paths_and_deterministic() {
    let scans: Vec<sim::Scan> = (0..2)
        .map(|i| {
            let entries = sim::toy::grid_building(i, 6, 0.6);
            sim::Scan::from_entries(&format!("toy{i}"), &entries, std::path::Path::new("<memory>")).unwrap()
        })
        .collect();
    let world = sim::World::from_scans(scans);
    let filter = RouteFilter {
        per_scan: Some(25),
        seed: 7,
        ..Default::default()
    };
    let routes = sample_routes(&world, &[0, 1], &filter);
    assert_eq!(routes.len(), 50);
    assert_eq!(
        serde_json::to_string(&routes).unwrap(),
        serde_json::to_string(&sample_routes(&world, &[0, 1], &filter)).unwrap()
    );
    let other = sample_routes(
        &world,
        &[0, 1],
        &RouteFilter {
            seed: 8,
            ..filter.clone()
        },
    );
    assert_ne!(
        serde_json::to_string(&routes).unwrap(),
        serde_json::to_string(&other).unwrap()
    );
    // A scan's routes do not depend on which other scans are sampled.
    let only_second = sample_routes(&world, &[1], &filter);
    assert_eq!(
        only_second.iter().map(|r| &r.path).collect::<Vec<_>>(),
        routes[25..].iter().map(|r| &r.path).collect::<Vec<_>>()
    );
    for r in &routes {
        let s = world.scan_index(&r.scan).unwrap();
        let scan = world.scan(s);
        let path: Vec<u32> = r.path.iter().map(|v| scan.index_of(v).unwrap()).collect();
        assert!((4..=6).contains(&(path.len() - 1)), "{} edges", path.len() - 1);
        let length = scan.path_length(&path);
        assert!(length >= 5.0);
        assert!(
            (length - scan.distance(path[0], *path.last().unwrap())).abs() < 1e-9,
            "a shortest path"
        );
        assert!(r.instructions.is_empty());
        assert!((0.0..std::f64::consts::TAU).contains(&r.heading));
    }
    // Written routes load back as a valid split with no episodes.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("R2R_aug.json");
    std::fs::write(&path, serde_json::to_string(&routes).unwrap()).unwrap();
    let split = sim::Split::load_file(&path, "aug", &world).unwrap();
    assert_eq!((split.routes.len(), split.episodes.len()), (50, 0));
}
