//! Shard-local order without replacement: exact task draws, each frame once per task epoch,
//! blocks inside shards, at most `window` blocks live per task, a pure function of position.

use std::collections::{HashMap, HashSet};
use tempsample_core::episodes::EpisodeTable;
use tempsample_core::locality::ShardLocal;
use tempsample_core::mixture::Mixture;
use tempsample_core::sampler::{IndexSampler, SampleOut, SamplerConfig};
use tempsample_core::schedule::{Schedule, ScheduleKind};

struct Drawn {
    task: Vec<i64>,
    index: Vec<i64>,
}

fn draw(s: &IndexSampler, start: u64, count: usize) -> Drawn {
    let (mut t, mut e, mut f, mut i) = (
        vec![0; count],
        vec![0; count],
        vec![0; count],
        vec![0; count],
    );
    s.sample_into(
        start,
        SampleOut {
            task_index: &mut t,
            episode_index: &mut e,
            frame_index: &mut f,
            index: &mut i,
        },
    )
    .unwrap();
    Drawn { task: t, index: i }
}

/// Four tasks with interleaved episodes of assorted lengths; shards of ~500 frames that cut
/// through episodes (a sampler's shard_starts need not sit on episode edges).
fn table() -> (EpisodeTable, Vec<u64>) {
    let mut lengths = vec![];
    let mut tasks = vec![];
    for i in 0..120i64 {
        lengths.push(10 + (i * 37) % 53);
        tasks.push(match i % 10 {
            0..=5 => 0,
            6 | 7 => 1,
            8 => 2,
            _ => 3,
        });
    }
    let total: i64 = lengths.iter().sum();
    let starts: Vec<u64> = (0..total as u64).step_by(497).collect();
    (EpisodeTable::new(&lengths, &tasks, None).unwrap(), starts)
}

fn sampler(
    mixture: Mixture,
    total: u64,
    seed: u64,
    locality: Option<ShardLocal>,
    segment_size: Option<u64>,
) -> IndexSampler {
    let (t, _) = table();
    IndexSampler::with_locality(
        t,
        mixture,
        SamplerConfig {
            total_samples: total,
            seed,
            replacement: false,
            segment_size,
        },
        locality,
    )
    .unwrap()
}

fn local(window: u64, block_frames: Option<u64>) -> ShardLocal {
    ShardLocal {
        window,
        block_frames,
        shard_starts: table().1,
    }
}

fn cosine() -> Mixture {
    let (t, _) = table();
    let sizes: Vec<f64> = t.task_frames().iter().map(|&n| n as f64).collect();
    Mixture::temperature(
        &sizes,
        Schedule::new(ScheduleKind::Cosine, 1.0, 5.0).unwrap(),
        None,
    )
    .unwrap()
}

/// Global frame id -> (task, block number) of the sampler's blocks.
fn block_of(s: &IndexSampler) -> HashMap<i64, (usize, usize)> {
    let (t, _) = table();
    let lengths = t.episode_lengths();
    let tasks = t.episode_tasks();
    let mut map = HashMap::new();
    let mut global = 0i64;
    let mut offsets = vec![0u64; t.num_tasks()];
    let mut task_ids: Vec<Vec<i64>> = vec![vec![]; t.num_tasks()];
    for (&len, &task) in lengths.iter().zip(&tasks) {
        for f in 0..len {
            task_ids[task as usize].push(global + f);
        }
        offsets[task as usize] += len as u64;
        global += len;
    }
    for (task, ids) in task_ids.iter().enumerate() {
        for (b, (first, frames, _)) in s.locality_blocks(task).unwrap().into_iter().enumerate() {
            for k in first..first + frames {
                map.insert(ids[k as usize], (task, b));
            }
        }
    }
    map
}

#[test]
fn task_draws_are_the_plain_samplers() {
    for (window, block) in [(1, None), (2, Some(64)), (4, Some(7))] {
        let plain = draw(&sampler(cosine(), 200_000, 3, None, None), 0, 200_000);
        let with = draw(
            &sampler(cosine(), 200_000, 3, Some(local(window, block)), None),
            0,
            200_000,
        );
        assert_eq!(plain.task, with.task, "window {window} block {block:?}");
        assert_ne!(plain.index, with.index, "the frame order should change");
    }
}

#[test]
fn task_shares_fit_each_schedule_segment_at_a_million_draws() {
    let m = cosine();
    let s = sampler(
        m.clone(),
        1_000_000,
        11,
        Some(local(2, Some(50))),
        Some(100_000),
    );
    let d = draw(&s, 0, 1_000_000);
    for segment in 0..10u64 {
        let mut counts = [0f64; 4];
        for &t in &d.task[(segment * 100_000) as usize..((segment + 1) * 100_000) as usize] {
            counts[t as usize] += 1.0;
        }
        let p = s.probabilities_at(segment * 100_000).unwrap();
        let chi2: f64 = counts
            .iter()
            .zip(&p)
            .map(|(&c, &p)| (c - 1e5 * p).powi(2) / (1e5 * p))
            .sum();
        // 3 dof: P(chi2 > 16.27) = 0.001.
        assert!(
            chi2 < 16.27,
            "segment {segment}: chi2 {chi2} counts {counts:?} p {p:?}"
        );
    }
}

#[test]
fn each_frame_once_per_task_epoch_and_few_live_blocks() {
    let (t, starts) = table();
    for (window, block) in [(1u64, None), (2, Some(40)), (3, Some(9)), (100, None)] {
        let s = sampler(
            Mixture::uniform(&[1.0; 4]).unwrap(),
            400_000,
            5,
            Some(local(window, block)),
            None,
        );
        // Blocks stay inside one shard and within block_frames.
        let blocks = block_of(&s);
        for task in 0..4 {
            for (_, frames, _) in s.locality_blocks(task).unwrap() {
                assert!(frames >= 1 && frames <= block.unwrap_or(u64::MAX));
            }
        }
        let shard_of = |g: i64| starts.partition_point(|&s| s <= g as u64) - 1;
        let mut block_shard: HashMap<(usize, usize), usize> = HashMap::new();
        for (&g, &b) in &blocks {
            let shard = *block_shard.entry(b).or_insert(shard_of(g));
            assert_eq!(shard, shard_of(g), "block {b:?} crosses a shard");
        }
        let d = draw(&s, 0, 60_000);
        let mut per_task: Vec<Vec<i64>> = vec![vec![]; 4];
        for (&task, &g) in d.task.iter().zip(&d.index) {
            assert_eq!(blocks[&g].0, task as usize);
            per_task[task as usize].push(g);
        }
        for (task, seq) in per_task.iter().enumerate() {
            let n = t.task_frames()[task] as usize;
            let sizes: HashMap<usize, usize> =
                blocks
                    .iter()
                    .filter(|(_, b)| b.0 == task)
                    .fold(HashMap::new(), |mut m, (_, b)| {
                        *m.entry(b.1).or_insert(0) += 1;
                        m
                    });
            assert!(
                seq.len() >= 2 * n,
                "task {task}: {} draws of {n}",
                seq.len()
            );
            for epoch in seq.chunks_exact(n) {
                let distinct: HashSet<_> = epoch.iter().collect();
                assert_eq!(distinct.len(), n, "task {task} repeats a frame in an epoch");
                // Live blocks: opened and not yet exhausted.
                let mut left: HashMap<usize, usize> = HashMap::new();
                let mut most = 0;
                for g in epoch {
                    let b = blocks[g].1;
                    *left.entry(b).or_insert(sizes[&b]) -= 1;
                    most = most.max(left.len());
                    if left[&b] == 0 {
                        left.remove(&b);
                    }
                }
                assert!(
                    most as u64 <= window,
                    "task {task}: {most} blocks live, window {window}"
                );
            }
        }
    }
}

#[test]
fn pure_function_of_position() {
    let s = sampler(cosine(), 300_000, 9, Some(local(2, Some(33))), None);
    let whole = draw(&s, 0, 300_000);
    let fresh = sampler(cosine(), 300_000, 9, Some(local(2, Some(33))), None);
    // Out of order, odd pieces; the big piece runs in parallel chunks.
    let late = draw(&fresh, 250_000, 50_000);
    let early = draw(&fresh, 0, 1234);
    let middle = draw(&fresh, 1234, 248_766);
    assert_eq!(late.index, whole.index[250_000..]);
    assert_eq!(early.index, whole.index[..1234]);
    assert_eq!(middle.index, whole.index[1234..250_000]);
    // Resuming from installed cursors gives the same rows.
    let resumed = sampler(cosine(), 300_000, 9, Some(local(2, Some(33))), None);
    resumed
        .insert_checkpoint(123_456, s.cursors_at(123_456).unwrap())
        .unwrap();
    assert_eq!(
        draw(&resumed, 123_456, 1000).index,
        whole.index[123_456..124_456]
    );
}

#[test]
fn fingerprints_and_errors() {
    let plain = sampler(cosine(), 1000, 1, None, None);
    let fp = |l| {
        sampler(cosine(), 1000, 1, Some(l), None)
            .fingerprint()
            .to_string()
    };
    let a = fp(local(2, None));
    assert_ne!(a, plain.fingerprint());
    assert_ne!(a, fp(local(3, None)));
    assert_ne!(a, fp(local(2, Some(10))));
    assert_ne!(
        a,
        fp(ShardLocal {
            window: 2,
            block_frames: None,
            shard_starts: vec![0, 100]
        })
    );
    assert_eq!(a, fp(local(2, None)));

    let (t, _) = table();
    let make = |l: ShardLocal, replacement: bool| {
        IndexSampler::with_locality(
            table().0,
            cosine(),
            SamplerConfig {
                total_samples: 1000,
                seed: 0,
                replacement,
                segment_size: None,
            },
            Some(l),
        )
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default()
    };
    assert!(make(local(2, None), true).contains("replacement"));
    assert!(make(local(0, None), false).contains("window = 0"));
    assert!(make(local(1, Some(0)), false).contains("block_frames = 0"));
    let bad = |starts: Vec<u64>| {
        make(
            ShardLocal {
                window: 1,
                block_frames: None,
                shard_starts: starts,
            },
            false,
        )
    };
    assert!(bad(vec![0, 10, 5]).contains("shard_starts[2] = 5"));
    assert!(bad(vec![0, t.num_frames() + 1]).contains("past the table"));
    assert!(
        make(local(1, Some(1)), false).is_empty(),
        "one-frame blocks are fine"
    );
}

/// Pinned values: a change here changes every shard-local user's data order (bump
/// SAMPLER_FORMAT or the locality digest's version when it is meant).
#[test]
fn value_stability() {
    let s = sampler(cosine(), 10_000, 42, Some(local(2, Some(16))), None);
    let d = draw(&s, 0, 8);
    let late = draw(&s, 9_000, 4);
    assert_eq!(d.task, PINNED_TASKS);
    assert_eq!(d.index, PINNED_INDEX);
    assert_eq!(late.index, PINNED_LATE);
}
const PINNED_TASKS: [i64; 8] = [0, 0, 1, 0, 0, 0, 0, 0];
const PINNED_INDEX: [i64; 8] = [491, 4125, 3119, 488, 4128, 4127, 4121, 4130];
const PINNED_LATE: [i64; 4] = [1184, 3713, 1744, 3714];
