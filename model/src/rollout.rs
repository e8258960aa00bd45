//! One batched rollout of the follower through the batch environment, keeping the
//! per-step outputs the losses need. When actor and learner share a process, this
//! rollout (with gradients) is the loss's forward pass.

use sim::env::{Action, EpisodeStart};
use sim::{BatchEnv, FeatureStore};
use tch::{Device, Kind, Tensor};

use crate::batch::Featurizer;
use crate::follower::Follower;

/// How actions are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feedback {
    /// Follow the teacher (imitation learning).
    Teacher,
    /// Sample from the policy (reinforcement learning).
    Sample,
    /// Take the most likely action (evaluation).
    Argmax,
}

/// Per-step outputs, `T` entries of `[B]`.
#[derive(Debug, Default)]
pub struct RolloutOutput {
    pub teacher_log_probs: Vec<Tensor>,
    pub log_probs: Vec<Tensor>,
    pub entropies: Vec<Tensor>,
    pub values: Vec<Tensor>,
    /// 1 where the episode was still acting at that step.
    pub valid: Vec<Vec<f32>>,
    pub rewards: Vec<Vec<f32>>,
    /// Critic value of each episode's last state when it was cut at the step limit.
    pub bootstrap: Vec<f32>,
}

impl RolloutOutput {
    pub fn stack(steps: &[Tensor]) -> Tensor {
        Tensor::stack(steps, 0)
    }
    pub fn valid_tensor(&self, device: Device) -> Tensor {
        let t = self.valid.len() as i64;
        let b = self.valid.first().map_or(0, Vec::len) as i64;
        Tensor::from_slice(&self.valid.concat())
            .view([t, b])
            .to_device(device)
    }
}

/// Wall time spent in each part of rollouts, seconds (for benchmarks).
#[derive(Debug, Clone, Copy, Default)]
pub struct RolloutTimings {
    /// Environment reset and steps: observation assembly by index.
    pub env: f64,
    /// Building input tensors from observations and features.
    pub featurize: f64,
    /// The model's forward computation.
    pub forward: f64,
}

/// Runs `starts` (with their instruction tokens) to the end. Random draws (sampling and
/// dropout) come from libtorch's generator, which the caller seeds per rollout.
#[allow(clippy::too_many_arguments)]
pub fn rollout(
    follower: &Follower,
    env: &mut BatchEnv,
    starts: &[EpisodeStart],
    tokens: &Tensor,
    lengths: &Tensor,
    featurizer: &mut Featurizer,
    store: &FeatureStore,
    feedback: Feedback,
    train: bool,
) -> RolloutOutput {
    rollout_timed(
        follower,
        env,
        starts,
        tokens,
        lengths,
        featurizer,
        store,
        feedback,
        train,
        &mut RolloutTimings::default(),
    )
}

/// [`rollout`], adding the time spent in each part to `timings`.
#[allow(clippy::too_many_arguments)]
pub fn rollout_timed(
    follower: &Follower,
    env: &mut BatchEnv,
    starts: &[EpisodeStart],
    tokens: &Tensor,
    lengths: &Tensor,
    featurizer: &mut Featurizer,
    store: &FeatureStore,
    feedback: Feedback,
    train: bool,
    timings: &mut RolloutTimings,
) -> RolloutOutput {
    let device = tokens.device();
    let clock = std::time::Instant::now();
    env.reset(starts.iter().copied()).expect("episodes are validated");
    timings.env += clock.elapsed().as_secs_f64();
    let clock = std::time::Instant::now();
    let (context, mut state) = follower.encode(tokens, lengths, train);
    timings.forward += clock.elapsed().as_secs_f64();
    let mut out = RolloutOutput::default();
    let batch = starts.len();
    let mut last_h = state.h_tilde.shallow_clone();
    while !env.all_done() {
        let clock = std::time::Instant::now();
        let (input, teacher) = featurizer.step_input(env, store, device);
        timings.featurize += clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let (next, logits) = follower.step(&context, &state, &input, train);
        state = next;
        last_h = state.h_tilde.shallow_clone();
        let log_probs = logits.log_softmax(1, Kind::Float);
        let acting: Vec<bool> = env.observations().iter().map(|o| !o.done).collect();
        let safe_teacher = teacher.clamp_min(0);
        out.teacher_log_probs.push(
            log_probs
                .gather(1, &safe_teacher.unsqueeze(1), false)
                .squeeze_dim(1),
        );
        let chosen = match feedback {
            Feedback::Teacher => safe_teacher,
            Feedback::Argmax => logits.argmax(1, false),
            Feedback::Sample => log_probs.exp().multinomial(1, true).squeeze_dim(1),
        };
        if feedback == Feedback::Sample {
            let probs = log_probs.exp();
            // 0 · (−∞) is NaN at masked candidates: count only real ones.
            let plogp = (&probs * log_probs.masked_fill(&input.candidate_mask.logical_not(), 0.0))
                .sum_dim_intlist(1, false, Kind::Float);
            out.entropies.push(-plogp);
            out.values.push(follower.value(&state.h_tilde, train));
        }
        out.log_probs
            .push(log_probs.gather(1, &chosen.unsqueeze(1), false).squeeze_dim(1));
        let chosen: Vec<i64> = Vec::<i64>::try_from(chosen.to_device(Device::Cpu)).expect("indices");
        timings.forward += clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let actions: Vec<Action> = env
            .observations()
            .iter()
            .zip(&chosen)
            .map(|(o, &k)| {
                if o.done {
                    Action::Stop
                } else {
                    Action::from_index(k as usize, o.candidate_count as usize).unwrap_or(Action::Stop)
                }
            })
            .collect();
        env.step(&actions).expect("actions in range");
        timings.env += clock.elapsed().as_secs_f64();
        out.valid
            .push(acting.iter().map(|&a| f32::from(u8::from(a))).collect());
        out.rewards.push(
            env.rewards()
                .iter()
                .zip(&acting)
                .map(|(&r, &a)| if a { r } else { 0.0 })
                .collect(),
        );
    }
    out.bootstrap = if feedback == Feedback::Sample {
        let last = Vec::<f32>::try_from(follower.value(&last_h, false).detach().to_device(Device::Cpu))
            .expect("values");
        (0..batch)
            .map(|i| if env.stopped(i) { 0.0 } else { last[i] })
            .collect()
    } else {
        vec![0.0; batch]
    };
    out
}
