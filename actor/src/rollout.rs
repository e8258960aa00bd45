//! One batched rollout of the follower through the batch environment. It returns the
//! trajectory record and, alongside, the per-step tensors the losses need: when actor and
//! learner share a process this rollout (with gradients) is the loss's forward pass, and
//! a learner given only the record rebuilds the same tensors with [`replay`].
//!
//! Every random draw is seeded by the record's [`RolloutSeeds`] and made on the host, never
//! from libtorch's global generator: dropout inside the model from one seed, feature
//! dropout from a second, action sampling from a third, so that replaying the recorded
//! actions (which samples nothing) leaves the dropout draws where they were, and nothing
//! else running in the process changes them.

use model::batch::{FeatureNoise, Featurizer, Noise, NoiseState, pad_tokens, sample_row};
use model::follower::{Context, DecoderState, Follower};
use model::vocab::Vocab;
use sim::BatchEnv;
use sim::dataset::Episode;
use sim::env::{Action, EpisodeStart};
use tch::{Device, Kind, Tensor};

use crate::trajectory::DrawNoise;
use records::{EnvironmentDraw, EpisodeIds, EpisodeRecord, Feedback, RecordError, RolloutSeeds, Trajectory};

/// What acts: the follower, the features it reads and its vocabulary.
#[derive(Debug, Clone, Copy)]
pub struct Policy<'a> {
    pub follower: &'a Follower,
    pub featurizer: &'a Featurizer,
    pub vocab: &'a Vocab,
}

impl Policy<'_> {
    pub fn device(&self) -> Device {
        self.featurizer.device()
    }
}

/// One episode to run: its id, start and instruction tokens.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeInput {
    pub instr_id: String,
    pub start: EpisodeStart,
    pub tokens: Vec<i64>,
}

impl EpisodeInput {
    pub fn new(episode: &Episode, vocab: &Vocab) -> EpisodeInput {
        EpisodeInput {
            instr_id: episode.instr_id.clone(),
            start: EpisodeStart::from(episode),
            tokens: vocab.encode(&episode.instruction).tokens,
        }
    }
}

/// How a rollout runs and whose it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutSpec {
    pub feedback: Feedback,
    /// Training mode: dropout on.
    pub train: bool,
    pub seeds: RolloutSeeds,
    pub actor: u32,
    pub policy_version: u64,
    /// The environment draw of a back-translation rollout.
    pub environment: Option<EnvironmentDraw>,
}

impl RolloutSpec {
    /// Greedy, deterministic navigation (evaluation, serving).
    pub fn greedy() -> RolloutSpec {
        RolloutSpec {
            feedback: Feedback::Argmax,
            train: false,
            seeds: RolloutSeeds::derive(0),
            actor: 0,
            policy_version: 0,
            environment: None,
        }
    }
}

/// Per-step tensors, `T` entries of `[B]` (zero where an episode no longer acts).
#[derive(Debug, Default)]
pub struct Graph {
    /// Log-probability of the teacher's action.
    pub teacher_log_probs: Vec<Tensor>,
    /// Log-probability of the action taken.
    pub log_probs: Vec<Tensor>,
    /// Policy entropy (sampled rollouts only).
    pub entropies: Vec<Tensor>,
    /// Critic values (sampled rollouts only).
    pub values: Vec<Tensor>,
}

impl Graph {
    pub fn stack(steps: &[Tensor]) -> Tensor {
        Tensor::stack(steps, 0)
    }
}

/// A rollout: the record and the tensors of the forward pass that produced it.
#[derive(Debug)]
pub struct Rollout {
    pub trajectory: Trajectory,
    pub graph: Graph,
}

impl Rollout {
    /// `[T, B]` mask of the steps episodes acted.
    pub fn valid(&self, device: Device) -> Tensor {
        matrix(&self.trajectory.valid(), self.trajectory.episodes.len(), device)
    }
}

/// `[T, B]` tensor from rows.
pub fn matrix(rows: &[Vec<f32>], batch: usize, device: Device) -> Tensor {
    Tensor::from_slice(&rows.concat())
        .view([rows.len() as i64, batch as i64])
        .to_device(device)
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

/// Runs `episodes` to the end as `spec` says.
pub fn rollout(
    policy: Policy<'_>,
    env: &mut BatchEnv,
    episodes: &[EpisodeInput],
    spec: RolloutSpec,
    timings: &mut RolloutTimings,
) -> Rollout {
    run(policy, env, episodes, spec, None, timings).expect("a live rollout takes its own actions")
}

/// Runs a recorded trajectory again with its seeds, taking its recorded actions: the
/// same weights give the same log-probabilities, now with their autograd graph.
///
/// The returned trajectory is what this process computed (rewards, success, the critic's
/// bootstrap) except for `log_probs`, which stay the record's: the behaviour policy's
/// μ(a) as the actor acted, never overwritten. The current policy's log-probabilities of
/// the same actions are `graph.log_probs`; a record acted by an older policy shows the
/// difference (the V-trace ratio ρ = π / μ), one acted by these weights none.
pub fn replay(
    policy: Policy<'_>,
    env: &mut BatchEnv,
    trajectory: &Trajectory,
    timings: &mut RolloutTimings,
) -> Result<Rollout, RecordError> {
    let starts = trajectory.starts_in(env.world())?;
    let episodes: Vec<EpisodeInput> = trajectory
        .episodes
        .iter()
        .zip(starts)
        .map(|(e, start)| EpisodeInput {
            instr_id: e.instr_id.clone(),
            start,
            tokens: e.tokens.clone(),
        })
        .collect();
    let spec = RolloutSpec {
        feedback: trajectory.feedback,
        train: trajectory.train,
        seeds: trajectory.seeds,
        actor: trajectory.actor,
        policy_version: trajectory.policy_version,
        environment: trajectory.environment,
    };
    let recorded: Vec<&[u16]> = trajectory.episodes.iter().map(|e| e.actions.as_slice()).collect();
    let mut out = run(policy, env, &episodes, spec, Some(&recorded), timings)?;
    // The environment must have ended each episode where the record did.
    for (e, r) in trajectory.episodes.iter().zip(&mut out.trajectory.episodes) {
        if r.actions.len() != e.actions.len() {
            return Err(RecordError::Length {
                instr_id: e.instr_id.clone(),
                field: "actions (replayed)",
                got: r.actions.len(),
                steps: e.actions.len(),
            });
        }
        r.log_probs.clone_from(&e.log_probs);
    }
    Ok(out)
}

/// Scatters `[alive]` values into a `[batch]` tensor of zeros (differentiably).
fn scatter(values: &Tensor, alive: &Tensor, batch: i64) -> Tensor {
    Tensor::zeros([batch], (Kind::Float, values.device())).index_copy(0, alive, values)
}

/// The critic's values for the episodes at `cut` (slots of `alive`) that the step limit
/// has just ended: one more decoder step on the observation after their last action, as
/// the released code bootstraps (`last_h_`), without gradient.
#[allow(clippy::too_many_arguments)]
fn bootstrap_values(
    policy: Policy<'_>,
    env: &BatchEnv,
    context: &Context,
    state: &DecoderState,
    alive: &[usize],
    cut: &[usize],
    noise: Option<&Noise>,
    features: &mut NoiseState,
) -> Vec<f32> {
    let device = policy.device();
    let slots = Tensor::from_slice(&cut.iter().map(|&s| s as i64).collect::<Vec<_>>()).to_device(device);
    let episodes: Vec<usize> = cut.iter().map(|&s| alive[s]).collect();
    let (input, _) = policy.featurizer.step_input(env, &episodes, features);
    tch::no_grad(|| {
        let (next, _) = policy
            .follower
            .step(&context.select(&slots), &state.select(&slots), &input, noise);
        let values = policy.follower.value(&next.output, noise);
        Vec::<f32>::try_from(values.to_device(Device::Cpu)).expect("values")
    })
}

fn run(
    policy: Policy<'_>,
    env: &mut BatchEnv,
    episodes: &[EpisodeInput],
    spec: RolloutSpec,
    recorded: Option<&[&[u16]]>,
    timings: &mut RolloutTimings,
) -> Result<Rollout, RecordError> {
    let Policy {
        follower, featurizer, ..
    } = policy;
    let device = featurizer.device();
    let feedback = spec.feedback;
    let clock = std::time::Instant::now();
    env.reset(episodes.iter().map(|e| e.start))
        .expect("episodes are validated");
    let tokens: Vec<&[i64]> = episodes.iter().map(|e| e.tokens.as_slice()).collect();
    let (tokens, lengths) = pad_tokens(&tokens, device);
    timings.env += clock.elapsed().as_secs_f64();
    let noise = spec.train.then(|| Noise::new(spec.seeds.model));
    let noise = noise.as_ref();
    let feature_dropout = follower.config().feature_dropout;
    let mut features = featurizer.noise(&match (spec.train, &spec.environment) {
        (false, _) => FeatureNoise::Clean,
        (true, Some(draw)) => draw.follower_noise(spec.seeds.features, feature_dropout, featurizer.dim()),
        (true, None) => FeatureNoise::Elementwise {
            seed: spec.seeds.features,
            p: feature_dropout,
        },
    });
    let mut sampler = spec.seeds.sampling;
    let clock = std::time::Instant::now();
    let (mut context, mut state) = follower.encode(&tokens, &lengths, noise);
    timings.forward += clock.elapsed().as_secs_f64();
    let mut graph = Graph::default();
    let batch = episodes.len();
    let b = batch as i64;
    let mut records: Vec<EpisodeRecord> = episodes
        .iter()
        .map(|e| {
            let EpisodeIds { scan, start, goal } = EpisodeIds::of(env.world(), &e.start);
            EpisodeRecord {
                instr_id: e.instr_id.clone(),
                scan,
                start,
                goal,
                heading: e.start.heading,
                tokens: e.tokens.clone(),
                actions: Vec::new(),
                log_probs: Vec::new(),
                rewards: Vec::new(),
                bootstrap: 0.0,
                success: false,
            }
        })
        .collect();
    let mut alive: Vec<usize> = (0..batch).filter(|&i| !env.observations()[i].done).collect();
    let mut bootstrap = vec![0.0f32; batch];
    let mut step = 0usize;
    while !alive.is_empty() {
        let clock = std::time::Instant::now();
        let (input, teacher) = featurizer.step_input(env, &alive, &mut features);
        let alive_index =
            Tensor::from_slice(&alive.iter().map(|&i| i as i64).collect::<Vec<_>>()).to_device(device);
        timings.featurize += clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let (next, logits) = follower.step(&context, &state, &input, noise);
        state = next;
        let log_probs = logits.log_softmax(1, Kind::Float);
        let teacher_lp = log_probs.gather(1, &teacher.unsqueeze(1), false).squeeze_dim(1);
        graph
            .teacher_log_probs
            .push(scatter(&teacher_lp, &alive_index, b));
        // Probabilities, for sampling and the entropy (sampled rollouts only).
        let probs = (feedback == Feedback::Sample).then(|| log_probs.exp());
        let host = |t: &Tensor| Vec::<i64>::try_from(t.to_device(Device::Cpu)).expect("indices");
        let (chosen, chosen_tensor): (Vec<i64>, Tensor) = match (recorded, &probs) {
            (Some(actions), _) => {
                // A recorded action must exist and be one of the step's candidates.
                for &i in &alive {
                    let count = env.observations()[i].candidate_count as usize;
                    let instr_id = || episodes[i].instr_id.clone();
                    match actions[i].get(step) {
                        None => {
                            return Err(RecordError::EndsOnMove {
                                instr_id: instr_id(),
                                steps: step,
                            });
                        }
                        Some(&a) if a as usize > count => {
                            return Err(RecordError::Action {
                                instr_id: instr_id(),
                                step,
                                action: a,
                                candidates: count + 1,
                            });
                        }
                        Some(_) => {}
                    }
                }
                let chosen: Vec<i64> = alive.iter().map(|&i| i64::from(actions[i][step])).collect();
                let tensor = Tensor::from_slice(&chosen).to_device(device);
                (chosen, tensor)
            }
            (None, Some(probs)) => {
                let k = logits.size()[1] as usize;
                let probs = Vec::<f32>::try_from(probs.detach().to_device(Device::Cpu).view([-1]))
                    .expect("probabilities");
                let chosen: Vec<i64> = alive
                    .iter()
                    .enumerate()
                    .map(|(slot, &i)| {
                        let count = env.observations()[i].candidate_count as usize + 1;
                        sample_row(&probs[slot * k..(slot + 1) * k], count, &mut sampler) as i64
                    })
                    .collect();
                let tensor = Tensor::from_slice(&chosen).to_device(device);
                (chosen, tensor)
            }
            (None, None) if feedback == Feedback::Teacher => (host(&teacher), teacher.shallow_clone()),
            (None, None) => {
                let argmax = logits.argmax(1, false);
                (host(&argmax), argmax)
            }
        };
        if let Some(probs) = &probs {
            // 0 · (−∞) is NaN at masked candidates: count only real ones.
            let plogp = (probs * log_probs.masked_fill(&input.candidate_mask.logical_not(), 0.0))
                .sum_dim_intlist(1, false, Kind::Float);
            graph.entropies.push(scatter(&(-plogp), &alive_index, b));
            let values = follower.value(&state.output, noise);
            graph.values.push(scatter(&values, &alive_index, b));
        }
        let chosen_lp = log_probs
            .gather(1, &chosen_tensor.unsqueeze(1), false)
            .squeeze_dim(1);
        let chosen_lp_host =
            Vec::<f32>::try_from(chosen_lp.detach().to_device(Device::Cpu)).expect("log-probs");
        graph.log_probs.push(scatter(&chosen_lp, &alive_index, b));
        timings.forward += clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let mut actions = vec![Action::Stop; batch];
        for (slot, &i) in alive.iter().enumerate() {
            let count = env.observations()[i].candidate_count as usize;
            actions[i] = Action::from_index(chosen[slot] as usize, count).unwrap_or(Action::Stop);
        }
        env.step(&actions).expect("actions in range");
        for (slot, &i) in alive.iter().enumerate() {
            let r = &mut records[i];
            r.actions.push(chosen[slot] as u16);
            r.log_probs.push(chosen_lp_host[slot]);
            r.rewards.push(env.rewards()[i]);
        }
        timings.env += clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        if feedback == Feedback::Sample {
            let cut: Vec<usize> = (0..alive.len())
                .filter(|&slot| env.observations()[alive[slot]].done && !env.stopped(alive[slot]))
                .collect();
            if !cut.is_empty() {
                let values =
                    bootstrap_values(policy, env, &context, &state, &alive, &cut, noise, &mut features);
                for (&slot, v) in cut.iter().zip(values) {
                    bootstrap[alive[slot]] = v;
                }
            }
        }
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
                state = state.select(&keep);
                context = context.select(&keep);
            }
        }
        step += 1;
        timings.forward += clock.elapsed().as_secs_f64();
    }
    let radius = env.config().success_radius;
    for (i, r) in records.iter_mut().enumerate() {
        r.success = env.stopped(i) && env.observations()[i].distance < radius;
        r.bootstrap = bootstrap[i];
    }
    Ok(Rollout {
        trajectory: Trajectory {
            actor: spec.actor,
            policy_version: spec.policy_version,
            feedback,
            train: spec.train,
            seeds: spec.seeds,
            environment: spec.environment,
            episodes: records,
        },
        graph,
    })
}
