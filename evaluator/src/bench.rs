//! `evaluator bench`: what the hardware allows a Navigator. The mean number of decoder
//! steps of a split's episodes (greedy, as the service decodes) and the model's time per
//! decoder step at each batch size — the instructions' encoding spread over those steps,
//! plus one step's input and one batched `Follower::step`, at a constant batch — bound
//! the queries per second of continuous batching at batch B: B / (mean_steps ×
//! step_ms(B)).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use actor::{EpisodeInput, Policy, RolloutSpec, RolloutTimings, rollout};
use anyhow::{Context, Result};
use model::batch::{Featurizer, NoiseState, pad_tokens};
use sim::dataset::Split;
use sim::env::{BatchEnv, EnvConfig};
use sim::features::{FeatureStore, store_path};
use tch::Device;

/// What `evaluator bench` does, as a value.
#[derive(Debug, Clone)]
pub struct BenchSettings {
    pub checkpoint: PathBuf,
    pub data_dir: PathBuf,
    pub features: Option<PathBuf>,
    pub split: String,
    pub batches: Vec<usize>,
    pub device: Device,
    /// Timed repetitions per batch size (the median is reported).
    pub repeats: usize,
}

/// `evaluator bench --json`'s document.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    pub split: String,
    pub episodes: usize,
    /// Mean decoder steps of a greedy episode of the split.
    pub mean_steps: f64,
    /// Milliseconds per decoder step, by batch size (median of the repeats).
    pub step_ms: BTreeMap<String, f64>,
    /// Each batch size's every repeat, milliseconds per step (the spread).
    pub step_ms_all: BTreeMap<String, Vec<f64>>,
    pub threads: i32,
}

/// Decoder steps timed per repeat.
const STEPS: usize = 10;

pub fn bench(settings: &BenchSettings) -> Result<BenchReport> {
    anyhow::ensure!(
        !settings.batches.is_empty() && settings.batches.iter().all(|&b| b >= 1),
        "--batch: every size must be at least 1"
    );
    let store = FeatureStore::open(&store_path(settings.features.as_deref(), &settings.data_dir)?)?;
    let agent = crate::load_agent(&settings.checkpoint, store.dim(), settings.device)
        .with_context(|| format!("loading checkpoint {}", settings.checkpoint.display()))?;
    let world = crate::world_of(&settings.data_dir, std::slice::from_ref(&settings.split))?;
    let featurizer = Featurizer::new(
        &store,
        &world,
        agent.manifest.follower.orientation as usize,
        settings.device,
    )?;
    let split = Split::load(&settings.data_dir, &settings.split, &world)?;
    anyhow::ensure!(
        !split.episodes.is_empty(),
        "split {}: no episodes",
        settings.split
    );
    let policy = Policy {
        follower: &agent.follower,
        featurizer: &featurizer,
        vocab: agent.vocab(),
    };
    let env_config = EnvConfig {
        max_steps: crate::checkpoint_max_steps(&agent.manifest),
        ..Default::default()
    };
    let mean_steps = mean_steps(policy, &world, &split, env_config);
    let mut step_ms = BTreeMap::new();
    let mut step_ms_all = BTreeMap::new();
    for &b in &settings.batches {
        let episodes: Vec<EpisodeInput> = split
            .episodes
            .iter()
            .cycle()
            .take(b)
            .map(|e| EpisodeInput::new(e, policy.vocab))
            .collect();
        step_time(policy, &world, &episodes, mean_steps); // warm
        let mut all: Vec<f64> = (0..settings.repeats.max(1))
            .map(|_| step_time(policy, &world, &episodes, mean_steps))
            .collect();
        let mut sorted = all.clone();
        sorted.sort_by(f64::total_cmp);
        step_ms.insert(b.to_string(), sorted[sorted.len() / 2]);
        all.iter_mut().for_each(|x| *x = (*x * 1000.0).round() / 1000.0);
        step_ms_all.insert(b.to_string(), all);
    }
    Ok(BenchReport {
        split: settings.split.clone(),
        episodes: split.episodes.len(),
        mean_steps,
        step_ms,
        step_ms_all,
        threads: tch::get_num_threads(),
    })
}

/// The mean number of decoder steps a greedy episode of `split` takes.
fn mean_steps(policy: Policy<'_>, world: &sim::World, split: &Split, env_config: EnvConfig) -> f64 {
    let mut env = BatchEnv::new(world, env_config);
    let mut steps = 0usize;
    for chunk in split.episodes.chunks(64) {
        let episodes: Vec<EpisodeInput> = chunk.iter().map(|e| EpisodeInput::new(e, policy.vocab)).collect();
        let out = tch::no_grad(|| {
            rollout(
                policy,
                &mut env,
                &episodes,
                RolloutSpec::greedy(),
                &mut RolloutTimings::default(),
            )
        });
        steps += out
            .trajectory
            .episodes
            .iter()
            .map(|e| e.actions.len())
            .sum::<usize>();
    }
    steps as f64 / split.episodes.len() as f64
}

/// Milliseconds per decoder step at a constant batch of `episodes`: their encoding over
/// `mean_steps` steps, plus each step's input and batched step (from their starts).
fn step_time(policy: Policy<'_>, world: &sim::World, episodes: &[EpisodeInput], mean_steps: f64) -> f64 {
    let device = policy.device();
    let mut env = BatchEnv::new(world, EnvConfig::default());
    env.reset(episodes.iter().map(|e| e.start))
        .expect("the split's episodes fit its world");
    let alive: Vec<usize> = (0..episodes.len()).collect();
    tch::no_grad(|| {
        let clock = Instant::now();
        let tokens: Vec<&[i64]> = episodes.iter().map(|e| e.tokens.as_slice()).collect();
        let (tokens, lengths) = pad_tokens(&tokens, device);
        let (context, mut state) = policy.follower.encode(&tokens, &lengths, None);
        let encode = clock.elapsed().as_secs_f64();
        let clock = Instant::now();
        for _ in 0..STEPS {
            let (input, _) = policy
                .featurizer
                .step_input(&env, &alive, &mut NoiseState::clean());
            let (next, logits) = policy.follower.step(&context, &state, &input, None);
            let _ = Vec::<i64>::try_from(logits.argmax(1, false).to_device(Device::Cpu)).expect("argmax");
            state = next;
        }
        let step = clock.elapsed().as_secs_f64() / STEPS as f64;
        1000.0 * (encode / mean_steps.max(1.0) + step)
    })
}
