//! Rollouts in actor processes: the learner's [`Intake`] served over gRPC, the local
//! actor processes it starts (and stops), and one iteration's work orders sent out and
//! their records checked and collected. A record must answer its order exactly (slot,
//! feedback, seeds, policy version, episodes); anything else is dropped, counted, logged
//! with the actor and the field, and its order goes out again, so the run goes on and
//! computes what it would have computed in-process.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::Arc;
use std::time::{Duration, Instant};

use actor::{RolloutSeeds, Trajectory};
use anyhow::{Context, Result, bail};
use tch::Tensor;
use transport::{Arrival, Intake, RunInfo, Snapshot, WorkOrder};

use crate::settings::{Distributed, Transport};

/// Local actor processes, killed when dropped (those that have not exited by then).
#[derive(Debug, Default)]
pub struct Children(Vec<Child>);

impl Children {
    pub fn push(&mut self, child: Child) {
        self.0.push(child);
    }
}

/// The program of a sibling binary: `$var` if set, else `name` beside this program.
fn sibling_program(var: &str, name: &str) -> Result<PathBuf> {
    if let Some(p) = std::env::var_os(var) {
        return Ok(PathBuf::from(p));
    }
    let exe = std::env::current_exe().context("locating the learner binary")?;
    let sibling = exe.with_file_name(name);
    if sibling.is_file() {
        return Ok(sibling);
    }
    bail!(
        "no {name} program: set {var} or build `{name}` beside {}",
        exe.display()
    )
}

/// Starts a `speaker-service` for the actors of a back-translation run, on a free
/// loopback port, in its own process group (a Ctrl-C reaches the learner, which finishes
/// its iteration with the service still there); it stops when the learner is gone.
/// Returns the process, guarded, and its `http://ADDR`.
pub fn start_speaker(
    checkpoint: &Path,
    data_dir: &Path,
    features: &Path,
    threads: usize,
    max_batch: usize,
) -> Result<(Children, String)> {
    use std::io::BufRead;
    let program = sibling_program("ENVDROP_SPEAKER_SERVICE", "speaker-service")?;
    let mut cmd = Command::new(&program);
    cmd.arg("--checkpoint")
        .arg(checkpoint)
        .arg("--data-dir")
        .arg(data_dir)
        .arg("--features")
        .arg(features)
        .args(["--listen", "127.0.0.1:0", "--exit-with-parent"])
        .arg("--threads")
        .arg(threads.to_string())
        .arg("--max-batch")
        .arg(max_batch.to_string())
        .stdout(std::process::Stdio::piped());
    std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
    let mut child = cmd
        .spawn()
        .with_context(|| format!("starting {}", program.display()))?;
    let stdout = child.stdout.take().expect("piped");
    let mut guard = Children::default();
    guard.push(child);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) => {
                if let Some(addr) = line.strip_prefix("listening on ") {
                    let url = format!("http://{}", addr.trim());
                    tracing::info!("started the speaker service on {url}");
                    return Ok((guard, url));
                }
            }
            Err(_) => bail!(
                "{} did not start (see its log above) within 120 s",
                program.display()
            ),
        }
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
        }
        for c in &mut self.0 {
            let _ = c.wait();
        }
    }
}

impl Drop for Remote {
    /// Tells the actors the run is over and gives the local ones a moment to exit.
    fn drop(&mut self) {
        self.intake.close();
        let deadline = Instant::now() + Duration::from_secs(3);
        while self.children_alive() > 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// What the transport cost so far (for logs and benchmarks).
#[derive(Debug, Clone, Copy, Default)]
pub struct RemoteStats {
    /// Building snapshots, seconds.
    pub snapshot_seconds: f64,
    pub snapshot_bytes: usize,
    /// Waiting for records, seconds.
    pub wait_seconds: f64,
    /// Records dropped as not answering their order or not fitting the world.
    pub rejected: u64,
    pub applied: u64,
    /// Sum and largest policy lag of applied records.
    pub lag_sum: u64,
    pub lag_max: u64,
}

/// What [`Remote::export`] last reported.
#[derive(Debug, Clone, Copy, Default)]
struct Exported {
    intake: transport::IntakeStats,
    remote: RemoteStats,
    /// Refused handshakes and tokens.
    refused: (u64, u64),
}

/// Waiting for records ended because the run was asked to stop (SIGINT/SIGTERM): nothing
/// of the iteration being collected was applied.
#[derive(Debug, thiserror::Error)]
#[error("interrupted while waiting for actors")]
pub struct Interrupted;

/// The learner's end of distributed rollouts.
#[derive(Debug)]
pub struct Remote {
    /// Raised to stop the run: a wait for records ends with [`Interrupted`].
    stop: Arc<std::sync::atomic::AtomicBool>,
    pub intake: Arc<Intake>,
    /// The follower's variables (sharing storage with the trained ones), sorted by name.
    variables: Vec<(String, Tensor)>,
    /// The gRPC server (with `--transport grpc` or `--listen`).
    pub server: Option<transport::grpc::Server>,
    /// The iceoryx2 pump (with `--transport iox`).
    pub iox: Option<transport::iox::IoxServer>,
    children: Children,
    pub stats: RemoteStats,
    /// Blobs published before: the next snapshot is written into one nobody holds any more.
    spare_blobs: Vec<Arc<Vec<u8>>>,
    /// Policy lag of each record applied since the last export.
    lags: Vec<u64>,
    /// Asynchronous actors: records at most this many versions old are used.
    pub max_lag: Option<u64>,
    /// The last iteration whose orders are out.
    pub dispatched_through: u64,
    /// Records of later iterations' orders, kept until then.
    early: std::collections::HashMap<u64, Arrival>,
    exported: Exported,
    /// Back translation runs on the actors, which ask a speaker service.
    pub speaks: bool,
    /// A speaker service this learner started.
    speaker: Children,
    /// What the Rollout server refused: failed TLS handshakes, requests without the token.
    pub refused: Arc<serving::security::Rejections>,
}

/// The program that runs a local actor: `$ENVDROP_ACTOR` if set, else the `actor` binary
/// beside this one, else this program's own `actor` subcommand (the learner binary).
fn actor_program() -> Result<(PathBuf, Vec<String>)> {
    if let Some(p) = std::env::var_os("ENVDROP_ACTOR") {
        return Ok((PathBuf::from(p), Vec::new()));
    }
    let exe = std::env::current_exe().context("locating the learner binary")?;
    let is_learner = exe
        .file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.starts_with("learner"));
    if is_learner {
        return Ok((exe, vec!["actor".into()]));
    }
    let sibling = exe.with_file_name("actor");
    if sibling.is_file() {
        return Ok((sibling, Vec::new()));
    }
    bail!(
        "no actor program: set ENVDROP_ACTOR or build the `actor` binary beside {}",
        exe.display()
    )
}

impl Remote {
    /// Serves the intake on `d.listen` and starts `d.actors` local actors on `data_dir`
    /// and `features`.
    pub fn start(
        d: &Distributed,
        info: RunInfo,
        variables: Vec<(String, Tensor)>,
        data_dir: &Path,
        features: &Path,
    ) -> Result<Remote> {
        let intake = Arc::new(Intake::new(info, d.actor_timeout));
        let security = serving::security::ServerSecurity::load(&d.security, d.listen, "learner")?;
        let rejections = Arc::clone(&security.rejections);
        let server = if d.transport == Transport::Grpc || d.listen_given {
            Some(transport::grpc::serve(Arc::clone(&intake), d.listen, &security)?)
        } else {
            None
        };
        let iox = if d.transport == Transport::Iox {
            let name = d.iox_name.clone().unwrap_or_else(|| {
                format!(
                    "envdrop-{}-{:x}",
                    std::process::id(),
                    xxhash_rust::xxh3::xxh3_64(intake.info().run.as_bytes())
                )
            });
            Some(transport::iox::serve(Arc::clone(&intake), &name)?)
        } else {
            None
        };
        let url = match (&iox, &server) {
            (Some(i), _) => format!("iox://{}", i.name),
            (None, Some(s)) => format!("grpc://{}", s.addr),
            (None, None) => unreachable!("a transport is served"),
        };
        let mut children = Children::default();
        if d.actors > 0 {
            let (program, prefix) = actor_program()?;
            for k in 0..d.actors {
                let mut cmd = Command::new(&program);
                cmd.args(&prefix)
                    .arg("--learner")
                    .arg(&url)
                    .arg("--data-dir")
                    .arg(data_dir)
                    .arg("--features")
                    .arg(features)
                    .arg("--threads")
                    .arg(d.actor_threads.to_string())
                    .arg("--name")
                    .arg(format!("local-{k}"))
                    .arg("--exit-with-parent");
                if let Some(token) = &d.security.auth_token_file {
                    cmd.arg("--auth-token-file").arg(token);
                }
                // Its own process group: a Ctrl-C reaches the learner, which finishes its
                // iteration with the actors still there, then stops them.
                std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
                let child = cmd
                    .spawn()
                    .with_context(|| format!("starting actor {k}: {}", program.display()))?;
                children.0.push(child);
            }
            tracing::info!(actors = d.actors, "started local actors on {url}");
        }
        Ok(Remote {
            stop: Arc::default(),
            intake,
            variables,
            server,
            iox,
            children,
            stats: RemoteStats::default(),
            spare_blobs: Vec::new(),
            lags: Vec::new(),
            exported: Exported::default(),
            max_lag: d.max_lag,
            dispatched_through: 0,
            early: std::collections::HashMap::new(),
            speaks: false,
            speaker: Children::default(),
            refused: rejections,
        })
    }

    /// Waits for records end with [`Interrupted`] once `stop` is raised.
    pub fn stop_on(&mut self, stop: Arc<std::sync::atomic::AtomicBool>) {
        self.stop = stop;
    }

    /// Back translation on the actors, with the speaker service this learner started
    /// (stopped with the remote, after the actors).
    pub fn speak_through(&mut self, speaker: Children) {
        self.speaks = true;
        self.speaker = speaker;
    }

    /// Local actor processes still running.
    pub fn children_alive(&mut self) -> usize {
        self.children
            .0
            .iter_mut()
            .map(|c| matches!(c.try_wait(), Ok(None)))
            .filter(|&alive| alive)
            .count()
    }

    /// The closing `distributed rollouts` line: what was applied, dropped, reassigned.
    pub fn log_summary(&self) {
        let s = self.intake.stats();
        tracing::info!(
            applied = self.stats.applied,
            rejected = self.stats.rejected,
            duplicates = s.duplicates,
            reassigned = s.reassigned,
            registered = s.registered,
            stale = s.stale,
            record_bytes = s.record_bytes,
            intake_us_per_record = s.intake_nanos as f64 / 1e3 / s.received.max(1) as f64,
            snapshot_bytes = self.stats.snapshot_bytes,
            lag_max = self.stats.lag_max,
            lag_mean = self.stats.lag_sum as f64 / self.stats.applied.max(1) as f64,
            refused_handshakes = self.refused.handshakes(),
            refused_tokens = self.refused.tokens(),
            "distributed rollouts"
        );
    }

    /// Brings the Prometheus metrics up to date.
    pub fn export(&mut self, m: &crate::metrics::LearnerMetrics) {
        let (i, r) = (self.intake.stats(), self.stats);
        let before = self.exported;
        m.records_received.inc_by(i.received - before.intake.received);
        m.records_duplicate
            .inc_by(i.duplicates - before.intake.duplicates);
        m.orders_reassigned
            .inc_by(i.reassigned - before.intake.reassigned);
        m.records_applied.inc_by(r.applied - before.remote.applied);
        m.records_dropped.inc_by(r.rejected - before.remote.rejected);
        m.snapshot_seconds
            .observe(r.snapshot_seconds - before.remote.snapshot_seconds);
        m.snapshot_bytes.set(r.snapshot_bytes as i64);
        m.queue_depth.set(i.queued as i64);
        m.actors_alive.set(i.actors_alive as i64);
        for lag in self.lags.drain(..) {
            m.policy_lag.observe(lag as f64);
        }
        let refused = (self.refused.handshakes(), self.refused.tokens());
        m.refused_handshakes.inc_by(refused.0 - before.refused.0);
        m.refused_tokens.inc_by(refused.1 - before.refused.1);
        self.exported = Exported {
            intake: i,
            remote: r,
            refused,
        };
    }

    /// Publishes the policy as `version`.
    pub fn publish(&mut self, version: u64) {
        let clock = Instant::now();
        let free = self.spare_blobs.iter().position(|b| Arc::strong_count(b) == 1);
        let buffer = free
            .and_then(|i| Arc::try_unwrap(self.spare_blobs.remove(i)).ok())
            .unwrap_or_default();
        let snapshot = Snapshot::of_variables_in(&self.variables, version, buffer);
        self.spare_blobs.push(Arc::clone(&snapshot.blob));
        if self.spare_blobs.len() > 3 {
            self.spare_blobs.remove(0);
        }
        self.stats.snapshot_bytes = snapshot.len();
        self.intake.publish(snapshot);
        self.stats.snapshot_seconds += clock.elapsed().as_secs_f64();
    }

    /// Queues orders for the actors.
    pub fn dispatch(&mut self, orders: Vec<WorkOrder>) {
        self.intake.dispatch(orders);
    }

    /// Waits for the records of orders `ids` and returns, in the order of `ids`, each
    /// accepted answer: `accept` turns a checked arrival into what the learner keeps, or an
    /// error that drops it (and sends its order out again). Answers are accepted strictly
    /// in that order, whatever order they arrive in, so the loss's graph (and the order in
    /// which backward sums gradients) is the in-process one. Records of later iterations'
    /// orders that arrive meanwhile are kept for their own iteration.
    pub fn collect<T>(
        &mut self,
        ids: Vec<u64>,
        version: u64,
        mut accept: impl FnMut(Arrival) -> Result<T>,
    ) -> Result<Vec<T>> {
        let clock = Instant::now();
        let mut last_word = Instant::now();
        let mut arrived: std::collections::HashMap<u64, Arrival> =
            ids.iter().filter_map(|id| self.early.remove_entry(id)).collect();
        let mut kept = Vec::with_capacity(ids.len());
        for &id in &ids {
            loop {
                let Some(arrival) = arrived.remove(&id) else {
                    if self.stop.load(std::sync::atomic::Ordering::Relaxed) {
                        // What arrived stays for a resumed run's actors to send again.
                        self.stats.wait_seconds += clock.elapsed().as_secs_f64();
                        return Err(Interrupted.into());
                    }
                    match self.intake.next_arrival(Duration::from_millis(200)) {
                        Some(a) if ids.contains(&a.order.id) => {
                            arrived.insert(a.order.id, a);
                        }
                        Some(a) => {
                            self.early.insert(a.order.id, a);
                        }
                        None => {
                            self.intake.reassign_expired();
                            if last_word.elapsed() > Duration::from_secs(10) {
                                let s = self.intake.stats();
                                tracing::warn!(
                                    actors = s.actors_alive,
                                    queued = s.queued,
                                    assigned = s.assigned,
                                    "waiting for actors"
                                );
                                last_word = Instant::now();
                            }
                        }
                    }
                    continue;
                };
                let (order, actor) = (arrival.order.clone(), arrival.actor);
                let lag = version.saturating_sub(arrival.trajectory.policy_version);
                let checked = check_answer(&arrival.order, &arrival.trajectory, version, self.max_lag)
                    .map_err(anyhow::Error::msg)
                    .and_then(|()| accept(arrival));
                match checked {
                    Ok(k) => {
                        self.stats.applied += 1;
                        self.lags.push(lag);
                        self.stats.lag_sum += lag;
                        self.stats.lag_max = self.stats.lag_max.max(lag);
                        kept.push(k);
                        break;
                    }
                    Err(e) => {
                        self.stats.rejected += 1;
                        tracing::warn!(actor, order = order.id, "dropping a record: {e:#}");
                        self.intake.retry(order);
                    }
                }
            }
        }
        self.stats.wait_seconds += clock.elapsed().as_secs_f64();
        Ok(kept)
    }
}

impl<'a> crate::source::RolloutSource<'a> for Remote {
    /// Publishes the policy, sends out the orders of this iteration and of the planned
    /// later ones not yet out, and hands on this iteration's records in slot order as
    /// they arrive (each checked against its order, then replayed by the learner).
    fn deliver(
        &mut self,
        learning: &mut crate::trainer::Learning<'a>,
        iter: u64,
        jobs: &[crate::trainer::Job],
        ahead: &std::collections::BTreeMap<u64, Vec<crate::trainer::Job>>,
        learn: &mut dyn FnMut(&mut crate::trainer::Learning<'a>, actor::Delivery) -> Result<()>,
    ) -> Result<()> {
        let version = iter - 1;
        let world = learning.world();
        self.publish(version);
        let later = ahead.range(iter + 1..).map(|(&it, jobs)| (it, &jobs[..]));
        for (it, jobs) in std::iter::once((iter, jobs)).chain(later) {
            if it <= self.dispatched_through {
                continue;
            }
            // Back translation's jobs are the actors' only when they can ask a speaker.
            let orders = jobs
                .iter()
                .filter(|j| self.speaks || !j.is_back_translation())
                .map(|j| j.order(world, it, version))
                .collect();
            self.dispatch(orders);
            self.dispatched_through = it;
        }
        let ids = jobs
            .iter()
            .map(|j| crate::trainer::order_id(iter, j.slot))
            .collect();
        self.collect(ids, version, |arrival| {
            learn(learning, actor::Delivery::Record(arrival.trajectory))
        })?;
        Ok(())
    }

    fn ahead(&self) -> u64 {
        self.max_lag.unwrap_or(0)
    }

    fn speaks(&self) -> bool {
        self.speaks
    }

    fn remote(&self) -> Option<&Remote> {
        Some(self)
    }

    fn remote_mut(&mut self) -> Option<&mut Remote> {
        Some(self)
    }
}

/// Whether `t` answers `order`, acted with a policy no newer than `version`; the error
/// names the field that does not.
/// Synchronous (`max_lag` none): exactly the order's version; asynchronous: any version
/// from the order's to the learner's, at most `max_lag` behind the learner.
pub fn check_answer(
    order: &WorkOrder,
    t: &Trajectory,
    version: u64,
    max_lag: Option<u64>,
) -> Result<(), String> {
    let field = |name: &str, got: &dyn std::fmt::Debug, want: &dyn std::fmt::Debug| {
        Err(format!(
            "record for order {}: {name} is {got:?}, the order's {want:?}",
            order.id
        ))
    };
    if t.actor != order.slot {
        return field("actor", &t.actor, &order.slot);
    }
    if t.feedback != order.feedback {
        return field("feedback", &t.feedback, &order.feedback);
    }
    if !t.train {
        return field("train", &t.train, &true);
    }
    let seeds = RolloutSeeds::derive(order.seed);
    if t.seeds != seeds {
        return field("seeds", &t.seeds, &seeds);
    }
    if t.policy_version > version {
        return Err(format!(
            "record for order {}: policy_version {} is from the future (the learner is at {version})",
            order.id, t.policy_version
        ));
    }
    match max_lag {
        None if t.policy_version != order.policy_version => {
            return field("policy_version", &t.policy_version, &order.policy_version);
        }
        Some(_) if t.policy_version < order.policy_version => {
            return field("policy_version", &t.policy_version, &order.policy_version);
        }
        Some(k) if version - t.policy_version > k => {
            return Err(format!(
                "record for order {}: policy_version {} is {} versions old (--max-lag {k})",
                order.id,
                t.policy_version,
                version - t.policy_version
            ));
        }
        _ => {}
    }
    if t.environment != order.environment {
        return field("environment", &t.environment, &order.environment);
    }
    if t.episodes.len() != order.episodes.len() {
        return field("episodes (count)", &t.episodes.len(), &order.episodes.len());
    }
    for (k, (e, o)) in t.episodes.iter().zip(&order.episodes).enumerate() {
        if e.instr_id != o.instr_id {
            return field(&format!("episodes[{k}].instr_id"), &e.instr_id, &o.instr_id);
        }
        for (name, got, want) in [
            ("scan", &e.scan, &o.scan),
            ("start", &e.start, &o.start),
            ("goal", &e.goal, &o.goal),
        ] {
            if got != want {
                return field(&format!("episodes[{k}].{name}"), got, want);
            }
        }
        if e.heading.to_bits() != o.heading.to_bits() {
            return field(&format!("episodes[{k}].heading"), &e.heading, &o.heading);
        }
        if order.speak {
            // The speaker service's words: an instruction ending in <EOS>, of at most
            // the follower's length (the vocabulary is checked by the loss).
            let well_formed = e.tokens.last() == Some(&model::vocab::EOS)
                && e.tokens.len() <= model::vocab::MAX_INSTRUCTION_LEN;
            if !well_formed {
                return Err(format!(
                    "record for order {}: episodes[{k}].tokens {:?} are no spoken instruction",
                    order.id, e.tokens
                ));
            }
        } else if e.tokens != o.tokens {
            return field(&format!("episodes[{k}].tokens"), &e.tokens, &o.tokens);
        }
    }
    Ok(())
}
