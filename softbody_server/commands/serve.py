"""``softbody serve [MESH | SCENE.toml]``: simulate at 100 Hz and show it in browsers (viser)."""

from __future__ import annotations

import logging
import os
import socket
import sys
import time

from softbody_server.commands import add_size_options
from softbody_server.errors import UserError
from softbody_server.runtime.limits import ClientLimits
from softbody_server.server.addresses import is_loopback

DEFAULT_LIMITS = ClientLimits()
log = logging.getLogger("softbody.server")

#: Ctrl-C / SIGTERM to exit [s], all the stops together (issue 13: within 2 s, always).
SHUTDOWN_SECONDS = 1.0


def register(sub) -> None:
    p = sub.add_parser(
        "serve",
        help="run the simulation server and its browser viewer",
        description="Simulate a soft body at a fixed 100 Hz and stream it to every browser that "
        "opens the printed address. Without SOURCE a bundled body (bunny) is used.",
    )
    p.add_argument(
        "source",
        nargs="?",
        default="bunny",
        metavar="MESH | SCENE.toml",
        help="a mesh file or bundled mesh name, or a scene file or bundled scene name "
        "(default: bunny)",
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0: every "
        "interface, reachable from other machines)",
    )
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; 0 = any free)")
    add_size_options(p)
    p.add_argument("--neighbours", type=int, choices=(6, 18, 26), default=None,
                   help="spring neighbourhood (default: the builder's)")  # fmt: skip
    p.add_argument("--texture", default="marble", help="bundled volume texture for the mesh")
    p.add_argument("--render-mode", default="mesh",
                   choices=("mesh", "particles", "springs", "cubes"))  # fmt: skip
    p.add_argument("--rate", type=float, default=100.0, help="physics steps per second [Hz]")
    p.add_argument("--stream-hz", type=float, default=50.0,
                   help="frames sent to browsers per second [Hz]")  # fmt: skip
    p.add_argument("--log-every", type=float, default=10.0, metavar="SECONDS",
                   help="seconds between stats log lines (0: off)")  # fmt: skip
    p.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                   help="stop after this many seconds (default: run until Ctrl-C)")  # fmt: skip
    p.add_argument("--max-particles", type=int, default=None, metavar="N",
                   help=f"largest body a viewer may reload (default {DEFAULT_LIMITS.max_particles}"
                   ": what runs in real time here)")  # fmt: skip
    p.add_argument("--max-substeps", type=int, default=None, metavar="N",
                   help="largest fixed substep count a viewer may set (default "
                   f"{DEFAULT_LIMITS.max_substeps})")  # fmt: skip
    p.add_argument("--physics-nice", type=int, default=None, metavar="N",
                   help="nice value of the physics thread (Linux; e.g. -10: physics before the "
                   "machine's other work; below 0 needs CAP_SYS_NICE)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="log warnings only")
    p.add_argument("--native-port", type=int, default=8765, metavar="PORT",
                   help="WebSocket port for 'softbody client' (default 8765; 0: off)")  # fmt: skip
    p.add_argument("--token", default=None,
                   help="secret the native clients must send (default $SOFTBODY_TOKEN; required "
                   "off loopback)")  # fmt: skip
    p.set_defaults(func=run)


def _limits(args, simulator, say) -> ClientLimits:
    """The limits on viewers' requests (issue 13): the defaults, or the operator's values (a
    value beyond a default is allowed, with a warning); the operator's own body is not checked."""
    d = DEFAULT_LIMITS
    values = {}
    for name, given in (("max_particles", args.max_particles), ("max_substeps", args.max_substeps)):
        if given is None:
            values[name] = getattr(d, name)
            continue
        if given < 1:
            raise UserError(f"--{name.replace('_', '-')}: must be >= 1 (got {given})")
        if given > getattr(d, name):
            log.warning("--%s %d is beyond the default %d: viewers may ask for bodies or steps "
                        "that do not run in real time", name.replace("_", "-"), given,
                        getattr(d, name))  # fmt: skip
        values[name] = given
    n = simulator.model.particle_count
    if n > values["max_particles"]:
        say(f"softbody: note: the body has {n} particles, over the {values['max_particles']} a "
            "viewer may reload (--max-particles)", flush=True)  # fmt: skip
    return ClientLimits(**values)


COMPILE_NOTE_AFTER = 1.0
"""[s] A warm-up still running after this is compiling (numba's cache was empty): say so."""


def compile_kernels(simulator, app, say) -> float:
    """Warm the kernels up (:func:`~softbody_server.runtime.builder.warm_up`: compiled on the
    first run, loaded from numba's cache later). A warm-up that takes longer than
    :data:`COMPILE_NOTE_AFTER` prints "compiling kernels (first run only)" and shows it on the
    page, then its duration. Returns the seconds taken."""
    import threading

    from softbody_server.runtime.builder import warm_up

    text = "compiling kernels (first run only)"
    shown = threading.Event()

    def note() -> None:
        shown.set()
        say(f"softbody: {text} ...", flush=True)
        app.set_status(f"⏳ {text} …")

    timer = threading.Timer(COMPILE_NOTE_AFTER, note)
    timer.daemon = True
    timer.start()
    seconds = warm_up(simulator)
    timer.cancel()
    if shown.is_set() or seconds > COMPILE_NOTE_AFTER:
        say(f"softbody: {text}: {seconds:.1f} s; later starts load them from the cache")
        app.set_status(f"{text}: {seconds:.1f} s")
    return seconds


def reachability(host: str, port: int) -> list[str]:
    """Lines telling the user where the viewer can be opened from."""
    if is_loopback(host):
        return [
            f"open http://127.0.0.1:{port} in a browser on this machine",
            "listening on the loopback interface only: other machines cannot connect "
            "(use --host 0.0.0.0, or an SSH tunnel: ssh -L "
            f"{port}:127.0.0.1:{port} THIS_HOST)",
        ]
    names = []
    if host in ("0.0.0.0", "::", ""):
        names.append(socket.gethostname())
        try:
            names += sorted(
                {a[4][0] for a in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)}
                - {"127.0.0.1"}
            )
        except OSError:
            pass
    else:
        names.append(host)
    lines = [f"open http://{n}:{port}" for n in names] or [f"open http://{host}:{port}"]
    lines.append(
        f"REACHABLE FROM OTHER MACHINES on {host}:{port}: anyone who can connect can view and "
        "control the simulation (there is no authentication)"
    )
    return lines


def _stop_on_sigterm() -> None:
    """``docker stop`` / ``kill`` stop the server as Ctrl-C does (as PID 1 in a container an
    unhandled SIGTERM would be ignored until the SIGKILL). SIGINT too, even when it came
    ignored (a server started with ``&`` from a script inherits SIGINT ignored, and then
    ``kill -INT`` did nothing)."""
    import signal
    import threading

    def handler(signum, frame):
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)


def _resolution(args) -> int:
    if args.resolution is not None:
        return args.resolution
    if args.grid_size is not None and args.grid_size > 0:
        return max(1, round(1.0 / args.grid_size))
    return 10


def _start_native(args, loop, token, default_builder, app, say):
    """The native-client endpoint (issue 6) next to the viewer; ``None`` with --native-port 0."""
    if not args.native_port:
        return None
    from softbody_server.server.native import NativeEndpoint

    def builder(source, **options):  # Reload from a native client: the server's options
        merged = {"grid_size": args.grid_size, "resolution": args.resolution,
                  "neighbours": args.neighbours}  # fmt: skip
        if "resolution" in options:
            merged["grid_size"] = None
        merged.update(options)
        return default_builder(source, **merged)

    endpoint = None
    for port in (args.native_port, 0):  # a busy port: move on to a free one, as viser does
        try:
            endpoint = NativeEndpoint(
                loop, host=args.host, port=port, token=token, builder=builder,
                source=args.source,
            ).start()  # fmt: skip
            break
        except UserError as exc:
            if port == 0:
                app.stop()
                loop.stop()
                raise
            say(f"softbody: {exc}; trying a free port")
    say(f"softbody: native clients: softbody client --connect {args.host}:{endpoint.port}"
        + (" --token ..." if token else ""))  # fmt: skip
    return endpoint


def _check_ports(args, token) -> None:
    """Refuse out-of-range ports, and native clients off loopback without a token."""
    from softbody_server.server.native import check_bind

    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port}: must be between 0 and 65535")
    if not 0 <= args.native_port <= 65535:
        raise UserError(f"--native-port {args.native_port}: must be between 0 and 65535")
    if args.native_port:
        try:
            check_bind(args.host, token)
        except UserError:
            raise UserError(
                f"--token is required for native clients when --host is {args.host} "
                "(or turn them off with --native-port 0)"
            ) from None


def _announce(args, loop, app, t0: float, say) -> None:
    """The ready line (sizes once the first topology is out) and where browsers can connect."""
    if app.port != args.port and args.port != 0:
        say(f"softbody: port {args.port} is busy; using {app.port}")
    topo_wait = time.perf_counter() + 5.0
    while loop.topology is None and time.perf_counter() < topo_wait:
        time.sleep(0.01)
    topo = loop.topology
    sizes = (
        f"{topo.particle_count} particles, {topo.spring_count} springs, "
        f"{topo.vertex_count} vertices"
        if topo
        else "building"
    )
    say(f"softbody: {args.source} ready in {time.perf_counter() - t0:.1f} s ({sizes})")
    for line in reachability(args.host, app.port):
        if line.startswith("REACHABLE"):  # a security warning: shown even with --quiet
            print(f"softbody: warning: {line}", file=sys.stderr, flush=True)
        else:
            say(f"softbody: {line}")
    say("softbody: press Ctrl-C to stop", flush=True)
    sys.stdout.flush()


def _serve(args, loop, app, endpoint) -> None:
    """Until the duration ends, the loop stops, Ctrl-C or SIGTERM; then a bounded shutdown."""
    _stop_on_sigterm()
    try:
        if args.duration is not None:
            time.sleep(max(0.0, args.duration))
        else:
            while loop.running:
                time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        # In this order (the endpoint's sessions may wait on commands), bounded: a client that
        # does not read is cut, and a command still running on the simulation thread (a kernel
        # compile, a reload) is left to its daemon thread.
        deadline = time.perf_counter() + SHUTDOWN_SECONDS
        if endpoint is not None:
            endpoint.stop(timeout=0.5 * SHUTDOWN_SECONDS)
        app.stop()
        loop.stop(timeout=min(0.5, max(0.05, deadline - time.perf_counter())))
        if loop.running:
            # Still inside a command: the garbage it leaves (a compile's) takes the interpreter's
            # exit seconds to collect. Exiting, so it need not be collected at all.
            import gc

            gc.freeze()


def run(args) -> int:
    token = args.token if args.token is not None else os.environ.get("SOFTBODY_TOKEN") or None
    _check_ports(args, token)
    logging.basicConfig(
        level=logging.WARNING if args.quiet else logging.INFO,
        format="%(asctime)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    logging.getLogger("websockets").setLevel(logging.WARNING)
    from softbody_server.runtime.builder import default_builder
    from softbody_server.runtime.loop import SimulationLoop
    from softbody_server.server.viewer import RENDER_MODES, ViewerApp

    assert args.render_mode in RENDER_MODES
    say = print if not args.quiet else (lambda *a, **k: None)
    say(f"softbody: building {args.source} ...", flush=True)
    t0 = time.perf_counter()
    simulator = default_builder(
        args.source,
        grid_size=args.grid_size,
        resolution=args.resolution,
        neighbours=args.neighbours,
    )
    limits = _limits(args, simulator, say)
    loop = SimulationLoop(
        simulator, rate=args.rate, stream_hz=args.stream_hz, log_every=args.log_every,
        limits=limits, nice=args.physics_nice,
    )  # fmt: skip
    try:
        app = ViewerApp(
            loop,
            host=args.host,
            port=args.port,
            source=args.source,
            resolution=_resolution(args),
            texture=args.texture,
            render_mode=args.render_mode,
        )
    except OSError as exc:
        reason = exc.strerror or exc
        raise UserError(f"cannot listen on {args.host}:{args.port}: {reason}") from None
    compile_kernels(simulator, app, say)  # the page is up meanwhile and says so
    loop.start()
    endpoint = _start_native(args, loop, token, default_builder, app, say)
    _announce(args, loop, app, t0, say)
    _serve(args, loop, app, endpoint)
    say(f"softbody: stopped; {loop.stats.summary()}")
    return 0
