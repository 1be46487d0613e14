"""Hostile inputs II: declared sizes, non-regular files, deep JSON, signed checksums.

Readers that could abort, allocate without bound or block run in a subprocess with an address
space limit and a timeout, so a regression fails the test instead of the test run.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from tempsample_rs.errors import StoreCorruptError, StoreFormatError
from tempsample_rs.store import Store, StoreWriter, verify

SPEC = {"state": {"dtype": "float32", "shape": [3]}}
# The child's address-space limit: far below what an unchecked declared size would allocate.
CHILD_MEMORY = 3 << 30


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    return env


def _write(path: Path) -> Path:
    rng = np.random.default_rng(0)
    with StoreWriter(path, SPEC, shard_bytes=64, fsync=False) as w:
        for e in range(4):
            w.add_episode(["a", "b"][e % 2], {"state": rng.normal(size=(3 + e, 3)).astype("f4")})
    return path


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return _write(tmp_path_factory.mktemp("hard_input") / "store")


@pytest.fixture
def store(pristine, tmp_path) -> Path:
    dst = tmp_path / "store"
    shutil.copytree(pristine, dst, symlinks=True)
    return dst


def _edit(path: Path, fn) -> None:
    m = json.loads((path / "manifest.json").read_text())
    fn(m)
    (path / "manifest.json").write_text(json.dumps(m))


def run_child(code: str, *args: str, timeout: float = 60) -> dict:
    """Runs `code` in a child with a memory limit; its last stdout line is a JSON result."""
    prelude = textwrap.dedent(
        f"""
        import json, resource, sys
        resource.setrlimit(resource.RLIMIT_AS, ({CHILD_MEMORY}, {CHILD_MEMORY}))
        """
    )
    try:
        r = subprocess.run(
            [sys.executable, "-c", prelude + textwrap.dedent(code), *args],
            capture_output=True,
            text=True,
            env=_env(),
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"the reader hung for {timeout} s")
    assert r.returncode == 0, (
        f"child exited with {r.returncode}:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    )
    return json.loads(r.stdout.strip().splitlines()[-1])


OPEN_CHILD = """
from tempsample_rs.errors import TempsampleError
from tempsample_rs.store import Store
try:
    s = Store.open(sys.argv[1])
    s.stats
    print(json.dumps({"opened": True}))
except TempsampleError as e:
    print(json.dumps({"opened": False, "error": type(e).__name__, "message": str(e)}))
"""


# -- sizes a file declares never size an allocation by themselves -------------------------------


def test_sparse_episode_table_declaring_four_billion_episodes(store):
    n = (1 << 32) - 1  # the most a manifest may declare
    table = store / "episodes.bin"
    head = table.read_bytes()[:16] + n.to_bytes(8, "little")
    with open(table, "wb") as f:  # sparse: the header, then a hole of 103 GB of zeros
        f.write(head)
        f.truncate(24 + 24 * n)

    def lie(m):
        m["episodes"]["num_episodes"] = m["totals"]["num_episodes"] = n
        m["episodes"]["num_bytes"] = 24 + 24 * n

    _edit(store, lie)
    out = run_child(OPEN_CHILD, str(store))
    assert out["error"] == "StoreCorruptError", out
    assert "episodes.bin" in out["message"] and "episode 0 has" in out["message"], out


def test_sparse_stats_declaring_64_gib(store):
    stats = store / "stats.json"
    size = 64 << 30
    with open(stats, "r+b") as f:
        f.truncate(size)
    _edit(store, lambda m: m["stats"].update(num_bytes=size))
    out = run_child(OPEN_CHILD, str(store))
    assert out["error"] == "StoreCorruptError", out
    assert "stats.json" in out["message"] and str(size) in out["message"], out


# -- a FIFO (or any non-regular file) in place of a store file is refused, never opened ----------


@pytest.mark.parametrize("name", ["manifest.json", "episodes.bin", "stats.json", "shard"])
def test_fifo_in_place_of_a_store_file(store, name):
    path = sorted((store / "shards").iterdir())[1] if name == "shard" else store / name
    path.unlink()
    os.mkfifo(path)
    opened = run_child(OPEN_CHILD, str(store), timeout=30)
    checked = run_child(
        "from tempsample_rs.store import verify\n"
        "print(json.dumps({'problems': verify(sys.argv[1])}))",
        str(store),
        timeout=30,
    )
    assert opened["opened"] is False and opened["error"] in (
        "StoreCorruptError",
        "StoreFormatError",
    ), opened
    assert path.name in opened["message"] and "FIFO" in opened["message"], opened
    assert any("FIFO" in p for p in checked["problems"]), checked


def test_directory_in_place_of_a_shard(store):
    shard = sorted((store / "shards").iterdir())[0]
    shard.unlink()
    shard.mkdir()
    with pytest.raises(StoreCorruptError, match=f"{shard.name}.*directory, not a regular file"):
        Store.open(store)


# -- checksum strings --------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["+123456789abcdef", "-123456789abcdef", " 123456789abcdef"])
def test_signed_checksum_strings_are_refused(store, value):
    _edit(store, lambda m: m["shards"][0].update(xxh3_64=value))
    with pytest.raises(StoreFormatError, match="not 16 hex digits"):
        Store.open(store)
    assert len(verify(store)) == 1
