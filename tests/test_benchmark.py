"""Smoke test of the sampler benchmark (tempsample bench): it runs every baseline and ours."""

from __future__ import annotations

from tempsample_rs import benchmark


def test_sampler_benchmark_runs_baselines_and_ours(capsys):
    benchmark.main(["--min-frames", "1e3", "--max-frames", "1e4", "--draws", "20000"])
    out = capsys.readouterr().out
    for column in ("numpy_choice", "torch_multinomial", "numpy_two_level", "ours_full_norepl_1t"):
        assert column in out
    assert "ratios (baseline / ours_full_repl_1t)" in out
    rows = [line for line in out.splitlines() if line.startswith("| 1e+0")]
    assert len(rows) == 2
    # Every cell of both rows holds a number (no baseline silently skipped at these sizes).
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert all(c.replace(".", "", 1).replace("e+", "").isdigit() for c in cells), row
