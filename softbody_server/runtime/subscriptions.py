"""A viewer's mailbox for frames (:class:`Subscription`), handed out by the loop."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING

from softbody_server.errors import UserError
from softbody_server.runtime.frames import OUTPUTS, Frame

if TYPE_CHECKING:
    from softbody_server.runtime.loop import SimulationLoop

log = logging.getLogger("softbody.server")


class Subscription:
    """A viewer's mailbox: the newest frame, and which outputs this viewer needs.

    ``callback(frame)`` (optional) runs **on the simulation thread** right after publishing: it
    must only hand the frame over (e.g. ``event_loop.call_soon_threadsafe``), never block.
    Otherwise poll :meth:`wait` from the viewer's own thread.
    """

    def __init__(
        self,
        loop: SimulationLoop,
        outputs: Iterable[str],
        callback: Callable[[Frame], None] | None = None,
    ):
        self._loop = loop
        self._cond = threading.Condition()
        self._frame: Frame | None = None
        self._taken = -1
        self._callback = callback
        self.closed = False
        self.outputs = outputs  # validated by the setter

    @property
    def outputs(self) -> frozenset[str]:
        return self._outputs

    @outputs.setter
    def outputs(self, names: Iterable[str]) -> None:
        names = frozenset(names)
        unknown = names - OUTPUTS
        if unknown:
            raise UserError(
                f"unknown frame output(s) {sorted(unknown)} (known: {', '.join(sorted(OUTPUTS))})"
            )
        self._outputs = names
        self._loop._dirty = True
        self._loop._wake()  # a viewer that now needs more gets a fresh frame soon

    def _deliver(self, frame: Frame) -> None:
        with self._cond:
            self._frame = frame
            self._cond.notify_all()
        if self._callback is not None:
            try:
                self._callback(frame)
            except Exception:  # a viewer's bug must not stop the physics
                log.exception("frame callback failed")

    def latest(self) -> Frame | None:
        """The newest frame (possibly one already returned)."""
        return self._frame

    def wait(self, timeout: float | None = None) -> Frame | None:
        """Block until a frame newer than the last one returned arrives; ``None`` on timeout."""
        with self._cond:

            def ready() -> bool:
                return self.closed or (self._frame is not None and self._frame.index > self._taken)

            ok = self._cond.wait_for(ready, timeout)
            if not ok or self.closed or self._frame is None:
                return None
            self._taken = self._frame.index
            return self._frame

    def close(self) -> None:
        """Stop receiving frames (idempotent)."""
        self.closed = True
        self._loop._unsubscribe(self)
        with self._cond:
            self._cond.notify_all()
