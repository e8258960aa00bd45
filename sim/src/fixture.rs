//! A hand-made five-viewpoint building whose geometry is simple enough to work out
//! shortest paths, candidates, teacher actions, rewards and metrics by hand: the fixture
//! of the tests of `sim` and of the `r2r` command.
//!
//! ```text
//!   y                       D (2, 3.5, 3.5)   2 m above the others
//!   ^                       |
//!   |   B (0, 2)            |
//!   |   |  \                |
//!   |   |    C (2, 1.5) ----+
//!   |   |  /
//!   E---A (0, 0)                              E (-3, 0)
//!   +-----------> x
//! ```
//! Edges: A–B (2 m), A–C (2.5 m), B–C (√4.25 m), C–D (2√2 m, 45° up), A–E (3 m).
//! Entry F is excluded (`included: false`) though A lists it as unobstructed.

use std::path::Path;

use crate::graph::ConnectivityEntry;

pub const A: &str = "aaaa";
pub const B: &str = "bbbb";
pub const C: &str = "cccc";
pub const D: &str = "dddd";
pub const E: &str = "eeee";
pub const F: &str = "ffff";
pub const SCAN: &str = "house";

pub fn entries() -> Vec<ConnectivityEntry> {
    let ids = [A, B, C, D, E, F];
    let positions = [
        [0.0, 0.0, 1.5],
        [0.0, 2.0, 1.5],
        [2.0, 1.5, 1.5],
        [2.0, 3.5, 3.5],
        [-3.0, 0.0, 1.5],
        [1.0, -1.0, 1.5],
    ];
    let edges = [(0, 1), (0, 2), (1, 2), (2, 3), (0, 4), (0, 5)];
    (0..ids.len())
        .map(|i| {
            let mut pose = vec![0.0; 16];
            pose[0] = 1.0;
            pose[5] = 1.0;
            pose[10] = 1.0;
            pose[15] = 1.0;
            pose[3] = positions[i][0];
            pose[7] = positions[i][1];
            pose[11] = positions[i][2];
            let unobstructed = (0..ids.len())
                .map(|j| edges.iter().any(|&(a, b)| (a, b) == (i, j) || (b, a) == (i, j)))
                .collect();
            ConnectivityEntry {
                image_id: ids[i].to_owned(),
                pose,
                included: i != 5,
                visible: (0..ids.len()).map(|j| j != i).collect(),
                unobstructed,
                height: Some(1.5),
            }
        })
        .collect()
}

/// Two routes: E→A→C→D (path 1, heading 1.6 rad, snapped to 90°) and B→C (path 2).
pub fn r2r_json() -> serde_json::Value {
    serde_json::json!([
        {"distance": 8.33, "scan": SCAN, "path_id": 1, "path": [E, A, C, D], "heading": 1.6,
         "instructions": ["Walk to the doorway, go right and up the stairs.", "Go up the stairs and stop."]},
        {"distance": 2.06, "scan": SCAN, "path_id": 2, "path": [B, C], "heading": 0.0,
         "instructions": ["Walk right to the chair."]}
    ])
}

/// Writes the fixture as a dataset folder (connectivity + R2R_val_seen.json).
pub fn write_dataset(dir: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir.join("connectivity"))?;
    std::fs::write(
        dir.join(format!("connectivity/{SCAN}_connectivity.json")),
        serde_json::to_string(&entries()).expect("serialisable"),
    )?;
    std::fs::write(
        dir.join("R2R_val_seen.json"),
        serde_json::to_string(&r2r_json()).expect("serialisable"),
    )
}
