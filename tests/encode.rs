//! The cache stage end to end: encode the tiny recorded archive with the real
//! binary, and check incrementality, resumption, sharding and what outside
//! readers see.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::{encode, files, pvrkit, python, resnet_test_cache, run_ok, scratch, tiny_archive};
use pvrkit::cache::{read_episode_file, Cache, Selection};

/// Every cache file's rows, by relative path.
fn contents(cache: &Path) -> Vec<(PathBuf, pvrkit::cache::EpisodeRows)> {
    Cache::open(cache)
        .expect("cache opens")
        .stored()
        .expect("files list")
        .into_iter()
        .map(|stored| {
            let rows = read_episode_file(&stored.path).expect("file reads");
            (stored.path.strip_prefix(cache).unwrap().to_path_buf(), rows)
        })
        .collect()
}

#[test]
fn pixels_cache_holds_every_frame_and_a_rerun_is_a_no_op() {
    let dir = scratch("encode-pixels").join("cache");
    let first = encode(&dir, "pixels", &[]);
    assert!(first.contains("encoded 6 episode(s)"), "{first}");
    let cache = Cache::open(&dir).unwrap();
    let features = cache.load(&Selection::default()).unwrap();
    let archive = pvrkit::archive::Archive::open(tiny_archive()).unwrap();
    let mut frames = 0;
    for file in &archive.episodes {
        frames += pvrkit::archive::Episode::read(&file.path)
            .unwrap()
            .steps
            .len();
    }
    assert_eq!(features.rows(), frames);
    assert_eq!(features.episodes.len(), 6);
    assert!(features.values.iter().all(|v| (0.0..=1.0).contains(v)));

    let modified = |dir: &Path| -> Vec<_> {
        contents(dir)
            .into_iter()
            .map(|(path, _)| {
                std::fs::metadata(dir.join(&path))
                    .unwrap()
                    .modified()
                    .unwrap()
            })
            .collect()
    };
    let before = modified(&dir);
    let second = encode(&dir, "pixels", &[]);
    assert!(
        second.contains("nothing to encode: 6 episode(s) unchanged"),
        "{second}"
    );
    assert_eq!(modified(&dir), before, "no file was rewritten");
}

#[test]
fn a_changed_episode_is_encoded_again() {
    let archive_copy = scratch("encode-changed").join("archive");
    let source = tiny_archive();
    for file in pvrkit::archive::Archive::open(source).unwrap().episodes {
        let target = archive_copy.join(file.path.strip_prefix(source).unwrap());
        std::fs::create_dir_all(target.parent().unwrap()).unwrap();
        std::fs::copy(&file.path, &target).unwrap();
    }
    let dir = archive_copy.parent().unwrap().join("cache");
    let run = |dir: &Path| {
        let output = run_ok(pvrkit().args([
            "encode",
            "--archive",
            &archive_copy.display().to_string(),
            "--pvr",
            "pixels",
            "--cache",
            &dir.display().to_string(),
        ]));
        String::from_utf8_lossy(&output.stdout).into_owned()
    };
    run(&dir);
    // Replace one episode with another recording (a different file).
    let a = archive_copy.join("drawer-open/train/0.mcap");
    let b = archive_copy.join("drawer-open/train/1.mcap");
    std::fs::copy(&b, &a).unwrap();
    let again = run(&dir);
    assert!(
        again.contains("encoded 1 episode(s) (5 unchanged"),
        "{again}"
    );
}

#[test]
fn two_shards_make_the_same_dataset_as_one_run() {
    let whole = scratch("encode-shards-whole").join("cache");
    encode(&whole, "pixels", &[]);
    let sharded = scratch("encode-shards-split").join("cache");
    // Side by side, as a study's shard items run under Ray: each its half.
    let (one, two) = std::thread::scope(|scope| {
        let one = scope.spawn(|| encode(&sharded, "pixels", &["--shard", "1/2"]));
        let two = scope.spawn(|| encode(&sharded, "pixels", &["--shard", "2/2"]));
        (one.join().unwrap(), two.join().unwrap())
    });
    assert!(
        one.contains("encoded 3 episode(s)") && two.contains("encoded 3 episode(s)"),
        "{one}{two}"
    );
    assert_eq!(contents(&whole), contents(&sharded));
    // Byte for byte, too: the same inputs make the same files, however the work was split.
    let bytes = |cache: &Path| -> Vec<(PathBuf, Vec<u8>)> {
        let mut files: Vec<_> = files(cache)
            .into_iter()
            .filter(|path| path.extension().is_some_and(|ext| ext == "parquet"))
            .map(|path| {
                let bytes = std::fs::read(cache.join(&path)).unwrap();
                (path, bytes)
            })
            .collect();
        files.sort();
        files
    };
    let (whole_files, sharded_files) = (bytes(&whole), bytes(&sharded));
    assert_eq!(whole_files.len(), 6);
    assert!(whole_files == sharded_files, "cache files differ in bytes");
}

#[test]
fn random_resnet18_features_are_512_d_and_deterministic() {
    let reference = resnet_test_cache();
    let cache = Cache::open(reference).unwrap();
    assert_eq!(cache.manifest.feature_dim, 512);
    assert_eq!(cache.manifest.key.pvr, "random-resnet18");
    let features = cache.load(&Selection::split("test")).unwrap();
    assert_eq!(features.episodes.len(), 2);
    // Frames differ, so features do.
    assert_ne!(features.row(0), features.row(features.rows() - 1));
}

#[test]
fn a_killed_encode_resumes_to_the_same_content() {
    let dir = scratch("encode-killed").join("cache");
    let archive = tiny_archive().display().to_string();
    let mut child = Command::new(env!("CARGO_BIN_EXE_pvrkit"))
        .args([
            "encode",
            "--archive",
            &archive,
            "--pvr",
            "random-resnet18",
            "--splits",
            "test",
            "--batch",
            "16",
            "--cache",
            &dir.display().to_string(),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once it has started writing (the manifest exists) but before it is done.
    let started = Instant::now();
    while !dir.join("_cache.json").exists() && started.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(500));
    let finished_early = child.try_wait().unwrap().is_some();
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !finished_early,
        "the encode finished before it could be killed"
    );
    assert!(
        dir.join("_cache.lock").exists(),
        "a killed writer leaves its lock behind"
    );

    let resumed = encode(
        &dir,
        "random-resnet18",
        &["--splits", "test", "--batch", "16"],
    );
    assert!(resumed.contains("encoded"), "{resumed}");
    assert_eq!(contents(&dir), contents(resnet_test_cache()));
    let leftovers: Vec<_> = files(&dir)
        .into_iter()
        .filter(|p| {
            let name = p.file_name().unwrap().to_string_lossy().to_string();
            name.starts_with(".tmp-") || name == "_cache.lock"
        })
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn a_cache_of_another_pvr_is_refused() {
    let dir = scratch("encode-mixed").join("cache");
    encode(&dir, "pixels", &["--splits", "test"]);
    let output = pvrkit()
        .args([
            "encode",
            "--archive",
            &tiny_archive().display().to_string(),
            "--pvr",
            "random-resnet18",
            "--cache",
            &dir.display().to_string(),
        ])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("another key") && stderr.contains("pixels"),
        "{stderr}"
    );
}

#[test]
fn an_unknown_pvr_lists_the_valid_ids() {
    let output = pvrkit()
        .args([
            "encode",
            "--archive",
            &tiny_archive().display().to_string(),
            "--pvr",
            "resnet-9000",
            "--cache",
            &scratch("encode-unknown").join("c").display().to_string(),
        ])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("resnet-9000")
            && stderr.contains("mocov2-resnet50")
            && stderr.contains("random-resnet18"),
        "{stderr}"
    );
}

#[test]
fn pyarrow_pandas_and_duckdb_read_the_cache_as_documented() {
    let dir = scratch("encode-readers").join("cache");
    encode(&dir, "pixels", &[]);
    let script = r#"
import sys, json, pyarrow.dataset as ds, pandas as pd, duckdb
root = sys.argv[1]
table = ds.dataset(root, format="parquet").to_table()
schema = {f.name: str(f.type) for f in table.schema}
frame = pd.read_parquet(root)
count = duckdb.sql(f"select count(*), count(distinct episode_id), max(progress) from read_parquet('{root}/**/*.parquet')").fetchall()[0]
meta = ds.dataset(root, format="parquet").files
import pyarrow.parquet as pq
kv = pq.ParquetFile(meta[0]).metadata.metadata
print(json.dumps({"schema": schema, "rows": table.num_rows, "pandas_rows": len(frame),
    "feature_len": len(frame["feature"].iloc[0]), "duckdb": list(count),
    "version": kv[b"pvrkit.version"].decode(), "key": json.loads(kv[b"pvrkit.key"])["pvr"]}))
"#;
    let output = run_ok(Command::new(python()).args(["-c", script, &dir.display().to_string()]));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).expect("json");
    let schema = &report["schema"];
    assert_eq!(schema["episode_id"], "string");
    assert_eq!(schema["seed"], "uint64");
    assert_eq!(schema["step"], "uint32");
    assert_eq!(schema["progress"], "float");
    assert_eq!(
        schema["proprio"],
        "fixed_size_list<item: float not null>[4]"
    );
    assert_eq!(
        schema["feature"],
        "fixed_size_list<item: float not null>[3072]"
    );
    let rows = report["rows"].as_u64().unwrap();
    assert_eq!(report["pandas_rows"].as_u64(), Some(rows));
    assert_eq!(report["feature_len"], 3072);
    assert_eq!(report["duckdb"][0].as_u64(), Some(rows));
    assert_eq!(report["duckdb"][1], 6);
    assert_eq!(report["duckdb"][2], 1.0);
    assert_eq!(report["version"], pvrkit::VERSION);
    assert_eq!(report["key"], "pixels");
}

/// Full-size ResNet-50 and ViT-B/16 with closed-form weights in their
/// published checkpoint layouts' canonical form: the real architectures run
/// end to end and their weights enter the cache key.
#[test]
fn fixture_weight_resnet50_and_vitb16_encode_the_archive() {
    let dir = scratch("encode-fixture-weights");
    for (pvr, dim) in [("vicregl-resnet50", 2048), ("mae-vitb16", 768)] {
        let weights = dir.join(format!("{pvr}.safetensors"));
        run_ok(pvrkit().args([
            "pvr",
            "synth-weights",
            "--pvr",
            pvr,
            "--out",
            &weights.display().to_string(),
        ]));
        let cache = dir.join(format!("cache-{pvr}"));
        let stdout = encode(
            &cache,
            pvr,
            &[
                "--weights",
                &weights.display().to_string(),
                "--splits",
                "test",
                "--tasks",
                "drawer-open",
                "--batch",
                "16",
            ],
        );
        assert!(stdout.contains("encoded 1 episode(s)"), "{stdout}");
        let opened = Cache::open(&cache).unwrap();
        assert_eq!(opened.manifest.feature_dim, dim);
        let sha = opened
            .manifest
            .key
            .weights_sha256
            .clone()
            .expect("weights in the key");
        assert_eq!(sha, pvrkit::cache::file_sha256(&weights).unwrap());
        let features = opened.load(&Selection::default()).unwrap();
        assert_eq!(features.episodes.len(), 1);
        assert!(features.values.iter().all(|v| v.is_finite()));
        assert_ne!(features.row(0), features.row(features.rows() - 1));
        std::fs::remove_file(&weights).unwrap();
    }
}

/// A cut-off archive file: its complete chunks are encoded with a warning, or
/// the episode is skipped with `--skip-damaged`.
#[test]
fn a_truncated_episode_is_encoded_as_far_as_it_goes_or_skipped() {
    let dir = scratch("encode-truncated");
    let archive = dir.join("archive");
    common::copy_dir(common::full_size_archive(), &archive);
    let file = archive.join("drawer-open/train/0.mcap");
    let bytes = std::fs::read(&file).unwrap();
    let complete = pvrkit::archive::Episode::read(&file).unwrap().steps.len();
    std::fs::write(&file, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let recovered = pvrkit::archive::Episode::read(&file).unwrap().steps.len();
    assert!(
        recovered > 0 && recovered < complete,
        "{recovered} of {complete}"
    );

    let run = |cache: &Path, extra: &[&str]| {
        let mut command = pvrkit();
        command.args([
            "encode",
            "--archive",
            &archive.display().to_string(),
            "--pvr",
            "pixels",
            "--cache",
            &cache.display().to_string(),
        ]);
        run_ok(command.args(extra))
    };
    let output = run(&dir.join("cache"), &[]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("cut off at byte") && stderr.contains(&format!("{recovered} step(s)")),
        "{stderr}"
    );
    let features = Cache::open(&dir.join("cache"))
        .unwrap()
        .load(&Selection::default())
        .unwrap();
    assert_eq!(features.rows(), recovered);

    let output = run(&dir.join("cache-skipped"), &["--skip-damaged"]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("1 skipped"), "{stdout}");
}

/// `--dtype f16` features go to a cache of their own key, never mixed with
/// f32 ones (`encoders::tests` checks the numbers of the f16 path); bf16 on the
/// CPU, and `--device cuda` in a build without CUDA, say what to do instead.
#[test]
fn f16_features_have_a_key_of_their_own_and_missing_paths_say_so() {
    let dir = scratch("encode-f16");
    let (f32_dir, f16_dir) = (dir.join("f32"), dir.join("f16"));
    let split = ["--splits", "test", "--device", "cpu"];
    encode(&f32_dir, "pixels16", &split);
    encode(
        &f16_dir,
        "pixels16",
        &[&split[..], &["--dtype", "f16"]].concat(),
    );
    let (f32_cache, f16_cache) = (
        Cache::open(&f32_dir).unwrap(),
        Cache::open(&f16_dir).unwrap(),
    );
    assert_eq!(f16_cache.manifest.key.preprocessing["precision"], "f16");
    assert!(f32_cache
        .manifest
        .key
        .preprocessing
        .get("precision")
        .is_none());
    assert_ne!(f16_cache.manifest.key.hash(), f32_cache.manifest.key.hash());
    let compared = run_ok(
        pvrkit()
            .args(["cache", "compare", "--json"])
            .args([&f32_dir, &f16_dir]),
    );
    let compared: serde_json::Value = serde_json::from_slice(&compared.stdout).unwrap();
    assert_eq!(
        compared["rows"],
        f32_cache.load(&Selection::split("test")).unwrap().rows()
    );
    assert_eq!(compared["missing"], 0);

    let refused = |extra: &[&str], cache: &Path| -> String {
        let output = pvrkit()
            .args(["encode", "--archive", &tiny_archive().display().to_string()])
            .args(["--splits", "test"])
            .args(extra)
            .arg("--cache")
            .arg(cache)
            .output()
            .unwrap();
        assert!(!output.status.success(), "{extra:?} was not refused");
        String::from_utf8_lossy(&output.stderr).into_owned()
    };
    // f16 features into the f32 cache: another key.
    let mixed = refused(&["--pvr", "pixels16", "--dtype", "f16"], &f32_dir);
    assert!(mixed.contains(&f32_dir.display().to_string()), "{mixed}");
    let bf16 = refused(
        &[
            "--pvr",
            "random-resnet18",
            "--dtype",
            "bf16",
            "--device",
            "cpu",
        ],
        &dir.join("bf16"),
    );
    assert!(
        bf16.contains("--device cpu: bf16 is a GPU precision"),
        "{bf16}"
    );

    if !cfg!(feature = "cuda") {
        let output = pvrkit()
            .args(["encode", "--archive", &tiny_archive().display().to_string()])
            .args(["--pvr", "pixels", "--device", "cuda"])
            .args(["--cache", &dir.join("cuda").display().to_string()])
            .output()
            .unwrap();
        assert_eq!(output.status.code(), Some(1));
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(
            stderr.contains("cuda") && stderr.contains("built without CUDA"),
            "{stderr}"
        );
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
}
