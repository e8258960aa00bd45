use half::f16;
use sim::features::{Dtype, FeatureStore, PanoramaGather};
use sim::geometry::{BASE_DIM, base_features, write_geometry_store};

use crate::fixture::{self, A, B, C, D};

fn keys(n: usize) -> Vec<(String, String)> {
    (0..n).map(|i| ("scan".to_owned(), format!("vp{i}"))).collect()
}

fn ramp(n: usize, dim: usize) -> Vec<f32> {
    (0..n * 36 * dim).map(|i| (i % 1000) as f32 * 0.25).collect()
}

#[test]
fn binary_store_round_trips_in_f32_and_f16() {
    let dir = tempfile::tempdir().unwrap();
    let store = FeatureStore::from_f32(keys(3), 5, ramp(3, 5)).unwrap();
    for dtype in [Dtype::F32, Dtype::F16] {
        let path = dir.path().join(format!("s-{dtype:?}.r2rf"));
        store.write(&path, dtype).unwrap();
        let back = FeatureStore::open(&path).unwrap();
        assert_eq!((back.len(), back.dim(), back.dtype()), (3, 5, dtype));
        assert_eq!(back.keys(), store.keys());
        let mut a = vec![0.0; 5];
        let mut b = vec![0.0; 5];
        for row in 0..3 {
            for view in 0..36 {
                store.read_view(row, view, &mut a);
                back.read_view(row, view, &mut b);
                // Quarter steps below 250 are exact in f16.
                assert_eq!(a, b);
            }
        }
        assert_eq!(back.row_of("scan", "vp2"), Some(2));
    }
}

#[test]
fn tsv_round_trips_through_the_binary_store() {
    let dir = tempfile::tempdir().unwrap();
    let store = FeatureStore::from_f32(keys(2), 4, ramp(2, 4)).unwrap();
    let tsv = dir.path().join("f.tsv");
    store.write_tsv(&tsv).unwrap();
    let read = FeatureStore::read_tsv(&tsv, None).unwrap();
    assert_eq!(read.dim(), 4);
    assert_eq!(read.as_f32().unwrap(), store.as_f32().unwrap());
    let bin = dir.path().join("f.r2rf");
    read.write(&bin, Dtype::F32).unwrap();
    let tsv2 = dir.path().join("g.tsv");
    FeatureStore::open(&bin).unwrap().write_tsv(&tsv2).unwrap();
    assert_eq!(std::fs::read(&tsv).unwrap(), std::fs::read(&tsv2).unwrap());
}

#[test]
fn gather_places_visual_then_orientation_relative_to_current_view() {
    let (_dir, world) = fixture::dataset();
    let dim = 3;
    let n = world.total_viewpoints();
    let data: Vec<f16> = (0..n * 36 * dim)
        .map(|i| f16::from_f32((i % 512) as f32))
        .collect();
    let store = FeatureStore::from_f16(world.keys(), dim, data).unwrap();
    let gather = PanoramaGather::new(&store, &world, 8).unwrap();
    let a = fixture::local(&world, A);
    let mut env = sim::BatchEnv::new(&world, Default::default());
    let start = sim::env::EpisodeStart {
        scan: 0,
        start: a,
        goal: a,
        heading: std::f64::consts::FRAC_PI_2,
    };
    env.reset([start]).unwrap();
    let mut out = vec![0.0f32; 36 * (dim + 8)];
    gather.gather(&store, env.observations(), &mut out);
    let row = gather.row(world.global(0, a)) as usize;
    let width = dim + 8;
    for view in [0usize, 15, 29] {
        let slot = &out[view * width..(view + 1) * width];
        let first = ((row * 36 + view) * dim) % 512;
        assert_eq!(slot[0], first as f32);
        let v = sim::ViewIndex(view as u8);
        let rel = v.heading() - std::f64::consts::FRAC_PI_2; // agent faces view 15
        let want = [
            rel.sin() as f32,
            rel.cos() as f32,
            v.elevation().sin() as f32,
            v.elevation().cos() as f32,
        ];
        assert_eq!(&slot[dim..dim + 4], &want);
        assert_eq!(&slot[dim + 4..], &want);
    }
}

/// A's sector features worked by hand: B (0°, level) is A's only navigable neighbour in
/// view 12's sector, 2 m away; C (53.1°) falls in view 14's sector; D (29.7°, 26.4° up)
/// is visible but not navigable from A, in view 25's sector.
#[test]
fn geometry_features_by_hand() {
    let (dir, world) = fixture::dataset();
    let scan = world.scan(0);
    let a = fixture::local(&world, A);
    let f = base_features(scan, a);
    assert_eq!(f[12][0], 0.25, "one navigable neighbour (B) in view 12's sector");
    assert!((f[12][1] - (-2.0f32 / 3.0).exp()).abs() < 1e-6);
    assert_eq!(f[14][0], 0.25, "C in view 14's sector");
    assert_eq!(f[13][0], 0.0);
    assert_eq!(f[13][2], 0.5, "view 13's wedge (30° ± 40°) holds B and C");
    assert_eq!(f[5][0], 0.0);
    assert_eq!(f[12][11], 3.0 / 8.0, "A has 3 navigable neighbours");
    assert!(f.iter().all(|v| v[15] == 1.0));
    assert_eq!((f[25][0], f[25][3]), (0.0, 1.0 / 8.0));
    assert!((f[25][7] - 2.0).abs() < 1e-6, "D is 2 m higher");
    let _ = (B, C, D);
    // The store holds exactly these values in its first 16 dims, lifted dims follow.
    let path = dir.path().join("features/geometry.r2rf");
    write_geometry_store(&world, &path, 32, Dtype::F32).unwrap();
    let store = FeatureStore::open(&path).unwrap();
    assert_eq!(store.dim(), 32);
    let mut out = vec![0.0; 32];
    store.read_view(store.row_of(scan.name(), A).unwrap(), 12, &mut out);
    assert_eq!(&out[..BASE_DIM], &f[12]);
    assert!(out[BASE_DIM..].iter().all(|x| x.abs() <= 1.0));
    assert_eq!(sim::features::default_store_path(dir.path()), Some(path));
}

mod crafted_headers {
    use proptest::prelude::*;
    use sim::features::{Dtype, FeatureStore};

    /// A real store's bytes (3 viewpoints × 36 × 5, f16) and the folder it can be written in.
    fn real_store() -> (tempfile::TempDir, Vec<u8>) {
        let dir = tempfile::tempdir().unwrap();
        let store = FeatureStore::from_f32(super::keys(3), 5, super::ramp(3, 5)).unwrap();
        let path = dir.path().join("real.r2rf");
        store.write(&path, Dtype::F16).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        (dir, bytes)
    }

    /// Opening `bytes` as a store either gives the original's contents (only the padding
    /// before the data, which no reader looks at, may differ) or a `StoreError` naming the
    /// file: never a panic, never an abort.
    fn open_crafted(dir: &tempfile::TempDir, original: &[u8], bytes: &[u8]) -> Result<(), TestCaseError> {
        let path = dir.path().join("crafted.r2rf");
        std::fs::write(&path, bytes).unwrap();
        std::fs::write(dir.path().join("original.r2rf"), original).unwrap();
        let reference = FeatureStore::open(&dir.path().join("original.r2rf")).unwrap();
        match FeatureStore::open(&path) {
            Ok(store) => {
                prop_assert_eq!(store.keys(), reference.keys());
                prop_assert_eq!((store.dim(), store.dtype()), (reference.dim(), reference.dtype()));
                prop_assert_eq!(store.as_f16(), reference.as_f16());
            }
            Err(e) => prop_assert!(
                e.to_string().contains(&path.display().to_string()),
                "the error names the file: {}",
                e
            ),
        }
        Ok(())
    }

    /// Little-endian u64 and u32 fields of the 64-byte header: offset and width.
    const FIELDS: [(usize, usize); 9] = [
        (8, 4),  // version
        (12, 4), // dtype
        (16, 4), // views
        (20, 4), // dim
        (24, 8), // count
        (32, 8), // keys_len
        (40, 8), // data_offset
        (48, 8), // key table checksum
        (56, 8), // data checksum
    ];

    fn extreme() -> impl Strategy<Value = u64> {
        prop_oneof![
            Just(0u64),
            Just(1),
            Just(36),
            Just(64),
            Just(u64::from(u32::MAX)),
            Just(u64::MAX),
            Just(u64::MAX / 36),
            Just(1 << 62),
            any::<u64>(),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        #[test]
        fn a_header_field_set_to_anything_is_refused_by_name(field in 0..FIELDS.len(), value in extreme()) {
            let (dir, original) = real_store();
            let mut bytes = original.clone();
            let (at, width) = FIELDS[field];
            bytes[at..at + width].copy_from_slice(&value.to_le_bytes()[..width]);
            open_crafted(&dir, &original, &bytes)?;
        }

        #[test]
        fn random_header_bytes_are_refused_by_name(
            header in proptest::collection::vec(any::<u8>(), 64),
            keep_magic in any::<bool>(),
        ) {
            let (dir, original) = real_store();
            let mut bytes = original.clone();
            let from = if keep_magic { 8 } else { 0 };
            bytes[from..64].copy_from_slice(&header[from..]);
            open_crafted(&dir, &original, &bytes)?;
        }

        #[test]
        fn mutated_or_truncated_stores_are_refused_by_name(
            flips in proptest::collection::vec((any::<prop::sample::Index>(), 1u8..=255), 0..4),
            cut in any::<prop::sample::Index>(),
            truncate in any::<bool>(),
        ) {
            let (dir, original) = real_store();
            let mut bytes = original.clone();
            for (at, x) in &flips {
                let i = at.index(bytes.len());
                bytes[i] ^= x;
            }
            if truncate {
                bytes.truncate(cut.index(original.len()));
            }
            open_crafted(&dir, &original, &bytes)?;
        }
    }
}
