//! Semantic view features from two public releases derived from the Matterport3D
//! images: REVERIE's object boxes (the paper's §6.3 *semantic view*, as boxes instead of
//! pixels) and NavGPT's BLIP-2 captions; and stores made by concatenating stores.
//!
//! - Objects: for each of the 36 views, one channel per class, the share of the 640×480
//!   image that the union of the class's boxes covers (overlapping boxes count once;
//!   [`Combine::Sum`] adds areas instead, capped at 1), optionally square-rooted.
//! - Captions: each view takes the caption line of its heading sector and elevation
//!   ([`caption_of_view`]) as a bag of words over a vocabulary chosen on training
//!   buildings only and saved with the store as the group's channel names.
//!
//! Every store here carries [`Channels`] metadata. Nothing depends on which buildings a
//! dataset folder holds: unseen buildings take the same commands, with the vocabulary
//! and the class list of the training store (`vocab`, `classes_from`).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

use crate::features::{ChannelGroup, Channels, Dtype, FeatureStore, StoreError, StoreWriter};
use crate::panorama::VIEWS;
use crate::world::World;

/// Image size of an R2R view (the releases' box coordinates are in these pixels).
pub const IMAGE_W: f64 = 640.0;
pub const IMAGE_H: f64 = 480.0;
/// NavGPT's heading sectors: sector s is centred on 45°·s, absolute, clockwise.
pub const SECTORS: usize = 8;

#[derive(Debug, thiserror::Error)]
pub enum SemanticError {
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("{0}")]
    Other(String),
}

fn file_err(path: &Path, reason: impl Into<String>) -> SemanticError {
    SemanticError::File {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

fn read_json(path: &Path) -> Result<serde_json::Value, SemanticError> {
    let text = std::fs::read_to_string(path).map_err(|e| file_err(path, e.to_string()))?;
    if text.trim().is_empty() {
        return Err(file_err(path, "empty file (expected a JSON object)"));
    }
    serde_json::from_str(&text).map_err(|e| {
        file_err(
            path,
            format!("not valid JSON: line {}, column {}: {e}", e.line(), e.column()),
        )
    })
}

/// Which channels object features have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Classes {
    /// The `mpcat40` classes: void (index 0), the 40 classes and any further index of the
    /// table (Matterport3D's: 41, `unlabeled`), 42 channels.
    Mpcat40,
    /// Raw names seen at least `min_count` times in the training buildings, then the
    /// 41 mpcat40 classes for every other name.
    Raw { min_count: usize },
}

/// How the boxes of one class in one view combine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Combine {
    /// The area of their union (overlaps count once).
    Union,
    /// The sum of their areas, capped at the image.
    Sum,
}

/// What is stored of a share s ∈ [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transform {
    Share,
    /// √s: small objects weigh more.
    Sqrt,
    /// 1 where the class covers any of the view, else 0: a class on the scale of a caption
    /// word, whatever its size.
    Presence,
}

impl std::str::FromStr for Combine {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "union" => Ok(Combine::Union),
            "sum" => Ok(Combine::Sum),
            _ => Err(format!("`{s}`: expected union or sum")),
        }
    }
}

impl std::str::FromStr for Transform {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "share" => Ok(Transform::Share),
            "sqrt" => Ok(Transform::Sqrt),
            "presence" => Ok(Transform::Presence),
            _ => Err(format!("`{s}`: expected share, sqrt or presence")),
        }
    }
}

/// Matterport3D's `category_mapping.tsv`: raw names to mpcat40 classes.
#[derive(Debug, Clone)]
pub struct CategoryMap {
    /// mpcat40 class names by index (0 = void).
    pub mpcat40: Vec<String>,
    by_name: HashMap<String, usize>,
}

/// A raw name as the releases are compared: lower case, single spaces (REVERIE writes
/// `#` for a space: `air#conditioner`).
pub fn normalise_name(name: &str) -> String {
    name.replace('#', " ")
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_lowercase()
}

impl CategoryMap {
    /// Reads the TSV: its `raw_category`, `category`, `mpcat40index` and `mpcat40`
    /// columns (found by header name).
    pub fn load(path: &Path) -> Result<CategoryMap, SemanticError> {
        let text = std::fs::read_to_string(path).map_err(|e| file_err(path, e.to_string()))?;
        let mut lines = text.lines();
        let header: Vec<&str> = lines
            .next()
            .ok_or_else(|| file_err(path, "empty file"))?
            .split('\t')
            .collect();
        let col = |name: &str| {
            header
                .iter()
                .position(|h| h.trim() == name)
                .ok_or_else(|| file_err(path, format!("line 1: no `{name}` column")))
        };
        let (raw, category, index, class) = (
            col("raw_category")?,
            col("category")?,
            col("mpcat40index")?,
            col("mpcat40")?,
        );
        // Indices 0 (void) to 40, and any beyond that the table uses (Matterport3D's has 41,
        // `unlabeled`).
        let mut mpcat40 = vec![String::new(); 41];
        mpcat40[0] = "void".into();
        let mut by_name = HashMap::new();
        for (i, line) in lines.enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let f: Vec<&str> = line.split('\t').collect();
            let field = |c: usize| {
                f.get(c).map(|s| s.trim()).ok_or_else(|| {
                    file_err(
                        path,
                        format!("line {}: {} fields, expected {}", i + 2, f.len(), header.len()),
                    )
                })
            };
            let k: usize = field(index)?.parse().ok().filter(|&k| k < 256).ok_or_else(|| {
                file_err(
                    path,
                    format!("line {}: mpcat40index {:?} is not 0–255", i + 2, f[index]),
                )
            })?;
            if k >= mpcat40.len() {
                mpcat40.resize(k + 1, String::new());
            }
            mpcat40[k] = field(class)?.to_owned();
            // The raw name wins over a cleaned category of the same spelling.
            let (raw, category) = (normalise_name(field(raw)?), normalise_name(field(category)?));
            by_name.entry(raw.replace(' ', "")).or_insert(k);
            by_name.insert(raw, k);
            by_name.entry(category.replace(' ', "")).or_insert(k);
            by_name.entry(category).or_insert(k);
        }
        for (k, name) in mpcat40.iter_mut().enumerate() {
            if name.is_empty() {
                *name = format!("mpcat40_{k}");
            }
        }
        Ok(CategoryMap { mpcat40, by_name })
    }

    /// The mpcat40 class of a raw name, `None` when the table does not list it (with or
    /// without its spaces: `arm chair` is `armchair`).
    pub fn class_of(&self, name: &str) -> Option<usize> {
        let name = normalise_name(name);
        self.by_name
            .get(&name)
            .or_else(|| self.by_name.get(&name.replace(' ', "")))
            .copied()
    }
}

/// One object of a REVERIE viewpoint file: its name and its box in each view it is seen
/// in.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectBoxes {
    pub name: String,
    /// (view 0–35, [x, y, w, h]).
    pub boxes: Vec<(usize, [f64; 4])>,
}

/// The path of a viewpoint's REVERIE file.
pub fn bbox_path(dir: &Path, scan: &str, viewpoint: &str) -> PathBuf {
    dir.join(format!("{scan}_{viewpoint}.json"))
}

/// Reads one REVERIE file `{viewpoint: {object_id: {name, visible_pos, bbox2d}}}`.
/// `Ok(None)` when the file does not exist (the release has none for the viewpoint).
pub fn read_objects(path: &Path, viewpoint: &str) -> Result<Option<Vec<ObjectBoxes>>, SemanticError> {
    if !path.exists() {
        return Ok(None);
    }
    let value = read_json(path)?;
    let top = value
        .as_object()
        .ok_or_else(|| file_err(path, "expected a JSON object keyed by viewpoint"))?;
    let objects = match top.get(viewpoint) {
        Some(o) => o,
        None if top.is_empty() => return Ok(Some(Vec::new())),
        None => {
            let keys: Vec<&String> = top.keys().take(3).collect();
            return Err(file_err(
                path,
                format!("no entry for viewpoint {viewpoint} (keys: {keys:?})"),
            ));
        }
    };
    let objects = objects.as_object().ok_or_else(|| {
        file_err(
            path,
            format!("viewpoint {viewpoint}: expected an object keyed by object id"),
        )
    })?;
    let mut out = Vec::with_capacity(objects.len());
    for (id, object) in objects {
        let bad = |reason: String| file_err(path, format!("viewpoint {viewpoint}: object {id}: {reason}"));
        let name = object
            .get("name")
            .and_then(|n| n.as_str())
            .ok_or_else(|| bad("no `name` string".into()))?;
        let views = object
            .get("visible_pos")
            .and_then(|v| v.as_array())
            .ok_or_else(|| bad("no `visible_pos` array".into()))?;
        let boxes = object
            .get("bbox2d")
            .and_then(|v| v.as_array())
            .ok_or_else(|| bad("no `bbox2d` array".into()))?;
        if views.len() != boxes.len() {
            return Err(bad(format!(
                "{} views in visible_pos but {} boxes in bbox2d",
                views.len(),
                boxes.len()
            )));
        }
        let mut list = Vec::with_capacity(views.len());
        for (v, b) in views.iter().zip(boxes) {
            let view = v
                .as_u64()
                .filter(|&v| (v as usize) < VIEWS)
                .ok_or_else(|| bad(format!("view index {v} outside 0–35")))? as usize;
            let b = b
                .as_array()
                .filter(|b| b.len() == 4)
                .and_then(|b| b.iter().map(|x| x.as_f64()).collect::<Option<Vec<f64>>>())
                .ok_or_else(|| bad(format!("view {view}: box {b} is not [x, y, w, h]")))?;
            if b[2] < 0.0 || b[3] < 0.0 {
                return Err(bad(format!("view {view}: box {b:?} has a negative size")));
            }
            list.push((view, [b[0], b[1], b[2], b[3]]));
        }
        out.push(ObjectBoxes {
            name: name.to_owned(),
            boxes: list,
        });
    }
    Ok(Some(out))
}

/// The area of the union of axis-aligned boxes `[x, y, w, h]`, clipped to the image.
pub fn union_area(boxes: &[[f64; 4]]) -> f64 {
    let clipped: Vec<[f64; 4]> = boxes
        .iter()
        .map(|b| {
            [
                b[0].clamp(0.0, IMAGE_W),
                b[1].clamp(0.0, IMAGE_H),
                (b[0] + b[2]).clamp(0.0, IMAGE_W),
                (b[1] + b[3]).clamp(0.0, IMAGE_H),
            ]
        })
        .filter(|b| b[2] > b[0] && b[3] > b[1])
        .collect();
    if clipped.len() <= 1 {
        return clipped.first().map_or(0.0, |b| (b[2] - b[0]) * (b[3] - b[1]));
    }
    // Coordinate compression: a grid of every box edge, each cell counted once if any
    // box covers it. A view has a few dozen boxes at most.
    let mut xs: Vec<f64> = clipped.iter().flat_map(|b| [b[0], b[2]]).collect();
    let mut ys: Vec<f64> = clipped.iter().flat_map(|b| [b[1], b[3]]).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    ys.sort_by(f64::total_cmp);
    ys.dedup();
    let mut area = 0.0;
    for x in xs.windows(2) {
        let cx = 0.5 * (x[0] + x[1]);
        for y in ys.windows(2) {
            let cy = 0.5 * (y[0] + y[1]);
            if clipped
                .iter()
                .any(|b| b[0] <= cx && cx < b[2] && b[1] <= cy && cy < b[3])
            {
                area += (x[1] - x[0]) * (y[1] - y[0]);
            }
        }
    }
    area
}

/// What [`write_objects`] did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ObjectsReport {
    pub output: String,
    pub viewpoints: usize,
    pub dim: usize,
    pub classes: Vec<String>,
    /// Viewpoints with no file in the release: written as all-zero rows.
    pub missing_files: usize,
    /// Viewpoints whose file lists no object: all-zero rows as well.
    pub no_objects: usize,
    pub objects: usize,
    /// Objects whose name the category table does not list: counted as void.
    pub unmapped_objects: usize,
    pub unmapped_names: Vec<String>,
    pub combine: String,
    pub transform: String,
    pub seconds: f64,
}

/// Options of [`write_objects`].
#[derive(Debug, Clone)]
pub struct ObjectsOptions {
    pub classes: Classes,
    pub combine: Combine,
    pub transform: Transform,
    /// Buildings the raw-name counts are taken from (raw classes only).
    pub training_scans: Vec<String>,
    /// Take the class list from this store's `objects` group instead of counting.
    pub classes_from: Option<PathBuf>,
    pub dtype: Dtype,
}

/// The channel of each object name: the class list and a name → channel function.
struct ClassChannels {
    names: Vec<String>,
    raw: HashMap<String, usize>,
    /// Channel of mpcat40 class k.
    mpcat_offset: usize,
}

impl ClassChannels {
    fn channel(&self, map: &CategoryMap, name: &str) -> (usize, bool) {
        let norm = normalise_name(name);
        if let Some(&c) = self.raw.get(&norm) {
            return (c, true);
        }
        match map.class_of(&norm) {
            Some(k) => (self.mpcat_offset + k, true),
            None => (self.mpcat_offset, false),
        }
    }
}

fn class_channels(
    world: &World,
    bbox_dir: &Path,
    map: &CategoryMap,
    options: &ObjectsOptions,
) -> Result<ClassChannels, SemanticError> {
    let mpcat_names = |prefix: &str| {
        map.mpcat40
            .iter()
            .map(|n| format!("{prefix}{n}"))
            .collect::<Vec<_>>()
    };
    if let Some(from) = &options.classes_from {
        let store = FeatureStore::open_with(from, false)?;
        let group = store
            .channels()
            .and_then(|c| c.group("objects"))
            .ok_or_else(|| file_err(from, "has no `objects` channel group to take the classes from"))?;
        let names = group.names.clone();
        let mpcat_offset = names
            .iter()
            .position(|n| n == "mpcat40:void" || n == "void")
            .ok_or_else(|| file_err(from, "objects group has no void channel"))?;
        let raw = names[..mpcat_offset]
            .iter()
            .enumerate()
            .map(|(i, n)| (n.clone(), i))
            .collect();
        return Ok(ClassChannels {
            names,
            raw,
            mpcat_offset,
        });
    }
    match options.classes {
        Classes::Mpcat40 => Ok(ClassChannels {
            names: mpcat_names(""),
            raw: HashMap::new(),
            mpcat_offset: 0,
        }),
        Classes::Raw { min_count } => {
            let training: HashSet<&str> = options.training_scans.iter().map(String::as_str).collect();
            let mut counts: BTreeMap<String, usize> = BTreeMap::new();
            for scan in world.scans().iter().filter(|s| training.contains(s.name())) {
                for vp in scan.viewpoint_ids() {
                    let path = bbox_path(bbox_dir, scan.name(), vp);
                    for o in read_objects(&path, vp)?.unwrap_or_default() {
                        *counts.entry(normalise_name(&o.name)).or_default() += 1;
                    }
                }
            }
            let mut kept: Vec<(String, usize)> = counts
                .into_iter()
                .filter(|(_, c)| *c >= min_count.max(1))
                .collect();
            kept.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
            let mut names: Vec<String> = kept.into_iter().map(|(n, _)| n).collect();
            let raw = names.iter().enumerate().map(|(i, n)| (n.clone(), i)).collect();
            let mpcat_offset = names.len();
            names.extend(mpcat_names("mpcat40:"));
            Ok(ClassChannels {
                names,
                raw,
                mpcat_offset,
            })
        }
    }
}

/// Writes object features of every viewpoint of `world` to `output`.
pub fn write_objects(
    world: &World,
    bbox_dir: &Path,
    mapping: &Path,
    output: &Path,
    options: &ObjectsOptions,
) -> Result<ObjectsReport, SemanticError> {
    let start = std::time::Instant::now();
    if !bbox_dir.is_dir() {
        return Err(file_err(
            bbox_dir,
            "not a folder of REVERIE `<scan>_<viewpoint>.json` files",
        ));
    }
    let map = CategoryMap::load(mapping)?;
    let classes = class_channels(world, bbox_dir, &map, options)?;
    let dim = classes.names.len();
    let about = format!(
        "REVERIE boxes: {} of each class's boxes as a share of the 640x480 view{}",
        match options.combine {
            Combine::Union => "union",
            Combine::Sum => "summed area",
        },
        match options.transform {
            Transform::Share => "",
            Transform::Sqrt => ", square-rooted",
            Transform::Presence => ", as presence (1 where any share is covered)",
        }
    );
    let channels = Channels::single("objects", dim, classes.names.clone(), &about);
    let mut writer =
        StoreWriter::create_with_channels(output, world.keys(), dim, options.dtype, Some(&channels))?;
    let mut report = ObjectsReport {
        output: output.display().to_string(),
        dim,
        classes: classes.names.clone(),
        combine: format!("{:?}", options.combine).to_lowercase(),
        transform: format!("{:?}", options.transform).to_lowercase(),
        ..Default::default()
    };
    let mut unmapped: BTreeMap<String, usize> = BTreeMap::new();
    let mut row = vec![0.0f32; VIEWS * dim];
    let mut per_cell: HashMap<(usize, usize), Vec<[f64; 4]>> = HashMap::new();
    for scan in world.scans() {
        for vp in scan.viewpoint_ids() {
            row.fill(0.0);
            per_cell.clear();
            report.viewpoints += 1;
            let path = bbox_path(bbox_dir, scan.name(), vp);
            match read_objects(&path, vp)? {
                None => report.missing_files += 1,
                Some(objects) if objects.is_empty() => report.no_objects += 1,
                Some(objects) => {
                    for o in objects {
                        report.objects += 1;
                        let (channel, mapped) = classes.channel(&map, &o.name);
                        if !mapped {
                            report.unmapped_objects += 1;
                            *unmapped.entry(normalise_name(&o.name)).or_default() += 1;
                        }
                        for (view, b) in o.boxes {
                            per_cell.entry((view, channel)).or_default().push(b);
                        }
                    }
                }
            }
            for (&(view, channel), boxes) in &per_cell {
                let area = match options.combine {
                    Combine::Union => union_area(boxes),
                    Combine::Sum => boxes.iter().map(|b| union_area(std::slice::from_ref(b))).sum(),
                };
                let share = (area / (IMAGE_W * IMAGE_H)).min(1.0);
                row[view * dim + channel] = match options.transform {
                    Transform::Share => share,
                    Transform::Sqrt => share.sqrt(),
                    Transform::Presence => f64::from(u8::from(share > 0.0)),
                } as f32;
            }
            writer.push_row(&row)?;
        }
    }
    writer.finish()?;
    report.unmapped_names = unmapped.into_keys().collect();
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

/// The caption of view `view` (0–35, R2R's discretisation: elevation −30°, 0°, +30° by
/// thirds, heading 30°·(view mod 12) absolute, clockwise) in NavGPT's release: the heading
/// sector whose centre 45°·s is nearest (there are no ties: 30°·k is never 22.5° + 45°·m)
/// and the line of its elevation (0: `down`, 1: `middle`, 2: `top`).
pub fn caption_of_view(view: usize) -> (usize, usize) {
    assert!(view < VIEWS, "view {view} outside 0–35");
    let heading = 30 * (view % 12);
    // round(heading / 45) mod 8, in integers: (2·heading + 45) div 90.
    let sector = ((2 * heading + 45) / 90) % SECTORS;
    (sector, view / 12)
}

/// The sector of an absolute heading in degrees (NavGPT's objects list).
pub fn sector_of_heading(degrees: f64) -> usize {
    ((degrees.rem_euclid(360.0) / 45.0).round() as usize) % SECTORS
}

const CAPTION_LINES: [&str; 3] = ["down", "middle", "top"];

/// Words of a caption line: lower-case alphabetic runs of two letters or more, without
/// the words every caption has.
pub fn caption_words(text: &str) -> Vec<String> {
    const STOP: [&str; 16] = [
        "a", "an", "the", "of", "in", "on", "with", "and", "is", "are", "there", "to", "it", "at", "that",
        "this",
    ];
    text.split(|c: char| !c.is_ascii_alphabetic())
        .filter(|w| w.len() >= 2)
        .map(str::to_ascii_lowercase)
        .filter(|w| !STOP.contains(&w.as_str()))
        .collect()
}

/// One viewpoint's captions: `[sector][line]`.
pub type Captions = Vec<[String; 3]>;

/// Reads a NavGPT `observations_list/<scan>.json`: `{viewpoint: [8 strings]}`, each three
/// lines `down: …`, `middle: …`, `top: …`.
pub fn read_captions(path: &Path) -> Result<HashMap<String, Captions>, SemanticError> {
    let value = read_json(path)?;
    let top = value
        .as_object()
        .ok_or_else(|| file_err(path, "expected a JSON object keyed by viewpoint"))?;
    let mut out = HashMap::with_capacity(top.len());
    for (vp, sectors) in top {
        let sectors = sectors.as_array().filter(|s| s.len() == SECTORS).ok_or_else(|| {
            file_err(
                path,
                format!("viewpoint {vp}: expected an array of {SECTORS} strings"),
            )
        })?;
        let mut list = Vec::with_capacity(SECTORS);
        for (s, text) in sectors.iter().enumerate() {
            let text = text
                .as_str()
                .ok_or_else(|| file_err(path, format!("viewpoint {vp}: sector {s} is not a string")))?;
            let mut lines: [String; 3] = Default::default();
            for line in text.lines() {
                if let Some((label, rest)) = line.split_once(':')
                    && let Some(k) = CAPTION_LINES.iter().position(|l| *l == label.trim())
                {
                    lines[k] = rest.trim().to_owned();
                }
            }
            if let Some(k) = lines.iter().position(String::is_empty) {
                return Err(file_err(
                    path,
                    format!("viewpoint {vp}: sector {s} has no `{}:` line", CAPTION_LINES[k]),
                ));
            }
            list.push(lines);
        }
        out.insert(vp.clone(), list);
    }
    Ok(out)
}

pub fn captions_path(dir: &Path, scan: &str) -> PathBuf {
    dir.join(format!("{scan}.json"))
}

/// The `size` most frequent caption words (count of caption lines containing them, ties
/// by the word) of the training buildings `scans`.
pub fn caption_vocab(dir: &Path, scans: &[String], size: usize) -> Result<Vec<String>, SemanticError> {
    let mut counts: HashMap<String, usize> = HashMap::new();
    for scan in scans {
        for captions in read_captions(&captions_path(dir, scan))?.values() {
            for line in captions.iter().flatten() {
                let words: HashSet<String> = caption_words(line).into_iter().collect();
                for w in words {
                    *counts.entry(w).or_default() += 1;
                }
            }
        }
    }
    let mut words: Vec<(String, usize)> = counts.into_iter().collect();
    words.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
    Ok(words.into_iter().take(size).map(|(w, _)| w).collect())
}

/// A vocabulary saved before: a store's `captions` group, or a text file of one word per
/// line.
pub fn read_vocab(path: &Path) -> Result<Vec<String>, SemanticError> {
    if let Ok(store) = FeatureStore::open_with(path, false) {
        let group = store
            .channels()
            .and_then(|c| c.group("captions"))
            .ok_or_else(|| file_err(path, "a feature store without a `captions` channel group"))?;
        return Ok(group.names.clone());
    }
    let text = std::fs::read_to_string(path).map_err(|e| file_err(path, e.to_string()))?;
    let words: Vec<String> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(str::to_owned)
        .collect();
    if words.is_empty() {
        return Err(file_err(path, "empty vocabulary"));
    }
    let mut seen = HashSet::new();
    if let Some((i, w)) = words.iter().enumerate().find(|(_, w)| !seen.insert(w.as_str())) {
        return Err(file_err(
            path,
            format!("line {}: word {w:?} appears twice", i + 1),
        ));
    }
    Ok(words)
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct CaptionsReport {
    pub output: String,
    pub viewpoints: usize,
    pub dim: usize,
    /// Viewpoints the release has no captions for: all-zero rows.
    pub missing_viewpoints: usize,
    /// Scans without a captions file: all their rows zero.
    pub missing_scans: Vec<String>,
    /// Mean share of a view's caption words that are in the vocabulary.
    pub word_coverage: f64,
    pub seconds: f64,
}

/// Writes caption bag-of-words features (1 where the view's caption line has the word)
/// of every viewpoint of `world`.
pub fn write_captions(
    world: &World,
    dir: &Path,
    vocab: Vec<String>,
    output: &Path,
    dtype: Dtype,
) -> Result<CaptionsReport, SemanticError> {
    let start = std::time::Instant::now();
    if !dir.is_dir() {
        return Err(file_err(
            dir,
            "not a folder of NavGPT `<scan>.json` caption files",
        ));
    }
    let dim = vocab.len();
    if dim == 0 {
        return Err(SemanticError::Other("the caption vocabulary is empty".into()));
    }
    let index: HashMap<&str, usize> = vocab.iter().enumerate().map(|(i, w)| (w.as_str(), i)).collect();
    let channels = Channels::single(
        "captions",
        dim,
        vocab.clone(),
        "NavGPT BLIP-2 captions: 1 where the view's caption line (its heading sector and elevation) has the word",
    );
    let mut writer = StoreWriter::create_with_channels(output, world.keys(), dim, dtype, Some(&channels))?;
    let mut report = CaptionsReport {
        output: output.display().to_string(),
        dim,
        ..Default::default()
    };
    let (mut covered, mut total) = (0usize, 0usize);
    let mut row = vec![0.0f32; VIEWS * dim];
    for scan in world.scans() {
        let path = captions_path(dir, scan.name());
        let captions = if path.exists() {
            read_captions(&path)?
        } else {
            report.missing_scans.push(scan.name().to_owned());
            HashMap::new()
        };
        for vp in scan.viewpoint_ids() {
            row.fill(0.0);
            report.viewpoints += 1;
            match captions.get(vp) {
                None => report.missing_viewpoints += 1,
                Some(c) => {
                    for view in 0..VIEWS {
                        let (sector, line) = caption_of_view(view);
                        for w in caption_words(&c[sector][line]) {
                            total += 1;
                            if let Some(&k) = index.get(w.as_str()) {
                                covered += 1;
                                row[view * dim + k] = 1.0;
                            }
                        }
                    }
                }
            }
            writer.push_row(&row)?;
        }
    }
    writer.finish()?;
    report.word_coverage = if total == 0 {
        0.0
    } else {
        covered as f64 / total as f64
    };
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

/// The concatenation of stores over the same viewpoints (rows in the first store's
/// order), each input one channel group (its own groups when it has metadata, else one
/// named by its file stem); groups named in `keep` are never dropped.
pub fn concat(
    inputs: &[PathBuf],
    output: &Path,
    keep: &[String],
    dtype: Dtype,
) -> Result<Channels, SemanticError> {
    if inputs.is_empty() {
        return Err(SemanticError::Other("no input stores to concatenate".into()));
    }
    let stores = inputs
        .iter()
        .map(|p| FeatureStore::open(p))
        .collect::<Result<Vec<_>, _>>()?;
    let mut groups = Vec::new();
    let mut at = 0;
    for (store, path) in stores.iter().zip(inputs) {
        let own = match store.channels() {
            Some(c) => c.groups.clone(),
            None => vec![ChannelGroup {
                name: path
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                start: 0,
                len: store.dim(),
                keep: false,
                names: Vec::new(),
                about: format!(
                    "from {}",
                    path.file_name().map(|s| s.to_string_lossy()).unwrap_or_default()
                ),
            }],
        };
        for mut g in own {
            g.start += at;
            groups.push(g);
        }
        at += store.dim();
    }
    for name in keep {
        let g = groups.iter_mut().find(|g| &g.name == name).ok_or_else(|| {
            SemanticError::Other(format!("--envdrop-keep {name}: no channel group of that name"))
        })?;
        g.keep = true;
    }
    let channels = Channels { groups };
    channels
        .validate(at)
        .map_err(|reason| file_err(output, format!("channel groups: {reason}")))?;
    let first = &stores[0];
    let rows: Vec<Vec<u32>> = stores[1..]
        .iter()
        .zip(&inputs[1..])
        .map(|(s, path)| {
            if s.len() != first.len() {
                return Err(file_err(
                    path,
                    format!(
                        "{} viewpoints, {} has {}",
                        s.len(),
                        inputs[0].display(),
                        first.len()
                    ),
                ));
            }
            first
                .keys()
                .iter()
                .map(|(scan, vp)| {
                    s.row_of(scan, vp)
                        .ok_or_else(|| file_err(path, format!("no row for scan {scan} viewpoint {vp}")))
                })
                .collect()
        })
        .collect::<Result<_, _>>()?;
    let mut writer =
        StoreWriter::create_with_channels(output, first.keys().to_vec(), at, dtype, Some(&channels))?;
    let mut row = vec![0.0f32; VIEWS * at];
    let mut part: Vec<Vec<f32>> = stores.iter().map(|s| vec![0.0f32; VIEWS * s.dim()]).collect();
    for r in 0..first.len() as u32 {
        first.read_row(r, &mut part[0]);
        for (i, s) in stores.iter().enumerate().skip(1) {
            s.read_row(rows[i - 1][r as usize], &mut part[i]);
        }
        for view in 0..VIEWS {
            let mut col = view * at;
            for (s, p) in stores.iter().zip(&part) {
                let d = s.dim();
                row[col..col + d].copy_from_slice(&p[view * d..(view + 1) * d]);
                col += d;
            }
        }
        writer.push_row(&row)?;
    }
    writer.finish()?;
    Ok(channels)
}

/// Which neighbours [`write_lookahead`] pools into a viewpoint's views.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reach {
    /// Its navigable candidates, each in the view the simulator reports it in.
    Navigable,
    /// Those and every viewpoint the graph marks visible from it within `radius` metres
    /// (horizontal distance), each in the view nearest its direction.
    Visible { radius: f64 },
}

/// The view whose centre is nearest to the direction (heading clockwise from +y,
/// elevation): heading and elevation are separable in the simulator's angular distance
/// √(Δheading² + Δelevation²), so each snaps to its own grid.
pub fn nearest_view(heading: f64, elevation: f64) -> crate::panorama::ViewIndex {
    use crate::panorama::{HEADINGS, STEP, ViewIndex};
    // The heading snaps as an episode's start view does.
    let step = ViewIndex::start(heading).heading_step();
    let level = ((elevation / STEP).round() as i64 + 1).clamp(0, 2) as usize;
    ViewIndex::new(level * HEADINGS + step).expect("level < 3, step < 12")
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct LookaheadReport {
    pub output: String,
    pub viewpoints: usize,
    pub dim: usize,
    pub reach: String,
    pub radius: Option<f64>,
    /// Neighbours pooled, over all viewpoints.
    pub neighbours: usize,
    /// Views (of all viewpoints) that hold at least one neighbour.
    pub views_with_neighbours: usize,
    pub seconds: f64,
}

/// Writes, for every view of every viewpoint p of `world`, what the neighbours of p in
/// that view's direction show: the channel-wise maximum, over those neighbours q, of q's
/// whole panorama in `input` (the maximum over its 36 views). With REVERIE's objects,
/// which list only objects within 3 m of a viewpoint, a view then also says which
/// classes lie around the places it leads to. The output's channel groups are the
/// input's, renamed `ahead-<group>` (names `ahead:<name>`), none of them kept.
pub fn write_lookahead(
    world: &World,
    input: &Path,
    output: &Path,
    reach: Reach,
    dtype: Dtype,
) -> Result<LookaheadReport, SemanticError> {
    let start = std::time::Instant::now();
    if let Reach::Visible { radius } = reach
        && !(radius.is_finite() && radius > 0.0)
    {
        return Err(SemanticError::Other(format!(
            "--radius {radius}: expected a positive number of metres"
        )));
    }
    let store = FeatureStore::open(input)?;
    let rows = store.rows_for(world)?;
    let dim = store.dim();
    let groups: Vec<ChannelGroup> = match store.channels() {
        Some(c) => c
            .groups
            .iter()
            .map(|g| ChannelGroup {
                name: format!("ahead-{}", g.name),
                start: g.start,
                len: g.len,
                keep: false,
                names: g.names.iter().map(|n| format!("ahead:{n}")).collect(),
                about: format!("around the neighbours in the view's direction: {}", g.about),
            })
            .collect(),
        None => vec![ChannelGroup {
            name: "ahead".into(),
            start: 0,
            len: dim,
            keep: false,
            names: Vec::new(),
            about: format!(
                "around the neighbours in the view's direction: {}",
                input.display()
            ),
        }],
    };
    let channels = Channels { groups };
    // Each viewpoint's whole panorama: the maximum over its views.
    let mut pooled = vec![0.0f32; rows.len() * dim];
    let mut row = vec![0.0f32; VIEWS * dim];
    for (g, &r) in rows.iter().enumerate() {
        store.read_row(r, &mut row);
        let out = &mut pooled[g * dim..(g + 1) * dim];
        out.fill(f32::NEG_INFINITY);
        for view in row.chunks_exact(dim) {
            for (o, &v) in out.iter_mut().zip(view) {
                *o = o.max(v);
            }
        }
    }
    let mut writer = StoreWriter::create_with_channels(output, world.keys(), dim, dtype, Some(&channels))?;
    let mut report = LookaheadReport {
        output: output.display().to_string(),
        dim,
        reach: match reach {
            Reach::Navigable => "navigable".into(),
            Reach::Visible { .. } => "visible".into(),
        },
        radius: match reach {
            Reach::Navigable => None,
            Reach::Visible { radius } => Some(radius),
        },
        ..Default::default()
    };
    let mut filled = [false; VIEWS];
    let mut neighbours: Vec<(u32, usize)> = Vec::new();
    for (s, scan) in world.scans().iter().enumerate() {
        for p in 0..scan.len() as u32 {
            report.viewpoints += 1;
            neighbours.clear();
            neighbours.extend(
                world
                    .candidates(s as u32, p)
                    .iter()
                    .map(|c| (c.to, c.view.index())),
            );
            if let Reach::Visible { radius } = reach {
                let at = scan.position(p);
                for &q in scan.visible(p) {
                    if neighbours.iter().any(|&(n, _)| n == q) {
                        continue;
                    }
                    let to = scan.position(q);
                    let (dx, dy, dz) = (to[0] - at[0], to[1] - at[1], to[2] - at[2]);
                    let horizontal = (dx * dx + dy * dy).sqrt();
                    if horizontal == 0.0 || horizontal > radius {
                        continue;
                    }
                    let view = nearest_view(crate::panorama::wrap_tau(dx.atan2(dy)), dz.atan2(horizontal));
                    neighbours.push((q, view.index()));
                }
            }
            row.fill(0.0);
            filled.fill(false);
            for &(q, view) in &neighbours {
                let g = world.global(s as u32, q) as usize;
                let out = &mut row[view * dim..(view + 1) * dim];
                for (o, &v) in out.iter_mut().zip(&pooled[g * dim..(g + 1) * dim]) {
                    *o = o.max(v);
                }
                filled[view] = true;
            }
            report.neighbours += neighbours.len();
            report.views_with_neighbours += filled.iter().filter(|&&f| f).count();
            writer.push_row(&row)?;
        }
    }
    writer.finish()?;
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}
