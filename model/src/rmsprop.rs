//! RMSprop as small tensor code whose state can be saved (tch's optimizers do not expose
//! theirs), with PyTorch's semantics: v ← α v + (1 − α) g², p ← p − lr · g / (√v + ε).

use tch::{Kind, Tensor};

#[derive(Debug)]
pub struct RmsProp {
    pub lr: f64,
    pub alpha: f64,
    pub eps: f64,
    names: Vec<String>,
    params: Vec<Tensor>,
    square_avg: Vec<Tensor>,
}

impl RmsProp {
    /// Optimises `vars` (name → tensor) in name order, so saved state lines up.
    pub fn new(vars: std::collections::HashMap<String, Tensor>, lr: f64) -> RmsProp {
        let mut named: Vec<(String, Tensor)> = vars.into_iter().filter(|(_, t)| t.requires_grad()).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let square_avg = named.iter().map(|(_, t)| t.zeros_like()).collect();
        let (names, params) = named.into_iter().unzip();
        RmsProp {
            lr,
            alpha: 0.99,
            eps: 1e-8,
            names,
            params,
            square_avg,
        }
    }

    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// Scales gradients so their global L2 norm is at most `max`; returns the norm.
    pub fn clip_grad_norm(&mut self, max: f64) -> f64 {
        let grads: Vec<Tensor> = self
            .params
            .iter()
            .map(Tensor::grad)
            .filter(Tensor::defined)
            .collect();
        let total: f64 = grads
            .iter()
            .map(|g| g.square().sum(Kind::Double).double_value(&[]))
            .sum::<f64>()
            .sqrt();
        if total > max {
            let scale = max / (total + 1e-6);
            tch::no_grad(|| {
                for mut g in grads {
                    let _ = g.g_mul_scalar_(scale);
                }
            });
        }
        total
    }

    pub fn step(&mut self) {
        tch::no_grad(|| {
            for (p, v) in self.params.iter_mut().zip(self.square_avg.iter_mut()) {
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
        let saved: std::collections::HashMap<&str, &Tensor> =
            saved.iter().map(|(n, t)| (n.as_str(), t)).collect();
        for (name, v) in self.names.iter().zip(self.square_avg.iter_mut()) {
            let key = format!("square_avg.{name}");
            let t = saved
                .get(key.as_str())
                .ok_or_else(|| format!("optimizer state has no `{key}`"))?;
            if t.size() != v.size() {
                return Err(format!(
                    "optimizer state `{key}` has shape {:?}, the model {:?}",
                    t.size(),
                    v.size()
                ));
            }
            tch::no_grad(|| v.copy_(t));
        }
        Ok(())
    }

    /// The optimiser state, named after the parameters.
    /// The parameters, in name order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.names
            .iter()
            .zip(&self.square_avg)
            .map(|(n, v)| (format!("square_avg.{n}"), v.shallow_clone()))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
