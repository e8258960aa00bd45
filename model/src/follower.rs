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
//! Attention scores are computed as f·(W h), never (f W)·h. The critic reads h_t (the
//! released code's choice; DESIGN.md once said h̃_t).
//! Feature dropout applies to the visual dimensions of view and candidate features
//! only; dropout elsewhere. Training steps take a [`Noise`] (seeded dropout masks);
//! without one the model runs deterministically (evaluation, serving).

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::batch::Noise;
use crate::layers::{BiLstm, LstmCell, Tape, drop, linear, pad_steps, padding_mask, scores};
use crate::rows::Visual;

/// The decoder step's products whose weight gradients go on the [`Tape`].
const DECODER_IH: usize = 0;
const DECODER_HH: usize = 1;
const VIEW_ATTENTION: usize = 2;
const WORD_ATTENTION: usize = 3;
const ATTENTION_OUT: usize = 4;
const CANDIDATE_ATTENTION: usize = 5;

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
    /// Visual channels that name words of the vocabulary (a class, a caption word),
    /// matched against the instruction words the decoder attends to (not the paper's
    /// model: see [`Grounding`]). None: the paper's follower.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grounding: Option<Grounding>,
    /// A learnt linear projection of the visual channels before the decoder reads them
    /// (not the paper's model: see [`ViewProjection`]). None: the paper's follower.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub projection: Option<ViewProjection>,
}

/// A learnt projection of the visual channels `from..D` (a semantic store's objects and
/// caption words) to `size` values, an addition to the paper's decoder, which reads
/// every channel of a view directly. The channels before `from` (the kept geometry) pass
/// through, so the decoder reads each view as f' = [f_{<from}; M f_{≥from}] with M of
/// `size × (D − from)`, shared by the view attention, the LSTM input and the candidate
/// scores. The decoder's sizes follow the projected width `from + size`.
///
/// M is linear, so nothing projects the 36 views: a score f'·q is f·[q_{<from}; Mᵀ q_{≥from}]
/// and the attended f̃' is [f̃_{<from}; M f̃_{≥from}], one product of M per query and per
/// attended view, read on the raw (f16, in place) rows. Feature and environmental dropout
/// act on the raw channels, before M.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewProjection {
    pub from: i64,
    pub size: i64,
}

impl ViewProjection {
    /// The projection of a store's dropped channels to `size` values: they follow its kept
    /// channels (`channels`' kept groups must come first); a store without channel
    /// metadata has every channel projected.
    pub fn of_channels(
        channels: Option<&sim::features::Channels>,
        dim: i64,
        size: i64,
    ) -> Result<ViewProjection, String> {
        if size < 1 {
            return Err(format!(
                "--view-projection {size}: the projected size must be at least 1"
            ));
        }
        let mut groups: Vec<&sim::features::ChannelGroup> =
            channels.map(|c| c.groups.iter().collect()).unwrap_or_default();
        groups.sort_by_key(|g| g.start);
        let from = match groups.iter().find(|g| !g.keep) {
            Some(first) => first.start as i64,
            None if groups.is_empty() => 0,
            None => dim,
        };
        if let Some(late) = groups.iter().skip_while(|g| g.keep).find(|g| g.keep) {
            let first = groups.iter().find(|g| !g.keep).map_or("", |g| g.name.as_str());
            return Err(format!(
                "--view-projection: the kept group `{}` (channels {}..{}) follows the dropped group `{first}`; \
                 the projection passes the kept channels through only when they come first",
                late.name,
                late.start,
                late.start + late.len
            ));
        }
        if from >= dim {
            return Err(format!(
                "--view-projection: every one of the store's {dim} channels is kept; nothing to project"
            ));
        }
        Ok(ViewProjection { from, size })
    }
}

/// Word grounding of candidates, an addition to the paper's decoder: some visual channels
/// name words (an object class, a caption word), and the candidate logits get the match
/// between what a candidate's channels name and the instruction words attended at this
/// step,
///
/// ```text
/// ẽ_t = Σ_j β_{t,j} e_j                     the attended words' embeddings (β of eq. 7)
/// m_{t,k} = γ Σ_c g_{k,c} (E_cᵀ ẽ_t),       E_c = Σ_{(c,w,a)} a · e_w
/// ```
///
/// where e_w is the follower's own word embedding, g_{k,c} candidate k's value of channel
/// c, and γ a learnt scale (starting at 1/word_embedding). A channel's words are listed as
/// `(channel, token, weight)` triples; a channel without a word in the vocabulary is not
/// listed. Dropout of a channel (feature or environmental) removes its match too.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grounding {
    pub channels: Vec<i64>,
    pub tokens: Vec<i64>,
    pub weights: Vec<f64>,
}

impl Grounding {
    /// The channels of `groups` in `channels` whose names are words of `vocab`: a name's
    /// words are its parts split at `_`, spaces and `-` after any `prefix:` (`ahead:chair`,
    /// `mpcat40:chest_of_drawers`), function words (`of`, `a`) left out, each found as it
    /// is or by a plural `s` added or removed (`stairs` ↔ `stair`); a channel's found words
    /// share weight 1. Returns the
    /// grounding and how many of the groups' channels it holds, of how many.
    pub fn of_channels(
        channels: &sim::features::Channels,
        groups: &[String],
        vocab: &crate::Vocab,
    ) -> Result<(Grounding, usize, usize), String> {
        let mut g = Grounding {
            channels: Vec::new(),
            tokens: Vec::new(),
            weights: Vec::new(),
        };
        let mut total = 0;
        let mut grounded = 0;
        for name in groups {
            let group = channels.group(name).ok_or_else(|| {
                let names: Vec<&str> = channels.groups.iter().map(|g| g.name.as_str()).collect();
                format!(
                    "--ground {name}: the store has no group `{name}` (its groups: {})",
                    names.join(", ")
                )
            })?;
            if group.names.is_empty() {
                return Err(format!(
                    "--ground {name}: group `{name}` has no channel names, so no channel names a word"
                ));
            }
            if group.keep {
                return Err(format!(
                    "--ground {name}: group `{name}` is kept from dropout (geometry-like), not words"
                ));
            }
            for (i, label) in group.names.iter().enumerate() {
                total += 1;
                let tokens = word_tokens(label, vocab);
                if tokens.is_empty() {
                    continue;
                }
                grounded += 1;
                let weight = 1.0 / tokens.len() as f64;
                for t in tokens {
                    g.channels.push((group.start + i) as i64);
                    g.tokens.push(t);
                    g.weights.push(weight);
                }
            }
        }
        if grounded == 0 {
            return Err(format!(
                "--ground {}: none of the {total} channels names a word of the vocabulary",
                groups.join(",")
            ));
        }
        Ok((g, grounded, total))
    }
}

/// A [`Grounding`] on the model's device, its index tensors made once, and γ.
#[derive(Debug)]
struct WordMatch {
    channels: Tensor,
    tokens: Tensor,
    /// `[pairs, 1]`.
    weights: Tensor,
    scale: Tensor,
}

impl WordMatch {
    fn new(p: &nn::Path, g: &Grounding, word_embedding: i64) -> WordMatch {
        let device = p.device();
        WordMatch {
            channels: Tensor::from_slice(&g.channels).to_device(device),
            tokens: Tensor::from_slice(&g.tokens).to_device(device),
            weights: Tensor::from_slice(&g.weights)
                .to_kind(Kind::Float)
                .to_device(device)
                .unsqueeze(1),
            scale: p.var(
                "word_match_scale",
                &[1],
                nn::Init::Const(1.0 / word_embedding as f64),
            ),
        }
    }

    /// `[D, E]`: each channel's embedding E_c from the word embeddings `words` (`[V, E]`),
    /// zero for channels that name no word.
    fn channel_embeddings(&self, words: &Tensor, dim: i64) -> Tensor {
        let rows = words.index_select(0, &self.tokens) * &self.weights;
        Tensor::zeros([dim, words.size()[1]], (Kind::Float, words.device())).index_add(
            0,
            &self.channels,
            &rows,
        )
    }
}

/// Words that say nothing of what a view shows: never grounded (a caption's "a", "of").
const FUNCTION_WORDS: [&str; 24] = [
    "a", "an", "and", "are", "as", "at", "by", "for", "from", "in", "into", "is", "it", "its", "of", "on",
    "or", "some", "that", "the", "there", "this", "to", "with",
];

/// The vocabulary's tokens for the words of a channel name (see [`Grounding::of_channels`]),
/// function words left out.
fn word_tokens(label: &str, vocab: &crate::Vocab) -> Vec<i64> {
    let bare = label.rsplit(':').next().unwrap_or(label).to_lowercase();
    let mut tokens = Vec::new();
    let content = |p: &&str| !p.is_empty() && !FUNCTION_WORDS.contains(p);
    for part in bare.split(['_', ' ', '-']).filter(content) {
        let candidates = [
            Some(part.to_owned()),
            Some(format!("{part}s")),
            part.strip_suffix('s').map(str::to_owned),
        ];
        if let Some(t) = candidates.into_iter().flatten().find_map(|w| vocab.index_of(&w)) {
            if !tokens.contains(&t) {
                tokens.push(t);
            }
        }
    }
    tokens
}

impl FollowerConfig {
    /// Small sizes, for tests and quick trials: 32-d words, a 2×32 encoder, a 64-d decoder,
    /// 16-d actions; the paper's architecture, orientation features and dropouts.
    pub fn small(vocab_size: i64, feature_dim: i64) -> FollowerConfig {
        FollowerConfig {
            word_embedding: 32,
            encoder_hidden: 32,
            hidden: 64,
            action_embedding: 16,
            ..FollowerConfig::paper(vocab_size, feature_dim)
        }
    }

    /// Larger than the paper's (not its model): a 2×512 encoder and a 1,024-d decoder,
    /// the paper's word, action and orientation sizes and dropout rates.
    pub fn large(vocab_size: i64, feature_dim: i64) -> FollowerConfig {
        FollowerConfig {
            encoder_hidden: 512,
            hidden: 1024,
            ..FollowerConfig::paper(vocab_size, feature_dim)
        }
    }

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
            grounding: None,
            projection: None,
        }
    }
    /// Visual values per view as the decoder reads them: D, or `from + size` projected.
    pub fn view_dim(&self) -> i64 {
        self.projection
            .as_ref()
            .map_or(self.feature_dim, |p| p.from + p.size)
    }

    /// Values per view or candidate as the decoder reads them: visual + orientation.
    pub fn feature_width(&self) -> i64 {
        self.view_dim() + self.orientation
    }
}

/// The encoded instruction.
#[derive(Debug)]
pub struct Context {
    /// `[B₀, L, 2·encoder_hidden]`, the rows of the batch it was encoded for.
    pub words: Tensor,
    /// `[B₀, L]`, true at padding.
    pub padding: Tensor,
    /// `[B₀, L, word_embedding]`: the words' embeddings as the encoder read them (for
    /// [`Grounding`]).
    pub embedded: Tensor,
    /// After [`Context::select`]: the rows of `words` that the batch's slots read, in
    /// order (`None`: all of them). A selection shares `words` instead of copying it:
    /// autograd holds the words of every step for its backward, and a rollout that
    /// copied the alive rows whenever an episode finished held one copy per finish.
    rows: Option<Tensor>,
}

/// The decoder's recurrent state: the instruction-aware h̃ and the LSTM cell, and the
/// LSTM's output h_t of the step that made it, which the critic reads (as the released
/// code's critic reads what its decoder returns as h_t, not h̃).
#[derive(Debug)]
pub struct DecoderState {
    pub h_tilde: Tensor,
    pub cell: Tensor,
    pub output: Tensor,
}

impl DecoderState {
    /// The rows `index` of every part.
    pub fn select(&self, index: &Tensor) -> DecoderState {
        DecoderState {
            h_tilde: self.h_tilde.index_select(0, index),
            cell: self.cell.index_select(0, index),
            output: self.output.index_select(0, index),
        }
    }
}

impl DecoderState {
    /// The rows of `parts`, in order, as one batch.
    pub fn cat(parts: &[&DecoderState]) -> DecoderState {
        let join =
            |f: fn(&DecoderState) -> &Tensor| Tensor::cat(&parts.iter().map(|p| f(p)).collect::<Vec<_>>(), 0);
        DecoderState {
            h_tilde: join(|s| &s.h_tilde),
            cell: join(|s| &s.cell),
            output: join(|s| &s.output),
        }
    }
}

impl Context {
    /// The rows of `parts`, in order, as one batch, each padded to the longest
    /// instruction (zero words, marked as padding, which attention never weighs).
    pub fn cat(parts: &[&Context]) -> Context {
        let longest = parts.iter().map(|p| p.words.size()[1]).max().unwrap_or(0);
        let dense: Vec<Context> = parts.iter().map(|p| p.dense()).collect();
        let join = |f: fn(&Context) -> &Tensor, value: f64| {
            let padded: Vec<Tensor> = dense.iter().map(|p| pad_steps(f(p), longest, value)).collect();
            Tensor::cat(&padded, 0)
        };
        Context {
            words: join(|p| &p.words, 0.0),
            padding: join(|p| &p.padding, 1.0),
            embedded: join(|p| &p.embedded, 0.0),
            rows: None,
        }
    }

    /// The rows `index` (distinct) of the batch, sharing the words (see `Context::rows`).
    pub fn select(&self, index: &Tensor) -> Context {
        let rows = match &self.rows {
            Some(rows) => rows.index_select(0, index),
            None => index.shallow_clone(),
        };
        Context {
            words: self.words.shallow_clone(),
            padding: self.padding.shallow_clone(),
            embedded: self.embedded.shallow_clone(),
            rows: Some(rows),
        }
    }

    /// The batch's own rows as their own tensors.
    pub fn dense(&self) -> Context {
        match &self.rows {
            Some(rows) => Context {
                words: self.words.index_select(0, rows),
                padding: self.padding.index_select(0, rows),
                embedded: self.embedded.index_select(0, rows),
                rows: None,
            },
            None => Context {
                words: self.words.shallow_clone(),
                padding: self.padding.shallow_clone(),
                embedded: self.embedded.shallow_clone(),
                rows: None,
            },
        }
    }

    /// Attention over the words for queries `[B, 2·encoder_hidden]` (one per slot): the
    /// attended words `[B, 2·encoder_hidden]` and their weights β `[B, L]`. With a
    /// selection, scores and sums run over all encoded rows (the queries scattered to
    /// their rows, zero elsewhere) and the slots' rows are taken from the results; each
    /// slot's values are its own row's.
    fn attend(&self, query: &Tensor) -> (Tensor, Tensor) {
        let Some(rows) = &self.rows else {
            let beta = scores(&self.words, query)
                .masked_fill(&self.padding, f64::NEG_INFINITY)
                .softmax(1, Kind::Float);
            return (beta.unsqueeze(1).bmm(&self.words).squeeze_dim(1), beta);
        };
        let beta = scores(&self.words, &self.spread(query))
            .index_select(0, rows)
            .masked_fill(&self.padding.index_select(0, rows), f64::NEG_INFINITY)
            .softmax(1, Kind::Float);
        (self.weigh(&self.words, &beta), beta)
    }

    /// `[B, word_embedding]`: the word embeddings weighted by `beta` (from [`Context::attend`]).
    fn attended_embeddings(&self, beta: &Tensor) -> Tensor {
        match &self.rows {
            Some(_) => self.weigh(&self.embedded, beta),
            None => beta.unsqueeze(1).bmm(&self.embedded).squeeze_dim(1),
        }
    }

    /// `x` (`[B, n]`, one row per slot) scattered to the slots' encoded rows, zero elsewhere.
    fn spread(&self, x: &Tensor) -> Tensor {
        let rows = self.rows.as_ref().expect("a selection");
        let size = x.size();
        Tensor::zeros([self.words.size()[0], size[1]], (x.kind(), x.device())).index_copy(0, rows, x)
    }

    /// The slots' sums of `values` (`[B₀, L, n]`) weighted by `beta` (`[B, L]`).
    fn weigh(&self, values: &Tensor, beta: &Tensor) -> Tensor {
        let rows = self.rows.as_ref().expect("a selection");
        self.spread(beta)
            .unsqueeze(1)
            .bmm(values)
            .squeeze_dim(1)
            .index_select(0, rows)
    }
}

/// What one step sees, as tensors on the model's device.
#[derive(Debug)]
pub struct StepInput {
    /// `[B, O]`: orientation feature of the agent's current heading and elevation.
    pub previous_action: Tensor,
    /// `[B, 36, D]` visual and `[B, 36, O]` orientation features of the views. The two
    /// parts of a view's feature f = [visual; orientation] are kept apart so that
    /// dropout touches only the visual part and nothing copies the panorama to join them.
    pub panorama: (Visual, Tensor),
    /// `[B, K, D]` and `[B, K, O]`: candidates, then the all-zero stop candidate, then
    /// padding.
    pub candidates: (Visual, Tensor),
    /// `[B, K]`, true for real candidates and stop.
    pub candidate_mask: Tensor,
    /// How feature dropout reaches the visual dimensions in training steps.
    pub visual_dropout: VisualDropout,
}

/// Feature dropout of a step's visual features (training steps only; evaluation ignores it).
#[derive(Debug)]
pub enum VisualDropout {
    /// Draw it from the step's [`Noise`], sparing the channels `kept` (an index tensor
    /// of the store's never-dropped channels).
    FromNoise { kept: Option<Tensor> },
    /// The featurizer has applied it (or an environment mask, which replaces it).
    Applied,
}

/// The paper's follower, its layers named so checkpoint keys mirror the struct.
#[derive(Debug)]
pub struct Follower {
    config: FollowerConfig,
    embedding: nn::Embedding,
    encoder: BiLstm,
    encoder_to_decoder: nn::Linear,
    action_embedding: nn::Linear,
    decoder: LstmCell,
    view_attention: nn::Linear,
    word_attention: nn::Linear,
    attention_out: nn::Linear,
    candidate_attention: nn::Linear,
    critic_hidden: nn::Linear,
    critic_out: nn::Linear,
    /// The config's [`Grounding`] with its γ, when it has one.
    word_match: Option<WordMatch>,
    /// M of the config's [`ViewProjection`], `[size, D − from]`, and its `from`, when it
    /// has one.
    view_projection: Option<(Tensor, i64)>,
    tape: Tape,
}

impl Follower {
    pub fn new(p: &nn::Path, config: FollowerConfig) -> Follower {
        let c = &config;
        let context = 2 * c.encoder_hidden;
        let width = c.feature_width();
        let mut f = Follower {
            embedding: nn::embedding(
                p / "embedding",
                c.vocab_size,
                c.word_embedding,
                Default::default(),
            ),
            encoder: BiLstm::new(
                p / "encoder_forward",
                p / "encoder_backward",
                c.word_embedding,
                c.encoder_hidden,
            ),
            encoder_to_decoder: linear(p / "encoder_to_decoder", context, c.hidden, true),
            action_embedding: linear(p / "action_embedding", c.orientation, c.action_embedding, true),
            decoder: LstmCell::new(p / "decoder", width + c.action_embedding, c.hidden),
            view_attention: linear(p / "view_attention", c.hidden, width, false),
            word_attention: linear(p / "word_attention", c.hidden, context, false),
            attention_out: linear(p / "attention_out", context + c.hidden, c.hidden, false),
            candidate_attention: linear(p / "candidate_attention", c.hidden, width, false),
            critic_hidden: linear(p / "critic_hidden", c.hidden, c.hidden, true),
            critic_out: linear(p / "critic_out", c.hidden, 1, true),
            word_match: c
                .grounding
                .as_ref()
                .map(|g| WordMatch::new(p, g, c.word_embedding)),
            // N(0, 1/size): a projected view keeps the norm of its raw channels on average.
            view_projection: c.projection.as_ref().map(|v| {
                let m = p.var(
                    "view_projection",
                    &[v.size, c.feature_dim - v.from],
                    nn::Init::Randn {
                        mean: 0.0,
                        stdev: 1.0 / (v.size as f64).sqrt(),
                    },
                );
                (m, v.from)
            }),
            tape: Tape::new(Vec::new()),
            config,
        };
        // In the order of the slot constants.
        f.tape = Tape::new(
            [
                &f.decoder.w_ih,
                &f.decoder.w_hh,
                &f.view_attention.ws,
                &f.word_attention.ws,
                &f.attention_out.ws,
                &f.candidate_attention.ws,
            ]
            .map(Tensor::shallow_clone)
            .into(),
        );
        f
    }

    /// Backward from `loss` (a sum over rollouts stepped by this follower), then the
    /// decoder step's weight gradients from the [`Tape`]: every training backward of a
    /// follower's loss goes through here, or those gradients are missing. The tape holds
    /// every step taken with gradients since the last call, so `loss` must cover all of
    /// them: a rollout stepped after the one `loss` comes from, and not part of it, would
    /// lose its decoder weight gradients here (the learner backpropagates each rollout
    /// before it steps the next).
    pub fn backward(&self, loss: &Tensor) {
        loss.backward();
        self.tape.flush();
    }

    /// Whether the decoder step's weight gradients are taken after the backward pass (the
    /// default) or by autograd at every step (the same gradients up to rounding, slower:
    /// for comparisons).
    pub fn defer_step_gradients(&self, on: bool) {
        self.tape.set_enabled(on);
    }

    pub fn config(&self) -> &FollowerConfig {
        &self.config
    }

    /// Encodes `tokens` (`[B, L]`, right-padded) of lengths `lengths` (`[B]`, ≥ 1) with
    /// the Bi-LSTM over packed sequences, as the released code does: each direction reads
    /// only an instruction's own words, and the final states are those after its last
    /// word. The decoder starts (released `--subout max`) from h̃₀ = tanh(W · max_j ctx_j)
    /// over the real positions and c₀ = [backward final cell; forward final cell].
    ///
    /// The released code takes the max over the padded context, whose padding is zero;
    /// here padding is excluded, so an instruction's start does not depend on the length
    /// of the others in its batch.
    pub fn encode(
        &self,
        tokens: &Tensor,
        lengths: &Tensor,
        noise: Option<&Noise>,
    ) -> (Context, DecoderState) {
        let max_len = tokens.size()[1];
        let lengths = Vec::<i64>::try_from(lengths.to_device(tch::Device::Cpu)).expect("lengths");
        let embedded = drop(&self.embedding.forward(tokens), self.config.dropout, noise);
        let (words, cell) = self.encoder.run(&embedded, &lengths);
        let padding = padding_mask(&lengths, max_len, tokens.device());
        let (most, _) = words
            .masked_fill(&padding.unsqueeze(2), f64::NEG_INFINITY)
            .max_dim(1, false);
        let h_tilde = self.encoder_to_decoder.forward(&most).tanh();
        let words = drop(&words, self.config.dropout, noise);
        let output = h_tilde.shallow_clone();
        (
            Context {
                words,
                padding,
                embedded,
                rows: None,
            },
            DecoderState {
                h_tilde,
                cell,
                output,
            },
        )
    }

    /// Feature dropout on visual features, unless the featurizer has applied it.
    fn drop_visual(&self, visual: &Visual, how: &VisualDropout, noise: Option<&Noise>) -> Visual {
        match (noise, how) {
            (Some(n), VisualDropout::FromNoise { kept }) => {
                let x = visual.dense();
                let dropped = n.dropout(&x, self.config.feature_dropout);
                Visual::Dense(crate::layers::spare(dropped, &x, kept.as_ref()))
            }
            _ => visual.shallow_clone(),
        }
    }

    /// Scores `[B, N]` of features f = [visual; orientation] against a projected query
    /// q = [q_v; q_o]: f·q = visual·q_v + orientation·q_o (visual·q_v on the raw channels
    /// under a [`ViewProjection`]).
    fn split_scores(&self, visual: &Visual, orientation: &Tensor, query: &Tensor) -> Tensor {
        let (d, o) = (self.config.view_dim(), self.config.orientation);
        // One split, not two narrows: autograd joins a split's gradients in one copy, where
        // each narrow's backward zero-fills a full-width gradient that is then summed.
        let q = query.split_with_sizes([d, o], 1);
        visual.dot(&self.raw_query(&q[0])) + scores(orientation, &q[1])
    }

    /// `[B, D]`: the query on raw channels whose scores equal those of `q` (`[B, view_dim]`)
    /// on projected views, [q_{<from}; Mᵀ q_{≥from}].
    fn raw_query(&self, q: &Tensor) -> Tensor {
        match &self.view_projection {
            Some((m, from)) => {
                let parts = q.split_with_sizes([*from, m.size()[0]], 1);
                Tensor::cat(&[&parts[0], &parts[1].matmul(m)], 1)
            }
            None => q.shallow_clone(),
        }
    }

    /// `[B, view_dim]`: raw visual values `x` (`[B, D]`) as the decoder reads them,
    /// [x_{<from}; M x_{≥from}].
    fn project(&self, x: &Tensor) -> Tensor {
        match &self.view_projection {
            Some((m, from)) => {
                let parts = x.split_with_sizes([*from, m.size()[1]], 1);
                Tensor::cat(&[&parts[0], &parts[1].matmul(&m.tr())], 1)
            }
            None => x.shallow_clone(),
        }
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
        let visual = self.drop_visual(&input.panorama.0, &input.visual_dropout, noise);
        let orientation = &input.panorama.1;
        let tape = &self.tape;
        let taped = |slot: usize, x: &Tensor| tape.probe(tape.linear(slot, x, None), &[(slot, x)]);
        let query = taped(VIEW_ATTENTION, &drop(&state.h_tilde, d, noise));
        let alpha = self
            .split_scores(&visual, orientation, &query)
            .softmax(1, Kind::Float);
        let attended_visual = self.project(&visual.mix(&alpha));
        let attended_orientation = alpha.unsqueeze(1).bmm(orientation).squeeze_dim(1);
        let lstm_input = Tensor::cat(&[&attended_visual, &attended_orientation, &action], 1);
        let (h, cell) = self.decoder.step_taped(
            tape,
            (DECODER_IH, DECODER_HH),
            &lstm_input,
            &state.h_tilde,
            &state.cell,
        );
        let h_drop = drop(&h, d, noise);
        let (attended_words, beta) = context.attend(&taped(WORD_ATTENTION, &h_drop));
        let h_tilde = taped(ATTENTION_OUT, &Tensor::cat(&[&attended_words, &h_drop], 1)).tanh();
        let candidate_visual = self.drop_visual(&input.candidates.0, &input.visual_dropout, noise);
        let query = taped(CANDIDATE_ATTENTION, &drop(&h_tilde, d, noise));
        let mut logits = self.split_scores(&candidate_visual, &input.candidates.1, &query);
        if let Some(m) = &self.word_match {
            let channels = m.channel_embeddings(&self.embedding.ws, self.config.feature_dim);
            let wanted = context.attended_embeddings(&beta).matmul(&channels.tr());
            logits += candidate_visual.dot(&wanted) * &m.scale;
        }
        let logits = logits.masked_fill(&input.candidate_mask.logical_not(), f64::NEG_INFINITY);
        (
            DecoderState {
                h_tilde,
                cell,
                output: h,
            },
            logits,
        )
    }

    /// The critic's value of a state from the decoder LSTM's output h_t, `[B]`.
    pub fn value(&self, output: &Tensor, noise: Option<&Noise>) -> Tensor {
        let hidden = self.critic_hidden.forward(output).relu();
        self.critic_out
            .forward(&drop(&hidden, self.config.dropout, noise))
            .squeeze_dim(1)
    }
}

/// Which part of the follower a parameter belongs to, by its checkpoint name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    /// Embedding, Bi-LSTM and the map to the decoder's start (the released `EncoderLSTM`).
    Encoder,
    /// Everything that steps (the released `AttnDecoderLSTM`).
    Decoder,
    Critic,
}

impl Part {
    pub fn of(name: &str) -> Part {
        if name.starts_with("critic_") {
            Part::Critic
        } else if name.starts_with("embedding") || name.starts_with("encoder_") {
            Part::Encoder
        } else {
            Part::Decoder
        }
    }
}

/// The released code's clipping: the encoder's and the decoder's gradients each clipped
/// to norm `max` on their own, the critic's left unclipped (the paper's text says
/// "global"; the code is followed). Returns the two norms before clipping.
pub fn clip_gradients(optimizer: &mut crate::rmsprop::RmsProp, max: f64) -> (f64, f64) {
    (
        optimizer.clip_grad_norm(|n| Part::of(n) == Part::Encoder, max),
        optimizer.clip_grad_norm(|n| Part::of(n) == Part::Decoder, max),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's follower for 12 words and 8 visual channels at 6-d words, a 2×5
    /// encoder, a 10-d decoder and 4 orientation values.
    fn tiny_config() -> FollowerConfig {
        FollowerConfig {
            word_embedding: 6,
            encoder_hidden: 5,
            hidden: 10,
            orientation: 4,
            ..FollowerConfig::paper(12, 8)
        }
    }

    /// A selected context shares the encoded words; a step on it gives the logits and the
    /// encoder gradients of a step on a copy of the selected rows.
    #[test]
    fn a_selected_context_steps_as_a_copy_of_its_rows() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let config = tiny_config();
        let f = Follower::new(&vs.root(), config);
        let tokens = Tensor::from_slice2(&[[4i64, 7, 3, 0, 0], [5, 6, 8, 9, 3], [4, 4, 3, 0, 0]]);
        let lengths = Tensor::from_slice(&[3i64, 5, 3]);
        let keep = Tensor::from_slice(&[2i64, 0]);
        let cpu = (Kind::Float, tch::Device::Cpu);
        let input = StepInput {
            previous_action: Tensor::randn([2, 4], cpu),
            panorama: (
                Visual::Dense(Tensor::randn([2, 36, 8], cpu)),
                Tensor::randn([2, 36, 4], cpu),
            ),
            candidates: (
                Visual::Dense(Tensor::randn([2, 3, 8], cpu)),
                Tensor::randn([2, 3, 4], cpu),
            ),
            candidate_mask: Tensor::from_slice2(&[[true, true, false], [true, true, true]]),
            visual_dropout: VisualDropout::Applied,
        };
        let embedding = f.embedding.ws.shallow_clone();
        let run = |copy: bool| {
            let (context, state) = f.encode(&tokens, &lengths, None);
            let selected = context.select(&keep);
            let context = if copy { selected.dense() } else { selected };
            let (_, logits) = f.step(&context, &state.select(&keep), &input, None);
            let loss = logits.log_softmax(1, Kind::Float).select(1, 0).sum(Kind::Float);
            let grad = Tensor::run_backward(&[loss], &[&embedding], false, false).remove(0);
            (logits, grad)
        };
        let (shared, shared_grad) = run(false);
        let (copied, copied_grad) = run(true);
        assert!(shared.allclose(&copied, 1e-6, 1e-6, false));
        assert!(shared_grad.allclose(&copied_grad, 1e-6, 1e-7, false));
        assert!(shared_grad.abs().sum(Kind::Float).double_value(&[]) > 0.0);
    }

    /// The decoder's start, worked by stepping each direction's cell over the words by
    /// hand: h̃₀ = tanh(W · max_j ctx_j) and c₀ = [backward final cell; forward final
    /// cell], for an instruction padded in a batch with a longer one.
    #[test]
    fn decoder_start_is_max_pooled_context_and_final_cells() {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut config = FollowerConfig::paper(12, 8);
        (config.word_embedding, config.encoder_hidden, config.hidden) = (6, 5, 10);
        let f = Follower::new(&vs.root(), config);
        let tokens = Tensor::from_slice2(&[[4i64, 7, 3, 0, 0], [5, 6, 8, 9, 3]]);
        let lengths = Tensor::from_slice(&[3i64, 5]);
        let (context, state) = f.encode(&tokens, &lengths, None);
        let words = f.embedding.forward(&tokens.get(0).narrow(0, 0, 3));
        let zero = Tensor::zeros([1, 5], (Kind::Float, tch::Device::Cpu));
        let run = |cell: &LstmCell, order: &[i64]| {
            let (mut h, mut c) = (zero.shallow_clone(), zero.shallow_clone());
            let mut outs: Vec<Tensor> = (0..3).map(|_| Tensor::new()).collect();
            for &t in order {
                (h, c) = cell.step(&words.get(t).unsqueeze(0), &h, &c);
                outs[t as usize] = h.shallow_clone();
            }
            (Tensor::cat(&outs, 0), c)
        };
        let (fw, fw_c) = run(&f.encoder.forward, &[0, 1, 2]);
        let (bw, bw_c) = run(&f.encoder.backward, &[2, 1, 0]);
        let ctx = Tensor::cat(&[fw, bw], 1);
        assert!(
            context
                .words
                .get(0)
                .narrow(0, 0, 3)
                .allclose(&ctx, 1e-5, 1e-6, false)
        );
        let (most, _) = ctx.max_dim(0, true);
        let h0 = f.encoder_to_decoder.forward(&most).tanh();
        assert!(state.h_tilde.get(0).allclose(&h0.get(0), 1e-5, 1e-6, false));
        let c0 = Tensor::cat(&[bw_c, fw_c], 1);
        assert!(state.cell.get(0).allclose(&c0.get(0), 1e-5, 1e-6, false));
        let padding = Vec::<bool>::try_from(context.padding.get(0)).unwrap();
        assert_eq!(padding, vec![false, false, false, true, true]);
    }

    fn grounding_store() -> sim::features::Channels {
        let group = |name: &str, start, names: &[&str], keep| sim::features::ChannelGroup {
            name: name.to_owned(),
            start,
            len: names.len().max(2),
            keep,
            names: names.iter().map(|n| (*n).to_owned()).collect(),
            about: String::new(),
        };
        sim::features::Channels {
            groups: vec![
                group("geometry", 0, &[], true),
                group(
                    "objects",
                    2,
                    &["chair", "chest_of_drawers", "misc", "mpcat40:stairs"],
                    false,
                ),
                group("captions", 6, &["a", "kitchen"], false),
            ],
        }
    }

    /// Channel names become vocabulary words: parts split at `_`, function words left out,
    /// a prefix dropped, a plural found from its singular; unmatched channels are not listed.
    #[test]
    fn grounding_finds_the_words_channels_name() {
        let vocab = crate::Vocab::from_words(
            [
                "<PAD>", "<UNK>", "<BOS>", "<EOS>", "chair", "of", "chest", "drawers", "stair", "kitchen",
                "a",
            ]
            .map(String::from)
            .into(),
        );
        let channels = grounding_store();
        let groups = ["objects".to_owned(), "captions".to_owned()];
        let (g, grounded, total) = Grounding::of_channels(&channels, &groups, &vocab).unwrap();
        assert_eq!((grounded, total), (4, 6));
        assert_eq!(g.channels, [2, 3, 3, 5, 7]);
        assert_eq!(g.tokens, [4, 6, 7, 8, 9]);
        assert_eq!(g.weights, [1.0, 0.5, 0.5, 1.0, 1.0]);
        let e = Grounding::of_channels(&channels, &["geometry".to_owned()], &vocab).unwrap_err();
        assert!(e.contains("no channel names"), "{e}");
        let e = Grounding::of_channels(&channels, &["words".to_owned()], &vocab).unwrap_err();
        assert!(
            e.contains("no group `words`") && e.contains("geometry, objects, captions"),
            "{e}"
        );
    }

    /// With a one-word instruction β = 1, so the grounded logits exceed the plain ones by
    /// γ Σ_c g_{k,c} (E_c · e_w), worked from the embedding rows; a masked candidate stays
    /// masked.
    #[test]
    fn grounded_logits_add_the_match_of_candidate_words_and_attended_words() {
        tch::manual_seed(5);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut config = tiny_config();
        config.grounding = Some(Grounding {
            channels: vec![2, 3, 3],
            tokens: vec![5, 6, 7],
            weights: vec![1.0, 0.5, 0.5],
        });
        let f = Follower::new(&vs.root(), config);
        let cpu = (Kind::Float, tch::Device::Cpu);
        let candidates = Tensor::randn([1, 3, 8], cpu);
        let input = StepInput {
            previous_action: Tensor::randn([1, 4], cpu),
            panorama: (
                Visual::Dense(Tensor::randn([1, 36, 8], cpu)),
                Tensor::randn([1, 36, 4], cpu),
            ),
            candidates: (
                Visual::Dense(candidates.shallow_clone()),
                Tensor::randn([1, 3, 4], cpu),
            ),
            candidate_mask: Tensor::from_slice2(&[[true, true, false]]),
            visual_dropout: VisualDropout::Applied,
        };
        let tokens = Tensor::from_slice2(&[[5i64]]);
        let lengths = Tensor::from_slice(&[1i64]);
        let logits = || {
            let (context, state) = f.encode(&tokens, &lengths, None);
            f.step(&context, &state, &input, None).1
        };
        let grounded = logits();
        let scale = &f.word_match.as_ref().unwrap().scale;
        assert!((scale.double_value(&[0]) - 1.0 / 6.0).abs() < 1e-7);
        let _ = tch::no_grad(|| scale.shallow_clone().fill_(0.0));
        let plain = logits();
        let e = f.embedding.ws.detach();
        let dot = |a: i64, b: i64| e.get(a).dot(&e.get(b)).double_value(&[]);
        for k in 0..2 {
            let g = |c: i64| candidates.double_value(&[0, k, c]);
            let expected = (g(2) * dot(5, 5) + g(3) * 0.5 * (dot(6, 5) + dot(7, 5))) / 6.0;
            let got = grounded.double_value(&[0, k]) - plain.double_value(&[0, k]);
            assert!(
                (got - expected).abs() < 1e-4,
                "candidate {k}: {got} against {expected}"
            );
        }
        assert_eq!(grounded.double_value(&[0, 2]), f64::NEG_INFINITY);
    }

    /// The kept channels before the first dropped one pass through; a store without
    /// channel metadata has all of them projected; a kept group after a dropped one, an
    /// all-kept store and a size of 0 are refused.
    #[test]
    fn a_projection_starts_at_the_first_dropped_channel() {
        let channels = grounding_store();
        let v = ViewProjection::of_channels(Some(&channels), 8, 3).unwrap();
        assert_eq!(v, ViewProjection { from: 2, size: 3 });
        assert_eq!(
            ViewProjection::of_channels(None, 8, 4).unwrap(),
            ViewProjection { from: 0, size: 4 }
        );
        let mut late = channels.clone();
        late.groups[2].keep = true;
        let e = ViewProjection::of_channels(Some(&late), 8, 3).unwrap_err();
        assert!(
            e.contains("`captions` (channels 6..8) follows the dropped group `objects`"),
            "{e}"
        );
        let mut all = channels.clone();
        all.groups.iter_mut().for_each(|g| g.keep = true);
        let e = ViewProjection::of_channels(Some(&all), 8, 3).unwrap_err();
        assert!(e.contains("every one of the store's 8 channels is kept"), "{e}");
        let e = ViewProjection::of_channels(Some(&channels), 8, 0).unwrap_err();
        assert!(e.contains("at least 1"), "{e}");
    }

    /// A follower with a projection steps exactly as the paper's follower, with the same
    /// weights, on views projected by hand, [f_{<2}; M f_{≥2}], whether it reads the raw
    /// views as f16 rows or dense; and M gets a gradient.
    #[test]
    fn a_projected_follower_reads_views_as_the_plain_one_reads_projected_views() {
        tch::manual_seed(9);
        let mut config = tiny_config();
        config.projection = Some(ViewProjection { from: 2, size: 3 });
        assert_eq!(config.feature_width(), 2 + 3 + 4);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let projected = Follower::new(&vs.root(), config.clone());
        let mut plain_vs = nn::VarStore::new(tch::Device::Cpu);
        let plain = Follower::new(
            &plain_vs.root(),
            FollowerConfig {
                feature_dim: 5,
                projection: None,
                ..config
            },
        );
        plain_vs.copy(&vs).unwrap();
        let m = projected.view_projection.as_ref().unwrap().0.shallow_clone();
        let by_hand = |x: &Tensor| {
            let (b, n, _) = x.size3().unwrap();
            let flat = x.view([b * n, 8]);
            let rest = flat.narrow(1, 2, 6).matmul(&m.tr());
            Tensor::cat(&[flat.narrow(1, 0, 2), rest], 1).view([b, n, 5])
        };
        let cpu = (Kind::Float, tch::Device::Cpu);
        let half = |shape: [i64; 3]| Tensor::randn(shape, cpu).to_kind(Kind::Half);
        let (views, candidates) = (half([2, 36, 8]), half([2, 3, 8]));
        let orientation = (Tensor::randn([2, 36, 4], cpu), Tensor::randn([2, 3, 4], cpu));
        let input = |panorama: Visual, candidates: Visual| StepInput {
            previous_action: Tensor::ones([2, 4], cpu),
            panorama: (panorama, orientation.0.shallow_clone()),
            candidates: (candidates, orientation.1.shallow_clone()),
            candidate_mask: Tensor::from_slice2(&[[true, true, false], [true, true, true]]),
            visual_dropout: VisualDropout::Applied,
        };
        let tokens = Tensor::from_slice2(&[[4i64, 7, 3, 0], [5, 6, 8, 9]]);
        let lengths = Tensor::from_slice(&[3i64, 4]);
        let step = |f: &Follower, input: &StepInput| {
            let (context, state) = f.encode(&tokens, &lengths, None);
            let (next, logits) = f.step(&context, &state, input, None);
            (next.h_tilde, logits)
        };
        let dense = |x: &Tensor| x.to_kind(Kind::Float);
        let (want_h, want_logits) = tch::no_grad(|| {
            step(
                &plain,
                &input(
                    Visual::Dense(by_hand(&dense(&views))),
                    Visual::Dense(by_hand(&dense(&candidates))),
                ),
            )
        });
        let rows = input(
            Visual::Rows(crate::rows::Rows::of_values(&views, 1.0)),
            Visual::Rows(crate::rows::Rows::of_values(&candidates, 1.0)),
        );
        let dense_input = input(Visual::Dense(dense(&views)), Visual::Dense(dense(&candidates)));
        for read in [&rows, &dense_input] {
            let (h, logits) = step(&projected, read);
            assert!(h.allclose(&want_h, 1e-5, 1e-6, false));
            let finite = want_logits.isfinite();
            assert!(
                logits.masked_select(&finite).allclose(
                    &want_logits.masked_select(&finite),
                    1e-5,
                    1e-5,
                    false
                ),
                "{logits} against {want_logits}"
            );
            assert_eq!(logits.double_value(&[0, 2]), f64::NEG_INFINITY);
            let loss = logits.masked_select(&finite).sum(Kind::Float) + h.sum(Kind::Float);
            let grad = Tensor::run_backward(&[loss], &[&m], false, false).remove(0);
            assert!(grad.abs().sum(Kind::Float).double_value(&[]) > 0.0);
        }
    }
}
