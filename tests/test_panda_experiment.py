"""End-to-end smoke tests of the Panda experiment, ``tempsample demo`` and ``tempsample sim``.

Tiny on purpose (2 low-resource tasks, 2 demos each, a few training steps, 1 episode per task):
they check that record -> ingest -> train -> evaluate -> page runs through the CLI entry and that
the cache is reused, not what success rates come out.
"""

from __future__ import annotations

import argparse
import importlib.util
import json

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("torch")
pytest.importorskip("matplotlib")

import tempsample_rs as ts  # noqa: E402
from tempsample_rs.cli import main  # noqa: E402
from tempsample_rs.experiments import panda  # noqa: E402

TINY = [
    "--tasks", "press_button,open_drawer", "--demos-low", "2", "--samplers", "random,cosine_warm",
    "--seeds", "0", "--steps", "6", "--batch-size", "16", "--hidden", "32", "--layers", "1",
    "--episodes", "1", "--workers", "1", "--quiet",
]  # fmt: skip


V1 = ["--suite", "v1", *TINY]


def _experiment(argv):
    """``tempsample experiment panda ...`` through the CLI when the shared ``experiment`` command
    is in the tree; otherwise through this module's own ``add_parser`` (same function)."""
    if importlib.util.find_spec("tempsample_rs.commands.experiment") is not None:
        return main(["experiment", "panda", *argv])
    parser = argparse.ArgumentParser()
    panda.add_parser(parser.add_subparsers())
    args = parser.parse_args(["panda", *argv])
    return args.func(args)


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    root = tmp_path_factory.mktemp("panda")
    argv = [*V1, "--out", str(root / "docs"), "--cache-dir", str(root / "cache")]
    assert _experiment(argv) == 0
    return root, argv


def test_experiment_writes_page_plot_and_runs(experiment, capsys):
    root, _ = experiment
    page = (root / "docs" / "panda-v1.md").read_text()
    assert "tempsample experiment panda --suite v1 --tasks press_button,open_drawer" in page
    assert "| random | " in page and "| cosine_warm | " in page
    assert "Wilson 95%" in page and "low mean" in page
    assert (root / "docs" / "panda-v1.png").stat().st_size > 1000
    runs = sorted((root / "cache" / "runs").glob("*_seed*.json"))
    assert len(runs) == 2
    record = json.loads(runs[0].read_text())
    assert set(record["per_task"]) == {"press_button", "open_drawer"}
    assert record["per_task"]["press_button"]["episodes"] == 1
    store = ts.Store.open(next((root / "cache" / "stores").iterdir()))
    assert sorted(store.task_names) == ["open_drawer", "press_button"]
    assert store.num_episodes == 4


def test_rerun_reuses_cached_runs(experiment, capsys):
    root, argv = experiment
    before = {p.name: p.stat().st_mtime_ns for p in (root / "cache" / "runs").glob("*_seed*")}
    assert _experiment(argv) == 0
    after = {p.name: p.stat().st_mtime_ns for p in (root / "cache" / "runs").glob("*_seed*")}
    assert before == after
    page = (root / "docs" / "panda-v1.md").read_text()
    assert "2 reused from the cache; the invocation that trained the last 2 of them took" in page


def test_sim_eval_prints_per_task_success(experiment, capsys):
    root, _ = experiment
    ckpt = sorted((root / "cache" / "runs").glob("random_seed0_*.pt"))[0]
    rc = main(["sim", "eval", "--policy", str(ckpt), "--episodes", "1", "--tasks",
               "press_button", "--workers", "1"])  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out
    assert "press_button" in out and "95% interval" in out
    assert main(["sim", "eval", "--policy", str(ckpt), "--tasks", "push_puck"]) == 1


def test_demo_runs_through_the_cli(tmp_path, capsys):
    argv = ["demo", *TINY, "--tasks", "press_button", "--out", str(tmp_path / "demo")]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "success rate (%) per task" in out and "cosine_warm" in out
    assert (tmp_path / "demo" / "results.md").exists()


def test_sim_record_and_demo_spec_errors(tmp_path, capsys):
    assert (
        main(["sim", "record", "--demos", "press_button=1", "--out", str(tmp_path), "--quiet"]) == 0
    )
    assert len(list(tmp_path.glob("press_button_seed*.mcap"))) == 1
    assert main(["sim", "record", "--demos", "press_button", "--out", str(tmp_path)]) == 1
    assert "TASK=COUNT" in capsys.readouterr().err


def test_wilson_interval_and_bad_sampler():
    lo, hi = panda.wilson_interval(0, 20)
    assert lo == 0.0 and 0.16 < hi < 0.17
    lo, hi = panda.wilson_interval(10, 20)
    assert abs((lo + hi) / 2 - 0.5) < 1e-9 and 0.29 < lo < 0.30
    with pytest.raises(ts.InvalidArgumentError, match="unknown sampler"):
        panda.PandaConfig(samplers=("nope",)).validate()


def test_report_only_never_trains(experiment, tmp_path, capsys):
    root, argv = experiment
    assert _experiment([*argv, "--report-only"]) == 0
    missing = [*argv, "--report-only", "--samplers", "uniform"]
    assert _run_expect_error(missing, "no finished run")
    assert not list((root / "cache" / "runs").glob("uniform_*"))


def _run_expect_error(argv, match):
    with pytest.raises(ts.InvalidArgumentError, match=match):
        parser = argparse.ArgumentParser()
        panda.add_parser(parser.add_subparsers())
        args = parser.parse_args(["panda", *argv])
        args.func(args)
    return True


def test_remix_sampler_learns_weights_and_reports_them(experiment):
    root, argv = experiment
    i = argv.index("--samplers")
    argv = [
        *argv[:i],
        "--samplers",
        "random,remix",
        *argv[i + 2 :],
        "--remix-bins",
        "8",
        "--remix-steps",
        "6",
    ]
    assert _experiment(argv) == 0
    page = (root / "docs" / "panda-v1.md").read_text()
    assert "| remix | " in page and "### ReMix" in page and "low-resource share" in page
    assert "--samplers random,remix" in page and "--remix-bins 8" in page
    records = [
        json.loads(p.read_text()) for p in (root / "cache" / "runs").glob("remix_seed*.json")
    ]
    assert len(records) == 1
    rec = records[0]
    weights = rec["remix"]["weights"]
    assert set(weights) == {"press_button", "open_drawer"}
    assert sum(weights.values()) == pytest.approx(1.0)
    assert rec["mixture"].startswith("weights:")
    files = list((root / "cache" / "runs" / "remix_weights").glob("seed0_*.json"))
    assert len(files) == 1
    from tempsample_rs.experiments.remix import load_remix_weights

    w = load_remix_weights(files[0], ["press_button", "open_drawer"])
    assert w.tolist() == pytest.approx([weights["press_button"], weights["open_drawer"]])


def test_runs_of_another_sampler_format_are_not_reused(experiment, tmp_path, monkeypatch):
    """A new sample stream gives other runs: the run cache is keyed on SAMPLER_FORMAT."""
    import shutil

    root, argv = experiment
    cache = tmp_path / "cache"
    shutil.copytree(root / "cache", cache)
    argv = [*V1, "--out", str(tmp_path / "docs"), "--cache-dir", str(cache)]
    before = set((cache / "runs").glob("*_seed*.json"))
    monkeypatch.setattr(panda, "SAMPLER_FORMAT", panda.SAMPLER_FORMAT + 1)
    assert _experiment(argv) == 0
    # Both samplers trained again, under new keys.
    assert len(set((cache / "runs").glob("*_seed*.json")) - before) == 2
