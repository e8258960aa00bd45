//! The batch environment: many episodes stepped together, observations by index.
//!
//! Reset places each episode at its start viewpoint facing its heading snapped to the
//! nearest 30° at elevation 0. A step takes one candidate index per episode, where the
//! index equal to the candidate count is the stop action (the stop candidate is placed
//! last, as in the released code). Taking candidate k turns the agent to k's view and
//! moves it there. The teacher action is the candidate that is the next viewpoint on the
//! shortest path to the goal, or stop at the goal. Rewards (paper, §3.2 / DESIGN.md):
//! at stop +3 within 3 m of the goal, else −3; otherwise the decrease in distance to the
//! goal. The released code's quantised variant gives ±2 at stop and ±1 per move.
//! Steady-state stepping allocates nothing.

use crate::candidates::Candidate;
use crate::dataset::Episode;
use crate::panorama::ViewIndex;
use crate::world::World;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardKind {
    /// ±3 at stop, distance decrease per move (the paper).
    #[default]
    Paper,
    /// ±2 at stop, ±1 per move (the released code).
    Quantised,
}

impl std::str::FromStr for RewardKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(RewardKind::Paper),
            "quantised" | "quantized" => Ok(RewardKind::Quantised),
            other => Err(format!("unknown reward `{other}` (expected paper or quantised)")),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvConfig {
    /// Episodes end after this many actions without a stop.
    pub max_steps: u16,
    pub reward: RewardKind,
    /// Success radius in metres (R2R: 3).
    pub success_radius: f64,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            max_steps: 35,
            reward: RewardKind::Paper,
            success_radius: 3.0,
        }
    }
}

/// What one episode's agent is told to do this step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// Move to candidate k.
    Move(u16),
    Stop,
}

impl Action {
    /// The released code's convention: index `candidates` means stop.
    pub fn from_index(index: usize, candidates: usize) -> Option<Action> {
        match index.cmp(&candidates) {
            std::cmp::Ordering::Less => Some(Action::Move(index as u16)),
            std::cmp::Ordering::Equal => Some(Action::Stop),
            std::cmp::Ordering::Greater => None,
        }
    }
}

/// Where an episode starts and ends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeStart {
    pub scan: u32,
    pub start: u32,
    pub goal: u32,
    pub heading: f64,
}

impl From<&crate::dataset::Route> for EpisodeStart {
    fn from(r: &crate::dataset::Route) -> Self {
        EpisodeStart {
            scan: r.scan,
            start: r.start(),
            goal: r.goal(),
            heading: r.heading,
        }
    }
}

impl From<&Episode> for EpisodeStart {
    fn from(e: &Episode) -> Self {
        EpisodeStart {
            scan: e.scan,
            start: e.start,
            goal: e.goal,
            heading: e.heading,
        }
    }
}

/// One episode's state as the agent sees it, by index.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub scan: u32,
    /// Local viewpoint index in the scan.
    pub viewpoint: u32,
    /// Global viewpoint number (feature store row via the world's key order).
    pub global: u32,
    pub view: ViewIndex,
    /// Start of this viewpoint's candidates in the world's candidate table.
    pub candidates_start: u32,
    pub candidate_count: u16,
    /// Teacher action as a candidate index; `candidate_count` means stop.
    pub teacher: u16,
    /// Shortest-path distance to the goal, metres.
    pub distance: f64,
    pub steps: u16,
    pub done: bool,
}

impl Observation {
    /// The teacher's action as an [`Action`].
    pub fn teacher_action(&self) -> Action {
        Action::from_index(self.teacher as usize, self.candidate_count as usize).expect("teacher is in range")
    }
}

/// A point of a trajectory as written to result files.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryPoint {
    pub viewpoint: u32,
    pub heading: f64,
    pub elevation: f64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EnvError {
    #[error("expected {expected} actions (one per episode), got {got}")]
    BatchSize { expected: usize, got: usize },
    #[error("episode {slot}: candidate {index} out of range ({count} candidates)")]
    BadAction { slot: usize, index: u16, count: u16 },
    #[error("episode {slot}: viewpoint {viewpoint} is not in scan {scan}")]
    BadStart { slot: usize, scan: u32, viewpoint: u32 },
}

#[derive(Debug, Clone)]
struct Slot {
    goal: u32,
    stopped: bool,
    trajectory: Vec<TrajectoryPoint>,
}

/// A batch of episodes stepped together.
#[derive(Debug)]
pub struct BatchEnv<'w> {
    world: &'w World,
    config: EnvConfig,
    slots: Vec<Slot>,
    observations: Vec<Observation>,
    rewards: Vec<f32>,
}

impl<'w> BatchEnv<'w> {
    pub fn new(world: &'w World, config: EnvConfig) -> BatchEnv<'w> {
        BatchEnv {
            world,
            config,
            slots: Vec::new(),
            observations: Vec::new(),
            rewards: Vec::new(),
        }
    }

    pub fn world(&self) -> &'w World {
        self.world
    }
    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    /// Starts a new batch; buffers are reused, so a batch no larger than the last
    /// allocates nothing.
    pub fn reset<I>(&mut self, episodes: I) -> Result<&[Observation], EnvError>
    where
        I: IntoIterator<Item = EpisodeStart>,
    {
        self.observations.clear();
        self.rewards.clear();
        for e in episodes {
            self.join(e)?;
        }
        Ok(&self.observations)
    }

    /// Adds one episode to the running batch (continuous batching: an episode joins at
    /// the next step); returns its slot, the last one.
    pub fn join(&mut self, e: EpisodeStart) -> Result<usize, EnvError> {
        self.join_view(e, ViewIndex::start(e.heading))
    }

    /// [`BatchEnv::join`] with the agent looking at `view` (a search that resumes a
    /// hypothesis where its last move left it; `e.heading` is not used).
    pub fn join_view(&mut self, e: EpisodeStart, view: ViewIndex) -> Result<usize, EnvError> {
        let slot_index = self.observations.len();
        let scan = self.world.scan(e.scan);
        for v in [e.start, e.goal] {
            if v as usize >= scan.len() {
                return Err(EnvError::BadStart {
                    slot: slot_index,
                    scan: e.scan,
                    viewpoint: v,
                });
            }
        }
        if self.slots.len() <= slot_index {
            self.slots.push(Slot {
                goal: 0,
                stopped: false,
                trajectory: Vec::with_capacity(self.config.max_steps as usize + 1),
            });
        }
        let slot = &mut self.slots[slot_index];
        slot.goal = e.goal;
        slot.stopped = false;
        slot.trajectory.clear();
        slot.trajectory.push(TrajectoryPoint {
            viewpoint: e.start,
            heading: view.heading(),
            elevation: view.elevation(),
        });
        let obs = self.observe(e.scan, e.start, view, e.goal, 0, false);
        self.observations.push(obs);
        self.rewards.push(0.0);
        Ok(slot_index)
    }

    /// Keeps only the slots `keep` (strictly increasing), renumbered 0.. in that order.
    pub fn retain(&mut self, keep: &[usize]) {
        debug_assert!(keep.windows(2).all(|w| w[0] < w[1]));
        for (new, &old) in keep.iter().enumerate() {
            // Every earlier swap touched slots below `old`, so `old` still holds its own.
            self.observations[new] = self.observations[old];
            self.rewards[new] = self.rewards[old];
            self.slots.swap(new, old);
        }
        self.observations.truncate(keep.len());
        self.rewards.truncate(keep.len());
    }

    fn observe(
        &self,
        scan: u32,
        viewpoint: u32,
        view: ViewIndex,
        goal: u32,
        steps: u16,
        done: bool,
    ) -> Observation {
        let global = self.world.global(scan, viewpoint);
        let range = self.world.candidate_table().range(global);
        let candidates = &self.world.candidate_table().all()[range.start as usize..range.end as usize];
        let graph = self.world.scan(scan);
        Observation {
            scan,
            viewpoint,
            global,
            view,
            candidates_start: range.start,
            candidate_count: candidates.len() as u16,
            teacher: teacher_action(graph, viewpoint, goal, candidates),
            distance: graph.distance(viewpoint, goal),
            steps,
            done,
        }
    }

    /// Applies one action per episode (ignored for finished episodes).
    pub fn step(&mut self, actions: &[Action]) -> Result<(), EnvError> {
        if actions.len() != self.observations.len() {
            return Err(EnvError::BatchSize {
                expected: self.observations.len(),
                got: actions.len(),
            });
        }
        for (i, &action) in actions.iter().enumerate() {
            let obs = self.observations[i];
            if obs.done {
                self.rewards[i] = 0.0;
                continue;
            }
            if let Action::Move(k) = action
                && k >= obs.candidate_count
            {
                return Err(EnvError::BadAction {
                    slot: i,
                    index: k,
                    count: obs.candidate_count,
                });
            }
        }
        let radius = self.config.success_radius;
        for (i, &action) in actions.iter().enumerate() {
            let obs = self.observations[i];
            if obs.done {
                continue;
            }
            let goal = self.slots[i].goal;
            let reward;
            let next = match action {
                Action::Stop => {
                    self.slots[i].stopped = true;
                    let success = obs.distance < radius;
                    reward = match (self.config.reward, success) {
                        (RewardKind::Paper, true) => 3.0,
                        (RewardKind::Paper, false) => -3.0,
                        (RewardKind::Quantised, true) => 2.0,
                        (RewardKind::Quantised, false) => -2.0,
                    };
                    Observation {
                        done: true,
                        steps: obs.steps + 1,
                        ..obs
                    }
                }
                Action::Move(k) => {
                    let c: Candidate =
                        self.world.candidate_table().all()[(obs.candidates_start + k as u32) as usize];
                    let steps = obs.steps + 1;
                    let moved = self.observe(
                        obs.scan,
                        c.to,
                        c.view,
                        goal,
                        steps,
                        steps >= self.config.max_steps,
                    );
                    let decrease = obs.distance - moved.distance;
                    reward = match self.config.reward {
                        RewardKind::Paper => decrease as f32,
                        RewardKind::Quantised => {
                            if decrease > 0.0 {
                                1.0
                            } else if decrease < 0.0 {
                                -1.0
                            } else {
                                0.0
                            }
                        }
                    };
                    self.slots[i].trajectory.push(TrajectoryPoint {
                        viewpoint: c.to,
                        heading: c.view.heading(),
                        elevation: c.view.elevation(),
                    });
                    moved
                }
            };
            self.observations[i] = next;
            self.rewards[i] = reward;
        }
        Ok(())
    }

    pub fn observations(&self) -> &[Observation] {
        &self.observations
    }
    /// Rewards of the last step (0 for episodes already finished before it).
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }
    pub fn all_done(&self) -> bool {
        self.observations.iter().all(|o| o.done)
    }
    /// Whether episode `i` ended by choosing stop (not by the step limit).
    pub fn stopped(&self, i: usize) -> bool {
        self.slots[i].stopped
    }
    pub fn trajectory(&self, i: usize) -> &[TrajectoryPoint] {
        &self.slots[i].trajectory
    }

    /// Episode `i`'s trajectory as an entry of an official result file.
    pub fn result_entry(&self, i: usize, instr_id: &str) -> crate::metrics::ResultEntry {
        let scan = self.world.scan(self.observations[i].scan);
        crate::metrics::ResultEntry {
            instr_id: instr_id.to_owned(),
            trajectory: self.slots[i]
                .trajectory
                .iter()
                .map(|p| (scan.viewpoint_id(p.viewpoint).to_owned(), p.heading, p.elevation))
                .collect(),
        }
    }
    /// The candidates of episode `i`'s current viewpoint (stop not included).
    pub fn candidates(&self, i: usize) -> &'w [Candidate] {
        let o = &self.observations[i];
        &self.world.candidate_table().all()
            [o.candidates_start as usize..o.candidates_start as usize + o.candidate_count as usize]
    }
}

/// The candidate on a shortest path to `goal` (stop, i.e. `candidates.len()`, at the goal).
/// Normally the next hop of the shortest path; where the graph's edge is one-sided and the
/// next hop is not a candidate, the candidate minimising edge + remaining distance.
fn teacher_action(scan: &crate::graph::Scan, at: u32, goal: u32, candidates: &[Candidate]) -> u16 {
    if at == goal {
        return candidates.len() as u16;
    }
    let next = scan.next_hop(at, goal);
    if let Some(k) = candidates.iter().position(|c| c.to == next) {
        return k as u16;
    }
    let best = candidates
        .iter()
        .enumerate()
        .min_by(|(_, a), (_, b)| {
            (a.distance + scan.distance(a.to, goal)).total_cmp(&(b.distance + scan.distance(b.to, goal)))
        })
        .map(|(k, _)| k as u16);
    best.unwrap_or(candidates.len() as u16)
}
