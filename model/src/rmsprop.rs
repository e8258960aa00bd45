//! RMSprop as small tensor code whose state can be saved (tch's optimizers do not expose
//! theirs), with PyTorch's semantics: v ← α v + (1 − α) g², p ← p − lr · g / (√v + ε).

use tch::Tensor;

use crate::params::NamedParams;

#[derive(Debug)]
pub struct RmsProp {
    pub lr: f64,
    pub alpha: f64,
    pub eps: f64,
    params: NamedParams,
    square_avg: Vec<Tensor>,
}

impl RmsProp {
    /// Optimises `vars` (name → tensor) in name order, so saved state lines up.
    pub fn new(vars: std::collections::HashMap<String, Tensor>, lr: f64) -> RmsProp {
        let params = NamedParams::new(vars);
        RmsProp {
            lr,
            alpha: 0.99,
            eps: 1e-8,
            square_avg: params.zeros(),
            params,
        }
    }

    pub fn zero_grad(&mut self) {
        self.params.zero_grad();
    }

    /// Scales the gradients of the parameters whose names `group` selects so that their
    /// joint L2 norm is at most `max` (PyTorch's `clip_grad_norm_` over that group);
    /// returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, group: impl Fn(&str) -> bool, max: f64) -> f64 {
        self.params.clip_grad_norm(group, max)
    }

    pub fn step(&mut self) {
        tch::no_grad(|| {
            for (p, v) in self.params.params.iter_mut().zip(self.square_avg.iter_mut()) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = v.g_mul_scalar_(self.alpha);
                let _ = v.addcmul_(&g, &(&g * (1.0 - self.alpha)));
                let update = &g / (v.sqrt() + self.eps) * self.lr;
                let _ = p.g_sub_(&update);
            }
        });
    }

    /// Restores state saved by [`RmsProp::state`]; every parameter must be present.
    pub fn load_state(&mut self, saved: &[(String, Tensor)]) -> Result<(), String> {
        self.params.restore(saved, "square_avg", &mut self.square_avg)
    }

    /// The parameters, in name order.
    pub fn names(&self) -> &[String] {
        &self.params.names
    }

    /// The optimiser state, named after the parameters.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.params.named("square_avg", &self.square_avg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    /// One step by hand: g = 2, v = 0.01 · 4 = 0.04, p = 1 − 0.1 · 2 / (0.2 + 1e-8) = 0.
    #[test]
    fn one_step_by_hand() {
        let p = Tensor::from_slice(&[1.0f32]).set_requires_grad(true);
        let mut vars = std::collections::HashMap::new();
        vars.insert("p".to_owned(), p.shallow_clone());
        let mut opt = RmsProp::new(vars, 0.1);
        (&p * 2.0).sum(Kind::Float).backward();
        opt.step();
        assert!(p.double_value(&[0]).abs() < 1e-6);
        assert!((opt.state()[0].1.double_value(&[0]) - 0.04).abs() < 1e-7);
    }

    /// Two groups clipped apart, a third left alone: gradients (3, 4) of norm 5 clipped to
    /// 1 become (0.6, 0.8); (0, 0.5) stays; the unclipped 100 stays.
    #[test]
    fn groups_are_clipped_separately() {
        let mut vars = std::collections::HashMap::new();
        let names = ["enc.a", "enc.b", "dec.a", "critic.a"];
        let ps: Vec<Tensor> = names
            .iter()
            .map(|n| {
                let p = Tensor::from_slice(&[0.0f32]).set_requires_grad(true);
                vars.insert((*n).to_owned(), p.shallow_clone());
                p
            })
            .collect();
        let mut opt = RmsProp::new(vars, 0.1);
        let loss = &ps[0] * 3.0 + &ps[1] * 4.0 + &ps[2] * 0.5 + &ps[3] * 100.0;
        loss.sum(Kind::Float).backward();
        let norm = opt.clip_grad_norm(|n| n.starts_with("enc."), 1.0);
        assert!((norm - 5.0).abs() < 1e-9);
        assert!((opt.clip_grad_norm(|n| n.starts_with("dec."), 1.0) - 0.5).abs() < 1e-9);
        let g: Vec<f64> = ps.iter().map(|p| p.grad().double_value(&[0])).collect();
        assert!((g[0] - 0.6).abs() < 1e-6 && (g[1] - 0.8).abs() < 1e-6, "{g:?}");
        assert_eq!(g[2], 0.5);
        assert_eq!(g[3], 100.0);
    }
}
