//! Training settings: a TOML file (unknown keys rejected) that flags override, resolved
//! into validated [`Settings`].

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    Il,
    Rl,
    Ilrl,
    /// Back translation: IL+RL on annotated episodes and on augmentation routes whose
    /// instructions the speaker writes under environmental dropout (paper §3.3).
    Bt,
}

/// `--envdrop`: the environments of back-translation rollouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum EnvDrop {
    Tied,
    Untied,
    Feat,
    None,
}

impl EnvDrop {
    pub fn kind(self) -> actor::EnvDropKind {
        match self {
            EnvDrop::Tied => actor::EnvDropKind::Tied,
            EnvDrop::Untied => actor::EnvDropKind::Untied,
            EnvDrop::Feat => actor::EnvDropKind::Feat,
            EnvDrop::None => actor::EnvDropKind::None,
        }
    }
}

/// What back translation reads and how it perturbs environments.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BackTranslationRecord {
    /// The follower checkpoint it fine-tunes.
    pub init: PathBuf,
    /// The speaker checkpoint that writes instructions.
    pub speaker: PathBuf,
    /// The split whose routes are augmented.
    pub aug_split: String,
    pub envdrop: EnvDrop,
    pub envdrop_p: f64,
    /// λ of the IL loss on augmented episodes.
    pub aug_lambda: f64,
}

/// `--model`: the sizes of a new follower or speaker (a checkpoint keeps its own).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ModelSize {
    /// The paper's: 256-d words, a 2×256 encoder, a 512-d decoder (the speaker: 256, 512).
    #[default]
    Paper,
    /// 32-d words, a 2×32 encoder, a 64-d decoder (the speaker: 32, 64): tests and quick
    /// trials.
    Small,
    /// Not the paper's: 256-d words, a 2×512 encoder, a 1,024-d decoder (the speaker:
    /// 256, 1,024), the paper's architecture and dropout rates otherwise.
    Large,
}

impl ModelSize {
    pub fn follower(self, vocab_size: i64, feature_dim: i64) -> model::FollowerConfig {
        match self {
            ModelSize::Paper => model::FollowerConfig::paper(vocab_size, feature_dim),
            ModelSize::Small => model::FollowerConfig::small(vocab_size, feature_dim),
            ModelSize::Large => model::FollowerConfig::large(vocab_size, feature_dim),
        }
    }

    pub fn speaker(self, vocab_size: i64, feature_dim: i64) -> model::speaker::SpeakerConfig {
        match self {
            ModelSize::Paper => model::speaker::SpeakerConfig::paper(vocab_size, feature_dim),
            ModelSize::Small => model::speaker::SpeakerConfig::small(vocab_size, feature_dim),
            ModelSize::Large => model::speaker::SpeakerConfig::large(vocab_size, feature_dim),
        }
    }

    /// The sizes a run builds: a checkpoint's own (`saved`), which a `--model` given with it
    /// must name, else `new` (those of `given`, or the paper's).
    pub fn sizes<T: PartialEq>(given: Option<ModelSize>, saved: Option<T>, new: T, what: &str) -> Result<T> {
        match (given, saved) {
            (Some(given), Some(saved)) if saved != new => bail!(
                "--model {}: the checkpoint's {what} has other sizes; drop --model to keep them",
                format!("{given:?}").to_lowercase()
            ),
            (_, Some(saved)) => Ok(saved),
            (_, None) => Ok(new),
        }
    }
}

/// The follower's dropout rates as `--feature-dropout` and `--dropout` set them: a new
/// follower's and an `--init` checkpoint's are replaced; a resumed run keeps its own, and
/// another rate given with `--resume` is an error.
pub fn set_dropouts(
    config: &mut model::FollowerConfig,
    feature_dropout: Option<f64>,
    dropout: Option<f64>,
    resumed: bool,
) -> Result<()> {
    for (flag, given, own) in [
        ("--feature-dropout", feature_dropout, &mut config.feature_dropout),
        ("--dropout", dropout, &mut config.dropout),
    ] {
        if let Some(p) = given {
            if resumed && p != *own {
                bail!(
                    "{flag} {p}: the resumed run's follower trains at {own}; a run keeps its rates \
                     (drop {flag}, or start a new run with --init from this one's checkpoint)"
                );
            }
            *own = p;
        }
    }
    Ok(())
}

/// The reward of RL rollouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Reward {
    /// ±3 at stop, the decrease in distance per move (the paper).
    #[default]
    Paper,
    /// ±2 at stop, ±1 per move (the released code).
    Released,
}

impl Reward {
    pub fn kind(self) -> sim::env::RewardKind {
        match self {
            Reward::Paper => sim::env::RewardKind::Paper,
            Reward::Released => sim::env::RewardKind::Quantised,
        }
    }
}

/// Every training option, each optional: from flags, from `--config FILE`, or both.
#[derive(Debug, Clone, Default, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields)]
pub struct Options {
    /// Dataset folder (default: the built-in synthetic world, generated into OUT/world).
    #[arg(long, value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
    /// Feature store (default: the folder's own).
    #[arg(long, value_name = "FILE")]
    pub features: Option<PathBuf>,
    /// Training split [default: train].
    #[arg(long)]
    pub train_split: Option<String>,
    /// il, rl or ilrl [default: ilrl].
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// Feature dropout of the follower: the rate at which a training step drops each
    /// visual value of its views and candidates, never a channel the store keeps
    /// (`--envdrop-keep`) [default: 0.3, the paper's; --init: the checkpoint's; --resume
    /// keeps the run's and refuses another].
    #[arg(long, value_name = "P")]
    pub feature_dropout: Option<f64>,
    /// Dropout inside the follower: word embeddings, encoder outputs, the decoder's
    /// attended state [default: 0.5, the paper's; --init and --resume as --feature-dropout].
    #[arg(long, value_name = "P")]
    pub dropout: Option<f64>,
    /// Word grounding of a new follower (an addition to the paper's model): the store's
    /// channel groups (comma-separated, e.g. objects,captions) whose channel names are
    /// words; each candidate's logit gets the match between the words its channels name and
    /// the instruction words the decoder attends to, through the follower's own word
    /// embeddings. Saved with the follower; --resume and --init keep the checkpoint's
    /// [default: none, the paper's follower].
    #[arg(long, value_delimiter = ',', value_name = "GROUPS")]
    pub ground: Option<Vec<String>>,
    /// A learnt linear projection of a new follower's visual channels to P values before
    /// the decoder reads them (an addition to the paper's model): the store's kept channels
    /// (geometry) pass through, the rest (objects, caption words) are projected; the
    /// decoder's sizes follow the projected width. Saved with the follower; --resume and
    /// --init keep the checkpoint's [default: none, the paper's follower].
    #[arg(long, value_name = "P")]
    pub view_projection: Option<i64>,
    /// Training iterations [default: 2000].
    #[arg(long)]
    pub iters: Option<u64>,
    /// Episodes per rollout; IL+RL runs two rollouts per iteration [default: 64].
    #[arg(long)]
    pub batch: Option<usize>,
    /// Weight λ of the IL loss in IL+RL [default: 0.2].
    #[arg(long)]
    pub lambda: Option<f64>,
    /// RMSprop learning rate [default: 1e-4; --mode bt: the --init checkpoint's].
    #[arg(long)]
    pub lr: Option<f64>,
    /// Step decay of the learning rate: iteration i trains at lr·FACTOR^⌊(i−1)/N⌋, N being
    /// --lr-decay-every (give both). With --resume, a schedule forks the run, as --seed
    /// does [default: none, a constant rate].
    #[arg(long, value_name = "FACTOR")]
    pub lr_decay: Option<f64>,
    /// Iterations between two steps of --lr-decay.
    #[arg(long, value_name = "N")]
    pub lr_decay_every: Option<u64>,
    /// Evaluate every N iterations, and after the last [default: 200].
    #[arg(long)]
    pub eval_every: Option<u64>,
    /// Evaluation splits, comma-separated [default: val_seen,val_unseen where present].
    #[arg(long, value_delimiter = ',')]
    pub eval_splits: Option<Vec<String>>,
    /// Split whose success rate picks best/ [default: val_unseen where present, else the first].
    #[arg(long)]
    pub select_split: Option<String>,
    /// cpu or cuda [default: cpu].
    #[arg(long)]
    pub device: Option<String>,
    /// Run folder: best/, last/, metrics.jsonl, curve.png [default: runs/latest].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Continue the run in --out from its last/ checkpoint.
    #[arg(long)]
    #[serde(default)]
    pub resume: bool,
    /// Overwrite an existing run in --out.
    #[arg(long)]
    #[serde(default)]
    pub force: bool,
    /// Run seed [default: 0]. With --resume, another seed than the run's continues it
    /// with that seed (the iterations after the checkpoint draw from it).
    #[arg(long)]
    pub seed: Option<u64>,
    /// libtorch threads [default: 2].
    #[arg(long)]
    pub threads: Option<i32>,
    /// Minimum count of a training word to enter the vocabulary [default: 5].
    #[arg(long)]
    pub min_count: Option<usize>,
    /// Maximum actions per episode, in training and evaluation [default: 35].
    #[arg(long)]
    pub max_steps: Option<u16>,
    /// RL reward: paper (±3, distance decrease) or released (±2, ±1) [default: paper].
    #[arg(long, value_enum)]
    pub reward: Option<Reward>,
    /// Sizes of a new follower: paper, small (32-d words, 2×32 encoder, 64-d decoder:
    /// tests and quick trials) or large (2×512 encoder, 1,024-d decoder: not the paper's).
    /// --resume and --init keep the checkpoint's [default: paper].
    #[arg(long, value_enum)]
    pub model: Option<ModelSize>,
    /// --mode bt: the follower checkpoint to fine-tune (e.g. an IL+RL run's best/).
    #[arg(long, value_name = "DIR")]
    pub init: Option<PathBuf>,
    /// --mode bt: the speaker checkpoint (e.g. runs/speaker/best).
    #[arg(long, value_name = "DIR")]
    pub speaker: Option<PathBuf>,
    /// --mode bt: split of augmentation routes, or an R2R-format file (a path ending in
    /// .json); their instructions are not read [default: aug].
    #[arg(long)]
    pub aug_split: Option<String>,
    /// --mode bt: tied, untied, feat or none [default: tied].
    #[arg(long, value_enum)]
    pub envdrop: Option<EnvDrop>,
    /// --mode bt: environmental dropout rate [default: 0.4].
    #[arg(long)]
    pub envdrop_p: Option<f64>,
    /// --mode bt: λ of the IL loss on augmented episodes [default: 0.6].
    #[arg(long)]
    pub aug_lambda: Option<f64>,
    /// Rollouts in N local actor processes (the `actor` binary's loop, started by the
    /// learner) instead of in-process. With 0, rollouts run in-process unless --transport
    /// or --listen is given: then only actors started by hand [default: 0].
    #[arg(long)]
    pub actors: Option<usize>,
    /// Transport to the local actors: iox (shared memory) or grpc [default: iox].
    #[arg(long, value_enum)]
    pub transport: Option<Transport>,
    /// Accept actors over gRPC on ADDR (HOST:PORT; port 0: any) [default with --actors:
    /// 127.0.0.1:0, loopback only].
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<String>,
    /// libtorch threads of each local actor [default: --threads].
    #[arg(long)]
    pub actor_threads: Option<u32>,
    /// Seconds before a silent actor's work order goes to another actor [default: 30].
    #[arg(long, value_name = "SECONDS")]
    pub actor_timeout: Option<f64>,
    /// Write last/ every N iterations as well as after each evaluation [default: 200].
    #[arg(long)]
    pub save_every: Option<u64>,
    /// Also keep each evaluated checkpoint as ckpt/<iteration>/ in --out, to fork the run
    /// from any evaluation later (--init, or --resume from a copy) [default: off].
    #[arg(long)]
    #[serde(default)]
    pub keep_evaluated: bool,
    /// Wall-clock budget: after the iteration that spends it, evaluate, write the
    /// checkpoints and stop (as at --iters) [default: none].
    #[arg(long, value_name = "M")]
    pub minutes: Option<f64>,
    /// Asynchronous actors: they act on the newest snapshot they hold, up to K iterations
    /// ahead of the learner; older records are dropped; the RL loss uses V-trace. 0 is the
    /// synchronous loss exactly [default: synchronous].
    #[arg(long, value_name = "K")]
    pub max_lag: Option<u64>,
    /// Name of the iceoryx2 services actors join as iox://NAME; give one to let actors
    /// started by hand find a restarted learner [default: one per learner process].
    #[arg(long, value_name = "NAME")]
    pub iox_name: Option<String>,
    /// --mode bt with actors: the speaker service (`speaker-service`, serving the
    /// --speaker checkpoint) the actors ask for instructions [default: the learner starts
    /// one on loopback].
    #[arg(long, value_name = "URL")]
    pub speaker_endpoint: Option<String>,
    /// Serve Prometheus metrics at http://ADDR/metrics (HOST:PORT).
    #[arg(long, value_name = "ADDR")]
    pub metrics_addr: Option<String>,
    /// TLS for actors over gRPC: the PEM certificate chain the learner presents (with
    /// --tls-key).
    #[arg(long, value_name = "PEM")]
    pub tls_cert: Option<PathBuf>,
    /// TLS: the PEM private key of --tls-cert.
    #[arg(long, value_name = "PEM")]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS: actors must present a certificate signed by this PEM CA.
    #[arg(long, value_name = "PEM")]
    pub tls_client_ca: Option<PathBuf>,
    /// Actors must send `authorization: Bearer TOKEN`, TOKEN being this file's content
    /// (the learner's local actors are given the file).
    #[arg(long, value_name = "FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// Listen beyond loopback (--listen 0.0.0.0:PORT) without TLS and a token.
    #[arg(long)]
    #[serde(default)]
    pub insecure: bool,
    /// Continue the run in --out when it has a last/ checkpoint, else start it afresh
    /// (what a platform that restarts the learner runs).
    #[arg(long, conflicts_with_all = ["resume", "force"])]
    #[serde(default)]
    pub resume_or_start: bool,
}

/// `--transport`: how records and snapshots travel between actors and the learner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// iceoryx2 shared memory, actors on the learner's host.
    Iox,
    /// gRPC (`vln.v1.Rollout`), on one host or many.
    Grpc,
}

/// Where rollouts run: in the learner's process, or in actor processes.
#[derive(Debug, Clone, PartialEq)]
pub struct Distributed {
    /// Local actor processes the learner starts.
    pub actors: usize,
    pub transport: Transport,
    /// The address the learner serves actors on over gRPC (also with iox, when
    /// `--listen` is given, for actors on other hosts).
    pub listen: std::net::SocketAddr,
    /// `--listen` was given.
    pub listen_given: bool,
    pub actor_threads: u32,
    pub actor_timeout: std::time::Duration,
    /// Asynchronous actors with this lag bound (none: synchronous).
    pub max_lag: Option<u64>,
    /// The iceoryx2 services' name (default: one per learner process).
    pub iox_name: Option<String>,
    /// Back translation: the speaker service actors ask (none: the learner starts one).
    pub speaker_endpoint: Option<String>,
    /// Who may reach the Rollout service over gRPC: TLS, mutual TLS, the token.
    pub security: serving::security::ServerSecurityArgs,
}

impl Options {
    /// Reads a TOML options file.
    pub fn from_file(path: &Path) -> Result<Options> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{}: invalid learner config", path.display()))
    }

    /// `self` where set, else `base`.
    pub fn over(self, base: Options) -> Options {
        Options {
            data_dir: self.data_dir.or(base.data_dir),
            features: self.features.or(base.features),
            train_split: self.train_split.or(base.train_split),
            mode: self.mode.or(base.mode),
            ground: self.ground.or(base.ground),
            view_projection: self.view_projection.or(base.view_projection),
            iters: self.iters.or(base.iters),
            feature_dropout: self.feature_dropout.or(base.feature_dropout),
            dropout: self.dropout.or(base.dropout),
            batch: self.batch.or(base.batch),
            lambda: self.lambda.or(base.lambda),
            lr: self.lr.or(base.lr),
            lr_decay: self.lr_decay.or(base.lr_decay),
            lr_decay_every: self.lr_decay_every.or(base.lr_decay_every),
            eval_every: self.eval_every.or(base.eval_every),
            eval_splits: self.eval_splits.or(base.eval_splits),
            select_split: self.select_split.or(base.select_split),
            device: self.device.or(base.device),
            out: self.out.or(base.out),
            resume: self.resume || base.resume,
            force: self.force || base.force,
            seed: self.seed.or(base.seed),
            threads: self.threads.or(base.threads),
            min_count: self.min_count.or(base.min_count),
            max_steps: self.max_steps.or(base.max_steps),
            reward: self.reward.or(base.reward),
            model: self.model.or(base.model),
            init: self.init.or(base.init),
            speaker: self.speaker.or(base.speaker),
            aug_split: self.aug_split.or(base.aug_split),
            envdrop: self.envdrop.or(base.envdrop),
            envdrop_p: self.envdrop_p.or(base.envdrop_p),
            aug_lambda: self.aug_lambda.or(base.aug_lambda),
            actors: self.actors.or(base.actors),
            transport: self.transport.or(base.transport),
            listen: self.listen.or(base.listen),
            actor_threads: self.actor_threads.or(base.actor_threads),
            actor_timeout: self.actor_timeout.or(base.actor_timeout),
            save_every: self.save_every.or(base.save_every),
            keep_evaluated: self.keep_evaluated || base.keep_evaluated,
            minutes: self.minutes.or(base.minutes),
            metrics_addr: self.metrics_addr.or(base.metrics_addr),
            max_lag: self.max_lag.or(base.max_lag),
            iox_name: self.iox_name.or(base.iox_name),
            speaker_endpoint: self.speaker_endpoint.or(base.speaker_endpoint),
            tls_cert: self.tls_cert.or(base.tls_cert),
            tls_key: self.tls_key.or(base.tls_key),
            tls_client_ca: self.tls_client_ca.or(base.tls_client_ca),
            auth_token_file: self.auth_token_file.or(base.auth_token_file),
            insecure: self.insecure || base.insecure,
            resume_or_start: self.resume_or_start || base.resume_or_start,
        }
    }

    pub fn resolve(mut self) -> Result<Settings> {
        if self.resume_or_start {
            if self.resume || self.force {
                bail!("--resume-or-start decides between --resume and --force itself: give neither");
            }
            let out = self.out.clone().unwrap_or_else(|| PathBuf::from("runs/latest"));
            // Nothing to take back (a first start, or killed before its first save): start
            // afresh over whatever the folder holds.
            self.resume = out.join("last").join("manifest.json").is_file();
            self.force = !self.resume;
            if self.resume {
                tracing::info!("--resume-or-start: continuing the run in {}", out.display());
            }
        }
        let explicit = self.clone();
        let device =
            model::parse_device(self.device.as_deref().unwrap_or("cpu")).map_err(anyhow::Error::msg)?;
        let mut settings = Settings {
            data_dir: self.data_dir,
            features: self.features,
            train_split: self.train_split.unwrap_or_else(|| "train".into()),
            mode: self.mode.unwrap_or(Mode::Ilrl),
            iters: self.iters.unwrap_or(2000),
            batch: self.batch.unwrap_or(64),
            lambda: self.lambda.unwrap_or(0.2),
            lr: self.lr.unwrap_or(1e-4),
            lr_decay: LrDecay::from_flags(self.lr_decay, self.lr_decay_every)?,
            eval_every: self.eval_every.unwrap_or(200),
            eval_splits: self.eval_splits.unwrap_or_default(),
            select_split: self.select_split,
            device,
            out: self.out.unwrap_or_else(|| PathBuf::from("runs/latest")),
            resume: self.resume,
            force: self.force,
            seed: self.seed.unwrap_or(0),
            threads: self.threads.unwrap_or(2),
            min_count: self.min_count.unwrap_or(5),
            max_steps: self.max_steps.unwrap_or(35),
            reward: self.reward.unwrap_or_default(),
            back_translation: None,
            distributed: None,
            save_every: self.save_every.unwrap_or(200),
            keep_evaluated: self.keep_evaluated,
            minutes: self.minutes,
            metrics_addr: match &self.metrics_addr {
                Some(a) => Some(
                    a.parse()
                        .with_context(|| format!("--metrics-addr {a}: expected HOST:PORT"))?,
                ),
                None => None,
            },
            explicit: explicit.clone(),
        };
        if settings.save_every == 0 {
            bail!("--save-every must be at least 1");
        }
        if settings.minutes.is_some_and(|m| !(m > 0.0 && m.is_finite())) {
            bail!("--minutes must be a positive number of minutes");
        }
        settings.distributed = explicit.distributed(settings.threads)?;
        settings.back_translation = explicit.back_translation(settings.mode, settings.resume)?;
        if settings.max_steps == 0 {
            bail!("--max-steps must be at least 1");
        }
        if settings.batch == 0 || settings.iters == 0 || settings.eval_every == 0 {
            bail!("--batch, --iters and --eval-every must be at least 1");
        }
        if settings.threads < 1 {
            bail!("--threads must be at least 1");
        }
        if settings.lr.is_nan() || settings.lr <= 0.0 || settings.lambda.is_nan() || settings.lambda < 0.0 {
            bail!("--lr must be positive and --lambda non-negative");
        }
        if settings.resume && settings.force {
            bail!("--resume and --force contradict each other");
        }
        for (flag, p) in [
            ("--feature-dropout", explicit.feature_dropout),
            ("--dropout", explicit.dropout),
        ] {
            if p.is_some_and(|p| !(0.0..1.0).contains(&p)) {
                bail!("{flag} must be in [0, 1)");
            }
        }
        Ok(settings)
    }

    /// The distributed rollouts the flags ask for (`--actors`, `--listen`, `--transport`),
    /// or none; their flags without those are an error naming the flag.
    fn distributed(&self, threads: i32) -> Result<Option<Distributed>> {
        let actors = self.actors.unwrap_or(0);
        if actors > 0 || self.listen.is_some() || self.transport.is_some() {
            let listen = self.listen.clone().unwrap_or_else(|| "127.0.0.1:0".into());
            let listen: std::net::SocketAddr = listen
                .parse()
                .with_context(|| format!("--listen {listen}: expected HOST:PORT (an IP address)"))?;
            let timeout = self.actor_timeout.unwrap_or(30.0);
            if !(timeout.is_finite() && timeout > 0.0) {
                bail!("--actor-timeout must be a positive number of seconds");
            }
            let actor_threads = self.actor_threads.unwrap_or(threads.max(1) as u32);
            if actor_threads == 0 {
                bail!("--actor-threads must be at least 1");
            }
            let security = serving::security::ServerSecurityArgs {
                tls_cert: self.tls_cert.clone(),
                tls_key: self.tls_key.clone(),
                tls_client_ca: self.tls_client_ca.clone(),
                auth_token_file: self.auth_token_file.clone(),
                insecure: self.insecure,
            };
            // Read the files now: a bad certificate or an empty token is a start-up error.
            serving::security::ServerSecurity::load(&security, listen, "learner")?;
            if security.tls_cert.is_some() && actors > 0 && self.transport == Some(Transport::Grpc) {
                bail!(
                    "--actors N over --transport grpc with --tls-cert: local actors use iceoryx2 \
                     (--transport iox) or plain loopback; start TLS actors with the actor binary"
                );
            }
            return Ok(Some(Distributed {
                security,
                actors,
                transport: self.transport.unwrap_or(Transport::Iox),
                listen,
                listen_given: self.listen.is_some(),
                actor_threads,
                actor_timeout: std::time::Duration::from_secs_f64(timeout),
                max_lag: self.max_lag,
                iox_name: self.iox_name.clone(),
                speaker_endpoint: self.speaker_endpoint.clone(),
            }));
        }
        if let Some(flag) = [
            ("--iox-name", self.iox_name.is_some()),
            ("--actor-threads", self.actor_threads.is_some()),
            ("--actor-timeout", self.actor_timeout.is_some()),
            ("--max-lag", self.max_lag.is_some()),
            ("--speaker-endpoint", self.speaker_endpoint.is_some()),
            ("--tls-cert", self.tls_cert.is_some()),
            ("--tls-key", self.tls_key.is_some()),
            ("--tls-client-ca", self.tls_client_ca.is_some()),
            ("--auth-token-file", self.auth_token_file.is_some()),
            ("--insecure", self.insecure),
        ]
        .iter()
        .find(|(_, given)| *given)
        .map(|(f, _)| f)
        {
            bail!("{flag} applies with --actors N or --listen ADDR only");
        }
        Ok(None)
    }

    /// Back translation's settings in `--mode bt` (a fresh run), or none; its flags in
    /// another mode are an error naming the flag.
    fn back_translation(&self, mode: Mode, resume: bool) -> Result<Option<BackTranslationRecord>> {
        let bt_flags = [
            ("--init", self.init.is_some()),
            ("--speaker", self.speaker.is_some()),
            ("--aug-split", self.aug_split.is_some()),
            ("--envdrop", self.envdrop.is_some()),
            ("--envdrop-p", self.envdrop_p.is_some()),
            ("--aug-lambda", self.aug_lambda.is_some()),
        ];
        if mode == Mode::Bt && !resume {
            let (Some(init), Some(speaker)) = (self.init.clone(), self.speaker.clone()) else {
                bail!("--mode bt needs --init FOLLOWER_DIR and --speaker SPEAKER_DIR");
            };
            let envdrop_p = self.envdrop_p.unwrap_or(0.4);
            if !(0.0..1.0).contains(&envdrop_p) {
                bail!("--envdrop-p {envdrop_p}: must be in [0, 1)");
            }
            let aug_lambda = self.aug_lambda.unwrap_or(0.6);
            if aug_lambda.is_nan() || aug_lambda < 0.0 {
                bail!("--aug-lambda must be non-negative");
            }
            return Ok(Some(BackTranslationRecord {
                init,
                speaker,
                aug_split: self.aug_split.clone().unwrap_or_else(|| "aug".into()),
                envdrop: self.envdrop.unwrap_or(EnvDrop::Tied),
                envdrop_p,
                aug_lambda,
            }));
        }
        if mode != Mode::Bt
            && !resume
            && let Some((flag, _)) = bt_flags.iter().find(|(_, given)| *given)
        {
            bail!("{flag} applies to --mode bt only");
        }
        Ok(None)
    }
}

/// Validated training settings.
#[derive(Debug, Clone)]
pub struct Settings {
    pub data_dir: Option<PathBuf>,
    pub features: Option<PathBuf>,
    pub train_split: String,
    pub mode: Mode,
    pub iters: u64,
    pub batch: usize,
    pub lambda: f64,
    pub lr: f64,
    /// `--lr-decay` / `--lr-decay-every` (none: a constant rate).
    pub lr_decay: Option<LrDecay>,
    pub eval_every: u64,
    pub eval_splits: Vec<String>,
    pub select_split: Option<String>,
    pub device: tch::Device,
    pub out: PathBuf,
    pub resume: bool,
    pub force: bool,
    pub seed: u64,
    pub threads: i32,
    pub min_count: usize,
    pub max_steps: u16,
    pub reward: Reward,
    /// --mode bt's settings (none for other modes, and when resuming: then the run's).
    pub back_translation: Option<BackTranslationRecord>,
    /// Actor processes (none: rollouts in-process).
    pub distributed: Option<Distributed>,
    /// Iterations between last/ checkpoints.
    pub save_every: u64,
    /// `--keep-evaluated`: each evaluated checkpoint kept as ckpt/<iteration>/.
    pub keep_evaluated: bool,
    /// Wall-clock budget of this invocation, minutes.
    pub minutes: Option<f64>,
    /// Where Prometheus metrics are served.
    pub metrics_addr: Option<std::net::SocketAddr>,
    /// The options as given, before defaults: what `--resume` checks against the run.
    pub explicit: Options,
}

/// What a checkpoint records of the run, so `--resume` continues the same one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub data_dir: PathBuf,
    pub features: PathBuf,
    pub train_split: String,
    pub mode: Mode,
    pub batch: usize,
    pub lambda: f64,
    pub lr: f64,
    /// Absent in runs without a schedule (and in checkpoints older than the flag).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr_decay: Option<LrDecay>,
    pub eval_every: u64,
    pub eval_splits: Vec<String>,
    pub select_split: Option<String>,
    pub seed: u64,
    pub min_count: usize,
    pub max_steps: u16,
    #[serde(default)]
    pub reward: Reward,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub back_translation: Option<BackTranslationRecord>,
}

/// A step schedule of the learning rate: ×`factor` every `every` iterations.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LrDecay {
    pub factor: f64,
    pub every: u64,
    /// Iterations of the schedule already trained before this run's first: a back
    /// translation run started with `--init` continues its follower's schedule where the
    /// checkpoint left it (0, and absent, for a schedule that starts with the run).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub after: u64,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

impl LrDecay {
    /// The schedule `--lr-decay FACTOR --lr-decay-every N` ask for: both or neither.
    pub fn from_flags(factor: Option<f64>, every: Option<u64>) -> Result<Option<LrDecay>> {
        match (factor, every) {
            (None, None) => Ok(None),
            (Some(factor), Some(every)) => {
                if !(factor > 0.0 && factor <= 1.0) {
                    bail!("--lr-decay must be in (0, 1], got {factor}");
                }
                if every == 0 {
                    bail!("--lr-decay-every must be at least 1");
                }
                Ok(Some(LrDecay {
                    factor,
                    every,
                    after: 0,
                }))
            }
            (Some(_), None) => bail!("--lr-decay needs --lr-decay-every"),
            (None, Some(_)) => bail!("--lr-decay-every needs --lr-decay"),
        }
    }
}

impl RunRecord {
    /// The learning rate of iteration `iter` (1-based): `lr·factor^⌊(iter+after−1)/every⌋`,
    /// so a schedule's first `every` iterations train at `lr` exactly.
    pub fn lr_at(&self, iter: u64) -> f64 {
        match self.lr_decay {
            None => self.lr,
            Some(d) => {
                let steps = (iter.max(1) - 1).saturating_add(d.after) / d.every;
                self.lr * d.factor.powi(steps.min(i32::MAX as u64) as i32)
            }
        }
    }

    /// Back translation without `--lr` trains at the rate of the run that wrote its `--init`
    /// checkpoint (`trained`, at `iteration`): that run's schedule continued from the
    /// checkpoint (a constant rate stays constant), or, with a schedule of its own
    /// (`own_schedule`: `--lr-decay` given), that schedule from the checkpoint's last rate.
    pub fn inherit_rate(&mut self, trained: &RunRecord, iteration: u64, own_schedule: bool) {
        if own_schedule {
            self.lr = trained.lr_at(iteration);
        } else {
            self.lr = trained.lr;
            self.lr_decay = trained.lr_decay.map(|d| LrDecay {
                after: d.after + iteration,
                ..d
            });
        }
    }

    /// Every flag given with `--resume` must agree with the run being continued: the
    /// first that does not is named. `--seed` is an exception: a run may be continued
    /// with another seed (a fork of it, e.g. a second seed of a continuation from one
    /// checkpoint), which draws the iterations after the checkpoint from the new seed.
    /// The learning-rate schedule (`--lr-decay`, `--lr-decay-every`) is the other: the
    /// iterations after the checkpoint train at the new schedule's rates.
    pub fn check_resume(&self, given: &Options) -> Result<()> {
        fn differs<T: PartialEq + std::fmt::Debug>(flag: &str, given: &Option<T>, saved: &T) -> Result<()> {
            match given {
                Some(g) if g != saved => {
                    bail!(
                        "--resume: {flag} {g:?} contradicts the saved run's {saved:?} (drop the flag, or start a new run with --force)"
                    )
                }
                _ => Ok(()),
            }
        }
        let same_path = |given: &Option<PathBuf>, saved: &Path| -> Option<PathBuf> {
            given.as_ref().map(|g| {
                let canon = |p: &Path| p.canonicalize().unwrap_or_else(|_| p.to_owned());
                if canon(g) == canon(saved) {
                    saved.to_owned()
                } else {
                    g.clone()
                }
            })
        };
        differs(
            "--data-dir",
            &same_path(&given.data_dir, &self.data_dir),
            &self.data_dir,
        )?;
        differs(
            "--features",
            &same_path(&given.features, &self.features),
            &self.features,
        )?;
        differs("--train-split", &given.train_split, &self.train_split)?;
        differs("--mode", &given.mode, &self.mode)?;
        differs("--batch", &given.batch, &self.batch)?;
        differs("--lambda", &given.lambda, &self.lambda)?;
        differs("--lr", &given.lr, &self.lr)?;
        differs("--eval-every", &given.eval_every, &self.eval_every)?;
        differs("--eval-splits", &given.eval_splits, &self.eval_splits)?;
        differs(
            "--select-split",
            &given.select_split.clone().map(Some),
            &self.select_split,
        )?;
        differs("--min-count", &given.min_count, &self.min_count)?;
        differs("--max-steps", &given.max_steps, &self.max_steps)?;
        differs("--reward", &given.reward, &self.reward)?;
        if let Some(bt) = &self.back_translation {
            differs("--init", &same_path(&given.init, &bt.init), &bt.init)?;
            differs("--speaker", &same_path(&given.speaker, &bt.speaker), &bt.speaker)?;
            differs("--aug-split", &given.aug_split, &bt.aug_split)?;
            differs("--envdrop", &given.envdrop, &bt.envdrop)?;
            differs("--envdrop-p", &given.envdrop_p, &bt.envdrop_p)?;
            differs("--aug-lambda", &given.aug_lambda, &bt.aug_lambda)?;
        }
        Ok(())
    }

    /// The environment of the run's rollouts and evaluations.
    pub fn env_config(&self) -> sim::env::EnvConfig {
        sim::env::EnvConfig {
            max_steps: self.max_steps,
            reward: self.reward.kind(),
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `--model large` is the paper's follower with a 2×512 encoder and a 1,024-d decoder
    /// (its word, action, orientation sizes and rates), and a checkpoint of another size
    /// is not continued as it.
    #[test]
    fn the_large_model_doubles_the_papers_lstms_and_nothing_else() {
        let (paper, large) = (
            ModelSize::Paper.follower(300, 80),
            ModelSize::Large.follower(300, 80),
        );
        assert_eq!((large.encoder_hidden, large.hidden), (512, 1024));
        assert_eq!(
            model::FollowerConfig {
                encoder_hidden: 256,
                hidden: 512,
                ..large.clone()
            },
            paper
        );
        let speaker = ModelSize::Large.speaker(300, 80);
        assert_eq!(
            (speaker.hidden, speaker.word_embedding),
            (1024, ModelSize::Paper.speaker(300, 80).word_embedding)
        );
        let e = ModelSize::sizes(
            Some(ModelSize::Large),
            Some(paper.clone()),
            large.clone(),
            "follower",
        )
        .expect_err("other sizes");
        assert!(
            e.to_string()
                .contains("--model large: the checkpoint's follower has other sizes"),
            "{e}"
        );
        assert_eq!(
            ModelSize::sizes(
                Some(ModelSize::Large),
                Some(large.clone()),
                large.clone(),
                "follower"
            )
            .unwrap(),
            large
        );
        assert_eq!(
            ModelSize::sizes(None, Some(paper.clone()), large, "follower").unwrap(),
            paper
        );
    }

    #[test]
    fn a_time_budget_must_be_a_positive_number_of_minutes() {
        let with = |m: f64| {
            Options {
                minutes: Some(m),
                ..Default::default()
            }
            .resolve()
        };
        assert_eq!(with(1.5).unwrap().minutes, Some(1.5));
        for bad in [0.0, -2.0, f64::NAN, f64::INFINITY] {
            let e = with(bad).expect_err("refused").to_string();
            assert!(e.contains("--minutes"), "{bad}: {e}");
        }
        assert_eq!(Options::default().resolve().unwrap().minutes, None);
    }

    /// `--resume-or-start`: a folder without `last/manifest.json` (none, or a run killed
    /// before its first save) starts afresh over what is there; one with it resumes.
    #[test]
    fn resume_or_start_resumes_only_a_run_with_a_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let with = |extra: Options| {
            Options {
                out: Some(out.clone()),
                resume_or_start: true,
                ..extra
            }
            .resolve()
        };
        let fresh = with(Options::default()).unwrap();
        assert!(
            !fresh.resume && fresh.force,
            "nothing to resume: start (over a partial folder)"
        );
        std::fs::create_dir_all(out.join("last")).unwrap();
        std::fs::write(out.join("metrics.jsonl"), "").unwrap();
        assert!(
            !with(Options::default()).unwrap().resume,
            "last/ without its manifest is not a checkpoint"
        );
        std::fs::write(out.join("last/manifest.json"), "{}").unwrap();
        let resumed = with(Options::default()).unwrap();
        assert!(resumed.resume && !resumed.force, "a checkpoint: resume it");
        let e = with(Options {
            resume: true,
            ..Default::default()
        })
        .unwrap_err()
        .to_string();
        assert!(e.contains("--resume-or-start"), "{e}");
    }

    fn record() -> RunRecord {
        RunRecord {
            data_dir: PathBuf::from("world"),
            features: PathBuf::from("world/features/default.r2rf"),
            train_split: "train".into(),
            mode: Mode::Ilrl,
            batch: 64,
            lambda: 0.2,
            lr: 1e-4,
            lr_decay: None,
            eval_every: 200,
            eval_splits: vec!["val_seen".into()],
            select_split: Some("val_seen".into()),
            seed: 0,
            min_count: 5,
            max_steps: 35,
            reward: Reward::Paper,
            back_translation: None,
        }
    }

    /// `--lr-decay 0.5 --lr-decay-every 3` at lr 8e-4: iterations 1–3 at 8e-4 exactly,
    /// 4–6 at 4e-4, 7–9 at 2e-4, 10 at 1e-4; no schedule is the constant rate.
    #[test]
    fn the_step_schedule_halves_the_rate_every_n_iterations() {
        let constant = RunRecord { lr: 8e-4, ..record() };
        assert!((1..=10_000).all(|i| constant.lr_at(i) == 8e-4));
        let decayed = RunRecord {
            lr_decay: Some(LrDecay {
                factor: 0.5,
                every: 3,
                after: 0,
            }),
            ..constant
        };
        let rates: Vec<f64> = (1..=10).map(|i| decayed.lr_at(i)).collect();
        assert_eq!(
            rates,
            [8e-4, 8e-4, 8e-4, 4e-4, 4e-4, 4e-4, 2e-4, 2e-4, 2e-4, 1e-4]
        );
        // Far along, the rate shrinks towards 0 and never turns negative or NaN.
        assert!(decayed.lr_at(u64::MAX) >= 0.0);
        // A schedule continued after 4 of its iterations: this run's iteration i is the
        // schedule's i + 4 (5–6 at 4e-4, then 2e-4 ...).
        let continued = RunRecord {
            lr_decay: decayed.lr_decay.map(|d| LrDecay { after: 4, ..d }),
            ..decayed.clone()
        };
        let rates: Vec<f64> = (1..=6).map(|i| continued.lr_at(i)).collect();
        assert_eq!(rates, [4e-4, 4e-4, 2e-4, 2e-4, 2e-4, 1e-4]);
        assert!(continued.lr_at(u64::MAX) >= 0.0);
    }

    /// A scheduled follower (3e-4, ×0.5 every 1,000) checkpointed at 2,400 trains at
    /// 7.5e-5: back translation from it continues at 7.5e-5 for 600 iterations and halves at
    /// its 601st (the follower's 3,001st); with a schedule of its own it starts at 7.5e-5
    /// and steps on its own count; from a constant run it stays at that run's rate.
    #[test]
    fn back_translation_continues_its_followers_rate() {
        let schedule = |after| {
            Some(LrDecay {
                factor: 0.5,
                every: 1000,
                after,
            })
        };
        let trained = RunRecord {
            lr: 3e-4,
            lr_decay: schedule(0),
            ..record()
        };
        let mut bt = record();
        bt.inherit_rate(&trained, 2400, false);
        assert_eq!(bt.lr_decay, schedule(2400));
        assert_eq!(
            [1, 600, 601, 1600, 1601].map(|i| bt.lr_at(i)),
            [7.5e-5, 7.5e-5, 3.75e-5, 3.75e-5, 1.875e-5]
        );
        // A second back-translation run from a checkpoint of the first, at its iteration 100.
        let mut again = record();
        again.inherit_rate(&bt, 100, false);
        assert_eq!(again.lr_decay, schedule(2500));
        assert_eq!(again.lr_at(500), 7.5e-5);
        assert_eq!(again.lr_at(501), 3.75e-5);
        let mut own = RunRecord {
            lr_decay: Some(LrDecay {
                factor: 0.5,
                every: 10,
                after: 0,
            }),
            ..record()
        };
        own.inherit_rate(&trained, 2400, true);
        assert_eq!([1, 10, 11].map(|i| own.lr_at(i)), [7.5e-5, 7.5e-5, 3.75e-5]);
        let mut constant = record();
        constant.inherit_rate(&RunRecord { lr: 2e-4, ..record() }, 2400, false);
        assert_eq!((constant.lr, constant.lr_decay), (2e-4, None));
    }

    #[test]
    fn a_schedule_needs_both_flags_and_sane_values() {
        let with = |f: Option<f64>, n: Option<u64>| {
            Options {
                lr_decay: f,
                lr_decay_every: n,
                ..Default::default()
            }
            .resolve()
        };
        assert_eq!(with(None, None).unwrap().lr_decay, None);
        assert_eq!(
            with(Some(0.3), Some(2000)).unwrap().lr_decay,
            Some(LrDecay {
                factor: 0.3,
                every: 2000,
                after: 0
            })
        );
        for (f, n, flag) in [
            (Some(0.5), None, "--lr-decay-every"),
            (None, Some(10), "--lr-decay"),
            (Some(0.0), Some(10), "--lr-decay"),
            (Some(1.5), Some(10), "--lr-decay"),
            (Some(f64::NAN), Some(10), "--lr-decay"),
            (Some(0.5), Some(0), "--lr-decay-every"),
        ] {
            let e = with(f, n).expect_err("refused").to_string();
            assert!(e.contains(flag), "{f:?} {n:?}: {e}");
        }
    }

    /// A checkpoint written before the schedule existed (no `lr_decay` key) reads as a
    /// constant rate, and a run without a schedule writes no key.
    #[test]
    fn run_records_without_a_schedule_keep_their_old_form() {
        let json = serde_json::to_value(record()).unwrap();
        assert!(json.get("lr_decay").is_none(), "{json}");
        let back: RunRecord = serde_json::from_value(json).unwrap();
        assert_eq!(back, record());
        // A schedule that starts with its run writes no `after` (the form before it existed).
        let scheduled = RunRecord {
            lr_decay: Some(LrDecay {
                factor: 0.5,
                every: 1000,
                after: 0,
            }),
            ..record()
        };
        let json = serde_json::to_value(&scheduled).unwrap();
        assert_eq!(
            json["lr_decay"],
            serde_json::json!({"factor": 0.5, "every": 1000})
        );
        assert_eq!(serde_json::from_value::<RunRecord>(json).unwrap(), scheduled);
    }

    #[test]
    fn resume_refuses_a_contradicting_flag_by_name() {
        let record = record();
        assert!(record.check_resume(&Options::default()).is_ok());
        let same = Options {
            lr: Some(1e-4),
            batch: Some(64),
            ..Default::default()
        };
        assert!(record.check_resume(&same).is_ok());
        for (options, flag) in [
            (
                Options {
                    lr: Some(1e-3),
                    ..Default::default()
                },
                "--lr",
            ),
            (
                Options {
                    batch: Some(32),
                    ..Default::default()
                },
                "--batch",
            ),
            (
                Options {
                    lambda: Some(0.5),
                    ..Default::default()
                },
                "--lambda",
            ),
            (
                Options {
                    mode: Some(Mode::Il),
                    ..Default::default()
                },
                "--mode",
            ),
            (
                Options {
                    data_dir: Some("other".into()),
                    ..Default::default()
                },
                "--data-dir",
            ),
            (
                Options {
                    reward: Some(Reward::Released),
                    ..Default::default()
                },
                "--reward",
            ),
        ] {
            let e = record.check_resume(&options).unwrap_err().to_string();
            assert!(e.contains(flag), "{e}");
        }
    }

    #[test]
    fn dropout_flags_set_a_new_or_initialised_follower_and_bind_a_resumed_one() {
        let paper = model::FollowerConfig::paper(10, 58);
        assert_eq!((paper.feature_dropout, paper.dropout), (0.3, 0.5));
        let mut new = paper.clone();
        set_dropouts(&mut new, Some(0.0), None, false).unwrap();
        assert_eq!((new.feature_dropout, new.dropout), (0.0, 0.5));
        set_dropouts(&mut new, None, Some(0.25), false).unwrap();
        assert_eq!((new.feature_dropout, new.dropout), (0.0, 0.25));
        // A resumed run: its own rates again change nothing; another one is refused by name.
        let mut resumed = new.clone();
        set_dropouts(&mut resumed, Some(0.0), Some(0.25), true).unwrap();
        assert_eq!(resumed, new);
        let e = set_dropouts(&mut resumed, Some(0.3), None, true)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--feature-dropout 0.3") && e.contains("trains at 0"),
            "{e}"
        );
        let e = set_dropouts(&mut resumed, None, Some(0.5), true)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("--dropout 0.5"), "{e}");
        assert_eq!(resumed, new);
        for p in [-0.1, 1.0, f64::NAN] {
            let e = Options {
                feature_dropout: Some(p),
                ..Default::default()
            }
            .resolve()
            .unwrap_err()
            .to_string();
            assert_eq!(e, "--feature-dropout must be in [0, 1)");
        }
        let e = Options {
            dropout: Some(1.5),
            ..Default::default()
        }
        .resolve()
        .unwrap_err()
        .to_string();
        assert_eq!(e, "--dropout must be in [0, 1)");
    }
}
