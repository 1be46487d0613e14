//! Shard-local frame order without replacement: the order of frames inside each task epoch is
//! arranged so that, at any moment, a task reads from at most `window` blocks, and a block never
//! crosses a shard. Task draws are untouched, so the task probabilities stay exact.
//!
//! A task's frames (its offsets `0..n_t`, in episode order) are cut into blocks: a block is the
//! task's frames inside one shard, split further into pieces of at most `block_frames`. Epoch e
//! of task t orders the blocks by a keyed permutation, groups consecutive blocks of that order
//! into windows of `window` blocks, and draws the frames of each window in a keyed permutation
//! of the window. Position c of the epoch (c < n_t) falls in exactly one window, and each
//! window's permutation is a bijection onto its blocks' frames, so each frame is still drawn
//! exactly once per task epoch. Everything is a pure function of (seed, task, epoch, position),
//! as the plain permutation is (mosaicml/streaming's `py1br` shuffles blocks of shards in the
//! same spirit; this keeps the draw per task exact and resumable).

use crate::episodes::EpisodeTable;
use crate::error::{Result, SampleError};
use crate::permutation::FeistelPermutation;
use crate::rng::{mix64, stream, CounterRng, GOLDEN_GAMMA};
use xxhash_rust::xxh3::Xxh3;

/// Most blocks over all tasks. An epoch's order holds 12 bytes per block of its task, so this
/// bounds that memory (and the plan's) at a few hundred MiB.
pub const MAX_BLOCKS: u64 = 1 << 24;

/// The locality settings: `window` blocks per window, blocks of at most `block_frames` frames
/// (None: a block is a task's whole run of frames in one shard), and the global frame ids at
/// which shards begin (empty: the whole table is one shard).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ShardLocal {
    pub window: u64,
    pub block_frames: Option<u64>,
    pub shard_starts: Vec<u64>,
}

/// The blocks of every task, computed once per sampler.
#[derive(Debug)]
pub(crate) struct LocalityPlan {
    window: u64,
    /// Per task, the task offsets at which its blocks begin, then the task's size: block b
    /// covers offsets `bounds[b]..bounds[b + 1]`.
    bounds: Vec<Vec<u64>>,
    /// Per task, the shard of each block.
    block_shards: Vec<Vec<u32>>,
    settings: ShardLocal,
}

impl LocalityPlan {
    pub(crate) fn new(table: &EpisodeTable, settings: &ShardLocal) -> Result<Self> {
        if settings.window == 0 {
            return Err(SampleError::InvalidArgument(
                "ShardLocal.window = 0; expected a number of blocks >= 1".into(),
            ));
        }
        if settings.block_frames == Some(0) {
            return Err(SampleError::InvalidArgument(
                "ShardLocal.block_frames = 0; expected a number of frames >= 1 (or None)".into(),
            ));
        }
        let frames = table.num_frames();
        let starts = &settings.shard_starts;
        for (i, &s) in starts.iter().enumerate() {
            if s > frames {
                return Err(SampleError::InvalidArgument(format!(
                    "ShardLocal.shard_starts[{i}] = {s} is past the table's {frames} frames"
                )));
            }
            if i > 0 && s < starts[i - 1] {
                return Err(SampleError::InvalidArgument(format!(
                    "ShardLocal.shard_starts[{i}] = {s} is below shard_starts[{}] = {}; the \
                     starts must be non-decreasing global frame ids",
                    i - 1,
                    starts[i - 1]
                )));
            }
        }
        if starts.len() > u32::MAX as usize {
            return Err(SampleError::InvalidArgument(format!(
                "ShardLocal.shard_starts has {} entries, more than the supported {}",
                starts.len(),
                u32::MAX
            )));
        }
        // Shard of a global frame id: the last start <= id (frames before the first start
        // belong to shard 0).
        let shard_of = |g: u64| starts.partition_point(|&s| s <= g).saturating_sub(1) as u32;
        let num_tasks = table.num_tasks();
        let mut bounds: Vec<Vec<u64>> = vec![vec![]; num_tasks];
        let mut block_shards: Vec<Vec<u32>> = vec![vec![]; num_tasks];
        let mut offset = vec![0u64; num_tasks];
        // Frames already in the task's open block (for the block_frames split).
        let mut open = vec![0u64; num_tasks];
        let limit = settings.block_frames.unwrap_or(u64::MAX);
        let mut total_blocks = 0u64;
        let mut global = 0u64;
        for (&len, &task) in table.episode_lengths().iter().zip(&table.episode_tasks()) {
            let t = task as usize;
            let (mut g, end) = (global, global + len as u64);
            while g < end {
                let shard = shard_of(g);
                // The run of this episode inside `shard`.
                let run_end = starts
                    .get(shard as usize + 1)
                    .map_or(end, |&next| next.clamp(g + 1, end));
                let mut k = g;
                while k < run_end {
                    let same_shard = block_shards[t].last() == Some(&shard);
                    if !same_shard || open[t] == limit {
                        bounds[t].push(offset[t]);
                        block_shards[t].push(shard);
                        open[t] = 0;
                        total_blocks += 1;
                        if total_blocks > MAX_BLOCKS {
                            return Err(SampleError::InvalidArgument(format!(
                                "ShardLocal makes more than {MAX_BLOCKS} blocks over the \
                                 tasks (block_frames = {:?}); give a larger block_frames",
                                settings.block_frames
                            )));
                        }
                    }
                    let take = (run_end - k).min(limit - open[t]);
                    open[t] += take;
                    offset[t] += take;
                    k += take;
                }
                g = run_end;
            }
            global = end;
        }
        for (t, b) in bounds.iter_mut().enumerate() {
            b.push(offset[t]);
        }
        Ok(Self {
            window: settings.window,
            bounds,
            block_shards,
            settings: settings.clone(),
        })
    }

    pub(crate) fn settings(&self) -> &ShardLocal {
        &self.settings
    }

    /// (first task offset, frames, shard) of each block of `task`, in task order.
    pub(crate) fn blocks(&self, task: usize) -> impl Iterator<Item = (u64, u64, u32)> + '_ {
        let b = &self.bounds[task];
        b.windows(2)
            .zip(&self.block_shards[task])
            .map(|(w, &s)| (w[0], w[1] - w[0], s))
    }

    /// The settings' digest for the sampler fingerprint.
    pub(crate) fn hash_into(&self, h: &mut Xxh3) {
        h.update(b"locality/shard-local/1");
        h.update(&self.settings.window.to_le_bytes());
        h.update(&self.settings.block_frames.unwrap_or(0).to_le_bytes());
        h.update(&(self.settings.shard_starts.len() as u64).to_le_bytes());
        for s in &self.settings.shard_starts {
            h.update(&s.to_le_bytes());
        }
    }

    /// The order of task `task`'s blocks in epoch `epoch`.
    pub(crate) fn epoch_order(&self, rng: &CounterRng, task: usize, epoch: u64) -> EpochOrder {
        let bounds = &self.bounds[task];
        let m = (bounds.len() - 1) as u64;
        let perm =
            FeistelPermutation::new(m, rng.block(stream::LOCALITY_BLOCKS + task as u64, epoch));
        let mut blocks = Vec::with_capacity(m as usize);
        let mut starts = Vec::with_capacity(m as usize + 1);
        let mut acc = 0u64;
        starts.push(0);
        for j in 0..m {
            let b = perm.apply(j) as usize;
            blocks.push(b as u32);
            acc += bounds[b + 1] - bounds[b];
            starts.push(acc);
        }
        EpochOrder {
            window: self.window,
            blocks,
            starts,
            window_key: rng.block(stream::LOCALITY_WINDOWS + task as u64, epoch),
        }
    }

    /// The window of `order` (task `task`'s epoch order) holding epoch position `position`.
    pub(crate) fn window_at(&self, order: &EpochOrder, task: usize, position: u64) -> Window {
        let k = order.window as usize;
        let m = order.blocks.len();
        let windows = m.div_ceil(k);
        // The last window whose first position is <= position.
        let (mut w, mut above) = (0usize, windows);
        while above - w > 1 {
            let mid = (w + above) / 2;
            if order.starts[mid * k] <= position {
                w = mid;
            } else {
                above = mid;
            }
        }
        let (lo, hi) = (w * k, ((w + 1) * k).min(m));
        let bounds = &self.bounds[task];
        let mut cum = Vec::with_capacity(hi - lo + 1);
        let mut first = Vec::with_capacity(hi - lo);
        for j in lo..hi {
            cum.push(order.starts[j] - order.starts[lo]);
            first.push(bounds[order.blocks[j] as usize]);
        }
        let size = order.starts[hi] - order.starts[lo];
        cum.push(size);
        let step = (w as u64 + 1).wrapping_mul(GOLDEN_GAMMA);
        let key = order.window_key.map(|k| mix64(k.wrapping_add(step)));
        Window {
            begin: order.starts[lo],
            end: order.starts[hi],
            perm: FeistelPermutation::new(size, key),
            cum,
            first,
        }
    }
}

/// One task epoch's block order.
#[derive(Debug)]
pub(crate) struct EpochOrder {
    window: u64,
    /// Block id at each place of the order.
    blocks: Vec<u32>,
    /// Epoch position at which each place's block begins, then the task's size.
    starts: Vec<u64>,
    window_key: [u64; 2],
}

impl EpochOrder {
    pub(crate) fn memory_bytes(&self) -> usize {
        self.blocks.len() * 4 + self.starts.len() * 8
    }
}

/// One window of a task epoch: epoch positions `begin..end` drawn in a keyed permutation of the
/// window's frames.
#[derive(Clone, Debug)]
pub(crate) struct Window {
    pub begin: u64,
    pub end: u64,
    perm: FeistelPermutation,
    /// Offset of each of the window's blocks within the window, then the window's size.
    cum: Vec<u64>,
    /// First task offset of each of the window's blocks.
    first: Vec<u64>,
}

impl Window {
    /// The task offset drawn at position `r` of the window (r < end - begin).
    #[inline]
    pub(crate) fn frame(&self, r: u64) -> u64 {
        let q = self.perm.apply(r);
        let i = self.cum.partition_point(|&c| c <= q) - 1;
        self.first[i] + (q - self.cum[i])
    }
}
