"""torch integration: workers, ranks, exact and elastic resume, the map-style sampler."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import tempsample_rs as ts  # noqa: E402
from tempsample_rs.torch import (  # noqa: E402
    TemperatureBatchSampler,
    TemperatureSampledDataset,
    TemperatureSampler,
    load_state,
    save_state,
)

DELTAS = {"observation.state": [-1, 0], "action": list(range(4))}
STEPS = 24
BATCH = 12


def make_ds(store, **kw):
    args = dict(mixture="cosine:1:5", batch_size=BATCH, total_steps=STEPS, seed=3, deltas=DELTAS)
    args.update(kw)
    return TemperatureSampledDataset(store, **args)


def stream(ds, num_workers=0, **loader_kw):
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=num_workers, **loader_kw)
    return [(int(b["step"]), b["index"].numpy().copy()) for b in loader]


def indices(batches):
    return np.concatenate([idx for _, idx in batches])


def test_batches_hold_the_right_frames(small_store):
    ds = make_ds(small_store)
    b = next(iter(ds))
    assert b["observation.state"].shape == (BATCH, 2, 3)
    assert b["action"].shape == (BATCH, 4, 2)
    assert b["observation.state_is_pad"].dtype == torch.bool
    idx = b["index"].numpy()
    # The fixture stores each frame's global id in observation.state[:, 0].
    np.testing.assert_array_equal(b["observation.state"][:, 1, 0].numpy(), idx)
    starts = np.concatenate([[0], np.cumsum(small_store.episode_lengths)])
    first = idx == starts[b["episode_index"].numpy()]
    # History frame -1 of an episode's first frame is padding (a copy of frame 0).
    assert b["observation.state_is_pad"][:, 0].numpy().tolist() == first.tolist()
    np.testing.assert_array_equal(
        b["task_index"].numpy(), small_store.episode_tasks[b["episode_index"].numpy()]
    )
    assert len(ds) == STEPS


@pytest.mark.parametrize("num_workers", [1, 2])
def test_worker_count_does_not_change_the_stream(small_store, num_workers):
    ref = stream(make_ds(small_store), 0)
    got = stream(make_ds(small_store), num_workers)
    assert [s for s, _ in got] == list(range(STEPS))
    for (s0, a), (s1, b) in zip(ref, got):
        assert s0 == s1
        np.testing.assert_array_equal(a, b)


def test_worker_batches_equal_in_process_batches(small_store):
    """Workers pack each batch into one storage; the main process wraps the arrays as they are.
    Every tensor must come out the same either way."""

    def batches(num_workers):
        loader = torch.utils.data.DataLoader(
            make_ds(small_store), batch_size=None, num_workers=num_workers
        )
        return {int(b["step"]): b for b in loader}

    ref, got = batches(0), batches(2)
    assert sorted(ref) == sorted(got) == list(range(STEPS))
    for step, b in got.items():
        assert sorted(b) == sorted(ref[step])
        for key, value in b.items():
            assert value.dtype == ref[step][key].dtype and value.shape == ref[step][key].shape
            assert torch.equal(value, ref[step][key]), (step, key)


@pytest.mark.parametrize("world", [2, 3, 4])
def test_union_over_ranks_is_the_single_process_stream(small_store, world):
    single = stream(make_ds(small_store, batch_size=BATCH))
    ranks = [
        stream(make_ds(small_store, batch_size=BATCH // world, rank=r, world_size=world))
        for r in range(world)
    ]
    for step in range(STEPS):
        joined = np.concatenate([ranks[r][step][1] for r in range(world)])
        np.testing.assert_array_equal(joined, single[step][1])


@pytest.mark.parametrize("replacement", [False, True])
def test_exact_resume_and_elastic_resume(small_store, replacement):
    full = stream(make_ds(small_store, replacement=replacement))
    ds = make_ds(small_store, replacement=replacement)
    it = iter(ds)
    for _ in range(7):
        next(it)
    state = json.loads(json.dumps(ds.state_dict()))  # JSON-able, and round-trips
    assert state["step"] == 7
    # Same configuration, 2 workers.
    again = make_ds(small_store, replacement=replacement)
    again.load_state_dict(state)
    assert len(again) == STEPS - 7
    rest = stream(again, 2)
    assert [s for s, _ in rest] == list(range(7, STEPS))
    np.testing.assert_array_equal(indices(rest), indices(full[7:]))
    # Elastic: 3 ranks of batch 4 (same global batch of 12), 1 worker each.
    parts = []
    for r in range(3):
        d = make_ds(small_store, batch_size=4, rank=r, world_size=3, replacement=replacement)
        d.load_state_dict(state)
        parts.append(stream(d, 1))
    for k, step in enumerate(range(7, STEPS)):
        joined = np.concatenate([parts[r][k][1] for r in range(3)])
        np.testing.assert_array_equal(joined, full[step][1])


def test_mismatched_state_raises(small_store, tmp_path):
    state = make_ds(small_store).state_dict(step=4)
    for kw, field in [
        (dict(seed=4), "seed"),
        (dict(mixture="cosine:5:1"), "mixture"),
        (dict(replacement=True), "replacement"),
        (dict(total_steps=STEPS + 1), "total_steps"),
        (dict(batch_size=BATCH // 2), "global_batch_size"),
    ]:
        with pytest.raises(ts.ResumeStateError, match=field):
            make_ds(small_store, **kw).load_state_dict(state)
    from conftest import build_store

    other = build_store(tmp_path / "other", seed=1)
    with pytest.raises(ts.ResumeStateError, match="store"):
        make_ds(other).load_state_dict(state)
    ds = make_ds(small_store)
    with pytest.raises(ts.ResumeStateError, match="version"):
        ds.load_state_dict({**state, "version": 99})
    bad = json.loads(json.dumps(state))
    bad["cursors"][0] += 1
    with pytest.raises(ts.ResumeStateError, match="cursors"):
        ds.load_state_dict(bad)
    with pytest.raises(ts.ResumeStateError, match="step"):
        ds.load_state_dict({**state, "step": STEPS + 5})


def test_stateful_dataloader_round_trip(small_store):
    sdl = pytest.importorskip(
        "torchdata.stateful_dataloader", reason="torchdata StatefulDataLoader not installed"
    )
    full = stream(make_ds(small_store))
    for workers in [0, 2]:
        loader = sdl.StatefulDataLoader(make_ds(small_store), batch_size=None, num_workers=workers)
        it = iter(loader)
        seen = [int(next(it)["step"]) for _ in range(9)]
        state = loader.state_dict()
        del it
        resumed = sdl.StatefulDataLoader(make_ds(small_store), batch_size=None, num_workers=workers)
        resumed.load_state_dict(state)
        rest = [(int(b["step"]), b["index"].numpy()) for b in resumed]
        assert seen == list(range(9))
        assert [s for s, _ in rest] == list(range(9, STEPS)), workers
        np.testing.assert_array_equal(indices(rest), indices(full[9:]))


TRAIN_CHILD = textwrap.dedent(
    """
    import json, os, sys, time
    sys.path.insert(0, {tests!r})
    import torch
    from test_torch import make_ds
    import tempsample_rs as ts
    from tempsample_rs.torch import load_state, save_state

    store, log, ckpt, workers, rank, world, slow = sys.argv[1:8]
    ds = make_ds(ts.Store.open(store), batch_size=12 // int(world), rank=int(rank),
                 world_size=int(world))
    if os.path.exists(ckpt):
        ds.load_state_dict(load_state(ckpt))
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=int(workers))
    with open(log, "a") as f:
        for batch in loader:
            step = int(batch["step"])
            f.write(json.dumps([step, batch["index"].tolist()]) + "\\n")
            f.flush()
            os.fsync(f.fileno())
            if step % 3 == 2:  # checkpoint: the next step to run
                save_state(ckpt, ds.state_dict(step=step + 1))
            time.sleep(float(slow))
    """
)


def run_child(script, store, log, ckpt, workers, rank=0, world=1, slow=0.0, wait=True):
    cmd = [sys.executable, str(script), str(store.path), str(log), str(ckpt)]
    cmd += [str(workers), str(rank), str(world), str(slow)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    if wait:
        out, _ = proc.communicate(timeout=240)
        assert proc.returncode == 0, out.decode()
    return proc


def read_log(path):
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line]
    return {step: np.array(idx) for step, idx in rows}


def test_kill_minus_9_then_resume_matches_uninterrupted(small_store, tmp_path):
    script = tmp_path / "train.py"
    script.write_text(TRAIN_CHILD.format(tests=str(Path(__file__).parent)))
    full = stream(make_ds(small_store))
    log, ckpt = tmp_path / "log.jsonl", tmp_path / "ckpt.json"
    proc = run_child(script, small_store, log, ckpt, workers=2, slow=0.15, wait=False)
    deadline = time.time() + 120
    while time.time() < deadline and (not log.exists() or len(read_log(log)) < 10):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()  # reaps the child and closes its output pipe
    assert proc.returncode == -signal.SIGKILL
    done = load_state(ckpt)["step"]
    assert 3 <= done < STEPS
    before = read_log(log)
    # Resume elastically: 3 ranks x 1 worker (same global batch), from the last checkpoint.
    logs = []
    for r in range(3):
        rank_log, rank_ckpt = tmp_path / f"resume{r}.jsonl", tmp_path / f"ckpt{r}.json"
        rank_ckpt.write_bytes(ckpt.read_bytes())  # each rank resumes from the same checkpoint
        run_child(script, small_store, rank_log, rank_ckpt, workers=1, rank=r, world=3)
        logs.append(read_log(rank_log))
    for step in range(STEPS):
        if step < done:
            np.testing.assert_array_equal(before[step], full[step][1])
        else:
            joined = np.concatenate([logs[r][step] for r in range(3)])
            np.testing.assert_array_equal(joined, full[step][1])


DIST_CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    import torch
    import torch.distributed as dist
    sys.path.insert(0, {tests!r})
    from test_torch import make_ds
    import tempsample_rs as ts

    store, init, rank, world, out = sys.argv[1:6]
    dist.init_process_group("gloo", init_method=init, rank=int(rank), world_size=int(world))
    ds = make_ds(ts.Store.open(store), batch_size=12 // int(world))  # rank/world from dist
    assert (ds.rank, ds.world_size) == (int(rank), int(world))
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=1)
    np.save(out, np.stack([b["index"].numpy() for b in loader]))
    dist.barrier()
    dist.destroy_process_group()
    """
)


@pytest.mark.parametrize("world", [2, 3])
def test_torch_distributed_gloo_ranks_partition_the_stream(small_store, tmp_path, world):
    script = tmp_path / "dist_child.py"
    script.write_text(DIST_CHILD.format(tests=str(Path(__file__).parent)))
    init = f"file://{tmp_path / 'rendezvous'}"
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                str(script),
                str(small_store.path),
                init,
                str(r),
                str(world),
                str(tmp_path / f"rank{r}.npy"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        for r in range(world)
    ]
    for p in procs:
        out, _ = p.communicate(timeout=240)
        assert p.returncode == 0, out.decode()
    per_rank = [np.load(tmp_path / f"rank{r}.npy") for r in range(world)]
    joined = np.concatenate(per_rank, axis=1)
    single = np.stack([idx for _, idx in stream(make_ds(small_store))])
    np.testing.assert_array_equal(joined, single)


class FrameDataset(torch.utils.data.Dataset):
    """A plain map-style dataset over per-frame arrays (what LeRobotDataset looks like)."""

    def __init__(self, n):
        self.values = np.arange(n) * 10
        self.items_calls = 0

    def __len__(self):
        return len(self.values)

    def __getitem__(self, i):
        return int(self.values[i])

    def __getitems__(self, ids):
        self.items_calls += 1
        return [int(v) for v in self.values[ids]]


def shuffled_episodes():
    """Frames of 3 tasks whose episodes are interleaved in the dataset (not contiguous)."""
    rng = np.random.default_rng(0)
    episode = np.repeat(np.arange(12), rng.integers(5, 15, size=12))
    tasks_of_episode = np.array([0] * 8 + [1] * 3 + [2])
    perm = rng.permutation(len(episode))
    episode = episode[perm]
    return episode, tasks_of_episode[episode]


def test_temperature_sampler_with_a_map_style_dataset():
    episode, task = shuffled_episodes()
    sampler = TemperatureSampler(episode, task, "cosine:1:5", num_samples=200, seed=5)
    ds = FrameDataset(len(episode))
    got = list(torch.utils.data.DataLoader(ds, batch_size=16, sampler=sampler))
    flat = torch.cat(got).numpy() // 10
    assert len(flat) == 200
    assert flat.tolist() == list(TemperatureSampler(episode, task, "cosine:1:5", 200, seed=5))
    # Indices are dataset indices: the sampler's task draws match the frames' tasks.
    engine = sampler.sampler.sample(0, 200)
    np.testing.assert_array_equal(task[flat], engine["task_index"])
    # Without replacement, a task epoch visits each of its frames once.
    first = flat[task[flat] == 2][: int((task == 2).sum())]
    assert len(set(first.tolist())) == len(first)


def test_batch_sampler_feeds_getitems_and_resumes():
    episode, task = shuffled_episodes()
    ds = FrameDataset(len(episode))
    bs = TemperatureBatchSampler(episode, task, 5.0, num_samples=64, batch_size=8, seed=1)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=bs, collate_fn=lambda x: x)
    batches = list(loader)
    assert len(batches) == 8 and all(len(b) == 8 for b in batches)
    assert ds.items_calls == 8
    resumed = TemperatureBatchSampler(episode, task, 5.0, num_samples=64, batch_size=8, seed=1)
    resumed.load_state_dict(bs.state_dict(consumed=24))
    rest = list(torch.utils.data.DataLoader(ds, batch_sampler=resumed, collate_fn=lambda x: x))
    assert rest == batches[3:]
    with pytest.raises(ts.ResumeStateError, match="seed"):
        TemperatureBatchSampler(episode, task, 5.0, 64, batch_size=8, seed=2).load_state_dict(
            bs.state_dict()
        )


@pytest.mark.parametrize("world", [2, 4])
def test_sampler_ranks_split_each_global_batch(world):
    episode, task = shuffled_episodes()
    single = list(TemperatureSampler(episode, task, 2.0, num_samples=96, batch_size=8, seed=0))
    per_rank = [
        list(
            TemperatureSampler(
                episode,
                task,
                2.0,
                num_samples=96 // world,
                batch_size=8 // world,
                seed=0,
                rank=r,
                world_size=world,
            )
        )
        for r in range(world)
    ]
    b = 8 // world
    rebuilt = []
    for step in range(12):
        for r in range(world):
            rebuilt += per_rank[r][step * b : (step + 1) * b]
    assert rebuilt == single


def test_sampler_epochs_and_errors():
    episode, task = shuffled_episodes()
    s = TemperatureSampler(episode, task, 1.0, num_samples=50, num_epochs=2)
    e0 = list(s)
    s.set_epoch(1)
    e1 = list(s)
    assert e0 != e1 and len(e1) == 50
    bad_task = task.copy()
    bad_task[np.flatnonzero(episode == 0)[1]] = 2
    with pytest.raises(ts.InvalidArgumentError, match="one task per episode"):
        TemperatureSampler(episode, bad_task, 1.0, num_samples=5)
    with pytest.raises(ts.InvalidArgumentError, match="integers"):
        TemperatureSampler(episode.astype(float), task, 1.0, num_samples=5)
    with pytest.raises(ts.InvalidArgumentError, match="num_samples"):
        TemperatureSampler(episode, task, 1.0, num_samples=0)


def test_state_files_are_written_atomically(tmp_path, small_store):
    state = make_ds(small_store).state_dict(step=2)
    save_state(tmp_path / "s.json", state)
    assert load_state(tmp_path / "s.json") == json.loads(json.dumps(state))
    assert not (tmp_path / "s.json.tmp").exists()


def test_spawned_workers_rebuild_the_same_stream(small_store):
    """With the spawn start method the dataset is pickled (store by path, sampler by recipe)."""
    ref = stream(make_ds(small_store, total_steps=6))
    got = stream(make_ds(small_store, total_steps=6), 2, multiprocessing_context="spawn")
    np.testing.assert_array_equal(indices(got), indices(ref))
