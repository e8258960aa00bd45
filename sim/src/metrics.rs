//! The official R2R metrics and the result-file scorer.
//!
//! Per episode, with graph shortest-path distances d: NL = Σ d(p_i, p_{i+1}) along the
//! trajectory; NE = d(final, goal); success SR = NE < 3 m; oracle success OSR = min_i
//! d(p_i, goal) < 3 m; SPL = SR · ℓ / max(ℓ, NL) with ℓ = d(start, goal); nDTW (Ilharco et
//! al. 2019) = exp(−DTW(P, R) / (|R| · 3 m)) with DTW over d between the trajectory P
//! (consecutive repeats of a viewpoint merged: turning in place is not a step) and the
//! reference path R; SDTW = SR · nDTW. Summaries are means over episodes.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::dataset::Split;
use crate::graph::Scan;
use crate::world::World;

pub const SUCCESS_RADIUS: f64 = 3.0;

/// One episode's metrics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PathMetrics {
    pub nl: f64,
    pub ne: f64,
    pub oracle_error: f64,
    pub success: bool,
    pub oracle_success: bool,
    pub spl: f64,
    pub ndtw: f64,
    pub sdtw: f64,
    /// Actions taken (trajectory points − 1).
    pub steps: usize,
}

/// Metrics of a trajectory (local viewpoint indices, start first) against a reference.
pub fn score_path(scan: &Scan, reference: &[u32], trajectory: &[u32]) -> PathMetrics {
    assert!(
        !reference.is_empty() && !trajectory.is_empty(),
        "paths must not be empty"
    );
    let goal = *reference.last().expect("non-empty");
    let start = reference[0];
    let nl: f64 = trajectory.windows(2).map(|w| scan.distance(w[0], w[1])).sum();
    let ne = scan.distance(*trajectory.last().expect("non-empty"), goal);
    let oracle_error = trajectory
        .iter()
        .map(|&v| scan.distance(v, goal))
        .fold(f64::INFINITY, f64::min);
    let success = ne < SUCCESS_RADIUS;
    let shortest = scan.distance(start, goal);
    let spl = if success {
        shortest / shortest.max(nl).max(f64::MIN_POSITIVE)
    } else {
        0.0
    };
    let spl = if success && shortest == 0.0 && nl == 0.0 {
        1.0
    } else {
        spl
    };
    let ndtw = ndtw(scan, trajectory, reference);
    PathMetrics {
        nl,
        ne,
        oracle_error,
        success,
        oracle_success: oracle_error < SUCCESS_RADIUS,
        spl,
        ndtw,
        sdtw: if success { ndtw } else { 0.0 },
        steps: trajectory.len() - 1,
    }
}

/// Normalised dynamic time warping, threshold 3 m.
pub fn ndtw(scan: &Scan, trajectory: &[u32], reference: &[u32]) -> f64 {
    let mut query: Vec<u32> = trajectory.to_vec();
    query.dedup();
    let m = reference.len();
    let mut prev = vec![f64::INFINITY; m + 1];
    let mut cur = vec![f64::INFINITY; m + 1];
    prev[0] = 0.0;
    for &q in &query {
        cur[0] = f64::INFINITY;
        for j in 1..=m {
            let best = prev[j].min(cur[j - 1]).min(prev[j - 1]);
            cur[j] = scan.distance(q, reference[j - 1]) + best;
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    (-prev[m] / (m as f64 * SUCCESS_RADIUS)).exp()
}

/// Means over episodes, rates as fractions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Summary {
    pub episodes: usize,
    pub nl: f64,
    pub ne: f64,
    pub sr: f64,
    pub osr: f64,
    pub spl: f64,
    pub ndtw: f64,
    pub sdtw: f64,
}

impl Summary {
    pub fn of<'a>(metrics: impl IntoIterator<Item = &'a PathMetrics>) -> Summary {
        let mut s = Summary::default();
        for m in metrics {
            s.episodes += 1;
            s.nl += m.nl;
            s.ne += m.ne;
            s.sr += f64::from(u8::from(m.success));
            s.osr += f64::from(u8::from(m.oracle_success));
            s.spl += m.spl;
            s.ndtw += m.ndtw;
            s.sdtw += m.sdtw;
        }
        if s.episodes > 0 {
            let n = s.episodes as f64;
            for v in [
                &mut s.nl,
                &mut s.ne,
                &mut s.sr,
                &mut s.osr,
                &mut s.spl,
                &mut s.ndtw,
                &mut s.sdtw,
            ] {
                *v /= n;
            }
        }
        s
    }
}

/// One entry of an official result file.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ResultEntry {
    pub instr_id: String,
    /// `[viewpoint, heading, elevation]` per point.
    pub trajectory: Vec<(String, f64, f64)>,
}

#[derive(Debug, thiserror::Error)]
pub enum ScoreError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: invalid result file: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error(
        "results for split {split}: {count} instr_id(s) missing: {ids} (use --allow-partial to score what is there)"
    )]
    Missing {
        split: String,
        count: usize,
        ids: String,
    },
    #[error("results for split {split}: {count} instr_id(s) appear more than once: {ids}")]
    Duplicate {
        split: String,
        count: usize,
        ids: String,
    },
    #[error("results for split {split}: {count} instr_id(s) not in the split: {ids}")]
    Unknown {
        split: String,
        count: usize,
        ids: String,
    },
    #[error("instr_id {instr_id}: empty trajectory")]
    EmptyTrajectory { instr_id: String },
    #[error("instr_id {instr_id}: viewpoint {viewpoint} is not in scan {scan}")]
    UnknownViewpoint {
        instr_id: String,
        scan: String,
        viewpoint: String,
    },
    #[error("instr_id {instr_id}: trajectory starts at {got}, the episode starts at {expected}")]
    WrongStart {
        instr_id: String,
        expected: String,
        got: String,
    },
}

/// A scored result file.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    #[serde(flatten)]
    pub summary: Summary,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub per_episode: Option<Vec<EpisodeReport>>,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeReport {
    pub instr_id: String,
    #[serde(flatten)]
    pub metrics: PathMetrics,
}

pub fn read_results(path: &Path) -> Result<Vec<ResultEntry>, ScoreError> {
    let text = std::fs::read_to_string(path).map_err(|source| ScoreError::Io {
        path: path.to_owned(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| ScoreError::Json {
        path: path.to_owned(),
        source,
    })
}

pub fn write_results(path: &Path, entries: &[ResultEntry]) -> Result<(), ScoreError> {
    let text = serde_json::to_string(entries).expect("result entries serialise");
    std::fs::write(path, text).map_err(|source| ScoreError::Io {
        path: path.to_owned(),
        source,
    })
}

fn list_ids(ids: &[&str]) -> String {
    const SHOWN: usize = 10;
    let mut text = ids.iter().take(SHOWN).copied().collect::<Vec<_>>().join(", ");
    if ids.len() > SHOWN {
        text.push_str(&format!(", … ({} more)", ids.len() - SHOWN));
    }
    text
}

/// Scores `results` against every episode of `split`. Unless `allow_partial`, each
/// instr_id of the split must appear exactly once; duplicates and unknown ids are
/// always errors.
pub fn score_results(
    world: &World,
    split: &Split,
    results: &[ResultEntry],
    allow_partial: bool,
    per_episode: bool,
) -> Result<Report, ScoreError> {
    let by_id: HashMap<&str, usize> = split
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.instr_id.as_str(), i))
        .collect();
    let mut seen = HashSet::new();
    let mut duplicates = Vec::new();
    let mut unknown = Vec::new();
    for r in results {
        if !by_id.contains_key(r.instr_id.as_str()) {
            unknown.push(r.instr_id.as_str());
        } else if !seen.insert(r.instr_id.as_str()) {
            duplicates.push(r.instr_id.as_str());
        }
    }
    if !unknown.is_empty() {
        return Err(ScoreError::Unknown {
            split: split.name.clone(),
            count: unknown.len(),
            ids: list_ids(&unknown),
        });
    }
    if !duplicates.is_empty() {
        duplicates.dedup();
        return Err(ScoreError::Duplicate {
            split: split.name.clone(),
            count: duplicates.len(),
            ids: list_ids(&duplicates),
        });
    }
    if !allow_partial {
        let missing: Vec<&str> = split
            .episodes
            .iter()
            .map(|e| e.instr_id.as_str())
            .filter(|id| !seen.contains(id))
            .collect();
        if !missing.is_empty() {
            return Err(ScoreError::Missing {
                split: split.name.clone(),
                count: missing.len(),
                ids: list_ids(&missing),
            });
        }
    }
    let mut episodes = Vec::with_capacity(results.len());
    let mut trajectory = Vec::new();
    for r in results {
        let episode = &split.episodes[by_id[r.instr_id.as_str()]];
        let scan = world.scan(episode.scan);
        trajectory.clear();
        for (vp, _, _) in &r.trajectory {
            trajectory.push(scan.index_of(vp).ok_or_else(|| ScoreError::UnknownViewpoint {
                instr_id: r.instr_id.clone(),
                scan: scan.name().to_owned(),
                viewpoint: vp.clone(),
            })?);
        }
        let Some(&first) = trajectory.first() else {
            return Err(ScoreError::EmptyTrajectory {
                instr_id: r.instr_id.clone(),
            });
        };
        if first != episode.start {
            return Err(ScoreError::WrongStart {
                instr_id: r.instr_id.clone(),
                expected: scan.viewpoint_id(episode.start).to_owned(),
                got: scan.viewpoint_id(first).to_owned(),
            });
        }
        let route = split.route_of(episode);
        episodes.push(EpisodeReport {
            instr_id: r.instr_id.clone(),
            metrics: score_path(scan, &route.path, &trajectory),
        });
    }
    let summary = Summary::of(episodes.iter().map(|e| &e.metrics));
    Ok(Report {
        summary,
        per_episode: per_episode.then_some(episodes),
    })
}

/// One row of the metrics table under [`SUMMARY_HEADER`].
pub fn summary_text(name: &str, s: &Summary) -> String {
    format!(
        "{name:<22} {:>6} {:>7.2} {:>7.2} {:>6.1} {:>6.1} {:>6.1} {:>6.1} {:>6.1}",
        s.episodes,
        s.nl,
        s.ne,
        100.0 * s.sr,
        100.0 * s.osr,
        100.0 * s.spl,
        100.0 * s.ndtw,
        100.0 * s.sdtw
    )
}

/// Header of the metrics table every binary prints.
pub const SUMMARY_HEADER: &str =
    "split                  episodes     NL      NE     SR    OSR    SPL   nDTW   SDTW";
