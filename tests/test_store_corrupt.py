"""Damaged stores: every kind of damage is a typed exception or a verify problem, never a crash.

The reader runs in a subprocess so that a segfault, SIGBUS or abort shows up as a negative
return code instead of taking the test run down.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tempsample_rs.cli import main as cli_main
from tempsample_rs.store import StoreWriter

FEATURES = {
    "state": {"dtype": "float32", "shape": [3]},
    "pos": {"dtype": "int64", "shape": [2]},
    "flag": {"dtype": "bool", "shape": []},
    "pix": {"dtype": "uint8", "shape": [5]},
}

# Opens, gathers everything (rows and windows), verifies; one JSON line per store.
READER = r"""
import json, sys, traceback
import numpy as np
from tempsample_rs.errors import TempsampleError
from tempsample_rs.store import Store, verify

for path in sys.argv[1:]:
    print(json.dumps({"start": path}), flush=True)
    try:
        s = Store.open(path)
        idx = np.arange(s.num_frames)
        s.gather(idx)
        s.gather(idx, deltas={name: [-2, 0, 1] for name in s.features})
        problems = s.verify()
        print(json.dumps({"path": path, "opened": True, "problems": problems}), flush=True)
    except TempsampleError as exc:
        problems = verify(path)
        print(json.dumps({"path": path, "opened": False, "error": type(exc).__name__,
                          "message": str(exc), "problems": problems}), flush=True)
    except BaseException as exc:  # a PanicException or a stray builtin error is a bug
        bug = {"path": path, "bug": repr(exc), "tb": traceback.format_exc()}
        print(json.dumps(bug), flush=True)
        sys.exit(4)
"""


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    return env


def run_reader(*paths: Path) -> list:
    r = subprocess.run(
        [sys.executable, "-c", READER, *map(str, paths)],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=120,
    )
    lines = [json.loads(x) for x in r.stdout.splitlines() if x.strip()]
    results = [x for x in lines if "start" not in x]
    if r.returncode != 0:
        started = [x["start"] for x in lines if "start" in x]
        pytest.fail(
            f"reader exited with {r.returncode} on {started[-1] if started else '?'}:\n"
            f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
        )
    assert len(results) == len(paths)
    return results


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("corrupt") / "store"
    rng = np.random.default_rng(0)
    with StoreWriter(path, FEATURES, shard_bytes=400, fsync=False) as w:
        for e in range(8):
            n = int(rng.integers(1, 12))
            w.add_episode(
                f"task{e % 3}",
                {
                    "state": rng.standard_normal((n, 3)).astype(np.float32),
                    "pos": rng.integers(-100, 100, (n, 2)),
                    "flag": rng.integers(0, 2, n).astype(bool),
                    "pix": rng.integers(0, 255, (n, 5), dtype=np.uint8),
                },
            )
    assert len(list((path / "shards").iterdir())) >= 3
    return path


def copy(pristine: Path, dest: Path) -> Path:
    shutil.copytree(pristine, dest)
    return dest


def shard(path: Path, i: int = 1) -> Path:
    return path / "shards" / f"shard-{i:06d}.safetensors"


def edit_manifest(path: Path, fn) -> None:
    m = json.loads((path / "manifest.json").read_text())
    fn(m)
    (path / "manifest.json").write_text(json.dumps(m))


def test_pristine_is_clean(pristine):
    (r,) = run_reader(pristine)
    assert r["opened"] and r["problems"] == []


def test_targeted_damage(pristine, tmp_path):
    cases = {}

    def case(name):
        p = copy(pristine, tmp_path / name)
        cases[name] = p
        return p

    p = case("truncated")
    data = shard(p).read_bytes()
    shard(p).write_bytes(data[: len(data) // 2])

    p = case("header_dtype")
    data = shard(p).read_bytes()
    shard(p).write_bytes(data.replace(b'"F32"', b'"F64"', 1))

    p = case("header_length")
    data = bytearray(shard(p).read_bytes())
    data[3] ^= 0x40
    shard(p).write_bytes(bytes(data))

    p = case("header_json")
    data = bytearray(shard(p).read_bytes())
    data[8] = ord("[")
    shard(p).write_bytes(bytes(data))

    p = case("data_flip")
    data = bytearray(shard(p).read_bytes())
    data[-3] ^= 0x01
    shard(p).write_bytes(bytes(data))

    p = case("missing_shard")
    shard(p).unlink()

    p = case("missing_table")
    (p / "episodes.bin").unlink()

    p = case("lies_total_frames")
    edit_manifest(p, lambda m: m["totals"].update(num_frames=m["totals"]["num_frames"] + 1))

    def lie_shard_frames(m):
        m["shards"][1]["num_frames"] += 1
        m["totals"]["num_frames"] += 1

    p = case("lies_shard_frames")
    edit_manifest(p, lie_shard_frames)

    p = case("lies_shape")
    edit_manifest(p, lambda m: m["features"]["pix"].update(shape=[6]))

    p = case("lies_dtype")
    edit_manifest(p, lambda m: m["features"]["pix"].update(dtype="int8"))

    p = case("table_outside_shard")
    table = bytearray((p / "episodes.bin").read_bytes())
    table[24 + 16 : 24 + 24] = (10**6).to_bytes(8, "little")  # episode 0 length
    (p / "episodes.bin").write_bytes(bytes(table))

    p = case("table_magic")
    table = bytearray((p / "episodes.bin").read_bytes())
    table[0] ^= 0xFF
    (p / "episodes.bin").write_bytes(bytes(table))

    p = case("table_entry_flip")
    table = bytearray((p / "episodes.bin").read_bytes())
    table[24 + 24 + 8] ^= 0x01  # episode 1 first row
    (p / "episodes.bin").write_bytes(bytes(table))

    p = case("wrong_version")
    edit_manifest(p, lambda m: m.update(version=4))

    p = case("wrong_format")
    edit_manifest(p, lambda m: m.update(format="webdataset"))

    p = case("manifest_not_json")
    (p / "manifest.json").write_text("{ not json")

    p = case("manifest_missing")
    (p / "manifest.json").unlink()

    results = dict(zip(cases, run_reader(*cases.values())))

    def failed(name, error, *words):
        r = results[name]
        assert not r["opened"], f"{name}: opened a damaged store: {r}"
        assert r["error"] == error, f"{name}: {r}"
        for w in words:
            assert w in r["message"], f"{name}: {w!r} not in {r['message']!r}"
        assert r["problems"], f"{name}: verify() found nothing"

    failed("truncated", "StoreCorruptError", "shard-000001.safetensors", "truncated")
    failed("header_dtype", "StoreCorruptError", "shard-000001", "F64")
    failed("header_length", "StoreCorruptError", "header length")
    failed("header_json", "StoreCorruptError", "JSON")
    failed("missing_shard", "StoreNotFoundError", "shard-000001.safetensors")
    failed("missing_table", "StoreNotFoundError", "episodes.bin")
    failed("lies_total_frames", "StoreFormatError", "totals.num_frames")
    failed("lies_shard_frames", "StoreCorruptError")
    failed("lies_shape", "StoreCorruptError", "pix", "manifest says [10, 6]")
    failed("lies_dtype", "StoreCorruptError", "pix", "I8")
    failed(
        "table_outside_shard", "StoreCorruptError", "episodes.bin", "episode 0", "points at rows"
    )
    failed("table_magic", "StoreCorruptError", "magic")
    failed("table_entry_flip", "StoreCorruptError", "episode 1")
    failed("wrong_version", "StoreFormatError", "version", "4")
    failed("wrong_format", "StoreFormatError", "webdataset")
    failed("manifest_not_json", "StoreFormatError", "manifest.json")
    failed("manifest_missing", "StoreCorruptError", "no manifest.json")

    r = results["data_flip"]
    assert r["opened"], "data damage is for verify, not for the cheap open checks"
    assert len(r["problems"]) == 1 and "checksum" in r["problems"][0]
    assert "shard-000001.safetensors" in r["problems"][0]
    assert cli_main(["verify", str(cases["data_flip"])]) == 1
    assert cli_main(["verify", str(pristine)]) == 0


def _mutate(rng: random.Random, root: Path) -> str:
    files = [root / "manifest.json", root / "episodes.bin", *sorted((root / "shards").iterdir())]
    target = rng.choice(files)
    data = bytearray(target.read_bytes())
    kind = rng.choice(["flip", "flip", "flip_header", "truncate", "append", "delete"])
    rel = target.relative_to(root)
    if kind == "delete":
        target.unlink()
        return f"delete {rel}"
    if kind == "truncate":
        n = rng.randrange(len(data))
        target.write_bytes(bytes(data[:n]))
        return f"truncate {rel} to {n}"
    if kind == "append":
        target.write_bytes(
            bytes(data) + bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        )
        return f"append to {rel}"
    span = min(len(data), 120) if kind == "flip_header" else len(data)
    spots = [rng.randrange(span) for _ in range(rng.randint(1, 4))]
    for i in spots:
        data[i] ^= rng.randint(1, 255)
    target.write_bytes(bytes(data))
    return f"{kind} {rel} at {spots}"


def test_random_damage_never_crashes(pristine, tmp_path):
    rng = random.Random(1234)
    copies, what = [], {}
    for i in range(50):
        p = copy(pristine, tmp_path / f"c{i:02d}")
        what[str(p)] = _mutate(rng, p)
        copies.append(p)
    results = run_reader(*copies)
    undetected = []
    for r in results:
        desc = what[r["path"]]
        if r["opened"] and not r["problems"] and "manifest.json" not in desc:
            # Every byte of the table and the shards is under a checksum.
            undetected.append(desc)
        if not r["opened"]:
            assert r["problems"], f"{desc}: open failed but verify found nothing"
    assert not undetected, undetected
    assert sum(not r["opened"] for r in results) > 10, "the loop should hit open-time checks"
