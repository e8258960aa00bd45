//! Records from other processes are untrusted: a learner iteration served over gRPC on
//! loopback, and an actor in the test that answers its orders with bad records first.
//! Each is dropped and counted, its order goes out again, and the iteration computes
//! exactly the in-process loss.

use std::time::Duration;

use actor::{Policy, RolloutTimings, Trajectory};
use learner::settings::{Distributed, Transport};
use learner::{Mix, Mode, ORIENTATION, Trainer};
use model::batch::Featurizer;
use model::rmsprop::RmsProp;
use model::{Follower, FollowerConfig, Vocab};
use sim::dataset::Split;
use sim::env::EnvConfig;
use sim::features::FeatureStore;
use sim::{BatchEnv, World};
use tch::{Device, nn};
use transport::grpc::GrpcLink;
use transport::{ActorLink, Hello};

type Mutation = (&'static str, fn(&mut Trajectory));

fn mutations() -> Vec<Mutation> {
    vec![
        ("action", |t| t.episodes[0].actions[0] = 200),
        ("ends on a move", |t| {
            let e = t
                .episodes
                .iter_mut()
                .find(|e| e.actions.len() >= 2)
                .expect("a long episode");
            e.actions.pop();
            e.log_probs.pop();
            e.rewards.pop();
        }),
        ("log_probs", |t| t.episodes[1].log_probs[0] = f32::NAN),
        ("rewards", |t| t.episodes[0].rewards[0] = f32::INFINITY),
        ("reward count", |t| {
            t.episodes[0].rewards.pop();
        }),
        ("from the future", |t| t.policy_version = 99),
        ("seeds", |t| t.seeds.model ^= 1),
        ("instr_id", |t| t.episodes[0].instr_id.push('x')),
        ("scan", |t| t.episodes[0].scan = "nowhere".into()),
        ("episode count", |t| {
            t.episodes.pop();
        }),
    ]
}

#[test]
fn bad_records_are_dropped_counted_and_their_orders_redone() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let config = sim::synth::SynthConfig {
        seed: 5,
        buildings: 1,
        unseen_buildings: 0,
        feature_dim: 16,
        train_routes_per_building: 8,
        val_seen_routes_per_building: 0,
        val_unseen_routes_per_building: 0,
        aug_routes_per_building: 0,
        ..Default::default()
    };
    sim::synth::write_world(&config, dir.path()).unwrap();
    let world = World::load(dir.path()).unwrap();
    let features = dir.path().join("features/default.r2rf");
    let store = FeatureStore::open(&features).unwrap();
    let split = Split::load(dir.path(), "train", &world).unwrap();
    let vocab = Vocab::build(split.episodes.iter().map(|e| e.instruction.as_str()), 1);
    let mut follower_config = FollowerConfig::paper(vocab.len() as i64, 16);
    (follower_config.hidden, follower_config.encoder_hidden) = (32, 16);
    let mix = Mix {
        mode: Mode::Ilrl,
        batch: 6,
        lambda: 0.2,
        aug_lambda: 0.0,
    };
    let trainer = |vs: &nn::VarStore| {
        tch::manual_seed(11);
        let follower = Follower::new(&vs.root(), follower_config.clone());
        let featurizer = Featurizer::new(&store, &world, ORIENTATION, Device::Cpu).unwrap();
        Trainer::new(
            &world,
            featurizer,
            follower,
            &vocab,
            EnvConfig::default(),
            Mode::Ilrl,
            split.episodes.len(),
            3,
        )
    };

    // The in-process iteration.
    let vs_local = nn::VarStore::new(Device::Cpu);
    let mut local = trainer(&vs_local);
    let mut opt = RmsProp::new(vs_local.variables(), 1e-4);
    let expected = local.iteration(&mut opt, &split, mix, 1, 0, &mut 0.0).unwrap();

    // The same iteration with its rollouts over gRPC.
    let vs = nn::VarStore::new(Device::Cpu);
    let mut remote = trainer(&vs);
    let mut variables: Vec<_> = vs.variables().into_iter().collect();
    variables.sort_by(|a, b| a.0.cmp(&b.0));
    let d = Distributed {
        actors: 0,
        transport: Transport::Grpc,
        listen: "127.0.0.1:0".parse().unwrap(),
        listen_given: true,
        actor_threads: 1,
        actor_timeout: Duration::from_secs(30),
        max_lag: None,
        iox_name: None,
        speaker_endpoint: None,
        security: Default::default(),
    };
    let info = transport::RunInfo {
        run: "test".into(),
        dataset_hash: transport::fingerprint::world_hash(&world),
        feature_hash: transport::fingerprint::store_hash(&store),
        config_json: "{}".into(),
    };
    remote.use_remote(learner::remote::Remote::start(&d, info, variables, dir.path(), &features).unwrap());
    let url = format!(
        "grpc://{}",
        remote.remote().unwrap().server.as_ref().unwrap().addr
    );
    let mut opt = RmsProp::new(vs.variables(), 1e-4);
    let bad = mutations();
    let (report, duplicate) = std::thread::scope(|scope| {
        let world = &world;
        let store = &store;
        let bad = &bad;
        let follower_config = follower_config.clone();
        let actor = scope.spawn(move || {
            tch::set_num_threads(1);
            let mut link = GrpcLink::new(&url, &Default::default()).unwrap();
            link.register(&Hello {
                name: "mischief".into(),
                threads: 1,
                capabilities: vec![],
                dataset_hash: transport::fingerprint::world_hash(world),
                feature_hash: transport::fingerprint::store_hash(store),
            })
            .unwrap();
            let vs = nn::VarStore::new(Device::Cpu);
            let follower = Follower::new(&vs.root(), follower_config);
            let featurizer = Featurizer::new(store, world, ORIENTATION, Device::Cpu).unwrap();
            let vocab = Vocab::from_words(Vec::new());
            let mut env = BatchEnv::new(world, EnvConfig::default());
            let mut next_bad = 0;
            let mut answered = 0;
            let mut duplicate = false;
            while answered < 2 {
                let Some(order) = link.next_order(Duration::from_secs(5)).unwrap() else {
                    continue;
                };
                link.snapshot(order.policy_version)
                    .unwrap()
                    .unwrap()
                    .load_into(&vs)
                    .unwrap();
                let inputs = transport::worker::order_inputs(world, &order).unwrap();
                let policy = Policy {
                    follower: &follower,
                    featurizer: &featurizer,
                    vocab: &vocab,
                };
                let spec = transport::worker::order_spec(&order, order.policy_version);
                let rollout = tch::no_grad(|| {
                    actor::rollout(policy, &mut env, &inputs, spec, &mut RolloutTimings::default())
                });
                let mut t = rollout.trajectory;
                if let Some((_, mutate)) = bad.get(next_bad) {
                    mutate(&mut t);
                    next_bad += 1;
                    assert!(!link.submit(order.id, &t).unwrap());
                } else {
                    assert!(!link.submit(order.id, &t).unwrap());
                    answered += 1;
                    if answered == 2 {
                        duplicate = link.submit(order.id, &t).unwrap();
                    }
                }
            }
            duplicate
        });
        let report = remote.iteration(&mut opt, &split, mix, 1, 0, &mut 0.0).unwrap();
        (report, actor.join().unwrap())
    });
    let stats = remote.remote().unwrap().stats;
    assert_eq!(
        stats.rejected,
        bad.len() as u64,
        "every bad record dropped and counted"
    );
    assert_eq!(stats.applied, 2);
    assert!(
        duplicate,
        "a second submission of an applied order is a duplicate"
    );
    assert_eq!(
        report.loss.to_bits(),
        expected.loss.to_bits(),
        "the iteration over gRPC computes the in-process loss"
    );
    assert_eq!(report.episodes, expected.episodes);
    let after_local: Vec<_> = {
        let mut v: Vec<_> = vs_local.variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let vars = vs.variables();
    for (name, t) in after_local {
        assert!(t.equal(&vars[&name]), "{name}: the step is the in-process step");
    }
}
