//! Python classes over the sampling engine: Schedule, TaskMixture, IndexSampler.

use crate::column_pool;
use crate::convert::{f64_vec, i64_vec, non_negative};
use crate::errors::{py_error, IntoPy};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};
use pyo3::BoundObject;
use tempsample_core::episodes::EpisodeTable;
use tempsample_core::locality;
use tempsample_core::mixture::Mixture;
use tempsample_core::partition;
use tempsample_core::sampler::{self, SampleOut, SamplerConfig};
use tempsample_core::schedule::{self, ScheduleKind};

/// A temperature schedule tau(t) over training progress t in [0, 1] (clamped).
///
/// Build one with `Schedule.constant(tau)`, `.linear(start, end)`, `.cosine(start, end)`
/// (the paper's default is `cosine(1, 5)`), `.exponential(start, end)` or
/// `Schedule.parse("cosine:1:5")`. Temperatures must be finite and > 0.
#[pyclass(module = "tempsample_rs._core", frozen, eq)]
#[derive(Clone, PartialEq)]
pub struct Schedule {
    pub inner: schedule::Schedule,
}

#[pymethods]
impl Schedule {
    /// A fixed temperature `tau` (> 0).
    #[staticmethod]
    fn constant(tau: f64) -> PyResult<Self> {
        Ok(Self {
            inner: schedule::Schedule::constant(tau).py()?,
        })
    }

    /// `start + (end - start) t`.
    #[staticmethod]
    fn linear(start: f64, end: f64) -> PyResult<Self> {
        Self::make(ScheduleKind::Linear, start, end)
    }

    /// `start + (end - start)(1 - cos(pi t)) / 2` (the seed paper's, with 1 -> 5).
    #[staticmethod]
    fn cosine(start: f64, end: f64) -> PyResult<Self> {
        Self::make(ScheduleKind::Cosine, start, end)
    }

    /// Geometric interpolation `start (end / start)^t`.
    #[staticmethod]
    fn exponential(start: f64, end: f64) -> PyResult<Self> {
        Self::make(ScheduleKind::Exponential, start, end)
    }

    /// Parses `KIND:START:END` (e.g. `cosine:1:5`), `constant:TAU` or a bare number.
    #[staticmethod]
    fn parse(spec: &str) -> PyResult<Self> {
        Ok(Self {
            inner: schedule::Schedule::parse(spec).py()?,
        })
    }

    /// tau at `progress` (a float, or an array of them -> float64 array).
    fn temperature<'py>(
        &self,
        py: Python<'py>,
        progress: &Bound<'py, PyAny>,
    ) -> PyResult<Py<PyAny>> {
        if let Ok(t) = progress.extract::<f64>() {
            return Ok(self
                .inner
                .temperature(t)
                .py()?
                .into_pyobject(py)?
                .into_any()
                .unbind());
        }
        let ts = f64_vec(py, progress, "progress")?;
        let taus = ts
            .iter()
            .map(|&t| self.inner.temperature(t))
            .collect::<Result<Vec<f64>, _>>()
            .py()?;
        Ok(PyArray1::from_vec(py, taus).into_any().unbind())
    }

    #[getter]
    fn kind(&self) -> &'static str {
        self.inner.kind().name()
    }

    #[getter]
    fn start(&self) -> f64 {
        self.inner.start()
    }

    #[getter]
    fn end(&self) -> f64 {
        self.inner.end()
    }

    /// The spec string `parse` accepts.
    #[getter]
    fn spec(&self) -> String {
        self.inner.to_string()
    }

    fn __repr__(&self) -> String {
        format!("Schedule.parse({:?})", self.inner.to_string())
    }

    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, (String,))> {
        Ok((
            slf.get_type().getattr("parse")?,
            (slf.get().inner.to_string(),),
        ))
    }
}

impl Schedule {
    fn make(kind: ScheduleKind, start: f64, end: f64) -> PyResult<Self> {
        Ok(Self {
            inner: schedule::Schedule::new(kind, start, end).py()?,
        })
    }
}

/// How likely each task is at each point of training.
///
/// Constructors (sizes are per-task frame or episode counts; any numeric array or sequence):
/// `TaskMixture.temperature(sizes, tau_or_schedule, base_weights=None)`:
/// p_i ∝ (w_i n_i)^(1/tau(t)); `.proportional(sizes)` (tau = 1); `.uniform(sizes)` (every task
/// with data equally); `.weights(weights)` (explicit, e.g. ReMix); `.unimax(sizes, budget,
/// max_epochs)`.
#[pyclass(module = "tempsample_rs._core", frozen)]
pub struct TaskMixture {
    pub inner: Mixture,
    /// (constructor name, args) for pickling.
    recipe: (String, Py<PyTuple>),
}

#[pymethods]
impl TaskMixture {
    /// p_i ∝ (w_i n_i)^(1/tau(t)): `tau` is a number, a `Schedule` or a spec such as
    /// `"cosine:1:5"`; `base_weights` w_i default to 1 (e.g. per-dataset weights).
    #[staticmethod]
    #[pyo3(signature = (sizes, tau, base_weights=None))]
    fn temperature(
        py: Python<'_>,
        sizes: &Bound<'_, PyAny>,
        tau: &Bound<'_, PyAny>,
        base_weights: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let n = f64_vec(py, sizes, "sizes")?;
        let sched = if let Ok(s) = tau.cast::<Schedule>() {
            s.get().inner
        } else if let Ok(t) = tau.extract::<f64>() {
            schedule::Schedule::constant(t).py()?
        } else if let Ok(spec) = tau.extract::<String>() {
            schedule::Schedule::parse(&spec).py()?
        } else {
            return Err(py_error(
                "InvalidArgumentError",
                format!(
                    "tau must be a number, a Schedule or a spec like 'cosine:1:5', got {}",
                    tau.get_type().name()?
                ),
            ));
        };
        let w = base_weights
            .map(|b| f64_vec(py, b, "base_weights"))
            .transpose()?;
        let inner = Mixture::temperature(&n, sched, w.as_deref()).py()?;
        let sched_obj = Py::new(py, Schedule { inner: sched })?;
        let w_obj = w.into_pyobject(py)?;
        Self::with_recipe(py, inner, "temperature", (n, sched_obj, w_obj))
    }

    /// p_i ∝ n_i (temperature 1, "random" sampling of frames).
    #[staticmethod]
    fn proportional(py: Python<'_>, sizes: &Bound<'_, PyAny>) -> PyResult<Self> {
        let n = f64_vec(py, sizes, "sizes")?;
        Self::with_recipe(py, Mixture::proportional(&n).py()?, "proportional", (n,))
    }

    /// The same probability for every task with data (size > 0).
    #[staticmethod]
    fn uniform(py: Python<'_>, sizes: &Bound<'_, PyAny>) -> PyResult<Self> {
        let n = f64_vec(py, sizes, "sizes")?;
        Self::with_recipe(py, Mixture::uniform(&n).py()?, "uniform", (n,))
    }

    /// Explicit task weights (normalised), e.g. ReMix's or a hand-made mixture table.
    #[staticmethod]
    fn weights(py: Python<'_>, weights: &Bound<'_, PyAny>) -> PyResult<Self> {
        let w = f64_vec(py, weights, "weights")?;
        Self::with_recipe(py, Mixture::weights(&w).py()?, "weights", (w,))
    }

    /// UniMax (Chung et al. 2023): `budget` samples spread as evenly as possible over tasks,
    /// smallest first, at most `max_epochs` passes over any task; raises InvalidMixtureError when
    /// the caps cannot absorb the budget.
    #[staticmethod]
    #[pyo3(signature = (sizes, budget, max_epochs))]
    fn unimax(
        py: Python<'_>,
        sizes: &Bound<'_, PyAny>,
        budget: f64,
        max_epochs: f64,
    ) -> PyResult<Self> {
        let n = f64_vec(py, sizes, "sizes")?;
        let inner = Mixture::unimax(&n, budget, max_epochs).py()?;
        Self::with_recipe(py, inner, "unimax", (n, budget, max_epochs))
    }

    /// Normalised task probabilities at training progress `progress` in [0, 1].
    #[pyo3(signature = (progress=0.0))]
    fn probabilities<'py>(
        &self,
        py: Python<'py>,
        progress: f64,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        Ok(PyArray1::from_vec(
            py,
            self.inner.probabilities(progress).py()?,
        ))
    }

    #[getter]
    fn num_tasks(&self) -> usize {
        self.inner.num_tasks()
    }

    /// `temperature`, `proportional`, `uniform`, `weights` or `unimax`.
    #[getter]
    fn policy(&self) -> &'static str {
        self.inner.policy()
    }

    #[getter]
    fn schedule(&self) -> Option<Schedule> {
        self.inner.schedule().map(|inner| Schedule { inner })
    }

    /// Whether the probabilities are the same throughout training.
    #[getter]
    fn is_static(&self) -> bool {
        self.inner.is_static()
    }

    /// A stable description of the policy and its parameters.
    fn describe(&self) -> String {
        self.inner.describe()
    }

    fn __repr__(&self) -> String {
        let sched = self
            .inner
            .schedule()
            .map(|s| format!(", schedule={s}"))
            .unwrap_or_default();
        format!(
            "TaskMixture(policy={}, num_tasks={}{sched})",
            self.inner.policy(),
            self.inner.num_tasks()
        )
    }

    fn __reduce__<'py>(
        slf: &Bound<'py, Self>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let (name, args) = &slf.get().recipe;
        Ok((
            slf.get_type().getattr(name.as_str())?,
            args.bind(slf.py()).clone(),
        ))
    }
}

impl TaskMixture {
    fn with_recipe<'py, A: IntoPyObject<'py, Target = PyTuple>>(
        py: Python<'py>,
        inner: Mixture,
        name: &str,
        args: A,
    ) -> PyResult<Self> {
        let args = args.into_pyobject(py).map_err(Into::into)?.unbind();
        Ok(Self {
            inner,
            recipe: (name.to_string(), args),
        })
    }
}

/// Shard-local frame order for sampling without replacement (streaming from object storage).
///
/// `ShardLocal(window, block_frames=None, shard_starts=None)`. Each task's frames are cut into
/// blocks that never cross a shard (a block is the task's frames in one shard, split further
/// into pieces of at most `block_frames`); each task epoch draws its blocks in a keyed order,
/// `window` consecutive blocks at a time, and the frames of a window in a keyed permutation of
/// the window. Task draws and so the task probabilities are unchanged; each frame is still drawn
/// once per task epoch; at any moment a task reads from at most `window` blocks.
/// `shard_starts`: the global frame ids at which shards begin (`store.shard_frame_starts`;
/// `TemperatureSampledDataset` fills them from its store). Without them the whole table is one
/// shard and blocks come from `block_frames` alone.
#[pyclass(module = "tempsample_rs._core", frozen)]
#[derive(Clone)]
pub struct ShardLocal {
    pub inner: locality::ShardLocal,
    /// Whether shard_starts were given (None and [] differ for `with_shard_starts`).
    has_starts: bool,
}

#[pymethods]
impl ShardLocal {
    #[new]
    #[pyo3(signature = (window, block_frames=None, shard_starts=None))]
    fn new(
        py: Python<'_>,
        window: i64,
        block_frames: Option<i64>,
        shard_starts: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let window = non_negative(window, "ShardLocal.window")?;
        if window == 0 {
            return Err(py_error(
                "InvalidArgumentError",
                "ShardLocal.window = 0; expected a number of blocks >= 1",
            ));
        }
        let block_frames = block_frames
            .map(|b| non_negative(b, "ShardLocal.block_frames"))
            .transpose()?;
        if block_frames == Some(0) {
            return Err(py_error(
                "InvalidArgumentError",
                "ShardLocal.block_frames = 0; expected a number of frames >= 1 (or None)",
            ));
        }
        let starts = shard_starts
            .map(|s| {
                i64_vec(py, s, "ShardLocal.shard_starts")?
                    .into_iter()
                    .enumerate()
                    .map(|(i, v)| non_negative(v, &format!("ShardLocal.shard_starts[{i}]")))
                    .collect::<PyResult<Vec<u64>>>()
            })
            .transpose()?;
        Ok(Self {
            has_starts: starts.is_some(),
            inner: locality::ShardLocal {
                window,
                block_frames,
                shard_starts: starts.unwrap_or_default(),
            },
        })
    }

    /// Blocks per window.
    #[getter]
    fn window(&self) -> u64 {
        self.inner.window
    }

    /// Most frames per block (None: a task's whole run of frames in a shard).
    #[getter]
    fn block_frames(&self) -> Option<u64> {
        self.inner.block_frames
    }

    /// Global frame ids at which shards begin (int64), or None when not given.
    #[getter]
    fn shard_starts<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<i64>>> {
        self.has_starts.then(|| {
            PyArray1::from_vec(
                py,
                self.inner.shard_starts.iter().map(|&s| s as i64).collect(),
            )
        })
    }

    /// The same settings with `shard_starts` replaced.
    fn with_shard_starts(&self, py: Python<'_>, shard_starts: &Bound<'_, PyAny>) -> PyResult<Self> {
        Self::new(
            py,
            self.inner.window as i64,
            self.inner.block_frames.map(|b| b as i64),
            Some(shard_starts),
        )
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other
            .cast::<ShardLocal>()
            .is_ok_and(|o| o.get().inner == self.inner && o.get().has_starts == self.has_starts)
    }

    fn __repr__(&self) -> String {
        let starts = if self.has_starts {
            format!("<{} shard starts>", self.inner.shard_starts.len())
        } else {
            "None".into()
        };
        format!(
            "ShardLocal(window={}, block_frames={}, shard_starts={starts})",
            self.inner.window,
            self.inner
                .block_frames
                .map_or("None".to_string(), |b| b.to_string()),
        )
    }

    fn __reduce__<'py>(
        slf: &Bound<'py, Self>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let py = slf.py();
        let me = slf.get();
        let args =
            (me.inner.window, me.inner.block_frames, me.shard_starts(py)).into_pyobject(py)?;
        Ok((slf.get_type().into_any(), args))
    }
}

/// The global sample stream over an episode table.
///
/// `IndexSampler(episode_lengths, episode_tasks, mixture, total_samples, seed=0,
/// replacement=False, segment_size=None, num_tasks=None)`. Sample g's values are a pure function
/// of (table, mixture, total_samples, seed, replacement, segment_size): `sample(start, count)`
/// returns the same arrays whatever was called before, in any process. `total_samples` is the
/// length of training (schedule progress is g / total_samples); samples past it use the end
/// temperature. `segment_size` (default ceil(total / 1000)) is how many consecutive samples
/// share one alias table. `num_tasks` defaults to 1 + the largest task id. `locality`: a
/// `ShardLocal` orders each task's frames shard-locally (without replacement only; the task
/// draws are the same); it is part of the fingerprint.
#[pyclass(module = "tempsample_rs._core", frozen)]
pub struct IndexSampler {
    pub inner: sampler::IndexSampler,
    mixture: Py<TaskMixture>,
    locality: Option<Py<ShardLocal>>,
}

impl IndexSampler {
    /// (total, per task) of `working_set_bytes`, from a Store or a list of shard sizes.
    fn working_set(
        &self,
        py: Python<'_>,
        store: &Bound<'_, PyAny>,
        windows: i64,
    ) -> PyResult<(u64, Vec<u64>)> {
        let windows = non_negative(windows, "windows")?;
        let sizes = match store.getattr("shard_bytes") {
            Ok(s) => s,
            Err(_) => store.clone(),
        };
        let sizes: Vec<u64> = i64_vec(py, &sizes, "shard_bytes")?
            .into_iter()
            .enumerate()
            .map(|(i, b)| non_negative(b, &format!("shard_bytes[{i}]")))
            .collect::<PyResult<_>>()?;
        match self.inner.working_set_bytes(&sizes, windows).py()? {
            Some(result) => Ok(result),
            None => {
                let all: u64 = sizes.iter().sum();
                Ok((all, vec![all; self.inner.table().num_tasks()]))
            }
        }
    }

    /// Samples `start .. start + count` into four columns (task, episode, frame, index) of at
    /// least `count` elements: `pooled` where the pool had four that fit, else new ones. Runs
    /// without the GIL; the pool itself is only touched with it held (see `sample`).
    fn fresh_columns(
        &self,
        start: u64,
        count: usize,
        pooled: &mut Option<Vec<Vec<i64>>>,
    ) -> tempsample_core::Result<Vec<Vec<i64>>> {
        let Some(cols) = pooled else {
            return Ok(self.inner.sample_vecs(start, count)?.into());
        };
        let [t, e, f, i] = &mut cols[..] else {
            unreachable!("four columns")
        };
        self.inner.sample_into(
            start,
            SampleOut {
                task_index: &mut t[..count],
                episode_index: &mut e[..count],
                frame_index: &mut f[..count],
                index: &mut i[..count],
            },
        )?;
        Ok(pooled.take().expect("checked above"))
    }
}

#[pymethods]
impl IndexSampler {
    #[new]
    #[pyo3(signature = (episode_lengths, episode_tasks, mixture, total_samples, seed=0, replacement=false, segment_size=None, num_tasks=None, locality=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        episode_lengths: &Bound<'_, PyAny>,
        episode_tasks: &Bound<'_, PyAny>,
        mixture: Py<TaskMixture>,
        total_samples: i64,
        seed: i64,
        replacement: bool,
        segment_size: Option<i64>,
        num_tasks: Option<i64>,
        locality: Option<Py<ShardLocal>>,
    ) -> PyResult<Self> {
        let lengths = i64_vec(py, episode_lengths, "episode_lengths")?;
        let tasks = i64_vec(py, episode_tasks, "episode_tasks")?;
        let num_tasks = num_tasks
            .map(|n| non_negative(n, "num_tasks").map(|n| n as usize))
            .transpose()?;
        let total_samples = non_negative(total_samples, "total_samples")?;
        let seed = non_negative(seed, "seed")?;
        let segment_size = segment_size
            .map(|s| non_negative(s, "segment_size"))
            .transpose()?;
        let mix = mixture.get().inner.clone();
        let settings = locality.as_ref().map(|l| l.get().inner.clone());
        let inner = py
            .detach(move || {
                let table = EpisodeTable::new(&lengths, &tasks, num_tasks)?;
                sampler::IndexSampler::with_locality(
                    table,
                    mix,
                    SamplerConfig {
                        total_samples,
                        seed,
                        replacement,
                        segment_size,
                    },
                    settings,
                )
            })
            .py()?;
        Ok(Self {
            inner,
            mixture,
            locality,
        })
    }

    /// Samples `start .. start + count` as a dict of int64 arrays:
    /// `task_index, episode_index, frame_index` (within the episode) and `index` (global frame id).
    ///
    /// `out`: a dict with those four keys holding contiguous 1-D int64 arrays of length `count`,
    /// filled in place and returned (saves allocating fresh arrays per call). Fresh columns of
    /// 1 to 32 MiB (2^17 to 2^22 rows) reuse the memory of earlier results once those arrays
    /// (and every view of them) are gone; up to 128 MiB of it is kept for that.
    #[pyo3(signature = (start, count, out=None))]
    fn sample<'py>(
        &self,
        py: Python<'py>,
        start: i64,
        count: i64,
        out: Option<Bound<'py, PyDict>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let start = non_negative(start, "start")?;
        let count = non_negative(count, "count")? as usize;
        let Some(dict) = out else {
            // Fresh columns: filled without the GIL, handed to numpy uncopied; big ones reuse
            // the buffers of earlier results (column_pool). The pool is only touched with the
            // GIL held: a fork (which holds the GIL) never copies its lock while taken.
            let mut pooled = column_pool::take(4, count);
            let cols = py.detach(|| self.fresh_columns(start, count, &mut pooled));
            pooled.into_iter().flatten().for_each(column_pool::give);
            let cols = cols.py()?;
            let result = PyDict::new(py);
            for (name, col) in OUTPUT_NAMES.iter().zip(cols) {
                result.set_item(name, column_pool::into_array(py, col, count)?)?;
            }
            return Ok(result);
        };
        let arrays: Vec<Bound<'py, PyArray1<i64>>> = OUTPUT_NAMES
            .iter()
            .map(|name| output_array(&dict, name, count))
            .collect::<PyResult<_>>()?;
        // Borrowing the same array twice (one array passed under two keys) fails here.
        let mut views = Vec::with_capacity(4);
        for (name, a) in OUTPUT_NAMES.iter().zip(&arrays) {
            views.push(a.try_readwrite().map_err(|_| {
                py_error(
                    "InvalidArgumentError",
                    format!(
                        "out['{name}'] is borrowed elsewhere or shares memory with another output"
                    ),
                )
            })?);
        }
        let mut slices = Vec::with_capacity(4);
        for (name, v) in OUTPUT_NAMES.iter().zip(views.iter_mut()) {
            slices.push(v.as_slice_mut().map_err(|_| {
                py_error(
                    "InvalidArgumentError",
                    format!("out['{name}'] is not a contiguous array"),
                )
            })?);
        }
        let [t, e, f, i] = &mut slices[..] else {
            unreachable!("four outputs")
        };
        py.detach(|| {
            self.inner.sample_into(
                start,
                SampleOut {
                    task_index: t,
                    episode_index: e,
                    frame_index: f,
                    index: i,
                },
            )
        })
        .py()?;
        drop(views);
        Ok(dict)
    }

    /// Task indices only (int64) of samples `start .. start + count`: the cheap part of `sample`.
    fn sample_tasks<'py>(
        &self,
        py: Python<'py>,
        start: i64,
        count: i64,
    ) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let start = non_negative(start, "start")?;
        let count = non_negative(count, "count")? as usize;
        let mut column = column_pool::take(1, count)
            .and_then(|mut c| c.pop())
            .unwrap_or_else(|| vec![0; count]);
        py.detach(|| self.inner.sample_tasks(start, &mut column[..count]))
            .py()?;
        column_pool::into_array(py, column, count)
    }

    /// Per-task draw counts (int64) over samples `start .. end`.
    fn task_counts<'py>(
        &self,
        py: Python<'py>,
        start: i64,
        end: i64,
    ) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let start = non_negative(start, "start")?;
        let end = non_negative(end, "end")?.max(start);
        let counts = py.detach(|| self.inner.count_tasks(start, end)).py()?;
        Ok(PyArray1::from_vec(
            py,
            counts.into_iter().map(|c| c as i64).collect(),
        ))
    }

    /// Per-task cursors at `position` (draws of each task before it), for checkpoints.
    fn cursors(&self, py: Python<'_>, position: i64) -> PyResult<Vec<u64>> {
        let position = non_negative(position, "position")?;
        py.detach(|| self.inner.cursors_at(position)).py()
    }

    /// Installs cursors saved by `cursors(position)` so resuming needs no replay. They are checked
    /// (one per task, summing to `position`); the fingerprint guards the rest.
    fn set_cursors(
        &self,
        py: Python<'_>,
        position: i64,
        cursors: &Bound<'_, PyAny>,
    ) -> PyResult<()> {
        let position = non_negative(position, "position")?;
        let values = i64_vec(py, cursors, "cursors")?
            .into_iter()
            .map(|c| non_negative(c, "cursors entry"))
            .collect::<PyResult<Vec<u64>>>()?;
        self.inner.insert_checkpoint(position, values).py()
    }

    /// Task probabilities used for sample `g`.
    fn probabilities_at<'py>(
        &self,
        py: Python<'py>,
        g: i64,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let g = non_negative(g, "g")?;
        Ok(PyArray1::from_vec(py, self.inner.probabilities_at(g).py()?))
    }

    /// Training progress at which segment `segment`'s probabilities are evaluated.
    fn segment_progress(&self, segment: i64) -> PyResult<f64> {
        Ok(self
            .inner
            .segment_progress(non_negative(segment, "segment")?))
    }

    #[getter]
    fn mixture(&self, py: Python<'_>) -> Py<TaskMixture> {
        self.mixture.clone_ref(py)
    }

    /// The `ShardLocal` settings, or None (plain order).
    #[getter]
    fn locality(&self, py: Python<'_>) -> Option<Py<ShardLocal>> {
        self.locality.as_ref().map(|l| l.clone_ref(py))
    }

    /// Bytes of cache the shard-local order needs at most: per task, the `windows * window`
    /// largest shards its blocks lie in (the window being read, plus `windows - 1` fetched
    /// ahead), summed over tasks and capped at the store's shard bytes. `store`: a `Store`
    /// (its `shard_bytes`) or a sequence of shard sizes in bytes. With locality off every
    /// frame of a task may come from any of its shards: the result is all shard bytes.
    #[pyo3(signature = (store, windows=2))]
    fn working_set_bytes(
        &self,
        py: Python<'_>,
        store: &Bound<'_, PyAny>,
        windows: i64,
    ) -> PyResult<u64> {
        Ok(self.working_set(py, store, windows)?.0)
    }

    /// Per task (int64): the bytes `working_set_bytes` counts for it (before the cap).
    #[pyo3(signature = (store, windows=2))]
    fn task_working_set_bytes<'py>(
        &self,
        py: Python<'py>,
        store: &Bound<'py, PyAny>,
        windows: i64,
    ) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let per_task = self.working_set(py, store, windows)?.1;
        Ok(PyArray1::from_vec(
            py,
            per_task.into_iter().map(|b| b as i64).collect(),
        ))
    }

    #[getter]
    fn total_samples(&self) -> u64 {
        self.inner.config().total_samples
    }

    #[getter]
    fn seed(&self) -> u64 {
        self.inner.config().seed
    }

    #[getter]
    fn replacement(&self) -> bool {
        self.inner.config().replacement
    }

    #[getter]
    fn segment_size(&self) -> u64 {
        self.inner.segment_size()
    }

    #[getter]
    fn num_tasks(&self) -> usize {
        self.inner.table().num_tasks()
    }

    #[getter]
    fn num_episodes(&self) -> usize {
        self.inner.table().num_episodes()
    }

    #[getter]
    fn num_frames(&self) -> u64 {
        self.inner.table().num_frames()
    }

    /// Frames per task (int64).
    #[getter]
    fn task_frames<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        PyArray1::from_vec(
            py,
            self.inner
                .table()
                .task_frames()
                .iter()
                .map(|&x| x as i64)
                .collect(),
        )
    }

    /// Episode lengths (int64).
    #[getter]
    fn episode_lengths<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        PyArray1::from_vec(py, self.inner.table().episode_lengths())
    }

    /// Episode task ids (int64).
    #[getter]
    fn episode_tasks<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        PyArray1::from_vec(py, self.inner.table().episode_tasks())
    }

    /// A hex digest of everything the stream depends on (checked on resume).
    #[getter]
    fn fingerprint(&self) -> String {
        self.inner.fingerprint().to_string()
    }

    /// Bytes held by the index (episode table and cached alias tables), not per frame.
    #[getter]
    fn memory_bytes(&self) -> usize {
        self.inner.memory_bytes()
    }

    fn __repr__(&self) -> String {
        format!(
            "IndexSampler(num_episodes={}, num_frames={}, num_tasks={}, total_samples={}, seed={}, replacement={}{})",
            self.inner.table().num_episodes(),
            self.inner.table().num_frames(),
            self.inner.table().num_tasks(),
            self.inner.config().total_samples,
            self.inner.config().seed,
            self.inner.config().replacement,
            self.locality.as_ref().map_or(String::new(), |l| format!(
                ", locality={}",
                l.get().__repr__()
            )),
        )
    }

    fn __reduce__<'py>(
        slf: &Bound<'py, Self>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let py = slf.py();
        let me = slf.get();
        let cfg = me.inner.config();
        let args = (
            me.episode_lengths(py),
            me.episode_tasks(py),
            me.mixture.clone_ref(py),
            cfg.total_samples,
            cfg.seed,
            cfg.replacement,
            me.inner.segment_size(),
            me.inner.table().num_tasks(),
            me.locality(py),
        )
            .into_pyobject(py)?;
        Ok((slf.get_type().into_any(), args))
    }
}

/// `(start, count)` of rank `rank`'s contiguous part of global batch `step` (DESIGN.md).
#[pyfunction]
pub fn rank_slice(
    step: i64,
    global_batch_size: i64,
    world_size: i64,
    rank: i64,
) -> PyResult<(u64, u64)> {
    partition::rank_slice(
        non_negative(step, "step")?,
        non_negative(global_batch_size, "global_batch_size")?,
        non_negative(world_size, "world_size")?,
        non_negative(rank, "rank")?,
    )
    .py()
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Schedule>()?;
    m.add_class::<TaskMixture>()?;
    m.add_class::<IndexSampler>()?;
    m.add_class::<ShardLocal>()?;
    m.add_function(wrap_pyfunction!(rank_slice, m)?)?;
    Ok(())
}

/// Keys of `IndexSampler.sample`'s result.
const OUTPUT_NAMES: [&str; 4] = ["task_index", "episode_index", "frame_index", "index"];

/// `out[name]` as a 1-D int64 array of `count` elements, or an error naming what is wrong.
fn output_array<'py>(
    out: &Bound<'py, PyDict>,
    name: &str,
    count: usize,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let item = out.get_item(name)?.ok_or_else(|| {
        py_error(
            "InvalidArgumentError",
            format!("out has no '{name}' array; it needs task_index, episode_index, frame_index and index"),
        )
    })?;
    let array = item.cast_into::<PyArray1<i64>>().map_err(|e| {
        let got = e.into_inner();
        let described = got
            .getattr("dtype")
            .and_then(|d| d.str().map(|s| s.to_string()))
            .map(|d| {
                let ndim = got
                    .getattr("ndim")
                    .map(|n| n.to_string())
                    .unwrap_or_default();
                format!("a {ndim}-D {d} array")
            })
            .unwrap_or_else(|_| got.get_type().to_string());
        py_error(
            "InvalidArgumentError",
            format!("out['{name}'] must be a 1-D int64 numpy array, got {described}"),
        )
    })?;
    let len = numpy::PyUntypedArrayMethods::len(&array);
    if len != count {
        return Err(py_error(
            "InvalidArgumentError",
            format!("out['{name}'] has {len} elements, but count = {count}"),
        ));
    }
    Ok(array)
}
