"""Engine tests through the Python API: formulas, goodness of fit, determinism, errors."""

from __future__ import annotations

import multiprocessing as mp
import pickle
import threading
import time

import numpy as np
import pytest
import tempsample_rs as ts
from tempsample_rs import errors

SIZES = np.array([3000, 50, 50], dtype=np.int64)


def table(sizes=SIZES, episode_len=10):
    """Episodes of `episode_len` frames (last one shorter) per task."""
    lengths, tasks = [], []
    for t, n in enumerate(sizes):
        full, rest = divmod(int(n), episode_len)
        lengths += [episode_len] * full + ([rest] if rest else [])
        tasks += [t] * (full + (1 if rest else 0))
    return np.array(lengths), np.array(tasks)


def chi2_stat(counts, probs):
    counts = np.asarray(counts, dtype=float)
    n = counts.sum()
    keep = probs > 0
    expected = n * probs[keep]
    return float(((counts[keep] - expected) ** 2 / expected).sum()), int(keep.sum() - 1)


def chi2_limit(dof):
    # Wilson-Hilferty approximation of the 0.999 quantile.
    z = 3.09
    return dof * (1 - 2 / (9 * dof) + z * np.sqrt(2 / (9 * dof))) ** 3


def test_error_classes_are_importable_and_typed():
    for name in errors.__all__:
        cls = getattr(ts, name)
        assert cls is getattr(errors, name)
        assert issubclass(cls, ts.TempsampleError)
    assert issubclass(ts.InvalidWeightsError, ValueError)
    assert issubclass(ts.UnknownFeatureError, KeyError)


@pytest.mark.parametrize(
    "make",
    [
        lambda: ts.Schedule.constant(0),
        lambda: ts.Schedule.constant(-1),
        lambda: ts.Schedule.constant(float("nan")),
        lambda: ts.Schedule.cosine(1, float("inf")),
        lambda: ts.TaskMixture.temperature(SIZES, 0.0),
        lambda: ts.TaskMixture.temperature(SIZES, -2.0),
    ],
)
def test_bad_temperatures_raise(make):
    with pytest.raises(ts.InvalidTemperatureError, match="temperature"):
        make()


@pytest.mark.parametrize(
    "sizes, message",
    [
        ([], "no entries"),
        ([1.0, float("nan")], r"sizes\[1\] is NaN"),
        ([1.0, -3.0], r"sizes\[1\] = -3"),
        ([1.0, float("inf")], "infinite"),
        ([0, 0], "all 2 entries are zero"),
    ],
)
def test_bad_sizes_raise(sizes, message):
    with pytest.raises(ts.InvalidWeightsError, match=message):
        ts.TaskMixture.temperature(sizes, 1.0)


def test_schedules():
    s = ts.Schedule.cosine(1, 5)
    assert s.temperature(0.0) == 1.0 and s.temperature(1.0) == 5.0
    assert abs(s.temperature(0.5) - 3.0) < 1e-12
    np.testing.assert_allclose(s.temperature([0, 0.5, 1, 2]), [1, 3, 5, 5])
    assert ts.Schedule.parse("exponential:1:4").temperature(0.5) == pytest.approx(2.0)
    assert ts.Schedule.linear(5, 1).temperature(0.25) == pytest.approx(4.0)
    assert pickle.loads(pickle.dumps(s)) == s
    with pytest.raises(ts.InvalidScheduleError):
        ts.Schedule.parse("wiggly:1:5")


def test_temperature_formula_and_array_types():
    for sizes in [SIZES, SIZES.astype(np.int32), SIZES.astype(np.float32), list(SIZES)]:
        for tau in [1.0, 2.0, 5.0]:
            p = ts.TaskMixture.temperature(sizes, tau).probabilities()
            raw = np.asarray(SIZES, float) ** (1 / tau)
            np.testing.assert_allclose(p, raw / raw.sum(), rtol=1e-12)
    m = ts.TaskMixture.temperature(SIZES, ts.Schedule.cosine(1, 5))
    np.testing.assert_allclose(m.probabilities(0.0), SIZES / SIZES.sum(), rtol=1e-12)
    assert not m.is_static
    np.testing.assert_allclose(
        ts.TaskMixture.temperature(SIZES, 2.0, base_weights=[1, 60, 60]).probabilities(),
        np.sqrt(SIZES * [1, 60, 60]) / np.sqrt(SIZES * [1, 60, 60]).sum(),
    )
    assert ts.TaskMixture.uniform([5, 0, 2]).probabilities().tolist() == [0.5, 0, 0.5]
    um = ts.TaskMixture.unimax([10, 100, 1000], budget=300, max_epochs=2)
    np.testing.assert_allclose(um.probabilities(), np.array([20, 140, 140]) / 300)
    with pytest.raises(ts.InvalidMixtureError, match="UniMax"):
        ts.TaskMixture.unimax([10, 10], budget=100, max_epochs=2)
    with pytest.raises(ts.InvalidArgumentError, match="dtype"):
        ts.TaskMixture.proportional(np.array(["a", "b"]))
    with pytest.raises(ts.InvalidArgumentError, match="1-D"):
        ts.TaskMixture.proportional(np.ones((2, 2)))
    assert (
        pickle.loads(pickle.dumps(m)).probabilities(0.7).tolist() == m.probabilities(0.7).tolist()
    )


@pytest.mark.parametrize("tau", [1.0, 2.0, 5.0, 1e6])
@pytest.mark.parametrize("replacement", [False, True])
def test_task_frequencies_goodness_of_fit(tau, replacement):
    lengths, tasks = table()
    m = ts.TaskMixture.temperature(SIZES, tau)
    s = ts.IndexSampler(lengths, tasks, m, 1_000_000, seed=11, replacement=replacement)
    out = s.sample(0, 1_000_000)
    counts = np.bincount(out["task_index"], minlength=3)
    stat, dof = chi2_stat(counts, m.probabilities())
    assert stat < chi2_limit(dof), (counts, m.probabilities())
    assert all(v.dtype == np.int64 for v in out.values())


def test_frequencies_follow_the_schedule_segment():
    lengths, tasks = table()
    m = ts.TaskMixture.temperature(SIZES, "cosine:1:5")
    s = ts.IndexSampler(lengths, tasks, m, 2_000_000, seed=1, segment_size=200_000)
    for segment in [0, 5, 9]:
        t = s.sample_tasks(segment * 200_000, 200_000)
        p = m.probabilities(s.segment_progress(segment))
        np.testing.assert_allclose(s.probabilities_at(segment * 200_000), p, rtol=1e-12)
        stat, dof = chi2_stat(np.bincount(t, minlength=3), p)
        assert stat < chi2_limit(dof)


def test_frames_uniform_within_task_and_fields_consistent():
    lengths, tasks = table()
    s = ts.IndexSampler(lengths, tasks, ts.TaskMixture.weights([1, 0, 0]), 1, replacement=True)
    out = s.sample(0, 600_000)
    assert (out["task_index"] == 0).all()
    stat, dof = chi2_stat(np.bincount(out["index"], minlength=3000)[:3000], np.full(3000, 1 / 3000))
    assert stat < chi2_limit(dof)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    np.testing.assert_array_equal(out["index"], starts[out["episode_index"]] + out["frame_index"])
    assert (out["frame_index"] < lengths[out["episode_index"]]).all()


def test_without_replacement_each_frame_once_per_task_epoch():
    lengths, tasks = table()
    s = ts.IndexSampler(lengths, tasks, ts.TaskMixture.uniform(SIZES), 10**6, seed=4)
    out = s.sample(0, 9_000)
    for t, n in enumerate(SIZES):
        seq = out["index"][out["task_index"] == t]
        for e in range(len(seq) // n):
            epoch = seq[e * n : (e + 1) * n]
            assert len(np.unique(epoch)) == n, f"task {t} epoch {e}"


def test_stream_is_a_pure_function_of_position():
    lengths, tasks = table()
    m = ts.TaskMixture.temperature(SIZES, ts.Schedule.cosine(1, 5))
    whole = ts.IndexSampler(lengths, tasks, m, 200_000, seed=9).sample(0, 200_000)
    s = ts.IndexSampler(lengths, tasks, m, 200_000, seed=9)
    late = s.sample(150_000, 50_000)
    early = s.sample(0, 777)
    np.testing.assert_array_equal(late["index"], whole["index"][150_000:])
    np.testing.assert_array_equal(early["index"], whole["index"][:777])
    clone = pickle.loads(pickle.dumps(s))
    assert clone.fingerprint == s.fingerprint
    np.testing.assert_array_equal(clone.sample(100, 50)["index"], whole["index"][100:150])
    other = ts.IndexSampler(lengths, tasks, m, 200_000, seed=10)
    assert other.fingerprint != s.fingerprint
    assert not np.array_equal(other.sample(0, 100)["index"], whole["index"][:100])


@pytest.mark.parametrize("replacement", [True, False])
def test_stream_does_not_depend_on_thread_count(monkeypatch, replacement):
    """Long calls split into per-thread chunks (without replacement each chunk starts from
    cursors counted ahead): every thread count gives the single-thread stream, and a task epoch
    that straddles chunk boundaries still visits each frame once."""
    lengths, tasks = table()
    m = ts.TaskMixture.temperature(SIZES, ts.Schedule.cosine(1, 5))
    s = ts.IndexSampler(lengths, tasks, m, 10**6, seed=3, replacement=replacement)
    results = {}
    for threads in (1, 2, 3, 8):
        monkeypatch.setenv("TEMPSAMPLE_NUM_THREADS", str(threads))
        results[threads] = s.sample(4_321, 300_000)
    for threads, out in results.items():
        for key in out:
            np.testing.assert_array_equal(out[key], results[1][key], err_msg=f"{threads} {key}")
    if not replacement:
        # Draws of a task before sample 4321 offset its epochs: take the cursors from the engine.
        cursors = s.cursors(4_321)
        for t, n in enumerate(SIZES):
            seq = results[8]["index"][results[8]["task_index"] == t]
            skip = (-int(cursors[t])) % int(n)
            for e in range((len(seq) - skip) // n):
                epoch = seq[skip + e * n : skip + (e + 1) * n]
                assert len(np.unique(epoch)) == n, f"task {t} epoch {e}"


@pytest.mark.parametrize("replacement", [True, False])
def test_sample_into_out_arrays(replacement):
    lengths, tasks = table()
    m = ts.TaskMixture.temperature(SIZES, ts.Schedule.cosine(1, 5))
    s = ts.IndexSampler(lengths, tasks, m, 300_000, seed=3, replacement=replacement)
    # Large enough to take the parallel path; the sentinel proves every element is written.
    n = 200_000
    keys = ("task_index", "episode_index", "frame_index", "index")
    out = {k: np.full(n, -7, np.int64) for k in keys}
    got = s.sample(50_000, n, out=out)
    assert got is out
    fresh = s.sample(50_000, n)
    for k, v in fresh.items():
        np.testing.assert_array_equal(out[k], v, err_msg=k)


@pytest.mark.parametrize("replacement", [True, False])
def test_fresh_columns_reuse_dead_results_only(replacement):
    """Big fresh columns reuse the buffers of dead results (column_pool): the values are the
    same as into out=, and a result still referenced (here through a view or a tensor-like
    buffer export) is never handed out again."""
    lengths, tasks = table()
    m = ts.TaskMixture.temperature(SIZES, ts.Schedule.cosine(1, 5))
    s = ts.IndexSampler(lengths, tasks, m, 10**7, seed=4, replacement=replacement)
    n = 345_679  # 2.8 MB a column: above the pool's 1 MiB threshold
    keys = ("task_index", "episode_index", "frame_index", "index")
    first = s.sample(0, n)
    seen = {first[k].ctypes.data for k in keys}
    view = first["index"][5:]
    exported = memoryview(first["frame_index"])
    live = {first["index"].ctypes.data, first["frame_index"].ctypes.data}
    kept = {"index": view.copy(), "frame_index": np.asarray(exported).copy()}
    # Earlier tests' buffers could fill the pool's budget and be evicted mid-test.
    ts._core._column_pool_clear()
    del first
    # Two of the four columns are still referenced: only the other two go to the pool.
    assert ts._core._column_pool_bytes() == 2 * n * 8
    for call in range(1, 4):
        before = ts._core._column_pool_bytes()
        got = s.sample(call * n, n)
        pointers = {got[k].ctypes.data for k in keys}
        assert not pointers & live
        if call >= 2:
            # The previous result's four buffers (or the first's two and two of it).
            assert ts._core._column_pool_bytes() == before - 4 * n * 8
            assert pointers <= seen
        seen |= pointers
        out = {k: np.full(n, -1, np.int64) for k in keys}
        s.sample(call * n, n, out=out)
        for k in keys:
            np.testing.assert_array_equal(got[k], out[k], err_msg=f"call {call} {k}")
            assert got[k].flags.writeable and got[k].flags.c_contiguous
        tasks_only = s.sample_tasks(call * n, n)
        np.testing.assert_array_equal(tasks_only, out["task_index"])
        del got, tasks_only
    np.testing.assert_array_equal(view, kept["index"])
    np.testing.assert_array_equal(np.asarray(exported), kept["frame_index"])
    # Pickling copies the data out of the pooled buffer.
    again = pickle.loads(pickle.dumps(s.sample(0, n)))
    np.testing.assert_array_equal(again["index"][5:], kept["index"])


def test_sample_out_errors_name_the_field():
    lengths, tasks = table()
    s = ts.IndexSampler(lengths, tasks, ts.TaskMixture.uniform(SIZES), 100)
    keys = ("task_index", "episode_index", "frame_index", "index")

    def good(n=10):
        return {k: np.zeros(n, np.int64) for k in keys}

    cases = [
        ({k: v for k, v in good().items() if k != "frame_index"}, "no 'frame_index'"),
        ({**good(), "index": np.zeros(10, np.int32)}, r"out\['index'\] must be a 1-D int64.*int32"),
        (
            {**good(), "task_index": np.zeros((10, 1), np.int64)},
            r"out\['task_index'\] must be a 1-D int64 .* got a 2-D",
        ),
        (
            {**good(), "episode_index": np.zeros(11, np.int64)},
            r"out\['episode_index'\] has 11 elements, but count = 10",
        ),
        ({**good(), "index": np.zeros(20, np.int64)[::2]}, r"out\['index'\] is not a contiguous"),
    ]
    shared = np.zeros(10, np.int64)
    cases.append(({**good(), "index": shared, "frame_index": shared}, "shares memory"))
    for out, message in cases:
        with pytest.raises(errors.InvalidArgumentError, match=message):
            s.sample(0, 10, out=out)


def test_value_stability():
    """Pinned: a change here changes every user's data order. Bump the format, don't edit."""
    lengths, tasks = table()
    m = ts.TaskMixture.temperature(SIZES, ts.Schedule.cosine(1, 5))
    got = ts.IndexSampler(lengths, tasks, m, 1000, seed=0).sample(0, 8)["index"].tolist()
    got_r = ts.IndexSampler(lengths, tasks, m, 1000, seed=0, replacement=True).sample(0, 8)
    assert got == PINNED_WITHOUT
    assert got_r["index"].tolist() == PINNED_WITH


PINNED_WITHOUT = [1831, 203, 2595, 3005, 1749, 2944, 2188, 55]
PINNED_WITH = [2808, 1736, 39, 3030, 1356, 16, 1322, 1129]


def test_cursors_resume_and_validation():
    lengths, tasks = table()
    m = ts.TaskMixture.proportional(SIZES)
    s = ts.IndexSampler(lengths, tasks, m, 10_000, seed=2)
    cursors = s.cursors(5000)
    assert sum(cursors) == 5000
    fresh = ts.IndexSampler(lengths, tasks, m, 10_000, seed=2)
    fresh.set_cursors(5000, cursors)
    np.testing.assert_array_equal(fresh.sample(5000, 64)["index"], s.sample(5000, 64)["index"])
    with pytest.raises(ts.InvalidArgumentError, match="sum"):
        fresh.set_cursors(5000, [c + 1 for c in cursors])
    np.testing.assert_array_equal(s.task_counts(0, 5000), cursors)


def test_episode_table_errors():
    m = ts.TaskMixture.proportional([1, 1])
    with pytest.raises(ts.InvalidEpisodeTableError, match=r"episode_lengths\[1\] = 0"):
        ts.IndexSampler([3, 0], [0, 1], m, 10)
    with pytest.raises(ts.InvalidEpisodeTableError, match="one task per episode"):
        ts.IndexSampler([3, 3], [0], m, 10)
    with pytest.raises(ts.InvalidMixtureError, match="3 tasks"):
        ts.IndexSampler([3, 3], [0, 1], ts.TaskMixture.proportional([1, 1, 1]), 10)
    with pytest.raises(ts.InvalidMixtureError, match="no frames"):
        ts.IndexSampler([3], [0], m, 10, num_tasks=2)
    with pytest.raises(ts.InvalidArgumentError, match="whole number"):
        ts.IndexSampler([3.5, 3], [0, 1], m, 10)
    with pytest.raises(ts.InvalidArgumentError, match="total_samples"):
        ts.IndexSampler([3, 3], [0, 1], m, -1)


@pytest.mark.parametrize("world", [1, 2, 3, 4, 6])
def test_rank_slices_partition_the_global_batch(world):
    seen = []
    for step in range(5):
        for rank in range(world):
            start, count = ts.rank_slice(step, 12, world, rank)
            seen.extend(range(start, start + count))
    assert sorted(seen) == list(range(60))
    with pytest.raises(ts.InvalidArgumentError):
        ts.rank_slice(0, 10, 4, 0)


def test_bulk_calls_release_the_gil():
    lengths, tasks = table()
    s = ts.IndexSampler(lengths, tasks, ts.TaskMixture.proportional(SIZES), 10**7, seed=1)
    ticks = []
    done = threading.Event()
    barrier = threading.Barrier(2)

    def ticker():
        barrier.wait()
        while not done.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    th = threading.Thread(target=ticker)
    th.start()
    barrier.wait()
    t0 = time.perf_counter()
    s.sample(0, 3_000_000)
    t1 = time.perf_counter()
    done.set()
    th.join()
    during = [t for t in ticks if t0 < t < t1]
    # With the GIL held the ticker could not run at all during the call.
    assert len(during) >= 3, (len(during), t1 - t0)


def _sample_in_child(s, q):
    q.put(s.sample(0, 300_000)["index"][-5:].tolist())


def test_fork_after_parallel_use_does_not_hang():
    lengths, tasks = table()
    s = ts.IndexSampler(lengths, tasks, ts.TaskMixture.proportional(SIZES), 10**6, seed=1)
    expect = s.sample(0, 300_000)["index"][-5:].tolist()  # warms the parent's thread pool
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_sample_in_child, args=(s, q))
    p.start()
    p.join(timeout=60)
    assert p.exitcode == 0, "child hung or died"
    assert q.get(timeout=5) == expect


def test_core_import_pulls_in_no_heavy_framework():
    import subprocess
    import sys

    heavy = "{'torch', 'mujoco', 'pyarrow'}"
    code = f"import sys, tempsample_rs; print(sorted({heavy} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_vector_kernels_give_the_scalar_stream(tmp_path):
    """TEMPSAMPLE_SIMD=0 turns the AVX-512 kernels off (VECTOR_KERNELS says which is in use);
    both give the same stream, with and without replacement, over a schedule."""
    if not ts.VECTOR_KERNELS:
        pytest.skip(
            "the AVX-512 F/DQ kernels are not in use here (the CPU lacks them, or"
            " TEMPSAMPLE_SIMD=0): there is no vector path to compare with the scalar one"
        )
    import os
    import subprocess
    import sys

    code = (
        "import sys, numpy as np, tempsample_rs as ts\n"
        "rng = np.random.default_rng(0)\n"
        "out = {'vector': ts.VECTOR_KERNELS}\n"
        # A small table and one of more than 2^16 episodes (once a separate path).
        "for e in (2000, 100_000):\n"
        "    lengths = rng.integers(1, 300, e); tasks = rng.integers(0, 12, e)\n"
        "    sizes = ts.task_sizes(lengths, tasks)\n"
        "    m = ts.TaskMixture.temperature(sizes, ts.Schedule.cosine(1, 5))\n"
        "    for r in (True, False):\n"
        "        s = ts.IndexSampler(lengths, tasks, m, 10**6, seed=9, replacement=r)\n"
        "        out[(e, r)] = s.sample(12_345, 200_000)\n"
        "np.save(sys.argv[1], out, allow_pickle=True)\n"
    )
    results = {}
    for simd in ("0", "1"):
        path = tmp_path / f"simd{simd}.npy"
        env = {**os.environ, "TEMPSAMPLE_SIMD": simd}
        subprocess.run([sys.executable, "-c", code, str(path)], env=env, check=True)
        results[simd] = np.load(path, allow_pickle=True).item()
    assert results["0"]["vector"] is False
    assert results["1"]["vector"] is ts.VECTOR_KERNELS
    for case in [(e, r) for e in (2000, 100_000) for r in (True, False)]:
        for key, column in results["0"][case].items():
            np.testing.assert_array_equal(column, results["1"][case][key], err_msg=f"{case} {key}")
