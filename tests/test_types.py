"""The package type-checks: ``mypy`` (configured in pyproject.toml) finds no errors in dmdl.

The public API is typed (STYLE: typed public API, explicit ``__all__``); this keeps the
annotations true as the code changes.  The C extensions are typed by their ``.pyi`` stubs.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytest.importorskip("mypy", reason="mypy is in the test extras: pip install -e '.[test]'")


@pytest.mark.slow
def test_mypy_finds_no_errors(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path / "cache")],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Success: no issues found" in proc.stdout
