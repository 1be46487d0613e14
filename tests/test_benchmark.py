"""Smoke test of the sampler benchmark (tempsample bench): it runs every baseline and ours."""

from __future__ import annotations

from tempsample_rs import benchmark


def test_sampler_benchmark_runs_baselines_and_ours(capsys):
    benchmark.main(["--min-frames", "1e3", "--max-frames", "1e4", "--draws", "20000"])
    out = capsys.readouterr().out
    columns = ("numpy_choice", "torch_multinomial", "numpy_two_level", "numpy_pcg64_raw")
    for column in (*columns, "ours_full_norepl_1t"):
        assert column in out
    assert "ratios (baseline / ours_full_repl_1t)" in out
    rows = [line for line in out.splitlines() if line.startswith("| 1e+0")]
    assert len(rows) == 2
    # Every cell of both rows holds a number (no baseline silently skipped at these sizes).
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert all(c.replace(".", "", 1).replace("e+", "").isdigit() for c in cells), row


def test_engine_ab_runs_both_sides(capsys):
    """The A/B script times both builds (here the same one) on every cell."""
    import importlib.util
    from pathlib import Path

    import tempsample_rs

    script = Path(__file__).parent.parent / "benchmarks" / "bench_engine_ab.py"
    spec = importlib.util.spec_from_file_location("bench_engine_ab", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    here = str(Path(tempsample_rs.__file__).parent.parent)
    args = ["--a", here, "--b", here, "--frames", "1e4", "--episodes", "100", "--rounds", "1"]
    assert module.main(args) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ")]
    cells = {row.split("|")[1].strip() for row in rows[1:]}
    assert cells == {"repl", "repl_out", "norepl", "norepl_out"}
