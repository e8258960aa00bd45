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
