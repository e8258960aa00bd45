//! Navigable candidates exactly as the Matterport3D simulator reports them, merged over
//! the 36 views the way the paper's code merges them (DESIGN.md "Candidates").
//!
//! Per view, the simulator keeps an unobstructed neighbour when the angle between the
//! camera's horizontal direction (sin θ, cos θ) and the horizontal direction to the
//! neighbour is at most half the horizontal field of view, vfov·(640/480)/2 = 40°, and
//! sorts the kept ones by sqrt(rel_heading² + rel_elevation²). The merge scans views
//! 0 → 35, appends a neighbour at its first appearance and, when a later view sees it
//! closer to its centre, moves it to that view without changing its place in the order.

use crate::graph::Scan;
use crate::panorama::{ViewIndex, wrap_pi, wrap_tau};

/// Half the horizontal field of view of the R2R camera: vfov 60°, 640×480.
pub const HALF_HFOV: f64 = 60.0 * (640.0 / 480.0) / 2.0 * std::f64::consts::PI / 180.0;

/// A neighbour the agent can move to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// The neighbour's viewpoint index in its scan.
    pub to: u32,
    /// The view it is seen from (smallest angular distance to the view's centre).
    pub view: ViewIndex,
    /// Absolute heading in [0, 2π), clockwise from +y.
    pub heading: f64,
    /// Absolute elevation in radians.
    pub elevation: f64,
    /// Euclidean distance in metres.
    pub distance: f64,
}

impl Candidate {
    /// Heading relative to the agent's current view, in (−π, π].
    #[inline]
    pub fn rel_heading(&self, current: ViewIndex) -> f64 {
        wrap_pi(self.heading - current.heading())
    }
}

/// One neighbour as one camera sees it.
#[derive(Debug, Clone, Copy)]
struct Sighting {
    to: u32,
    rel_heading: f64,
    rel_elevation: f64,
    heading: f64,
    elevation: f64,
    distance: f64,
}

impl Sighting {
    fn angular_distance(&self) -> f64 {
        (self.rel_heading * self.rel_heading + self.rel_elevation * self.rel_elevation).sqrt()
    }
}

/// What the camera at `view` of `from` reports as navigable, in the simulator's order.
fn sightings(scan: &Scan, from: u32, view: ViewIndex, out: &mut Vec<Sighting>) {
    out.clear();
    let cos_half_hfov = HALF_HFOV.cos();
    let camera_heading = view.heading();
    let (dir_x, dir_y) = (camera_heading.sin(), camera_heading.cos());
    let p = scan.position(from);
    for &to in scan.navigable(from) {
        let q = scan.position(to);
        let (dx, dy, dz) = (q[0] - p[0], q[1] - p[1], q[2] - p[2]);
        let horizontal = (dx * dx + dy * dy).sqrt();
        if horizontal == 0.0 {
            // Straight above or below: the simulator's normalised direction is NaN, so
            // its in-view test never passes.
            continue;
        }
        let cos_angle = (dx * dir_x + dy * dir_y) / horizontal;
        if cos_angle < cos_half_hfov {
            continue;
        }
        let heading = wrap_tau(dx.atan2(dy));
        let elevation = dz.atan2(horizontal);
        out.push(Sighting {
            to,
            rel_heading: wrap_pi(heading - camera_heading),
            rel_elevation: elevation - view.elevation(),
            heading,
            elevation,
            distance: (horizontal * horizontal + dz * dz).sqrt(),
        });
    }
    out.sort_by(|a, b| a.angular_distance().total_cmp(&b.angular_distance()));
}

/// The merged candidate list of viewpoint `from` (without the stop action).
pub fn viewpoint_candidates(scan: &Scan, from: u32) -> Vec<Candidate> {
    let mut merged: Vec<(Candidate, f64)> = Vec::new();
    let mut seen = Vec::new();
    for view in ViewIndex::all() {
        sightings(scan, from, view, &mut seen);
        for s in &seen {
            let candidate = Candidate {
                to: s.to,
                view,
                heading: s.heading,
                elevation: s.elevation,
                distance: s.distance,
            };
            let closeness = s.angular_distance();
            match merged.iter_mut().find(|(c, _)| c.to == s.to) {
                None => merged.push((candidate, closeness)),
                Some(slot) if closeness < slot.1 => *slot = (candidate, closeness),
                Some(_) => {}
            }
        }
    }
    merged.into_iter().map(|(c, _)| c).collect()
}

/// Candidates of every viewpoint of a set of scans in one flat table, indexed by a
/// global viewpoint number (scan offset + local index).
#[derive(Debug, Clone, Default)]
pub struct CandidateTable {
    candidates: Vec<Candidate>,
    offsets: Vec<u32>,
}

impl CandidateTable {
    pub fn build<'a>(scans: impl IntoIterator<Item = &'a Scan>) -> CandidateTable {
        let mut table = CandidateTable {
            candidates: Vec::new(),
            offsets: vec![0],
        };
        for scan in scans {
            for local in 0..scan.len() as u32 {
                table.candidates.extend(viewpoint_candidates(scan, local));
                table.offsets.push(table.candidates.len() as u32);
            }
        }
        table
    }
    /// Range of `global`'s candidates in [`CandidateTable::all`].
    #[inline]
    pub fn range(&self, global: u32) -> std::ops::Range<u32> {
        self.offsets[global as usize]..self.offsets[global as usize + 1]
    }
    #[inline]
    pub fn of(&self, global: u32) -> &[Candidate] {
        let r = self.range(global);
        &self.candidates[r.start as usize..r.end as usize]
    }
    #[inline]
    pub fn all(&self) -> &[Candidate] {
        &self.candidates
    }
}
