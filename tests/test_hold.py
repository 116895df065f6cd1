"""Holding a force button or key is continuous, though browsers send viser no key releases.

A real viser viewer; a raw websocket client sends what a browser sends while a button is held
(viser's ``GuiButtonHoldMessage`` at the hold frequency) or a key is held (one command trigger,
then key repeats after the system's repeat delay). The simulation's global force is sampled on
the simulation thread every few milliseconds: it must never drop out while held, and it ends
one pulse after the last message.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from live import viewer_server, wait_for

from softbody_server.server.viewer.forces import HOLD_HZ, KEY_FIRST_SECONDS, PULSE_SECONDS

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def served():
    from test_server_app import RawClient

    with viewer_server() as (app, loop):
        client = RawClient(app.port)
        wait_for(lambda: app.node_names(), what="body nodes")
        yield app, loop, client
        client.close()


class Sampler:
    """``(time, global force y)`` as the simulation sees it, every ~5 ms, in a thread."""

    def __init__(self, loop) -> None:
        self.loop, self.samples = loop, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            fy = self.loop.submit(lambda sim: float(sim.control.global_force[1])).result(5)
            self.samples.append((time.monotonic(), fy))
            time.sleep(0.005)

    def stop(self) -> np.ndarray:
        self._stop.set()
        self._thread.join(5)
        return np.array(self.samples)


def _check_continuous(samples: np.ndarray, t0: float, t_last: float, sign: float) -> None:
    on = samples[(samples[:, 0] > t0 + 0.1) & (samples[:, 0] < t_last)]
    assert len(on) > 50, "too few samples"
    assert np.all(sign * on[:, 1] > 0), (
        f"the force dropped out at {on[sign * on[:, 1] <= 0, 0] - t0}"
    )
    after = samples[samples[:, 0] > t_last + PULSE_SECONDS + 0.15]
    assert len(after) and np.all(after[:, 1] == 0), "the force outlived its pulse"


def test_a_held_button_pushes_without_a_gap(served):
    app, loop, client = served
    wait_for(lambda: loop.submit(lambda sim: sim.control.global_force[1]).result(5) == 0,
             what="no force")  # fmt: skip
    sampler = Sampler(loop)
    time.sleep(0.1)
    t0 = time.monotonic()
    message = {"type": "GuiButtonHoldMessage", "uuid": app.gui_press._impl.uuid,
               "frequency": HOLD_HZ}  # fmt: skip
    while time.monotonic() < t0 + 1.5:  # the browser's hold interval, 1.5 s long
        client.send(message)
        time.sleep(1.0 / HOLD_HZ)
    t_last = time.monotonic()
    time.sleep(PULSE_SECONDS + 0.4)
    _check_continuous(sampler.stop(), t0, t_last, sign=-1.0)  # X / "Press down": -y


def test_a_held_key_pushes_without_a_gap_across_the_repeat_delay(served):
    app, loop, client = served
    wait_for(lambda: loop.submit(lambda sim: sim.control.global_force[1]).result(5) == 0,
             what="no force")  # fmt: skip
    message = {"type": "CommandTriggerMessage", "uuid": app.force_commands["lift"]._impl.uuid}
    sampler = Sampler(loop)
    time.sleep(0.1)
    t0 = time.monotonic()
    client.send(message)  # key down (Y)
    time.sleep(0.66)  # X11's default repeat delay, longer than a pulse
    while time.monotonic() < t0 + 1.5:  # then repeats at 30 per second
        client.send(message)
        time.sleep(1 / 30)
    t_last = time.monotonic()
    time.sleep(PULSE_SECONDS + 0.4)
    _check_continuous(sampler.stop(), t0, t_last, sign=1.0)


def test_a_tapped_key_gives_one_pulse(served):
    app, loop, client = served
    wait_for(lambda: loop.submit(lambda sim: sim.control.global_force[1]).result(5) == 0,
             what="no force")  # fmt: skip
    sampler = Sampler(loop)
    t0 = time.monotonic()
    client.send({"type": "CommandTriggerMessage", "uuid": app.force_commands["press"]._impl.uuid})
    time.sleep(KEY_FIRST_SECONDS + 0.4)
    s = sampler.stop()
    on = s[s[:, 1] < 0, 0] - t0
    assert len(on) and on.max() - on.min() == pytest.approx(KEY_FIRST_SECONDS, abs=0.08)
    assert s[-1, 1] == 0
    # it presses with the global strength set from the particle weight, not the push's
    from softbody_server.runtime.wire import body_global_strength

    strength = float(loop.params["global_strength"])
    assert strength == pytest.approx(body_global_strength(loop.params))
    assert strength < 0.1 * float(loop.params["force_strength"])
    assert np.allclose(s[s[:, 1] < 0, 1], -strength)
