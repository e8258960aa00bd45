//! Semantic views from public annotations (`sim::semantic`): object shares from REVERIE's
//! boxes, caption bags of words, and stores concatenated from others, on the hand-made
//! building of `sim::fixture`.

use std::path::Path;

use sim::World;
use sim::features::{Dtype, FeatureStore};
use sim::fixture;
use sim::semantic::*;

fn world(dir: &Path) -> World {
    fixture::write_dataset(dir).unwrap();
    World::load(dir).unwrap()
}

const MAPPING: &str = "index\traw_category\tcategory\tcount\tmpcat40index\tmpcat40\n\
    1\tchair\tchair\t10\t3\tchair\n\
    2\tarmchair\tchair\t4\t3\tchair\n\
    3\tpicture\tpicture\t9\t6\tpicture\n\
    4\twall\twall\t9\t1\twall\n";

/// mpcat40 classes, the union of each class's boxes as a share of the image, f32.
fn mpcat40_shares() -> ObjectsOptions {
    ObjectsOptions {
        classes: Classes::Mpcat40,
        combine: Combine::Union,
        transform: Transform::Share,
        training_scans: vec![],
        classes_from: None,
        dtype: Dtype::F32,
    }
}

fn write_bbox(dir: &Path, vp: &str, objects: serde_json::Value) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(
        bbox_path(dir, fixture::SCAN, vp),
        serde_json::to_string(&serde_json::json!({ vp: objects })).unwrap(),
    )
    .unwrap();
}

#[test]
fn union_area_counts_overlaps_once_and_clips_to_the_image() {
    assert_eq!(union_area(&[[0.0, 0.0, 10.0, 10.0]]), 100.0);
    // Two 10×10 boxes overlapping in a 5×10 strip: 150.
    assert_eq!(
        union_area(&[[0.0, 0.0, 10.0, 10.0], [5.0, 0.0, 10.0, 10.0]]),
        150.0
    );
    // One inside another.
    assert_eq!(union_area(&[[0.0, 0.0, 10.0, 10.0], [2.0, 2.0, 3.0, 3.0]]), 100.0);
    // Past the right edge: 630..650 keeps 10 columns.
    assert_eq!(union_area(&[[630.0, 0.0, 20.0, 2.0]]), 20.0);
    assert_eq!(union_area(&[]), 0.0);
}

#[test]
fn object_features_are_the_hand_computed_shares() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let (bbox, mapping) = (dir.path().join("bbox"), dir.path().join("map.tsv"));
    std::fs::write(&mapping, MAPPING).unwrap();
    // A: a chair in views 0 and 13, an armchair (also mpcat40 chair) overlapping it in
    // view 0, a picture in view 35 and an unlisted name in view 1.
    write_bbox(
        &bbox,
        fixture::A,
        serde_json::json!({
            "1": {"name": "chair", "visible_pos": [0, 13], "bbox2d": [[0, 0, 320, 240], [0, 0, 640, 480]]},
            "2": {"name": "Arm#chair", "visible_pos": [0], "bbox2d": [[160, 0, 320, 240]]},
            "3": {"name": "picture", "visible_pos": [35], "bbox2d": [[600, 400, 100, 100]]},
            "4": {"name": "gizmo", "visible_pos": [1], "bbox2d": [[0, 0, 64, 48]]}
        }),
    );
    write_bbox(&bbox, fixture::B, serde_json::json!({}));
    let out = dir.path().join("objects.r2rf");
    let options = mpcat40_shares();
    let report = write_objects(&w, &bbox, &mapping, &out, &options).unwrap();
    assert_eq!(report.dim, 41);
    assert_eq!((report.objects, report.unmapped_objects), (4, 1));
    assert_eq!(report.unmapped_names, vec!["gizmo".to_owned()]);
    assert_eq!(report.no_objects, 1, "B's file lists nothing");
    assert_eq!(report.missing_files, w.keys().len() - 2);
    let store = FeatureStore::open(&out).unwrap();
    assert_eq!(store.channels().unwrap().groups[0].names[3], "chair");
    let row = store.row_of(fixture::SCAN, fixture::A).unwrap();
    let mut v = vec![0.0f32; 41];
    store.read_view(row, 0, &mut v);
    // Union of [0,320]×[0,240] and [160,480]×[0,240]: 480·240 of 640·480 = 0.375.
    assert_eq!(v[3], 0.375);
    assert_eq!(v.iter().sum::<f32>(), 0.375);
    store.read_view(row, 13, &mut v);
    assert_eq!(v[3], 1.0);
    store.read_view(row, 35, &mut v);
    // Clipped to 40×80 of the image.
    assert_eq!(v[6], (40.0 * 80.0 / (640.0 * 480.0)) as f32);
    store.read_view(row, 1, &mut v);
    assert_eq!(v[0], 0.01, "the unlisted name counts as void");
    let b = store.row_of(fixture::SCAN, fixture::B).unwrap();
    let mut all = vec![0.0f32; 36 * 41];
    store.read_row(b, &mut all);
    assert!(all.iter().all(|&x| x == 0.0));

    // Sum instead of union: 0.25 + 0.25 in view 0.
    let sum = ObjectsOptions {
        combine: Combine::Sum,
        transform: Transform::Sqrt,
        ..options.clone()
    };
    write_objects(&w, &bbox, &mapping, &out, &sum).unwrap();
    let store = FeatureStore::open(&out).unwrap();
    store.read_view(row, 0, &mut v);
    assert_eq!(v[3], 0.5f64.sqrt() as f32);

    // Presence: 1 for each class a view shows, however little of it, else 0.
    let presence = ObjectsOptions {
        transform: Transform::Presence,
        ..options.clone()
    };
    write_objects(&w, &bbox, &mapping, &out, &presence).unwrap();
    let store = FeatureStore::open(&out).unwrap();
    store.read_view(row, 0, &mut v);
    assert_eq!((v[3], v.iter().sum::<f32>()), (1.0, 1.0));
    store.read_view(row, 35, &mut v);
    assert_eq!(
        (v[6], v.iter().sum::<f32>()),
        (1.0, 1.0),
        "a 40×80 corner is a picture"
    );
    store.read_view(row, 2, &mut v);
    assert!(v.iter().all(|&x| x == 0.0), "view 2 shows nothing");
    assert!("presence".parse::<Transform>().is_ok());
    assert!("binary".parse::<Transform>().unwrap_err().contains("presence"));

    // Raw classes, counted per object: chair, arm chair, picture, gizmo once each, so
    // min-count 1 keeps all four names, then the 41 mpcat40 channels.
    let raw = ObjectsOptions {
        classes: Classes::Raw { min_count: 1 },
        training_scans: vec![fixture::SCAN.into()],
        ..options.clone()
    };
    let report = write_objects(&w, &bbox, &mapping, &out, &raw).unwrap();
    assert_eq!(report.dim, 4 + 41);
    assert_eq!(report.unmapped_objects, 0, "every raw name has its channel");
    // No training building: no raw channel, every name goes to its mpcat40 class.
    let none = ObjectsOptions {
        training_scans: vec!["elsewhere".into()],
        ..raw.clone()
    };
    assert_eq!(write_objects(&w, &bbox, &mapping, &out, &none).unwrap().dim, 41);
    // The class list of an earlier store is reused exactly.
    write_objects(&w, &bbox, &mapping, &out, &raw).unwrap();
    let again = dir.path().join("again.r2rf");
    let from = ObjectsOptions {
        training_scans: vec![],
        classes_from: Some(out.clone()),
        ..raw
    };
    let report = write_objects(&w, &bbox, &mapping, &again, &from).unwrap();
    assert_eq!(
        report.classes,
        FeatureStore::open(&out).unwrap().channels().unwrap().groups[0].names
    );
}

#[test]
fn bad_object_files_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let (bbox, mapping) = (dir.path().join("bbox"), dir.path().join("map.tsv"));
    std::fs::write(&mapping, MAPPING).unwrap();
    let options = mpcat40_shares();
    let out = dir.path().join("o.r2rf");
    let check = |expect: &str| {
        let e = write_objects(&w, &bbox, &mapping, &out, &options)
            .unwrap_err()
            .to_string();
        let file = format!("{}_{}.json", fixture::SCAN, fixture::A);
        assert!(e.contains(&file) && e.contains(expect), "{e}");
    };
    write_bbox(
        &bbox,
        fixture::A,
        serde_json::json!({"7": {"name": "chair", "visible_pos": [36], "bbox2d": [[0, 0, 1, 1]]}}),
    );
    check("view index 36 outside 0–35");
    write_bbox(
        &bbox,
        fixture::A,
        serde_json::json!({"7": {"name": "chair", "visible_pos": [1, 2], "bbox2d": [[0, 0, 1, 1]]}}),
    );
    check("2 views in visible_pos but 1 boxes");
    std::fs::write(bbox_path(&bbox, fixture::SCAN, fixture::A), "{\"aaaa\": {").unwrap();
    check("not valid JSON: line 1");
    std::fs::write(bbox_path(&bbox, fixture::SCAN, fixture::A), "").unwrap();
    check("empty file");
    let missing = dir.path().join("nowhere");
    let e = write_objects(&w, &missing, &mapping, &out, &options)
        .unwrap_err()
        .to_string();
    assert!(e.contains("nowhere"), "{e}");
}

#[test]
fn views_map_to_the_nearest_sector_and_their_elevation_line() {
    // Headings 0, 30, ..., 330 → sectors 0 1 1 2 3 3 4 5 5 6 7 7.
    let sectors: Vec<usize> = (0..12).map(|v| caption_of_view(v).0).collect();
    assert_eq!(sectors, vec![0, 1, 1, 2, 3, 3, 4, 5, 5, 6, 7, 7]);
    assert_eq!(caption_of_view(0).1, 0, "views 0–11 look down");
    assert_eq!(caption_of_view(12).1, 1);
    assert_eq!(caption_of_view(35), (7, 2));
    for view in 0..36 {
        let (s, line) = caption_of_view(view);
        // The view's heading is within 30° of its sector's centre, and the same
        // heading at each elevation takes the same sector.
        let heading = 30.0 * (view % 12) as f64;
        let gap = (heading - 45.0 * s as f64).rem_euclid(360.0);
        assert!(gap.min(360.0 - gap) <= 15.0 + 1e-9, "view {view}");
        assert_eq!(sector_of_heading(heading), s);
        assert_eq!(caption_of_view(view % 12 + 12 * line).0, s);
    }
    assert_eq!(sector_of_heading(359.0), 0);
    assert_eq!(sector_of_heading(-44.0), 7);
}

fn write_captions_file(dir: &Path, scan: &str, value: serde_json::Value) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(captions_path(dir, scan), serde_json::to_string(&value).unwrap()).unwrap();
}

fn sectors(word: &str) -> Vec<String> {
    (0..8)
        .map(|s| format!("down: a {word}{s} floor\nmiddle: the hall {s}\ntop: a lamp"))
        .collect()
}

#[test]
fn caption_features_round_trip_the_view_mapping_and_the_vocabulary() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let caps = dir.path().join("caps");
    let mut a = sectors("rug");
    a[5] = "down: zebra stairs\nmiddle: hall\ntop: lamp".into();
    write_captions_file(
        &caps,
        fixture::SCAN,
        serde_json::json!({ fixture::A: a, fixture::B: sectors("rug") }),
    );
    // An unseen building's captions hold a word no training building has.
    write_captions_file(&caps, "unseen", serde_json::json!({ "v": sectors("okapi") }));
    let vocab = caption_vocab(&caps, &[fixture::SCAN.to_owned()], 100).unwrap();
    assert!(vocab.contains(&"zebra".to_owned()) && vocab.contains(&"lamp".to_owned()));
    assert!(
        !vocab.iter().any(|v| v.contains("okapi")),
        "no word of an unseen building"
    );
    assert_eq!(
        &vocab[..4],
        ["hall", "lamp", "floor", "rug"],
        "by lines containing them, then alphabetically"
    );
    let out = dir.path().join("captions.r2rf");
    let report = write_captions(&w, &caps, vocab.clone(), &out, Dtype::F32).unwrap();
    assert_eq!(report.missing_viewpoints, w.keys().len() - 2);
    let store = FeatureStore::open(&out).unwrap();
    let dim = store.dim();
    let zebra = vocab.iter().position(|v| v == "zebra").unwrap();
    let lamp = vocab.iter().position(|v| v == "lamp").unwrap();
    let row = store.row_of(fixture::SCAN, fixture::A).unwrap();
    let mut v = vec![0.0f32; dim];
    for view in 0..36 {
        store.read_view(row, view, &mut v);
        let (s, line) = caption_of_view(view);
        assert_eq!(v[zebra] == 1.0, s == 5 && line == 0, "view {view}");
        assert_eq!(v[lamp] == 1.0, line == 2, "view {view}");
    }
    // Reused through the store: exactly the same words, in the same order.
    assert_eq!(read_vocab(&out).unwrap(), vocab);
    let text = dir.path().join("vocab.txt");
    std::fs::write(&text, vocab.join("\n")).unwrap();
    assert_eq!(read_vocab(&text).unwrap(), vocab);
    std::fs::write(&text, "lamp\nhall\nlamp\n").unwrap();
    assert!(read_vocab(&text).unwrap_err().to_string().contains("line 3"));
    // A sector without its `top:` line is refused, naming file, viewpoint, sector.
    let mut bad = sectors("rug");
    bad[2] = "down: x\nmiddle: y".into();
    write_captions_file(&caps, fixture::SCAN, serde_json::json!({ fixture::A: bad }));
    let e = write_captions(&w, &caps, vocab, &out, Dtype::F32)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("house.json") && e.contains("aaaa") && e.contains("sector 2 has no `top:`"),
        "{e}"
    );
}

#[test]
fn concatenation_keeps_rows_groups_and_the_kept_channels() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let geometry = dir.path().join("geometry.r2rf");
    sim::geometry::write_geometry_store(&w, &geometry, 16, Dtype::F32).unwrap();
    let caps = dir.path().join("caps");
    write_captions_file(
        &caps,
        fixture::SCAN,
        serde_json::json!({ fixture::A: sectors("rug") }),
    );
    let captions = dir.path().join("captions.r2rf");
    let vocab = caption_vocab(&caps, &[fixture::SCAN.to_owned()], 3).unwrap();
    write_captions(&w, &caps, vocab, &captions, Dtype::F32).unwrap();
    let out = dir.path().join("all.r2rf");
    let channels = concat(
        &[geometry.clone(), captions.clone()],
        &out,
        &["geometry".into()],
        Dtype::F16,
    )
    .unwrap();
    let store = FeatureStore::open(&out).unwrap();
    assert_eq!(store.dim(), 19);
    assert_eq!(store.channels(), Some(&channels));
    assert_eq!(store.kept_channels(), (0..16).collect::<Vec<_>>());
    // Channels by name, as `evaluator run --remove` takes them.
    let word = channels.group("captions").unwrap().names[1].clone();
    assert_eq!(channels.resolve("captions"), Ok(vec![16, 17, 18]));
    assert_eq!(channels.resolve(&format!("captions:{word}")), Ok(vec![17]));
    assert_eq!(channels.label(17), Some(format!("captions:{word}")));
    assert_eq!(channels.label(3), Some("geometry:3".to_owned()));
    assert_eq!(channels.label(19), None);
    let e = channels.resolve("objects").unwrap_err();
    assert!(
        e.contains("no group `objects`") && e.contains("geometry, captions"),
        "{e}"
    );
    let e = channels.resolve("captions:okapi").unwrap_err();
    assert!(e.contains("no channel `okapi`"), "{e}");
    assert_eq!(channels.resolve("geometry:15"), Ok(vec![15]));
    let e = channels.resolve("geometry:16").unwrap_err();
    assert!(
        e.contains("no channel names") && e.contains("`geometry:15`"),
        "{e}"
    );
    for k in 0..19 {
        assert_eq!(
            channels.resolve(&channels.label(k).unwrap()),
            Ok(vec![k]),
            "label of {k}"
        );
    }
    let g = FeatureStore::open(&geometry).unwrap();
    let c = FeatureStore::open(&captions).unwrap();
    let (mut row, mut gr, mut cr) = (vec![0.0; 36 * 19], vec![0.0; 36 * 16], vec![0.0; 36 * 3]);
    for (scan, vp) in store.keys() {
        store.read_row(store.row_of(scan, vp).unwrap(), &mut row);
        g.read_row(g.row_of(scan, vp).unwrap(), &mut gr);
        c.read_row(c.row_of(scan, vp).unwrap(), &mut cr);
        for view in 0..36 {
            for k in 0..16 {
                assert_eq!(
                    row[view * 19 + k],
                    half::f16::from_f32(gr[view * 16 + k]).to_f32()
                );
            }
            assert_eq!(&row[view * 19 + 16..view * 19 + 19], &cr[view * 3..view * 3 + 3]);
        }
    }
    // The metadata is under the key-table checksum: an edited group name is caught.
    let mut bytes = std::fs::read(&out).unwrap();
    let at = bytes.windows(10).position(|w| w == b"\"geometry\"").unwrap();
    bytes[at + 1] = b'G';
    let edited = dir.path().join("edited.r2rf");
    std::fs::write(&edited, bytes).unwrap();
    let e = FeatureStore::open(&edited).unwrap_err().to_string();
    assert!(e.contains("key table checksum mismatch"), "{e}");
    let e = concat(&[geometry, captions], &out, &["colour".into()], Dtype::F16).unwrap_err();
    assert!(e.to_string().contains("--envdrop-keep colour"), "{e}");
}

/// A two-channel store over the fixture: `(view, channel, value)` cells per viewpoint.
fn write_cells(path: &Path, w: &World, cells: &[(&str, usize, usize, f32)]) {
    let channels =
        sim::features::Channels::single("objects", 2, vec!["chair".into(), "picture".into()], "test cells");
    let mut writer =
        sim::features::StoreWriter::create_with_channels(path, w.keys(), 2, Dtype::F32, Some(&channels))
            .unwrap();
    for (_, vp) in w.keys() {
        let mut row = vec![0.0f32; 36 * 2];
        for &(at, view, k, v) in cells {
            if at == vp {
                row[view * 2 + k] = v;
            }
        }
        writer.push_row(&row).unwrap();
    }
    writer.finish().unwrap();
}

#[test]
fn lookahead_pools_each_neighbours_panorama_into_the_view_of_its_direction() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let input = dir.path().join("objects.r2rf");
    // Panorama maxima (chair, picture): A (0.5, 0), B (0.25, 1), C (0, 0.75), D (1, 0),
    // E (0, 0.125).
    write_cells(
        &input,
        &w,
        &[
            (fixture::A, 5, 0, 0.5),
            (fixture::A, 6, 0, 0.25),
            (fixture::B, 0, 0, 0.25),
            (fixture::B, 20, 1, 1.0),
            (fixture::C, 35, 1, 0.75),
            (fixture::D, 12, 0, 1.0),
            (fixture::E, 3, 1, 0.125),
        ],
    );
    let row_of = |path: &Path, vp: &str| {
        let store = FeatureStore::open(path).unwrap();
        let mut row = vec![0.0f32; 36 * 2];
        store.read_row(store.row_of(fixture::SCAN, vp).unwrap(), &mut row);
        row
    };
    let expect = |cells: &[(usize, [f32; 2])]| {
        let mut row = vec![0.0f32; 36 * 2];
        for &(view, v) in cells {
            row[view * 2..view * 2 + 2].copy_from_slice(&v);
        }
        row
    };
    let out = dir.path().join("ahead.r2rf");
    let report = write_lookahead(&w, &input, &out, Reach::Navigable, Dtype::F32).unwrap();
    // Edges A–B, A–C, B–C, C–D, A–E, each counted from both ends.
    assert_eq!((report.viewpoints, report.neighbours, report.dim), (5, 10, 2));
    // From A (0, 0): B due north (heading 0°, view 12), C at 53.1° (view 14), E at 270°
    // (view 21).
    assert_eq!(
        row_of(&out, fixture::A),
        expect(&[(12, [0.25, 1.0]), (14, [0.0, 0.75]), (21, [0.0, 0.125])])
    );
    // From C (2, 1.5): A at 233.1° (view 20), B at 284.0° (view 21), D due north and
    // 45° up (view 24, the upper row).
    assert_eq!(
        row_of(&out, fixture::C),
        expect(&[(20, [0.5, 0.0]), (21, [0.25, 1.0]), (24, [1.0, 0.0])])
    );
    // The views are the simulator's candidate views.
    for c in w.candidates(0, w.scan(0).index_of(fixture::C).unwrap()) {
        assert!([20, 21, 24].contains(&c.view.index()), "{c:?}");
    }
    let store = FeatureStore::open(&out).unwrap();
    let group = store.channels().unwrap().group("ahead-objects").unwrap();
    assert_eq!(group.names, ["ahead:chair", "ahead:picture"]);
    assert!(!group.keep);

    // Visible within 5 m: from A also D (horizontal 4.03 m at 29.7°, 26.4° up: view 25);
    // from E (-3, 0) also B (3.6 m at 56.3°: view 14), not C (5.2 m) nor D.
    let report = write_lookahead(&w, &input, &out, Reach::Visible { radius: 5.0 }, Dtype::F32).unwrap();
    assert_eq!(
        row_of(&out, fixture::A),
        expect(&[
            (12, [0.25, 1.0]),
            (14, [0.0, 0.75]),
            (21, [0.0, 0.125]),
            (25, [1.0, 0.0])
        ])
    );
    assert_eq!(
        row_of(&out, fixture::E),
        expect(&[(15, [0.5, 0.0]), (14, [0.25, 1.0])])
    );
    // Within 2.5 m nothing is added to A (E, 3 m away, is navigable and stays).
    write_lookahead(&w, &input, &out, Reach::Visible { radius: 2.5 }, Dtype::F32).unwrap();
    assert_eq!(
        row_of(&out, fixture::A),
        expect(&[(12, [0.25, 1.0]), (14, [0.0, 0.75]), (21, [0.0, 0.125])])
    );
    // A: B, C, E, D; B: A, C, D (2.5 m), E (3.6 m); C: A, B, D; D: C, B, A; E: A, B.
    assert_eq!(report.neighbours, 16);
    let e = write_lookahead(&w, &input, &out, Reach::Visible { radius: 0.0 }, Dtype::F32).unwrap_err();
    assert!(e.to_string().contains("--radius 0"), "{e}");
    // Heading and elevation snap to their own grids.
    assert_eq!(nearest_view(0.1, 0.0).index(), 12);
    assert_eq!(nearest_view(6.2, -0.6).index(), 0);
    assert_eq!(nearest_view(std::f64::consts::PI, 1.2).index(), 30);
}
