//! The `pvrkit` Python module (cargo feature `python`, built by `scripts/setup.sh`;
//! `maturin build` makes a wheel):
//!
//! ```python
//! import pvrkit
//! policy = pvrkit.Policy.load("runs/pixels/drawer-open/te/seed0")
//! policy.reset()                                  # before every episode
//! action = policy.act(frame, obs[:4], step)       # frame: uint8 HxWx3, upright RGB
//! data = pvrkit.read_cache("cache/pixels", split="train", task="drawer-open")
//! data["features"].shape                          # (frames, dim), float32
//! ```
//!
//! Everything between the frame and the action — preprocessing, encoder,
//! augmentation with its history, MLP — is the Rust code of
//! `pvrkit::policy::act`; this file only converts arrays and errors.

use std::path::PathBuf;

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::cache::{Cache, Selection, ACTION_DIM, PROPRIO_DIM};
use crate::device::DeviceRequest;
use crate::image::RgbImage;
use crate::policy::act::ImagePolicy;
use crate::policy::ChunkExecution;
use crate::Error;

fn to_py(error: Error) -> PyErr {
    match error {
        Error::Io { .. } => PyOSError::new_err(error.to_string()),
        other => PyValueError::new_err(other.to_string()),
    }
}

/// A trained policy: frame + proprio + step → action.
#[pyclass(module = "pvrkit")]
struct Policy {
    inner: ImagePolicy,
}

#[pymethods]
impl Policy {
    /// Loads a run directory (`pvrkit train --out`); `weights` is the PVR's
    /// weights file for PVRs that have one [default: as `pvrkit encode` finds it].
    /// `chunk_execution`: how a causal transformer executes its action chunks
    /// (`receding`, `open-loop`, `temporal-ensemble`; ignored by the MLP).
    /// `device`: where the PVR encoder runs (`cpu`, `cuda`, `auto`; default `cpu`).
    #[staticmethod]
    #[pyo3(signature = (run_dir, weights = None, chunk_execution = None, device = None))]
    fn load(
        run_dir: PathBuf,
        weights: Option<PathBuf>,
        chunk_execution: Option<String>,
        device: Option<String>,
    ) -> PyResult<Self> {
        let device = match device {
            None => DeviceRequest::default(),
            Some(name) => {
                <DeviceRequest as clap::ValueEnum>::from_str(&name, false).map_err(|_| {
                    PyValueError::new_err(format!("device {name:?}: expected cpu, cuda or auto"))
                })?
            }
        };
        let mut inner = ImagePolicy::load(&run_dir, weights.as_deref(), device).map_err(to_py)?;
        if let Some(mode) = chunk_execution {
            let mode =
                <ChunkExecution as clap::ValueEnum>::from_str(&mode, false).map_err(|_| {
                    PyValueError::new_err(format!(
                    "chunk_execution {mode:?}: expected receding, open-loop or temporal-ensemble"
                ))
                })?;
            inner.policy.run.policy.set_chunk_execution(mode);
        }
        Ok(Policy { inner })
    }

    /// Forgets the episode's history (FLARE's, the transformer's window and
    /// chunks): call before every episode, with its task (which a policy
    /// trained with a one-hot of its task needs).
    #[pyo3(signature = (task = None))]
    fn reset(&mut self, task: Option<String>) -> PyResult<()> {
        self.inner.reset(task.as_deref()).map_err(to_py)
    }

    /// How the policy executes its action chunks (None: one action per step).
    fn chunk_execution(&self) -> Option<String> {
        self.inner
            .policy
            .run
            .policy
            .chunk_execution()
            .map(|mode| mode.to_string())
    }

    /// The action (4 float32) at step `step` of the episode.
    fn act<'py>(
        &mut self,
        py: Python<'py>,
        image: PyReadonlyArray3<'py, u8>,
        proprio: [f32; PROPRIO_DIM],
        step: u32,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let image = rgb_image(&image)?;
        let action: [f32; ACTION_DIM] = self.inner.act(&image, &proprio, step).map_err(to_py)?;
        Ok(PyArray1::from_slice(py, &action))
    }

    /// The PVR features of the episode's next frame (float32, the cache's
    /// feature dim); for a video PVR, of the frame buffer that frame ends.
    /// Only `act` moves the buffer on.
    fn encode<'py>(
        &self,
        py: Python<'py>,
        image: PyReadonlyArray3<'py, u8>,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let image = rgb_image(&image)?;
        Ok(PyArray1::from_vec(
            py,
            self.inner.encode(&image).map_err(to_py)?,
        ))
    }

    /// Seconds `act` has spent in the PVR encoder since loading (its
    /// preprocessing included; the rest of `act` is the policy's).
    #[getter]
    fn encode_seconds(&self) -> f64 {
        self.inner.encode_seconds
    }

    /// `run.json` as a dict.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = serde_json::to_string(&self.inner.policy.run.info)
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        py.import("json")?.call_method1("loads", (text,))
    }
}

fn rgb_image(image: &PyReadonlyArray3<'_, u8>) -> PyResult<RgbImage> {
    let shape = image.shape();
    if shape[2] != 3 {
        return Err(PyValueError::new_err(format!(
            "image must be uint8 HxWx3 (RGB), got shape {shape:?}"
        )));
    }
    // Row-major copy whatever the strides (a flipped frame[::-1] view included).
    let data: Vec<u8> = image.as_array().iter().copied().collect();
    Ok(RgbImage {
        width: shape[1] as u32,
        height: shape[0] as u32,
        data,
    })
}

/// A cache's rows as numpy arrays: `features` (frames × dim, float32),
/// `progress`, `step`, `proprio` (frames × 4), `action` (frames × 4),
/// `success`, `episode` (index into `episode_ids`), and per episode
/// `episode_ids`, `tasks`, `splits`, `seeds`, plus `key_hash` and `pvr`.
#[pyfunction]
#[pyo3(signature = (cache_dir, split = None, task = None))]
fn read_cache<'py>(
    py: Python<'py>,
    cache_dir: PathBuf,
    split: Option<String>,
    task: Option<String>,
) -> PyResult<Bound<'py, PyDict>> {
    let cache = Cache::open(&cache_dir).map_err(to_py)?;
    let selection = Selection {
        splits: split.map(|s| vec![s]),
        tasks: task.map(|t| vec![t]),
    };
    let features = cache.load(&selection).map_err(to_py)?;
    let rows = features.rows();
    let dim = features.dim;
    let mut episode = vec![0u32; rows];
    for (index, span) in features.episodes.iter().enumerate() {
        episode[span.rows.clone()].fill(index as u32);
    }
    let flat = |pairs: &[[f32; 4]]| pairs.iter().flatten().copied().collect::<Vec<f32>>();
    let out = PyDict::new(py);
    out.set_item(
        "features",
        PyArray1::from_vec(py, features.values.clone()).reshape([rows, dim])?,
    )?;
    out.set_item("progress", PyArray1::from_slice(py, &features.progress))?;
    out.set_item("step", PyArray1::from_slice(py, &features.step))?;
    out.set_item(
        "proprio",
        PyArray1::from_vec(py, flat(&features.proprio)).reshape([rows, PROPRIO_DIM])?,
    )?;
    out.set_item(
        "action",
        PyArray1::from_vec(py, flat(&features.action)).reshape([rows, ACTION_DIM])?,
    )?;
    out.set_item("success", PyArray1::from_slice(py, &features.success))?;
    out.set_item("episode", PyArray1::from_vec(py, episode))?;
    let per_episode = |f: fn(&crate::cache::EpisodeSpan) -> String| {
        features.episodes.iter().map(f).collect::<Vec<_>>()
    };
    out.set_item("episode_ids", per_episode(|e| e.id.clone()))?;
    out.set_item("tasks", per_episode(|e| e.task.clone()))?;
    out.set_item("splits", per_episode(|e| e.split.clone()))?;
    out.set_item(
        "seeds",
        features.episodes.iter().map(|e| e.seed).collect::<Vec<_>>(),
    )?;
    out.set_item("key_hash", &cache.manifest.key_hash)?;
    out.set_item("pvr", &cache.manifest.key.pvr)?;
    Ok(out)
}

#[pymodule]
fn pvrkit(module: &Bound<'_, PyModule>) -> PyResult<()> {
    module.add_class::<Policy>()?;
    module.add_function(wrap_pyfunction!(read_cache, module)?)?;
    module.add("__version__", crate::VERSION)?;
    Ok(())
}
