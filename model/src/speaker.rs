//! The speaker of the paper §3.3.3: it reads a route and writes its instruction.
//!
//! ```text
//! r_1..T   = Bi-LSTM over the taken actions' features g_t = [visual; orientation]
//! γ_{t,i}  = softmax_i(f_{t,i}ᵀ W r_t);  f̃_t = Σ_i γ_{t,i} f_{t,i}     36 views at step t
//! c_1..T   = Bi-LSTM over tanh(W' [f̃_t; r_t])                          the context
//! h_k      = LSTM(embed(w_{k−1}), h_{k−1})                               the word decoder
//! δ_k      = softmax_t(c_tᵀ W_C h_k);  h̃_k = tanh(W_O [Σ_t δ_{k,t} c_t; h_k])
//! p(w_k)   = softmax(W_P h̃_k)
//! ```
//! Sizes and regularisation as the released code: word embedding 256, LSTMs 512 (256 per
//! direction in the encoders), dropout 0.6, feature dropout 0.3 on visual dimensions only,
//! at most 120 decoded words. Decoding is greedy, sampled (temperature, seeded on the
//! host) or beam search; every decode is batched over its routes.

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::batch::{Noise, sample_row};
use crate::layers::{BiLstm, LstmCell, drop, linear, lstm_gates, pad_steps, padding_mask};
use crate::rows::Visual;
use crate::vocab::{BOS, EOS, PAD};

/// Every size of the speaker; travels with its checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpeakerConfig {
    pub vocab_size: i64,
    pub word_embedding: i64,
    /// LSTM size (each encoder direction has half).
    pub hidden: i64,
    /// Visual feature size D.
    pub feature_dim: i64,
    /// Orientation feature size (a multiple of 4).
    pub orientation: i64,
    pub dropout: f64,
    pub feature_dropout: f64,
    /// Most words a decode writes (`<EOS>` excluded).
    pub max_words: usize,
}

impl SpeakerConfig {
    /// Small sizes, for tests and quick trials: 32-d words, a 64-d LSTM; the paper's
    /// architecture, orientation features, dropouts and instruction length.
    pub fn small(vocab_size: i64, feature_dim: i64) -> SpeakerConfig {
        SpeakerConfig {
            word_embedding: 32,
            hidden: 64,
            ..SpeakerConfig::paper(vocab_size, feature_dim)
        }
    }

    /// Larger than the paper's (not its model): 1,024-d LSTMs, the paper's word size.
    pub fn large(vocab_size: i64, feature_dim: i64) -> SpeakerConfig {
        SpeakerConfig {
            hidden: 1024,
            ..SpeakerConfig::paper(vocab_size, feature_dim)
        }
    }

    /// The paper's sizes for a vocabulary and a visual feature size.
    pub fn paper(vocab_size: i64, feature_dim: i64) -> SpeakerConfig {
        SpeakerConfig {
            vocab_size,
            word_embedding: 256,
            hidden: 512,
            feature_dim,
            orientation: 128,
            dropout: 0.6,
            feature_dropout: 0.3,
            max_words: 120,
        }
    }
}

/// A route to describe: a scan, its viewpoints (local indices; consecutive ones must be
/// neighbours) and the starting heading in radians.
#[derive(Debug, Clone, PartialEq)]
pub struct RouteWalk {
    pub scan: u32,
    pub path: Vec<u32>,
    pub heading: f64,
}

impl From<&sim::dataset::Route> for RouteWalk {
    fn from(r: &sim::dataset::Route) -> RouteWalk {
        RouteWalk {
            scan: r.scan,
            path: r.path.clone(),
            heading: r.heading,
        }
    }
}

/// The speaker's input, built by [`crate::batch::Featurizer::route_input`]: `T` steps per
/// route (its viewpoints; the last takes the stop candidate), right-padded.
#[derive(Debug)]
pub struct RouteInput {
    /// `[B, T, D]` visual and `[B, T, O]` orientation features of each step's action.
    pub actions: (Tensor, Tensor),
    /// `[B·T, 36, D]` and `[B, T, 36, O]`: the views around the agent at each step (the
    /// visual part f16 from an f16 host store, see [`Visual`]).
    pub panorama: (Visual, Tensor),
    /// Steps per route.
    pub lengths: Vec<i64>,
    /// Feature dropout or an environment mask was applied when the features were built,
    /// so the speaker draws none of its own (the released code's `already_dropfeat`).
    pub dropout_applied: bool,
    /// The store's never-dropped channels as an index tensor, which the speaker's own
    /// feature dropout spares.
    pub kept: Option<Tensor>,
}

/// The encoded route: context states `[B, T, H]` and their padding `[B, T]`.
#[derive(Debug)]
pub struct RouteContext {
    pub states: Tensor,
    pub padding: Tensor,
}

impl RouteContext {
    /// The routes of `parts` in one context, in order, each padded to the longest.
    pub fn cat(parts: &[RouteContext]) -> RouteContext {
        let steps = parts.iter().map(|p| p.states.size()[1]).max().unwrap_or(0);
        let all = |part: fn(&RouteContext) -> &Tensor, value: f64| {
            Tensor::cat(
                &parts
                    .iter()
                    .map(|p| pad_steps(part(p), steps, value))
                    .collect::<Vec<_>>(),
                0,
            )
        };
        RouteContext {
            states: all(|p| &p.states, 0.0),
            padding: all(|p| &p.padding, 1.0),
        }
    }
}

/// Words a trained speaker's decode typically writes (R2R instructions average 29).
const TYPICAL_WORDS: i64 = 30;

/// A decode's per-step weights, see [`Speaker::decoder_for`].
struct StepWeights {
    /// `[V, 4H]`: each word's input gates with both biases, when built.
    words: Option<Tensor>,
    /// `b_ih + b_hh`, for steps without the word table.
    bias: Tensor,
    /// `[N, T, H]` attention keys and values of the context states.
    keys: Tensor,
    values: Tensor,
    /// `W_O2ᵀ` and `W_hhᵀ`, contiguous.
    out_hidden: Tensor,
    hh: Tensor,
    padding: Tensor,
}

impl StepWeights {
    /// The weights of the decodes of rows `index` of the context.
    fn select(&self, index: &Tensor) -> StepWeights {
        StepWeights {
            words: self.words.as_ref().map(Tensor::shallow_clone),
            bias: self.bias.shallow_clone(),
            keys: self.keys.index_select(0, index),
            values: self.values.index_select(0, index),
            out_hidden: self.out_hidden.shallow_clone(),
            hh: self.hh.shallow_clone(),
            padding: self.padding.index_select(0, index),
        }
    }
}

/// How to choose words.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decoding {
    Greedy,
    /// Sample from softmax(logits / temperature), seeded on the host.
    Sample {
        temperature: f64,
        seed: u64,
    },
    /// Beam search of this width; the hypothesis of highest total log-probability wins.
    Beam(usize),
}

/// A written instruction: its words (vocabulary indices, `<EOS>` excluded) and their total
/// log-probability under the speaker.
#[derive(Debug, Clone, PartialEq)]
pub struct Written {
    pub tokens: Vec<i64>,
    pub log_prob: f64,
}

/// The paper's speaker, its layers named so checkpoint keys mirror the struct.
#[derive(Debug)]
pub struct Speaker {
    config: SpeakerConfig,
    route_encoder: BiLstm,
    view_attention: nn::Linear,
    view_attention_out: nn::Linear,
    context_encoder: BiLstm,
    embedding: nn::Embedding,
    decoder: LstmCell,
    word_attention: nn::Linear,
    word_attention_out: nn::Linear,
    projection: nn::Linear,
}

impl Speaker {
    pub fn new(p: &nn::Path, config: SpeakerConfig) -> Speaker {
        let c = &config;
        let width = c.feature_dim + c.orientation;
        let half = c.hidden / 2;
        Speaker {
            route_encoder: BiLstm::new(p / "route_forward", p / "route_backward", width, half),
            view_attention: linear(p / "view_attention", c.hidden, width, false),
            view_attention_out: linear(p / "view_attention_out", width + c.hidden, c.hidden, false),
            context_encoder: BiLstm::new(p / "context_forward", p / "context_backward", c.hidden, half),
            embedding: nn::embedding(
                p / "embedding",
                c.vocab_size,
                c.word_embedding,
                Default::default(),
            ),
            decoder: LstmCell::new(p / "decoder", c.word_embedding, c.hidden),
            word_attention: linear(p / "word_attention", c.hidden, c.hidden, false),
            word_attention_out: linear(p / "word_attention_out", 2 * c.hidden, c.hidden, false),
            projection: linear(p / "projection", c.hidden, c.vocab_size, true),
            config,
        }
    }

    pub fn config(&self) -> &SpeakerConfig {
        &self.config
    }

    /// Visual features with the speaker's own feature dropout, unless already applied.
    fn drop_visual(&self, visual: &Tensor, route: &RouteInput, noise: Option<&Noise>) -> Tensor {
        if route.dropout_applied {
            visual.shallow_clone()
        } else {
            crate::layers::spare(
                drop(visual, self.config.feature_dropout, noise),
                visual,
                route.kept.as_ref(),
            )
        }
    }

    /// Encodes routes: the route Bi-LSTM, attention over each step's views, the context
    /// Bi-LSTM.
    pub fn encode(&self, route: &RouteInput, noise: Option<&Noise>) -> RouteContext {
        let d = self.config.dropout;
        let (batch, steps, dim) = route.actions.0.size3().expect("[B, T, D]");
        let o = self.config.orientation;
        let actions = Tensor::cat(
            &[
                self.drop_visual(&route.actions.0, route, noise),
                route.actions.1.shallow_clone(),
            ],
            2,
        );
        let (states, _) = self.route_encoder.run(&actions, &route.lengths);
        let states = drop(&states, d, noise);
        let n = batch * steps;
        // Dropout the speaker draws itself needs the f32 values; otherwise f16 stays f16.
        let own_dropout = !route.dropout_applied && noise.is_some();
        let visual = match (&route.panorama.0, own_dropout) {
            (Visual::Rows(rows), false) => Visual::Rows(rows.shallow_clone()),
            (visual, _) => Visual::Dense(self.drop_visual(&visual.dense(), route, noise)),
        };
        let orientation = route.panorama.1.view([n, 36, o]);
        let query = self.view_attention.forward(&states.view([n, -1]));
        let q = query.split_with_sizes([dim, o], 1);
        let weights =
            (visual.dot(&q[0]) + orientation.bmm(&q[1].unsqueeze(2)).squeeze_dim(2)).softmax(1, Kind::Float);
        let attended = Tensor::cat(
            &[
                visual.mix(&weights),
                weights.unsqueeze(1).bmm(&orientation).squeeze_dim(1),
                states.view([n, -1]),
            ],
            1,
        );
        let attended = self
            .view_attention_out
            .forward(&attended)
            .tanh()
            .view([batch, steps, -1]);
        let (context, _) = self
            .context_encoder
            .run(&drop(&attended, d, noise), &route.lengths);
        RouteContext {
            states: drop(&context, d, noise),
            padding: padding_mask(&route.lengths, steps, route.actions.0.device()),
        }
    }

    /// Word logits `[B, L, V]` from decoder outputs `[B, L, H]`: attention over the route
    /// context, then the projection.
    fn word_logits(&self, outputs: &Tensor, context: &RouteContext, noise: Option<&Noise>) -> Tensor {
        let query = self.word_attention.forward(outputs);
        let weights = query
            .bmm(&context.states.transpose(1, 2))
            .masked_fill(&context.padding.unsqueeze(1), f64::NEG_INFINITY)
            .softmax(2, Kind::Float);
        let attended = weights.bmm(&context.states);
        let h_tilde = self
            .word_attention_out
            .forward(&Tensor::cat(&[&attended, outputs], 2))
            .tanh();
        self.projection
            .forward(&drop(&h_tilde, self.config.dropout, noise))
    }

    /// Teacher forcing: logits `[B, L, V]` of each instruction's tokens (`[B, L]`, ending
    /// in `<EOS>`, right-padded) given `<BOS>` and the tokens before.
    pub fn teacher_forced(&self, context: &RouteContext, tokens: &Tensor, noise: Option<&Noise>) -> Tensor {
        let batch = tokens.size()[0];
        let bos = Tensor::full([batch, 1], BOS, (Kind::Int64, tokens.device()));
        let previous = Tensor::cat(&[&bos, &tokens.narrow(1, 0, tokens.size()[1] - 1)], 1);
        let embedded = drop(&self.embedding.forward(&previous), self.config.dropout, noise);
        let outputs = drop(&self.decoder.sequence(&embedded), self.config.dropout, noise);
        self.word_logits(&outputs, context, noise)
    }

    /// Each instruction's mean log-probability per token under teacher forcing (tokens
    /// `[B, L]` ending in `<EOS>`, right-padded with `<PAD>`), without dropout: the
    /// speaker's score of a route for an instruction (the released beam search's
    /// averaged `speaker_scores`).
    pub fn mean_log_probs(&self, context: &RouteContext, tokens: &Tensor) -> Vec<f64> {
        tch::no_grad(|| {
            let log_probs = self
                .teacher_forced(context, tokens, None)
                .log_softmax(2, Kind::Float)
                .gather(2, &tokens.unsqueeze(2), false)
                .squeeze_dim(2);
            let real = tokens.ne(PAD).to_kind(Kind::Float);
            let mean = (log_probs * &real).sum_dim_intlist(1, false, Kind::Float)
                / real.sum_dim_intlist(1, false, Kind::Float);
            Vec::<f64>::try_from(mean.to_kind(Kind::Double).to_device(Device::Cpu)).expect("scores")
        })
    }

    /// The teacher-forced loss (mean cross-entropy over real target tokens, as the
    /// released code's `CrossEntropyLoss(ignore_index=<PAD>)`) and the number of target
    /// tokens predicted exactly (argmax), out of the number of real tokens.
    ///
    /// Without dropout, the same values as [`Speaker::teacher_forced`]'s logits at the real tokens, computed
    /// at those tokens only: the decoder LSTM runs over the padded batch in one fused
    /// kernel (ATen's packed-sequence path, forward and backward, was slower here), then
    /// the attention, the output layer and the projection to the vocabulary read only the
    /// rows of real tokens (in a batch padded to its longest instruction, less than half).
    pub fn loss(&self, context: &RouteContext, tokens: &Tensor, noise: Option<&Noise>) -> (Tensor, i64, i64) {
        let (batch, len) = tokens.size2().expect("[B, L] tokens");
        let d = self.config.dropout;
        let real = tokens.ne(PAD);
        let bos = Tensor::full([batch, 1], BOS, (Kind::Int64, tokens.device()));
        let previous = Tensor::cat(&[&bos, &tokens.narrow(1, 0, len - 1)], 1);
        let embedded = drop(&self.embedding.forward(&previous), d, noise);
        let outputs = drop(&self.decoder.sequence(&embedded), d, noise);
        let rows = real.reshape([-1]).nonzero().squeeze_dim(1);
        let owners = rows.floor_divide_scalar(len);
        let outputs = outputs.reshape([batch * len, -1]).index_select(0, &rows);
        let logits = self.word_logits_of_rows(&outputs, &owners, context, noise);
        let targets = tokens.reshape([-1]).index_select(0, &rows);
        let loss = logits.cross_entropy_loss::<Tensor>(&targets, None, tch::Reduction::Mean, PAD, 0.0);
        let correct = logits.argmax(1, false).eq_tensor(&targets);
        (loss, correct.sum(Kind::Int64).int64_value(&[]), targets.size()[0])
    }

    /// [`Speaker::word_logits`] for decoder outputs `[N, H]` at tokens of any rows:
    /// `owners` (`[N]`) names each one's route in `context`. Logits `[N, V]`.
    fn word_logits_of_rows(
        &self,
        outputs: &Tensor,
        owners: &Tensor,
        context: &RouteContext,
        noise: Option<&Noise>,
    ) -> Tensor {
        let states = context.states.index_select(0, owners);
        let query = self.word_attention.forward(outputs);
        let weights = states
            .bmm(&query.unsqueeze(2))
            .squeeze_dim(2)
            .masked_fill(&context.padding.index_select(0, owners), f64::NEG_INFINITY)
            .softmax(1, Kind::Float);
        let attended = weights.unsqueeze(1).bmm(&states).squeeze_dim(1);
        let h_tilde = self
            .word_attention_out
            .forward(&Tensor::cat(&[&attended, outputs], 1))
            .tanh();
        self.projection
            .forward(&drop(&h_tilde, self.config.dropout, noise))
    }

    /// What every step of a decode reuses, computed once per decode from the weights and
    /// the route context (inference only: no dropout). The step then computes, with the
    /// same values up to rounding as [`Speaker::word_logits`] after the decoder cell:
    ///
    /// ```text
    /// gates_k = G[w_{k−1}] + W_hh h_{k−1}          G = E W_ihᵀ + b_ih + b_hh, [V, 4H]
    /// δ_k     = softmax_t(h_k · K_t)               K_t = W_Cᵀ c_t
    /// h̃_k     = tanh(Σ_t δ_{k,t} P_t + W_O2 h_k)   P_t = W_O1 c_t,  W_O = [W_O1 | W_O2]
    /// ```
    ///
    /// which leaves, per step, the products by W_hh, W_O2 and the projection: about 60 %
    /// of the multiply-adds of the plain step at the paper's sizes (a decode's steps are
    /// its time: back translation decodes 64 routes at once, up to 121 steps). The word
    /// table `G` costs `V` rows of the input product once, so it is built only when a
    /// decode's rows are likely to outnumber it (see [`Speaker::decoder_for`]).
    fn decoder_for(&self, context: &RouteContext) -> StepWeights {
        let hidden = self.config.hidden;
        let rows = context.states.size()[0];
        let bias = &self.decoder.b_ih + &self.decoder.b_hh;
        // A decode of a trained speaker runs about 30 steps; the table pays for itself
        // when its V rows are fewer than the decode's input rows.
        let words = (rows * TYPICAL_WORDS >= self.config.vocab_size)
            .then(|| self.embedding.ws.matmul(&self.decoder.w_ih.tr()) + &bias);
        let out = self.word_attention_out.ws.split_with_sizes([hidden, hidden], 1);
        StepWeights {
            words,
            bias,
            keys: context.states.matmul(&self.word_attention.ws),
            values: context.states.matmul(&out[0].tr()),
            out_hidden: out[1].tr().contiguous(),
            hh: self.decoder.w_hh.tr().contiguous(),
            padding: context.padding.shallow_clone(),
        }
    }

    /// One decoding step on precomputed weights: `(h, c)` after reading `words` (`[N]`)
    /// and the log-probabilities `[N, V]` of the next word.
    fn step(
        &self,
        weights: &StepWeights,
        words: &Tensor,
        h: &Tensor,
        c: &Tensor,
    ) -> (Tensor, Tensor, Tensor) {
        let input = match &weights.words {
            Some(table) => table.index_select(0, words),
            None => self.embedding.forward(words).matmul(&self.decoder.w_ih.tr()) + &weights.bias,
        };
        let (h, c) = lstm_gates(&input.addmm(h, &weights.hh), c);
        let scores = weights
            .keys
            .bmm(&h.unsqueeze(2))
            .squeeze_dim(2)
            .masked_fill(&weights.padding, f64::NEG_INFINITY)
            .softmax(1, Kind::Float);
        let h_tilde = scores
            .unsqueeze(1)
            .bmm(&weights.values)
            .squeeze_dim(1)
            .addmm(&h, &weights.out_hidden)
            .tanh();
        let logits = self.projection.forward(&h_tilde);
        (h, c, logits.log_softmax(1, Kind::Float))
    }

    /// Writes one instruction per route (no dropout inside the model: the environment is
    /// whatever features `context` was encoded from).
    pub fn write(&self, context: &RouteContext, decoding: Decoding) -> Vec<Written> {
        tch::no_grad(|| match decoding {
            Decoding::Greedy => self.write_sequential(context, None, self.config.max_words),
            Decoding::Sample { temperature, seed } => {
                self.write_sequential(context, Some((temperature, seed)), self.config.max_words)
            }
            Decoding::Beam(width) => self.write_beam(context, width.max(1)),
        })
    }

    /// The first `words` words of each route's greedy instruction (at most the configured
    /// limit): the same words as [`Speaker::write`]'s, greedy, cut there (each word depends
    /// only on the ones before), without decoding the rest — for a reader that keeps no
    /// more (the follower reads at most `MAX_INSTRUCTION_LEN − 1` words). The
    /// log-probability covers the words written and the step after the last.
    pub fn write_greedy_words(&self, context: &RouteContext, words: usize) -> Vec<Written> {
        tch::no_grad(|| self.write_sequential(context, None, words.min(self.config.max_words)))
    }

    fn zero_state(&self, n: i64, device: Device) -> (Tensor, Tensor) {
        let z = Tensor::zeros([n, self.config.hidden], (Kind::Float, device));
        (z.shallow_clone(), z)
    }

    /// Greedy or sampled decoding of every route at once.
    fn write_sequential(
        &self,
        context: &RouteContext,
        sampling: Option<(f64, u64)>,
        max_words: usize,
    ) -> Vec<Written> {
        let n = context.states.size()[0];
        let device = context.states.device();
        let (mut h, mut c) = self.zero_state(n, device);
        let mut words = Tensor::full([n], BOS, (Kind::Int64, device));
        let mut out: Vec<Written> = (0..n)
            .map(|_| Written {
                tokens: Vec::new(),
                log_prob: 0.0,
            })
            .collect();
        let mut done = vec![false; n as usize];
        let mut state = sampling.map_or(0, |(_, seed)| seed);
        let weights = self.decoder_for(context);
        for _ in 0..=max_words {
            let (h2, c2, log_probs) = self.step(&weights, &words, &h, &c);
            (h, c) = (h2, c2);
            let chosen: Vec<i64> = match sampling {
                None => Vec::try_from(log_probs.argmax(1, false).to_device(Device::Cpu)).expect("words"),
                Some((temperature, _)) => {
                    let probs = (&log_probs / temperature).softmax(1, Kind::Float);
                    let probs = Vec::<f32>::try_from(probs.to_device(Device::Cpu).view([-1])).expect("probs");
                    let v = self.config.vocab_size as usize;
                    (0..n as usize)
                        .map(|i| sample_row(&probs[i * v..(i + 1) * v], v, &mut state) as i64)
                        .collect()
                }
            };
            let host = Vec::<f32>::try_from(
                log_probs
                    .gather(
                        1,
                        &Tensor::from_slice(&chosen).to_device(device).unsqueeze(1),
                        false,
                    )
                    .squeeze_dim(1)
                    .to_device(Device::Cpu),
            )
            .expect("log-probs");
            for i in 0..n as usize {
                if done[i] {
                    continue;
                }
                out[i].log_prob += f64::from(host[i]);
                if chosen[i] == EOS || out[i].tokens.len() == max_words {
                    done[i] = true;
                } else {
                    out[i].tokens.push(chosen[i]);
                }
            }
            if done.iter().all(|d| *d) {
                break;
            }
            words = Tensor::from_slice(&chosen).to_device(device);
        }
        out
    }

    /// Beam search of `width` hypotheses per route, all routes in one batch. A hypothesis
    /// ends at `<EOS>` (or at the word limit); a route is done when `width` hypotheses
    /// have ended or the best ended one beats every live one (scores only fall).
    fn write_beam(&self, context: &RouteContext, width: usize) -> Vec<Written> {
        let routes = context.states.size()[0] as usize;
        let device = context.states.device();
        let v = self.config.vocab_size as usize;
        // Live hypotheses, each (route, tokens, score), and the rows of h, c they own.
        let mut live: Vec<(usize, Vec<i64>, f64)> = (0..routes).map(|r| (r, Vec::new(), 0.0)).collect();
        let mut ended: Vec<Vec<(Vec<i64>, f64)>> = vec![Vec::new(); routes];
        let (mut h, mut c) = self.zero_state(routes as i64, device);
        let all = self.decoder_for(context);
        let mut rows_weights = all.select(&Tensor::arange(routes as i64, (Kind::Int64, device)));
        let mut words = Tensor::full([routes as i64], BOS, (Kind::Int64, device));
        for _ in 0..=self.config.max_words {
            if live.is_empty() {
                break;
            }
            let (h2, c2, log_probs) = self.step(&rows_weights, &words, &h, &c);
            let host = Vec::<f32>::try_from(log_probs.to_device(Device::Cpu).view([-1])).expect("log-probs");
            // Candidates per route: (score, parent row, word).
            let mut per_route: Vec<Vec<(f64, usize, i64)>> = vec![Vec::new(); routes];
            for (row, (route, _, score)) in live.iter().enumerate() {
                for w in 0..v {
                    let lp = f64::from(host[row * v + w]);
                    if lp > f64::NEG_INFINITY {
                        per_route[*route].push((score + lp, row, w as i64));
                    }
                }
            }
            let mut next: Vec<(usize, Vec<i64>, f64)> = Vec::new();
            let mut parents: Vec<i64> = Vec::new();
            let mut next_words: Vec<i64> = Vec::new();
            for (route, mut candidates) in per_route.into_iter().enumerate() {
                if candidates.is_empty() {
                    continue;
                }
                candidates.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
                let mut kept = 0;
                for (score, row, w) in candidates {
                    if ended[route].len() >= width || kept >= width {
                        break;
                    }
                    let parent = &live[row].1;
                    if w == EOS || parent.len() == self.config.max_words {
                        ended[route].push((parent.clone(), score));
                    } else {
                        let mut tokens = parent.clone();
                        tokens.push(w);
                        next.push((route, tokens, score));
                        parents.push(row as i64);
                        next_words.push(w);
                        kept += 1;
                    }
                }
            }
            // Routes whose best ended hypothesis beats every live one are done.
            let best_ended: Vec<f64> = ended
                .iter()
                .map(|e| e.iter().map(|x| x.1).fold(f64::NEG_INFINITY, f64::max))
                .collect();
            let keep: Vec<usize> = (0..next.len())
                .filter(|&i| {
                    let r = next[i].0;
                    ended[r].len() < width && next[i].2 > best_ended[r]
                })
                .collect();
            live = keep.iter().map(|&i| next[i].clone()).collect();
            if live.is_empty() {
                break;
            }
            let parent_rows =
                Tensor::from_slice(&keep.iter().map(|&i| parents[i]).collect::<Vec<_>>()).to_device(device);
            h = h2.index_select(0, &parent_rows);
            c = c2.index_select(0, &parent_rows);
            let route_rows =
                Tensor::from_slice(&live.iter().map(|x| x.0 as i64).collect::<Vec<_>>()).to_device(device);
            rows_weights = all.select(&route_rows);
            words = Tensor::from_slice(&keep.iter().map(|&i| next_words[i]).collect::<Vec<_>>())
                .to_device(device);
        }
        ended
            .into_iter()
            .map(|e| {
                e.into_iter()
                    .max_by(|a, b| a.1.total_cmp(&b.1))
                    .map(|(tokens, log_prob)| Written { tokens, log_prob })
                    .unwrap_or(Written {
                        tokens: Vec::new(),
                        log_prob: f64::NEG_INFINITY,
                    })
            })
            .collect()
    }
}

/// The released code's clipping for the speaker: the encoder's (route and context
/// encoders with their attention) and the decoder's gradients each clipped to norm `max`.
pub fn clip_gradients(optimizer: &mut crate::adam::Adam, max: f64) -> (f64, f64) {
    let encoder =
        |n: &str| n.starts_with("route_") || n.starts_with("view_attention") || n.starts_with("context_");
    (
        optimizer.clip_grad_norm(encoder, max),
        optimizer.clip_grad_norm(|n| !encoder(n), max),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A decode step on precomputed weights gives the log-probabilities and states of the
    /// plain step (embedding, LSTM cell, [`Speaker::word_logits`]), with and without the
    /// word table, padded context positions left out.
    #[test]
    fn a_step_on_precomputed_weights_equals_the_plain_step() {
        tch::manual_seed(11);
        let vs = nn::VarStore::new(Device::Cpu);
        let mut config = SpeakerConfig::paper(70, 8);
        (config.word_embedding, config.hidden, config.orientation) = (6, 10, 4);
        let speaker = Speaker::new(&vs.root(), config);
        let cpu = (Kind::Float, Device::Cpu);
        // One route decodes without the table (1 · 30 < 70 words), four with it.
        for (routes, table) in [(1i64, false), (4, true)] {
            let lengths: Vec<i64> = (0..routes).map(|r| 5 - r).collect();
            let context = RouteContext {
                states: Tensor::randn([routes, 5, 10], cpu),
                padding: padding_mask(&lengths, 5, Device::Cpu),
            };
            let weights = speaker.decoder_for(&context);
            assert_eq!(weights.words.is_some(), table);
            let words = Tensor::from_slice(&(0..routes).map(|r| 3 + 7 * r).collect::<Vec<_>>());
            let (h, c) = (Tensor::randn([routes, 10], cpu), Tensor::randn([routes, 10], cpu));
            let (h2, c2, log_probs) = tch::no_grad(|| speaker.step(&weights, &words, &h, &c));
            let (h1, c1) = speaker.decoder.step(&speaker.embedding.forward(&words), &h, &c);
            let plain = speaker
                .word_logits(&h1.unsqueeze(1), &context, None)
                .squeeze_dim(1)
                .log_softmax(1, Kind::Float);
            assert!(h2.allclose(&h1, 1e-5, 1e-6, false));
            assert!(c2.allclose(&c1, 1e-5, 1e-6, false));
            assert!(log_probs.allclose(&plain, 1e-5, 1e-5, false));
            // The padded positions matter: attending them too changes the result.
            let open = RouteContext {
                states: context.states.shallow_clone(),
                padding: Tensor::zeros([routes, 5], (Kind::Bool, Device::Cpu)),
            };
            let (_, _, unpadded) = tch::no_grad(|| speaker.step(&speaker.decoder_for(&open), &words, &h, &c));
            assert_eq!(unpadded.allclose(&log_probs, 1e-5, 1e-5, false), routes == 1);
        }
    }

    /// Greedy words cut at a limit are the full greedy instruction's first words.
    #[test]
    fn greedy_words_cut_at_a_limit_are_the_first_words_of_the_full_decode() {
        tch::manual_seed(12);
        let vs = nn::VarStore::new(Device::Cpu);
        let mut config = SpeakerConfig::paper(40, 8);
        (
            config.word_embedding,
            config.hidden,
            config.orientation,
            config.max_words,
        ) = (6, 10, 4, 30);
        let speaker = Speaker::new(&vs.root(), config);
        let context = RouteContext {
            states: Tensor::randn([6, 4, 10], (Kind::Float, Device::Cpu)),
            padding: Tensor::zeros([6, 4], (Kind::Bool, Device::Cpu)),
        };
        let full = speaker.write(&context, Decoding::Greedy);
        assert!(
            full.iter().any(|w| w.tokens.len() > 7),
            "some instruction runs past the cut"
        );
        let cut = speaker.write_greedy_words(&context, 7);
        for (f, c) in full.iter().zip(&cut) {
            assert_eq!(c.tokens, f.tokens[..f.tokens.len().min(7)]);
        }
        assert_eq!(speaker.write_greedy_words(&context, 500), full);
    }
}
