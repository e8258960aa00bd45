//! `evaluator run --beam K` on a tiny world: every result trajectory starts at its
//! episode's start and is a walk on the graph (the search's exploration, the way back,
//! then the chosen route); a wider beam starts as a narrower one and walks further than
//! greedy; the speaker at weight 0 changes
//! nothing; flags that cannot go together are refused; the walk between two popped
//! hypotheses is the shortest over the edges seen.

use std::collections::HashMap;
use std::path::Path;

use e2e::{run_ok, train};
use evaluator::beam::shortest_path;
use sim::World;
use sim::dataset::Split;

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn trajectories(file: &Path) -> Vec<(String, Vec<String>)> {
    let v: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(file).unwrap()).unwrap();
    v.iter()
        .map(|e| {
            let points = e["trajectory"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| p[0].as_str().unwrap().to_owned())
                .collect();
            (e["instr_id"].as_str().unwrap().to_owned(), points)
        })
        .collect()
}

#[test]
fn beam_search_walks_the_graph_and_the_speaker_rescores() {
    let dir = tempfile::tempdir().unwrap();
    let w = e2e::tiny_world(dir.path(), "7");
    let follower = train("follower", &w, &dir.path().join("run"), 12);
    let speaker = train("speaker", &w, &dir.path().join("spk"), 6);
    let run = |name: &str, extra: &[&str]| {
        let file = dir.path().join(format!("{name}.json"));
        let mut args: Vec<String> = [
            "run",
            "--checkpoint",
            &s(&follower),
            "--data-dir",
            &s(&w),
            "--split",
            "val_unseen",
            "--threads",
            "1",
            "--json",
            "--results",
            &s(&file),
        ]
        .map(String::from)
        .to_vec();
        args.extend(extra.iter().map(|a| a.to_string()));
        let out = run_ok("evaluator", &args);
        let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        (trajectories(&file), summary["val_unseen"].clone())
    };
    let (greedy, greedy_summary) = run("greedy", &[]);
    let (one, _) = run("beam1", &["--beam", "1"]);
    let (five, five_summary) = run("beam5", &["--beam", "5"]);
    let sp = s(&speaker);
    let (zero, _) = run(
        "beam5-w0",
        &["--beam", "5", "--speaker", &sp, "--speaker-weight", "0"],
    );
    let (half, half_summary) = run("beam5-w05", &["--beam", "5", "--speaker", &sp]);

    let world = World::load(&w).unwrap();
    let split = Split::load(&w, "val_unseen", &world).unwrap();
    for results in [&greedy, &one, &five, &half] {
        assert_eq!(results.len(), split.episodes.len());
        for ((id, points), e) in results.iter().zip(&split.episodes) {
            assert_eq!(id, &e.instr_id);
            let scan = world.scan(e.scan);
            let local: Vec<u32> = points.iter().map(|p| scan.index_of(p).unwrap()).collect();
            assert_eq!(local[0], e.start, "{id}: starts at the start");
            for pair in local.windows(2) {
                assert!(
                    pair[0] == pair[1] || scan.is_edge(pair[0], pair[1]),
                    "{id}: {} -> {} is no step on the graph",
                    points[0],
                    points[1]
                );
            }
        }
    }
    // The beam's exploration is walked and counted: longer than greedy's single route.
    let length = |s: &serde_json::Value| s["nl"].as_f64().unwrap();
    assert!(length(&five_summary) > length(&greedy_summary));
    // Until its first finished route, a wider beam pops exactly what K = 1 pops.
    // (Where K = 1 stops at once, its trajectory's second point is the start again.)
    let mut compared = 0;
    for ((id, a), (_, b)) in one.iter().zip(&five) {
        assert!(b.len() >= 2 && a.len() >= 2, "{id}");
        if a[1] != a[0] {
            assert_eq!(a[1], b[1], "{id}: the first move of the search is the same");
            compared += 1;
        }
    }
    assert!(compared > 0, "no search moved before its first stop");
    // Weight 0 is the follower's ranking alone.
    assert_eq!(zero, five);
    assert!(half_summary["sr"].as_f64().is_some());

    // Flags that do not go together.
    let refused = |args: &[&str]| {
        let out = std::process::Command::new(e2e::binary("evaluator"))
            .args(args)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let f = s(&follower);
    let ws = s(&w);
    let err = refused(&[
        "run",
        "--checkpoint",
        &f,
        "--data-dir",
        &ws,
        "--split",
        "val_unseen",
        "--speaker",
        &sp,
    ]);
    assert!(err.contains("--beam"), "{err}");
    let err = refused(&[
        "run",
        "--checkpoint",
        &f,
        "--data-dir",
        &ws,
        "--split",
        "val_unseen",
        "--beam",
        "2",
        "--speaker",
        &sp,
        "--speaker-weight",
        "1.5",
    ]);
    assert!(err.contains("--speaker-weight"), "{err}");
}

/// The walk between popped hypotheses follows the seen edges by length, not by hops.
#[test]
fn walks_go_the_shortest_way_over_seen_edges() {
    let mut g: HashMap<u32, Vec<(u32, f64)>> = HashMap::new();
    for (a, b, w) in [(0, 1, 1.0), (1, 2, 1.0), (0, 2, 3.0), (2, 3, 0.5)] {
        g.entry(a).or_default().push((b, w));
        g.entry(b).or_default().push((a, w));
    }
    assert_eq!(
        shortest_path(&g, 0, 3),
        Some(vec![0, 1, 2, 3]),
        "2 m beats the 3 m edge"
    );
    assert_eq!(shortest_path(&g, 3, 0), Some(vec![3, 2, 1, 0]));
    assert_eq!(shortest_path(&g, 2, 2), Some(vec![2]));
    assert_eq!(
        shortest_path(&g, 0, 9),
        None,
        "an unseen viewpoint has no way there"
    );
}
