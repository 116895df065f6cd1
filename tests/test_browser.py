"""A real headless browser (Debian's chromium via playwright) against `softbody serve`'s viewer.

Asserts on server state, never on frame rate (software WebGL is slow): the page connects, the
body's scene nodes exist, a click on the body pushes the particles under it along the click ray,
a slider changes the simulation's parameter, and the render-mode dropdown switches nodes.
"""

from __future__ import annotations

import functools
import time

import live
import numpy as np
import pytest
from conftest import CHROMIUM_ARGS, require_chromium
from live import positions, viewer_server

from softbody_server.runtime import commands
from softbody_server.server.viewer.forces import HOLD_HZ, PULSE_SECONDS

pytestmark = [pytest.mark.browser, pytest.mark.slow]

wait_for = functools.partial(live.wait_for, timeout=30.0)  # software WebGL is slow


@pytest.fixture
def server():
    with viewer_server() as (app, loop):
        yield app, loop


def checker_colours_at_centre(page) -> bool:
    """True when the middle of the view shows both colours of the checker texture (blue
    (40, 90, 200) and yellow (230, 200, 60), shaded); the background and grid are grey."""
    import io

    from PIL import Image

    box = page.locator("canvas").first.bounding_box()
    clip = {
        "x": box["x"] + box["width"] / 2 - 60,
        "y": box["y"] + box["height"] / 2 - 60,
        "width": 120,
        "height": 120,
    }
    rgb = np.asarray(Image.open(io.BytesIO(page.screenshot(clip=clip))).convert("RGB"), int)
    r, b = rgb[..., 0], rgb[..., 2]
    blue = np.mean(b > r + 60)
    yellow = np.mean(r > b + 60)
    return blue > 0.02 and yellow > 0.02


def slider_thumb(page, label: str):
    """The Mantine slider thumb of the viser slider whose label starts with ``label``."""
    target = page.locator("label", has_text=label).first.get_attribute("for")
    return page.locator(f'[id="{target}"] [role="slider"]')


def test_browser_connects_pushes_changes_params_and_switches_mode(server):
    executable = require_chromium()
    from playwright.sync_api import sync_playwright

    app, loop = server
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1000, "height": 700})
            page.goto(f"http://127.0.0.1:{app.port}/", timeout=60_000)
            wait_for(lambda: app.server.get_clients(), what="the browser to connect")
            wait_for(lambda: "/body/mesh/0" in app.node_names(), what="the body's mesh node")
            page.locator("canvas").first.wait_for(timeout=30_000)
            # The browser really draws it: the checker texture's blue and yellow at the centre.
            wait_for(lambda: checker_colours_at_centre(page), timeout=60, what="the drawn body")

            # A slider (keyboard on its thumb: End = maximum) changes the simulation.
            f_max = app.gui_strength.max
            slider_thumb(page, "Force strength").press("End")
            wait_for(
                lambda: loop.simulator.params.force_strength == pytest.approx(f_max),
                what="the force strength to change",
            )
            assert app.gui_strength.value == pytest.approx(f_max)
            app.gui_radius.value = 0.3  # a few particles around the hit
            # a click is balanced (it dents, it does not move the body): 10 N on each of the
            # ~57 particles a 0.3 m pick catches dents the bunny ~3 cm along the ray
            app.gui_strength.value = 10.0
            wait_for(lambda: loop.simulator.params.force_strength == 10.0, what="10 N")

            # Click the middle of the view (the camera looks at the body's centre).
            wait_for(lambda: loop.at_rest, timeout=60, what="the body to settle")
            before = positions(loop)
            box = page.locator("canvas").first.bounding_box()
            page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            wait_for(lambda: app.last_pick is not None, what="the click to reach the server")
            tool, idx, hit, direction = app.last_pick
            assert tool == "push" and hit is not None and len(idx) > 0
            d = direction / np.linalg.norm(direction)

            def along_ray() -> float:
                return float((positions(loop) - before)[idx].mean(axis=0) @ d)

            wait_for(lambda: along_ray() > 0.005, timeout=10, what="the push along the ray")
            moved = (positions(loop) - before)[idx].mean(axis=0)
            along = float(moved @ d)
            across = float(np.linalg.norm(moved - along * d))
            # Within 45° of the ray (the floor under the body blocks part of its downward slope).
            assert along > 0.005 and along > across, (moved, d)

            # Dragging on the body grabs it: a spring to the point under the cursor, until the
            # button is released.
            loop.send(commands.Reset()).result(10)
            wait_for(lambda: loop.at_rest, timeout=60, what="the body to settle again")
            first_pick = app.last_pick
            cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            page.mouse.move(cx, cy)
            page.mouse.down()
            for i in range(8):
                page.mouse.move(cx, cy + 3 * i)
                time.sleep(0.03)
            wait_for(lambda: "start" in app.drag_phases, what="the drag to start")
            assert app.last_pick is not first_pick and len(app.last_pick[1]) > 0
            assert app.last_pick[0] == "grab"

            def held() -> int:
                return loop.submit(lambda sim: sim.control.local_idx.size).result(5)

            wait_for(lambda: held() > 0, what="the grab spring on the server")
            page.mouse.up()
            wait_for(lambda: app.drag_phases[-1:] == ["end"], what="the drag to end")
            wait_for(lambda: app._grab is None and held() == 0, what="the grab to be released")

            # Holding "Press down" pushes without a gap: the page re-sends viser's hold message
            # ten times a second, each re-arming the 0.35 s pulse.
            def press() -> float:
                return loop.submit(lambda sim: float(sim.control.global_force[1])).result(30)

            # The hold messages as the server receives them (one more callback on the button,
            # beside the viewer's own, at its rate): a gap in the push is the server's fault
            # only while they arrive in time; a loaded machine can starve the page's timer.
            arrivals: list[float] = []
            app.gui_press.on_hold(lambda _: arrivals.append(time.monotonic()), callback_hz=HOLD_HZ)
            button = page.locator(f'[id="{app.gui_press._impl.uuid}"]')
            button.scroll_into_view_if_needed()
            bb = button.bounding_box()
            page.mouse.move(bb["x"] + bb["width"] / 2, bb["y"] + bb["height"] / 2)
            page.mouse.down()
            wait_for(lambda: press() < 0, what="the press to start")
            t0, samples = time.monotonic(), []
            while time.monotonic() < t0 + 1.2 or len(samples) < 60:
                samples.append((press(), time.monotonic()))  # read no later than this
                time.sleep(0.01)
            page.mouse.up()
            came = sorted(arrivals)

            def late_rearm_before(t: float) -> bool:
                """A hold message came more than a pulse after the previous one, before t."""
                pairs = zip(came, [*came[1:], t], strict=True)
                lapse = PULSE_SECONDS - 0.05  # the two callbacks may be run a little apart
                return any(b - a > lapse and t - a > lapse for a, b in pairs)

            gaps = [t for f, t in samples if f >= 0]
            unexplained = [round(t - t0, 3) for t in gaps if not late_rearm_before(t)]
            intervals = np.diff(came)
            print(
                f"hold: {len(came)} messages, intervals median {np.median(intervals):.3f} s, "
                f"max {intervals.max():.3f} s; {len(gaps)}/{len(samples)} samples off"
            )
            assert not unexplained, (unexplained, np.round(intervals, 3))
            assert np.median(intervals) < PULSE_SECONDS, np.round(intervals, 3)
            wait_for(lambda: press() == 0, timeout=5, what="the press to end after release")

            # The render-mode dropdown switches what the scene shows.
            page.get_by_label("Render mode").first.click()
            page.get_by_role("option", name="particles").click()
            wait_for(lambda: app.view().mode == "particles", what="render mode on the server")
            wait_for(lambda: "/body/particles" in app.node_names(), what="the particle node")
            assert "particle_stress" in app.subscription.outputs
        finally:
            browser.close()
