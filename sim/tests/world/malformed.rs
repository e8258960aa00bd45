//! Bad input gets an error that names the file and the offending item.

use std::path::Path;

use sim::dataset::{DatasetError, Split};
use sim::features::{Dtype, FeatureStore, StoreError};
use sim::graph::{ConnectivityError, Scan};

use crate::fixture;

#[test]
fn truncated_connectivity_json_names_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x_connectivity.json");
    let text = serde_json::to_string_pretty(&fixture::entries()).unwrap();
    std::fs::write(&path, &text[..text.len() / 2]).unwrap();
    let err = Scan::load("x", &path).unwrap_err();
    assert!(matches!(err, ConnectivityError::Json { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("x_connectivity.json") && msg.contains("line"),
        "{msg}"
    );
}

#[test]
fn bad_pose_length_names_viewpoint() {
    let mut entries = fixture::entries();
    entries[2].pose.pop();
    let err = Scan::from_entries("x", &entries, Path::new("x_connectivity.json")).unwrap_err();
    assert!(
        matches!(&err, ConnectivityError::PoseLength { viewpoint, len: 15, entry: 2, .. } if viewpoint == fixture::C),
        "{err}"
    );
    assert!(err.to_string().contains(fixture::C));
    let mut entries = fixture::entries();
    entries[1].unobstructed.push(true);
    let err = Scan::from_entries("x", &entries, Path::new("x_connectivity.json")).unwrap_err();
    assert!(
        matches!(
            err,
            ConnectivityError::ArrayLength {
                field: "unobstructed",
                len: 7,
                expected: 6,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn tsv_with_wrong_feature_size_names_line_scan_and_viewpoint() {
    use base64::Engine;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.tsv");
    let good = base64::engine::general_purpose::STANDARD.encode(vec![0u8; 36 * 4 * 4]);
    let short = base64::engine::general_purpose::STANDARD.encode(vec![0u8; 35 * 4 * 4]);
    std::fs::write(
        &path,
        format!("s1\tv1\t640\t480\t60\t{good}\ns1\tv2\t640\t480\t60\t{short}\n"),
    )
    .unwrap();
    let err = FeatureStore::read_tsv(&path, None).unwrap_err();
    assert!(
        matches!(&err, StoreError::TsvFeatureSize { line: 2, viewpoint, values: 140, dim: 4, .. } if viewpoint == "v2"),
        "{err}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains("bad.tsv:2") && msg.contains("s1") && msg.contains("v2"),
        "{msg}"
    );
    std::fs::write(&path, "s1\tv1\t640\n").unwrap();
    assert!(matches!(
        FeatureStore::read_tsv(&path, None),
        Err(StoreError::Tsv { line: 1, .. })
    ));
}

#[test]
fn store_with_bad_checksum_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.r2rf");
    let keys = vec![("scan".to_owned(), "vp".to_owned())];
    FeatureStore::from_f32(keys, 2, vec![1.0; 72])
        .unwrap()
        .write(&path, Dtype::F32)
        .unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    std::fs::write(&path, &bytes).unwrap();
    let err = FeatureStore::open(&path).unwrap_err();
    assert!(matches!(err, StoreError::Checksum { what: "data", .. }), "{err}");
    assert!(err.to_string().contains("s.r2rf"));
    bytes[last] ^= 0x40;
    bytes[64] ^= 0x01; // first byte of the key table
    std::fs::write(&path, &bytes).unwrap();
    assert!(matches!(
        FeatureStore::open(&path),
        Err(StoreError::Checksum {
            what: "key table",
            ..
        })
    ));
    std::fs::write(&path, &bytes[..bytes.len() - 4]).unwrap();
    assert!(matches!(
        FeatureStore::open(&path),
        Err(StoreError::Truncated { .. })
    ));
    std::fs::write(
        &path,
        b"not a store at all, just some text....................................",
    )
    .unwrap();
    assert!(matches!(
        FeatureStore::open(&path),
        Err(StoreError::BadMagic { .. })
    ));
}

fn split_error(mutate: impl FnOnce(&mut serde_json::Value)) -> DatasetError {
    let (dir, world) = fixture::dataset();
    let mut json = fixture::r2r_json();
    mutate(&mut json);
    let path = dir.path().join("R2R_bad.json");
    std::fs::write(&path, serde_json::to_string_pretty(&json).unwrap()).unwrap();
    Split::load(dir.path(), "bad", &world).unwrap_err()
}

#[test]
fn r2r_annotation_errors_name_path_scan_and_viewpoint() {
    let err = split_error(|j| j[1]["scan"] = "mansion".into());
    assert!(
        matches!(&err, DatasetError::UnknownScan { path_id, scan, .. } if path_id == "2" && scan == "mansion"),
        "{err}"
    );
    assert!(err.to_string().contains("R2R_bad.json"));
    let err = split_error(|j| j[0]["path"][2] = "zzzz".into());
    assert!(
        matches!(&err, DatasetError::UnknownViewpoint { viewpoint, .. } if viewpoint == "zzzz"),
        "{err}"
    );
    // E→C is not an edge: a path that jumps.
    let err = split_error(|j| j[0]["path"] = serde_json::json!([fixture::E, fixture::C]));
    assert!(
        matches!(&err, DatasetError::NotAWalk { from, to, .. } if from == fixture::E && to == fixture::C),
        "{err}"
    );
    let err = split_error(|j| {
        j[1].as_object_mut().unwrap().remove("heading");
    });
    let msg = err.to_string();
    assert!(
        matches!(err, DatasetError::Json { .. })
            && msg.contains("missing field `heading`")
            && msg.contains("line"),
        "{msg}"
    );
    let err = split_error(|j| j[1]["path_id"] = 1.into());
    assert!(matches!(err, DatasetError::DuplicatePathId { .. }));
    let err = split_error(|j| j[1]["path"] = serde_json::json!([]));
    assert!(matches!(err, DatasetError::EmptyPath { .. }));
}
