"""BC policy (tempsample_rs.policy): checkpoint save / load / resume, chunked execution, errors."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import tempsample_rs as ts  # noqa: E402
from conftest import build_store  # noqa: E402
from tempsample_rs.policy import (  # noqa: E402
    ChunkedPolicy,
    PolicyConfig,
    load_checkpoint,
    load_policy,
    normalization_stats,
    train_policy,
)

CONFIG = dict(hidden=16, layers=2, batch_size=8, steps=10, chunk=4, execute=2, warmup_steps=2)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _params(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def test_resume_continues_exactly(tmp_path):
    store = build_store(tmp_path / "store")
    config = PolicyConfig(**CONFIG, obs_noise=0.1)
    straight = train_policy(
        store, "cosine:1:5", config, seed=3, checkpoint=tmp_path / "a.pt", progress=False,
        log_every=1,
    )  # fmt: skip
    part = train_policy(
        store, "cosine:1:5", config, seed=3, checkpoint=tmp_path / "b.pt", stop_at=4,
        progress=False, log_every=1,
    )  # fmt: skip
    assert part.step == 4 and load_checkpoint(tmp_path / "b.pt")["data"]["step"] == 4
    resumed = train_policy(
        store, "cosine:1:5", config, seed=3, checkpoint=tmp_path / "b.pt", resume=True,
        progress=False, log_every=1,
    )  # fmt: skip
    assert resumed.step == straight.step == 10
    a, b = _params(straight.model), _params(resumed.model)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert resumed.losses == straight.losses
    ca, cb = load_checkpoint(tmp_path / "a.pt"), load_checkpoint(tmp_path / "b.pt")
    assert ca["data"] == cb["data"]
    assert ca["optimizer"]["t"] == cb["optimizer"]["t"] == 10
    for x, y in zip(ca["optimizer"]["v"], cb["optimizer"]["v"]):
        assert torch.equal(x, y)


def test_resume_with_another_config_is_refused(tmp_path):
    store = build_store(tmp_path / "store")
    train_policy(store, 1.0, PolicyConfig(**CONFIG), checkpoint=tmp_path / "c.pt", progress=False)
    other = PolicyConfig(**{**CONFIG, "hidden": 32})
    with pytest.raises(ts.ResumeStateError, match="trained with"):
        train_policy(store, 1.0, other, checkpoint=tmp_path / "c.pt", resume=True, progress=False)


def test_checkpoint_round_trip_and_chunked_execution(tmp_path):
    store = build_store(tmp_path / "store")
    result = train_policy(
        store, 5.0, PolicyConfig(**CONFIG), checkpoint=tmp_path / "p.pt", progress=False
    )
    policy = load_policy(tmp_path / "p.pt")
    for k, v in result.model.state_dict().items():
        assert torch.equal(policy.model.state_dict()[k], v)
    calls = []
    real = policy.model.predict

    def counting(obs, task):
        calls.append((obs.clone(), int(task)))
        return real(obs, task)

    policy.model.predict = counting
    # The caller's indices follow its own task list: map by name onto the store's order.
    policy = ChunkedPolicy(
        policy.model, store.task_names, execute=2, index_names=["button", "pick"]
    )
    obs = [np.full(3, i, dtype=np.float32) for i in range(5)]
    actions = [policy(o, 0) for o in obs]
    assert len(calls) == 3  # steps 0, 2, 4 re-plan
    assert calls[0][1] == store.task_names.index("button")
    np.testing.assert_array_equal(calls[0][0][0].numpy(), [obs[0], obs[0]])  # start padding
    np.testing.assert_array_equal(calls[1][0][0].numpy(), [obs[1], obs[2]])
    assert all(a.shape == (2,) for a in actions)
    policy.reset()
    policy(obs[4], 1)
    assert len(calls) == 4 and calls[3][1] == store.task_names.index("pick")
    with pytest.raises(ts.InvalidArgumentError, match="not a task"):
        ChunkedPolicy(policy.model, ["pick"], 1, index_names=["x"])(obs[0], 0)


def test_adamw_first_steps_match_the_closed_form():
    # torch.optim would import torch._dynamo (slow); check the textbook update directly.
    from tempsample_rs.policy import AdamW

    p = torch.nn.Parameter(torch.tensor([1.0, -2.0, 3.0]))
    opt = AdamW([p], lr=0.1, weight_decay=0.5, eps=0.0)
    g = torch.tensor([0.5, -0.25, 2.0])
    p.grad = g.clone()
    opt.step()  # first step: m_hat / sqrt(v_hat) = sign(g)
    want = torch.tensor([1.0, -2.0, 3.0]) * (1 - 0.1 * 0.5) - 0.1 * torch.sign(g)
    assert torch.allclose(p.detach(), want, atol=1e-6)
    p.grad = g.clone()
    opt.step()  # a constant gradient keeps m_hat / sqrt(v_hat) = sign(g)
    assert torch.allclose(p.detach(), want * (1 - 0.05) - 0.1 * torch.sign(g), atol=1e-6)


def test_normalization_stats_come_from_store_stats(tmp_path):
    store = build_store(tmp_path / "store")
    assert store.stats is not None
    stats = normalization_stats(store)
    all_obs = store.gather(np.arange(store.num_frames))["observation.state"]
    np.testing.assert_allclose(stats["obs_mean"], all_obs.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["obs_std"], np.maximum(all_obs.std(0), 1e-2), rtol=1e-4)
    ref = store.stats["features"]["action"]
    np.testing.assert_array_equal(stats["act_mean"], np.float32(ref["mean"]))
    np.testing.assert_array_equal(stats["act_std"], np.maximum(np.float32(ref["std"]), 1e-3))


def test_store_without_stats_computes_them_with_a_warning(tmp_path):
    from tempsample_rs.stats import compute_stats

    store = build_store(tmp_path / "store")
    want = normalization_stats(store)
    with ts.StoreWriter(tmp_path / "bare", features=store.features, stats=False) as w:
        for e in range(store.num_episodes):
            start, n = int(store.episode_starts[e]), int(store.episode_lengths[e])
            frames = store.gather(np.arange(start, start + n))
            data = {k: frames[k] for k in ("observation.state", "action")}
            w.add_episode(store.task_names[store.episode_tasks[e]], data)
    bare = ts.Store.open(tmp_path / "bare")
    assert bare.stats is None
    with pytest.warns(UserWarning, match="no statistics"):
        got = normalization_stats(bare)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-6)
    assert compute_stats(bare)["features"]["action"]["count"] == bare.num_frames


def test_training_batches_are_normalised_as_numpy_computes(tmp_path, monkeypatch):
    """The batches the loss sees: (raw store windows - store mean) / floored store std."""
    import tempsample_rs.torch as ts_torch

    store = build_store(tmp_path / "store")
    config = PolicyConfig(**CONFIG)
    seen = []
    real_iter = ts_torch.TemperatureSampledDataset.__iter__

    def spy(self):
        for batch in real_iter(self):
            seen.append((self, {k: v.clone() for k, v in batch.items()}))
            yield batch

    monkeypatch.setattr(ts_torch.TemperatureSampledDataset, "__iter__", spy)
    train_policy(store, 5.0, config, seed=2, progress=False)
    assert len(seen) == config.steps
    st = store.stats["features"]
    floors = {"observation.state": 1e-2, "action": 1e-3}
    for ds, batch in seen[:3]:
        step = int(batch["step"])
        drawn = ds.sample_indices(step)
        raw = store.gather(drawn["index"], deltas=ds.deltas, features=ds.features)
        for key, floor in floors.items():
            mean = np.asarray(st[key]["mean"], np.float32)
            std = np.maximum(np.asarray(st[key]["std"], np.float32), np.float32(floor))
            np.testing.assert_allclose(
                batch[key].numpy(), (raw[key] - mean) / std, rtol=1e-6, atol=1e-6
            )
        np.testing.assert_array_equal(batch["action_is_pad"].numpy(), raw["action_is_pad"])


def test_train_save_load_predict_round_trip(tmp_path):
    store = build_store(tmp_path / "store")
    config = PolicyConfig(**CONFIG, relative=[[1, 0, 1], [2, 0, 1]])
    result = train_policy(store, 1.0, config, checkpoint=tmp_path / "r.pt", progress=False)
    ckpt = load_checkpoint(tmp_path / "r.pt")
    assert ckpt["format"] == "tempsample_rs.policy/2"
    for k, v in normalization_stats(store).items():
        np.testing.assert_array_equal(ckpt["stats"][k], v)
        np.testing.assert_array_equal(getattr(result.model, k).numpy(), v)
    assert ckpt["data"]["config"]["normalize"]["modes"] == {
        "action": "mean_std",
        "observation.state": "mean_std",
    }
    loaded = load_policy(tmp_path / "r.pt")
    raw = store.gather(np.arange(8), deltas={"observation.state": [-1, 0]})["observation.state"]
    obs, task = torch.from_numpy(raw), torch.arange(8) % store.num_tasks
    a = result.model.predict(obs, task)
    b = loaded.model.predict(obs, task)
    assert torch.equal(a, b)
    # predict = un-normalise(forward(normalise(raw))) with the stored statistics.
    st = ckpt["stats"]
    z = torch.from_numpy((raw - st["obs_mean"]) / st["obs_std"])
    with torch.no_grad():
        want = loaded.model(z, task) * torch.from_numpy(st["act_std"]) + torch.from_numpy(
            st["act_mean"]
        )
    torch.testing.assert_close(b, want, rtol=1e-5, atol=1e-5)
    # The sim wrapper feeds the same raw history.
    policy = ChunkedPolicy(loaded.model, store.task_names, 2, index_names=store.task_names)
    np.testing.assert_allclose(policy(raw[0, 1], 0), b[0, 0].numpy(), rtol=1e-5, atol=1e-6)


def test_relative_features_from_normalised_inputs_match_numpy(tmp_path):
    from tempsample_rs.policy import augment_obs, relative_features

    obs = np.array([[1.0, 2.0, 4.0]], dtype=np.float32)
    np.testing.assert_array_equal(augment_obs(obs, [[2, 0, 1]]), [[1.0, 2.0, 4.0, 3.0]])
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 2, 6)) * [1, 2, 3, 4, 5, 6] + [10, -3, 0, 7, 1, 2]
    mean, std = x.reshape(-1, 6).mean(0), np.maximum(x.reshape(-1, 6).std(0), 1e-2)
    std[5] = 1e-2  # a floored dimension
    rel = [[0, 3, 2], [5, 1, 1]]
    # Documented: (raw difference - difference of means) / sqrt(std_a^2 + std_b^2).
    ia, ib = np.array([0, 1, 5]), np.array([3, 4, 1])
    want = ((x[..., ia] - x[..., ib]) - (mean[ia] - mean[ib])) / np.sqrt(
        std[ia] ** 2 + std[ib] ** 2
    )
    z = (x - mean) / std
    np.testing.assert_allclose(relative_features(z, std, rel), want, rtol=1e-10, atol=1e-12)
    got = relative_features(torch.from_numpy(z), torch.from_numpy(std), rel)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-10, atol=1e-12)
    # Inside the model: appended after the normalised observation.
    store = build_store(tmp_path / "store")
    config = PolicyConfig(**CONFIG, relative=[[1, 0, 1]])
    model = train_policy(store, 1.0, config, progress=False).model
    assert model.obs_mean.shape == (3,)
    zz = torch.randn(4, 2, 3)
    s = model.obs_std
    expect = (zz[..., 1:2] * s[1] - zz[..., 0:1] * s[0]) / torch.sqrt(s[1] ** 2 + s[0] ** 2)
    torch.testing.assert_close(model.inputs(zz), torch.cat([zz, expect], -1))
    with pytest.raises(ts.InvalidArgumentError, match="reaches past obs_dim"):
        train_policy(store, 1.0, PolicyConfig(**CONFIG, relative=[[2, 0, 2]]), progress=False)


def test_old_checkpoint_format_is_refused(tmp_path):
    old = tmp_path / "old.pt"
    torch.save({"format": "tempsample_rs.policy/1"}, old)
    with pytest.raises(ts.InvalidArgumentError, match="retrain"):
        load_checkpoint(old)


def test_bad_config_and_checkpoint_errors(tmp_path):
    with pytest.raises(ts.InvalidArgumentError, match="execute"):
        PolicyConfig(chunk=4, execute=8).validate()
    with pytest.raises(ts.InvalidArgumentError, match="loss"):
        PolicyConfig(loss="huber").validate()
    bogus = tmp_path / "bogus.pt"
    torch.save({"format": "something else"}, bogus)
    with pytest.raises(ts.InvalidArgumentError, match="not a tempsample_rs policy checkpoint"):
        load_checkpoint(bogus)
    with pytest.raises(ts.InvalidArgumentError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
