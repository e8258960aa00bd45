//! Conversions between `vln.v1` messages and the records.

use records::{
    EnvDropKind, EnvironmentDraw, EpisodeRecord, Feedback, OrderEpisode, RolloutSeeds, Trajectory, WorkOrder,
};

use crate::v1;

/// A message that does not make a domain value, naming the field.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WireError {
    #[error("{field}: missing")]
    Missing { field: &'static str },
    #[error("{field}: unknown value {value}")]
    BadEnum { field: &'static str, value: i32 },
    #[error("{field}: {value} does not fit")]
    OutOfRange { field: &'static str, value: u64 },
}

pub fn feedback_to_wire(f: Feedback) -> v1::Feedback {
    match f {
        Feedback::Teacher => v1::Feedback::Teacher,
        Feedback::Sample => v1::Feedback::Sample,
        Feedback::Argmax => v1::Feedback::Argmax,
    }
}

fn feedback_from_wire(value: i32, field: &'static str) -> Result<Feedback, WireError> {
    match v1::Feedback::try_from(value) {
        Ok(v1::Feedback::Teacher) => Ok(Feedback::Teacher),
        Ok(v1::Feedback::Sample) => Ok(Feedback::Sample),
        Ok(v1::Feedback::Argmax) => Ok(Feedback::Argmax),
        _ => Err(WireError::BadEnum { field, value }),
    }
}

/// An environment draw as the wire carries it.
pub fn draw_to_wire(d: &EnvironmentDraw) -> v1::EnvironmentDraw {
    let kind = match d.kind {
        EnvDropKind::Tied => v1::EnvDropKind::Tied,
        EnvDropKind::Untied => v1::EnvDropKind::Untied,
        EnvDropKind::Feat => v1::EnvDropKind::Feat,
        EnvDropKind::None => v1::EnvDropKind::None,
    };
    v1::EnvironmentDraw {
        kind: kind as i32,
        seed: d.seed,
        p: d.p,
    }
}

/// An environment draw from the wire; `field` names its kind in the error.
pub fn draw_from_wire(d: &v1::EnvironmentDraw, field: &'static str) -> Result<EnvironmentDraw, WireError> {
    let kind = match v1::EnvDropKind::try_from(d.kind) {
        Ok(v1::EnvDropKind::Tied) => EnvDropKind::Tied,
        Ok(v1::EnvDropKind::Untied) => EnvDropKind::Untied,
        Ok(v1::EnvDropKind::Feat) => EnvDropKind::Feat,
        Ok(v1::EnvDropKind::None) => EnvDropKind::None,
        _ => {
            return Err(WireError::BadEnum { field, value: d.kind });
        }
    };
    Ok(EnvironmentDraw {
        kind,
        seed: d.seed,
        p: d.p,
    })
}

impl From<&WorkOrder> for v1::WorkOrder {
    fn from(o: &WorkOrder) -> v1::WorkOrder {
        v1::WorkOrder {
            order_id: o.id,
            policy_version: o.policy_version,
            feedback: feedback_to_wire(o.feedback) as i32,
            slot: o.slot,
            seed: o.seed,
            environment: o.environment.as_ref().map(draw_to_wire),
            episodes: o
                .episodes
                .iter()
                .map(|e| v1::Episode {
                    instr_id: e.instr_id.clone(),
                    scan: e.scan.clone(),
                    start: e.start.clone(),
                    goal: e.goal.clone(),
                    heading: e.heading,
                    tokens: e.tokens.clone(),
                    path: e.path.clone(),
                })
                .collect(),
            speak: o.speak,
        }
    }
}

impl TryFrom<v1::WorkOrder> for WorkOrder {
    type Error = WireError;
    fn try_from(o: v1::WorkOrder) -> Result<WorkOrder, WireError> {
        Ok(WorkOrder {
            id: o.order_id,
            policy_version: o.policy_version,
            feedback: feedback_from_wire(o.feedback, "order.feedback")?,
            slot: o.slot,
            seed: o.seed,
            environment: o
                .environment
                .as_ref()
                .map(|d| draw_from_wire(d, "environment.kind"))
                .transpose()?,
            episodes: o
                .episodes
                .into_iter()
                .map(|e| OrderEpisode {
                    instr_id: e.instr_id,
                    scan: e.scan,
                    start: e.start,
                    goal: e.goal,
                    heading: e.heading,
                    tokens: e.tokens,
                    path: e.path,
                })
                .collect(),
            speak: o.speak,
        })
    }
}

impl From<&Trajectory> for v1::Trajectory {
    fn from(t: &Trajectory) -> v1::Trajectory {
        v1::Trajectory {
            actor: t.actor,
            policy_version: t.policy_version,
            feedback: feedback_to_wire(t.feedback) as i32,
            train: t.train,
            seeds: Some(v1::RolloutSeeds {
                model: t.seeds.model,
                features: t.seeds.features,
                sampling: t.seeds.sampling,
            }),
            environment: t.environment.as_ref().map(draw_to_wire),
            episodes: t
                .episodes
                .iter()
                .map(|e| v1::EpisodeRecord {
                    instr_id: e.instr_id.clone(),
                    scan: e.scan.clone(),
                    start: e.start.clone(),
                    goal: e.goal.clone(),
                    heading: e.heading,
                    tokens: e.tokens.clone(),
                    actions: e.actions.iter().map(|&a| u32::from(a)).collect(),
                    log_probs: e.log_probs.clone(),
                    rewards: e.rewards.clone(),
                    bootstrap: e.bootstrap,
                    success: e.success,
                })
                .collect(),
        }
    }
}

impl TryFrom<v1::Trajectory> for Trajectory {
    type Error = WireError;
    fn try_from(t: v1::Trajectory) -> Result<Trajectory, WireError> {
        let seeds = t.seeds.ok_or(WireError::Missing {
            field: "trajectory.seeds",
        })?;
        let episodes = t
            .episodes
            .into_iter()
            .map(|e| {
                let actions = e
                    .actions
                    .iter()
                    .map(|&a| {
                        u16::try_from(a).map_err(|_| WireError::OutOfRange {
                            field: "episodes.actions",
                            value: u64::from(a),
                        })
                    })
                    .collect::<Result<Vec<u16>, _>>()?;
                Ok(EpisodeRecord {
                    instr_id: e.instr_id,
                    scan: e.scan,
                    start: e.start,
                    goal: e.goal,
                    heading: e.heading,
                    tokens: e.tokens,
                    actions,
                    log_probs: e.log_probs,
                    rewards: e.rewards,
                    bootstrap: e.bootstrap,
                    success: e.success,
                })
            })
            .collect::<Result<Vec<_>, WireError>>()?;
        Ok(Trajectory {
            actor: t.actor,
            policy_version: t.policy_version,
            feedback: feedback_from_wire(t.feedback, "trajectory.feedback")?,
            train: t.train,
            seeds: RolloutSeeds {
                model: seeds.model,
                features: seeds.features,
                sampling: seeds.sampling,
            },
            environment: t
                .environment
                .as_ref()
                .map(|d| draw_from_wire(d, "environment.kind"))
                .transpose()?,
            episodes,
        })
    }
}
