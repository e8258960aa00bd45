//! Geometry features: what the navigation graph alone says about each of the 36 views of
//! a viewpoint, for real scans without images. Vision-free agents are a strong baseline
//! on unseen R2R buildings; these features give them more than orientation.
//!
//! A direction (heading h, elevation e) to another viewpoint falls in the *sector* of view
//! 12·level + round(h / 30°) mod 12, level 0 below −15°, 2 above +15°, else 1. The
//! *wedge* of a view is the simulator's horizontal field of view around its heading
//! (±40°, any elevation). Per view, the [`BASE_DIM`] values are:
//!
//! | dim | meaning |
//! |---|---|
//! | 0 | navigable neighbours in the sector, / 4 |
//! | 1 | exp(−d / 3 m) of the nearest navigable neighbour in the sector (0 if none) |
//! | 2 | navigable neighbours in the wedge (what the camera would offer), / 4 |
//! | 3 | visible viewpoints in the sector, / 8 |
//! | 4 | exp(−d / 3 m) of the nearest visible viewpoint in the sector (0 if none) |
//! | 5 | mean distance to visible viewpoints in the sector, / 10 m (0 if none) |
//! | 6 | farthest visible viewpoint in the sector, / 10 m: openness (0 if none) |
//! | 7 | mean height change to visible viewpoints in the sector, m, clamped to ±3 |
//! | 8 | navigable neighbours in the wedge more than 0.5 m higher (stairs up), / 2 |
//! | 9 | navigable neighbours in the wedge more than 0.5 m lower (stairs down), / 2 |
//! | 10 | 1 when nothing at all is visible in the wedge (a wall), else 0 |
//! | 11 | navigable neighbours of the viewpoint in all directions, / 8 |
//! | 12 | fraction of the scan's viewpoints visible from the viewpoint |
//! | 13 | visible viewpoints in the wedge, / 16 |
//! | 14 | mean horizontal distance to navigable neighbours in the wedge, / 5 m (0 if none) |
//! | 15 | 1 (bias) |
//!
//! With `dim > 16` the base vector is lifted: the first 16 values stay, the rest are
//! tanh of a fixed seeded Gaussian projection of them (no new information, the paper's
//! feature size and cost).

use rand::{Rng, SeedableRng};

use crate::candidates::HALF_HFOV;
use crate::features::{Dtype, StoreError, StoreWriter};
use crate::graph::Scan;
use crate::panorama::{HEADINGS, STEP, VIEWS, ViewIndex, wrap_pi, wrap_tau};
use crate::world::World;

pub const BASE_DIM: usize = 16;
const LIFT_SEED: u64 = 0x6765_6f6d;

fn sector(heading: f64, elevation: f64) -> usize {
    let step = ((heading / STEP).round() as i64).rem_euclid(HEADINGS as i64) as usize;
    let level = if elevation < -STEP / 2.0 {
        0
    } else if elevation > STEP / 2.0 {
        2
    } else {
        1
    };
    level * HEADINGS + step
}

/// The 36 × [`BASE_DIM`] base features of one viewpoint.
pub fn base_features(scan: &Scan, at: u32) -> Vec<[f32; BASE_DIM]> {
    let mut out = vec![[0.0f32; BASE_DIM]; VIEWS];
    let p = scan.position(at);
    let direction = |to: u32| {
        let q = scan.position(to);
        let (dx, dy, dz) = (q[0] - p[0], q[1] - p[1], q[2] - p[2]);
        let horizontal = (dx * dx + dy * dy).sqrt();
        (
            wrap_tau(dx.atan2(dy)),
            dz.atan2(horizontal),
            horizontal,
            (horizontal * horizontal + dz * dz).sqrt(),
            dz,
        )
    };
    let in_wedge = |view: ViewIndex, heading: f64, horizontal: f64| {
        horizontal > 0.0 && wrap_pi(heading - view.heading()).abs() <= HALF_HFOV
    };
    let navigable = scan.navigable(at);
    let visible = scan.visible(at);
    let mut sums = vec![[0.0f64; 4]; VIEWS]; // visible: count, dist sum, dz sum, max dist
    for &to in navigable {
        let (h, e, _, d, _) = direction(to);
        let s = &mut out[sector(h, e)];
        s[0] += 0.25;
        s[1] = s[1].max((-d / 3.0).exp() as f32);
    }
    for &to in visible {
        let (h, e, _, d, dz) = direction(to);
        let k = sector(h, e);
        let s = &mut out[k];
        s[4] = s[4].max((-d / 3.0).exp() as f32);
        let acc = &mut sums[k];
        acc[0] += 1.0;
        acc[1] += d;
        acc[2] += dz;
        acc[3] = acc[3].max(d);
    }
    let visible_fraction = visible.len() as f32 / scan.len().max(1) as f32;
    for view in ViewIndex::all() {
        let v = view.index();
        let acc = sums[v];
        let f = &mut out[v];
        f[3] = (acc[0] / 8.0) as f32;
        if acc[0] > 0.0 {
            f[5] = (acc[1] / acc[0] / 10.0) as f32;
            f[6] = (acc[3] / 10.0) as f32;
            f[7] = (acc[2] / acc[0]).clamp(-3.0, 3.0) as f32;
        }
        let mut wedge_nav = 0usize;
        let mut wedge_horizontal = 0.0;
        for &to in navigable {
            let (h, _, horizontal, _, dz) = direction(to);
            if in_wedge(view, h, horizontal) {
                wedge_nav += 1;
                wedge_horizontal += horizontal;
                if dz > 0.5 {
                    f[8] += 0.5;
                }
                if dz < -0.5 {
                    f[9] += 0.5;
                }
            }
        }
        let wedge_visible = visible
            .iter()
            .filter(|&&to| {
                let (h, _, horizontal, _, _) = direction(to);
                in_wedge(view, h, horizontal)
            })
            .count();
        f[2] = wedge_nav as f32 / 4.0;
        f[10] = if wedge_visible == 0 { 1.0 } else { 0.0 };
        f[11] = navigable.len() as f32 / 8.0;
        f[12] = visible_fraction;
        f[13] = wedge_visible as f32 / 16.0;
        if wedge_nav > 0 {
            f[14] = (wedge_horizontal / wedge_nav as f64 / 5.0) as f32;
        }
        f[15] = 1.0;
    }
    out
}

/// The fixed projection that lifts [`BASE_DIM`] values to `dim`.
fn lift_matrix(dim: usize) -> Vec<f32> {
    let extra = dim.saturating_sub(BASE_DIM);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(LIFT_SEED);
    let scale = 1.0 / (BASE_DIM as f32).sqrt();
    (0..extra * BASE_DIM)
        .map(|_| {
            // Box–Muller from two uniforms: a standard normal without another dependency.
            let (u, v): (f32, f32) = (rng.random::<f32>().max(1e-7), rng.random());
            (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos() * scale * 2.0
        })
        .collect()
}

/// Writes the geometry features of every viewpoint of `world` to a binary store.
/// `dim` must be at least [`BASE_DIM`].
pub fn write_geometry_store(
    world: &World,
    path: &std::path::Path,
    dim: usize,
    dtype: Dtype,
) -> Result<(), StoreError> {
    assert!(dim >= BASE_DIM, "geometry features need dim >= {BASE_DIM}");
    let lift = lift_matrix(dim);
    let mut writer = StoreWriter::create(path, world.keys(), dim, dtype)?;
    let mut row = vec![0.0f32; VIEWS * dim];
    for scan in world.scans() {
        for at in 0..scan.len() as u32 {
            let base = base_features(scan, at);
            for (v, b) in base.iter().enumerate() {
                let out = &mut row[v * dim..(v + 1) * dim];
                out[..BASE_DIM].copy_from_slice(b);
                for (k, o) in out[BASE_DIM..].iter_mut().enumerate() {
                    let w = &lift[k * BASE_DIM..(k + 1) * BASE_DIM];
                    *o = w.iter().zip(b).map(|(w, x)| w * x).sum::<f32>().tanh();
                }
            }
            writer.push_row(&row)?;
        }
    }
    writer.finish()
}
