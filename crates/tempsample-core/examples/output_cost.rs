//! What writing the outputs costs: the same rows drawn into four big columns (30 * 32768 rows,
//! beyond the L2 cache) and, in 30 calls of 32768 rows, into the first 32768 rows of each
//! (which stay in L2), alternating call by call so that both see the same machine phases.
//! `cargo run --release -p tempsample-core --example output_cost -- r|w EPISODES`
//! (r: with replacement, w: without); 10 tasks of 100-frame episodes, 1 thread.
//! Calls of 32768 rows never stream their outputs (lookup::STREAM_ROWS), so on big tables
//! this compares streamed big calls with cached small ones.
use tempsample_core::episodes::EpisodeTable;
use tempsample_core::mixture::Mixture;
use tempsample_core::sampler::{IndexSampler, SampleOut, SamplerConfig};
use tempsample_core::schedule::Schedule;
fn main() {
    std::env::set_var("TEMPSAMPLE_NUM_THREADS", "1");
    let replacement = std::env::args().nth(1).is_none_or(|a| a == "r");
    let episodes: usize = std::env::args().nth(2).unwrap().parse().unwrap();
    let small: usize = 32768;
    let reps = 30;
    let n = small * reps;
    let lengths = vec![100i64; episodes];
    let tasks: Vec<i64> = (0..episodes as i64).map(|e| e % 10).collect();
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
    let mut t = [vec![], vec![]];
    let mut g = 0u64;
    for call in 0..60 {
        let v = call % 2;
        let t0 = std::time::Instant::now();
        if v == 0 {
            s.sample_into(
                g,
                SampleOut {
                    task_index: &mut a,
                    episode_index: &mut b,
                    frame_index: &mut c,
                    index: &mut d,
                },
            )
            .unwrap();
        } else {
            for r in 0..reps {
                s.sample_into(
                    g + (r * small) as u64,
                    SampleOut {
                        task_index: &mut a[..small],
                        episode_index: &mut b[..small],
                        frame_index: &mut c[..small],
                        index: &mut d[..small],
                    },
                )
                .unwrap();
            }
        }
        g += n as u64;
        if call >= 2 {
            t[v].push(t0.elapsed().as_nanos() as f64 / n as f64);
        }
    }
    let mut r: Vec<f64> = t[0].iter().zip(&t[1]).map(|(a, b)| b / a).collect();
    r.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let m0 = t[0].iter().cloned().fold(f64::MAX, f64::min);
    let m1 = t[1].iter().cloned().fold(f64::MAX, f64::min);
    println!(
        "big outputs {m0:.1} -> L2-sized outputs {m1:.1} ns; pairwise median {:.3} [{:.2}..{:.2}]",
        r[r.len() / 2],
        r[0],
        r[r.len() - 1]
    );
}
