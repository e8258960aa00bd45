//! Adam as small tensor code whose state can be saved, with PyTorch's semantics
//! (β₁ 0.9, β₂ 0.999, ε 1e-8): m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g²,
//! p ← p − (lr / (1−β₁ᵗ)) · m / (√v / √(1−β₂ᵗ) + ε). The speaker's optimizer.

use tch::Tensor;

use crate::params::NamedParams;

#[derive(Debug)]
pub struct Adam {
    pub lr: f64,
    pub betas: (f64, f64),
    pub eps: f64,
    step: u64,
    params: NamedParams,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
}

impl Adam {
    /// Optimises `vars` (name → tensor) in name order, so saved state lines up.
    pub fn new(vars: std::collections::HashMap<String, Tensor>, lr: f64) -> Adam {
        let params = NamedParams::new(vars);
        Adam {
            lr,
            betas: (0.9, 0.999),
            eps: 1e-8,
            step: 0,
            exp_avg: params.zeros(),
            exp_avg_sq: params.zeros(),
            params,
        }
    }

    pub fn zero_grad(&mut self) {
        self.params.zero_grad();
    }

    /// As [`crate::rmsprop::RmsProp::clip_grad_norm`].
    pub fn clip_grad_norm(&mut self, group: impl Fn(&str) -> bool, max: f64) -> f64 {
        self.params.clip_grad_norm(group, max)
    }

    pub fn step(&mut self) {
        self.step += 1;
        let (b1, b2) = self.betas;
        let correction1 = 1.0 - b1.powi(self.step as i32);
        let correction2_sqrt = (1.0 - b2.powi(self.step as i32)).sqrt();
        let step_size = self.lr / correction1;
        tch::no_grad(|| {
            for ((p, m), v) in self
                .params
                .params
                .iter_mut()
                .zip(&mut self.exp_avg)
                .zip(&mut self.exp_avg_sq)
            {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(b1);
                let _ = m.g_add_(&(&g * (1.0 - b1)));
                let _ = v.g_mul_scalar_(b2);
                let _ = v.addcmul_(&g, &(&g * (1.0 - b2)));
                let denom = v.sqrt() / correction2_sqrt + self.eps;
                let _ = p.g_sub_(&(&*m / denom * step_size));
            }
        });
    }

    /// The optimiser state, named after the parameters, and its step count.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = self.params.named("exp_avg", &self.exp_avg);
        out.extend(self.params.named("exp_avg_sq", &self.exp_avg_sq));
        out.push(("step".into(), Tensor::from_slice(&[self.step as i64])));
        out
    }

    /// Restores state saved by [`Adam::state`]; every parameter must be present.
    pub fn load_state(&mut self, saved: &[(String, Tensor)]) -> Result<(), String> {
        self.params.restore(saved, "exp_avg", &mut self.exp_avg)?;
        self.params.restore(saved, "exp_avg_sq", &mut self.exp_avg_sq)?;
        let step = saved
            .iter()
            .find(|(n, _)| n == "step")
            .ok_or("optimizer state has no `step`")?;
        self.step = step.1.int64_value(&[0]) as u64;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    /// Two steps by hand with g = 2 then g = 1, lr 0.1: step 1 moves by exactly lr (m̂ = g,
    /// v̂ = g²); step 2: m = 0.09·2·... worked below.
    #[test]
    fn two_steps_by_hand() {
        let p = Tensor::from_slice(&[1.0f64]).set_requires_grad(true);
        let mut vars = std::collections::HashMap::new();
        vars.insert("p".to_owned(), p.shallow_clone());
        let mut opt = Adam::new(vars, 0.1);
        (&p * 2.0).sum(Kind::Double).backward();
        opt.step();
        // m̂ = 2, v̂ = 4: p = 1 − 0.1 · 2 / (2 + 1e-8).
        let after1 = 1.0 - 0.1 * 2.0 / (2.0 + 1e-8);
        assert!((p.double_value(&[0]) - after1).abs() < 1e-12);
        opt.zero_grad();
        (&p * 1.0).sum(Kind::Double).backward();
        opt.step();
        // m = 0.9·0.2 + 0.1·1 = 0.28, v = 0.999·0.004 + 0.001·1 = 0.004996;
        // p −= (0.1 / 0.19) · 0.28 / (√0.004996 / √(1 − 0.999²) + 1e-8).
        let m: f64 = 0.28;
        let v: f64 = 0.999 * 0.004 + 0.001;
        let want = after1 - (0.1 / (1.0 - 0.81)) * m / (v.sqrt() / (1.0 - 0.998001f64).sqrt() + 1e-8);
        assert!(
            (p.double_value(&[0]) - want).abs() < 1e-12,
            "{} vs {want}",
            p.double_value(&[0])
        );
        let state = opt.state();
        let mut fresh = Adam::new(
            [(
                "p".to_owned(),
                Tensor::from_slice(&[0.0f64]).set_requires_grad(true),
            )]
            .into(),
            0.1,
        );
        fresh.load_state(&state).unwrap();
        assert_eq!(fresh.step, 2);
    }
}
