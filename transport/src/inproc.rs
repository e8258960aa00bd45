//! The in-process link: an actor thread calling the learner's [`Intake`] directly.

use std::sync::Arc;
use std::time::Duration;

use actor::Trajectory;
use proto::WorkOrder;

use crate::intake::Intake;
use crate::link::{ActorLink, Hello, LinkError, Welcome};
use crate::snapshot::{Snapshot, SnapshotView};

#[derive(Debug)]
pub struct InProcLink {
    intake: Arc<Intake>,
    session: Option<(u32, String)>,
    latest: Option<Snapshot>,
}

impl InProcLink {
    pub fn new(intake: Arc<Intake>) -> InProcLink {
        InProcLink {
            intake,
            session: None,
            latest: None,
        }
    }

    fn session(&self) -> Result<(u32, &str), LinkError> {
        self.session
            .as_ref()
            .map(|(id, run)| (*id, run.as_str()))
            .ok_or(LinkError::StaleRun)
    }
}

impl ActorLink for InProcLink {
    fn register(&mut self, hello: &Hello) -> Result<Welcome, LinkError> {
        let w = self.intake.register(hello)?;
        self.session = Some((w.actor_id, w.run.clone()));
        Ok(w)
    }

    fn snapshot(&mut self, min_version: u64) -> Result<Option<SnapshotView<'_>>, LinkError> {
        let (id, run) = self.session()?;
        self.latest = self.intake.snapshot(id, run, min_version)?;
        Ok(self.latest.as_ref().map(Snapshot::view))
    }

    fn next_order(&mut self, wait: Duration) -> Result<Option<WorkOrder>, LinkError> {
        let (id, run) = self.session()?;
        self.intake.take_blocking(id, run, wait)
    }

    fn submit(&mut self, order_id: u64, trajectory: &Trajectory) -> Result<bool, LinkError> {
        let (id, run) = self.session()?;
        // Through the wire form, as every other transport: what is checked is the same.
        let wire = proto::v1::Trajectory::from(trajectory);
        let t = Trajectory::try_from(wire).map_err(|e| LinkError::Invalid(e.to_string()))?;
        self.intake.submit(id, run, order_id, t)
    }
}
