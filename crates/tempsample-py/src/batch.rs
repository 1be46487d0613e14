//! One core call per batch: the rank's slice of a global batch sampled and gathered into one
//! buffer with a fixed layout, for `tempsample_rs.torch.TemperatureSampledDataset`.
//!
//! Done as separate calls (sample, then `Store.gather` with its argument checks and a fresh
//! array per output), a batch of 256 small windows spent about as long in Python around the
//! core as in it. Here the layout (every output's dtype, shape and byte offset) is fixed when
//! the dataset is built, the four index columns are sampled straight into their slots, and the
//! features are gathered from them, all in one call without the GIL.

use std::sync::{Arc, Mutex};

use numpy::npyffi::{self, npy_intp, PY_ARRAY_API};
use numpy::{PyArray1, PyArrayDescr, PyArrayDescrMethods, PyArrayMethods, PyReadwriteArray1};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use tempsample_core::partition;
use tempsample_core::resize::{hwc_to_chw, Layout, Resizer};
use tempsample_core::sampler::SampleOut;
use tempsample_core::store::{FeatureRequest, GatherMeta, Store, StoreError};
use tempsample_core::SampleError;

use crate::engine::IndexSampler;
use crate::errors::{py_error, sample_error, IntoPy};
use crate::resize::parse_layout;
use crate::store::{store_error, StoreCore};

/// Offsets of the outputs inside a batch buffer are multiples of this (a cache line).
const ALIGN: usize = 64;

/// The index columns, in their order in the batch (as `Store.gather` returns them).
const META: [&str; 4] = ["index", "episode_index", "frame_index", "task_index"];

/// One output of a batch.
struct Slot {
    key: String,
    /// numpy dtype name.
    dtype: String,
    shape: Vec<usize>,
    offset: usize,
    nbytes: usize,
}

/// One feature to gather: its number in the schema, its deltas, and its slots.
struct Request {
    feature: usize,
    deltas: Option<Vec<i64>>,
    slot: usize,
    pad_slot: Option<usize>,
    /// Images that come out resized or channels-first: decoded into scratch first.
    image: Option<ImageOutput>,
}

/// How an image feature's `[H, W, C]` frames become the batch's images.
struct ImageOutput {
    /// `None`: the size does not change (only the layout).
    resizer: Option<Resizer>,
    layout: Layout,
    /// The stored frame: H, W, C.
    hwc: [usize; 3],
    /// Bytes the decoded frames take in the scratch buffer.
    scratch_bytes: usize,
}

/// Samples and gathers batch `step` of one rank into one buffer; see the module docs.
#[pyclass(frozen, module = "tempsample_rs._core")]
pub struct BatchCore {
    store: Arc<Store>,
    sampler: Py<IndexSampler>,
    global_batch: u64,
    world_size: u64,
    rank: u64,
    batch: usize,
    requests: Vec<Request>,
    slots: Vec<Slot>,
    /// Slots of index, episode_index, frame_index, task_index.
    meta: [usize; 4],
    nbytes: usize,
    /// Bytes of decoded frames that wait in scratch for their resize or transpose.
    scratch_bytes: usize,
    /// A scratch buffer kept between calls (a call that finds it taken makes its own).
    scratch: Mutex<Vec<u8>>,
}

/// The owner of a fresh batch's memory; numpy keeps it as the base of every array of the
/// batch, so the buffer lives as long as any of them.
#[pyclass(frozen, module = "tempsample_rs._core")]
pub struct BatchBuffer {
    // u64 elements: the buffer starts 8-byte aligned, as its int64 columns need.
    buffer: Vec<u64>,
}

#[pymethods]
impl BatchCore {
    /// `features`: `(name, deltas or None)` per feature, in output order. `images`: the
    /// features (uint8 `[H, W, C]` frames) that come out in `image_layout` (`"chw"` or
    /// `"hwc"`) and, with `image_size=(h, w)`, resized (antialiased bilinear, as Pillow).
    #[new]
    #[pyo3(signature = (store, sampler, batch_size, world_size, rank, features, images = Vec::new(), image_layout = "hwc", image_size = None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        store: &StoreCore,
        sampler: Py<IndexSampler>,
        batch_size: usize,
        world_size: u64,
        rank: u64,
        features: Vec<(String, Option<Vec<i64>>)>,
        images: Vec<String>,
        image_layout: &str,
        image_size: Option<(usize, usize)>,
    ) -> PyResult<Self> {
        let layout = parse_layout(image_layout)?;
        let store = store.shared();
        let global_batch = (batch_size as u64)
            .checked_mul(world_size)
            .ok_or_else(|| arg_error(format!("batch_size {batch_size} x world_size overflows")))?;
        // Checks rank, world size and batch once, as every later call would.
        partition::rank_slice(0, global_batch, world_size, rank).py()?;
        let b = batch_size;
        let mut slots: Vec<Slot> = Vec::new();
        let mut offset = 0usize;
        let mut add = |key: String, dtype: &str, shape: Vec<usize>, item: usize| -> usize {
            let nbytes = shape.iter().product::<usize>() * item;
            offset = offset.div_ceil(ALIGN) * ALIGN;
            slots.push(Slot {
                key,
                dtype: dtype.to_string(),
                shape,
                offset,
                nbytes,
            });
            offset += nbytes;
            slots.len() - 1
        };
        for name in &images {
            if !features.iter().any(|(f, _)| f == name) {
                return Err(arg_error(format!("image feature {name:?} is not loaded")));
            }
        }
        let mut requests = Vec::with_capacity(features.len());
        let mut scratch_bytes = 0usize;
        for (name, deltas) in &features {
            let feature = store.feature_index(name).map_err(store_error)?;
            if let Some(d) = deltas {
                if d.is_empty() {
                    return Err(arg_error(format!("deltas for {name:?} are empty")));
                }
            }
            let spec = &store.schema().0[feature];
            let mut shape = vec![b];
            if let Some(d) = deltas {
                shape.push(d.len());
            }
            let frames: usize = shape.iter().product();
            let stored: Vec<usize> = spec.shape.iter().map(|&s| s as usize).collect();
            let mut image = None;
            if images.contains(name) && (layout == Layout::Chw || image_size.is_some()) {
                let &[h, w, c] = &stored[..] else {
                    return Err(arg_error(format!(
                        "feature {name:?} has frames of shape {stored:?}; images are [H, W, C]"
                    )));
                };
                if spec.dtype.name() != "uint8" {
                    return Err(arg_error(format!(
                        "feature {name:?} holds {}; images are uint8",
                        spec.dtype.name()
                    )));
                }
                let (out_h, out_w) = image_size.unwrap_or((h, w));
                let resizer = match (out_h, out_w) == (h, w) {
                    true => None,
                    false => Some(Resizer::new(h, w, c, out_h, out_w).py()?),
                };
                let bytes = frames * h * w * c;
                image = Some(ImageOutput {
                    resizer,
                    layout,
                    hwc: [h, w, c],
                    scratch_bytes: bytes,
                });
                scratch_bytes += bytes;
                match layout {
                    Layout::Chw => shape.extend([c, out_h, out_w]),
                    Layout::Hwc => shape.extend([out_h, out_w, c]),
                }
            } else {
                shape.extend(stored);
            }
            let slot = add(name.clone(), spec.dtype.name(), shape, spec.dtype.size());
            requests.push(Request {
                feature,
                deltas: deltas.clone(),
                slot,
                pad_slot: None,
                image,
            });
        }
        for (r, (name, deltas)) in requests.iter_mut().zip(&features) {
            if let Some(d) = deltas {
                r.pad_slot = Some(add(format!("{name}_is_pad"), "bool", vec![b, d.len()], 1));
            }
        }
        let meta = META.map(|key| add(key.to_string(), "int64", vec![b], 8));
        let nbytes = offset.div_ceil(ALIGN) * ALIGN;
        Ok(BatchCore {
            store,
            sampler,
            global_batch,
            world_size,
            rank,
            batch: b,
            requests,
            slots,
            meta,
            nbytes,
            scratch_bytes,
            scratch: Mutex::new(Vec::new()),
        })
    }

    /// `(key, dtype, shape, byte offset, bytes)` of every output, in output order.
    #[getter]
    fn layout(&self) -> Vec<(String, String, Vec<usize>, usize, usize)> {
        self.slots
            .iter()
            .map(|s| {
                (
                    s.key.clone(),
                    s.dtype.clone(),
                    s.shape.clone(),
                    s.offset,
                    s.nbytes,
                )
            })
            .collect()
    }

    /// Bytes a batch buffer holds (a multiple of 64).
    #[getter]
    fn nbytes(&self) -> usize {
        self.nbytes
    }

    /// Samples and gathers batch `step` into `buffer` (a writeable, 8-byte aligned uint8
    /// array of `nbytes` bytes); `gather=False` fills only the index columns (a remote store
    /// fetches the shards they name first, then calls `gather_into`).
    #[pyo3(signature = (step, buffer, threads = None, gather = true))]
    fn fill(
        &self,
        py: Python<'_>,
        step: u64,
        buffer: Bound<'_, PyArray1<u8>>,
        threads: Option<usize>,
        gather: bool,
    ) -> PyResult<()> {
        let mut buffer = writeable(&buffer)?;
        let buf = self.check_buffer(buffer.as_slice_mut())?;
        py.detach(|| {
            self.sample(step, buf)?;
            if gather {
                self.gather(buf, threads)?;
            }
            Ok(())
        })
        .map_err(Failure::into_py)
    }

    /// Gathers the features of the ids already in `buffer`'s index columns.
    #[pyo3(signature = (buffer, threads = None))]
    fn gather_into(
        &self,
        py: Python<'_>,
        buffer: Bound<'_, PyArray1<u8>>,
        threads: Option<usize>,
    ) -> PyResult<()> {
        let mut buffer = writeable(&buffer)?;
        let buf = self.check_buffer(buffer.as_slice_mut())?;
        py.detach(|| self.gather(buf, threads))
            .map_err(Failure::into_py)
    }

    /// Batch `step` as a dict of numpy arrays, views of one fresh buffer.
    #[pyo3(signature = (step, threads = None))]
    fn batch<'py>(
        &self,
        py: Python<'py>,
        step: u64,
        threads: Option<usize>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mut buffer = vec![0u64; self.nbytes / 8];
        py.detach(|| {
            // SAFETY: a u64 buffer viewed as its bytes; every bit pattern is a valid u8.
            let bytes = unsafe {
                std::slice::from_raw_parts_mut(buffer.as_mut_ptr().cast::<u8>(), self.nbytes)
            };
            self.sample(step, bytes)?;
            self.gather(bytes, threads)
        })
        .map_err(Failure::into_py)?;
        let owner = Bound::new(py, BatchBuffer { buffer })?;
        let base = owner.get().buffer.as_ptr().cast::<u8>();
        let out = PyDict::new(py);
        for s in &self.slots {
            // SAFETY: the slot's bytes lie inside the owner's buffer (the layout was built
            // for `nbytes`), which never moves or shrinks while the owner lives.
            let array = unsafe { view(py, &owner, base.add(s.offset), &s.dtype, &s.shape)? };
            out.set_item(&s.key, array)?;
        }
        Ok(out)
    }
}

impl BatchCore {
    fn check_buffer<'a>(
        &self,
        buf: Result<&'a mut [u8], numpy::NotContiguousError>,
    ) -> PyResult<&'a mut [u8]> {
        let buf = buf.map_err(|_| arg_error("the batch buffer must be contiguous"))?;
        if buf.len() != self.nbytes {
            return Err(arg_error(format!(
                "the batch buffer holds {} bytes, the batch needs {}",
                buf.len(),
                self.nbytes
            )));
        }
        if !(buf.as_ptr() as usize).is_multiple_of(8) {
            return Err(arg_error("the batch buffer must be 8-byte aligned"));
        }
        Ok(buf)
    }

    /// The index columns of batch `step` into their slots.
    fn sample(&self, step: u64, buf: &mut [u8]) -> Result<(), Failure> {
        let (start, count) =
            partition::rank_slice(step, self.global_batch, self.world_size, self.rank)?;
        debug_assert_eq!(count as usize, self.batch);
        let [index, episode, frame, task] = self.meta_columns(buf);
        self.sampler
            .get()
            .inner
            .sample_into(
                start,
                SampleOut {
                    task_index: task,
                    episode_index: episode,
                    frame_index: frame,
                    index,
                },
            )
            .map_err(Failure::Sample)
    }

    /// Gathers every feature for the ids in the index columns; images to be resized or
    /// transposed are decoded into scratch first, then written into their slots.
    fn gather(&self, buf: &mut [u8], threads: Option<usize>) -> Result<(), Failure> {
        let mut scratch = if self.scratch_bytes == 0 {
            Vec::new()
        } else {
            let mut kept = self
                .scratch
                .lock()
                .map(|mut s| std::mem::take(&mut *s))
                .unwrap_or_default();
            kept.resize(self.scratch_bytes, 0);
            kept
        };
        let result = self.gather_with(buf, &mut scratch, threads);
        if self.scratch_bytes != 0 {
            if let Ok(mut kept) = self.scratch.lock() {
                *kept = scratch;
            }
        }
        result
    }

    fn gather_with(
        &self,
        buf: &mut [u8],
        scratch: &mut [u8],
        threads: Option<usize>,
    ) -> Result<(), Failure> {
        let parts = self.split(buf);
        let mut parts: Vec<Option<&mut [u8]>> = parts.into_iter().map(Some).collect();
        let [index, episode, _, _] = self.meta.map(|m| {
            let bytes: &[u8] = parts[m].take().expect("meta slots are distinct");
            as_i64(bytes)
        });
        // The output slots of the images decoded into scratch, in request order.
        let mut image_slots: Vec<&mut [u8]> = Vec::new();
        let mut rest = scratch;
        let mut reqs = Vec::with_capacity(self.requests.len());
        for r in &self.requests {
            let slot = parts[r.slot].take().expect("feature slots are distinct");
            let out = match &r.image {
                Some(image) => {
                    let (mine, tail) = std::mem::take(&mut rest).split_at_mut(image.scratch_bytes);
                    rest = tail;
                    image_slots.push(slot);
                    mine
                }
                None => slot,
            };
            let pad = match r.pad_slot {
                Some(p) => {
                    let bytes = parts[p].take().expect("pad slots are distinct");
                    bytes.fill(0);
                    // SAFETY: zeroed bytes are valid bools, and the gather only writes bools.
                    Some(unsafe {
                        std::slice::from_raw_parts_mut(
                            bytes.as_mut_ptr().cast::<bool>(),
                            bytes.len(),
                        )
                    })
                }
                None => None,
            };
            reqs.push(FeatureRequest {
                feature: r.feature,
                deltas: r.deltas.as_deref(),
                out,
                pad,
            });
        }
        self.store
            .gather(
                index,
                Some(episode),
                &mut reqs,
                GatherMeta::default(),
                threads,
            )
            .map_err(Failure::Store)?;
        let mut image_slots = image_slots.into_iter();
        for (r, req) in self.requests.iter().zip(reqs) {
            let Some(image) = &r.image else { continue };
            let slot = image_slots.next().expect("one slot per image request");
            let [h, w, c] = image.hwc;
            match &image.resizer {
                Some(resizer) => resizer.resize_batch(req.out, slot, image.layout, threads),
                None => hwc_to_chw(req.out, slot, h, w, c, threads),
            }
        }
        Ok(())
    }

    /// The buffer cut into one disjoint slice per slot.
    fn split<'a>(&self, buf: &'a mut [u8]) -> Vec<&'a mut [u8]> {
        let mut order: Vec<usize> = (0..self.slots.len()).collect();
        order.sort_by_key(|&i| self.slots[i].offset);
        let mut parts: Vec<Option<&'a mut [u8]>> = (0..self.slots.len()).map(|_| None).collect();
        let (mut rest, mut at) = (buf, 0usize);
        for i in order {
            let s = &self.slots[i];
            let (_, tail) = std::mem::take(&mut rest).split_at_mut(s.offset - at);
            let (mine, tail) = tail.split_at_mut(s.nbytes);
            parts[i] = Some(mine);
            rest = tail;
            at = s.offset + s.nbytes;
        }
        parts.into_iter().map(|p| p.expect("every slot")).collect()
    }

    fn meta_columns<'a>(&self, buf: &'a mut [u8]) -> [&'a mut [i64]; 4] {
        let mut parts: Vec<Option<&'a mut [u8]>> = self.split(buf).into_iter().map(Some).collect();
        self.meta
            .map(|m| as_i64_mut(parts[m].take().expect("meta slots are distinct")))
    }
}

/// An int64 column of the buffer (its offset is a multiple of 64 and the buffer 8-aligned).
fn as_i64(bytes: &[u8]) -> &[i64] {
    // SAFETY: every bit pattern is a valid i64; alignment is checked by align_to.
    let (head, mid, tail) = unsafe { bytes.align_to::<i64>() };
    assert!(
        head.is_empty() && tail.is_empty(),
        "int64 slots are aligned"
    );
    mid
}

fn as_i64_mut(bytes: &mut [u8]) -> &mut [i64] {
    // SAFETY: as for `as_i64`.
    let (head, mid, tail) = unsafe { bytes.align_to_mut::<i64>() };
    assert!(
        head.is_empty() && tail.is_empty(),
        "int64 slots are aligned"
    );
    mid
}

/// A C-contiguous numpy array of `dtype` and `shape` over `data`, kept alive by `owner`.
///
/// # Safety
/// `data` must point at `shape.product() * itemsize` initialised bytes owned by `owner`,
/// aligned for `dtype`, that stay valid while `owner` lives.
unsafe fn view<'py>(
    py: Python<'py>,
    owner: &Bound<'py, BatchBuffer>,
    data: *const u8,
    dtype: &str,
    shape: &[usize],
) -> PyResult<Bound<'py, PyAny>> {
    let descr = PyArrayDescr::new(py, dtype)?;
    let mut dims: Vec<npy_intp> = shape.iter().map(|&d| d as npy_intp).collect();
    // SAFETY: the caller guarantees the memory; numpy takes a reference to `descr` (stolen,
    // hence into_dtype_ptr) and to the owner (stolen by SetBaseObject, hence into_ptr).
    unsafe {
        let array = PY_ARRAY_API.PyArray_NewFromDescr(
            py,
            PY_ARRAY_API.get_type_object(py, npyffi::NpyTypes::PyArray_Type),
            descr.into_dtype_ptr(),
            dims.len() as std::os::raw::c_int,
            dims.as_mut_ptr(),
            std::ptr::null_mut(),
            data as *mut std::os::raw::c_void,
            npyffi::NPY_ARRAY_WRITEABLE,
            std::ptr::null_mut(),
        );
        let array = Bound::from_owned_ptr_or_err(py, array)?;
        if PY_ARRAY_API.PyArray_SetBaseObject(
            py,
            array.as_ptr().cast::<npyffi::PyArrayObject>(),
            owner.clone().into_any().into_ptr(),
        ) != 0
        {
            return Err(PyErr::fetch(py));
        }
        Ok(array)
    }
}

/// A failure inside the GIL-free part, turned into a Python exception once the GIL is back.
enum Failure {
    Sample(SampleError),
    Store(StoreError),
}

impl From<SampleError> for Failure {
    fn from(e: SampleError) -> Self {
        Failure::Sample(e)
    }
}

impl Failure {
    fn into_py(self) -> PyErr {
        match self {
            Failure::Sample(e) => sample_error(e),
            Failure::Store(e) => store_error(e),
        }
    }
}

fn writeable<'py>(buffer: &Bound<'py, PyArray1<u8>>) -> PyResult<PyReadwriteArray1<'py, u8>> {
    buffer
        .try_readwrite()
        .map_err(|e| arg_error(format!("the batch buffer cannot be written ({e})")))
}

fn arg_error(message: impl Into<String>) -> PyErr {
    py_error("InvalidArgumentError", message)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<BatchCore>()?;
    m.add_class::<BatchBuffer>()?;
    Ok(())
}
