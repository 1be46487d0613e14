"""Every code block in README.md and docs/ runs, or says why it does not.

Python blocks of one page run in order in one namespace (later blocks use what earlier ones
defined), in a scratch directory. In bash blocks each line that starts with ``tempsample`` runs
as a command there. A block that cannot run here (it needs a dataset on disk, a remote server or
minutes of compute) carries an HTML comment on the line before its fence,
``<!-- doctest: skip: REASON -->``, invisible on the rendered page; the reason names the test that
covers the same calls where there is one. Blocks in other languages (json, diagrams) are prose.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Generated results pages hold no code to run; everything else a user reads is checked.
PAGES = [ROOT / "README.md"] + sorted(p for p in (ROOT / "docs").glob("*.md") if p.is_file())
RUNNABLE = {"python", "bash", "sh", "console"}
SKIP = re.compile(r"<!--\s*doctest:\s*skip:\s*(?P<reason>.+?)\s*-->")


@dataclass
class Block:
    language: str
    code: str
    line: int
    skip_reason: Optional[str]


def code_blocks(path: Path) -> List[Block]:
    blocks, lines = [], path.read_text().splitlines()
    i = 0
    while i < len(lines):
        fence = re.match(r"^```(\w*)", lines[i])
        if not fence:
            i += 1
            continue
        start = i
        body = []
        i += 1
        while i < len(lines) and not lines[i].startswith("```"):
            body.append(lines[i])
            i += 1
        before = lines[start - 1] if start > 0 else ""
        marker = SKIP.search(before)
        blocks.append(
            Block(fence.group(1), "\n".join(body), start + 1, marker and marker.group("reason"))
        )
        i += 1
    return blocks


def shell_commands(code: str) -> List[str]:
    joined = code.replace("\\\n", " ")
    return [line.strip() for line in joined.splitlines() if line.strip().startswith("tempsample ")]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_code_blocks_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__doc_example__"}
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    for block in code_blocks(page):
        if block.language not in RUNNABLE:
            continue
        where = f"{page.relative_to(ROOT)}:{block.line}"
        if block.skip_reason is not None:
            assert len(block.skip_reason) > 10, f"{where}: say why the block does not run"
            continue
        if block.language == "python":
            exec(compile(block.code, where, "exec"), namespace)
            continue
        for command in shell_commands(block.code):
            done = subprocess.run(
                command, shell=True, env=env, capture_output=True, text=True, timeout=300
            )
            assert done.returncode == 0, f"{where}: {command}\n{done.stdout}\n{done.stderr}"


def test_skip_markers_are_parsed():
    # The parser itself: a marker right before a fence skips that block only.
    page = "intro\n<!-- doctest: skip: needs a dataset on disk -->\n```python\nboom()\n```\n"
    page += "```python\nx = 1\n```\n"
    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"doc-{os.getpid()}.md"
    path.write_text(page)
    try:
        first, second = code_blocks(path)
    finally:
        path.unlink()
    assert first.skip_reason == "needs a dataset on disk" and first.code == "boom()"
    assert second.skip_reason is None and second.code == "x = 1" and second.line == 6
