//! One batched rollout of the follower through the batch environment, keeping the
//! per-step outputs the losses need. When actor and learner share a process, this
//! rollout (with gradients) is the loss's forward pass.

use sim::BatchEnv;
use sim::env::{Action, EpisodeStart};
use tch::{Device, Kind, Tensor};

use crate::batch::Featurizer;
use crate::follower::{Context, DecoderState, Follower};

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
    /// Whether each episode stopped within the success radius of its goal.
    pub success: Vec<bool>,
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

/// Runs `starts` (with their instruction tokens) to the end. Finished episodes leave
/// the batch: each step computes only the episodes still acting. Random draws (sampling
/// and dropout) come from libtorch's generator, which the caller seeds per rollout.
#[allow(clippy::too_many_arguments)]
pub fn rollout(
    follower: &Follower,
    env: &mut BatchEnv,
    starts: &[EpisodeStart],
    tokens: &Tensor,
    lengths: &Tensor,
    featurizer: &Featurizer,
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
        feedback,
        train,
        &mut RolloutTimings::default(),
    )
}

/// Scatters `[alive]` values into a `[batch]` tensor of zeros (differentiably).
fn scatter(values: &Tensor, alive: &Tensor, batch: i64) -> Tensor {
    Tensor::zeros([batch], (Kind::Float, values.device())).index_copy(0, alive, values)
}

/// [`rollout`], adding the time spent in each part to `timings`.
#[allow(clippy::too_many_arguments)]
pub fn rollout_timed(
    follower: &Follower,
    env: &mut BatchEnv,
    starts: &[EpisodeStart],
    tokens: &Tensor,
    lengths: &Tensor,
    featurizer: &Featurizer,
    feedback: Feedback,
    train: bool,
    timings: &mut RolloutTimings,
) -> RolloutOutput {
    let device = tokens.device();
    let clock = std::time::Instant::now();
    env.reset(starts.iter().copied()).expect("episodes are validated");
    timings.env += clock.elapsed().as_secs_f64();
    // Feature-dropout masks come from a seed drawn from libtorch's (seeded) generator.
    let mask_seed = Tensor::randint(i64::MAX, [1], (Kind::Int64, Device::Cpu)).int64_value(&[0]) as u64;
    featurizer.set_dropout(train.then_some(mask_seed), follower.config().feature_dropout);
    let clock = std::time::Instant::now();
    let (mut context, mut state) = follower.encode(tokens, lengths, train);
    timings.forward += clock.elapsed().as_secs_f64();
    let mut out = RolloutOutput::default();
    let batch = starts.len();
    let b = batch as i64;
    let mut alive: Vec<usize> = (0..batch).filter(|&i| !env.observations()[i].done).collect();
    let mut last_value = vec![0.0f32; batch];
    while !alive.is_empty() {
        let clock = std::time::Instant::now();
        let (input, teacher) = featurizer.step_input(env, &alive);
        let alive_index =
            Tensor::from_slice(&alive.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(device);
        timings.featurize += clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let (next, logits) = follower.step(&context, &state, &input, train);
        state = next;
        let log_probs = logits.log_softmax(1, Kind::Float);
        let teacher_lp = log_probs.gather(1, &teacher.unsqueeze(1), false).squeeze_dim(1);
        out.teacher_log_probs.push(scatter(&teacher_lp, &alive_index, b));
        let chosen = match feedback {
            Feedback::Teacher => teacher,
            Feedback::Argmax => logits.argmax(1, false),
            Feedback::Sample => log_probs.exp().multinomial(1, true).squeeze_dim(1),
        };
        if feedback == Feedback::Sample {
            let probs = log_probs.exp();
            // 0 · (−∞) is NaN at masked candidates: count only real ones.
            let plogp = (&probs * log_probs.masked_fill(&input.candidate_mask.logical_not(), 0.0))
                .sum_dim_intlist(1, false, Kind::Float);
            out.entropies.push(scatter(&(-plogp), &alive_index, b));
            let values = follower.value(&state.h_tilde, train);
            let detached = Vec::<f32>::try_from(values.detach().to_device(Device::Cpu)).expect("values");
            for (&i, v) in alive.iter().zip(detached) {
                last_value[i] = v;
            }
            out.values.push(scatter(&values, &alive_index, b));
        }
        out.log_probs.push(scatter(
            &log_probs.gather(1, &chosen.unsqueeze(1), false).squeeze_dim(1),
            &alive_index,
            b,
        ));
        let chosen: Vec<i64> = Vec::<i64>::try_from(chosen.to_device(Device::Cpu)).expect("indices");
        timings.forward += clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let mut actions = vec![Action::Stop; batch];
        for (&i, &k) in alive.iter().zip(&chosen) {
            let count = env.observations()[i].candidate_count as usize;
            actions[i] = Action::from_index(k as usize, count).unwrap_or(Action::Stop);
        }
        env.step(&actions).expect("actions in range");
        let mut valid = vec![0.0f32; batch];
        let mut rewards = vec![0.0f32; batch];
        for &i in &alive {
            valid[i] = 1.0;
            rewards[i] = env.rewards()[i];
        }
        out.valid.push(valid);
        out.rewards.push(rewards);
        timings.env += clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        // Episodes that just finished leave the batch.
        let keep: Vec<i64> = alive
            .iter()
            .enumerate()
            .filter(|(_, i)| !env.observations()[**i].done)
            .map(|(slot, _)| slot as i64)
            .collect();
        if keep.len() < alive.len() {
            alive = keep.iter().map(|&slot| alive[slot as usize]).collect();
            if !alive.is_empty() {
                let keep = Tensor::from_slice(&keep).to_device(device);
                state = DecoderState {
                    h_tilde: state.h_tilde.index_select(0, &keep),
                    cell: state.cell.index_select(0, &keep),
                };
                context = Context {
                    words: context.words.index_select(0, &keep),
                    padding: context.padding.index_select(0, &keep),
                };
            }
        }
        timings.forward += clock.elapsed().as_secs_f64();
    }
    let radius = env.config().success_radius;
    out.success = (0..batch)
        .map(|i| env.stopped(i) && env.observations()[i].distance < radius)
        .collect();
    featurizer.set_dropout(None, 0.0);
    // Episodes cut at the step limit are bootstrapped with the critic's value of their
    // last state (as the released code does); stopped ones are not.
    out.bootstrap = if feedback == Feedback::Sample {
        (0..batch)
            .map(|i| if env.stopped(i) { 0.0 } else { last_value[i] })
            .collect()
    } else {
        vec![0.0; batch]
    };
    out
}
