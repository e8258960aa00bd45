//! From the world's observations (indices) to the follower's input tensors: tokens,
//! panoramas `[B, 36, D + O]`, candidates `[B, K, D + O]` with the all-zero stop
//! candidate after the real ones, masks and teacher targets.
//!
//! The visual features live in one tensor on the model's device, `[viewpoints·36 + 1, D]`
//! in the world's global order (the last row is zero: stop and padding); a step gathers
//! rows by index and never copies a panorama through host memory.

use sim::features::{Dtype, FeatureStore, StoreError};
use sim::panorama::{VIEWS, ViewOrientationTable, orientation_feature};
use sim::{BatchEnv, ViewIndex, World};
use tch::{Device, Kind, Tensor};

use crate::follower::StepInput;
use crate::vocab::{PAD, Vocab};

/// Target index for episodes that no longer act.
pub const IGNORE: i64 = -100;

/// `[B, L]` right-padded tokens and `[B]` lengths.
pub fn encode_instructions<'a>(
    vocab: &Vocab,
    texts: impl IntoIterator<Item = &'a str>,
    device: Device,
) -> (Tensor, Tensor) {
    let encoded: Vec<Vec<i64>> = texts.into_iter().map(|t| vocab.encode(t).tokens).collect();
    pad_tokens(&encoded, device)
}

/// `[B, L]` right-padded tokens and `[B]` lengths from token sequences.
pub fn pad_tokens(encoded: &[Vec<i64>], device: Device) -> (Tensor, Tensor) {
    let max_len = encoded.iter().map(Vec::len).max().unwrap_or(1);
    let mut flat = Vec::with_capacity(encoded.len() * max_len);
    for e in encoded {
        flat.extend_from_slice(e);
        flat.extend(std::iter::repeat_n(PAD, max_len - e.len()));
    }
    let lengths: Vec<i64> = encoded.iter().map(|e| e.len() as i64).collect();
    (
        Tensor::from_slice(&flat)
            .view([encoded.len() as i64, max_len as i64])
            .to_device(device),
        Tensor::from_slice(&lengths).to_device(device),
    )
}

/// Builds step inputs for a batch environment from features kept on the device.
#[derive(Debug)]
pub struct Featurizer {
    /// `[viewpoints·36 + 1, D]`, f16 or f32, global viewpoint order; last row zero.
    visual: Tensor,
    /// `[36 current views, 36 views, O]`.
    orientation_table: Tensor,
    dim: usize,
    orientation: usize,
    zero_row: i64,
    device: Device,
    /// Seeded feature dropout: (generator state, keep probability), while a training
    /// rollout runs.
    dropout: std::cell::Cell<Option<(u64, f64)>>,
}

/// SplitMix64: a fast generator for dropout masks; its whole state is one u64, so a
/// rollout's masks are reproducible from the seed it starts with.
pub fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Values per independently seeded chunk of a mask: the masks do not depend on how many
/// threads fill them.
const MASK_CHUNK: usize = 1 << 18;

/// `n` multipliers: 1/keep with probability `keep` (32-bit resolution), else 0. Draws
/// one value from `state`; chunks of the mask are filled on all cores from seeds derived
/// from it.
fn dropout_mask(state: &mut u64, keep: f64, n: usize) -> Vec<f32> {
    let base = splitmix(state);
    let threshold = (keep * 4_294_967_296.0) as u64;
    let scale = (1.0 / keep) as f32;
    let mut out = vec![0.0f32; n];
    let fill = |chunk_index: usize, chunk: &mut [f32]| {
        let mut s = base ^ (chunk_index as u64).wrapping_mul(0xd1b5_4a32_d192_ed03);
        for pair in chunk.chunks_mut(2) {
            let r = splitmix(&mut s);
            for (slot, half) in pair.iter_mut().zip([r & 0xffff_ffff, r >> 32]) {
                *slot = scale * f32::from(u8::from(half < threshold));
            }
        }
    };
    let workers = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(n.div_ceil(MASK_CHUNK));
    if workers <= 1 {
        for (i, chunk) in out.chunks_mut(MASK_CHUNK).enumerate() {
            fill(i, chunk);
        }
    } else {
        let chunks: Vec<(usize, &mut [f32])> = out.chunks_mut(MASK_CHUNK).enumerate().collect();
        let per_worker = chunks.len().div_ceil(workers);
        let mut chunks = chunks.into_iter();
        std::thread::scope(|scope| {
            for _ in 0..workers {
                let mine: Vec<(usize, &mut [f32])> = chunks.by_ref().take(per_worker).collect();
                scope.spawn(move || {
                    for (i, chunk) in mine {
                        fill(i, chunk);
                    }
                });
            }
        });
    }
    out
}

/// Dropout inside the model from a seeded host generator rather than libtorch's global
/// one: a rollout's masks follow from its seed alone, whatever else the process runs, so
/// a replay elsewhere draws the same ones.
#[derive(Debug)]
pub struct Noise {
    state: std::cell::Cell<u64>,
}

impl Noise {
    pub fn new(seed: u64) -> Noise {
        Noise {
            state: std::cell::Cell::new(seed),
        }
    }

    /// `x` with each value zeroed with probability `p` and the rest scaled by 1/(1−p).
    pub fn dropout(&self, x: &Tensor, p: f64) -> Tensor {
        if p == 0.0 {
            return x.shallow_clone();
        }
        let mut state = self.state.get();
        let mask = dropout_mask(&mut state, 1.0 - p, x.numel());
        self.state.set(state);
        x * Tensor::from_slice(&mask)
            .view(x.size().as_slice())
            .to_device(x.device())
    }
}

impl Featurizer {
    /// Copies `store`'s rows for `world`'s viewpoints onto `device`.
    pub fn new(
        store: &FeatureStore,
        world: &World,
        orientation: usize,
        device: Device,
    ) -> Result<Featurizer, StoreError> {
        assert!(orientation % 4 == 0, "orientation size must be a multiple of 4");
        let rows = store.rows_for(world)?;
        let dim = store.dim();
        let count = rows.len() * VIEWS;
        let visual = match store.dtype() {
            Dtype::F16 => {
                let data = store.as_f16().expect("f16 store");
                let mut out = Vec::with_capacity((count + 1) * dim);
                for &r in &rows {
                    out.extend_from_slice(&data[r as usize * VIEWS * dim..(r as usize + 1) * VIEWS * dim]);
                }
                out.extend(std::iter::repeat_n(half::f16::ZERO, dim));
                Tensor::from_slice(&out)
            }
            Dtype::F32 => {
                let data = store.as_f32().expect("f32 store");
                let mut out = Vec::with_capacity((count + 1) * dim);
                for &r in &rows {
                    out.extend_from_slice(&data[r as usize * VIEWS * dim..(r as usize + 1) * VIEWS * dim]);
                }
                out.extend(std::iter::repeat_n(0.0f32, dim));
                Tensor::from_slice(&out)
            }
        }
        .view([(count + 1) as i64, dim as i64])
        .to_device(device);
        let table = ViewOrientationTable::default();
        let mut orient = Vec::with_capacity(VIEWS * VIEWS * orientation);
        let mut buf = vec![0.0f32; orientation];
        for current in ViewIndex::all() {
            for view in ViewIndex::all() {
                let q = table.quad(current, view);
                for chunk in buf.chunks_exact_mut(4) {
                    chunk.copy_from_slice(&q);
                }
                orient.extend_from_slice(&buf);
            }
        }
        let orientation_table = Tensor::from_slice(&orient)
            .view([VIEWS as i64, VIEWS as i64, orientation as i64])
            .to_device(device);
        Ok(Featurizer {
            visual,
            orientation_table,
            dim,
            orientation,
            zero_row: count as i64,
            device,
            dropout: std::cell::Cell::new(None),
        })
    }

    /// Draws feature-dropout masks (rate `p`) from `seed` for the following steps, or
    /// none with `None`.
    pub fn set_dropout(&self, seed: Option<u64>, p: f64) {
        self.dropout.set(seed.filter(|_| p > 0.0).map(|s| (s, 1.0 - p)));
    }

    /// The device the features (and so the policy's inputs) live on.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Values per view or candidate: D + O.
    pub fn width(&self) -> usize {
        self.dim + self.orientation
    }

    fn visual_rows(&self, index: &[i64]) -> Tensor {
        let index = Tensor::from_slice(index).to_device(self.device);
        self.visual.index_select(0, &index).to_kind(Kind::Float)
    }

    /// The step input for the episodes `alive` (indices into the environment's batch) and
    /// their teacher targets.
    pub fn step_input(&self, env: &BatchEnv, alive: &[usize]) -> (StepInput, Tensor) {
        let observations = env.observations();
        let b = alive.len();
        let k = alive
            .iter()
            .map(|&i| observations[i].candidate_count as usize + 1)
            .max()
            .unwrap_or(1);
        let mut panorama_index = Vec::with_capacity(b * VIEWS);
        let mut views = Vec::with_capacity(b);
        let mut candidate_index = vec![self.zero_row; b * k];
        let mut candidate_orientation = vec![0.0f32; b * k * self.orientation];
        let mut mask = vec![false; b * k];
        let mut previous = vec![0.0f32; b * self.orientation];
        let mut teacher = Vec::with_capacity(b);
        for (slot, &i) in alive.iter().enumerate() {
            let o = &observations[i];
            let base = o.global as i64 * VIEWS as i64;
            panorama_index.extend((0..VIEWS as i64).map(|v| base + v));
            views.push(o.view.index() as i64);
            for (j, c) in env.candidates(i).iter().enumerate() {
                candidate_index[slot * k + j] = base + c.view.index() as i64;
                let at = (slot * k + j) * self.orientation;
                orientation_feature(
                    c.rel_heading(o.view),
                    c.elevation,
                    &mut candidate_orientation[at..at + self.orientation],
                );
                mask[slot * k + j] = true;
            }
            mask[slot * k + o.candidate_count as usize] = true; // stop
            let at = slot * self.orientation;
            orientation_feature(
                o.view.heading(),
                o.view.elevation(),
                &mut previous[at..at + self.orientation],
            );
            teacher.push(if o.done { IGNORE } else { o.teacher as i64 });
        }
        let (bt, kt, d, o) = (b as i64, k as i64, self.dim as i64, self.orientation as i64);
        let views = Tensor::from_slice(&views).to_device(self.device);
        let panorama = (
            self.visual_rows(&panorama_index).view([bt, VIEWS as i64, d]),
            self.orientation_table.index_select(0, &views),
        );
        let candidates = (
            self.visual_rows(&candidate_index).view([bt, kt, d]),
            Tensor::from_slice(&candidate_orientation)
                .view([bt, kt, o])
                .to_device(self.device),
        );
        let dropout_masks = self.dropout.get().map(|(mut state, keep)| {
            let panorama_mask = dropout_mask(&mut state, keep, b * VIEWS * self.dim);
            let candidate_mask = dropout_mask(&mut state, keep, b * k * self.dim);
            self.dropout.set(Some((state, keep)));
            (
                Tensor::from_slice(&panorama_mask)
                    .view([bt, VIEWS as i64, d])
                    .to_device(self.device),
                Tensor::from_slice(&candidate_mask)
                    .view([bt, kt, d])
                    .to_device(self.device),
            )
        });
        let input = StepInput {
            dropout_masks,
            previous_action: Tensor::from_slice(&previous).view([bt, o]).to_device(self.device),
            panorama,
            candidates,
            candidate_mask: Tensor::from_slice(&mask).view([bt, kt]).to_device(self.device),
        };
        (input, Tensor::from_slice(&teacher).to_device(self.device))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dropout_masks_keep_the_rate_and_scale() {
        let mut state = 42;
        let mask = dropout_mask(&mut state, 0.7, 1_000_001);
        assert_eq!(mask.len(), 1_000_001);
        let kept = mask.iter().filter(|&&m| m > 0.0).count() as f64 / mask.len() as f64;
        assert!((kept - 0.7).abs() < 0.002, "kept {kept}");
        assert!(mask.iter().all(|&m| m == 0.0 || (m - 1.0 / 0.7).abs() < 1e-6));
        let mut again = 42;
        assert_eq!(
            dropout_mask(&mut again, 0.7, 1_000_001),
            mask,
            "reproducible from the seed"
        );
    }
}
