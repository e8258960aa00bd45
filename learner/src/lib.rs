//! The learner: trains the paper's follower with imitation (IL), A2C (RL) or their
//! mixture L = L_RL + λ·L_IL (§3.2), the IL and RL rollouts each on its own batch, on
//! in-process rollouts whose forward pass is the loss's forward pass. Evaluates on the
//! validation splits, keeps `best/` (by success on the selection split) and `last/`
//! checkpoints, writes `metrics.jsonl` and `curve.png`, resumes bit-exactly, and stops
//! cleanly on SIGINT/SIGTERM after finishing the iteration and writing `last/`.
//!
//! Depends on `sim` and `model`; must not depend on gRPC or shared memory (transports
//! arrive with the distributed actor–learner).

pub mod ablation;
pub mod bench;
pub mod curve;
pub mod metrics;
pub mod remote;
pub mod settings;
pub mod speaker;

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use actor::{
    Actor, Delivery, EpisodeInput, Feedback, Graph, Policy, Rollout, RolloutTimings, Trajectory, derive_seed,
    replay,
};
use anyhow::{Context, Result, bail};
use model::batch::Featurizer;
use model::checkpoint::{self, Manifest};
use model::losses::{a2c_loss, discounted_returns, il_loss, vtrace, vtrace_loss};
use model::rmsprop::RmsProp;
use model::{Follower, FollowerConfig, Vocab};
use serde::{Deserialize, Serialize};
use sim::dataset::Split;
use sim::env::EnvConfig;
use sim::features::FeatureStore;
use sim::{BatchEnv, World};
use tch::{Device, Tensor, nn};
use transport::{OrderEpisode, WorkOrder};

pub use settings::{Mode, Options, RunRecord, Settings};

pub const GAMMA: f32 = 0.9;
pub const ORIENTATION: usize = 128;
pub const GRAD_CLIP: f64 = 40.0;

/// One line of `metrics.jsonl`: the iteration and, per split, the official metrics
/// (`nl, ne, sr, osr, spl, ndtw`, with `episodes` and `sdtw`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalRecord {
    pub iter: u64,
    /// V-trace's corrections over the iterations since the previous line.
    #[serde(default)]
    pub vtrace: VtraceSummary,
    #[serde(flatten)]
    pub splits: BTreeMap<String, sim::metrics::Summary>,
}

/// What V-trace corrected over some iterations: the RL steps of records acted by an
/// older policy (asynchronous actors), the mean importance ratio ρ = π/μ of their actions
/// before clipping, and the share clipped at ρ̄ = 1. Steps 0 (and the rest 0) when every
/// record was acted by the policy being trained.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct VtraceSummary {
    pub steps: u64,
    pub rho_mean: f64,
    pub rho_clipped: f64,
}

/// Running sums behind a [`VtraceSummary`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct VtraceTally {
    pub steps: u64,
    pub rho_sum: f64,
    pub clipped: u64,
}

impl VtraceTally {
    /// Counts the valid steps' `log_rho` (`[T][B]`, `valid` 1 while an episode acts).
    pub fn count(&mut self, log_rho: &[Vec<f32>], valid: &[Vec<f32>]) {
        for (rho, valid) in log_rho.iter().zip(valid) {
            for (&l, &v) in rho.iter().zip(valid) {
                if v > 0.0 {
                    let rho = f64::from(l).exp();
                    self.steps += 1;
                    self.rho_sum += rho;
                    self.clipped += u64::from(rho > 1.0);
                }
            }
        }
    }

    pub fn add(&mut self, other: VtraceTally) {
        self.steps += other.steps;
        self.rho_sum += other.rho_sum;
        self.clipped += other.clipped;
    }

    pub fn summary(&self) -> VtraceSummary {
        if self.steps == 0 {
            return VtraceSummary::default();
        }
        VtraceSummary {
            steps: self.steps,
            rho_mean: self.rho_sum / self.steps as f64,
            rho_clipped: self.clipped as f64 / self.steps as f64,
        }
    }
}

/// One delivery's part of an iteration's loss.
#[derive(Debug)]
pub struct LossPart {
    pub loss: Tensor,
    /// The success rate of a sampled rollout.
    pub sampled_sr: Option<f64>,
    pub trajectory: Trajectory,
    /// V-trace's corrections (none for a record of the policy being trained).
    pub vtrace: VtraceTally,
}

/// Seed of iteration `iter` of a run: every random draw of that iteration comes from it.
pub fn iteration_seed(run_seed: u64, iter: u64) -> u64 {
    derive_seed(run_seed, iter)
}

pub(crate) fn dataset_hash(train_file: &Path, store: &FeatureStore) -> Result<String> {
    let bytes = std::fs::read(train_file).with_context(|| format!("reading {}", train_file.display()))?;
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    h.update(&bytes);
    h.update(&(store.dim() as u64).to_le_bytes());
    for (s, v) in store.keys() {
        h.update(s.as_bytes());
        h.update(v.as_bytes());
    }
    Ok(format!("{:016x}", h.digest()))
}

/// The follower, its features, and the in-process actors that feed it.
#[derive(Debug)]
pub struct Trainer<'a> {
    pub featurizer: Featurizer,
    pub follower: Follower,
    pub vocab: &'a Vocab,
    /// One actor per rollout of an iteration: a teacher-forced one for IL, a sampling one
    /// for RL, both for IL+RL (each on its own batch).
    pub actors: Vec<Actor<'a>>,
    replay_env: BatchEnv<'a>,
    replay_timings: RolloutTimings,
    /// The second stage's augmentation, in `--mode bt`.
    pub back_translation: Option<BackTranslation<'a>>,
    /// Actor processes that run the rollouts on annotated episodes (none: in-process).
    pub remote: Option<remote::Remote>,
    /// V-trace's corrections since the last [`Trainer::take_vtrace`].
    vtrace: VtraceTally,
    /// Rollouts planned, by iteration, not yet trained on.
    planned: BTreeMap<u64, Vec<Job>>,
    planned_through: u64,
    /// The policy version being trained (the iteration's number less one).
    version: u64,
}

/// One planned rollout of an iteration.
#[derive(Debug)]
struct Job {
    slot: u32,
    feedback: Feedback,
    inputs: Vec<EpisodeInput>,
    seed: u64,
    /// A back-translation rollout: its draw and the augmentation routes whose
    /// instructions the actor asks the speaker service for (`inputs` is then empty).
    environment: Option<actor::EnvironmentDraw>,
    routes: Vec<sim::dataset::Route>,
}

/// Back translation's part of an iteration (released `bt.bash`): an IL and an RL rollout
/// of augmentation routes, each under its own environment draw, whose instructions the
/// speaker writes greedily right then.
#[derive(Debug)]
pub struct BackTranslation<'a> {
    pub speaker: model::speaker::Speaker,
    /// The speaker's weights.
    pub speaker_store: nn::VarStore,
    /// Seconds the speaker spent writing instructions (for benchmarks).
    pub speak_seconds: f64,
    pub world: &'a World,
    pub routes: Vec<sim::dataset::Route>,
    /// A teacher-forced and a sampling actor over the routes (ids 2 and 3).
    pub actors: Vec<Actor<'a>>,
    pub kind: actor::EnvDropKind,
    pub p: f64,
}

/// The environment of a back-translation rollout seeded `actor_seed`.
fn bt_draw(kind: actor::EnvDropKind, p: f64, actor_seed: u64) -> actor::EnvironmentDraw {
    actor::EnvironmentDraw {
        kind,
        seed: derive_seed(actor_seed, 0xe4d),
        p,
    }
}

/// λ of the IL loss: on annotated episodes and on augmented ones.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IlWeights {
    pub annotated: f64,
    pub augmented: f64,
}

/// What one iteration trains on: which losses, batch size per rollout, λ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mix {
    pub mode: Mode,
    pub batch: usize,
    pub lambda: f64,
    /// λ on augmented episodes (back translation).
    pub aug_lambda: f64,
}

/// What one training iteration did.
#[derive(Debug, Clone, Copy)]
pub struct IterationReport {
    pub loss: f64,
    /// Success rate of the sampled (RL) rollout on annotated episodes; NaN without one.
    pub sampled_sr: f64,
    pub episodes: usize,
    /// Decoder steps over the iteration's rollouts (each as long as its longest episode).
    pub steps: usize,
    /// Steps acted, summed over every episode of the iteration.
    pub episode_steps: usize,
}

impl<'a> Trainer<'a> {
    /// A trainer whose actors suit `mode`, their episode streams over `episodes` training
    /// episodes seeded from `seed`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        world: &'a World,
        featurizer: Featurizer,
        follower: Follower,
        vocab: &'a Vocab,
        env_config: EnvConfig,
        mode: Mode,
        episodes: usize,
        seed: u64,
    ) -> Trainer<'a> {
        let feedbacks: &[Feedback] = match mode {
            Mode::Il => &[Feedback::Teacher],
            Mode::Rl => &[Feedback::Sample],
            Mode::Ilrl | Mode::Bt => &[Feedback::Teacher, Feedback::Sample],
        };
        let actors = feedbacks
            .iter()
            .enumerate()
            .map(|(id, &f)| Actor::new(id as u32, f, world, env_config, episodes, seed))
            .collect();
        Trainer {
            featurizer,
            follower,
            vocab,
            actors,
            replay_env: BatchEnv::new(world, env_config),
            replay_timings: RolloutTimings::default(),
            back_translation: None,
            remote: None,
            vtrace: VtraceTally::default(),
            planned: BTreeMap::new(),
            planned_through: 0,
            version: 0,
        }
    }

    /// Adds back translation over `routes` with `speaker`, its actors' streams seeded from
    /// `seed`.
    #[allow(clippy::too_many_arguments)]
    pub fn with_back_translation(
        mut self,
        world: &'a World,
        (speaker, speaker_store): (model::speaker::Speaker, nn::VarStore),
        routes: Vec<sim::dataset::Route>,
        kind: actor::EnvDropKind,
        p: f64,
        env_config: EnvConfig,
        seed: u64,
    ) -> Trainer<'a> {
        let actors = [Feedback::Teacher, Feedback::Sample]
            .iter()
            .enumerate()
            .map(|(k, &f)| Actor::new(2 + k as u32, f, world, env_config, routes.len(), seed))
            .collect();
        self.back_translation = Some(BackTranslation {
            speaker,
            speaker_store,
            speak_seconds: 0.0,
            world,
            routes,
            actors,
            kind,
            p,
        });
        self
    }

    /// Skips the first `iterations` iterations' batches of every actor (to continue a run).
    pub fn skip(&mut self, iterations: u64, batch: usize) {
        let bt = self.back_translation.iter_mut().flat_map(|b| b.actors.iter_mut());
        for a in self.actors.iter_mut().chain(bt) {
            a.skip(iterations, batch);
        }
        self.planned.clear();
        self.planned_through = iterations;
    }

    /// Iteration `it`'s rollouts on annotated episodes, one per actor slot: its episodes
    /// from the slot's stream, its draws from the iteration's seed and the slot.
    fn plan(&mut self, split: &Split, batch: usize, it: u64, run_seed: u64) -> Vec<Job> {
        let seed = iteration_seed(run_seed, it);
        let vocab = self.vocab;
        let mut jobs: Vec<Job> = self
            .actors
            .iter_mut()
            .map(|a| Job {
                slot: a.id,
                feedback: a.feedback,
                inputs: a
                    .next_batch(batch)
                    .into_iter()
                    .map(|i| EpisodeInput::new(&split.episodes[i], vocab))
                    .collect(),
                seed: derive_seed(seed, u64::from(a.id)),
                environment: None,
                routes: Vec::new(),
            })
            .collect();
        // Back translation in actor processes: planned like the others, with the routes
        // and draws the in-process iteration would use.
        if self.remote.as_ref().is_some_and(|r| r.speaks)
            && let Some(bt) = &mut self.back_translation
        {
            for a in &mut bt.actors {
                let actor_seed = derive_seed(seed, u64::from(a.id));
                jobs.push(Job {
                    slot: a.id,
                    feedback: a.feedback,
                    inputs: Vec::new(),
                    seed: actor_seed,
                    environment: Some(bt_draw(bt.kind, bt.p, actor_seed)),
                    routes: a
                        .next_batch(batch)
                        .into_iter()
                        .map(|i| bt.routes[i].clone())
                        .collect(),
                });
            }
        }
        jobs
    }

    pub fn policy(&self) -> Policy<'_> {
        Policy {
            follower: &self.follower,
            featurizer: &self.featurizer,
            vocab: self.vocab,
        }
    }

    /// Time spent in rollouts (all actors and replays), by part.
    pub fn timings(&self) -> RolloutTimings {
        let mut t = self.replay_timings;
        let bt = self.back_translation.iter().flat_map(|b| b.actors.iter());
        for a in self.actors.iter().chain(bt) {
            t.env += a.timings.env;
            t.featurize += a.timings.featurize;
            t.forward += a.timings.forward;
        }
        t
    }

    /// V-trace's corrections since the last call.
    pub fn take_vtrace(&mut self) -> VtraceSummary {
        std::mem::take(&mut self.vtrace).summary()
    }

    /// The loss of one delivery, λ·L_IL for a teacher-forced rollout (λ of augmented
    /// episodes for a back-translation rollout) or L_RL for a sampled one, the sampled
    /// rollout's success rate, and the delivery's record. A record is replayed first; the
    /// RL loss of a record acted by an older policy is corrected by V-trace, its ρ from
    /// the record's behaviour log-probabilities and this policy's.
    pub fn loss(&mut self, delivery: Delivery, weights: IlWeights) -> Result<LossPart> {
        let rollout = match delivery {
            Delivery::Live(r) => r,
            Delivery::Record(t) => {
                // Tokens from elsewhere (a speaker service's) must be words of this vocabulary.
                let words = self.vocab.len() as i64;
                for e in &t.episodes {
                    if e.tokens.is_empty() || e.tokens.iter().any(|&w| !(0..words).contains(&w)) {
                        bail!(
                            "record of actor {}: episode {}: tokens outside the vocabulary of {words} words",
                            t.actor,
                            e.instr_id
                        );
                    }
                }
                let policy = Policy {
                    follower: &self.follower,
                    featurizer: &self.featurizer,
                    vocab: self.vocab,
                };
                replay(policy, &mut self.replay_env, &t, &mut self.replay_timings)
                    .with_context(|| format!("replaying a trajectory of actor {}", t.actor))?
            }
        };
        let device = self.featurizer.device();
        let n = rollout.trajectory.episodes.len();
        let valid = rollout.valid(device);
        let Rollout {
            trajectory: t,
            graph: g,
        } = rollout;
        match t.feedback {
            Feedback::Teacher => {
                let il_weight = if t.environment.is_some() {
                    weights.augmented
                } else {
                    weights.annotated
                };
                let loss = il_loss(&Graph::stack(&g.teacher_log_probs), &valid, n as i64);
                Ok(LossPart {
                    loss: loss * il_weight,
                    sampled_sr: None,
                    trajectory: t,
                    vtrace: VtraceTally::default(),
                })
            }
            Feedback::Sample if t.policy_version < self.version => {
                // Acted by an older policy (asynchronous actors): V-trace corrects for it.
                let (log_probs, values) = (Graph::stack(&g.log_probs), Graph::stack(&g.values));
                let host = |x: &Tensor| -> Vec<Vec<f32>> {
                    let flat = Vec::<f32>::try_from(x.detach().to_device(tch::Device::Cpu).view([-1]))
                        .expect("f32 rows");
                    flat.chunks(n.max(1)).map(<[f32]>::to_vec).collect()
                };
                let target = host(&log_probs);
                let log_rho: Vec<Vec<f32>> = target
                    .iter()
                    .enumerate()
                    .map(|(step, row)| {
                        row.iter()
                            .zip(&t.episodes)
                            .map(|(lp, e)| e.log_probs.get(step).map_or(0.0, |mu| lp - mu))
                            .collect()
                    })
                    .collect();
                let valid_rows = t.valid();
                let mut tally = VtraceTally::default();
                tally.count(&log_rho, &valid_rows);
                let (targets, advantages) = vtrace(
                    &t.rewards(),
                    &host(&values),
                    &log_rho,
                    &valid_rows,
                    &t.bootstrap(),
                    GAMMA,
                );
                let loss = vtrace_loss(
                    &log_probs,
                    &values,
                    &Graph::stack(&g.entropies),
                    &actor::rollout::matrix(&targets, n, device),
                    &actor::rollout::matrix(&advantages, n, device),
                    &valid,
                );
                self.vtrace.add(tally);
                Ok(LossPart {
                    loss,
                    sampled_sr: Some(t.success_rate()),
                    trajectory: t,
                    vtrace: tally,
                })
            }
            Feedback::Sample => {
                let returns = discounted_returns(&t.rewards(), &t.bootstrap(), GAMMA);
                let returns = actor::rollout::matrix(&returns, n, device);
                let loss = a2c_loss(
                    &Graph::stack(&g.log_probs),
                    &Graph::stack(&g.values),
                    &Graph::stack(&g.entropies),
                    &returns,
                    &valid,
                );
                Ok(LossPart {
                    loss,
                    sampled_sr: Some(t.success_rate()),
                    trajectory: t,
                    vtrace: VtraceTally::default(),
                })
            }
            Feedback::Argmax => bail!("a greedy rollout carries no training signal"),
        }
    }

    /// Iteration `iter` of a run seeded `run_seed`: each actor's rollout (whose forward
    /// pass is the loss's) through the queue, then backward, clip and step.
    pub fn iteration(
        &mut self,
        optimizer: &mut RmsProp,
        split: &Split,
        mix: Mix,
        iter: u64,
        run_seed: u64,
        backward_seconds: &mut f64,
    ) -> Result<IterationReport> {
        let seed = iteration_seed(run_seed, iter);
        let version = iter - 1;
        let weights = IlWeights {
            annotated: if matches!(mix.mode, Mode::Ilrl | Mode::Bt) {
                mix.lambda
            } else {
                1.0
            },
            augmented: mix.aug_lambda,
        };
        self.version = version;
        // This iteration's rollouts on annotated episodes, and with asynchronous actors
        // the next `max_lag` iterations' too, planned in order.
        let ahead = self.remote.as_ref().and_then(|r| r.max_lag).unwrap_or(0);
        while self.planned_through < iter + ahead {
            let it = self.planned_through + 1;
            let jobs = self.plan(split, mix.batch, it, run_seed);
            self.planned.insert(it, jobs);
            self.planned_through = it;
        }
        // Each rollout's loss goes backward as soon as it is there (gradients accumulate;
        // the weights do not change before the step), so one rollout's graph is alive at
        // a time, in slot order whatever the transport.
        optimizer.zero_grad();
        let mut sum = Accumulated::new(self.featurizer.device());
        if let Some(mut remote) = self.remote.take() {
            let world = self.replay_env.world();
            remote.publish(version);
            for (&it, jobs) in self.planned.range(iter..) {
                if it <= remote.dispatched_through {
                    continue;
                }
                let orders: Vec<WorkOrder> = jobs
                    .iter()
                    .map(|j| WorkOrder {
                        id: it * 16 + u64::from(j.slot),
                        policy_version: version,
                        feedback: j.feedback,
                        slot: j.slot,
                        seed: j.seed,
                        environment: j.environment,
                        episodes: if j.routes.is_empty() {
                            j.inputs.iter().map(|e| order_episode(world, e)).collect()
                        } else {
                            j.routes.iter().map(|r| bt_order_episode(world, r)).collect()
                        },
                        speak: !j.routes.is_empty(),
                    })
                    .collect();
                remote.dispatch(orders);
                remote.dispatched_through = it;
            }
            let jobs = self.planned.remove(&iter).expect("planned");
            let ids = jobs.iter().map(|j| iter * 16 + u64::from(j.slot)).collect();
            let collected = remote.collect(ids, version, |arrival| {
                let part = self.loss(Delivery::Record(arrival.trajectory), weights)?;
                sum.add(&self.follower, part);
                Ok(())
            });
            self.remote = Some(remote);
            collected?;
        } else {
            let jobs = self.planned.remove(&iter).expect("planned");
            for (k, j) in jobs.iter().enumerate() {
                let policy = Policy {
                    follower: &self.follower,
                    featurizer: &self.featurizer,
                    vocab: self.vocab,
                };
                let rollout = self.actors[k].act_on(policy, &j.inputs, version, j.seed, None);
                let part = self.loss(Delivery::Live(rollout), weights)?;
                sum.add(&self.follower, part);
            }
        }
        let bt_here = self.remote.as_ref().is_none_or(|r| !r.speaks);
        let bt_actors = match &self.back_translation {
            Some(bt) if bt_here => bt.actors.len(),
            _ => 0,
        };
        // Every back-translation rollout's routes and draw, their instructions written in
        // one decode, then the rollouts one after the other.
        let mut planned_bt = Vec::with_capacity(bt_actors);
        if let Some(bt) = self.back_translation.as_mut().filter(|_| bt_actors > 0) {
            for a in &mut bt.actors {
                let actor_seed = derive_seed(seed, u64::from(a.id));
                let routes = a.next_batch(mix.batch);
                planned_bt.push((actor_seed, bt_draw(bt.kind, bt.p, actor_seed), routes));
            }
        }
        if let Some(bt) = self.back_translation.as_ref().filter(|_| bt_actors > 0) {
            let routes: Vec<Vec<&sim::dataset::Route>> = planned_bt
                .iter()
                .map(|(_, _, r)| r.iter().map(|&i| &bt.routes[i]).collect())
                .collect();
            let groups: Vec<(&[&sim::dataset::Route], &actor::EnvironmentDraw)> = planned_bt
                .iter()
                .zip(&routes)
                .map(|((_, draw, _), r)| (&r[..], draw))
                .collect();
            let clock = Instant::now();
            let inputs = actor::speak::back_translate(&bt.speaker, &self.featurizer, bt.world, &groups)?;
            let speak_seconds = clock.elapsed().as_secs_f64();
            for (k, ((actor_seed, draw, _), inputs)) in planned_bt.iter().zip(inputs).enumerate() {
                let policy = Policy {
                    follower: &self.follower,
                    featurizer: &self.featurizer,
                    vocab: self.vocab,
                };
                let a = &mut self.back_translation.as_mut().expect("back translation").actors[k];
                let rollout = a.act_on(policy, &inputs, version, *actor_seed, Some(*draw));
                let part = self.loss(Delivery::Live(rollout), weights)?;
                sum.add(&self.follower, part);
            }
            self.back_translation
                .as_mut()
                .expect("back translation")
                .speak_seconds += speak_seconds;
        }
        let clock = Instant::now();
        model::follower::clip_gradients(optimizer, GRAD_CLIP);
        optimizer.step();
        *backward_seconds += sum.backward_seconds + clock.elapsed().as_secs_f64();
        let Accumulated {
            loss,
            sampled_sr,
            episodes,
            steps,
            episode_steps,
            ..
        } = sum;
        Ok(IterationReport {
            loss: loss.double_value(&[]),
            sampled_sr,
            episodes,
            steps,
            episode_steps,
        })
    }
}

/// An iteration's losses so far: each part's graph is freed by its backward; what is kept
/// is the sum's value and the counts.
struct Accumulated {
    loss: Tensor,
    sampled_sr: f64,
    episodes: usize,
    steps: usize,
    episode_steps: usize,
    backward_seconds: f64,
}

impl Accumulated {
    fn new(device: Device) -> Accumulated {
        Accumulated {
            loss: Tensor::zeros([], (tch::Kind::Float, device)),
            sampled_sr: f64::NAN,
            episodes: 0,
            steps: 0,
            episode_steps: 0,
            backward_seconds: 0.0,
        }
    }

    /// Counts a rollout's loss and takes its gradients.
    fn add(&mut self, follower: &Follower, part: LossPart) {
        let LossPart {
            loss,
            sampled_sr: sr,
            trajectory: t,
            ..
        } = part;
        self.episodes += t.episodes.len();
        self.steps += t.steps();
        self.episode_steps += t.episodes.iter().map(|e| e.actions.len()).sum::<usize>();
        if t.environment.is_none() {
            self.sampled_sr = sr.unwrap_or(self.sampled_sr);
        }
        let clock = Instant::now();
        follower.backward(&loss);
        self.backward_seconds += clock.elapsed().as_secs_f64();
        self.loss += loss.detach();
    }
}

/// Nanoseconds since the epoch, for run ids.
fn started_nanos() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos())
}

/// A back-translation episode of a work order: its route, by ids, and no tokens yet.
fn bt_order_episode(world: &World, r: &sim::dataset::Route) -> OrderEpisode {
    let scan = world.scan(r.scan);
    OrderEpisode {
        instr_id: actor::speak::bt_instr_id(r),
        scan: scan.name().to_owned(),
        start: scan.viewpoint_id(r.start()).to_owned(),
        goal: scan.viewpoint_id(r.goal()).to_owned(),
        heading: r.heading,
        tokens: Vec::new(),
        path: r.path.iter().map(|&v| scan.viewpoint_id(v).to_owned()).collect(),
    }
}

/// An episode of a work order, by ids.
fn order_episode(world: &World, e: &EpisodeInput) -> OrderEpisode {
    let scan = world.scan(e.start.scan);
    OrderEpisode {
        instr_id: e.instr_id.clone(),
        scan: scan.name().to_owned(),
        start: scan.viewpoint_id(e.start.start).to_owned(),
        goal: scan.viewpoint_id(e.start.goal).to_owned(),
        heading: e.start.heading,
        tokens: e.tokens.clone(),
        path: Vec::new(),
    }
}

/// `metrics.jsonl` rewritten with the evaluations a checkpoint covers (so a resumed run
/// counts nothing twice), open for the next ones.
pub(crate) fn rewrite_metrics<T: Serialize>(path: &Path, records: &[T]) -> Result<std::fs::File> {
    let mut file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    for r in records {
        writeln!(file, "{}", serde_json::to_string(r)?)?;
    }
    Ok(file)
}

/// A run's `best/` (written when the selection score improves, or at the end when there
/// is no selection split) and `last/` (after every evaluation, so it always matches the
/// newest metrics line, and at the end).
pub(crate) struct Checkpoints<'a> {
    out: &'a Path,
    selecting: bool,
    best: f64,
}

impl<'a> Checkpoints<'a> {
    /// With the selection scores of the evaluations a resumed run already has.
    pub(crate) fn new(out: &'a Path, selecting: bool, earlier: impl Iterator<Item = f64>) -> Checkpoints<'a> {
        Checkpoints {
            out,
            selecting,
            best: earlier.fold(f64::NEG_INFINITY, f64::max),
        }
    }

    /// After an evaluation with selection score `score`; `save` writes a folder.
    pub(crate) fn evaluated(
        &mut self,
        score: Option<f64>,
        save: impl Fn(&Path) -> Result<(), checkpoint::CheckpointError>,
    ) -> Result<()> {
        if let Some(score) = score
            && score > self.best
        {
            self.best = score;
            save(&self.out.join("best"))?;
        }
        Ok(save(&self.out.join("last"))?)
    }

    /// When the run stops.
    pub(crate) fn finished(
        &self,
        save: impl Fn(&Path) -> Result<(), checkpoint::CheckpointError>,
    ) -> Result<()> {
        save(&self.out.join("last"))?;
        if !self.selecting {
            save(&self.out.join("best"))?;
        }
        Ok(())
    }
}

/// The training progress bar, at `done` of `iters`.
pub(crate) fn progress_bar(iters: u64, done: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(iters);
    bar.set_position(done);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}",
        )
        .expect("valid template"),
    );
    bar
}

/// Makes `out` ready for a run: kept as it is to resume one, emptied of an old run only
/// with `force`.
pub(crate) fn prepare_run_dir(out: &Path, resume: bool, force: bool) -> Result<()> {
    let existing = out.join("metrics.jsonl").exists() || out.join("last").exists();
    if !resume {
        if existing && !force {
            bail!(
                "{}: a run is already there (use --resume to continue it or --force to overwrite it)",
                out.display()
            );
        }
        remove_run(out)?;
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))
}

fn remove_run(out: &Path) -> Result<()> {
    for stale in ["metrics.jsonl", "curve.png", "last", "best"] {
        let p = out.join(stale);
        if p.is_dir() {
            std::fs::remove_dir_all(&p).with_context(|| format!("removing {}", p.display()))?;
        } else if p.exists() {
            std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    Ok(())
}

/// The lines of a `metrics.jsonl`, each naming its line when it does not parse.
pub(crate) fn read_metrics<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).with_context(|| format!("{}:{}: bad metrics line", path.display(), i + 1))
        })
        .collect()
}

/// A run's data: the dataset folder (default: the built-in synthetic world, generated
/// into `out/world`), its feature store, the evaluation splits (default: val_seen and
/// val_unseen where present) and the selection split (default: val_unseen, else the
/// first).
pub fn resolve_data(
    out: &Path,
    data_dir: Option<&Path>,
    features: Option<&Path>,
    eval_splits: &[String],
    select_split: Option<&str>,
) -> Result<(
    std::path::PathBuf,
    std::path::PathBuf,
    Vec<String>,
    Option<String>,
)> {
    let data_dir = match data_dir {
        Some(d) => d.to_owned(),
        None => {
            let d = out.join("world");
            if !d.join("R2R_train.json").is_file() {
                tracing::info!("generating the default synthetic world into {}", d.display());
                sim::synth::write_world(&sim::synth::SynthConfig::default(), &d)?;
            }
            d
        }
    };
    let features = sim::features::store_path(features, &data_dir)?;
    let eval_splits: Vec<String> = if eval_splits.is_empty() {
        ["val_seen", "val_unseen"]
            .iter()
            .filter(|s| sim::world::split_path(&data_dir, s).is_file())
            .map(|s| (*s).to_owned())
            .collect()
    } else {
        eval_splits.to_vec()
    };
    let select_split = select_split
        .map(str::to_owned)
        .or_else(|| eval_splits.iter().find(|s| *s == "val_unseen").cloned())
        .or_else(|| eval_splits.first().cloned());
    if let Some(s) = &select_split
        && !eval_splits.contains(s)
    {
        bail!("--select-split {s} is not among the evaluation splits {eval_splits:?}");
    }
    Ok((data_dir, features, eval_splits, select_split))
}

/// Exit status of a process ended by a second SIGINT or SIGTERM (128 + SIGINT, as a
/// shell reports an interrupted program).
pub const SECOND_SIGNAL_EXIT: i32 = 130;

/// Installs SIGINT/SIGTERM handlers that raise the returned flag; a second signal while
/// the flag is up ends the process at once with [`SECOND_SIGNAL_EXIT`].
pub fn stop_flag() -> Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // Runs before the flag is raised: on the first signal it finds the flag down.
        signal_hook::flag::register_conditional_shutdown(signal, SECOND_SIGNAL_EXIT, Arc::clone(&flag))
            .context("installing the signal handler")?;
        signal_hook::flag::register(signal, Arc::clone(&flag)).context("installing the signal handler")?;
    }
    Ok(flag)
}

/// The progress bar (or, without a terminal, a line every 50 iterations) and the rates
/// the metrics exporter serves.
struct Progress {
    bar: indicatif::ProgressBar,
    interactive: bool,
    started: Instant,
    iters: u64,
    episodes: usize,
    episode_steps: usize,
}

impl Progress {
    fn new(iters: u64, done: u64) -> Progress {
        Progress {
            bar: progress_bar(iters, done),
            interactive: std::io::IsTerminal::is_terminal(&std::io::stderr()),
            started: Instant::now(),
            iters,
            episodes: 0,
            episode_steps: 0,
        }
    }

    /// Iteration `iter` is done (`first`: the first of this invocation); `eval_sr`: the
    /// selection split's success rate at the last evaluation.
    fn iteration(
        &mut self,
        iter: u64,
        first: bool,
        report: &IterationReport,
        eval_sr: Option<f64>,
        exported: &metrics::LearnerMetrics,
    ) {
        self.episodes += report.episodes;
        self.episode_steps += report.episode_steps;
        let seconds = self.started.elapsed().as_secs_f64();
        exported.iterations.inc();
        exported
            .episode_steps_per_second
            .set(self.episode_steps as f64 / seconds);
        let rate = self.episodes as f64 / seconds;
        let eval_sr = eval_sr.map_or(String::from("-"), |sr| format!("{:.1}%", 100.0 * sr));
        // IL-only runs have no sampled rollout to report.
        let sampled = if report.sampled_sr.is_nan() {
            String::new()
        } else {
            format!("  sampled SR {:.1}%", 100.0 * report.sampled_sr)
        };
        let message = format!(
            "loss {:.3}{sampled}  eval SR {eval_sr}  {rate:.0} ep/s",
            report.loss
        );
        self.bar.set_position(iter);
        self.bar.set_message(message.clone());
        if !self.interactive && (iter % 50 == 0 || first) {
            eprintln!("iter {iter}/{}  {message}", self.iters);
        }
    }
}

/// What a run reads before it trains: the world, its features, the splits, the
/// vocabulary and the follower's configuration (a checkpoint's, when there is one).
struct Inputs {
    world: World,
    store: FeatureStore,
    train_split: Split,
    evals: Vec<Split>,
    hash: String,
    vocab: Vocab,
    config: FollowerConfig,
}

fn load_inputs(record: &RunRecord, resumed: Option<&Manifest>, init: Option<&Manifest>) -> Result<Inputs> {
    let world = World::load(&record.data_dir)?;
    let store = FeatureStore::open(&record.features)?;
    let train_file = sim::world::split_path(&record.data_dir, &record.train_split);
    let train_split = Split::load(&record.data_dir, &record.train_split, &world)?;
    if train_split.episodes.is_empty() {
        bail!("{}: no episodes to train on", train_file.display());
    }
    let evals: Vec<Split> = record
        .eval_splits
        .iter()
        .map(|s| Split::load(&record.data_dir, s, &world))
        .collect::<Result<_, _>>()?;
    let hash = dataset_hash(&train_file, &store)?;
    let vocab = match (resumed, init) {
        (None, Some(m)) => m.vocab.clone(),
        (Some(m), _) => {
            if m.dataset_hash != hash {
                bail!(
                    "--resume: the training split or feature store changed since the checkpoint (dataset hash {} ≠ {hash})",
                    m.dataset_hash
                );
            }
            m.vocab.clone()
        }
        (None, None) => Vocab::build(
            train_split.episodes.iter().map(|e| e.instruction.as_str()),
            record.min_count,
        ),
    };
    let config = match resumed.or(init) {
        Some(m) => m.follower.clone(),
        None => FollowerConfig::paper(vocab.len() as i64, store.dim() as i64),
    };
    Ok(Inputs {
        world,
        store,
        train_split,
        evals,
        hash,
        vocab,
        config,
    })
}

/// Trains as `settings` say until done or `stop` is raised; returns the last evaluation.
pub fn train(settings: &Settings, stop: &Arc<AtomicBool>) -> Result<Option<EvalRecord>> {
    tch::set_num_threads(settings.threads);
    let out = &settings.out;
    prepare_run_dir(out, settings.resume, settings.force)?;
    let resumed: Option<Manifest> = if settings.resume {
        let manifest = checkpoint::read_manifest(&out.join("last"))
            .with_context(|| format!("--resume: no run to continue in {}", out.display()))?;
        Some(manifest)
    } else {
        None
    };

    let record = run_record(settings, resumed.as_ref())?;
    // Back translation fine-tunes a follower: its weights, vocabulary and optimizer state.
    let init: Option<Manifest> = match (&record.back_translation, &resumed) {
        (Some(bt), None) => Some(
            checkpoint::read_manifest(&bt.init).with_context(|| format!("--init {}", bt.init.display()))?,
        ),
        _ => None,
    };

    let Inputs {
        world,
        store,
        train_split,
        evals,
        hash,
        vocab,
        config,
    } = load_inputs(&record, resumed.as_ref(), init.as_ref())?;
    let mut vs = nn::VarStore::new(settings.device);
    tch::manual_seed(record.seed as i64);
    let follower = Follower::new(&vs.root(), config.clone());
    let mut optimizer = RmsProp::new(vs.variables(), record.lr);
    let (start_iter, mut metrics) = restore(
        out,
        init.as_ref(),
        resumed.as_ref(),
        &record,
        &mut vs,
        &mut optimizer,
        store.dim() as i64,
    )?;
    let featurizer = Featurizer::new(&store, &world, ORIENTATION, settings.device)?;
    let env_config = record.env_config();
    let mut trainer = Trainer::new(
        &world,
        featurizer,
        follower,
        &vocab,
        env_config,
        record.mode,
        train_split.episodes.len(),
        record.seed,
    );
    if let Some(bt) = &record.back_translation {
        trainer = with_back_translation(trainer, bt, &record, &world, &store, &vocab, settings.device)?;
    }
    trainer.skip(start_iter - 1, record.batch);
    if let Some(d) = &settings.distributed {
        let run = RunParts {
            settings,
            record: &record,
            config: &config,
            env_config,
            world: &world,
            store: &store,
        };
        let mut remote = start_remote(d, &run, &vs)?;
        remote.stop_on(Arc::clone(stop));
        trainer.remote = Some(remote);
    }
    let manifest_for = |iteration: u64| Manifest {
        format: 1,
        follower: config.clone(),
        vocab: vocab.clone(),
        dataset_hash: hash.clone(),
        feature_store: record.features.display().to_string(),
        iteration,
        seed: record.seed,
        mode: format!("{:?}", record.mode).to_lowercase(),
        lr: record.lr,
        training: serde_json::to_value(&record).expect("serialisable"),
    };
    let mut metrics_file = rewrite_metrics(&out.join("metrics.jsonl"), &metrics)?;
    let select = record.select_split.clone();
    let earlier = metrics
        .iter()
        .filter_map(|r| select.as_ref().and_then(|s| r.splits.get(s)).map(|m| m.sr));
    let mut checkpoints = Checkpoints::new(out, select.is_some(), earlier);
    tracing::info!(
        episodes = train_split.episodes.len(),
        vocab = vocab.len(),
        feature_dim = store.dim(),
        mode = ?record.mode,
        "training on {}",
        record.data_dir.display()
    );
    let mut progress = Progress::new(settings.iters, start_iter - 1);
    let mix = Mix {
        mode: record.mode,
        batch: record.batch,
        lambda: record.lambda,
        aug_lambda: record.back_translation.as_ref().map_or(0.0, |b| b.aug_lambda),
    };
    let exported = Arc::new(metrics::LearnerMetrics::default());
    if let Some(addr) = settings.metrics_addr {
        exported.serve(addr)?;
    }
    let mut backward = 0.0;
    let mut last_eval = metrics.last().cloned();
    let mut completed = start_iter - 1;
    for iter in start_iter..=settings.iters {
        let report = match trainer.iteration(
            &mut optimizer,
            &train_split,
            mix,
            iter,
            record.seed,
            &mut backward,
        ) {
            Ok(report) => report,
            Err(e) if e.is::<remote::Interrupted>() => {
                // Nothing of this iteration was applied: `last/` is the one before.
                progress.bar.suspend(|| {
                    tracing::info!(
                        "stopping during iteration {iter} as asked: {e}; keeping iteration {completed}"
                    )
                });
                break;
            }
            Err(e) => return Err(e),
        };
        completed = iter;
        let last_sr = last_eval
            .as_ref()
            .and_then(|r| select.as_ref().and_then(|s| r.splits.get(s)))
            .map(|m| m.sr);
        progress.iteration(iter, iter == start_iter, &report, last_sr, &exported);
        if let Some(r) = &mut trainer.remote {
            r.export(&exported);
        }
        let out_of_time = settings
            .minutes
            .is_some_and(|m| progress.started.elapsed().as_secs_f64() >= 60.0 * m);
        if iter % record.eval_every == 0 || iter == settings.iters || out_of_time {
            let evaluation = evaluate(&mut trainer, &world, &evals, env_config, iter, &progress.bar)?;
            writeln!(metrics_file, "{}", serde_json::to_string(&evaluation)?)?;
            metrics_file.flush()?;
            metrics.push(evaluation.clone());
            if let Err(e) = curve::plot(&out.join("curve.png"), &metrics) {
                tracing::warn!("curve.png not drawn: {e}");
            }
            let score = select.as_ref().map(|sel| evaluation.splits[sel].sr);
            checkpoints.evaluated(score, |dir| {
                checkpoint::save(dir, &vs, &optimizer.state(), &manifest_for(iter))
            })?;
            last_eval = Some(evaluation);
        } else if iter % settings.save_every == 0 {
            checkpoint::save(&out.join("last"), &vs, &optimizer.state(), &manifest_for(iter))?;
        }
        if stop.load(Ordering::Relaxed) {
            progress
                .bar
                .suspend(|| tracing::info!("stopping after iteration {iter} as asked"));
            break;
        }
        if out_of_time {
            progress
                .bar
                .suspend(|| tracing::info!("stopping after iteration {iter}: the --minutes budget is spent"));
            break;
        }
    }
    progress.bar.finish_and_clear();
    if let Some(r) = &trainer.remote {
        r.log_summary();
    }
    checkpoints.finished(|dir| checkpoint::save(dir, &vs, &optimizer.state(), &manifest_for(completed)))?;
    // Evaluations after the checkpointed iteration are dropped from metrics on resume.
    Ok(last_eval)
}

/// The run's settings: from the flags, or from the checkpoint being continued (whose
/// settings a contradicting flag may not change).
fn run_record(settings: &Settings, resumed: Option<&Manifest>) -> Result<RunRecord> {
    let out = &settings.out;
    Ok(match resumed {
        Some(m) => {
            let record: RunRecord = serde_json::from_value(m.training.clone())
                .context("--resume: the checkpoint lacks its run settings")?;
            record
                .check_resume(&settings.explicit)
                .with_context(|| format!("continuing {}", out.display()))?;
            record
        }
        None => {
            let (data_dir, features, eval_splits, select_split) = resolve_data(
                out,
                settings.data_dir.as_deref(),
                settings.features.as_deref(),
                &settings.eval_splits,
                settings.select_split.as_deref(),
            )?;
            RunRecord {
                data_dir,
                features,
                train_split: settings.train_split.clone(),
                mode: settings.mode,
                batch: settings.batch,
                lambda: settings.lambda,
                lr: settings.lr,
                eval_every: settings.eval_every,
                eval_splits,
                select_split,
                seed: settings.seed,
                min_count: settings.min_count,
                max_steps: settings.max_steps,
                reward: settings.reward,
                back_translation: settings.back_translation.clone(),
            }
        }
    })
}

/// The weights and optimizer state a run starts from — those of `--init` for back
/// translation, of `last/` on resume — and, on resume, the next iteration and the
/// evaluations the checkpoint covers. A fresh run starts at iteration 1 with none.
fn restore(
    out: &Path,
    init: Option<&Manifest>,
    resumed: Option<&Manifest>,
    record: &RunRecord,
    vs: &mut nn::VarStore,
    optimizer: &mut RmsProp,
    feature_dim: i64,
) -> Result<(u64, Vec<EvalRecord>)> {
    let mut metrics: Vec<EvalRecord> = Vec::new();
    let mut start_iter = 1;
    if let (Some(m), Some(bt)) = (init, &record.back_translation) {
        checkpoint::load_weights(&bt.init, vs, m, feature_dim)?;
        // The released code continues the optimizer it loads with the weights.
        match checkpoint::load_optimizer(&bt.init)
            .map_err(anyhow::Error::from)
            .and_then(|state| {
                optimizer
                    .load_state(&state)
                    .map_err(|reason| anyhow::anyhow!("{}: {reason}", bt.init.display()))
            }) {
            Ok(()) => {}
            Err(e) => tracing::warn!("--init: starting RMSprop afresh: {e:#}"),
        }
        tracing::info!(
            "fine-tuning {} (iteration {}) with back translation",
            bt.init.display(),
            m.iteration
        );
    }
    if let Some(m) = resumed {
        let last = out.join("last");
        checkpoint::load_weights(&last, vs, m, feature_dim)?;
        optimizer
            .load_state(&checkpoint::load_optimizer(&last)?)
            .map_err(|reason| anyhow::anyhow!("{}: {reason}", last.display()))?;
        start_iter = m.iteration + 1;
        metrics = read_metrics::<EvalRecord>(&out.join("metrics.jsonl"))?
            .into_iter()
            .filter(|r| r.iter <= m.iteration)
            .collect();
        tracing::info!("resuming {} at iteration {start_iter}", out.display());
    }
    Ok((start_iter, metrics))
}

/// Adds back translation to `trainer`: the speaker of `bt` (sharing the follower's
/// vocabulary) and the augmentation routes (a split of the folder by name, or any
/// R2R-format file by path).
fn with_back_translation<'a>(
    trainer: Trainer<'a>,
    bt: &settings::BackTranslationRecord,
    record: &RunRecord,
    world: &'a World,
    store: &FeatureStore,
    vocab: &Vocab,
    device: tch::Device,
) -> Result<Trainer<'a>> {
    let speaker = checkpoint::load_speaker(&bt.speaker, store.dim() as i64, device, Some(vocab))
        .with_context(|| format!("--speaker {}", bt.speaker.display()))?;
    // A split of the dataset folder by name, or any R2R-format file by path.
    let aug_file = if bt.aug_split.ends_with(".json") {
        std::path::PathBuf::from(&bt.aug_split)
    } else {
        sim::world::split_path(&record.data_dir, &bt.aug_split)
    };
    let aug = Split::load_file(&aug_file, &bt.aug_split, world)?;
    if aug.routes.is_empty() {
        bail!("{}: no augmentation routes", aug_file.display());
    }
    tracing::info!(routes = aug.routes.len(), envdrop = ?bt.envdrop, p = bt.envdrop_p, "back translation on {}", bt.aug_split);
    Ok(trainer.with_back_translation(
        world,
        (speaker.speaker, speaker.vs),
        aug.routes,
        bt.envdrop.kind(),
        bt.envdrop_p,
        record.env_config(),
        record.seed,
    ))
}

/// What the learner's helpers read of a run being set up.
struct RunParts<'r> {
    settings: &'r Settings,
    record: &'r RunRecord,
    config: &'r FollowerConfig,
    env_config: EnvConfig,
    world: &'r World,
    store: &'r FeatureStore,
}

/// Actor processes for the run: the intake served, local actors started, and for back
/// translation the speaker service they ask (the one named, else one started here).
fn start_remote(d: &settings::Distributed, run: &RunParts<'_>, vs: &nn::VarStore) -> Result<remote::Remote> {
    let RunParts {
        settings,
        record,
        config,
        env_config,
        world,
        store,
    } = run;
    let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    variables.sort_by(|a, b| a.0.cmp(&b.0));
    // Back translation with actor processes: they ask a speaker service for the
    // instructions (the one named, else one this learner starts).
    let mut speaker_process = None;
    let speaker = match &record.back_translation {
        Some(bt) if d.actors > 0 || d.listen_given => {
            let endpoint = match &d.speaker_endpoint {
                Some(url) => url.clone(),
                None => {
                    let (process, url) = remote::start_speaker(
                        &bt.speaker,
                        &record.data_dir,
                        &record.features,
                        settings.threads.max(1) as usize,
                        record.batch.max(64),
                    )?;
                    speaker_process = Some(process);
                    url
                }
            };
            let iteration = checkpoint::read_speaker_manifest(&bt.speaker)?.iteration;
            Some(transport::speaker::SpeakerUse {
                endpoint,
                version: serving::model_version(&bt.speaker, iteration)?,
            })
        }
        _ => None,
    };
    let actor_config = transport::worker::ActorConfig {
        follower: (*config).clone(),
        orientation: ORIENTATION,
        max_steps: env_config.max_steps,
        reward: env_config.reward,
        success_radius: env_config.success_radius,
        speaker: speaker.clone(),
    };
    let info = transport::RunInfo {
        run: format!("{:x}-{:x}", std::process::id(), started_nanos()),
        dataset_hash: transport::fingerprint::world_hash(world),
        feature_hash: transport::fingerprint::store_hash(store),
        config_json: serde_json::to_string(&actor_config)?,
    };
    let mut remote = remote::Remote::start(d, info, variables, &record.data_dir, &record.features)?;
    if speaker.is_some() {
        remote.speak_through(speaker_process.unwrap_or_default());
    }
    Ok(remote)
}

/// Evaluates the current policy on every split (greedy), logging each.
fn evaluate(
    trainer: &mut Trainer<'_>,
    world: &World,
    evals: &[Split],
    env_config: EnvConfig,
    iter: u64,
    bar: &indicatif::ProgressBar,
) -> Result<EvalRecord> {
    let vtrace = trainer.take_vtrace();
    let mut evaluation = EvalRecord {
        iter,
        vtrace,
        splits: BTreeMap::new(),
    };
    for split in evals {
        let (_, r) = actor::eval::evaluate(trainer.policy(), world, split, 64, env_config)?;
        let s = r.summary;
        evaluation.splits.insert(split.name.clone(), s);
        bar.suspend(
            || tracing::info!(iter, split = %split.name, sr = s.sr, spl = s.spl, ne = s.ne, "evaluation"),
        );
    }
    Ok(evaluation)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A record from another process is replayed into the same loss, with gradients, as
    /// the live rollout it was made from.
    #[test]
    fn a_delivered_record_gives_the_live_rollouts_loss() {
        tch::set_num_threads(1);
        let dir = tempfile::tempdir().unwrap();
        let config = sim::synth::SynthConfig {
            seed: 4,
            buildings: 1,
            unseen_buildings: 0,
            feature_dim: 16,
            train_routes_per_building: 6,
            val_seen_routes_per_building: 0,
            val_unseen_routes_per_building: 0,
            aug_routes_per_building: 0,
            ..Default::default()
        };
        sim::synth::write_world(&config, dir.path()).unwrap();
        let world = World::load(dir.path()).unwrap();
        let store = FeatureStore::open(&dir.path().join("features/default.r2rf")).unwrap();
        let split = Split::load(dir.path(), "train", &world).unwrap();
        let vocab = Vocab::build(split.episodes.iter().map(|e| e.instruction.as_str()), 1);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut follower_config = FollowerConfig::paper(vocab.len() as i64, 16);
        (follower_config.hidden, follower_config.encoder_hidden) = (32, 16);
        let follower = Follower::new(&vs.root(), follower_config);
        let featurizer = Featurizer::new(&store, &world, ORIENTATION, tch::Device::Cpu).unwrap();
        let mut trainer = Trainer::new(
            &world,
            featurizer,
            follower,
            &vocab,
            EnvConfig::default(),
            Mode::Ilrl,
            split.episodes.len(),
            3,
        );
        assert_eq!(trainer.actors.len(), 2);
        for id in 0..2 {
            let (actor_id, feedback) = (trainer.actors[id].id, trainer.actors[id].feedback);
            let mut actor = Actor::new(
                actor_id,
                feedback,
                &world,
                EnvConfig::default(),
                split.episodes.len(),
                3,
            );
            let live = actor.act(trainer.policy(), &split, 8, 0, 77);
            let record = live.trajectory.clone();
            let weights = IlWeights {
                annotated: 0.2,
                augmented: 0.6,
            };
            let live = trainer.loss(Delivery::Live(live), weights).unwrap();
            assert_eq!(live.trajectory.episodes.len(), 8);
            let replayed = trainer.loss(Delivery::Record(record.clone()), weights).unwrap();
            assert_eq!(replayed.trajectory, record);
            assert_eq!(live.sampled_sr, replayed.sampled_sr);
            assert!(replayed.loss.requires_grad());
            assert_eq!(
                live.loss.double_value(&[]),
                replayed.loss.double_value(&[]),
                "actor {id}"
            );
            assert_eq!(
                replayed.vtrace,
                VtraceTally::default(),
                "same policy: nothing to correct"
            );
        }
    }

    /// A sampled record acted by policy version v − 2 and replayed at v: its behaviour
    /// log-probabilities survive the replay, ρ = π/μ differs from 1 on its steps, and the
    /// loss is V-trace's, worked here step by step from the replay's own tensors.
    #[test]
    #[allow(clippy::needless_range_loop)] // the V-trace sums read best by step index
    fn a_stale_record_is_corrected_by_vtrace() {
        tch::set_num_threads(1);
        let dir = tempfile::tempdir().unwrap();
        let config = sim::synth::SynthConfig {
            seed: 4,
            buildings: 1,
            unseen_buildings: 0,
            feature_dim: 16,
            train_routes_per_building: 6,
            val_seen_routes_per_building: 0,
            val_unseen_routes_per_building: 0,
            aug_routes_per_building: 0,
            ..Default::default()
        };
        sim::synth::write_world(&config, dir.path()).unwrap();
        let world = World::load(dir.path()).unwrap();
        let store = FeatureStore::open(&dir.path().join("features/default.r2rf")).unwrap();
        let split = Split::load(dir.path(), "train", &world).unwrap();
        let vocab = Vocab::build(split.episodes.iter().map(|e| e.instruction.as_str()), 1);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut follower_config = FollowerConfig::paper(vocab.len() as i64, 16);
        (follower_config.hidden, follower_config.encoder_hidden) = (32, 16);
        let follower = Follower::new(&vs.root(), follower_config);
        let featurizer = Featurizer::new(&store, &world, ORIENTATION, tch::Device::Cpu).unwrap();
        let mut trainer = Trainer::new(
            &world,
            featurizer,
            follower,
            &vocab,
            EnvConfig::default(),
            Mode::Rl,
            split.episodes.len(),
            3,
        );
        let mut actor = Actor::new(
            1,
            Feedback::Sample,
            &world,
            EnvConfig::default(),
            split.episodes.len(),
            3,
        );
        // Acted by version 0 ...
        let record = actor.act(trainer.policy(), &split, 8, 0, 77).trajectory;
        assert!(record.episodes.iter().any(|e| e.actions.len() > 1));
        // ... trained on by version 2: other weights.
        tch::manual_seed(5);
        tch::no_grad(|| {
            for (_, mut v) in vs.variables() {
                let shift = Tensor::randn(v.size(), (tch::Kind::Float, tch::Device::Cpu)) * 0.3;
                v += shift;
            }
        });
        trainer.version = 2;
        let weights = IlWeights {
            annotated: 1.0,
            augmented: 1.0,
        };
        let part = trainer.loss(Delivery::Record(record.clone()), weights).unwrap();
        let behaviour: Vec<&Vec<f32>> = part.trajectory.episodes.iter().map(|e| &e.log_probs).collect();
        let sent: Vec<&Vec<f32>> = record.episodes.iter().map(|e| &e.log_probs).collect();
        assert_eq!(
            behaviour, sent,
            "the behaviour log-probabilities survive the replay"
        );

        // The same replay by hand: π's log-probabilities, the critic's values, entropies.
        let policy = trainer.policy();
        let mut env = BatchEnv::new(&world, EnvConfig::default());
        let again = replay(policy, &mut env, &record, &mut RolloutTimings::default()).unwrap();
        let rows = |steps: &[Tensor]| -> Vec<Vec<f64>> {
            steps
                .iter()
                .map(|x| Vec::<f64>::try_from(x.detach().to_kind(tch::Kind::Double)).unwrap())
                .collect()
        };
        let (pi, values, entropies) = (
            rows(&again.graph.log_probs),
            rows(&again.graph.values),
            rows(&again.graph.entropies),
        );
        let t = &again.trajectory;
        let (steps, batch) = (pi.len(), t.episodes.len());
        let (mut rho_sum, mut counted, mut clipped, mut off) = (0.0, 0u64, 0u64, 0usize);
        // v_s = V(x_s) + Σ_{u ≥ s} γ^{u−s} (Π_{s ≤ i < u} c_i) δ_u, with
        // δ_u = ρ_u (r_u + γ V(x_{u+1}) − V(x_u)), ρ = c = min(1, π/μ): summed forward.
        let (mut policy_term, mut critic_term, mut entropy_term, mut valid_steps) = (0.0, 0.0, 0.0, 0.0);
        for b in 0..batch {
            let e = &t.episodes[b];
            let n = e.actions.len();
            let rho: Vec<f64> = (0..n)
                .map(|u| (pi[u][b] - f64::from(record.episodes[b].log_probs[u])).exp())
                .collect();
            for &r in &rho {
                rho_sum += r;
                counted += 1;
                clipped += u64::from(r > 1.0);
                off += usize::from((r - 1.0).abs() > 1e-4);
            }
            let v = |u: usize| {
                if u < n {
                    values[u][b]
                } else {
                    f64::from(e.bootstrap)
                }
            };
            let gamma = f64::from(GAMMA);
            let delta = |u: usize| rho[u].min(1.0) * (f64::from(e.rewards[u]) + gamma * v(u + 1) - v(u));
            let target = |s: usize| {
                let (mut sum, mut weight) = (0.0, 1.0);
                for u in s..n {
                    sum += weight * delta(u);
                    weight *= gamma * rho[u].min(1.0);
                }
                v(s) + sum
            };
            for s in 0..n {
                // A_s = ρ_s (r_s + γ v_{s+1} − V(x_s)); v_n is the bootstrap.
                let advantage = rho[s].min(1.0) * (f64::from(e.rewards[s]) + gamma * target(s + 1) - v(s));
                policy_term -= pi[s][b] * advantage;
                critic_term += (target(s) - v(s)).powi(2) * model::losses::CRITIC_WEIGHT;
                entropy_term -= entropies[s][b] * model::losses::ENTROPY_WEIGHT;
                valid_steps += 1.0;
            }
        }
        assert_eq!(steps, t.steps());
        assert!(off > 0, "some step has ρ ≠ 1");
        let want = (policy_term + critic_term + entropy_term) / valid_steps;
        let got = part.loss.double_value(&[]);
        assert!(
            (got - want).abs() < 1e-4 * want.abs().max(1.0),
            "loss {got} against {want} by hand"
        );
        assert_eq!(part.vtrace.steps, counted);
        assert_eq!(part.vtrace.clipped, clipped);
        assert!((part.vtrace.rho_sum - rho_sum).abs() < 1e-3 * counted as f64);
        let summary = trainer.take_vtrace();
        assert_eq!(summary.steps, counted);
        assert!(summary.rho_mean != 1.0);
        assert_eq!(trainer.take_vtrace(), VtraceSummary::default(), "taken");
    }
}
