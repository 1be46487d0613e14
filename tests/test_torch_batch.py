"""TemperatureSampledDataset's batches: one core call per batch (sample + gather into one
buffer), image output, per-batch transforms."""

from __future__ import annotations

import gc

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import tempsample_rs as ts  # noqa: E402
from tempsample_rs.torch import TemperatureSampledDataset  # noqa: E402

DELTAS = {"observation.state": [-1, 0], "action": list(range(4))}


def make_ds(store, **kw):
    args = dict(mixture="cosine:1:5", batch_size=6, total_steps=20, seed=5, deltas=DELTAS)
    args.update(kw)
    return TemperatureSampledDataset(store, **args)


def two_calls(ds, step):
    """The batch as the sampler and Store.gather give it, separately."""
    drawn = ds.sample_indices(step)
    return ds.store.gather(
        drawn["index"], deltas=ds.deltas, features=ds.features, episode_index=drawn["episode_index"]
    )


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"deltas": None},
        {"features": ["action"], "deltas": {"action": [-2, 0, 3]}},
        {"replacement": True},
        {"world_size": 2, "rank": 1},
        {"world_size": 3, "rank": 2, "batch_size": 4},
    ],
)
def test_one_core_call_equals_sample_then_gather(small_store, kw):
    ds = make_ds(small_store, **kw)
    for step in (0, 1, 7, ds.total_steps - 1):
        ref = two_calls(ds, step)
        got = ds.batch_arrays(step)
        assert list(got) == list(ref), "same keys in the same order"
        for key, value in ref.items():
            assert got[key].dtype == value.dtype and got[key].shape == value.shape, key
            np.testing.assert_array_equal(got[key], value, err_msg=f"step {step} {key}")


def test_batch_arrays_outlive_the_dataset(small_store):
    ds = make_ds(small_store)
    arrays = ds.batch_arrays(3)
    expected = {k: v.copy() for k, v in arrays.items()}
    tensors = {k: torch.from_numpy(v) for k, v in arrays.items()}
    del ds, arrays
    gc.collect()
    make_ds(small_store).batch_arrays(4)  # would reuse freed memory
    for key, value in expected.items():
        np.testing.assert_array_equal(tensors[key].numpy(), value)
        assert tensors[key].numpy().flags.writeable


def test_fill_rejects_bad_buffers(small_store):
    ds = make_ds(small_store)
    core = ds._batch_core()
    with pytest.raises(ts.InvalidArgumentError, match="bytes"):
        core.fill(0, np.zeros(core.nbytes - 64, np.uint8))
    wide = np.zeros(core.nbytes + 8, np.uint8)
    with pytest.raises(ts.InvalidArgumentError, match="aligned"):
        core.fill(0, wide[1 : core.nbytes + 1])
    frozen = np.zeros(core.nbytes, np.uint8)
    frozen.setflags(write=False)
    with pytest.raises(ts.InvalidArgumentError, match="cannot be written"):
        core.fill(0, frozen)
    with pytest.raises(ts.UnknownFeatureError):
        ts._core.BatchCore(small_store._core, ds.sampler, 6, 1, 0, [("nope", None)])
    with pytest.raises(ts.InvalidArgumentError, match="rank"):
        ts._core.BatchCore(small_store._core, ds.sampler, 6, 2, 2, [("action", None)])
    with pytest.raises(ts.InvalidArgumentError, match="empty"):
        ts._core.BatchCore(small_store._core, ds.sampler, 6, 1, 0, [("action", [])])


def test_core_layout_is_aligned_and_disjoint(small_store):
    core = make_ds(small_store)._batch_core()
    spans = sorted((off, off + n) for _, _, _, off, n in core.layout)
    assert all(off % 64 == 0 for off, _ in spans)
    assert all(a_end <= b for (_, a_end), (b, _) in zip(spans, spans[1:]))
    assert spans[-1][1] <= core.nbytes and core.nbytes % 64 == 0
