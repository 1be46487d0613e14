//! The engine's thread pool, safe under fork, and helpers to split bulk work over it.
//!
//! The torch DataLoader forks its workers after the parent opened (and often used) a store.
//! A forked child inherits rayon's data structures but none of its threads, so a global pool
//! would hang forever. We keep our own pool tagged with the pid that built it and build a new
//! one when the pid changes (the child's copy is leaked on purpose: dropping it would try to
//! wake threads that do not exist).

use std::sync::atomic::{AtomicPtr, Ordering};
use std::sync::OnceLock;

struct PoolEntry {
    pid: u32,
    threads: usize,
    pool: rayon::ThreadPool,
}

static POOL: AtomicPtr<PoolEntry> = AtomicPtr::new(std::ptr::null_mut());

/// Threads used when the caller does not say: `TEMPSAMPLE_NUM_THREADS`, else the number of
/// CPUs this process may run on (capped at 16: copies saturate memory bandwidth before that).
pub fn default_threads() -> usize {
    if let Some(n) = std::env::var("TEMPSAMPLE_NUM_THREADS")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .filter(|&n| n > 0)
    {
        return n;
    }
    // `available_parallelism` reads cgroup files on Linux: tens of microseconds, so once.
    static CPUS: OnceLock<usize> = OnceLock::new();
    *CPUS.get_or_init(|| {
        std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(16)
    })
}

/// A pool of at least `threads` threads that belongs to this process; `None` if the threads
/// cannot be started (e.g. a thread limit), in which case callers work serially.
pub fn pool(threads: usize) -> Option<&'static rayon::ThreadPool> {
    let pid = std::process::id();
    let current = POOL.load(Ordering::Acquire);
    if !current.is_null() {
        // SAFETY: entries are leaked boxes that are never freed, so the pointer stays valid.
        let entry = unsafe { &*current };
        if entry.pid == pid && entry.threads >= threads {
            return Some(&entry.pool);
        }
    }
    let threads = threads.max(default_threads());
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("tempsample-{i}"))
        .build()
        .ok()?;
    let entry: &'static PoolEntry = Box::leak(Box::new(PoolEntry { pid, threads, pool }));
    // Losing this race only means another thread's pool is used next time; ours stays valid.
    let _ = POOL.compare_exchange(
        current,
        entry as *const PoolEntry as *mut PoolEntry,
        Ordering::AcqRel,
        Ordering::Acquire,
    );
    Some(&entry.pool)
}

/// Calls `f` on disjoint ranges covering `0..n`: in this process's pool when `n` is at least
/// `threshold` and more than one thread is configured, inline otherwise. Never touches rayon's
/// global pool, so it is safe in forked children.
pub fn for_each_range(
    n: usize,
    threshold: usize,
    f: impl Fn(std::ops::Range<usize>) + Sync + Send,
) {
    let chunks = split(n, threshold);
    for_each_chunk(&chunks, |_, range| f(range));
}

/// The ranges [`for_each_range`] hands out for `n` items: one range (or none for n = 0) when
/// the work stays on the calling thread, a few per thread otherwise.
pub fn split(n: usize, threshold: usize) -> Vec<std::ops::Range<usize>> {
    let threads = default_threads();
    if n == 0 {
        return vec![];
    }
    if n < threshold || threads <= 1 {
        return std::iter::once(0..n).collect();
    }
    let chunks = (threads * 4).min((n / (threshold / 4).max(1)).max(1));
    let chunk = n.div_ceil(chunks);
    (0..chunks)
        .map(|c| c * chunk..((c + 1) * chunk).min(n))
        .filter(|r| !r.is_empty())
        .collect()
}

/// Calls `f(c, chunks[c])` for every chunk, in the pool when there is more than one chunk (and
/// the pool starts), inline otherwise.
pub fn for_each_chunk(
    chunks: &[std::ops::Range<usize>],
    f: impl Fn(usize, std::ops::Range<usize>) + Sync + Send,
) {
    let pool = if chunks.len() > 1 {
        pool(default_threads())
    } else {
        None
    };
    let Some(pool) = pool else {
        for (c, range) in chunks.iter().enumerate() {
            f(c, range.clone());
        }
        return;
    };
    use rayon::prelude::*;
    pool.install(|| {
        chunks
            .par_iter()
            .enumerate()
            .for_each(|(c, range)| f(c, range.clone()))
    });
}

/// A slice that several threads write at disjoint indices. Copyable, so a hot loop can hold
/// its own copy of the pointer instead of reloading it through a reference after every store.
pub struct SharedSlice<'a, T> {
    ptr: *mut T,
    len: usize,
    _borrow: std::marker::PhantomData<&'a mut [T]>,
}

impl<T> Clone for SharedSlice<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for SharedSlice<'_, T> {}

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

    /// A write-only view of memory that is not initialised yet: only `write` may be used.
    pub fn from_uninit(slice: &'a mut [std::mem::MaybeUninit<T>]) -> Self {
        Self {
            ptr: slice.as_mut_ptr() as *mut T,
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
    /// `index < len`, and no other thread may access `index` while this `SharedSlice` is alive.
    #[inline(always)]
    pub unsafe fn write(&self, index: usize, value: T) {
        debug_assert!(index < self.len);
        // SAFETY: in bounds and exclusive per the caller's contract.
        unsafe { self.ptr.add(index).write(value) }
    }

    /// The first element's address, for kernels that write several elements at once (with the
    /// contract of [`write`](Self::write) for each element they write).
    pub fn as_mut_ptr(&self) -> *mut T {
        self.ptr
    }

    /// Reads the value at `index`.
    ///
    /// # Safety
    /// `index < len`, and no other thread may write `index` while this `SharedSlice` is alive.
    #[inline(always)]
    pub unsafe fn read(&self, index: usize) -> T
    where
        T: Copy,
    {
        debug_assert!(index < self.len);
        // SAFETY: in bounds, no concurrent writer, per the caller's contract.
        unsafe { self.ptr.add(index).read() }
    }
}
