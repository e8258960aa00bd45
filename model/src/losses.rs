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

/// V-trace targets and policy advantages (IMPALA, truncation ρ̄ = c̄ = 1) for records
/// acted by an older policy μ, all host-side `[T][B]`: `rewards`, the learner's critic
/// `values`, `log_rho` = log π − log μ of the taken actions, `valid` (1 while an episode
/// runs), and each episode's `bootstrap` value after its last step. With log_rho = 0 the
/// targets are [`discounted_returns`] and the advantages returns − values.
pub fn vtrace(
    rewards: &[Vec<f32>],
    values: &[Vec<f32>],
    log_rho: &[Vec<f32>],
    valid: &[Vec<f32>],
    bootstrap: &[f32],
    gamma: f32,
) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let steps = rewards.len();
    let batch = bootstrap.len();
    let mut targets = vec![vec![0.0f32; batch]; steps];
    let mut advantages = vec![vec![0.0f32; batch]; steps];
    for b in 0..batch {
        // v_{s+1} and V(x_{s+1}) after the episode's last step: the bootstrap.
        let (mut next_target, mut next_value) = (bootstrap[b], bootstrap[b]);
        for t in (0..steps).rev() {
            if valid[t][b] == 0.0 {
                continue;
            }
            let rho = log_rho[t][b].exp().min(1.0);
            let c = rho;
            let delta = rho * (rewards[t][b] + gamma * next_value - values[t][b]);
            let target = values[t][b] + delta + gamma * c * (next_target - next_value);
            advantages[t][b] = rho * (rewards[t][b] + gamma * next_target - values[t][b]);
            targets[t][b] = target;
            (next_target, next_value) = (target, values[t][b]);
        }
    }
    (targets, advantages)
}

/// The A2C loss with V-trace's targets and advantages (`[T, B]`, from [`vtrace`]) in
/// place of the returns: the same terms and weights as [`a2c_loss`].
pub fn vtrace_loss(
    log_probs: &Tensor,
    values: &Tensor,
    entropies: &Tensor,
    targets: &Tensor,
    advantages: &Tensor,
    valid: &Tensor,
) -> Tensor {
    let policy = -(log_probs * advantages.detach() * valid).sum(Kind::Float);
    let critic = ((targets.detach() - values).square() * valid).sum(Kind::Float) * CRITIC_WEIGHT;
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

    #[test]
    fn vtrace_on_policy_is_the_discounted_return_and_off_policy_is_worked_by_hand() {
        // One episode of two steps ending in a stop, a second of two steps cut by the step
        // limit with bootstrap 2.
        let rewards = vec![vec![0.0, 1.0], vec![1.0, 0.0]];
        let values = vec![vec![0.5, 0.3], vec![0.2, 0.1]];
        let valid = vec![vec![1.0, 1.0], vec![1.0, 1.0]];
        let bootstrap = [0.0, 2.0];
        let zero = vec![vec![0.0; 2]; 2];
        let (targets, adv) = vtrace(&rewards, &values, &zero, &valid, &bootstrap, 0.9);
        let returns = discounted_returns(&rewards, &bootstrap, 0.9);
        for t in 0..2 {
            for b in 0..2 {
                if valid[t][b] == 1.0 {
                    assert!((targets[t][b] - returns[t][b]).abs() < 1e-6);
                    assert!((adv[t][b] - (returns[t][b] - values[t][b])).abs() < 1e-6);
                }
            }
        }
        // Off policy: ρ_0 = e^-0.5 for the first episode, ρ_1 = 1 (log ρ > 0 truncated).
        let log_rho = vec![vec![-0.5, 0.0], vec![0.3, 0.0]];
        let (targets, adv) = vtrace(&rewards, &values, &log_rho, &valid, &bootstrap, 0.9);
        let rho0 = (-0.5f32).exp();
        // Step 1: v_1 = V_1 + 1·(1 + 0.9·0 − 0.2) = 1.0; A_1 = 1 + 0 − 0.2 = 0.8.
        assert!((targets[1][0] - 1.0).abs() < 1e-6);
        assert!((adv[1][0] - 0.8).abs() < 1e-6);
        // Step 0: δ_0 = ρ0 (0 + 0.9·0.2 − 0.5); v_0 = 0.5 + δ_0 + 0.9·ρ0·(1.0 − 0.2);
        // A_0 = ρ0 (0 + 0.9·1.0 − 0.5).
        let v0 = 0.5 + rho0 * (0.18 - 0.5) + 0.9 * rho0 * 0.8;
        assert!((targets[0][0] - v0).abs() < 1e-6, "{} vs {v0}", targets[0][0]);
        assert!((adv[0][0] - rho0 * 0.4).abs() < 1e-6);
        // The cut episode is on policy: v_0 = 1 + 0.9·(0 + 0.9·2) = 2.62.
        assert!((targets[0][1] - 2.62).abs() < 1e-6);
    }
}
