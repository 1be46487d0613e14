"""Shard-local sampling (ShardLocal): exact task shares, each frame once per task epoch, at most
`window` blocks live per task, and the torch dataset's ranks / workers / resume contract."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
import tempsample_rs as ts

FEATURES = {"observation.state": {"dtype": "float32", "shape": [3]}}
STEPS = 30
BATCH = 12


def write_store(path: Path, episodes: int = 60, shard_bytes: int = 1024) -> ts.Store:
    """Interleaved tasks of Zipf-like sizes over many small shards; each frame's value is its
    global frame id."""
    rng = np.random.default_rng(1)
    frame = 0
    with ts.StoreWriter(path, features=FEATURES, shard_bytes=shard_bytes) as w:
        for e in range(episodes):
            task = ["big", "big", "big", "mid", "mid", "small"][e % 6]
            t = int(rng.integers(5, 25))
            ids = np.arange(frame, frame + t, dtype=np.float32)
            w.add_episode(task, {"observation.state": np.stack([ids, ids, ids], axis=1)})
            frame += t
    return ts.Store.open(path)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> ts.Store:
    return write_store(tmp_path_factory.mktemp("locality") / "store")


def sampler(store: ts.Store, window=2, block_frames=None, total=10**6, **kw) -> ts.IndexSampler:
    sizes = np.bincount(store.episode_tasks, weights=store.episode_lengths)
    mixture = ts.TaskMixture.temperature(sizes, ts.Schedule.cosine(1, 5))
    loc = None
    if window is not None:
        loc = ts.ShardLocal(window, block_frames, shard_starts=store.shard_frame_starts)
    return ts.IndexSampler(
        store.episode_lengths, store.episode_tasks, mixture, total, seed=4, locality=loc, **kw
    )


def test_store_shard_frame_starts(store):
    starts = store.shard_frame_starts
    assert len(starts) == len(store.manifest["shards"]) > 5
    assert starts[0] == 0 and np.all(np.diff(starts) > 0)
    # Every episode lies inside the shard the starts give it.
    shard = np.searchsorted(starts, store.episode_starts, side="right") - 1
    np.testing.assert_array_equal(shard, store.episode_shards)
    assert store.shard_bytes == [s["num_bytes"] for s in store.manifest["shards"]]
    assert store.cache_bytes is None


def test_task_shares_per_segment_match_at_a_million_draws(store):
    s = sampler(store)
    plain = sampler(store, window=None)
    drawn = s.sample(0, 10**6)
    # The task draws are the plain sampler's, draw for draw.
    np.testing.assert_array_equal(drawn["task_index"], plain.sample_tasks(0, 10**6))
    assert not np.array_equal(drawn["index"], plain.sample(0, 10**6)["index"])
    # Chi-square of the realised shares in 10 groups of schedule segments (3 tasks: 2 dof;
    # P(chi2 > 13.8) = 0.001), against the probabilities of each sample's own segment.
    seg = s.segment_size
    tasks = drawn["task_index"]
    for group in range(10):
        lo, hi = group * 10**5, (group + 1) * 10**5
        expected = np.zeros(3)
        for start in range(lo, hi, seg):
            expected += s.probabilities_at(start) * (min(hi, start + seg) - start)
        counts = np.bincount(tasks[lo:hi], minlength=3)
        chi2 = float(((counts - expected) ** 2 / expected).sum())
        assert chi2 < 13.8, (group, chi2, counts, expected)


@pytest.mark.parametrize("window,block_frames", [(1, None), (2, 16), (3, 5)])
def test_each_frame_once_per_task_epoch_and_at_most_window_blocks_live(store, window, block_frames):
    s = sampler(store, window, block_frames, total=20_000)
    drawn = s.sample(0, 20_000)
    starts = store.shard_frame_starts
    task_frames = s.task_frames
    for task in range(3):
        ids = drawn["index"][drawn["task_index"] == task]
        n = int(task_frames[task])
        # Blocks: the task's frames in one shard, cut into pieces of <= block_frames in task
        # order (what ShardLocal documents), recomputed here from the store alone.
        frames = np.concatenate(
            [
                np.arange(a, a + n_)
                for a, n_, t in zip(
                    store.episode_starts, store.episode_lengths, store.episode_tasks
                )
                if t == task
            ]
        )
        shard = np.searchsorted(starts, frames, side="right") - 1
        block = np.zeros(len(frames), dtype=np.int64)
        b, run = 0, 0
        for i in range(1, len(frames)):
            run += 1
            if shard[i] != shard[i - 1] or (block_frames and run == block_frames):
                b, run = b + 1, 0
            block[i] = b
        block_of = dict(zip(frames.tolist(), block.tolist()))
        size = np.bincount(block)
        assert len(ids) >= 2 * n, (task, len(ids), n)
        for e in range(len(ids) // n):
            epoch = ids[e * n : (e + 1) * n]
            assert len(set(epoch.tolist())) == n, f"task {task} epoch {e} repeats a frame"
            left, most = {}, 0
            for g in epoch.tolist():
                bl = block_of[g]
                left[bl] = left.get(bl, size[bl]) - 1
                most = max(most, len(left))
                if left[bl] == 0:
                    del left[bl]
            assert most <= window, (task, e, most)


def test_settings_fingerprint_pickle_and_errors(store):
    a = sampler(store, 2)
    assert a.fingerprint != sampler(store, None).fingerprint
    assert a.fingerprint != sampler(store, 3).fingerprint
    assert a.fingerprint != sampler(store, 2, 7).fingerprint
    assert a.fingerprint == sampler(store, 2).fingerprint
    b = pickle.loads(pickle.dumps(a))
    assert b.fingerprint == a.fingerprint and b.locality == a.locality
    np.testing.assert_array_equal(b.sample(500, 300)["index"], a.sample(500, 300)["index"])
    loc = ts.ShardLocal(4, block_frames=9)
    assert (loc.window, loc.block_frames, loc.shard_starts) == (4, 9, None)
    assert loc.with_shard_starts([0, 10]).shard_starts.tolist() == [0, 10]
    with pytest.raises(ts.InvalidArgumentError, match="without replacement"):
        sampler(store, 2, replacement=True)
    with pytest.raises(ts.InvalidArgumentError, match="window = 0"):
        ts.ShardLocal(0)
    with pytest.raises(ts.InvalidArgumentError, match="block_frames = 0"):
        ts.ShardLocal(1, block_frames=0)
    with pytest.raises(ts.InvalidArgumentError, match=r"shard_starts\[2\] = 3"):
        ts.IndexSampler(
            store.episode_lengths,
            store.episode_tasks,
            ts.TaskMixture.uniform([1, 1, 1]),
            100,
            locality=ts.ShardLocal(1, shard_starts=[0, 5, 3]),
        )


def test_working_set_bytes(store):
    s = sampler(store, 1)
    sizes = store.shard_bytes
    per_task = s.task_working_set_bytes(store)
    # Window 1 plus the next: at most two shards per task, each at most the largest shard.
    assert np.all(per_task <= 2 * max(sizes)) and np.all(per_task >= min(sizes))
    assert s.working_set_bytes(store) == min(int(per_task.sum()), sum(sizes))
    assert s.working_set_bytes(store, windows=1) <= s.working_set_bytes(store)
    assert sampler(store, 10**6).working_set_bytes(store) == sum(sizes)
    assert sampler(store, None).working_set_bytes(store) == sum(sizes)
    with pytest.raises(ts.InvalidArgumentError, match="shard_bytes has 2 entries"):
        s.working_set_bytes([1, 2])


# -- torch dataset ----------------------------------------------------------------------------

torch_needed = pytest.mark.skipif(
    __import__("importlib").util.find_spec("torch") is None, reason="needs torch"
)


def make_ds(store, **kw):
    from tempsample_rs.torch import TemperatureSampledDataset

    args = dict(
        mixture="cosine:1:5",
        batch_size=BATCH,
        total_steps=STEPS,
        seed=3,
        locality=ts.ShardLocal(2, block_frames=8),
    )
    args.update(kw)
    return TemperatureSampledDataset(store, **args)


def stream(ds, num_workers=0):
    import torch

    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=num_workers)
    return {int(b["step"]): b["index"].numpy().copy() for b in loader}


@torch_needed
def test_dataset_fills_shard_starts_and_matches_the_sampler(store):
    ds = make_ds(store)
    assert ds.sampler.locality.shard_starts.tolist() == store.shard_frame_starts.tolist()
    got = stream(ds)
    ref = sampler(store, 2, 8, total=STEPS * BATCH)
    assert ds.fingerprint != make_ds(store, locality=None).fingerprint
    # Same order as an IndexSampler with the same settings and segments.
    direct = ts.IndexSampler(
        store.episode_lengths,
        store.episode_tasks,
        ds.mixture,
        STEPS * BATCH,
        seed=3,
        segment_size=ds.sampler.segment_size,
        num_tasks=store.num_tasks,
        locality=ref.locality,
    )
    np.testing.assert_array_equal(
        np.concatenate([got[s] for s in range(STEPS)]), direct.sample(0, STEPS * BATCH)["index"]
    )
    batch = next(iter(ds))
    # Values encode the global frame id: the gather read the frames the sampler chose.
    np.testing.assert_array_equal(batch["observation.state"][:, 0].numpy(), batch["index"])


@torch_needed
def test_union_over_ranks_and_workers_is_the_single_process_stream(store):
    single = stream(make_ds(store))
    assert sorted(single) == list(range(STEPS))
    for world, workers in [(2, 0), (3, 2)]:
        ranks = [
            stream(make_ds(store, batch_size=BATCH // world, rank=r, world_size=world), workers)
            for r in range(world)
        ]
        for step in range(STEPS):
            joined = np.concatenate([ranks[r][step] for r in range(world)])
            np.testing.assert_array_equal(joined, single[step])


@torch_needed
def test_state_from_another_locality_setting_is_refused_naming_it(store):
    ds = make_ds(store)
    state = ds.state_dict(step=5)
    for other in [None, ts.ShardLocal(3, block_frames=8), ts.ShardLocal(2)]:
        with pytest.raises(ts.ResumeStateError, match="locality"):
            make_ds(store, locality=other).load_state_dict(state)
    with pytest.raises(ts.ResumeStateError, match="locality: saved None"):
        make_ds(store).load_state_dict(make_ds(store, locality=None).state_dict(step=5))


CHILD = textwrap.dedent(
    """
    import json, os, signal, sys
    sys.path.insert(0, {tests!r})
    import torch
    import tempsample_rs as ts
    from test_locality import make_ds
    from tempsample_rs.torch import load_state, save_state

    store, log, ckpt, kill_at = sys.argv[1:5]
    ds = make_ds(ts.Store.open(store))
    if os.path.exists(ckpt):
        ds.load_state_dict(load_state(ckpt))
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=1)
    with open(log, "a") as f:
        for batch in loader:
            step = int(batch["step"])
            f.write(json.dumps([step, batch["index"].tolist()]) + "\\n")
            f.flush()
            save_state(ckpt, ds.state_dict(step=step + 1))
            if step == int(kill_at):
                os.kill(os.getpid(), signal.SIGKILL)
    """
)


@torch_needed
def test_resume_after_kill_equals_the_uninterrupted_stream(store, tmp_path):
    full = stream(make_ds(store))
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(tests=str(Path(__file__).parent)))
    log, ckpt = tmp_path / "log.jsonl", tmp_path / "ckpt.json"

    def run(kill_at):
        cmd = [sys.executable, str(script), str(store.path), str(log), str(ckpt), str(kill_at)]
        return subprocess.run(cmd, capture_output=True, timeout=240, env=dict(os.environ))

    killed = run(11)
    assert killed.returncode == -signal.SIGKILL, killed.stderr.decode()
    assert json.loads(ckpt.read_text())["step"] == 12
    finished = run(-1)
    assert finished.returncode == 0, finished.stderr.decode()
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r[0] for r in rows] == list(range(STEPS))
    for step, idx in rows:
        np.testing.assert_array_equal(idx, full[step])


@torch_needed
def test_dataset_warns_when_the_cache_is_below_the_working_set(store, tmp_path):
    url = store.path.as_uri()
    need = sampler(store, 2, 8).working_set_bytes(store)
    small = ts.Store.open(url, cache_dir=tmp_path / "c1", cache_bytes=max(1, need // 4))
    with pytest.warns(UserWarning, match="working_set_bytes"):
        make_ds(small)
    big = ts.Store.open(url, cache_dir=tmp_path / "c2", cache_bytes=need)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_ds(big)


def test_plan_prints_the_working_set(store, capsys):
    from tempsample_rs.cli import main

    assert main(["plan", "--store", str(store.path), "--steps", "100", "--locality", "1"]) == 0
    out = capsys.readouterr().out
    need = sampler(store, 1).working_set_bytes(store)
    assert f"working set (sampler.working_set_bytes): {need} bytes" in out
    for name in store.task_names:
        assert name in out
    assert main(["plan", "--sizes", "10,20", "--locality", "1"]) != 0
    assert "--locality needs --store" in capsys.readouterr().err


# -- reshard ----------------------------------------------------------------------------------


def test_reshard_groups_tasks_and_keeps_episodes_values_and_stats(store, tmp_path, capsys):
    from tempsample_rs.cli import main
    from tempsample_rs.reshard import old_episode_index

    out = tmp_path / "grouped"
    assert main(["reshard", str(store.path), "--out", str(out), "--shard-mib", "0.001"]) == 0
    assert "shards per task" in capsys.readouterr().out
    new = ts.Store.open(out)
    old_ids = old_episode_index(new)
    assert old_episode_index(store) is None
    assert sorted(old_ids.tolist()) == list(range(store.num_episodes))
    assert new.task_names == store.task_names and new.features == store.features
    assert np.all(np.diff(new.episode_tasks) >= 0), "tasks are contiguous"
    np.testing.assert_array_equal(new.episode_tasks, store.episode_tasks[old_ids])
    np.testing.assert_array_equal(new.episode_lengths, store.episode_lengths[old_ids])
    for e in range(new.num_episodes):
        o = old_ids[e]
        a = new.gather(
            np.arange(new.episode_starts[e], new.episode_starts[e] + new.episode_lengths[e])
        )
        b = store.gather(
            np.arange(store.episode_starts[o], store.episode_starts[o] + store.episode_lengths[o])
        )
        np.testing.assert_array_equal(a["observation.state"], b["observation.state"])
    # A shard holds one task's frames, except where one task ends and the next begins.
    for s in range(len(new.shard_bytes)):
        assert len(np.unique(new.episode_tasks[new.episode_shards == s])) <= 2
    for t in range(new.num_tasks):
        shards = np.unique(new.episode_shards[new.episode_tasks == t])
        assert np.all(np.diff(shards) == 1), "a task's shards are consecutive"
    old_stats, new_stats = store.stats, new.stats
    for name, value in old_stats["features"]["observation.state"].items():
        np.testing.assert_allclose(
            new_stats["features"]["observation.state"][name], value, rtol=1e-12
        )
    # A ShardLocal order over the new layout needs a smaller working set for window 1.
    before = sampler(store, 1).working_set_bytes(store, windows=1)
    sizes = np.bincount(new.episode_tasks, weights=new.episode_lengths)
    after = ts.IndexSampler(
        new.episode_lengths,
        new.episode_tasks,
        ts.TaskMixture.proportional(sizes),
        1000,
        locality=ts.ShardLocal(1, shard_starts=new.shard_frame_starts),
    ).working_set_bytes(new, windows=1)
    assert after <= before
    # The target must not hold a store already, unless --overwrite.
    assert main(["reshard", str(store.path), "--out", str(out)]) != 0
    assert main(["reshard", str(store.path), "--out", str(out), "--overwrite"]) == 0
