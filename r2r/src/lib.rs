//! The `r2r` command: subcommands over a dataset folder (`sim`'s world on the command
//! line). With `--json`, stdout carries exactly one JSON document; logs and tables go to
//! stderr. Argument parsing and wiring; the world itself is `sim`'s.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use serde_json::json;

use sim::dataset::{R2rPath, Split};
use sim::env::{Action, BatchEnv, EnvConfig};
use sim::features::{Dtype, FeatureStore};
use sim::metrics::{SUMMARY_HEADER, summary_text};
use sim::panorama::ViewIndex;
use sim::world::{World, split_path};

#[derive(Debug, Parser)]
#[command(
    name = "r2r",
    version,
    about = "The R2R world: graphs, candidates, features, episodes, metrics"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Args, Clone)]
pub struct DataDir {
    /// Dataset folder: connectivity/<scan>_connectivity.json, R2R_<split>.json, features/.
    #[arg(long, value_name = "DIR")]
    pub data_dir: PathBuf,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Dataset and graph statistics (validates every split it reads).
    Stats {
        #[command(flatten)]
        data: DataDir,
        /// Splits to read (default: every R2R_<split>.json in the folder).
        #[arg(long = "split", value_name = "SPLIT")]
        splits: Vec<String>,
        #[arg(long)]
        json: bool,
    },
    /// The candidates of one viewpoint, in candidate order.
    Candidates {
        #[command(flatten)]
        data: DataDir,
        #[arg(long)]
        scan: String,
        #[arg(long)]
        viewpoint: String,
        /// The agent's current view (0–35); relative headings are taken from it.
        #[arg(long, default_value_t = 12)]
        view: usize,
        #[arg(long)]
        json: bool,
    },
    /// Feature stores: convert, derive geometry features, inspect.
    #[command(subcommand)]
    Features(FeaturesCommand),
    /// Sample shortest-path routes (R2R JSON without instructions) for augmentation.
    Routes {
        #[command(flatten)]
        data: DataDir,
        /// Scans to sample in, comma-separated (default: every scan of the folder).
        #[arg(long, value_delimiter = ',')]
        scans: Vec<String>,
        /// Sample in the scans of this split instead.
        #[arg(long, conflicts_with = "scans")]
        split: Option<String>,
        /// Routes per scan (0: every qualifying route).
        #[arg(long, default_value_t = 100)]
        per_scan: usize,
        #[arg(long, default_value_t = 4)]
        min_edges: usize,
        #[arg(long, default_value_t = 6)]
        max_edges: usize,
        /// Minimum path length in metres.
        #[arg(long, default_value_t = 5.0)]
        min_length: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 1_000_000)]
        first_path_id: i64,
        /// Leave out the routes of these splits' paths (same scan, start and goal), e.g.
        /// the evaluation paths of the buildings pre-exploration samples in; a split name or
        /// an R2R-format file (a path ending in .json), repeatable or comma-separated.
        #[arg(long, value_delimiter = ',', value_name = "SPLIT")]
        exclude_split: Vec<String>,
        /// Output R2R JSON file.
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Score an official-format result file against a split.
    Score {
        #[command(flatten)]
        data: DataDir,
        #[arg(long, value_name = "FILE")]
        results: PathBuf,
        #[arg(long)]
        split: String,
        /// Score the episodes present instead of requiring every instr_id once.
        #[arg(long)]
        allow_partial: bool,
        /// Add per-episode metrics keyed by instr_id.
        #[arg(long)]
        per_episode: bool,
        #[arg(long)]
        json: bool,
    },
    /// Benchmark observation assembly, panorama gathering and start-up.
    Bench {
        #[command(flatten)]
        data: DataDir,
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Seconds of stepping to time.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// D of the random f16 store used when the folder has none.
        #[arg(long, default_value_t = 2048)]
        random_dim: usize,
        #[arg(long)]
        json: bool,
    },
    /// Generate the built-in synthetic world as a dataset folder.
    Synth {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output dataset folder (created; existing files are replaced).
        #[arg(long, value_name = "DIR", required_unless_present = "bench")]
        out: Option<PathBuf>,
        /// Training buildings.
        #[arg(long)]
        buildings: Option<usize>,
        /// Held-out buildings for val_unseen.
        #[arg(long)]
        unseen_buildings: Option<usize>,
        /// Visual feature size D (the paper's cost: 2048).
        #[arg(long)]
        feature_dim: Option<usize>,
        /// Train routes per training building (three instructions each).
        #[arg(long)]
        train_routes: Option<usize>,
        /// val_seen routes per training building.
        #[arg(long)]
        val_seen_routes: Option<usize>,
        /// val_unseen routes per held-out building.
        #[arg(long)]
        val_unseen_routes: Option<usize>,
        /// Augmentation routes (no instructions) per training building.
        #[arg(long)]
        aug_routes: Option<usize>,
        /// Standard deviation of the per-building style shift of visual features.
        #[arg(long)]
        style: Option<f32>,
        /// Standard deviation of the per-value feature noise.
        #[arg(long)]
        noise: Option<f32>,
        /// How far each building's look of every object class, room type, floor and
        /// ceiling departs from the shared one (0, the default: all buildings alike; 1: a
        /// building's own offset as large as the shared vector).
        #[arg(long)]
        object_style: Option<f32>,
        /// Print generation time and size of this world and of one with 10× the buildings.
        #[arg(long)]
        bench: bool,
        #[arg(long)]
        json: bool,
    },
    /// On the synthetic world (generated into --out when absent), run a teacher and a
    /// random walker through the batch environment, write result files and score them.
    Demo {
        /// Folder for the demo world and its result files.
        #[arg(long, default_value = "runs/demo")]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Debug, Subcommand)]
pub enum FeaturesCommand {
    /// Convert between the community's ResNet TSV and the binary store (by extension:
    /// .tsv is TSV, anything else is the binary format).
    Convert {
        #[arg(long, value_name = "FILE")]
        input: PathBuf,
        #[arg(long, value_name = "FILE")]
        output: PathBuf,
        /// dtype of a binary output.
        #[arg(long, default_value = "f16")]
        dtype: Dtype,
        /// Expected D of a TSV input (default: inferred from its first line).
        #[arg(long)]
        dim: Option<usize>,
        #[arg(long)]
        json: bool,
    },
    /// Derive geometry features from the graphs and write them to a binary store.
    Geometry {
        #[command(flatten)]
        data: DataDir,
        /// Output store (default: DIR/features/geometry.r2rf).
        #[arg(long, value_name = "FILE")]
        output: Option<PathBuf>,
        /// Values per view; above 16 the base features are lifted.
        #[arg(long, default_value_t = sim::geometry::BASE_DIM)]
        dim: usize,
        #[arg(long, default_value = "f32")]
        dtype: Dtype,
        #[arg(long)]
        json: bool,
    },
    /// Object features from REVERIE's boxes: per view, one channel per class, the share
    /// of the 640×480 image the class's boxes cover.
    Objects {
        #[command(flatten)]
        data: DataDir,
        /// REVERIE's `BBox/` folder of `<scan>_<viewpoint>.json` files.
        #[arg(long, value_name = "DIR")]
        bbox: PathBuf,
        /// Matterport3D's `category_mapping.tsv` (raw names → mpcat40).
        #[arg(long, value_name = "TSV")]
        mapping: PathBuf,
        #[arg(long, value_name = "FILE")]
        output: PathBuf,
        /// mpcat40: 41 channels (void + 40 classes); raw: names seen at least --min-count
        /// times in the training buildings, then mpcat40 for the rest.
        #[arg(long, default_value = "mpcat40", value_parser = ["mpcat40", "raw"])]
        classes: String,
        #[arg(long, default_value_t = 50)]
        min_count: usize,
        /// Take the class list from an earlier objects store (unseen buildings).
        #[arg(long, value_name = "STORE", conflicts_with = "min_count")]
        classes_from: Option<PathBuf>,
        /// union: overlapping boxes of a class count once; sum: their areas add up (≤ 1).
        #[arg(long, default_value = "union")]
        combine: sim::semantic::Combine,
        /// share: the covered share s; sqrt: √s; presence: 1 where s > 0, else 0.
        #[arg(long, default_value = "share")]
        transform: sim::semantic::Transform,
        /// The split whose buildings raw names are counted in.
        #[arg(long, default_value = "train")]
        train_split: String,
        /// Only these scans (default: every scan of the folder).
        #[arg(long, value_delimiter = ',')]
        scans: Vec<String>,
        #[arg(long, default_value = "f16")]
        dtype: Dtype,
        #[arg(long)]
        json: bool,
    },
    /// Caption features from NavGPT's BLIP-2 captions: each view's caption line as a bag
    /// of words over a vocabulary of the training buildings, saved with the store.
    Captions {
        #[command(flatten)]
        data: DataDir,
        /// NavGPT's `observations_list/` folder of `<scan>.json` files.
        #[arg(long, value_name = "DIR")]
        observations: PathBuf,
        #[arg(long, value_name = "FILE")]
        output: PathBuf,
        /// Words in the vocabulary (the most frequent of the training buildings).
        #[arg(long, default_value_t = 512)]
        vocab_size: usize,
        /// Reuse a vocabulary: an earlier captions store, or one word per line.
        #[arg(long, value_name = "FILE", conflicts_with = "vocab_size")]
        vocab: Option<PathBuf>,
        /// The split whose buildings the vocabulary is chosen in.
        #[arg(long, default_value = "train")]
        train_split: String,
        #[arg(long, value_delimiter = ',')]
        scans: Vec<String>,
        #[arg(long, default_value = "f16")]
        dtype: Dtype,
        #[arg(long)]
        json: bool,
    },
    /// Concatenate stores of the same viewpoints into one, each input one or more channel
    /// groups (a store without metadata is one group named by its file stem).
    Concat {
        #[arg(long = "input", value_name = "FILE", required = true)]
        inputs: Vec<PathBuf>,
        #[arg(long, value_name = "FILE")]
        output: PathBuf,
        /// Channel groups no dropout may touch (the paper's key labels), comma-separated.
        #[arg(long, value_delimiter = ',')]
        envdrop_keep: Vec<String>,
        #[arg(long, default_value = "f16")]
        dtype: Dtype,
        #[arg(long)]
        json: bool,
    },
    /// Pool what the neighbours of each viewpoint show into the view of their direction:
    /// per view, the channel-wise maximum of the neighbours' whole panoramas in another
    /// store (REVERIE lists objects within 3 m only: this says what lies where a view
    /// leads).
    Lookahead {
        #[command(flatten)]
        data: DataDir,
        /// The store pooled (an objects store, say).
        #[arg(long, value_name = "FILE")]
        input: PathBuf,
        #[arg(long, value_name = "FILE")]
        output: PathBuf,
        /// navigable: the candidates, in the view the simulator reports each in; visible:
        /// also every viewpoint the graph marks visible within --radius metres.
        #[arg(long, default_value = "navigable", value_parser = ["navigable", "visible"])]
        reach: String,
        /// Horizontal distance limit of --reach visible, in metres.
        #[arg(long, default_value_t = 5.0)]
        radius: f64,
        #[arg(long, value_delimiter = ',')]
        scans: Vec<String>,
        #[arg(long, default_value = "f16")]
        dtype: Dtype,
        #[arg(long)]
        json: bool,
    },
    /// Print a store's summary (verifies its checksums).
    Info {
        #[arg(long, value_name = "FILE")]
        store: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

/// Prints `value` as the single JSON document on stdout, or `text` for people.
fn emit(json: bool, value: &serde_json::Value, text: impl FnOnce() -> String) {
    if json {
        println!("{}", serde_json::to_string(value).expect("serialisable"));
    } else {
        println!("{}", text());
    }
}

pub fn main(allocations: &dyn Fn() -> u64) -> std::process::ExitCode {
    let cli = Cli::parse();
    cli::init_tracing();
    cli::exit(run(cli, allocations))
}

/// Splits present in a folder: every `R2R_<split>.json`, sorted.
pub fn splits_in(data_dir: &Path) -> Result<Vec<String>> {
    let mut splits = Vec::new();
    for entry in std::fs::read_dir(data_dir).with_context(|| format!("reading {}", data_dir.display()))? {
        let name = entry?.file_name();
        if let Some(split) = name
            .to_str()
            .and_then(|n| n.strip_prefix("R2R_")?.strip_suffix(".json"))
        {
            splits.push(split.to_owned());
        }
    }
    splits.sort();
    Ok(splits)
}

pub fn run(cli: Cli, allocations: &dyn Fn() -> u64) -> Result<()> {
    match cli.command {
        Command::Stats { data, splits, json } => {
            let world = World::load(&data.data_dir)?;
            let splits = if splits.is_empty() {
                splits_in(&data.data_dir)?
            } else {
                splits
            };
            let graph = sim::stats::graph_stats(&world);
            let mut split_stats = Vec::new();
            for name in &splits {
                let split = Split::load(&data.data_dir, name, &world)?;
                split_stats.push(sim::stats::split_stats(&world, &split));
            }
            let value = json!({ "data_dir": data.data_dir.display().to_string(), "graph": graph, "splits": split_stats });
            emit(json, &value, || {
                serde_json::to_string_pretty(&value).expect("serialisable")
            });
        }
        Command::Candidates {
            data,
            scan,
            viewpoint,
            view,
            json,
        } => {
            let world = World::load_scans(&data.data_dir, std::slice::from_ref(&scan))?;
            let scan_index = world.scan_index(&scan).expect("loaded");
            let graph = world.scan(scan_index);
            let local = graph
                .index_of(&viewpoint)
                .with_context(|| format!("scan {scan}: viewpoint {viewpoint} is not in the graph"))?;
            let current = ViewIndex::new(view).with_context(|| format!("--view {view}: must be 0–35"))?;
            let list: Vec<_> = world
                .candidates(scan_index, local)
                .iter()
                .map(|c| {
                    json!({
                        "viewpoint": graph.viewpoint_id(c.to),
                        "view": c.view.index(),
                        "heading": c.heading,
                        "elevation": c.elevation,
                        "rel_heading": c.rel_heading(current),
                        "distance": c.distance,
                    })
                })
                .collect();
            let value = serde_json::Value::Array(list);
            emit(json, &value, || {
                let mut text = String::from(
                    "k  viewpoint                         view  heading  elevation  rel_heading  distance\n",
                );
                for (k, c) in world.candidates(scan_index, local).iter().enumerate() {
                    text.push_str(&format!(
                        "{k:<2} {:<33} {:>4} {:>8.4} {:>10.4} {:>12.4} {:>9.3}\n",
                        graph.viewpoint_id(c.to),
                        c.view.index(),
                        c.heading,
                        c.elevation,
                        c.rel_heading(current),
                        c.distance
                    ));
                }
                text
            });
        }
        Command::Features(cmd) => features(cmd)?,
        Command::Routes {
            data,
            scans,
            split,
            per_scan,
            min_edges,
            max_edges,
            min_length,
            seed,
            first_path_id,
            exclude_split,
            out,
            json,
        } => {
            let names = match split {
                Some(s) => Split::scans_in(&split_path(&data.data_dir, &s))?,
                None if scans.is_empty() => sim::world::scan_names(&data.data_dir)?,
                None => scans,
            };
            let world = World::load_scans(&data.data_dir, &names)?;
            let indices: Vec<u32> = (0..world.scans().len() as u32).collect();
            let mut exclude = std::collections::HashSet::new();
            for name in &exclude_split {
                let file = sim::world::split_or_file(&data.data_dir, name);
                for p in sim::dataset::read_r2r(&file)? {
                    let (Some(start), Some(goal)) = (p.path.first(), p.path.last()) else {
                        bail!("{}: path {:?} has no viewpoints", file.display(), p.path_id);
                    };
                    exclude.insert((p.scan.clone(), start.clone(), goal.clone()));
                }
            }
            let filter = sim::routes::RouteFilter {
                min_edges,
                max_edges,
                min_length,
                max_length: f64::INFINITY,
                per_scan: (per_scan > 0).then_some(per_scan),
                seed,
                first_path_id,
                exclude,
            };
            let (routes, removed) = sim::routes::sample_routes_counting(&world, &indices, &filter);
            write_r2r(&out, &routes)?;
            let value = json!({
                "out": out.display().to_string(),
                "routes": routes.len(),
                "scans": names.len(),
                "excluded_paths": filter.exclude.len(),
                "excluded_routes": removed,
            });
            emit(json, &value, || {
                let excluded = if filter.exclude.is_empty() {
                    String::new()
                } else {
                    format!(
                        "; {removed} qualifying routes left out as the routes of {} excluded paths",
                        filter.exclude.len()
                    )
                };
                format!(
                    "wrote {} routes in {} scans to {}{excluded}",
                    routes.len(),
                    names.len(),
                    out.display()
                )
            });
        }
        Command::Score {
            data,
            results,
            split,
            allow_partial,
            per_episode,
            json,
        } => {
            let names = Split::scans_in(&split_path(&data.data_dir, &split))?;
            let world = World::load_scans(&data.data_dir, &names)?;
            let split_data = Split::load(&data.data_dir, &split, &world)?;
            let entries = sim::metrics::read_results(&results)?;
            let report =
                sim::metrics::score_results(&world, &split_data, &entries, allow_partial, per_episode)
                    .with_context(|| format!("scoring {}", results.display()))?;
            let value = serde_json::to_value(&report)?;
            emit(json, &value, || {
                format!("{SUMMARY_HEADER}\n{}", summary_text(&split, &report.summary))
            });
        }
        Command::Bench {
            data,
            batch,
            seconds,
            seed,
            random_dim,
            json,
        } => {
            if batch == 0 {
                bail!("--batch must be at least 1");
            }
            let config = sim::bench::BenchConfig {
                data_dir: data.data_dir,
                batch,
                seconds,
                seed,
                random_dim,
                orientation_size: 128,
            };
            let report = sim::bench::run(&config, allocations)?;
            let value = serde_json::to_value(&report)?;
            emit(json, &value, || {
                serde_json::to_string_pretty(&value).expect("serialisable")
            });
        }
        Command::Demo { out, seed, json } => demo(&out, seed, json)?,
        Command::Synth {
            seed,
            out,
            buildings,
            unseen_buildings,
            feature_dim,
            train_routes,
            val_seen_routes,
            val_unseen_routes,
            aug_routes,
            style,
            noise,
            object_style,
            bench,
            json,
        } => {
            let d = sim::synth::SynthConfig::default();
            let config = sim::synth::SynthConfig {
                seed,
                buildings: buildings.unwrap_or(d.buildings),
                unseen_buildings: unseen_buildings.unwrap_or(d.unseen_buildings),
                feature_dim: feature_dim.unwrap_or(d.feature_dim),
                train_routes_per_building: train_routes.unwrap_or(d.train_routes_per_building),
                val_seen_routes_per_building: val_seen_routes.unwrap_or(d.val_seen_routes_per_building),
                val_unseen_routes_per_building: val_unseen_routes.unwrap_or(d.val_unseen_routes_per_building),
                aug_routes_per_building: aug_routes.unwrap_or(d.aug_routes_per_building),
                style: style.unwrap_or(d.style),
                noise: noise.unwrap_or(d.noise),
                object_style: object_style.unwrap_or(d.object_style),
            };
            if bench {
                let mut report = serde_json::Map::new();
                for (label, scale) in [("default", 1), ("x10", 10)] {
                    let scaled = sim::synth::SynthConfig {
                        buildings: config.buildings * scale,
                        unseen_buildings: config.unseen_buildings * scale,
                        ..config.clone()
                    };
                    let dir =
                        std::env::temp_dir().join(format!("r2r-synth-bench-{}-{label}", std::process::id()));
                    let summary = synth_summary(&scaled, &dir);
                    let _ = std::fs::remove_dir_all(&dir);
                    report.insert(label.to_owned(), summary?);
                }
                let value = serde_json::Value::Object(report);
                emit(json, &value, || {
                    serde_json::to_string_pretty(&value).expect("serialisable")
                });
            } else {
                let out = out.expect("clap requires --out without --bench");
                let value = synth_summary(&config, &out)?;
                emit(json, &value, || {
                    serde_json::to_string_pretty(&value).expect("serialisable")
                });
            }
        }
    }
    Ok(())
}

/// Generates `config` into `dir` and describes what was written.
fn synth_summary(config: &sim::synth::SynthConfig, dir: &Path) -> Result<serde_json::Value> {
    let t = std::time::Instant::now();
    let synth = sim::synth::write_world(config, dir).with_context(|| format!("writing {}", dir.display()))?;
    let seconds = t.elapsed().as_secs_f64();
    let bytes = dir_size(dir)?;
    let splits: serde_json::Map<String, serde_json::Value> = synth
        .splits
        .iter()
        .map(|(name, routes)| {
            let episodes: usize = routes.iter().map(|r| r.instructions.len()).sum();
            (
                name.clone(),
                json!({ "routes": routes.len(), "episodes": episodes }),
            )
        })
        .collect();
    Ok(json!({
        "out": dir.display().to_string(),
        "seed": config.seed,
        "buildings": config.buildings,
        "unseen_buildings": config.unseen_buildings,
        "viewpoints": synth.buildings().map(|b| b.viewpoints.len()).sum::<usize>(),
        "feature_dim": config.feature_dim,
        "splits": splits,
        "seconds": seconds,
        "bytes": bytes,
    }))
}

fn dir_size(dir: &Path) -> Result<u64> {
    let mut total = 0;
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let entry = entry?;
        let meta = entry.metadata()?;
        total += if meta.is_dir() {
            dir_size(&entry.path())?
        } else {
            meta.len()
        };
    }
    Ok(total)
}

fn write_r2r(path: &Path, routes: &[R2rPath]) -> Result<()> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    let text = serde_json::to_string_pretty(routes)?;
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// The world of `data_dir`, or of its scans `scans` when given.
fn world_of(data_dir: &Path, scans: &[String]) -> Result<World> {
    Ok(if scans.is_empty() {
        World::load(data_dir)?
    } else {
        World::load_scans(data_dir, scans)?
    })
}

/// The training buildings of `split` in `data_dir`, which vocabularies and raw classes are
/// chosen in.
fn training_scans(data_dir: &Path, split: &str, reuse: &str) -> Result<Vec<String>> {
    let path = split_path(data_dir, split);
    Split::scans_in(&path).with_context(|| {
        format!("the training buildings are those of --train-split {split} (or give {reuse} from a training store)")
    })
}

fn features(cmd: FeaturesCommand) -> Result<()> {
    let is_tsv = |p: &Path| p.extension().is_some_and(|e| e == "tsv");
    match cmd {
        FeaturesCommand::Objects {
            data,
            bbox,
            mapping,
            output,
            classes,
            min_count,
            classes_from,
            combine,
            transform,
            train_split,
            scans,
            dtype,
            json,
        } => {
            let world = world_of(&data.data_dir, &scans)?;
            let classes = match classes.as_str() {
                "raw" => sim::semantic::Classes::Raw { min_count },
                _ => sim::semantic::Classes::Mpcat40,
            };
            let training_scans = match (classes, &classes_from) {
                (sim::semantic::Classes::Raw { .. }, None) => {
                    training_scans(&data.data_dir, &train_split, "--classes-from")?
                }
                _ => Vec::new(),
            };
            let options = sim::semantic::ObjectsOptions {
                classes,
                combine,
                transform,
                training_scans,
                classes_from,
                dtype,
            };
            let report = sim::semantic::write_objects(&world, &bbox, &mapping, &output, &options)?;
            let value = serde_json::to_value(&report)?;
            emit(json, &value, || {
                format!(
                    "wrote {}: {} viewpoints × 36 × {} classes in {:.1} s; {} viewpoints without a file and {} without objects are all-zero rows; {} of {} objects had a name the table does not list (void)",
                    output.display(),
                    report.viewpoints,
                    report.dim,
                    report.seconds,
                    report.missing_files,
                    report.no_objects,
                    report.unmapped_objects,
                    report.objects
                )
            });
        }
        FeaturesCommand::Captions {
            data,
            observations,
            output,
            vocab_size,
            vocab,
            train_split,
            scans,
            dtype,
            json,
        } => {
            let world = world_of(&data.data_dir, &scans)?;
            let words = match &vocab {
                Some(path) => sim::semantic::read_vocab(path)?,
                None => {
                    let training = training_scans(&data.data_dir, &train_split, "--vocab")?;
                    sim::semantic::caption_vocab(&observations, &training, vocab_size)?
                }
            };
            let report = sim::semantic::write_captions(&world, &observations, words, &output, dtype)?;
            let value = serde_json::to_value(&report)?;
            emit(json, &value, || {
                format!(
                    "wrote {}: {} viewpoints × 36 × {} words in {:.1} s; {} viewpoints without captions are all-zero rows; {:.1} % of caption words in the vocabulary",
                    output.display(),
                    report.viewpoints,
                    report.dim,
                    report.seconds,
                    report.missing_viewpoints,
                    100.0 * report.word_coverage
                )
            });
        }
        FeaturesCommand::Lookahead {
            data,
            input,
            output,
            reach,
            radius,
            scans,
            dtype,
            json,
        } => {
            let world = world_of(&data.data_dir, &scans)?;
            let reach = match reach.as_str() {
                "visible" => sim::semantic::Reach::Visible { radius },
                _ => sim::semantic::Reach::Navigable,
            };
            let report = sim::semantic::write_lookahead(&world, &input, &output, reach, dtype)?;
            let value = serde_json::to_value(&report)?;
            emit(json, &value, || {
                format!(
                    "wrote {}: {} viewpoints × 36 × {} in {:.1} s; {} neighbours pooled ({} reach), {:.1} % of views hold one",
                    output.display(),
                    report.viewpoints,
                    report.dim,
                    report.seconds,
                    report.neighbours,
                    report.reach,
                    100.0 * report.views_with_neighbours as f64 / (36 * report.viewpoints.max(1)) as f64
                )
            });
        }
        FeaturesCommand::Concat {
            inputs,
            output,
            envdrop_keep,
            dtype,
            json,
        } => {
            sim::semantic::concat(&inputs, &output, &envdrop_keep, dtype)?;
            let summary = FeatureStore::open(&output)?.summary();
            let value = serde_json::to_value(&summary)?;
            emit(json, &value, || {
                let groups: Vec<String> = summary
                    .channels
                    .iter()
                    .flat_map(|c| &c.groups)
                    .map(|g| {
                        format!(
                            "{} {}..{}{}",
                            g.name,
                            g.start,
                            g.start + g.len,
                            if g.keep { " (kept)" } else { "" }
                        )
                    })
                    .collect();
                format!(
                    "wrote {}: {} viewpoints × 36 × {} ({})",
                    output.display(),
                    summary.viewpoints,
                    summary.dim,
                    groups.join(", ")
                )
            });
        }
        FeaturesCommand::Convert {
            input,
            output,
            dtype,
            dim,
            json,
        } => {
            let store = if is_tsv(&input) {
                FeatureStore::read_tsv(&input, dim)?
            } else {
                FeatureStore::open(&input)?
            };
            if is_tsv(&output) {
                store.write_tsv(&output)?;
            } else {
                store.write(&output, dtype)?;
            }
            let written = if is_tsv(&output) {
                store.summary()
            } else {
                FeatureStore::open(&output)?.summary()
            };
            let value = serde_json::to_value(&written)?;
            emit(json, &value, || {
                format!(
                    "wrote {}: {} viewpoints × 36 × {}",
                    output.display(),
                    written.viewpoints,
                    written.dim
                )
            });
        }
        FeaturesCommand::Geometry {
            data,
            output,
            dim,
            dtype,
            json,
        } => {
            if dim < sim::geometry::BASE_DIM {
                bail!(
                    "--dim {dim}: geometry features need at least {}",
                    sim::geometry::BASE_DIM
                );
            }
            let world = World::load(&data.data_dir)?;
            let output = output.unwrap_or_else(|| data.data_dir.join("features").join("geometry.r2rf"));
            sim::geometry::write_geometry_store(&world, &output, dim, dtype)?;
            let summary = FeatureStore::open(&output)?.summary();
            let value = serde_json::to_value(&summary)?;
            emit(json, &value, || {
                format!(
                    "wrote {}: {} viewpoints × 36 × {}",
                    output.display(),
                    summary.viewpoints,
                    summary.dim
                )
            });
        }
        FeaturesCommand::Info { store, json } => {
            let summary = FeatureStore::open(&store)?.summary();
            let value = serde_json::to_value(&summary)?;
            emit(json, &value, || {
                serde_json::to_string_pretty(&value).expect("serialisable")
            });
        }
    }
    Ok(())
}

/// The demo: the built-in synthetic world (generated into `out` when absent), a teacher
/// and a five-step random walker stepped through the batch environment on its validation
/// splits, result files written and scored by the scorer.
fn demo(out: &Path, seed: u64, json: bool) -> Result<()> {
    if !out.join("R2R_val_unseen.json").is_file() {
        let config = sim::synth::SynthConfig {
            seed,
            ..Default::default()
        };
        sim::synth::write_world(&config, out)
            .with_context(|| format!("writing the synthetic world to {}", out.display()))?;
        tracing::info!("wrote the synthetic world (seed {seed}) to {}", out.display());
    }
    let world = World::load(out)?;
    let mut reports = serde_json::Map::new();
    let mut table = vec![SUMMARY_HEADER.to_owned()];
    for split_name in ["val_seen", "val_unseen"] {
        let split = Split::load(out, split_name, &world)?;
        let mut per_agent = serde_json::Map::new();
        for agent in ["teacher", "random"] {
            let mut env = BatchEnv::new(&world, EnvConfig::default());
            let mut results = Vec::new();
            let mut rng: rand_chacha::ChaCha8Rng = rand::SeedableRng::seed_from_u64(seed);
            for batch in split.episodes.chunks(64) {
                env.reset(batch.iter().map(Into::into))?;
                while !env.all_done() {
                    let actions: Vec<Action> = env
                        .observations()
                        .iter()
                        .map(|o| match agent {
                            "teacher" => o.teacher_action(),
                            // The random walker takes five random moves, then stops.
                            _ if o.steps >= 5 || o.candidate_count == 0 => Action::Stop,
                            _ => Action::Move(rand::Rng::random_range(&mut rng, 0..o.candidate_count)),
                        })
                        .collect();
                    env.step(&actions)?;
                }
                for (i, e) in batch.iter().enumerate() {
                    results.push(env.result_entry(i, &e.instr_id));
                }
            }
            let file = out.join(format!("results_{split_name}_{agent}.json"));
            sim::metrics::write_results(&file, &results)?;
            let report = sim::metrics::score_results(
                &world,
                &split,
                &sim::metrics::read_results(&file)?,
                false,
                false,
            )?;
            table.push(summary_text(&format!("{split_name}/{agent}"), &report.summary));
            per_agent.insert(agent.to_owned(), serde_json::to_value(report.summary)?);
        }
        reports.insert(split_name.to_owned(), serde_json::Value::Object(per_agent));
    }
    let value = serde_json::Value::Object(reports);
    emit(json, &value, || {
        format!(
            "demo on the synthetic world in {}\n{}",
            out.display(),
            table.join("\n")
        )
    });
    Ok(())
}
