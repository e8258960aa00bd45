//! `learner compare`: a table and curves of several training runs side by side, from
//! their `metrics.jsonl`: for each run the evaluation chosen on the selection split (best
//! SR there), its SR, SPL and NL on every split, the seen − unseen gap, and the last
//! evaluation; one plot of each run's SR on the selection split per iteration. What
//! `scripts/real.sh` writes `docs/results/real.md` with.
//!
//! Runs that name a group (`,group=NAME`: the seeds of one arm) are also summed up per
//! group at the iterations every grouped run evaluated: each seed's mean and best SR there,
//! their mean and spread (max − min), and each group against the first on the selection
//! split, with whether the difference is beyond both groups' seed spreads.

use std::collections::{BTreeMap, BTreeSet};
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
    /// The arm this run is one seed of: runs of one group are summed up together.
    pub group: Option<String>,
}

impl std::str::FromStr for Arm {
    type Err = String;
    /// `label=DIR`, or `DIR` (labelled by its folder name), optionally followed by
    /// `,after=N`, `,from=N` and `,group=NAME` in any order.
    fn from_str(s: &str) -> Result<Arm, String> {
        let (mut s, mut after, mut from, mut group) = (s, 0, 0, None);
        while let Some((rest, tail)) = s.rsplit_once(',') {
            let (field, n) = match tail.split_once('=') {
                Some(("after", n)) => (&mut after, n),
                Some(("from", n)) => (&mut from, n),
                Some(("group", name)) if !name.trim().is_empty() => {
                    group = Some(name.trim().to_owned());
                    s = rest;
                    continue;
                }
                Some(("group", _)) => return Err(format!("`{tail}`: takes a name")),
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
            group,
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

/// Picks each arm's best evaluation on `select` from its records (`records[k]` are
/// `arms[k]`'s, as `records_of` reads them).
pub fn collect(arms: &[Arm], records: &[Vec<EvalRecord>], select: &str) -> Result<Vec<ArmResult>> {
    if arms.is_empty() {
        bail!("no runs to compare (give --run LABEL=DIR)");
    }
    arms.iter()
        .zip(records)
        .map(|(arm, records)| {
            let path = arm.dir.join("metrics.jsonl");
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

/// One split of a group: its seeds' mean and best SR at the shared iterations (fractions).
#[derive(Debug, Clone, serde::Serialize)]
pub struct SeedStats {
    /// Each run's mean SR over the shared iterations, in the group's order.
    pub means: Vec<f64>,
    /// Each run's best SR at the shared iterations.
    pub bests: Vec<f64>,
    pub mean: f64,
    /// max − min of `means`: how far the seeds of one arm lie apart.
    pub spread: f64,
    pub best_mean: f64,
    pub best_spread: f64,
}

impl SeedStats {
    fn of(means: Vec<f64>, bests: Vec<f64>) -> SeedStats {
        let avg = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let spread = |v: &[f64]| {
            let (lo, hi) = v.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
                (lo.min(x), hi.max(x))
            });
            hi - lo
        };
        SeedStats {
            mean: avg(&means),
            spread: spread(&means),
            best_mean: avg(&bests),
            best_spread: spread(&bests),
            means,
            bests,
        }
    }
}

/// One arm over its seeds.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GroupResult {
    pub name: String,
    /// The labels of its runs.
    pub runs: Vec<String>,
    pub splits: BTreeMap<String, SeedStats>,
    /// On the selection split: this group's mean minus the first group's (0 for the first).
    pub versus_first: f64,
    /// Whether `versus_first` is larger in size than both groups' spreads on the selection
    /// split; `None` for the first group and where either group has a single seed (a
    /// spread of one seed says nothing).
    pub beyond_spreads: Option<bool>,
}

/// The groups of a comparison, at the iterations all their runs share.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Groups {
    /// The iterations at which every grouped run evaluated every split.
    pub iterations: Vec<u64>,
    pub groups: Vec<GroupResult>,
}

/// Sums up the runs that name a group (in the order groups first appear), at the
/// iterations every grouped run evaluated on all of `splits` and `select`; `None` when no
/// run names one. `records[k]` are `arms[k]`'s.
pub fn groups(
    arms: &[Arm],
    records: &[Vec<EvalRecord>],
    splits: &[String],
    select: &str,
) -> Result<Option<Groups>> {
    let mut names: Vec<&str> = Vec::new();
    for name in arms.iter().filter_map(|a| a.group.as_deref()) {
        if !names.contains(&name) {
            names.push(name);
        }
    }
    if names.is_empty() {
        return Ok(None);
    }
    let mut wanted: Vec<&str> = splits.iter().map(String::as_str).collect();
    if !wanted.contains(&select) {
        wanted.push(select);
    }
    // Each grouped run's SR per split, by iteration.
    let mut runs: Vec<(&Arm, BTreeMap<u64, Vec<f64>>)> = Vec::new();
    for (arm, records) in arms.iter().zip(records).filter(|(a, _)| a.group.is_some()) {
        let by_iter = records
            .iter()
            .filter_map(|r| {
                let srs: Option<Vec<f64>> = wanted.iter().map(|s| r.splits.get(*s).map(|m| m.sr)).collect();
                srs.map(|v| (r.iter, v))
            })
            .collect();
        runs.push((arm, by_iter));
    }
    let shared: BTreeSet<u64> = runs
        .iter()
        .map(|(_, by_iter)| by_iter.keys().copied().collect::<BTreeSet<u64>>())
        .reduce(|a, b| &a & &b)
        .unwrap_or_default();
    if shared.is_empty() {
        let each: Vec<String> = runs
            .iter()
            .map(|(arm, by_iter)| format!("{}: {:?}", arm.label, by_iter.keys().collect::<Vec<_>>()))
            .collect();
        bail!(
            "the grouped runs share no iteration evaluated on {}; theirs are {}",
            wanted.join(", "),
            each.join("; ")
        );
    }
    let mut groups: Vec<GroupResult> = names
        .iter()
        .map(|name| {
            let members: Vec<&(&Arm, BTreeMap<u64, Vec<f64>>)> = runs
                .iter()
                .filter(|(a, _)| a.group.as_deref() == Some(name))
                .collect();
            let splits = wanted
                .iter()
                .enumerate()
                .map(|(k, split)| {
                    let (means, bests) = members
                        .iter()
                        .map(|(_, by_iter)| {
                            let srs: Vec<f64> = shared.iter().map(|i| by_iter[i][k]).collect();
                            let best = srs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                            (srs.iter().sum::<f64>() / srs.len() as f64, best)
                        })
                        .unzip();
                    (split.to_string(), SeedStats::of(means, bests))
                })
                .collect();
            GroupResult {
                name: name.to_string(),
                runs: members.iter().map(|(a, _)| a.label.clone()).collect(),
                splits,
                versus_first: 0.0,
                beyond_spreads: None,
            }
        })
        .collect();
    let first = groups[0].splits[select].clone();
    for g in groups.iter_mut().skip(1) {
        let this = &g.splits[select];
        g.versus_first = this.mean - first.mean;
        let seeded = first.means.len() > 1 && this.means.len() > 1;
        g.beyond_spreads = seeded.then(|| g.versus_first.abs() > first.spread.max(this.spread));
    }
    Ok(Some(Groups {
        iterations: shared.into_iter().collect(),
        groups,
    }))
}

/// The markdown of the groups: per group its seeds, on each split the mean of its seeds'
/// means (spread) and of their bests (spread), its seeds' means on `select`, and its
/// difference from the first group there.
pub fn group_table(groups: &Groups, splits: &[String], select: &str) -> String {
    let pct = |x: f64| 100.0 * x;
    let mut shown: Vec<&str> = splits.iter().map(String::as_str).collect();
    if !shown.contains(&select) {
        shown.push(select);
    }
    let iterations: Vec<String> = groups.iterations.iter().map(u64::to_string).collect();
    let mut md = format!(
        "Arms over their seeds, at the {} iterations every grouped run evaluated ({}): each seed's \
         mean and best SR there, the mean of the seeds with their spread (max − min) in brackets, \
         and each arm against the first on {select} (beyond both spreads: the difference is \
         larger than either arm's spread of seed means; an arm of one seed has no spread).\n\n",
        iterations.len(),
        iterations.join(", ")
    );
    let mut header = String::from("| arm | seeds |");
    let mut rule = String::from("|---|---|");
    for s in &shown {
        write!(header, " {s} mean (spread) | {s} best (spread) |").unwrap();
        rule.push_str("---|---|");
    }
    write!(
        header,
        " {select} seed means | {select} − first | beyond both spreads |"
    )
    .unwrap();
    rule.push_str("---|---|---|");
    writeln!(md, "{header}\n{rule}").unwrap();
    for (k, g) in groups.groups.iter().enumerate() {
        let mut row = format!("| {} | {} |", g.name, g.runs.len());
        for s in &shown {
            let st = &g.splits[*s];
            write!(
                row,
                " {:.2} ({:.2}) | {:.2} ({:.2}) |",
                pct(st.mean),
                pct(st.spread),
                pct(st.best_mean),
                pct(st.best_spread)
            )
            .unwrap();
        }
        let seeds: Vec<String> = g.splits[select]
            .means
            .iter()
            .map(|m| format!("{:.2}", pct(*m)))
            .collect();
        write!(row, " {} |", seeds.join(", ")).unwrap();
        if k == 0 {
            row.push_str(" – | – |");
        } else {
            let beyond = match g.beyond_spreads {
                Some(true) => "yes",
                Some(false) => "no",
                None => "one seed",
            };
            write!(row, " {:+.2} | {beyond} |", pct(g.versus_first)).unwrap();
        }
        writeln!(md, "{row}").unwrap();
    }
    md
}

/// Writes `out.md` (the table, with `title`, and the groups' table when runs name groups),
/// `out.json` (each run's best and last evaluation), `out.groups.json` (the groups, when
/// there are any) and `out.png` (SR on `select` per iteration, one curve per run);
/// returns the markdown.
pub fn write(arms: &[Arm], splits: &[String], select: &str, out: &Path, title: &str) -> Result<String> {
    let records: Vec<Vec<EvalRecord>> = arms.iter().map(records_of).collect::<Result<_>>()?;
    let results = collect(arms, &records, select)?;
    let mut md = format!("# {title}\n\nBest evaluation of each run chosen on {select} (SR, SPL in %).\n\n");
    md.push_str(&table(&results, splits, select));
    if let Some(groups) = groups(arms, &records, splits, select)? {
        md.push('\n');
        md.push_str(&group_table(&groups, splits, select));
        let path = out.with_extension("groups.json");
        std::fs::write(&path, serde_json::to_string_pretty(&groups)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let md_path = out.with_extension("md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    let json_path = out.with_extension("json");
    std::fs::write(&json_path, serde_json::to_string_pretty(&results)?)
        .with_context(|| format!("writing {}", json_path.display()))?;
    let series: Vec<(String, Vec<(f64, f64)>)> = arms
        .iter()
        .zip(&records)
        .map(|(arm, records)| {
            let points = records
                .iter()
                .filter_map(|r| r.splits.get(select).map(|m| (r.iter as f64, 100.0 * m.sr)))
                .collect();
            (arm.label.clone(), points)
        })
        .collect();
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

    #[test]
    fn groups_sum_up_seeds_at_the_iterations_all_their_runs_share() {
        let dir = tempfile::tempdir().unwrap();
        let run = |name: &str, lines: &[(u64, f64, f64)]| {
            let d = dir.path().join(name);
            std::fs::create_dir_all(&d).unwrap();
            let text: Vec<String> = lines.iter().map(|&(i, a, b)| line(i, a, b)).collect();
            std::fs::write(d.join("metrics.jsonl"), text.join("\n")).unwrap();
            d.display().to_string()
        };
        // Arm A continues a follower from 1,000 (a0 also evaluated 1,800, which B's runs
        // did not); arm B starts from that follower's 1,000 (b1's last, 1,650, unshared).
        let a0 = run(
            "a0",
            &[
                (1000, 0.1, 0.1),
                (1200, 0.30, 0.40),
                (1400, 0.32, 0.42),
                (1600, 0.34, 0.44),
                (1800, 0.9, 0.9),
            ],
        );
        let a1 = run(
            "a1",
            &[(1200, 0.28, 0.38), (1400, 0.30, 0.40), (1600, 0.36, 0.46)],
        );
        let b0 = run("b0", &[(200, 0.40, 0.50), (400, 0.40, 0.48), (600, 0.38, 0.46)]);
        let b1 = run(
            "b1",
            &[
                (200, 0.36, 0.44),
                (400, 0.38, 0.46),
                (600, 0.40, 0.48),
                (650, 0.1, 0.1),
            ],
        );
        let c0 = run(
            "c0",
            &[(1200, 0.30, 0.42), (1400, 0.30, 0.42), (1600, 0.30, 0.42)],
        );
        let c1 = run(
            "c1",
            &[(1200, 0.30, 0.44), (1400, 0.30, 0.40), (1600, 0.30, 0.42)],
        );
        let d0 = run("d0", &[(1200, 0.5, 0.5), (1400, 0.5, 0.5), (1600, 0.5, 0.5)]);
        let plain = run("plain", &[(600, 0.5, 0.5)]);
        let arms: Vec<Arm> = [
            format!("A, seed 0={a0},after=1000,group=A"),
            format!("A, seed 1={a1},group=A"),
            format!("B, seed 0={b0},from=1000,group=B"),
            format!("B, seed 1={b1},group=B,from=1000"),
            format!("C, seed 0={c0},group=C"),
            format!("C, seed 1={c1},group=C"),
            format!("D={d0},group=D"),
            format!("ungrouped={plain}"),
        ]
        .iter()
        .map(|s| s.parse().unwrap())
        .collect();
        let splits = vec!["devval_seen".to_owned(), "devunseen".to_owned()];
        let out = dir.path().join("seeds");
        let md = write(&arms, &splits, "devunseen", &out, "t").unwrap();
        // Shared: 1,200, 1,400, 1,600. A's devunseen seed means .42 and .4133 (bests .44,
        // .46): 41.67 (spread 0.67), bests 45.00 (2.00); B's .48 and .46: 47.00 (2.00), 5.33
        // above A, beyond both spreads; C's seeds both .42: +0.33, inside A's 0.67; D has
        // a single seed, so no spread to be beyond.
        assert!(md.contains("(1200, 1400, 1600)"), "{md}");
        for row in [
            "| A | 2 | 31.67 (0.67) | 35.00 (2.00) | 41.67 (0.67) | 45.00 (2.00) | 42.00, 41.33 | – | – |",
            "| B | 2 | 38.67 (1.33) | 40.00 (0.00) | 47.00 (2.00) | 49.00 (2.00) | 48.00, 46.00 | +5.33 | yes |",
            "| C | 2 | 30.00 (0.00) | 30.00 (0.00) | 42.00 (0.00) | 43.00 (2.00) | 42.00, 42.00 | +0.33 | no |",
            "| D | 1 | 50.00 (0.00) | 50.00 (0.00) | 50.00 (0.00) | 50.00 (0.00) | 50.00 | +8.33 | one seed |",
        ] {
            assert!(md.contains(row), "{row}\n{md}");
        }
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.with_extension("groups.json")).unwrap())
                .unwrap();
        assert_eq!(json["iterations"], serde_json::json!([1200, 1400, 1600]));
        assert_eq!(
            json["groups"][1]["runs"],
            serde_json::json!(["B, seed 0", "B, seed 1"])
        );
        assert_eq!(json["groups"][1]["beyond_spreads"], serde_json::json!(true));
        assert_eq!(json["groups"][2]["beyond_spreads"], serde_json::json!(false));
        assert_eq!(json["groups"][3]["beyond_spreads"], serde_json::Value::Null);
        // Without groups there is no groups' table or file.
        let bare = dir.path().join("bare");
        let md = write(&arms[7..], &splits, "devunseen", &bare, "t").unwrap();
        assert!(!md.contains("Arms over their seeds") && !bare.with_extension("groups.json").exists());
        // Grouped runs that share no iteration are refused, naming each run's iterations.
        let late: Arm = format!("late={b0},from=5000,group=B").parse().unwrap();
        let e = write(&[arms[0].clone(), late], &splits, "devunseen", &out, "t").unwrap_err();
        let e = format!("{e:#}");
        assert!(
            e.contains("share no iteration") && e.contains("late: [5200, 5400, 5600]"),
            "{e}"
        );
        assert!("x=y,group=".parse::<Arm>().is_err());
    }
}
