//! Splitting the global stream over ranks and DataLoader workers (DESIGN.md's contract).
//!
//! Global batch j holds samples [j B, (j + 1) B). Rank r of W takes the contiguous slice
//! [j B + r B / W, j B + (r + 1) B / W). Worker w of N takes local batches j with
//! (j - j0) mod N == w, j0 being the first batch the iterator yields: the DataLoader asks
//! worker 0 first and then round-robins, so batches arrive in order.

use crate::error::{Result, SampleError};

/// First sample and length of rank `rank`'s part of global batch `step`.
pub fn rank_slice(step: u64, global_batch: u64, world_size: u64, rank: u64) -> Result<(u64, u64)> {
    if world_size == 0 || rank >= world_size {
        return Err(SampleError::InvalidArgument(format!(
            "rank {rank} is not in [0, world_size = {world_size})"
        )));
    }
    if global_batch == 0 || !global_batch.is_multiple_of(world_size) {
        return Err(SampleError::InvalidArgument(format!(
            "global batch size {global_batch} is not a positive multiple of world_size \
             {world_size}"
        )));
    }
    let local = global_batch / world_size;
    let start = step
        .checked_mul(global_batch)
        .and_then(|s| s.checked_add(rank * local))
        .ok_or_else(|| {
            SampleError::InvalidArgument(format!("step {step} overflows the sample position"))
        })?;
    Ok((start, local))
}

/// Whether worker `worker` of `num_workers` yields batch `step` of an iterator that starts at
/// `first_step`.
pub fn worker_owns(step: u64, first_step: u64, num_workers: u64, worker: u64) -> bool {
    step >= first_step && num_workers > 0 && (step - first_step) % num_workers == worker
}

/// The batches worker `worker` yields, in order, for an iterator over `first_step..end_step`.
pub fn worker_steps(
    first_step: u64,
    end_step: u64,
    num_workers: u64,
    worker: u64,
) -> impl Iterator<Item = u64> {
    let n = num_workers.max(1);
    (first_step.saturating_add(worker)..end_step).step_by(n as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn union_over_ranks_and_workers_is_the_stream() {
        let global = 12u64;
        for world in [1u64, 2, 3, 4, 6, 12] {
            for workers in [1u64, 2, 3, 5] {
                for first in [0u64, 3] {
                    let steps = 10u64;
                    let mut seen = vec![];
                    for rank in 0..world {
                        for w in 0..workers {
                            for step in worker_steps(first, first + steps, workers, w) {
                                assert!(worker_owns(step, first, workers, w));
                                let (s, c) = rank_slice(step, global, world, rank).unwrap();
                                seen.extend(s..s + c);
                            }
                        }
                    }
                    seen.sort();
                    let expect: Vec<u64> = (first * global..(first + steps) * global).collect();
                    assert_eq!(seen, expect, "world {world} workers {workers}");
                }
            }
        }
    }

    #[test]
    fn invalid_partitions() {
        assert!(rank_slice(0, 10, 3, 0).is_err());
        assert!(rank_slice(0, 10, 2, 2).is_err());
        assert!(rank_slice(0, 10, 0, 0).is_err());
        assert!(rank_slice(u64::MAX, 10, 1, 0).is_err());
    }
}
