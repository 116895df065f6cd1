"""A private virtual X display (Xvfb) for headless rendering: tests, benchmarks, screenshots.

``with virtual_display() as display:`` starts ``Xvfb :N -screen 0 1024x768x24`` on the first
free display number from 90 up, sets ``DISPLAY`` and stops it on exit. Mesa's llvmpipe then
gives an OpenGL 4.5 compatibility context (``PYOPENGL_PLATFORM=glx``).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

from softbody_server.errors import UserError


def _free_display(start: int = 90) -> int:
    for n in range(start, start + 200):
        if not Path(f"/tmp/.X{n}-lock").exists() and not Path(f"/tmp/.X11-unix/X{n}").exists():
            return n
    raise UserError("no free X display number between :90 and :289")


def start_xvfb(*, size: str = "1024x768x24", timeout: float = 10.0) -> tuple[str, subprocess.Popen]:
    """Start Xvfb on a free display; returns ``(":N", process)`` once it accepts clients."""
    exe = shutil.which("Xvfb")
    if exe is None:
        raise UserError("Xvfb is not installed (apt install xvfb) ")
    for _ in range(5):  # another process may grab the same number between check and start
        n = _free_display()
        proc = subprocess.Popen(
            [exe, f":{n}", "-screen", "0", size, "-nolisten", "tcp"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        end = time.monotonic() + timeout
        while time.monotonic() < end and proc.poll() is None:
            if Path(f"/tmp/.X11-unix/X{n}").exists():
                return f":{n}", proc
            time.sleep(0.05)
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    raise UserError("Xvfb did not start")


@contextlib.contextmanager
def virtual_display(**options) -> Iterator[str]:
    """Context manager: a running Xvfb with ``DISPLAY`` pointing at it (restored after)."""
    display, proc = start_xvfb(**options)
    old = os.environ.get("DISPLAY")
    os.environ["DISPLAY"] = display
    try:
        yield display
    finally:
        if old is None:
            os.environ.pop("DISPLAY", None)
        else:
            os.environ["DISPLAY"] = old
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
