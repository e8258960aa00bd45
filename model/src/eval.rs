//! Greedy (argmax) navigation over a split, producing official result entries and the
//! scorer's report.

use sim::dataset::Split;
use sim::env::{EnvConfig, EpisodeStart};
use sim::metrics::{Report, ResultEntry, ScoreError, score_results};
use sim::{BatchEnv, World};
use tch::Device;

use crate::batch::{Featurizer, encode_instructions};
use crate::follower::Follower;
use crate::rollout::{Feedback, rollout};
use crate::vocab::Vocab;

#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    follower: &Follower,
    vocab: &Vocab,
    world: &World,
    featurizer: &Featurizer,
    split: &Split,
    batch: usize,
    device: Device,
) -> Result<(Vec<ResultEntry>, Report), ScoreError> {
    let mut env = BatchEnv::new(world, EnvConfig::default());
    let mut results = Vec::with_capacity(split.episodes.len());
    for chunk in split.episodes.chunks(batch.max(1)) {
        let starts: Vec<EpisodeStart> = chunk.iter().map(EpisodeStart::from).collect();
        let (tokens, lengths) =
            encode_instructions(vocab, chunk.iter().map(|e| e.instruction.as_str()), device);
        tch::no_grad(|| {
            rollout(
                follower,
                &mut env,
                &starts,
                &tokens,
                &lengths,
                featurizer,
                Feedback::Argmax,
                false,
            )
        });
        for (i, e) in chunk.iter().enumerate() {
            results.push(env.result_entry(i, &e.instr_id));
        }
    }
    let report = score_results(world, split, &results, false, false)?;
    Ok((results, report))
}
