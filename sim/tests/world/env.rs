use sim::ViewIndex;
use sim::dataset::Split;
use sim::env::{Action, BatchEnv, EnvConfig, EnvError, EpisodeStart, RewardKind};

use crate::fixture::{self, A, C, D, E};

fn teacher(env: &BatchEnv) -> Vec<Action> {
    env.observations().iter().map(|o| o.teacher_action()).collect()
}

/// E→A→C→D with the teacher: rewards are the distance decreases 3, 2.5, 2√2, then +3.
#[test]
fn teacher_walk_rewards_and_trajectory_by_hand() {
    let (dir, world) = fixture::dataset();
    let split = Split::load(dir.path(), "val_seen", &world).unwrap();
    let episode = &split.episodes[0];
    assert_eq!(episode.instr_id, "1_0");
    let mut env = BatchEnv::new(&world, EnvConfig::default());
    let obs = env.reset([EpisodeStart::from(episode)]).unwrap()[0];
    assert_eq!(obs.view, ViewIndex(15), "heading 1.6 rad snaps to 90°");
    assert_eq!(obs.teacher, 0, "E's only candidate is A");
    assert!((obs.distance - (3.0 + 2.5 + 8f64.sqrt())).abs() < 1e-12);
    let expected_rewards = [3.0f32, 2.5, 8f32.sqrt()];
    for (step, want) in expected_rewards.iter().enumerate() {
        let actions = teacher(&env);
        env.step(&actions).unwrap();
        assert!(
            (env.rewards()[0] - want).abs() < 1e-6,
            "step {step}: reward {} want {want}",
            env.rewards()[0]
        );
    }
    let at_goal = env.observations()[0];
    assert_eq!(fixture::ids(&world, &[at_goal.viewpoint]), [D]);
    assert_eq!(
        at_goal.teacher, at_goal.candidate_count,
        "teacher stops at the goal"
    );
    assert_eq!(at_goal.view, ViewIndex(24), "D was taken from C's view 24");
    env.step(&teacher(&env)).unwrap();
    assert_eq!(env.rewards()[0], 3.0);
    assert!(env.all_done() && env.stopped(0));
    let trajectory = env.trajectory(0);
    let ids: Vec<u32> = trajectory.iter().map(|p| p.viewpoint).collect();
    assert_eq!(fixture::ids(&world, &ids), [E, A, C, D]);
    let angles: Vec<(f64, f64)> = trajectory.iter().map(|p| (p.heading, p.elevation)).collect();
    use std::f64::consts::PI;
    assert_eq!(
        angles,
        [
            (PI / 2.0, 0.0),
            (PI / 2.0, 0.0),
            (2.0 * PI / 6.0, 0.0),
            (0.0, PI / 6.0)
        ]
    );
    // Finished episodes ignore actions and earn nothing.
    env.step(&[Action::Stop]).unwrap();
    assert_eq!(env.rewards()[0], 0.0);
}

#[test]
fn wrong_stop_and_quantised_rewards() {
    let (_dir, world) = fixture::dataset();
    let a = fixture::local(&world, A);
    let d = fixture::local(&world, D);
    let c = fixture::local(&world, C);
    let start = EpisodeStart {
        scan: 0,
        start: a,
        goal: d,
        heading: 0.0,
    };
    let mut env = BatchEnv::new(
        &world,
        EnvConfig {
            reward: RewardKind::Quantised,
            ..Default::default()
        },
    );
    env.reset([start, start]).unwrap();
    // Episode 0 moves away from the goal (A→E, reward −1); episode 1 moves to C (+1).
    let to_e = env
        .candidates(0)
        .iter()
        .position(|x| fixture::ids(&world, &[x.to]) == [E])
        .unwrap() as u16;
    let to_c = env.candidates(1).iter().position(|x| x.to == c).unwrap() as u16;
    env.step(&[Action::Move(to_e), Action::Move(to_c)]).unwrap();
    assert_eq!(env.rewards(), [-1.0, 1.0]);
    // Stopping 2√2 m from the goal is a success (< 3 m): +2; 8.3 m away: −2.
    env.step(&[Action::Stop, Action::Stop]).unwrap();
    assert_eq!(env.rewards(), [-2.0, 2.0]);
    let mut paper = BatchEnv::new(&world, EnvConfig::default());
    paper.reset([start]).unwrap();
    paper.step(&[Action::Stop]).unwrap();
    assert_eq!(paper.rewards(), [-3.0], "5.33 m from the goal");
}

#[test]
fn step_limit_ends_episodes_without_stop_and_bad_actions_are_errors() {
    let (_dir, world) = fixture::dataset();
    let start = EpisodeStart {
        scan: 0,
        start: fixture::local(&world, A),
        goal: fixture::local(&world, D),
        heading: 0.0,
    };
    let mut env = BatchEnv::new(
        &world,
        EnvConfig {
            max_steps: 3,
            ..Default::default()
        },
    );
    env.reset([start]).unwrap();
    let count = env.observations()[0].candidate_count;
    assert_eq!(
        env.step(&[Action::Move(count)]),
        Err(EnvError::BadAction {
            slot: 0,
            index: count,
            count
        })
    );
    assert_eq!(env.step(&[]), Err(EnvError::BatchSize { expected: 1, got: 0 }));
    for _ in 0..3 {
        assert!(!env.all_done());
        env.step(&[Action::Move(0)]).unwrap();
    }
    assert!(env.all_done());
    assert!(!env.stopped(0), "ended by the step limit, not by stop");
    assert_eq!(env.trajectory(0).len(), 4);
    // A reset reuses the buffers and starts afresh.
    env.reset([start]).unwrap();
    assert_eq!(env.trajectory(0).len(), 1);
    assert!(!env.all_done());
    let bad = EpisodeStart { start: 99, ..start };
    assert!(matches!(
        env.reset([bad]),
        Err(EnvError::BadStart {
            slot: 0,
            viewpoint: 99,
            ..
        })
    ));
}

/// Continuous batching: an episode joining a running batch, and finished ones leaving it,
/// walk exactly as they would alone.
#[test]
fn joined_and_retained_episodes_walk_as_alone() {
    let (dir, world) = fixture::dataset();
    let split = Split::load(dir.path(), "val_seen", &world).unwrap();
    let start = EpisodeStart::from(&split.episodes[0]);
    let mut alone = BatchEnv::new(&world, EnvConfig::default());
    alone.reset([start]).unwrap();
    let mut walked = Vec::new();
    while !alone.all_done() {
        walked.push(alone.observations()[0]);
        alone.step(&teacher(&alone)).unwrap();
    }
    let mut env = BatchEnv::new(&world, EnvConfig::default());
    assert_eq!(env.join(start).unwrap(), 0);
    env.step(&teacher(&env)).unwrap();
    assert_eq!(env.join(start).unwrap(), 1, "joins at the next step");
    assert_eq!(env.observations()[1], walked[0]);
    env.step(&teacher(&env)).unwrap();
    assert_eq!(env.observations()[1], walked[1]);
    // The first leaves; the second is renumbered 0 and carries its trajectory along.
    env.retain(&[1]);
    assert_eq!(env.observations().len(), 1);
    assert_eq!(env.observations()[0], walked[1]);
    while !env.all_done() {
        env.step(&teacher(&env)).unwrap();
    }
    assert_eq!(env.trajectory(0), alone.trajectory(0));
    assert_eq!(env.rewards(), alone.rewards());
    let bad = EpisodeStart { start: 99, ..start };
    assert!(matches!(env.join(bad), Err(EnvError::BadStart { slot: 1, .. })));
}
