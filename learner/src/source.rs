//! Where an iteration's rollouts come from: the [`RolloutSource`] the training loop draws
//! them through, and its in-process implementation. The other implementation is
//! [`crate::remote::Remote`], actor processes over iceoryx2 or gRPC; waiting for them is
//! [`crate::remote::Remote::collect`], the one place the learner waits for rollouts (and
//! looks at the stop flag while it does).

use std::collections::BTreeMap;

use actor::{Actor, Delivery, Feedback, RolloutTimings};
use anyhow::Result;
use sim::World;
use sim::env::EnvConfig;

use crate::trainer::{Job, Learning};

/// Delivers the rollouts of planned jobs to the learner.
pub trait RolloutSource<'a>: std::fmt::Debug {
    /// Iteration `iter`'s rollouts of `jobs`, each handed to `learn` (which takes its loss
    /// and gradients) as it is ready, strictly in the order of `jobs`. `ahead` holds the
    /// later iterations' planned jobs, which a source may send out early.
    fn deliver(
        &mut self,
        learning: &mut Learning<'a>,
        iter: u64,
        jobs: &[Job],
        ahead: &BTreeMap<u64, Vec<Job>>,
        learn: &mut dyn FnMut(&mut Learning<'a>, Delivery) -> Result<()>,
    ) -> Result<()>;

    /// How many iterations beyond the one being trained are planned (asynchronous actors).
    fn ahead(&self) -> u64 {
        0
    }

    /// Whether back translation's rollouts come from this source too (its actors ask a
    /// speaker service for the instructions).
    fn speaks(&self) -> bool {
        false
    }

    /// Time spent in this source's own rollouts, by part.
    fn timings(&self) -> RolloutTimings {
        RolloutTimings::default()
    }

    /// The actor processes behind this source, if it is theirs.
    fn remote(&self) -> Option<&crate::remote::Remote> {
        None
    }

    fn remote_mut(&mut self) -> Option<&mut crate::remote::Remote> {
        None
    }
}

/// Rollouts in this process, one actor per slot: the rollout's forward pass is the loss's.
#[derive(Debug)]
pub struct InProcess<'a> {
    actors: Vec<Actor<'a>>,
}

impl<'a> InProcess<'a> {
    /// An actor for each `(slot, feedback)` (the episodes come planned with each job).
    pub fn new(world: &'a World, env_config: EnvConfig, slots: &[(u32, Feedback)]) -> InProcess<'a> {
        InProcess {
            actors: slots
                .iter()
                .map(|&(id, feedback)| Actor::new(id, feedback, world, env_config, 1, 0))
                .collect(),
        }
    }
}

impl<'a> RolloutSource<'a> for InProcess<'a> {
    fn deliver(
        &mut self,
        learning: &mut Learning<'a>,
        iter: u64,
        jobs: &[Job],
        _ahead: &BTreeMap<u64, Vec<Job>>,
        learn: &mut dyn FnMut(&mut Learning<'a>, Delivery) -> Result<()>,
    ) -> Result<()> {
        for j in jobs {
            let actor = self
                .actors
                .iter_mut()
                .find(|a| a.id == j.slot)
                .expect("an actor for every planned slot");
            let rollout = actor.act_on(learning.policy(), &j.inputs, iter - 1, j.seed, None);
            learn(learning, Delivery::Live(rollout))?;
        }
        Ok(())
    }

    fn timings(&self) -> RolloutTimings {
        let mut t = RolloutTimings::default();
        for a in &self.actors {
            t.env += a.timings.env;
            t.featurize += a.timings.featurize;
            t.forward += a.timings.forward;
        }
        t
    }
}
