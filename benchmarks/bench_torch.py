"""End-to-end DataLoader throughput: ours vs map-style baselines, side by side in one process.

    python benchmarks/bench_torch.py [--frames 200000] [--batches 150] [--state-dim 38]

Workload: state-only features (observation.state [38] float32, or ``--state-dim``; 64 gives
256 B rows; action [4] float32) with windows
(history 2, horizon 16) and *_is_pad masks, batch 256, DataLoader with 0 and 2 workers.
Baselines over the same data held in RAM:
  (a) a map-style Dataset with per-item ``__getitem__`` and ``WeightedRandomSampler`` (tau = 2
      weights per frame; it cannot follow a schedule);
  (b) the same data with a batched ``__getitems__`` fed by ``BatchSampler(WeightedRandomSampler)``.
Ours: ``TemperatureSampledDataset`` with cosine 1 -> 5 (schedule + windows + pads).
Also: in process, the time per batch of the sampler + ``Store.gather`` as two calls against
the dataset's one core call (sample + gather into one buffer), and the time to resume at step
10^6 (state_dict with cursors, load, first batch).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import tempsample_rs as ts
import torch
from tempsample_rs.torch import TemperatureSampledDataset
from torch.utils.data import BatchSampler, DataLoader, Dataset, WeightedRandomSampler

OBS, ACT = 38, 4
HIST, HORIZON, BATCH = [-1, 0], list(range(16)), 256


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown"


def build_store(path: Path, frames: int) -> ts.Store:
    rng = np.random.default_rng(0)
    features = {
        "observation.state": {"dtype": "float32", "shape": [OBS]},
        "action": {"dtype": "float32", "shape": [ACT]},
    }
    plan = [("pick_place_goal", 0.3), ("pick_place_bin", 0.3), ("stack_on_puck", 0.3)]
    plan += [(f"rare_{i}", 0.025) for i in range(4)]
    with ts.StoreWriter(path, features=features) as w:
        for name, share in plan:
            left = int(frames * share)
            while left > 0:
                t = min(left, int(rng.integers(60, 140)))
                w.add_episode(
                    name,
                    {
                        "observation.state": rng.normal(size=(t, OBS)).astype(np.float32),
                        "action": rng.normal(size=(t, ACT)).astype(np.float32),
                    },
                )
                left -= t
    return ts.Store.open(path)


class MapStyle(Dataset):
    """The usual map-style window dataset: per-frame episode bounds, clipped window indices."""

    def __init__(self, store: ts.Store):
        everything = store.gather(np.arange(store.num_frames))
        self.obs = everything["observation.state"]
        self.act = everything["action"]
        ep = everything["episode_index"]
        starts = np.concatenate([[0], np.cumsum(store.episode_lengths)])
        self.first = starts[ep]
        self.last = starts[ep + 1] - 1
        self.task = everything["task_index"]
        self.hist = np.array(HIST)
        self.horizon = np.array(HORIZON)

    def __len__(self):
        return len(self.obs)

    def _window(self, i, offsets):
        raw = i + offsets
        return np.clip(raw, self.first[i], self.last[i]), (raw < self.first[i]) | (
            raw > self.last[i]
        )

    def __getitem__(self, i):
        oi, opad = self._window(i, self.hist)
        ai, apad = self._window(i, self.horizon)
        return {
            "observation.state": torch.from_numpy(self.obs[oi]),
            "action": torch.from_numpy(self.act[ai]),
            "observation.state_is_pad": torch.from_numpy(opad),
            "action_is_pad": torch.from_numpy(apad),
            "task_index": int(self.task[i]),
        }

    def __getitems__(self, ids):
        ids = np.asarray(ids)
        oi, opad = self._window(ids[:, None], self.hist[None, :])
        ai, apad = self._window(ids[:, None], self.horizon[None, :])
        return {
            "observation.state": torch.from_numpy(self.obs[oi]),
            "action": torch.from_numpy(self.act[ai]),
            "observation.state_is_pad": torch.from_numpy(opad),
            "action_is_pad": torch.from_numpy(apad),
            "task_index": torch.from_numpy(self.task[ids]),
        }


class PerItem(MapStyle):
    __getitems__ = None  # force the per-item path


def per_frame_weights(store: ts.Store, tau: float) -> torch.Tensor:
    sizes = ts.task_sizes(store.episode_lengths, store.episode_tasks)
    p = ts.TaskMixture.temperature(sizes, tau).probabilities()
    tasks = np.repeat(store.episode_tasks, store.episode_lengths)
    return torch.from_numpy(p[tasks] / sizes[tasks])


def samples_per_second(loader, batches: int) -> float:
    it = iter(loader)
    next(it)  # worker start-up is not throughput
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        b = next(it)
        n += len(b["task_index"])
    return n / (time.perf_counter() - t0)


def per_batch_us(ds: TemperatureSampledDataset, store: ts.Store, batches: int) -> tuple:
    """Best of 5 rounds, us per batch in process: sampler + Store.gather + from_numpy as two
    core calls, against the dataset's own batches (one core call + from_numpy)."""

    def two_calls(step):
        drawn = ds.sample_indices(step)
        arrays = store.gather(
            drawn["index"], deltas=ds.deltas, episode_index=drawn["episode_index"]
        )
        return {k: torch.from_numpy(v) for k, v in arrays.items()}

    best = {"two": float("inf"), "one": float("inf")}
    for _ in range(5):
        for name, fn in (("two", two_calls), ("one", ds._batch_tensors)):
            t0 = time.perf_counter()
            for step in range(batches):
                fn(step)
            best[name] = min(best[name], (time.perf_counter() - t0) / batches * 1e6)
    return best["two"], best["one"]


def main() -> None:
    global OBS
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--batches", type=int, default=150)
    parser.add_argument("--state-dim", type=int, default=OBS, help="float32 elements per state row")
    args = parser.parse_args()
    OBS = args.state_dim
    print(f"CPU: {cpu_model()}; vector kernels: {ts._core.VECTOR_KERNELS}; state row {OBS * 4} B")
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        store = build_store(Path(tmp) / "store", args.frames)
        weights = per_frame_weights(store, 2.0)
        steps = args.batches + 10
        results = {}
        for workers in [0, 2]:
            item = DataLoader(
                PerItem(store),
                batch_size=BATCH,
                sampler=WeightedRandomSampler(weights, steps * BATCH),
                num_workers=workers,
            )
            batched = DataLoader(
                MapStyle(store),
                batch_sampler=BatchSampler(
                    WeightedRandomSampler(weights, steps * BATCH), BATCH, drop_last=True
                ),
                collate_fn=lambda x: x,
                num_workers=workers,
            )
            ours = DataLoader(
                TemperatureSampledDataset(
                    store,
                    "cosine:1:5",
                    batch_size=BATCH,
                    total_steps=steps,
                    deltas={"observation.state": HIST, "action": HORIZON},
                ),
                batch_size=None,
                num_workers=workers,
            )
            for name, loader in [("a_per_item", item), ("b_getitems", batched), ("ours", ours)]:
                results[(name, workers)] = samples_per_second(loader, args.batches)
                print(f"workers={workers} {name}: {results[(name, workers)]:,.0f} samples/s")
        head = ["workers", "(a) per-item + WRS", "(b) __getitems__ + WRS", "ours"]
        print("\n| " + " | ".join(head + ["ours/(a)", "ours/(b)"]) + " |")
        print("|---|---|---|---|---|---|")
        for workers in [0, 2]:
            a, b, o = (results[(n, workers)] for n in ("a_per_item", "b_getitems", "ours"))
            print(f"| {workers} | {a:,.0f} | {b:,.0f} | {o:,.0f} | {o / a:.1f}x | {o / b:.2f}x |")

        ds = TemperatureSampledDataset(
            store,
            "cosine:1:5",
            batch_size=BATCH,
            total_steps=steps,
            deltas={"observation.state": HIST, "action": HORIZON},
        )
        two, one = per_batch_us(ds, store, args.batches)
        print(
            f"\nper batch in process (best of 5): sampler + Store.gather {two:.1f} us, one core "
            f"call {one:.1f} us ({two / one:.2f}x)"
        )

        # Resume at step 10^6 of a 2*10^6-step run.
        total = 2_000_000
        make = lambda: TemperatureSampledDataset(  # noqa: E731
            store,
            "cosine:1:5",
            batch_size=BATCH,
            total_steps=total,
            deltas={"observation.state": HIST, "action": HORIZON},
        )
        saver = make()
        t0 = time.perf_counter()
        state = saver.state_dict(step=1_000_000)
        t_save = time.perf_counter() - t0
        fresh = make()
        t0 = time.perf_counter()
        fresh.load_state_dict(state)
        next(iter(fresh))
        t_resume = time.perf_counter() - t0
        replay = make()
        no_cursors = dict(state, cursors=None)
        t0 = time.perf_counter()
        replay.load_state_dict(no_cursors)
        next(iter(replay))
        t_replay = time.perf_counter() - t0
        print(
            f"\nresume at step 10^6 (batch {BATCH}): state_dict {t_save:.2f} s (first save replays "
            f"2.56e8 task draws), load + first batch {t_resume * 1e3:.1f} ms with cursors, "
            f"{t_replay:.2f} s recomputing cursors by replay"
        )


if __name__ == "__main__":
    main()
