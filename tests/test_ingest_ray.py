"""examples/ingest_ray.py on a local Ray instance equals a single-process ingest."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import tempsample_rs as ts
from tempsample_rs.ingest import combine
from tempsample_rs.ingest.rlds import RLDSReader

pytest.importorskip("ray", reason="Ray is not installed (pip install 'tempsample_rs[distributed]')")

from test_assemble import assert_same_store  # noqa: E402
from test_ingest_parallel import RLDS_SHARDS, assert_same_sidecars  # noqa: E402
from test_ingest_rlds import make_rlds  # noqa: E402

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "ingest_ray.py"


def test_ingest_ray_example_equals_single_process(tmp_path):
    src = make_rlds(tmp_path / "bridge", shards=RLDS_SHARDS)
    out = tmp_path / "ray"
    proc = subprocess.run(
        [
            sys.executable,
            str(EXAMPLE),
            "rlds",
            str(src),
            "--out",
            str(out),
            "--num-cpus",
            "2",
            "--unit-mib",
            "0.0000001",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "3 units on Ray (2 CPUs)" in proc.stdout
    combine.ingest_sources([RLDSReader(src)], tmp_path / "single", progress=False)
    a, b = ts.Store.open(tmp_path / "single"), ts.Store.open(out)
    assert_same_store(a, b)
    assert_same_sidecars(a, b)
    assert not (tmp_path / "ray.parts").exists()
