//! Software-pipelined episode lookups: (task, frame of task) -> output row.
//!
//! A lookup reads two places of a table much larger than the L2 cache: the guide slot, then the
//! episode entries it points to, and the second address depends on the first. Done one sample at
//! a time, each sample waits for two cache misses in a row. Rows go through the pipeline in
//! blocks instead: while block n is drawn (its guide slots prefetched), block n - 1 reads its
//! guide slots (arrived by now) and prefetches its entries, and block n - 2 is resolved (its
//! entries have arrived). Each stage is a short loop with no branch on the data, so the draws of
//! a block overlap in the CPU, and about three blocks of misses are in flight at any time.

use crate::episodes::{EpisodeTable, LookupView};
use crate::parallel::SharedSlice;

/// Rows per block: two blocks of work must cover a cache miss to DRAM.
pub(crate) const BLOCK: usize = crate::simd::ROWS;

/// The four output columns, written at disjoint positions by the worker threads.
#[derive(Clone, Copy)]
pub(crate) struct Outputs<'a> {
    pub task: SharedSlice<'a, i64>,
    pub episode: SharedSlice<'a, i64>,
    pub frame: SharedSlice<'a, i64>,
    pub index: SharedSlice<'a, i64>,
}

/// Where the rows come from. Two steps, so that a block's permutations run as one loop of
/// independent items (the CPU overlaps their long multiply chains) after the sequential part.
pub(crate) trait RowSource {
    /// Row i's task and a pending value for [`frame`](Self::frame); called exactly once per
    /// row, in row order (cursors rely on it).
    fn draw(&mut self, i: usize) -> (usize, u64, u32);
    /// The frame (of the task) that a pending value stands for. Called for a block's rows
    /// after `draw` has been called for all of them, before the next block is drawn.
    fn frame(&self, value: u64, tag: u32) -> u64;
    /// Called before the draws of each block (rows `first_row..first_row + len`); pending
    /// values of earlier blocks are all resolved by then.
    #[inline(always)]
    fn begin_block(&mut self, _first_row: usize, _len: usize) {}
    /// Draws a whole block of `BLOCK` rows from `block.first_row` at once, if the source can:
    /// fills `block.out[TASK]`, `block.task`, `block.k` (the frames, not pending values) and
    /// `block.slot`, and prefetches the guide slots. Returns false, having done nothing, when
    /// it cannot; the rows are then drawn one by one.
    #[inline(always)]
    fn draw_block(&mut self, _block: &mut Block) -> bool {
        false
    }
    /// Turns a whole drawn block's pending values into frames at once, if the source can:
    /// sets `block.k` to `frame(k, tag)` and `block.slot` to the guide slots, prefetched.
    /// Returns false, having done nothing, when it cannot.
    #[inline(always)]
    fn frames_block(&mut self, _block: &mut Block) -> bool {
        false
    }
}

/// One block's rows between the stages.
pub(crate) struct Block {
    pub first_row: usize,
    len: usize,
    /// The block's rows of the four output columns (task, episode, frame, index).
    columns: [*mut i64; 4],
    pub task: [u32; BLOCK],
    pub tag: [u32; BLOCK],
    /// The pending value, then the row's frame of its task.
    pub k: [u64; BLOCK],
    pub slot: [usize; BLOCK],
    lo: [u32; BLOCK],
    hi: [u32; BLOCK],
}

/// Output columns, in [`Block::column`] order.
pub(crate) const TASK: usize = 0;
const EPISODE: usize = 1;
const FRAME: usize = 2;
const INDEX: usize = 3;

/// How far ahead of the rows being drawn the output lines are fetched for writing. A store to
/// a line not in the caches first reads it (a read for ownership), and the core has few
/// buffers for stores waiting on such reads: without the prefetches, writing the four columns
/// was ~40% of a draw at 10^5 episodes, and drawing into columns that stay in L2 took
/// 10.3 -> 6.2 ns. `prefetchw` fetches the lines in the exclusive state ahead of time
/// (BENCHMARKS.md, sampler; 128-512 rows measured alike).
const PREFETCH_ROWS: usize = 256;

impl Block {
    /// Where the block's rows of output column `c` (`TASK`, ...) are written.
    #[inline(always)]
    pub fn column(&self, c: usize) -> *mut i64 {
        self.columns[c]
    }

    const EMPTY: Block = Block {
        first_row: 0,
        len: 0,
        columns: [std::ptr::null_mut(); 4],
        task: [0; BLOCK],
        tag: [0; BLOCK],
        k: [0; BLOCK],
        slot: [0; BLOCK],
        lo: [0; BLOCK],
        hi: [0; BLOCK],
    };
}

/// Fills output rows `rows` with the rows `source` draws.
///
/// # Safety
/// The rows are in bounds of the outputs and written by no other thread; every task `source`
/// draws is `< num_tasks` and every frame it returns is `< task_frames[task]`.
#[inline(always)]
pub(crate) unsafe fn fill_rows(
    table: &EpisodeTable,
    outs: &Outputs<'_>,
    rows: std::ops::Range<usize>,
    source: &mut impl RowSource,
    vector: bool,
) {
    let table = table.view();
    let outs = *outs;
    let prefetch_outputs = has_prefetchw();
    let blocks = rows.len().div_ceil(BLOCK);
    let mut ring = [Block::EMPTY, Block::EMPTY, Block::EMPTY];
    for b in 0..blocks + 2 {
        if b >= 2 {
            let block = &mut ring[(b - 2) % 3];
            // SAFETY: the block was staged from in-range draws; its rows are ours.
            unsafe { resolve(&table, block, vector) };
        }
        if b >= 1 && b <= blocks {
            // SAFETY: the block's slots come from guide_slot of in-range draws.
            unsafe { stage(&table, &mut ring[(b - 1) % 3]) };
        }
        if b < blocks {
            let block = &mut ring[b % 3];
            let first = rows.start + b * BLOCK;
            let len = BLOCK.min(rows.end - first);
            block.first_row = first;
            block.len = len;
            let columns = [outs.task, outs.episode, outs.frame, outs.index];
            // SAFETY: rows first..first + len are in bounds and ours (the contract).
            block.columns = columns.map(|c| unsafe { c.as_mut_ptr().add(first) });
            if prefetch_outputs && first + PREFETCH_ROWS + BLOCK <= rows.end {
                for column in block.columns {
                    // Whole lines of the block PREFETCH_ROWS ahead (BLOCK is a multiple of 8).
                    for line in (0..BLOCK).step_by(8) {
                        prefetch_write(column.wrapping_add(PREFETCH_ROWS + line));
                    }
                }
            }
            source.begin_block(first, len);
            if len == BLOCK && source.draw_block(block) {
                continue;
            }
            for j in 0..len {
                // SAFETY: j < len.
                unsafe { draw_row(source, block, j) };
            }
            if len == BLOCK && source.frames_block(block) {
                continue;
            }
            for j in 0..len {
                let t = block.task[j] as usize;
                let k = source.frame(block.k[j], block.tag[j]);
                // SAFETY: (t, k) in range per the contract.
                let slot = unsafe { table.guide_slot(t, k) };
                prefetch(table.guide_addr(slot));
                block.k[j] = k;
                block.slot[j] = slot;
            }
        }
    }
}

/// Draws row `j` of `block` through [`RowSource::draw`]: its task (also into the task
/// column), pending value and tag.
///
/// # Safety
/// `j` is below the block's length (its columns have room for it).
#[inline(always)]
pub(crate) unsafe fn draw_row(source: &mut impl RowSource, block: &mut Block, j: usize) {
    let (t, value, tag) = source.draw(block.first_row + j);
    // SAFETY: the contract.
    unsafe { block.column(TASK).add(j).write(t as i64) };
    block.task[j] = t as u32;
    block.k[j] = value;
    block.tag[j] = tag;
}

/// Reads each row's entry window from the guide and prefetches both ends of it.
#[inline(always)]
unsafe fn stage(table: &LookupView<'_>, block: &mut Block) {
    for j in 0..block.len.min(BLOCK) {
        // SAFETY: per fill_rows, the slot is a guide slot of an in-range (task, k).
        let (lo, hi) = unsafe { table.window(block.slot[j]) };
        // A window can straddle cache lines: fetch both ends (an entry is 16-byte aligned, so
        // each end is in one line).
        prefetch(table.entry_addr(lo));
        prefetch(table.entry_addr(hi));
        // Entry indices fit u32: the table refuses more than u32::MAX episodes.
        block.lo[j] = lo as u32;
        block.hi[j] = hi as u32;
    }
}

/// Writes the episode, frame and index columns of a staged block (through the vector kernel
/// when `vector`: only set where the CPU has it).
#[inline(always)]
unsafe fn resolve(table: &LookupView<'_>, block: &mut Block, vector: bool) {
    #[cfg(target_arch = "x86_64")]
    if vector && block.len == BLOCK {
        let (episode, frame, index) = (
            block.column(EPISODE),
            block.column(FRAME),
            block.column(INDEX),
        );
        // SAFETY: `vector` is only set when the CPU has the kernel's features; the windows
        // were staged for these rows' frames; each column has room for BLOCK rows.
        let mut wide = unsafe {
            crate::simd::resolve_block(
                table.entries_ptr(),
                &block.lo,
                &block.hi,
                &block.k,
                episode,
                frame,
                index,
            )
        };
        // Rows with windows of more than 3 entries (rare): row by row, over the kernel's.
        while wide != 0 {
            let j = wide.trailing_zeros() as usize;
            wide &= wide - 1;
            // SAFETY: as below.
            unsafe { resolve_row(table, block, j) };
        }
        return;
    }
    let _ = vector;
    for j in 0..block.len.min(BLOCK) {
        // SAFETY: the window was computed for this row's k (stage).
        unsafe { resolve_row(table, block, j) };
    }
}

#[inline(always)]
unsafe fn resolve_row(table: &LookupView<'_>, block: &mut Block, j: usize) {
    // SAFETY: the window was computed for this row's k (stage).
    let (entry, frame) =
        unsafe { table.locate_in(block.lo[j] as usize, block.hi[j] as usize, block.k[j]) };
    let (episode, index) = (
        entry.episode() as i64,
        (entry.global_start() + frame) as i64,
    );
    // SAFETY: j is below the block's length, so inside its columns.
    unsafe {
        block.column(EPISODE).add(j).write(episode);
        block.column(FRAME).add(j).write(frame as i64);
        block.column(INDEX).add(j).write(index);
    }
}

/// Whether the CPU has `prefetchw` (CPUID 0x8000_0001, ECX bit 8: PRFCHW / 3DNowPrefetch).
/// Older Intel cores treat the opcode as a NOP, but checking costs nothing.
fn has_prefetchw() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| core::arch::x86_64::__cpuid(0x8000_0001).ecx & (1 << 8) != 0)
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Fetches the line at `ptr` for writing (only a hint: any address is fine).
#[inline(always)]
fn prefetch_write(ptr: *mut i64) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch never faults, whatever the address; it writes nothing.
    unsafe {
        core::arch::asm!("prefetchw [{0}]", in(reg) ptr, options(nostack, preserves_flags, readonly))
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = ptr;
}

/// Fetches the line at `ptr` into the caches for reading (only a hint: any address is fine).
#[inline(always)]
pub(crate) fn prefetch<T>(ptr: *const T) {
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

    /// Every count around the block size resolves each row as `locate` does (row by row and,
    /// where the CPU has it, through the vector kernel, whose wide windows fall back to rows),
    /// with `draw` called once per row in row order.
    #[test]
    fn pipeline_matches_direct_lookups() {
        // The first episode is long, so the table's first window is entry 0 alone (hi = 0).
        let lengths: Vec<i64> = (0..500)
            .map(|e| if e == 0 { 100 } else { 1 + (e * 37 % 23) })
            .collect();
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
        let query = |i: usize| {
            let t = i % 3;
            (t, (i as u64 * 7919) % table.task_frames()[t])
        };
        // Rows start at several offsets within a cache line; calls longer than
        // PREFETCH_ROWS + BLOCK also prefetch their output lines ahead.
        let cases = [false, crate::simd::available()]
            .into_iter()
            .flat_map(|vector| {
                [
                    (0usize, 0usize),
                    (0, 1),
                    (3, 31),
                    (0, 32),
                    (5, 33),
                    (0, 95),
                    (7, 200),
                    (1, 320),
                    (2, 1001),
                    (6, 6),
                ]
                .map(|(first, n)| (vector, first, n))
            });
        for (vector, first, n) in cases {
            let rows = first..first + n;
            let total = first + n + 2;
            let mut cols = [
                vec![-1i64; total],
                vec![-1; total],
                vec![-1; total],
                vec![-1; total],
            ];
            let mut calls = vec![];
            {
                let [a, b, c, d] = &mut cols;
                let outs = Outputs {
                    task: SharedSlice::new(a),
                    episode: SharedSlice::new(b),
                    frame: SharedSlice::new(c),
                    index: SharedSlice::new(d),
                };
                struct Queries<'a, F: Fn(usize) -> (usize, u64)> {
                    query: F,
                    calls: &'a mut Vec<usize>,
                }
                impl<F: Fn(usize) -> (usize, u64)> RowSource for Queries<'_, F> {
                    fn draw(&mut self, i: usize) -> (usize, u64, u32) {
                        self.calls.push(i);
                        let (t, k) = (self.query)(i);
                        // The frame is handed over in two halves to check both pass through.
                        (t, k >> 3, (k & 7) as u32)
                    }
                    fn frame(&self, value: u64, tag: u32) -> u64 {
                        (value << 3) | tag as u64
                    }
                }
                let mut source = Queries {
                    query,
                    calls: &mut calls,
                };
                // SAFETY: rows are in bounds, queries in range, and this test is single-threaded.
                unsafe { fill_rows(&table, &outs, rows.clone(), &mut source, vector) };
            }
            assert_eq!(calls, rows.clone().collect::<Vec<_>>());
            for row in 0..total {
                if !rows.contains(&row) {
                    assert!(
                        cols.iter().all(|c| c[row] == -1),
                        "row {row} outside was written"
                    );
                    continue;
                }
                let (t, k) = query(row);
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
