"""The numbered scripts in examples/ run (quick mode), so they cannot rot."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "examples").glob("[0-9][0-9]_*.py"))
EXPECT = {
    "00_drop.py": "done:",
    "01_poke.py": "peak dent",
    "02_scene_from_code.py": "top of the block",
    "03_serve_custom_body.py": "stopped after",
    "04_record.py": "play it:",
}


def test_every_example_is_listed():
    assert [p.name for p in EXAMPLES] == sorted(EXPECT)


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(path):
    out = subprocess.run(
        [sys.executable, str(path), "--quick"], cwd=ROOT, capture_output=True, text=True,
        timeout=300, env={**__import__("os").environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert EXPECT[path.name] in out.stdout, out.stdout
    assert "Traceback" not in out.stderr
