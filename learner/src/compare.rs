//! `learner compare`: a table and curves of several training runs side by side, from
//! their `metrics.jsonl`: for each run the evaluation chosen on the selection split (best
//! SR there), its SR, SPL and NL on every split, the seen − unseen gap, and the last
//! evaluation; one plot of each run's SR on the selection split per iteration. What
//! `scripts/real.sh` writes `docs/results/real.md` with.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use crate::EvalRecord;

/// One run of the comparison: a label and its output folder.
#[derive(Debug, Clone)]
pub struct Arm {
    pub label: String,
    pub dir: PathBuf,
    /// Only evaluations after this iteration: a run continued from another's checkpoint
    /// counts its own, not those its `metrics.jsonl` kept from the run it was copied from.
    pub after: u64,
    /// Added to the run's iterations: a back-translation run started (`--init`) from a
    /// follower at iteration N counts from 0, and `from=N` shows its iteration k as the
    /// follower's N + k, on one axis with the runs that continued the follower itself.
    pub from: u64,
}

impl std::str::FromStr for Arm {
    type Err = String;
    /// `label=DIR`, or `DIR` (labelled by its folder name), optionally followed by
    /// `,after=N` and `,from=N` in either order.
    fn from_str(s: &str) -> Result<Arm, String> {
        let (mut s, mut after, mut from) = (s, 0, 0);
        while let Some((rest, tail)) = s.rsplit_once(',') {
            let (field, n) = match tail.split_once('=') {
                Some(("after", n)) => (&mut after, n),
                Some(("from", n)) => (&mut from, n),
                _ => break,
            };
            *field = n.parse().map_err(|_| format!("`{tail}`: takes an iteration"))?;
            s = rest;
        }
        let (label, dir) = match s.split_once('=') {
            Some((l, d)) => (l.to_owned(), PathBuf::from(d)),
            None => {
                let dir = PathBuf::from(s);
                let label = dir
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                (label, dir)
            }
        };
        if label.is_empty() {
            return Err(format!("`{s}`: expected LABEL=DIR or DIR"));
        }
        Ok(Arm {
            label,
            dir,
            after,
            from,
        })
    }
}

/// What one run reached.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ArmResult {
    pub label: String,
    pub dir: String,
    pub evaluations: usize,
    pub last_iter: u64,
    /// The evaluation with the best SR on the selection split.
    pub best: EvalRecord,
    pub last: EvalRecord,
}

/// An arm's evaluations, each at its iteration plus `from`, after its `after` iteration
/// (counted on the same shifted axis).
fn records_of(arm: &Arm) -> Result<Vec<EvalRecord>> {
    let records: Vec<EvalRecord> = crate::run::read_metrics(&arm.dir.join("metrics.jsonl"))?;
    Ok(records
        .into_iter()
        .map(|r| EvalRecord {
            iter: r.iter + arm.from,
            ..r
        })
        .filter(|r| r.iter > arm.after)
        .collect())
}

/// Reads each arm's `metrics.jsonl` and picks its best evaluation on `select`.
pub fn collect(arms: &[Arm], select: &str) -> Result<Vec<ArmResult>> {
    if arms.is_empty() {
        bail!("no runs to compare (give --run LABEL=DIR)");
    }
    arms.iter()
        .map(|arm| {
            let path = arm.dir.join("metrics.jsonl");
            let records = records_of(arm)?;
            let sr = |r: &EvalRecord| r.splits.get(select).map(|s| s.sr);
            let best = records
                .iter()
                .filter(|r| sr(r).is_some())
                .max_by(|a, b| {
                    sr(a)
                        .partial_cmp(&sr(b))
                        .expect("SR is a number")
                        .then(b.iter.cmp(&a.iter))
                })
                .with_context(|| match arm.after {
                    0 => format!("{}: no evaluation on {select}", path.display()),
                    n => format!(
                        "{}: no evaluation on {select} after iteration {n}",
                        path.display()
                    ),
                })?
                .clone();
            let last = records.last().expect("a best implies a last").clone();
            Ok(ArmResult {
                label: arm.label.clone(),
                dir: arm.dir.display().to_string(),
                evaluations: records.len(),
                last_iter: last.iter,
                best,
                last,
            })
        })
        .collect()
}

/// The markdown table: per run, iteration of the best evaluation, then SR, SPL, NL on each
/// of `splits` at it, the `splits[0]` − `splits[1]` SR gap, and the last evaluation's SR
/// on `select`.
pub fn table(results: &[ArmResult], splits: &[String], select: &str) -> String {
    let mut md = String::new();
    let mut header = String::from("| run | iterations | best at |");
    let mut rule = String::from("|---|---|---|");
    for s in splits {
        write!(header, " {s} SR | {s} SPL | {s} NL |").unwrap();
        rule.push_str("---|---|---|");
    }
    if splits.len() >= 2 {
        write!(header, " gap SR ({} − {}) |", splits[0], splits[1]).unwrap();
        rule.push_str("---|");
    }
    write!(header, " last {select} SR |").unwrap();
    rule.push_str("---|");
    writeln!(md, "{header}\n{rule}").unwrap();
    for r in results {
        let mut row = format!("| {} | {} | {} |", r.label, r.last_iter, r.best.iter);
        let get = |split: &str| r.best.splits.get(split);
        for s in splits {
            match get(s) {
                Some(m) => {
                    write!(row, " {:.1} | {:.1} | {:.2} |", 100.0 * m.sr, 100.0 * m.spl, m.nl).unwrap()
                }
                None => row.push_str(" – | – | – |"),
            }
        }
        if splits.len() >= 2 {
            match (get(&splits[0]), get(&splits[1])) {
                (Some(a), Some(b)) => write!(row, " {:+.1} |", 100.0 * (a.sr - b.sr)).unwrap(),
                _ => row.push_str(" – |"),
            }
        }
        match r.last.splits.get(select) {
            Some(m) => write!(row, " {:.1} |", 100.0 * m.sr).unwrap(),
            None => row.push_str(" – |"),
        }
        writeln!(md, "{row}").unwrap();
    }
    md
}

/// Writes `out.md` (the table, with `title`) and `out.png` (SR on `select` per
/// iteration, one curve per run); returns the table.
pub fn write(arms: &[Arm], splits: &[String], select: &str, out: &Path, title: &str) -> Result<String> {
    let results = collect(arms, select)?;
    let mut md = format!("# {title}\n\nBest evaluation of each run chosen on {select} (SR, SPL in %).\n\n");
    md.push_str(&table(&results, splits, select));
    let md_path = out.with_extension("md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    let json_path = out.with_extension("json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&results)?)
        .with_context(|| format!("writing {}", json_path.display()))?;
    let series: Vec<(String, Vec<(f64, f64)>)> = arms
        .iter()
        .map(|arm| {
            let points = records_of(arm)?
                .iter()
                .filter_map(|r| r.splits.get(select).map(|m| (r.iter as f64, 100.0 * m.sr)))
                .collect();
            Ok((arm.label.clone(), points))
        })
        .collect::<Result<_>>()?;
    let png = out.with_extension("png");
    crate::curve::plot_series(&png, &format!("{select} success rate"), "SR (%)", &series)
        .map_err(|e| anyhow::anyhow!("plotting {}: {e}", png.display()))?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(iter: u64, seen: f64, unseen: f64) -> String {
        let m = |sr: f64| serde_json::json!({"episodes": 10, "nl": 9.5, "ne": 6.0, "sr": sr, "osr": sr, "spl": sr / 2.0, "ndtw": 0.0, "sdtw": 0.0});
        serde_json::json!({"iter": iter, "devval_seen": m(seen), "devunseen": m(unseen)}).to_string()
    }

    #[test]
    fn the_best_evaluation_is_chosen_on_the_selection_split() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a");
        std::fs::create_dir_all(&a).unwrap();
        std::fs::write(
            a.join("metrics.jsonl"),
            [
                line(200, 0.30, 0.25),
                line(400, 0.50, 0.35),
                line(600, 0.60, 0.30),
            ]
            .join("\n"),
        )
        .unwrap();
        let arms = vec![format!("geometry={}", a.display()).parse::<Arm>().unwrap()];
        let splits = vec!["devval_seen".to_owned(), "devunseen".to_owned()];
        let out = dir.path().join("real");
        let md = write(&arms, &splits, "devunseen", &out, "t").unwrap();
        // Best on devunseen at 400 (35 %), not the best seen (600); gap 50 − 35.
        assert!(
            md.contains("| geometry | 600 | 400 | 50.0 | 25.0 | 9.50 | 35.0 | 17.5 | 9.50 | +15.0 | 30.0 |"),
            "{md}"
        );
        assert!(out.with_extension("png").is_file() && out.with_extension("json").is_file());
        // A continued run counts only its own evaluations.
        let after = |n: u64| {
            vec![
                format!("geometry={},after={n}", a.display())
                    .parse::<Arm>()
                    .unwrap(),
            ]
        };
        let md = write(&after(400), &splits, "devunseen", &out, "t").unwrap();
        assert!(md.contains("| geometry | 600 | 600 | 60.0 |"), "{md}");
        let arms = after(600);
        let e = write(&arms, &splits, "devunseen", &out, "t").unwrap_err();
        assert!(format!("{e:#}").contains("after iteration 600"), "{e:#}");
        assert!("x=y,after=z".parse::<Arm>().is_err());
        assert!("x=y,from=-1".parse::<Arm>().is_err());
        // A run started from another's iteration 1,000 shows its own iterations shifted;
        // after= counts on that axis, and a label may hold commas.
        let shifted = format!("BT, seed 0={},from=1000,after=1200", a.display())
            .parse::<Arm>()
            .unwrap();
        assert_eq!(
            (shifted.label.as_str(), shifted.from, shifted.after),
            ("BT, seed 0", 1000, 1200)
        );
        let md = write(&[shifted], &splits, "devunseen", &out, "t").unwrap();
        assert!(md.contains("| BT, seed 0 | 1600 | 1400 | 50.0 |"), "{md}");
        std::fs::write(a.join("metrics.jsonl"), "{\"iter\": 1}\nnot json\n").unwrap();
        let e = write(&arms, &splits, "devunseen", &out, "t").unwrap_err();
        assert!(format!("{e:#}").contains("metrics.jsonl:2"), "{e:#}");
    }
}
