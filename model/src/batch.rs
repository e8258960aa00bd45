//! From the world's observations (indices) to the follower's input tensors: tokens,
//! panoramas `[B, 36, D + O]`, candidates `[B, K, D + O]` with the all-zero stop
//! candidate after the real ones, masks and teacher targets.
//!
//! The visual features are one table `[viewpoints·36 + 1, D]` in the world's global order
//! (the last row is zero: stop and padding). On an accelerator it is a device tensor and a
//! step gathers rows by index there, never copying a panorama through host memory. On the
//! CPU it stays a host array and a step gathers, converts (f16 → f32) and applies feature
//! dropout in one pass: the same values as the tensor path, bit for bit, in a third of
//! the memory traffic.

use sim::features::{FeatureStore, StoreError};
use sim::panorama::{VIEWS, ViewOrientationTable, orientation_feature};
use sim::{BatchEnv, ViewIndex, World};
use tch::{Device, Kind, Tensor};

use crate::follower::{StepInput, VisualDropout};
use crate::rows::{Rows, Visual};
use crate::speaker::{RouteInput, RouteWalk};

/// A route the speaker cannot describe.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RouteError {
    #[error("no routes, or a route without viewpoints")]
    Empty,
    #[error(
        "route {route} in scan {scan}: {to} is not reachable in one step from {from} (the path must be a walk)"
    )]
    NotAWalk {
        route: usize,
        scan: String,
        from: String,
        to: String,
    },
}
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
pub fn pad_tokens<T: AsRef<[i64]>>(encoded: &[T], device: Device) -> (Tensor, Tensor) {
    let max_len = encoded.iter().map(|e| e.as_ref().len()).max().unwrap_or(1);
    let mut flat = Vec::with_capacity(encoded.len() * max_len);
    for e in encoded {
        let e = e.as_ref();
        flat.extend_from_slice(e);
        flat.extend(std::iter::repeat_n(PAD, max_len - e.len()));
    }
    let lengths: Vec<i64> = encoded.iter().map(|e| e.as_ref().len() as i64).collect();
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
    visual: Table,
    /// `[36 current views, 36 views, O]`.
    orientation_table: Tensor,
    dim: usize,
    orientation: usize,
    zero_row: i64,
    device: Device,
    /// An f16 host store's values as a tensor over its own memory, which the model's
    /// attention reads rows of in place ([`Rows`]).
    half_table: Option<crate::rows::StoreTable>,
    /// The store's channels that no dropout may touch (its `keep` groups), ascending, and
    /// the same as an index tensor on the device; empty and `None` for most stores.
    kept: Vec<usize>,
    kept_index: Option<Tensor>,
    /// The store's tied channels ([`sim::features::Channels::ties`]).
    ties: Vec<(usize, usize)>,
    /// An environment every input built here is shown, under whatever noise it is built
    /// with ([`Featurizer::with_environment`]; evaluation only); `None` for most.
    fixed: Option<EnvDropMask>,
}

/// What perturbs the visual features a policy is shown.
#[derive(Debug, Clone, PartialEq)]
pub enum FeatureNoise {
    Clean,
    /// Ordinary feature dropout: each value dropped independently at rate `p`, the
    /// masks drawn from `seed`.
    Elementwise {
        seed: u64,
        p: f64,
    },
    /// Environmental dropout; ordinary feature dropout is off (the released code's
    /// `already_dropfeat`).
    Mask(EnvDropMask),
}

/// A [`FeatureNoise`] as it is applied: the environment mask, and the seeded feature
/// dropout's generator where it stands (each input built under it draws from it). Made by
/// [`Featurizer::noise`] for one rollout or one batch of routes and passed to every input
/// built under that noise; nothing about noise is kept in the featurizer.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseState {
    /// (generator state, keep probability).
    dropout: Option<(u64, f64)>,
    environment: Option<EnvDropMask>,
}

impl NoiseState {
    /// No perturbation (evaluation, serving, the model's own dropout).
    pub fn clean() -> NoiseState {
        NoiseState {
            dropout: None,
            environment: None,
        }
    }
}

/// Environmental dropout (paper §3.3.2): one mask over the visual feature dimensions,
/// each value 0 with probability p and 1/(1 − p) otherwise, shared by every view, every
/// viewpoint, every step and every episode of a draw, so that the whole batch sees one
/// new environment. The orientation dimensions are never masked. It is rebuilt bit for
/// bit from (seed, p, D) in any process.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvDropMask {
    pub seed: u64,
    pub p: f64,
    values: Vec<f32>,
}

impl EnvDropMask {
    /// The mask of draw `seed` at rate `p` over `dim` visual dimensions.
    pub fn new(seed: u64, p: f64, dim: usize) -> EnvDropMask {
        assert!(
            (0.0..1.0).contains(&p),
            "environmental dropout rate {p} outside [0, 1)"
        );
        let mut state = seed;
        EnvDropMask {
            seed,
            p,
            values: dropout_mask(&mut state, 1.0 - p, dim),
        }
    }

    /// Not a draw: the channels `removed` at 0 and every other at 1, nothing rescaled, so
    /// that a policy sees each view without them (an evaluation's ablation: a class or a
    /// word absent from every building). Its `(seed, p)` are `(0, 0)` and do not rebuild it.
    pub fn removing(dim: usize, removed: &[usize]) -> EnvDropMask {
        let mut values = vec![1.0f32; dim];
        for &k in removed {
            values[k] = 0.0;
        }
        EnvDropMask {
            seed: 0,
            p: 0.0,
            values,
        }
    }

    /// This mask applied after `other`: the values multiplied, and `p` such that a value
    /// neither removes is scaled as by both (1 − p = (1 − p₁)(1 − p₂)).
    pub fn then(&self, other: &EnvDropMask) -> EnvDropMask {
        assert_eq!(self.values.len(), other.values.len(), "masks of different sizes");
        EnvDropMask {
            seed: self.seed,
            p: 1.0 - (1.0 - self.p) * (1.0 - other.p),
            values: self
                .values
                .iter()
                .zip(&other.values)
                .map(|(a, b)| a * b)
                .collect(),
        }
    }

    /// The `D` multipliers.
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// The mask with each `(channel, source)` of `ties` taking its source's multiplier
    /// (a store's [`sim::features::Channels::ties`]): both kept or both dropped.
    pub fn tying(&self, ties: &[(usize, usize)]) -> EnvDropMask {
        let mut mask = self.clone();
        for &(channel, source) in ties {
            mask.values[channel] = mask.values[source];
        }
        mask
    }

    /// The mask with the channels `kept` (a store's never-dropped groups) left alone:
    /// multiplier 1, so no draw removes them and none rescales them.
    pub fn sparing(&self, kept: &[usize]) -> EnvDropMask {
        let mut mask = self.clone();
        for &k in kept {
            mask.values[k] = 1.0;
        }
        mask
    }
}

/// The environment an input is built in: its noise's (`noise`), then the featurizer's
/// fixed one.
fn environment_of<'a>(
    noise: &'a Option<EnvDropMask>,
    fixed: &'a Option<EnvDropMask>,
) -> Option<std::borrow::Cow<'a, EnvDropMask>> {
    use std::borrow::Cow;
    match (noise, fixed) {
        (e, None) => e.as_ref().map(Cow::Borrowed),
        (None, Some(f)) => Some(Cow::Borrowed(f)),
        (Some(e), Some(f)) => Some(Cow::Owned(e.then(f))),
    }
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

/// A uniform draw in [0, 1) with 53 bits.
fn uniform(state: &mut u64) -> f64 {
    (splitmix(state) >> 11) as f64 / (1u64 << 53) as f64
}

/// Inverse-CDF sample (seeded on the host) from one row of probabilities over `count` real entries.
pub fn sample_row(probs: &[f32], count: usize, state: &mut u64) -> usize {
    let u = uniform(state);
    let mut total = 0.0f64;
    for (k, &p) in probs[..count].iter().enumerate() {
        total += f64::from(p);
        if u < total {
            return k;
        }
    }
    // Rounding left u above the sum: take the last entry with mass.
    probs[..count].iter().rposition(|&p| p > 0.0).unwrap_or(count - 1)
}

/// Values per independently seeded chunk of a mask: the masks do not depend on how many
/// threads fill them.
const MASK_CHUNK: usize = 1 << 18;

/// How a chunk of a mask is used: written as multipliers, or multiplied into values
/// already there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum MaskUse {
    Write,
    Apply,
}

/// The multipliers of chunk `chunk_index` of a mask drawn from `base`: 1/keep with
/// probability `keep` (16-bit resolution: keep is rounded to a multiple of 1/65536), else
/// 0; four values per draw.
fn mask_chunk(base: u64, chunk_index: usize, keep: f64, chunk: &mut [f32], how: MaskUse) {
    match how {
        MaskUse::Write => mask_chunk_as::<false>(base, chunk_index, keep, chunk),
        MaskUse::Apply => mask_chunk_as::<true>(base, chunk_index, keep, chunk),
    }
}

fn mask_chunk_as<const APPLY: bool>(base: u64, chunk_index: usize, keep: f64, chunk: &mut [f32]) {
    let scale = (1.0 / keep) as f32;
    mask_quads(base, chunk_index, keep, chunk, |v, kept| {
        let m = if kept { scale } else { 0.0 };
        if APPLY { v * m } else { m }
    });
}

/// The keep bits of chunk `chunk_index` (`elements` values, at most [`MASK_CHUNK`]) of
/// the mask of [`mask_chunk`] (the same draws) into `out`, bit i of byte i / 8 for value i.
fn keep_bits_chunk(base: u64, chunk_index: usize, keep: f64, elements: usize, out: &mut [u8]) {
    let (threshold, mut s) = quad_stream(base, chunk_index, keep);
    out.fill(0);
    for quad in 0..elements.div_ceil(4) {
        let r = splitmix(&mut s);
        let nibble = kept_lanes(r, threshold)
            .iter()
            .enumerate()
            .fold(0u8, |n, (lane, &k)| n | (u8::from(k) << lane));
        out[quad / 2] |= nibble << (4 * (quad % 2));
    }
    let tail = elements % 8;
    if tail != 0 {
        out[elements / 8] &= (1u8 << tail) - 1;
    }
}

/// Which of the four values one draw `r` covers are kept (16 bits each against `threshold`).
#[inline(always)]
fn kept_lanes(r: u64, threshold: u64) -> [bool; 4] {
    std::array::from_fn(|lane| (r >> (16 * lane)) & 0xffff < threshold)
}

/// The threshold and generator state of chunk `chunk_index` of a mask drawn from `base`.
fn quad_stream(base: u64, chunk_index: usize, keep: f64) -> (u64, u64) {
    let threshold = (keep * 65536.0).round() as u64;
    (
        threshold,
        base ^ (chunk_index as u64).wrapping_mul(0xd1b5_4a32_d192_ed03),
    )
}

/// Each value `v` of chunk `chunk_index` becomes `op(v, kept)`, where `kept` comes from the
/// mask drawn from `base` (probability `keep`, 16-bit resolution, four values per draw).
#[inline(always)]
fn mask_quads<T: Copy>(base: u64, chunk_index: usize, keep: f64, chunk: &mut [T], op: impl Fn(T, bool) -> T) {
    let (threshold, mut s) = quad_stream(base, chunk_index, keep);
    let mut quads = chunk.chunks_exact_mut(4);
    for quad in &mut quads {
        let kept = kept_lanes(splitmix(&mut s), threshold);
        for (slot, k) in quad.iter_mut().zip(kept) {
            *slot = op(*slot, k);
        }
    }
    let rest = quads.into_remainder();
    if !rest.is_empty() {
        let kept = kept_lanes(splitmix(&mut s), threshold);
        for (slot, k) in rest.iter_mut().zip(kept) {
            *slot = op(*slot, k);
        }
    }
}

/// Runs `fill(chunk_index, chunk)` over the [`MASK_CHUNK`]-sized chunks of `out`, on all
/// cores when there are several chunks.
fn for_each_chunk<T: Send>(out: &mut [T], fill: impl Fn(usize, &mut [T]) + Sync) {
    for_each_chunk_of(out, MASK_CHUNK, fill);
}

/// [`for_each_chunk`] over chunks of `size`.
fn for_each_chunk_of<T: Send>(out: &mut [T], size: usize, fill: impl Fn(usize, &mut [T]) + Sync) {
    let workers = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(out.len().div_ceil(size));
    if workers <= 1 {
        for (i, chunk) in out.chunks_mut(size).enumerate() {
            fill(i, chunk);
        }
        return;
    }
    let chunks: Vec<(usize, &mut [T])> = out.chunks_mut(size).enumerate().collect();
    let per_worker = chunks.len().div_ceil(workers);
    let mut chunks = chunks.into_iter();
    let fill = &fill;
    std::thread::scope(|scope| {
        for _ in 0..workers {
            let mine: Vec<(usize, &mut [T])> = chunks.by_ref().take(per_worker).collect();
            scope.spawn(move || {
                for (i, chunk) in mine {
                    fill(i, chunk);
                }
            });
        }
    });
}

/// `n` multipliers: 1/keep with probability `keep`, else 0. Draws one value from
/// `state`; chunks of the mask are filled on all cores from seeds derived from it.
fn dropout_mask(state: &mut u64, keep: f64, n: usize) -> Vec<f32> {
    let base = splitmix(state);
    let mut out = vec![0.0f32; n];
    for_each_chunk(&mut out, |i, chunk| {
        mask_chunk(base, i, keep, chunk, MaskUse::Write)
    });
    out
}

/// The feature table kept in host memory (CPU device).
#[derive(Debug)]
/// The feature store's own array (shared with the store, not copied: the paper's
/// 2048-d features of R2R's buildings are a gigabyte) read through the store row of each
/// of the world's viewpoints. Table row `v·36 + view` is view `view` of the world's
/// viewpoint `v`; every row past the last is the all-zero stop candidate.
struct HostTable {
    store: FeatureStore,
    rows: Vec<u32>,
}

impl HostTable {
    /// Where table row `row` starts in the store's array; `None` for the zero row.
    #[inline]
    fn start(&self, row: usize, dim: usize) -> Option<usize> {
        let viewpoint = *self.rows.get(row / VIEWS)? as usize;
        Some((viewpoint * VIEWS + row % VIEWS) * dim)
    }

    /// The table, zero row included, as a `[rows, dim]` tensor on `device`.
    fn to_tensor(&self, dim: usize, device: Device) -> Tensor {
        let count = self.rows.len() * VIEWS;
        let index: Vec<i64> = (0..=count as i64).collect();
        Tensor::from_slice(&self.gather(&index, dim, None))
            .view([-1, dim as i64])
            .to_device(device)
    }

    /// Rows `index` as f32, `[index.len(), dim]`; with `dropout`, multiplied by the mask
    /// that [`dropout_mask`] draws from the same state (one draw from it), chunk by chunk.
    fn gather(&self, index: &[i64], dim: usize, dropout: Option<(&mut u64, f64)>) -> Vec<f32> {
        let mut out = vec![0.0f32; index.len() * dim];
        self.gather_into(index, dim, dropout, None, &mut out);
        out
    }

    /// [`HostTable::gather`] into `out` (every value written), then multiplied by the
    /// environment mask `environment` (one multiplier per column) if there is one.
    fn gather_into(
        &self,
        index: &[i64],
        dim: usize,
        dropout: Option<(&mut u64, f64)>,
        environment: Option<&[f32]>,
        out: &mut [f32],
    ) {
        let mask = dropout.map(|(state, keep)| (splitmix(state), keep));
        let (f16s, f32s) = (self.store.as_f16(), self.store.as_f32());
        let segments = |chunk_index, chunk_len| segments(dim, chunk_index, chunk_len);
        for_each_chunk(out, |chunk_index, chunk| {
            for (at, row, col, len) in segments(chunk_index, chunk.len()) {
                let target = &mut chunk[at..at + len];
                let Some(from) = self.start(index[row] as usize, dim).map(|s| s + col) else {
                    target.fill(0.0);
                    continue;
                };
                match (f16s, f32s) {
                    (Some(data), _) => {
                        half::slice::HalfFloatSliceExt::convert_to_f32_slice(&data[from..from + len], target)
                    }
                    (None, Some(data)) => target.copy_from_slice(&data[from..from + len]),
                    (None, None) => unreachable!("a store is f16 or f32"),
                }
            }
            if let Some((base, keep)) = mask {
                mask_chunk(base, chunk_index, keep, chunk, MaskUse::Apply);
            }
            if let Some(environment) = environment {
                for (at, _, col, len) in segments(chunk_index, chunk.len()) {
                    for (v, m) in chunk[at..at + len].iter_mut().zip(&environment[col..col + len]) {
                        *v *= m;
                    }
                }
            }
        });
    }

    /// The store offset of each table row of `index` (-1 for the zero row).
    fn offsets(&self, index: &[i64], dim: usize) -> Vec<i64> {
        index
            .iter()
            .map(|&row| self.start(row as usize, dim).map_or(-1, |s| s as i64))
            .collect()
    }
}

/// The keep bits of `count` values in rows of `dim` under the dropout mask drawn from
/// `dropout` (the same draws as [`HostTable::gather_into`]'s) and the environment mask
/// `environment`; `None` when neither applies.
fn keep_bits(
    count: usize,
    dim: usize,
    dropout: Option<(&mut u64, f64)>,
    environment: Option<&[f32]>,
) -> Option<Vec<u8>> {
    if dropout.is_none() && environment.is_none() {
        return None;
    }
    let mut bits = vec![0xffu8; count.div_ceil(8)];
    if let Some((state, keep)) = dropout {
        let base = splitmix(state);
        // MASK_CHUNK values are MASK_CHUNK / 8 whole bytes: chunks never share a byte.
        for_each_chunk_of(&mut bits, MASK_CHUNK / 8, |chunk_index, out| {
            let elements = (count - chunk_index * MASK_CHUNK).min(MASK_CHUNK);
            keep_bits_chunk(base, chunk_index, keep, elements, out);
        });
    }
    if let Some(environment) = environment {
        if dim % 8 == 0 {
            let row: Vec<u8> = environment
                .chunks_exact(8)
                .map(|c| {
                    c.iter()
                        .enumerate()
                        .fold(0u8, |b, (i, m)| b | (u8::from(*m != 0.0) << i))
                })
                .collect();
            for chunk in bits.chunks_mut(row.len()) {
                for (b, r) in chunk.iter_mut().zip(&row) {
                    *b &= r;
                }
            }
        } else {
            for i in 0..count {
                if environment[i % dim] == 0.0 {
                    bits[i / 8] &= !(1u8 << (i % 8));
                }
            }
        }
    }
    Some(bits)
}

/// The row segments `(offset in chunk, row, column, length)` of chunk `chunk_index`
/// (`chunk_len` values) of a row-major array of rows of `dim` values.
fn segments(
    dim: usize,
    chunk_index: usize,
    chunk_len: usize,
) -> impl Iterator<Item = (usize, usize, usize, usize)> {
    let start = chunk_index * MASK_CHUNK;
    let mut done = 0;
    std::iter::from_fn(move || {
        (done < chunk_len).then(|| {
            let flat = start + done;
            let (row, col) = (flat / dim, flat % dim);
            let len = (dim - col).min(chunk_len - done);
            let segment = (done, row, col, len);
            done += len;
            segment
        })
    })
}

/// Where the feature table lives.
#[derive(Debug)]
enum Table {
    Host(HostTable),
    Device(Tensor),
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
    /// The features of `world`'s viewpoints: on the CPU read from `store`'s own memory
    /// (shared, not copied), on another device copied there once.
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
        let visual = HostTable {
            store: store.clone(),
            rows,
        };
        let (visual, half_table) = match device {
            Device::Cpu => (Table::Host(visual), crate::rows::store_table(store)),
            _ => (Table::Device(visual.to_tensor(dim, device)), None),
        };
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
        let kept = store.kept_channels();
        let ties = store.channels().map(|c| c.ties()).unwrap_or_default();
        let kept_index = (!kept.is_empty()).then(|| {
            Tensor::from_slice(&kept.iter().map(|&k| k as i64).collect::<Vec<_>>()).to_device(device)
        });
        Ok(Featurizer {
            visual,
            orientation_table,
            dim,
            orientation,
            zero_row: count as i64,
            device,
            half_table,
            kept,
            kept_index,
            ties,
            fixed: None,
        })
    }

    /// This featurizer showing every input it builds in the environment `mask`, applied
    /// after any noise an input is built under: a draw (`EnvDropMask::new(..).sparing(..)`)
    /// or channels removed (`EnvDropMask::removing`). For evaluation: a training rollout
    /// under it would not draw the model's own feature dropout.
    pub fn with_environment(mut self, mask: EnvDropMask) -> Featurizer {
        self.set_environment(Some(mask));
        self
    }

    /// [`Featurizer::with_environment`] in place; `None` shows the store as it is again.
    pub fn set_environment(&mut self, mask: Option<EnvDropMask>) {
        if let Some(mask) = &mask {
            assert_eq!(mask.values.len(), self.dim, "environment mask of the wrong size");
        }
        self.fixed = mask;
    }

    /// `noise` as applied to this featurizer's features, its generator at the start.
    pub fn noise(&self, noise: &FeatureNoise) -> NoiseState {
        let (dropout, environment) = match noise {
            FeatureNoise::Clean => (None, None),
            FeatureNoise::Elementwise { seed, p } => ((*p > 0.0).then_some((*seed, 1.0 - p)), None),
            FeatureNoise::Mask(mask) => {
                assert_eq!(mask.values.len(), self.dim, "environment mask of the wrong size");
                (None, Some(mask.tying(&self.ties).sparing(&self.kept)))
            }
        };
        NoiseState { dropout, environment }
    }

    /// Visual feature size D.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The channels no dropout touches (the store's `keep` groups).
    pub fn kept_channels(&self) -> &[usize] {
        &self.kept
    }

    /// Copies the kept channels of source rows `index` back over `out` (`[index.len(),
    /// D]`), undoing a feature dropout mask there (but not the fixed environment's).
    fn restore_kept(&self, host: &HostTable, index: &[i64], out: &mut [f32]) {
        let mut view = vec![0.0f32; 1];
        let fixed = |k: usize| self.fixed.as_ref().map_or(1.0, |f| f.values[k]);
        for (i, &row) in index.iter().enumerate() {
            let target = &mut out[i * self.dim..(i + 1) * self.dim];
            match host.start(row as usize, self.dim) {
                None => self.kept.iter().for_each(|&k| target[k] = 0.0),
                Some(start) => {
                    for &k in &self.kept {
                        host.store.read_flat(start + k, &mut view);
                        target[k] = view[0] * fixed(k);
                    }
                }
            }
        }
    }

    /// The device the features (and so the policy's inputs) live on.
    pub fn device(&self) -> Device {
        self.device
    }

    /// Values per view or candidate: D + O.
    pub fn width(&self) -> usize {
        self.dim + self.orientation
    }

    /// Features kept on the device even on the CPU (the accelerator's path), for tests
    /// that hold the two paths to the same values.
    pub fn on_device_table(mut self) -> Featurizer {
        if let Table::Host(host) = &self.visual {
            self.visual = Table::Device(host.to_tensor(self.dim, self.device));
            self.half_table = None;
        }
        self
    }

    /// Rows `index` of the visual table as f32, `[index.len(), D]`, with the current
    /// feature dropout (one draw from its state) and environment mask applied, and whether
    /// anything was applied (else the model draws its own feature dropout).
    fn visual_rows(&self, index: &[i64], noise: &mut NoiseState) -> (Tensor, bool) {
        let dropout = noise.dropout;
        let environment = &environment_of(&noise.environment, &self.fixed);
        let n = index.len() as i64;
        let rows = match &self.visual {
            Table::Host(host) => {
                let mut state = dropout;
                // Written straight into the tensor's memory: no zeroed buffer, no copy.
                let rows = Tensor::empty([n, self.dim as i64], (Kind::Float, Device::Cpu));
                let len = index.len() * self.dim;
                if len > 0 {
                    // SAFETY: `rows` is a fresh contiguous f32 tensor of `len` values that
                    // nothing else references while the slice lives.
                    #[allow(unsafe_code)]
                    let out = unsafe { std::slice::from_raw_parts_mut(rows.data_ptr().cast::<f32>(), len) };
                    host.gather_into(
                        index,
                        self.dim,
                        state.as_mut().map(|(s, keep)| (s, *keep)),
                        environment.as_ref().map(|m| m.values()),
                        out,
                    );
                    // The environment mask spares kept channels already (multiplier 1).
                    if dropout.is_some() && !self.kept.is_empty() {
                        self.restore_kept(host, index, out);
                    }
                }
                noise.dropout = state;
                rows.to_device(self.device)
            }
            Table::Device(table) => {
                let index = Tensor::from_slice(index).to_device(self.device);
                let mut rows = table.index_select(0, &index).to_kind(Kind::Float);
                if let Some((mut state, keep)) = dropout {
                    let mut mask = dropout_mask(&mut state, keep, index.numel() * self.dim);
                    noise.dropout = Some((state, keep));
                    for row in mask.chunks_exact_mut(self.dim) {
                        self.kept.iter().for_each(|&k| row[k] = 1.0);
                    }
                    rows *= Tensor::from_slice(&mask)
                        .view([n, self.dim as i64])
                        .to_device(self.device);
                }
                if let Some(mask) = environment.as_ref() {
                    rows *= Tensor::from_slice(mask.values()).to_device(self.device);
                }
                rows
            }
        };
        (rows, dropout.is_some() || environment.is_some())
    }

    /// Rows `index` of an f16 host table as [`Visual::Rows`] `[index.len() / n, n, D]`,
    /// with the current feature dropout (one draw from its state) and environment mask,
    /// and whether anything was applied; `None` for other tables.
    fn visual_rows_half(&self, index: &[i64], n: i64, noise: &mut NoiseState) -> Option<(Visual, bool)> {
        let (Table::Host(host), Some(table)) = (&self.visual, &self.half_table) else {
            return None;
        };
        let dropout = noise.dropout;
        let environment = &environment_of(&noise.environment, &self.fixed);
        // Rows read in place carry one scale for every kept value: a mask that spares
        // some channels (multiplier 1 beside 1/keep) needs the f32 path.
        if !self.kept.is_empty() && (dropout.is_some() || environment.is_some()) {
            return None;
        }
        let mut state = dropout;
        let bits = keep_bits(
            index.len() * self.dim,
            self.dim,
            state.as_mut().map(|(s, keep)| (s, *keep)),
            environment.as_ref().map(|m| m.values()),
        );
        noise.dropout = state;
        // The kept values' multiplier of each mask, 1/keep as `dropout_mask` writes it.
        let mut scale = 1.0f32;
        if let Some((_, keep)) = dropout {
            scale *= (1.0 / keep) as f32;
        }
        if let Some(mask) = environment.as_ref() {
            scale *= (1.0 / (1.0 - mask.p)) as f32;
        }
        let offsets = Tensor::from_slice(&host.offsets(index, self.dim)).view([index.len() as i64 / n, n]);
        let rows = Rows::in_store(
            table,
            offsets,
            bits.map(|b| Tensor::from_slice(&b)),
            self.dim as i64,
            f64::from(scale),
        );
        Some((Visual::Rows(rows), dropout.is_some() || environment.is_some()))
    }

    /// The visual features of the panorama and candidate rows, `[B, 36, D]` and
    /// `[B, K, D]`, and how feature dropout reaches them. From an f16 host table they stay
    /// f16, read in place ([`Visual::Rows`]); otherwise f32.
    fn visual_inputs(
        &self,
        panorama_index: &[i64],
        candidate_index: &[i64],
        b: i64,
        k: i64,
        noise: &mut NoiseState,
    ) -> (Visual, Visual, VisualDropout) {
        let d = self.dim as i64;
        let (panorama, candidates, applied) = match self.visual_rows_half(panorama_index, VIEWS as i64, noise)
        {
            Some((panorama, applied)) => {
                let (candidates, _) = self
                    .visual_rows_half(candidate_index, k, noise)
                    .expect("the same table gives f16 rows twice");
                (panorama, candidates, applied)
            }
            None => {
                let (panorama, applied) = self.visual_rows(panorama_index, noise);
                let (candidates, _) = self.visual_rows(candidate_index, noise);
                (
                    Visual::Dense(panorama.view([b, VIEWS as i64, d])),
                    Visual::Dense(candidates.view([b, k, d])),
                    applied,
                )
            }
        };
        let how = if applied {
            VisualDropout::Applied
        } else {
            VisualDropout::FromNoise {
                kept: self.kept_index.as_ref().map(Tensor::shallow_clone),
            }
        };
        (panorama, candidates, how)
    }

    /// The speaker's input for `routes`: at each step of each route, the 36 views
    /// around the agent (orientation relative to the view it faces) and the candidate it
    /// takes to the next viewpoint of the path, then a last step that takes the all-zero
    /// stop candidate at the goal (as the released code builds routes). A path whose next
    /// viewpoint is not a candidate of the current one is refused by name. The features
    /// are perturbed by `noise` (its generator advances).
    pub fn route_input(
        &self,
        world: &World,
        routes: &[RouteWalk],
        noise: &mut NoiseState,
    ) -> Result<RouteInput, RouteError> {
        let b = routes.len();
        let lengths: Vec<i64> = routes.iter().map(|r| r.path.len() as i64).collect();
        let t = lengths.iter().copied().max().unwrap_or(0) as usize;
        if b == 0 || routes.iter().any(|r| r.path.is_empty()) {
            return Err(RouteError::Empty);
        }
        let o = self.orientation;
        let mut panorama_index = vec![self.zero_row; b * t * VIEWS];
        let mut views = vec![0i64; b * t];
        let mut action_index = vec![self.zero_row; b * t];
        let mut action_orientation = vec![0.0f32; b * t * o];
        for (i, r) in routes.iter().enumerate() {
            let scan = world.scan(r.scan);
            let mut view = ViewIndex::start(r.heading);
            for (s, &v) in r.path.iter().enumerate() {
                let at = i * t + s;
                let base = world.global(r.scan, v) as i64 * VIEWS as i64;
                for (k, slot) in panorama_index[at * VIEWS..(at + 1) * VIEWS]
                    .iter_mut()
                    .enumerate()
                {
                    *slot = base + k as i64;
                }
                views[at] = view.index() as i64;
                let Some(&next) = r.path.get(s + 1) else {
                    continue; // the stop step
                };
                let Some(c) = world.candidates(r.scan, v).iter().find(|c| c.to == next) else {
                    if scan.is_edge(v, next) {
                        // A one-sided edge that is no candidate here: a blank action.
                        continue;
                    }
                    return Err(RouteError::NotAWalk {
                        route: i,
                        scan: scan.name().to_owned(),
                        from: scan.viewpoint_id(v).to_owned(),
                        to: scan.viewpoint_id(next).to_owned(),
                    });
                };
                action_index[at] = base + c.view.index() as i64;
                orientation_feature(
                    c.rel_heading(view),
                    c.elevation,
                    &mut action_orientation[at * o..(at + 1) * o],
                );
                view = c.view;
            }
        }
        let (bt, tt, d, ot) = (b as i64, t as i64, self.dim as i64, o as i64);
        let (panorama, applied) = match self.visual_rows_half(&panorama_index, VIEWS as i64, noise) {
            Some(half) => half,
            None => {
                let (panorama, applied) = self.visual_rows(&panorama_index, noise);
                (Visual::Dense(panorama.view([bt * tt, VIEWS as i64, d])), applied)
            }
        };
        let (actions, _) = self.visual_rows(&action_index, noise);
        let views = Tensor::from_slice(&views).to_device(self.device);
        Ok(RouteInput {
            actions: (
                actions.view([bt, tt, d]),
                Tensor::from_slice(&action_orientation)
                    .view([bt, tt, ot])
                    .to_device(self.device),
            ),
            panorama: (
                panorama,
                self.orientation_table
                    .index_select(0, &views)
                    .view([bt, tt, VIEWS as i64, ot]),
            ),
            lengths,
            dropout_applied: applied,
            kept: self.kept_index.as_ref().map(Tensor::shallow_clone),
        })
    }

    /// The step input for the episodes `alive` (indices into the environment's batch),
    /// its features perturbed by `noise` (its generator advances), and their teacher
    /// targets.
    pub fn step_input(&self, env: &BatchEnv, alive: &[usize], noise: &mut NoiseState) -> (StepInput, Tensor) {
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
        let (bt, kt, o) = (b as i64, k as i64, self.orientation as i64);
        let views = Tensor::from_slice(&views).to_device(self.device);
        let (panorama_visual, candidate_visual, visual_dropout) =
            self.visual_inputs(&panorama_index, &candidate_index, bt, kt, noise);
        let panorama = (panorama_visual, self.orientation_table.index_select(0, &views));
        let candidates = (
            candidate_visual,
            Tensor::from_slice(&candidate_orientation)
                .view([bt, kt, o])
                .to_device(self.device),
        );
        let input = StepInput {
            visual_dropout,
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

    /// The fused host gather equals gathering rows and multiplying by the separately drawn
    /// mask, across chunk boundaries that split rows and over several threads.
    #[test]
    fn host_gather_with_dropout_equals_gather_then_mask() {
        let dim = 7; // MASK_CHUNK is not a multiple of it: chunks split rows
        let rows = 2 * VIEWS;
        let data: Vec<f32> = (0..rows * dim).map(|i| i as f32 * 0.25 - 3.0).collect();
        let f16: Vec<half::f16> = data.iter().map(|&x| half::f16::from_f32(x)).collect();
        let keys = vec![("s".to_owned(), "a".to_owned()), ("s".to_owned(), "b".to_owned())];
        // Table rows of viewpoint 0 are the store's second viewpoint, and the other way round;
        // row `rows` is the zero row.
        let index: Vec<i64> = (0..(3 * MASK_CHUNK / dim + 5) as i64)
            .map(|i| (i * 31) % (rows as i64 + 1))
            .collect();
        let values = &data;
        let expected_rows: Vec<f32> = index
            .iter()
            .flat_map(|&r| {
                let r = r as usize;
                let from = match r {
                    _ if r == rows => None,
                    _ if r < VIEWS => Some(r + VIEWS),
                    _ => Some(r - VIEWS),
                };
                (0..dim).map(move |c| from.map_or(0.0, |f| values[f * dim + c]))
            })
            .collect();
        let stores = [
            FeatureStore::from_f32(keys.clone(), dim, data.clone()).unwrap(),
            FeatureStore::from_f16(keys, dim, f16).unwrap(),
        ];
        for store in stores {
            let table = HostTable {
                store,
                rows: vec![1, 0],
            };
            assert_eq!(table.gather(&index, dim, None), expected_rows);
            let (mut a, mut b) = (99u64, 99u64);
            let fused = table.gather(&index, dim, Some((&mut a, 0.7)));
            let mask = dropout_mask(&mut b, 0.7, index.len() * dim);
            assert_eq!(a, b, "one draw from the state either way");
            let expected: Vec<f32> = expected_rows.iter().zip(&mask).map(|(v, m)| v * m).collect();
            assert!(
                fused
                    .iter()
                    .zip(&expected)
                    .all(|(x, y)| x.to_bits() == y.to_bits())
            );
            // The keep bits and rows read in place give the fused f32 gather's values.
            if let Some(values) = crate::rows::store_table(&table.store) {
                let mut c = 99u64;
                let bits = keep_bits(index.len() * dim, dim, Some((&mut c, 0.7)), None).unwrap();
                assert_eq!(c, b, "one draw from the state");
                let offsets = Tensor::from_slice(&table.offsets(&index, dim)).view([-1, 1]);
                let rows = Rows::in_store(
                    &values,
                    offsets,
                    Some(Tensor::from_slice(&bits)),
                    dim as i64,
                    (1.0 / 0.7f64) as f32 as f64,
                );
                let read = Vec::<f32>::try_from(rows.dense().view([-1])).unwrap();
                // Equal, bit for bit but for the sign of a dropped negative value's zero.
                assert!(read.iter().zip(&fused).all(|(r, f)| r == f));
            }
        }
    }

    /// A store over the fixture building whose channels 0–1 are a kept `geometry` group
    /// and 2–5 an `objects` group; every value nonzero.
    fn kept_store(f16: bool) -> (tempfile::TempDir, World, FeatureStore) {
        let dir = tempfile::tempdir().unwrap();
        sim::fixture::write_dataset(dir.path()).unwrap();
        let world = World::load(dir.path()).unwrap();
        let keys = world.keys();
        let dim = 6;
        let data: Vec<f32> = (0..keys.len() * VIEWS * dim)
            .map(|i| 1.0 + (i % 7) as f32 * 0.25)
            .collect();
        let store = if f16 {
            FeatureStore::from_f16(keys, dim, data.iter().map(|&x| half::f16::from_f32(x)).collect())
        } else {
            FeatureStore::from_f32(keys, dim, data)
        }
        .unwrap();
        let group = |name: &str, start, len, keep| sim::features::ChannelGroup {
            name: name.into(),
            start,
            len,
            keep,
            names: vec![],
            about: String::new(),
        };
        let channels = sim::features::Channels {
            groups: vec![group("geometry", 0, 2, true), group("objects", 2, 4, false)],
        };
        (dir, world, store.with_channels(channels).unwrap())
    }

    #[test]
    fn dropout_never_touches_kept_channels_and_env_drop_removes_a_class_everywhere() {
        for (f16, on_device) in [(false, false), (true, false), (true, true)] {
            let (_dir, world, store) = kept_store(f16);
            let mut featurizer = Featurizer::new(&store, &world, 4, Device::Cpu).unwrap();
            if on_device {
                featurizer = featurizer.on_device_table();
            }
            assert_eq!(featurizer.kept_channels(), [0, 1]);
            let all: Vec<i64> = (0..=featurizer.zero_row).collect();
            let (clean, _) = featurizer.visual_rows(&all, &mut NoiseState::clean());
            let clean = Vec::<f32>::try_from(clean.view([-1])).unwrap();
            let mut removed = 0;
            for seed in 0..20u64 {
                let mut noise = featurizer.noise(&FeatureNoise::Mask(EnvDropMask::new(seed, 0.5, 6)));
                assert!(featurizer.visual_rows_half(&all[..36], 36, &mut noise).is_none());
                let (rows, applied) = featurizer.visual_rows(&all, &mut noise);
                assert!(applied);
                let rows = Vec::<f32>::try_from(rows.view([-1])).unwrap();
                for c in 0..6 {
                    let column: Vec<(f32, f32)> = rows
                        .iter()
                        .zip(&clean)
                        .skip(c)
                        .step_by(6)
                        .map(|(a, b)| (*a, *b))
                        .collect();
                    if c < 2 {
                        assert!(
                            column.iter().all(|(a, b)| a == b),
                            "seed {seed}: kept channel {c} changed"
                        );
                    } else if column.iter().all(|(a, _)| *a == 0.0) {
                        // A dropped class is gone from every view of every viewpoint.
                        removed += 1;
                    } else {
                        assert!(
                            column.iter().all(|(a, b)| *a == 2.0 * b),
                            "seed {seed}: channel {c} partly dropped"
                        );
                    }
                }
                let mut noise = featurizer.noise(&FeatureNoise::Elementwise { seed, p: 0.5 });
                let (rows, _) = featurizer.visual_rows(&all, &mut noise);
                let rows = Vec::<f32>::try_from(rows.view([-1])).unwrap();
                for (i, (a, b)) in rows.iter().zip(&clean).enumerate() {
                    if i % 6 < 2 {
                        assert_eq!(a, b, "feature dropout touched kept value {i}");
                    } else {
                        assert!(*a == 0.0 || *a == 2.0 * b);
                    }
                }
                assert!(
                    rows.iter().zip(&clean).any(|(a, b)| a != b),
                    "feature dropout dropped nothing"
                );
            }
            assert!((20..60).contains(&removed), "{removed} of 80 class draws removed");
        }
        // The model's own dropout spares them too.
        spare_kept_in_the_models_dropout();
    }

    #[test]
    fn env_drop_removes_a_class_and_what_lies_ahead_of_it_together() {
        let (_dir, world, store) = kept_store(false);
        let group = |name: &str, start, names: &[&str], keep| sim::features::ChannelGroup {
            name: name.into(),
            start,
            len: 2,
            keep,
            names: names.iter().map(|n| n.to_string()).collect(),
            about: String::new(),
        };
        let channels = sim::features::Channels {
            groups: vec![
                group("geometry", 0, &[], true),
                group("objects", 2, &["chair", "sofa"], false),
                group("ahead-objects", 4, &["ahead:sofa", "ahead:chair"], false),
            ],
        };
        assert_eq!(channels.ties(), [(4, 3), (5, 2)]);
        let store = store.with_channels(channels).unwrap();
        let featurizer = Featurizer::new(&store, &world, 4, Device::Cpu).unwrap();
        let all: Vec<i64> = (0..featurizer.zero_row).collect();
        let (clean, _) = featurizer.visual_rows(&all, &mut NoiseState::clean());
        let clean = Vec::<f32>::try_from(clean.view([-1])).unwrap();
        let (mut dropped, mut apart) = (0, 0);
        for seed in 0..40u64 {
            let mask = EnvDropMask::new(seed, 0.5, 6);
            apart += usize::from((mask.values()[2] == 0.0) != (mask.values()[5] == 0.0));
            let mut noise = featurizer.noise(&FeatureNoise::Mask(mask));
            let (rows, _) = featurizer.visual_rows(&all, &mut noise);
            let rows = Vec::<f32>::try_from(rows.view([-1])).unwrap();
            let gone = |c: usize| rows.iter().skip(c).step_by(6).all(|v| *v == 0.0);
            for (ahead, source) in [(4, 3), (5, 2)] {
                assert_eq!(
                    gone(ahead),
                    gone(source),
                    "seed {seed}: channel {ahead} apart from {source}"
                );
                dropped += usize::from(gone(source));
                if !gone(source) {
                    let scaled = rows.iter().zip(&clean).skip(ahead).step_by(6);
                    assert!(scaled.clone().all(|(a, b)| *a == 2.0 * b), "seed {seed}");
                }
            }
        }
        // The untied draws would have split them: the tie did the work.
        assert!(apart > 5 && (20..60).contains(&dropped), "{apart} {dropped}");
    }

    /// `visual`'s values as f32, whichever table they came from.
    fn values_of(visual: &Visual) -> Vec<f32> {
        Vec::<f32>::try_from(visual.dense().contiguous().view([-1])).unwrap()
    }

    #[test]
    fn a_fixed_environment_removes_its_channels_from_every_input_under_any_noise() {
        // Kept channels 0–1 (the f32 gather, host or device table; channel 1 removed, as a
        // kept channel can be) and none (f16 read in place).
        for (kept, f16, on_device) in [
            (true, false, false),
            (true, true, false),
            (true, true, true),
            (false, true, false),
        ] {
            let (_dir, world, mut store) = kept_store(f16);
            if !kept {
                store = FeatureStore::from_f16(store.keys().to_vec(), 6, store.as_f16().unwrap().to_vec())
                    .unwrap();
            }
            let plain = Featurizer::new(&store, &world, 4, Device::Cpu).unwrap();
            let mut fixed = Featurizer::new(&store, &world, 4, Device::Cpu)
                .unwrap()
                .with_environment(EnvDropMask::removing(6, &[1, 3, 5]));
            if on_device {
                fixed = fixed.on_device_table();
            }
            let all: Vec<i64> = (0..36 * 3).collect();
            let (clean, _) = plain.visual_rows(&all, &mut NoiseState::clean());
            let clean = Vec::<f32>::try_from(clean.view([-1])).unwrap();
            let check = |rows: &[f32], scale: &dyn Fn(usize) -> Option<f32>| {
                for (i, (a, b)) in rows.iter().zip(&clean).enumerate() {
                    let c = i % 6;
                    if c == 1 || c == 3 || c == 5 {
                        assert_eq!(*a, 0.0, "removed channel {c} shown at value {i}");
                    } else if let Some(s) = scale(c) {
                        assert_eq!(*a, s * b, "channel {c} at value {i}");
                    }
                }
            };
            let (rows, applied) = fixed.visual_rows(&all, &mut NoiseState::clean());
            assert!(applied);
            check(&Vec::<f32>::try_from(rows.view([-1])).unwrap(), &|_| Some(1.0));
            // Read in place where the store allows it: the same values.
            let half = fixed.visual_rows_half(&all, 36, &mut NoiseState::clean());
            assert_eq!(half.is_some(), f16 && !kept && !on_device);
            if let Some((visual, _)) = half {
                check(&values_of(&visual), &|_| Some(1.0));
            }
            // Under a draw of environmental dropout: the draw's values, and the removal.
            let draw = EnvDropMask::new(4, 0.5, 6);
            let mut noise = fixed.noise(&FeatureNoise::Mask(draw.clone()));
            let (rows, _) = fixed.visual_rows(&all, &mut noise);
            let spared = if kept { draw.sparing(&[0, 1]) } else { draw.clone() };
            check(&Vec::<f32>::try_from(rows.view([-1])).unwrap(), &|c| {
                Some(spared.values()[c])
            });
            if !kept && !on_device {
                let mut noise = fixed.noise(&FeatureNoise::Mask(draw.clone()));
                let (visual, _) = fixed.visual_rows_half(&all, 36, &mut noise).unwrap();
                check(&values_of(&visual), &|c| Some(draw.values()[c]));
            }
            // Under feature dropout: each value dropped or scaled, the removed ones zero.
            let mut noise = fixed.noise(&FeatureNoise::Elementwise { seed: 9, p: 0.5 });
            let (rows, _) = fixed.visual_rows(&all, &mut noise);
            check(&Vec::<f32>::try_from(rows.view([-1])).unwrap(), &|_| None);
        }
        let a = EnvDropMask::new(1, 0.5, 8);
        let both = a.then(&EnvDropMask::removing(8, &[0]));
        assert_eq!(both.values()[0], 0.0);
        assert_eq!(&both.values()[1..], &a.values()[1..]);
        assert_eq!(both.p, 0.5);
    }

    fn spare_kept_in_the_models_dropout() {
        let x = Tensor::ones([3, 5, 6], (Kind::Float, Device::Cpu));
        let noise = Noise::new(3);
        let kept = Tensor::from_slice(&[0i64, 1]);
        let y = crate::layers::spare(noise.dropout(&x, 0.5), &x, Some(&kept));
        assert!(y.narrow(2, 0, 2).equal(&x.narrow(2, 0, 2)));
        let rest = Vec::<f32>::try_from(y.narrow(2, 2, 4).contiguous().view([-1])).unwrap();
        assert!(rest.contains(&0.0) && rest.iter().all(|&v| v == 0.0 || v == 2.0));
    }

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

    #[test]
    fn sampling_follows_the_probabilities_and_skips_padding() {
        let probs = [0.2f32, 0.0, 0.8, 0.5];
        let mut state = 7;
        let mut counts = [0usize; 3];
        for _ in 0..100_000 {
            counts[sample_row(&probs, 3, &mut state)] += 1;
        }
        assert_eq!(counts[1], 0, "zero mass is never drawn");
        let share = counts[2] as f64 / 100_000.0;
        assert!((share - 0.8).abs() < 0.01, "share {share}");
        // u above a sum that rounding left short of 1 falls on the last entry with mass.
        assert_eq!(sample_row(&[0.0, 0.0], 2, &mut state), 1);
        assert_eq!(sample_row(&[0.5, 0.0], 2, &mut 0), 0);
    }
}
