"""Sparse parity: the data generator, the sampler wiring, the metrics, and CLI smoke runs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tempsample_rs as ts
from tempsample_rs.experiments import parity

torch = pytest.importorskip("torch")

# Upper 0.1% point of chi-square with 9 degrees of freedom (10 tasks).
CHI2_9_999 = 27.877

TINY = ["--steps", "40", "--batch-size", "64", "--eval-every", "10", "--test-per-task", "20"]


def _chi2(counts: np.ndarray, p: np.ndarray) -> float:
    expected = counts.sum() * p
    return float(((counts - expected) ** 2 / expected).sum())


@pytest.fixture(scope="module")
def problem():
    return parity.ParityProblem(parity.ParityConfig(steps=100, batch_size=100), seed=3)


def test_subsets_are_disjoint_and_in_range(problem):
    cfg = problem.config
    flat = problem.subsets.reshape(-1)
    assert problem.subsets.shape == (cfg.num_tasks, cfg.k)
    assert len(set(flat.tolist())) == flat.size  # disjoint
    assert flat.min() >= 0 and flat.max() < cfg.n_bits
    other = parity.ParityProblem(cfg, seed=4)
    assert not np.array_equal(other.subsets, problem.subsets)


def test_labels_are_xor_of_the_tasks_bits(problem):
    rng = np.random.default_rng(0)
    idx = rng.integers(0, problem.sizes.sum(), 2000)
    tasks = rng.integers(0, problem.config.num_tasks, 2000)
    x, y = problem.batch(idx, tasks)
    bits = problem.bits(idx)
    for i in range(idx.size):
        xor = 0
        for b in problem.subsets[tasks[i]]:
            xor ^= int(bits[i, b])
        assert y[i] == xor
    # Input: bits as -1/+1 then the one-hot task id.
    assert x.shape == (2000, 60) and x.dtype == np.float32
    np.testing.assert_array_equal(x[:, :50], bits * 2.0 - 1.0)
    np.testing.assert_array_equal(x[:, 50:].argmax(axis=1), tasks)
    np.testing.assert_array_equal(x[:, 50:].sum(axis=1), 1.0)
    # Balanced labels and bits (about half ones).
    assert abs(y.mean() - 0.5) < 0.05 and abs(bits.mean() - 0.5) < 0.01


def test_items_are_a_pure_function_and_streams_differ(problem):
    idx = np.array([0, 5, 12345, 10**9])
    np.testing.assert_array_equal(problem.bits(idx), problem.bits(idx))
    np.testing.assert_array_equal(problem.bits(idx)[2], problem.bits(np.array([12345]))[0])
    assert not np.array_equal(problem.bits(idx, 1), problem.bits(idx, 2))
    xt, yt, tt = problem.test_set()
    assert np.array_equal(np.bincount(tt), [problem.config.test_per_task] * 10)


def test_zipf_sizes_follow_the_power_law():
    sizes = parity.zipf_task_sizes(10, 1.5, 10**7)
    p = np.arange(1, 11) ** -1.5
    np.testing.assert_allclose(sizes / sizes.sum(), p / p.sum(), rtol=1e-4)


@pytest.mark.parametrize("sampler", ["random", "fixed5", "uniform"])
def test_batch_task_frequencies_follow_the_sampler(problem, sampler):
    mixture = parity.build_mixture(sampler, problem.sizes)
    smp = ts.IndexSampler(problem.episode_lengths, problem.episode_tasks, mixture, 200_000, seed=1)
    p = mixture.probabilities(0.0)
    counts = np.zeros(10)
    for j in range(200):  # the training loop's batches
        s = smp.sample(j * 1000, 1000)
        counts += np.bincount(s["task_index"], minlength=10)
        # The pool item is inside its task's episode of the pool.
        starts = np.concatenate([[0], np.cumsum(problem.sizes)[:-1]])
        assert np.all(s["index"] - starts[s["task_index"]] < problem.sizes[s["task_index"]])
    assert _chi2(counts, p) < CHI2_9_999


def test_training_run_draws_tasks_from_the_sampler():
    cfg = parity.ParityConfig(steps=30, batch_size=200, eval_every=10, test_per_task=20)
    prob = parity.ParityProblem(cfg, seed=0)
    res, best = parity.train_run(prob, "fixed5", seed=0, keep_best_validation=True)
    p = parity.build_mixture("fixed5", prob.sizes).probabilities(0.0)
    assert _chi2(res.task_fraction * cfg.total_samples, p) < CHI2_9_999
    assert res.steps == [0, 10, 20, 30] and res.test_acc.shape == (4, 10)
    assert best is not None and best.best_step in res.steps


def test_steps_to_accuracy_and_intervals():
    acc = np.array([[0.5, 0.5], [0.96, 0.5], [0.97, 0.9]])
    r = parity.RunResult("x", 0, [0, 10, 20], acc, acc, np.ones(2) / 2, 0.0)
    out = parity.steps_to_accuracy(r, 0.95)
    assert out[0] == 10 and np.isnan(out[1])
    mean, half, n = parity.mean_ci([1.0, 2.0, 3.0, np.nan])
    assert (mean, n) == (2.0, 3) and half == pytest.approx(4.303 / np.sqrt(3), rel=1e-3)
    # 31 values: df = 30, t = 2.042 (not the normal quantile 1.96).
    values = np.arange(31.0)
    _, half, _ = parity.mean_ci(values)
    assert half == pytest.approx(2.0423 * values.std(ddof=1) / np.sqrt(31), rel=1e-4)


def test_unknown_sampler_is_an_error():
    with pytest.raises(ts.InvalidArgumentError):
        parity.build_mixture("nope", np.array([1, 2]))
    mix = parity.build_mixture("temp:cosine:1:3", np.array([100, 10]))
    assert mix.probabilities(1.0)[1] > mix.probabilities(0.0)[1]


def test_cli_parity_main_then_ablation(tmp_path):
    from tempsample_rs.cli import main

    out = tmp_path / "results"
    cache = tmp_path / "cache"
    args = ["experiment", "parity", *TINY, "--out", str(out), "--cache-dir", str(cache), "--quiet"]
    assert main([*args, "--seeds", "0", "1", "--samplers", "random", "fixed5", "remix"]) == 0
    page = (out / "parity.md").read_text()
    assert "## Samplers compared" in page and "ReMix" in page and "fixed tau = 5" in page
    assert "tempsample experiment parity --steps 40" in page
    for png in ("parity_accuracy.png", "parity_loss.png", "parity_remix_alpha.png"):
        assert (out / png).stat().st_size > 0
    assert len(list(cache.glob("*remix_weights_seed*.json"))) == 2
    runs = json.loads((cache / "main_runs.json").read_text())["runs"]
    assert set(runs) == {"random", "fixed5", "remix"} and len(runs["remix"]) == 2

    ablation = ["--seeds", "0", "--samplers", "cosine_warm", "linear_decay", "--ablation"]
    assert main([*args, *ablation]) == 0
    page = (out / "parity.md").read_text()
    assert page.index("## Samplers compared") < page.index("## Schedule ablation")
    assert "Warming (1 -> 5)" in page and "Low-resource" in page and "best first" in page
    # Re-running a section replaces it (cached runs make it quick).
    assert main([*args, "--seeds", "0", "1", "--samplers", "random", "fixed5", "remix"]) == 0
    assert (out / "parity.md").read_text().count("## Samplers compared") == 1


def test_cli_experiment_without_name_prints_help(capsys):
    from tempsample_rs.cli import main

    assert main(["experiment"]) == 2
    assert "parity" in capsys.readouterr().out


def test_run_cache_is_keyed_on_the_sampler_format(monkeypatch):
    """A new sample stream (SAMPLER_FORMAT) must not reuse runs trained on the old one."""
    cfg = parity.ParityConfig(steps=30)
    before = cfg.fingerprint()
    monkeypatch.setattr(ts, "SAMPLER_FORMAT", ts.SAMPLER_FORMAT + 1)
    assert cfg.fingerprint() != before
