//! Layers shared by the follower and the speaker, initialised as PyTorch initialises them
//! (the paper's code relies on it): linear layers, an LSTM cell stepped with ATen's
//! `lstm_cell`, a bidirectional LSTM over packed sequences, seeded dropout, attention
//! scores, and the tape that takes the weight gradients of per-step products in one
//! product per weight after the backward pass.

use std::cell::{Cell, RefCell};

use tch::nn;
use tch::{Device, Kind, Tensor};

use crate::batch::Noise;

/// PyTorch's default initialisation: uniform in ±1/√`fan`.
pub(crate) fn uniform(fan: i64) -> nn::Init {
    let bound = 1.0 / (fan as f64).sqrt();
    nn::Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// A linear layer initialised as PyTorch initialises one: weight and bias uniform in
/// ±1/√fan_in. tch's default weight bound is √6 times larger, which makes bilinear
/// scores start far too confident.
pub(crate) fn linear(p: nn::Path, input: i64, output: i64, bias: bool) -> nn::Linear {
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

/// One LSTM cell, stepped with ATen's `lstm_cell` (two matrix products and the gates).
/// `nn::LSTM::step` runs a whole-sequence RNN kernel for one step, which re-lays out the
/// weights on every call. The parameter names are PyTorch's (`weight_ih_l0`,
/// `weight_hh_l0`, `bias_ih_l0`, `bias_hh_l0`).
#[derive(Debug)]
pub(crate) struct LstmCell {
    pub(crate) w_ih: Tensor,
    pub(crate) w_hh: Tensor,
    pub(crate) b_ih: Tensor,
    pub(crate) b_hh: Tensor,
}

impl LstmCell {
    /// Initialised as PyTorch's: every weight and bias uniform in ±1/√hidden.
    pub(crate) fn new(p: nn::Path, input: i64, hidden: i64) -> LstmCell {
        let init = uniform(hidden);
        LstmCell {
            w_ih: p.var("weight_ih_l0", &[4 * hidden, input], init),
            w_hh: p.var("weight_hh_l0", &[4 * hidden, hidden], init),
            b_ih: p.var("bias_ih_l0", &[4 * hidden], init),
            b_hh: p.var("bias_hh_l0", &[4 * hidden], init),
        }
    }

    /// `(h, c)` after reading `x` (the reference the decoders' own steps are tested against).
    #[cfg(test)]
    pub(crate) fn step(&self, x: &Tensor, h: &Tensor, c: &Tensor) -> (Tensor, Tensor) {
        x.lstm_cell(
            &[h, c],
            &self.w_ih,
            &self.w_hh,
            Some(&self.b_ih),
            Some(&self.b_hh),
        )
    }

    /// [`LstmCell::step`] with both weight products on `tape` (`slots`: input weights,
    /// hidden weights): the same gates, the weight gradients taken by [`Tape::flush`].
    pub(crate) fn step_taped(
        &self,
        tape: &Tape,
        (ih, hh): (usize, usize),
        x: &Tensor,
        h: &Tensor,
        c: &Tensor,
    ) -> (Tensor, Tensor) {
        // ATen's CPU `lstm_cell`: linear_hh(h) + linear_ih(x), then the gates.
        let gates = tape.linear(hh, h, Some(&self.b_hh)) + tape.linear(ih, x, Some(&self.b_ih));
        let gates = tape.probe(gates, &[(hh, h), (ih, x)]);
        lstm_gates(&gates, c)
    }

    fn params(&self) -> [&Tensor; 4] {
        [&self.w_ih, &self.w_hh, &self.b_ih, &self.b_hh]
    }

    /// The outputs `[B, L, H]` of the cell run over `x` (`[B, L, I]`) from zero states, in
    /// one sequence kernel call (padding at the end is read too; callers ignore it).
    pub(crate) fn sequence(&self, x: &Tensor) -> Tensor {
        let hidden = self.w_hh.size()[1];
        let zeros = Tensor::zeros([1, x.size()[0], hidden], (Kind::Float, x.device()));
        let (out, _, _) = x.lstm(&[&zeros, &zeros], &self.params(), true, 1, 0.0, true, false, true);
        out
    }
}

/// `(h, c)` from an LSTM's gate pre-activations `[B, 4H]` (PyTorch's order: input, forget,
/// cell, output) and the previous cell.
pub(crate) fn lstm_gates(gates: &Tensor, c: &Tensor) -> (Tensor, Tensor) {
    let g = gates.chunk(4, 1);
    let cell = g[1].sigmoid() * c + g[0].sigmoid() * g[2].tanh();
    let h = g[3].sigmoid() * cell.tanh();
    (h, cell)
}

/// A bidirectional LSTM run over packed sequences: each direction reads only a
/// sequence's own steps, and the final states are those after its last one.
#[derive(Debug)]
pub(crate) struct BiLstm {
    pub(crate) forward: LstmCell,
    pub(crate) backward: LstmCell,
    hidden: i64,
}

impl BiLstm {
    /// The two directions under their own paths (as checkpoints name them).
    pub(crate) fn new(forward: nn::Path, backward: nn::Path, input: i64, hidden: i64) -> BiLstm {
        BiLstm {
            forward: LstmCell::new(forward, input, hidden),
            backward: LstmCell::new(backward, input, hidden),
            hidden,
        }
    }

    /// Runs over `x` (`[B, L, I]`, right-padded) of `lengths` (each ≥ 1): the outputs
    /// `[B, L, 2H]` as [forward; backward], zero at padding, and the final cells `[B, 2H]`
    /// as [backward; forward] (the released code's order).
    pub(crate) fn run(&self, x: &Tensor, lengths: &[i64]) -> (Tensor, Tensor) {
        let (batch, max_len, _) = x.size3().expect("[B, L, I]");
        let device = x.device();
        // Packing wants the batch sorted by decreasing length (stable, so ties keep order).
        let mut order: Vec<i64> = (0..batch).collect();
        order.sort_by_key(|&b| std::cmp::Reverse(lengths[b as usize]));
        let sorted: Vec<i64> = order.iter().map(|&b| lengths[b as usize]).collect();
        let order = Tensor::from_slice(&order).to_device(device);
        let inverse = order.argsort(0, false);
        let (data, batch_sizes) = x
            .index_select(0, &order)
            .internal_pack_padded_sequence(&Tensor::from_slice(&sorted), true);
        let zeros = Tensor::zeros([2, batch, self.hidden], (Kind::Float, device));
        let [a, b, c, d] = self.forward.params();
        let [e, f, g, h] = self.backward.params();
        let (packed, _, cells) = Tensor::lstm_data(
            &data,
            &batch_sizes,
            &[&zeros, &zeros],
            &[a, b, c, d, e, f, g, h],
            true,
            1,
            0.0,
            true,
            true,
        );
        let (padded, _) = Tensor::internal_pad_packed_sequence(&packed, &batch_sizes, true, 0.0, max_len);
        let cells = cells.index_select(1, &inverse);
        (
            padded.index_select(0, &inverse),
            Tensor::cat(&[cells.select(0, 1), cells.select(0, 0)], 1),
        )
    }
}

/// `[B, L]`, true at positions at or past each length.
pub(crate) fn padding_mask(lengths: &[i64], max_len: i64, device: Device) -> Tensor {
    let lengths = Tensor::from_slice(lengths).to_device(device).unsqueeze(1);
    Tensor::arange(max_len, (Kind::Int64, device))
        .unsqueeze(0)
        .ge_tensor(&lengths)
}

/// `t` (`[B, L, …]`) extended along dimension 1 to `len` with `value` (a shallow copy when
/// it is that long already): batches of sequences padded together.
pub(crate) fn pad_steps(t: &Tensor, len: i64, value: f64) -> Tensor {
    let mut shape = t.size();
    let missing = len - shape[1];
    if missing == 0 {
        return t.shallow_clone();
    }
    shape[1] = missing;
    Tensor::cat(&[t, &Tensor::full(shape, value, (t.kind(), t.device()))], 1)
}

/// Dropout with `noise`'s seeded masks in training; the identity without noise.
pub(crate) fn drop(x: &Tensor, p: f64, noise: Option<&Noise>) -> Tensor {
    match noise {
        Some(n) => n.dropout(x, p),
        None => x.shallow_clone(),
    }
}

/// `dropped` with the last-dimension channels `kept` put back from `x` (feature dropout
/// that spares a store's never-dropped channels).
pub(crate) fn spare(dropped: Tensor, x: &Tensor, kept: Option<&Tensor>) -> Tensor {
    match kept {
        Some(k) => {
            let last = x.dim() as i64 - 1;
            dropped.index_copy(last, k, &x.index_select(last, k))
        }
        None => dropped,
    }
}

/// Dot-product attention scores `keys · (W query)`: `[B, N]`.
pub(crate) fn scores(keys: &Tensor, projected_query: &Tensor) -> Tensor {
    keys.bmm(&projected_query.unsqueeze(2)).squeeze_dim(2)
}

/// Weight gradients of products taken at every decoder step, computed after the backward
/// pass as one product per weight over all the steps of a rollout.
///
/// Left to autograd, a weight W used in T steps gets T gradients `gᵀ x` of rank B (the
/// batch), each a full W-sized tensor written and summed into the next: for the decoder's
/// 2048 × 2240 input weights that is memory traffic of about 55 MB per step, and a GEMM with
/// an inner size of only B. On the tape, the step's product uses W detached (autograd
/// still takes the input's gradient through it) and adds a zero *probe* that requires
/// gradient; after `backward`, the probe's gradient is ∂loss/∂y of that step, and
/// [`Tape::flush`] adds `Σ_t g_tᵀ x_t` to W's gradient as one product over the stacked
/// steps. The forward values are the same as without the tape (y + 0 = y).
#[derive(Debug)]
pub(crate) struct Tape {
    weights: Vec<Tensor>,
    taped: RefCell<Vec<(usize, Tensor, Tensor)>>,
    enabled: Cell<bool>,
}

impl Tape {
    /// A tape for `weights` (shallow clones of the parameters), each named by its index.
    pub(crate) fn new(weights: Vec<Tensor>) -> Tape {
        Tape {
            weights,
            taped: RefCell::new(Vec::new()),
            enabled: Cell::new(true),
        }
    }

    /// Whether products go through the tape (on by default); off, autograd takes every
    /// gradient itself. For comparisons.
    pub(crate) fn set_enabled(&self, on: bool) {
        self.enabled.set(on);
    }

    /// `x · W_slotᵀ (+ bias)`, W's gradient left to the tape. Only for products whose
    /// result passes through [`Tape::probe`] with `(slot, x)` listed.
    pub(crate) fn linear(&self, slot: usize, x: &Tensor, bias: Option<&Tensor>) -> Tensor {
        let w = &self.weights[slot];
        if self.enabled.get() {
            x.linear(&w.detach(), bias)
        } else {
            x.linear(w, bias)
        }
    }

    /// `y`, with a probe recording `inputs` as the products (slot, input) that made it.
    /// Outside a graph (no gradient wanted) nothing is recorded.
    pub(crate) fn probe(&self, y: Tensor, inputs: &[(usize, &Tensor)]) -> Tensor {
        if !self.enabled.get() || !y.requires_grad() {
            return y;
        }
        let probe = y.zeros_like().set_requires_grad(true);
        let mut taped = self.taped.borrow_mut();
        for &(slot, x) in inputs {
            taped.push((slot, x.detach(), probe.shallow_clone()));
        }
        y + probe
    }

    /// Adds the taped products' weight gradients (of the steps whose probes received a
    /// gradient) to the weights' gradients, and empties the tape. Call after every
    /// `backward` of a loss whose graph went through the tape.
    pub(crate) fn flush(&self) {
        let taped = std::mem::take(&mut *self.taped.borrow_mut());
        tch::no_grad(|| {
            for (slot, w) in self.weights.iter().enumerate() {
                let (inputs, grads): (Vec<&Tensor>, Vec<Tensor>) = taped
                    .iter()
                    .filter(|(s, _, _)| *s == slot)
                    .map(|(_, x, probe)| (x, probe.grad()))
                    .filter(|(_, g)| g.defined())
                    .unzip();
                if inputs.is_empty() {
                    continue;
                }
                let x = Tensor::cat(&inputs, 0);
                let g = Tensor::cat(&grads, 0);
                if !w.grad().defined() {
                    // No gradient yet: let autograd create a zero one (d/dW Σ W ⊙ 0 = 0),
                    // so that the sum below is the same product whether or not it existed
                    // (a resumed run's first step equals an uninterrupted run's).
                    tch::with_grad(|| (w * 0.0).sum(Kind::Float).backward());
                }
                let _ = w.grad().addmm_(&g.tr(), &x);
            }
        });
    }
}
