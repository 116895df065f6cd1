"""``softbody study accuracy|stability [--quick] [--out DIR]``: the physics studies.

``accuracy`` sweeps every integrator × frame step × substeps over the study's cases and writes
``accuracy.csv``, ``accuracy.png``, ``cantilever_grid.csv``, ``cantilever_grid.png`` and
``accuracy.md``; ``stability`` bisects the largest stable explicit step for 6/18/26 neighbours
and writes ``stability.csv`` and ``stability.md``; ``all`` runs both. ``--quick`` is the CI-sized
run (under a minute); the full run takes a few minutes and shows a progress bar.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from softbody_server.errors import UserError

STUDIES = ("accuracy", "stability", "all")


def register(sub) -> None:
    p = sub.add_parser(
        "study",
        help="accuracy-versus-cost study and largest-stable-step bisection (CSV, PNG, Markdown)",
        description=(
            "accuracy: every integrator x dt in {10,5,2,1,0.5,0.25} ms x substeps on a spring "
            "(closed form), a cantilever (static solve + fine-step reference) and a bunny dropped "
            "and poked (rk4 at a 64x finer step); error against cost. stability: the largest "
            "stable explicit step by bisection against 2/omega_max for 6/18/26 neighbours."
        ),
    )
    p.add_argument("study", choices=STUDIES, help="which study to run")
    p.add_argument("--quick", action="store_true", help="the small CI-sized sweep (< 60 s)")
    p.add_argument(
        "--out", metavar="DIR", default="study_out", help="output folder (default: study_out)"
    )
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        metavar="N",
        help="numba threads during the study (default 1: the bodies are small)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _require_study_extra() -> None:
    """The studies plot and show progress bars; the server (and its Docker image) does without."""
    missing = []
    for name in ("matplotlib", "tqdm"):
        try:
            __import__(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise UserError(
            f"softbody study needs {' and '.join(missing)} (not installed): "
            "pip install 'softbody_server[study]'"
        )


def run(args: argparse.Namespace) -> int:
    _require_study_extra()
    if args.threads < 1:
        raise UserError(f"--threads: must be >= 1 (got {args.threads})")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create the folder ({exc.strerror})") from None
    if args.study in ("accuracy", "all"):
        from softbody_server.study.accuracy import run_study

        run_study(out, quick=args.quick, progress=not args.no_progress, threads=args.threads)
    if args.study in ("stability", "all"):
        import numba

        from softbody_server.study.stability import run_stability

        numba.set_num_threads(max(1, min(args.threads, numba.config.NUMBA_NUM_THREADS)))
        run_stability(out, quick=args.quick, progress=not args.no_progress)
    return 0
