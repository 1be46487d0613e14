"""The examples run, checkpoint and resume."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def run(*args):
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / "train_bc.py"), *args],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


def test_train_bc_checkpoints_and_resumes(tmp_path):
    common = ["--out", str(tmp_path), "--steps", "40", "--checkpoint-every", "10"]
    out = run(*common, "--stop-after", "20", "--workers", "0")
    assert "step    20" in out and "step    30" not in out
    assert (tmp_path / "checkpoint.pt").exists()
    again = run(*common)
    assert "resumed at step 20" in again and "step    40" in again
    assert "step    10" not in again
