//! Python binding of the trajectory store: conversions, GIL release and exceptions only.
//!
//! The friendly API (`Store`, `StoreWriter`, typed outputs) lives in
//! `python/tempsample_rs/store.py`; these classes move bytes.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArray1, PyReadwriteArray};
use pyo3::prelude::*;
use pyo3::pybacked::PyBackedBytes;
use pyo3::types::{PyBytes, PyTuple};
use tempsample_core::store::{
    Advice, DType, EncodedFrames, EpisodeData, FeatureRequest, GatherMeta, Schema, Store,
    StoreError, StoreWriter, WriterOptions,
};

use crate::errors::py_error;

/// Maps each core variant to its class in `tempsample_rs.errors`.
pub fn store_error(e: StoreError) -> PyErr {
    let class = match &e {
        StoreError::NotFound { .. } => "StoreNotFoundError",
        StoreError::ShardNotPresent { .. } => "ShardNotPresentError",
        StoreError::Exists { .. } | StoreError::Locked { .. } => "StoreExistsError",
        StoreError::UnsupportedFormat { .. } | StoreError::BadManifest { .. } => "StoreFormatError",
        StoreError::Incomplete { .. }
        | StoreError::SizeMismatch { .. }
        | StoreError::BadShardHeader { .. }
        | StoreError::BadEpisodeTable { .. }
        | StoreError::ChecksumMismatch { .. }
        | StoreError::NotRegularFile { .. }
        | StoreError::TooLarge { .. } => "StoreCorruptError",
        StoreError::InvalidSchema { .. } | StoreError::Schema { .. } => "SchemaError",
        StoreError::UnknownFeature { .. } => "UnknownFeatureError",
        StoreError::IndexOutOfRange { .. } => "GatherIndexError",
        StoreError::InvalidArgument { .. } => "InvalidArgumentError",
        StoreError::ImageDecode { .. } => "ImageDecodeError",
        _ => "StoreError",
    };
    py_error(class, e.to_string())
}

fn arg_error(message: impl Into<String>) -> PyErr {
    py_error("InvalidArgumentError", message)
}

fn parse_dtype(name: &str) -> PyResult<DType> {
    DType::from_name(name).ok_or_else(|| {
        arg_error(format!(
            "dtype {name:?} is not supported; use one of {}",
            DType::all_names()
        ))
    })
}

/// Writes one store; see `tempsample_rs.StoreWriter`.
#[pyclass(frozen, module = "tempsample_rs._core")]
pub struct StoreWriterCore {
    inner: Mutex<StoreWriter>,
    path: PathBuf,
}

#[pymethods]
impl StoreWriterCore {
    // One argument per Python keyword; a struct would only move the list elsewhere.
    #[allow(clippy::too_many_arguments)]
    #[new]
    #[pyo3(signature = (path, features_json, shard_bytes, allow_nan, overwrite, allow_empty, fsync, stats = true, image_quality = 95))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        features_json: &str,
        shard_bytes: u64,
        allow_nan: bool,
        overwrite: bool,
        allow_empty: bool,
        fsync: bool,
        stats: bool,
        image_quality: u8,
    ) -> PyResult<Self> {
        let schema = Schema::from_json(features_json).map_err(store_error)?;
        let opts = WriterOptions {
            shard_bytes,
            allow_nan,
            overwrite,
            allow_empty,
            fsync,
            stats,
            image_quality,
        };
        let p = path.clone();
        let writer = py
            .detach(move || StoreWriter::create(p, schema, opts))
            .map_err(store_error)?;
        Ok(StoreWriterCore {
            inner: Mutex::new(writer),
            path,
        })
    }

    /// `data`: `(name, dtype, shape, bytes)` per feature, `bytes` a 1-D uint8 view of the
    /// C-contiguous array; `encoded`: `(name, frames)` per image feature given as T encoded
    /// images (stored as they are). Returns the new episode's index.
    #[pyo3(signature = (task, instruction, data, encoded = Vec::new()))]
    fn add_episode(
        &self,
        py: Python<'_>,
        task: &str,
        instruction: Option<&str>,
        data: Vec<(String, String, Vec<u64>, PyReadonlyArray1<'_, u8>)>,
        encoded: Vec<(String, Vec<PyBackedBytes>)>,
    ) -> PyResult<u64> {
        let mut items = Vec::with_capacity(data.len());
        for (name, dtype, shape, bytes) in &data {
            let slice = bytes
                .as_slice()
                .map_err(|_| arg_error(format!("{name}: buffer is not contiguous")))?;
            items.push(EpisodeData {
                name,
                dtype: parse_dtype(dtype)?,
                shape,
                bytes: slice,
            });
        }
        let frames: Vec<Vec<&[u8]>> = encoded
            .iter()
            .map(|(_, f)| f.iter().map(|b| &b[..]).collect())
            .collect();
        let images: Vec<EncodedFrames<'_>> = encoded
            .iter()
            .zip(&frames)
            .map(|((name, _), frames)| EncodedFrames { name, frames })
            .collect();
        // Lock only once the GIL is released: a thread blocked on the mutex while holding the
        // GIL would deadlock with the holder trying to re-acquire the GIL.
        py.detach(|| {
            self.lock()?
                .add_episode_with_images(task, instruction, &items, &images)
        })
        .map_err(store_error)
    }

    /// Flushes the last shard, writes the table and the manifest; returns the store path.
    fn commit(&self, py: Python<'_>) -> PyResult<PathBuf> {
        py.detach(|| self.lock()?.commit()).map_err(store_error)
    }

    /// Removes what this writer wrote; a no-op after `commit`.
    fn abort(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| self.lock()?.abort()).map_err(store_error)
    }

    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    #[getter]
    fn num_episodes(&self, py: Python<'_>) -> PyResult<u64> {
        py.detach(|| Ok(self.lock()?.num_episodes()))
            .map_err(store_error)
    }

    #[getter]
    fn num_frames(&self, py: Python<'_>) -> PyResult<u64> {
        py.detach(|| Ok(self.lock()?.num_frames()))
            .map_err(store_error)
    }
}

impl StoreWriterCore {
    fn lock(&self) -> Result<std::sync::MutexGuard<'_, StoreWriter>, StoreError> {
        self.inner.lock().map_err(|_| StoreError::InvalidArgument {
            name: "writer".into(),
            reason: "a previous call on this writer failed midway; abort it and start again".into(),
        })
    }
}

/// An open store; see `tempsample_rs.Store`.
#[pyclass(frozen, module = "tempsample_rs._core")]
pub struct StoreCore {
    inner: Arc<Store>,
}

type GatherRequest<'py> = (
    String,
    Option<PyReadonlyArray1<'py, i64>>,
    Bound<'py, PyArrayDyn<u8>>,
    Option<Bound<'py, PyArrayDyn<bool>>>,
);

fn borrow_mut<'py, T: numpy::Element>(
    a: &Bound<'py, PyArrayDyn<T>>,
    what: &str,
) -> PyResult<PyReadwriteArray<'py, T, numpy::IxDyn>> {
    a.try_readwrite().map_err(|e| {
        arg_error(format!(
            "out[{what:?}] cannot be written ({e}); pass distinct, writeable arrays"
        ))
    })
}

impl StoreCore {
    /// The store, for other classes of this binding that read it.
    pub fn shared(&self) -> Arc<Store> {
        Arc::clone(&self.inner)
    }
}

#[pymethods]
impl StoreCore {
    #[staticmethod]
    #[pyo3(signature = (path, advice = "random", lazy = false))]
    fn open(py: Python<'_>, path: PathBuf, advice: &str, lazy: bool) -> PyResult<Self> {
        let advice = Advice::from_name(advice).ok_or_else(|| {
            arg_error(format!(
                "advice must be 'random', 'normal' or 'sequential', got {advice:?}"
            ))
        })?;
        let store = py
            .detach(|| {
                if lazy {
                    Store::open_lazy(&path, advice)
                } else {
                    Store::open(&path, advice)
                }
            })
            .map_err(store_error)?;
        Ok(StoreCore {
            inner: Arc::new(store),
        })
    }

    /// Whether shards are mapped on demand (opened with `lazy=True`).
    #[getter]
    fn lazy(&self) -> bool {
        self.inner.is_lazy()
    }

    /// Lazy stores: maps (and checks) shard `shard` now; True if it was not mapped yet.
    fn attach_shard(&self, py: Python<'_>, shard: usize) -> PyResult<bool> {
        let store = &*self.inner;
        py.detach(|| store.attach_shard(shard)).map_err(store_error)
    }

    /// Lazy stores: unmaps shard `shard` (running gathers keep their map); True if mapped.
    fn release_shard(&self, py: Python<'_>, shard: usize) -> PyResult<bool> {
        let store = &*self.inner;
        py.detach(|| store.release_shard(shard))
            .map_err(store_error)
    }

    /// Shard numbers mapped now (every shard for an eager store).
    fn attached_shards(&self, py: Python<'_>) -> Vec<usize> {
        let store = &*self.inner;
        py.detach(|| store.attached_shards())
    }

    #[getter]
    fn path(&self) -> PathBuf {
        self.inner.path().to_path_buf()
    }

    /// The manifest text as stored (parse with `json.loads`).
    #[getter]
    fn manifest_json(&self) -> &str {
        self.inner.manifest_text()
    }

    #[getter]
    fn num_frames(&self) -> u64 {
        self.inner.num_frames()
    }

    /// The text of `stats.json` (size and checksum checked), or None without statistics.
    fn stats_json(&self, py: Python<'_>) -> PyResult<Option<String>> {
        let store = &*self.inner;
        py.detach(|| store.stats_text()).map_err(store_error)
    }

    #[getter]
    fn num_episodes(&self) -> u64 {
        self.inner.num_episodes()
    }

    #[getter]
    fn num_tasks(&self) -> u64 {
        self.inner.num_tasks()
    }

    /// Per-episode columns as int64 arrays: `(lengths, tasks, starts, shards)`.
    fn episode_table<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        let eps = self.inner.episodes();
        let col =
            |f: &dyn Fn(usize) -> i64| PyArray1::from_vec(py, (0..eps.len()).map(f).collect());
        let starts = self.inner.episode_starts();
        PyTuple::new(
            py,
            [
                col(&|i| eps[i].length as i64),
                col(&|i| i64::from(eps[i].task)),
                col(&|i| starts[i] as i64),
                col(&|i| i64::from(eps[i].shard)),
            ],
        )
    }

    /// Fills preallocated outputs. `requests`: `(feature, deltas or None, out, pad or None)`
    /// with `out` a C-contiguous uint8 array of `B * T * row_bytes` bytes; `meta`: four
    /// optional int64 arrays of length B (index, episode_index, frame_index, task_index).
    #[pyo3(signature = (index, episode_index, requests, meta, threads = None))]
    fn gather_into<'py>(
        &self,
        py: Python<'py>,
        index: PyReadonlyArray1<'py, i64>,
        episode_index: Option<PyReadonlyArray1<'py, i64>>,
        requests: Vec<GatherRequest<'py>>,
        meta: [Option<Bound<'py, PyArray1<i64>>>; 4],
        threads: Option<usize>,
    ) -> PyResult<()> {
        let index = index
            .as_slice()
            .map_err(|_| arg_error("index must be contiguous"))?;
        let episode_index = match &episode_index {
            Some(e) => Some(
                e.as_slice()
                    .map_err(|_| arg_error("episode_index must be contiguous"))?,
            ),
            None => None,
        };
        let mut outs = Vec::with_capacity(requests.len());
        let mut pads = Vec::with_capacity(requests.len());
        let mut features = Vec::with_capacity(requests.len());
        for (name, _, out, pad) in &requests {
            features.push(self.inner.feature_index(name).map_err(store_error)?);
            outs.push(borrow_mut(out, name)?);
            pads.push(match pad {
                Some(p) => Some(borrow_mut(p, &format!("{name}_is_pad"))?),
                None => None,
            });
        }
        let mut metas = Vec::with_capacity(4);
        for (m, what) in meta
            .iter()
            .zip(["index", "episode_index", "frame_index", "task_index"])
        {
            metas.push(match m {
                Some(a) => Some(
                    a.try_readwrite()
                        .map_err(|e| arg_error(format!("out[{what:?}]: {e}")))?,
                ),
                None => None,
            });
        }
        let mut reqs = Vec::with_capacity(requests.len());
        for (((name, deltas, _, _), out), (pad, &feature)) in requests
            .iter()
            .zip(&mut outs)
            .zip(pads.iter_mut().zip(&features))
        {
            let deltas =
                match deltas {
                    Some(d) => Some(d.as_slice().map_err(|_| {
                        arg_error(format!("deltas for {name:?} must be contiguous"))
                    })?),
                    None => None,
                };
            let out = out
                .as_slice_mut()
                .map_err(|_| arg_error(format!("out[{name:?}] must be C-contiguous")))?;
            let pad = match pad {
                Some(p) => Some(p.as_slice_mut().map_err(|_| {
                    arg_error(format!("out[{name:?}_is_pad] must be C-contiguous"))
                })?),
                None => None,
            };
            reqs.push(FeatureRequest {
                feature,
                deltas,
                out,
                pad,
            });
        }
        let mut meta_slices = metas
            .iter_mut()
            .map(|m| m.as_mut().map(|a| a.as_slice_mut()).transpose())
            .collect::<Result<Vec<_>, _>>()
            .map_err(|_| arg_error("out metadata arrays must be contiguous"))?
            .into_iter();
        let meta = GatherMeta {
            index: meta_slices.next().flatten(),
            episode_index: meta_slices.next().flatten(),
            frame_index: meta_slices.next().flatten(),
            task_index: meta_slices.next().flatten(),
        };
        let store = &*self.inner;
        py.detach(move || store.gather(index, episode_index, &mut reqs, meta, threads))
            .map_err(store_error)
    }

    /// The stored (encoded) bytes of image feature `feature` at global frame `index`.
    fn read_encoded<'py>(
        &self,
        py: Python<'py>,
        feature: &str,
        index: i64,
    ) -> PyResult<Bound<'py, PyBytes>> {
        let store = &*self.inner;
        let f = store.feature_index(feature).map_err(store_error)?;
        let bytes = py
            .detach(|| store.read_encoded(f, index))
            .map_err(store_error)?;
        Ok(PyBytes::new(py, &bytes))
    }

    /// Full verification of this store's directory (checksums included); returns problems.
    fn verify(&self, py: Python<'_>) -> Vec<String> {
        let root = self.inner.path().to_path_buf();
        py.detach(|| Store::verify_path(root))
            .into_iter()
            .map(|e| e.to_string())
            .collect()
    }

    /// Decodes every image frame: `(frames decoded, problems)`; GIL released.
    fn decode_check(&self, py: Python<'_>) -> PyResult<(u64, Vec<String>)> {
        let store = &*self.inner;
        let (frames, problems) = py.detach(|| store.decode_all()).map_err(store_error)?;
        Ok((
            frames,
            problems.into_iter().map(|e| e.to_string()).collect(),
        ))
    }

    /// Image features: `(encoded bytes, frames)` over the mapped shards; None otherwise.
    fn encoded_bytes(&self, feature: &str) -> PyResult<Option<(u64, u64)>> {
        let f = self.inner.feature_index(feature).map_err(store_error)?;
        Ok(self.inner.encoded_bytes(f))
    }

    /// Bytes of one frame of `feature`.
    fn row_bytes(&self, feature: &str) -> PyResult<u64> {
        Ok(self
            .inner
            .row_bytes(self.inner.feature_index(feature).map_err(store_error)?))
    }

    fn __repr__(&self) -> String {
        format!(
            "StoreCore({:?}, num_frames={})",
            self.inner.path(),
            self.inner.num_frames()
        )
    }
}

/// Full verification of the store at `path`; returns the problems found (empty = intact).
/// Unlike `StoreCore.verify` this works on directories that do not open.
#[pyfunction]
fn verify_store(py: Python<'_>, path: PathBuf) -> Vec<String> {
    py.detach(|| Store::verify_path(path))
        .into_iter()
        .map(|e| e.to_string())
        .collect()
}

/// `(xxh3-64, length)` of the file at `path` (seed 0, as the manifest's checksums), read
/// with the GIL released.
#[pyfunction]
fn xxh3_file(py: Python<'_>, path: PathBuf) -> PyResult<(u64, u64)> {
    py.detach(|| tempsample_core::store::xxh3_file(&path))
        .map_err(store_error)
}

/// Threads a gather uses by default (`TEMPSAMPLE_NUM_THREADS`, else the CPU count).
#[pyfunction]
fn default_gather_threads() -> usize {
    tempsample_core::parallel::default_threads()
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<StoreWriterCore>()?;
    m.add_class::<StoreCore>()?;
    m.add_function(wrap_pyfunction!(verify_store, m)?)?;
    m.add_function(wrap_pyfunction!(default_gather_threads, m)?)?;
    m.add_function(wrap_pyfunction!(xxh3_file, m)?)?;
    m.add("STORE_FORMAT_NAME", tempsample_core::store::FORMAT_NAME)?;
    m.add(
        "STORE_FORMAT_VERSION",
        tempsample_core::store::FORMAT_VERSION,
    )?;
    m.add(
        "STORE_READ_VERSIONS",
        tempsample_core::store::READ_VERSIONS.to_vec(),
    )?;
    m.add(
        "IMAGE_VECTOR_PATH",
        tempsample_core::store::image_vector_path(),
    )?;
    m.add(
        "STORE_MAX_TASK_STATS_ELEMENTS",
        tempsample_core::store::MAX_TASK_STATS_ELEMENTS,
    )?;
    Ok(())
}
