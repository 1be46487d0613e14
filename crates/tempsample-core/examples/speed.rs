//! Quick single-thread timing of the engine's inner loops (no Python):
//! `cargo run --release --example speed`.
use std::time::Instant;
use tempsample_core::episodes::EpisodeTable;
use tempsample_core::mixture::Mixture;
use tempsample_core::rng::{stream, CounterRng};
use tempsample_core::sampler::{IndexSampler, SampleOut, SamplerConfig};
use tempsample_core::schedule::Schedule;

fn main() {
    std::env::set_var("TEMPSAMPLE_NUM_THREADS", "1");
    let n = 4_000_000usize;
    let rng = CounterRng::new(1);
    let t = Instant::now();
    let mut acc = 0u64;
    for g in 0..n as u64 {
        acc ^= rng.value(stream::TASK, g);
    }
    println!(
        "rng value: {:.2} ns ({acc})",
        t.elapsed().as_nanos() as f64 / n as f64
    );
    for episodes in [1_000usize, 1_000_000] {
        let lengths = vec![100i64; episodes];
        let tasks: Vec<i64> = (0..episodes as i64).map(|e| e % 10).collect();
        let table = EpisodeTable::new(&lengths, &tasks, None).unwrap();
        let sizes: Vec<f64> = table.task_frames().iter().map(|&x| x as f64).collect();
        let mix =
            Mixture::temperature(&sizes, Schedule::parse("cosine:1:5").unwrap(), None).unwrap();
        for replacement in [true, false] {
            let s = IndexSampler::new(
                table.clone(),
                mix.clone(),
                SamplerConfig {
                    total_samples: 1 << 40,
                    seed: 0,
                    replacement,
                    segment_size: None,
                },
            )
            .unwrap();
            let mut out = vec![0i64; n];
            s.sample_tasks(0, &mut out).unwrap();
            let t = Instant::now();
            s.sample_tasks(0, &mut out).unwrap();
            let task_ns = t.elapsed().as_nanos() as f64 / n as f64;
            let (mut a, mut b, mut c, mut d) =
                (vec![0i64; n], vec![0i64; n], vec![0i64; n], vec![0i64; n]);
            let mut fill = || {
                s.sample_into(
                    0,
                    SampleOut {
                        task_index: &mut a,
                        episode_index: &mut b,
                        frame_index: &mut c,
                        index: &mut d,
                    },
                )
                .unwrap()
            };
            // Once untimed so the output pages are faulted in: time the draw, not the allocator.
            fill();
            let t = Instant::now();
            fill();
            let full_ns = t.elapsed().as_nanos() as f64 / n as f64;
            println!("episodes {episodes} replacement {replacement}: task {task_ns:.1} ns, full {full_ns:.1} ns");
        }
    }
}
