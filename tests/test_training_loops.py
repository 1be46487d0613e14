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


# -- LeRobot's batch conventions -------------------------------------------------------------------


def reward_store(path):
    """Episodes of 2 tasks with a shape-[1] feature, values = global frame id."""
    features = {
        "reward": {"dtype": "float32", "shape": [1]},
        "action": {"dtype": "float32", "shape": [2]},
    }
    frame = 0
    with ts.StoreWriter(path, features=features) as w:
        for i, n in enumerate([8, 3, 12, 6, 2, 9]):
            ids = np.arange(frame, frame + n, dtype=np.float32)
            task = "pick" if i % 2 == 0 else "push"
            w.add_episode(
                task,
                {"reward": ids[:, None], "action": np.stack([ids, -ids], 1)},
                instruction=None if task == "push" else "pick up the cube",
            )
            frame += n
    return ts.Store.open(path)


def lerobot_ds(store, **kw):
    from tempsample_rs.torch import TemperatureSampledDataset

    args = dict(mixture=2.0, batch_size=16, total_steps=6, seed=1)
    args.update(kw)
    return TemperatureSampledDataset(store, **args)


def test_lerobot_batch_format(tmp_path):
    store = reward_store(tmp_path / "s")
    plain = list(lerobot_ds(store, deltas={"action": [0, 1]}))
    ours = list(lerobot_ds(store, deltas={"action": [0, 1], "reward": [0, 1]}))
    lero = list(
        lerobot_ds(store, deltas={"action": [0, 1], "reward": [0, 1]}, batch_format="lerobot")
    )
    flat = list(lerobot_ds(store, batch_format="lerobot"))
    # The default output is unchanged: [B, 1] for a shape-[1] feature, no task strings.
    assert plain[0]["reward"].shape == (16, 1) and "task" not in plain[0]
    for a, b, c in zip(ours, lero, flat):
        assert b["reward"].shape == (16, 2) and c["reward"].shape == (16,)
        torch.testing.assert_close(b["reward"], a["reward"].squeeze(-1))
        torch.testing.assert_close(c["reward"], a["reward"][:, 0, 0])
        assert b["action"].shape == a["action"].shape  # shape [2] stays [B, T, 2]
        names = [store.task_names[t] for t in b["task_index"].tolist()]
        assert b["task"] == ["pick up the cube" if n == "pick" else "push" for n in names]
    with pytest.raises(ts.InvalidArgumentError, match="batch_format"):
        lerobot_ds(store, batch_format="LeRobot")


def test_drop_n_last_frames(tmp_path):
    store = reward_store(tmp_path / "s")
    ds = lerobot_ds(store, drop_n_last_frames=3, total_steps=40)
    frames = torch.cat([b["frame_index"] for b in ds])
    episode = torch.cat([b["episode_index"] for b in ds])
    index = torch.cat([b["index"] for b in ds])
    lengths = torch.as_tensor(np.array(store.episode_lengths))
    assert bool((frames < lengths[episode] - 3).all())
    # episodes of <= 3 frames are never drawn; the others are, up to their last kept frame
    assert set(episode.tolist()) == {0, 2, 3, 5}
    assert int(frames[episode == 2].max()) == 12 - 4
    starts = torch.as_tensor(np.array(store.episode_starts))
    assert torch.equal(index, starts[episode] + frames)
    # the values gathered are the frames the ids name
    reward = torch.cat([b["reward"] for b in ds])[:, 0]
    assert torch.equal(reward.long(), index)
    # resume works with the option, and a state without it is refused
    state = ds.state_dict(step=5)
    again = lerobot_ds(store, drop_n_last_frames=3, total_steps=40)
    again.load_state_dict(state)
    torch.testing.assert_close(next(iter(again))["index"], list(ds)[5]["index"])
    with pytest.raises(ts.ResumeStateError, match="drop_n_last_frames|sampler"):
        lerobot_ds(store, total_steps=40).load_state_dict(state)
    with pytest.raises(ts.InvalidArgumentError, match="leaves no frame"):
        lerobot_ds(store, drop_n_last_frames=12)


def test_delta_timestamps(tmp_path):
    from tempsample_rs.torch import deltas_from_timestamps

    store = reward_store(tmp_path / "s")
    assert deltas_from_timestamps({"action": [-0.1, 0.0, 0.1, 0.2]}, 10) == {
        "action": [-1, 0, 1, 2]
    }
    a = list(lerobot_ds(store, deltas={"action": [-1, 0, 1, 2]}))
    b = list(lerobot_ds(store, delta_timestamps={"action": [-0.1, 0.0, 0.1, 0.2]}, fps=10))
    for x, y in zip(a, b):
        torch.testing.assert_close(x["action"], y["action"])
        assert torch.equal(x["action_is_pad"], y["action_is_pad"])
    with pytest.raises(ts.InvalidArgumentError, match="not a whole number of frames"):
        deltas_from_timestamps({"action": [0.05]}, 10)
    with pytest.raises(ts.InvalidArgumentError, match="fps="):
        lerobot_ds(store, delta_timestamps={"action": [0.0]})  # no sources.json here
    with pytest.raises(ts.InvalidArgumentError, match="both deltas and delta_timestamps"):
        lerobot_ds(store, deltas={"action": [0]}, delta_timestamps={"action": [0.0]}, fps=10)


def test_delta_timestamps_take_the_fps_of_a_lerobot_import(tmp_path):
    from tempsample_rs.ingest import combine
    from tempsample_rs.ingest.lerobot import LeRobotReader
    from test_ingest_lerobot import EPISODES, make_lerobot

    make_lerobot(tmp_path / "d", "v3.0", EPISODES, fps=10)
    combine.ingest_sources([LeRobotReader(tmp_path / "d")], tmp_path / "s", progress=False)
    store = ts.Store.open(tmp_path / "s")
    ds = lerobot_ds(store, delta_timestamps={"action": [0.0, 0.1]})
    assert ds.deltas == {"action": [0, 1]}
