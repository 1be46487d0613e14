//! Software-pipelined episode lookups: (task, frame of task) -> output row.
//!
//! A lookup reads two places of a table much larger than the L2 cache: the guide slot, then the
//! episode entries it points to, and the second address depends on the first. Done one sample at
//! a time, each sample waits for two cache misses in a row. The pipeline keeps a steady number of
//! samples in flight instead: when sample n arrives its guide slot is prefetched, sample n - D is
//! given its entry prefetch (its guide slot has arrived by then), and sample n - 2D is resolved
//! (its entries have arrived). A burst of prefetches per block would leave the first samples
//! of each block waiting; the steady ring does not.

use crate::episodes::{Entry, EpisodeTable};
use crate::parallel::SharedSlice;

/// Samples between the stages; 2 * DISTANCE misses are in flight.
const DISTANCE: usize = 16;
const RING: usize = 64;
const _: () = assert!(RING.is_power_of_two() && RING > 2 * DISTANCE);

/// The four output columns, written at disjoint positions by the worker threads.
pub(crate) struct Outputs<'a> {
    pub task: SharedSlice<'a, i64>,
    pub episode: SharedSlice<'a, i64>,
    pub frame: SharedSlice<'a, i64>,
    pub index: SharedSlice<'a, i64>,
}

pub(crate) struct LookupPipeline<'a> {
    table: &'a EpisodeTable,
    outs: &'a Outputs<'a>,
    /// Samples pushed so far; sample m lives in ring slot m % RING.
    pushed: usize,
    /// Next sample to get its entry prefetch, and next to resolve.
    staged: usize,
    resolved: usize,
    out: [usize; RING],
    task: [u32; RING],
    k: [u64; RING],
    slot: [usize; RING],
    /// Entry window of each sample, read from the guide when its slot has arrived.
    lo: [u32; RING],
    hi: [u32; RING],
}

impl<'a> LookupPipeline<'a> {
    pub fn new(table: &'a EpisodeTable, outs: &'a Outputs<'a>) -> Self {
        Self {
            table,
            outs,
            pushed: 0,
            staged: 0,
            resolved: 0,
            out: [0; RING],
            task: [0; RING],
            k: [0; RING],
            slot: [0; RING],
            lo: [0; RING],
            hi: [0; RING],
        }
    }

    /// Queues output row `out` = frame `k` of `task`.
    ///
    /// # Safety
    /// `out` must be in bounds of the outputs and written by no other thread; `task` is a task
    /// of the table and `k < task_frames[task]`.
    #[inline(always)]
    pub unsafe fn push(&mut self, out: usize, task: usize, k: u64) {
        let r = self.pushed % RING;
        // SAFETY: task and k are in range per the contract.
        let slot = unsafe { self.table.guide_slot_unchecked(task, k) };
        prefetch(self.table.guide_ptr(slot));
        self.out[r] = out;
        self.task[r] = task as u32;
        self.k[r] = k;
        self.slot[r] = slot;
        self.pushed += 1;
        if self.pushed - self.staged > DISTANCE {
            self.stage();
        }
        if self.staged - self.resolved > DISTANCE {
            // SAFETY: forwarded from the caller's promise for every queued row.
            unsafe { self.resolve() };
        }
    }

    /// Resolves everything queued.
    ///
    /// # Safety
    /// As for [`push`](Self::push).
    #[inline(always)]
    pub unsafe fn finish(&mut self) {
        while self.staged < self.pushed {
            self.stage();
        }
        while self.resolved < self.pushed {
            // SAFETY: as above.
            unsafe { self.resolve() };
        }
    }

    #[inline(always)]
    fn stage(&mut self) {
        let r = self.staged % RING;
        // SAFETY: slot came from guide_slot_unchecked of this task and an in-range k (push).
        let (lo, hi) = unsafe {
            self.table
                .window_unchecked(self.task[r] as usize, self.slot[r])
        };
        // A window can straddle cache lines: fetch both ends.
        prefetch(self.table.entry_addr(lo));
        prefetch(
            (self.table.entry_addr(hi) as *const u8).wrapping_add(std::mem::size_of::<Entry>() - 1),
        );
        // Entry indices fit u32: the table refuses more than u32::MAX episodes.
        self.lo[r] = lo as u32;
        self.hi[r] = hi as u32;
        self.staged += 1;
    }

    #[inline(always)]
    unsafe fn resolve(&mut self) {
        let r = self.resolved % RING;
        let task = self.task[r] as usize;
        // SAFETY: the window was computed for this sample's task and k (stage).
        let (entry, frame) = unsafe {
            self.table
                .locate_in_unchecked(self.lo[r] as usize, self.hi[r] as usize, self.k[r])
        };
        let i = self.out[r];
        // SAFETY: the caller of push owns row i.
        unsafe {
            self.outs.task.write(i, task as i64);
            self.outs.episode.write(i, entry.episode as i64);
            self.outs.frame.write(i, frame as i64);
            self.outs
                .index
                .write(i, (entry.global_start + frame) as i64);
        }
        self.resolved += 1;
    }
}

#[inline(always)]
fn prefetch<T>(ptr: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch is only a hint; it never faults, whatever the address.
    unsafe {
        core::arch::x86_64::_mm_prefetch(ptr as *const i8, core::arch::x86_64::_MM_HINT_T0)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = ptr;
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every count around the ring's stage distances resolves each row as `locate` does.
    #[test]
    fn pipeline_matches_direct_lookups() {
        let lengths: Vec<i64> = (0..500).map(|e| 1 + (e * 37 % 23)).collect();
        let tasks: Vec<i64> = (0..500).map(|e| e % 3).collect();
        let table = EpisodeTable::new(&lengths, &tasks, None).unwrap();
        let starts: Vec<u64> = lengths
            .iter()
            .scan(0u64, |acc, &l| {
                let s = *acc;
                *acc += l as u64;
                Some(s)
            })
            .collect();
        for n in [0usize, 1, 15, 16, 17, 33, 63, 64, 65, 200] {
            let queries: Vec<(usize, u64)> = (0..n)
                .map(|i| {
                    let t = i % 3;
                    (t, (i as u64 * 7919) % table.task_frames()[t])
                })
                .collect();
            let mut cols = [vec![-1i64; n], vec![-1; n], vec![-1; n], vec![-1; n]];
            {
                let [a, b, c, d] = &mut cols;
                let outs = Outputs {
                    task: SharedSlice::new(a),
                    episode: SharedSlice::new(b),
                    frame: SharedSlice::new(c),
                    index: SharedSlice::new(d),
                };
                let mut p = LookupPipeline::new(&table, &outs);
                // Rows pushed in reverse: the pipeline must follow `out`, not push order.
                for (row, &(t, k)) in queries.iter().enumerate().rev() {
                    // SAFETY: rows are in bounds and this test is single-threaded.
                    unsafe { p.push(row, t, k) };
                }
                // SAFETY: as above.
                unsafe { p.finish() };
            }
            for (row, &(t, k)) in queries.iter().enumerate() {
                let (e, f) = table.locate(t, k);
                assert_eq!(cols[0][row], t as i64);
                assert_eq!(cols[1][row], e as i64);
                assert_eq!(cols[2][row], f as i64);
                assert_eq!(
                    cols[3][row],
                    (starts[e as usize] + f) as i64,
                    "n={n} row={row}"
                );
            }
        }
    }
}
