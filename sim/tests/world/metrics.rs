use sim::dataset::Split;
use sim::metrics::{ResultEntry, ScoreError, score_path, score_results};

use crate::fixture::{self, A, B, C, D, E};

fn entry(id: &str, path: &[&str]) -> ResultEntry {
    ResultEntry {
        instr_id: id.to_owned(),
        trajectory: path.iter().map(|v| ((*v).to_owned(), 0.0, 0.0)).collect(),
    }
}

/// Reference E-A-C-D (ℓ = 3 + 2.5 + 2√2 = 8.328). Trajectory E-A-B-A-C-D:
/// NL = 3 + 2 + 2 + 2.5 + 2√2 = 12.328, NE 0, SPL = 8.328 / 12.328. DTW by hand: every point matches a
/// reference point at cost 0 except B, whose cheapest match (A) costs 2 m, so DTW = 2 and
/// nDTW = exp(−2 / (4 · 3)) = exp(−1/6).
#[test]
fn detour_metrics_by_hand() {
    let (_dir, world) = fixture::dataset();
    let v = |id| fixture::local(&world, id);
    let scan = world.scan(0);
    let cd = 8f64.sqrt();
    let shortest = 3.0 + 2.5 + cd;
    let m = score_path(
        scan,
        &[v(E), v(A), v(C), v(D)],
        &[v(E), v(A), v(B), v(A), v(C), v(D)],
    );
    assert!((m.nl - (3.0 + 2.0 + 2.0 + 2.5 + cd)).abs() < 1e-12);
    assert_eq!(m.ne, 0.0);
    assert!(m.success && m.oracle_success);
    assert!((m.spl - shortest / (shortest + 4.0)).abs() < 1e-12);
    assert!((m.ndtw - (-1.0f64 / 6.0).exp()).abs() < 1e-12);
    assert_eq!(m.sdtw, m.ndtw);
    assert_eq!(m.steps, 5);
}

/// Stopping at once at E: NL 0, NE = 8.328 (fail, oracle fail, SPL 0). DTW of [E]
/// against E-A-C-D sums d(E, ·) = 0 + 3 + 5.5 + 8.328 = 16.828, nDTW = exp(−16.828/12).
/// Stopping at C after E-A-B-C: NE = 2√2 < 3 (success), NL = 3 + 2 + √4.25 = 7.06 < ℓ,
/// so SPL = 1.
#[test]
fn failure_and_near_miss_by_hand() {
    let (_dir, world) = fixture::dataset();
    let v = |id| fixture::local(&world, id);
    let scan = world.scan(0);
    let cd = 8f64.sqrt();
    let reference = [v(E), v(A), v(C), v(D)];
    let m = score_path(scan, &reference, &[v(E)]);
    assert_eq!(
        (m.nl, m.success, m.oracle_success, m.spl, m.sdtw),
        (0.0, false, false, 0.0, 0.0)
    );
    assert!((m.ne - (5.5 + cd)).abs() < 1e-12);
    assert!((m.ndtw - (-(3.0 + 5.5 + 5.5 + cd) / 12.0f64).exp()).abs() < 1e-12);
    let near = score_path(scan, &reference, &[v(E), v(A), v(B), v(C)]);
    assert!(near.success && (near.ne - cd).abs() < 1e-12);
    assert!((near.nl - (5.0 + 4.25f64.sqrt())).abs() < 1e-12);
    assert_eq!(near.spl, 1.0);
    // Oracle success without success: passing C then walking back to E.
    let oracle = score_path(scan, &reference, &[v(E), v(A), v(C), v(A), v(E)]);
    assert!(!oracle.success && oracle.oracle_success);
    assert!((oracle.oracle_error - cd).abs() < 1e-12);
}

#[test]
fn scorer_summarises_and_names_missing_duplicate_and_unknown_ids() {
    let (dir, world) = fixture::dataset();
    let split = Split::load(dir.path(), "val_seen", &world).unwrap();
    let ids: Vec<&str> = split.episodes.iter().map(|e| e.instr_id.as_str()).collect();
    assert_eq!(ids, ["1_0", "1_1", "2_0"]);
    let full = vec![
        entry("1_0", &[E, A, C, D]),
        entry("1_1", &[E]),
        entry("2_0", &[B, C]),
    ];
    let report = score_results(&world, &split, &full, false, true).unwrap();
    let s = report.summary;
    assert_eq!(s.episodes, 3);
    assert!((s.sr - 2.0 / 3.0).abs() < 1e-12);
    assert!((s.spl - 2.0 / 3.0).abs() < 1e-12);
    let e_to_d = 5.5 + 8f64.sqrt();
    assert!((s.ne - e_to_d / 3.0).abs() < 1e-12);
    assert!((s.nl - (e_to_d + 4.25f64.sqrt()) / 3.0).abs() < 1e-12);
    assert_eq!(report.per_episode.as_ref().unwrap()[1].instr_id, "1_1");

    let missing = score_results(&world, &split, &full[..2], false, false).unwrap_err();
    assert!(
        matches!(&missing, ScoreError::Missing { count: 1, ids, .. } if ids == "2_0"),
        "{missing}"
    );
    assert!(missing.to_string().contains("2_0"));
    let partial = score_results(&world, &split, &full[..2], true, false).unwrap();
    assert_eq!(partial.summary.episodes, 2);
    let mut duplicated = full.clone();
    duplicated.push(entry("1_1", &[E]));
    let err = score_results(&world, &split, &duplicated, false, false).unwrap_err();
    assert!(
        matches!(&err, ScoreError::Duplicate { ids, .. } if ids == "1_1"),
        "{err}"
    );
    let mut unknown = full.clone();
    unknown.push(entry("7_0", &[E]));
    let err = score_results(&world, &split, &unknown, false, false).unwrap_err();
    assert!(
        matches!(&err, ScoreError::Unknown { ids, .. } if ids == "7_0"),
        "{err}"
    );
    let wrong_start = vec![
        entry("1_0", &[A, C, D]),
        entry("1_1", &[E]),
        entry("2_0", &[B, C]),
    ];
    let err = score_results(&world, &split, &wrong_start, false, false).unwrap_err();
    assert!(matches!(err, ScoreError::WrongStart { .. }));
    let bad_vp = vec![
        entry("1_0", &[E, "nowhere"]),
        entry("1_1", &[E]),
        entry("2_0", &[B, C]),
    ];
    let err = score_results(&world, &split, &bad_vp, false, false).unwrap_err();
    assert!(
        err.to_string().contains("nowhere") && err.to_string().contains("1_0"),
        "{err}"
    );
}
