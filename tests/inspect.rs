//! `pvrkit inspect` end to end: the real binary on the tiny archive and two
//! real caches (pixels, random-resnet18), the recording read back by the
//! rerun CLI of the venv (rerun-sdk 0.41).

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use common::{
    pixels_cache, pvrkit, python, record_sized, resnet_test_cache, run_ok, scratch, tiny_archive,
};
use pvrkit::cache::{Cache, Selection};

const EPISODE: &str = "drawer-open/test/1000000";

/// The rerun CLI installed with rerun-sdk, next to the venv's Python.
fn rerun() -> Command {
    Command::new(python().with_file_name("rerun"))
}

/// Steps of `EPISODE`, from the cache.
fn episode_length() -> usize {
    let cache = Cache::open(pixels_cache()).unwrap();
    let features = cache
        .load(&Selection {
            splits: Some(vec!["test".into()]),
            tasks: Some(vec!["drawer-open".into()]),
        })
        .unwrap();
    features.episodes[0].rows.len()
}

/// What `rerun rrd print` lists for the recording store (the blueprint store
/// left out): rows summed over chunks, and the data columns, per entity path.
fn entities(rrd: &Path) -> BTreeMap<String, (usize, Vec<String>)> {
    let output = run_ok(rerun().args(["rrd", "print"]).arg(rrd));
    let text = String::from_utf8_lossy(&output.stdout);
    let mut found: BTreeMap<String, (usize, Vec<String>)> = BTreeMap::new();
    let mut in_recording = false;
    for line in text.lines() {
        match line.trim() {
            "Recording," => in_recording = true,
            "Blueprint," => in_recording = false,
            _ => {}
        }
        // Chunk(<id>) with <n> rows (<size>) - <entity> - data columns: [<columns>]
        let Some(rest) = line.strip_prefix("Chunk(") else {
            continue;
        };
        if !in_recording {
            continue;
        }
        let parts: Vec<&str> = rest.split(" - ").collect();
        let rows: usize = parts[0]
            .split(" with ")
            .nth(1)
            .and_then(|s| s.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no row count in {line}"));
        let columns = parts[2]
            .trim_start_matches("data columns: [")
            .trim_end_matches(']')
            .split(' ')
            .map(String::from);
        let entry = found.entry(parts[1].to_string()).or_default();
        entry.0 += rows;
        entry.1.extend(columns);
    }
    found
}

/// Runs `pvrkit inspect` of `episode` with the pixels cache, which must fail;
/// returns its stderr.
fn refused(archive: &Path, episode: &str, out: &Path) -> String {
    let output = pvrkit()
        .args([
            "inspect",
            "--archive",
            &archive.display().to_string(),
            "--cache",
            &pixels_cache().display().to_string(),
            "--episode",
            episode,
            "--out",
            &out.display().to_string(),
        ])
        .output()
        .unwrap();
    assert!(!output.status.success());
    String::from_utf8_lossy(&output.stderr).into_owned()
}

#[test]
fn one_episode_with_two_pvrs_gives_a_recording_rerun_reads() {
    let out = scratch("inspect-one").join("episode.rrd");
    let caches = format!(
        "{},{}",
        pixels_cache().display(),
        resnet_test_cache().display()
    );
    let output = run_ok(pvrkit().args([
        "inspect",
        "--archive",
        &tiny_archive().display().to_string(),
        "--cache",
        &caches,
        "--episode",
        EPISODE,
        "--out",
        &out.display().to_string(),
    ]));
    let stdout = String::from_utf8_lossy(&output.stdout);
    let length = episode_length();
    assert!(
        stdout.contains(&format!("{EPISODE}: {length} steps")),
        "{stdout}"
    );

    run_ok(rerun().args(["rrd", "verify"]).arg(&out));

    let mut found = entities(&out);
    found.remove("/__properties");
    let mut wanted: BTreeMap<String, usize> = BTreeMap::new();
    for path in ["camera/corner", "progress", "success"] {
        wanted.insert(format!("/{path}"), length);
    }
    for group in ["action", "proprio"] {
        for axis in ["x", "y", "z", "gripper"] {
            wanted.insert(format!("/{group}/{axis}"), length);
        }
    }
    for pvr in ["pixels", "random-resnet18"] {
        wanted.insert(format!("/{pvr}/pca/current"), length);
        wanted.insert(format!("/{pvr}/cosine_next"), length - 1);
        // Static: the whole trajectory, and the PVR's description.
        wanted.insert(format!("/{pvr}/pca/points"), 1);
        wanted.insert(format!("/{pvr}/pca/path"), 1);
        wanted.insert(format!("/{pvr}/info"), 1);
    }
    let rows: BTreeMap<String, usize> = found.iter().map(|(k, v)| (k.clone(), v.0)).collect();
    assert_eq!(rows, wanted);
    let has = |entity: &str, column: &str| found[entity].1.iter().any(|c| c == column);
    assert!(has("/camera/corner", "Image:buffer"));
    assert!(has("/action/gripper", "Scalars:scalars"));
    assert!(has("/random-resnet18/pca/points", "Points3D:colors"));
    assert!(has("/pixels/pca/path", "LineStrips3D:strips"));
}

#[test]
fn several_episodes_go_under_their_ids() {
    let out = scratch("inspect-several").join("two.rrd");
    run_ok(pvrkit().args([
        "inspect",
        "--archive",
        &tiny_archive().display().to_string(),
        "--cache",
        &pixels_cache().display().to_string(),
        "--episode",
        EPISODE,
        "--episode",
        "button-press-wall/train/0",
        "--out",
        &out.display().to_string(),
    ]));
    run_ok(rerun().args(["rrd", "verify"]).arg(&out));
    let found = entities(&out);
    let length = episode_length();
    assert_eq!(found[&format!("/{EPISODE}/camera/corner")].0, length);
    assert_eq!(
        found[&format!("/{EPISODE}/pixels/cosine_next")].0,
        length - 1
    );
    assert!(found.contains_key("/button-press-wall/train/0/pixels/pca/current"));
    assert!(!found.contains_key("/camera/corner"), "{found:?}");
}

#[test]
fn an_unknown_episode_is_refused_with_ones_that_exist() {
    let out = scratch("inspect-unknown").join("none.rrd");
    let stderr = refused(tiny_archive(), "drawer-open/test/7", &out);
    assert!(
        stderr.contains("drawer-open/test/7") && stderr.contains(EPISODE),
        "{stderr}"
    );
    assert!(!out.exists());
}

#[test]
fn a_cache_of_other_frames_is_refused() {
    // The same episode id recorded at 32×32: the 64×64 pixels cache does not fit it.
    let archive = scratch("inspect-other-size").join("archive");
    record_sized(&archive, "drawer-open", 0, 1, 32);
    let out = archive.with_file_name("refused.rrd");
    let stderr = refused(&archive, EPISODE, &out);
    assert!(
        stderr.contains("64×64") && stderr.contains("32×32") && stderr.contains("1000000.mcap"),
        "{stderr}"
    );
    assert!(!out.exists());
}

#[test]
fn rerun_reads_an_archive_mcap_file_itself() {
    // What `rerun FILE.mcap` shows: rerun's MCAP importer decodes
    // foxglove.RawImage as an image and pvrkit.Step through the embedded schema.
    let mcap = tiny_archive().join(format!("{EPISODE}.mcap"));
    run_ok(rerun().args(["mcap", "check"]).arg(&mcap));
    let out = scratch("inspect-mcap").join("archive-episode.rrd");
    run_ok(
        rerun()
            .args(["mcap", "convert"])
            .arg(&mcap)
            .arg("-o")
            .arg(&out),
    );
    run_ok(rerun().args(["rrd", "verify"]).arg(&out));
    let found = entities(&out);
    let length = episode_length();
    let image = &found["/camera/corner/image"];
    assert!(image.1.iter().any(|c| c == "Image:buffer"), "{found:?}");
    // One more row: the channel's static description (McapChannel, McapSchema).
    assert_eq!(image.0, length + 1, "{found:?}");
    let step = &found["/robot/step"];
    assert!(
        step.1.iter().any(|c| c == "pvrkit.Step:message"),
        "{found:?}"
    );
}
