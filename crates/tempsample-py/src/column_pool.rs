//! Big output columns that outlive their numpy arrays, reused by the next fresh result.
//!
//! A fresh column of megabytes is new memory: glibc hands such blocks back to the kernel when
//! they are freed (they are mmapped, or trimmed off the heap top), so the next call of the same
//! size page-faults every page in again and the kernel zeroes each one first. At 10^6 rows
//! that doubled the cost of a draw with replacement (measured with bench_engine_ab.py). So columns of
//! at least `MIN_POOLED_BYTES` are owned by a [`PooledColumn`] that numpy keeps as the array's
//! base; when the last array or view of it dies, its buffer goes to a small pool, and the next
//! fresh result of a similar size takes it from there, already mapped. The pool holds at most
//! `POOL_BYTES`, dropping its oldest buffers first.

use numpy::ndarray::ArrayView1;
use numpy::PyArray1;
use pyo3::prelude::*;
use std::sync::Mutex;

/// Smaller columns are cheap to allocate: glibc reuses their memory without faults.
pub const MIN_POOLED_BYTES: usize = 1 << 20;
/// Most memory the pool keeps for later (four columns of 4 * 10^6 rows).
const POOL_BYTES: usize = 128 << 20;
/// A buffer serves requests down to half its length, so little of it is wasted.
const MAX_SLACK: usize = 2;

static POOL: Mutex<Vec<Vec<i64>>> = Mutex::new(Vec::new());

fn pool() -> std::sync::MutexGuard<'static, Vec<Vec<i64>>> {
    // A panic while holding the lock leaves a valid list of buffers behind.
    POOL.lock().unwrap_or_else(|e| e.into_inner())
}

/// `n` pooled buffers of at least `len` elements each (the shortest that fit), or none when
/// the pool has fewer than `n` that fit. Their contents are stale but initialised.
pub fn take(n: usize, len: usize) -> Option<Vec<Vec<i64>>> {
    if len * 8 < MIN_POOLED_BYTES {
        return None;
    }
    let mut pool = pool();
    let mut fits: Vec<usize> = (0..pool.len())
        .filter(|&i| (len..=len.saturating_mul(MAX_SLACK)).contains(&pool[i].len()))
        .collect();
    if fits.len() < n {
        return None;
    }
    fits.sort_by_key(|&i| pool[i].len());
    let mut chosen = fits[..n].to_vec();
    // Remove from the back so the remaining indices stay valid.
    chosen.sort_unstable_by(|a, b| b.cmp(a));
    Some(chosen.into_iter().map(|i| pool.remove(i)).collect())
}

/// Keeps `buffer` for a later [`take`], within the pool's budget.
pub fn give(buffer: Vec<i64>) {
    let bytes = buffer.len() * 8;
    if !(MIN_POOLED_BYTES..=POOL_BYTES / 4).contains(&bytes) {
        return;
    }
    let mut pool = pool();
    pool.push(buffer);
    let mut total: usize = pool.iter().map(|b| b.len() * 8).sum();
    while total > POOL_BYTES {
        total -= pool.remove(0).len() * 8;
    }
}

/// Bytes the pool holds now (for tests and debugging; not public API).
#[pyfunction]
pub fn _column_pool_bytes() -> usize {
    pool().iter().map(|b| b.len() * 8).sum()
}

/// Frees every buffer the pool holds (for tests; not public API).
#[pyfunction]
pub fn _column_pool_clear() {
    pool().clear();
}

/// Owner of a column's memory while numpy arrays use it; hands the buffer back to the pool
/// when the last of them is gone.
#[pyclass(module = "tempsample_rs._core", frozen)]
pub struct PooledColumn {
    buffer: Vec<i64>,
}

impl Drop for PooledColumn {
    fn drop(&mut self) {
        give(std::mem::take(&mut self.buffer));
    }
}

/// The first `len` elements of `buffer` as a numpy array, without a copy. Big buffers go back
/// to the pool when the array dies; small ones are freed as usual.
pub fn into_array<'py>(
    py: Python<'py>,
    mut buffer: Vec<i64>,
    len: usize,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    debug_assert!(len <= buffer.len());
    if buffer.len() * 8 < MIN_POOLED_BYTES {
        buffer.truncate(len);
        return Ok(PyArray1::from_vec(py, buffer));
    }
    // The Vec's heap block does not move when the Vec itself moves into the owner.
    let data = buffer.as_ptr();
    let owner = Bound::new(py, PooledColumn { buffer })?;
    // SAFETY: `data` points at `len` initialised i64s owned by `owner`, which numpy keeps
    // alive as the array's base for as long as the array or any view of it exists; nothing
    // else reads or writes the buffer until the owner is dropped.
    unsafe {
        let view = ArrayView1::from_shape_ptr(len, data);
        Ok(PyArray1::borrow_from_array(&view, owner.into_any()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One test: the pool is process-wide, so parallel tests would see each other's buffers.
    #[test]
    fn take_fits_and_budget() {
        let rows = MIN_POOLED_BYTES / 8;
        assert!(take(1, 10).is_none(), "small requests never use the pool");
        give(vec![1; rows]);
        give(vec![2; 3 * rows]);
        give(vec![3; rows / 2]); // too small to keep
        assert!(take(3, rows).is_none(), "all or nothing");
        let got = take(1, rows).unwrap();
        assert_eq!(got[0].len(), rows, "the shortest that fits");
        assert!(take(1, rows).is_none(), "3 * rows is more than twice rows");
        assert_eq!(take(1, 2 * rows).unwrap()[0][0], 2);
        // The budget: the oldest buffers go first.
        let big = POOL_BYTES / 4 / 8;
        for value in 0..6 {
            give(vec![value; big]);
        }
        assert_eq!(pool().len(), 4);
        assert_eq!(pool()[0][0], 2);
        assert!(take(5, big).is_none());
        assert_eq!(take(4, big).unwrap().len(), 4);
        give(vec![0; big + 1]); // more than a quarter of the budget: not kept
        assert!(pool().is_empty());
    }
}
