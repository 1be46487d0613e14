//! The episode table as the sampler needs it: frame k of task t -> (episode, frame in episode).
//!
//! Per task, its episodes (in episode order) with cumulative frame counts, plus a guide table of
//! power-of-two buckets (about one episode per bucket) that narrows the search to a handful of
//! entries. About 20 bytes per episode in all (16 per entry, ~4 of guide), independent of
//! the number of frames; at most 2^40 frames.

use crate::error::{Result, SampleError};
use crate::huge_pages::HugeBuf;

/// Most frames a table may hold: frame positions take 40 bits of an [`Entry`]. (2^40 is about
/// 1.1e12 frames, thousands of robot-years at 10 Hz.)
pub const MAX_FRAMES: u64 = 1 << 40;
/// How an [`Entry`] packs its fields (the vector lookup kernel unpacks them itself).
pub(crate) mod entry_layout {
    /// Bits of the episode id kept in an entry's first word, below the task offset.
    pub const EPISODE_LOW_BITS: u32 = 24;
    pub const EPISODE_LOW_MASK: u64 = (1 << EPISODE_LOW_BITS) - 1;
    pub const GLOBAL_MASK: u64 = super::MAX_FRAMES - 1;
}
use entry_layout::{EPISODE_LOW_BITS, EPISODE_LOW_MASK, GLOBAL_MASK};

/// One episode as seen from its task, in 16 bytes (four to a cache line): where it starts
/// within the task and globally, and its id. Lookups read entries at random from tables much
/// larger than the caches, so fewer bytes per entry means fewer cache lines per lookup and
/// more of the table in L2.
///
/// Aligned to 16 bytes, so an entry never straddles two cache lines.
/// `head` = task offset << 24 | episode bits 0..24, so "starts after frame k" is one
/// comparison with [`Entry::key`]`(k)`; `tail` = global start | episode bits 24..32 << 40.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(C, align(16))]
pub struct Entry {
    head: u64,
    tail: u64,
}

impl Entry {
    /// `task_offset` and `global_start` are below [`MAX_FRAMES`].
    pub(crate) fn new(task_offset: u64, global_start: u64, episode: u32) -> Self {
        debug_assert!(task_offset < MAX_FRAMES && global_start < MAX_FRAMES);
        let episode = episode as u64;
        Self {
            head: task_offset << EPISODE_LOW_BITS | (episode & EPISODE_LOW_MASK),
            tail: global_start | (episode >> EPISODE_LOW_BITS) << 40,
        }
    }

    /// Frames of the task before this episode.
    #[inline(always)]
    pub fn task_offset(&self) -> u64 {
        self.head >> EPISODE_LOW_BITS
    }

    /// Global index of the episode's first frame.
    #[inline(always)]
    pub fn global_start(&self) -> u64 {
        self.tail & GLOBAL_MASK
    }

    #[inline(always)]
    pub fn episode(&self) -> u32 {
        ((self.head & EPISODE_LOW_MASK) | (self.tail >> 40) << EPISODE_LOW_BITS) as u32
    }

    /// The comparison key of frame `k` (< 2^40): `entry.starts_after(Entry::key(k))` is
    /// `entry.task_offset() > k`.
    #[inline(always)]
    pub fn key(k: u64) -> u64 {
        k << EPISODE_LOW_BITS | EPISODE_LOW_MASK
    }

    #[inline(always)]
    pub fn starts_after(&self, key: u64) -> bool {
        self.head > key
    }
}

#[derive(Clone, Debug)]
pub struct EpisodeTable {
    num_episodes: usize,
    num_frames: u64,
    num_tasks: usize,
    task_frames: Vec<u64>,
    task_episode_counts: Vec<u64>,
    /// Range of task t in `entries`.
    task_offsets: Vec<usize>,
    /// Episodes grouped by task, in episode order within a task.
    entries: HugeBuf<Entry>,
    guide_offsets: Vec<usize>,
    guide_shift: Vec<u32>,
    /// Per task and bucket of 2^shift frames: the entry (index into `entries`) holding the
    /// bucket's first frame; each task's list ends with its last entry.
    guide: HugeBuf<u32>,
}

impl EpisodeTable {
    /// `num_tasks` defaults to 1 + the largest task id.
    pub fn new(lengths: &[i64], tasks: &[i64], num_tasks: Option<usize>) -> Result<Self> {
        if lengths.len() != tasks.len() {
            return Err(SampleError::InvalidEpisodeTable(format!(
                "episode_lengths has {} entries but episode_tasks has {}; give one task per episode",
                lengths.len(),
                tasks.len()
            )));
        }
        if lengths.is_empty() {
            return Err(SampleError::InvalidEpisodeTable(
                "no episodes; the table needs at least one".into(),
            ));
        }
        if lengths.len() > u32::MAX as usize {
            return Err(SampleError::InvalidEpisodeTable(format!(
                "{} episodes, more than the supported {}",
                lengths.len(),
                u32::MAX
            )));
        }
        let max_task = *tasks.iter().max().unwrap_or(&0);
        let num_tasks = match num_tasks {
            Some(n) => n,
            None if max_task >= 0 => max_task as usize + 1,
            None => 0,
        };
        let mut task_frames = vec![0u64; num_tasks];
        let mut task_episode_counts = vec![0u64; num_tasks];
        let mut total: u64 = 0;
        for (e, (&len, &task)) in lengths.iter().zip(tasks).enumerate() {
            if len <= 0 || len > u32::MAX as i64 {
                return Err(SampleError::InvalidEpisodeTable(format!(
                    "episode_lengths[{e}] = {len}; every episode needs 1 to 2^32 - 1 frames"
                )));
            }
            if task < 0 || task as usize >= num_tasks {
                return Err(SampleError::InvalidEpisodeTable(format!(
                    "episode_tasks[{e}] = {task} is not a task id in [0, {num_tasks})"
                )));
            }
            total += len as u64;
            if total > MAX_FRAMES {
                return Err(SampleError::InvalidEpisodeTable(format!(
                    "episodes 0..={e} hold {total} frames, more than the supported 2^40 \
                     ({MAX_FRAMES})"
                )));
            }
            task_frames[task as usize] += len as u64;
            task_episode_counts[task as usize] += 1;
        }

        let mut task_offsets = Vec::with_capacity(num_tasks + 1);
        let mut acc = 0usize;
        for &c in &task_episode_counts {
            task_offsets.push(acc);
            acc += c as usize;
        }
        task_offsets.push(acc);
        let mut fill = task_offsets.clone();
        let mut entries = vec![Entry::new(0, 0, 0); lengths.len()];
        let mut running = vec![0u64; num_tasks];
        let mut global = 0u64;
        for (e, (&len, &task)) in lengths.iter().zip(tasks).enumerate() {
            let t = task as usize;
            entries[fill[t]] = Entry::new(running[t], global, e as u32);
            running[t] += len as u64;
            global += len as u64;
            fill[t] += 1;
        }

        let mut guide_offsets = Vec::with_capacity(num_tasks + 1);
        let mut guide_shift = Vec::with_capacity(num_tasks);
        let mut guide = Vec::new();
        for t in 0..num_tasks {
            guide_offsets.push(guide.len());
            let count = task_episode_counts[t];
            if count == 0 {
                guide_shift.push(0);
                continue;
            }
            let mean = task_frames[t].div_ceil(count).max(1);
            // Buckets of 2^ceil(log2(mean length)) frames: at most one bucket per episode.
            let shift = 64 - (mean - 1).leading_zeros();
            guide_shift.push(shift);
            let buckets = ((task_frames[t] - 1) >> shift) + 1;
            let base = task_offsets[t];
            let task_entries = &entries[base..task_offsets[t + 1]];
            let mut j = 0usize;
            for b in 0..buckets {
                let first_frame = b << shift;
                while j + 1 < task_entries.len() && task_entries[j + 1].task_offset() <= first_frame
                {
                    j += 1;
                }
                // Indices into the whole table (< u32::MAX episodes): no task base to add later.
                guide.push((base + j) as u32);
            }
            guide.push((base + task_entries.len() - 1) as u32);
        }
        guide_offsets.push(guide.len());

        Ok(Self {
            entries: HugeBuf::from_slice(&entries),
            guide: HugeBuf::from_slice(&guide),
            num_episodes: lengths.len(),
            num_frames: total,
            num_tasks,
            task_frames,
            task_episode_counts,
            task_offsets,
            guide_offsets,
            guide_shift,
        })
    }

    pub fn num_episodes(&self) -> usize {
        self.num_episodes
    }

    pub fn num_tasks(&self) -> usize {
        self.num_tasks
    }

    pub fn num_frames(&self) -> u64 {
        self.num_frames
    }

    pub fn task_frames(&self) -> &[u64] {
        &self.task_frames
    }

    pub fn task_episode_counts(&self) -> &[u64] {
        &self.task_episode_counts
    }

    /// Episode lengths in episode order (rebuilt: the table is stored grouped by task).
    pub fn episode_lengths(&self) -> Vec<i64> {
        let mut out = vec![0i64; self.num_episodes];
        for t in 0..self.num_tasks {
            let entries = &self.entries[self.task_offsets[t]..self.task_offsets[t + 1]];
            for (i, e) in entries.iter().enumerate() {
                let end = entries
                    .get(i + 1)
                    .map_or(self.task_frames[t], |next| next.task_offset());
                out[e.episode() as usize] = (end - e.task_offset()) as i64;
            }
        }
        out
    }

    /// Task of each episode, in episode order.
    pub fn episode_tasks(&self) -> Vec<i64> {
        let mut out = vec![0i64; self.num_episodes];
        for t in 0..self.num_tasks {
            for e in &self.entries[self.task_offsets[t]..self.task_offsets[t + 1]] {
                out[e.episode() as usize] = t as i64;
            }
        }
        out
    }

    /// Where the lookup of frame `k` of `task` will read, so callers can prefetch it.
    #[inline(always)]
    pub fn guide_slot(&self, task: usize, k: u64) -> usize {
        self.guide_offsets[task] + (k >> self.guide_shift[task]) as usize
    }

    /// The entries (`lo..=hi`, indices into the whole table) that may hold a frame of `slot`.
    #[inline(always)]
    pub fn window(&self, slot: usize) -> (usize, usize) {
        (self.guide[slot] as usize, self.guide[slot + 1] as usize)
    }

    /// Frame `k` of a task whose lookup window is `lo..=hi` -> the entry and the frame within
    /// the episode.
    #[inline(always)]
    pub fn locate_in(&self, lo: usize, hi: usize, k: u64) -> (&Entry, u64) {
        let window = &self.entries[lo..=hi];
        // Last entry in the window whose first frame is <= k.
        let j = window.partition_point(|e| e.task_offset() <= k) - 1;
        let entry = &window[j];
        (entry, k - entry.task_offset())
    }

    /// The hot path's view of the table: its arrays as plain slices, so a caller's loop keeps
    /// them in registers (fields behind `&self` are reloaded after every store through a raw
    /// pointer, which could alias them as far as the compiler knows).
    #[inline(always)]
    pub fn view(&self) -> LookupView<'_> {
        LookupView {
            guide_offsets: &self.guide_offsets,
            guide_shift: &self.guide_shift,
            guide: &self.guide,
            entries: &self.entries,
        }
    }

    /// Frame `k` (< task_frames[task]) of `task` -> (episode, frame within the episode).
    #[inline]
    pub fn locate(&self, task: usize, k: u64) -> (u32, u64) {
        let (lo, hi) = self.window(self.guide_slot(task, k));
        let (entry, frame) = self.locate_in(lo, hi, k);
        (entry.episode(), frame)
    }

    /// Bytes held by the index structures.
    pub fn memory_bytes(&self) -> usize {
        self.entries.allocated_bytes()
            + self.guide.allocated_bytes()
            + (self.task_offsets.len() + self.guide_offsets.len()) * 8
            + self.num_tasks * 20
    }
}

/// Unchecked lookups for the sampler's hot loop; see [`EpisodeTable::view`].
#[derive(Clone, Copy)]
pub struct LookupView<'a> {
    guide_offsets: &'a [usize],
    guide_shift: &'a [u32],
    guide: &'a [u32],
    entries: &'a [Entry],
}

impl<'a> LookupView<'a> {
    /// [`EpisodeTable::guide_slot`] without bounds checks.
    ///
    /// # Safety
    /// `task < num_tasks` and `k < task_frames[task]`.
    #[inline(always)]
    pub unsafe fn guide_slot(&self, task: usize, k: u64) -> usize {
        debug_assert!(task < self.guide_shift.len());
        // SAFETY: task < num_tasks per the contract; both arrays have num_tasks (+ 1) entries.
        unsafe {
            *self.guide_offsets.get_unchecked(task)
                + (k >> *self.guide_shift.get_unchecked(task)) as usize
        }
    }

    /// (guide offsets, guide shifts, guide) as pointers, for vector kernels.
    #[inline(always)]
    pub(crate) fn guide_parts(&self) -> (*const usize, *const u32, *const u32) {
        (
            self.guide_offsets.as_ptr(),
            self.guide_shift.as_ptr(),
            self.guide.as_ptr(),
        )
    }

    /// Address of guide slot `slot` (for prefetching; never dereferenced here).
    #[inline(always)]
    pub fn guide_addr(&self, slot: usize) -> *const u32 {
        self.guide.as_ptr().wrapping_add(slot)
    }

    /// [`EpisodeTable::window`] without bounds checks.
    ///
    /// # Safety
    /// `slot` comes from `guide_slot(task, k)` with `task < num_tasks` and
    /// `k < task_frames[task]`: then `slot + 1` is inside the task's guide range.
    #[inline(always)]
    pub unsafe fn window(&self, slot: usize) -> (usize, usize) {
        debug_assert!(slot + 1 < self.guide.len());
        // SAFETY: per the contract.
        unsafe {
            (
                *self.guide.get_unchecked(slot) as usize,
                *self.guide.get_unchecked(slot + 1) as usize,
            )
        }
    }

    /// The entries as pairs of u64 (head, tail), for vector kernels.
    #[inline(always)]
    pub(crate) fn entries_ptr(&self) -> *const u64 {
        self.entries.as_ptr() as *const u64
    }

    /// Address of entry `i` (for prefetching; never dereferenced here, so any `i` is fine).
    #[inline(always)]
    pub fn entry_addr(&self, i: usize) -> *const Entry {
        self.entries.as_ptr().wrapping_add(i)
    }

    /// [`EpisodeTable::locate_in`] without bounds checks.
    ///
    /// # Safety
    /// `(lo, hi)` comes from [`window`](Self::window) for a frame `k` of the same task.
    #[inline(always)]
    pub unsafe fn locate_in(&self, lo: usize, hi: usize, k: u64) -> (&'a Entry, u64) {
        debug_assert!(lo <= hi && hi < self.entries.len());
        // The window's first entry starts at or before k; the answer is the last one that does.
        // Windows of up to 3 entries (the common case: buckets are about one mean episode long)
        // are decided by two comparisons and no branch that depends on k: step back from hi
        // past the entries that start after k. The second comparison reads max(hi - 1, lo),
        // which for narrower windows is lo, whose start never exceeds k. Longer ones bisect.
        // SAFETY (all reads): lo <= i <= hi < entries.len() per the contract.
        let key = Entry::key(k);
        let after = |i: usize| unsafe { self.entries.get_unchecked(i).starts_after(key) };
        let j = if hi - lo <= 2 {
            hi - after(hi) as usize - after(hi.saturating_sub(1).max(lo)) as usize
        } else {
            // SAFETY: as above.
            let window = unsafe { self.entries.get_unchecked(lo..=hi) };
            lo + window.partition_point(|e| !e.starts_after(key)) - 1
        };
        // SAFETY: lo <= j <= hi.
        let entry = unsafe { self.entries.get_unchecked(j) };
        (entry, k - entry.task_offset())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locate_visits_every_frame_of_every_task() {
        let lengths = [3i64, 1, 5, 2, 7, 1, 1, 4];
        let tasks = [0i64, 1, 0, 2, 1, 0, 2, 0];
        let t = EpisodeTable::new(&lengths, &tasks, None).unwrap();
        assert_eq!(t.num_frames(), 24);
        for task in 0..3 {
            let mut expected = vec![];
            for (e, (&len, &tk)) in lengths.iter().zip(&tasks).enumerate() {
                if tk == task as i64 {
                    for f in 0..len as u64 {
                        expected.push((e as u32, f));
                    }
                }
            }
            let got: Vec<_> = (0..t.task_frames()[task])
                .map(|k| t.locate(task, k))
                .collect();
            assert_eq!(got, expected);
        }
        assert_eq!(t.episode_lengths(), lengths.to_vec());
        assert_eq!(t.episode_tasks(), tasks.to_vec());
    }

    #[test]
    fn skewed_lengths() {
        let mut lengths = vec![1i64; 100];
        lengths.push(10_000);
        lengths.extend(vec![2i64; 50]);
        let tasks = vec![0i64; lengths.len()];
        let t = EpisodeTable::new(&lengths, &tasks, None).unwrap();
        let mut e_prev = 0;
        let mut f_prev = None;
        for k in 0..t.task_frames()[0] {
            let (e, f) = t.locate(0, k);
            match f_prev {
                Some(fp) if e == e_prev => assert_eq!(f, fp + 1),
                _ => assert_eq!(f, 0),
            }
            e_prev = e;
            f_prev = Some(f);
        }
    }

    /// The unchecked hot-path lookup agrees with the checked one on every frame, for windows
    /// of every size (many short episodes per bucket, and buckets inside one long episode).
    #[test]
    fn unchecked_lookup_matches_on_every_frame() {
        // The first episode is long, so the table's first window is entry 0 alone.
        let mut lengths: Vec<i64> = vec![200];
        lengths.extend((1..300).map(|e| 1 + (e * 7919 % 13)));
        lengths.extend([500, 1, 1, 1, 1, 1, 1, 2, 900, 3]);
        let tasks: Vec<i64> = (0..lengths.len() as i64).map(|e| e % 4).collect();
        let t = EpisodeTable::new(&lengths, &tasks, None).unwrap();
        let mut widths = std::collections::BTreeSet::new();
        for task in 0..4 {
            for k in 0..t.task_frames()[task] {
                // SAFETY: task < num_tasks and k < task_frames[task].
                let (entry, frame) = unsafe {
                    let view = t.view();
                    let slot = view.guide_slot(task, k);
                    let (lo, hi) = view.window(slot);
                    widths.insert(hi - lo);
                    view.locate_in(lo, hi, k)
                };
                assert_eq!(
                    (entry.episode(), frame),
                    t.locate(task, k),
                    "task {task} k {k}"
                );
            }
        }
        assert!(
            widths.len() >= 4 && widths.iter().any(|&w| w > 2),
            "{widths:?}"
        );
    }

    #[test]
    fn invalid_tables() {
        assert!(EpisodeTable::new(&[], &[], None).is_err());
        assert!(EpisodeTable::new(&[1, 2], &[0], None).is_err());
        assert!(EpisodeTable::new(&[0], &[0], None).is_err());
        assert!(EpisodeTable::new(&[1], &[-1], None).is_err());
        assert!(EpisodeTable::new(&[1], &[3], Some(2)).is_err());
        let t = EpisodeTable::new(&[1], &[0], Some(3)).unwrap();
        assert_eq!(t.task_frames(), &[1, 0, 0]);
        // 256 episodes of 2^32 - 1 frames and one of 256 make exactly 2^40; one more is too many.
        let mut full = vec![u32::MAX as i64; 256];
        full.push(256);
        assert!(EpisodeTable::new(&full, &vec![0; 257], None).is_ok());
        let mut over = full.clone();
        over.push(1);
        let err = EpisodeTable::new(&over, &vec![0; 258], None).unwrap_err();
        assert!(
            err.to_string().contains("more than the supported 2^40"),
            "{err}"
        );
    }

    /// The packed fields round-trip at their limits, and the comparison key orders entries
    /// by task offset whatever the episode id.
    #[test]
    fn entries_pack_and_compare() {
        for (offset, start, episode) in [
            (0u64, 0u64, 0u32),
            (MAX_FRAMES - 1, MAX_FRAMES - 1, u32::MAX),
            (12_345, 999, (1 << 24) - 1),
            (1 << 39, 3, 1 << 24),
            (7, MAX_FRAMES - 2, 0x8765_4321),
        ] {
            let e = Entry::new(offset, start, episode);
            assert_eq!(
                (e.task_offset(), e.global_start(), e.episode()),
                (offset, start, episode)
            );
            for k in [
                offset.saturating_sub(1),
                offset,
                (offset + 1).min(MAX_FRAMES - 1),
            ] {
                assert_eq!(e.starts_after(Entry::key(k)), offset > k, "{offset} vs {k}");
            }
        }
    }
}
