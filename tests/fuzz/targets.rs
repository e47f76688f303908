//! What each fuzz target reads: the library's own entry points for a file of
//! its kind, as the commands call them. A target returns the message of the
//! first error it meets, which must name the input file.

use std::path::{Path, PathBuf};

use pvrkit::archive::{validate, Episode, EpisodeFile, EpisodeSummary};
use pvrkit::cache::{self, Cache};
use pvrkit::encoders::checkpoint::Checkpoint;
use pvrkit::stats::table::{read_pairs, Layout, PairSpec};
use pvrkit::study::{Located, Study};

pub struct Target {
    /// Also the folder of its seeds, `tests/fixtures/fuzz/<name>/`.
    pub name: &'static str,
    /// Where the input is written, under the target's scratch directory (the
    /// extension and the folders matter to some readers).
    pub input_path: &'static str,
    pub read: fn(&Path) -> Result<(), String>,
    /// Makes the file the reader reads from the (mutated) input, for targets
    /// whose input is a part of a file; `None`: the input is the file.
    pub wrap: Option<fn(&[u8]) -> Vec<u8>>,
}

pub const MCAP_EPISODE: Target = Target {
    name: "mcap_episode",
    input_path: "archive/drawer-open/train/0.mcap",
    read: read_mcap_episode,
    wrap: None,
};

pub const CACHE_EPISODE: Target = Target {
    name: "cache_episode",
    input_path: "cache/bin-picking/train/0.parquet",
    read: read_cache_episode,
    wrap: None,
};

pub const CACHE_MANIFEST: Target = Target {
    name: "cache_manifest",
    input_path: "cache/_cache.json",
    read: read_cache_manifest,
    wrap: None,
};

pub const CHECKPOINT_TORCH: Target = Target {
    name: "checkpoint_torch",
    input_path: "weights.pth",
    read: read_checkpoint,
    wrap: None,
};

pub const CHECKPOINT_SAFETENSORS: Target = Target {
    name: "checkpoint_safetensors",
    input_path: "weights.safetensors",
    read: read_checkpoint,
    wrap: None,
};

pub const CHECKPOINT_PICKLE: Target = Target {
    name: "checkpoint_pickle",
    input_path: "weights.pth",
    read: read_checkpoint,
    wrap: Some(torch_zip_with_pickle),
};

pub const STUDY_TOML: Target = Target {
    name: "study_toml",
    input_path: "studies/study.toml",
    read: read_study,
    wrap: None,
};

pub const STATS_CSV: Target = Target {
    name: "stats_csv",
    input_path: "results.csv",
    read: read_stats_csv,
    wrap: None,
};

pub const STATS_PARQUET: Target = Target {
    name: "stats_parquet",
    input_path: "results.parquet",
    read: read_stats_parquet,
    wrap: None,
};

fn message(error: impl std::fmt::Display) -> String {
    error.to_string()
}

/// `Episode::read` (what `encode`, `inspect` and `archive validate` read), then
/// validation's checks, and the metadata-only read of `archive info`.
fn read_mcap_episode(path: &Path) -> Result<(), String> {
    let summary = EpisodeSummary::read(path);
    let episode = Episode::read(path).map_err(message)?;
    let file = EpisodeFile {
        task: "drawer-open".into(),
        split: "train".into(),
        seed: 0,
        path: path.to_path_buf(),
    };
    // Problems carry their file by construction; their text is checked for panics only.
    let _ = validate::check_episode(&file, &episode);
    summary.map(drop).map_err(message)
}

/// The cache directory's manifest, the one `_cache.json` seed.
fn seed_manifest() -> cache::Manifest {
    serde_json::from_str(include_str!(
        "../fixtures/fuzz/cache_manifest/mae-vitb16.json"
    ))
    .expect("the seed manifest parses")
}

/// The footer scan of `cache info` and `encode` (`Cache::stored`), then the
/// full read every consumer of a cache makes (`read_episode_file`).
fn read_cache_episode(path: &Path) -> Result<(), String> {
    let dir = path
        .ancestors()
        .nth(3)
        .expect("cache/<task>/<split>/<file>");
    let cache = Cache {
        dir: dir.to_path_buf(),
        manifest: seed_manifest(),
    };
    cache.stored().map_err(message)?;
    cache::read_episode_file(path).map(drop).map_err(message)
}

fn read_cache_manifest(path: &Path) -> Result<(), String> {
    Cache::open(path.parent().expect("cache/_cache.json"))
        .map(drop)
        .map_err(message)
}

/// What `pvr inspect` and `encode --weights` do with a checkpoint: list its
/// tensors, then load the float tensors of every nesting that holds some.
fn read_checkpoint(path: &Path) -> Result<(), String> {
    let checkpoint = Checkpoint::open(path).map_err(message)?;
    for (nesting, _) in checkpoint.nestings() {
        checkpoint.load(&[nesting.as_str()]).map_err(message)?;
    }
    Ok(())
}

/// The committed `torch.save` seed with `pickle` as its `data.pkl`. The zip
/// checks a CRC over each entry, so mutations of the whole file seldom reach
/// the unpickler; this target mutates the pickle alone.
fn torch_zip_with_pickle(pickle: &[u8]) -> Vec<u8> {
    use std::io::Write;
    use zip::write::SimpleFileOptions;
    static ENTRIES: std::sync::OnceLock<Vec<(String, Vec<u8>)>> = std::sync::OnceLock::new();
    let entries = ENTRIES.get_or_init(|| {
        let seed = include_bytes!("../fixtures/fuzz/checkpoint_torch/dino-vitb16.pth");
        let mut archive =
            zip::ZipArchive::new(std::io::Cursor::new(&seed[..])).expect("the seed is a zip");
        (0..archive.len())
            .map(|index| {
                let mut entry = archive.by_index(index).expect("seed entry");
                let mut bytes = Vec::new();
                std::io::Read::read_to_end(&mut entry, &mut bytes).expect("seed entry reads");
                let name = entry.name().expect("seed entry name").into_owned();
                (name, bytes)
            })
            .collect()
    });
    let mut writer = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let stored = SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, bytes) in entries {
        writer.start_file(name.as_str(), stored).expect("zip entry");
        let content = if name.ends_with("data.pkl") {
            pickle
        } else {
            bytes
        };
        writer.write_all(content).expect("zip write");
    }
    writer.finish().expect("zip finishes").into_inner()
}

/// What `study status` and `study run` do before touching any output: parse,
/// compute each PVR's cache key, expand the work items. (`Study::locate` is
/// left out: it gives an existing archive directory an identity file, and a
/// mutated path may name any directory.)
fn read_study(path: &Path) -> Result<(), String> {
    let study = Study::load(path).map_err(message)?;
    let mut caches = std::collections::BTreeMap::new();
    for pvr in &study.pvrs {
        let key = study.cache_key(pvr).map_err(message)?;
        caches.insert(
            pvr.id.clone(),
            cache::store_dir(&study.cache_root(), &key, None),
        );
    }
    let located = Located {
        archive_id: None,
        caches,
        ..Located::default()
    };
    study.work_items(&located, None);
    Ok(())
}

fn read_stats_csv(path: &Path) -> Result<(), String> {
    let long = PairSpec {
        a: "none".into(),
        b: "flare".into(),
        layout: Layout::Long {
            condition: "augment".into(),
            value: "success".into(),
        },
        key: vec!["pvr".into(), "task".into(), "seed".into()],
        by: vec![],
    };
    let wide = PairSpec {
        a: "te".into(),
        b: "flare".into(),
        layout: Layout::Wide,
        key: vec![],
        by: vec!["task".into()],
    };
    read_both(path, &long, &wide)
}

fn read_stats_parquet(path: &Path) -> Result<(), String> {
    let long = PairSpec {
        a: "none".into(),
        b: "te".into(),
        layout: Layout::Long {
            condition: "augmentation".into(),
            value: "success".into(),
        },
        key: vec![
            "pvr".into(),
            "task".into(),
            "seed".into(),
            "episode_seed".into(),
        ],
        by: vec!["task".into()],
    };
    let wide = PairSpec {
        a: "success".into(),
        b: "steps".into(),
        layout: Layout::Wide,
        key: vec![],
        by: vec![],
    };
    read_both(path, &long, &wide)
}

/// `stats` in both layouts. A seed suits one of them, so the other's error is
/// expected; either way every error must name the file, so an error that
/// does not is the one returned.
fn read_both(path: &Path, long: &PairSpec, wide: &PairSpec) -> Result<(), String> {
    let name = path.display().to_string();
    let errors: Vec<String> = [long, wide]
        .into_iter()
        .filter_map(|spec| read_pairs(path, spec).err().map(message))
        .collect();
    match errors.iter().find(|error| !error.contains(&name)) {
        Some(unnamed) => Err(unnamed.clone()),
        None if errors.len() == 2 => Err(errors[0].clone()),
        None => Ok(()),
    }
}

pub fn all() -> [&'static Target; 9] {
    [
        &MCAP_EPISODE,
        &CACHE_EPISODE,
        &CACHE_MANIFEST,
        &CHECKPOINT_TORCH,
        &CHECKPOINT_PICKLE,
        &CHECKPOINT_SAFETENSORS,
        &STUDY_TOML,
        &STATS_CSV,
        &STATS_PARQUET,
    ]
}

/// The committed seeds and regression inputs of `target`, by file name.
pub fn seeds(target: &Target) -> Vec<(PathBuf, Vec<u8>)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/fuzz")
        .join(target.name);
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| entry.expect("seed entry").path())
        .filter(|path| path.is_file())
        .collect();
    paths.sort();
    paths
        .into_iter()
        .map(|path| {
            let bytes = std::fs::read(&path).expect("seed reads");
            (path, bytes)
        })
        .collect()
}
