"""ReMix: the weight update against a hand-computed example, the DRO helpers, the weights file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import tempsample_rs as ts
from tempsample_rs.experiments import remix

torch = pytest.importorskip("torch")


def test_weight_update_matches_hand_computation():
    alpha0 = np.array([0.5, 0.3, 0.2])
    # Task 0: excess 0.4 and -0.2 -> clipped 0.4, 0 -> lambda = 0.4 / 1 (one nonzero entry).
    # Task 1: -0.0 and 1.0 -> lambda = 1.0.  Task 2: 0.6 and -0.5 -> lambda = 0.6.
    excess = np.array([0.4, -0.2, 0.0, 1.0, 0.6, -0.5])
    domains = np.array([0, 0, 1, 1, 2, 2])
    # By hand: alpha0 * exp(0.2 * lambda) = [0.5 e^0.08, 0.3 e^0.2, 0.2 e^0.12]
    #        = [0.541644, 0.366421, 0.225499], sum 1.133564 -> [0.477828, 0.323247, 0.198925];
    # then 0.95 * that + 0.05 * alpha0.
    expected = np.array([0.478932446, 0.322084442, 0.198983112])
    got = remix.remix_weight_update(alpha0, alpha0, excess, domains, eta=0.2, smoothing=0.05)
    np.testing.assert_allclose(got, expected, atol=1e-8)
    assert got.sum() == pytest.approx(1.0)
    # The same from the formula, spelled out.
    lam = np.array([0.4, 1.0, 0.6])
    u = alpha0 * np.exp(0.2 * lam)
    np.testing.assert_allclose(got, 0.95 * u / u.sum() + 0.05 * alpha0, atol=1e-12)


def test_per_domain_mean_counts_nonzero_entries_and_empty_domains():
    v = np.array([0.0, 2.0, 0.0, 3.0])
    d = np.array([0, 0, 2, 2])
    # Domain 1 has no samples, domain 2 one nonzero entry; both divide by max(1, count).
    np.testing.assert_allclose(remix.per_domain_mean(v, d, 3), [2.0, 0.0, 3.0])


def test_no_excess_leaves_weights_and_eta_zero_too():
    a0 = np.array([0.7, 0.2, 0.1])
    a = np.array([0.2, 0.5, 0.3])
    got = remix.remix_weight_update(a, a0, -np.ones(3), np.arange(3), eta=0.2, smoothing=0.05)
    np.testing.assert_allclose(got, 0.95 * a + 0.05 * a0)


def test_state_keeps_running_average():
    st = remix.RemixState(np.array([1.0, 1.0]), eta=1.0, smoothing=0.0)
    a1 = st.update(np.array([1.0, 0.0]), np.array([0, 1])).copy()
    a2 = st.update(np.array([0.0, 2.0]), np.array([0, 1])).copy()
    # The reference's avg += (alpha - avg) / (step + 1): the first step replaces alpha0.
    np.testing.assert_allclose(st.average, (a1 + a2) / 2)
    assert st.steps == 2
    np.testing.assert_allclose(a1, [math.e / (math.e + 1), 1 / (math.e + 1)])


def test_update_rejects_bad_arguments():
    with pytest.raises(ts.InvalidArgumentError):
        remix.remix_weight_update([0.5, 0.5], [0.5, 0.5], [1.0], [2])
    with pytest.raises(ts.InvalidArgumentError):
        remix.remix_weight_update([0.5, 0.5], [0.5, 0.5], [1.0], [0], smoothing=2.0)
    with pytest.raises(ts.InvalidWeightsError):
        remix.RemixState(np.array([0.0, 0.0]))


def test_domain_weighted_loss_matches_numpy_and_has_gradient():
    e = torch.tensor([0.5, -0.25, 1.0, 0.0], requires_grad=True)
    d = torch.tensor([0, 0, 1, 1])
    alpha = np.array([0.25, 0.75])
    loss = remix.domain_weighted_loss(e, d, alpha)
    expected = alpha @ remix.per_domain_mean(e.detach().numpy(), d.numpy(), 2)
    assert loss.item() == pytest.approx(expected)
    loss.backward()
    np.testing.assert_allclose(e.grad.numpy(), [0.125, 0.125, 0.75, 0.75])


def test_run_dro_upweights_the_task_the_proxy_lags_on():
    # The reference predicts both tasks perfectly; the proxy starts far off on task 1 only,
    # so task 1's weight must rise above its initial 0.5.
    torch.manual_seed(0)
    x = torch.cat([torch.zeros(8, 1), torch.ones(8, 1)])
    tasks = np.array([0] * 8 + [1] * 8)
    target = torch.zeros(16)

    class Lin(torch.nn.Module):
        def __init__(self, w):
            super().__init__()
            self.w = torch.nn.Parameter(torch.tensor([w]))

        def forward(self, x):
            return (x * self.w).squeeze(1)

    def per_sample(model, batch):
        xb, yb = batch
        return (model(xb) - yb) ** 2

    proxy, ref = Lin(3.0), Lin(0.0)
    opt = torch.optim.SGD(proxy.parameters(), lr=0.01)
    batches = [((x, target), tasks)] * 20
    out = remix.run_dro(proxy, ref, opt, batches, per_sample, [0.5, 0.5], record_every=1)
    assert out.average_alpha[1] > 0.5 > out.average_alpha[0]
    assert out.average_alpha.sum() == pytest.approx(1.0)
    # The average is the mean of the per-step weights (row 0 is the initial alpha).
    np.testing.assert_allclose(out.average_alpha, out.history_alpha[1:].mean(axis=0))
    assert ref.w.item() == 0.0  # the reference is never trained


def test_best_checkpoint_keeps_lowest_validation_loss():
    m = torch.nn.Linear(1, 1)
    best = remix.BestCheckpoint()
    for step, (w, val) in enumerate([(1.0, 0.5), (2.0, 0.2), (3.0, 0.9)]):
        with torch.no_grad():
            m.weight.fill_(w)
        best.update(m, val, step)
    assert best.best_step == 1 and best.best_loss == pytest.approx(0.2)
    best.restore(m)
    assert m.weight.item() == 2.0


def test_discretize_actions_edges_numpy_and_torch_agree():
    a = np.array([-2.0, -1.0, -0.51, 0.0, 0.99, 1.0, 3.0])
    got = remix.discretize_actions(a, 4)
    np.testing.assert_array_equal(got, [0, 0, 0, 2, 3, 3, 3])
    np.testing.assert_array_equal(remix.discretize_actions(torch.tensor(a), 4).numpy(), got)


def test_binned_action_nll_uniform_logits_and_shapes():
    logits = torch.zeros(2, 3, 4, 8)  # batch, horizon, dim, bins
    actions = torch.rand(2, 3, 4) * 2 - 1
    nll = remix.binned_action_nll(logits, actions)
    assert nll.shape == (2,)
    np.testing.assert_allclose(nll.numpy(), 12 * math.log(8), rtol=1e-6)
    mean = remix.binned_action_nll(logits, actions, reduction="mean")
    np.testing.assert_allclose(mean.numpy(), math.log(8), rtol=1e-6)
    with pytest.raises(ts.InvalidArgumentError):
        remix.binned_action_nll(logits, actions[:, :2])


def test_weights_file_round_trip_and_task_mixture(tmp_path):
    path = tmp_path / "w.json"
    remix.save_remix_weights(path, [2.0, 1.0, 1.0], ["a", "b", "c"], config={"eta": 0.2})
    w = remix.load_remix_weights(path)
    np.testing.assert_allclose(w, [0.5, 0.25, 0.25])
    np.testing.assert_allclose(remix.load_remix_weights(path, ["c", "a"]), [1 / 3, 2 / 3])
    np.testing.assert_allclose(ts.TaskMixture.weights(w).probabilities(0.5), w)
    doc = json.loads(path.read_text())
    assert doc["weights"] == {"a": 0.5, "b": 0.25, "c": 0.25} and doc["config"] == {"eta": 0.2}
    with pytest.raises(ts.InvalidArgumentError):
        remix.load_remix_weights(path, ["a", "zzz"])
    path.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ts.InvalidArgumentError):
        remix.load_remix_weights(path)


def test_cli_remix_parity_writes_weights(tmp_path):
    from tempsample_rs.cli import main

    out = tmp_path / "weights.json"
    rc = main(["remix", "parity", "--out", str(out), "--steps", "30", "--batch-size", "64",
               "--eval-every", "10", "--test-per-task", "20"])  # fmt: skip
    assert rc == 0
    w = remix.load_remix_weights(out)
    assert w.shape == (10,) and w.sum() == pytest.approx(1.0) and np.all(w > 0)
    doc = json.loads(out.read_text())
    assert doc["config"]["experiment"] == "parity" and doc["config"]["steps"] == 30
    assert [t["name"] for t in doc["tasks"]] == [f"task_{i}" for i in range(1, 11)]
