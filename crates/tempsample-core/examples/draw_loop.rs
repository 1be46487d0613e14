//! One sampler configuration in a loop, for profilers (perf, cachegrind) and A/B timings of
//! two builds: `cargo run --release -p tempsample-core --example draw_loop -- r|w EPISODES`
//! (r: with replacement, w: without). `N` (env) draws per call, 9 calls from advancing starts;
//! prints the best ns per draw. Episodes of 100 frames over `TASKS` (env, default 10) tasks,
//! cosine 1 -> 5, 1 thread.
//!
//! With `OUTPUT_COST=1` it measures what writing the outputs costs instead: 60 calls that
//! alternate between all `N` rows at once and the same rows in calls of 32768 into the first
//! 32768 rows of each column (which stay in L2), so both see the same machine phases; prints
//! the best of each and the median pairwise ratio.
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
    let mut draw = |start: u64, rows: usize| {
        s.sample_into(
            start,
            SampleOut {
                task_index: &mut a[..rows],
                episode_index: &mut b[..rows],
                frame_index: &mut c[..rows],
                index: &mut d[..rows],
            },
        )
        .unwrap()
    };
    if std::env::var_os("OUTPUT_COST").is_some() {
        const SMALL: usize = 32768;
        let n = n / SMALL * SMALL;
        let mut times = [vec![], vec![]];
        for call in 0..60u64 {
            let g = call * n as u64;
            let t = std::time::Instant::now();
            if call % 2 == 0 {
                draw(g, n);
            } else {
                for piece in 0..(n / SMALL) as u64 {
                    draw(g + piece * SMALL as u64, SMALL);
                }
            }
            if call >= 2 {
                times[call as usize % 2].push(t.elapsed().as_nanos() as f64 / n as f64);
            }
        }
        let best = |v: &[f64]| v.iter().cloned().fold(f64::MAX, f64::min);
        let mut ratios: Vec<f64> = times[0].iter().zip(&times[1]).map(|(a, b)| b / a).collect();
        ratios.sort_by(f64::total_cmp);
        println!(
            "all at once {:.1} ns, in L2-sized calls {:.1} ns; median ratio {:.3}",
            best(&times[0]),
            best(&times[1]),
            ratios[ratios.len() / 2]
        );
        return;
    }
    let mut best = f64::MAX;
    for call in 0..9u64 {
        let t = std::time::Instant::now();
        draw(call * n as u64, n);
        best = best.min(t.elapsed().as_nanos() as f64 / n as f64);
    }
    println!("{best:.1} ns");
}
