//! The 36 discretized views of a panorama (DESIGN.md "Panorama"): view = 12·level +
//! heading step, level 0/1/2 at elevation −30°/0°/+30°, heading steps of 30° clockwise
//! from +y. Orientation features (sin θ, cos θ, sin φ, cos φ) repeated to any size 4·k.

use std::f64::consts::{PI, TAU};

pub const VIEWS: usize = 36;
pub const HEADINGS: usize = 12;
pub const STEP: f64 = PI / 6.0;

/// One of the 36 discretized views.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ViewIndex(pub u8);

impl ViewIndex {
    pub fn new(index: usize) -> Option<ViewIndex> {
        (index < VIEWS).then_some(ViewIndex(index as u8))
    }
    pub fn index(self) -> usize {
        self.0 as usize
    }
    pub fn heading_step(self) -> usize {
        self.index() % HEADINGS
    }
    pub fn level(self) -> usize {
        self.index() / HEADINGS
    }
    /// Absolute camera heading in [0, 2π).
    pub fn heading(self) -> f64 {
        self.heading_step() as f64 * STEP
    }
    /// Absolute camera elevation: −π/6, 0 or π/6.
    pub fn elevation(self) -> f64 {
        (self.level() as f64 - 1.0) * STEP
    }
    /// The view an episode starts in: elevation 0, the heading snapped to the nearest
    /// 30° as the simulator snaps it.
    pub fn start(heading: f64) -> ViewIndex {
        let step = (heading / STEP).round() as i64;
        ViewIndex((HEADINGS as i64 + step.rem_euclid(HEADINGS as i64)) as u8)
    }
    pub fn all() -> impl Iterator<Item = ViewIndex> {
        (0..VIEWS as u8).map(ViewIndex)
    }
}

/// Wraps an angle to (−π, π].
#[inline]
pub fn wrap_pi(angle: f64) -> f64 {
    let a = angle.rem_euclid(TAU);
    if a > PI { a - TAU } else { a }
}

/// Wraps an angle to [0, 2π).
#[inline]
pub fn wrap_tau(angle: f64) -> f64 {
    let a = angle.rem_euclid(TAU);
    if a >= TAU { 0.0 } else { a }
}

/// Writes (sin θ, cos θ, sin φ, cos φ) repeated over `out` (whose length must be a
/// multiple of 4): θ the heading relative to the agent, φ the absolute elevation.
#[inline]
pub fn orientation_feature(rel_heading: f64, elevation: f64, out: &mut [f32]) {
    debug_assert!(out.len() % 4 == 0, "orientation size must be a multiple of 4");
    let quad = [
        rel_heading.sin() as f32,
        rel_heading.cos() as f32,
        elevation.sin() as f32,
        elevation.cos() as f32,
    ];
    for chunk in out.chunks_exact_mut(4) {
        chunk.copy_from_slice(&quad);
    }
}

/// Orientation features of all 36 views relative to the agent's current view: a table
/// `[36 current views][36 views][4]` so per-step assembly is a copy, not trigonometry.
#[derive(Debug, Clone)]
pub struct ViewOrientationTable {
    quads: Vec<[f32; 4]>,
}

impl Default for ViewOrientationTable {
    fn default() -> Self {
        let mut quads = Vec::with_capacity(VIEWS * VIEWS);
        for current in ViewIndex::all() {
            for view in ViewIndex::all() {
                let mut q = [0.0f32; 4];
                orientation_feature(view.heading() - current.heading(), view.elevation(), &mut q);
                quads.push(q);
            }
        }
        ViewOrientationTable { quads }
    }
}

impl ViewOrientationTable {
    #[inline]
    pub fn quad(&self, current: ViewIndex, view: ViewIndex) -> [f32; 4] {
        self.quads[current.index() * VIEWS + view.index()]
    }
}
