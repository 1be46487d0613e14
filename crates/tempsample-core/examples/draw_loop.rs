//! One sampler configuration in a loop, for profilers (perf, cachegrind) and A/B timings of
//! two builds: `cargo run --release -p tempsample-core --example draw_loop -- r|w EPISODES`
//! (r: with replacement, w: without). `N` (env) draws per call, 9 calls from advancing starts;
//! prints the best ns per draw. Episodes of 100 frames over `TASKS` (env, default 10) tasks,
//! cosine 1 -> 5, 1 thread.
use tempsample_core::episodes::EpisodeTable;
use tempsample_core::mixture::Mixture;
use tempsample_core::sampler::{IndexSampler, SampleOut, SamplerConfig};
use tempsample_core::schedule::Schedule;

fn main() {
    std::env::set_var("TEMPSAMPLE_NUM_THREADS", "1");
    let replacement = std::env::args().nth(1).is_none_or(|a| a == "r");
    let episodes: usize = std::env::args()
        .nth(2)
        .map(|a| a.parse().expect("EPISODES is a number"))
        .unwrap_or(1_000_000);
    let n: usize = std::env::var("N")
        .map(|v| v.parse().expect("N is a number"))
        .unwrap_or(4_000_000);
    let lengths = vec![100i64; episodes];
    let num_tasks: i64 = std::env::var("TASKS")
        .map(|v| v.parse().expect("TASKS is a number"))
        .unwrap_or(10);
    let tasks: Vec<i64> = (0..episodes as i64).map(|e| e % num_tasks).collect();
    let table = EpisodeTable::new(&lengths, &tasks, None).unwrap();
    let sizes: Vec<f64> = table.task_frames().iter().map(|&x| x as f64).collect();
    let mix = Mixture::temperature(&sizes, Schedule::parse("cosine:1:5").unwrap(), None).unwrap();
    let config = SamplerConfig {
        total_samples: 1 << 40,
        seed: 0,
        replacement,
        segment_size: None,
    };
    let s = IndexSampler::new(table, mix, config).unwrap();
    let (mut a, mut b, mut c, mut d) = (vec![1i64; n], vec![1; n], vec![1; n], vec![1; n]);
    let mut best = f64::MAX;
    for call in 0..9u64 {
        let t = std::time::Instant::now();
        s.sample_into(
            call * n as u64,
            SampleOut {
                task_index: &mut a,
                episode_index: &mut b,
                frame_index: &mut c,
                index: &mut d,
            },
        )
        .unwrap();
        best = best.min(t.elapsed().as_nanos() as f64 / n as f64);
    }
    println!("{best:.1} ns");
}
