//! One training iteration: the rollouts it plans (annotated episodes and back
//! translation's), the losses of what its [`RolloutSource`] delivers — imitation, A2C, or
//! V-trace for a record acted by an older policy — and the optimizer step.

use std::collections::BTreeMap;
use std::time::Instant;

use actor::{
    Actor, Delivery, EpisodeInput, Feedback, Graph, Policy, Rollout, RolloutTimings, Trajectory, derive_seed,
    replay,
};
use anyhow::{Context, Result, bail};
use model::batch::Featurizer;
use model::losses::{a2c_loss, discounted_returns, il_loss, vtrace, vtrace_loss};
use model::rmsprop::RmsProp;
use model::{Follower, Vocab};
use sim::dataset::Split;
use sim::env::EnvConfig;
use sim::{BatchEnv, World};
use tch::{Device, Tensor, nn};
use transport::OrderEpisode;

use crate::source::{InProcess, RolloutSource};
use crate::{GAMMA, GRAD_CLIP, Mode, VtraceSummary, VtraceTally, iteration_seed};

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

/// What learns from rollouts: the follower and its features, the replay of records from
/// elsewhere, and the policy version being trained.
#[derive(Debug)]
pub struct Learning<'a> {
    pub featurizer: Featurizer,
    pub follower: Follower,
    pub vocab: &'a Vocab,
    replay_env: BatchEnv<'a>,
    replay_timings: RolloutTimings,
    /// V-trace's corrections since the last [`Learning::take_vtrace`].
    vtrace: VtraceTally,
    /// The policy version being trained (the iteration's number less one).
    pub(crate) version: u64,
}

/// The follower, its features, the rollouts it plans and where they come from.
#[derive(Debug)]
pub struct Trainer<'a> {
    pub learning: Learning<'a>,
    /// One episode stream per rollout slot of an iteration: a teacher-forced one for IL, a
    /// sampling one for RL, both for IL+RL (each on its own batch).
    pub actors: Vec<Actor<'a>>,
    /// The second stage's augmentation, in `--mode bt`.
    pub back_translation: Option<BackTranslation<'a>>,
    /// Where the rollouts come from: in-process actors, or actor processes.
    source: Box<dyn RolloutSource<'a> + 'a>,
    /// Rollouts planned, by iteration, not yet trained on.
    planned: BTreeMap<u64, Vec<Job>>,
    planned_through: u64,
}

/// One planned rollout of an iteration.
#[derive(Debug)]
pub struct Job {
    pub(crate) slot: u32,
    pub(crate) feedback: Feedback,
    pub(crate) inputs: Vec<EpisodeInput>,
    pub(crate) seed: u64,
    /// A back-translation rollout: its draw and the augmentation routes whose
    /// instructions the speaker writes (`inputs` is then empty).
    pub(crate) environment: Option<actor::EnvironmentDraw>,
    pub(crate) routes: Vec<sim::dataset::Route>,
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

impl<'a> Learning<'a> {
    pub fn policy(&self) -> Policy<'_> {
        Policy {
            follower: &self.follower,
            featurizer: &self.featurizer,
            vocab: self.vocab,
        }
    }

    /// The world rollouts run in.
    pub fn world(&self) -> &'a World {
        self.replay_env.world()
    }

    /// V-trace's corrections since the last call.
    pub fn take_vtrace(&mut self) -> VtraceSummary {
        std::mem::take(&mut self.vtrace).summary()
    }

    /// A delivery's rollout with its graph: a record from elsewhere is checked against the
    /// vocabulary and replayed with these weights.
    fn rollout_of(&mut self, delivery: Delivery) -> Result<Rollout> {
        let t = match delivery {
            Delivery::Live(r) => return Ok(r),
            Delivery::Record(t) => t,
        };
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
            .with_context(|| format!("replaying a trajectory of actor {}", t.actor))
    }

    /// The loss of one delivery, λ·L_IL for a teacher-forced rollout (λ of augmented
    /// episodes for a back-translation rollout) or L_RL for a sampled one, the sampled
    /// rollout's success rate, and the delivery's record. A record is replayed first; the
    /// RL loss of a record acted by an older policy is corrected by V-trace, its ρ from
    /// the record's behaviour log-probabilities and this policy's.
    pub fn loss(&mut self, delivery: Delivery, weights: IlWeights) -> Result<LossPart> {
        let replayed = matches!(delivery, Delivery::Record(_));
        let rollout = self.rollout_of(delivery)?;
        let device = self.featurizer.device();
        let n = rollout.trajectory.episodes.len();
        let valid = rollout.valid(device);
        let Rollout {
            trajectory: t,
            graph: g,
        } = rollout;
        let (loss, vtrace) = match t.feedback {
            Feedback::Teacher => {
                let il_weight = if t.environment.is_some() {
                    weights.augmented
                } else {
                    weights.annotated
                };
                let loss = il_loss(&Graph::stack(&g.teacher_log_probs), &valid, n as i64);
                return Ok(LossPart {
                    loss: loss * il_weight,
                    sampled_sr: None,
                    trajectory: t,
                    vtrace: VtraceTally::default(),
                });
            }
            // Acted by an older policy (asynchronous actors): V-trace corrects for it.
            Feedback::Sample if t.policy_version < self.version => corrected_loss(&t, &g, &valid),
            Feedback::Sample => {
                if replayed {
                    on_policy(&t, &g)?;
                }
                let returns = discounted_returns(&t.rewards(), &t.bootstrap(), GAMMA);
                let returns = actor::rollout::matrix(&returns, n, device);
                let loss = a2c_loss(
                    &Graph::stack(&g.log_probs),
                    &Graph::stack(&g.values),
                    &Graph::stack(&g.entropies),
                    &returns,
                    &valid,
                );
                (loss, VtraceTally::default())
            }
            Feedback::Argmax => bail!("a greedy rollout carries no training signal"),
        };
        self.vtrace.add(vtrace);
        Ok(LossPart {
            loss,
            sampled_sr: Some(t.success_rate()),
            trajectory: t,
            vtrace,
        })
    }
}

/// Largest difference between a record's behaviour log-probabilities and the replay's
/// that still counts as the same policy (the same weights replay bit for bit; thread
/// counts may move the last bits).
const SAME_POLICY: f32 = 1e-3;

/// A record that says it was acted by the policy being trained must have that policy's
/// log-probabilities: one that does not (a wrong version) is refused rather than trained
/// on without the V-trace correction it needs.
fn on_policy(t: &Trajectory, g: &Graph) -> Result<()> {
    let log_probs = host_rows(&Graph::stack(&g.log_probs), t.episodes.len());
    for (step, lp) in log_probs.into_iter().enumerate() {
        for (e, pi) in t.episodes.iter().zip(lp) {
            if let Some(&mu) = e.log_probs.get(step)
                && (pi - mu).abs() > SAME_POLICY
            {
                bail!(
                    "record of actor {}: episode {} step {step}: behaviour log-probability {mu} but {pi} under version {}: not acted by that version",
                    t.actor,
                    e.instr_id,
                    t.policy_version
                );
            }
        }
    }
    Ok(())
}

/// A `[T, B]` tensor's values on the host, `T` rows of `B`.
fn host_rows(x: &Tensor, batch: usize) -> Vec<Vec<f32>> {
    let flat = Vec::<f32>::try_from(x.detach().to_device(Device::Cpu).view([-1])).expect("f32 rows");
    flat.chunks(batch.max(1)).map(<[f32]>::to_vec).collect()
}

/// The V-trace loss of a sampled record `t` acted by an older policy, whose replay under
/// the current one is `g`: ρ = π/μ of each action, from the graph's log-probabilities and
/// the record's behaviour ones.
fn corrected_loss(t: &Trajectory, g: &Graph, valid: &Tensor) -> (Tensor, VtraceTally) {
    let n = t.episodes.len();
    let device = valid.device();
    let (log_probs, values) = (Graph::stack(&g.log_probs), Graph::stack(&g.values));
    let host = |x: &Tensor| host_rows(x, n);
    let log_rho: Vec<Vec<f32>> = host(&log_probs)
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
        valid,
    );
    (loss, tally)
}

impl<'a> Trainer<'a> {
    /// A trainer whose actors suit `mode`, their episode streams over `episodes` training
    /// episodes seeded from `seed`, rolling out in this process.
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
        let actors: Vec<Actor<'a>> = feedbacks
            .iter()
            .enumerate()
            .map(|(id, &f)| Actor::new(id as u32, f, world, env_config, episodes, seed))
            .collect();
        let slots: Vec<(u32, Feedback)> = actors.iter().map(|a| (a.id, a.feedback)).collect();
        Trainer {
            learning: Learning {
                featurizer,
                follower,
                vocab,
                replay_env: BatchEnv::new(world, env_config),
                replay_timings: RolloutTimings::default(),
                vtrace: VtraceTally::default(),
                version: 0,
            },
            actors,
            back_translation: None,
            source: Box::new(InProcess::new(world, env_config, &slots)),
            planned: BTreeMap::new(),
            planned_through: 0,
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

    /// Takes the rollouts from actor processes from now on.
    pub fn use_remote(&mut self, remote: crate::remote::Remote) {
        self.source = Box::new(remote);
    }

    /// The actor processes the rollouts come from, if they do.
    pub fn remote(&self) -> Option<&crate::remote::Remote> {
        self.source.remote()
    }

    pub fn remote_mut(&mut self) -> Option<&mut crate::remote::Remote> {
        self.source.remote_mut()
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

    /// Iteration `it`'s rollouts, one per slot: on annotated episodes, their episodes from
    /// the slot's stream, and with back translation on augmentation routes, with their
    /// environment draws; every draw from the iteration's seed and the slot.
    fn plan(&mut self, split: &Split, batch: usize, it: u64, run_seed: u64) -> Vec<Job> {
        let seed = iteration_seed(run_seed, it);
        let vocab = self.learning.vocab;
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
        if let Some(bt) = &mut self.back_translation {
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
        self.learning.policy()
    }

    /// Time spent in rollouts (all actors and replays), by part.
    pub fn timings(&self) -> RolloutTimings {
        let mut t = self.learning.replay_timings;
        let bt = self.back_translation.iter().flat_map(|b| b.actors.iter());
        let parts = self.actors.iter().chain(bt).map(|a| a.timings);
        for part in parts.chain([self.source.timings()]) {
            t.env += part.env;
            t.featurize += part.featurize;
            t.forward += part.forward;
        }
        t
    }

    /// V-trace's corrections since the last call.
    pub fn take_vtrace(&mut self) -> VtraceSummary {
        self.learning.take_vtrace()
    }

    /// The loss of one delivery (see [`Learning::loss`]).
    pub fn loss(&mut self, delivery: Delivery, weights: IlWeights) -> Result<LossPart> {
        self.learning.loss(delivery, weights)
    }

    /// Iteration `iter` of a run seeded `run_seed`: each planned rollout from the source
    /// (whose forward pass, or replay, is the loss's), then backward, clip and step.
    pub fn iteration(
        &mut self,
        optimizer: &mut RmsProp,
        split: &Split,
        mix: Mix,
        iter: u64,
        run_seed: u64,
        backward_seconds: &mut f64,
    ) -> Result<IterationReport> {
        let version = iter - 1;
        let weights = IlWeights {
            annotated: if matches!(mix.mode, Mode::Ilrl | Mode::Bt) {
                mix.lambda
            } else {
                1.0
            },
            augmented: mix.aug_lambda,
        };
        self.learning.version = version;
        // This iteration's rollouts, and with asynchronous actors the next ones' too,
        // planned in order.
        while self.planned_through < iter + self.source.ahead() {
            let it = self.planned_through + 1;
            let jobs = self.plan(split, mix.batch, it, run_seed);
            self.planned.insert(it, jobs);
            self.planned_through = it;
        }
        // Each rollout's loss goes backward as soon as it is there (gradients accumulate;
        // the weights do not change before the step), so one rollout's graph is alive at
        // a time, in slot order whatever the source.
        optimizer.zero_grad();
        let mut sum = Accumulated::new(self.learning.featurizer.device());
        let mut learn = |learning: &mut Learning<'a>, delivery: Delivery| -> Result<()> {
            let part = learning.loss(delivery, weights)?;
            sum.add(&learning.follower, part);
            Ok(())
        };
        let jobs = self.planned.remove(&iter).expect("planned");
        // Back translation's rollouts come from the source when its actors ask a speaker
        // service; otherwise this process speaks and rolls them out.
        let speaks = self.source.speaks();
        let (here, sourced): (Vec<Job>, Vec<Job>) =
            jobs.into_iter().partition(|j| j.is_back_translation() && !speaks);
        self.source
            .deliver(&mut self.learning, iter, &sourced, &self.planned, &mut learn)?;
        if let Some(bt) = self.back_translation.as_mut().filter(|_| !here.is_empty()) {
            bt.roll_out(&mut self.learning, &here, version, &mut learn)?;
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

impl<'a> BackTranslation<'a> {
    /// Back translation in this process: every job's instructions written in one decode
    /// under each job's draw, then the rollouts one after the other, each handed to
    /// `learn`.
    fn roll_out(
        &mut self,
        learning: &mut Learning<'a>,
        jobs: &[Job],
        version: u64,
        learn: &mut dyn FnMut(&mut Learning<'a>, Delivery) -> Result<()>,
    ) -> Result<()> {
        let routes: Vec<Vec<&sim::dataset::Route>> = jobs.iter().map(|j| j.routes.iter().collect()).collect();
        let groups: Vec<(&[&sim::dataset::Route], &actor::EnvironmentDraw)> = jobs
            .iter()
            .zip(&routes)
            .map(|(j, r)| (&r[..], j.environment.as_ref().expect("a back-translation job")))
            .collect();
        let clock = Instant::now();
        let inputs = actor::speak::back_translate(&self.speaker, &learning.featurizer, self.world, &groups)?;
        self.speak_seconds += clock.elapsed().as_secs_f64();
        for (j, inputs) in jobs.iter().zip(inputs) {
            let actor = self
                .actors
                .iter_mut()
                .find(|a| a.id == j.slot)
                .expect("a back-translation slot");
            let rollout = actor.act_on(learning.policy(), &inputs, version, j.seed, j.environment);
            learn(learning, Delivery::Live(rollout))?;
        }
        Ok(())
    }
}

/// The id of slot `slot`'s work order in iteration `iter`.
pub(crate) fn order_id(iter: u64, slot: u32) -> u64 {
    iter * 16 + u64::from(slot)
}

impl Job {
    pub(crate) fn is_back_translation(&self) -> bool {
        self.environment.is_some()
    }

    /// The work order of this job of iteration `it`, sent out while `version` is trained.
    pub(crate) fn order(&self, world: &World, it: u64, version: u64) -> transport::WorkOrder {
        transport::WorkOrder {
            id: order_id(it, self.slot),
            policy_version: version,
            feedback: self.feedback,
            slot: self.slot,
            seed: self.seed,
            environment: self.environment,
            episodes: if self.routes.is_empty() {
                self.inputs
                    .iter()
                    .map(|e| order_episode(world, &e.instr_id, &e.start, e.tokens.clone()))
                    .collect()
            } else {
                self.routes.iter().map(|r| bt_order_episode(world, r)).collect()
            },
            speak: !self.routes.is_empty(),
        }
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

/// A back-translation episode of a work order: its route, by ids, and no tokens yet.
fn bt_order_episode(world: &World, r: &sim::dataset::Route) -> OrderEpisode {
    let start = sim::env::EpisodeStart::from(r);
    let scan = world.scan(r.scan);
    OrderEpisode {
        path: r.path.iter().map(|&v| scan.viewpoint_id(v).to_owned()).collect(),
        ..order_episode(world, &actor::speak::bt_instr_id(r), &start, Vec::new())
    }
}

/// An episode of a work order, by ids.
fn order_episode(
    world: &World,
    instr_id: &str,
    start: &sim::env::EpisodeStart,
    tokens: Vec<i64>,
) -> OrderEpisode {
    let records::EpisodeIds {
        scan,
        start: from,
        goal,
    } = records::EpisodeIds::of(world, start);
    OrderEpisode {
        instr_id: instr_id.to_owned(),
        scan,
        start: from,
        goal,
        heading: start.heading,
        tokens,
        path: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ORIENTATION;
    use model::FollowerConfig;
    use sim::features::FeatureStore;

    /// A one-building synthetic world of 6 routes, its features and vocabulary.
    struct Tiny {
        _dir: tempfile::TempDir,
        world: World,
        store: FeatureStore,
        split: Split,
        vocab: Vocab,
    }

    impl Tiny {
        fn new() -> Tiny {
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
            Tiny {
                _dir: dir,
                world,
                store,
                split,
                vocab,
            }
        }

        /// A small follower in `vs` and an in-process trainer of `mode` around it.
        fn trainer<'a>(&'a self, vs: &nn::VarStore, mode: Mode) -> Trainer<'a> {
            let mut follower_config = FollowerConfig::paper(self.vocab.len() as i64, 16);
            (follower_config.hidden, follower_config.encoder_hidden) = (32, 16);
            let follower = Follower::new(&vs.root(), follower_config);
            let featurizer =
                Featurizer::new(&self.store, &self.world, ORIENTATION, tch::Device::Cpu).unwrap();
            Trainer::new(
                &self.world,
                featurizer,
                follower,
                &self.vocab,
                EnvConfig::default(),
                mode,
                self.split.episodes.len(),
                3,
            )
        }
    }

    /// A record from another process is replayed into the same loss, with gradients, as
    /// the live rollout it was made from.
    #[test]
    fn a_delivered_record_gives_the_live_rollouts_loss() {
        let t = Tiny::new();
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut trainer = t.trainer(&vs, Mode::Ilrl);
        let (world, split) = (&t.world, &t.split);
        assert_eq!(trainer.actors.len(), 2);
        for id in 0..2 {
            let (actor_id, feedback) = (trainer.actors[id].id, trainer.actors[id].feedback);
            let mut actor = Actor::new(
                actor_id,
                feedback,
                world,
                EnvConfig::default(),
                split.episodes.len(),
                3,
            );
            let live = actor.act(trainer.policy(), split, 8, 0, 77);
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
        let t = Tiny::new();
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut trainer = t.trainer(&vs, Mode::Rl);
        let (world, split) = (&t.world, &t.split);
        let mut actor = Actor::new(
            1,
            Feedback::Sample,
            world,
            EnvConfig::default(),
            split.episodes.len(),
            3,
        );
        // Acted by version 0 ...
        let record = actor.act(trainer.policy(), split, 8, 0, 77).trajectory;
        assert!(record.episodes.iter().any(|e| e.actions.len() > 1));
        // ... trained on by version 2: other weights.
        tch::manual_seed(5);
        tch::no_grad(|| {
            for (_, mut v) in vs.variables() {
                let shift = Tensor::randn(v.size(), (tch::Kind::Float, tch::Device::Cpu)) * 0.3;
                v += shift;
            }
        });
        trainer.learning.version = 2;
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
        let mut env = BatchEnv::new(world, EnvConfig::default());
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
        // The same record claiming the version being trained is refused: its μ is not π.
        let mut mislabelled = record.clone();
        mislabelled.policy_version = 2;
        let err = trainer.loss(Delivery::Record(mislabelled), weights).unwrap_err();
        assert!(
            format!("{err:#}").contains("not acted by that version"),
            "{err:#}"
        );
        // A log-probability above 0 is no probability.
        let mut positive = record.clone();
        positive.episodes[0].log_probs[0] = 0.5;
        let err = trainer.loss(Delivery::Record(positive), weights).unwrap_err();
        assert!(format!("{err:#}").contains("above 0"), "{err:#}");
    }
}
