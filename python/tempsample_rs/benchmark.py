"""Sampler throughput: baselines and ours side by side in one process, as ratios.

    tempsample bench [--min-frames 1e3] [--max-frames 1e9] [--draws 1000000]
    python benchmarks/bench_sampler.py ...   (the same)

Baselines: numpy ``Generator.choice(p=...)`` over per-frame weights, ``torch.multinomial`` and
``WeightedRandomSampler`` over per-frame weights (they refuse more than 2^24 categories), and a
vectorised numpy two-level draw (task by ``choice``, then a uniform frame of that task); raw
PCG64 output as a yardstick of the machine's current speed.
Ours: task-level draws, full (task, episode, frame) draws with and without replacement, on 1
thread and on all threads, into fresh arrays (as the baselines return) and into reused ``out=``
arrays. Memory is the sampler's index size per episode.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import tempsample_rs as ts

NUM_TASKS = 10
OUTPUTS = ("task_index", "episode_index", "frame_index", "index")


def best_of(fn, repeats=3):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def zipf_table(frames: int, episodes: int):
    """`episodes` episodes of equal length split over tasks with Zipf(1.5) frame shares."""
    share = 1.0 / np.arange(1, NUM_TASKS + 1) ** 1.5
    share /= share.sum()
    per_task = np.maximum(1, np.round(share * episodes)).astype(np.int64)
    per_task[0] += episodes - per_task.sum()
    tasks = np.repeat(np.arange(NUM_TASKS), per_task)
    lengths = np.full(episodes, frames // episodes, dtype=np.int64)
    return lengths, tasks


def per_frame_weights(lengths, tasks, probs):
    task_frames = np.bincount(tasks, weights=lengths, minlength=NUM_TASKS)
    w = np.repeat(probs[tasks] / task_frames[tasks], lengths)
    return w / w.sum()


def set_threads(n):
    os.environ["TEMPSAMPLE_NUM_THREADS"] = str(n)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--min-frames", type=float, default=1e3)
    parser.add_argument("--max-frames", type=float, default=1e9)
    parser.add_argument("--draws", type=int, default=1_000_000)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    run(parser.parse_args(argv))


def run(args) -> int:
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is in the dev setup
        torch = None
    draws = args.draws
    threads = os.cpu_count() or 1
    print(f"vector kernels: {'on' if ts.VECTOR_KERNELS else 'off'}", flush=True)
    rows = []
    frames = int(args.min_frames)
    while frames <= args.max_frames:
        episodes = int(min(max(frames // 100, 10), 1_000_000))
        lengths, tasks = zipf_table(frames, episodes)
        mix = ts.TaskMixture.temperature(ts.task_sizes(lengths, tasks), 2.0)
        probs = mix.probabilities()
        row = {"frames": frames, "episodes": episodes}
        rng = np.random.default_rng(0)
        if frames <= 10**7:
            w = per_frame_weights(lengths, tasks, probs)
            n = min(draws, 200_000)
            # Best of 3 like ours: one run of a baseline can land on a noisy moment of the VM
            # and inflate every ratio.
            row["numpy_choice"] = best_of(lambda: rng.choice(frames, size=n, p=w)) / n
            if torch is not None:
                tw = torch.from_numpy(w)
                if frames <= 2**24:
                    row["torch_multinomial"] = (
                        best_of(lambda: torch.multinomial(tw, n, replacement=True)) / n
                    )
                    sampler = torch.utils.data.WeightedRandomSampler(tw, n)
                    row["weighted_random_sampler"] = best_of(lambda: list(sampler)) / n
                else:
                    try:
                        torch.multinomial(tw, 10, replacement=True)
                        row["torch_multinomial"] = float("nan")
                    except RuntimeError:
                        row["torch_multinomial"] = "error (> 2^24)"
                        row["weighted_random_sampler"] = "error (> 2^24)"
            del w
        # Two-level numpy: task by choice(p), then a uniform frame of that task.
        task_frames = np.bincount(tasks, weights=lengths, minlength=NUM_TASKS).astype(np.int64)
        task_first = np.concatenate([[0], np.cumsum(task_frames)[:-1]])

        def two_level():
            t = rng.choice(NUM_TASKS, size=draws, p=probs)
            k = (rng.random(draws) * task_frames[t]).astype(np.int64)
            return task_first[t] + k  # tasks are contiguous in this table

        row["numpy_two_level"] = best_of(two_level) / draws
        # Raw PCG64 output: no sampling at all, a yardstick for how fast the VM runs right now
        # (the targets were set when this took ~3 ns per 64-bit number).
        row["numpy_pcg64_raw"] = best_of(lambda: rng.bit_generator.random_raw(draws)) / draws
        sampler_r = ts.IndexSampler(lengths, tasks, mix, 10**9, seed=1, replacement=True)
        sampler_w = ts.IndexSampler(lengths, tasks, mix, 10**9, seed=1, replacement=False)
        out = {k: np.empty(draws, np.int64) for k in OUTPUTS}
        for n_threads, suffix in [(1, "1t"), (threads, f"{threads}t")]:
            set_threads(n_threads)
            row[f"ours_task_{suffix}"] = best_of(lambda: sampler_r.sample_tasks(0, draws)) / draws
            row[f"ours_full_repl_{suffix}"] = best_of(lambda: sampler_r.sample(0, draws)) / draws
            row[f"ours_full_norepl_{suffix}"] = (
                best_of(lambda: sampler_w.sample(10**6, draws)) / draws
            )
        # Into reused buffers (out=): no allocation or page faults inside the timing, as in a
        # training loop that samples the same batch shape every step.
        set_threads(1)
        row["ours_full_repl_out_1t"] = best_of(lambda: sampler_r.sample(0, draws, out=out)) / draws
        row["ours_full_norepl_out_1t"] = (
            best_of(lambda: sampler_w.sample(10**6, draws, out=out)) / draws
        )
        row["bytes_per_episode"] = sampler_w.memory_bytes / episodes
        rows.append(row)
        report(row)
        frames *= 10
    print_table(rows, threads)
    return 0


def fmt(v):
    if isinstance(v, str):
        return v
    return f"{v * 1e9:.1f}"


def report(row):
    print(
        f"frames={row['frames']:.0e} episodes={row['episodes']}: "
        + ", ".join(
            f"{k}={fmt(v)}" for k, v in row.items() if k not in ("frames", "episodes")
        ).replace("bytes_per_episode=", "bytes/ep(x1e9)="),
        flush=True,
    )


def print_table(rows, threads):
    cols = [
        "numpy_choice",
        "torch_multinomial",
        "weighted_random_sampler",
        "numpy_two_level",
        "numpy_pcg64_raw",
        "ours_task_1t",
        "ours_full_repl_1t",
        "ours_full_norepl_1t",
        "ours_full_repl_out_1t",
        "ours_full_norepl_out_1t",
        f"ours_full_repl_{threads}t",
        f"ours_full_norepl_{threads}t",
    ]
    print("\nns per draw (lower is better)\n")
    print("| frames | episodes | " + " | ".join(cols) + " | index B/episode |")
    print("|" + "---|" * (len(cols) + 3))
    for r in rows:
        cells = [fmt(r[c]) if c in r else "-" for c in cols]
        print(
            f"| {r['frames']:.0e} | {r['episodes']} | "
            + " | ".join(cells)
            + f" | {r['bytes_per_episode']:.1f} |"
        )
    for ours_col in ("ours_full_repl_1t", "ours_full_repl_out_1t", f"ours_full_repl_{threads}t"):
        print(f"\nratios (baseline / {ours_col})\n")
        for r in rows:
            ours = r[ours_col]
            parts = [
                f"{c}: {r[c] / ours:.0f}x"
                for c in ["numpy_choice", "torch_multinomial", "numpy_two_level"]
                if isinstance(r.get(c), float) and not np.isnan(r[c])
            ]
            print(f"- {r['frames']:.0e} frames: " + ", ".join(parts))


if __name__ == "__main__":
    main()
