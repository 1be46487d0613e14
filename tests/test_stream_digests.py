"""Value stability over a grid: digests of 10^5 samples pin the stream of every engine path.

A refactor of the alias tables, the cursors, the permutations, the vector kernels or the
schedule segments that changes any value changes a digest here. The grid covers 3, 20 and 300
tasks, with and without replacement, calls that cross task-epoch rollovers (the small tasks are
drawn many times over) and several schedule segments. Update a digest only together with the
sampler's format version, since every experiment's data order changes with it.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import tempsample_rs as ts

COUNT = 100_000
TOTAL = 1_000_000
SEGMENT = 50_000  # 20 segments over the run: each call spans at least two


def table(num_tasks: int) -> tuple[np.ndarray, np.ndarray]:
    # Pure integer arithmetic (no RNG) so the table itself cannot drift with numpy versions.
    episodes = np.arange(4 * num_tasks, dtype=np.int64)
    lengths = 1 + (episodes * 7919) % 97
    # Imbalanced: task t holds about 1/sqrt(t + 1) of task 0's episodes.
    u = (episodes * 40503) % 1009 / 1009  # evenly spread in [0, 1)
    tasks = np.minimum(num_tasks * u**2, num_tasks - 1).astype(np.int64)
    return lengths, tasks


def digest(columns: dict) -> str:
    h = hashlib.sha256()
    for key in ("task_index", "episode_index", "frame_index", "index"):
        h.update(key.encode())
        h.update(np.ascontiguousarray(columns[key], dtype=np.int64).tobytes())
    return h.hexdigest()[:16]


# (tasks, replacement, start) -> digest of samples [start, start + COUNT).
PINNED = {
    (3, False, 0): "6d5c07f8b0743faa",
    (3, False, 475_000): "bacd5f207047fdd8",
    (3, True, 0): "d077fa7561299fb3",
    (3, True, 475_000): "849d9c48b5e42867",
    (20, False, 0): "9e7e8f6f9e060346",
    (20, False, 475_000): "5627cb2eaed634f8",
    (20, True, 0): "5654f8a8866d416a",
    (20, True, 475_000): "0c9b7fcfb5490ea6",
    (300, False, 0): "da245c457fd9d10d",
    (300, False, 475_000): "2462467e842dbff6",
    (300, True, 0): "e95c53a4157e2228",
    (300, True, 475_000): "763f43d46f6659d4",
}


@pytest.mark.parametrize("case", sorted(PINNED), ids=lambda c: f"tasks{c[0]}-repl{c[1]}-at{c[2]}")
def test_stream_digest(case):
    num_tasks, replacement, start = case
    lengths, tasks = table(num_tasks)
    sizes = ts.task_sizes(lengths, tasks)
    mixture = ts.TaskMixture.temperature(sizes, ts.Schedule.cosine(1, 5))
    sampler = ts.IndexSampler(
        lengths,
        tasks,
        mixture,
        TOTAL,
        seed=20261217,
        replacement=replacement,
        segment_size=SEGMENT,
    )
    got = sampler.sample(start, COUNT)
    if not replacement:
        # The call crosses task epochs: some task is drawn more often than it has frames.
        counts = np.bincount(got["task_index"], minlength=num_tasks)
        assert (counts > np.bincount(tasks, weights=lengths, minlength=num_tasks)).any()
    assert digest(got) == PINNED[case]
