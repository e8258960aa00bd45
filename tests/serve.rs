//! `evaluator serve` as a real process on loopback, called with a real gRPC client:
//! evaluation through it equals the local run; bad input gets precise statuses (and 2,000
//! random and mutated requests never break it); a full queue is RESOURCE_EXHAUSTED; a
//! caller's deadline leaves the batch; NavigateStream sends what Navigate answers;
//! SIGTERM drains in-flight episodes. Every process is stopped when its test ends.

use std::path::Path;
use std::time::Duration;

use e2e::{Guard, run_ok, start_service, train};
use proto::v1;
use proto::v1::navigator_client::NavigatorClient;
use rand::{Rng, SeedableRng};
use tonic::Code;
use tonic::transport::Channel;

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// A tiny world, a follower trained on it, and the service over that follower.
struct Served {
    _dir: tempfile::TempDir,
    world: std::path::PathBuf,
    checkpoint: std::path::PathBuf,
    guard: Guard,
    url: String,
}

fn served(extra: &[&str]) -> Served {
    let dir = tempfile::tempdir().unwrap();
    let world = e2e::tiny_world(dir.path(), "4");
    let checkpoint = train("follower", &world, &dir.path().join("run"), 12);
    let mut args = vec![
        "serve".to_owned(),
        "--checkpoint".into(),
        s(&checkpoint),
        "--data-dir".into(),
        s(&world),
    ];
    args.extend(extra.iter().map(|a| a.to_string()));
    let (guard, _lines, url) = start_service("evaluator", &args);
    Served {
        _dir: dir,
        world,
        checkpoint,
        guard,
        url,
    }
}

async fn client(url: &str) -> NavigatorClient<Channel> {
    NavigatorClient::connect(url.to_owned()).await.unwrap()
}

/// Requests for the episodes of a split, read from its file as a client would.
fn requests(world: &Path, split: &str) -> Vec<v1::NavigateRequest> {
    let items: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(world.join(format!("R2R_{split}.json"))).unwrap())
            .unwrap();
    let mut out = Vec::new();
    for item in items {
        for text in item["instructions"].as_array().unwrap() {
            out.push(v1::NavigateRequest {
                scan: item["scan"].as_str().unwrap().to_owned(),
                start_viewpoint: item["path"][0].as_str().unwrap().to_owned(),
                heading: item["heading"].as_f64().unwrap(),
                instruction: text.as_str().unwrap().to_owned(),
                ..Default::default()
            });
        }
    }
    out
}

#[test]
fn evaluation_through_the_service_equals_the_local_run() {
    let sv = served(&["--max-batch", "8"]);
    let out = sv._dir.path();
    let common = |extra: &[String]| {
        let mut a = vec![
            "run".to_owned(),
            "--data-dir".into(),
            s(&sv.world),
            "--split".into(),
            "val_seen".into(),
            "--split".into(),
            "val_unseen".into(),
            "--threads".into(),
            "1".into(),
        ];
        a.extend_from_slice(extra);
        a
    };
    let local = run_ok(
        "evaluator",
        &common(&[
            "--checkpoint".into(),
            s(&sv.checkpoint),
            "--results".into(),
            s(&out.join("local")),
        ]),
    );
    let remote = run_ok(
        "evaluator",
        &common(&[
            "--endpoint".into(),
            sv.url.clone(),
            "--concurrency".into(),
            "5".into(),
            "--results".into(),
            s(&out.join("remote")),
        ]),
    );
    for split in ["val_seen", "val_unseen"] {
        let file = format!("results_{split}.json");
        let a = std::fs::read(out.join("local").join(&file)).unwrap();
        let b = std::fs::read(out.join("remote").join(&file)).unwrap();
        assert!(!a.is_empty());
        assert_eq!(
            a, b,
            "{file}: the service's trajectories differ from the local run's"
        );
    }
    // The metrics table is the same but for the result files' folders.
    let table = |o: &std::process::Output| String::from_utf8_lossy(&o.stdout).replace("remote", "local");
    assert_eq!(table(&local), table(&remote));
    // And a step limit given to the client reaches the service.
    let short = run_ok(
        "evaluator",
        &common(&[
            "--endpoint".into(),
            sv.url.clone(),
            "--max-steps".into(),
            "1".into(),
            "--results".into(),
            s(&out.join("short")),
        ]),
    );
    let entries: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(out.join("short/results_val_seen.json")).unwrap()).unwrap();
    assert!(
        entries
            .iter()
            .all(|e| e["trajectory"].as_array().unwrap().len() <= 2)
    );
    drop(short);

    // Beam search through Navigate walks what `evaluator run --beam` walks.
    run_ok(
        "evaluator",
        &common(&[
            "--checkpoint".into(),
            s(&sv.checkpoint),
            "--beam".into(),
            "3".into(),
            "--results".into(),
            s(&out.join("beam")),
        ]),
    );
    let local: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(out.join("beam/results_val_unseen.json")).unwrap()).unwrap();
    let rt = runtime();
    rt.block_on(async {
        let c = client(&sv.url).await;
        let ids = instr_ids(&sv.world, "val_unseen");
        let calls = requests(&sv.world, "val_unseen")
            .into_iter()
            .zip(ids)
            .map(|(r, id)| {
                let mut c = c.clone();
                let r = v1::NavigateRequest {
                    decoding: v1::NavigateDecoding::Beam as i32,
                    beam: 3,
                    request_id: id,
                    ..r
                };
                async move { c.navigate(r).await.unwrap().into_inner() }
            });
        let replies = futures_join(calls).await;
        assert_eq!(replies.len(), local.len());
        for (reply, entry) in replies.iter().zip(&local) {
            assert_eq!(reply.request_id, entry["instr_id"].as_str().unwrap());
            assert!(reply.steps.is_empty());
            assert_eq!(reply.stop_reason, v1::StopReason::Stop as i32);
            let want: Vec<(String, f64, f64)> = entry["trajectory"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| {
                    (
                        p[0].as_str().unwrap().to_owned(),
                        p[1].as_f64().unwrap(),
                        p[2].as_f64().unwrap(),
                    )
                })
                .collect();
            let got: Vec<(String, f64, f64)> = reply
                .trajectory
                .iter()
                .map(|p| (p.viewpoint.clone(), p.heading, p.elevation))
                .collect();
            assert_eq!(got, want, "{}", reply.request_id);
        }
    });
}

/// The episode ids of a split, in the order of [`requests`].
fn instr_ids(world: &Path, split: &str) -> Vec<String> {
    let items: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(world.join(format!("R2R_{split}.json"))).unwrap())
            .unwrap();
    let mut out = Vec::new();
    for item in items {
        for k in 0..item["instructions"].as_array().unwrap().len() {
            out.push(format!("{}_{k}", item["path_id"]));
        }
    }
    out
}

/// Checks a reply against its request; panics with what is wrong.
fn check_reply(r: &v1::NavigateRequest, reply: &v1::NavigateReply, cap: u32) {
    assert!(!reply.trajectory.is_empty(), "no start point");
    assert_eq!(reply.trajectory[0].viewpoint, r.start_viewpoint);
    assert_eq!(reply.request_id, r.request_id);
    assert!(!reply.model_version.is_empty());
    if r.decoding == v1::NavigateDecoding::Beam as i32 {
        // A search's walk, no decisions; it ends where it stopped.
        assert!(reply.steps.is_empty());
        assert_eq!(reply.stop_reason, v1::StopReason::Stop as i32);
        return;
    }
    let limit = r.max_steps.unwrap_or(cap);
    assert!(!reply.steps.is_empty() && reply.steps.len() as u32 <= limit);
    let mut moves = 0;
    for (k, d) in reply.steps.iter().enumerate() {
        assert_eq!(d.candidates.len(), d.probabilities.len());
        assert_eq!(d.candidates.last().map(String::as_str), Some(""), "stop is last");
        let total: f32 = d.probabilities.iter().sum();
        assert!(
            (total - 1.0).abs() < 1e-3,
            "step {k}: probabilities sum to {total}"
        );
        assert!((d.chosen as usize) < d.candidates.len());
        if (d.chosen as usize) < d.candidates.len() - 1 {
            moves += 1;
            assert_eq!(d.candidates[d.chosen as usize], reply.trajectory[moves].viewpoint);
        }
    }
    assert_eq!(reply.trajectory.len(), moves + 1, "one point per move");
    match v1::StopReason::try_from(reply.stop_reason).unwrap() {
        v1::StopReason::Stop => {
            assert_eq!(
                reply.steps.last().unwrap().chosen as usize,
                reply.steps.last().unwrap().candidates.len() - 1
            )
        }
        v1::StopReason::MaxSteps => assert_eq!(reply.steps.len() as u32, limit),
        v1::StopReason::Unspecified => panic!("no stop reason"),
    }
}

#[test]
fn bad_requests_get_precise_statuses_and_the_service_lives_on() {
    let sv = served(&["--max-batch", "16", "--max-steps-cap", "40"]);
    let rt = runtime();
    rt.block_on(async {
        let mut c = client(&sv.url).await;
        // Health first.
        let channel = tonic::transport::Endpoint::from_shared(sv.url.clone())
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
        let h = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: "vln.v1.Navigator".into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            h.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );

        let good = requests(&sv.world, "val_seen").remove(0);
        let reply = c.navigate(good.clone()).await.unwrap().into_inner();
        check_reply(&good, &reply, 35);
        // Streaming sends the same episode step by step.
        let mut stream = c.navigate_stream(good.clone()).await.unwrap().into_inner();
        let mut points = Vec::new();
        let mut steps = Vec::new();
        let mut last = 0;
        while let Some(m) = stream.message().await.unwrap() {
            assert_eq!(m.step as usize, steps.len());
            points.extend(m.points);
            steps.extend(m.decision);
            last = m.stop_reason;
        }
        assert_eq!(points, reply.trajectory);
        assert_eq!(steps, reply.steps);
        assert_eq!(last, reply.stop_reason);

        let cases: Vec<(v1::NavigateRequest, Code, &str)> = vec![
            (
                v1::NavigateRequest {
                    scan: "nowhere".into(),
                    ..good.clone()
                },
                Code::NotFound,
                "nowhere",
            ),
            (
                v1::NavigateRequest {
                    start_viewpoint: "ffff".into(),
                    ..good.clone()
                },
                Code::NotFound,
                "start_viewpoint",
            ),
            (
                v1::NavigateRequest {
                    heading: f64::NAN,
                    ..good.clone()
                },
                Code::InvalidArgument,
                "heading",
            ),
            (
                v1::NavigateRequest {
                    heading: f64::INFINITY,
                    ..good.clone()
                },
                Code::InvalidArgument,
                "heading",
            ),
            (
                v1::NavigateRequest {
                    instruction: "  ".into(),
                    ..good.clone()
                },
                Code::InvalidArgument,
                "instruction",
            ),
            (
                v1::NavigateRequest {
                    instruction: "qwxz zzyzx".into(),
                    ..good.clone()
                },
                Code::InvalidArgument,
                "instruction",
            ),
            (
                v1::NavigateRequest {
                    max_steps: Some(0),
                    ..good.clone()
                },
                Code::InvalidArgument,
                "max_steps",
            ),
            (
                v1::NavigateRequest {
                    max_steps: Some(41),
                    ..good.clone()
                },
                Code::InvalidArgument,
                "max_steps",
            ),
            (
                v1::NavigateRequest {
                    decoding: 99,
                    ..good.clone()
                },
                Code::InvalidArgument,
                "decoding",
            ),
        ];
        for (request, code, field) in cases {
            let e = c.navigate(request.clone()).await.unwrap_err();
            assert_eq!(e.code(), code, "{request:?}: {e:?}");
            assert!(
                e.message().contains(field),
                "{:?} does not name {field}",
                e.message()
            );
            let e = c.navigate_stream(request).await.unwrap_err();
            assert_eq!(e.code(), code, "stream: {e:?}");
        }
        // Larger than the server's message limit: refused by the transport, not a panic.
        let huge = v1::NavigateRequest {
            instruction: "walk ".repeat(4 << 20),
            ..good.clone()
        };
        let e = c
            .clone()
            .max_encoding_message_size(64 << 20)
            .navigate(huge)
            .await
            .unwrap_err();
        assert!(
            matches!(
                e.code(),
                Code::OutOfRange | Code::ResourceExhausted | Code::InvalidArgument
            ),
            "{e:?}"
        );

        // A caller whose deadline passes gets DEADLINE_EXCEEDED; its episode leaves.
        let mut hurried = tonic::Request::new(v1::NavigateRequest {
            max_steps: Some(40),
            ..good.clone()
        });
        hurried.set_timeout(Duration::from_micros(1));
        let e = c.navigate(hurried).await.unwrap_err();
        assert!(
            matches!(e.code(), Code::DeadlineExceeded | Code::Cancelled),
            "{e:?}"
        );

        // 2,000 random and mutated requests: each a valid answer or a precise status.
        let seeds = requests(&sv.world, "val_unseen");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut batch = Vec::new();
        for k in 0..2000 {
            let mut r = seeds[rng.random_range(0..seeds.len())].clone();
            r.request_id = format!("p{k}");
            for _ in 0..rng.random_range(0..3) {
                match rng.random_range(0..9) {
                    0 => {
                        r.scan = ["", "x", "synth000", "synth001", "synth002", "\u{1F600}"]
                            [rng.random_range(0..6)]
                        .into()
                    }
                    1 => {
                        r.start_viewpoint = match rng.random_range(0..3) {
                            0 => String::new(),
                            1 => format!("{:032x}", rng.random::<u128>()),
                            _ => seeds[rng.random_range(0..seeds.len())].start_viewpoint.clone(),
                        }
                    }
                    2 => {
                        r.heading =
                            [f64::NAN, f64::NEG_INFINITY, 1e300, -7.5, 0.0, 6.5][rng.random_range(0..6)]
                    }
                    3 => r.instruction = String::new(),
                    4 => {
                        let n = rng.random_range(0..300);
                        r.instruction = (0..n).map(|_| char::from(rng.random_range(32u8..127))).collect()
                    }
                    5 => {
                        r.instruction = seeds[rng.random_range(0..seeds.len())]
                            .instruction
                            .repeat(rng.random_range(1..40))
                    }
                    6 => {
                        r.max_steps = [None, Some(0), Some(1), Some(40), Some(41), Some(u32::MAX)]
                            [rng.random_range(0..6)]
                    }
                    7 => r.decoding = [0, 1, 2, 3, -1, i32::MAX][rng.random_range(0..6)],
                    _ => r.beam = rng.random(),
                }
            }
            batch.push(r);
        }
        let mut answered = 0;
        for chunk in batch.chunks(32) {
            let calls = chunk.iter().map(|r| {
                let mut c = c.clone();
                let r = r.clone();
                async move { (c.navigate(r.clone()).await, r) }
            });
            for (result, r) in futures_join(calls).await {
                match result {
                    Ok(reply) => {
                        check_reply(&r, &reply.into_inner(), 35);
                        answered += 1;
                    }
                    Err(e) => {
                        assert!(
                            matches!(
                                e.code(),
                                Code::NotFound | Code::InvalidArgument | Code::ResourceExhausted
                            ),
                            "{r:?}: {e:?}"
                        );
                        assert!(!e.message().is_empty());
                    }
                }
            }
        }
        assert!(
            answered > 200,
            "only {answered} of 2000 answered: the mutations are too harsh to test answers"
        );
        // Still serving.
        let again = c.navigate(good.clone()).await.unwrap().into_inner();
        assert_eq!(again.trajectory, reply.trajectory);
    });
}

/// Runs futures concurrently on the current task, results in order.
async fn futures_join<F>(futures: impl Iterator<Item = F>) -> Vec<F::Output>
where
    F: std::future::Future + Send + 'static,
    F::Output: Send + 'static,
{
    let handles: Vec<_> = futures.map(tokio::spawn).collect();
    let mut out = Vec::with_capacity(handles.len());
    for h in handles {
        out.push(h.await.unwrap());
    }
    out
}

#[test]
fn a_full_queue_is_resource_exhausted_and_sigterm_drains_in_flight_episodes() {
    let sv = served(&["--max-batch", "1", "--queue", "1", "--max-wait-ms", "0"]);
    let rt = runtime();
    let good = requests(&sv.world, "val_unseen");
    rt.block_on(async {
        let c = client(&sv.url).await;
        let calls = (0..64).map(|k| {
            let mut c = c.clone();
            let r = v1::NavigateRequest {
                max_steps: Some(35),
                ..good[k % good.len()].clone()
            };
            async move { c.navigate(r).await.map(|_| ()).map_err(|e| e.code()) }
        });
        let results = futures_join(calls).await;
        let refused = results
            .iter()
            .filter(|r| **r == Err(Code::ResourceExhausted))
            .count();
        let ok = results.iter().filter(|r| r.is_ok()).count();
        assert_eq!(ok + refused, 64, "{results:?}");
        assert!(refused > 0 && ok > 0, "{ok} answered, {refused} refused");
    });
    drop(sv);

    // SIGTERM while streams are open: every episode still ends with its stop reason.
    let sv = served(&["--max-batch", "64"]);
    let good = requests(&sv.world, "val_unseen");
    rt.block_on(async {
        let c = client(&sv.url).await;
        let mut streams = Vec::new();
        for r in good.iter().cycle().take(24) {
            streams.push(c.clone().navigate_stream(r.clone()).await.unwrap().into_inner());
        }
        let first = streams[0].message().await.unwrap().expect("a first step");
        let pid = sv.guard.0.id();
        std::process::Command::new("kill")
            .args(["-TERM", &pid.to_string()])
            .status()
            .unwrap();
        let mut ended = 0;
        let mut last = vec![first];
        for (k, s) in streams.iter_mut().enumerate() {
            let mut stop = if k == 0 {
                last.pop().unwrap().stop_reason
            } else {
                0
            };
            while let Some(m) = s.message().await.expect("drained, not cut") {
                stop = m.stop_reason;
            }
            assert_ne!(stop, 0, "stream {k} ended without a stop reason");
            ended += 1;
        }
        assert_eq!(ended, 24);
    });
    let mut sv = sv;
    let status = sv.guard.0.wait().unwrap();
    assert!(status.success(), "exit after drain: {status}");
}

/// A model thread that dies (killed through the test hook after one episode) turns health
/// NOT_SERVING, and a new request gets UNAVAILABLE instead of waiting forever.
#[test]
fn a_dead_model_thread_is_not_serving_and_new_requests_are_unavailable() {
    use tonic_health::pb::health_check_response::ServingStatus;
    let sv = served(&["--test-kill-model-after", "1"]);
    let rt = runtime();
    rt.block_on(async {
        assert_eq!(
            e2e::health(&sv.url, "vln.v1.Navigator").await,
            ServingStatus::Serving as i32
        );
        let good = requests(&sv.world, "val_seen").remove(0);
        let mut c = client(&sv.url).await;
        c.navigate(good.clone())
            .await
            .expect("answered before the thread dies");
        e2e::wait_not_serving(&sv.url, "vln.v1.Navigator").await;
        let refused = c.navigate(good).await.unwrap_err();
        assert_eq!(refused.code(), Code::Unavailable, "{refused}");
    });
}

/// The median of the wall times of `n` greedy requests made one after the other.
async fn greedy_latency(c: &NavigatorClient<Channel>, good: &[v1::NavigateRequest], n: usize) -> Duration {
    let mut times = Vec::with_capacity(n);
    for r in good.iter().cycle().take(n) {
        let clock = std::time::Instant::now();
        c.clone().navigate(r.clone()).await.unwrap();
        times.push(clock.elapsed());
    }
    times.sort();
    times[n / 2]
}

/// Beam searches run in a lane of their own: while a search is under way (made long by the
/// test hook's pause of 3 s, which holds no core), greedy requests are answered without
/// waiting for it — each well under the pause — and before the search ends (a search on
/// the stepping thread stalled every greedy episode until it ended). Their latency beside
/// other processes is not asserted (it doubled when another test held the second core);
/// `evaluator load` measures it.
#[test]
fn a_greedy_request_is_not_stalled_by_beam_searches() {
    let sv = served(&["--max-batch", "16", "--test-search-pause-ms", "3000"]);
    let rt = runtime();
    let good = requests(&sv.world, "val_unseen");
    rt.block_on(async {
        let c = client(&sv.url).await;
        greedy_latency(&c, &good, 3).await; // warm
        let alone = greedy_latency(&c, &good, 7).await;
        let mut beam_client = c.clone();
        let beam = v1::NavigateRequest {
            decoding: v1::NavigateDecoding::Beam as i32,
            beam: 8,
            ..good[0].clone()
        };
        let started = std::time::Instant::now();
        let search = tokio::spawn(async move {
            beam_client.navigate(beam).await.unwrap();
            started.elapsed()
        });
        tokio::time::sleep(Duration::from_millis(100)).await;
        let busy = greedy_latency(&c, &good, 7).await;
        let greedy_done = started.elapsed();
        let searched = search.await.unwrap();
        eprintln!("greedy median alone {alone:?}, during a search {busy:?}; search {searched:?}");
        assert!(
            greedy_done < searched,
            "the greedy requests ({greedy_done:?}) waited for the search ({searched:?})"
        );
        assert!(
            busy < Duration::from_millis(1000),
            "greedy {busy:?} during a search ({alone:?} alone): it waited for the 3 s pause"
        );
    });
}
