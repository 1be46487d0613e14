//! The episode table as the sampler needs it: frame k of task t -> (episode, frame in episode).
//!
//! Per task, its episodes (in episode order) with cumulative frame counts, plus a guide table of
//! power-of-two buckets (about one episode per bucket) that narrows the search to a handful of
//! entries. About 28 bytes per episode in all, independent of the number of frames.

use crate::error::{Result, SampleError};

#[derive(Clone, Debug)]
pub struct EpisodeTable {
    /// Global index of each episode's first frame; one extra entry holds the total.
    episode_starts: Vec<u64>,
    episode_tasks: Vec<u32>,
    num_tasks: usize,
    task_frames: Vec<u64>,
    task_episode_counts: Vec<u64>,
    /// Range of task t in `task_episodes` / `task_cumulative`.
    task_offsets: Vec<usize>,
    task_episodes: Vec<u32>,
    /// Frames of the task before this entry.
    task_cumulative: Vec<u64>,
    guide_offsets: Vec<usize>,
    guide_shift: Vec<u32>,
    guide: Vec<u32>,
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
        let mut episode_starts = Vec::with_capacity(lengths.len() + 1);
        let mut episode_tasks = Vec::with_capacity(lengths.len());
        let mut task_frames = vec![0u64; num_tasks];
        let mut task_episode_counts = vec![0u64; num_tasks];
        let mut total: u64 = 0;
        for (e, (&len, &task)) in lengths.iter().zip(tasks).enumerate() {
            if len <= 0 {
                return Err(SampleError::InvalidEpisodeTable(format!(
                    "episode_lengths[{e}] = {len}; every episode needs at least one frame"
                )));
            }
            if task < 0 || task as usize >= num_tasks {
                return Err(SampleError::InvalidEpisodeTable(format!(
                    "episode_tasks[{e}] = {task} is not a task id in [0, {num_tasks})"
                )));
            }
            episode_starts.push(total);
            episode_tasks.push(task as u32);
            total = total.checked_add(len as u64).ok_or_else(|| {
                SampleError::InvalidEpisodeTable("total frame count overflows 64 bits".into())
            })?;
            task_frames[task as usize] += len as u64;
            task_episode_counts[task as usize] += 1;
        }
        episode_starts.push(total);

        let mut task_offsets = Vec::with_capacity(num_tasks + 1);
        let mut acc = 0usize;
        for &c in &task_episode_counts {
            task_offsets.push(acc);
            acc += c as usize;
        }
        task_offsets.push(acc);
        let mut fill = task_offsets.clone();
        let mut task_episodes = vec![0u32; lengths.len()];
        let mut task_cumulative = vec![0u64; lengths.len()];
        let mut running = vec![0u64; num_tasks];
        for (e, &task) in episode_tasks.iter().enumerate() {
            let t = task as usize;
            task_episodes[fill[t]] = e as u32;
            task_cumulative[fill[t]] = running[t];
            running[t] += lengths[e] as u64;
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
            let entries = &task_cumulative[task_offsets[t]..task_offsets[t + 1]];
            let mut j = 0usize;
            for b in 0..buckets {
                let first_frame = b << shift;
                while j + 1 < entries.len() && entries[j + 1] <= first_frame {
                    j += 1;
                }
                guide.push(j as u32);
            }
            guide.push((entries.len() - 1) as u32);
        }
        guide_offsets.push(guide.len());

        Ok(Self {
            episode_starts,
            episode_tasks,
            num_tasks,
            task_frames,
            task_episode_counts,
            task_offsets,
            task_episodes,
            task_cumulative,
            guide_offsets,
            guide_shift,
            guide,
        })
    }

    pub fn num_episodes(&self) -> usize {
        self.episode_tasks.len()
    }

    pub fn num_tasks(&self) -> usize {
        self.num_tasks
    }

    pub fn num_frames(&self) -> u64 {
        *self.episode_starts.last().unwrap_or(&0)
    }

    pub fn task_frames(&self) -> &[u64] {
        &self.task_frames
    }

    pub fn task_episode_counts(&self) -> &[u64] {
        &self.task_episode_counts
    }

    pub fn episode_tasks(&self) -> &[u32] {
        &self.episode_tasks
    }

    pub fn episode_starts(&self) -> &[u64] {
        &self.episode_starts
    }

    pub fn episode_length(&self, episode: usize) -> u64 {
        self.episode_starts[episode + 1] - self.episode_starts[episode]
    }

    /// Frame `k` (< task_frames[task]) of `task` -> (episode, frame within the episode).
    #[inline]
    pub fn locate(&self, task: usize, k: u64) -> (u32, u64) {
        let base = self.task_offsets[task];
        let entries = &self.task_cumulative[base..self.task_offsets[task + 1]];
        let guide = &self.guide[self.guide_offsets[task]..self.guide_offsets[task + 1]];
        let b = (k >> self.guide_shift[task]) as usize;
        let lo = guide[b] as usize;
        let hi = guide[b + 1] as usize;
        // Last entry in lo..=hi whose first frame is <= k.
        let j = lo + entries[lo..=hi].partition_point(|&c| c <= k) - 1;
        (self.task_episodes[base + j], k - entries[j])
    }

    /// Global frame id -> episode (binary search over episode starts).
    pub fn episode_of(&self, index: u64) -> Option<usize> {
        if index >= self.num_frames() {
            return None;
        }
        Some(self.episode_starts.partition_point(|&s| s <= index) - 1)
    }

    /// Bytes held by the index structures.
    pub fn memory_bytes(&self) -> usize {
        self.episode_starts.len() * 8
            + self.episode_tasks.len() * 4
            + self.task_episodes.len() * 4
            + self.task_cumulative.len() * 8
            + self.guide.len() * 4
            + (self.task_offsets.len() + self.guide_offsets.len()) * 8
            + self.num_tasks * 20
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
        assert_eq!(t.episode_of(0), Some(0));
        assert_eq!(t.episode_of(3), Some(1));
        assert_eq!(t.episode_of(23), Some(7));
        assert_eq!(t.episode_of(24), None);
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

    #[test]
    fn invalid_tables() {
        assert!(EpisodeTable::new(&[], &[], None).is_err());
        assert!(EpisodeTable::new(&[1, 2], &[0], None).is_err());
        assert!(EpisodeTable::new(&[0], &[0], None).is_err());
        assert!(EpisodeTable::new(&[1], &[-1], None).is_err());
        assert!(EpisodeTable::new(&[1], &[3], Some(2)).is_err());
        let t = EpisodeTable::new(&[1], &[0], Some(3)).unwrap();
        assert_eq!(t.task_frames(), &[1, 0, 0]);
    }
}
