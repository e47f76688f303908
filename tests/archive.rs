//! The archive stage end to end: record a tiny archive in the real MetaWorld
//! with the real binary, read it back with the library, and check the CLI.

mod common;

use common::{pvrkit, python, run_ok, scratch, tiny_archive, TINY_SIZE};
use pvrkit::archive::{validate, Archive, Episode, EpisodeSummary};
use pvrkit::image::RgbImage;

#[test]
fn tiny_archive_has_the_recorded_episodes_with_their_metadata() {
    let archive = Archive::open(tiny_archive()).expect("archive opens");
    assert_eq!(archive.tasks(), vec!["button-press-wall", "drawer-open"]);
    for task in archive.tasks() {
        let train: Vec<_> = archive.select(&task, "train").collect();
        let test: Vec<_> = archive.select(&task, "test").collect();
        assert_eq!(train.len(), 2, "{task}: train episodes");
        assert_eq!(test.len(), 1, "{task}: test episodes");
        assert!(
            test[0].seed >= 1_000_000,
            "test seeds come from their own range"
        );
        assert!(train.iter().all(|file| file.seed < 1_000_000));
    }
    for file in &archive.episodes {
        let episode = Episode::read(&file.path).expect("episode reads");
        let meta = &episode.meta;
        assert_eq!(
            (meta.task.as_str(), meta.split.as_str()),
            (file.task.as_str(), file.split.as_str())
        );
        assert_eq!(meta.seed, file.seed);
        assert_eq!(meta.env_name, format!("{}-v3", file.task));
        assert_eq!(meta.cameras, vec!["corner".to_string()]);
        assert_eq!(
            (meta.image_width, meta.image_height),
            (TINY_SIZE, TINY_SIZE)
        );
        assert_eq!(meta.max_steps, 175);
        assert!(episode.truncation.is_none());
        assert!(episode.anomalies.is_empty(), "{:?}", episode.anomalies);

        let outcome = episode.outcome.as_ref().expect("outcome record");
        assert_eq!(outcome.length as usize, episode.steps.len());
        assert!(episode.steps.len() > 1 && episode.steps.len() <= 175);
        if file.split == "train" {
            // Train episodes end at the first success (post-success steps: 0).
            assert!(outcome.success);
            assert_eq!(outcome.first_success_step, Some(outcome.length - 1));
        }
        for (n, record) in episode.steps.iter().enumerate() {
            assert_eq!(record.step.index as usize, n, "steps are consecutive");
            assert_eq!(record.step.observation.len(), 39);
            assert_eq!(record.step.proprio[..], record.step.observation[..4]);
            assert_eq!(record.step.action.len(), 4);
            assert!(record.step.action.iter().all(|a| (-1.0..=1.0).contains(a)));
            assert_eq!(record.frames.len(), 1);
            let frame = &record.frames[0];
            assert_eq!((frame.width, frame.height), (TINY_SIZE, TINY_SIZE));
            assert_eq!(frame.data.len(), (TINY_SIZE * TINY_SIZE * 3) as usize);
        }
        // Successive frames differ: the robot moves.
        assert_ne!(
            episode.steps[0].frames[0],
            episode.steps.last().unwrap().frames[0]
        );
        assert!(validate::check_episode(file, &episode).is_empty());
    }
}

fn mean_squared_difference(a: &RgbImage, b: &[u8]) -> f64 {
    a.data
        .iter()
        .zip(b)
        .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
        .sum::<f64>()
        / b.len() as f64
}

#[test]
fn recorded_frames_are_upright() {
    let archive = Archive::open(tiny_archive()).expect("archive opens");
    let file = archive
        .select("drawer-open", "train")
        .next()
        .expect("an episode");
    let episode = Episode::read(&file.path).expect("episode reads");
    let frame = &episode.steps[0].frames[0];

    // A free MuJoCo camera at the corner camera's pose is upright by
    // construction (world z up); the recorded frame must match it, not its flip.
    let reference_path = scratch("upright").join("reference.rgb");
    run_ok(std::process::Command::new(python()).args([
        "-m",
        "pvrkit_collect",
        "upright-reference",
        "--task",
        "drawer-open",
        "--seed",
        &file.seed.to_string(),
        "--camera",
        "corner",
        "--size",
        &TINY_SIZE.to_string(),
        "--out",
        &reference_path.display().to_string(),
    ]));
    let reference = std::fs::read(&reference_path).expect("reference frame");
    assert_eq!(reference.len(), frame.data.len());
    let mirrored = RgbImage {
        data: frame
            .data
            .chunks_exact(frame.width as usize * 3)
            .flat_map(|row| {
                row.chunks_exact(3)
                    .rev()
                    .flatten()
                    .copied()
                    .collect::<Vec<u8>>()
            })
            .collect(),
        ..frame.clone()
    };
    let upright = mean_squared_difference(frame, &reference);
    let flipped = mean_squared_difference(&frame.flipped_vertically(), &reference);
    let mirror = mean_squared_difference(&mirrored, &reference);
    assert!(
        upright * 2.0 < flipped && upright * 2.0 < mirror,
        "frame 0 is not the upright view: MSE {upright:.1} as recorded, {flipped:.1} flipped, {mirror:.1} mirrored"
    );
    assert_eq!(
        episode.meta.all.get("image_flip").map(String::as_str),
        Some("rotate180")
    );
}

#[test]
fn the_same_seed_records_the_same_actions_and_states() {
    let again = scratch("determinism").join("archive");
    common::record(&again, "drawer-open", 1, 0);
    let first = Archive::open(tiny_archive()).expect("archive");
    let second = Archive::open(&again).expect("archive");
    let a = Episode::read(&first.select("drawer-open", "train").next().unwrap().path).unwrap();
    let b = Episode::read(&second.select("drawer-open", "train").next().unwrap().path).unwrap();
    assert_eq!(a.meta.seed, b.meta.seed);
    assert_eq!(a.steps.len(), b.steps.len());
    for (x, y) in a.steps.iter().zip(&b.steps) {
        assert_eq!(x.step.action, y.step.action);
        assert_eq!(x.step.observation, y.step.observation);
        assert_eq!(x.step.sim_time, y.step.sim_time);
    }
}

/// Byte offsets of the top-level chunk records of an MCAP file.
fn chunk_offsets(bytes: &[u8]) -> Vec<usize> {
    let mut offsets = Vec::new();
    let mut offset = 8;
    while offset + 9 <= bytes.len() {
        let opcode = bytes[offset];
        let length = u64::from_le_bytes(bytes[offset + 1..offset + 9].try_into().unwrap()) as usize;
        if opcode == 0x06 {
            offsets.push(offset);
        }
        if opcode == 0x02 {
            break; // footer
        }
        offset += 9 + length;
    }
    offsets
}

#[test]
fn a_file_cut_mid_chunk_is_recovered_up_to_its_last_complete_chunk() {
    // Full-size frames, so that one episode spans several chunks.
    let archive = Archive::open(common::full_size_archive()).expect("archive");
    let file = archive.select("drawer-open", "train").next().unwrap();
    let complete = Episode::read(&file.path).unwrap();
    let bytes = std::fs::read(&file.path).unwrap();
    let chunks = chunk_offsets(&bytes);
    assert!(chunks.len() >= 3, "a 224x224 episode spans several chunks");
    let last = *chunks.last().unwrap();

    let damaged_root = scratch("truncated");
    let damaged_dir = damaged_root.join("drawer-open/train");
    std::fs::create_dir_all(&damaged_dir).unwrap();
    let damaged = damaged_dir.join(format!("{}.mcap", file.seed));
    std::fs::write(&damaged, &bytes[..last + 100]).unwrap();

    let episode = Episode::read(&damaged).expect("a cut-off file still reads");
    let truncation = episode.truncation.clone().expect("flagged as truncated");
    assert_eq!(truncation.offset, last as u64);
    assert!(episode.outcome.is_none());
    assert!(truncation.steps_recovered > 0);
    assert!((truncation.steps_recovered as usize) < complete.steps.len());
    assert_eq!(truncation.steps_recovered as usize, episode.steps.len());
    for (a, b) in episode.steps.iter().zip(&complete.steps) {
        assert_eq!(a.step, b.step);
        assert_eq!(a.frames, b.frames);
    }
    let summary = EpisodeSummary::read(&damaged).unwrap();
    assert!(summary.truncated);

    let output = pvrkit()
        .args(["archive", "validate", &damaged_root.display().to_string()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert_eq!(
        output.status.code(),
        Some(3),
        "validate exits 3 (problems in the data) on a truncated file"
    );
    assert!(stdout.contains(&damaged.display().to_string()), "{stdout}");
    assert!(stdout.contains("truncated at byte"), "{stdout}");
}

#[test]
fn a_corrupted_chunk_is_an_error_naming_file_and_offset() {
    let archive = Archive::open(tiny_archive()).expect("archive");
    let file = archive.select("button-press-wall", "test").next().unwrap();
    let mut bytes = std::fs::read(&file.path).unwrap();
    let first = chunk_offsets(&bytes)[0];
    bytes[first + 200] ^= 0x5a;
    let path = scratch("corrupt").join("7.mcap");
    std::fs::write(&path, &bytes).unwrap();
    let error = Episode::read(&path)
        .expect_err("corruption is an error")
        .to_string();
    assert!(error.contains(&path.display().to_string()), "{error}");
    assert!(error.contains(&format!("offset {first}")), "{error}");
}

#[test]
fn archive_info_tabulates_tasks_and_splits() {
    let output = run_ok(pvrkit().args(["archive", "info", &tiny_archive().display().to_string()]));
    let stdout = String::from_utf8_lossy(&output.stdout);
    let row = |task: &str, split: &str| {
        stdout
            .lines()
            .find(|line| line.contains(task) && line.contains(&format!("| {split}")))
            .unwrap_or_else(|| panic!("no {task}/{split} row in\n{stdout}"))
            .split('|')
            .map(str::trim)
            .filter(|cell| !cell.is_empty())
            .map(String::from)
            .collect::<Vec<_>>()
    };
    let train = row("drawer-open", "train");
    assert_eq!(train[2], "2", "episodes");
    assert_eq!(train[3], "2", "successes");
    assert_eq!(train[5], "64x64");
    assert_eq!(train[6], "corner");
    assert_eq!(row("button-press-wall", "test")[2], "1");
    assert!(stdout.contains("| total"));
}

#[test]
fn archive_validate_passes_a_sound_archive() {
    let output =
        run_ok(pvrkit().args(["archive", "validate", &tiny_archive().display().to_string()]));
    assert!(String::from_utf8_lossy(&output.stdout).contains("no problems"));
}

#[test]
fn archive_commands_name_a_missing_directory() {
    let output = pvrkit()
        .args(["archive", "info", "/nonexistent/archive"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("/nonexistent/archive") && stderr.contains("no such directory"),
        "{stderr}"
    );
    // validate: 1 when it cannot check at all, 2 for a usage error (3 is problems found).
    let missing = pvrkit()
        .args(["archive", "validate", "/nonexistent/archive"])
        .output()
        .unwrap();
    assert_eq!(missing.status.code(), Some(1));
    let usage = pvrkit()
        .args(["archive", "validate", "--no-such-flag"])
        .output()
        .unwrap();
    assert_eq!(usage.status.code(), Some(2));
}

/// Rewrites one episode file with its `pvrkit.episode` metadata changed by
/// `edit` (the messages and the outcome as they were): an episode as another
/// recorder, or an older pvrkit, would have written it.
fn rewrite_episode_metadata(
    path: &std::path::Path,
    edit: impl Fn(&mut std::collections::BTreeMap<String, String>),
) {
    use mcap::records::Record;
    let bytes = std::fs::read(path).unwrap();
    let mut metadata: Vec<mcap::records::Metadata> = mcap::read::LinearReader::new(&bytes)
        .unwrap()
        .filter_map(|record| match record.unwrap() {
            Record::Metadata(metadata) => Some(metadata),
            _ => None,
        })
        .collect();
    assert_eq!(
        metadata.iter().map(|m| m.name.as_str()).collect::<Vec<_>>(),
        ["pvrkit.episode", "pvrkit.outcome"]
    );
    edit(&mut metadata[0].metadata);
    let mut out = std::io::Cursor::new(Vec::new());
    let mut writer = mcap::Writer::new(&mut out).unwrap();
    writer.write_metadata(&metadata[0]).unwrap();
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        writer.write(&message.unwrap()).unwrap();
    }
    writer.write_metadata(&metadata[1]).unwrap();
    writer.finish().unwrap();
    drop(writer);
    std::fs::write(path, out.into_inner()).unwrap();
}

/// A copy of the tiny archive in which `drawer-open/train/0` says it was
/// recorded with MuJoCo 2.0.0 (the others with the recorder's own).
fn mixed_archive(name: &str) -> std::path::PathBuf {
    let archive = scratch(name).join("archive");
    common::copy_dir(tiny_archive(), &archive);
    rewrite_episode_metadata(&archive.join("drawer-open/train/0.mcap"), |meta| {
        meta.insert("mujoco_version".into(), "2.0.0".into());
    });
    archive
}

#[test]
fn archive_info_shows_each_combination_of_versions_with_its_episodes() {
    let output = run_ok(pvrkit().args(["archive", "info", &tiny_archive().display().to_string()]));
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("versions: 1 combination(s)"), "{stdout}");
    let summary =
        EpisodeSummary::read(&Archive::open(tiny_archive()).unwrap().episodes[0].path).unwrap();
    let recorded = &summary.meta.all;
    // What the recorder wrote: every version, the renderer read from its GL context, pvrkit's.
    for key in ["mujoco_version", "gl_renderer", "gl_version", "egl_vendor"] {
        let value = &recorded[key];
        assert!(!value.starts_with("unknown"), "{key} = {value}");
        assert!(
            stdout.contains(value.as_str()),
            "{key} {value} not in\n{stdout}"
        );
    }
    assert_eq!(recorded["pvrkit_version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(recorded["gl_backend"], "egl");

    let mixed = mixed_archive("archive-info-mixed");
    let json = scratch("archive-info-mixed-json").join("info.json");
    let output = run_ok(
        pvrkit()
            .args(["archive", "info"])
            .arg(&mixed)
            .arg("--json")
            .arg(&json),
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("versions: 2 combination(s)"), "{stdout}");
    let row = |version: &str| {
        stdout
            .lines()
            .find(|line| line.contains(&format!("| {version} ")))
            .unwrap_or_else(|| panic!("no row of MuJoCo {version} in\n{stdout}"))
            .to_string()
    };
    assert!(row("2.0.0").starts_with("| 1 "), "{}", row("2.0.0"));
    assert!(row("2.0.0").contains("drawer-open/train/0"));
    let current = &recorded["mujoco_version"];
    assert!(row(current).starts_with("| 5 "), "{}", row(current));
    assert!(
        stdout.contains("mixed versions (MuJoCo: 2.0.0 (1 episode"),
        "{stdout}"
    );
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let counts: Vec<u64> = written["versions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["episodes"].as_u64().unwrap())
        .collect();
    assert_eq!(counts, [5, 1]);
    assert_eq!(written["splits"].as_array().unwrap().len(), 4);
}

#[test]
fn archive_validate_reports_mixed_versions_with_exit_status_3() {
    let mixed = mixed_archive("archive-validate-mixed");
    let output = pvrkit()
        .args(["archive", "validate"])
        .arg(&mixed)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert_eq!(output.status.code(), Some(3), "{stdout}");
    let current = EpisodeSummary::read(&mixed.join("drawer-open/train/1.mcap"))
        .unwrap()
        .meta
        .all["mujoco_version"]
        .clone();
    let line = stdout
        .lines()
        .find(|line| line.contains("mixed versions"))
        .unwrap_or_else(|| panic!("no mixed versions problem in\n{stdout}"));
    assert!(line.starts_with(&mixed.display().to_string()), "{line}");
    assert!(
        line.contains("MuJoCo: 2.0.0 (1 episode, e.g. drawer-open/train/0)")
            && line.contains(&format!("{current} (5 episodes, e.g. ")),
        "{line}"
    );
    // The rewritten episode is sound in every other respect: the mix is the one problem.
    assert!(stdout.contains("1 problem(s)"), "{stdout}");
}

/// `pvrkit record` of one more drawer-open train episode into `archive`.
fn record_one_more(archive: &std::path::Path, extra: &[&str]) -> std::process::Output {
    pvrkit()
        .arg("record")
        .arg("--out")
        .arg(archive)
        .args([
            "--tasks",
            "drawer-open",
            "--train-episodes",
            "3",
            "--test-episodes",
            "1",
            "--image-size",
            &TINY_SIZE.to_string(),
            "--workers",
            "1",
            "--render",
            "fast",
        ])
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn record_into_an_archive_of_other_versions_is_refused_unless_mixing_is_allowed() {
    let mixed = mixed_archive("record-mixed");
    let before = common::files(&mixed);
    let refused = record_one_more(&mixed, &[]);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(1), "{stderr}");
    let episode = mixed.join("drawer-open/train/0.mcap");
    assert!(
        stderr.contains(&format!(
            "{}: its episode {}",
            mixed.display(),
            episode.display()
        )) && stderr.contains("MuJoCo 2.0.0 (this recording: ")
            && stderr.contains("--allow-mixed-versions"),
        "{stderr}"
    );
    assert_eq!(common::files(&mixed), before, "nothing recorded");

    let allowed = record_one_more(&mixed, &["--allow-mixed-versions"]);
    assert!(
        allowed.status.success(),
        "{}",
        String::from_utf8_lossy(&allowed.stderr)
    );
    let archive = Archive::open(&mixed).unwrap();
    assert_eq!(archive.select("drawer-open", "train").count(), 3);

    // Episodes of a pvrkit before this lack the renderer's keys and pvrkit's
    // version: "not recorded" mixes with nothing, so recording beside them
    // needs no flag.
    let old = scratch("record-beside-old").join("archive");
    common::copy_dir(tiny_archive(), &old);
    for file in Archive::open(&old).unwrap().episodes {
        rewrite_episode_metadata(&file.path, |meta| {
            meta.retain(|key, _| {
                !key.starts_with("gl_") && key != "egl_vendor" && key != "pvrkit_version"
            });
        });
    }
    let beside_old = record_one_more(&old, &[]);
    assert!(
        beside_old.status.success(),
        "{}",
        String::from_utf8_lossy(&beside_old.stderr)
    );
    let validated = pvrkit()
        .args(["archive", "validate"])
        .arg(&old)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&validated.stdout);
    assert!(!stdout.contains("mixed versions"), "{stdout}");
}
