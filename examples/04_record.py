"""Record a poked bunny into a file a browser plays without a simulation running.

The recording holds what the browser viewer shows (the textured mesh), frame by frame at its
simulated times, in viser's ``.viser`` format (``.html``: one self-contained page). Playing a
``.viser`` file needs only viser's static client next to it and any static file server::

    python examples/04_record.py [--quick] [--out FOLDER]
    python -m http.server -d FOLDER 8000 --bind 127.0.0.1
    # open http://127.0.0.1:8000/?playbackPath=/bunny.viser   (or FOLDER/bunny.html from disk)

The same from the command line: ``softbody run SCENE --record FILE.viser``.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

import softbody_server as sb

quick = "--quick" in sys.argv
out = Path(sys.argv[sys.argv.index("--out") + 1]) if "--out" in sys.argv else None
out = out or Path(tempfile.mkdtemp(prefix="softbody-recording-"))
out.mkdir(parents=True, exist_ok=True)

sim = sb.Simulator(sb.default_scene("bunny", resolution=6 if quick else 10))
rest = np.asarray(sim.positions, np.float64)
top = np.flatnonzero(rest[:, 1] > rest[:, 1].max() - 0.15 * np.ptp(rest[:, 1]))
for name in ("bunny.viser", "bunny.html"):
    sim.reset()  # the same run twice
    with sb.Recorder(out / name, fps=30, texture="marble") as rec:
        for i in range(60 if quick else 300):
            if i == 30:  # landed: push its top down
                sim.set_local_force(top, (0.0, -2.0, 0.0))  # [N] per particle, 0.3 s
            elif i == 60:
                sim.clear_local_force()
            sim.step()
            rec.capture(sim)
    written = rec.result  # the with block wrote the file
    print(f"recorded {written['frames']} frames over {written['seconds']:.2f} s: "
          f"{written['path']} ({written['bytes'] / 1e6:.2f} MB)")  # fmt: skip
sb.write_player(out)  # viser's static client as index.html, for the .viser file
print(
    f"play it: python -m http.server -d {out} 8000 --bind 127.0.0.1, then open "
    "http://127.0.0.1:8000/?playbackPath=/bunny.viser"
)
