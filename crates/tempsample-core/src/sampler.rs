//! The global index stream: sample g -> (task, episode, frame, global frame id).
//!
//! The task of sample g is drawn from the alias table of g's schedule segment with the task
//! stream's value at g. With replacement the frame comes from the frame stream at g, so any g is
//! computed on its own. Without replacement, the c-th draw of task t is position c mod n_t of a
//! keyed permutation of the task's n_t frames, a fresh permutation per task epoch (c div n_t);
//! the per-task counts c at position g are "cursors", recomputed by replaying task draws (cheap,
//! parallel) from the nearest checkpoint, so results never depend on what was called before.

use crate::alias::AliasTable;
use crate::episodes::EpisodeTable;
use crate::error::{Result, SampleError};
use crate::lookup::{LookupPipeline, Outputs};
use crate::mixture::{Mixture, MixtureKind};
use crate::parallel::{for_each_range, SharedSlice};
use crate::permutation::FeistelPermutation;
use crate::rng::{below, stream, CounterRng};
use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};
use xxhash_rust::xxh3::Xxh3;

/// Default number of schedule segments over training.
pub const DEFAULT_SEGMENTS: u64 = 1000;
/// Below this many samples a call runs on the calling thread.
const PARALLEL_THRESHOLD: usize = 1 << 16;
const MAX_CACHED_TABLES: usize = 64;
const MAX_CHECKPOINTS: usize = 256;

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
}

impl IndexSampler {
    pub fn new(table: EpisodeTable, mixture: Mixture, config: SamplerConfig) -> Result<Self> {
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
        let fingerprint = fingerprint(&table, &mixture, &config, segment_size);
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
        })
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

    /// Calls `f(g, table)` for consecutive runs of g in `start..end` sharing one alias table.
    fn for_segments(
        &self,
        start: u64,
        end: u64,
        mut f: impl FnMut(u64, u64, &AliasTable),
    ) -> Result<()> {
        let mut g = start;
        while g < end {
            let segment = g / self.segment_size;
            let stop = ((segment + 1) * self.segment_size).min(end);
            let table = self.table_for(segment)?;
            f(g, stop, &table);
            g = stop;
        }
        Ok(())
    }

    #[inline(always)]
    fn draw_task(&self, table: &AliasTable, g: u64) -> usize {
        table.draw(CounterRng::at(self.task_base, g)) as usize
    }

    #[inline(always)]
    fn frame_bits(&self, g: u64) -> u64 {
        CounterRng::at(self.frame_base, g)
    }

    /// Task indices of samples `start..start+count` (no frame work).
    pub fn sample_tasks(&self, start: u64, out: &mut [i64]) -> Result<()> {
        let end = checked_end(start, out.len())?;
        let tables = self.tables_for_range(start, end)?;
        let shared = SharedSlice::new(out);
        for_each_range(shared.len(), PARALLEL_THRESHOLD, |range| {
            self.walk_segments(start, range, &tables, |i, g, table| {
                // SAFETY: each index i belongs to exactly one range.
                unsafe { shared.write(i, self.draw_task(table, g) as i64) };
            });
        });
        Ok(())
    }

    /// Calls `f(i, g, table)` for output positions `range` (g = start + i) without a division
    /// per sample: the table changes only at segment boundaries.
    #[inline(always)]
    fn walk_segments(
        &self,
        start: u64,
        range: std::ops::Range<usize>,
        tables: &[Arc<AliasTable>],
        mut f: impl FnMut(usize, u64, &AliasTable),
    ) {
        let first_segment = start / self.segment_size;
        let mut i = range.start;
        while i < range.end {
            let g = start + i as u64;
            let segment = g / self.segment_size;
            let stop_g = (segment + 1) * self.segment_size;
            let stop = range.end.min((stop_g - start) as usize);
            let table = &tables[(segment - first_segment) as usize];
            for j in i..stop {
                f(j, start + j as u64, table);
            }
            i = stop;
        }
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
        let tasks = self.table.num_tasks();
        let tables = self.tables_for_range(start, end)?;
        let n = end.saturating_sub(start) as usize;
        let partial: Mutex<Vec<u64>> = Mutex::new(vec![0; tasks]);
        for_each_range(n, PARALLEL_THRESHOLD, |range| {
            let mut local = vec![0u64; tasks];
            let lo = start + range.start as u64;
            let hi = start + range.end as u64;
            let mut g = lo;
            while g < hi {
                let segment = g / self.segment_size;
                let stop = ((segment + 1) * self.segment_size).min(hi);
                let table = &tables[(segment - start / self.segment_size) as usize];
                for x in g..stop {
                    local[self.draw_task(table, x)] += 1;
                }
                g = stop;
            }
            let mut total = partial.lock().unwrap_or_else(|e| e.into_inner());
            for (t, c) in local.into_iter().enumerate() {
                total[t] += c;
            }
        });
        Ok(partial.into_inner().unwrap_or_else(|e| e.into_inner()))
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
        let end = checked_end(start, count)?;
        let outs = Outputs {
            task: SharedSlice::new(out.task_index),
            episode: SharedSlice::new(out.episode_index),
            frame: SharedSlice::new(out.frame_index),
            index: SharedSlice::new(out.index),
        };
        if self.config.replacement {
            let tables = self.tables_for_range(start, end)?;
            let task_frames = self.table.task_frames();
            for_each_range(count, PARALLEL_THRESHOLD, |range| {
                let mut lookups = LookupPipeline::new(&self.table, &outs);
                self.walk_segments(start, range, &tables, |i, g, table| {
                    let task = self.draw_task(table, g);
                    // SAFETY: row i is in bounds and belongs to this range only.
                    unsafe { lookups.push(i, task, below(self.frame_bits(g), task_frames[task])) };
                });
                // SAFETY: as above.
                unsafe { lookups.finish() };
            });
            return Ok(());
        }
        // Without replacement: a sequential pass gives each sample its task and its position in
        // the task's current permutation; permutations and lookups then run in parallel.
        let cursors = self.cursors_at(start)?;
        let task_frames = self.table.task_frames();
        // Per task: frames, epoch, position in the epoch, slot of the epoch's permutation.
        let mut state: Vec<TaskCursor> = cursors
            .iter()
            .zip(task_frames)
            .map(|(&c, &frames)| TaskCursor {
                frames,
                epoch: c / frames.max(1),
                pos: c % frames.max(1),
                slot: u32::MAX,
            })
            .collect();
        let mut perms: Vec<FeistelPermutation> = Vec::new();
        // The pass parks (task, permutation slot, position) in the task, episode and frame
        // columns of row i; the parallel pass reads them back before it writes the row.
        self.for_segments(start, end, |lo, hi, table| {
            for g in lo..hi {
                let t = self.draw_task(table, g);
                let c = &mut state[t];
                if c.slot == u32::MAX {
                    let key = self.rng.block(stream::PERMUTATION + t as u64, c.epoch);
                    perms.push(FeistelPermutation::new(c.frames, key));
                    c.slot = (perms.len() - 1) as u32;
                }
                let i = (g - start) as usize;
                // SAFETY: single-threaded here; i < count.
                unsafe {
                    outs.task.write(i, t as i64);
                    outs.episode.write(i, c.slot as i64);
                    outs.frame.write(i, c.pos as i64);
                }
                c.pos += 1;
                if c.pos == c.frames {
                    c.pos = 0;
                    c.epoch += 1;
                    c.slot = u32::MAX;
                }
            }
        })?;
        let end_cursors: Vec<u64> = state
            .iter()
            .zip(&cursors)
            .map(|(c, &begin)| {
                if c.frames == 0 {
                    begin
                } else {
                    c.epoch * c.frames + c.pos
                }
            })
            .collect();
        self.remember(end, &end_cursors);
        for_each_range(count, PARALLEL_THRESHOLD, |range| {
            let mut lookups = LookupPipeline::new(&self.table, &outs);
            for i in range {
                // SAFETY: row i is in bounds and belongs to this range only.
                unsafe {
                    let task = outs.task.read(i) as usize;
                    let slot = outs.episode.read(i) as usize;
                    let p = outs.frame.read(i) as u64;
                    lookups.push(i, task, perms[slot].apply(p));
                }
            }
            // SAFETY: as above.
            unsafe { lookups.finish() };
        });
        Ok(())
    }

    /// Index memory in bytes (episode table + cached alias tables).
    pub fn memory_bytes(&self) -> usize {
        let cached: usize = self
            .tables
            .lock()
            .map(|c| c.values().map(|t| t.memory_bytes()).sum())
            .unwrap_or(0);
        self.table.memory_bytes()
            + cached
            + self.static_table.as_ref().map_or(0, |t| t.memory_bytes())
    }
}

/// A task's place in its permutation stream during a sequential pass.
struct TaskCursor {
    frames: u64,
    epoch: u64,
    pos: u64,
    /// Index of the epoch's permutation in the pass's list, u32::MAX until first needed.
    slot: u32,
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
) -> String {
    let mut h = Xxh3::new();
    h.update(b"tempsample-sampler/1");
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
    format!("{:016x}", h.digest())
}
