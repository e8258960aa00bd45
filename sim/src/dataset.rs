//! R2R annotations: the official JSON (a list of paths, each with up to three
//! instructions), validated against the loaded graphs, one [`Episode`] per instruction
//! with instr_id `<path_id>_<k>`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::world::World;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: invalid R2R JSON: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: path_id {path_id}: unknown scan {scan} (no connectivity file for it)")]
    UnknownScan {
        path: PathBuf,
        path_id: String,
        scan: String,
    },
    #[error("{path}: path_id {path_id}: viewpoint {viewpoint} is not in the graph of scan {scan}")]
    UnknownViewpoint {
        path: PathBuf,
        path_id: String,
        scan: String,
        viewpoint: String,
    },
    #[error("{path}: path_id {path_id}: not a walk on the graph of scan {scan}: no edge {from} -> {to}")]
    NotAWalk {
        path: PathBuf,
        path_id: String,
        scan: String,
        from: String,
        to: String,
    },
    #[error("{path}: path_id {path_id}: empty path")]
    EmptyPath { path: PathBuf, path_id: String },
    #[error("{path}: path_id {path_id} appears twice")]
    DuplicatePathId { path: PathBuf, path_id: String },
    #[error("{path}: path_id {path_id}: heading {heading} is not finite")]
    BadHeading {
        path: PathBuf,
        path_id: String,
        heading: f64,
    },
    #[error("{path}: {paths} paths, but {instructions} instructions to write for them")]
    InstructionCount {
        path: PathBuf,
        paths: usize,
        instructions: usize,
    },
}

/// `path_id` is an integer in R2R and a string in some derived sets; both are kept as text.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(untagged)]
pub enum PathId {
    Int(i64),
    Text(String),
}

impl std::fmt::Display for PathId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PathId::Int(i) => write!(f, "{i}"),
            PathId::Text(s) => f.write_str(s),
        }
    }
}

/// One entry of an R2R JSON file, as on disk.
#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct R2rPath {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance: Option<f64>,
    pub scan: String,
    pub path_id: PathId,
    pub path: Vec<String>,
    pub heading: f64,
    pub instructions: Vec<String>,
}

/// A validated route in one scan.
#[derive(Debug, Clone)]
pub struct Route {
    pub path_id: String,
    pub scan: u32,
    /// Local viewpoint indices, start first.
    pub path: Vec<u32>,
    pub heading: f64,
    /// The annotated distance, when present.
    pub distance: Option<f64>,
    pub instructions: Vec<String>,
}

impl Route {
    pub fn start(&self) -> u32 {
        self.path[0]
    }
    pub fn goal(&self) -> u32 {
        *self.path.last().expect("validated routes are not empty")
    }
}

/// One instruction of one route: what an agent is asked to follow.
#[derive(Debug, Clone)]
pub struct Episode {
    pub instr_id: String,
    /// Index into [`Split::routes`].
    pub route: u32,
    pub scan: u32,
    pub start: u32,
    pub goal: u32,
    pub heading: f64,
    pub instruction: String,
}

/// A loaded split: its routes and their episodes.
#[derive(Debug, Clone)]
pub struct Split {
    pub name: String,
    pub origin: PathBuf,
    pub routes: Vec<Route>,
    pub episodes: Vec<Episode>,
}

impl Split {
    /// Reads `data_dir/R2R_<split>.json` and validates it against `world`.
    pub fn load(data_dir: &Path, split: &str, world: &World) -> Result<Split, DatasetError> {
        Split::load_file(&crate::world::split_path(data_dir, split), split, world)
    }

    pub fn load_file(path: &Path, name: &str, world: &World) -> Result<Split, DatasetError> {
        let raw = read_r2r(path)?;
        Split::from_raw(name, path, &raw, world)
    }

    pub fn from_raw(
        name: &str,
        origin: &Path,
        raw: &[R2rPath],
        world: &World,
    ) -> Result<Split, DatasetError> {
        let mut routes = Vec::with_capacity(raw.len());
        let mut episodes = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for item in raw {
            let path_id = item.path_id.to_string();
            let route = validate(origin, item, world)?;
            if !seen.insert(path_id.clone()) {
                return Err(DatasetError::DuplicatePathId {
                    path: origin.to_owned(),
                    path_id,
                });
            }
            let index = routes.len() as u32;
            for (k, instruction) in route.instructions.iter().enumerate() {
                episodes.push(Episode {
                    instr_id: format!("{path_id}_{k}"),
                    route: index,
                    scan: route.scan,
                    start: route.start(),
                    goal: route.goal(),
                    heading: route.heading,
                    instruction: instruction.clone(),
                });
            }
            routes.push(route);
        }
        Ok(Split {
            name: name.to_owned(),
            origin: origin.to_owned(),
            routes,
            episodes,
        })
    }

    /// Scan names the split refers to, sorted and unique, read without loading graphs.
    pub fn scans_in(path: &Path) -> Result<Vec<String>, DatasetError> {
        let mut scans: Vec<String> = read_r2r(path)?.into_iter().map(|p| p.scan).collect();
        scans.sort();
        scans.dedup();
        Ok(scans)
    }

    pub fn route_of(&self, episode: &Episode) -> &Route {
        &self.routes[episode.route as usize]
    }
}

pub fn read_r2r(path: &Path) -> Result<Vec<R2rPath>, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
        path: path.to_owned(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| DatasetError::Json {
        path: path.to_owned(),
        source,
    })
}

/// Writes `source`'s paths to `out` (R2R format, pretty JSON) with each path's
/// instructions replaced by one of `instructions` (in order): what a speaker wrote.
pub fn write_with_instructions(
    source: &Path,
    out: &Path,
    instructions: Vec<String>,
) -> Result<(), DatasetError> {
    let mut items = read_r2r(source)?;
    if items.len() != instructions.len() {
        return Err(DatasetError::InstructionCount {
            path: source.to_owned(),
            paths: items.len(),
            instructions: instructions.len(),
        });
    }
    for (item, text) in items.iter_mut().zip(instructions) {
        item.instructions = vec![text];
    }
    if let Some(parent) = out.parent() {
        std::fs::create_dir_all(parent).map_err(|source| DatasetError::Io {
            path: parent.to_owned(),
            source,
        })?;
    }
    let text = serde_json::to_string_pretty(&items).expect("serialisable");
    std::fs::write(out, text).map_err(|source| DatasetError::Io {
        path: out.to_owned(),
        source,
    })
}

fn validate(origin: &Path, item: &R2rPath, world: &World) -> Result<Route, DatasetError> {
    let path_id = item.path_id.to_string();
    let scan_index = world
        .scan_index(&item.scan)
        .ok_or_else(|| DatasetError::UnknownScan {
            path: origin.to_owned(),
            path_id: path_id.clone(),
            scan: item.scan.clone(),
        })?;
    let scan = world.scan(scan_index);
    if item.path.is_empty() {
        return Err(DatasetError::EmptyPath {
            path: origin.to_owned(),
            path_id,
        });
    }
    if !item.heading.is_finite() {
        return Err(DatasetError::BadHeading {
            path: origin.to_owned(),
            path_id,
            heading: item.heading,
        });
    }
    let mut path = Vec::with_capacity(item.path.len());
    for vp in &item.path {
        path.push(scan.index_of(vp).ok_or_else(|| DatasetError::UnknownViewpoint {
            path: origin.to_owned(),
            path_id: path_id.clone(),
            scan: item.scan.clone(),
            viewpoint: vp.clone(),
        })?);
    }
    for w in path.windows(2) {
        if !scan.is_edge(w[0], w[1]) {
            return Err(DatasetError::NotAWalk {
                path: origin.to_owned(),
                path_id,
                scan: item.scan.clone(),
                from: scan.viewpoint_id(w[0]).to_owned(),
                to: scan.viewpoint_id(w[1]).to_owned(),
            });
        }
    }
    Ok(Route {
        path_id,
        scan: scan_index,
        path,
        heading: item.heading,
        distance: item.distance,
        instructions: item.instructions.clone(),
    })
}

/// R2R's word split: lower-case runs of letters and digits, and each punctuation mark
/// as its own token.
pub fn words(text: &str) -> impl Iterator<Item = String> + '_ {
    let mut tokens = Vec::new();
    let mut current = String::new();
    for ch in text.chars() {
        if ch.is_alphanumeric() || ch == '\'' {
            current.extend(ch.to_lowercase());
        } else {
            if !current.is_empty() {
                tokens.push(std::mem::take(&mut current));
            }
            if !ch.is_whitespace() {
                tokens.push(ch.to_string());
            }
        }
    }
    if !current.is_empty() {
        tokens.push(current);
    }
    tokens.into_iter()
}
