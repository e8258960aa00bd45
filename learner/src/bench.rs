//! `learner bench`: seconds per training iteration with the split between environment,
//! featurisation, forward and backward time, and peak memory. The median of 20 timed
//! iterations after 3 warm-up ones, freshly initialised policy, seed 0.

use std::path::{Path, PathBuf};
use std::time::Instant;

use actor::RolloutTimings;
use anyhow::{Context, Result};
use model::adam::Adam;
use model::batch::{Featurizer, Noise, pad_tokens};
use model::rmsprop::RmsProp;
use model::speaker::{RouteWalk, Speaker, SpeakerConfig};
use model::{Follower, FollowerConfig, Vocab};
use serde::Serialize;
use sim::World;
use sim::dataset::Split;
use sim::env::EnvConfig;
use sim::features::FeatureStore;
use tch::{Device, nn};
use transport::ActorLink;

use crate::settings::ModelSize;
use crate::{Mix, Mode, ORIENTATION, Trainer};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The paper's configuration: batch 64, 2048 + 128 features, hidden 512, 35 actions,
    /// IL+RL, on the real training buildings (a random 2048-d store).
    Paper,
    /// The default synthetic world and its features.
    Synth,
}

/// What one benchmarked iteration trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BenchMode {
    /// The follower's IL+RL iteration.
    Ilrl,
    /// The speaker's teacher-forced iteration (batch 64).
    Speaker,
    /// A back-translation iteration with tied environmental dropout: IL+RL on annotated
    /// episodes and on augmentation routes (the training split's routes, instructions
    /// unread) written by a freshly initialised speaker, one optimizer step.
    Bt,
}

/// `--transport` of the benchmark: the in-process path, or actor processes over gRPC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BenchTransport {
    Inproc,
    Iox,
    Grpc,
}

/// Where the benchmarked rollouts run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct BenchActors {
    /// Local actor processes (0: in-process).
    pub actors: usize,
    pub transport: BenchTransport,
    /// Asynchronous actors' lag bound (none: synchronous).
    pub max_lag: Option<u64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub preset: Preset,
    pub mode: BenchMode,
    pub actors: usize,
    pub transport: BenchTransport,
    pub max_lag: Option<u64>,
    /// Episode steps trained on per second (every episode's actions, summed).
    pub episode_steps_per_s: f64,
    /// Share of the learner's iteration spent on the transport's own work (building and
    /// publishing the snapshot); waiting for actors excluded, decoding records on the
    /// server's threads not counted.
    pub transport_share: f64,
    /// One snapshot fetched by every actor at once over the transport (N clients in
    /// threads of this process), milliseconds; 0 in-process.
    pub snapshot_ms: f64,
    /// Of `snapshot_ms`, the learner building the blob from its weights.
    pub snapshot_build_ms: f64,
    pub snapshot_mb: f64,
    /// Share of the iteration in the speaker writing back-translation instructions.
    pub speaker_share: f64,
    pub s_per_iter: f64,
    pub env_share: f64,
    pub featurize_share: f64,
    pub forward_share: f64,
    pub backward_share: f64,
    pub peak_rss_mb: f64,
    pub data: String,
    pub episodes: usize,
    /// Mean decoder steps per timed iteration (the follower's rollouts; the speaker's
    /// longest instruction).
    pub decoder_steps: f64,
    pub batch: usize,
    pub feature_dim: usize,
    /// `--view-projection`: the projected size of the store's dropped channels (absent:
    /// the paper's follower).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub view_projection: Option<i64>,
    /// `--model`: the follower's (or speaker's) sizes.
    #[serde(default)]
    pub model: ModelSize,
    pub hidden: i64,
    pub threads: i32,
    pub timed_iterations: usize,
}

const WARMUP: usize = 3;
const TIMED: usize = 20;

/// The benchmark's dataset folder and how the report names its data: the real folder for
/// the paper preset when there is one, else the default synthetic world written to
/// `scratch`.
fn bench_data(preset: Preset, shared_data: Option<&Path>, scratch: &Path) -> Result<(PathBuf, String)> {
    Ok(match (preset, shared_data) {
        (Preset::Paper, Some(d)) => (
            d.to_owned(),
            format!("{} (train), random 2048-d f16 features", d.display()),
        ),
        _ => {
            sim::synth::write_world(&sim::synth::SynthConfig::default(), scratch)
                .context("generating the synthetic world")?;
            let what = match preset {
                Preset::Paper => "synthetic default world (no real data), random 2048-d f16 features",
                Preset::Synth => "synthetic default world and its features",
            };
            (scratch.to_owned(), what.to_owned())
        }
    })
}

/// The model a benchmark trains: `learner --model` sizes and `--view-projection`.
#[derive(Debug, Clone, Copy, Default)]
pub struct BenchModel {
    pub model: ModelSize,
    pub view_projection: Option<i64>,
}

/// Runs the benchmark. `shared_data` is the real dataset folder when there is one;
/// `features`, a store of it that the paper preset uses instead of random 2048-d values.
pub fn run(
    preset: Preset,
    mode: BenchMode,
    shared_data: Option<&Path>,
    features: Option<&Path>,
    threads: i32,
    actors: BenchActors,
    BenchModel {
        model,
        view_projection,
    }: BenchModel,
) -> Result<BenchReport> {
    tch::set_num_threads(threads);
    tch::manual_seed(0);
    let scratch = std::env::temp_dir().join(format!("learner-bench-{}", std::process::id()));
    let (data_dir, mut data) = bench_data(preset, shared_data, &scratch)?;
    let world = World::load(&data_dir)?;
    let store = match (preset, features) {
        (Preset::Paper, Some(f)) => {
            if shared_data.is_none() {
                anyhow::bail!("--features needs the real dataset folder (--data-dir)");
            }
            let store = FeatureStore::open(f)?;
            data = format!(
                "{} (train), features {} ({}-d {:?})",
                data_dir.display(),
                f.display(),
                store.dim(),
                store.dtype()
            );
            store
        }
        (Preset::Paper, None) => sim::bench::random_store(&world, 2048, 0),
        (Preset::Synth, Some(_)) => anyhow::bail!("--features applies to --preset paper"),
        (Preset::Synth, None) => FeatureStore::open(&data_dir.join("features/default.r2rf"))?,
    };
    let split = Split::load(&data_dir, "train", &world)?;
    let vocab = Vocab::build(split.episodes.iter().map(|e| e.instruction.as_str()), 5);
    let featurizer = Featurizer::new(&store, &world, ORIENTATION, Device::Cpu)?;
    let mut config = model.follower(vocab.len() as i64, store.dim() as i64);
    let speaker_config = model.speaker(vocab.len() as i64, store.dim() as i64);
    let hidden = match mode {
        BenchMode::Speaker => speaker_config.hidden,
        _ => config.hidden,
    };
    if let Some(size) = view_projection {
        if mode == BenchMode::Speaker {
            anyhow::bail!("--view-projection applies to the follower's modes (ilrl, bt)");
        }
        config.projection = Some(
            model::ViewProjection::of_channels(store.channels(), store.dim() as i64, size)
                .map_err(|e| anyhow::anyhow!("{data}: {e}"))?,
        );
    }
    let remote = if actors.actors > 0 {
        if mode == BenchMode::Speaker {
            anyhow::bail!("--actors applies to the follower's modes (ilrl, bt)");
        }
        // Actors read the same store from a file.
        let features = match (preset, features) {
            (_, Some(f)) => f.to_owned(),
            (Preset::Synth, None) => data_dir.join("features/default.r2rf"),
            (Preset::Paper, None) => {
                std::fs::create_dir_all(&scratch)?;
                let f = scratch.join("bench-features.r2rf");
                store.write(&f, sim::features::Dtype::F16)?;
                f
            }
        };
        Some((data_dir.clone(), features))
    } else {
        None
    };
    let measured = match mode {
        BenchMode::Speaker => speaker_iterations(&world, &split, &vocab, speaker_config, featurizer)?,
        _ => follower_iterations(
            &world,
            &split,
            &vocab,
            featurizer,
            (config, speaker_config),
            mode,
            actors,
            remote.as_ref(),
            threads,
        )?,
    };
    let _ = std::fs::remove_dir_all(&scratch);
    let Measured {
        mut per_iter,
        total,
        parts,
        backward,
        speak,
        steps,
        episode_steps,
        transport,
        snapshot_ms,
        snapshot_build_ms,
        snapshot_bytes,
    } = measured;
    per_iter.sort_by(f64::total_cmp);
    let share = |x: f64| x / total;
    Ok(BenchReport {
        preset,
        mode,
        actors: actors.actors,
        transport: actors.transport,
        max_lag: actors.max_lag,
        episode_steps_per_s: episode_steps as f64 / total,
        transport_share: share(transport),
        snapshot_ms,
        snapshot_build_ms,
        snapshot_mb: snapshot_bytes as f64 / 1e6,
        speaker_share: share(speak),
        s_per_iter: per_iter[per_iter.len() / 2],
        env_share: share(parts.env),
        featurize_share: share(parts.featurize),
        forward_share: share(parts.forward),
        backward_share: share(backward),
        peak_rss_mb: sim::bench::peak_rss_mb(),
        data,
        episodes: split.episodes.len(),
        decoder_steps: steps as f64 / TIMED as f64,
        batch: 64,
        feature_dim: store.dim(),
        view_projection,
        model,
        hidden,
        threads,
        timed_iterations: TIMED,
    })
}

/// What the timed iterations took.
#[derive(Debug)]
struct Measured {
    per_iter: Vec<f64>,
    total: f64,
    /// Environment, featurisation and forward time over the timed iterations.
    parts: RolloutTimings,
    backward: f64,
    speak: f64,
    steps: usize,
    episode_steps: usize,
    /// The learner's own transport work over the timed iterations, seconds.
    transport: f64,
    snapshot_ms: f64,
    snapshot_build_ms: f64,
    snapshot_bytes: usize,
}

/// The learner's end of the benchmark's actor processes: `actors` of them on
/// `data_dir`'s world and `features`, fed the weights of `vs`.
fn bench_remote(
    world: &World,
    vs: &nn::VarStore,
    config: FollowerConfig,
    (data_dir, features): (&PathBuf, &PathBuf),
    actors: BenchActors,
    threads: i32,
) -> Result<crate::remote::Remote> {
    let mut variables: Vec<(String, tch::Tensor)> = vs.variables().into_iter().collect();
    variables.sort_by(|a, b| a.0.cmp(&b.0));
    let env = EnvConfig::default();
    let actor_config = transport::worker::ActorConfig {
        follower: config,
        orientation: ORIENTATION,
        max_steps: env.max_steps,
        reward: env.reward,
        success_radius: env.success_radius,
        speaker: None,
    };
    let info = transport::RunInfo {
        run: format!("bench-{}", std::process::id()),
        dataset_hash: transport::fingerprint::world_hash(world),
        feature_hash: transport::fingerprint::store_hash(&FeatureStore::open(features)?),
        config_json: serde_json::to_string(&actor_config)?,
    };
    let d = crate::settings::Distributed {
        actors: actors.actors,
        transport: if actors.transport == BenchTransport::Iox {
            crate::settings::Transport::Iox
        } else {
            crate::settings::Transport::Grpc
        },
        listen: "127.0.0.1:0".parse().expect("address"),
        listen_given: false,
        actor_threads: threads as u32,
        actor_timeout: std::time::Duration::from_secs(30),
        max_lag: actors.max_lag,
        iox_name: None,
        speaker_endpoint: None,
        security: Default::default(),
    };
    crate::remote::Remote::start(&d, info, variables, data_dir, features)
}

/// The benchmark's trainer: a follower of `config` in `vs`, in-process rollouts of
/// `train_mode`, and for back translation an untrained speaker of `speaker_config` over
/// the split's routes.
fn bench_trainer<'a>(
    world: &'a World,
    split: &Split,
    vocab: &'a Vocab,
    featurizer: Featurizer,
    (config, speaker_config): (FollowerConfig, SpeakerConfig),
    train_mode: Mode,
    vs: &nn::VarStore,
) -> Trainer<'a> {
    let follower = Follower::new(&vs.root(), config);
    let trainer = Trainer::new(
        world,
        featurizer,
        follower,
        vocab,
        EnvConfig::default(),
        train_mode,
        split.episodes.len(),
        0,
    );
    if train_mode != Mode::Bt {
        return trainer;
    }
    let speaker_vs = nn::VarStore::new(Device::Cpu);
    let speaker = Speaker::new(&speaker_vs.root(), speaker_config);
    trainer.with_back_translation(
        world,
        (speaker, speaker_vs),
        split.routes.clone(),
        actor::EnvDropKind::Tied,
        0.4,
        EnvConfig::default(),
        0,
    )
}

#[allow(clippy::too_many_arguments)]
fn follower_iterations(
    world: &World,
    split: &Split,
    vocab: &Vocab,
    featurizer: Featurizer,
    (config, speaker_config): (FollowerConfig, SpeakerConfig),
    mode: BenchMode,
    actors: BenchActors,
    remote: Option<&(PathBuf, PathBuf)>,
    threads: i32,
) -> Result<Measured> {
    let vs = nn::VarStore::new(Device::Cpu);
    let train_mode = if mode == BenchMode::Bt {
        Mode::Bt
    } else {
        Mode::Ilrl
    };
    let mut trainer = bench_trainer(
        world,
        split,
        vocab,
        featurizer,
        (config.clone(), speaker_config),
        train_mode,
        &vs,
    );
    let mut optimizer = RmsProp::new(vs.variables(), 1e-4);
    if let Some((data_dir, features)) = remote {
        trainer.use_remote(bench_remote(
            world,
            &vs,
            config,
            (data_dir, features),
            actors,
            threads,
        )?);
    }
    let transport_seconds = |t: &Trainer| t.remote().map_or(0.0, |r| r.stats.snapshot_seconds);
    let mut transport_at_start = 0.0;
    let mut episode_steps = 0usize;
    let speak_seconds = |t: &Trainer| t.back_translation.as_ref().map_or(0.0, |b| b.speak_seconds);
    let mut per_iter = Vec::with_capacity(TIMED);
    let (mut total, mut backward) = (0.0, 0.0);
    let (mut timed_backward, mut speak_at_start) = (0.0, 0.0);
    let mut timings_at_start = RolloutTimings::default();
    let mut steps = 0usize;
    for i in 0..WARMUP + TIMED {
        if i == WARMUP {
            timings_at_start = trainer.timings();
            timed_backward = backward;
            speak_at_start = speak_seconds(&trainer);
            transport_at_start = transport_seconds(&trainer);
        }
        let clock = Instant::now();
        let mix = Mix {
            mode: train_mode,
            batch: 64,
            lambda: 0.2,
            aug_lambda: 0.6,
        };
        let report = trainer.iteration(&mut optimizer, split, mix, i as u64 + 1, 0, &mut backward)?;
        let seconds = clock.elapsed().as_secs_f64();
        if i >= WARMUP {
            per_iter.push(seconds);
            steps += report.steps;
            episode_steps += report.episode_steps;
            total += seconds;
        }
    }
    let transport = transport_seconds(&trainer) - transport_at_start;
    let (snapshot_ms, snapshot_build_ms, snapshot_bytes) = match trainer.remote_mut() {
        Some(r) => snapshot_to_all(r, actors.actors)?,
        None => (0.0, 0.0, 0),
    };
    let t = trainer.timings();
    Ok(Measured {
        per_iter,
        total,
        parts: RolloutTimings {
            env: t.env - timings_at_start.env,
            featurize: t.featurize - timings_at_start.featurize,
            forward: t.forward - timings_at_start.forward,
        },
        backward: backward - timed_backward,
        speak: speak_seconds(&trainer) - speak_at_start,
        steps,
        episode_steps,
        transport,
        snapshot_ms,
        snapshot_build_ms,
        snapshot_bytes,
    })
}

/// Milliseconds for `n` clients of the run's transport at once to fetch the newest
/// snapshot (the median of 5; each round a fresh version), of which the learner spent
/// building the blob (median), and its size.
fn snapshot_to_all(remote: &mut crate::remote::Remote, n: usize) -> Result<(f64, f64, usize)> {
    let hash = remote.intake.info().clone();
    let hello = transport::Hello {
        name: "bench".into(),
        threads: 1,
        capabilities: Vec::new(),
        dataset_hash: hash.dataset_hash,
        feature_hash: hash.feature_hash,
    };
    let grpc = remote.server.as_ref().map(|s| format!("grpc://{}", s.addr));
    let iox = remote.iox.as_ref().map(|i| i.name.clone());
    let mut times = Vec::new();
    let mut builds = Vec::new();
    let mut bytes = 0;
    for round in 0..5u64 {
        let version = 1_000_000 + round;
        // Clients connect and register first; the clock runs from the publication (the
        // blob built from the weights) to the moment the last client holds it.
        let ready = std::sync::Barrier::new(n + 1);
        let (sizes, elapsed): (Vec<usize>, f64) = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..n)
                .map(|_| {
                    let (grpc, iox, hello, ready) = (grpc.clone(), iox.clone(), hello.clone(), &ready);
                    // Each client in its own thread (iceoryx2 ports stay on the thread that made them).
                    scope.spawn(move || -> Result<(usize, Instant)> {
                        let link: Result<Box<dyn ActorLink>> = match (&iox, &grpc) {
                            (Some(name), _) => {
                                transport::iox::IoxLink::new(name).map(|l| Box::new(l) as Box<dyn ActorLink>)
                            }
                            (None, Some(url)) => transport::grpc::GrpcLink::new(url, &Default::default())
                                .map(|l| Box::new(l) as Box<dyn ActorLink>),
                            (None, None) => Err(anyhow::anyhow!("no transport")),
                        };
                        let registered = link.and_then(|mut l| {
                            l.register(&hello).map_err(anyhow::Error::msg)?;
                            Ok(l)
                        });
                        ready.wait();
                        let mut link = registered?;
                        loop {
                            if let Some(s) = link.snapshot(version).map_err(anyhow::Error::msg)? {
                                return Ok((s.len(), Instant::now()));
                            }
                            std::thread::sleep(std::time::Duration::from_micros(200));
                        }
                    })
                })
                .collect();
            ready.wait();
            let clock = Instant::now();
            let built = remote.stats.snapshot_seconds;
            remote.publish(version);
            builds.push((remote.stats.snapshot_seconds - built) * 1e3);
            let done: Vec<(usize, Instant)> = handles
                .into_iter()
                .map(|h| h.join().ok().and_then(Result::ok).unwrap_or((0, clock)))
                .collect();
            let last = done.iter().map(|d| d.1).max().unwrap_or(clock);
            (
                done.into_iter().map(|d| d.0).collect(),
                last.duration_since(clock).as_secs_f64(),
            )
        });
        times.push(elapsed * 1e3);
        bytes = sizes.into_iter().min().unwrap_or(0);
    }
    times.sort_by(f64::total_cmp);
    builds.sort_by(f64::total_cmp);
    Ok((times[times.len() / 2], builds[builds.len() / 2], bytes))
}

fn speaker_iterations(
    world: &World,
    split: &Split,
    vocab: &Vocab,
    config: SpeakerConfig,
    featurizer: Featurizer,
) -> Result<Measured> {
    let vs = nn::VarStore::new(Device::Cpu);
    let speaker = Speaker::new(&vs.root(), config);
    let mut optimizer = Adam::new(vs.variables(), 1e-4);
    let mut stream = actor::EpisodeStream::new(split.episodes.len(), 0);
    let mut per_iter = Vec::with_capacity(TIMED);
    let mut parts = RolloutTimings::default();
    let (mut total, mut backward, mut steps) = (0.0, 0.0, 0usize);
    for i in 0..WARMUP + TIMED {
        let timed = i >= WARMUP;
        let clock = Instant::now();
        let chosen: Vec<&sim::dataset::Episode> = stream
            .next_batch(64)
            .into_iter()
            .map(|k| &split.episodes[k])
            .collect();
        let walks: Vec<RouteWalk> = chosen
            .iter()
            .map(|e| RouteWalk::from(split.route_of(e)))
            .collect();
        let dropout = speaker.config().feature_dropout;
        let input = crate::speaker::training_route_input(&featurizer, world, &walks, dropout, i as u64)?;
        let encoded: Vec<Vec<i64>> = chosen
            .iter()
            .map(|e| vocab.encode(&e.instruction).tokens)
            .collect();
        let (tokens, _) = pad_tokens(&encoded, Device::Cpu);
        let featurized = clock.elapsed().as_secs_f64();
        let noise = Noise::new(i as u64);
        let context = speaker.encode(&input, Some(&noise));
        let (loss, _, _) = speaker.loss(&context, &tokens, Some(&noise));
        let forward = clock.elapsed().as_secs_f64() - featurized;
        optimizer.zero_grad();
        loss.backward();
        model::speaker::clip_gradients(&mut optimizer, crate::speaker::SPEAKER_CLIP);
        optimizer.step();
        let seconds = clock.elapsed().as_secs_f64();
        if timed {
            per_iter.push(seconds);
            total += seconds;
            parts.featurize += featurized;
            parts.forward += forward;
            backward += seconds - featurized - forward;
            steps += tokens.size()[1] as usize;
        }
    }
    Ok(Measured {
        per_iter,
        total,
        parts,
        backward,
        speak: 0.0,
        steps,
        episode_steps: 0,
        transport: 0.0,
        snapshot_ms: 0.0,
        snapshot_build_ms: 0.0,
        snapshot_bytes: 0,
    })
}
