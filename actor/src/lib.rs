//! Rollout actors: batched episodes of the `sim` batch environment driven by a policy,
//! producing [`Trajectory`] records (the record that goes on the wire between processes,
//! defined in `records`) together with the forward pass's tensors. Also the greedy
//! evaluation built on the same rollout, [`replay`] of a record with gradients, and the
//! speaker's writing of instructions ([`speak`]).
//!
//! A training, replayed or evaluated rollout steps the model in one place, [`rollout`]'s
//! loop; beam search (the evaluator's) and the navigator's continuous batching step it on
//! their own terms.
//!
//! Depends on `sim`, `records` and `model` (libtorch through tch); must not depend on
//! tokio, gRPC or shared memory: transports carry [`Trajectory`] values and live elsewhere.

pub mod eval;
pub mod rollout;
pub mod speak;
pub mod trajectory;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use sim::dataset::Split;
use sim::env::EnvConfig;
use sim::{BatchEnv, World};

pub use records::{
    EnvDropKind, EnvironmentDraw, EpisodeRecord, Feedback, RecordError, RolloutSeeds, Trajectory, derive_seed,
};
pub use rollout::{EpisodeInput, Graph, Policy, Rollout, RolloutSpec, RolloutTimings, replay, rollout};
pub use trajectory::DrawNoise;

/// An endless, seeded stream of episode indices: a fresh permutation per epoch. Its
/// position after n batches depends only on (seed, batch size, n), so a resumed run
/// replays it.
#[derive(Debug)]
pub struct EpisodeStream {
    order: Vec<usize>,
    position: usize,
    epoch: u64,
    seed: u64,
}

impl EpisodeStream {
    pub fn new(len: usize, seed: u64) -> EpisodeStream {
        let mut s = EpisodeStream {
            order: (0..len).collect(),
            position: 0,
            epoch: 0,
            seed,
        };
        s.shuffle();
        s
    }
    fn shuffle(&mut self) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(derive_seed(self.seed, u64::MAX - self.epoch));
        self.order.sort_unstable();
        self.order.shuffle(&mut rng);
    }
    pub fn next_batch(&mut self, n: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(n);
        while out.len() < n {
            if self.position == self.order.len() {
                self.epoch += 1;
                self.position = 0;
                self.shuffle();
            }
            out.push(self.order[self.position]);
            self.position += 1;
        }
        out
    }
}

/// What reaches a learner: a rollout made in its own process, whose tensors are the
/// loss's forward pass, or a record from another process, which the learner replays.
#[derive(Debug)]
pub enum Delivery {
    Live(Rollout),
    Record(Trajectory),
}

/// An actor: its own batch environment and episode stream over a split, and one way of
/// choosing actions.
#[derive(Debug)]
pub struct Actor<'w> {
    pub id: u32,
    pub feedback: Feedback,
    env: BatchEnv<'w>,
    stream: EpisodeStream,
    pub timings: RolloutTimings,
}

impl<'w> Actor<'w> {
    /// Actor `id` over `episodes` episodes of a split; its stream is seeded from
    /// (`seed`, `id`).
    pub fn new(
        id: u32,
        feedback: Feedback,
        world: &'w World,
        env_config: EnvConfig,
        episodes: usize,
        seed: u64,
    ) -> Actor<'w> {
        Actor {
            id,
            feedback,
            env: BatchEnv::new(world, env_config),
            stream: EpisodeStream::new(episodes, derive_seed(seed, u64::from(id))),
            timings: RolloutTimings::default(),
        }
    }

    /// Skips `batches` batches of `batch` episodes (to continue a run).
    pub fn skip(&mut self, batches: u64, batch: usize) {
        for _ in 0..batches {
            self.stream.next_batch(batch);
        }
    }

    /// One training rollout of the next `batch` episodes of `split` with the policy of
    /// iteration `version`, its draws seeded from `seed`.
    pub fn act(
        &mut self,
        policy: Policy<'_>,
        split: &Split,
        batch: usize,
        version: u64,
        seed: u64,
    ) -> Rollout {
        let episodes: Vec<EpisodeInput> = self
            .stream
            .next_batch(batch)
            .into_iter()
            .map(|i| EpisodeInput::new(&split.episodes[i], policy.vocab))
            .collect();
        self.act_on(policy, &episodes, version, seed, None)
    }

    /// The indices of the next `n` items of this actor's stream.
    pub fn next_batch(&mut self, n: usize) -> Vec<usize> {
        self.stream.next_batch(n)
    }

    /// One training rollout of `episodes` (a back-translation rollout with
    /// `environment`), its draws seeded from `seed`.
    pub fn act_on(
        &mut self,
        policy: Policy<'_>,
        episodes: &[EpisodeInput],
        version: u64,
        seed: u64,
        environment: Option<EnvironmentDraw>,
    ) -> Rollout {
        let spec = RolloutSpec {
            feedback: self.feedback,
            train: true,
            seeds: RolloutSeeds::derive(seed),
            actor: self.id,
            policy_version: version,
            environment,
        };
        rollout(policy, &mut self.env, episodes, spec, &mut self.timings)
    }
}
