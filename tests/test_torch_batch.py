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


def pixel_store(path, h=12, w=16, c=3):
    """A store whose uint8 [H, W, C] 'cam' frames are noise (stand-ins for decoded images)."""
    rng = np.random.default_rng(1)
    features = {
        "cam": {"dtype": "uint8", "shape": [h, w, c]},
        "state": {"dtype": "float32", "shape": [2]},
    }
    with ts.StoreWriter(path, features=features) as wr:
        for task, t in [("a", 9), ("b", 14), ("a", 7), ("c", 11)]:
            wr.add_episode(
                task,
                {
                    "cam": rng.integers(0, 256, size=(t, h, w, c), dtype=np.uint8),
                    "state": rng.normal(size=(t, 2)).astype(np.float32),
                },
            )
    return ts.Store.open(path)


@pytest.mark.parametrize("deltas", [None, {"cam": [-1, 0, 2]}])
@pytest.mark.parametrize("layout", ["chw", "hwc"])
@pytest.mark.parametrize("size", [None, (6, 5), (20, 16)])
def test_core_lays_out_and_resizes_images(tmp_path, deltas, layout, size):
    store = pixel_store(tmp_path / "s")
    ds = TemperatureSampledDataset(store, 1.0, batch_size=5, total_steps=4, seed=2, deltas=deltas)
    names = list(store.features)
    windows = {k: list(v) for k, v in (deltas or {}).items()}
    core = ts._core.BatchCore(
        store._core,
        ds.sampler,
        5,
        1,
        0,
        [(n, windows.get(n)) for n in names],
        ["cam"],
        layout,
        size,
    )
    for step in range(3):
        got = core.batch(step)
        ref = two_calls(ds, step)
        stored = ref["cam"]
        want = stored if size is None else ts._core.resize_images(stored, *size)
        if layout == "chw":
            want = np.moveaxis(want, -1, -3)
        assert got["cam"].shape == want.shape
        np.testing.assert_array_equal(got["cam"], want)
        for key in ref:
            if key != "cam":
                np.testing.assert_array_equal(got[key], ref[key])
    # The same through a buffer the caller owns (the worker path), twice (scratch reuse).
    raw = np.empty(core.nbytes, np.uint8)
    for step in (2, 1):
        core.fill(step, raw)
        key, dtype, shape, off, n = next(s for s in core.layout if s[0] == "cam")
        np.testing.assert_array_equal(raw[off : off + n].reshape(shape), core.batch(step)["cam"])


def test_core_refuses_non_images(tmp_path):
    store = pixel_store(tmp_path / "s")
    ds = TemperatureSampledDataset(store, 1.0, batch_size=5, total_steps=4)
    feats = [("cam", None), ("state", None)]
    with pytest.raises(ts.InvalidArgumentError, match="images are"):
        ts._core.BatchCore(store._core, ds.sampler, 5, 1, 0, feats, ["state"], "chw", None)
    with pytest.raises(ts.InvalidArgumentError, match="not loaded"):
        ts._core.BatchCore(store._core, ds.sampler, 5, 1, 0, feats[1:], ["cam"], "chw", None)
    with pytest.raises(ts.InvalidArgumentError, match="layout"):
        ts._core.BatchCore(store._core, ds.sampler, 5, 1, 0, feats, ["cam"], "nchw", None)
    with pytest.raises(ts.InvalidArgumentError, match="image_layout"):
        TemperatureSampledDataset(store, 1.0, batch_size=5, total_steps=4, image_layout="CHW")
    for bad in [(0, 4), (4,), "96", (2.5, 3)]:
        with pytest.raises(ts.InvalidArgumentError, match="image_size"):
            TemperatureSampledDataset(store, 1.0, batch_size=5, total_steps=4, image_size=bad)
    with pytest.raises(ts.InvalidArgumentError, match="transform"):
        TemperatureSampledDataset(store, 1.0, batch_size=5, total_steps=4, transform=3)


def jitter(batch, generator):
    """An augmentation drawing from both the generator and torch's global RNG."""
    out = dict(batch)
    noise = torch.randn(batch["observation.state"].shape, generator=generator)
    out["observation.state"] = batch["observation.state"] + noise
    out["flip"] = torch.rand(len(batch["index"])) < 0.5  # global RNG, as torchvision v2 does
    return out


def transformed(ds, num_workers=0):
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=num_workers)
    return {int(b["step"]): b for b in loader}


def test_transform_is_reproducible_for_any_workers_and_after_resume(small_store):
    ref = transformed(make_ds(small_store, transform=jitter))
    assert sorted(ref) == list(range(20))
    # The transform ran: the state is no longer the stored frames, and flips vary.
    plain = make_ds(small_store).batch_arrays(0)
    assert not np.array_equal(ref[0]["observation.state"].numpy(), plain["observation.state"])
    assert 0 < sum(int(b["flip"].sum()) for b in ref.values()) < 20 * 6
    got = transformed(make_ds(small_store, transform=jitter), num_workers=2)
    assert sorted(got) == sorted(ref)
    for step, b in got.items():
        for key in ("observation.state", "flip", "index"):
            assert torch.equal(b[key], ref[step][key]), (step, key)
    # Resume at step 7 in a fresh dataset: the same augmented batches from there on.
    resumed = make_ds(small_store, transform=jitter)
    resumed.load_state_dict(make_ds(small_store).state_dict(step=7))
    again = transformed(resumed)
    assert sorted(again) == list(range(7, 20))
    for step, b in again.items():
        assert torch.equal(b["observation.state"], ref[step]["observation.state"])
        assert torch.equal(b["flip"], ref[step]["flip"])
    # Different ranks and steps get different generators; the global RNG is left as it was.
    torch.manual_seed(123)
    before = torch.get_rng_state()
    make_ds(small_store, transform=jitter)._transformed(dict(ref[0]), 0)
    assert torch.equal(torch.get_rng_state(), before)
    seeds = {ts_seed(0, s, r) for s in range(50) for r in range(4)}
    assert len(seeds) == 200 and all(0 <= x < 2**63 for x in seeds)


def ts_seed(seed, step, rank):
    from tempsample_rs.torch import transform_seed

    return transform_seed(seed, step, rank)


def test_transform_must_return_a_batch(small_store):
    ds = make_ds(small_store, transform=lambda batch, generator: None)
    with pytest.raises(ts.InvalidArgumentError, match="return the batch"):
        next(iter(ds))
