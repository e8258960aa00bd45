//! The trajectory record: what an actor sends a learner for one batched rollout. It names
//! every episode by scan and viewpoint ids (not by a split's indices), carries the
//! instruction tokens it was given, the actions chosen, the rewards, and the seeds of
//! every random draw the rollout made, so that a learner in another process holding the
//! same weights replays it and gets the same log-probabilities.

use serde::{Deserialize, Serialize};
use sim::World;
use sim::env::EpisodeStart;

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
        Ok(())
    }
}

impl Trajectory {
    /// Checks every episode against `world` and returns their starts.
    pub fn starts_in(&self, world: &World) -> Result<Vec<EpisodeStart>, RecordError> {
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
