//! The named parameters an optimizer updates, and what both optimizers do with them.

use std::collections::HashMap;

use tch::{Kind, Tensor};

/// Trainable parameters in name order, so that saved optimizer state lines up.
#[derive(Debug)]
pub(crate) struct NamedParams {
    pub(crate) names: Vec<String>,
    pub(crate) params: Vec<Tensor>,
}

impl NamedParams {
    pub(crate) fn new(vars: HashMap<String, Tensor>) -> NamedParams {
        let mut named: Vec<(String, Tensor)> = vars.into_iter().filter(|(_, t)| t.requires_grad()).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let (names, params) = named.into_iter().unzip();
        NamedParams { names, params }
    }

    /// A zero tensor shaped like each parameter.
    pub(crate) fn zeros(&self) -> Vec<Tensor> {
        self.params.iter().map(Tensor::zeros_like).collect()
    }

    pub(crate) fn zero_grad(&mut self) {
        for p in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// Scales the gradients of the parameters whose names `group` selects so that their
    /// joint L2 norm is at most `max` (PyTorch's `clip_grad_norm_` over that group);
    /// returns the norm before clipping.
    pub(crate) fn clip_grad_norm(&self, group: impl Fn(&str) -> bool, max: f64) -> f64 {
        let grads: Vec<Tensor> = self
            .names
            .iter()
            .zip(&self.params)
            .filter(|(name, _)| group(name))
            .map(|(_, p)| p.grad())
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

    /// Copies `saved["{prefix}.{name}"]` into each parameter's slot of `slots`; every
    /// one must be present with the parameter's shape.
    pub(crate) fn restore(
        &self,
        saved: &[(String, Tensor)],
        prefix: &str,
        slots: &mut [Tensor],
    ) -> Result<(), String> {
        let saved: HashMap<&str, &Tensor> = saved.iter().map(|(n, t)| (n.as_str(), t)).collect();
        for (name, slot) in self.names.iter().zip(slots.iter_mut()) {
            let key = format!("{prefix}.{name}");
            let t = saved
                .get(key.as_str())
                .ok_or_else(|| format!("optimizer state has no `{key}`"))?;
            if t.size() != slot.size() {
                return Err(format!(
                    "optimizer state `{key}` has shape {:?}, the model {:?}",
                    t.size(),
                    slot.size()
                ));
            }
            tch::no_grad(|| slot.copy_(t));
        }
        Ok(())
    }

    /// `slots` named `"{prefix}.{name}"`, for saving.
    pub(crate) fn named(&self, prefix: &str, slots: &[Tensor]) -> Vec<(String, Tensor)> {
        self.names
            .iter()
            .zip(slots)
            .map(|(n, v)| (format!("{prefix}.{n}"), v.shallow_clone()))
            .collect()
    }
}
