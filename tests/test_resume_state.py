"""Resume states never silently change the stream: edited cursors, the map-style samplers'
saved cursors, and the worker section that StatefulDataLoader stores."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import tempsample_rs as ts  # noqa: E402
import tempsample_rs.torch as tst  # noqa: E402
from tempsample_rs.torch import (  # noqa: E402
    TemperatureBatchSampler,
    TemperatureSampledDataset,
    TemperatureSampler,
)

STEPS, BATCH = 24, 12


def make_ds(store, **kw):
    args = dict(mixture="cosine:1:5", batch_size=BATCH, total_steps=STEPS, seed=3)
    args.update(kw)
    return TemperatureSampledDataset(store, **args)


def steps_of(ds, num_workers=0):
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=num_workers)
    return {int(b["step"]): b["index"].numpy().copy() for b in loader}


def reseal(state):
    """What someone who edits a state and recomputes its digest would produce."""
    state = {k: v for k, v in state.items() if k != "check"}
    return tst._seal(state)


def episodes():
    episode = np.repeat(np.arange(20), 10)
    task = np.array([0] * 12 + [1] * 6 + [2] * 2)[episode]
    return episode, task


def swap_draws(state, moved=1):
    bad = copy.deepcopy(state)
    bad["cursors"][0] -= moved
    bad["cursors"][1] += moved
    return bad


# -- cursors edited with their sum kept ------------------------------------------------------------


def test_dataset_cursors_edited_with_sum_kept_are_refused_naming_the_task(small_store):
    state = json.loads(json.dumps(make_ds(small_store).state_dict(step=9)))
    for bad in (swap_draws(state), reseal(swap_draws(state))):
        with pytest.raises(ts.ResumeStateError, match=r"task 0 \('pick'\) has \d+ draws"):
            make_ds(small_store).load_state_dict(bad)
    # the unedited state resumes the stream exactly
    ds = make_ds(small_store)
    ds.load_state_dict(state)
    full = steps_of(make_ds(small_store))
    rest = steps_of(ds)
    assert sorted(rest) == list(range(9, STEPS))
    for step, idx in rest.items():
        np.testing.assert_array_equal(idx, full[step])


def test_far_into_the_stream_cursors_are_checked_without_replay(small_store, monkeypatch):
    # Past VERIFY_REPLAY_SAMPLES the cursors are not recomputed: the digest catches a hand
    # edit, and the expected draw counts catch an edit whose digest was recomputed.
    state = make_ds(small_store).state_dict(step=20)
    monkeypatch.setattr(tst, "VERIFY_REPLAY_SAMPLES", 0)
    with pytest.raises(ts.ResumeStateError, match="check digest"):
        make_ds(small_store).load_state_dict(swap_draws(state))
    far = reseal(swap_draws(state, moved=state["cursors"][0] // 2))
    with pytest.raises(ts.ResumeStateError, match=r"task 0 \('pick'\) has \d+ draws .* expected"):
        make_ds(small_store).load_state_dict(far)
    ds = make_ds(small_store)
    ds.load_state_dict(state)
    full = steps_of(make_ds(small_store))
    np.testing.assert_array_equal(steps_of(ds)[20], full[20])


@pytest.mark.parametrize("cls", [TemperatureSampler, TemperatureBatchSampler])
def test_sampler_cursors_edited_with_sum_kept_are_refused(cls):
    episode, task = episodes()
    s = cls(episode, task, 2.0, num_samples=96, batch_size=8, seed=1)
    state = s.state_dict(consumed=40)
    assert state["position"] == 40 and sum(state["cursors"]) == 40
    for bad in (swap_draws(state), reseal(swap_draws(state))):
        with pytest.raises(ts.ResumeStateError, match="task 0 has"):
            cls(episode, task, 2.0, num_samples=96, batch_size=8, seed=1).load_state_dict(bad)


# -- the map-style samplers save their cursors -----------------------------------------------------


class Spy:
    """Delegates to an IndexSampler and records the calls made on it."""

    def __init__(self, inner):
        self._inner, self.calls = inner, []

    def __getattr__(self, name):
        value = getattr(self._inner, name)
        if not callable(value):
            return value

        def call(*args):
            self.calls.append((name, args[:1]))
            return value(*args)

        return call


def test_sampler_resume_at_step_a_million_does_not_replay():
    episode, task = episodes()
    batch, step = 32, 1_000_000
    kw = dict(num_samples=batch * (step + 10), batch_size=batch, seed=4)
    saved = TemperatureSampler(episode, task, "cosine:1:5", **kw)
    state = saved.state_dict(consumed=batch * step)  # what the running sampler would save
    position = batch * step
    assert position > tst.VERIFY_REPLAY_SAMPLES and state["position"] == position
    resumed = TemperatureSampler(episode, task, "cosine:1:5", **kw)
    spy = Spy(resumed.sampler)
    resumed.sampler = spy
    resumed.load_state_dict(json.loads(json.dumps(state)))
    got = next(resumed.batches())
    # The saved cursors were installed for the resume point, then one batch was sampled
    # from there: no cursors(...) / task_counts(...) replay of the 32M draws before it.
    names = [n for n, _ in spy.calls]
    assert ("set_cursors", (position,)) in spy.calls
    assert "cursors" not in names and "task_counts" not in names, spy.calls
    assert names[-1] == "sample" and spy.calls[-1][1] == (position,)
    truth = saved.sampler.sample(position, batch)["index"]
    np.testing.assert_array_equal(got, truth)
    # The engine continues from installed cursors (it does not recompute them): wrong
    # cursors installed by hand give another stream, so the right ones are what it used.
    probe = TemperatureSampler(episode, task, "cosine:1:5", **kw).sampler
    probe.set_cursors(position, swap_draws(state, moved=1000)["cursors"])
    assert not np.array_equal(probe.sample(position, batch)["index"], truth)


def test_sampler_state_without_cursors_still_resumes():
    # States written before samplers saved cursors: the sampler replays (exact, slower).
    episode, task = episodes()
    s = TemperatureSampler(episode, task, 2.0, num_samples=64, batch_size=8, seed=1)
    full = list(s)
    old = {k: v for k, v in s.state_dict(consumed=24).items() if k not in ("check", "cursors")}
    r = TemperatureSampler(episode, task, 2.0, num_samples=64, batch_size=8, seed=1)
    r.load_state_dict(old)
    assert list(r) == full[24:]


# -- field types and ranges ------------------------------------------------------------------------

JUNK = [True, False, -1, 1.5, "3", None, [], {}, 2**70]


def _paths(state, prefix=()):
    for key, value in state.items():
        yield prefix + (key,)
        if isinstance(value, dict):
            yield from _paths(value, prefix + (key,))


def _set(state, path, value):
    out = copy.deepcopy(state)
    node = out
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return out


def test_every_sampler_field_is_validated():
    episode, task = episodes()

    def make():
        return TemperatureBatchSampler(episode, task, 2.0, 64, batch_size=8, seed=1, num_epochs=2)

    s = make()
    full = list(s)
    state = s.state_dict(consumed=24)
    for path in _paths(state):
        for junk in JUNK:
            r = make()
            try:
                r.load_state_dict(_set(state, path, junk))
            except ts.ResumeStateError:
                continue
            assert list(r) == full[3:], (path, junk)  # accepted only if harmless
    with pytest.raises(ts.ResumeStateError, match=r"'epoch' must be an integer \[0, 1\]"):
        make().load_state_dict(reseal({**state, "epoch": 2}))
    with pytest.raises(ts.ResumeStateError, match="'consumed' must be an integer"):
        make().load_state_dict(reseal({**state, "consumed": True}))
    with pytest.raises(ts.ResumeStateError, match="must be a dict"):
        make().load_state_dict([1, 2])


def test_every_dataset_field_is_validated(small_store):
    state = make_ds(small_store).state_dict(step=5)
    full = steps_of(make_ds(small_store))
    for path in _paths(state):
        for junk in JUNK:
            ds = make_ds(small_store)
            try:
                ds.load_state_dict(_set(state, path, junk))
            except ts.ResumeStateError:
                continue
            got = steps_of(ds)
            assert sorted(got) == list(range(5, STEPS)), (path, junk)
            np.testing.assert_array_equal(got[5], full[5])


# -- the worker section (as StatefulDataLoader stores it) ------------------------------------------


@pytest.fixture
def loader_state(small_store):
    sdl = pytest.importorskip("torchdata.stateful_dataloader")
    loader = sdl.StatefulDataLoader(make_ds(small_store), batch_size=None, num_workers=2)
    it = iter(loader)
    for _ in range(7):
        next(it)
    state = loader.state_dict()
    del it
    return state


def _worker(state, w):
    return state["_snapshot"]["_worker_snapshots"][f"worker_{w}"]["dataset_state"]


def _edit_worker(state, w, edit, seal=False):
    out = copy.deepcopy(state)
    ws = _worker(out, w)
    edit(ws)
    if seal:
        out["_snapshot"]["_worker_snapshots"][f"worker_{w}"]["dataset_state"] = reseal(ws)
    return out


def test_worker_sections_are_validated(small_store, loader_state):
    sdl = pytest.importorskip("torchdata.stateful_dataloader")
    ds = make_ds(small_store)
    ds.check_loader_state(loader_state)  # the genuine state passes
    assert _worker(loader_state, 0)["worker"]["num_workers"] == 2

    def set_field(key, value):
        return lambda ws: ws["worker"].__setitem__(key, value)

    cases = [
        (set_field("next_step", _worker(loader_state, 0)["worker"]["next_step"] - 2), "next_step"),
        (set_field("next_step", True), "'next_step' must be an integer"),
        (set_field("next_step", -1), "'next_step' must be an integer"),
        (set_field("id", 5), "'id' must be an integer"),
        (set_field("num_workers", 0), "'num_workers' must be an integer"),
        (set_field("id", "0"), "'id' must be an integer"),
        (lambda ws: ws["worker"].pop("id"), "keys"),
        (lambda ws: ws.__setitem__("worker", [1]), "'worker' must be a dict"),
        (lambda ws: ws.__setitem__("step", -3), "'step' must be an integer"),
    ]
    for edit, message in cases:
        for seal in (False, True):
            bad = _edit_worker(loader_state, 0, edit, seal)
            with pytest.raises(ts.ResumeStateError, match=message):
                ds.check_loader_state(bad)
            with pytest.raises(ts.ResumeStateError, match=message):
                make_ds(small_store).load_state_dict(_worker(bad, 0))
    # Through StatefulDataLoader itself: the worker refuses it at load_state_dict, and the
    # loader re-raises the typed error (no TypeError / KeyError during iteration).
    bad = _edit_worker(loader_state, 1, set_field("next_step", "9"))
    resumed = sdl.StatefulDataLoader(make_ds(small_store), batch_size=None, num_workers=2)
    resumed.load_state_dict(bad)
    with pytest.raises(ts.ResumeStateError, match="next_step"):
        next(iter(resumed))


def test_workers_must_resume_at_consecutive_steps(small_store, loader_state):
    # Worker 0 moved back one round, consistently and with its digest recomputed: each
    # worker's section is valid alone; together they would replay two batches.
    def back(ws):
        ws["step"] -= 2
        ws["position"] -= 2 * BATCH
        ws["cursors"] = make_ds(small_store).sampler.cursors(ws["position"])
        ws["worker"]["next_step"] -= 2

    bad = _edit_worker(loader_state, 0, back, seal=True)
    make_ds(small_store).load_state_dict(_worker(bad, 0))  # alone it is a valid state
    with pytest.raises(ts.ResumeStateError, match="consecutive steps"):
        make_ds(small_store).check_loader_state(bad)


@pytest.mark.parametrize("workers", [0, 2])
def test_sampler_in_stateful_dataloader_resumes_exactly_across_epochs(workers):
    sdl = pytest.importorskip("torchdata.stateful_dataloader")
    episode, task = episodes()
    frames = torch.utils.data.TensorDataset(torch.arange(len(episode)))

    def loader():
        s = TemperatureSampler(episode, task, "cosine:1:5", 48, batch_size=8, seed=2, num_epochs=3)
        return sdl.StatefulDataLoader(frames, batch_size=8, sampler=s, num_workers=workers)

    def run(ld, epochs):
        return [[b[0].tolist() for b in ld] for _ in range(epochs)]

    full = sum(run(loader(), 3), [])  # 3 epochs of 6 batches, epochs advancing by themselves
    assert full[:6] != full[6:12]
    ld = loader()
    first = run(ld, 1)[0]
    it = iter(ld)  # epoch 1
    seen = [next(it)[0].tolist() for _ in range(2)]
    state = ld.state_dict()
    del it
    assert first + seen == full[:8]
    back = loader()
    back.load_state_dict(state)
    rest = run(back, 2)  # the rest of epoch 1, then epoch 2
    assert rest[0] == full[8:12] and rest[1] == full[12:18]


def test_check_loader_state_without_workers(small_store):
    sdl = pytest.importorskip("torchdata.stateful_dataloader")
    loader = sdl.StatefulDataLoader(make_ds(small_store), batch_size=None, num_workers=0)
    it = iter(loader)
    for _ in range(3):
        next(it)
    state = loader.state_dict()
    assert state["dataset_state"]["step"] == 3
    make_ds(small_store).check_loader_state(state)
    bad = copy.deepcopy(state)
    bad["dataset_state"]["step"] = True
    with pytest.raises(ts.ResumeStateError, match="'step' must be an integer"):
        make_ds(small_store).check_loader_state(bad)
    with pytest.raises(ts.ResumeStateError, match="loader state must be a dict"):
        make_ds(small_store).check_loader_state("x")
