//! Feature stores: one contiguous `[viewpoints, 36, D]` array, f32 or f16.
//!
//! Binary format (`.r2rf`, little-endian), memory-mapped on open:
//! ```text
//! 0   magic  b"R2RFEAT\0"
//! 8   u32    format version (1)
//! 12  u32    dtype: 1 = f32, 2 = f16
//! 16  u32    views per viewpoint (36)
//! 20  u32    D, values per view
//! 24  u64    viewpoint count
//! 32  u64    key table length in bytes
//! 40  u64    data offset (a multiple of 64)
//! 48  u64    xxh3-64 of the key table
//! 56  u64    xxh3-64 of the data
//! 64  key table: one "scan\tviewpoint\n" line per viewpoint, in row order
//!     version 2 only: u64 length, then the channel metadata as JSON ([`Channels`])
//!     zero padding, then count·36·D values
//! ```
//! Version 2 differs from version 1 only by the channel metadata, which the key-table
//! checksum covers with the key table; stores without metadata are written as version 1.
//! The community's ResNet TSV (scanId, viewpointId, image_w, image_h, vfov, base64 of
//! little-endian float32 36×D, tab-separated, no header) is read and written as well.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use base64::Engine;
use half::f16;

use crate::panorama::VIEWS;

const MAGIC: &[u8; 8] = b"R2RFEAT\0";
const VERSION: u32 = 1;
/// The version of a store that carries channel metadata.
const VERSION_CHANNELS: u32 = 2;
const HEADER_LEN: usize = 64;
/// File extension of the binary store.
pub const STORE_EXTENSION: &str = "r2rf";

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    F32,
    F16,
}

impl Dtype {
    pub fn size(self) -> usize {
        match self {
            Dtype::F32 => 4,
            Dtype::F16 => 2,
        }
    }
    fn code(self) -> u32 {
        match self {
            Dtype::F32 => 1,
            Dtype::F16 => 2,
        }
    }
    fn from_code(code: u32) -> Option<Dtype> {
        match code {
            1 => Some(Dtype::F32),
            2 => Some(Dtype::F16),
            _ => None,
        }
    }
}

impl std::str::FromStr for Dtype {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Dtype::F32),
            "f16" => Ok(Dtype::F16),
            other => Err(format!("unknown dtype `{other}` (expected f32 or f16)")),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{dir}: no feature store in features/ (make one with `r2r features geometry`) and no --features")]
    NoStore { dir: PathBuf },
    #[error("{path}: not a feature store (bad magic bytes)")]
    BadMagic { path: PathBuf },
    #[error("{path}: unsupported store version {version}")]
    Version { path: PathBuf, version: u32 },
    #[error("{path}: unknown dtype code {code}")]
    BadDtype { path: PathBuf, code: u32 },
    #[error("{path}: header says {views} views per viewpoint, expected 36")]
    BadViews { path: PathBuf, views: u32 },
    #[error("{path}: header field {field} = {value}: {reason}")]
    BadHeader {
        path: PathBuf,
        field: &'static str,
        value: u64,
        reason: &'static str,
    },
    #[error("{path}: file is {actual} bytes, header implies {expected}")]
    Truncated {
        path: PathBuf,
        expected: u64,
        actual: u64,
    },
    #[error(
        "{path}: {what} checksum mismatch (stored {stored:016x}, computed {computed:016x}): the file is corrupt"
    )]
    Checksum {
        path: PathBuf,
        what: &'static str,
        stored: u64,
        computed: u64,
    },
    #[error("{path}: key table line {line}: {reason}")]
    BadKey {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{path}: viewpoint {scan}/{viewpoint} appears twice")]
    DuplicateKey {
        path: PathBuf,
        scan: String,
        viewpoint: String,
    },
    #[error("{path}:{line}: {reason}")]
    Tsv {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error(
        "{path}:{line}: scan {scan} viewpoint {viewpoint}: feature has {values} floats, expected 36 × {dim} = {expected}"
    )]
    TsvFeatureSize {
        path: PathBuf,
        line: usize,
        scan: String,
        viewpoint: String,
        values: usize,
        dim: usize,
        expected: usize,
    },
    #[error("feature row for {scan}/{viewpoint} has {len} values, expected 36 × {dim}")]
    RowSize {
        scan: String,
        viewpoint: String,
        len: usize,
        dim: usize,
    },
    #[error("{path}: channel metadata: {reason}")]
    BadChannels { path: PathBuf, reason: String },
    #[error("{path}: no feature for scan {scan} viewpoint {viewpoint}")]
    MissingViewpoint {
        path: PathBuf,
        scan: String,
        viewpoint: String,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.to_owned(),
        source,
    }
}

enum Backing {
    #[allow(dead_code)] // Kept alive for the mapping; read through `bytes`.
    Mapped(memmap2::Mmap),
    F32(Vec<f32>),
    F16(Vec<f16>),
}

/// A `[viewpoints, 36, D]` feature array with its key table. Clones share the array.
#[derive(Clone)]
pub struct FeatureStore {
    origin: PathBuf,
    dim: usize,
    dtype: Dtype,
    keys: Vec<(String, String)>,
    rows: HashMap<(String, String), u32>,
    backing: std::sync::Arc<Backing>,
    data_offset: usize,
    channels: Option<std::sync::Arc<Channels>>,
}

/// What a store's channels are: consecutive named groups covering `[0, D)` (geometry,
/// objects, captions, ...), each optionally with one name per channel (a class, a word),
/// and whether environmental and feature dropout may touch it (`keep`: never dropped, the
/// paper's key labels).
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Channels {
    pub groups: Vec<ChannelGroup>,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ChannelGroup {
    pub name: String,
    pub start: usize,
    pub len: usize,
    /// Never dropped by environmental or feature dropout.
    #[serde(default)]
    pub keep: bool,
    /// One name per channel (classes, words), or none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub names: Vec<String>,
    /// How the values were made (free text: source, transform).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub about: String,
}

impl Channels {
    /// One group covering all `dim` channels.
    pub fn single(name: &str, dim: usize, names: Vec<String>, about: &str) -> Channels {
        Channels {
            groups: vec![ChannelGroup {
                name: name.to_owned(),
                start: 0,
                len: dim,
                keep: false,
                names,
                about: about.to_owned(),
            }],
        }
    }

    /// Checks that the groups cover `[0, dim)` in order, with distinct names and one name
    /// per channel where names are given.
    pub fn validate(&self, dim: usize) -> Result<(), String> {
        let mut at = 0;
        let mut seen = std::collections::HashSet::new();
        for g in &self.groups {
            if g.start != at {
                return Err(format!("group {} starts at {}, expected {at}", g.name, g.start));
            }
            if g.len == 0 {
                return Err(format!("group {} is empty", g.name));
            }
            if !g.names.is_empty() && g.names.len() != g.len {
                return Err(format!(
                    "group {} has {} names for {} channels",
                    g.name,
                    g.names.len(),
                    g.len
                ));
            }
            if !seen.insert(g.name.as_str()) {
                return Err(format!("group {} appears twice", g.name));
            }
            at += g.len;
        }
        if at != dim {
            return Err(format!("groups cover {at} channels, the store has {dim}"));
        }
        Ok(())
    }

    pub fn group(&self, name: &str) -> Option<&ChannelGroup> {
        self.groups.iter().find(|g| g.name == name)
    }

    /// The channels `spec` names: a whole group (`objects`) or one channel of a group, by
    /// name (`objects:chair`, `captions:sofa`) or, in a group without names, by index
    /// (`geometry:3`), ascending: what [`Channels::label`] writes. An unknown group, name or
    /// index is refused naming it and what the store has.
    pub fn resolve(&self, spec: &str) -> Result<Vec<usize>, String> {
        let (group, name) = match spec.split_once(':') {
            Some((g, n)) => (g, Some(n)),
            None => (spec, None),
        };
        let Some(g) = self.group(group) else {
            let names: Vec<&str> = self.groups.iter().map(|g| g.name.as_str()).collect();
            return Err(format!(
                "channels `{spec}`: the store has no group `{group}` (its groups: {})",
                names.join(", ")
            ));
        };
        match name {
            None => Ok((g.start..g.start + g.len).collect()),
            Some(n) if g.names.is_empty() => match n.parse::<usize>() {
                Ok(i) if i < g.len => Ok(vec![g.start + i]),
                _ => Err(format!(
                    "channels `{spec}`: group `{group}` has no channel names; its channels are `{group}:0` … `{group}:{}`",
                    g.len - 1
                )),
            },
            Some(n) => match g.names.iter().position(|x| x == n) {
                Some(i) => Ok(vec![g.start + i]),
                None => Err(format!("channels `{spec}`: group `{group}` has no channel `{n}`")),
            },
        }
    }

    /// The group of channel `channel` and the channel's name there (`objects:chair`,
    /// or `geometry:3` in a group without names).
    pub fn label(&self, channel: usize) -> Option<String> {
        let g = self
            .groups
            .iter()
            .find(|g| (g.start..g.start + g.len).contains(&channel))?;
        let i = channel - g.start;
        Some(match g.names.get(i) {
            Some(n) => format!("{}:{n}", g.name),
            None => format!("{}:{i}", g.name),
        })
    }

    /// Channels that show one thing in two places: each channel `ahead:<name>` of a group
    /// `ahead-<group>` (`r2r features lookahead`) with channel `<name>` of `<group>`, as
    /// `(ahead channel, source channel)`. Environmental dropout removes both or neither:
    /// a class dropped from a building is dropped from what lies ahead too.
    pub fn ties(&self) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for g in &self.groups {
            let Some(source) = g.name.strip_prefix("ahead-").and_then(|n| self.group(n)) else {
                continue;
            };
            for (i, name) in g.names.iter().enumerate() {
                if let Some(j) = name
                    .strip_prefix("ahead:")
                    .and_then(|n| source.names.iter().position(|x| x == n))
                {
                    out.push((g.start + i, source.start + j));
                }
            }
        }
        out
    }

    /// The channels no dropout may touch, ascending.
    pub fn kept(&self) -> Vec<usize> {
        self.groups
            .iter()
            .filter(|g| g.keep)
            .flat_map(|g| g.start..g.start + g.len)
            .collect()
    }
}

impl std::fmt::Debug for FeatureStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeatureStore")
            .field("origin", &self.origin)
            .field("dim", &self.dim)
            .field("dtype", &self.dtype)
            .field("viewpoints", &self.keys.len())
            .finish()
    }
}

/// What `r2r features` prints about a store.
#[derive(Debug, Clone, serde::Serialize)]
pub struct StoreSummary {
    pub path: String,
    pub viewpoints: usize,
    pub views: usize,
    pub dim: usize,
    pub dtype: Dtype,
    pub bytes: u64,
    pub scans: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub channels: Option<Channels>,
}

fn key_table(keys: &[(String, String)]) -> Vec<u8> {
    let mut table = Vec::new();
    for (scan, vp) in keys {
        table.extend_from_slice(scan.as_bytes());
        table.push(b'\t');
        table.extend_from_slice(vp.as_bytes());
        table.push(b'\n');
    }
    table
}

fn index_keys(path: &Path, keys: &[(String, String)]) -> Result<HashMap<(String, String), u32>, StoreError> {
    let mut rows = HashMap::with_capacity(keys.len());
    for (i, k) in keys.iter().enumerate() {
        if rows.insert(k.clone(), i as u32).is_some() {
            return Err(StoreError::DuplicateKey {
                path: path.to_owned(),
                scan: k.0.clone(),
                viewpoint: k.1.clone(),
            });
        }
    }
    Ok(rows)
}

impl FeatureStore {
    /// An in-memory f32 store; `data` is `[keys.len(), 36, dim]`.
    pub fn from_f32(
        keys: Vec<(String, String)>,
        dim: usize,
        data: Vec<f32>,
    ) -> Result<FeatureStore, StoreError> {
        assert_eq!(
            data.len(),
            keys.len() * VIEWS * dim,
            "data must be [viewpoints, 36, dim]"
        );
        let origin = PathBuf::from("<memory>");
        let rows = index_keys(&origin, &keys)?;
        Ok(FeatureStore {
            origin,
            dim,
            dtype: Dtype::F32,
            keys,
            rows,
            backing: std::sync::Arc::new(Backing::F32(data)),
            data_offset: 0,
            channels: None,
        })
    }

    /// An in-memory f16 store; `data` is `[keys.len(), 36, dim]`.
    pub fn from_f16(
        keys: Vec<(String, String)>,
        dim: usize,
        data: Vec<f16>,
    ) -> Result<FeatureStore, StoreError> {
        assert_eq!(
            data.len(),
            keys.len() * VIEWS * dim,
            "data must be [viewpoints, 36, dim]"
        );
        let origin = PathBuf::from("<memory>");
        let rows = index_keys(&origin, &keys)?;
        Ok(FeatureStore {
            origin,
            dim,
            dtype: Dtype::F16,
            keys,
            rows,
            backing: std::sync::Arc::new(Backing::F16(data)),
            data_offset: 0,
            channels: None,
        })
    }

    /// The same rows in memory as `dtype` (f32 → f16 rounds to nearest); the store itself
    /// when it already is.
    pub fn converted(&self, dtype: Dtype) -> FeatureStore {
        let keys = self.keys.clone();
        let store = match (dtype, self.as_f32(), self.as_f16()) {
            (Dtype::F16, Some(values), _) => {
                FeatureStore::from_f16(keys, self.dim, values.iter().map(|&x| f16::from_f32(x)).collect())
            }
            (Dtype::F32, _, Some(values)) => {
                FeatureStore::from_f32(keys, self.dim, values.iter().map(|x| x.to_f32()).collect())
            }
            _ => return self.clone(),
        };
        let mut store = store.expect("the keys of an existing store are distinct");
        store.channels = self.channels.clone();
        store
    }

    /// This store with channel metadata (checked against its D).
    pub fn with_channels(mut self, channels: Channels) -> Result<FeatureStore, StoreError> {
        channels
            .validate(self.dim)
            .map_err(|reason| StoreError::BadChannels {
                path: self.origin.clone(),
                reason,
            })?;
        self.channels = Some(std::sync::Arc::new(channels));
        Ok(self)
    }

    /// The store's channel metadata, if it has any (version-2 stores).
    pub fn channels(&self) -> Option<&Channels> {
        self.channels.as_deref()
    }

    /// The channels no dropout may touch (none without metadata).
    pub fn kept_channels(&self) -> Vec<usize> {
        self.channels().map(Channels::kept).unwrap_or_default()
    }

    /// Memory-maps a binary store, verifying header, key table and data checksums.
    pub fn open(path: &Path) -> Result<FeatureStore, StoreError> {
        FeatureStore::open_with(path, true)
    }

    /// Like [`FeatureStore::open`]; `verify_data = false` skips hashing the data section
    /// (the key table is always verified).
    pub fn open_with(path: &Path, verify_data: bool) -> Result<FeatureStore, StoreError> {
        let file = File::open(path).map_err(io_err(path))?;
        let file_len = file.metadata().map_err(io_err(path))?.len();
        // SAFETY: the store is opened read-only and, like every store writer in this
        // project, written to a temporary file and renamed into place, so the mapped file
        // is never modified while mapped.
        #[allow(unsafe_code)]
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io_err(path))?;
        if map.len() < HEADER_LEN || &map[..8] != MAGIC {
            return Err(StoreError::BadMagic {
                path: path.to_owned(),
            });
        }
        let u32_at = |o: usize| u32::from_le_bytes(map[o..o + 4].try_into().expect("4 bytes"));
        let u64_at = |o: usize| u64::from_le_bytes(map[o..o + 8].try_into().expect("8 bytes"));
        let version = u32_at(8);
        if version != VERSION && version != VERSION_CHANNELS {
            return Err(StoreError::Version {
                path: path.to_owned(),
                version,
            });
        }
        let dtype = Dtype::from_code(u32_at(12)).ok_or(StoreError::BadDtype {
            path: path.to_owned(),
            code: u32_at(12),
        })?;
        let views = u32_at(16);
        if views as usize != VIEWS {
            return Err(StoreError::BadViews {
                path: path.to_owned(),
                views,
            });
        }
        let dim = u32_at(20) as usize;
        let count = u64_at(24);
        let keys_len = u64_at(32);
        let data_offset = u64_at(40);
        let (keys_sum, data_sum) = (u64_at(48), u64_at(56));
        // Every size is checked against the file before anything is sliced or allocated:
        // a crafted header gives an error naming the field, never a panic or an abort.
        let bad = |field: &'static str, value: u64, reason: &'static str| StoreError::BadHeader {
            path: path.to_owned(),
            field,
            value,
            reason,
        };
        if dim == 0 {
            return Err(bad("dim", 0, "a feature has at least one value"));
        }
        // Each key holds at least its tab: a count the key table cannot hold is refused
        // before the table is read.
        if count > keys_len {
            return Err(bad("count", count, "more viewpoints than the key table can name"));
        }
        let data_len = count
            .checked_mul(VIEWS as u64)
            .and_then(|n| n.checked_mul(dim as u64))
            .and_then(|n| n.checked_mul(dtype.size() as u64))
            .ok_or_else(|| bad("count", count, "count × 36 × dim values overflow"))?;
        let keys_end = (HEADER_LEN as u64)
            .checked_add(keys_len)
            .filter(|&end| end <= file_len)
            .ok_or_else(|| {
                bad(
                    "keys_len",
                    keys_len,
                    "the key table runs past the end of the file",
                )
            })?;
        if data_offset > file_len {
            return Err(bad("data_offset", data_offset, "past the end of the file"));
        }
        if data_offset % 64 != 0 || data_offset < keys_end {
            return Err(bad(
                "data_offset",
                data_offset,
                "must be a multiple of 64 after the key table",
            ));
        }
        // Version 2: the channel metadata follows the key table, under its checksum.
        let mut meta_end = keys_end;
        if version == VERSION_CHANNELS {
            let len_end = keys_end + 8;
            if len_end > data_offset {
                return Err(bad(
                    "data_offset",
                    data_offset,
                    "no room for the channel metadata",
                ));
            }
            let meta_len = u64_at(keys_end as usize);
            meta_end = len_end
                .checked_add(meta_len)
                .filter(|&end| end <= data_offset)
                .ok_or_else(|| bad("channels length", meta_len, "runs past the data offset"))?;
        }
        let expected = data_offset.saturating_add(data_len);
        if expected != file_len {
            return Err(StoreError::Truncated {
                path: path.to_owned(),
                expected,
                actual: file_len,
            });
        }
        let table = &map[HEADER_LEN..keys_end as usize];
        let computed = xxhash_rust::xxh3::xxh3_64(&map[HEADER_LEN..meta_end as usize]);
        if computed != keys_sum {
            return Err(StoreError::Checksum {
                path: path.to_owned(),
                what: "key table",
                stored: keys_sum,
                computed,
            });
        }
        if verify_data {
            let computed = xxhash_rust::xxh3::xxh3_64(&map[data_offset as usize..]);
            if computed != data_sum {
                return Err(StoreError::Checksum {
                    path: path.to_owned(),
                    what: "data",
                    stored: data_sum,
                    computed,
                });
            }
        }
        let text = std::str::from_utf8(table).map_err(|e| StoreError::BadKey {
            path: path.to_owned(),
            line: 1 + table[..e.valid_up_to()].iter().filter(|&&b| b == b'\n').count(),
            reason: "not UTF-8".into(),
        })?;
        // `count` is bounded by the file's length: its data section holds them all.
        let mut keys = Vec::with_capacity(count as usize);
        for (i, line) in text.lines().enumerate() {
            let (scan, vp) = line.split_once('\t').ok_or_else(|| StoreError::BadKey {
                path: path.to_owned(),
                line: i + 1,
                reason: format!("expected `scan<TAB>viewpoint`, got {line:?}"),
            })?;
            keys.push((scan.to_owned(), vp.to_owned()));
        }
        if keys.len() as u64 != count {
            return Err(StoreError::BadKey {
                path: path.to_owned(),
                line: keys.len(),
                reason: format!("{} keys for {count} viewpoints", keys.len()),
            });
        }
        let rows = index_keys(path, &keys)?;
        let channels = if version == VERSION_CHANNELS {
            let json = &map[keys_end as usize + 8..meta_end as usize];
            let channels: Channels = serde_json::from_slice(json).map_err(|e| StoreError::BadChannels {
                path: path.to_owned(),
                reason: e.to_string(),
            })?;
            channels.validate(dim).map_err(|reason| StoreError::BadChannels {
                path: path.to_owned(),
                reason,
            })?;
            Some(std::sync::Arc::new(channels))
        } else {
            None
        };
        Ok(FeatureStore {
            origin: path.to_owned(),
            dim,
            dtype,
            keys,
            rows,
            backing: std::sync::Arc::new(Backing::Mapped(map)),
            data_offset: data_offset as usize,
            channels,
        })
    }

    pub fn origin(&self) -> &Path {
        &self.origin
    }
    pub fn dim(&self) -> usize {
        self.dim
    }
    pub fn dtype(&self) -> Dtype {
        self.dtype
    }
    pub fn len(&self) -> usize {
        self.keys.len()
    }
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }
    pub fn keys(&self) -> &[(String, String)] {
        &self.keys
    }
    pub fn row_of(&self, scan: &str, viewpoint: &str) -> Option<u32> {
        self.rows.get(&(scan.to_owned(), viewpoint.to_owned())).copied()
    }

    /// Row of every viewpoint of `world`, in the world's global order: the index map
    /// from global viewpoint numbers to store rows. Fails on the first missing one.
    pub fn rows_for(&self, world: &crate::World) -> Result<Vec<u32>, StoreError> {
        let mut out = Vec::with_capacity(world.total_viewpoints());
        for scan in world.scans() {
            for vp in scan.viewpoint_ids() {
                out.push(
                    self.row_of(scan.name(), vp)
                        .ok_or_else(|| StoreError::MissingViewpoint {
                            path: self.origin.clone(),
                            scan: scan.name().to_owned(),
                            viewpoint: vp.clone(),
                        })?,
                );
            }
        }
        Ok(out)
    }

    fn bytes(&self) -> &[u8] {
        match &*self.backing {
            Backing::Mapped(m) => &m[self.data_offset..],
            Backing::F32(v) => bytemuck::cast_slice(v),
            Backing::F16(v) => bytemuck::cast_slice(v),
        }
    }

    /// The whole array as f32 (only for f32 stores).
    pub fn as_f32(&self) -> Option<&[f32]> {
        (self.dtype == Dtype::F32).then(|| bytemuck::cast_slice(self.bytes()))
    }
    /// The whole array as f16 (only for f16 stores).
    pub fn as_f16(&self) -> Option<&[f16]> {
        (self.dtype == Dtype::F16).then(|| bytemuck::cast_slice(self.bytes()))
    }

    /// Copies one view's D values into `out`, converting to f32.
    #[inline]
    pub fn read_view(&self, row: u32, view: usize, out: &mut [f32]) {
        let start = (row as usize * VIEWS + view) * self.dim;
        self.read_range(start, out);
    }

    /// Copies all 36 views of a row (`36·D` values) into `out`, converting to f32.
    #[inline]
    pub fn read_row(&self, row: u32, out: &mut [f32]) {
        self.read_range(row as usize * VIEWS * self.dim, out);
    }

    /// Copies `out.len()` values starting at flat offset `start` (row·36·D + view·D +
    /// channel) into `out`, converting to f32.
    #[inline]
    pub fn read_flat(&self, start: usize, out: &mut [f32]) {
        self.read_range(start, out);
    }

    #[inline]
    fn read_range(&self, start: usize, out: &mut [f32]) {
        match self.dtype {
            Dtype::F32 => {
                let data: &[f32] = bytemuck::cast_slice(self.bytes());
                out.copy_from_slice(&data[start..start + out.len()]);
            }
            Dtype::F16 => {
                let data: &[f16] = bytemuck::cast_slice(self.bytes());
                half::slice::HalfFloatSliceExt::convert_to_f32_slice(&data[start..start + out.len()], out);
            }
        }
    }

    pub fn summary(&self) -> StoreSummary {
        let scans: std::collections::HashSet<&str> = self.keys.iter().map(|k| k.0.as_str()).collect();
        StoreSummary {
            path: self.origin.display().to_string(),
            viewpoints: self.len(),
            views: VIEWS,
            dim: self.dim,
            dtype: self.dtype,
            bytes: self.bytes().len() as u64,
            scans: scans.len(),
            channels: self.channels().cloned(),
        }
    }

    /// Writes this store in the binary format (optionally converting the dtype).
    pub fn write(&self, path: &Path, dtype: Dtype) -> Result<(), StoreError> {
        let mut writer =
            StoreWriter::create_with_channels(path, self.keys.clone(), self.dim, dtype, self.channels())?;
        let mut row = vec![0.0f32; VIEWS * self.dim];
        for r in 0..self.len() as u32 {
            self.read_row(r, &mut row);
            writer.push_row(&row)?;
        }
        writer.finish()
    }

    /// Writes this store as the community's TSV.
    pub fn write_tsv(&self, path: &Path) -> Result<(), StoreError> {
        let tmp = tmp_path(path);
        let file = File::create(&tmp).map_err(io_err(&tmp))?;
        let mut out = BufWriter::new(file);
        let mut row = vec![0.0f32; VIEWS * self.dim];
        for (r, (scan, vp)) in self.keys.iter().enumerate() {
            self.read_row(r as u32, &mut row);
            let encoded =
                base64::engine::general_purpose::STANDARD.encode(bytemuck::cast_slice::<f32, u8>(&row));
            writeln!(out, "{scan}\t{vp}\t640\t480\t60\t{encoded}").map_err(io_err(&tmp))?;
        }
        out.flush().map_err(io_err(&tmp))?;
        drop(out);
        std::fs::rename(&tmp, path).map_err(io_err(path))
    }

    /// Reads the community's ResNet TSV. `dim` is inferred from the first line when
    /// `None`; every line must then have 36 × dim floats.
    pub fn read_tsv(path: &Path, dim: Option<usize>) -> Result<FeatureStore, StoreError> {
        let file = File::open(path).map_err(io_err(path))?;
        let reader = BufReader::new(file);
        let mut keys = Vec::new();
        let mut data: Vec<f32> = Vec::new();
        let mut dim = dim;
        let mut bytes = Vec::new();
        for (i, line) in reader.lines().enumerate() {
            let line_no = i + 1;
            let line = line.map_err(io_err(path))?;
            if line.trim().is_empty() {
                continue;
            }
            let tsv = |reason: String| StoreError::Tsv {
                path: path.to_owned(),
                line: line_no,
                reason,
            };
            let fields: Vec<&str> = line.split('\t').collect();
            if fields.len() != 6 {
                return Err(tsv(format!(
                    "expected 6 tab-separated fields (scanId, viewpointId, image_w, image_h, vfov, features), got {}",
                    fields.len()
                )));
            }
            let (scan, vp) = (fields[0].to_owned(), fields[1].to_owned());
            bytes.clear();
            base64::engine::general_purpose::STANDARD
                .decode_vec(fields[5].trim(), &mut bytes)
                .map_err(|e| {
                    tsv(format!(
                        "scan {scan} viewpoint {vp}: features are not base64: {e}"
                    ))
                })?;
            if bytes.len() % 4 != 0 {
                return Err(tsv(format!(
                    "scan {scan} viewpoint {vp}: {} bytes is not a whole number of float32",
                    bytes.len()
                )));
            }
            let values = bytes.len() / 4;
            let d = *dim.get_or_insert(values / VIEWS);
            if d == 0 || values != VIEWS * d {
                return Err(StoreError::TsvFeatureSize {
                    path: path.to_owned(),
                    line: line_no,
                    scan,
                    viewpoint: vp,
                    values,
                    dim: d,
                    expected: VIEWS * d,
                });
            }
            data.extend(
                bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))),
            );
            keys.push((scan, vp));
        }
        let mut store = FeatureStore::from_f32(keys, dim.unwrap_or(0), data)?;
        store.origin = path.to_owned();
        index_keys(path, &store.keys)?;
        Ok(store)
    }
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".tmp");
    path.with_file_name(name)
}

/// Streams rows into a binary store: a temporary file renamed into place by `finish`.
pub struct StoreWriter {
    path: PathBuf,
    tmp: PathBuf,
    out: BufWriter<File>,
    dim: usize,
    dtype: Dtype,
    expected_rows: usize,
    written: usize,
    keys: Vec<(String, String)>,
    hasher: xxhash_rust::xxh3::Xxh3,
    scratch: Vec<u8>,
}

impl std::fmt::Debug for StoreWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StoreWriter")
            .field("path", &self.path)
            .field("written", &self.written)
            .finish()
    }
}

impl StoreWriter {
    pub fn create(
        path: &Path,
        keys: Vec<(String, String)>,
        dim: usize,
        dtype: Dtype,
    ) -> Result<StoreWriter, StoreError> {
        StoreWriter::create_with_channels(path, keys, dim, dtype, None)
    }

    /// A writer whose store carries `channels` (a version-2 store) when given.
    pub fn create_with_channels(
        path: &Path,
        keys: Vec<(String, String)>,
        dim: usize,
        dtype: Dtype,
        channels: Option<&Channels>,
    ) -> Result<StoreWriter, StoreError> {
        index_keys(path, &keys)?;
        let mut meta = Vec::new();
        if let Some(channels) = channels {
            channels.validate(dim).map_err(|reason| StoreError::BadChannels {
                path: path.to_owned(),
                reason,
            })?;
            let json = serde_json::to_vec(channels).expect("serialisable");
            meta.extend_from_slice(&(json.len() as u64).to_le_bytes());
            meta.extend_from_slice(&json);
        }
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(io_err(parent))?;
        }
        let tmp = tmp_path(path);
        let file = File::create(&tmp).map_err(io_err(&tmp))?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
        let table = key_table(&keys);
        let data_offset = (HEADER_LEN + table.len() + meta.len()).div_ceil(64) * 64;
        let version = if channels.is_some() {
            VERSION_CHANNELS
        } else {
            VERSION
        };
        let mut checked = table.clone();
        checked.extend_from_slice(&meta);
        let mut header = Vec::with_capacity(HEADER_LEN);
        header.extend_from_slice(MAGIC);
        header.extend_from_slice(&version.to_le_bytes());
        header.extend_from_slice(&dtype.code().to_le_bytes());
        header.extend_from_slice(&(VIEWS as u32).to_le_bytes());
        header.extend_from_slice(&(dim as u32).to_le_bytes());
        header.extend_from_slice(&(keys.len() as u64).to_le_bytes());
        header.extend_from_slice(&(table.len() as u64).to_le_bytes());
        header.extend_from_slice(&(data_offset as u64).to_le_bytes());
        header.extend_from_slice(&xxhash_rust::xxh3::xxh3_64(&checked).to_le_bytes());
        header.extend_from_slice(&0u64.to_le_bytes()); // data checksum, patched by finish
        let write = |out: &mut BufWriter<File>, bytes: &[u8]| out.write_all(bytes).map_err(io_err(&tmp));
        write(&mut out, &header)?;
        write(&mut out, &checked)?;
        write(&mut out, &vec![0u8; data_offset - HEADER_LEN - checked.len()])?;
        Ok(StoreWriter {
            path: path.to_owned(),
            tmp: tmp.clone(),
            out,
            dim,
            dtype,
            expected_rows: keys.len(),
            written: 0,
            keys,
            hasher: xxhash_rust::xxh3::Xxh3::new(),
            scratch: Vec::new(),
        })
    }

    /// Appends the next row (`36·D` values, in key order).
    pub fn push_row(&mut self, row: &[f32]) -> Result<(), StoreError> {
        if row.len() != VIEWS * self.dim || self.written >= self.expected_rows {
            let (scan, viewpoint) = self.keys.get(self.written).cloned().unwrap_or_default();
            return Err(StoreError::RowSize {
                scan,
                viewpoint,
                len: row.len(),
                dim: self.dim,
            });
        }
        self.scratch.clear();
        match self.dtype {
            Dtype::F32 => self.scratch.extend_from_slice(bytemuck::cast_slice(row)),
            Dtype::F16 => {
                for &v in row {
                    self.scratch.extend_from_slice(&f16::from_f32(v).to_le_bytes());
                }
            }
        }
        self.hasher.update(&self.scratch);
        self.out.write_all(&self.scratch).map_err(io_err(&self.tmp))?;
        self.written += 1;
        Ok(())
    }

    pub fn finish(mut self) -> Result<(), StoreError> {
        if self.written != self.expected_rows {
            let (scan, viewpoint) = self.keys[self.written].clone();
            return Err(StoreError::MissingViewpoint {
                path: self.path.clone(),
                scan,
                viewpoint,
            });
        }
        let sum = self.hasher.digest();
        self.out.flush().map_err(io_err(&self.tmp))?;
        let mut file = self.out.into_inner().map_err(|e| StoreError::Io {
            path: self.tmp.clone(),
            source: e.into_error(),
        })?;
        file.seek(SeekFrom::Start(56)).map_err(io_err(&self.tmp))?;
        file.write_all(&sum.to_le_bytes()).map_err(io_err(&self.tmp))?;
        file.sync_all().map_err(io_err(&self.tmp))?;
        drop(file);
        std::fs::rename(&self.tmp, &self.path).map_err(io_err(&self.path))
    }
}

/// The feature store a dataset folder provides: `features/default.r2rf`, else the only
/// `.r2rf` file in `features/`. `None` when there is none.
pub fn default_store_path(data_dir: &Path) -> Option<PathBuf> {
    let dir = data_dir.join("features");
    let default = dir.join(format!("default.{STORE_EXTENSION}"));
    if default.is_file() {
        return Some(default);
    }
    let mut found: Vec<PathBuf> = std::fs::read_dir(&dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == STORE_EXTENSION))
        .collect();
    found.sort();
    (found.len() == 1).then(|| found.remove(0))
}

/// The feature store a process reads: the one named (`--features`), else the dataset
/// folder's own.
pub fn store_path(features: Option<&Path>, data_dir: &Path) -> Result<PathBuf, StoreError> {
    match features {
        Some(f) => Ok(f.to_owned()),
        None => default_store_path(data_dir).ok_or_else(|| StoreError::NoStore {
            dir: data_dir.to_owned(),
        }),
    }
}

/// Assembles full panoramas `[batch, 36, D + O]` into one contiguous buffer: each view's
/// visual feature from the store, then its orientation feature (O values) relative to the
/// agent's current view. This is what a CPU actor feeds a model; nothing is allocated.
#[derive(Debug, Clone)]
pub struct PanoramaGather {
    orientation: crate::panorama::ViewOrientationTable,
    orientation_size: usize,
    /// Store row of each global viewpoint.
    rows: Vec<u32>,
    dim: usize,
}

impl PanoramaGather {
    pub fn new(
        store: &FeatureStore,
        world: &crate::World,
        orientation_size: usize,
    ) -> Result<PanoramaGather, StoreError> {
        assert!(
            orientation_size % 4 == 0,
            "orientation size must be a multiple of 4"
        );
        Ok(PanoramaGather {
            orientation: Default::default(),
            orientation_size,
            rows: store.rows_for(world)?,
            dim: store.dim(),
        })
    }

    /// Values per view: D + orientation size.
    pub fn width(&self) -> usize {
        self.dim + self.orientation_size
    }

    /// Store row of a global viewpoint.
    pub fn row(&self, global: u32) -> u32 {
        self.rows[global as usize]
    }

    /// Fills `out` (`observations.len() · 36 · width` values).
    pub fn gather(&self, store: &FeatureStore, observations: &[crate::env::Observation], out: &mut [f32]) {
        let width = self.width();
        assert_eq!(
            out.len(),
            observations.len() * VIEWS * width,
            "output must be [batch, 36, D + O]"
        );
        for (obs, panorama) in observations.iter().zip(out.chunks_exact_mut(VIEWS * width)) {
            let row = self.rows[obs.global as usize];
            for (view, slot) in panorama.chunks_exact_mut(width).enumerate() {
                let (visual, orientation) = slot.split_at_mut(self.dim);
                store.read_view(row, view, visual);
                let quad = self.orientation.quad(obs.view, crate::ViewIndex(view as u8));
                for chunk in orientation.chunks_exact_mut(4) {
                    chunk.copy_from_slice(&quad);
                }
            }
        }
    }
}
