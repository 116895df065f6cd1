"""The ``pile`` scene with 4 real browsers (issue 10): the server keeps stepping and streaming.

Four pages of Debian's headless chromium (software WebGL) watch the 4-body pile, re-dropped
every 3 s, for 10 s (``scripts/bench_pile_browsers.py``, whose exit status checks the issue's
target itself: 100 Hz within 2 Hz and < 1 % missed deadlines; its figures are in the README).

The margin here: the four pages render with swiftshader on the same 2 cores as the server, on a
machine shared with other jobs; measured there, the loop got 28-36 Hz at load averages of 11-17
(88.6 Hz with no browser at load 11). So this asserts what must hold under any load: every page
is connected and receives frames, physics runs at >= 20 Hz (it never stalls behind the viewers:
the streamer only reads published frames), the contacts stay sane (no watchdog event), and a
Reset does not rebuild the browsers' scenes.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
from conftest import require_chromium

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ROOT = Path(__file__).resolve().parent.parent


def load_bench():
    spec = importlib.util.spec_from_file_location(
        "bench_pile_browsers", ROOT / "scripts" / "bench_pile_browsers.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pile_with_four_browsers_keeps_stepping_and_streaming():
    require_chromium()
    fig = load_bench().measure(10.0, browsers=4, warmup=3.0, width=320, height=240, quiet=True)
    # All the figures, and why a connection ended if one did, in the captured output of a failure
    print(json.dumps({k: v for k, v in fig.items() if not k.endswith("_slot")}, indent=1))
    assert fig["clients_connected"] == 4, fig
    assert fig["bodies"] == 4
    assert fig["viewer_frames_applied_per_s"] >= 2.0, fig
    assert fig["physics_hz"] >= 20.0, fig
    assert fig["watchdog_events"] == 0, fig
    # The pile is re-dropped every 3 s: a Reset keeps the topology, so no browser's scene is
    # rebuilt for it (before, each Reset rebuilt every node: seconds of the streamer's time),
    # nor for a browser (re)connecting or leaving (test_views: the others' nodes stay).
    assert fig["viewer_rebuilds"] == 0, fig
    # and no page threw or lost its connection (a removed skinned mesh can unmount a page)
    assert not [e for e in fig["connection_events"] if " error at " in e or "crashed" in e], fig
    # Every missed deadline is either explained by the physics thread's CPU wait or not.
    assert fig["missed_explained_by_cpu_wait"] + fig["missed_unexplained"] == fig["missed"], fig
