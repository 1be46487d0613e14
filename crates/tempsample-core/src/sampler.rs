//! The global index stream: sample g -> (task, episode, frame, global frame id).
//!
//! The task of sample g is drawn from the alias table of g's schedule segment with the task
//! stream's value at g. With replacement the frame comes from the frame stream at g, so any g is
//! computed on its own. Without replacement, the c-th draw of task t is position c mod n_t of a
//! keyed permutation of the task's n_t frames, a fresh permutation per task epoch (c div n_t);
//! the per-task counts c at position g are "cursors", recomputed by replaying task draws (cheap,
//! parallel) from the nearest checkpoint, so results never depend on what was called before.

use crate::alias::{AliasTable, AliasView};
use crate::episodes::{EpisodeTable, LookupView};
use crate::error::{Result, SampleError};
use crate::huge_pages::{assume_init_vec, uninit_vec};
use crate::locality::{EpochOrder, LocalityPlan, ShardLocal, Window};
use crate::lookup::{fill_rows, Block, Outputs, RowSource, BLOCK};
use crate::mixture::{Mixture, MixtureKind};
use crate::parallel::{for_each_chunk, for_each_range, split, SharedSlice};
use crate::permutation::FeistelPermutation;
use crate::rng::{below, stream, CounterRng};
use crate::simd;
use std::collections::{BTreeMap, HashMap};
use std::mem::MaybeUninit;
use std::sync::{Arc, Mutex};
use xxhash_rust::xxh3::Xxh3;

/// Version of the sample stream's definition, part of every fingerprint. Bump it whenever the
/// same inputs would give a different stream. 2: mixed-radix permutation (the order without
/// replacement changed).
pub const SAMPLER_FORMAT: u32 = 2;

/// Default number of schedule segments over training.
pub const DEFAULT_SEGMENTS: u64 = 1000;
/// Below this many samples a call runs on the calling thread.
const PARALLEL_THRESHOLD: usize = 1 << 16;
const MAX_CACHED_TABLES: usize = 64;
const MAX_CHECKPOINTS: usize = 256;
/// Cached block orders of task epochs (shard-local order) before the cache is cleared.
const MAX_CACHED_ORDERS: usize = 256;

#[derive(Clone, Debug, PartialEq)]
pub struct SamplerConfig {
    pub total_samples: u64,
    pub seed: u64,
    pub replacement: bool,
    /// Samples per schedule segment; default ceil(total / 1000).
    pub segment_size: Option<u64>,
}

/// Output buffers of [`IndexSampler::sample_into`]; each has `count` entries.
pub struct SampleOut<'a> {
    pub task_index: &'a mut [i64],
    pub episode_index: &'a mut [i64],
    pub frame_index: &'a mut [i64],
    pub index: &'a mut [i64],
}

pub struct IndexSampler {
    table: EpisodeTable,
    mixture: Mixture,
    rng: CounterRng,
    task_base: u64,
    frame_base: u64,
    config: SamplerConfig,
    segment_size: u64,
    static_table: Option<Arc<AliasTable>>,
    tables: Mutex<HashMap<u64, Arc<AliasTable>>>,
    checkpoints: Mutex<BTreeMap<u64, Arc<Vec<u64>>>>,
    fingerprint: String,
    /// Use the vector kernels (same values; see `simd`).
    simd: bool,
    /// Shard-local frame order (without replacement), when on.
    locality: Option<LocalityPlan>,
    /// Block orders of (task, epoch), shared by the passes that draw from them.
    epoch_orders: Mutex<HashMap<(usize, u64), Arc<EpochOrder>>>,
}

impl IndexSampler {
    pub fn new(table: EpisodeTable, mixture: Mixture, config: SamplerConfig) -> Result<Self> {
        Self::with_locality(table, mixture, config, None)
    }

    /// A sampler whose frames within each task follow the shard-local order of `locality`
    /// (see [`crate::locality`]); None is [`IndexSampler::new`]. The task draws are the same
    /// either way. Locality needs sampling without replacement.
    pub fn with_locality(
        table: EpisodeTable,
        mixture: Mixture,
        config: SamplerConfig,
        locality: Option<ShardLocal>,
    ) -> Result<Self> {
        if config.total_samples == 0 {
            return Err(SampleError::InvalidArgument(
                "total_samples = 0; the schedule needs the length of training (> 0)".into(),
            ));
        }
        if mixture.num_tasks() != table.num_tasks() {
            return Err(SampleError::InvalidMixture(format!(
                "the mixture has {} tasks but the episode table has {}",
                mixture.num_tasks(),
                table.num_tasks()
            )));
        }
        let may_draw: Vec<bool> = match mixture.kind() {
            MixtureKind::Static { weights } => weights.iter().map(|&w| w > 0.0).collect(),
            MixtureKind::Temperature { log_mass, .. } => {
                log_mass.iter().map(|&l| l > f64::NEG_INFINITY).collect()
            }
        };
        for (t, (&draw, &frames)) in may_draw.iter().zip(table.task_frames()).enumerate() {
            if draw && frames == 0 {
                return Err(SampleError::InvalidMixture(format!(
                    "task {t} has a positive weight but no frames in the episode table"
                )));
            }
        }
        let segment_size = match config.segment_size {
            Some(0) => {
                return Err(SampleError::InvalidArgument(
                    "segment_size = 0; expected a number of samples > 0".into(),
                ))
            }
            Some(s) => s,
            None => config.total_samples.div_ceil(DEFAULT_SEGMENTS),
        };
        let static_table = if mixture.is_static() {
            Some(Arc::new(AliasTable::new_named(
                "task probabilities",
                &mixture.weights_at(0.0)?,
            )?))
        } else {
            None
        };
        if locality.is_some() && config.replacement {
            return Err(SampleError::InvalidArgument(
                "locality=ShardLocal(...) orders frames without replacement; with \
                 replacement=True every draw is an independent uniform frame, so there is no \
                 order to make shard-local (use replacement=False)"
                    .into(),
            ));
        }
        let locality = locality
            .map(|l| LocalityPlan::new(&table, &l))
            .transpose()?;
        let fingerprint = fingerprint(&table, &mixture, &config, segment_size, locality.as_ref());
        Ok(Self {
            rng: CounterRng::new(config.seed),
            task_base: CounterRng::new(config.seed).base(stream::TASK),
            frame_base: CounterRng::new(config.seed).base(stream::FRAME),
            table,
            mixture,
            config,
            segment_size,
            static_table,
            tables: Mutex::new(HashMap::new()),
            checkpoints: Mutex::new(BTreeMap::new()),
            fingerprint,
            simd: simd::available(),
            locality,
            epoch_orders: Mutex::new(HashMap::new()),
        })
    }

    /// The shard-local settings, when on.
    pub fn locality(&self) -> Option<&ShardLocal> {
        self.locality.as_ref().map(|p| p.settings())
    }

    /// Shard-local order: (first task offset, frames, shard) of each block of `task`, in task
    /// order; None when locality is off.
    pub fn locality_blocks(&self, task: usize) -> Option<Vec<(u64, u64, u32)>> {
        let plan = self.locality.as_ref()?;
        (task < self.table.num_tasks()).then(|| plan.blocks(task).collect())
    }

    /// Cache bytes the shard-local order needs at most, given each shard's size in bytes: per
    /// task, the `windows * window` largest distinct shards its blocks lie in (the window being
    /// read plus `windows - 1` fetched ahead), summed over tasks and capped at the total of all
    /// shards. Returns (total, per task); None when locality is off (frames are then spread
    /// over every shard of a task).
    pub fn working_set_bytes(
        &self,
        shard_bytes: &[u64],
        windows: u64,
    ) -> Result<Option<(u64, Vec<u64>)>> {
        let Some(plan) = &self.locality else {
            return Ok(None);
        };
        let all: u64 = shard_bytes.iter().sum();
        let mut per_task = Vec::with_capacity(self.table.num_tasks());
        for task in 0..self.table.num_tasks() {
            let mut shards: Vec<u32> = plan.blocks(task).map(|(_, _, s)| s).collect();
            shards.sort_unstable();
            shards.dedup();
            let mut sizes = Vec::with_capacity(shards.len());
            for s in shards {
                let Some(&bytes) = shard_bytes.get(s as usize) else {
                    return Err(SampleError::InvalidArgument(format!(
                        "shard_bytes has {} entries, but ShardLocal.shard_starts puts frames in \
                         shard {s}; give one size per shard start",
                        shard_bytes.len()
                    )));
                };
                sizes.push(bytes);
            }
            sizes.sort_unstable_by(|a, b| b.cmp(a));
            let take = windows.saturating_mul(plan.settings().window) as usize;
            per_task.push(sizes.iter().take(take).sum::<u64>());
        }
        let total = per_task.iter().sum::<u64>().min(all);
        Ok(Some((total, per_task)))
    }

    /// Block order of (task, epoch), cached: consecutive calls share it.
    fn epoch_order(&self, plan: &LocalityPlan, task: usize, epoch: u64) -> Arc<EpochOrder> {
        let mut cache = self.epoch_orders.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(o) = cache.get(&(task, epoch)) {
            return o.clone();
        }
        let order = Arc::new(plan.epoch_order(&self.rng, task, epoch));
        if cache.len() >= MAX_CACHED_ORDERS.max(2 * self.table.num_tasks()) {
            cache.clear();
        }
        cache.insert((task, epoch), order.clone());
        order
    }

    /// Turns the vector kernels off (or back on, where the CPU has them). The stream is the
    /// same either way; this exists to test and time the two against each other.
    pub fn set_simd(&mut self, on: bool) {
        self.simd = on && simd::available();
    }

    pub fn table(&self) -> &EpisodeTable {
        &self.table
    }

    pub fn mixture(&self) -> &Mixture {
        &self.mixture
    }

    pub fn config(&self) -> &SamplerConfig {
        &self.config
    }

    pub fn segment_size(&self) -> u64 {
        self.segment_size
    }

    /// A hex digest of everything the stream depends on.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    /// Training progress at which segment `segment`'s table is evaluated (its midpoint).
    pub fn segment_progress(&self, segment: u64) -> f64 {
        let mid = (segment as f64 + 0.5) * self.segment_size as f64;
        (mid / self.config.total_samples as f64).min(1.0)
    }

    /// Task probabilities used for sample `g`.
    pub fn probabilities_at(&self, g: u64) -> Result<Vec<f64>> {
        Ok(self.table_for(g / self.segment_size)?.probabilities())
    }

    fn table_for(&self, segment: u64) -> Result<Arc<AliasTable>> {
        if let Some(t) = &self.static_table {
            return Ok(t.clone());
        }
        // Every segment that starts at or after the end shares the progress-1 table.
        let last = self.config.total_samples.div_ceil(self.segment_size);
        let key = segment.min(last);
        let mut cache = self.tables.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(t) = cache.get(&key) {
            return Ok(t.clone());
        }
        let weights = self.mixture.weights_at(self.segment_progress(key))?;
        let table = Arc::new(AliasTable::new_named("task probabilities", &weights)?);
        if cache.len() >= MAX_CACHED_TABLES {
            cache.clear();
        }
        cache.insert(key, table.clone());
        Ok(table)
    }

    #[inline(always)]
    fn draw_task(&self, table: AliasView<'_>, g: u64) -> usize {
        table.draw(CounterRng::at(self.task_base, g)) as usize
    }

    /// Task indices of samples `start..start+count` (no frame work).
    pub fn sample_tasks(&self, start: u64, out: &mut [i64]) -> Result<()> {
        let end = checked_end(start, out.len())?;
        let tables = self.tables_for_range(start, end)?;
        let shared = SharedSlice::new(out);
        for_each_range(shared.len(), PARALLEL_THRESHOLD, |range| {
            let first = start + range.start as u64;
            let segments = SegmentTables::new(&tables, start, self.segment_size, first);
            self.for_each_task(
                segments,
                start + range.start as u64,
                start + range.end as u64,
                |g, t| {
                    // SAFETY: each index belongs to exactly one range.
                    unsafe { shared.write((g - start) as usize, t as i64) };
                },
            );
        });
        Ok(())
    }

    fn tables_for_range(&self, start: u64, end: u64) -> Result<Vec<Arc<AliasTable>>> {
        if end <= start {
            return Ok(vec![]);
        }
        let first = start / self.segment_size;
        let last = (end - 1) / self.segment_size;
        (first..=last).map(|s| self.table_for(s)).collect()
    }

    /// Per-task draw counts over `start..end` (task draws only, in parallel for long ranges).
    pub fn count_tasks(&self, start: u64, end: u64) -> Result<Vec<u64>> {
        let tables = self.tables_for_range(start, end)?;
        let n = end.saturating_sub(start) as usize;
        let partial: Mutex<Vec<u64>> = Mutex::new(vec![0; self.table.num_tasks()]);
        for_each_range(n, PARALLEL_THRESHOLD, |range| {
            let lo = start + range.start as u64;
            let local = self.count_run(lo, start + range.end as u64, &tables, start);
            let mut total = partial.lock().unwrap_or_else(|e| e.into_inner());
            for (t, c) in local.into_iter().enumerate() {
                total[t] += c;
            }
        });
        Ok(partial.into_inner().unwrap_or_else(|e| e.into_inner()))
    }

    /// Per-task draw counts over `lo..hi` on this thread; `tables` cover the segments from the
    /// one holding `tables_start` on.
    fn count_run(
        &self,
        lo: u64,
        hi: u64,
        tables: &[Arc<AliasTable>],
        tables_start: u64,
    ) -> Vec<u64> {
        let mut counts = vec![0u64; self.table.num_tasks()];
        let segments = SegmentTables::new(tables, tables_start, self.segment_size, lo);
        self.for_each_task(segments, lo, hi, |_, t| {
            // SAFETY: tasks are < num_tasks (one alias column per task).
            unsafe { *counts.get_unchecked_mut(t) += 1 };
        });
        counts
    }

    /// Calls `f(g, task of g)` for g in `lo..hi` in order, `segments` starting at `lo`; whole
    /// blocks go through the vector kernel where it can.
    #[inline(always)]
    fn for_each_task(
        &self,
        mut segments: SegmentTables<'_>,
        lo: u64,
        hi: u64,
        mut f: impl FnMut(u64, usize),
    ) {
        let mut kernel = Kernel::new(self);
        let mut tasks = [0u32; simd::ROWS];
        let mut g = lo;
        while g < hi {
            let len = (hi - g).min(simd::ROWS as u64);
            #[cfg(target_arch = "x86_64")]
            if len == simd::ROWS as u64 {
                if let Some(k) = kernel.for_block(&mut segments, g) {
                    // SAFETY: the kernel is only on when the CPU has its features; its
                    // tables are the current segment's.
                    unsafe { simd::draw_tasks_block(k, g, &mut tasks) };
                    for (j, &t) in tasks.iter().enumerate() {
                        f(g + j as u64, t as usize);
                    }
                    g += len;
                    continue;
                }
            }
            for g in g..g + len {
                f(g, self.draw_task(segments.at(g), g));
            }
            g += len;
        }
        // Used by the x86-64 kernel only.
        let _ = (&mut kernel, &mut tasks);
    }

    /// Per-task cursors (draws of each task before sample `position`).
    pub fn cursors_at(&self, position: u64) -> Result<Vec<u64>> {
        let (from, base) = {
            let checkpoints = self.checkpoints.lock().unwrap_or_else(|e| e.into_inner());
            match checkpoints.range(..=position).next_back() {
                Some((&p, c)) => (p, c.clone()),
                None => (0, Arc::new(vec![0; self.table.num_tasks()])),
            }
        };
        if from == position {
            return Ok(base.to_vec());
        }
        let counts = self.count_tasks(from, position)?;
        let cursors: Vec<u64> = base.iter().zip(counts).map(|(a, b)| a + b).collect();
        self.remember(position, &cursors);
        Ok(cursors)
    }

    /// Records cursors known for `position` (e.g. from a checkpoint) so later calls skip replay.
    /// They are checked for consistency: one entry per task, summing to `position`.
    pub fn insert_checkpoint(&self, position: u64, cursors: Vec<u64>) -> Result<()> {
        if cursors.len() != self.table.num_tasks() {
            return Err(SampleError::InvalidArgument(format!(
                "cursors has {} entries but the sampler has {} tasks",
                cursors.len(),
                self.table.num_tasks()
            )));
        }
        for (t, (&c, &frames)) in cursors.iter().zip(self.table.task_frames()).enumerate() {
            if frames == 0 && c != 0 {
                return Err(SampleError::InvalidArgument(format!(
                    "cursors[{t}] = {c}, but task {t} has no frames and is never drawn"
                )));
            }
        }
        let sum: u128 = cursors.iter().map(|&c| c as u128).sum();
        if sum != position as u128 {
            return Err(SampleError::InvalidArgument(format!(
                "cursors sum to {sum} but the position is {position}; each sample advances \
                 exactly one task cursor"
            )));
        }
        self.remember(position, &cursors);
        Ok(())
    }

    fn remember(&self, position: u64, cursors: &[u64]) {
        if position == 0 {
            return;
        }
        let mut checkpoints = self.checkpoints.lock().unwrap_or_else(|e| e.into_inner());
        if checkpoints.len() >= MAX_CHECKPOINTS {
            // Keep the newest: streaming forward only ever needs the latest ones.
            if let Some(&oldest) = checkpoints.keys().next() {
                checkpoints.remove(&oldest);
            }
        }
        checkpoints.insert(position, Arc::new(cursors.to_vec()));
    }

    /// Fills `out` with samples `start..start + count`.
    pub fn sample_into(&self, start: u64, out: SampleOut<'_>) -> Result<()> {
        let count = out.task_index.len();
        if [
            out.episode_index.len(),
            out.frame_index.len(),
            out.index.len(),
        ]
        .iter()
        .any(|&l| l != count)
        {
            return Err(SampleError::InvalidArgument(
                "output buffers differ in length".into(),
            ));
        }
        let outs = Outputs {
            task: SharedSlice::new(out.task_index),
            episode: SharedSlice::new(out.episode_index),
            frame: SharedSlice::new(out.frame_index),
            index: SharedSlice::new(out.index),
        };
        self.fill(start, count, outs)
    }

    /// Samples `start..start + count` into four fresh columns: task, episode, frame, index.
    /// The columns are not zeroed first (the sampler writes every element).
    pub fn sample_vecs(&self, start: u64, count: usize) -> Result<[Vec<i64>; 4]> {
        let mut cols: [Vec<MaybeUninit<i64>>; 4] = std::array::from_fn(|_| uninit_vec(count));
        let [t, e, f, i] = &mut cols;
        let outs = Outputs {
            task: SharedSlice::from_uninit(t),
            episode: SharedSlice::from_uninit(e),
            frame: SharedSlice::from_uninit(f),
            index: SharedSlice::from_uninit(i),
        };
        self.fill(start, count, outs)?;
        // SAFETY: `fill` returned Ok, and then it has written every row of every column (each
        // row belongs to exactly one range or chunk, and fill_rows writes all four columns of
        // each of its rows). On an error the columns are dropped unread.
        Ok(cols.map(|c| unsafe { assume_init_vec(c) }))
    }

    /// Writes every row `0..count` of `outs` (all four columns) with samples `start..`, or
    /// returns an error before writing anything. The outputs are only ever written.
    fn fill(&self, start: u64, count: usize, outs: Outputs<'_>) -> Result<()> {
        let end = checked_end(start, count)?;
        if count == 0 {
            return Ok(());
        }
        let tables = self.tables_for_range(start, end)?;
        if self.config.replacement {
            let task_frames = self.table.task_frames();
            let (task_base, frame_base) = (self.task_base, self.frame_base);
            for_each_range(count, PARALLEL_THRESHOLD, |range| {
                let first = start + range.start as u64;
                let segments = SegmentTables::new(&tables, start, self.segment_size, first);
                let mut source = UniformFrames {
                    kernel: Kernel::new(self),
                    segments,
                    start,
                    task_base,
                    frame_base,
                    task_frames,
                };
                // SAFETY: the rows of `range` are in bounds and belong to this range only; the
                // source's draws are in range (see UniformFrames).
                unsafe { fill_rows(&self.table, &outs, range, &mut source, self.simd) };
            });
            return Ok(());
        }
        // Without replacement the rows of a chunk depend on the task cursors at its start.
        // Chunk c's cursors are those at `start` plus the task counts of chunks 0..c (task draws
        // only, in parallel); then every chunk draws, permutes and looks up in one pass.
        let base = self.cursors_at(start)?;
        let chunks = split(count, PARALLEL_THRESHOLD);
        let counts: Vec<Mutex<Vec<u64>>> = chunks.iter().map(|_| Mutex::new(vec![])).collect();
        if chunks.len() > 1 {
            for_each_chunk(&chunks[..chunks.len() - 1], |c, range| {
                let lo = start + range.start as u64;
                let local = self.count_run(lo, start + range.end as u64, &tables, start);
                *counts[c].lock().unwrap_or_else(|e| e.into_inner()) = local;
            });
        }
        let mut chunk_cursors = vec![base.clone()];
        for c in &counts[..chunks.len().saturating_sub(1)] {
            let add = c.lock().unwrap_or_else(|e| e.into_inner());
            let next = chunk_cursors[chunk_cursors.len() - 1]
                .iter()
                .zip(add.iter())
                .map(|(a, b)| a + b)
                .collect();
            chunk_cursors.push(next);
        }
        // The vector resolve was once limited to small tables: without replacement it measured
        // up to 30% slower from 3 * 10^5 episodes. Since the output lines are prefetched it is
        // ~20% faster at every size measured (10^5 to 10^6 episodes, draw_loop A/B).
        let end_cursors: Mutex<Vec<u64>> = Mutex::new(base.clone());
        let task_frames = self.table.task_frames();
        for_each_chunk(&chunks, |c, range| {
            let first = start + range.start as u64;
            if let Some(plan) = &self.locality {
                let tasks = task_frames.len();
                let mut source = LocalFrames {
                    sampler: self,
                    plan,
                    segments: SegmentTables::new(&tables, start, self.segment_size, first),
                    start,
                    task_base: self.task_base,
                    cursors: Cursors::new(&chunk_cursors[c], task_frames),
                    window_end: vec![0; tasks],
                    window_begin: vec![0; tasks],
                    windows: Vec::new(),
                };
                // SAFETY: as below; LocalFrames draws tasks from the alias tables and frames
                // below the task's size (a window maps onto its blocks' frames).
                unsafe { fill_rows(&self.table, &outs, range, &mut source, self.simd) };
                if c == chunks.len() - 1 {
                    *end_cursors.lock().unwrap_or_else(|e| e.into_inner()) =
                        source.cursors.values();
                }
                return;
            }
            let mut source = PermutedFrames {
                rng: self.rng,
                segments: SegmentTables::new(&tables, start, self.segment_size, first),
                kernel: Kernel::new(self),
                block_tasks: [0; BLOCK],
                block_first: usize::MAX,
                start,
                task_base: self.task_base,
                cursors: Cursors::new(&chunk_cursors[c], task_frames),
                perms: Vec::new(),
                slot_tables: Box::new(simd::SlotTables::new()),
            };
            // SAFETY: the rows of `range` are in bounds and belong to this chunk only; the
            // source's draws are in range (see PermutedFrames).
            unsafe { fill_rows(&self.table, &outs, range, &mut source, self.simd) };
            if c == chunks.len() - 1 {
                *end_cursors.lock().unwrap_or_else(|e| e.into_inner()) = source.cursors.values();
            }
        });
        self.remember(
            end,
            &end_cursors.into_inner().unwrap_or_else(|e| e.into_inner()),
        );
        Ok(())
    }

    /// Index memory in bytes (episode table + cached alias tables and block orders).
    pub fn memory_bytes(&self) -> usize {
        let cached: usize = self
            .tables
            .lock()
            .map(|c| c.values().map(|t| t.memory_bytes()).sum())
            .unwrap_or(0);
        let orders: usize = self
            .epoch_orders
            .lock()
            .map(|c| c.values().map(|o| o.memory_bytes()).sum())
            .unwrap_or(0);
        self.table.memory_bytes()
            + cached
            + orders
            + self.static_table.as_ref().map_or(0, |t| t.memory_bytes())
    }
}

/// Rows without replacement in shard-local order: the task from the alias table and its
/// cursor as in [`PermutedFrames`]; the position within the task epoch is mapped through the
/// epoch's window holding it (see [`crate::locality`]). Scalar only: this order is for stores
/// read over a network, where the draw is not the bottleneck.
struct LocalFrames<'a> {
    sampler: &'a IndexSampler,
    plan: &'a LocalityPlan,
    segments: SegmentTables<'a>,
    start: u64,
    task_base: u64,
    /// `slot` indexes `windows` (the task's current window) instead of a permutation.
    cursors: Cursors<'a>,
    /// Per task: the epoch positions its current window covers.
    window_begin: Vec<u64>,
    window_end: Vec<u64>,
    windows: Vec<Window>,
}

impl RowSource for LocalFrames<'_> {
    #[inline(always)]
    fn draw(&mut self, i: usize) -> (usize, u64, u32) {
        let g = self.start + i as u64;
        let task = self.segments.at(g).draw(CounterRng::at(self.task_base, g)) as usize;
        let c = &mut self.cursors;
        let pos = c.pos[task];
        if c.slot[task] == simd::NO_SLOT || pos >= self.window_end[task] {
            let order = self.sampler.epoch_order(self.plan, task, c.epoch[task]);
            let window = self.plan.window_at(&order, task, pos);
            self.window_begin[task] = window.begin;
            self.window_end[task] = window.end;
            c.slot[task] = self.windows.len() as u64;
            self.windows.push(window);
        }
        let pending = (task, pos - self.window_begin[task], c.slot[task] as u32);
        c.pos[task] += 1;
        if c.pos[task] == c.frames[task] {
            c.pos[task] = 0;
            c.epoch[task] += 1;
            c.slot[task] = simd::NO_SLOT;
        }
        pending
    }

    #[inline(always)]
    fn frame(&self, r: u64, slot: u32) -> u64 {
        self.windows[slot as usize].frame(r)
    }

    /// Drops finished windows once they pile up: only the tasks' current ones can still be
    /// referred to (earlier blocks' pending values are resolved by now).
    fn begin_block(&mut self, _first_row: usize, _len: usize) {
        if self.windows.len() <= 2 * self.cursors.frames.len() + 64 {
            return;
        }
        let mut kept = Vec::with_capacity(self.cursors.frames.len());
        for slot in &mut self.cursors.slot {
            if *slot != simd::NO_SLOT {
                kept.push(self.windows[*slot as usize].clone());
                *slot = (kept.len() - 1) as u64;
            }
        }
        self.windows = kept;
    }
}

/// Rows with replacement: the task from the alias table, then a uniform frame of the task.
/// Fields are copies, so the hot loop keeps them in registers.
struct UniformFrames<'a> {
    kernel: Kernel<'a>,
    segments: SegmentTables<'a>,
    start: u64,
    task_base: u64,
    frame_base: u64,
    task_frames: &'a [u64],
}

impl RowSource for UniformFrames<'_> {
    #[inline(always)]
    fn draw_block(&mut self, block: &mut Block) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            let g0 = self.start + block.first_row as u64;
            if let Some(kernel) = self.kernel.for_block(&mut self.segments, g0) {
                // SAFETY: the kernel is only on when the CPU has its features; its tables are
                // the current segment's; the rows are ours.
                unsafe {
                    simd::draw_uniform_block(
                        kernel,
                        g0,
                        block.column(crate::lookup::TASK),
                        &mut block.task,
                        &mut block.k,
                        &mut block.slot,
                    )
                };
                return true;
            }
        }
        // Used by the x86-64 kernel only.
        let _ = block;
        false
    }

    #[inline(always)]
    fn draw(&mut self, i: usize) -> (usize, u64, u32) {
        let g = self.start + i as u64;
        let task = self.segments.at(g).draw(CounterRng::at(self.task_base, g)) as usize;
        // SAFETY: the alias table has one column per task of the episode table (checked in
        // IndexSampler::new), so task < num_tasks.
        let frames = unsafe { *self.task_frames.get_unchecked(task) };
        (task, below(CounterRng::at(self.frame_base, g), frames), 0)
    }

    #[inline(always)]
    fn frame(&self, k: u64, _tag: u32) -> u64 {
        k
    }
}

/// Rows without replacement: the task from the alias table, then the next position of the
/// task's permutation for its current epoch. `draw` advances the cursors (sequential);
/// `frame` applies the permutation (independent per row).
struct PermutedFrames<'a> {
    rng: CounterRng,
    segments: SegmentTables<'a>,
    kernel: Kernel<'a>,
    /// Tasks of rows `block_first..block_first + BLOCK`, drawn by the kernel; block_first is
    /// usize::MAX when the current block's tasks are drawn row by row.
    block_tasks: [u32; BLOCK],
    block_first: usize,
    start: u64,
    task_base: u64,
    cursors: Cursors<'a>,
    /// Permutations of the epochs this pass has entered; rows refer to them by index.
    perms: Vec<FeistelPermutation>,
    /// `perms` as the permutation kernel's register tables, while it has at most 16.
    slot_tables: Box<simd::SlotTables>,
}

impl RowSource for PermutedFrames<'_> {
    #[inline(always)]
    fn draw(&mut self, i: usize) -> (usize, u64, u32) {
        let g = self.start + i as u64;
        let task = if self.block_first != usize::MAX {
            // SAFETY: begin_block drew the tasks of rows block_first..block_first + BLOCK,
            // and draw is called for exactly those rows until the next begin_block.
            unsafe { *self.block_tasks.get_unchecked(i - self.block_first) as usize }
        } else {
            self.segments.at(g).draw(CounterRng::at(self.task_base, g)) as usize
        };
        // SAFETY: task < num_tasks (one alias column per task), the cursors' length.
        unsafe { self.advance(task) }
    }

    /// Through the vector kernels where they are on: the tasks (drawn in begin_block), the
    /// cursor step while no row starts or ends an epoch (the rest row by row), then the
    /// permutations.
    #[inline(always)]
    fn draw_block(&mut self, block: &mut Block) -> bool {
        #[cfg(target_arch = "x86_64")]
        if self.block_first == block.first_row {
            if let Some(kernel) = &self.kernel.tables {
                let (pos, slot) = self.cursors.registers();
                // SAFETY: the kernel is only built when the CPU has its features; the block's
                // tasks were drawn from its tables; rows first..first + BLOCK are ours.
                let done = unsafe {
                    simd::cursor_block(
                        kernel,
                        &self.block_tasks,
                        pos,
                        slot,
                        block.column(crate::lookup::TASK),
                        &mut block.task,
                        &mut block.k,
                        &mut block.tag,
                    )
                };
                for j in done..BLOCK {
                    // SAFETY: j < BLOCK, the block's length.
                    unsafe { crate::lookup::draw_row(self, block, j) };
                }
                let permuted = self.frames_block(block);
                debug_assert!(
                    permuted,
                    "the permutation kernel runs wherever the tables exist"
                );
                return true;
            }
        }
        let _ = block;
        false
    }

    #[inline(always)]
    fn frames_block(&mut self, block: &mut Block) -> bool {
        #[cfg(target_arch = "x86_64")]
        if let Some(kernel) = &self.kernel.tables {
            // SAFETY: the kernel is only built when the CPU has its features; its task tables
            // hold every task (they do not depend on the segment); tags index `perms` and
            // positions are below their permutation's length (draw).
            let in_registers = self.perms.len() <= simd::SlotTables::SLOTS;
            if in_registers {
                self.slot_tables.sync(&self.perms);
            }
            unsafe {
                simd::permuted_frames_block(
                    kernel,
                    &self.perms,
                    in_registers.then_some(&*self.slot_tables),
                    &block.task,
                    &block.tag,
                    &mut block.k,
                    &mut block.slot,
                )
            };
            return true;
        }
        let _ = block;
        false
    }

    #[inline(always)]
    fn frame(&self, position: u64, slot: u32) -> u64 {
        // SAFETY: slots handed out by draw index pushed permutations.
        unsafe { self.perms.get_unchecked(slot as usize) }.apply(position)
    }

    /// Drops the permutations of finished epochs once they pile up (a one-frame task starts
    /// an epoch on every draw): only the tasks' current ones can still be referred to.
    #[inline(always)]
    fn begin_block(&mut self, first_row: usize, len: usize) {
        // With at most 16 tasks, compacting keeps the list within the permutation kernel's
        // register tables (at most one current permutation per task).
        let tasks = self.cursors.frames.len();
        let limit = if tasks <= simd::SlotTables::SLOTS {
            simd::SlotTables::SLOTS
        } else {
            2 * tasks + 64
        };
        if self.perms.len() > limit {
            self.compact_perms();
        }
        // A whole block's tasks in one go through the vector kernel, where it can.
        self.block_first = usize::MAX;
        #[cfg(target_arch = "x86_64")]
        if len == BLOCK {
            let g0 = self.start + first_row as u64;
            if let Some(kernel) = self.kernel.for_block(&mut self.segments, g0) {
                // SAFETY: the kernel is only on when the CPU has its features; its tables are
                // the current segment's.
                unsafe { simd::draw_tasks_block(kernel, g0, &mut self.block_tasks) };
                self.block_first = first_row;
            }
        }
        let _ = (first_row, len);
    }
}

impl PermutedFrames<'_> {
    /// `draw`'s cursor step for a row of `task`: (task, position, permutation slot), making
    /// the epoch's permutation on its first draw.
    ///
    /// # Safety
    /// `task` is below the number of tasks.
    #[inline(always)]
    unsafe fn advance(&mut self, task: usize) -> (usize, u64, u32) {
        let c = &mut self.cursors;
        // SAFETY: every column has an entry per task (the contract).
        unsafe {
            let slot = c.slot.get_unchecked_mut(task);
            if *slot == simd::NO_SLOT {
                *slot = self.perms.len() as u64;
                let epoch = *c.epoch.get_unchecked(task);
                let key = self.rng.block(stream::PERMUTATION + task as u64, epoch);
                let frames = *c.frames.get_unchecked(task);
                self.perms.push(FeistelPermutation::new(frames, key));
            }
            let pending = (task, *c.pos.get_unchecked(task), *slot as u32);
            let pos = c.pos.get_unchecked_mut(task);
            *pos += 1;
            if *pos == *c.frames.get_unchecked(task) {
                *pos = 0;
                *c.epoch.get_unchecked_mut(task) += 1;
                *c.slot.get_unchecked_mut(task) = simd::NO_SLOT;
            }
            pending
        }
    }

    #[cold]
    fn compact_perms(&mut self) {
        let mut kept = Vec::with_capacity(self.cursors.frames.len());
        for slot in &mut self.cursors.slot {
            if *slot != simd::NO_SLOT {
                kept.push(self.perms[*slot as usize].clone());
                *slot = (kept.len() - 1) as u64;
            }
        }
        self.perms = kept;
        self.slot_tables.clear();
    }
}

/// The tasks' places in their permutation streams during a pass, one entry per task in each
/// column; `pos` and `slot` are padded to at least 16 entries so that the cursor kernel loads
/// them as whole vectors (padding tasks are never drawn).
struct Cursors<'a> {
    /// The tasks' sizes (the episode table's).
    frames: &'a [u64],
    epoch: Vec<u64>,
    /// Position within the epoch (< frames).
    pos: Vec<u64>,
    /// Index of the epoch's permutation in the pass's list; `simd::NO_SLOT` until first drawn.
    slot: Vec<u64>,
}

impl<'a> Cursors<'a> {
    /// From the tasks' draw counts so far.
    fn new(cursors: &[u64], frames: &'a [u64]) -> Self {
        let padded = frames.len().max(simd::REGISTER_TASKS);
        let mut pos = vec![0; padded];
        let mut epoch = vec![0; frames.len()];
        for (t, (&cursor, &n)) in cursors.iter().zip(frames).enumerate() {
            epoch[t] = cursor / n.max(1);
            pos[t] = cursor % n.max(1);
        }
        Self {
            frames,
            epoch,
            pos,
            slot: vec![simd::NO_SLOT; padded],
        }
    }

    /// Draws of each task so far (a task without frames is never drawn: its cursor stays).
    fn values(&self) -> Vec<u64> {
        (0..self.frames.len())
            .map(|t| match self.frames[t] {
                0 => self.epoch[t],
                n => self.epoch[t] * n + self.pos[t],
            })
            .collect()
    }

    /// The first 16 positions and slots, as the cursor kernel takes them.
    #[cfg(target_arch = "x86_64")]
    fn registers(
        &mut self,
    ) -> (
        &mut [u64; simd::REGISTER_TASKS],
        &[u64; simd::REGISTER_TASKS],
    ) {
        let pos = (&mut self.pos[..simd::REGISTER_TASKS]).try_into();
        let slot = (&self.slot[..simd::REGISTER_TASKS]).try_into();
        (
            pos.expect("pos is padded to 16 entries"),
            slot.expect("slot is padded to 16 entries"),
        )
    }
}

/// The alias table of each sample, for samples visited one by one in increasing order: the
/// table changes only at segment boundaries, so a visit costs one comparison, not a division.
struct SegmentTables<'a> {
    tables: &'a [Arc<AliasTable>],
    segment_size: u64,
    current: usize,
    view: AliasView<'a>,
    /// First sample past the current table's segment.
    limit: u64,
}

impl<'a> SegmentTables<'a> {
    /// `tables` hold the segments from the one of sample `tables_start` on; visits start at `g`.
    fn new(tables: &'a [Arc<AliasTable>], tables_start: u64, segment_size: u64, g: u64) -> Self {
        let segment = g / segment_size;
        let current = (segment - tables_start / segment_size) as usize;
        Self {
            tables,
            segment_size,
            current,
            view: tables[current].view(),
            limit: (segment + 1).saturating_mul(segment_size),
        }
    }

    /// The table of sample `g`, one past the previous visit (or the first).
    #[inline(always)]
    fn at(&mut self, g: u64) -> AliasView<'a> {
        debug_assert!(g <= self.limit, "visits advance one sample at a time");
        if g >= self.limit {
            self.current += 1;
            self.limit = self.limit.saturating_add(self.segment_size);
            self.view = self.tables[self.current].view();
        }
        self.view
    }
}

/// The vector kernels' tables for the segment being visited (rebuilt when it changes), or
/// nothing when the kernels are off.
struct Kernel<'a> {
    on: bool,
    task_base: u64,
    frame_base: u64,
    task_frames: &'a [u64],
    lookup: LookupView<'a>,
    tables: Option<simd::DrawTables>,
}

impl<'a> Kernel<'a> {
    fn new(sampler: &'a IndexSampler) -> Self {
        Self {
            on: sampler.simd,
            task_base: sampler.task_base,
            frame_base: sampler.frame_base,
            task_frames: sampler.table.task_frames(),
            lookup: sampler.table.view(),
            tables: None,
        }
    }

    /// The tables for the block of `simd::ROWS` samples from `g0` (the next ones `segments`
    /// visits), or None when the kernels are off or the block straddles a segment boundary.
    #[inline(always)]
    fn for_block(
        &mut self,
        segments: &mut SegmentTables<'_>,
        g0: u64,
    ) -> Option<&simd::DrawTables> {
        if !self.on {
            return None;
        }
        let alias = segments.at(g0);
        if g0 + (simd::ROWS as u64 - 1) >= segments.limit {
            return None;
        }
        let (alias_columns, alias_len) = alias.raw();
        if !self
            .tables
            .as_ref()
            .is_some_and(|k| k.is_for(alias_columns))
        {
            let (guide_offsets, guide_shift, guide) = self.lookup.guide_parts();
            // SAFETY: the alias table has one column per task (IndexSampler::new) and the
            // task tables one entry per task; all outlive this value.
            self.tables = Some(unsafe {
                simd::DrawTables::new(
                    self.task_base,
                    self.frame_base,
                    alias_columns,
                    alias_len,
                    self.task_frames.as_ptr(),
                    guide_offsets,
                    guide_shift,
                    guide,
                )
            });
        }
        self.tables.as_ref()
    }
}

fn checked_end(start: u64, count: usize) -> Result<u64> {
    start.checked_add(count as u64).ok_or_else(|| {
        SampleError::InvalidArgument(format!(
            "start {start} + count {count} overflows the 64-bit sample position"
        ))
    })
}

fn fingerprint(
    table: &EpisodeTable,
    mixture: &Mixture,
    config: &SamplerConfig,
    segment_size: u64,
    locality: Option<&LocalityPlan>,
) -> String {
    let mut h = Xxh3::new();
    h.update(format!("tempsample-sampler/{SAMPLER_FORMAT}").as_bytes());
    for w in table.episode_lengths() {
        h.update(&w.to_le_bytes());
    }
    for t in table.episode_tasks() {
        h.update(&t.to_le_bytes());
    }
    h.update(&(table.num_tasks() as u64).to_le_bytes());
    h.update(mixture.describe().as_bytes());
    h.update(&config.total_samples.to_le_bytes());
    h.update(&config.seed.to_le_bytes());
    h.update(&[config.replacement as u8]);
    h.update(&segment_size.to_le_bytes());
    // Absent when off, so fingerprints without locality stay as they were.
    if let Some(plan) = locality {
        plan.hash_into(&mut h);
    }
    format!("{:016x}", h.digest())
}
