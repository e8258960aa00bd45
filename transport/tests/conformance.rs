//! One suite, every transport: the in-process link and gRPC on loopback, each against a
//! real learner-side `Intake` (and, for gRPC, a real server).

use std::sync::Arc;
use std::time::Duration;

use actor::{EpisodeRecord, Feedback, RolloutSeeds, Trajectory};
use tch::{Device, Kind, Tensor, nn};
use transport::grpc::GrpcLink;
use transport::inproc::InProcLink;
use transport::iox::{HEADER, error_body, error_of, frame, kind, unframe};
use transport::{ActorLink, Hello, Intake, LinkError, OrderEpisode, RunInfo, Snapshot, WorkOrder};

fn info() -> RunInfo {
    RunInfo {
        run: "run-1".into(),
        dataset_hash: "d1".into(),
        feature_hash: "f1".into(),
        config_json: "{}".into(),
    }
}

fn hello(dataset: &str) -> Hello {
    Hello {
        name: "test".into(),
        threads: 1,
        capabilities: vec!["il".into()],
        dataset_hash: dataset.into(),
        feature_hash: "f1".into(),
    }
}

fn order(id: u64) -> WorkOrder {
    WorkOrder {
        id,
        policy_version: 0,
        feedback: Feedback::Teacher,
        slot: 0,
        seed: id * 7,
        environment: None,
        episodes: vec![OrderEpisode {
            instr_id: format!("e{id}"),
            scan: "s".into(),
            start: "a".into(),
            goal: "b".into(),
            heading: 0.5,
            tokens: vec![1, 2, 3],
            // Odd orders are back translation's: a route, instructions from the speaker.
            path: if id % 2 == 1 {
                vec!["a".into(), "b".into()]
            } else {
                Vec::new()
            },
        }],
        speak: id % 2 == 1,
    }
}

fn record(o: &WorkOrder) -> Trajectory {
    Trajectory {
        actor: o.slot,
        policy_version: o.policy_version,
        feedback: o.feedback,
        train: true,
        seeds: RolloutSeeds::derive(o.seed),
        environment: None,
        episodes: vec![EpisodeRecord {
            instr_id: o.episodes[0].instr_id.clone(),
            scan: "s".into(),
            start: "a".into(),
            goal: "b".into(),
            heading: 0.5,
            tokens: vec![1, 2, 3],
            actions: vec![1, 0],
            log_probs: vec![-0.5, -0.25],
            rewards: vec![1.0, 3.0],
            bootstrap: 0.0,
            success: true,
        }],
    }
}

/// The learner's server, kept alive for the test, and how to reach it.
enum Server {
    None,
    Grpc(transport::grpc::Server),
    Iox(transport::iox::IoxServer),
}

type Connect = fn(&Arc<Intake>) -> (Box<dyn ActorLink>, Server);

fn inproc(intake: &Arc<Intake>) -> (Box<dyn ActorLink>, Server) {
    (Box::new(InProcLink::new(Arc::clone(intake))), Server::None)
}

fn grpc(intake: &Arc<Intake>) -> (Box<dyn ActorLink>, Server) {
    let server = transport::grpc::serve(
        Arc::clone(intake),
        "127.0.0.1:0".parse().unwrap(),
        &Default::default(),
    )
    .unwrap();
    let link = GrpcLink::new(&format!("grpc://{}", server.addr), &Default::default()).unwrap();
    (Box::new(link), Server::Grpc(server))
}

fn iox(intake: &Arc<Intake>) -> (Box<dyn ActorLink>, Server) {
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let name = format!(
        "conformance-{}-{}",
        std::process::id(),
        NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    );
    let server = transport::iox::serve(Arc::clone(intake), &name).unwrap();
    let link = transport::iox::IoxLink::new(&name).unwrap();
    (Box::new(link), Server::Iox(server))
}

const TRANSPORTS: [(&str, Connect); 3] = [("inproc", inproc), ("grpc", grpc), ("iox", iox)];

/// A second link to the same learner (another actor process).
fn another(intake: &Arc<Intake>, server: &Server) -> Box<dyn ActorLink> {
    match server {
        Server::Grpc(s) => {
            Box::new(GrpcLink::new(&format!("grpc://{}", s.addr), &Default::default()).unwrap())
        }
        Server::Iox(s) => Box::new(transport::iox::IoxLink::new(&s.name).unwrap()),
        Server::None => Box::new(InProcLink::new(Arc::clone(intake))),
    }
}

#[test]
fn registration_checks_the_hashes_and_names_both() {
    for (name, connect) in TRANSPORTS {
        let intake = Arc::new(Intake::new(info(), Duration::from_secs(30)));
        let (mut link, _server) = connect(&intake);
        let err = link.register(&hello("other")).unwrap_err();
        let LinkError::Refused(message) = err else {
            panic!("{name}: {err:?}")
        };
        assert!(
            message.contains("other") && message.contains("d1"),
            "{name}: {message}"
        );
        let w = link.register(&hello("d1")).unwrap();
        assert_eq!(w.run, "run-1", "{name}");
        assert_eq!(intake.stats().refused, 1, "{name}");
    }
}

#[test]
fn orders_come_in_order_and_each_record_is_applied_once() {
    for (name, connect) in TRANSPORTS {
        let intake = Arc::new(Intake::new(info(), Duration::from_secs(30)));
        let (mut link, _server) = connect(&intake);
        link.register(&hello("d1")).unwrap();
        assert_eq!(
            link.next_order(Duration::from_millis(10)).unwrap(),
            None,
            "{name}: nothing queued"
        );
        intake.dispatch((1..=3).map(order));
        for id in 1..=3 {
            let o = link
                .next_order(Duration::from_secs(1))
                .unwrap()
                .expect("an order");
            assert_eq!(o, order(id), "{name}: FIFO, and the order survives the wire");
            assert!(!link.submit(o.id, &record(&o)).unwrap(), "{name}");
        }
        for id in 1..=3 {
            let a = intake.next_arrival(Duration::from_secs(1)).expect("an arrival");
            assert_eq!(a.order.id, id, "{name}");
            assert_eq!(
                a.trajectory,
                record(&order(id)),
                "{name}: the record survives the wire"
            );
        }
        // A second submission of an answered order is a duplicate and arrives nowhere.
        assert!(link.submit(2, &record(&order(2))).unwrap(), "{name}");
        assert!(intake.next_arrival(Duration::from_millis(50)).is_none(), "{name}");
        assert_eq!(intake.stats().duplicates, 1, "{name}");
        // Over a wire, the submissions' bytes are counted (the in-process link has none).
        let bytes = intake.stats().record_bytes;
        assert_eq!(bytes > 0, name != "inproc", "{name}: {bytes} record bytes");
    }
}

#[test]
fn an_order_whose_actor_disappears_goes_to_another() {
    for (name, connect) in TRANSPORTS {
        let intake = Arc::new(Intake::new(info(), Duration::from_millis(200)));
        let (mut first, server) = connect(&intake);
        first.register(&hello("d1")).unwrap();
        intake.dispatch([order(9)]);
        let o = first.next_order(Duration::from_secs(1)).unwrap().unwrap();
        drop(first); // the actor dies holding the order
        let mut second = another(&intake, &server);
        second.register(&hello("d1")).unwrap();
        assert_eq!(
            second.next_order(Duration::from_millis(20)).unwrap(),
            None,
            "{name}: still assigned"
        );
        std::thread::sleep(Duration::from_millis(250));
        assert_eq!(intake.reassign_expired(), vec![(9, 0)], "{name}");
        let again = second.next_order(Duration::from_secs(1)).unwrap().unwrap();
        assert_eq!(again, o, "{name}: the same order, the same seeds");
        assert!(!second.submit(9, &record(&again)).unwrap(), "{name}");
        assert_eq!(
            intake.next_arrival(Duration::from_secs(1)).unwrap().actor,
            1,
            "{name}"
        );
    }
}

#[test]
fn a_snapshot_larger_than_a_chunk_arrives_whole() {
    let vs = nn::VarStore::new(Device::Cpu);
    let root = vs.root();
    // 3 MB: more than one gRPC chunk.
    let big = root.var("big", &[750_000], nn::Init::Uniform { lo: -1.0, up: 1.0 });
    let small = root.var("small", &[3, 4], nn::Init::Uniform { lo: -1.0, up: 1.0 });
    let snapshot = Snapshot::of(&vs, 5);
    assert!(snapshot.len() > 3 * transport::grpc::CHUNK / 2);
    for (name, connect) in TRANSPORTS {
        let intake = Arc::new(Intake::new(info(), Duration::from_secs(30)));
        let (mut link, _server) = connect(&intake);
        link.register(&hello("d1")).unwrap();
        assert!(link.snapshot(0).unwrap().is_none(), "{name}: none published yet");
        intake.publish(snapshot.clone());
        assert!(link.snapshot(6).unwrap().is_none(), "{name}: not that new yet");
        let got = link.snapshot(5).unwrap().expect("a snapshot");
        assert_eq!(got.version, 5, "{name}");
        assert_eq!(got.bytes, snapshot.blob.as_slice(), "{name}");
        let other = nn::VarStore::new(Device::Cpu);
        let b = other.root().var("big", &[750_000], nn::Init::Const(0.0));
        let s = other.root().var("small", &[3, 4], nn::Init::Const(0.0));
        got.load_into(&other).unwrap();
        assert!(b.equal(&big) && s.equal(&small), "{name}: loaded bit for bit");
        // A model of another shape is refused, naming the variable.
        let wrong = nn::VarStore::new(Device::Cpu);
        let _ = wrong.root().var("small", &[4, 3], nn::Init::Const(0.0));
        let _ = wrong.root().var("big", &[750_000], nn::Init::Const(0.0));
        let err = got.load_into(&wrong).unwrap_err().to_string();
        assert!(err.contains("small"), "{name}: {err}");
        let _ = Tensor::zeros([1], (Kind::Float, Device::Cpu));
    }
}

#[test]
fn a_restarted_learner_is_noticed_and_a_finished_run_ends_the_actor() {
    for (name, connect) in TRANSPORTS {
        let intake = Arc::new(Intake::new(info(), Duration::from_secs(30)));
        let (mut link, _server) = connect(&intake);
        // No registration yet, or a registration with another run: register again.
        assert_eq!(
            link.next_order(Duration::from_millis(10)),
            Err(LinkError::StaleRun),
            "{name}"
        );
        link.register(&hello("d1")).unwrap();
        intake.close();
        assert_eq!(
            link.next_order(Duration::from_millis(10)),
            Err(LinkError::Finished),
            "{name}"
        );
        assert_eq!(link.register(&hello("d1")), Err(LinkError::Finished), "{name}");
    }
}

#[test]
fn an_unreachable_learner_is_unavailable_not_fatal() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut link = GrpcLink::new(&format!("grpc://127.0.0.1:{port}"), &Default::default()).unwrap();
    assert!(matches!(
        link.register(&hello("d1")),
        Err(LinkError::Unavailable(_))
    ));
}

/// A snapshot request names the run its actor registered with: over the wire, another
/// run's (a restarted learner's, or none) is NOT_FOUND, the registered one is served.
#[test]
fn a_snapshot_request_from_another_run_is_refused() {
    use proto::v1;
    let intake = Arc::new(Intake::new(info(), Duration::from_secs(30)));
    let server = transport::grpc::serve(
        Arc::clone(&intake),
        "127.0.0.1:0".parse().unwrap(),
        &Default::default(),
    )
    .unwrap();
    let vs = nn::VarStore::new(Device::Cpu);
    let _ = vs.root().var("w", &[3], nn::Init::Const(1.0));
    intake.publish(Snapshot::of(&vs, 0));
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        let mut client = v1::rollout_client::RolloutClient::connect(format!("http://{}", server.addr))
            .await
            .unwrap();
        let welcome = client
            .register(v1::RegisterRequest::from(&hello("d1")))
            .await
            .unwrap()
            .into_inner();
        for run in ["", "run-0"] {
            let request = v1::SnapshotRequest {
                actor_id: welcome.actor_id,
                min_version: 0,
                run: run.into(),
            };
            let Err(status) = client.get_snapshot(request).await else {
                panic!("run {run:?}: served");
            };
            assert_eq!(status.code(), tonic::Code::NotFound, "run {run:?}: {status}");
        }
        assert_eq!(
            intake.stats().stale,
            2,
            "each refused request of another run is counted"
        );
        let request = v1::SnapshotRequest {
            actor_id: welcome.actor_id,
            min_version: 0,
            run: welcome.run.clone(),
        };
        let mut stream = client.get_snapshot(request).await.unwrap().into_inner();
        let chunk = stream.message().await.unwrap().expect("a chunk");
        assert_eq!(chunk.version, 0);
    });
}

/// The iceoryx2 link's framing: a frame round-trips, a short or foreign one is refused by
/// what is wrong with it, and every link error survives an ERROR reply.
#[test]
fn frames_round_trip_and_bad_ones_are_named() {
    let f = frame(kind::SUBMIT, 42, b"body");
    assert_eq!(f.len(), HEADER + 4);
    assert_eq!(unframe(&f).unwrap(), (kind::SUBMIT, 42, &b"body"[..]));
    assert!(unframe(&f[..10]).unwrap_err().contains("not a framed message"));
    let mut short = f.clone();
    short.truncate(HEADER + 2);
    assert!(unframe(&short).unwrap_err().contains("past the end"));
    for e in [
        LinkError::Refused("x".into()),
        LinkError::StaleRun,
        LinkError::Invalid("y".into()),
        LinkError::Finished,
        LinkError::Unavailable("z".into()),
    ] {
        assert_eq!(error_of(&error_body(&e)), e);
    }
}
