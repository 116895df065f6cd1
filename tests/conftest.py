"""Shared fixtures and the rule that turns environment skips into failures in CI.

Tests that need Xvfb/Mesa or Debian's chromium call :func:`require_xvfb` / :func:`require_chromium`.
On a laptop without them they skip with a reason; with ``SOFTBODY_REQUIRE_ALL=1`` (set by
``.ci/run``) a missing tool fails the test instead.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

SHARED_MESHES = Path(__file__).resolve().parent.parent.parent / "shared" / "meshes"
REQUIRE_ALL = os.environ.get("SOFTBODY_REQUIRE_ALL") == "1"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
"""Debian's chromium, headless, drawing WebGL in software (swiftshader), with nothing online."""


def missing_tool(reason: str) -> None:
    """Skip (developer laptop) or fail (CI) because a tool the test needs is absent."""
    if REQUIRE_ALL:
        pytest.fail(f"{reason} (SOFTBODY_REQUIRE_ALL=1 makes this mandatory)")
    pytest.skip(reason)


def require_chromium() -> str:
    path = "/usr/bin/chromium"
    if not Path(path).exists():
        missing_tool("Debian's chromium is not installed at /usr/bin/chromium")
    try:
        import playwright  # noqa: F401
    except ImportError:
        missing_tool("python playwright is not installed")
    return path


def require_xvfb() -> str:
    path = shutil.which("Xvfb")
    if path is None:
        missing_tool("Xvfb is not installed")
    return path


@pytest.fixture(scope="module")
def display():
    """A virtual X display (Xvfb + Mesa) for the module's native-client tests; its name."""
    require_xvfb()
    from softbody_server.client.xvfb import virtual_display

    with virtual_display() as name:
        yield name


@pytest.fixture(scope="session")
def shared_meshes() -> Path:
    """``../shared/meshes`` (third-party test meshes); skips cleanly when absent."""
    if not SHARED_MESHES.is_dir():
        pytest.skip(f"{SHARED_MESHES} is not present")
    return SHARED_MESHES
