//! The learner, evaluator and `r2r` binaries run on a tiny synthetic world, as processes.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use e2e::binary;

fn run(name: &str, args: &[&str]) -> Output {
    Command::new(binary(name))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("binary runs")
}

/// A failed run whose stderr says `why`.
fn refused(out: Output, why: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains(why),
        "expected a refusal saying {why:?}: {err}"
    );
}

fn ok(out: Output) -> Output {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The width and height of a PNG file (its signature and IHDR chunk checked).
fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(bytes.len() > 33, "{}: too short for a PNG", path.display());
    assert_eq!(
        &bytes[..8],
        b"\x89PNG\r\n\x1a\n",
        "{}: PNG signature",
        path.display()
    );
    assert_eq!(&bytes[12..16], b"IHDR", "{}: IHDR first", path.display());
    let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// A tiny synthetic world: 2 training and 1 held-out building, 16-d features.
fn world(dir: &Path) -> String {
    s(&e2e::tiny_world(dir, "2"))
}

/// The small model (`--model small`: the paper's architecture at 32/64-d; the tests are about
/// runs, not sizes) unless a test names one.
fn small_unless_named(args: &mut Vec<&str>, extra: &[&str]) {
    if !extra.contains(&"--model") {
        args.extend(["--model", "small"]);
    }
}

fn learner(world: &str, out: &Path, iters: &str, extra: &[&str]) -> Output {
    let mut args = vec![
        "--data-dir",
        world,
        "--iters",
        iters,
        "--eval-every",
        "2",
        "--batch",
        "6",
        "--threads",
        "1",
        "--min-count",
        "1",
    ];
    let out_s = s(out);
    args.extend(["--out", out_s.as_str()]);
    small_unless_named(&mut args, extra);
    args.extend_from_slice(extra);
    run("learner", &args)
}

/// `learner --resume` of the run in `out` to iteration 4, one thread, with `extra` flags.
fn resume_to_4(out: &Path, extra: &[&str]) -> Output {
    let out = s(out);
    let mut args = vec!["--resume", "--iters", "4", "--threads", "1"];
    args.extend_from_slice(extra);
    args.extend(["--out", &out]);
    run("learner", &args)
}

#[test]
fn resumed_run_continues_bit_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    ok(learner(&w, &a, "4", &[]));
    ok(learner(&w, &b, "2", &[]));
    // A checkpoint keeps its sizes: continuing it as another model is refused, naming the
    // flag, and loses nothing (the resume below is still bit-exact).
    refused(
        resume_to_4(&b, &["--model", "paper"]),
        "--model paper: the checkpoint's follower has other sizes",
    );
    ok(resume_to_4(&b, &[]));
    let (ma, mb) = (
        std::fs::read_to_string(a.join("metrics.jsonl")).unwrap(),
        std::fs::read_to_string(b.join("metrics.jsonl")).unwrap(),
    );
    assert_eq!(ma.lines().count(), 2);
    assert_eq!(
        ma, mb,
        "the resumed run's evaluations equal the uninterrupted run's"
    );
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(b.join("last/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["iteration"], 4);
    for f in ["model.safetensors", "optimizer.safetensors", "manifest.json"] {
        assert!(b.join("best").join(f).is_file(), "best/{f}");
    }
    assert_eq!(png_size(&a.join("curve.png")), (800, 500));
    // A run may be continued with another seed (a second seed of a continuation): it keeps
    // the evaluations up to its checkpoint, records the new seed, and trains differently.
    let c = dir.path().join("c");
    ok(learner(&w, &c, "2", &[]));
    ok(resume_to_4(&c, &["--seed", "7"]));
    let mc = std::fs::read_to_string(c.join("metrics.jsonl")).unwrap();
    assert_eq!(mc.lines().count(), 2);
    assert_eq!(
        mc.lines().next(),
        ma.lines().next(),
        "iteration 2 is the checkpoint's"
    );
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(c.join("last/manifest.json")).unwrap()).unwrap();
    assert_eq!(
        (
            manifest["iteration"].as_u64(),
            manifest["training"]["seed"].as_u64()
        ),
        (Some(4), Some(7))
    );
    assert_ne!(
        std::fs::read(c.join("last/model.safetensors")).unwrap(),
        std::fs::read(b.join("last/model.safetensors")).unwrap(),
        "iterations 3-4 drawn from seed 7 train other weights than from seed 0"
    );
    // An existing run is never overwritten without --resume or --force.
    let out = learner(&w, &a, "2", &[]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--force"));
    ok(learner(&w, &a, "2", &["--force"]));
}

/// Copies the files of checkpoint folder `from` into `to` (a checkpoint is flat).
fn copy_checkpoint(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for f in ["model.safetensors", "optimizer.safetensors", "manifest.json"] {
        std::fs::copy(from.join(f), to.join(f)).unwrap_or_else(|e| panic!("{}/{f}: {e}", from.display()));
    }
}

/// `--keep-evaluated` keeps every evaluated checkpoint as `ckpt/<iteration>/`: each is the
/// run's state at that iteration exactly, a run forked from one (its `last/`, with the
/// run's metrics) continues as the run did, and `--force` removes them with the old run.
#[test]
fn kept_checkpoints_fork_a_run_from_any_evaluation() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    ok(learner(&w, &a, "4", &["--keep-evaluated"]));
    ok(learner(&w, &b, "2", &[]));
    let iteration = |c: &Path| -> u64 {
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(c.join("manifest.json")).unwrap()).unwrap();
        m["iteration"].as_u64().unwrap()
    };
    let mut kept: Vec<String> = std::fs::read_dir(a.join("ckpt"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    kept.sort();
    assert_eq!(kept, ["2", "4"], "one folder per evaluation");
    assert_eq!(
        (iteration(&a.join("ckpt/2")), iteration(&a.join("ckpt/4"))),
        (2, 4)
    );
    let weights = |c: &Path| std::fs::read(c.join("model.safetensors")).unwrap();
    assert_eq!(
        weights(&a.join("ckpt/2")),
        weights(&b.join("last")),
        "ckpt/2 is the run at 2"
    );
    assert_eq!(
        weights(&a.join("ckpt/4")),
        weights(&a.join("last")),
        "ckpt/4 is the run at 4"
    );
    assert!(!b.join("ckpt").exists(), "nothing kept without the flag");
    // The fork: the run's metrics and ckpt/2 as last/, continued to 4, is the run itself.
    let fork = dir.path().join("fork");
    std::fs::create_dir_all(&fork).unwrap();
    std::fs::copy(a.join("metrics.jsonl"), fork.join("metrics.jsonl")).unwrap();
    copy_checkpoint(&a.join("ckpt/2"), &fork.join("last"));
    ok(resume_to_4(&fork, &[]));
    assert_eq!(
        std::fs::read_to_string(fork.join("metrics.jsonl")).unwrap(),
        std::fs::read_to_string(a.join("metrics.jsonl")).unwrap(),
        "the fork's evaluations equal the run's"
    );
    assert_eq!(weights(&fork.join("last")), weights(&a.join("last")));
    ok(learner(&w, &a, "2", &["--force"]));
    assert!(
        !a.join("ckpt").exists(),
        "--force removes the old run's kept checkpoints"
    );
}

/// `--lr-decay F --lr-decay-every N`: the first N iterations train at `--lr` exactly (the
/// same weights as a constant rate), later ones at the decayed rate (other weights); the
/// same schedule given with `--resume` forks a run into exactly the fresh scheduled run.
#[test]
fn a_learning_rate_schedule_trains_as_stepped_and_forks_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let weights = |run: &Path| std::fs::read(run.join("last/model.safetensors")).unwrap();
    let metrics = |run: &Path| std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let lr = ["--lr", "2e-3"];
    let (constant, late, early, forked) = (
        dir.path().join("constant"),
        dir.path().join("late"),
        dir.path().join("early"),
        dir.path().join("forked"),
    );
    ok(learner(&w, &constant, "4", &lr));
    ok(learner(
        &w,
        &late,
        "4",
        &[&lr[..], &["--lr-decay", "0.1", "--lr-decay-every", "4"]].concat(),
    ));
    assert_eq!(
        weights(&late),
        weights(&constant),
        "iterations 1-4 of an every-4 schedule train at --lr"
    );
    let schedule = ["--lr-decay", "0.1", "--lr-decay-every", "2"];
    ok(learner(&w, &early, "4", &[&lr[..], &schedule].concat()));
    assert_ne!(
        weights(&early),
        weights(&constant),
        "iterations 3-4 at a tenth of the rate train other weights"
    );
    assert_eq!(
        metrics(&early).lines().next(),
        metrics(&constant).lines().next(),
        "iteration 2 precedes the first step"
    );
    ok(learner(&w, &forked, "2", &lr));
    ok(resume_to_4(&forked, &schedule));
    assert_eq!(
        weights(&forked),
        weights(&early),
        "a constant run forked onto the schedule at 2 is the scheduled run"
    );
    assert_eq!(metrics(&forked), metrics(&early));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(forked.join("last/manifest.json")).unwrap()).unwrap();
    assert_eq!(
        manifest["training"]["lr_decay"],
        serde_json::json!({"factor": 0.1, "every": 2})
    );
    refused(
        learner(&w, &dir.path().join("half"), "2", &["--lr-decay", "0.5"]),
        "--lr-decay needs --lr-decay-every",
    );
}

/// `--feature-dropout` and `--dropout` set a new follower's rates, which its checkpoint
/// records and a resumed run keeps; another rate with `--resume` is refused by name and
/// loses nothing.
#[test]
fn dropout_flags_set_the_followers_rates_and_a_resume_keeps_them() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let (paper, none) = (dir.path().join("paper"), dir.path().join("none"));
    let follower = |run: &Path| {
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("last/manifest.json")).unwrap()).unwrap();
        (
            m["iteration"].as_u64(),
            m["follower"]["feature_dropout"].as_f64(),
            m["follower"]["dropout"].as_f64(),
        )
    };
    ok(learner(&w, &paper, "2", &[]));
    ok(learner(
        &w,
        &none,
        "2",
        &["--feature-dropout", "0", "--dropout", "0"],
    ));
    assert_eq!(follower(&paper), (Some(2), Some(0.3), Some(0.5)));
    assert_eq!(follower(&none), (Some(2), Some(0.0), Some(0.0)));
    assert_ne!(
        std::fs::read(none.join("last/model.safetensors")).unwrap(),
        std::fs::read(paper.join("last/model.safetensors")).unwrap(),
        "training without dropout trains other weights"
    );
    refused(
        resume_to_4(&none, &["--feature-dropout", "0.3"]),
        "--feature-dropout 0.3: the resumed run's follower trains at 0",
    );
    // --model compares sizes only: the run's own rates are not "other sizes".
    ok(resume_to_4(&none, &["--dropout", "0", "--model", "small"]));
    assert_eq!(follower(&none), (Some(4), Some(0.0), Some(0.0)));
    refused(
        learner(&w, &dir.path().join("bad"), "2", &["--feature-dropout", "1"]),
        "--feature-dropout must be in [0, 1)",
    );
}

/// `--model large` trains a follower of the large sizes, which its checkpoint records,
/// the evaluator builds again (repeating the run's evaluation) and a resume keeps.
#[test]
fn large_model_trains_and_its_checkpoint_keeps_its_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let r = dir.path().join("large");
    ok(learner(&w, &r, "2", &["--mode", "il", "--model", "large"]));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(r.join("last/manifest.json")).unwrap()).unwrap();
    assert_eq!(
        (
            &manifest["follower"]["encoder_hidden"],
            &manifest["follower"]["hidden"]
        ),
        (&serde_json::json!(512), &serde_json::json!(1024))
    );
    evaluator_repeats_the_last_evaluation(&r, &w, &Path::new(&w).join("features/default.r2rf"));
    refused(
        resume_to_4(&r, &["--model", "paper"]),
        "--model paper: the checkpoint's follower has other sizes",
    );
    ok(resume_to_4(&r, &[]));
}

/// `learner average` of a run's kept checkpoints writes a checkpoint of the mean weights
/// that the evaluator takes as any other; fewer than two checkpoints are refused.
#[test]
fn averaged_checkpoints_evaluate_as_any_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let r = dir.path().join("run");
    ok(learner(&w, &r, "6", &["--mode", "il", "--keep-evaluated"]));
    let avg = dir.path().join("avg");
    let out = ok(run(
        "learner",
        &[
            "average",
            "--run",
            &s(&r),
            "--from",
            "2",
            "--to",
            "6",
            "--out",
            &s(&avg),
        ],
    ));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert_eq!(report["iteration"], 6);
    assert_eq!(report["averaged"], serde_json::json!([2, 4, 6]));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(avg.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["averaged"], serde_json::json!([2, 4, 6]));
    assert_ne!(
        std::fs::read(avg.join("model.safetensors")).unwrap(),
        std::fs::read(r.join("ckpt/6/model.safetensors")).unwrap(),
        "the mean is not the last checkpoint's weights"
    );
    let eval = ok(run(
        "evaluator",
        &[
            "run",
            "--checkpoint",
            &s(&avg),
            "--data-dir",
            &w,
            "--split",
            "val_unseen",
            "--json",
        ],
    ));
    let eval: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let sr = eval["val_unseen"]["sr"].as_f64().expect("a success rate");
    assert!((0.0..=1.0).contains(&sr), "{sr}");
    assert_eq!(
        eval["val_unseen"]["episodes"],
        last_evaluation(&r)["val_unseen"]["episodes"],
        "every episode of the split"
    );
    refused(
        run(
            "learner",
            &[
                "average",
                "--run",
                &s(&r),
                "--from",
                "6",
                "--to",
                "6",
                "--out",
                &s(&dir.path().join("one")),
            ],
        ),
        "learner average needs at least two checkpoints",
    );
}

/// The last line of a run's metrics.jsonl (its last evaluation).
fn last_evaluation(run: &Path) -> serde_json::Value {
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    serde_json::from_str(metrics.lines().last().unwrap()).unwrap()
}

#[test]
fn evaluator_reproduces_the_learner_and_r2r_score_reproduces_the_evaluator() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let r = dir.path().join("run");
    // The paper's sizes here (the other tests train the small model, one the large).
    ok(learner(&w, &r, "2", &["--mode", "il", "--model", "paper"]));
    let last = last_evaluation(&r);
    let results = dir.path().join("results");
    let out = ok(run(
        "evaluator",
        &[
            "run",
            "--checkpoint",
            &s(&r.join("best")),
            "--data-dir",
            &w,
            "--split",
            "val_seen",
            "--split",
            "val_unseen",
            "--results",
            &s(&results),
            "--json",
        ],
    ));
    let eval: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON document on stdout");
    for split in ["val_seen", "val_unseen"] {
        for field in ["nl", "ne", "sr", "osr", "spl", "ndtw"] {
            assert_eq!(eval[split][field], last[split][field], "{split}.{field}");
        }
        let scored = ok(run(
            "r2r",
            &[
                "score",
                "--data-dir",
                &w,
                "--results",
                &s(&results.join(format!("results_{split}.json"))),
                "--split",
                split,
                "--json",
            ],
        ));
        let scored: serde_json::Value = serde_json::from_slice(&scored.stdout).unwrap();
        assert_eq!(scored, eval[split]);
    }
}

#[test]
fn mismatched_or_truncated_checkpoints_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let r = dir.path().join("run");
    ok(learner(&w, &r, "2", &["--mode", "il"]));
    let wrong = dir.path().join("wrong.r2rf");
    ok(run(
        "r2r",
        &[
            "features",
            "geometry",
            "--data-dir",
            &w,
            "--output",
            &s(&wrong),
            "--dim",
            "24",
        ],
    ));
    let out = run(
        "evaluator",
        &[
            "run",
            "--checkpoint",
            &s(&r.join("best")),
            "--data-dir",
            &w,
            "--features",
            &s(&wrong),
            "--split",
            "val_seen",
        ],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("16-d") && err.contains("feature store"), "{err}");
    let model = r.join("best/model.safetensors");
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
    let out = run(
        "evaluator",
        &[
            "run",
            "--checkpoint",
            &s(&r.join("best")),
            "--data-dir",
            &w,
            "--split",
            "val_seen",
        ],
    );
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("model.safetensors"));
    let manifest = r.join("last/manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(&manifest, text.replacen("\"<PAD>\",", "", 1)).unwrap();
    let out = run(
        "evaluator",
        &[
            "run",
            "--checkpoint",
            &s(&r.join("last")),
            "--data-dir",
            &w,
            "--split",
            "val_seen",
        ],
    );
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("vocabulary"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn sigint_finishes_the_iteration_and_writes_last() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let r = dir.path().join("run");
    let mut child = Command::new(binary("learner"))
        .args([
            "--data-dir",
            &w,
            "--iters",
            "100000",
            "--eval-every",
            "100000",
            "--batch",
            "6",
            "--threads",
            "1",
            "--out",
            &s(&r),
        ])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait (bounded) for the first iteration's progress line.
    let stderr = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        use std::io::BufRead;
        let mut lines = std::io::BufReader::new(stderr).lines();
        let started = lines.by_ref().any(|l| l.is_ok_and(|l| l.starts_with("iter 1/")));
        (started, lines.map_while(Result::ok).collect::<Vec<_>>())
    });
    let deadline = Instant::now() + Duration::from_secs(120);
    while !r.join("metrics.jsonl").exists() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(500));
    Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    let status = child.wait().unwrap();
    let (started, _) = reader.join().unwrap();
    assert!(started, "the learner reported its first iteration");
    assert!(status.success(), "exits cleanly on SIGINT: {status}");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(r.join("last/manifest.json")).unwrap()).unwrap();
    assert!(manifest["iteration"].as_u64().unwrap() >= 1);
}

#[test]
fn config_file_is_read_and_unknown_keys_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let config = dir.path().join("learner.toml");
    std::fs::write(&config, format!("data_dir = {:?}\nmode = \"il\"\niters = 2\neval_every = 2\nbatch = 4\nthreads = 1\nmin_count = 1\n", w)).unwrap();
    let r = dir.path().join("run");
    // The flag overrides the file: 1 iteration, not 2.
    ok(run(
        "learner",
        &["--config", &s(&config), "--iters", "1", "--out", &s(&r)],
    ));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(r.join("last/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["iteration"], 1);
    assert_eq!(manifest["training"]["mode"], "il");
    std::fs::write(&config, "iterz = 3\n").unwrap();
    let out = run(
        "learner",
        &["--config", &s(&config), "--out", &s(&dir.path().join("other"))],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("iterz") && err.contains("learner.toml"), "{err}");
}

fn speaker(world: &str, out: &Path, iters: &str, extra: &[&str]) -> Output {
    let out_s = s(out);
    let mut args = vec![
        "speaker",
        "--data-dir",
        world,
        "--iters",
        iters,
        "--eval-every",
        "2",
        "--batch",
        "6",
        "--threads",
        "1",
        "--min-count",
        "1",
        "--out",
        out_s.as_str(),
    ];
    small_unless_named(&mut args, extra);
    args.extend_from_slice(extra);
    run("learner", &args)
}

/// `learner speaker` trains, evaluates and resumes bit-exactly; `evaluator speak` writes an
/// R2R-format file and reports BLEU per split.
#[test]
fn speaker_trains_resumes_and_speaks() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let (a, b) = (dir.path().join("spk-a"), dir.path().join("spk-b"));
    ok(speaker(&w, &a, "4", &[]));
    ok(speaker(&w, &b, "2", &[]));
    let out = run(
        "learner",
        &[
            "speaker",
            "--resume",
            "--iters",
            "4",
            "--model",
            "paper",
            "--out",
            &s(&b),
        ],
    );
    refused(out, "--model paper: the checkpoint's speaker has other sizes");
    ok(run(
        "learner",
        &[
            "speaker",
            "--resume",
            "--iters",
            "4",
            "--threads",
            "1",
            "--out",
            &s(&b),
        ],
    ));
    let ma = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    assert_eq!(ma, std::fs::read_to_string(b.join("metrics.jsonl")).unwrap());
    assert_eq!(ma.lines().count(), 2);
    let last: serde_json::Value = serde_json::from_str(ma.lines().last().unwrap()).unwrap();
    assert_eq!(last["iter"], 4);
    for split in ["val_seen", "val_unseen"] {
        for field in ["bleu", "loss", "word_accuracy"] {
            assert!(last[split][field].is_f64(), "{split}.{field} in {last}");
        }
    }
    for f in [
        "best/model.safetensors",
        "best/optimizer.safetensors",
        "last/manifest.json",
        "curve.png",
    ] {
        assert!(a.join(f).is_file(), "{f}");
    }
    let file = dir.path().join("spoken.json");
    let out = ok(run(
        "evaluator",
        &[
            "speak",
            "--checkpoint",
            &s(&a.join("best")),
            "--data-dir",
            &w,
            "--split",
            "val_seen",
            "--decoding",
            "beam",
            "--beam",
            "2",
            "--envdrop-seed",
            "3",
            "--out",
            &s(&file),
            "--json",
        ],
    ));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["val_seen"]["paths"], 6, "3 paths in each of 2 buildings");
    assert!(report["val_seen"]["bleu"].is_f64());
    let written: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    assert_eq!(written.len(), 6);
    let original: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(Path::new(&w).join("R2R_val_seen.json")).unwrap())
            .unwrap();
    for (x, y) in written.iter().zip(&original) {
        assert_eq!(x["path"], y["path"]);
        assert_eq!(x["instructions"].as_array().unwrap().len(), 1);
    }
}

/// `learner --mode bt` fine-tunes a follower with a speaker's instructions at its
/// checkpoint's learning rate (unless `--lr` says another), resumes bit-exactly, and
/// refuses a speaker of another vocabulary by its manifest.
#[test]
fn back_translation_fine_tunes_and_resumes_bit_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let init = dir.path().join("init");
    ok(learner(&w, &init, "2", &["--mode", "ilrl", "--lr", "0.0003"]));
    let spk = dir.path().join("spk");
    ok(speaker(&w, &spk, "2", &[]));
    let bt = |out: &Path, iters: &str, extra: &[&str]| {
        let (i, sp) = (s(&init.join("best")), s(&spk.join("best")));
        let mut args = vec!["--mode", "bt", "--init", i.as_str(), "--speaker", sp.as_str()];
        args.extend_from_slice(extra);
        learner(&w, out, iters, &args)
    };
    let (a, b) = (dir.path().join("bt-a"), dir.path().join("bt-b"));
    ok(bt(&a, "4", &["--envdrop", "tied"]));
    ok(bt(&b, "2", &["--envdrop", "tied"]));
    ok(run(
        "learner",
        &["--resume", "--iters", "4", "--threads", "1", "--out", &s(&b)],
    ));
    let ma = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    assert_eq!(ma.lines().count(), 2);
    assert_eq!(ma, std::fs::read_to_string(b.join("metrics.jsonl")).unwrap());
    let manifest = |run: &Path| -> serde_json::Value {
        let text = std::fs::read_to_string(run.join("last/manifest.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    };
    let lr = |run: &Path| manifest(run)["lr"].as_f64().unwrap();
    assert_eq!(lr(&a), 3e-4, "the rate of the --init checkpoint");
    assert_eq!(lr(&b), 3e-4, "kept through --resume");
    let given = dir.path().join("bt-lr");
    ok(bt(&given, "1", &["--lr", "0.0002"]));
    assert_eq!(lr(&given), 2e-4, "--lr wins over the checkpoint's");
    // From a scheduled follower, back translation continues its schedule where the
    // checkpoint left it (the follower's iteration 2 of ×0.5 every iteration).
    let scheduled = dir.path().join("init-scheduled");
    ok(learner(
        &w,
        &scheduled,
        "2",
        &[
            "--mode",
            "ilrl",
            "--lr",
            "0.0004",
            "--lr-decay",
            "0.5",
            "--lr-decay-every",
            "1",
        ],
    ));
    let (i, sp) = (s(&scheduled.join("last")), s(&spk.join("best")));
    let continued = dir.path().join("bt-scheduled");
    let out = ok(learner(
        &w,
        &continued,
        "1",
        &["--mode", "bt", "--init", &i, "--speaker", &sp],
    ));
    let training = &manifest(&continued)["training"];
    assert_eq!(
        training["lr_decay"],
        serde_json::json!({"factor": 0.5, "every": 1, "after": 2})
    );
    assert_eq!(training["lr"], 4e-4);
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("iteration 1 trains at 1e-4"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A contradicting flag on resume is named.
    let out = run(
        "learner",
        &["--resume", "--iters", "5", "--envdrop", "untied", "--out", &s(&b)],
    );
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--envdrop"));
    // A speaker trained with another vocabulary is refused by its manifest.
    let other = dir.path().join("spk-other");
    ok(run(
        "learner",
        &[
            "speaker",
            "--data-dir",
            &w,
            "--iters",
            "1",
            "--batch",
            "6",
            "--threads",
            "1",
            "--min-count",
            "3",
            "--out",
            &s(&other),
        ],
    ));
    let (i, sp) = (s(&init.join("best")), s(&other.join("best")));
    let out = learner(
        &w,
        &dir.path().join("bt-c"),
        "1",
        &["--mode", "bt", "--init", &i, "--speaker", &sp],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("manifest.json") && err.contains("vocabulary"),
        "{err}"
    );
}

/// The tiny world in `dir` and a run folder holding a follower trained one IL iteration.
fn one_iteration(dir: &Path) -> (String, std::path::PathBuf) {
    let w = world(dir);
    let r = dir.join("run");
    ok(learner(&w, &r, "1", &["--mode", "il"]));
    (w, r)
}

/// A feature store whose header was crafted (a viewpoint count whose data size overflows,
/// or a key table past the end of the file) is refused by every binary that opens one:
/// exit status 1 and a message naming the file, never a panic (101) or an abort.
#[test]
fn a_crafted_feature_store_is_refused_by_every_binary() {
    let dir = tempfile::tempdir().unwrap();
    let (w, r) = one_iteration(dir.path());
    let good = std::fs::read(Path::new(&w).join("features/default.r2rf")).unwrap();
    let crafted: [(&str, usize, u64); 3] = [
        ("count", 24, u64::MAX / 36 + 1),
        ("keys_len", 32, u64::MAX - 8),
        ("data_offset", 40, u64::MAX - 63),
    ];
    for (field, at, value) in crafted {
        let mut bytes = good.clone();
        bytes[at..at + 8].copy_from_slice(&value.to_le_bytes());
        let bad = dir.path().join(format!("crafted-{at}.r2rf"));
        std::fs::write(&bad, &bytes).unwrap();
        let bad = s(&bad);
        let out_dir = s(&dir.path().join(format!("out-{at}")));
        let checkpoint = s(&r.join("last"));
        let calls: [(&str, Vec<&str>); 5] = [
            ("r2r", vec!["features", "info", "--store", &bad]),
            (
                "learner",
                vec![
                    "--data-dir",
                    &w,
                    "--features",
                    &bad,
                    "--iters",
                    "1",
                    "--out",
                    &out_dir,
                ],
            ),
            (
                "evaluator",
                vec![
                    "run",
                    "--checkpoint",
                    &checkpoint,
                    "--data-dir",
                    &w,
                    "--features",
                    &bad,
                    "--split",
                    "val_seen",
                ],
            ),
            (
                "evaluator",
                vec![
                    "serve",
                    "--checkpoint",
                    &checkpoint,
                    "--data-dir",
                    &w,
                    "--features",
                    &bad,
                    "--listen",
                    "127.0.0.1:0",
                ],
            ),
            (
                "actor",
                vec![
                    "--learner",
                    "grpc://127.0.0.1:9",
                    "--data-dir",
                    &w,
                    "--features",
                    &bad,
                ],
            ),
        ];
        for (name, args) in calls {
            let out = run(name, &args);
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(1), "{name} {field}: {err}");
            assert!(err.contains(&bad), "{name} names the file: {err}");
            assert!(
                err.contains(&format!("header field {field} = {value}")),
                "{name} names the field {field}: {err}"
            );
        }
    }
}

/// `evaluator bench --json`: the split's mean greedy decoder steps (as `evaluator run`'s
/// NL-side count, between 1 and the step limit) and a time per step for each batch size
/// asked, each repeat listed.
#[test]
fn evaluator_bench_reports_steps_and_step_times_per_batch() {
    let dir = tempfile::tempdir().unwrap();
    let (w, r) = one_iteration(dir.path());
    let checkpoint = s(&r.join("last"));
    let common = [
        "bench",
        "--checkpoint",
        &checkpoint,
        "--data-dir",
        &w,
        "--split",
        "val_seen",
    ];
    let timed = ["--batch", "1,4", "--repeats", "2", "--threads", "1", "--json"];
    let out = ok(run("evaluator", &[&common[..], &timed[..]].concat()));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON document");
    let mean_steps = report["mean_steps"].as_f64().unwrap();
    assert!((1.0..=35.0).contains(&mean_steps), "{report}");
    for b in ["1", "4"] {
        assert!(report["step_ms"][b].as_f64().unwrap() > 0.0, "{report}");
        assert_eq!(report["step_ms_all"][b].as_array().unwrap().len(), 2, "{report}");
    }
    assert_eq!(report["episodes"], 18);
    let out = run("evaluator", &[&common[..], &["--batch", "0"][..]].concat());
    assert_eq!(out.status.code(), Some(1), "batch 0 refused");
}

/// Every service refuses to start on an empty token file (naming it), and on an address
/// beyond loopback without TLS and a token unless --insecure; `health` answers for a
/// running service and fails for a closed port. Nothing is trained or served first.
#[test]
fn services_refuse_empty_tokens_and_open_addresses_at_start_up() {
    let dir = tempfile::tempdir().unwrap();
    let (w, r) = one_iteration(dir.path());
    let empty = dir.path().join("empty-token");
    std::fs::write(&empty, "\n").unwrap();
    let (empty, checkpoint) = (s(&empty), s(&r.join("last")));
    let out_dir = s(&dir.path().join("out"));
    let learner = ["--data-dir", &w, "--iters", "1", "--out", &out_dir];
    let speaker = ["--checkpoint", &checkpoint, "--data-dir", &w];
    let navigator = ["serve", "--checkpoint", &checkpoint, "--data-dir", &w];
    let services: [(&str, &[&str]); 3] = [
        ("learner", &learner),
        ("speaker-service", &speaker),
        ("evaluator", &navigator),
    ];
    for (name, base) in services {
        let out = run(
            name,
            &[base, &["--listen", "127.0.0.1:0", "--auth-token-file", &empty]].concat(),
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{name}: {err}");
        assert!(
            err.contains(&empty) && err.contains("empty"),
            "{name} names the file: {err}"
        );
        let out = run(name, &[base, &["--listen", "0.0.0.0:0"]].concat());
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{name}: {err}");
        assert!(
            err.contains("--insecure"),
            "{name} says how to listen openly: {err}"
        );
    }
    assert!(
        !Path::new(&out_dir).join("metrics.jsonl").exists(),
        "nothing trained"
    );
    let (_service, _log, url) = e2e::start_service(
        "speaker-service",
        &[
            "--checkpoint".to_owned(),
            s(&e2e::train("speaker", Path::new(&w), &dir.path().join("spk"), 1)),
            "--data-dir".into(),
            w.clone(),
        ],
    );
    let url = url.replace("http://", "grpc://");
    let out = ok(run("learner", &["health", "--endpoint", &url]));
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "SERVING");
    let closed = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    let out = run(
        "evaluator",
        &[
            "health",
            "--endpoint",
            &format!("grpc://{closed}"),
            "--timeout",
            "2",
        ],
    );
    assert_eq!(out.status.code(), Some(1), "a closed port is not healthy");
}

/// `RUST_LOG` filters by level and by target; a value that cannot be read is reported and
/// logging stays at info (the binary still runs).
#[test]
fn rust_log_filters_by_target_and_a_bad_value_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    // `r2r demo` into a new folder logs that it wrote the world (target `r2r`, info).
    let demo = |rust_log: &str, out: &str| {
        let out = Command::new(binary("r2r"))
            .args(["demo", "--out"])
            .arg(dir.path().join(out))
            .env("RUST_LOG", rust_log)
            .output()
            .expect("r2r runs");
        String::from_utf8_lossy(&ok(out).stderr).into_owned()
    };
    let wrote = "wrote the synthetic world";
    assert!(!demo("warn", "a").contains(wrote));
    assert!(demo("warn,r2r=info", "b").contains(wrote));
    assert!(!demo("info,r2r=error", "c").contains(wrote));
    let bad = demo("r2r=loudly", "d");
    assert!(bad.contains("RUST_LOG not understood"), "{bad}");
    assert!(bad.contains("\"r2r=loudly\""), "{bad}");
    assert!(bad.contains(wrote), "{bad}");
}

/// A tiny world in `dir`, its default store's path and the store.
fn world_and_store(dir: &Path) -> (String, std::path::PathBuf, sim::features::FeatureStore) {
    let w = world(dir);
    let default = Path::new(&w).join("features/default.r2rf");
    let store = sim::features::FeatureStore::open(&default).unwrap();
    (w, default, store)
}

/// `evaluator run --remove` shows the follower every view without the channels it names:
/// the routes and metrics of a store whose channels are zero there; `--remove-each` adds
/// one evaluation per channel of a group; kept channels can be removed too; names not in
/// the store are refused by name.
#[test]
fn removed_channels_are_what_a_store_of_zeros_shows() {
    use sim::features::{Dtype, FeatureStore};
    let dir = tempfile::tempdir().unwrap();
    let (w, default, store) = world_and_store(dir.path());
    let (a, b, zero) = (
        dir.path().join("a.r2rf"),
        dir.path().join("b.r2rf"),
        dir.path().join("zero/b.r2rf"),
    );
    std::fs::copy(&default, &a).unwrap();
    std::fs::copy(&default, &b).unwrap();
    std::fs::create_dir_all(zero.parent().unwrap()).unwrap();
    let zeros = vec![0.0f32; store.len() * 36 * store.dim()];
    FeatureStore::from_f32(store.keys().to_vec(), store.dim(), zeros)
        .unwrap()
        .write(&zero, Dtype::F32)
        .unwrap();
    // Groups `a` (kept) and `b`; in `cat0` the `b` group is all zero.
    let (cat, cat0) = (dir.path().join("cat.r2rf"), dir.path().join("cat0.r2rf"));
    for (out, second) in [(&cat, &b), (&cat0, &zero)] {
        ok(run(
            "r2r",
            &[
                "features",
                "concat",
                "--input",
                &s(&a),
                "--input",
                &s(second),
                "--envdrop-keep",
                "a",
                "--output",
                &s(out),
            ],
        ));
    }
    let r = dir.path().join("run");
    ok(learner(&w, &r, "2", &["--mode", "il", "--features", &s(&cat)]));
    let checkpoint = s(&r.join("best"));
    let eval = |features: &Path, extra: &[&str], results: &Path| -> Output {
        let (features, results) = (s(features), s(results));
        let mut args = vec![
            "run",
            "--checkpoint",
            &checkpoint,
            "--data-dir",
            &w,
            "--features",
            &features,
            "--split",
            "val_seen",
            "--split",
            "val_unseen",
            "--results",
            &results,
            "--json",
            "--threads",
            "1",
        ];
        args.extend_from_slice(extra);
        run("evaluator", &args)
    };
    let json = |out: Output| -> serde_json::Value { serde_json::from_slice(&ok(out).stdout).unwrap() };
    let (removed_dir, zero_dir) = (dir.path().join("removed"), dir.path().join("zeros"));
    let removed = json(eval(&cat, &["--remove", "b"], &removed_dir));
    let zeroed = json(eval(&cat0, &[], &zero_dir));
    assert_eq!(removed, zeroed);
    for split in ["val_seen", "val_unseen"] {
        let file = format!("results_{split}.json");
        assert_eq!(
            std::fs::read_to_string(removed_dir.join(&file)).unwrap(),
            std::fs::read_to_string(zero_dir.join(&file)).unwrap(),
            "{split}: the same trajectories"
        );
    }
    let clean = json(eval(&cat, &[], &dir.path().join("clean")));
    // One evaluation as given, then one per channel of `b`; with all of `b` removed
    // throughout, removing one more of its channels changes nothing.
    let each = json(eval(&cat, &["--remove-each", "b"], &dir.path().join("each")));
    let rows = each["rows"].as_array().unwrap();
    assert_eq!(each["group"], "b");
    assert_eq!(rows.len(), 17);
    assert_eq!(rows[0]["removed"], "none");
    assert_eq!(rows[0]["splits"], clean);
    for (k, row) in rows[1..].iter().enumerate() {
        assert_eq!(row["removed"], format!("b:{k}"));
    }
    assert!(
        dir.path()
            .join("each/remove-each/b-3/results_val_unseen.json")
            .is_file()
    );
    // Loaded once, each row still removes only its own channel: the last row is what a
    // run of its own shows, not the channels of the rows before it as well.
    let last = json(eval(&cat, &["--remove", "b:15"], &dir.path().join("last")));
    assert_eq!(rows[16]["splits"], last);
    let each = json(eval(
        &cat,
        &["--remove", "b", "--remove-each", "b"],
        &dir.path().join("each0"),
    ));
    for row in each["rows"].as_array().unwrap() {
        assert_eq!(row["splits"], zeroed, "{}", row["removed"]);
    }
    let drawn = json(eval(&cat, &["--envdrop-seed", "1"], &dir.path().join("drawn")));
    assert_eq!(drawn["val_unseen"]["episodes"], clean["val_unseen"]["episodes"]);
    // A kept channel is removed as any other: without `a` too, both stores are all zero.
    let blind = json(eval(
        &cat,
        &["--remove", "a", "--remove", "b"],
        &dir.path().join("blind"),
    ));
    assert_eq!(
        blind,
        json(eval(&cat0, &["--remove", "a"], &dir.path().join("blind0")))
    );
    let elsewhere = dir.path().join("refused");
    refused(
        eval(&cat, &["--remove", "c"], &elsewhere),
        "the store has no group `c` (its groups: a, b)",
    );
    refused(
        eval(&cat, &["--remove", "b:16"], &elsewhere),
        "its channels are `b:0` … `b:15`",
    );
    refused(
        eval(&default, &["--remove", "b"], &elsewhere),
        "names no channels",
    );
    refused(
        eval(&cat, &["--envdrop-seed", "1", "--envdrop-p", "1.5"], &elsewhere),
        "--envdrop-p 1.5",
    );
}

/// `r2r features lookahead` on a synthetic world: its report, a store the learner trains
/// on beside the one it pools, and refusals naming the store and viewpoint it lacks.
#[test]
fn lookahead_store_reports_its_neighbours_and_refuses_a_store_missing_a_viewpoint() {
    use sim::features::{Dtype, FeatureStore};
    let dir = tempfile::tempdir().unwrap();
    let w = world(dir.path());
    let default = Path::new(&w).join("features/default.r2rf");
    let ahead = dir.path().join("ahead.r2rf");
    let lookahead = |input: &Path, extra: &[&str]| {
        let (input, output) = (s(input), s(&ahead));
        let mut args = vec![
            "features",
            "lookahead",
            "--data-dir",
            &w,
            "--input",
            &input,
            "--output",
            &output,
            "--json",
        ];
        args.extend_from_slice(extra);
        run("r2r", &args)
    };
    let report: serde_json::Value = serde_json::from_slice(&ok(lookahead(&default, &[])).stdout).unwrap();
    let store = FeatureStore::open(&default).unwrap();
    assert_eq!(report["viewpoints"], store.len());
    assert_eq!(report["dim"], store.dim());
    assert_eq!(report["reach"], "navigable");
    assert!(report["radius"].is_null());
    // Every viewpoint of a connected building has a candidate, each in one view at least.
    let (neighbours, views) = (
        report["neighbours"].as_u64().unwrap(),
        report["views_with_neighbours"].as_u64().unwrap(),
    );
    assert!(views >= store.len() as u64 && neighbours >= views, "{report}");
    let wider: serde_json::Value =
        serde_json::from_slice(&ok(lookahead(&default, &["--reach", "visible", "--radius", "50"])).stdout)
            .unwrap();
    assert_eq!(wider["radius"], 50.0);
    assert!(wider["neighbours"].as_u64().unwrap() >= neighbours, "{wider}");
    let ahead_store = FeatureStore::open(&ahead).unwrap();
    let group = &ahead_store.channels().unwrap().groups[0];
    assert!(group.name.starts_with("ahead") && !group.keep, "{group:?}");
    // Beside the store it pools, one store the learner trains on.
    let cat = dir.path().join("cat.r2rf");
    ok(run(
        "r2r",
        &[
            "features",
            "concat",
            "--input",
            &s(&default),
            "--input",
            &s(&ahead),
            "--output",
            &s(&cat),
        ],
    ));
    ok(learner(
        &w,
        &dir.path().join("run"),
        "2",
        &["--mode", "il", "--features", &s(&cat)],
    ));
    // A store without one of the world's viewpoints is refused naming it and the store.
    let (scan, vp) = store.keys()[3].clone();
    let (keys, rows): (Vec<_>, Vec<_>) = store
        .keys()
        .iter()
        .filter(|k| **k != (scan.clone(), vp.clone()))
        .map(|k| {
            let mut row = vec![0.0f32; 36 * store.dim()];
            store.read_row(store.row_of(&k.0, &k.1).unwrap(), &mut row);
            (k.clone(), row)
        })
        .unzip();
    let short = dir.path().join("short.r2rf");
    FeatureStore::from_f32(keys, store.dim(), rows.concat())
        .unwrap()
        .write(&short, Dtype::F32)
        .unwrap();
    let out = lookahead(&short, &[]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        !out.status.success() && err.contains(&vp) && err.contains(&scan) && err.contains("short.r2rf"),
        "{err}"
    );
    refused(
        lookahead(&default, &["--reach", "visible", "--radius", "0"]),
        "--radius 0",
    );
}

/// `evaluator run` on the run's last checkpoint gives its last evaluation on val_unseen
/// (SR and NL): the evaluator rebuilds the follower the checkpoint describes.
fn evaluator_repeats_the_last_evaluation(r: &Path, w: &str, features: &Path) {
    let last = last_evaluation(r);
    let out = ok(run(
        "evaluator",
        &[
            "run",
            "--checkpoint",
            &s(&r.join("last")),
            "--data-dir",
            w,
            "--features",
            &s(features),
            "--split",
            "val_unseen",
            "--json",
            "--threads",
            "1",
        ],
    ));
    let evaluated: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(evaluated["val_unseen"]["sr"], last["val_unseen"]["sr"]);
    assert_eq!(evaluated["val_unseen"]["nl"], last["val_unseen"]["nl"]);
}

/// `learner --ground`: a store whose `words` group names words trains a grounded follower
/// whose checkpoint lists exactly the channels whose names are in its vocabulary; the
/// evaluator rebuilds it and reproduces the learner's evaluation; a resume keeps it, and
/// --ground is refused with --resume, on a store without channel names, and for a group
/// the store lacks.
#[test]
fn grounded_follower_trains_evaluates_and_refuses_stores_without_words() {
    use sim::features::{ChannelGroup, Channels, Dtype, FeatureStore};
    let dir = tempfile::tempdir().unwrap();
    let (w, default, store) = world_and_store(dir.path());
    let names: Vec<String> = [
        "kitchen",
        "bedrooms",
        "hallway",
        "bathroom",
        "living_room",
        "the",
        "sink",
        "qqq",
    ]
    .map(String::from)
    .into();
    let mut values = vec![0.0f32; store.len() * 36 * store.dim()];
    store.read_flat(0, &mut values);
    let channels = Channels {
        groups: vec![
            ChannelGroup {
                name: "geometry".into(),
                start: 0,
                len: 8,
                keep: true,
                names: Vec::new(),
                about: String::new(),
            },
            ChannelGroup {
                name: "words".into(),
                start: 8,
                len: 8,
                keep: false,
                names: names.clone(),
                about: String::new(),
            },
        ],
    };
    let named = dir.path().join("named.r2rf");
    FeatureStore::from_f32(store.keys().to_vec(), store.dim(), values)
        .unwrap()
        .with_channels(channels)
        .unwrap()
        .write(&named, Dtype::F32)
        .unwrap();
    let r = dir.path().join("run");
    let grounded = ["--mode", "ilrl", "--features", &s(&named), "--ground", "words"];
    ok(learner(&w, &r, "2", &grounded));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(r.join("last/manifest.json")).unwrap()).unwrap();
    let words: Vec<&str> = manifest["vocab"]["words"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w.as_str().unwrap())
        .collect();
    let g = &manifest["follower"]["grounding"];
    let listed: Vec<(u64, u64)> = g["channels"]
        .as_array()
        .unwrap()
        .iter()
        .zip(g["tokens"].as_array().unwrap())
        .map(|(c, t)| (c.as_u64().unwrap(), t.as_u64().unwrap()))
        .collect();
    // What each channel should ground to, worked from its name and the vocabulary.
    let find = |w: &str| {
        [w.to_owned(), format!("{w}s"), w.trim_end_matches('s').to_owned()]
            .into_iter()
            .find_map(|v| words.iter().position(|x| *x == v))
    };
    let mut expected = Vec::new();
    for (i, name) in names.iter().enumerate() {
        for part in name.split('_').filter(|p| *p != "the") {
            if let Some(t) = find(part) {
                expected.push((8 + i as u64, t as u64));
            }
        }
    }
    assert!(
        !expected.is_empty(),
        "the synthetic instructions name rooms: {words:?}"
    );
    assert_eq!(listed, expected);
    // The evaluator rebuilds the grounded follower: the learner's last evaluation again.
    evaluator_repeats_the_last_evaluation(&r, &w, &named);
    ok(resume_to_4(&r, &[]));
    refused(resume_to_4(&r, &["--ground", "words"]), "keeps its own grounding");
    let elsewhere = dir.path().join("refused");
    refused(
        learner(
            &w,
            &elsewhere,
            "2",
            &["--features", &s(&default), "--ground", "words"],
        ),
        "has no channel metadata",
    );
    refused(
        learner(
            &w,
            &elsewhere,
            "2",
            &["--features", &s(&named), "--ground", "objects"],
        ),
        "the store has no group `objects` (its groups: geometry, words)",
    );
    refused(
        learner(
            &w,
            &elsewhere,
            "2",
            &["--features", &s(&named), "--ground", "geometry"],
        ),
        "no channel names",
    );
}

/// `learner --view-projection`: on a store whose kept geometry comes first, the checkpoint
/// says which channels are projected and to how many values; the evaluator rebuilds the
/// projected follower and reproduces the learner's evaluation; a resume keeps it, and
/// --view-projection is refused with --resume and on a store whose kept group follows a
/// dropped one; a store without channel metadata has every channel projected.
#[test]
fn projected_follower_trains_evaluates_and_keeps_its_projection() {
    use sim::features::{ChannelGroup, Channels, Dtype, FeatureStore};
    let dir = tempfile::tempdir().unwrap();
    let (w, default, store) = world_and_store(dir.path());
    let mut values = vec![0.0f32; store.len() * 36 * store.dim()];
    store.read_flat(0, &mut values);
    let group = |name: &str, start, keep| ChannelGroup {
        name: name.into(),
        start,
        len: 8,
        keep,
        names: Vec::new(),
        about: String::new(),
    };
    let write = |name: &str, groups: Vec<ChannelGroup>| {
        let path = dir.path().join(name);
        FeatureStore::from_f32(store.keys().to_vec(), store.dim(), values.clone())
            .unwrap()
            .with_channels(Channels { groups })
            .unwrap()
            .write(&path, Dtype::F32)
            .unwrap();
        path
    };
    let kept_first = write(
        "kept-first.r2rf",
        vec![group("geometry", 0, true), group("semantic", 8, false)],
    );
    let r = dir.path().join("run");
    let args = [
        "--mode",
        "ilrl",
        "--features",
        &s(&kept_first),
        "--view-projection",
        "3",
    ];
    ok(learner(&w, &r, "2", &args));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(r.join("last/manifest.json")).unwrap()).unwrap();
    assert_eq!(
        manifest["follower"]["projection"],
        serde_json::json!({"from": 8, "size": 3})
    );
    evaluator_repeats_the_last_evaluation(&r, &w, &kept_first);
    ok(resume_to_4(&r, &[]));
    refused(
        resume_to_4(&r, &["--view-projection", "3"]),
        "keeps its own projection",
    );
    let kept_late = write(
        "kept-late.r2rf",
        vec![group("semantic", 0, false), group("geometry", 8, true)],
    );
    let elsewhere = dir.path().join("refused");
    refused(
        learner(
            &w,
            &elsewhere,
            "2",
            &["--features", &s(&kept_late), "--view-projection", "3"],
        ),
        "the kept group `geometry` (channels 8..16) follows the dropped group `semantic`",
    );
    let plain = dir.path().join("plain");
    ok(learner(
        &w,
        &plain,
        "2",
        &["--features", &s(&default), "--view-projection", "4"],
    ));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(plain.join("last/manifest.json")).unwrap()).unwrap();
    assert_eq!(
        manifest["follower"]["projection"],
        serde_json::json!({"from": 0, "size": 4})
    );
}
