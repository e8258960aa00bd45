//! `r2r bench`: throughput of observation assembly, the cost of gathering full panoramas,
//! allocations per step and start-up time, on any dataset folder. Prints figures; it is
//! not a test.

use std::path::{Path, PathBuf};
use std::time::Instant;

use half::f16;
use serde::Serialize;

use crate::env::{Action, BatchEnv, EnvConfig, EpisodeStart};
use crate::features::{Dtype, FeatureStore, PanoramaGather, StoreWriter, default_store_path};
use crate::panorama::VIEWS;
use crate::world::World;

#[derive(Debug, Clone)]
pub struct BenchConfig {
    pub data_dir: PathBuf,
    pub batch: usize,
    pub seconds: f64,
    pub seed: u64,
    /// D of the random store made when the folder has none.
    pub random_dim: usize,
    pub orientation_size: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub episode_steps_per_s: f64,
    pub gather_ms: f64,
    pub allocs_per_step: f64,
    pub startup_s: f64,
    pub peak_rss_mb: f64,
    pub graphs_s: f64,
    pub store_open_s: f64,
    pub scans: usize,
    pub viewpoints: usize,
    pub feature_dim: usize,
    pub feature_dtype: Dtype,
    pub feature_source: String,
    pub batch: usize,
    pub gather_shape: [usize; 3],
}

#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    World(#[from] crate::world::WorldError),
    #[error(transparent)]
    Store(#[from] crate::features::StoreError),
    #[error("{0}: has no viewpoints")]
    Empty(PathBuf),
}

/// A small, fast generator: the benchmark must measure the world, not the RNG.
struct SplitMix(u64);
impl SplitMix {
    #[inline]
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    #[inline]
    fn below(&mut self, n: u64) -> u64 {
        ((self.next() >> 32) * n) >> 32
    }
}

/// Peak resident set size of this process (VmHWM), MiB; 0 where /proc is unavailable.
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// Seeded random feature values shaped like ResNet features (non-negative, mostly
/// small, below 1), filling `out`.
pub fn random_features(seed: u64, out: &mut [f16]) {
    let mut rng = SplitMix(seed);
    for v in out.iter_mut() {
        *v = f16::from_bits((rng.next() as u16) & 0x3bff);
    }
}

/// An in-memory seeded random f16 store for every viewpoint of `world`.
pub fn random_store(world: &World, dim: usize, seed: u64) -> FeatureStore {
    let mut data = vec![f16::ZERO; world.total_viewpoints() * VIEWS * dim];
    random_features(seed, &mut data);
    FeatureStore::from_f16(world.keys(), dim, data).expect("world keys are unique")
}

fn write_random_store(
    world: &World,
    path: &Path,
    dim: usize,
    seed: u64,
) -> Result<(), crate::features::StoreError> {
    let mut writer = StoreWriter::create(path, world.keys(), dim, Dtype::F16)?;
    let mut row16 = vec![f16::ZERO; VIEWS * dim];
    let mut row = vec![0.0f32; VIEWS * dim];
    for i in 0..world.total_viewpoints() as u64 {
        random_features(seed ^ i.wrapping_mul(0x9e37_79b9_7f4a_7c15), &mut row16);
        half::slice::HalfFloatSliceExt::convert_to_f32_slice(&row16[..], &mut row);
        writer.push_row(&row)?;
    }
    writer.finish()
}

/// Runs the benchmark; `allocations` reads a process-wide allocation counter.
pub fn run(config: &BenchConfig, allocations: &dyn Fn() -> u64) -> Result<BenchReport, BenchError> {
    let t = Instant::now();
    let world = World::load(&config.data_dir)?;
    let graphs_s = t.elapsed().as_secs_f64();
    if world.total_viewpoints() == 0 {
        return Err(BenchError::Empty(config.data_dir.clone()));
    }
    let (store_path, source, temporary) = match default_store_path(&config.data_dir) {
        Some(p) => (p.clone(), p.display().to_string(), false),
        None => {
            let p = std::env::temp_dir().join(format!("r2r-bench-{}.r2rf", std::process::id()));
            tracing::info!(
                "no feature store in the folder: writing a seeded random {}-d f16 store",
                config.random_dim
            );
            write_random_store(&world, &p, config.random_dim, config.seed)?;
            (p, format!("random f16, D = {}", config.random_dim), true)
        }
    };
    let t = Instant::now();
    let store = FeatureStore::open(&store_path);
    let store_open_s = t.elapsed().as_secs_f64();
    if temporary {
        // The mapping stays valid after unlinking.
        let _ = std::fs::remove_file(&store_path);
    }
    let store = store?;
    let gather = PanoramaGather::new(&store, &world, config.orientation_size)?;

    let mut rng = SplitMix(config.seed ^ 0x5eed);
    let scans = world.scans().len() as u64;
    let random_episode = |rng: &mut SplitMix| {
        let scan = rng.below(scans) as u32;
        let n = world.scan(scan).len() as u64;
        EpisodeStart {
            scan,
            start: rng.below(n) as u32,
            goal: rng.below(n) as u32,
            heading: rng.below(360) as f64 * std::f64::consts::PI / 180.0,
        }
    };
    let env_config = EnvConfig::default();
    let mut env = BatchEnv::new(&world, env_config);
    let mut actions = vec![Action::Stop; config.batch];
    let step_batch = |env: &mut BatchEnv, rng: &mut SplitMix, actions: &mut [Action]| -> usize {
        if env.all_done() {
            env.reset((0..config.batch).map(|_| random_episode(rng)))
                .expect("valid starts");
        }
        let mut active = 0;
        for (a, o) in actions.iter_mut().zip(env.observations()) {
            if !o.done {
                active += 1;
            }
            // Never stop by choice: episodes run to the step limit, the worst case.
            *a = if o.candidate_count == 0 {
                Action::Stop
            } else {
                Action::Move(rng.below(o.candidate_count as u64) as u16)
            };
        }
        env.step(actions).expect("valid actions");
        active
    };
    env.reset((0..config.batch).map(|_| random_episode(&mut rng)))
        .expect("valid starts");
    // Warm up, then count allocations and time over the budget.
    for _ in 0..1000 {
        step_batch(&mut env, &mut rng, &mut actions);
    }
    let allocs_before = allocations();
    let t = Instant::now();
    let mut episode_steps = 0u64;
    let mut batched_steps = 0u64;
    while t.elapsed().as_secs_f64() < config.seconds {
        for _ in 0..256 {
            episode_steps += step_batch(&mut env, &mut rng, &mut actions) as u64;
            batched_steps += 1;
        }
    }
    let elapsed = t.elapsed().as_secs_f64();
    let allocs = allocations() - allocs_before;

    let width = gather.width();
    let mut buffer = vec![0.0f32; config.batch * VIEWS * width];
    env.reset((0..config.batch).map(|_| random_episode(&mut rng)))
        .expect("valid starts");
    gather.gather(&store, env.observations(), &mut buffer);
    let mut times = Vec::new();
    for _ in 0..20 {
        env.reset((0..config.batch).map(|_| random_episode(&mut rng)))
            .expect("valid starts");
        let t = Instant::now();
        gather.gather(&store, env.observations(), &mut buffer);
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    std::hint::black_box(&buffer);

    Ok(BenchReport {
        episode_steps_per_s: episode_steps as f64 / elapsed,
        gather_ms: times[times.len() / 2],
        allocs_per_step: allocs as f64 / batched_steps.max(1) as f64,
        startup_s: graphs_s + store_open_s,
        peak_rss_mb: peak_rss_mb(),
        graphs_s,
        store_open_s,
        scans: world.scans().len(),
        viewpoints: world.total_viewpoints(),
        feature_dim: store.dim(),
        feature_dtype: store.dtype(),
        feature_source: source,
        batch: config.batch,
        gather_shape: [config.batch, VIEWS, width],
    })
}
