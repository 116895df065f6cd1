"""``softbody bench step|effects``: time the physics step on a full block or a bundled mesh."""

from __future__ import annotations

import argparse
import json

from softbody_server.errors import UserError


def register(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="time the physics step (step: one configuration; effects: effects on/off)",
        description="Step a full N x N x N block of particles (or, for step, a bundled mesh at "
        "resolution N) and report the time per step.",
    )
    bsub = p.add_subparsers(dest="bench", metavar="WHAT")
    for name, text in (
        ("step", "a block with gravity and spring damping: particles, springs, ms_per_step"),
        ("effects", "springs only against each effect and all effects (ms per step)"),
    ):
        q = bsub.add_parser(name, help=text, description=text)
        q.add_argument(
            "--resolution",
            type=int,
            default=13,
            metavar="N",
            help="block: particles per side; mesh: cells along its longest side",
        )
        if name == "step":
            q.add_argument(
                "--mesh",
                metavar="NAME",
                help="a bundled mesh (bunny, cube, sphere, torus) as the viewer builds "
                "it: default material, gravity, floor, damping (default: a block)",
            )
            for flag, what in (
                ("damping", "spring damping (default on)"),
                ("gravity", "gravity (default on)"),
                ("floor", "the floor (default: on for a mesh, off for a block)"),
                (
                    "volume",
                    "inversion recovery, [effects.volume] (default: on for a mesh, as the "
                    "viewer has it; off for a block)",
                ),
            ):
                q.add_argument(f"--{flag}", action=argparse.BooleanOptionalAction, default=None,
                               help=what)  # fmt: skip
        q.add_argument("--neighbours", type=int, default=26, metavar="6|18|26")
        q.add_argument("--integrator", default="semi-implicit-euler", metavar="NAME")
        q.add_argument("--steps", type=int, default=100, metavar="K", help="timed steps")
        q.add_argument("--precision", default="float32", metavar="float32|float64")
        q.add_argument("--threads", type=int, metavar="T",
                       help="fixed numba thread count (default: adaptive, 1 or all)")  # fmt: skip
        q.add_argument("--json", action="store_true", help="print JSON")
        q.set_defaults(func=run)
    p.set_defaults(func=lambda args: _missing(p))


def _missing(p) -> int:
    p.print_help()
    return 2


def _validate(args) -> None:
    from softbody_server import params

    if args.resolution < 2 or args.resolution > 200:
        raise UserError(f"--resolution: must be in 2..200 (got {args.resolution})")
    params.check_neighbours(args.neighbours, "--neighbours")
    params.check("integrator", args.integrator, "--integrator")
    if args.steps < 1:
        raise UserError(f"--steps: must be >= 1 (got {args.steps})")
    if args.threads is not None:
        import numba

        if not 1 <= args.threads <= numba.config.NUMBA_NUM_THREADS:
            raise UserError(
                f"--threads: must be in 1..{numba.config.NUMBA_NUM_THREADS} (got {args.threads})"
            )
        numba.set_num_threads(args.threads)
        from softbody_server.physics.kernels import threads

        threads.ADAPTIVE_THREADS = False  # measure exactly this thread count
    params.check("precision", args.precision, "--precision")
    mesh = getattr(args, "mesh", None)
    if mesh is not None:
        from softbody_server.assets import bundled_meshes

        names = sorted(bundled_meshes())
        if mesh not in names:
            raise UserError(f"--mesh: unknown {mesh!r} (choose from {', '.join(names)})")


def run(args: argparse.Namespace) -> int:
    _validate(args)
    from softbody_server.physics.benchmark import bench_effects, bench_step

    opts = dict(
        neighbours=args.neighbours,
        integrator=args.integrator,
        steps=args.steps,
        precision=args.precision,
    )
    if args.bench == "step":
        r = bench_step(args.resolution, mesh=args.mesh, damping=args.damping,
                       gravity=args.gravity, floor=args.floor, volume=args.volume,
                       **opts)  # fmt: skip
        if args.json:
            print(json.dumps(r))
        else:
            print(
                f"body         {r['body']} (resolution {r['resolution']}; "
                f"{', '.join(r['effects']) or 'springs only'})\n"
                f"particles    {r['particles']}\nsprings      {r['springs']}\n"
                f"neighbours   {r['neighbours']}\nintegrator   {r['integrator']}\n"
                f"precision    {r['precision']} ({r['threads']} threads, "
                f"{'parallel' if r['parallel'] else 'serial'} kernel, "
                f"{r['threads_used']} in use)\n"
                f"ms_per_step  {r['ms_per_step']:.4f} (median of {args.steps}; min "
                f"{r['min_ms']:.4f}, p90 {r['p90_ms']:.4f})\n"
                f"ms_per_frame {r['ms_per_frame']:.3f} ({r['substeps']} substeps per "
                f"{1e3 * r['dt']:g} ms frame)\ncompile_ms   {r['compile_ms']:.1f}"
            )
        return 0
    rows = bench_effects(args.resolution, **opts)
    if args.json:
        print(json.dumps(rows))
    else:
        base = rows[0]["ms_per_step"]
        print(f"{rows[0]['particles']} particles, {rows[0]['springs']} springs")
        for r in rows:
            ms = r["ms_per_step"]
            on = ", ".join(r["effects"]) or "-"
            print(f"{r['configuration']:<20} {ms:9.4f} ms  x{ms / base:5.2f}  [{on}]")
    return 0
