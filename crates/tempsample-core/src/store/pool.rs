//! A fork-safe rayon pool for gathers.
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
        .thread_name(|i| format!("tempsample-gather-{i}"))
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
