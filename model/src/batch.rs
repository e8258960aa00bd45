//! From the world's observations (indices) to the follower's input tensors: tokens,
//! panoramas `[B, 36, D + O]`, candidates `[B, K, D + O]` with the all-zero stop
//! candidate after the real ones, masks and teacher targets.

use sim::env::Observation;
use sim::features::{FeatureStore, PanoramaGather};
use sim::panorama::{VIEWS, orientation_feature};
use sim::{BatchEnv, ViewIndex};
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
    let max_len = encoded.iter().map(Vec::len).max().unwrap_or(1);
    let mut flat = Vec::with_capacity(encoded.len() * max_len);
    for e in &encoded {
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

/// Builds step inputs from a batch environment and a feature store, reusing its buffers.
#[derive(Debug)]
pub struct Featurizer {
    gather: PanoramaGather,
    orientation: usize,
    panorama: Vec<f32>,
    candidates: Vec<f32>,
}

impl Featurizer {
    pub fn new(gather: PanoramaGather, orientation: usize) -> Featurizer {
        Featurizer {
            gather,
            orientation,
            panorama: Vec::new(),
            candidates: Vec::new(),
        }
    }

    pub fn width(&self) -> usize {
        self.gather.width()
    }

    /// The step input for the environment's current observations, and the teacher
    /// targets `[B]` ([`IGNORE`] for finished episodes).
    pub fn step_input(
        &mut self,
        env: &BatchEnv,
        store: &FeatureStore,
        device: Device,
    ) -> (StepInput, Tensor) {
        let observations: &[Observation] = env.observations();
        let batch = observations.len();
        let width = self.width();
        let dim = width - self.orientation;
        self.panorama.resize(batch * VIEWS * width, 0.0);
        self.gather.gather(store, observations, &mut self.panorama);
        let k = observations
            .iter()
            .map(|o| o.candidate_count as usize + 1)
            .max()
            .unwrap_or(1);
        self.candidates.clear();
        self.candidates.resize(batch * k * width, 0.0);
        let mut mask = vec![false; batch * k];
        let mut previous = vec![0.0f32; batch * self.orientation];
        let mut teacher = Vec::with_capacity(batch);
        for (i, o) in observations.iter().enumerate() {
            let row = self.gather.row(o.global);
            for (j, c) in env.candidates(i).iter().enumerate() {
                let slot = &mut self.candidates[(i * k + j) * width..(i * k + j + 1) * width];
                store.read_view(row, c.view.index(), &mut slot[..dim]);
                orientation_feature(c.rel_heading(o.view), c.elevation, &mut slot[dim..]);
                mask[i * k + j] = true;
            }
            mask[i * k + o.candidate_count as usize] = true; // stop
            let view: ViewIndex = o.view;
            orientation_feature(
                view.heading(),
                view.elevation(),
                &mut previous[i * self.orientation..(i + 1) * self.orientation],
            );
            teacher.push(if o.done { IGNORE } else { o.teacher as i64 });
        }
        let (b, k, w) = (batch as i64, k as i64, width as i64);
        let input = StepInput {
            previous_action: Tensor::from_slice(&previous)
                .view([b, self.orientation as i64])
                .to_device(device),
            panorama: Tensor::from_slice(&self.panorama)
                .view([b, VIEWS as i64, w])
                .to_device(device),
            candidates: Tensor::from_slice(&self.candidates)
                .view([b, k, w])
                .to_device(device),
            candidate_mask: Tensor::from_slice(&mask).view([b, k]).to_device(device),
        };
        (
            input,
            Tensor::from_slice(&teacher)
                .to_device(device)
                .to_kind(Kind::Int64),
        )
    }
}
