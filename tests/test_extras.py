"""Optional dependencies: a missing one names the extra that installs it."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from tempsample_rs.errors import MissingExtraError, TempsampleError
from tempsample_rs.extras import EXTRA_OF, require

ROOT = Path(__file__).resolve().parents[1]


def test_every_mapped_extra_exists_and_lists_its_package():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    for module, extra in EXTRA_OF.items():
        assert extra in extras, f"{module} maps to missing extra {extra!r}"
        names = [re.split("[<>=]", req)[0].replace("-", "_") for req in extras[extra]]
        assert any(module.split("_")[0] in name for name in names), (module, extra, names)


def test_missing_package_names_the_extra():
    # A subprocess where importing pyarrow fails as it does when it is not installed.
    code = (
        "import sys; sys.modules['pyarrow'] = None\n"
        "from tempsample_rs.extras import require\n"
        "from tempsample_rs.errors import MissingExtraError\n"
        "try:\n"
        "    require('pyarrow', 'reading LeRobot datasets')\n"
        "except MissingExtraError as e:\n"
        "    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "pip install 'tempsample_rs[lerobot]'" in out.stdout
    assert "reading LeRobot datasets" in out.stdout


def test_missing_extra_error_is_typed():
    assert issubclass(MissingExtraError, TempsampleError)
    assert issubclass(MissingExtraError, ImportError)
    with pytest.raises(MissingExtraError, match="pip install no_such_module_xyz"):
        require("no_such_module_xyz", "a test")


def test_lerobot_import_without_pyarrow_names_the_extra(tmp_path):
    code = (
        "import sys; sys.modules['pyarrow'] = None\n"
        "from tempsample_rs.ingest.lerobot import _pa\n"
        "from tempsample_rs.errors import MissingExtraError\n"
        "try:\n"
        "    _pa()\n"
        "except MissingExtraError as e:\n"
        "    print(type(e).__name__, e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("MissingExtraError") and "[lerobot]" in out.stdout
