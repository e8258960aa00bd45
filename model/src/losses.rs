//! Losses as pure functions of per-step rollout outputs (DESIGN.md "Training").
//!
//! IL: −Σ_t log p(a*_t), summed over steps and episodes still running, divided by the
//! batch size. RL (A2C): returns R_t = r_t + γ R_{t+1}, bootstrapped with the critic's
//! value of the last state for episodes still running at the step limit; advantage
//! A_t = R_t − V_t without gradient; loss = Σ_valid (−log p(a_t)·A_t + ½ (R_t − V_t)²
//! − 0.01·H_t) divided by the number of valid steps. Mixed: L = L_RL + λ·L_IL.

use tch::{Kind, Tensor};

/// Weight of the entropy bonus in the A2C loss.
pub const ENTROPY_WEIGHT: f64 = 0.01;
/// Weight of the critic's squared error in the A2C loss.
pub const CRITIC_WEIGHT: f64 = 0.5;

/// Discounted returns `[T][B]`. `rewards[t][b]` must be 0 where `valid[t][b]` is false;
/// `bootstrap[b]` is the critic's value of episode b's last state when it was still
/// running at the step limit, else 0.
pub fn discounted_returns(rewards: &[Vec<f32>], bootstrap: &[f32], gamma: f32) -> Vec<Vec<f32>> {
    let mut running = bootstrap.to_vec();
    let mut out = vec![Vec::new(); rewards.len()];
    for t in (0..rewards.len()).rev() {
        for (acc, r) in running.iter_mut().zip(&rewards[t]) {
            *acc = *acc * gamma + r;
        }
        out[t] = running.clone();
    }
    out
}

/// Imitation loss from per-step log-probabilities of the teacher action (`[T, B]`) and
/// validity masks (`[T, B]`, 1 while the episode runs).
pub fn il_loss(teacher_log_probs: &Tensor, valid: &Tensor, batch: i64) -> Tensor {
    -(teacher_log_probs * valid).sum(Kind::Float) / batch as f64
}

/// A2C loss from per-step log-probabilities of the taken actions, critic values,
/// entropies, returns and validity masks, all `[T, B]`.
pub fn a2c_loss(
    log_probs: &Tensor,
    values: &Tensor,
    entropies: &Tensor,
    returns: &Tensor,
    valid: &Tensor,
) -> Tensor {
    let advantage = (returns - values).detach();
    let policy = -(log_probs * &advantage * valid).sum(Kind::Float);
    let critic = ((returns - values).square() * valid).sum(Kind::Float) * CRITIC_WEIGHT;
    let entropy = -(entropies * valid).sum(Kind::Float) * ENTROPY_WEIGHT;
    let steps = valid.sum(Kind::Float).clamp_min(1.0);
    (policy + critic + entropy) / steps
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scripted two-episode rollout, worked by hand with γ = 0.9. Episode 0 moves
    /// (reward 1) then stops at the goal (+3); episode 1 moves twice (2, −1) and is cut
    /// at the step limit with a critic value of 4 for its last state.
    /// Episode 0: R_1 = 3, R_0 = 1 + 0.9·3 = 3.7. Episode 1: R_1 = −1 + 0.9·4 = 2.6,
    /// R_0 = 2 + 0.9·2.6 = 4.34.
    #[test]
    fn returns_by_hand() {
        let rewards = vec![vec![1.0, 2.0], vec![3.0, -1.0]];
        let r = discounted_returns(&rewards, &[0.0, 4.0], 0.9);
        let close = |a: f32, b: f32| (a - b).abs() < 1e-5;
        assert!(close(r[0][0], 3.7) && close(r[1][0], 3.0));
        assert!(close(r[0][1], 4.34) && close(r[1][1], 2.6));
    }

    /// With values V = [[3, 4], [2, 2]], log p = ln ½ everywhere, entropy ln 2 and the
    /// last step of episode 1 invalid: advantages 0.7, 0.34, 1.0; policy term
    /// ln 2 · (0.7 + 0.34 + 1.0) = 1.41402; critic ½ (0.49 + 0.1156 + 1.0) = 0.8028;
    /// entropy −0.01 · 3 ln 2 = −0.020794; over 3 valid steps: 0.731676.
    #[test]
    fn a2c_loss_by_hand() {
        let returns = Tensor::from_slice2(&[[3.7f32, 4.34], [3.0, 2.6]]);
        let values = Tensor::from_slice2(&[[3.0f32, 4.0], [2.0, 2.0]]);
        let log_probs = Tensor::full([2, 2], 0.5f64.ln(), (Kind::Float, tch::Device::Cpu));
        let entropies = Tensor::full([2, 2], 2f64.ln(), (Kind::Float, tch::Device::Cpu));
        let valid = Tensor::from_slice2(&[[1.0f32, 1.0], [1.0, 0.0]]);
        let loss = a2c_loss(&log_probs, &values, &entropies, &returns, &valid).double_value(&[]);
        let want = (2f64.ln() * 2.04 + 0.5 * (0.49 + 0.1156 + 1.0) - 0.01 * 3.0 * 2f64.ln()) / 3.0;
        assert!((loss - want).abs() < 1e-5, "{loss} vs {want}");
        let il = il_loss(&log_probs, &valid, 2).double_value(&[]);
        assert!((il - 3.0 * 2f64.ln() / 2.0).abs() < 1e-6);
    }
}
