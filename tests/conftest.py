"""Shared fixtures: small imbalanced stores built from scratch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tempsample_rs as ts

# Modules that drive the MuJoCo harness or the experiments (the `sim` extra); `make test-fast`
# deselects them with `-m "not sim"`.
SIM_MODULES = {
    "test_sim.py",
    "test_sim_record.py",
    "test_panda_experiment.py",
    "test_panda_remix.py",
    "test_parity.py",
    "test_examples.py",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if Path(str(item.fspath)).name in SIM_MODULES:
            item.add_marker(pytest.mark.sim)


FEATURES = {
    "observation.state": {"dtype": "float32", "shape": [3]},
    "action": {"dtype": "float32", "shape": [2]},
}


def build_store(path, demos=(("pick", 12), ("drawer", 3), ("button", 2)), seed=0):
    """An imbalanced store whose values encode (global frame id): easy to check by eye."""
    rng = np.random.default_rng(seed)
    frame = 0
    with ts.StoreWriter(path, features=FEATURES) as w:
        order = [(name, i) for name, n in demos for i in range(n)]
        rng.shuffle(order)
        for name, _ in order:
            t = int(rng.integers(5, 30))
            ids = np.arange(frame, frame + t, dtype=np.float32)
            w.add_episode(
                name,
                {
                    "observation.state": np.stack([ids, ids + 0.25, ids + 0.5], axis=1),
                    "action": np.stack([-ids, ids * 2], axis=1),
                },
                instruction=f"do {name}",
            )
            frame += t
    return ts.Store.open(path)


@pytest.fixture
def small_store(tmp_path):
    return build_store(tmp_path / "store")


@pytest.fixture
def torch_one_thread():
    """torch on one thread for the test (tiny models: thread start-up costs more than it saves,
    and the 2-core CI machine runs other work beside the suite)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
