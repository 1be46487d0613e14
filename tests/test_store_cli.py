"""``tempsample inspect`` and ``tempsample verify``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from tempsample_rs.cli import main
from tempsample_rs.store import StoreWriter


@pytest.fixture()
def store(tmp_path):
    path = tmp_path / "s"
    spec = {
        "observation.state": {"dtype": "float32", "shape": [7]},
        "action": {"dtype": "int16", "shape": [2]},
    }
    with StoreWriter(path, spec, shard_bytes=2000, fsync=False) as w:
        for task, n in [("pick", 40), ("place", 10), ("pick", 20), ("push", 5)]:
            w.add_episode(
                task,
                {
                    "observation.state": np.zeros((n, 7), np.float32),
                    "action": np.zeros((n, 2), np.int16),
                },
                instruction=f"{task} the cube" if task != "push" else None,
            )
    return path


def test_inspect_table(store, capsys):
    assert main(["inspect", str(store)]) == 0
    out = capsys.readouterr().out
    assert "frames   75" in out and "episodes 4" in out and "tasks 3" in out
    lines = {
        line.split()[1]: line
        for line in out.splitlines()
        if line.strip().startswith(("0 ", "1 ", "2 "))
    }
    assert (
        "2" in lines["pick"].split() and "60" in lines["pick"].split() and "80.00%" in lines["pick"]
    )
    assert "pick the cube" in lines["pick"]
    assert "13.33%" in lines["place"] and "6.67%" in lines["push"]
    assert "imbalance (max/min frames per task): 12.00" in out
    assert "observation.state" in out and "float32" in out and "28 B/frame" in out
    assert "shards/shard-000000.safetensors" in out


def test_inspect_json(store, capsys):
    assert main(["inspect", "--json", str(store)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert [t["frames"] for t in info["tasks"]] == [60, 10, 5]
    assert [t["episodes"] for t in info["tasks"]] == [2, 1, 1]
    assert info["imbalance_ratio"] == 12.0
    assert info["num_shards"] == len(info["shards"]) >= 2
    assert info["features"]["action"] == {"dtype": "int16", "shape": [2], "row_bytes": 4}


def test_verify_ok_and_failed(store, capsys):
    assert main(["verify", str(store)]) == 0
    assert capsys.readouterr().out.startswith("OK")
    shard = store / "shards" / "shard-000000.safetensors"
    data = bytearray(shard.read_bytes())
    data[-1] ^= 0xFF
    shard.write_bytes(bytes(data))
    assert main(["verify", str(store)]) == 1
    err = capsys.readouterr().err
    assert "FAILED" in err and "checksum" in err and "shard-000000.safetensors" in err
    assert main(["verify", "--json", str(store)]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] is False and len(report["problems"]) == 1


def test_verify_and_inspect_missing(tmp_path, capsys):
    assert main(["verify", str(tmp_path / "nope")]) == 1
    assert "not found" in capsys.readouterr().err
    assert main(["inspect", str(tmp_path / "nope")]) == 1
    assert "not found" in capsys.readouterr().err


def test_inspect_and_verify_empty_store(tmp_path, capsys):
    path = tmp_path / "empty"
    with StoreWriter(path, {"x": {"dtype": "int8", "shape": []}}, allow_empty=True, fsync=False):
        pass
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "frames   0" in out and "imbalance (max/min frames per task): n/a" in out
    assert main(["verify", str(path)]) == 0
