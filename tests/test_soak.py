"""A 60-second soak of ``softbody serve`` (the 5-minute one is ``scripts/soak.py``, issue 13).

A native client pushes every 0.3 s, changes a parameter every 5 s and reloads every 30 s, with a
headless chromium page open. The server's resident memory must stay flat after the first reload
cycle (at most 20 MB of growth), frames must keep arriving outside reloads, and the server must
stop cleanly.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from conftest import require_chromium

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent


def load_soak():
    spec = importlib.util.spec_from_file_location("soak", ROOT / "scripts" / "soak.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_minute_of_use_keeps_memory_flat_and_frames_flowing():
    require_chromium()
    fig = load_soak().soak(62.0, source="bunny", browsers=1, quiet=True)
    assert fig["reloads"] >= 2
    assert fig["server_exit_code"] == 0
    assert fig["rss_growth_after_first_cycle_mb"] <= 20.0, fig
    # a stall of the stream outside reloads (the load of a shared 2-core CI machine allowed)
    assert fig["frame_gap_max_outside_reloads_s"] <= 2.0, fig
