//! Statistical and determinism tests of the index stream.

use tempsample_core::episodes::EpisodeTable;
use tempsample_core::mixture::Mixture;
use tempsample_core::sampler::{IndexSampler, SampleOut, SamplerConfig};
use tempsample_core::schedule::{Schedule, ScheduleKind};

struct Drawn {
    task: Vec<i64>,
    episode: Vec<i64>,
    frame: Vec<i64>,
    index: Vec<i64>,
}

fn draw(s: &IndexSampler, start: u64, count: usize) -> Drawn {
    let mut d = Drawn {
        task: vec![0; count],
        episode: vec![0; count],
        frame: vec![0; count],
        index: vec![0; count],
    };
    s.sample_into(
        start,
        SampleOut {
            task_index: &mut d.task,
            episode_index: &mut d.episode,
            frame_index: &mut d.frame,
            index: &mut d.index,
        },
    )
    .unwrap();
    d
}

/// Three tasks: 3000, 50 and 50 frames in episodes of assorted lengths.
fn table() -> EpisodeTable {
    let mut lengths = vec![];
    let mut tasks = vec![];
    for i in 0..60 {
        lengths.push(40 + (i % 21));
        tasks.push(0);
    }
    let used: i64 = lengths.iter().sum();
    lengths.push(3000 - used);
    tasks.push(0);
    for (len, task) in [(20, 1), (30, 1), (7, 2), (43, 2)] {
        lengths.push(len);
        tasks.push(task);
    }
    EpisodeTable::new(&lengths, &tasks, None).unwrap()
}

fn sampler(mixture: Mixture, total: u64, replacement: bool, seed: u64) -> IndexSampler {
    IndexSampler::new(
        table(),
        mixture,
        SamplerConfig {
            total_samples: total,
            seed,
            replacement,
            segment_size: None,
        },
    )
    .unwrap()
}

fn chi_square(counts: &[f64], probs: &[f64]) -> f64 {
    let n: f64 = counts.iter().sum();
    counts
        .iter()
        .zip(probs)
        .filter(|(_, &p)| p > 0.0)
        .map(|(&c, &p)| (c - n * p).powi(2) / (n * p))
        .sum()
}

#[test]
fn task_frequencies_fit_the_formula() {
    let sizes = [3000.0, 50.0, 50.0];
    for tau in [1.0, 2.0, 5.0, 1e6] {
        let m = Mixture::temperature(&sizes, Schedule::constant(tau).unwrap(), None).unwrap();
        for replacement in [true, false] {
            let s = sampler(m.clone(), 1_000_000, replacement, 7);
            let d = draw(&s, 0, 1_000_000);
            let mut counts = [0f64; 3];
            for &t in &d.task {
                counts[t as usize] += 1.0;
            }
            let raw: Vec<f64> = sizes.iter().map(|n: &f64| n.powf(1.0 / tau)).collect();
            let z: f64 = raw.iter().sum();
            let p: Vec<f64> = raw.iter().map(|r| r / z).collect();
            // 2 dof: P(chi2 > 13.8) = 0.001.
            let chi2 = chi_square(&counts, &p);
            assert!(
                chi2 < 13.8,
                "tau {tau}: chi2 {chi2}, counts {counts:?}, p {p:?}"
            );
        }
    }
}

#[test]
fn frequencies_inside_schedule_segments_follow_the_segment() {
    let sizes = [3000.0, 50.0, 50.0];
    let sched = Schedule::new(ScheduleKind::Cosine, 1.0, 5.0).unwrap();
    let m = Mixture::temperature(&sizes, sched, None).unwrap();
    // 10 segments of 200k samples each.
    let s = IndexSampler::new(
        table(),
        m.clone(),
        SamplerConfig {
            total_samples: 2_000_000,
            seed: 1,
            replacement: true,
            segment_size: Some(200_000),
        },
    )
    .unwrap();
    for segment in [0u64, 4, 9] {
        let d = draw(&s, segment * 200_000, 200_000);
        let mut counts = [0f64; 3];
        for &t in &d.task {
            counts[t as usize] += 1.0;
        }
        let p = m.probabilities(s.segment_progress(segment)).unwrap();
        let chi2 = chi_square(&counts, &p);
        assert!(chi2 < 13.8, "segment {segment}: chi2 {chi2}");
        assert_eq!(s.probabilities_at(segment * 200_000 + 5).unwrap().len(), 3);
    }
    // Early segments favour task 0 more than late ones.
    assert!(s.probabilities_at(0).unwrap()[0] > s.probabilities_at(1_999_999).unwrap()[0]);
}

#[test]
fn uniform_within_a_task_with_replacement() {
    let m = Mixture::weights(&[1.0, 0.0, 0.0]).unwrap();
    let s = sampler(m, 1, true, 3);
    let d = draw(&s, 0, 600_000);
    let mut counts = vec![0f64; 3000];
    for &i in &d.index {
        counts[i as usize] += 1.0;
    }
    let p = vec![1.0 / 3000.0; 3000];
    // 2999 dof: mean 2999, sd ~77.5; 4 sd margin.
    let chi2 = chi_square(&counts, &p);
    assert!(chi2 < 2999.0 + 4.0 * 77.5, "chi2 {chi2}");
}

#[test]
fn without_replacement_covers_each_task_once_per_epoch() {
    let m = Mixture::uniform(&[3000.0, 50.0, 50.0]).unwrap();
    let s = sampler(m, 100_000, false, 5);
    let d = draw(&s, 0, 30_000);
    let lengths = s.table().episode_lengths();
    let mut starts = vec![0i64];
    for l in &lengths {
        starts.push(starts.last().unwrap() + l);
    }
    let episode_tasks = s.table().episode_tasks();
    let mut per_task: Vec<Vec<i64>> = vec![vec![]; 3];
    for i in 0..d.task.len() {
        let (t, e, f, idx) = (d.task[i], d.episode[i], d.frame[i], d.index[i]);
        assert_eq!(starts[e as usize] + f, idx);
        assert_eq!(episode_tasks[e as usize], t);
        per_task[t as usize].push(idx);
    }
    for (t, seq) in per_task.iter().enumerate() {
        let n = s.table().task_frames()[t] as usize;
        let full = seq.len() / n;
        assert!(full >= 1, "task {t} drew {} of {n}", seq.len());
        let mut epochs = vec![];
        for e in 0..full {
            let mut chunk = seq[e * n..(e + 1) * n].to_vec();
            epochs.push(chunk.clone());
            chunk.sort();
            chunk.dedup();
            assert_eq!(chunk.len(), n, "task {t} epoch {e} repeats a frame");
        }
        if full >= 2 {
            assert_ne!(epochs[0], epochs[1], "task {t}: epochs reuse one order");
        }
    }
}

#[test]
fn results_do_not_depend_on_call_order_or_split() {
    let sizes = [3000.0, 50.0, 50.0];
    let sched = Schedule::new(ScheduleKind::Cosine, 1.0, 5.0).unwrap();
    for replacement in [false, true] {
        let m = Mixture::temperature(&sizes, sched, None).unwrap();
        let whole = draw(&sampler(m.clone(), 300_000, replacement, 9), 0, 300_000);
        // Fresh sampler, asked out of order and in odd pieces (the large piece runs parallel).
        let s = sampler(m, 300_000, replacement, 9);
        let late = draw(&s, 250_000, 50_000);
        let early = draw(&s, 0, 1234);
        let middle = draw(&s, 1234, 248_766);
        assert_eq!(late.index, whole.index[250_000..].to_vec());
        assert_eq!(early.index, whole.index[..1234].to_vec());
        assert_eq!(middle.index, whole.index[1234..250_000].to_vec());
        assert_eq!(middle.task, whole.task[1234..250_000].to_vec());
    }
}

#[test]
fn checkpoints_are_validated_and_used() {
    let m = Mixture::proportional(&[3000.0, 50.0, 50.0]).unwrap();
    let s = sampler(m.clone(), 10_000, false, 2);
    let cursors = s.cursors_at(5000).unwrap();
    assert_eq!(cursors.iter().sum::<u64>(), 5000);
    let fresh = sampler(m, 10_000, false, 2);
    fresh.insert_checkpoint(5000, cursors.clone()).unwrap();
    assert_eq!(draw(&fresh, 5000, 100).index, draw(&s, 5000, 100).index);
    let mut bad = cursors.clone();
    bad[0] += 1;
    assert!(fresh.insert_checkpoint(5000, bad).is_err());
    assert!(fresh.insert_checkpoint(5000, vec![5000]).is_err());
}

/// Pinned outputs: a refactor that changes any experiment's data order fails here. Changed once,
/// on purpose, with the sampler format /2 (the mixed-radix permutation).
#[test]
fn value_stability() {
    let sizes = [3000.0, 50.0, 50.0];
    let sched = Schedule::new(ScheduleKind::Cosine, 1.0, 5.0).unwrap();
    let m = Mixture::temperature(&sizes, sched, None).unwrap();
    let without = draw(&sampler(m.clone(), 1000, false, 0), 0, 8).index;
    let with = draw(&sampler(m, 1000, true, 0), 0, 8).index;
    assert_eq!(
        without,
        vec![1831, 203, 2595, 3005, 1749, 2944, 2188, 55],
        "without"
    );
    assert_eq!(
        with,
        vec![2808, 1736, 39, 3030, 1356, 16, 1322, 1129],
        "with"
    );
}

#[test]
fn seeds_differ_and_config_errors() {
    let m = Mixture::proportional(&[3000.0, 50.0, 50.0]).unwrap();
    assert_ne!(
        draw(&sampler(m.clone(), 100, true, 1), 0, 50).index,
        draw(&sampler(m.clone(), 100, true, 2), 0, 50).index
    );
    assert_ne!(
        sampler(m.clone(), 100, true, 1).fingerprint(),
        sampler(m.clone(), 100, true, 2).fingerprint()
    );
    let cfg = SamplerConfig {
        total_samples: 0,
        seed: 0,
        replacement: true,
        segment_size: None,
    };
    assert!(IndexSampler::new(table(), m.clone(), cfg).is_err());
    let two = Mixture::proportional(&[1.0, 1.0]).unwrap();
    let cfg = SamplerConfig {
        total_samples: 10,
        seed: 0,
        replacement: true,
        segment_size: None,
    };
    assert!(IndexSampler::new(table(), two, cfg.clone()).is_err());
    // A task with weight but no frames cannot be sampled.
    let empty_task = EpisodeTable::new(&[5], &[0], Some(2)).unwrap();
    let m2 = Mixture::weights(&[1.0, 1.0]).unwrap();
    assert!(IndexSampler::new(empty_task, m2, cfg).is_err());
}

/// Fresh (uninitialised, then completely written) columns equal the ones filled in place, for
/// both modes, sizes below and above the parallel threshold, and an empty call.
#[test]
fn fresh_columns_match_sample_into() {
    let m = Mixture::proportional(&[3000.0, 50.0, 50.0]).unwrap();
    for replacement in [true, false] {
        let s = sampler(m.clone(), 1 << 30, replacement, 5);
        for (start, count) in [(0u64, 0usize), (7, 1), (100, 1000), (12_345, 300_000)] {
            let [task, episode, frame, index] = s.sample_vecs(start, count).unwrap();
            let d = draw(&s, start, count);
            assert_eq!(task, d.task, "{replacement} {count}");
            assert_eq!(episode, d.episode);
            assert_eq!(frame, d.frame);
            assert_eq!(index, d.index);
        }
        assert!(s.sample_vecs(u64::MAX, 2).is_err());
    }
}

/// A task without frames is never drawn, so a checkpoint claiming draws of it is refused, and
/// its cursor stays 0 through calls that cross chunk boundaries.
#[test]
fn frameless_task_cursors() {
    let table = EpisodeTable::new(&[10, 20, 5], &[0, 1, 0], Some(3)).unwrap();
    let m = Mixture::weights(&[1.0, 1.0, 0.0]).unwrap();
    let config = SamplerConfig {
        total_samples: 1 << 30,
        seed: 1,
        replacement: false,
        segment_size: None,
    };
    let s = IndexSampler::new(table, m, config).unwrap();
    let err = s.insert_checkpoint(10, vec![5, 4, 1]).unwrap_err();
    assert!(err.to_string().contains("cursors[2] = 1"), "{err}");
    s.sample_vecs(0, 200_000).unwrap();
    let cursors = s.cursors_at(200_000).unwrap();
    assert_eq!(cursors[2], 0);
    assert_eq!(cursors.iter().sum::<u64>(), 200_000);
}

/// The vector kernels (where the CPU has them) give exactly the scalar stream: one task and
/// hundreds, weights with zeros, tasks of more than 2^40 frames (the high words of the 64x64
/// products), schedule segments that end inside blocks, calls that start and end mid-block, and
/// calls long enough to run on several threads.
///
/// Ignored by default because the test harness cannot skip at run time: on a CPU without AVX-512
/// it would compare the scalar path with itself and pass. `make test-rust` runs it with
/// `--ignored` where /proc/cpuinfo lists avx512f and avx512dq, and prints that it was skipped,
/// with the reason, everywhere else.
#[test]
#[ignore = "needs AVX-512 F/DQ: `make test-rust` runs it where the CPU has them"]
fn vector_kernels_match_scalar() {
    assert!(
        tempsample_core::simd::available(),
        "no AVX-512 F/DQ here (or TEMPSAMPLE_SIMD=0): nothing to compare with the scalar path"
    );
    let sched = Schedule::new(ScheduleKind::Cosine, 1.0, 5.0).unwrap();
    let many_lengths: Vec<i64> = (0..3000).map(|e| 1 + (e * 7919) % 997).collect();
    let many_tasks: Vec<i64> = (0..3000).map(|e| (e * 31) % 300).collect();
    let many_weights: Vec<f64> = (0..300).map(|t| ((t % 7) as f64).powi(2)).collect();
    // 255 * (2^32 - 4) frames: just below the table's 2^40 limit.
    let mut huge_lengths = vec![u32::MAX as i64 - 3; 255];
    huge_lengths.extend([5, 9, 1]);
    let mut huge_tasks = vec![0i64; 255];
    huge_tasks.extend([1, 1, 2]);
    let short_lengths: Vec<i64> = (0..64).map(|e| 1 + (e * 13) % 29).collect();
    let short_tasks: Vec<i64> = (0..64).map(|e| e % 16).collect();
    let cases: Vec<(&str, EpisodeTable, Mixture, Option<u64>)> = vec![
        (
            "three tasks, segments of 50",
            table(),
            Mixture::temperature(&[3000.0, 50.0, 50.0], sched, None).unwrap(),
            Some(50),
        ),
        (
            "one task",
            EpisodeTable::new(&[100; 40], &[0; 40], None).unwrap(),
            Mixture::proportional(&[4000.0]).unwrap(),
            None,
        ),
        (
            "300 tasks, zero weights",
            EpisodeTable::new(&many_lengths, &many_tasks, None).unwrap(),
            Mixture::weights(&many_weights).unwrap(),
            Some(1000),
        ),
        (
            // The cursor kernel's last nibble (task 15) and epochs ending inside blocks.
            "16 short tasks",
            EpisodeTable::new(&short_lengths, &short_tasks, None).unwrap(),
            Mixture::uniform(&[1.0; 16]).unwrap(),
            None,
        ),
        (
            "2^40-frame task",
            EpisodeTable::new(&huge_lengths, &huge_tasks, None).unwrap(),
            Mixture::weights(&[5.0, 1.0, 1.0]).unwrap(),
            None,
        ),
    ];
    for (name, table, mixture, segment_size) in cases {
        for replacement in [true, false] {
            let config = SamplerConfig {
                total_samples: 1 << 20,
                seed: 11,
                replacement,
                segment_size,
            };
            let fast = IndexSampler::new(table.clone(), mixture.clone(), config.clone()).unwrap();
            let mut plain = IndexSampler::new(table.clone(), mixture.clone(), config).unwrap();
            plain.set_simd(false);
            for (start, count) in [(0u64, 32usize), (5, 1000), (777, 150_001)] {
                let a = fast.sample_vecs(start, count).unwrap();
                let b = plain.sample_vecs(start, count).unwrap();
                assert!(a == b, "{name}, replacement={replacement}, {start}+{count}");
                let mut tasks = vec![0i64; count];
                fast.sample_tasks(start, &mut tasks).unwrap();
                assert_eq!(tasks, a[0], "{name}: sample_tasks");
            }
        }
    }
}

/// Episode ids above 2^24 (an entry keeps their high bits in its second word) come out whole
/// on both paths: 2^24 + 1000 one-frame episodes, all draws from the last 1000.
#[test]
fn episode_ids_above_2_pow_24() {
    let n = (1usize << 24) + 1000;
    let tasks: Vec<i64> = (0..n).map(|e| (e >= 1 << 24) as i64).collect();
    let table = EpisodeTable::new(&vec![1; n], &tasks, None).unwrap();
    let mixture = Mixture::weights(&[0.0, 1.0]).unwrap();
    for replacement in [true, false] {
        let config = SamplerConfig {
            total_samples: 1 << 20,
            seed: 3,
            replacement,
            segment_size: None,
        };
        let fast = IndexSampler::new(table.clone(), mixture.clone(), config.clone()).unwrap();
        let mut plain = IndexSampler::new(table.clone(), mixture.clone(), config).unwrap();
        plain.set_simd(false);
        let [task, episode, frame, index] = fast.sample_vecs(100, 5000).unwrap();
        assert!(task.iter().all(|&t| t == 1));
        assert!(frame.iter().all(|&f| f == 0));
        assert!(episode.iter().all(|&e| e >= 1 << 24 && (e as usize) < n));
        assert_eq!(
            episode, index,
            "one-frame episodes: the frame id is the episode id"
        );
        assert!(plain.sample_vecs(100, 5000).unwrap() == [task, episode, frame, index]);
    }
}

/// One big call (split over threads, its output lines prefetched ahead) gives the same rows as
/// many small calls, with and without replacement.
#[test]
fn big_calls_match_small_calls() {
    let lengths: Vec<i64> = (0..200_000).map(|e| 20 + (e * 7) % 61).collect();
    let tasks: Vec<i64> = (0..200_000).map(|e| (e * 13) % 7).collect();
    let table = EpisodeTable::new(&lengths, &tasks, None).unwrap();
    let sizes: Vec<f64> = table.task_frames().iter().map(|&x| x as f64).collect();
    let mixture = Mixture::proportional(&sizes).unwrap();
    for replacement in [true, false] {
        let config = SamplerConfig {
            total_samples: 1 << 30,
            seed: 5,
            replacement,
            segment_size: None,
        };
        let s = IndexSampler::new(table.clone(), mixture.clone(), config).unwrap();
        let (start, count, piece) = (3u64, 200_003usize, 10_000usize);
        let big = s.sample_vecs(start, count).unwrap();
        let mut small: [Vec<i64>; 4] = Default::default();
        for offset in (0..count).step_by(piece) {
            let n = piece.min(count - offset);
            let part = s.sample_vecs(start + offset as u64, n).unwrap();
            for (column, values) in small.iter_mut().zip(part) {
                column.extend(values);
            }
        }
        assert!(big == small, "replacement={replacement}");
    }
}
