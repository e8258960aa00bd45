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

#[test]
fn excluded_routes_are_left_out_before_the_per_scan_cut() {
    let entries = sim::toy::grid_building(0, 5, 0.6);
    let scan = sim::Scan::from_entries("toy0", &entries, std::path::Path::new("<memory>")).unwrap();
    let world = sim::World::from_scans(vec![scan]);
    let all = RouteFilter {
        per_scan: None,
        ..Default::default()
    };
    let (every, none_removed) = sim::routes::sample_routes_counting(&world, &[0], &all);
    assert_eq!(none_removed, 0);
    assert!(every.len() > 20, "{} routes", every.len());
    let ends =
        |r: &sim::dataset::R2rPath| (r.scan.clone(), r.path[0].clone(), r.path.last().unwrap().clone());
    // Leave out the 1st, 4th and 10th routes, and a pair from a scan not sampled.
    let mut exclude: std::collections::HashSet<_> = [0, 3, 9].iter().map(|&i| ends(&every[i])).collect();
    exclude.insert(("elsewhere".into(), "a".into(), "b".into()));
    let filter = RouteFilter {
        exclude,
        ..all.clone()
    };
    let (kept, removed) = sim::routes::sample_routes_counting(&world, &[0], &filter);
    assert_eq!((kept.len(), removed), (every.len() - 3, 3));
    let expected: Vec<_> = every
        .iter()
        .enumerate()
        .filter(|(i, _)| ![0, 3, 9].contains(i))
        .map(|(_, r)| r.path.clone())
        .collect();
    assert_eq!(kept.iter().map(|r| r.path.clone()).collect::<Vec<_>>(), expected);
    // With a per-scan cut the cut still yields its count, none of them excluded.
    let cut = RouteFilter {
        per_scan: Some(10),
        ..filter.clone()
    };
    let first = sim::routes::sample_routes(&world, &[0], &cut);
    assert_eq!(first.len(), 10);
    assert_eq!(
        first.iter().map(|r| r.path.clone()).collect::<Vec<_>>(),
        expected[..10].to_vec()
    );
}
