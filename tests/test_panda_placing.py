"""Smoke tests of the placing suite of ``tempsample experiment panda`` and its calibration search.

Tiny on purpose (one high- and one low-resource placing task, 1-2 demos, a few training steps,
1-2 episodes per task): they check the pipeline (per-seed demo slices, segments with held-out
losses and curve evaluations, the page, the calibration search's order and stop rule), not the
success rates.
"""

from __future__ import annotations

import json

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("torch")
pytest.importorskip("matplotlib")
pytest.importorskip("scipy")

import tempsample_rs as ts  # noqa: E402
from tempsample_rs.cli import main  # noqa: E402
from tempsample_rs.experiments import panda  # noqa: E402

TINY = [
    "--tasks", "pick_place_bin,stack_on_puck", "--demos-high", "2", "--demos-low", "1",
    "--steps", "8", "--batch-size", "16", "--hidden", "32", "--layers", "1", "--episodes", "2",
    "--workers", "1", "--quiet",
]  # fmt: skip


@pytest.fixture(scope="module")
def placing(tmp_path_factory):
    root = tmp_path_factory.mktemp("placing")
    argv = [
        *TINY, "--samplers", "random,cosine_warm", "--seeds", "0,1", "--val-demos", "1",
        "--val-every", "4", "--curve-points", "0.5", "--curve-episodes", "1",
        "--out", str(root / "docs"), "--cache-dir", str(root / "cache"),
    ]  # fmt: skip
    assert main(["experiment", "panda", *argv]) == 0
    return root, argv


def test_seed_demo_files_slices_the_low_resource_pool():
    files = [f"/d/pick_place_bin_seed{s:07d}.mcap" for s in range(3)]
    files += [f"/d/stack_on_puck_seed{s:07d}.mcap" for s in (0, 2, 3, 5, 6, 7)]
    config = panda.PandaConfig(
        tasks=("pick_place_bin", "stack_on_puck"),
        low_tasks=("stack_on_puck",),
        demos_high=3,
        demos_low=2,
        seeds=(0, 1, 2),
    )
    assert config.demo_counts() == {"pick_place_bin": 3, "stack_on_puck": 6}
    slices = [panda.seed_demo_files(files, config, s) for s in (0, 1, 2)]
    lows = [[f for f in part if "stack" in f] for part in slices]
    assert [len(x) for x in lows] == [2, 2, 2]
    assert lows[1] == ["/d/stack_on_puck_seed0000003.mcap", "/d/stack_on_puck_seed0000005.mcap"]
    assert not set(lows[0]) & set(lows[1]) and not set(lows[1]) & set(lows[2])
    assert all(sum("pick_place_bin" in f for f in part) == 3 for part in slices)
    with pytest.raises(ts.InvalidArgumentError, match="seed 3 needs stack_on_puck demos 6..7"):
        panda.seed_demo_files(files, config, 3)
    shared = panda.suite_config("v1")
    assert not shared.disjoint_low and shared.lr_schedule == "cosine"


def test_placing_page_runs_and_records(placing):
    root, _ = placing
    page = (root / "docs" / "panda.md").read_text()
    assert "tempsample experiment panda --tasks pick_place_bin,stack_on_puck" in page
    for section in ("## Calibration", "## Paired endpoints", "exact sign-flip p", "## Curves"):
        assert section in page
    assert "random / tau 5 / cosine warming rest on 2 seeds (full protocol: 6)" in page
    assert "constant after a 100-step warm-up" in page
    assert (root / "docs" / "panda-curves.png").stat().st_size > 1000
    records = [json.loads(p.read_text()) for p in (root / "cache" / "runs").glob("*_seed*.json")]
    assert len(records) == 4
    rec = next(r for r in records if r["sampler"] == "random" and r["seed"] == 1)
    assert rec["val_loss"]["steps"] == [4, 8]
    assert set(rec["val_loss"]["tasks"]) == {"pick_place_bin", "stack_on_puck"}
    assert all(v > 0 for v in rec["val_loss"]["tasks"]["stack_on_puck"])
    assert rec["curve"]["steps"] == [4]
    assert rec["curve"]["per_task"][0]["stack_on_puck"]["episodes"] == 1
    assert len(rec["per_task"]["stack_on_puck"]["outcomes"]) == 2
    # Seeds train on different low-resource demos: two stores with different frame counts.
    stores = {r["store"] for r in records}
    assert len(stores) == 2
    assert not list((root / "cache" / "runs").glob("*.partial.json"))


def test_calibration_stops_at_the_first_setting_that_passes(placing, monkeypatch):
    root, _ = placing
    cache = root / "cache"
    base = panda.config_from_args(
        _args(
            [
                "--tasks",
                "stack_on_puck",
                "--demos-high",
                "2",
                "--steps",
                "8",
                "--batch-size",
                "16",
                "--hidden",
                "32",
                "--layers",
                "1",
                "--episodes",
                "1",
                "--curve-points",
                "",
                "--val-demos",
                "0",
                "--seeds",
                "0",
            ]
        )  # fmt: skip
    )
    kw = {"workers": 1, "progress": False, "report_only": False}
    cal = panda.run_calibration(base, cache, (1, 2), (4, 8), **kw)
    # Untrained policies never succeed: every setting is tried, in order, and none passes.
    assert [(t["steps"], t["demos_low"]) for t in cal["tried"]] == [(4, 1), (4, 2), (8, 1), (8, 2)]
    assert cal["chosen"] is None and cal["tried"][0]["gate"]["passed"] is False
    monkeypatch.setattr(panda, "GATE_TAU5_MIN", 0.0)
    monkeypatch.setattr(panda, "GATE_RANDOM_MAX", 1.0)
    cal = panda.run_calibration(base, cache, (1, 2), (4, 8), **kw)
    assert len(cal["tried"]) == 1 and cal["chosen"] == {"demos_low": 1, "steps": 4}
    assert panda.load_calibration(cache, base)["chosen"] == cal["chosen"]


def _args(argv):
    import argparse

    parser = argparse.ArgumentParser()
    panda.add_parser(parser.add_subparsers())
    return parser.parse_args(["panda", *argv])
