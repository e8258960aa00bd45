//! The records that cross process boundaries, below the wire and without torch: the
//! trajectory record (what an actor sends a learner for one batched rollout), the work
//! order (what a learner asks an actor to run), the environment draw of back translation,
//! and the seeds every random draw of a rollout comes from.
//!
//! A trajectory names every episode by scan and viewpoint ids (not by a split's indices),
//! carries the instruction tokens it was given, the actions chosen, the behaviour
//! policy's log-probabilities, the rewards, and the seeds of every random draw the
//! rollout made, so that a learner in another process holding the same weights replays it
//! and gets the same log-probabilities.
//!
//! Depends on `sim` (ids checked against a world) and serde; must not depend on tch,
//! tonic or prost: `proto` converts these to and from messages, `actor` acts them out.

use serde::{Deserialize, Serialize};
use sim::World;
use sim::env::EpisodeStart;

/// A seed derived from a run seed and a counter (an iteration, an epoch, an actor).
pub fn derive_seed(seed: u64, counter: u64) -> u64 {
    xxhash_rust::xxh3::xxh3_64(&[seed.to_le_bytes(), counter.to_le_bytes()].concat())
}

/// How actions are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Feedback {
    /// Follow the teacher (imitation learning).
    Teacher,
    /// Sample from the policy (reinforcement learning).
    Sample,
    /// Take the most likely action (evaluation).
    Argmax,
}

/// Seeds of a rollout's random draws, all made on the host: `model` seeds dropout inside
/// the model, `features` the feature-dropout masks, `sampling` the choice of actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RolloutSeeds {
    pub model: u64,
    pub features: u64,
    pub sampling: u64,
}

impl RolloutSeeds {
    /// Three independent seeds derived from one.
    pub fn derive(seed: u64) -> RolloutSeeds {
        let h = |k: u64| xxhash_rust::xxh3::xxh3_64(&[seed.to_le_bytes(), k.to_le_bytes()].concat());
        RolloutSeeds {
            model: h(1),
            features: h(2),
            sampling: h(3),
        }
    }
}

/// The ablation's kinds of perturbed environments for back translation (paper Table 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvDropKind {
    /// The speaker writes under mask m and the follower trains under the same m (the
    /// paper's method).
    Tied,
    /// Speaker and follower draw independent masks.
    Untied,
    /// Ordinary feature dropout at the same rate, independent per value, for both.
    Feat,
    /// No perturbation beyond the follower's usual feature dropout.
    None,
}

/// The environment of a back-translation rollout: its kind, seed and rate, from which
/// every process rebuilds what the speaker and the follower were shown.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EnvironmentDraw {
    pub kind: EnvDropKind,
    pub seed: u64,
    pub p: f64,
}

impl EnvironmentDraw {
    /// The speaker's own draw where it differs from the follower's.
    pub fn speaker_seed(&self) -> u64 {
        crate::derive_seed(self.seed, 0x5eed)
    }
}

/// One episode of a rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub instr_id: String,
    pub scan: String,
    pub start: String,
    pub goal: String,
    /// Starting heading, radians.
    pub heading: f64,
    /// Instruction tokens as the policy read them (vocabulary indices, `<BOS>`…`<EOS>`).
    pub tokens: Vec<i64>,
    /// Per step, the index of the chosen candidate among the step's candidates; the stop
    /// candidate is the last real one. Its length is the number of steps acted.
    pub actions: Vec<u16>,
    /// Per step, the behaviour policy's log-probability of its action.
    pub log_probs: Vec<f32>,
    /// Per step, the environment's reward.
    pub rewards: Vec<f32>,
    /// Critic value used to bootstrap an episode cut at the step limit (0 otherwise).
    pub bootstrap: f32,
    /// Stopped within the success radius of the goal.
    pub success: bool,
}

/// One batched rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// Which actor produced it.
    pub actor: u32,
    /// The learner iteration whose weights acted.
    pub policy_version: u64,
    pub feedback: Feedback,
    /// Whether the policy ran in training mode (dropout on).
    pub train: bool,
    pub seeds: RolloutSeeds,
    /// The environment draw of a back-translation rollout (its instructions are the
    /// speaker's, written under it); none for rollouts on annotated episodes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub environment: Option<EnvironmentDraw>,
    pub episodes: Vec<EpisodeRecord>,
}

/// A record that does not fit the world it is replayed in.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RecordError {
    #[error("trajectory episode {instr_id}: unknown scan {scan}")]
    UnknownScan { instr_id: String, scan: String },
    #[error("trajectory episode {instr_id}: viewpoint {viewpoint} is not in scan {scan}")]
    UnknownViewpoint {
        instr_id: String,
        scan: String,
        viewpoint: String,
    },
    #[error("trajectory episode {instr_id}: {field} has {got} entries for {steps} steps")]
    Length {
        instr_id: String,
        field: &'static str,
        got: usize,
        steps: usize,
    },
    #[error("trajectory episode {instr_id}: no instruction tokens")]
    NoTokens { instr_id: String },
    #[error("trajectory: environmental dropout rate {p} outside [0, 1)")]
    BadRate { p: f64 },
    #[error("trajectory episode {instr_id}: log_probs at step {step} is {value}, above 0")]
    Positive {
        instr_id: String,
        step: usize,
        value: f32,
    },
    #[error("trajectory episode {instr_id}: {field} at step {step} is not finite")]
    NotFinite {
        instr_id: String,
        field: &'static str,
        step: usize,
    },
    #[error(
        "trajectory episode {instr_id}: action {action} at step {step}, but the step has {candidates} candidates"
    )]
    Action {
        instr_id: String,
        step: usize,
        action: u16,
        candidates: usize,
    },
    #[error(
        "trajectory episode {instr_id}: the record ends after {steps} steps on a move (no stop, not at the step limit)"
    )]
    EndsOnMove { instr_id: String, steps: usize },
}

impl EpisodeRecord {
    /// The episode's start in `world`, with its ids checked.
    pub fn start_in(&self, world: &World) -> Result<EpisodeStart, RecordError> {
        let scan = world
            .scan_index(&self.scan)
            .ok_or_else(|| RecordError::UnknownScan {
                instr_id: self.instr_id.clone(),
                scan: self.scan.clone(),
            })?;
        let local = |viewpoint: &str| {
            world
                .scan(scan)
                .index_of(viewpoint)
                .ok_or_else(|| RecordError::UnknownViewpoint {
                    instr_id: self.instr_id.clone(),
                    scan: self.scan.clone(),
                    viewpoint: viewpoint.to_owned(),
                })
        };
        Ok(EpisodeStart {
            scan,
            start: local(&self.start)?,
            goal: local(&self.goal)?,
            heading: self.heading,
        })
    }

    fn check(&self) -> Result<(), RecordError> {
        if self.tokens.is_empty() {
            return Err(RecordError::NoTokens {
                instr_id: self.instr_id.clone(),
            });
        }
        let steps = self.actions.len();
        for (field, got) in [
            ("log_probs", self.log_probs.len()),
            ("rewards", self.rewards.len()),
        ] {
            if got != steps {
                return Err(RecordError::Length {
                    instr_id: self.instr_id.clone(),
                    field,
                    got,
                    steps,
                });
            }
        }
        for (field, values) in [("log_probs", &self.log_probs), ("rewards", &self.rewards)] {
            if let Some(step) = values.iter().position(|v| !v.is_finite()) {
                return Err(RecordError::NotFinite {
                    instr_id: self.instr_id.clone(),
                    field,
                    step,
                });
            }
        }
        if let Some(step) = self.log_probs.iter().position(|&v| v > 0.0) {
            return Err(RecordError::Positive {
                instr_id: self.instr_id.clone(),
                step,
                value: self.log_probs[step],
            });
        }
        if !self.bootstrap.is_finite() {
            return Err(RecordError::NotFinite {
                instr_id: self.instr_id.clone(),
                field: "bootstrap",
                step: self.actions.len(),
            });
        }
        Ok(())
    }
}

impl Trajectory {
    /// Checks every episode against `world` and returns their starts.
    pub fn starts_in(&self, world: &World) -> Result<Vec<EpisodeStart>, RecordError> {
        if let Some(draw) = &self.environment
            && !(0.0..1.0).contains(&draw.p)
        {
            return Err(RecordError::BadRate { p: draw.p });
        }
        self.episodes
            .iter()
            .map(|e| {
                e.check()?;
                e.start_in(world)
            })
            .collect()
    }

    /// The longest episode's number of steps.
    pub fn steps(&self) -> usize {
        self.episodes.iter().map(|e| e.actions.len()).max().unwrap_or(0)
    }

    /// `[T][B]`: 1 where episode b acted at step t.
    pub fn valid(&self) -> Vec<Vec<f32>> {
        (0..self.steps())
            .map(|t| {
                self.episodes
                    .iter()
                    .map(|e| f32::from(u8::from(t < e.actions.len())))
                    .collect()
            })
            .collect()
    }

    /// `[T][B]` rewards, 0 after an episode ends.
    pub fn rewards(&self) -> Vec<Vec<f32>> {
        (0..self.steps())
            .map(|t| {
                self.episodes
                    .iter()
                    .map(|e| e.rewards.get(t).copied().unwrap_or(0.0))
                    .collect()
            })
            .collect()
    }

    pub fn bootstrap(&self) -> Vec<f32> {
        self.episodes.iter().map(|e| e.bootstrap).collect()
    }

    pub fn success_rate(&self) -> f64 {
        let n = self.episodes.len().max(1);
        self.episodes.iter().filter(|e| e.success).count() as f64 / n as f64
    }
}

/// An episode's scan, start and goal by their ids (what records and orders carry).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeIds {
    pub scan: String,
    pub start: String,
    pub goal: String,
}

impl EpisodeIds {
    /// The ids of `start`'s scan and viewpoints in `world`.
    pub fn of(world: &World, start: &EpisodeStart) -> EpisodeIds {
        let scan = world.scan(start.scan);
        EpisodeIds {
            scan: scan.name().to_owned(),
            start: scan.viewpoint_id(start.start).to_owned(),
            goal: scan.viewpoint_id(start.goal).to_owned(),
        }
    }
}

/// One episode of a work order, by ids.
#[derive(Debug, Clone, PartialEq)]
pub struct OrderEpisode {
    pub instr_id: String,
    pub scan: String,
    pub start: String,
    pub goal: String,
    pub heading: f64,
    pub tokens: Vec<i64>,
    /// A back-translation episode's route (viewpoint ids), whose instruction the actor
    /// asks the speaker for; empty otherwise.
    pub path: Vec<String>,
}

/// What the learner asks an actor to run: one batched rollout.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkOrder {
    pub id: u64,
    pub policy_version: u64,
    pub feedback: Feedback,
    /// The record's `actor` field.
    pub slot: u32,
    pub seed: u64,
    pub environment: Option<EnvironmentDraw>,
    pub episodes: Vec<OrderEpisode>,
    /// Back translation: the episodes' instructions come from the speaker service.
    pub speak: bool,
}
