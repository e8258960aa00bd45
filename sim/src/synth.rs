//! The built-in synthetic world: procedurally generated buildings written in the same
//! formats as real R2R data (connectivity JSON, R2R JSON, feature stores), deterministic
//! by seed, with train / val_seen / val_unseen splits and an augmentation route set.
//!
//! A building has one or two floors, each a grid of rooms of distinct types joined by
//! doors (a spanning tree of doors plus a few more) and, between floors, a staircase.
//! Viewpoints stand on a grid inside each room (about 2.4 m apart), in every doorway and
//! on the stairs; edges join viewpoints of the same room closer than 3.3 m, doorways to
//! their two rooms and stairs to each other and their landings. Rooms hold objects of
//! classes that fit them.
//!
//! Features of a view are what is visible in that direction: the class embeddings of the
//! objects seen, weighted by a Gaussian of their angle to the view's centre and their
//! distance, the embedding of the room seen, floor or ceiling for the lower and upper
//! views, plus a per-building style (a shift and a gain, as lighting and palette shift a
//! real house's images) and noise. Class embeddings are fixed for all buildings, so what
//! is learnt about a sink transfers to unseen houses; the style does not. The semantic
//! variant has one channel per class, no style and no noise.
//!
//! Instructions come from the route itself through a grammar with several phrasings per
//! act: turns from heading changes, rooms entered, doors, stairs, objects passed and a
//! stop condition at the goal ("stop next to the sink").

use std::f64::consts::TAU;
use std::path::Path;

use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::dataset::{PathId, R2rPath};
use crate::features::{Dtype, StoreError, StoreWriter};
use crate::graph::{ConnectivityEntry, Scan};
use crate::panorama::{VIEWS, ViewIndex, wrap_pi, wrap_tau};
use crate::world::World;

/// Room types and the object classes that fit them.
const ROOM_TYPES: &[(&str, &[&str])] = &[
    (
        "bedroom",
        &["bed", "wardrobe", "nightstand", "dresser", "mirror", "lamp"],
    ),
    (
        "kitchen",
        &["sink", "stove", "fridge", "counter", "oven", "microwave"],
    ),
    ("hallway", &["painting", "coat rack", "bench", "clock"]),
    (
        "bathroom",
        &["toilet", "bathtub", "shower", "towel rack", "sink", "mirror"],
    ),
    (
        "living room",
        &[
            "sofa",
            "fireplace",
            "television",
            "armchair",
            "coffee table",
            "piano",
            "rug",
        ],
    ),
    (
        "dining room",
        &["dining table", "chairs", "chandelier", "cabinet", "vase"],
    ),
    (
        "office",
        &["desk", "bookshelf", "computer", "office chair", "printer"],
    ),
    (
        "laundry room",
        &["washing machine", "dryer", "ironing board", "basket"],
    ),
    (
        "family room",
        &["sofa", "television", "bookshelf", "pool table", "armchair"],
    ),
    ("closet", &["shelves", "shoe rack", "hanger"]),
    ("library", &["bookshelf", "reading chair", "globe", "ladder"]),
    ("nursery", &["crib", "toy box", "rocking chair", "mobile"]),
    ("garage", &["car", "workbench", "tool rack", "bicycle"]),
];
/// Objects that can stand in any room.
const ANYWHERE: &[&str] = &["plant", "window", "lamp", "painting", "statue"];
const FLOOR_HEIGHT: f64 = 3.0;
const CAMERA_HEIGHT: f64 = 1.5;
/// Seed of the class embeddings: the same in every world, so they transfer.
const EMBEDDING_SEED: u64 = 0x5eed_c1a5;

fn object_classes() -> Vec<&'static str> {
    let mut classes: Vec<&str> = ROOM_TYPES
        .iter()
        .flat_map(|(_, objs)| objs.iter().copied())
        .collect();
    classes.extend(ANYWHERE);
    classes.sort();
    classes.dedup();
    classes
}

/// Generation settings; the defaults make the built-in world.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SynthConfig {
    pub seed: u64,
    /// Training buildings (train, val_seen and aug routes are drawn from these).
    pub buildings: usize,
    /// Held-out buildings for val_unseen.
    pub unseen_buildings: usize,
    pub feature_dim: usize,
    pub train_routes_per_building: usize,
    pub val_seen_routes_per_building: usize,
    pub val_unseen_routes_per_building: usize,
    pub aug_routes_per_building: usize,
    /// Standard deviation of the per-value feature noise.
    pub noise: f32,
    /// Standard deviation of the per-building style shift.
    pub style: f32,
    /// How much each building's look of every class, room type, floor and ceiling departs
    /// from the shared one: its embedding is the shared vector plus this many times a
    /// building's own random vector of the same norm (0: every building looks alike).
    /// What is learnt about a sink then transfers to unseen houses only in part, as
    /// sinks of real houses look different: the overfitting environmental dropout is
    /// for. Left out of `synth/config.json` when 0, so the default world keeps its bytes.
    #[serde(skip_serializing_if = "is_zero")]
    pub object_style: f32,
}

fn is_zero(x: &f32) -> bool {
    *x == 0.0
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            seed: 0,
            buildings: 18,
            unseen_buildings: 6,
            feature_dim: 64,
            train_routes_per_building: 80,
            val_seen_routes_per_building: 8,
            val_unseen_routes_per_building: 30,
            aug_routes_per_building: 100,
            noise: 0.1,
            style: 0.5,
            object_style: 0.0,
        }
    }
}

/// A room of a building.
#[derive(Debug, Clone, Serialize)]
pub struct Room {
    pub kind: String,
    pub floor: usize,
    /// Axis-aligned bounds: [x0, y0, x1, y1].
    pub bounds: [f64; 4],
}

#[derive(Debug, Clone, Serialize)]
pub struct Object {
    pub class: String,
    pub room: usize,
    pub position: [f64; 3],
}

/// Where a viewpoint stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Place {
    Room(usize),
    /// A doorway between two rooms.
    Door(usize, usize),
    /// Stairs between two rooms (lower, upper); `step` counts from the bottom.
    Stairs {
        lower: usize,
        upper: usize,
        step: usize,
    },
}

/// One generated building with everything the formats do not carry.
#[derive(Debug, Clone, Serialize)]
pub struct Building {
    pub name: String,
    pub rooms: Vec<Room>,
    pub objects: Vec<Object>,
    pub viewpoints: Vec<String>,
    pub places: Vec<Place>,
    #[serde(skip)]
    pub entries: Vec<ConnectivityEntry>,
    /// Per-building style: a gain and a shift of the visual features.
    #[serde(skip)]
    pub style_gain: f32,
    #[serde(skip)]
    pub style_shift: Vec<f32>,
}

impl Building {
    pub fn place(&self, v: usize) -> Place {
        self.places[v]
    }
    fn position(&self, v: usize) -> [f64; 3] {
        let p = &self.entries[v].pose;
        [p[3], p[7], p[11]]
    }
    /// Rooms a viewpoint belongs to (two for doorways and stairs).
    fn rooms_of(&self, v: usize) -> Vec<usize> {
        match self.places[v] {
            Place::Room(r) => vec![r],
            Place::Door(a, b) => vec![a, b],
            Place::Stairs { lower, upper, .. } => vec![lower, upper],
        }
    }
    fn room_containing(&self, x: f64, y: f64, floor: usize) -> Option<usize> {
        self.rooms.iter().position(|r| {
            r.floor == floor && x >= r.bounds[0] && x <= r.bounds[2] && y >= r.bounds[1] && y <= r.bounds[3]
        })
    }
}

fn normal(rng: &mut ChaCha8Rng) -> f32 {
    let (u, v): (f32, f32) = (rng.random::<f32>().max(1e-7), rng.random());
    (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
}

fn viewpoint_id(rng: &mut ChaCha8Rng) -> String {
    format!("{:032x}", rng.random::<u128>())
}

/// Generates one building.
pub fn building(name: &str, seed: u64, style: f32, dim: usize) -> Building {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let floors = if rng.random_bool(0.4) { 2 } else { 1 };
    let (cols, rows) = (rng.random_range(2..=3usize), rng.random_range(2..=3usize));
    let widths: Vec<f64> = (0..cols).map(|_| rng.random_range(4.5..7.0)).collect();
    let depths: Vec<f64> = (0..rows).map(|_| rng.random_range(4.5..7.0)).collect();
    let x_edges: Vec<f64> = std::iter::once(0.0)
        .chain(widths.iter().scan(0.0, |s, w| {
            *s += w;
            Some(*s)
        }))
        .collect();
    let y_edges: Vec<f64> = std::iter::once(0.0)
        .chain(depths.iter().scan(0.0, |s, d| {
            *s += d;
            Some(*s)
        }))
        .collect();
    let stair_cell = rng.random_range(0..cols * rows);
    let mut rooms = Vec::new();
    for floor in 0..floors {
        let mut kinds: Vec<usize> = (0..ROOM_TYPES.len()).collect();
        kinds.shuffle(&mut rng);
        for cell in 0..cols * rows {
            let (c, r) = (cell % cols, cell / cols);
            let kind = if floors == 2 && cell == stair_cell {
                2
            } else {
                kinds[cell % kinds.len()]
            };
            rooms.push(Room {
                kind: ROOM_TYPES[kind].0.to_owned(),
                floor,
                bounds: [x_edges[c], y_edges[r], x_edges[c + 1], y_edges[r + 1]],
            });
        }
    }
    let cells = cols * rows;
    // Doors: a random spanning tree over each floor's grid, plus a few more.
    let mut doors: Vec<(usize, usize)> = Vec::new();
    for floor in 0..floors {
        let base = floor * cells;
        let mut pairs: Vec<(usize, usize)> = Vec::new();
        for cell in 0..cells {
            let (c, r) = (cell % cols, cell / cols);
            if c + 1 < cols {
                pairs.push((cell, cell + 1));
            }
            if r + 1 < rows {
                pairs.push((cell, cell + cols));
            }
        }
        pairs.shuffle(&mut rng);
        let mut group: Vec<usize> = (0..cells).collect();
        fn find(g: &mut [usize], x: usize) -> usize {
            let mut x = x;
            while g[x] != x {
                g[x] = g[g[x]];
                x = g[x];
            }
            x
        }
        for (a, b) in pairs {
            let (ga, gb) = (find(&mut group, a), find(&mut group, b));
            if ga != gb {
                group[ga] = gb;
                doors.push((base + a, base + b));
            } else if rng.random_bool(0.25) {
                doors.push((base + a, base + b));
            }
        }
    }
    let mut positions: Vec<[f64; 3]> = Vec::new();
    let mut places = Vec::new();
    // Room viewpoints on a jittered grid.
    for (index, room) in rooms.iter().enumerate() {
        let [x0, y0, x1, y1] = room.bounds;
        let nx = ((x1 - x0) / 2.4).round().max(1.0) as usize;
        let ny = ((y1 - y0) / 2.4).round().max(1.0) as usize;
        let z = room.floor as f64 * FLOOR_HEIGHT + CAMERA_HEIGHT;
        for i in 0..nx {
            for j in 0..ny {
                let x = x0 + (x1 - x0) * (i as f64 + 0.5) / nx as f64 + rng.random_range(-0.3..0.3);
                let y = y0 + (y1 - y0) * (j as f64 + 0.5) / ny as f64 + rng.random_range(-0.3..0.3);
                positions.push([x, y, z + rng.random_range(-0.02..0.02)]);
                places.push(Place::Room(index));
            }
        }
    }
    // Doorway viewpoints on the shared wall.
    for &(a, b) in &doors {
        let (ra, rb) = (&rooms[a].bounds, &rooms[b].bounds);
        let z = rooms[a].floor as f64 * FLOOR_HEIGHT + CAMERA_HEIGHT;
        let (x, y) = if (ra[2] - rb[0]).abs() < 1e-9 {
            (
                ra[2],
                (ra[1].max(rb[1]) + ra[3].min(rb[3])) / 2.0 + rng.random_range(-1.0..1.0),
            )
        } else {
            (
                (ra[0].max(rb[0]) + ra[2].min(rb[2])) / 2.0 + rng.random_range(-1.0..1.0),
                ra[3],
            )
        };
        positions.push([x, y, z]);
        places.push(Place::Door(a, b));
    }
    // Stairs: three steps along the stair room's west wall, from floor 0 to floor 1.
    if floors == 2 {
        let (lower, upper) = (stair_cell, cells + stair_cell);
        let b = rooms[lower].bounds;
        for step in 0..3 {
            let t = (step as f64 + 1.0) / 4.0;
            positions.push([
                b[0] + 0.8,
                b[1] + 0.8 + t * (b[3] - b[1] - 1.6),
                CAMERA_HEIGHT + t * FLOOR_HEIGHT,
            ]);
            places.push(Place::Stairs { lower, upper, step });
        }
    }
    let n = positions.len();
    let dist = |a: usize, b: usize| {
        let (p, q) = (positions[a], positions[b]);
        ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
    };
    let shares_room = |a: &Place, b: &Place| {
        let rooms_of = |p: &Place| match *p {
            Place::Room(r) => vec![r],
            Place::Door(x, y) => vec![x, y],
            Place::Stairs { .. } => vec![],
        };
        rooms_of(a).iter().any(|r| rooms_of(b).contains(r))
    };
    let mut unobstructed = vec![vec![false; n]; n];
    let link = |u: &mut Vec<Vec<bool>>, a: usize, b: usize| {
        u[a][b] = true;
        u[b][a] = true;
    };
    for a in 0..n {
        for b in a + 1..n {
            match (places[a], places[b]) {
                (Place::Room(x), Place::Room(y)) if x == y && dist(a, b) < 3.5 => {
                    link(&mut unobstructed, a, b)
                }
                (Place::Stairs { step: s, .. }, Place::Stairs { step: t, .. }) if s.abs_diff(t) == 1 => {
                    link(&mut unobstructed, a, b)
                }
                _ => {}
            }
        }
    }
    // Doorways and stair ends join the nearest viewpoints of the rooms they connect.
    for a in 0..n {
        let targets: Vec<usize> = match places[a] {
            Place::Door(x, y) => vec![x, y],
            Place::Stairs { lower, step: 0, .. } => vec![lower],
            Place::Stairs { upper, step: 2, .. } => vec![upper],
            _ => vec![],
        };
        for room in targets {
            let mut near: Vec<usize> = (0..n).filter(|&b| places[b] == Place::Room(room)).collect();
            near.sort_by(|&p, &q| dist(a, p).total_cmp(&dist(a, q)));
            for &b in near.iter().take(2) {
                if dist(a, b) < 4.5 || b == near[0] {
                    link(&mut unobstructed, a, b);
                }
            }
        }
    }
    let viewpoints: Vec<String> = (0..n).map(|_| viewpoint_id(&mut rng)).collect();
    // Visibility: same room, across a shared doorway, or along the stairs, within 10 m.
    let visible_between = |a: usize, b: usize| {
        if a == b || dist(a, b) > 10.0 {
            return false;
        }
        let rooms = |p: Place| match p {
            Place::Room(r) => vec![r],
            Place::Door(x, y) => vec![x, y],
            Place::Stairs { lower, upper, .. } => vec![lower, upper],
        };
        let (ra, rb) = (rooms(places[a]), rooms(places[b]));
        ra.iter().any(|r| rb.contains(r))
            || doors
                .iter()
                .any(|&(x, y)| (ra.contains(&x) && rb.contains(&y)) || (ra.contains(&y) && rb.contains(&x)))
            || shares_room(&places[a], &places[b])
    };
    let entries: Vec<ConnectivityEntry> = (0..n)
        .map(|a| {
            let mut pose = vec![0.0; 16];
            let yaw: f64 = rng.random_range(0.0..TAU);
            pose[0] = yaw.cos();
            pose[1] = -yaw.sin();
            pose[4] = yaw.sin();
            pose[5] = yaw.cos();
            pose[10] = 1.0;
            pose[15] = 1.0;
            pose[3] = (positions[a][0] * 1e4).round() / 1e4;
            pose[7] = (positions[a][1] * 1e4).round() / 1e4;
            pose[11] = (positions[a][2] * 1e4).round() / 1e4;
            ConnectivityEntry {
                image_id: viewpoints[a].clone(),
                pose,
                included: true,
                visible: (0..n).map(|b| visible_between(a, b)).collect(),
                unobstructed: unobstructed[a].clone(),
                height: Some(CAMERA_HEIGHT),
            }
        })
        .collect();
    // Objects: two to four per room, of classes that fit it, near the walls.
    let mut objects = Vec::new();
    for (index, room) in rooms.iter().enumerate() {
        let fitting = ROOM_TYPES
            .iter()
            .find(|(k, _)| *k == room.kind)
            .map(|(_, o)| *o)
            .unwrap_or(&[]);
        let count = rng.random_range(2..=4usize);
        let mut chosen: Vec<&str> = fitting
            .choose_multiple(&mut rng, count.min(fitting.len()))
            .copied()
            .collect();
        if rng.random_bool(0.5) {
            let extra = *ANYWHERE.choose(&mut rng).expect("non-empty");
            if !chosen.contains(&extra) {
                chosen.push(extra);
            }
        }
        let [x0, y0, x1, y1] = room.bounds;
        for class in chosen {
            let (x, y) = match rng.random_range(0..4) {
                0 => (x0 + 0.4, rng.random_range(y0 + 0.5..y1 - 0.5)),
                1 => (x1 - 0.4, rng.random_range(y0 + 0.5..y1 - 0.5)),
                2 => (rng.random_range(x0 + 0.5..x1 - 0.5), y0 + 0.4),
                _ => (rng.random_range(x0 + 0.5..x1 - 0.5), y1 - 0.4),
            };
            let z = room.floor as f64 * FLOOR_HEIGHT + rng.random_range(0.4..1.6);
            objects.push(Object {
                class: class.to_owned(),
                room: index,
                position: [x, y, z],
            });
        }
    }
    let style_gain = 1.0 + style * 0.4 * normal(&mut rng).clamp(-1.5, 1.5);
    let style_shift = (0..dim).map(|_| style * normal(&mut rng)).collect();
    Building {
        name: name.to_owned(),
        rooms,
        objects,
        viewpoints,
        places,
        entries,
        style_gain,
        style_shift,
    }
}

/// The fixed embedding tables: one vector per object class, per room type, and for floor
/// and ceiling.
#[derive(Debug, Clone)]
pub struct Embeddings {
    pub classes: Vec<&'static str>,
    pub rooms: Vec<&'static str>,
    dim: usize,
    table: Vec<f32>,
}

impl Embeddings {
    pub fn new(dim: usize) -> Embeddings {
        let classes = object_classes();
        let rooms: Vec<&str> = ROOM_TYPES.iter().map(|(k, _)| *k).collect();
        let count = classes.len() + rooms.len() + 2;
        let mut rng = ChaCha8Rng::seed_from_u64(EMBEDDING_SEED);
        let mut table = Vec::with_capacity(count * dim);
        for _ in 0..count {
            let v: Vec<f32> = (0..dim).map(|_| normal(&mut rng)).collect();
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
            table.extend(v.iter().map(|x| x / norm * 2.0));
        }
        Embeddings {
            classes,
            rooms,
            dim,
            table,
        }
    }
    /// This table as building `seed` sees it: each vector plus `amount` times a random
    /// vector of its norm drawn from `seed` (the table itself when `amount` is 0).
    pub fn styled(&self, seed: u64, amount: f32) -> Embeddings {
        let mut styled = self.clone();
        if amount == 0.0 {
            return styled;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for v in styled.table.chunks_mut(self.dim) {
            let offset: Vec<f32> = (0..self.dim).map(|_| normal(&mut rng)).collect();
            let scale = amount * 2.0 / offset.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
            v.iter_mut().zip(&offset).for_each(|(x, o)| *x += scale * o);
        }
        styled
    }
    /// Channels of the semantic variant: object classes, room types, floor, ceiling.
    pub fn channels(&self) -> usize {
        self.classes.len() + self.rooms.len() + 2
    }
    pub fn class_channel(&self, class: &str) -> usize {
        self.classes
            .iter()
            .position(|c| *c == class)
            .expect("known class")
    }
    pub fn room_channel(&self, kind: &str) -> usize {
        self.classes.len() + self.rooms.iter().position(|r| *r == kind).expect("known room")
    }
    /// The vector of a channel (classes, then room types, floor, ceiling).
    pub fn vector(&self, channel: usize) -> &[f32] {
        &self.table[channel * self.dim..(channel + 1) * self.dim]
    }
}

/// Adds Σ_c weights[c] · embedding(c) to `out` (the dense feature before style and noise).
pub fn embed(emb: &Embeddings, weights: &[f32], out: &mut [f32]) {
    for (c, &w) in weights.iter().enumerate().filter(|(_, w)| **w != 0.0) {
        for (o, e) in out.iter_mut().zip(emb.vector(c)) {
            *o += w * e;
        }
    }
}

/// What one view of one viewpoint sees, as weights over the semantic channels.
pub fn view_semantics(b: &Building, emb: &Embeddings, v: usize, view: ViewIndex, out: &mut [f32]) {
    out.iter_mut().for_each(|x| *x = 0.0);
    let p = b.position(v);
    let rooms = b.rooms_of(v);
    let floor = ((p[2] - CAMERA_HEIGHT) / FLOOR_HEIGHT).round().max(0.0) as usize;
    const SIGMA: f64 = 0.35;
    for o in &b.objects {
        // Objects of this viewpoint's rooms, or of rooms next door within 8 m.
        let (dx, dy, dz) = (o.position[0] - p[0], o.position[1] - p[1], o.position[2] - p[2]);
        let horizontal = dx.hypot(dy);
        let same = rooms.contains(&o.room);
        if !same && (horizontal > 8.0 || b.rooms[o.room].floor != floor) {
            continue;
        }
        let heading = dx.atan2(dy);
        let elevation = dz.atan2(horizontal.max(1e-6));
        let dh = wrap_pi(heading - view.heading());
        let de = elevation - view.elevation();
        let mut w = (-(dh * dh + de * de) / (2.0 * SIGMA * SIGMA)).exp() / (1.0 + 0.3 * horizontal);
        if !same {
            w *= 0.3; // seen through a doorway
        }
        out[emb.class_channel(&o.class)] += w as f32;
    }
    // The room seen 2 m ahead in this direction (the own room where a wall is in the way).
    let (x, y) = (
        p[0] + 2.0 * view.heading().sin(),
        p[1] + 2.0 * view.heading().cos(),
    );
    let ahead = b.room_containing(x, y, floor).unwrap_or(rooms[0]);
    out[emb.room_channel(&b.rooms[ahead].kind)] += 0.6;
    match view.level() {
        0 => out[emb.channels() - 2] += 0.5,
        2 => out[emb.channels() - 1] += 0.5,
        _ => {}
    }
}

/// The generated world: buildings and splits, writable as a dataset folder.
#[derive(Debug, Clone)]
pub struct SynthWorld {
    pub config: SynthConfig,
    pub train_buildings: Vec<Building>,
    pub unseen_buildings: Vec<Building>,
    /// (split name, routes), in the order written.
    pub splits: Vec<(String, Vec<R2rPath>)>,
}

impl SynthWorld {
    pub fn buildings(&self) -> impl Iterator<Item = &Building> {
        self.train_buildings.iter().chain(&self.unseen_buildings)
    }
    pub fn building(&self, name: &str) -> Option<&Building> {
        self.buildings().find(|b| b.name == name)
    }
    /// The graphs, in memory, without touching the disk.
    pub fn world(&self) -> World {
        World::from_scans(
            self.buildings()
                .map(|b| {
                    Scan::from_entries(&b.name, &b.entries, Path::new("<synthetic>"))
                        .expect("generated graphs are valid")
                })
                .collect(),
        )
    }
    pub fn split(&self, name: &str) -> Option<&[R2rPath]> {
        self.splits
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, r)| r.as_slice())
    }

    /// Writes the dataset folder: connectivity/, R2R_<split>.json, features/default.r2rf
    /// (dense), features/semantic.r2rf, and synth/ (rooms and objects per building, the
    /// generation settings).
    pub fn write(&self, dir: &Path) -> Result<(), SynthError> {
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| SynthError::Io { path, source }
        };
        for sub in ["connectivity", "features", "synth"] {
            std::fs::create_dir_all(dir.join(sub)).map_err(io(&dir.join(sub)))?;
        }
        for b in self.buildings() {
            let path = crate::world::connectivity_path(dir, &b.name);
            std::fs::write(&path, serde_json::to_string(&b.entries).expect("serialisable"))
                .map_err(io(&path))?;
            let path = dir.join("synth").join(format!("{}.json", b.name));
            std::fs::write(&path, serde_json::to_string_pretty(b).expect("serialisable"))
                .map_err(io(&path))?;
        }
        for (name, routes) in &self.splits {
            let path = crate::world::split_path(dir, name);
            std::fs::write(&path, serde_json::to_string_pretty(routes).expect("serialisable"))
                .map_err(io(&path))?;
        }
        let path = dir.join("synth").join("config.json");
        std::fs::write(
            &path,
            serde_json::to_string_pretty(&self.config).expect("serialisable"),
        )
        .map_err(io(&path))?;
        self.write_features(&dir.join("features/default.r2rf"), false)?;
        self.write_features(&dir.join("features/semantic.r2rf"), true)?;
        Ok(())
    }

    /// Writes the dense (or the semantic) feature store of every viewpoint.
    pub fn write_features(&self, path: &Path, semantic: bool) -> Result<(), SynthError> {
        let dim = self.config.feature_dim;
        let emb = Embeddings::new(dim);
        let channels = emb.channels();
        let width = if semantic { channels } else { dim };
        let keys: Vec<(String, String)> = self
            .buildings()
            .flat_map(|b| b.viewpoints.iter().map(|v| (b.name.clone(), v.clone())))
            .collect();
        let mut writer = StoreWriter::create(path, keys, width, Dtype::F32)?;
        let mut row = vec![0.0f32; VIEWS * width];
        let mut sem = vec![0.0f32; channels];
        for (bi, b) in self.buildings().enumerate() {
            let looks = emb.styled(
                self.config.seed ^ ((bi as u64) << 32) ^ 0x0b1e,
                self.config.object_style,
            );
            for v in 0..b.viewpoints.len() {
                let mut rng =
                    ChaCha8Rng::seed_from_u64(self.config.seed ^ ((bi as u64) << 32) ^ v as u64 ^ 0xfea7);
                for view in ViewIndex::all() {
                    view_semantics(b, &emb, v, view, &mut sem);
                    let out = &mut row[view.index() * width..(view.index() + 1) * width];
                    if semantic {
                        out.copy_from_slice(&sem);
                        continue;
                    }
                    out.iter_mut().for_each(|x| *x = 0.0);
                    embed(&looks, &sem, out);
                    for (o, s) in out.iter_mut().zip(&b.style_shift) {
                        *o = *o * b.style_gain + s + self.config.noise * normal(&mut rng);
                    }
                }
                writer.push_row(&row)?;
            }
        }
        Ok(writer.finish()?)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("invalid settings: {0}")]
    Config(String),
}

/// Generates the whole world for `config`.
pub fn generate(config: &SynthConfig) -> Result<SynthWorld, SynthError> {
    if config.buildings == 0 {
        return Err(SynthError::Config(
            "at least one training building is needed".into(),
        ));
    }
    if config.feature_dim < 8 {
        return Err(SynthError::Config(format!(
            "feature_dim {} is below 8",
            config.feature_dim
        )));
    }
    let mut master = ChaCha8Rng::seed_from_u64(config.seed);
    let mut make = |prefix: &str, count: usize| -> Vec<Building> {
        (0..count)
            .map(|i| {
                let seed = master.random::<u64>();
                building(&format!("{prefix}{i:03}"), seed, config.style, config.feature_dim)
            })
            .collect()
    };
    let train_buildings = make("synth", config.buildings);
    let unseen_buildings = make("unseen", config.unseen_buildings);
    let mut synth = SynthWorld {
        config: config.clone(),
        train_buildings,
        unseen_buildings,
        splits: Vec::new(),
    };
    let world = synth.world();
    let mut next_id = 1i64;
    let mut train = Vec::new();
    let mut val_seen = Vec::new();
    let mut aug = Vec::new();
    let mut val_unseen = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x1a57);
    for b in synth.buildings() {
        let scan_index = world.scan_index(&b.name).expect("generated");
        let seen = synth.train_buildings.iter().any(|t| t.name == b.name);
        let filter = crate::routes::RouteFilter {
            per_scan: None,
            seed: config.seed,
            first_path_id: 0,
            ..Default::default()
        };
        let routes = crate::routes::sample_routes(&world, &[scan_index], &filter);
        let scan = world.scan(scan_index);
        let mut routes = routes.into_iter();
        let mut take = |k: usize, out: &mut Vec<R2rPath>, instructed: bool, rng: &mut ChaCha8Rng| {
            for mut r in routes.by_ref().take(k) {
                r.path_id = PathId::Int(next_id);
                next_id += 1;
                if instructed {
                    let path: Vec<u32> = r
                        .path
                        .iter()
                        .map(|v| scan.index_of(v).expect("sampled"))
                        .collect();
                    r.instructions = instructions(b, scan, &path, r.heading, rng);
                }
                out.push(r);
            }
        };
        if seen {
            take(config.train_routes_per_building, &mut train, true, &mut rng);
            take(config.val_seen_routes_per_building, &mut val_seen, true, &mut rng);
            take(config.aug_routes_per_building, &mut aug, false, &mut rng);
        } else {
            take(
                config.val_unseen_routes_per_building,
                &mut val_unseen,
                true,
                &mut rng,
            );
        }
    }
    synth.splits = vec![
        ("train".to_owned(), train),
        ("val_seen".to_owned(), val_seen),
        ("val_unseen".to_owned(), val_unseen),
        ("aug".to_owned(), aug),
    ];
    Ok(synth)
}

/// Generates and writes the world into `dir`.
pub fn write_world(config: &SynthConfig, dir: &Path) -> Result<SynthWorld, SynthError> {
    let synth = generate(config)?;
    synth.write(dir)?;
    Ok(synth)
}

// ---------------------------------------------------------------------------------------
// Instructions.

/// The turn the agent makes before a move, from the heading change.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Turn {
    Straight,
    SlightLeft,
    SlightRight,
    Left,
    Right,
    Around,
}

impl Turn {
    pub fn of(change: f64) -> Turn {
        let d = change.to_degrees();
        match d {
            d if d.abs() < 35.0 => Turn::Straight,
            d if d.abs() > 135.0 => Turn::Around,
            d if d >= 70.0 => Turn::Right,
            d if d >= 35.0 => Turn::SlightRight,
            d if d <= -70.0 => Turn::Left,
            _ => Turn::SlightLeft,
        }
    }
}

/// The heading changes of a route as the agent perceives them: each move's direction
/// relative to the heading the agent faces before it, which is the start heading snapped
/// as the simulator snaps it, and after a move the heading of the view that move was
/// taken from (the nearest 30° step).
pub fn route_heading_changes(scan: &Scan, path: &[u32], heading: f64) -> Vec<f64> {
    let mut facing = ViewIndex::start(heading).heading();
    path.windows(2)
        .map(|w| {
            let (p, q) = (scan.position(w[0]), scan.position(w[1]));
            let towards = wrap_tau((q[0] - p[0]).atan2(q[1] - p[1]));
            let change = wrap_pi(towards - facing);
            facing = ViewIndex::start(towards).heading();
            change
        })
        .collect()
}

/// The turns of a route (see [`route_heading_changes`]).
pub fn route_turns(scan: &Scan, path: &[u32], heading: f64) -> Vec<Turn> {
    route_heading_changes(scan, path, heading)
        .into_iter()
        .map(Turn::of)
        .collect()
}

fn pick<'a>(rng: &mut ChaCha8Rng, options: &[&'a str]) -> &'a str {
    options.choose(rng).expect("non-empty")
}

fn turn_phrase(rng: &mut ChaCha8Rng, turn: Turn) -> Option<String> {
    let s = match turn {
        Turn::Straight => return None,
        Turn::SlightLeft => pick(
            rng,
            &[
                "bear left",
                "veer slightly left",
                "go slightly left",
                "angle left",
            ],
        ),
        Turn::SlightRight => pick(
            rng,
            &[
                "bear right",
                "veer slightly right",
                "go slightly right",
                "angle right",
            ],
        ),
        Turn::Left => pick(
            rng,
            &[
                "turn left",
                "make a left",
                "take a left",
                "go left",
                "hang a left",
            ],
        ),
        Turn::Right => pick(
            rng,
            &[
                "turn right",
                "make a right",
                "take a right",
                "go right",
                "hang a right",
            ],
        ),
        Turn::Around => pick(rng, &["turn around", "turn back", "do a u-turn", "spin around"]),
    };
    Some(s.to_owned())
}

/// The object of `room` nearest to viewpoint `v`, if within `radius` metres.
fn nearest_object<'a>(b: &'a Building, scan: &Scan, v: u32, room: usize, radius: f64) -> Option<&'a Object> {
    let p = scan.position(v);
    b.objects
        .iter()
        .filter(|o| o.room == room)
        .map(|o| (o, (o.position[0] - p[0]).hypot(o.position[1] - p[1])))
        .filter(|(_, d)| *d <= radius)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(o, _)| o)
}

/// The object an instruction for this route stops at: the nearest object of the goal's
/// room between 0.8 and 3.5 m away (close enough to stop by, far enough to be seen).
pub fn stop_landmark<'a>(b: &'a Building, scan: &Scan, path: &[u32]) -> Option<&'a Object> {
    let goal = *path.last()?;
    let room = match b.place(goal as usize) {
        Place::Room(r) => r,
        _ => return None,
    };
    let p = scan.position(goal);
    b.objects
        .iter()
        .filter(|o| o.room == room)
        .map(|o| (o, (o.position[0] - p[0]).hypot(o.position[1] - p[1])))
        .filter(|(_, d)| (0.8..=3.5).contains(d))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(o, _)| o)
}

/// Three instructions for one route, at least two of them different.
pub fn instructions(
    b: &Building,
    scan: &Scan,
    path: &[u32],
    heading: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<String> {
    let mut out: Vec<String> = Vec::with_capacity(3);
    for k in 0..3 {
        let mut text = instruction(b, scan, path, heading, rng, k);
        let mut tries = 0;
        while k == 2 && out[0] == out[1] && out[1] == text && tries < 8 {
            text = instruction(b, scan, path, heading, rng, k + tries);
            tries += 1;
        }
        out.push(text);
    }
    out
}

fn room_name(b: &Building, r: usize) -> &str {
    &b.rooms[r].kind
}

/// One act of a route as an instruction describes it.
#[derive(Debug, Clone, PartialEq)]
enum Act {
    /// Moves inside one room; `landmark` is an object passed near the last of them.
    Walk {
        room: usize,
        moves: usize,
        landmark: Option<String>,
    },
    /// Through a doorway into `room`.
    Enter {
        room: usize,
    },
    Stairs {
        up: bool,
    },
}

fn acts(b: &Building, scan: &Scan, path: &[u32]) -> Vec<(Turn, Act)> {
    let turns = route_turns(scan, path, 0.0);
    let mut out: Vec<(Turn, Act)> = Vec::new();
    let mut i = 0;
    let steps = path.len() - 1;
    while i < steps {
        let (from, to) = (path[i] as usize, path[i + 1] as usize);
        let act = match (b.place(from), b.place(to)) {
            (_, Place::Stairs { .. }) | (Place::Stairs { .. }, _) => {
                let up = scan.position(to as u32)[2] > scan.position(from as u32)[2];
                while i + 1 < steps && matches!(b.place(path[i + 1] as usize), Place::Stairs { .. }) {
                    i += 1;
                }
                Act::Stairs { up }
            }
            (_, Place::Door(x, y)) => {
                let next = if b.rooms_of(from).contains(&x) { y } else { x };
                if i + 1 < steps && b.place(path[i + 1] as usize) == Place::Room(next) {
                    i += 1;
                }
                Act::Enter { room: next }
            }
            (_, Place::Room(r)) => {
                let landmark = nearest_object(b, scan, to as u32, r, 2.0).map(|o| o.class.clone());
                Act::Walk {
                    room: r,
                    moves: 1,
                    landmark,
                }
            }
        };
        // Straight moves on through the same room read as one.
        let turn = if i < turns.len() { turns[i] } else { Turn::Straight };
        if let (
            Some((
                _,
                Act::Walk {
                    room,
                    moves,
                    landmark,
                },
            )),
            Act::Walk {
                room: r, landmark: l, ..
            },
        ) = (out.last_mut(), &act)
            && *room == *r
            && turn == Turn::Straight
        {
            *moves += 1;
            if l.is_some() {
                *landmark = l.clone();
            }
        } else {
            out.push((turn, act));
        }
        i += 1;
    }
    out
}

fn instruction(
    b: &Building,
    scan: &Scan,
    path: &[u32],
    heading: f64,
    rng: &mut ChaCha8Rng,
    style: usize,
) -> String {
    let turns = route_turns(scan, path, heading);
    let mut acts = acts(b, scan, path);
    // The first act's turn is relative to the start heading, not to a previous move.
    if let (Some(first), Some(&t)) = (acts.first_mut(), turns.first()) {
        first.0 = t;
    }
    let mut clauses: Vec<String> = Vec::new();
    let start_room = b.rooms_of(path[0] as usize)[0];
    if rng.random_bool(0.2) {
        clauses.push(match rng.random_range(0..4) {
            0 => format!("you are in the {}", room_name(b, start_room)),
            1 => format!("exit the {}", room_name(b, start_room)),
            2 => format!("leave the {}", room_name(b, start_room)),
            _ => format!("begin in the {}", room_name(b, start_room)),
        });
    }
    let stop_object = stop_landmark(b, scan, path).map(|o| o.class.clone());
    let count = acts.len();
    for (index, (turn, act)) in acts.iter_mut().enumerate() {
        let last = index + 1 == count;
        if let Act::Walk { landmark, .. } = act
            && last
            && *landmark == stop_object
        {
            *landmark = None;
        }
        let slight = matches!(turn, Turn::SlightLeft | Turn::SlightRight);
        let turn_text = if !slight || rng.random_bool(0.95) {
            turn_phrase(rng, *turn)
        } else {
            None
        };
        if let Act::Walk { landmark: None, .. } = act {
            // People rarely spell out a plain walk: a turn alone says it, and a straight
            // stretch before another act is often left out.
            match &turn_text {
                Some(t) if rng.random_bool(0.3) => {
                    clauses.push(t.clone());
                    continue;
                }
                None if !last && rng.random_bool(0.1) => continue,
                _ => {}
            }
        }
        let mut clause = String::new();
        if let Some(t) = turn_text {
            clause.push_str(&t);
            clause.push_str(pick(rng, &[" and ", " , ", " then "]));
        }
        let text = match act {
            Act::Stairs { up: true } => pick(
                rng,
                &[
                    "go up the stairs",
                    "climb the stairs",
                    "walk up the staircase",
                    "head upstairs",
                    "take the stairs up",
                ],
            )
            .to_owned(),
            Act::Stairs { up: false } => pick(
                rng,
                &[
                    "go down the stairs",
                    "walk down the staircase",
                    "descend the stairs",
                    "head downstairs",
                    "take the stairs down",
                ],
            )
            .to_owned(),
            Act::Enter { room } => {
                let r = room_name(b, *room);
                match rng.random_range(0..5) {
                    0 => format!("go through the door into the {r}"),
                    1 => format!("walk into the {r}"),
                    2 => format!("enter the {r}"),
                    3 => format!("pass through the doorway to the {r}"),
                    _ => format!("step into the {r}"),
                }
            }
            Act::Walk {
                room,
                moves,
                landmark,
            } => {
                let r = room_name(b, *room);
                let distance = match moves {
                    1 => pick(rng, &["a few steps", "a little", "a bit"]),
                    2 => pick(rng, &["a few steps", "two steps", "some distance"]),
                    _ => pick(rng, &["all the way", "several steps", "a long way"]),
                };
                match (landmark, rng.random_range(0..6)) {
                    (Some(o), 0) => format!("walk past the {o}"),
                    (Some(o), 1) => format!("head towards the {o}"),
                    (Some(o), 2) => format!("go {distance} towards the {o}"),
                    (_, 3) => format!("walk across the {r}"),
                    (_, 4) => format!("go {distance} forward"),
                    _ => pick(
                        rng,
                        &[
                            "walk forward",
                            "go straight",
                            "continue ahead",
                            "keep walking",
                            "move forward",
                            "proceed straight",
                        ],
                    )
                    .to_owned(),
                }
            }
        };
        clause.push_str(&text);
        clauses.push(clause);
    }
    let goal = *path.last().expect("non-empty") as usize;
    let stop = match (b.place(goal), stop_landmark(b, scan, path)) {
        (Place::Stairs { step: 0, .. }, _) => pick(
            rng,
            &[
                "wait at the bottom of the stairs",
                "stop at the foot of the stairs",
                "halt below the stairs",
            ],
        )
        .to_owned(),
        (Place::Stairs { .. }, _) => pick(
            rng,
            &[
                "stop at the top of the stairs",
                "wait on the stairs",
                "halt on the landing",
            ],
        )
        .to_owned(),
        (Place::Door(x, y), _) => {
            let (x, y) = (room_name(b, x), room_name(b, y));
            match rng.random_range(0..3) {
                0 => format!("stop in the doorway between the {x} and the {y}"),
                1 => format!("wait in the doorway of the {y}"),
                _ => format!("halt at the door of the {x}"),
            }
        }
        (Place::Room(_), Some(o)) => {
            let o = &o.class;
            match rng.random_range(0..6) {
                0 => format!("stop next to the {o}"),
                1 => format!("wait by the {o}"),
                2 => format!("stop in front of the {o}"),
                3 => format!("stand near the {o} and stop"),
                4 => format!("come to a stop beside the {o}"),
                _ => format!("your goal is the {o}"),
            }
        }
        (Place::Room(r), None) => {
            let r = room_name(b, r);
            match rng.random_range(0..3) {
                0 => format!("stop in the middle of the {r}"),
                1 => format!("wait inside the {r}"),
                _ => format!("stop once you are in the {r}"),
            }
        }
    };
    clauses.push(stop);
    // Clauses grouped into sentences of one to three, joined in the instruction's style.
    let mut sentences: Vec<String> = Vec::new();
    let mut k = 0;
    while k < clauses.len() {
        let len = 1 + (style + k + rng.random_range(0..2)) % 3;
        let group = &clauses[k..(k + len).min(clauses.len())];
        let mut sentence = String::new();
        for (j, c) in group.iter().enumerate() {
            if j > 0 {
                sentence.push_str(pick(rng, &[" , then ", " and ", " , ", " and then "]));
            }
            sentence.push_str(c);
        }
        sentences.push(sentence);
        k += len;
    }
    let text = sentences
        .iter()
        .map(|s| capitalise(s))
        .collect::<Vec<_>>()
        .join(" . ");
    let mut text = format!("{text} .");
    for (from, to) in [(" , ", ", "), (" . ", ". "), (" .", ".")] {
        text = text.replace(from, to);
    }
    text
}

fn capitalise(s: &str) -> String {
    let mut chars = s.chars();
    chars
        .next()
        .map(|c| c.to_uppercase().collect::<String>() + chars.as_str())
        .unwrap_or_default()
}

/// The coarse direction words an agent without vision could follow: straight (< 45°),
/// left or right (45°–135°), around.
fn coarse_turn(change: f64) -> i8 {
    let d = change.to_degrees();
    if d.abs() < 45.0 {
        0
    } else if d.abs() > 135.0 {
        2
    } else if d > 0.0 {
        1
    } else {
        -1
    }
}

/// Fraction of episodes whose goal is the only viewpoint reachable from the start by a
/// walk of the same number of moves with the same sequence of coarse turns (straight,
/// left, right, around): how often directions alone identify the goal (lower means the
/// instructions need vision too).
pub fn turn_only_uniqueness(world: &World, routes: &[(u32, Vec<u32>, f64)]) -> f64 {
    let mut unique = 0usize;
    for (scan_index, path, heading) in routes {
        let scan = world.scan(*scan_index);
        let turns: Vec<i8> = route_heading_changes(scan, path, *heading)
            .into_iter()
            .map(coarse_turn)
            .collect();
        // Frontier of (viewpoint, facing) after each move.
        let mut frontier: Vec<(u32, f64)> = vec![(path[0], ViewIndex::start(*heading).heading())];
        for &t in &turns {
            let mut next = Vec::new();
            for &(v, facing) in &frontier {
                let p = scan.position(v);
                for &u in scan.navigable(v) {
                    let q = scan.position(u);
                    let towards = wrap_tau((q[0] - p[0]).atan2(q[1] - p[1]));
                    if coarse_turn(wrap_pi(towards - facing)) == t {
                        next.push((u, ViewIndex::start(towards).heading()));
                    }
                }
            }
            next.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
            next.dedup_by(|a, b| a.0 == b.0 && (a.1 - b.1).abs() < 1e-9);
            frontier = next;
        }
        let mut ends: Vec<u32> = frontier.iter().map(|f| f.0).collect();
        ends.sort();
        ends.dedup();
        if ends.len() == 1 {
            unique += 1;
        }
    }
    unique as f64 / routes.len().max(1) as f64
}
