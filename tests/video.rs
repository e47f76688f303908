//! A video PVR end to end with the real binary: `encode` computes one feature
//! per step from its N_f-frame buffer (the key names the buffer), a cache of
//! another N_f is refused, and a policy trained on the cache acts from camera
//! frames with the same buffers as the cache saw.

mod common;

use std::path::Path;

use common::{pvrkit, run_ok, scratch};
use pvrkit::augment::Augmentation;
use pvrkit::cache::{Cache, Selection};
use pvrkit::policy::act::ImagePolicy;
use pvrkit::policy::train::{self, FeaturePolicy, Run};

const TASK: &str = "reach";
/// TimeSformer: the cheapest video PVR (8 frames, about 8 ViT-B/16 passes a step).
const PVR: &str = "timesformer-k400";

fn text(path: &Path) -> String {
    path.display().to_string()
}

#[test]
fn a_video_pvr_encodes_frame_buffers_and_acting_sees_the_same_ones() {
    let dir = scratch("video-end-to-end");
    let started = std::time::Instant::now();
    let phase = |what: &str| eprintln!("{:>6.1} s  {what}", started.elapsed().as_secs_f64());
    let (archive, cache, weights, runs) = (
        dir.join("archive"),
        dir.join("cache"),
        dir.join("timesformer.safetensors"),
        dir.join("runs"),
    );
    // Short episodes: each step is a full-size TimeSformer pass (seconds on 2
    // cores), and Fetch's reach expert succeeds within a few steps.
    run_ok(pvrkit().args([
        "record",
        "--suite",
        "fetch",
        "--out",
        &text(&archive),
        "--tasks",
        TASK,
        "--train-episodes",
        "1",
        "--test-episodes",
        "1",
        "--image-size",
        "64",
        "--render",
        "fast",
    ]));
    phase("recorded");
    run_ok(pvrkit().args([
        "pvr",
        "synth-weights",
        "--pvr",
        PVR,
        "--out",
        &text(&weights),
    ]));
    run_ok(pvrkit().args([
        "encode",
        "--archive",
        &text(&archive),
        "--pvr",
        PVR,
        "--weights",
        &text(&weights),
        "--cache",
        &text(&cache),
    ]));

    phase("synthesised and encoded");
    let opened = Cache::open(&cache).unwrap();
    let buffer = &opened.manifest.key.preprocessing["frame_buffer"];
    assert_eq!(buffer["frames"], 8, "{buffer}");
    assert_eq!(buffer["stride"], 1, "{buffer}");
    let features = opened.load(&Selection::split("test")).unwrap();
    assert_eq!(features.dim, 768);

    // Another N_f is another key: the cache refuses the other video PVR.
    let videomae = dir.join("videomae.safetensors");
    run_ok(pvrkit().args([
        "pvr",
        "synth-weights",
        "--pvr",
        "videomae-k400",
        "--out",
        &text(&videomae),
    ]));
    let other = pvrkit()
        .args([
            "encode",
            "--archive",
            &text(&archive),
            "--pvr",
            "videomae-k400",
            "--weights",
            &text(&videomae),
            "--cache",
            &text(&cache),
        ])
        .output()
        .unwrap();
    let error = String::from_utf8_lossy(&other.stderr);
    assert!(!other.status.success(), "{error}");
    assert!(error.contains(&text(&cache)), "{error}");

    run_ok(pvrkit().args([
        "train",
        "--cache",
        &text(&cache),
        "--task",
        TASK,
        "--out",
        &text(&runs),
        "--seeds",
        "0",
        "--steps",
        "20",
        "--augment",
        "te",
    ]));
    phase("refused and trained");
    let run_dir = train::run_dir(&runs, PVR, TASK, Augmentation::Te, 0);
    let mut from_frames =
        ImagePolicy::load(&run_dir, Some(&weights), pvrkit::device::DeviceRequest::Cpu).unwrap();
    let mut from_features = FeaturePolicy::new(Run::load(&run_dir).unwrap());

    let file = pvrkit::archive::Archive::open(&archive)
        .unwrap()
        .episodes
        .into_iter()
        .find(|e| e.split == "test")
        .unwrap();
    let episode = pvrkit::archive::Episode::read(&file.path).unwrap();
    let span = features
        .episodes
        .iter()
        .find(|e| e.id == file.id())
        .unwrap();
    assert_eq!(span.rows.len(), episode.steps.len());
    phase("policies loaded");
    from_frames.reset(None).unwrap();
    from_features.reset(None).unwrap();
    let close = |a: &[f32], b: &[f32]| {
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1.0);
        a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-4 * scale)
    };
    for (n, (record, row)) in episode.steps.iter().zip(span.rows.clone()).enumerate() {
        let frame = &record.frames[0];
        // The buffer the last frame ends, as the cache's feature of that step
        // saw it (the earlier steps' show in the actions).
        if n + 1 == episode.steps.len() {
            let encoded = from_frames.encode(frame).unwrap();
            assert!(
                close(&encoded, features.row(row)),
                "step {n}: feature differs from the cache's"
            );
        }
        let proprio = &features.proprio[row];
        let action = from_frames.act(frame, proprio, n as u32).unwrap();
        let expected = from_features
            .act(n as u32, features.row(row), proprio)
            .unwrap();
        assert!(
            close(&action, &expected),
            "step {n}: action {action:?} vs {expected:?}"
        );
    }
    phase("acted");
    // A new episode starts a new buffer: its first feature is the cache's step 0 again.
    from_frames.reset(None).unwrap();
    let first = from_frames.encode(&episode.steps[0].frames[0]).unwrap();
    assert!(close(&first, features.row(span.rows.start)));
}
