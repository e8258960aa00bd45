//! The `r2r` binary, run as a user would: one JSON document on stdout with `--json`,
//! non-zero exit and a precise message on errors.

use std::path::Path;
use std::process::{Command, Output};

use sim::fixture::{self, A, B, C, D, E};

fn r2r(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_r2r"))
        .args(args)
        .output()
        .expect("r2r runs")
}

fn json_of(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "r2r failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not one JSON document ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn dir_arg(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn candidates_command_prints_the_list_in_order() {
    let dir = tempfile::tempdir().unwrap();
    fixture::write_dataset(dir.path()).unwrap();
    let d = dir_arg(dir.path());
    let v = json_of(&r2r(&[
        "candidates",
        "--data-dir",
        &d,
        "--scan",
        fixture::SCAN,
        "--viewpoint",
        A,
        "--view",
        "14",
        "--json",
    ]));
    let list = v.as_array().unwrap();
    let ids: Vec<&str> = list.iter().map(|c| c["viewpoint"].as_str().unwrap()).collect();
    assert_eq!(ids, [B, C, E]);
    assert_eq!(list[1]["view"], 14);
    assert!((list[1]["heading"].as_f64().unwrap() - 2f64.atan2(1.5)).abs() < 1e-9);
    assert!((list[2]["rel_heading"].as_f64().unwrap() + 5.0 * std::f64::consts::PI / 6.0).abs() < 1e-9);
    assert!((list[1]["distance"].as_f64().unwrap() - 2.5).abs() < 1e-9);
    assert_eq!(list[0]["elevation"], 0.0);

    let out = r2r(&[
        "candidates",
        "--data-dir",
        &d,
        "--scan",
        fixture::SCAN,
        "--viewpoint",
        "nowhere",
        "--json",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nowhere") && err.contains(fixture::SCAN), "{err}");
    let out = r2r(&[
        "candidates",
        "--data-dir",
        &d,
        "--scan",
        "mansion",
        "--viewpoint",
        A,
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("mansion"));
}

#[test]
fn score_command_reports_metrics_and_names_missing_ids() {
    let dir = tempfile::tempdir().unwrap();
    fixture::write_dataset(dir.path()).unwrap();
    let d = dir_arg(dir.path());
    let results = dir.path().join("results.json");
    let traj = |ids: &[&str]| {
        ids.iter()
            .map(|v| serde_json::json!([v, 0.0, 0.0]))
            .collect::<Vec<_>>()
    };
    let entries = serde_json::json!([
        {"instr_id": "1_0", "trajectory": traj(&[E, A, C, fixture::D])},
        {"instr_id": "1_1", "trajectory": traj(&[E])},
    ]);
    std::fs::write(&results, entries.to_string()).unwrap();
    let r = dir_arg(&results);
    let out = r2r(&[
        "score",
        "--data-dir",
        &d,
        "--results",
        &r,
        "--split",
        "val_seen",
        "--json",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("2_0") && err.contains("missing"), "{err}");
    let v = json_of(&r2r(&[
        "score",
        "--data-dir",
        &d,
        "--results",
        &r,
        "--split",
        "val_seen",
        "--allow-partial",
        "--per-episode",
        "--json",
    ]));
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["sr"], 0.5);
    assert_eq!(v["osr"], 0.5);
    for field in ["nl", "ne", "spl", "ndtw", "sdtw"] {
        assert!(v[field].is_number(), "{field}");
    }
    let per = v["per_episode"].as_array().unwrap();
    assert_eq!(per[0]["instr_id"], "1_0");
    assert_eq!(per[0]["ne"], 0.0);
}

#[test]
fn stats_features_and_routes_commands() {
    let dir = tempfile::tempdir().unwrap();
    fixture::write_dataset(dir.path()).unwrap();
    let d = dir_arg(dir.path());
    let stats = json_of(&r2r(&["stats", "--data-dir", &d, "--json"]));
    assert_eq!(stats["graph"]["viewpoints"], 5);
    assert_eq!(stats["graph"]["edges"], 5);
    assert_eq!(stats["splits"][0]["split"], "val_seen");
    assert_eq!(stats["splits"][0]["episodes"], 3);
    assert_eq!(stats["splits"][0]["path_edges"]["max"], 3.0);

    let store = dir.path().join("features/geometry.r2rf");
    let summary = json_of(&r2r(&[
        "features",
        "geometry",
        "--data-dir",
        &d,
        "--dim",
        "24",
        "--json",
    ]));
    assert_eq!(
        (summary["viewpoints"].as_u64(), summary["dim"].as_u64()),
        (Some(5), Some(24))
    );
    let tsv = dir.path().join("g.tsv");
    json_of(&r2r(&[
        "features",
        "convert",
        "--input",
        &dir_arg(&store),
        "--output",
        &dir_arg(&tsv),
        "--json",
    ]));
    let back = dir.path().join("back.r2rf");
    let info = json_of(&r2r(&[
        "features",
        "convert",
        "--input",
        &dir_arg(&tsv),
        "--output",
        &dir_arg(&back),
        "--dtype",
        "f32",
        "--json",
    ]));
    assert_eq!(info["dtype"], "f32");
    let a = sim::FeatureStore::open(&store).unwrap();
    let b = sim::FeatureStore::open(&back).unwrap();
    assert_eq!(a.as_f32(), b.as_f32());

    // Every route of 1 edge or more, with extra flags, written to `out`.
    let sample = |extra: &[&str], out: &Path| {
        let out = dir_arg(out);
        let mut args = vec![
            "routes",
            "--data-dir",
            &d,
            "--min-edges",
            "1",
            "--min-length",
            "0",
        ];
        args.extend(["--per-scan", "0", "--out", &out, "--json"]);
        args.extend_from_slice(extra);
        r2r(&args)
    };
    let routes = dir.path().join("R2R_aug.json");
    let v = json_of(&sample(&[], &routes));
    // 5 viewpoints, all connected: 20 ordered pairs, each a shortest path of 1–3 edges.
    assert_eq!(v["routes"], 20);
    let written: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&routes).unwrap()).unwrap();
    assert_eq!(written.len(), 20);
    assert!(
        written
            .iter()
            .all(|r| r["instructions"].as_array().unwrap().is_empty())
    );

    // Pre-exploration without the evaluation paths: val_seen's two paths (E→…→D, B→C) are
    // among the 20 and are left out by their ends; the other 18 keep their order.
    let ends = |r: &serde_json::Value| {
        let p = r["path"].as_array().unwrap();
        (
            p[0].as_str().unwrap().to_owned(),
            p[p.len() - 1].as_str().unwrap().to_owned(),
        )
    };
    let kept = dir.path().join("R2R_pre.json");
    let routes_excluding = |exclude: &str| sample(&["--exclude-split", exclude], &kept);
    let v = json_of(&routes_excluding("val_seen"));
    assert_eq!(
        (v["routes"].as_u64(), v["excluded_routes"].as_u64()),
        (Some(18), Some(2))
    );
    assert_eq!(v["excluded_paths"], 2);
    let left: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&kept).unwrap()).unwrap();
    let expected: Vec<_> = written
        .iter()
        .map(ends)
        .filter(|e| *e != (E.to_owned(), D.to_owned()) && *e != (B.to_owned(), C.to_owned()))
        .collect();
    assert_eq!(left.iter().map(ends).collect::<Vec<_>>(), expected);
    // The same paths given as an R2R-format file; a split that does not exist is refused
    // naming its file.
    let file = dir.path().join("R2R_val_seen.json");
    assert_eq!(json_of(&routes_excluding(file.to_str().unwrap()))["routes"], 18);
    let out = routes_excluding("nosuch");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("R2R_nosuch.json"), "{err}");
}

#[test]
fn every_subcommand_has_help_and_bad_flags_fail() {
    for args in [
        &["--help"][..],
        &["stats", "--help"],
        &["candidates", "--help"],
        &["features", "convert", "--help"],
        &["features", "geometry", "--help"],
        &["features", "info", "--help"],
        &["routes", "--help"],
        &["score", "--help"],
        &["bench", "--help"],
        &["demo", "--help"],
        &["synth", "--help"],
    ] {
        let out = r2r(args);
        assert!(out.status.success(), "{args:?}");
        assert!(String::from_utf8_lossy(&out.stdout).contains("Usage"), "{args:?}");
    }
    assert!(!r2r(&["stats"]).status.success(), "--data-dir is required");
    let out = r2r(&["stats", "--data-dir", "/nonexistent-dataset", "--json"]);
    assert!(!out.status.success());
    assert!(out.stdout.is_empty(), "errors print nothing on stdout");
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent-dataset"));
}

#[test]
fn synth_then_demo_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let world = dir.path().join("world");
    let v = json_of(&r2r(&[
        "synth",
        "--seed",
        "5",
        "--out",
        &dir_arg(&world),
        "--buildings",
        "3",
        "--unseen-buildings",
        "1",
        "--feature-dim",
        "16",
        "--train-routes",
        "10",
        "--json",
    ]));
    assert_eq!(v["splits"]["train"]["routes"], 30);
    assert_eq!(v["splits"]["train"]["episodes"], 90);
    assert_eq!(v["splits"]["val_unseen"]["routes"], 30);
    let stats = json_of(&r2r(&["stats", "--data-dir", &dir_arg(&world), "--json"]));
    assert_eq!(stats["graph"]["scans"], 4);
    let demo = json_of(&r2r(&["demo", "--out", &dir_arg(&world), "--json"]));
    for split in ["val_seen", "val_unseen"] {
        assert_eq!(demo[split]["teacher"]["sr"], 1.0);
        assert_eq!(demo[split]["teacher"]["spl"], 1.0);
        assert!(demo[split]["random"]["sr"].as_f64().unwrap() < 0.5);
    }
    // The files it wrote are scored the same by `r2r score`.
    let again = json_of(&r2r(&[
        "score",
        "--data-dir",
        &dir_arg(&world),
        "--results",
        &dir_arg(&world.join("results_val_unseen_random.json")),
        "--split",
        "val_unseen",
        "--json",
    ]));
    assert_eq!(again, demo["val_unseen"]["random"]);
    let out = r2r(&["synth", "--out", &dir_arg(&world), "--buildings", "0"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("training building"));
}
