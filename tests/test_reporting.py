"""Sampling reports: realised counts, target shares, coverage, the monitor callback, the CLI."""

from __future__ import annotations

import numpy as np
import pytest
import tempsample_rs as ts
from tempsample_rs.cli import main
from tempsample_rs.reporting import SamplingMonitor, format_report, sampling_report


def make_sampler(replacement=False):
    lengths = np.array([40, 50, 60, 7, 8, 5])
    tasks = np.array([0, 0, 0, 1, 1, 2])
    mix = ts.TaskMixture.temperature(ts.task_sizes(lengths, tasks), "cosine:1:5")
    return ts.IndexSampler(lengths, tasks, mix, 10_000, seed=1, replacement=replacement)


@pytest.mark.parametrize("replacement", [False, True])
def test_report_matches_the_stream(replacement):
    s = make_sampler(replacement)
    r = sampling_report(s, 2000, 5000, ["pick", "drawer", "button"])
    drawn = s.sample_tasks(2000, 3000)
    np.testing.assert_array_equal(r["samples"], np.bincount(drawn, minlength=3))
    np.testing.assert_allclose(r["realised_share"], r["samples"] / 3000)
    expect = np.mean([s.probabilities_at(g) for g in range(2000, 5000)], axis=0)
    np.testing.assert_allclose(r["target_share"], expect, rtol=1e-12)
    np.testing.assert_allclose(r["epochs"], r["samples"] / s.task_frames)
    if not replacement:
        upto = np.bincount(s.sample_tasks(0, 5000), minlength=3)
        np.testing.assert_array_equal(r["frames_seen"], np.minimum(upto, s.task_frames))
    assert "drawer" in format_report(r)
    with pytest.raises(ts.InvalidArgumentError):
        sampling_report(s, 10, 5)


def test_monitor_calls_back_every_n_steps(small_store):
    pytest.importorskip("torch")
    from tempsample_rs.torch import TemperatureSampledDataset

    ds = TemperatureSampledDataset(small_store, "cosine:1:5", batch_size=8, total_steps=30)
    calls = []
    monitor = SamplingMonitor(ds, lambda step, rep: calls.append((step, rep["samples"].sum())), 10)
    for batch in ds:
        monitor.update(int(batch["step"]))
    assert calls == [(10, 80), (20, 80), (30, 80)]


def test_plan_cli_realised(capsys):
    assert main(["plan", "--sizes", "3000,50,50", "--steps", "100", "--realised"]) == 0
    out = capsys.readouterr().out
    assert "realised" in out and "samples [0, 2560)" in out
    assert main(["plan", "--sizes", "3000,x"]) == 1
    assert "--sizes" in capsys.readouterr().err
