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


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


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


def test_normalization_stats_match_numpy(tmp_path):
    store = build_store(tmp_path / "store")
    stats = normalization_stats(store)
    all_obs = store.gather(np.arange(store.num_frames))["observation.state"]
    np.testing.assert_allclose(stats["obs_mean"], all_obs.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["obs_std"], np.maximum(all_obs.std(0), 1e-2), rtol=1e-4)


def test_relative_features_are_appended_and_normalised(tmp_path):
    from tempsample_rs.policy import augment_obs

    store = build_store(tmp_path / "store")
    obs = np.array([[1.0, 2.0, 4.0]], dtype=np.float32)
    np.testing.assert_array_equal(augment_obs(obs, [[2, 0, 1]]), [[1.0, 2.0, 4.0, 3.0]])
    assert torch.equal(
        augment_obs(torch.from_numpy(obs), [[1, 0, 2]]), torch.tensor([[1.0, 2, 4, 1, 2]])
    )
    config = PolicyConfig(**CONFIG, relative=[[1, 0, 1]])
    result = train_policy(store, 1.0, config, progress=False)
    assert result.model.obs_mean.shape == (4,)
    # obs[1] - obs[0] is 0.25 in every frame of this store: its mean is exact, its std floored.
    assert abs(float(result.model.obs_mean[3]) - 0.25) < 1e-6
    assert float(result.model.obs_std[3]) == pytest.approx(1e-2)
    with pytest.raises(ts.InvalidArgumentError, match="reaches past obs_dim"):
        train_policy(store, 1.0, PolicyConfig(**CONFIG, relative=[[2, 0, 2]]), progress=False)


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
