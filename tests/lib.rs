//! Helpers for the end-to-end tests: where the workspace's release binaries are, a tiny
//! synthetic world, and processes that are stopped when a test ends, pass or fail.
//! Must not depend on the workspace's crates: the tests drive the binaries as a user would.

use std::io::BufRead;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

/// `target/<profile>/<name>`, next to the running test binary (`target/<profile>/deps/`).
/// The README's test command builds every binary before it runs the tests.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    let profile_dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("target/<profile>/deps/<test>");
    let path = profile_dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: build the binaries first (`cargo build --profile ci --bins`, or `--release` for `cargo test --release`)",
        path.display()
    );
    path
}

/// A tiny synthetic world written by `r2r synth` into `dir/world{seed}`: 2 training and 1
/// held-out building, 16-d features, 12 training routes per building.
pub fn tiny_world(dir: &std::path::Path, seed: &str) -> PathBuf {
    let w = dir.join(format!("world{seed}"));
    let out = std::process::Command::new(binary("r2r"))
        .args(["synth", "--seed", seed, "--out"])
        .arg(&w)
        .args([
            "--buildings",
            "2",
            "--unseen-buildings",
            "1",
            "--feature-dim",
            "16",
        ])
        .args([
            "--train-routes",
            "12",
            "--val-seen-routes",
            "3",
            "--val-unseen-routes",
            "6",
        ])
        .output()
        .expect("r2r runs");
    assert!(
        out.status.success(),
        "r2r synth: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    w
}

/// A test's prerequisite (root for network namespaces, a data folder) is missing: under
/// `CI=true`, where every prerequisite is provided, the test fails; elsewhere it prints why
/// it skips and the caller returns.
pub fn missing_prerequisite(why: &str) {
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "CI=true and a prerequisite is missing: {why}"
    );
    eprintln!("SKIPPED: {why}");
}

/// Stops its process when dropped, pass or fail: SIGTERM first, so that it exits cleanly
/// and removes its shared-memory resources, then SIGKILL after a deadline.
#[derive(Debug)]
pub struct Guard(pub Child);

impl Drop for Guard {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = Command::new("kill")
                .args(["-TERM", &self.0.id().to_string()])
                .status();
            let deadline = Instant::now() + Duration::from_secs(5);
            while matches!(self.0.try_wait(), Ok(None)) && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `name` with `args`; its stderr lines arrive on the receiver.
pub fn start(name: &str, args: &[String]) -> (Guard, Receiver<String>) {
    let mut child = Command::new(binary(name))
        .args(args)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("binary starts");
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    (Guard(child), rx)
}

/// The first line containing `needle`, within a deadline.
pub fn wait_for(lines: &Receiver<String>, needle: &str, seen: &mut Vec<String>) -> String {
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline {
        if let Ok(line) = lines.recv_timeout(Duration::from_millis(100)) {
            seen.push(line.clone());
            if line.contains(needle) {
                return line;
            }
        }
    }
    panic!(
        "no line with {needle:?} within the deadline; saw:\n{}",
        seen.join("\n")
    );
}

pub fn finish(mut g: Guard, lines: &Receiver<String>) -> Vec<String> {
    let deadline = Instant::now() + Duration::from_secs(300);
    let mut seen = Vec::new();
    loop {
        while let Ok(l) = lines.try_recv() {
            seen.push(l);
        }
        if let Some(status) = g.0.try_wait().unwrap() {
            std::thread::sleep(Duration::from_millis(50));
            seen.extend(lines.try_iter());
            assert!(status.success(), "exited with {status}:\n{}", seen.join("\n"));
            return seen;
        }
        assert!(Instant::now() < deadline, "did not finish:\n{}", seen.join("\n"));
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Runs `name` with `args` to the end; panics with its stderr unless it succeeds.
pub fn run_ok(name: &str, args: &[String]) -> std::process::Output {
    let out = Command::new(binary(name))
        .args(args)
        .output()
        .expect("binary runs");
    assert!(
        out.status.success(),
        "{name} {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Trains a follower (`what` = "follower") or a speaker (`what` = "speaker") on `world`
/// for `iters` iterations into `out`, one libtorch thread; returns `out/best`.
pub fn train(what: &str, world: &std::path::Path, out: &std::path::Path, iters: u32) -> PathBuf {
    let mut args: Vec<String> = Vec::new();
    if what == "speaker" {
        args.push("speaker".into());
    }
    for a in [
        "--data-dir",
        &world.display().to_string(),
        "--iters",
        &iters.to_string(),
    ] {
        args.push(a.into());
    }
    for a in [
        "--eval-every",
        &iters.to_string(),
        "--batch",
        "6",
        "--threads",
        "1",
        "--min-count",
        "1",
        // The paper's architecture at 32/64-d (the tests are about processes, not sizes).
        "--model",
        "small",
        "--out",
    ] {
        args.push(a.into());
    }
    args.push(out.display().to_string());
    run_ok("learner", &args);
    out.join("best")
}

/// Starts a service binary on a free loopback port; returns it and `http://ADDR`.
pub fn start_service(name: &'static str, args: &[String]) -> (Guard, Receiver<String>, String) {
    let mut all = args.to_vec();
    all.extend([
        "--listen".to_owned(),
        "127.0.0.1:0".to_owned(),
        "--threads".to_owned(),
        "1".to_owned(),
    ]);
    let (guard, lines) = start(name, &all);
    let mut seen = Vec::new();
    let line = wait_for(&lines, "listening on", &mut seen);
    let addr = line.rsplit(' ').next().expect("an address").trim().to_owned();
    // The service's log goes on into the test's output (shown when it fails).
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for l in lines {
            eprintln!("[{name}] {l}");
            let _ = tx.send(l);
        }
    });
    (guard, rx, format!("http://{addr}"))
}

/// The gRPC health of `service` at `url` (a `ServingStatus` value).
pub async fn health(url: &str, service: &str) -> i32 {
    let channel = tonic::transport::Endpoint::from_shared(url.to_owned())
        .expect("a URL")
        .connect()
        .await
        .expect("the service is reachable");
    tonic_health::pb::health_client::HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest {
            service: service.into(),
        })
        .await
        .expect("a health answer")
        .into_inner()
        .status
}

/// Waits (30 s at most) until the health of `service` at `url` is NOT_SERVING.
pub async fn wait_not_serving(url: &str, service: &str) {
    let deadline = Instant::now() + Duration::from_secs(30);
    let not_serving = tonic_health::pb::health_check_response::ServingStatus::NotServing as i32;
    while health(url, service).await != not_serving {
        assert!(
            Instant::now() < deadline,
            "{service} still SERVING with a dead model thread"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}
