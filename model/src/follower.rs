//! The follower of the paper §3.2: an embedding and Bi-LSTM encoder over the instruction
//! and an attentive LSTM decoder over panoramic views. At step t (equations 3–9):
//!
//! ```text
//! α_t = softmax_i(f_{t,i}ᵀ W_F h̃_{t−1})          attention over the 36 views
//! f̃_t = Σ_i α_{t,i} f_{t,i}
//! h_t = LSTM([f̃_t; ã_{t−1}], (h̃_{t−1}, c_{t−1}))  fed with the instruction-aware h̃
//! β_t = softmax_j(u_jᵀ W_U h_t);  ũ_t = Σ_j β_{t,j} u_j
//! h̃_t = tanh(W [ũ_t; h_t])
//! p_t(a_k) = softmax_k(g_{t,k}ᵀ W_G h̃_t)         masked to real candidates and stop
//! ```
//! Attention scores are computed as f·(W h), never (f W)·h. The critic reads h̃_t.
//! Feature dropout applies to the visual dimensions of view and candidate features
//! only; dropout elsewhere. Training steps take a [`Noise`] (seeded dropout masks);
//! without one the model runs deterministically (evaluation, serving).

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, RNN};
use tch::{Kind, Tensor};

use crate::batch::Noise;

/// Every size of the follower; travels with its checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FollowerConfig {
    pub vocab_size: i64,
    pub word_embedding: i64,
    /// Encoder LSTM size per direction (context size is twice this).
    pub encoder_hidden: i64,
    /// Decoder LSTM size.
    pub hidden: i64,
    pub action_embedding: i64,
    /// Visual feature size D.
    pub feature_dim: i64,
    /// Orientation feature size (a multiple of 4).
    pub orientation: i64,
    pub dropout: f64,
    pub feature_dropout: f64,
}

impl FollowerConfig {
    /// The paper's sizes for a vocabulary and a visual feature size.
    pub fn paper(vocab_size: i64, feature_dim: i64) -> FollowerConfig {
        FollowerConfig {
            vocab_size,
            word_embedding: 256,
            encoder_hidden: 256,
            hidden: 512,
            action_embedding: 64,
            feature_dim,
            orientation: 128,
            dropout: 0.5,
            feature_dropout: 0.3,
        }
    }
    /// Values per view or candidate: D + orientation.
    pub fn feature_width(&self) -> i64 {
        self.feature_dim + self.orientation
    }
}

/// The encoded instruction.
#[derive(Debug)]
pub struct Context {
    /// `[B, L, 2·encoder_hidden]`.
    pub words: Tensor,
    /// `[B, L]`, true at padding.
    pub padding: Tensor,
}

/// The decoder's recurrent state: the instruction-aware h̃ and the LSTM cell.
#[derive(Debug)]
pub struct DecoderState {
    pub h_tilde: Tensor,
    pub cell: Tensor,
}

/// What one step sees, as tensors on the model's device.
#[derive(Debug)]
pub struct StepInput {
    /// `[B, O]`: orientation feature of the agent's current heading and elevation.
    pub previous_action: Tensor,
    /// `[B, 36, D]` visual and `[B, 36, O]` orientation features of the views. The two
    /// parts of a view's feature f = [visual; orientation] are kept apart so that
    /// dropout touches only the visual part and nothing copies the panorama to join them.
    pub panorama: (Tensor, Tensor),
    /// `[B, K, D]` and `[B, K, O]`: candidates, then the all-zero stop candidate, then
    /// padding.
    pub candidates: (Tensor, Tensor),
    /// `[B, K]`, true for real candidates and stop.
    pub candidate_mask: Tensor,
    /// How feature dropout reaches the visual dimensions in training steps.
    pub visual_dropout: VisualDropout,
}

/// Feature dropout of a step's visual features (training steps only; evaluation ignores it).
#[derive(Debug)]
pub enum VisualDropout {
    /// Draw it from the step's [`Noise`].
    FromNoise,
    /// Multiply by these masks (0 or 1/(1−p)): `[B, 36, D]` and `[B, K, D]`.
    Masks(Tensor, Tensor),
    /// The featurizer has applied it already.
    Applied,
}

/// The paper's follower, its layers named so checkpoint keys mirror the struct.
#[derive(Debug)]
pub struct Follower {
    config: FollowerConfig,
    embedding: nn::Embedding,
    encoder_forward: nn::LSTM,
    encoder_backward: nn::LSTM,
    encoder_to_decoder: nn::Linear,
    action_embedding: nn::Linear,
    decoder: LstmCell,
    view_attention: nn::Linear,
    word_attention: nn::Linear,
    attention_out: nn::Linear,
    candidate_attention: nn::Linear,
    critic_hidden: nn::Linear,
    critic_out: nn::Linear,
}

/// PyTorch's default initialisation: uniform in ±1/√`fan`.
fn uniform(fan: i64) -> nn::Init {
    let bound = 1.0 / (fan as f64).sqrt();
    nn::Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// A linear layer initialised as PyTorch initialises one (the paper's code relies on it):
/// weight and bias uniform in ±1/√fan_in. tch's default weight bound is √6 times larger,
/// which makes the bilinear candidate scores start far too confident.
fn linear(p: nn::Path, input: i64, output: i64, bias: bool) -> nn::Linear {
    let init = uniform(input);
    nn::linear(
        p,
        input,
        output,
        nn::LinearConfig {
            ws_init: init,
            bs_init: Some(init),
            bias,
        },
    )
}

/// A batch-first LSTM initialised as PyTorch's: every weight and bias uniform in ±1/√hidden.
fn lstm(p: nn::Path, input: i64, hidden: i64) -> nn::LSTM {
    let init = uniform(hidden);
    nn::lstm(
        p,
        input,
        hidden,
        nn::RNNConfig {
            batch_first: true,
            w_ih_init: init,
            w_hh_init: init,
            b_ih_init: Some(init),
            b_hh_init: Some(init),
            ..Default::default()
        },
    )
}

/// One LSTM cell, stepped with ATen's `lstm_cell` (two matrix products and the gates).
/// `nn::LSTM::step` runs a whole-sequence RNN kernel for one step, which re-lays out the
/// weights on every call; this is the same function with the same parameter names
/// (`weight_ih_l0`, `weight_hh_l0`, `bias_ih_l0`, `bias_hh_l0`), so checkpoints match.
#[derive(Debug)]
struct LstmCell {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
}

impl LstmCell {
    /// Initialised as PyTorch's: every weight and bias uniform in ±1/√hidden.
    fn new(p: nn::Path, input: i64, hidden: i64) -> LstmCell {
        let init = uniform(hidden);
        LstmCell {
            w_ih: p.var("weight_ih_l0", &[4 * hidden, input], init),
            w_hh: p.var("weight_hh_l0", &[4 * hidden, hidden], init),
            b_ih: p.var("bias_ih_l0", &[4 * hidden], init),
            b_hh: p.var("bias_hh_l0", &[4 * hidden], init),
        }
    }

    /// `(h, c)` after reading `x`.
    fn step(&self, x: &Tensor, h: &Tensor, c: &Tensor) -> (Tensor, Tensor) {
        x.lstm_cell(
            &[h, c],
            &self.w_ih,
            &self.w_hh,
            Some(&self.b_ih),
            Some(&self.b_hh),
        )
    }
}

/// Dropout with `noise`'s seeded masks in training; the identity without noise.
fn drop(x: &Tensor, p: f64, noise: Option<&Noise>) -> Tensor {
    match noise {
        Some(n) => n.dropout(x, p),
        None => x.shallow_clone(),
    }
}

/// Dot-product attention scores `keys · (W query)`: `[B, N]`.
fn scores(keys: &Tensor, projected_query: &Tensor) -> Tensor {
    keys.bmm(&projected_query.unsqueeze(2)).squeeze_dim(2)
}

impl Follower {
    pub fn new(p: &nn::Path, config: FollowerConfig) -> Follower {
        let c = &config;
        let context = 2 * c.encoder_hidden;
        let width = c.feature_width();
        Follower {
            embedding: nn::embedding(
                p / "embedding",
                c.vocab_size,
                c.word_embedding,
                Default::default(),
            ),
            encoder_forward: lstm(p / "encoder_forward", c.word_embedding, c.encoder_hidden),
            encoder_backward: lstm(p / "encoder_backward", c.word_embedding, c.encoder_hidden),
            encoder_to_decoder: linear(p / "encoder_to_decoder", context, c.hidden, true),
            action_embedding: linear(p / "action_embedding", c.orientation, c.action_embedding, true),
            decoder: LstmCell::new(p / "decoder", width + c.action_embedding, c.hidden),
            view_attention: linear(p / "view_attention", c.hidden, width, false),
            word_attention: linear(p / "word_attention", c.hidden, context, false),
            attention_out: linear(p / "attention_out", context + c.hidden, c.hidden, false),
            candidate_attention: linear(p / "candidate_attention", c.hidden, width, false),
            critic_hidden: linear(p / "critic_hidden", c.hidden, c.hidden, true),
            critic_out: linear(p / "critic_out", c.hidden, 1, true),
            config,
        }
    }

    pub fn config(&self) -> &FollowerConfig {
        &self.config
    }

    /// Encodes `tokens` (`[B, L]`, right-padded) of lengths `lengths` (`[B]`, ≥ 1). The
    /// backward direction reads each instruction's own words in reverse, as a packed
    /// sequence would, so padding never reaches a real position. Large batches are
    /// encoded in groups of similar length (sorted), each padded only to its own longest
    /// instruction: the same result for a fraction of the padded work.
    pub fn encode(
        &self,
        tokens: &Tensor,
        lengths: &Tensor,
        noise: Option<&Noise>,
    ) -> (Context, DecoderState) {
        const GROUP: i64 = 16;
        let (batch, max_len) = tokens.size2().expect("tokens are [B, L]");
        if batch <= GROUP {
            return self.encode_group(tokens, lengths, noise);
        }
        let device = tokens.device();
        let order = lengths.argsort(0, true);
        let sorted_lengths =
            Vec::<i64>::try_from(lengths.index_select(0, &order).to_device(tch::Device::Cpu))
                .expect("lengths");
        let mut words = Vec::new();
        let mut paddings = Vec::new();
        let mut h = Vec::new();
        let mut c = Vec::new();
        let mut start = 0;
        while start < batch {
            let n = GROUP.min(batch - start);
            let index = order.narrow(0, start, n);
            let group_len = sorted_lengths[start as usize];
            let group_tokens = tokens.index_select(0, &index).narrow(1, 0, group_len);
            let (context, state) = self.encode_group(&group_tokens, &lengths.index_select(0, &index), noise);
            let pad = max_len - group_len;
            words.push(if pad > 0 {
                context.words.constant_pad_nd([0, 0, 0, pad])
            } else {
                context.words
            });
            paddings.push(if pad > 0 {
                Tensor::cat(
                    &[context.padding, Tensor::ones([n, pad], (Kind::Bool, device))],
                    1,
                )
            } else {
                context.padding
            });
            h.push(state.h_tilde);
            c.push(state.cell);
            start += n;
        }
        let inverse = order.argsort(0, false);
        let gather = |parts: Vec<Tensor>| Tensor::cat(&parts, 0).index_select(0, &inverse.to_device(device));
        (
            Context {
                words: gather(words),
                padding: gather(paddings),
            },
            DecoderState {
                h_tilde: gather(h),
                cell: gather(c),
            },
        )
    }

    fn encode_group(
        &self,
        tokens: &Tensor,
        lengths: &Tensor,
        noise: Option<&Noise>,
    ) -> (Context, DecoderState) {
        let (batch, max_len) = tokens.size2().expect("tokens are [B, L]");
        let device = tokens.device();
        let positions = Tensor::arange(max_len, (Kind::Int64, device))
            .unsqueeze(0)
            .expand([batch, max_len], false);
        let lengths = lengths.unsqueeze(1);
        let padding = positions.ge_tensor(&lengths);
        // reversed[b, j] = len_b − 1 − j inside the instruction, j beyond it.
        let reversed = (&lengths - 1 - &positions).where_self(&padding.logical_not(), &positions);
        let embedded = drop(&self.embedding.forward(tokens), self.config.dropout, noise);
        let (forward, _) = self.encoder_forward.seq(&embedded);
        let index = reversed
            .unsqueeze(2)
            .expand([batch, max_len, self.config.word_embedding], false);
        let (backward_reversed, _) = self.encoder_backward.seq(&embedded.gather(1, &index, false));
        let index_h = reversed
            .unsqueeze(2)
            .expand([batch, max_len, self.config.encoder_hidden], false);
        let backward = backward_reversed.gather(1, &index_h, false);
        let words = Tensor::cat(&[&forward, &backward], 2);
        // Final states: forward at the last word, backward at the first.
        let last = (&lengths - 1)
            .unsqueeze(2)
            .expand([batch, 1, 2 * self.config.encoder_hidden], false);
        let summary = Tensor::cat(
            &[
                words
                    .gather(1, &last, false)
                    .squeeze_dim(1)
                    .narrow(1, 0, self.config.encoder_hidden),
                backward.select(1, 0),
            ],
            1,
        );
        let h_tilde = self.encoder_to_decoder.forward(&summary).tanh();
        let cell = Tensor::zeros([batch, self.config.hidden], (Kind::Float, device));
        let words = drop(&words, self.config.dropout, noise);
        (Context { words, padding }, DecoderState { h_tilde, cell })
    }

    /// Feature dropout on visual features, with `mask` (0 or 1/(1−p) per value) when given.
    fn drop_visual(
        &self,
        visual: &Tensor,
        how: &VisualDropout,
        part: usize,
        noise: Option<&Noise>,
    ) -> Tensor {
        match (noise, how) {
            (None, _) | (Some(_), VisualDropout::Applied) => visual.shallow_clone(),
            (Some(_), VisualDropout::Masks(panorama, candidates)) => visual * [panorama, candidates][part],
            (Some(n), VisualDropout::FromNoise) => n.dropout(visual, self.config.feature_dropout),
        }
    }

    /// Scores `[B, N]` of features f = [visual; orientation] against a projected query
    /// q = [q_v; q_o]: f·q = visual·q_v + orientation·q_o.
    fn split_scores(&self, visual: &Tensor, orientation: &Tensor, query: &Tensor) -> Tensor {
        let (d, o) = (self.config.feature_dim, self.config.orientation);
        scores(visual, &query.narrow(1, 0, d)) + scores(orientation, &query.narrow(1, d, o))
    }

    /// One decoder step: the new state and the masked candidate logits `[B, K]`.
    pub fn step(
        &self,
        context: &Context,
        state: &DecoderState,
        input: &StepInput,
        noise: Option<&Noise>,
    ) -> (DecoderState, Tensor) {
        let d = self.config.dropout;
        let action = drop(
            &self.action_embedding.forward(&input.previous_action).tanh(),
            d,
            noise,
        );
        let visual = self.drop_visual(&input.panorama.0, &input.visual_dropout, 0, noise);
        let orientation = &input.panorama.1;
        let query = self.view_attention.forward(&drop(&state.h_tilde, d, noise));
        let alpha = self
            .split_scores(&visual, orientation, &query)
            .softmax(1, Kind::Float)
            .unsqueeze(1);
        let attended_visual = alpha.bmm(&visual).squeeze_dim(1);
        let attended_orientation = alpha.bmm(orientation).squeeze_dim(1);
        let lstm_input = Tensor::cat(&[&attended_visual, &attended_orientation, &action], 1);
        let (h, cell) = self.decoder.step(&lstm_input, &state.h_tilde, &state.cell);
        let h_drop = drop(&h, d, noise);
        let word_scores = scores(&context.words, &self.word_attention.forward(&h_drop))
            .masked_fill(&context.padding, f64::NEG_INFINITY);
        let beta = word_scores.softmax(1, Kind::Float);
        let attended_words = beta.unsqueeze(1).bmm(&context.words).squeeze_dim(1);
        let h_tilde = self
            .attention_out
            .forward(&Tensor::cat(&[&attended_words, &h_drop], 1))
            .tanh();
        let candidate_visual = self.drop_visual(&input.candidates.0, &input.visual_dropout, 1, noise);
        let query = self.candidate_attention.forward(&drop(&h_tilde, d, noise));
        let logits = self
            .split_scores(&candidate_visual, &input.candidates.1, &query)
            .masked_fill(&input.candidate_mask.logical_not(), f64::NEG_INFINITY);
        (DecoderState { h_tilde, cell }, logits)
    }

    /// The critic's value of a state, `[B]`.
    pub fn value(&self, h_tilde: &Tensor, noise: Option<&Noise>) -> Tensor {
        let hidden = self.critic_hidden.forward(h_tilde).relu();
        self.critic_out
            .forward(&drop(&hidden, self.config.dropout, noise))
            .squeeze_dim(1)
    }
}
