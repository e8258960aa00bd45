//! `learner ablation`: the paper's Table 3 from a folder of runs that
//! `scripts/paper.sh` made: `DIR/seed<N>/<row>/eval.json` (what `evaluator run --json`
//! prints for the row's `best/`) and `DIR/seed<N>/speaker/bleu.json` (what `evaluator
//! speak --json` prints). Writes `DIR/ablation.md` (NL, NE, SR, SPL on val_seen and
//! val_unseen, mean over seeds with the spread) and `DIR/ablation.png`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use plotters::prelude::*;
use sim::metrics::Summary;

/// The table's rows, in the paper's order: (folder, label).
pub const ROWS: &[(&str, &str)] = &[
    ("il", "IL"),
    ("rl", "RL"),
    ("ilrl", "IL+RL"),
    ("bt-none", "IL+RL + BT (no dropout)"),
    ("bt-feat", "  + feature dropout"),
    ("bt-untied", "  + env dropout (untied)"),
    ("bt-tied", "  + env dropout (tied: the paper's method)"),
    ("preexplore", "pre-explore (tied, unseen buildings' routes)"),
];

const SPLITS: [&str; 2] = ["val_seen", "val_unseen"];

fn seeds(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("seed"))
        })
        .collect();
    found.sort();
    if found.is_empty() {
        bail!("{}: no seed*/ folders of runs", dir.display());
    }
    Ok(found)
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not the expected JSON", path.display()))
}

/// Mean and (min, max) of values.
fn spread(values: &[f64]) -> (f64, f64, f64) {
    let mean = values.iter().sum::<f64>() / values.len().max(1) as f64;
    let min = values.iter().copied().fold(f64::INFINITY, f64::min);
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (mean, min, max)
}

fn cell(values: &[f64], scale: f64, digits: usize) -> String {
    let (mean, min, max) = spread(values);
    if values.len() < 2 {
        format!("{:.*}", digits, mean * scale)
    } else {
        format!(
            "{:.*} ({:.*}–{:.*})",
            digits,
            mean * scale,
            digits,
            min * scale,
            digits,
            max * scale
        )
    }
}

/// Writes the table and the plot; returns the table's text.
pub fn write(dir: &Path) -> Result<String> {
    let seeds = seeds(dir)?;
    let names: Vec<String> = seeds
        .iter()
        .map(|p| p.file_name().expect("named").to_string_lossy().into_owned())
        .collect();
    let mut md = String::new();
    writeln!(md, "# Ablation (paper Table 3) on {}", dir.display())?;
    writeln!(md)?;
    writeln!(
        md,
        "Seeds: {}. Each cell: mean over seeds (min–max).",
        names.join(", ")
    )?;
    writeln!(md)?;
    writeln!(
        md,
        "| model | val_seen NL | val_seen NE | val_seen SR | val_seen SPL | val_unseen NL | val_unseen NE | val_unseen SR | val_unseen SPL |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|---|---|---|")?;
    let mut bars: Vec<(String, [f64; 2])> = Vec::new();
    for (folder, label) in ROWS {
        let runs: Vec<BTreeMap<String, Summary>> = seeds
            .iter()
            .map(|s| s.join(folder).join("eval.json"))
            .filter(|p| p.is_file())
            .map(|p| read_json(&p))
            .collect::<Result<_>>()?;
        if runs.is_empty() {
            continue;
        }
        let mut row = format!("| {label} |");
        let mut sr = [0.0; 2];
        for (k, split) in SPLITS.iter().enumerate() {
            let get = |f: fn(&Summary) -> f64| -> Result<Vec<f64>> {
                runs.iter()
                    .map(|r| {
                        r.get(*split)
                            .map(f)
                            .with_context(|| format!("{folder}: no {split} in eval.json"))
                    })
                    .collect()
            };
            let srs = get(|m| m.sr)?;
            sr[k] = spread(&srs).0;
            write!(
                row,
                " {} | {} | {} | {} |",
                cell(&get(|m| m.nl)?, 1.0, 2),
                cell(&get(|m| m.ne)?, 1.0, 2),
                cell(&srs, 100.0, 1),
                cell(&get(|m| m.spl)?, 100.0, 1)
            )?;
        }
        writeln!(md, "{row}")?;
        bars.push((folder.to_string(), sr));
    }
    let bleu: Vec<BTreeMap<String, serde_json::Value>> = seeds
        .iter()
        .map(|s| s.join("speaker/bleu.json"))
        .filter(|p| p.is_file())
        .map(|p| read_json(&p))
        .collect::<Result<_>>()?;
    if !bleu.is_empty() {
        writeln!(md)?;
        let mut line = String::from("Speaker BLEU-4 (greedy, one instruction per path):");
        for split in SPLITS {
            let values: Vec<f64> = bleu
                .iter()
                .filter_map(|b| b.get(split).and_then(|v| v["bleu"].as_f64()))
                .collect();
            if !values.is_empty() {
                write!(line, " {split} {}", cell(&values, 100.0, 1))?;
            }
        }
        writeln!(md, "{line}.")?;
    }
    std::fs::write(dir.join("ablation.md"), &md)
        .with_context(|| format!("writing {}", dir.join("ablation.md").display()))?;
    plot(&dir.join("ablation.png"), &bars).map_err(|e| anyhow::anyhow!("ablation.png: {e}"))?;
    Ok(md)
}

/// Success rate on val_seen and val_unseen per row, as grouped bars.
fn plot(path: &Path, bars: &[(String, [f64; 2])]) -> Result<(), String> {
    let text = crate::curve::font_available();
    crate::curve::draw_png(path, (1000, 520), |root| {
        let n = bars.len().max(1) as f64;
        let mut builder = ChartBuilder::on(root);
        builder
            .margin(20)
            .x_label_area_size(if text { 40 } else { 5 })
            .y_label_area_size(if text { 50 } else { 5 });
        if text {
            builder.caption(
                "success rate: val_seen (blue), val_unseen (red)",
                ("sans-serif", 20),
            );
        }
        let mut chart = builder
            .build_cartesian_2d(0f64..n, 0f64..100f64)
            .map_err(|e| e.to_string())?;
        let labels: Vec<String> = bars.iter().map(|b| b.0.clone()).collect();
        let mut mesh = chart.configure_mesh();
        mesh.disable_x_mesh().y_desc("SR (%)").x_labels(bars.len() + 1);
        let label = |x: &f64| {
            let i = x.floor() as usize;
            if (x - x.floor()).abs() < 1e-9 {
                labels.get(i).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        mesh.x_label_formatter(&label);
        if !text {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw().map_err(|e| e.to_string())?;
        for (i, (_, sr)) in bars.iter().enumerate() {
            for (k, color) in [BLUE.mix(0.8), RED.mix(0.8)].into_iter().enumerate() {
                let x0 = i as f64 + 0.1 + 0.4 * k as f64;
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x0, 0.0), (x0 + 0.38, 100.0 * sr[k])],
                        color.filled(),
                    )))
                    .map_err(|e| e.to_string())?;
            }
        }
        Ok(())
    })
}
