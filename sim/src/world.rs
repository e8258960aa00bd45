//! A set of scans loaded from a dataset folder, with global viewpoint numbering and the
//! precomputed candidate table. Dataset folder layout (same as real R2R data):
//! `connectivity/<scan>_connectivity.json`, `R2R_<split>.json`, optionally `features/`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::candidates::{Candidate, CandidateTable};
use crate::graph::{ConnectivityError, Scan};

#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Connectivity(#[from] ConnectivityError),
    #[error("{dir}: no `<scan>_connectivity.json` files in connectivity/")]
    NoScans { dir: PathBuf },
    #[error("scan {scan}: no connectivity file {path}")]
    MissingScan { scan: String, path: PathBuf },
}

pub fn connectivity_path(data_dir: &Path, scan: &str) -> PathBuf {
    data_dir
        .join("connectivity")
        .join(format!("{scan}_connectivity.json"))
}

pub fn split_path(data_dir: &Path, split: &str) -> PathBuf {
    data_dir.join(format!("R2R_{split}.json"))
}

/// A split of `data_dir` by name, or any R2R-format file by path (a name ending in `.json`).
pub fn split_or_file(data_dir: &Path, name: &str) -> PathBuf {
    if name.ends_with(".json") {
        PathBuf::from(name)
    } else {
        split_path(data_dir, name)
    }
}

/// Names of all scans with a connectivity file in `data_dir`, sorted.
pub fn scan_names(data_dir: &Path) -> Result<Vec<String>, WorldError> {
    let dir = data_dir.join("connectivity");
    let entries = std::fs::read_dir(&dir).map_err(|source| WorldError::Io {
        path: dir.clone(),
        source,
    })?;
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|source| WorldError::Io {
            path: dir.clone(),
            source,
        })?;
        let file = entry.file_name();
        if let Some(scan) = file.to_str().and_then(|f| f.strip_suffix("_connectivity.json")) {
            names.push(scan.to_owned());
        }
    }
    names.sort();
    if names.is_empty() {
        return Err(WorldError::NoScans {
            dir: data_dir.to_owned(),
        });
    }
    Ok(names)
}

/// The loaded buildings. Global viewpoint number = scan offset + local index; feature
/// stores and candidate tables are indexed by it.
#[derive(Debug, Clone)]
pub struct World {
    scans: Vec<Scan>,
    offsets: Vec<u32>,
    by_name: HashMap<String, u32>,
    candidates: CandidateTable,
}

impl World {
    pub fn from_scans(scans: Vec<Scan>) -> World {
        let mut offsets = Vec::with_capacity(scans.len() + 1);
        let mut total = 0u32;
        for s in &scans {
            offsets.push(total);
            total += s.len() as u32;
        }
        offsets.push(total);
        let by_name = scans
            .iter()
            .enumerate()
            .map(|(i, s)| (s.name().to_owned(), i as u32))
            .collect();
        let candidates = CandidateTable::build(&scans);
        World {
            scans,
            offsets,
            by_name,
            candidates,
        }
    }

    /// Loads every scan of `data_dir/connectivity/`.
    pub fn load(data_dir: &Path) -> Result<World, WorldError> {
        let names = scan_names(data_dir)?;
        World::load_scans(data_dir, &names)
    }

    /// Loads the named scans, parsing files on all cores.
    pub fn load_scans(data_dir: &Path, names: &[String]) -> Result<World, WorldError> {
        for name in names {
            let path = connectivity_path(data_dir, name);
            if !path.is_file() {
                return Err(WorldError::MissingScan {
                    scan: name.clone(),
                    path,
                });
            }
        }
        let workers = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(names.len().max(1));
        let mut slots: Vec<Option<Result<Scan, ConnectivityError>>> =
            (0..names.len()).map(|_| None).collect();
        std::thread::scope(|scope| {
            for (worker, chunk) in slots.chunks_mut(names.len().div_ceil(workers).max(1)).enumerate() {
                let base = worker * names.len().div_ceil(workers).max(1);
                scope.spawn(move || {
                    for (i, slot) in chunk.iter_mut().enumerate() {
                        let name = &names[base + i];
                        *slot = Some(Scan::load(name, &connectivity_path(data_dir, name)));
                    }
                });
            }
        });
        let scans = slots
            .into_iter()
            .map(|s| s.expect("every slot filled"))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(World::from_scans(scans))
    }

    pub fn scans(&self) -> &[Scan] {
        &self.scans
    }
    pub fn scan(&self, scan: u32) -> &Scan {
        &self.scans[scan as usize]
    }
    pub fn scan_index(&self, name: &str) -> Option<u32> {
        self.by_name.get(name).copied()
    }
    #[inline]
    pub fn global(&self, scan: u32, local: u32) -> u32 {
        self.offsets[scan as usize] + local
    }
    pub fn total_viewpoints(&self) -> usize {
        *self.offsets.last().unwrap_or(&0) as usize
    }
    #[inline]
    pub fn candidates(&self, scan: u32, local: u32) -> &[Candidate] {
        self.candidates.of(self.global(scan, local))
    }
    pub fn candidate_table(&self) -> &CandidateTable {
        &self.candidates
    }
    /// (scan name, viewpoint id) of every global viewpoint, in global order: the key
    /// table of a feature store for this world.
    pub fn keys(&self) -> Vec<(String, String)> {
        self.scans
            .iter()
            .flat_map(|s| s.viewpoint_ids().iter().map(|v| (s.name().to_owned(), v.clone())))
            .collect()
    }
}
