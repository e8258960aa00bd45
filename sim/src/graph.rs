//! Matterport connectivity graphs: included viewpoints, unobstructed edges weighted by the
//! Euclidean distance between pose translations, and all-pairs shortest paths.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};
use std::path::{Path, PathBuf};

use serde::Deserialize;

/// Why a connectivity file could not be loaded; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum ConnectivityError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: invalid connectivity JSON: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: viewpoint {viewpoint} (entry {entry}): pose has {len} values, expected 16")]
    PoseLength {
        path: PathBuf,
        viewpoint: String,
        entry: usize,
        len: usize,
    },
    #[error(
        "{path}: viewpoint {viewpoint} (entry {entry}): `{field}` has {len} entries, expected {expected}"
    )]
    ArrayLength {
        path: PathBuf,
        viewpoint: String,
        entry: usize,
        field: &'static str,
        len: usize,
        expected: usize,
    },
    #[error("{path}: viewpoint {viewpoint} appears twice (entries {first} and {second})")]
    DuplicateViewpoint {
        path: PathBuf,
        viewpoint: String,
        first: usize,
        second: usize,
    },
    #[error("{path}: viewpoint {viewpoint} has a non-finite pose")]
    NonFinitePose { path: PathBuf, viewpoint: String },
}

/// One entry of a Matterport connectivity file, as written on disk.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct ConnectivityEntry {
    pub image_id: String,
    pub pose: Vec<f64>,
    pub included: bool,
    pub visible: Vec<bool>,
    pub unobstructed: Vec<bool>,
    #[serde(default)]
    pub height: Option<f64>,
}

/// The navigation graph of one building. Viewpoints are the included entries, indexed
/// densely in file order.
#[derive(Debug, Clone)]
pub struct Scan {
    name: String,
    ids: Vec<String>,
    index: HashMap<String, u32>,
    positions: Vec<[f64; 3]>,
    heights: Vec<f64>,
    /// Navigable neighbours from each viewpoint's own `unobstructed` row (what the
    /// simulator reports), in file order.
    navigable: Vec<Vec<u32>>,
    /// Viewpoints marked `visible` from each viewpoint, in file order.
    visible: Vec<Vec<u32>>,
    /// `dist[a * n + b]`: shortest-path distance in metres (infinite when unreachable).
    dist: Vec<f64>,
    /// `next_hop[goal * n + from]`: the first viewpoint after `from` on the shortest path
    /// to `goal` (`from` itself when `from == goal` or unreachable).
    next_hop: Vec<u32>,
}

impl Scan {
    /// Reads `path` (a Matterport `<scan>_connectivity.json`).
    pub fn load(name: &str, path: &Path) -> Result<Scan, ConnectivityError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConnectivityError::Io {
            path: path.to_owned(),
            source,
        })?;
        let entries: Vec<ConnectivityEntry> =
            serde_json::from_str(&text).map_err(|source| ConnectivityError::Json {
                path: path.to_owned(),
                source,
            })?;
        Scan::from_entries(name, &entries, path)
    }

    /// Builds the graph from parsed entries; `origin` names the source in errors.
    pub fn from_entries(
        name: &str,
        entries: &[ConnectivityEntry],
        origin: &Path,
    ) -> Result<Scan, ConnectivityError> {
        let total = entries.len();
        let mut local_of_entry = vec![u32::MAX; total];
        let mut ids = Vec::new();
        let mut index = HashMap::new();
        let mut first_entry: HashMap<&str, usize> = HashMap::new();
        let mut positions = Vec::new();
        let mut heights = Vec::new();
        for (entry_no, e) in entries.iter().enumerate() {
            if let Some(&first) = first_entry.get(e.image_id.as_str()) {
                return Err(ConnectivityError::DuplicateViewpoint {
                    path: origin.to_owned(),
                    viewpoint: e.image_id.clone(),
                    first,
                    second: entry_no,
                });
            }
            first_entry.insert(&e.image_id, entry_no);
            if e.pose.len() != 16 {
                return Err(ConnectivityError::PoseLength {
                    path: origin.to_owned(),
                    viewpoint: e.image_id.clone(),
                    entry: entry_no,
                    len: e.pose.len(),
                });
            }
            for (field, len) in [
                ("unobstructed", e.unobstructed.len()),
                ("visible", e.visible.len()),
            ] {
                if len != total {
                    return Err(ConnectivityError::ArrayLength {
                        path: origin.to_owned(),
                        viewpoint: e.image_id.clone(),
                        entry: entry_no,
                        field,
                        len,
                        expected: total,
                    });
                }
            }
            if !e.included {
                continue;
            }
            let p = [e.pose[3], e.pose[7], e.pose[11]];
            if p.iter().any(|v| !v.is_finite()) {
                return Err(ConnectivityError::NonFinitePose {
                    path: origin.to_owned(),
                    viewpoint: e.image_id.clone(),
                });
            }
            local_of_entry[entry_no] = ids.len() as u32;
            index.insert(e.image_id.clone(), ids.len() as u32);
            ids.push(e.image_id.clone());
            positions.push(p);
            heights.push(e.height.unwrap_or(0.0));
        }
        let n = ids.len();
        let mut navigable = vec![Vec::new(); n];
        let mut visible = vec![Vec::new(); n];
        for (entry_no, e) in entries.iter().enumerate() {
            let from = local_of_entry[entry_no];
            if from == u32::MAX {
                continue;
            }
            for (other, _) in e.unobstructed.iter().enumerate().filter(|(_, u)| **u) {
                let to = local_of_entry[other];
                if to != u32::MAX && to != from {
                    navigable[from as usize].push(to);
                }
            }
            for (other, _) in e.visible.iter().enumerate().filter(|(_, v)| **v) {
                let to = local_of_entry[other];
                if to != u32::MAX && to != from {
                    visible[from as usize].push(to);
                }
            }
        }
        let mut scan = Scan {
            name: name.to_owned(),
            ids,
            index,
            positions,
            heights,
            navigable,
            visible,
            dist: Vec::new(),
            next_hop: Vec::new(),
        };
        scan.compute_shortest_paths();
        Ok(scan)
    }

    /// Dijkstra from every goal over the undirected graph (an edge wherever either end
    /// lists the other as unobstructed, as networkx builds it in the R2R code). The tree
    /// rooted at a goal gives, for every viewpoint, its next hop towards that goal.
    fn compute_shortest_paths(&mut self) {
        let n = self.ids.len();
        let mut edges: Vec<Vec<(u32, f64)>> = vec![Vec::new(); n];
        for a in 0..n {
            for &b in &self.navigable[a] {
                let w = self.euclidean(a as u32, b);
                for (x, y) in [(a as u32, b), (b, a as u32)] {
                    if !edges[x as usize].iter().any(|&(t, _)| t == y) {
                        edges[x as usize].push((y, w));
                    }
                }
            }
        }
        self.dist = vec![f64::INFINITY; n * n];
        self.next_hop = vec![0; n * n];
        let mut heap = BinaryHeap::new();
        for goal in 0..n {
            let row = goal * n;
            for v in 0..n {
                self.next_hop[row + v] = v as u32;
            }
            self.dist[row + goal] = 0.0;
            heap.push(HeapItem {
                dist: 0.0,
                node: goal as u32,
            });
            while let Some(HeapItem { dist, node }) = heap.pop() {
                if dist > self.dist[row + node as usize] {
                    continue;
                }
                for &(next, w) in &edges[node as usize] {
                    let candidate = dist + w;
                    if candidate < self.dist[row + next as usize] {
                        self.dist[row + next as usize] = candidate;
                        // `next` reaches the goal by stepping to `node` first.
                        self.next_hop[row + next as usize] = node;
                        heap.push(HeapItem {
                            dist: candidate,
                            node: next,
                        });
                    }
                }
            }
        }
    }

    pub fn name(&self) -> &str {
        &self.name
    }
    pub fn len(&self) -> usize {
        self.ids.len()
    }
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
    pub fn viewpoint_id(&self, local: u32) -> &str {
        &self.ids[local as usize]
    }
    pub fn viewpoint_ids(&self) -> &[String] {
        &self.ids
    }
    pub fn index_of(&self, viewpoint: &str) -> Option<u32> {
        self.index.get(viewpoint).copied()
    }
    pub fn position(&self, local: u32) -> [f64; 3] {
        self.positions[local as usize]
    }
    /// Camera height above the floor, from the connectivity file (0 when absent).
    pub fn height(&self, local: u32) -> f64 {
        self.heights[local as usize]
    }
    pub fn navigable(&self, local: u32) -> &[u32] {
        &self.navigable[local as usize]
    }
    pub fn visible(&self, local: u32) -> &[u32] {
        &self.visible[local as usize]
    }
    pub fn is_edge(&self, a: u32, b: u32) -> bool {
        self.navigable[a as usize].contains(&b) || self.navigable[b as usize].contains(&a)
    }
    pub fn euclidean(&self, a: u32, b: u32) -> f64 {
        let (p, q) = (self.positions[a as usize], self.positions[b as usize]);
        ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
    }
    /// Shortest-path distance in metres; infinite when `b` is unreachable from `a`.
    #[inline]
    pub fn distance(&self, a: u32, b: u32) -> f64 {
        self.dist[a as usize * self.ids.len() + b as usize]
    }
    /// The next viewpoint on the shortest path from `from` to `goal`; `from` when there.
    #[inline]
    pub fn next_hop(&self, from: u32, goal: u32) -> u32 {
        self.next_hop[goal as usize * self.ids.len() + from as usize]
    }
    /// The shortest path from `a` to `b`, both ends included; `None` when unreachable.
    pub fn shortest_path(&self, a: u32, b: u32) -> Option<Vec<u32>> {
        if !self.distance(a, b).is_finite() {
            return None;
        }
        let mut path = vec![a];
        let mut at = a;
        while at != b {
            at = self.next_hop(at, b);
            path.push(at);
        }
        Some(path)
    }
    /// Sum of Euclidean edge lengths along `path`.
    pub fn path_length(&self, path: &[u32]) -> f64 {
        path.windows(2).map(|w| self.euclidean(w[0], w[1])).sum()
    }
}

#[derive(Debug, PartialEq)]
struct HeapItem {
    dist: f64,
    node: u32,
}
impl Eq for HeapItem {}
impl Ord for HeapItem {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on distance, ties by node index so results never depend on heap order.
        other
            .dist
            .total_cmp(&self.dist)
            .then_with(|| other.node.cmp(&self.node))
    }
}
impl PartialOrd for HeapItem {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
