"""The layers contract of pyproject.toml holds, and it is a contract: an import against the data
flow, made in a scratch copy of the package, breaks it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(src: Path, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(src)}
    return subprocess.run([str(LINT), "--config", str(cwd / "pyproject.toml"), "--no-cache"], cwd=cwd, env=env,
                          capture_output=True, text=True)


@pytest.mark.skipif(not LINT.exists(), reason="import-linter is a test extra")
def test_the_package_keeps_its_layers_and_a_wrong_import_breaks_them(tmp_path):
    ok = _lint(ROOT / "src", ROOT)
    assert ok.returncode == 0, ok.stdout[-3000:]
    scratch = tmp_path / "src"
    shutil.copytree(ROOT / "src" / "sparseloc", scratch / "sparseloc",
                    ignore=shutil.ignore_patterns("__pycache__", "weights"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    model = scratch / "sparseloc" / "maps" / "model.py"
    model.write_text(model.read_text() + "\nfrom ..run import localize_sequence  # against the flow\n")
    bad = _lint(scratch, tmp_path)
    assert bad.returncode != 0
    assert "sparseloc.maps.model -> sparseloc.run" in bad.stdout
    # and the back end may not reach for the network
    model.write_text(model.read_text().replace("from ..run import localize_sequence  # against the flow\n", ""))
    lights = scratch / "sparseloc" / "matching" / "lights.py"
    lights.write_text(lights.read_text() + "\nimport torch  # the back end reads observations only\n")
    bad = _lint(scratch, tmp_path)
    assert bad.returncode != 0 and "torch" in bad.stdout
