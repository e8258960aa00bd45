//! Greedy (argmax) navigation over a split, producing official result entries and the
//! scorer's report.

use sim::BatchEnv;
use sim::dataset::Split;
use sim::env::EnvConfig;
use sim::metrics::{Report, ResultEntry, ScoreError, score_results};

use crate::rollout::{EpisodeInput, Policy, RolloutSpec, RolloutTimings, rollout};

/// Runs every episode of `split` greedily, `batch` at a time, in an environment of
/// `env_config` (its step limit), and scores the results.
pub fn evaluate(
    policy: Policy<'_>,
    world: &sim::World,
    split: &Split,
    batch: usize,
    env_config: EnvConfig,
) -> Result<(Vec<ResultEntry>, Report), ScoreError> {
    let mut env = BatchEnv::new(world, env_config);
    let mut results = Vec::with_capacity(split.episodes.len());
    let mut timings = RolloutTimings::default();
    for chunk in split.episodes.chunks(batch.max(1)) {
        let episodes: Vec<EpisodeInput> = chunk.iter().map(|e| EpisodeInput::new(e, policy.vocab)).collect();
        tch::no_grad(|| rollout(policy, &mut env, &episodes, RolloutSpec::greedy(), &mut timings));
        for (i, e) in chunk.iter().enumerate() {
            results.push(env.result_entry(i, &e.instr_id));
        }
    }
    let report = score_results(world, split, &results, false, false)?;
    Ok((results, report))
}
