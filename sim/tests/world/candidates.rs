use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};

use proptest::prelude::*;
use sim::ViewIndex;
use sim::candidates::HALF_HFOV;
use sim::panorama::{orientation_feature, wrap_pi};

use crate::fixture::{self, A, B, C, D, E};

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

/// Worked by hand: A sees B at heading 0, C at atan2(2, 1.5) = 53.13°, E at 270°, all
/// level. Scanning the level-0 views: view 0 sees B; view 1 (30°) sees C (23.1° off)
/// and B (30° off), so C comes second; view 8 (240°) first sees E. The closest views are
/// at elevation 0 (level 1): B in 12, C in 14 (60°, 6.9° off), E in 21 (270°).
#[test]
fn fixture_candidates_of_a_by_hand() {
    let (_dir, world) = fixture::dataset();
    let list = world.candidates(0, fixture::local(&world, A));
    let got: Vec<(String, usize)> = list
        .iter()
        .map(|c| (world.scan(0).viewpoint_id(c.to).to_owned(), c.view.index()))
        .collect();
    assert_eq!(got, [(B.to_owned(), 12), (C.to_owned(), 14), (E.to_owned(), 21)]);
    let heading_c = 2f64.atan2(1.5);
    assert!(close(list[0].heading, 0.0));
    assert!(close(list[1].heading, heading_c));
    assert!(close(list[2].heading, 3.0 * FRAC_PI_2));
    assert!(list.iter().all(|c| close(c.elevation, 0.0)));
    assert!(close(list[1].distance, 2.5));
    // Relative to the default view 12 (heading 0) and to view 14 (heading 60°).
    let v12 = ViewIndex(12);
    assert!(close(list[0].rel_heading(v12), 0.0));
    assert!(close(list[1].rel_heading(v12), heading_c));
    assert!(close(list[2].rel_heading(v12), -FRAC_PI_2));
    let v14 = ViewIndex(14);
    assert!(close(list[0].rel_heading(v14), -PI / 3.0));
    assert!(close(list[1].rel_heading(v14), heading_c - PI / 3.0));
    assert!(close(list[2].rel_heading(v14), -5.0 * PI / 6.0));
}

/// C sees D straight ahead and 45° up: first in view 0, kept in view 24 (+30°, 15° off)
/// rather than 12 (45° off). A (233.1°) first appears in view 7, B (284.0°) in view 9;
/// their closest views are 20 (240°) and 21 (270°, 14.0° off rather than 16.0°).
#[test]
fn fixture_candidates_of_c_by_hand() {
    let (_dir, world) = fixture::dataset();
    let list = world.candidates(0, fixture::local(&world, C));
    let got: Vec<(String, usize)> = list
        .iter()
        .map(|c| (world.scan(0).viewpoint_id(c.to).to_owned(), c.view.index()))
        .collect();
    assert_eq!(got, [(D.to_owned(), 24), (A.to_owned(), 20), (B.to_owned(), 21)]);
    assert!(close(list[0].elevation, FRAC_PI_4));
    assert!(close(list[0].heading, 0.0));
    assert!(close(list[1].heading, (-2f64).atan2(-1.5) + 2.0 * PI));
    assert!(close(list[2].heading, (-2f64).atan2(0.5) + 2.0 * PI));
    assert!(close(list[0].distance, 8f64.sqrt()));
}

#[test]
fn start_view_snaps_heading_to_nearest_30_degrees() {
    let deg = |d: f64| d.to_radians();
    assert_eq!(ViewIndex::start(0.0), ViewIndex(12));
    assert_eq!(ViewIndex::start(deg(14.9)), ViewIndex(12));
    assert_eq!(ViewIndex::start(deg(15.1)), ViewIndex(13));
    assert_eq!(ViewIndex::start(1.6), ViewIndex(15)); // 91.7° → 90°
    assert_eq!(ViewIndex::start(deg(350.0)), ViewIndex(12)); // wraps to 0°
    assert_eq!(ViewIndex::start(deg(-31.0)), ViewIndex(23)); // −30° = 330°
    assert_eq!(ViewIndex(0).elevation(), -PI / 6.0);
    assert_eq!(ViewIndex(35).heading(), 11.0 * PI / 6.0);
}

#[test]
fn orientation_feature_repeats_sin_cos_quad() {
    let mut out = vec![0.0f32; 128];
    orientation_feature(FRAC_PI_2, -PI / 6.0, &mut out);
    for chunk in out.chunks(4) {
        assert!((chunk[0] - 1.0).abs() < 1e-7 && chunk[1].abs() < 1e-7);
        assert!((chunk[2] + 0.5).abs() < 1e-7 && (chunk[3] - 0.75f32.sqrt()).abs() < 1e-7);
    }
}

proptest! {
    /// The merge against brute force: a neighbour appears exactly once when some camera
    /// sees it; its view minimises the angular distance (earliest view on ties); the
    /// order is by first view seen, then angular distance within that view.
    #[test]
    fn candidate_merge_matches_brute_force(seed in 0u64..10_000, n in 2usize..14) {
        let world = crate::graph::random_world(seed, n, 0.4);
        let scan = world.scan(0);
        for from in 0..n as u32 {
            let p = scan.position(from);
            let mut expected = Vec::new();
            for &to in scan.navigable(from) {
                let q = scan.position(to);
                let (dx, dy, dz) = (q[0] - p[0], q[1] - p[1], q[2] - p[2]);
                let horizontal = dx.hypot(dy);
                let heading = dx.atan2(dy);
                let elevation = dz.atan2(horizontal);
                let mut first: Option<(usize, f64)> = None;
                let mut best: Option<(usize, f64)> = None;
                for view in 0..36 {
                    let v = ViewIndex(view as u8);
                    let rel_h = wrap_pi(heading - v.heading());
                    if rel_h.abs() > HALF_HFOV + 1e-12 || horizontal == 0.0 {
                        continue;
                    }
                    let angular = rel_h.hypot(elevation - v.elevation());
                    if first.is_none() { first = Some((view, angular)); }
                    if best.is_none_or(|(_, b)| angular < b) { best = Some((view, angular)); }
                }
                if let (Some(f), Some(b)) = (first, best) {
                    expected.push((f, to, b.0));
                }
            }
            expected.sort_by(|a, b| a.0.0.cmp(&b.0.0).then(a.0.1.total_cmp(&b.0.1)));
            let expected: Vec<(u32, usize)> = expected.into_iter().map(|(_, to, view)| (to, view)).collect();
            let ours: Vec<(u32, usize)> = world.candidates(0, from).iter().map(|c| (c.to, c.view.index())).collect();
            prop_assert_eq!(ours, expected, "viewpoint {}", from);
        }
    }
}
