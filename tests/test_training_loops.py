"""The samplers in training loops as users run them: HF Accelerate, loops that never call
set_epoch, LeRobot's batch conventions."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import tempsample_rs as ts  # noqa: E402
from tempsample_rs.torch import TemperatureBatchSampler, TemperatureSampler  # noqa: E402


class Frames(torch.utils.data.Dataset):
    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return i


def episodes():
    episode = np.repeat(np.arange(20), 10)
    task = np.array([0] * 12 + [1] * 6 + [2] * 2)[episode]
    return episode, task


def batches_of(loader):
    return [b.tolist() for b in loader]


# -- epochs advance on each new iterator -----------------------------------------------------------


@pytest.mark.parametrize("cls", [TemperatureSampler, TemperatureBatchSampler])
def test_epochs_advance_without_set_epoch_and_resume_exactly(cls):
    episode, task = episodes()
    kw = dict(num_samples=40, batch_size=8, seed=2, num_epochs=3)
    explicit = cls(episode, task, "cosine:1:5", **kw)
    want = []
    for e in range(3):
        explicit.set_epoch(e)
        want.append(list(explicit))
    assert want[0] != want[1] != want[2]
    auto = cls(episode, task, "cosine:1:5", **kw)
    assert [list(auto) for _ in range(3)] == want
    assert auto.epoch == 2
    with pytest.raises(ts.InvalidArgumentError, match="num_epochs=3"):
        list(auto)  # a fourth epoch is past the schedule
    # Resume in the middle of epoch 1, and at the end of epoch 1.
    run = cls(episode, task, "cosine:1:5", **kw)
    list(run)
    it = iter(run)
    for _ in range(3):
        next(it)
    consumed = 3 if cls is TemperatureSampler else 24
    state = run.state_dict()
    assert (state["epoch"], state["consumed"]) == (1, consumed)
    back = cls(episode, task, "cosine:1:5", **kw)
    back.load_state_dict(state)
    assert list(back) == want[1][3:]
    assert list(back) == want[2]
    at_end = cls(episode, task, "cosine:1:5", **kw)
    at_end.load_state_dict({**run.state_dict(consumed=40)})
    assert len(at_end) == (40 if cls is TemperatureSampler else 5)
    assert list(at_end) == want[2]


def test_epochs_advance_through_a_dataloader():
    episode, task = episodes()
    s = TemperatureSampler(episode, task, 2.0, num_samples=32, batch_size=8, seed=1, num_epochs=2)
    loader = torch.utils.data.DataLoader(Frames(len(episode)), batch_size=8, sampler=s)
    first, second = batches_of(loader), batches_of(loader)
    ref = TemperatureSampler(episode, task, 2.0, num_samples=32, batch_size=8, seed=1, num_epochs=2)
    ref.set_epoch(1)
    assert first != second
    assert sum(second, []) == list(ref)


def test_row_errors_name_the_row_and_the_frame_in_its_episode():
    episode, task = episodes()
    task = task.copy()
    task[131] = 2  # row 131 is frame 1 of episode 13
    with pytest.raises(ts.InvalidArgumentError, match=r"dataset row 131 \(frame 1 of episode 13\)"):
        TemperatureSampler(episode, task, 1.0, num_samples=5)
    perm = np.random.default_rng(0).permutation(len(episode))
    with pytest.raises(ts.InvalidArgumentError) as info:
        TemperatureSampler(episode[perm], task[perm], 1.0, num_samples=5)
    import re

    row, within = map(int, re.search(r"row (\d+) \(frame (\d+) of", str(info.value)).groups())
    assert episode[perm][row] == 13
    assert within == int((episode[perm][:row] == 13).sum())  # episode 13's rows before it


# -- HF Accelerate -------------------------------------------------------------------------------


def test_accelerate_prepare_on_cpu():
    accelerate = pytest.importorskip("accelerate")
    from accelerate.data_loader import prepare_data_loader

    episode, task = episodes()

    def loader(**kw):
        s = TemperatureSampler(episode, task, "cosine:1:5", num_samples=64, batch_size=8, **kw)
        return torch.utils.data.DataLoader(Frames(len(episode)), batch_size=8, sampler=s)

    single = batches_of(loader(seed=3))
    # One process, the real Accelerator on the CPU: the batches are the sampler's.
    acc = accelerate.Accelerator(cpu=True)
    assert batches_of(acc.prepare(loader(seed=3))) == single
    # Two processes (what prepare does on each of them): with the documented
    # rank=0, world_size=1 sampler, process r gets batches r, r + 2, ...: the whole
    # single-process stream, each batch once.
    per = [
        batches_of(prepare_data_loader(loader(seed=3, rank=0, world_size=1), None, 2, r))
        for r in range(2)
    ]
    assert per[0] == single[0::2] and per[1] == single[1::2]
    # The pitfall it avoids: a sampler that shards itself is sharded again by prepare,
    # so each process sees half of its share.
    twice = [
        prepare_data_loader(
            torch.utils.data.DataLoader(
                Frames(len(episode)),
                batch_size=4,
                sampler=TemperatureSampler(
                    episode, task, "cosine:1:5", 32, seed=3, batch_size=4, rank=r, world_size=2
                ),
            ),
            None,
            2,
            r,
        )
        for r in range(2)
    ]
    assert sum(len(sum(batches_of(d), [])) for d in twice) == 32  # of 64 sampled
