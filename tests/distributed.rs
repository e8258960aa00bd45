//! The learner with actor processes over gRPC on loopback: the same results as in-process
//! with 1 or 2 actors, an actor killed mid-run, the learner killed and resumed, an actor
//! with other data refused. Every process a test starts is killed when the test ends.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use e2e::{binary, finish, start, wait_for};

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn world(dir: &Path, seed: &str) -> PathBuf {
    e2e::tiny_world(dir, seed)
}

fn learner_args(world: &Path, out: &Path, iters: u32, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = [
        "--data-dir",
        &s(world),
        "--iters",
        &iters.to_string(),
        "--eval-every",
        "2",
        "--batch",
        "6",
        "--threads",
        "1",
        "--min-count",
        "1",
        // The paper's architecture at 32/64-d: these tests are about processes, not sizes.
        "--model",
        "small",
        "--out",
        &s(out),
    ]
    .iter()
    .map(|a| a.to_string())
    .collect();
    args.extend(extra.iter().map(|a| a.to_string()));
    args
}

fn train(world: &Path, out: &Path, iters: u32, extra: &[&str]) -> Vec<String> {
    let (g, lines) = start("learner", &learner_args(world, out, iters, extra));
    finish(g, &lines)
}

fn metrics(run: &Path) -> String {
    std::fs::read_to_string(run.join("metrics.jsonl")).unwrap()
}

/// The number after `key=` in the learner's closing "distributed rollouts" line.
fn counter(lines: &[String], key: &str) -> u64 {
    let line = lines
        .iter()
        .find(|l| l.contains("distributed rollouts"))
        .unwrap_or_else(|| panic!("no summary line:\n{}", lines.join("\n")));
    let at = line
        .find(&format!("{key}="))
        .unwrap_or_else(|| panic!("{key} in {line}"))
        + key.len()
        + 1;
    line[at..]
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

fn actor_args(learner: &str, world: &Path) -> Vec<String> {
    ["--learner", learner, "--data-dir", &s(world), "--threads", "1"]
        .iter()
        .map(|a| a.to_string())
        .collect()
}

/// The learner's gRPC address from its log.
fn address(lines: &Receiver<String>, seen: &mut Vec<String>) -> String {
    let line = wait_for(lines, "serving vln.v1.Rollout on ", seen);
    let addr = line.rsplit("serving vln.v1.Rollout on ").next().unwrap().trim();
    format!("grpc://{addr}")
}

#[test]
fn one_or_two_actor_processes_give_the_in_process_run() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path(), "2");
    let base = dir.path().join("inproc");
    train(&w, &base, 4, &[]);
    for (transport, n, extra) in [
        ("iox", "1", None),
        ("iox", "2", None),
        ("grpc", "1", None),
        ("grpc", "2", None),
        ("iox", "2", Some("0")),
    ] {
        let run = dir.path().join(format!("{transport}{n}-{extra:?}"));
        let mut flags = vec!["--actors", n, "--transport", transport];
        // Asynchronous with lag bound 0 is the synchronous run exactly.
        if let Some(k) = extra {
            flags.extend(["--max-lag", k]);
        }
        let lines = train(&w, &run, 4, &flags);
        assert_eq!(
            metrics(&run),
            metrics(&base),
            "--actors {n}: metrics.jsonl equals the in-process run's"
        );
        assert_eq!(
            counter(&lines, "applied"),
            8,
            "--actors {n}: 4 iterations × 2 rollouts, each once"
        );
        assert_eq!(counter(&lines, "rejected"), 0);
        assert_eq!(
            std::fs::read(run.join("last/model.safetensors")).unwrap(),
            std::fs::read(base.join("last/model.safetensors")).unwrap(),
            "--actors {n}: the same weights"
        );
    }
}

/// Back translation across processes: the actors ask a speaker service (started by the
/// learner, or one named with --speaker-endpoint) for the instructions of their
/// augmentation routes under their draws; the learner replays the records. With a fixed
/// seed the run is the in-process one: the same metrics.jsonl and weights.
#[test]
fn back_translation_over_actors_and_the_speaker_service_gives_the_in_process_run() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path(), "2");
    let init = dir.path().join("init");
    train(&w, &init, 2, &[]);
    let spk = e2e::train("speaker", &w, &dir.path().join("spk"), 4);
    let (i, sp) = (s(&init.join("best")), s(&spk));
    let bt = ["--mode", "bt", "--init", i.as_str(), "--speaker", sp.as_str()];
    let base = dir.path().join("bt-inproc");
    train(&w, &base, 4, &bt);
    let (_service, _log, url) = e2e::start_service(
        "speaker-service",
        &["--checkpoint".to_owned(), sp.clone(), "--data-dir".into(), s(&w)],
    );
    for (transport, n, endpoint) in [
        ("iox", "1", None),
        ("grpc", "2", None),
        ("iox", "2", Some(url.as_str())),
    ] {
        let run = dir
            .path()
            .join(format!("bt-{transport}{n}-{}", endpoint.is_some()));
        let mut flags = bt.to_vec();
        flags.extend(["--actors", n, "--transport", transport]);
        if let Some(url) = endpoint {
            flags.extend(["--speaker-endpoint", url]);
        }
        let lines = train(&w, &run, 4, &flags);
        assert_eq!(
            metrics(&run),
            metrics(&base),
            "{transport} --actors {n} (service named: {}): metrics.jsonl equals in-process BT's",
            endpoint.is_some()
        );
        assert_eq!(
            counter(&lines, "applied"),
            16,
            "4 iterations × (2 annotated + 2 back-translated) rollouts, each once"
        );
        assert_eq!(counter(&lines, "rejected"), 0);
        assert_eq!(
            std::fs::read(run.join("last/model.safetensors")).unwrap(),
            std::fs::read(base.join("last/model.safetensors")).unwrap(),
        );
    }
}

#[test]
fn asynchronous_actors_train_within_their_lag_bound() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path(), "2");
    let run = dir.path().join("async");
    let lines = train(&w, &run, 8, &["--actors", "2", "--max-lag", "2"]);
    assert_eq!(counter(&lines, "applied"), 16);
    let lag_max = counter(&lines, "lag_max");
    assert!(lag_max <= 2, "no record older than --max-lag is applied");
    assert!(lag_max >= 1, "some record was acted by an older policy");
    let text = metrics(&run);
    assert_eq!(text.lines().count(), 4, "evaluated every 2 iterations");
    // Each line says what V-trace corrected since the one before: something, with ρ ≠ 1.
    let corrected: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["vtrace"].clone())
        .collect();
    let steps: u64 = corrected.iter().map(|v| v["steps"].as_u64().unwrap()).sum();
    assert!(steps > 0, "V-trace corrected no step: {corrected:?}");
    for v in corrected.iter().filter(|v| v["steps"].as_u64() > Some(0)) {
        let (mean, clipped) = (
            v["rho_mean"].as_f64().unwrap(),
            v["rho_clipped"].as_f64().unwrap(),
        );
        assert!(mean > 0.0 && mean != 1.0, "{v}");
        assert!((0.0..=1.0).contains(&clipped), "{v}");
    }
}

#[test]
fn a_killed_actor_is_replaced_and_the_run_is_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path(), "2");
    let base = dir.path().join("inproc");
    train(&w, &base, 6, &[]);
    for transport in ["iox", "grpc"] {
        killed_actor(
            &w,
            &base,
            &dir.path().join(format!("killed-{transport}")),
            transport,
        );
    }
}

fn killed_actor(w: &Path, base: &Path, run: &Path, transport: &str) {
    let w = w.to_owned();
    let iox_name = format!("killed-actor-{}", std::process::id());
    let flags: Vec<&str> = match transport {
        "grpc" => vec!["--listen", "127.0.0.1:0", "--actor-timeout", "1"],
        _ => vec![
            "--transport",
            "iox",
            "--iox-name",
            &iox_name,
            "--actor-timeout",
            "1",
        ],
    };
    let args = learner_args(&w, run, 6, &flags);
    let (learner, lines) = start("learner", &args);
    let mut seen = Vec::new();
    let url = match transport {
        "grpc" => address(&lines, &mut seen),
        _ => {
            wait_for(&lines, "over iceoryx2", &mut seen);
            format!("iox://{iox_name}")
        }
    };
    let (mut doomed, doomed_lines) = start("actor", &actor_args(&url, &w));
    let mut doomed_seen = Vec::new();
    wait_for(&doomed_lines, "registered", &mut doomed_seen);
    // Let it work an iteration or so, then kill it without warning.
    wait_for(&lines, "iter 1/", &mut seen);
    doomed.0.kill().unwrap();
    doomed.0.wait().unwrap();
    let (_survivor, _survivor_lines) = start("actor", &actor_args(&url, &w));
    let mut rest = finish(learner, &lines);
    seen.append(&mut rest);
    assert_eq!(
        metrics(run),
        metrics(base),
        "{transport}: the run equals an uninterrupted one"
    );
    assert_eq!(
        counter(&seen, "applied"),
        12,
        "{transport}: every work order applied exactly once"
    );
    assert_eq!(counter(&seen, "registered"), 2);
}

#[test]
fn a_killed_learner_resumes_and_its_actor_comes_back_by_itself() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path(), "2");
    let base = dir.path().join("inproc");
    train(&w, &base, 6, &[]);
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let listen = format!("127.0.0.1:{port}");
    let run = dir.path().join("killed");
    let (_actor, _actor_lines) = start("actor", &actor_args(&format!("grpc://{listen}"), &w));
    let args = learner_args(&w, &run, 6, &["--listen", &listen, "--save-every", "1"]);
    let (mut first, lines) = start("learner", &args);
    let mut seen = Vec::new();
    wait_for(&lines, "iter 1/", &mut seen);
    // Killed -9 once last/ holds some iteration.
    let deadline = Instant::now() + Duration::from_secs(120);
    while !run.join("last/manifest.json").exists() {
        assert!(Instant::now() < deadline, "no last/ written");
        std::thread::sleep(Duration::from_millis(20));
    }
    first.0.kill().unwrap();
    first.0.wait().unwrap();
    let resumed = learner_args(&w, &run, 6, &["--listen", &listen, "--resume"]);
    let (second, lines) = start("learner", &resumed[2..]);
    let rest = finish(second, &lines);
    assert!(
        counter(&rest, "registered") >= 1,
        "the actor joined the new learner by itself"
    );
    assert_eq!(
        metrics(&run),
        metrics(&base),
        "the resumed run equals an uninterrupted one"
    );
    assert_eq!(
        std::fs::read(run.join("last/model.safetensors")).unwrap(),
        std::fs::read(base.join("last/model.safetensors")).unwrap(),
        "the final checkpoint equals an uninterrupted run's"
    );
}

#[test]
fn an_actor_with_other_data_is_refused_with_both_hashes() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path(), "2");
    let other = world(dir.path(), "3");
    let run = dir.path().join("run");
    let args = learner_args(&w, &run, 2, &["--listen", "127.0.0.1:0"]);
    let (_learner, lines) = start("learner", &args);
    let mut seen = Vec::new();
    let url = address(&lines, &mut seen);
    let out = Command::new(binary("actor"))
        .args(actor_args(&url, &other))
        .output()
        .unwrap();
    assert!(!out.status.success(), "the actor exits with an error");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("dataset_hash mismatch"), "{err}");
    let line = wait_for(&lines, "refusing an actor", &mut seen);
    let hashes: Vec<&str> = line
        .split_whitespace()
        .filter(|w| w.len() == 16 && w.chars().all(|c| c.is_ascii_hexdigit()))
        .collect();
    assert_eq!(hashes.len(), 2, "{line}");
    for h in hashes {
        assert!(err.contains(h), "the actor's error names {h}: {err}");
    }
}

/// A network namespace with a veth link to this one, deleted when dropped.
struct Netns {
    name: String,
    host_link: String,
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = Command::new("ip").args(["link", "del", &self.host_link]).output();
        let _ = Command::new("ip").args(["netns", "del", &self.name]).output();
    }
}

fn ip(args: &[&str]) -> bool {
    Command::new("ip")
        .args(args)
        .output()
        .is_ok_and(|o| o.status.success())
}

/// A second host: a namespace at `10.231.N.2` reaching this one at `10.231.N.1`.
fn second_host() -> Option<(Netns, String, String)> {
    let id = std::process::id();
    let ns = Netns {
        name: format!("envdrop-{id}"),
        host_link: format!("evh{}", id % 100_000),
    };
    let peer = format!("evn{}", id % 100_000);
    let net = format!("10.231.{}", id % 250);
    let (host_ip, ns_ip) = (format!("{net}.1"), format!("{net}.2"));
    let steps: [Vec<String>; 8] = [
        vec!["netns".into(), "add".into(), ns.name.clone()],
        vec![
            "link".into(),
            "add".into(),
            ns.host_link.clone(),
            "type".into(),
            "veth".into(),
            "peer".into(),
            "name".into(),
            peer.clone(),
        ],
        vec![
            "link".into(),
            "set".into(),
            peer.clone(),
            "netns".into(),
            ns.name.clone(),
        ],
        vec![
            "addr".into(),
            "add".into(),
            format!("{host_ip}/24"),
            "dev".into(),
            ns.host_link.clone(),
        ],
        vec!["link".into(), "set".into(), ns.host_link.clone(), "up".into()],
        vec![
            "-n".into(),
            ns.name.clone(),
            "addr".into(),
            "add".into(),
            format!("{ns_ip}/24"),
            "dev".into(),
            peer.clone(),
        ],
        vec![
            "-n".into(),
            ns.name.clone(),
            "link".into(),
            "set".into(),
            peer.clone(),
            "up".into(),
        ],
        vec![
            "-n".into(),
            ns.name.clone(),
            "link".into(),
            "set".into(),
            "lo".into(),
            "up".into(),
        ],
    ];
    for step in &steps {
        let args: Vec<&str> = step.iter().map(String::as_str).collect();
        if !ip(&args) {
            e2e::missing_prerequisite(&format!("`ip {}` is not permitted here", args.join(" ")));
            return None;
        }
    }
    Some((ns, host_ip, ns_ip))
}

#[test]
fn an_actor_on_another_host_trains_the_same_run() {
    let Some((ns, host_ip, _)) = second_host() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path(), "2");
    let base = dir.path().join("inproc");
    train(&w, &base, 4, &[]);
    let run = dir.path().join("two-hosts");
    let listen = format!("{host_ip}:0");
    // Beyond loopback: a token, and --insecure for the missing TLS (the cluster test,
    // deploy/test-cluster.sh, runs this across containers with TLS).
    let token = dir.path().join("token");
    std::fs::write(&token, "a-token-for-the-test").unwrap();
    let token = s(&token);
    let flags = ["--listen", &listen, "--auth-token-file", &token, "--insecure"];
    let (learner, lines) = start("learner", &learner_args(&w, &run, 4, &flags));
    let mut seen = Vec::new();
    let url = address(&lines, &mut seen);
    assert!(url.contains(&host_ip), "{url}");
    // The actor runs in the other namespace: it reaches the learner only over the veth link.
    let mut args = vec![
        "netns".to_string(),
        "exec".into(),
        ns.name.clone(),
        s(&binary("actor")),
    ];
    args.extend(actor_args(&url, &w));
    args.extend(["--auth-token-file".to_owned(), token.clone()]);
    let mut child = Command::new("ip")
        .args(&args)
        .stderr(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut rest = finish(learner, &lines);
    let _ = child.kill();
    let _ = child.wait();
    seen.append(&mut rest);
    assert_eq!(
        metrics(&run),
        metrics(&base),
        "the run across hosts equals the in-process run"
    );
    assert_eq!(counter(&seen, "applied"), 8);
}

fn signal(pid: u32, name: &str) {
    let status = Command::new("kill")
        .args([&format!("-{name}"), &pid.to_string()])
        .status()
        .unwrap();
    assert!(status.success(), "kill -{name} {pid}");
}

/// The iteration of the checkpoint in `dir`.
fn checkpoint_iteration(dir: &Path) -> u64 {
    let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    let manifest: serde_json::Value = serde_json::from_str(&text).unwrap();
    manifest["iteration"].as_u64().unwrap()
}

/// A learner whose every actor is stopped (SIGSTOP) waits for records; SIGTERM ends the
/// wait: it writes `last/` of its last complete iteration and exits 0 within 5 s. A
/// second signal ends a stopping learner at once (exit 130).
#[test]
fn a_learner_waiting_for_stopped_actors_stops_on_a_signal() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path(), "2");
    for second in [false, true] {
        let run = dir.path().join(format!("signalled-{second}"));
        // gRPC only: the second signal's exit skips destructors, and an iceoryx2 node
        // would leave its shared memory until the next node cleans it up.
        let args = learner_args(
            &w,
            &run,
            1000,
            &["--listen", "127.0.0.1:0", "--transport", "grpc"],
        );
        let (mut learner, lines) = start("learner", &args);
        let mut seen = Vec::new();
        let url = address(&lines, &mut seen);
        let (mut actor, _actor_lines) = start("actor", &actor_args(&url, &w));
        wait_for(&lines, "iter 1/", &mut seen);
        signal(actor.0.id(), "STOP");
        let pid = learner.0.id();
        signal(pid, "TERM");
        if second {
            signal(pid, "INT");
        }
        let sent = Instant::now();
        let status = loop {
            if let Some(status) = learner.0.try_wait().unwrap() {
                break status;
            }
            assert!(
                sent.elapsed() < Duration::from_secs(5),
                "still running 5 s after SIGTERM:\n{}",
                seen.join("\n")
            );
            std::thread::sleep(Duration::from_millis(10));
        };
        seen.extend(lines.try_iter());
        signal(actor.0.id(), "CONT");
        let _ = actor.0.kill();
        if second {
            assert_eq!(status.code(), Some(130), "a second signal ends it at once");
            continue;
        }
        assert!(
            status.success(),
            "exit 0 after SIGTERM, got {status}:\n{}",
            seen.join("\n")
        );
        let line = seen
            .iter()
            .find(|l| l.contains("stopping"))
            .unwrap_or_else(|| panic!("no stopping line:\n{}", seen.join("\n")));
        let kept = checkpoint_iteration(&run.join("last"));
        assert!(kept >= 1, "iteration 1 was complete: {line}");
        assert!(
            line.contains(&format!("iteration {kept} ")) || line.ends_with(&format!("iteration {kept}")),
            "last/ holds the last complete iteration {kept}: {line}"
        );
    }
}
