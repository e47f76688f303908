//! `pvrkit train` end to end with the real binary, on caches encoded from the
//! tiny recorded archive: the loss goes down, a seed fixes the weights, the
//! checkpoint round-trips, finished seeds are skipped, bad input is refused.

mod common;

use std::path::{Path, PathBuf};

use common::{encode, pixels_cache, pvrkit, run_ok, scratch, tiny_archive};
use pvrkit::augment::Augmentation;
use pvrkit::cache::Cache;
use pvrkit::policy::train::{self, FeaturePolicy, Run};
use pvrkit::policy::Mlp;

const TASK: &str = "drawer-open";

/// `pvrkit train` on the pixels cache; returns stdout.
fn train(out: &Path, extra: &[&str]) -> String {
    let cache = pixels_cache().display().to_string();
    let out = out.display().to_string();
    let mut args = vec!["train", "--cache", &cache, "--task", TASK, "--out", &out];
    if !extra.contains(&"--log-every") {
        args.extend_from_slice(&["--log-every", "50"]);
    }
    args.extend_from_slice(extra);
    String::from_utf8_lossy(&run_ok(pvrkit().args(&args)).stdout).into_owned()
}

fn seed_dir(out: &Path, augmentation: Augmentation, seed: u64) -> PathBuf {
    train::run_dir(out, "pixels", TASK, augmentation, seed)
}

#[test]
fn training_lowers_the_loss_and_a_seed_fixes_the_weights() {
    let first = scratch("train-determinism-a");
    let second = scratch("train-determinism-b");
    train(
        &first,
        &["--seeds", "0..2", "--steps", "300", "--augment", "te"],
    );
    // Alone this time, so it trains on all cores instead of side by side.
    train(
        &second,
        &["--seeds", "0", "--steps", "300", "--augment", "te"],
    );

    let run = |dir: PathBuf| Run::load(&dir).expect("run loads");
    let (a0, a1, b0) = (
        run(seed_dir(&first, Augmentation::Te, 0)),
        run(seed_dir(&first, Augmentation::Te, 1)),
        run(seed_dir(&second, Augmentation::Te, 0)),
    );
    for r in [&a0, &a1] {
        let curve = &r.info.loss_curve;
        assert_eq!(curve.len(), 6, "a point every 50 steps");
        assert!(
            curve[5].loss < 0.5 * curve[0].loss,
            "seed {}: {curve:?}",
            r.info.seed
        );
    }
    assert_eq!(
        a0.mlp().unwrap().parameters(),
        b0.mlp().unwrap().parameters(),
        "same seed, same weights"
    );
    assert_eq!(a0.info.loss_curve, b0.info.loss_curve);
    let weights = |out: &Path| {
        std::fs::read(seed_dir(out, Augmentation::Te, 0).join(train::WEIGHTS_FILE)).unwrap()
    };
    assert!(
        weights(&first) == weights(&second),
        "same seed, byte-identical weights file (evaluation keys on its SHA-256)"
    );
    let run_json = |out: &Path| {
        std::fs::read(seed_dir(out, Augmentation::Te, 0).join(train::RUN_FILE)).unwrap()
    };
    assert!(
        run_json(&first) == run_json(&second),
        "same seed, byte-identical run.json"
    );
    let timing: serde_json::Value = serde_json::from_slice(
        &std::fs::read(seed_dir(&first, Augmentation::Te, 0).join(train::TIMING_FILE)).unwrap(),
    )
    .unwrap();
    assert!(timing["wall_seconds"].as_f64().unwrap() > 0.0, "{timing}");
    assert_ne!(
        a0.mlp().unwrap().parameters(),
        a1.mlp().unwrap().parameters(),
        "another seed, other weights"
    );

    let info = &a0.info;
    assert_eq!(
        (info.pvr.as_str(), info.task.as_str(), info.seed),
        ("pixels", TASK, 0)
    );
    assert_eq!(
        info.cache.key_hash,
        Cache::open(pixels_cache()).unwrap().manifest.key_hash
    );
    assert_eq!(info.input.input_dim, info.input.feature_dim + 4 + 64);
    assert_eq!(
        (info.hyperparameters.batch, info.hyperparameters.lr),
        (128, 1e-4)
    );
    assert_eq!(
        info.train_episodes,
        vec!["drawer-open/train/0", "drawer-open/train/1"]
    );
}

#[test]
fn the_checkpoint_round_trips_and_acts_as_it_was_trained() {
    let out = scratch("train-round-trip");
    train(
        &out,
        &["--seeds", "3", "--steps", "200", "--augment", "flare"],
    );
    let dir = seed_dir(&out, Augmentation::Flare, 3);
    let run = Run::load(&dir).unwrap();

    // Saved again and loaded again: the same parameters, the same outputs.
    let copy = out.join("copy.safetensors");
    run.mlp().unwrap().save(&copy, &Default::default()).unwrap();
    let (reloaded, _) = Mlp::load(&copy).unwrap();
    assert_eq!(reloaded.parameters(), run.mlp().unwrap().parameters());

    // The trained weights fit the training data better than the first batches did.
    let cache = Cache::open(pixels_cache()).unwrap();
    let data = train::load_bc_data(
        &cache,
        &[TASK.to_string()],
        Augmentation::Flare,
        Default::default(),
    )
    .unwrap();
    let predicted = reloaded.predict(&data.inputs).unwrap();
    let mse = predicted
        .iter()
        .zip(&data.targets)
        .map(|(p, t)| (p - t) * (p - t))
        .sum::<f32>()
        / data.targets.len() as f32;
    assert!(
        mse < run.info.loss_curve[0].loss,
        "MSE {mse} vs first points {:?}",
        run.info.loss_curve
    );

    // Acting frame by frame (FLARE's history kept online) gives the same outputs.
    let features = cache
        .load(&pvrkit::cache::Selection::split("train"))
        .unwrap();
    let mut policy = FeaturePolicy::new(run);
    let mut row = 0;
    for episode in features.episodes.iter().filter(|e| e.task == TASK) {
        policy.reset(Some(TASK)).unwrap();
        for (n, r) in episode.rows.clone().enumerate() {
            let action = policy
                .act(n as u32, features.row(r), &features.proprio[r])
                .unwrap();
            // One row or many: the matmul may sum in another order, so not bit for bit.
            for (a, p) in action.iter().zip(&predicted[row * 4..row * 4 + 4]) {
                assert!(
                    (a - p).abs() < 1e-5,
                    "{} step {n}: {action:?} vs {p}",
                    episode.id
                );
            }
            row += 1;
        }
    }
    assert_eq!(row, data.rows());
}

#[test]
fn a_finished_seed_is_skipped_and_other_settings_are_refused() {
    let out = scratch("train-skip");
    let first = train(&out, &["--seeds", "0", "--steps", "100"]);
    assert!(first.contains("seed 0: trained 100 steps"), "{first}");
    let run_json = seed_dir(&out, Augmentation::None, 0).join("run.json");
    let written = std::fs::metadata(&run_json).unwrap().modified().unwrap();

    // Another loss-curve interval does not change the weights: still finished.
    let again = train(
        &out,
        &["--seeds", "0,1", "--steps", "100", "--log-every", "25"],
    );
    assert!(again.contains("seed 0: already trained"), "{again}");
    assert!(again.contains("seed 1: trained 100 steps"), "{again}");
    assert_eq!(
        std::fs::metadata(&run_json).unwrap().modified().unwrap(),
        written
    );

    let cache = pixels_cache().display().to_string();
    let out_arg = out.display().to_string();
    let base = [
        "train", "--cache", &cache, "--task", TASK, "--out", &out_arg, "--seeds", "0",
    ];
    let refused = pvrkit()
        .args(base)
        .args(["--steps", "120"])
        .output()
        .unwrap();
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(
        stderr.contains("other settings") && stderr.contains("--overwrite"),
        "{stderr}"
    );

    let retrained =
        run_ok(
            pvrkit()
                .args(base)
                .args(["--steps", "120", "--overwrite", "--log-every", "60"]),
        );
    assert!(String::from_utf8_lossy(&retrained.stdout).contains("seed 0: trained 120 steps"));
    assert_eq!(
        train::read_run(run_json.parent().unwrap())
            .unwrap()
            .hyperparameters
            .steps,
        120
    );
}

#[test]
fn a_bad_task_lists_the_valid_tasks() {
    let cache = pixels_cache().display().to_string();
    let out = scratch("train-bad-task").display().to_string();
    let output = pvrkit()
        .args([
            "train",
            "--cache",
            &cache,
            "--task",
            "drawer-close",
            "--out",
            &out,
            "--steps",
            "10",
        ])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("drawer-close")
            && stderr.contains("drawer-open")
            && stderr.contains("button-press-wall"),
        "{stderr}"
    );
    for bad in [["--seeds", "4..4"], ["--steps", "0"], ["--lr", "0"]] {
        let output = pvrkit()
            .args(["train", "--cache", &cache, "--task", TASK, "--out", &out])
            .args(bad)
            .output()
            .unwrap();
        assert!(!output.status.success(), "{bad:?} accepted");
    }
}

#[test]
fn a_run_refuses_a_cache_of_another_pvr() {
    let out = scratch("train-other-pvr");
    train(&out, &["--seeds", "0", "--steps", "20"]);
    let dir = seed_dir(&out, Augmentation::None, 0);
    let run = Run::load(&dir).unwrap();
    let own = Cache::open(pixels_cache()).unwrap();
    train::check_cache(&run.info, &dir, &own).expect("its own cache is fine");

    let other_dir = scratch("train-other-pvr-cache").join("cache");
    encode(
        &other_dir,
        "random-resnet18",
        &["--splits", "test", "--batch", "16"],
    );
    let other = Cache::open(&other_dir).unwrap();
    let error = train::check_cache(&run.info, &dir, &other)
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("random-resnet18") && error.contains("pixels"),
        "{error}"
    );
}

#[test]
fn acting_from_frames_reproduces_the_cache_and_the_feature_policy() {
    let out = scratch("train-act-frames");
    train(
        &out,
        &["--seeds", "0", "--steps", "30", "--augment", "flare"],
    );
    let dir = seed_dir(&out, Augmentation::Flare, 0);
    let mut from_frames =
        pvrkit::policy::act::ImagePolicy::load(&dir, None, pvrkit::device::DeviceRequest::Cpu)
            .unwrap();
    let mut from_features = FeaturePolicy::new(Run::load(&dir).unwrap());

    let cache = Cache::open(pixels_cache()).unwrap();
    let features = cache
        .load(&pvrkit::cache::Selection::split("test"))
        .unwrap();
    let archive = pvrkit::archive::Archive::open(tiny_archive()).unwrap();
    let file = archive
        .episodes
        .iter()
        .find(|e| e.task == TASK && e.split == "test")
        .unwrap();
    let episode = pvrkit::archive::Episode::read(&file.path).unwrap();
    let span = features
        .episodes
        .iter()
        .find(|e| e.id == file.id())
        .unwrap();
    assert_eq!(span.rows.len(), episode.steps.len());
    for round in 0..2 {
        from_frames.reset(None).unwrap();
        from_features.reset(None).unwrap();
        for (n, (record, row)) in episode.steps.iter().zip(span.rows.clone()).enumerate() {
            let frame = &record.frames[0];
            let encoded = from_frames.encode(frame).unwrap();
            for (a, b) in encoded.iter().zip(features.row(row)) {
                assert!((a - b).abs() <= 1e-5, "step {n}: feature {a} vs cache {b}");
            }
            let proprio = &features.proprio[row];
            let action = from_frames.act(frame, proprio, n as u32).unwrap();
            let expected = from_features
                .act(n as u32, features.row(row), proprio)
                .unwrap();
            for (a, b) in action.iter().zip(&expected) {
                assert!(
                    (a - b).abs() <= 1e-5,
                    "round {round}, step {n}: action {action:?} vs {expected:?}"
                );
            }
        }
    }
    let wrong_size = pvrkit::image::RgbImage {
        width: 32,
        height: 32,
        data: vec![0; 32 * 32 * 3],
    };
    assert!(from_frames.act(&wrong_size, &[0.0; 4], 0).is_err());
}

#[test]
fn an_mlp_run_json_names_no_policy_or_engine_and_reads_as_the_mlp() {
    let out = scratch("train-policy-field");
    train(&out, &["--seeds", "0", "--steps", "20", "--device", "cpu"]);
    let dir = seed_dir(&out, Augmentation::None, 0);
    let path = dir.join(train::RUN_FILE);
    let text = std::fs::read_to_string(&path).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    // The run.json of the fused CPU path is what it was before policy types and engines.
    assert!(
        json.get("policy").is_none() && json.get("engine").is_none(),
        "{text}"
    );
    let run = Run::load(&dir).unwrap();
    assert_eq!(run.info.policy, pvrkit::policy::PolicyKind::default());
    assert!(run.mlp().is_some());

    // Naming the MLP (as other policy types will name theirs) reads the same.
    let mut named = json.clone();
    named["policy"] = "mlp".into();
    std::fs::write(&path, serde_json::to_string_pretty(&named).unwrap()).unwrap();
    let again = Run::load(&dir).unwrap();
    assert_eq!(
        again.mlp().unwrap().parameters(),
        run.mlp().unwrap().parameters()
    );
    named["policy"] = "no-such-policy".into();
    std::fs::write(&path, serde_json::to_string_pretty(&named).unwrap()).unwrap();
    let error = Run::load(&dir).unwrap_err().to_string();
    assert!(error.contains("no-such-policy"), "{error}");
}

#[test]
fn cuda_without_the_feature_says_how_to_rebuild() {
    if cfg!(feature = "cuda") {
        return;
    }
    let cache = pixels_cache().display().to_string();
    let out = scratch("train-cuda").display().to_string();
    let output = pvrkit()
        .args(["train", "--cache", &cache, "--task", TASK, "--out", &out])
        .args(["--seeds", "0", "--steps", "5", "--device", "cuda"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--features cuda"), "{stderr}");
}

#[test]
fn candle_on_the_cpu_trains_the_run_the_fused_path_trains() {
    // The whole library path (plan, engine, run directory) on candle's
    // autograd, as --device cuda takes it, only on the CPU.
    use pvrkit::policy::train::{BcRequest, Hyperparameters};
    use pvrkit::policy::{Engine, PolicyKind};
    let cache = Cache::open(pixels_cache()).unwrap();
    let out = scratch("train-candle-cpu");
    let mut dirs = Vec::new();
    for (engine, name) in [(Engine::FusedCpu, "fused"), (Engine::CandleCpu, "candle")] {
        let request = BcRequest {
            seeds: vec![0],
            hyperparameters: Hyperparameters {
                steps: 40,
                log_every: 10,
                ..PolicyKind::default().defaults()
            },
            engine,
            ..BcRequest::new(TASK, Augmentation::Te, out.join(name))
        };
        let plan = train::plan(&cache, &request).unwrap();
        train::execute(plan, &|_, _, _| {}).unwrap();
        dirs.push(seed_dir(&out.join(name), Augmentation::Te, 0));
    }
    let (fused, candle) = (Run::load(&dirs[0]).unwrap(), Run::load(&dirs[1]).unwrap());
    assert_eq!(candle.info.engine, Engine::CandleCpu);
    let text = std::fs::read_to_string(dirs[1].join(train::RUN_FILE)).unwrap();
    assert!(text.contains("\"engine\": \"candle-cpu\""), "{text}");
    // On the paper's 1.8M-parameter network a few hundred weights end up to
    // ~1.5 lr apart: rounding-level differences put a ReLU on one side of its
    // kink in one engine and on the other in the other for some row, which for
    // a unit active on few rows changes its weights' gradient outright, and
    // Adam moves a parameter by about ±lr whatever its gradient's size.
    // Everything else agrees to 1e-5 (as in candle_mlp's 200-step test).
    let (a, b) = (fused.mlp().unwrap(), candle.mlp().unwrap());
    let lr = fused.info.hyperparameters.lr;
    let diffs: Vec<f32> = a
        .parameters()
        .iter()
        .zip(b.parameters())
        .map(|(x, y)| (x - y).abs() / x.abs().max(1.0))
        .collect();
    let worst = diffs.iter().copied().fold(0.0f32, f32::max);
    let apart = diffs.iter().filter(|&&d| d > 1e-5).count();
    assert!(worst <= 3.0 * lr, "weights differ by {worst}");
    assert!(
        apart * 1000 <= diffs.len(),
        "{apart} of {} weights differ by more than 1e-5",
        diffs.len()
    );
    for (p, q) in fused.info.loss_curve.iter().zip(&candle.info.loss_curve) {
        assert_eq!(p.step, q.step);
        assert!((p.loss - q.loss).abs() <= 1e-4 * p.loss, "{p:?} vs {q:?}");
    }
}
