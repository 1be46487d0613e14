//! The engine's thread pool, safe under fork.
//!
//! The torch DataLoader forks its workers; a forked child inherits rayon's global pool object but
//! none of its threads, so the first parallel call would hang. We keep our own pool tagged with
//! the process id and build a fresh one when the pid changes (the child's first use).

use rayon::{ThreadPool, ThreadPoolBuilder};
use std::sync::{Arc, Mutex};

static POOL: Mutex<Option<(u32, Arc<ThreadPool>)>> = Mutex::new(None);

/// Threads for bulk work: `TEMPSAMPLE_NUM_THREADS`, else the available cores.
pub fn num_threads() -> usize {
    std::env::var("TEMPSAMPLE_NUM_THREADS")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        })
}

/// This process's pool (created on first use, and again after a fork).
pub fn pool() -> Arc<ThreadPool> {
    let pid = std::process::id();
    let mut guard = POOL.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((owner, pool)) = guard.as_ref() {
        if *owner == pid {
            return pool.clone();
        }
    }
    let pool = Arc::new(
        ThreadPoolBuilder::new()
            .num_threads(num_threads())
            .thread_name(|i| format!("tempsample-{i}"))
            .build()
            .expect("building a thread pool"),
    );
    *guard = Some((pid, pool.clone()));
    pool
}

/// Calls `f` on disjoint ranges covering `0..n`: in this process's pool when `n` is at least
/// `threshold` and more than one thread is configured, inline otherwise. Never touches rayon's
/// global pool, so it is safe in forked children.
pub fn for_each_range(
    n: usize,
    threshold: usize,
    f: impl Fn(std::ops::Range<usize>) + Sync + Send,
) {
    let threads = num_threads();
    if n < threshold || threads <= 1 {
        if n > 0 {
            f(0..n);
        }
        return;
    }
    use rayon::prelude::*;
    let chunks = (threads * 4).min((n / (threshold / 4).max(1)).max(1));
    let chunk = n.div_ceil(chunks);
    pool().install(|| {
        (0..chunks).into_par_iter().for_each(|c| {
            let lo = c * chunk;
            let hi = ((c + 1) * chunk).min(n);
            if lo < hi {
                f(lo..hi);
            }
        })
    });
}

/// A slice that several threads write at disjoint indices.
pub struct SharedSlice<'a, T> {
    ptr: *mut T,
    len: usize,
    _borrow: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: writers promise disjoint indices (see `write`), so sharing the pointer is sound.
unsafe impl<T: Send> Send for SharedSlice<'_, T> {}
// SAFETY: as above.
unsafe impl<T: Send> Sync for SharedSlice<'_, T> {}

impl<'a, T> SharedSlice<'a, T> {
    pub fn new(slice: &'a mut [T]) -> Self {
        Self {
            ptr: slice.as_mut_ptr(),
            len: slice.len(),
            _borrow: std::marker::PhantomData,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Writes `value` at `index`.
    ///
    /// # Safety
    /// No other thread may access `index` while this `SharedSlice` is alive.
    #[inline(always)]
    pub unsafe fn write(&self, index: usize, value: T) {
        assert!(index < self.len);
        // SAFETY: in bounds (checked above); exclusive per the caller's contract.
        unsafe { self.ptr.add(index).write(value) }
    }
}
