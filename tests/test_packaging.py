"""What the Docker image installs: the server without the `study` extra (issue 13).

The image itself is built and run by ``.ci/run`` (``container-check``: podman, a local Debian
base, HTTP, HEALTHCHECK, a clean stop, and the size budget); these tests hold the parts that
make it small and still correct: the server runs without matplotlib, and ``softbody study``
without it is one line naming the extra to install.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _without(modules: tuple[str, ...], argv: list[str]) -> subprocess.CompletedProcess:
    """Run the CLI with ``modules`` made unimportable (as in an image without them)."""
    code = (
        "import sys\n"
        f"for name in {modules!r}:\n"
        "    sys.modules[name] = None\n"
        "from softbody_server.cli import main\n"
        f"raise SystemExit(main({argv!r}))\n"
    )
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT
    )


def test_the_server_needs_no_study_dependencies():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {d.split(">")[0].split("=")[0].split("<")[0].strip() for d in deps["dependencies"]}
    assert "matplotlib" not in names
    assert "matplotlib>=3.8" in deps["optional-dependencies"]["study"]
    assert "matplotlib>=3.8" in deps["optional-dependencies"]["test"]  # the study tests
    r = _without(
        ("matplotlib",),
        ["serve", "cube", "--resolution", "3", "--port", "0", "--native-port", "0",
         "--duration", "0", "--quiet"],
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr


def test_study_without_its_extra_is_one_line(tmp_path):
    r = _without(("matplotlib",), ["study", "stability", "--quick", "--out", str(tmp_path)])
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert lines == [
        "softbody: error: softbody study needs matplotlib (not installed): "
        "pip install 'softbody_server[study]'"
    ]
    assert not any(tmp_path.iterdir())  # refused before it started


def test_the_dockerfile_takes_its_base_as_a_build_argument():
    lines = [ln.strip() for ln in (ROOT / "Dockerfile").read_text().splitlines()]
    assert "ARG BASE_IMAGE=python:3.11-slim" in lines
    froms = [ln for ln in lines if ln.startswith("FROM ")]
    assert froms and all(ln.split()[1] == "${BASE_IMAGE}" for ln in froms)
    assert lines.index("ARG BASE_IMAGE=python:3.11-slim") < lines.index(froms[0])
