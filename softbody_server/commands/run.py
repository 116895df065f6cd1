"""``softbody run SCENE``: step a scene headless as fast as possible and print its figures."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from softbody_server import params
from softbody_server.errors import UserError


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        help="step a scene headless and print steps, wall time, real-time factor, energy",
        description=(
            "Load SCENE (a .toml file or a bundled scene name: drop, hanging, stiff_block, "
            "poke_bunny), step it as fast as possible for --seconds of simulated time and print "
            "the step count, wall time, real-time factor, final energy and watchdog events."
        ),
    )
    p.add_argument("scene", metavar="SCENE", help="scene file or bundled scene name")
    p.add_argument("--seconds", type=float, metavar="T", help="simulated time (default: scene)")
    p.add_argument("--out", metavar="FRAMES.npz", help="write every frame's positions")
    p.add_argument(
        "--record",
        metavar="FILE.viser|FILE.html",
        help="write a recording a browser plays without a server (viser's static client; "
        ".html: one self-contained page)",
    )
    p.add_argument(
        "--record-fps",
        type=float,
        default=30.0,
        metavar="HZ",
        help="recorded frames per simulated second (default 30)",
    )
    p.add_argument(
        "--texture",
        default="marble",
        metavar="NAME",
        help="the recording's volume texture (checker, marble, wood, or a .npy file)",
    )
    p.add_argument("--integrator", metavar="NAME", help="override the scene's integrator")
    p.add_argument("--substeps", metavar="N|auto", help="override the scene's substeps")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from softbody_server.physics import Simulator
    from softbody_server.scene import load_scene

    out = _out_path(args.out)
    recording = _record_path(args.record, args.record_fps, args.texture)
    scene = load_scene(args.scene)
    seconds = scene.duration if args.seconds is None else params.check("duration", args.seconds,
                                                                      "--seconds")  # fmt: skip
    changes = {}
    if args.integrator:
        changes["integrator"] = params.check("integrator", args.integrator, "--integrator")
    if args.substeps:
        sub = args.substeps
        if sub != "auto":
            try:
                sub = int(sub)
            except ValueError:
                raise UserError(f"--substeps: must be an integer or 'auto' (got {sub!r})") from None
        changes["substeps"] = params.check("substeps", sub, "--substeps")
    t_build = time.perf_counter()
    sim = Simulator(scene.with_changes(**changes))
    build_ms = 1e3 * (time.perf_counter() - t_build)
    warm_ms = sim.warm_up()
    frames = max(1, round(seconds / sim.params.dt))
    if frames > params.MAX_RUN_FRAMES:
        raise UserError(
            f"--seconds: {seconds:g} s at dt = {sim.params.dt:g} s is {frames} frames "
            f"(at most {params.MAX_RUN_FRAMES})"
        )
    record = [] if out is not None else None
    recorder = None
    if recording is not None:
        from softbody_server.record import Recorder

        recorder = Recorder(recording, fps=args.record_fps, texture=args.texture)
        recorder.capture(sim, force=True)
    times = []
    steps = 0
    first_ms = 0.0
    record_s = 0.0
    t0 = time.perf_counter()
    for i in range(frames):
        stats = sim.step()
        if i == 0:
            first_ms = stats.wall_ms  # includes JIT compilation (or cache load)
        steps += stats.steps
        if sim.paused:
            break
        if record is not None:
            record.append(np.asarray(sim.positions, dtype=np.float32).copy())
            times.append(sim.time)
        if recorder is not None:
            t_rec = time.perf_counter()
            recorder.capture(sim)
            record_s += time.perf_counter() - t_rec
    wall = time.perf_counter() - t0 - record_s  # the recording's own time is not the physics'
    energy = sim.energy()
    steady = max(wall - first_ms * 1e-3, 1e-9)
    figures = {
        "scene": scene.name,
        "integrator": sim.params.integrator,
        "integrator_in_use": sim.integrator_in_use,
        "particles": int(sim.model.alive.sum()),
        "springs": sim.model.spring_count,
        "dt": sim.params.dt,
        "substeps": sim.substep_count(),
        "frames": len(times) if record is not None else int(round(sim.time / sim.params.dt)),
        "steps": steps,
        "simulated_s": sim.time,
        "wall_s": wall,
        "first_frame_ms": first_ms,
        "build_ms": build_ms,
        "warm_up_ms": warm_ms,
        "real_time_factor": sim.time / max(wall, 1e-9),
        "real_time_factor_warm": max(sim.time - sim.params.dt, 0.0) / steady,
        "energy": energy,
        "events": [str(e) for e in sim.events],
    }
    if recorder is not None:
        t_rec = time.perf_counter()
        figures["recording"] = recorder.close()
        figures["recording"]["wall_s"] = record_s + time.perf_counter() - t_rec
    if out is not None:
        np.savez_compressed(
            out,
            positions=np.stack(record) if record else np.zeros((0, sim.model.particle_count, 3)),
            time=np.asarray(times),
            alive=np.asarray(sim.alive),
            springs=np.asarray(sim.model.springs),
        )
    if args.json:
        print(json.dumps(figures))
    else:
        print(format_figures(figures, out))
    return 0


def _out_path(value: str | None) -> Path | None:
    """``--out``: a ``.npz`` file in an existing folder (never a folder: numpy would write
    ``/tmp.npz`` for ``/tmp``)."""
    if not value:
        return None
    out = Path(value)
    if out.is_dir():
        raise UserError(f"--out: {value} is a folder; name a file, e.g. {out / 'frames.npz'}")
    if out.suffix != ".npz":
        raise UserError(f"--out: {value} must end in .npz")
    if not out.parent.is_dir():
        raise UserError(f"--out: folder {out.parent} does not exist")
    return out


def _record_path(value: str | None, fps: float, texture: str) -> Path | None:
    """``--record`` (and its fps and texture): checked before anything is built (one line,
    exit 2)."""
    if value is None:
        return None
    from softbody_server.record import MAX_FPS, check_path, check_texture

    check_texture(texture)
    if not 0 < fps <= MAX_FPS:  # NaN fails both
        raise UserError(f"--record-fps: must be in (0, {MAX_FPS:g}] (got {fps:g})")
    return check_path(value, "--record")


def format_figures(f: dict, out: Path | None) -> str:
    e = f["energy"]
    lines = [
        f"scene {f['scene']}: {f['particles']} particles, {f['springs']} springs, "
        f"{f['integrator']}, dt {f['dt'] * 1e3:g} ms x {f['substeps']} substeps",
        f"steps            {f['steps']} ({f['frames']} frames, {f['simulated_s']:.3f} s simulated)",
        f"wall time        {f['wall_s']:.3f} s (first frame, incl. JIT: "
        f"{f['first_frame_ms']:.1f} ms; build {f['build_ms']:.0f} ms, kernel warm-up "
        f"{f['warm_up_ms']:.0f} ms)",
        f"real-time factor {f['real_time_factor']:.2f} (warm: {f['real_time_factor_warm']:.2f})",
        f"final energy     {e['total']:.6g} J (kinetic {e['kinetic']:.4g}, spring "
        f"{e['spring']:.4g}, gravity {e['gravity']:.4g})",
        f"watchdog events  {len(f['events'])}",
    ]
    lines += [f"  {ev}" for ev in f["events"]]
    if out is not None:
        lines.append(f"frames written to {out}")
    rec = f.get("recording")
    if rec is not None:
        lines.append(
            f"recording        {rec['path']}: {rec['frames']} frames over {rec['seconds']:.2f} s, "
            f"{rec['bytes'] / 1e6:.2f} MB (written in {rec['wall_s']:.1f} s; play it with "
            "viser's client: softbody_server.record)"
        )
    return "\n".join(lines)
