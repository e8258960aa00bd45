//! The speaker at work: instructions written for routes, batched, under an environment
//! (the features it is shown, possibly dropped out), and their BLEU against a split's
//! human instructions.

use model::batch::{FeatureNoise, Featurizer, RouteError};
use model::bleu::{Bleu, Convention, corpus_bleu};
use model::speaker::{Decoding, RouteContext, RouteWalk, Speaker, Written};
use model::vocab::Vocab;
use sim::World;
use sim::dataset::Split;
use sim::env::EpisodeStart;

use crate::rollout::EpisodeInput;
use crate::trajectory::DrawNoise;
use records::EnvironmentDraw;

/// Writes one instruction per route, `batch` routes per decode, the routes' features
/// perturbed by `noise` (one draw across the chunks).
pub fn write_instructions(
    speaker: &Speaker,
    featurizer: &Featurizer,
    world: &World,
    routes: &[RouteWalk],
    noise: &FeatureNoise,
    decoding: Decoding,
    batch: usize,
) -> Result<Vec<Written>, RouteError> {
    let mut out = Vec::with_capacity(routes.len());
    let mut noise = featurizer.noise(noise);
    for (k, chunk) in routes.chunks(batch.max(1)).enumerate() {
        let input = featurizer.route_input(world, chunk, &mut noise)?;
        let context = tch::no_grad(|| speaker.encode(&input, None));
        // Each chunk samples from its own stream, so batching does not change a draw.
        let decoding = match decoding {
            Decoding::Sample { temperature, seed } => Decoding::Sample {
                temperature,
                seed: crate::derive_seed(seed, k as u64),
            },
            other => other,
        };
        out.extend(speaker.write(&context, decoding));
    }
    Ok(out)
}

/// Back translation (paper §3.3.1): the speaker writes, greedily, an instruction for each
/// augmentation route of each group under the speaker's side of the group's draw; the
/// episodes the follower then trains on, with those instructions, per group. Each group
/// is encoded under its own draw, and all of them are decoded in one batch (a decode step
/// costs less per route at 128 routes than at 64).
pub fn back_translate(
    speaker: &Speaker,
    featurizer: &Featurizer,
    world: &World,
    groups: &[(&[&sim::dataset::Route], &EnvironmentDraw)],
) -> Result<Vec<Vec<EpisodeInput>>, RouteError> {
    let mut contexts = Vec::with_capacity(groups.len());
    for (routes, draw) in groups {
        let walks: Vec<RouteWalk> = routes.iter().map(|r| RouteWalk::from(*r)).collect();
        let mut noise = featurizer.noise(&draw.speaker_noise(featurizer.dim()));
        let input = featurizer.route_input(world, &walks, &mut noise)?;
        contexts.push(tch::no_grad(|| speaker.encode(&input, None)));
    }
    // The follower reads at most MAX_INSTRUCTION_LEN − 1 words: no more are decoded.
    let mut written = speaker
        .write_greedy_words(
            &RouteContext::cat(&contexts),
            model::vocab::MAX_INSTRUCTION_LEN - 1,
        )
        .into_iter();
    Ok(groups
        .iter()
        .map(|(routes, _)| {
            routes
                .iter()
                .zip(written.by_ref())
                .map(|(r, w)| EpisodeInput {
                    instr_id: bt_instr_id(r),
                    start: EpisodeStart {
                        scan: r.scan,
                        start: r.start(),
                        goal: r.goal(),
                        heading: r.heading,
                    },
                    tokens: instruction_tokens(w.tokens),
                })
                .collect()
        })
        .collect())
}

/// A written instruction as the follower reads it: at most
/// [`model::vocab::MAX_INSTRUCTION_LEN`] tokens with the final `<EOS>`.
pub fn instruction_tokens(mut written: Vec<i64>) -> Vec<i64> {
    written.truncate(model::vocab::MAX_INSTRUCTION_LEN - 1);
    written.push(model::vocab::EOS);
    written
}

/// The episode id of a back-translated route.
pub fn bt_instr_id(route: &sim::dataset::Route) -> String {
    format!("{}_bt", route.path_id)
}

/// The text of written tokens.
pub fn text(vocab: &Vocab, tokens: &[i64]) -> String {
    tokens
        .iter()
        .map(|&t| vocab.word(t))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Corpus BLEU-4 of one written instruction per route of `split` against all of each
/// route's human instructions (as the released code scores its speaker).
pub fn split_bleu(vocab: &Vocab, split: &Split, written: &[Written]) -> Bleu {
    let candidates: Vec<Vec<String>> = written
        .iter()
        .map(|w| w.tokens.iter().map(|&t| vocab.word(t).to_owned()).collect())
        .collect();
    bleu_against(split, &candidates)
}

/// Corpus BLEU-4 of candidate word lists, one per route of `split`, against the route's
/// human instructions.
pub fn bleu_against(split: &Split, candidates: &[Vec<String>]) -> Bleu {
    let references: Vec<Vec<Vec<String>>> = split
        .routes
        .iter()
        .map(|r| {
            r.instructions
                .iter()
                .map(|i| sim::dataset::words(i).collect())
                .collect()
        })
        .collect();
    corpus_bleu(candidates, &references, Convention::Released)
}
