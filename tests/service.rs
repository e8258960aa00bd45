//! `speaker-service` as a real process on loopback, called with a real gRPC client: its
//! instructions (tokens and log-probabilities) equal the in-process speaker's for the
//! same routes, draw and checkpoint, with requests of several callers batched together;
//! bad input gets precise statuses, and 2,000 random and mutated requests never break it.

use std::path::Path;

use actor::DrawNoise;
use e2e::{start_service, train};
use model::speaker::{Decoding, RouteWalk};
use proto::v1;
use proto::v1::speaker_client::SpeakerClient;
use rand::{Rng, SeedableRng};
use sim::World;
use sim::dataset::Split;
use tonic::Code;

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

/// In-process: what `actor::speak::write_instructions` writes for `routes` under the
/// speaker side of `draw`, `batch` routes per decode.
fn in_process(
    checkpoint: &Path,
    data_dir: &Path,
    routes: &[RouteWalk],
    draw: Option<actor::EnvironmentDraw>,
    decoding: Decoding,
    batch: usize,
) -> Vec<model::speaker::Written> {
    tch::set_num_threads(1);
    let store =
        sim::features::FeatureStore::open(&sim::features::default_store_path(data_dir).unwrap()).unwrap();
    let world = World::load(data_dir).unwrap();
    let loaded =
        model::checkpoint::load_speaker(checkpoint, store.dim() as i64, tch::Device::Cpu, None).unwrap();
    let featurizer = model::batch::Featurizer::new(
        &store,
        &world,
        loaded.manifest.speaker.orientation as usize,
        tch::Device::Cpu,
    )
    .unwrap();
    let noise = draw.map_or(model::batch::FeatureNoise::Clean, |d| {
        d.speaker_noise(store.dim())
    });
    actor::speak::write_instructions(
        &loaded.speaker,
        &featurizer,
        &world,
        routes,
        &noise,
        decoding,
        batch,
    )
    .unwrap()
}

#[test]
fn instructions_equal_the_in_process_speakers_and_bad_input_is_refused_precisely() {
    let dir = tempfile::tempdir().unwrap();
    let data = e2e::tiny_world(dir.path(), "5");
    let checkpoint = train("speaker", &data, &dir.path().join("spk"), 16);
    let args = [
        "--checkpoint".to_owned(),
        s(&checkpoint),
        "--data-dir".into(),
        s(&data),
        "--max-batch".into(),
        "8".into(),
        "--max-wait-ms".into(),
        "50".into(),
    ];
    let (_guard, _lines, url) = start_service("speaker-service", &args);
    let world = World::load(&data).unwrap();
    let split = Split::load(&data, "train", &world).unwrap();
    let walks: Vec<RouteWalk> = split.routes.iter().map(RouteWalk::from).collect();
    let wire: Vec<v1::Route> = split
        .routes
        .iter()
        .map(|r| speaker_service::client::route(&world, r))
        .collect();
    assert!(wire.len() >= 20);
    let tied = actor::EnvironmentDraw {
        kind: actor::EnvDropKind::Tied,
        seed: 3,
        p: 0.4,
    };
    let untied = actor::EnvironmentDraw {
        kind: actor::EnvDropKind::Untied,
        ..tied
    };
    let rt = runtime();
    let client = rt
        .block_on(speaker_service::client::connect(&url, &Default::default()))
        .unwrap();
    // Three callers at once, two sharing a draw (one decode) and one under another.
    let request =
        |routes: &[v1::Route], draw: Option<actor::EnvironmentDraw>, decoding: v1::SpeakDecoding, beam| {
            v1::SpeakRequest {
                routes: routes.to_vec(),
                draw: draw.as_ref().map(proto::draw_to_wire),
                decoding: decoding as i32,
                temperature: 0.7,
                seed: 9,
                beam,
                isolated: false,
            }
        };
    let isolated = |r: v1::SpeakRequest| v1::SpeakRequest { isolated: true, ..r };
    let calls = vec![
        request(&wire[0..5], Some(tied), v1::SpeakDecoding::Greedy, 0),
        request(&wire[5..12], Some(tied), v1::SpeakDecoding::Greedy, 0),
        request(&wire[12..20], Some(untied), v1::SpeakDecoding::Greedy, 0),
        request(&wire[0..6], None, v1::SpeakDecoding::Beam, 3),
        request(&wire[6..9], None, v1::SpeakDecoding::Beam, 3),
        request(&wire[0..11], Some(tied), v1::SpeakDecoding::Sample, 0),
        isolated(request(&wire[5..12], Some(tied), v1::SpeakDecoding::Greedy, 0)),
        isolated(request(&wire[12..20], Some(untied), v1::SpeakDecoding::Greedy, 0)),
        isolated(request(&wire[6..9], None, v1::SpeakDecoding::Beam, 3)),
    ];
    let replies: Vec<v1::SpeakReply> = rt.block_on(async {
        let handles: Vec<_> = calls
            .iter()
            .map(|r| {
                let mut c = client.clone();
                let r = r.clone();
                tokio::spawn(async move { c.speak(r).await.unwrap().into_inner() })
            })
            .collect();
        let mut out = Vec::new();
        for h in handles {
            out.push(h.await.unwrap());
        }
        out
    });
    let expect = [
        (0..5, Some(tied), Decoding::Greedy),
        (5..12, Some(tied), Decoding::Greedy),
        (12..20, Some(untied), Decoding::Greedy),
        (0..6, None, Decoding::Beam(3)),
        (6..9, None, Decoding::Beam(3)),
        (
            0..11,
            Some(tied),
            Decoding::Sample {
                temperature: 0.7,
                seed: 9,
            },
        ),
        (5..12, Some(tied), Decoding::Greedy),
        (12..20, Some(untied), Decoding::Greedy),
        (6..9, None, Decoding::Beam(3)),
    ];
    let vocab = model::checkpoint::read_speaker_manifest(&checkpoint)
        .unwrap()
        .vocab;
    for (((range, draw, decoding), reply), call) in expect.into_iter().zip(&replies).zip(&calls) {
        // Isolated and sampled requests are decoded alone, chunked at --max-batch (8):
        // bit for bit the in-process speaker's. Joined ones write the same words.
        let want = in_process(&checkpoint, &data, &walks[range.clone()], draw, decoding, 8);
        let exact = call.isolated || matches!(decoding, Decoding::Sample { .. });
        assert_eq!(reply.instructions.len(), want.len());
        assert!(!reply.model_version.is_empty());
        for (got, w) in reply.instructions.iter().zip(&want) {
            assert_eq!(got.tokens, w.tokens, "{range:?} {decoding:?}");
            assert_eq!(got.text, actor::speak::text(&vocab, &w.tokens));
            if exact {
                assert_eq!(
                    got.log_prob.to_bits(),
                    w.log_prob.to_bits(),
                    "{range:?} {decoding:?}: log-probability"
                );
            } else {
                let gap = (got.log_prob - w.log_prob).abs();
                assert!(
                    gap <= 1e-4 * w.log_prob.abs().max(1.0),
                    "{range:?} {decoding:?}: {gap}"
                );
            }
        }
    }
    // A draw changes what the speaker is shown, so (with this checkpoint) what it writes.
    let clean = in_process(&checkpoint, &data, &walks[0..5], None, Decoding::Greedy, 8);
    let lp = |w: &[model::speaker::Written]| w.iter().map(|x| x.log_prob).collect::<Vec<_>>();
    assert_ne!(
        lp(&clean),
        replies[0]
            .instructions
            .iter()
            .map(|i| i.log_prob)
            .collect::<Vec<_>>()
    );

    rt.block_on(async {
        let mut c: SpeakerClient<_> = client.clone();
        let good = request(&wire[0..2], Some(tied), v1::SpeakDecoding::Greedy, 0);
        let mut bad_walk = wire[0].clone();
        bad_walk.path = vec![bad_walk.path[0].clone(), bad_walk.path[0].clone()];
        let far = split
            .routes
            .iter()
            .find(|r| r.scan == split.routes[0].scan && r.path.len() > 3)
            .unwrap();
        let mut jump = speaker_service::client::route(&world, far);
        jump.path.remove(1);
        let cases: Vec<(v1::SpeakRequest, Code, &str)> = vec![
            (
                v1::SpeakRequest {
                    routes: vec![],
                    ..good.clone()
                },
                Code::InvalidArgument,
                "routes",
            ),
            (
                v1::SpeakRequest {
                    routes: vec![wire[0].clone(); 33],
                    ..good.clone()
                },
                Code::InvalidArgument,
                "--max-batch",
            ),
            (
                v1::SpeakRequest {
                    routes: vec![v1::Route {
                        scan: "nowhere".into(),
                        ..wire[0].clone()
                    }],
                    ..good.clone()
                },
                Code::NotFound,
                "routes[0].scan",
            ),
            (
                v1::SpeakRequest {
                    routes: vec![
                        wire[1].clone(),
                        v1::Route {
                            path: vec!["ffff".into()],
                            ..wire[0].clone()
                        },
                    ],
                    ..good.clone()
                },
                Code::NotFound,
                "routes[1].path[0]",
            ),
            (
                v1::SpeakRequest {
                    routes: vec![v1::Route {
                        path: vec![],
                        ..wire[0].clone()
                    }],
                    ..good.clone()
                },
                Code::InvalidArgument,
                "routes[0].path",
            ),
            (
                v1::SpeakRequest {
                    routes: vec![jump],
                    ..good.clone()
                },
                Code::InvalidArgument,
                "walk",
            ),
            (
                v1::SpeakRequest {
                    routes: vec![v1::Route {
                        heading: f64::NAN,
                        ..wire[0].clone()
                    }],
                    ..good.clone()
                },
                Code::InvalidArgument,
                "heading",
            ),
            (
                v1::SpeakRequest {
                    draw: Some(v1::EnvironmentDraw {
                        kind: 1,
                        seed: 0,
                        p: 1.0,
                    }),
                    ..good.clone()
                },
                Code::InvalidArgument,
                "draw.p",
            ),
            (
                v1::SpeakRequest {
                    draw: Some(v1::EnvironmentDraw {
                        kind: 1,
                        seed: 0,
                        p: -0.1,
                    }),
                    ..good.clone()
                },
                Code::InvalidArgument,
                "draw.p",
            ),
            (
                v1::SpeakRequest {
                    draw: Some(v1::EnvironmentDraw {
                        kind: 0,
                        seed: 0,
                        p: 0.4,
                    }),
                    ..good.clone()
                },
                Code::InvalidArgument,
                "draw.kind",
            ),
            (
                v1::SpeakRequest {
                    decoding: v1::SpeakDecoding::Sample as i32,
                    temperature: 0.0,
                    ..good.clone()
                },
                Code::InvalidArgument,
                "temperature",
            ),
            (
                v1::SpeakRequest {
                    decoding: v1::SpeakDecoding::Beam as i32,
                    beam: 0,
                    ..good.clone()
                },
                Code::InvalidArgument,
                "beam",
            ),
            (
                v1::SpeakRequest {
                    decoding: 42,
                    ..good.clone()
                },
                Code::InvalidArgument,
                "decoding",
            ),
        ];
        for (r, code, field) in cases {
            let e = c.speak(r.clone()).await.unwrap_err();
            assert_eq!(e.code(), code, "{r:?}: {e:?}");
            assert!(
                e.message().contains(field),
                "{:?} does not name {field}",
                e.message()
            );
        }
        // A repeated viewpoint is no walk either (no edge from a viewpoint to itself).
        let e = c
            .speak(v1::SpeakRequest {
                routes: vec![bad_walk],
                ..good.clone()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");

        // 2,000 random and mutated requests: each a valid answer or a precise status.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut answered = 0;
        for round in 0..(2000 / 25) {
            let handles: Vec<_> = (0..25)
                .map(|_| {
                    let n = rng.random_range(0..6);
                    let mut routes: Vec<v1::Route> = (0..n)
                        .map(|_| wire[rng.random_range(0..wire.len())].clone())
                        .collect();
                    for r in routes.iter_mut() {
                        match rng.random_range(0..8) {
                            0 => {
                                r.scan = ["", "synth001", "synth002", "x\u{0}"][rng.random_range(0..4)].into()
                            }
                            1 if !r.path.is_empty() => {
                                let k = rng.random_range(0..r.path.len());
                                r.path[k] = format!("{:x}", rng.random::<u64>());
                            }
                            2 => r.path.reverse(),
                            3 => {
                                let k = rng.random_range(0..=r.path.len());
                                r.path.truncate(k)
                            }
                            4 => r.heading = [f64::NAN, 1e308, -3.0, f64::INFINITY][rng.random_range(0..4)],
                            5 => {
                                let extra = r.path.clone();
                                r.path.extend(extra.into_iter().rev().skip(1));
                            }
                            _ => {}
                        }
                    }
                    let req = v1::SpeakRequest {
                        routes,
                        draw: match rng.random_range(0..4) {
                            0 => None,
                            _ => Some(v1::EnvironmentDraw {
                                kind: rng.random_range(-1..6),
                                seed: rng.random(),
                                p: [0.0, 0.4, 0.99, 1.0, -0.5, f64::NAN][rng.random_range(0..6)],
                            }),
                        },
                        decoding: rng.random_range(-1..5),
                        temperature: [0.0, 0.5, 1.0, f64::NAN, -1.0][rng.random_range(0..5)],
                        seed: rng.random(),
                        beam: rng.random_range(0..40),
                        isolated: rng.random(),
                    };
                    let mut c = c.clone();
                    tokio::spawn(async move { (c.speak(req.clone()).await, req) })
                })
                .collect();
            for h in handles {
                let (result, req) = h.await.unwrap();
                match result {
                    Ok(reply) => {
                        let reply = reply.into_inner();
                        assert_eq!(reply.instructions.len(), req.routes.len(), "round {round}");
                        for i in &reply.instructions {
                            assert!(i.log_prob.is_finite() && i.log_prob <= 0.0, "{i:?}");
                            assert!(i.tokens.len() <= 120);
                        }
                        answered += 1;
                    }
                    Err(e) => {
                        assert!(
                            matches!(
                                e.code(),
                                Code::NotFound | Code::InvalidArgument | Code::ResourceExhausted
                            ),
                            "{req:?}: {e:?}"
                        );
                        assert!(!e.message().is_empty());
                    }
                }
            }
        }
        assert!(answered > 100, "only {answered} of 2000 answered");
        // Still serving, and still the same: an isolated request bit for bit (a joined one,
        // like calls[0], may have shared its first decode with other callers' routes, which
        // moves its log-probabilities in the last bits).
        assert!(calls[6].isolated);
        let again = c.speak(calls[6].clone()).await.unwrap().into_inner();
        assert_eq!(again, replies[6]);
        // Health.
        let channel = tonic::transport::Endpoint::from_shared(url.clone())
            .unwrap()
            .connect()
            .await
            .unwrap();
        let h = tonic_health::pb::health_client::HealthClient::new(channel)
            .check(tonic_health::pb::HealthCheckRequest {
                service: "vln.v1.Speaker".into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            h.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );
    });
}

#[test]
fn the_client_writes_the_file_evaluator_speak_writes() {
    let dir = tempfile::tempdir().unwrap();
    let data = e2e::tiny_world(dir.path(), "6");
    let checkpoint = train("speaker", &data, &dir.path().join("spk"), 8);
    let (_guard, _lines, url) = start_service(
        "speaker-service",
        &[
            "--checkpoint".to_owned(),
            s(&checkpoint),
            "--data-dir".into(),
            s(&data),
        ],
    );
    let remote = dir.path().join("remote.json");
    let local = dir.path().join("local.json");
    let through = e2e::run_ok(
        "speaker-service",
        &[
            "speak",
            "--endpoint",
            &url,
            "--data-dir",
            &s(&data),
            "--split",
            "val_unseen",
            "--envdrop-seed",
            "4",
            "--per-request",
            "2",
            "--json",
            "--out",
            &s(&remote),
        ]
        .map(String::from),
    );
    let here = e2e::run_ok(
        "evaluator",
        &[
            "speak",
            "--checkpoint",
            &s(&checkpoint),
            "--data-dir",
            &s(&data),
            "--split",
            "val_unseen",
            "--envdrop-seed",
            "4",
            "--threads",
            "1",
            "--json",
            "--out",
            &s(&local),
        ]
        .map(String::from),
    );
    assert_eq!(std::fs::read(&remote).unwrap(), std::fs::read(&local).unwrap());
    let parse = |o: &std::process::Output| serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap();
    assert_eq!(parse(&through), parse(&here));
}

/// A model thread that dies (killed through the test hook after one request) turns health
/// NOT_SERVING, and a new request gets UNAVAILABLE instead of waiting forever.
#[test]
fn a_dead_model_thread_is_not_serving_and_new_requests_are_unavailable() {
    use tonic_health::pb::health_check_response::ServingStatus;
    let dir = tempfile::tempdir().unwrap();
    let data = e2e::tiny_world(dir.path(), "5");
    let checkpoint = train("speaker", &data, &dir.path().join("spk"), 4);
    let args = [
        "--checkpoint".to_owned(),
        s(&checkpoint),
        "--data-dir".into(),
        s(&data),
        "--test-kill-model-after".into(),
        "1".into(),
    ];
    let (_guard, _lines, url) = start_service("speaker-service", &args);
    let world = World::load(&data).unwrap();
    let split = Split::load(&data, "train", &world).unwrap();
    let request = v1::SpeakRequest {
        routes: vec![speaker_service::client::route(&world, &split.routes[0])],
        ..Default::default()
    };
    let rt = runtime();
    rt.block_on(async {
        assert_eq!(
            e2e::health(&url, "vln.v1.Speaker").await,
            ServingStatus::Serving as i32
        );
        let mut c = SpeakerClient::connect(url.clone()).await.unwrap();
        c.speak(request.clone())
            .await
            .expect("answered before the thread dies");
        e2e::wait_not_serving(&url, "vln.v1.Speaker").await;
        let refused = c.speak(request).await.unwrap_err();
        assert_eq!(refused.code(), tonic::Code::Unavailable, "{refused}");
    });
}
