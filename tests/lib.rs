//! Helpers for the end-to-end tests: where the workspace's release binaries are.
//! Must not depend on the workspace's crates: the tests drive the binaries as a user would.

use std::path::PathBuf;

/// `target/<profile>/<name>`, next to the running test binary (`target/<profile>/deps/`).
/// The README's test command builds every binary before it runs the tests.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    let profile_dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("target/<profile>/deps/<test>");
    let path = profile_dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: build the binaries first (`cargo build --release --bins`)",
        path.display()
    );
    path
}

/// A tiny synthetic world written by `r2r synth` into `dir/world{seed}`: 2 training and 1
/// held-out building, 16-d features, 12 training routes per building.
pub fn tiny_world(dir: &std::path::Path, seed: &str) -> PathBuf {
    let w = dir.join(format!("world{seed}"));
    let out = std::process::Command::new(binary("r2r"))
        .args(["synth", "--seed", seed, "--out"])
        .arg(&w)
        .args([
            "--buildings",
            "2",
            "--unseen-buildings",
            "1",
            "--feature-dim",
            "16",
        ])
        .args([
            "--train-routes",
            "12",
            "--val-seen-routes",
            "3",
            "--val-unseen-routes",
            "6",
        ])
        .output()
        .expect("r2r runs");
    assert!(
        out.status.success(),
        "r2r synth: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    w
}
