"""``warp-rheo view SCENE`` (a live run) and ``warp-rheo view STAGE.usdc`` (a replay): the page in the browser.

This module imports nothing heavy: viser only when the command runs, so ``warp-rheo view --help`` works without
it and the command says in one line what to install (exit 2).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import sys
import threading
from pathlib import Path

from ..cli_common import CliError, get_device, load_scene_args

__all__ = ["register", "cmd_view", "INSTALL_HINT", "VIEW_INSTALL_HINT", "add_view_arguments", "attached_view"]

INSTALL_HINT = ("'warp-rheo view' needs the optional package 'viser', which is not installed "
                "(pip install 'warp-rheo[view]')")
VIEW_INSTALL_HINT = "--view needs the optional package 'viser', which is not installed (pip install 'warp-rheo[view]')"


def add_view_arguments(parser: argparse.ArgumentParser) -> None:
    """``--view``, ``--host``, ``--port`` of ``run``, ``paper`` and ``haptic``: the run shown live in the browser."""
    g = parser.add_argument_group("live view (needs warp-rheo[view]; docs/view.md)")
    g.add_argument("--view", action="store_true",
                   help="also show the run live in the browser (a viewer process of its own; the run and its outputs "
                        "are unchanged); the URL is printed on stderr")
    g.add_argument("--host", default="127.0.0.1",
                   help="--view: address to listen on (127.0.0.1: this machine only; use SSH port forwarding)")
    g.add_argument("--port", type=int, default=8080, help="--view: port of the page (0: any free one)")


@contextlib.contextmanager
def attached_view(args, scene, rate: float = 30.0):
    """The viewer's process for ``--view`` (None without it): ``view.on_chunk`` is the run's callback. A missing
    viser, a bad or busy port: :class:`CliError` (one line) before the run starts. The viewer ends with the block."""
    if not getattr(args, "view", False):
        yield None
        return
    if not _viser_found():
        raise CliError(VIEW_INSTALL_HINT)
    _check_port(args.port)
    from .process import ViewerError, ViewProcess

    try:
        view = ViewProcess(scene, host=args.host, port=args.port, rate=rate, interactive=False)
    except ViewerError as e:
        raise CliError(f"--view: {e}") from None
    print(f"warp-rheo view: {view.url}  (over SSH: ssh -L {view.port}:localhost:{view.port} HOST)",
          file=sys.stderr, flush=True)
    try:
        yield view
    finally:
        view.stop()


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``view`` subcommand to an argparse subparsers object."""
    v = subparsers.add_parser(
        "view", help="a live 3-D view of a scene in the browser, or a replay of a USD stage (needs warp-rheo[view])",
        description="Serve a web page (viser) that shows the object, the floor, the sphere/pointer and the contact "
                    "force while the scene runs, with play/pause/step/reset, speed, dt and material sliders; or "
                    "replay a stage written by `warp-rheo run --usd` with a time slider. Open the printed URL; "
                    "over SSH forward the port (ssh -L PORT:localhost:PORT HOST). See docs/view.md.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    v.add_argument("scene", help="scene file (.toml), built-in scene name (e.g. paper_sphere_drop), or a USD stage "
                                 "(.usd/.usda/.usdc) to replay")
    v.add_argument("--device", help="Warp device: cpu, cuda:0, ... (default: Warp's default)")
    v.add_argument("--dt", type=float, help="time step [s] (default simulation.dt)")
    v.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene key, e.g. material.kv=500")
    v.add_argument("--path", default="auto", choices=("auto", "fused", "scatter", "lattice", "persistent", "tile"),
                   help="step path")
    v.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (127.0.0.1: this machine only; use SSH port forwarding)")
    v.add_argument("--port", type=int, default=8080, help="port of the page (0: any free one)")
    v.add_argument("--rate", type=float, default=30.0, help="[Hz] frames the page samples from the run")
    v.add_argument("--chunk", type=int, default=10, help="steps between two looks at the page's requests")
    v.add_argument("--play", action="store_true", help="start playing at once")
    v.set_defaults(func=cmd_view)
    return v


def _viser_found() -> bool:
    try:
        return importlib.util.find_spec("viser") is not None
    except (ImportError, ValueError):
        return False


def _check_viser() -> None:
    if not _viser_found():
        raise CliError(INSTALL_HINT)


def _check_port(port: int) -> None:
    if not 0 <= port <= 65535:
        raise CliError(f"--port must be 0..65535, got {port}")


def cmd_view(args) -> int:
    _check_viser()
    _check_port(args.port)
    if not args.rate > 0 or args.rate > 240:
        raise CliError(f"--rate must be in (0, 240] Hz, got {args.rate}")
    if args.chunk < 1:
        raise CliError(f"--chunk must be >= 1, got {args.chunk}")
    path = Path(args.scene)
    stop = getattr(args, "stop_event", None) or threading.Event()  # a test's threading.Event
    if path.suffix.lower() in (".usd", ".usda", ".usdc"):
        if args.set or args.dt is not None:
            raise CliError("--set and --dt apply to a scene, not to a replayed stage")
        from .replay import StageReplay
        from .server import ViewServer, serve_forever

        view = _serve(lambda: ViewServer(replay=StageReplay(path), host=args.host, port=args.port))
        try:
            serve_forever(view, stop=stop)
        finally:
            view.stop()
        return 0
    from .process import ViewerError, ViewProcess
    from .sampler import LiveRun

    scene = load_scene_args(args)
    try:
        live = LiveRun(scene, device=get_device(args.device), path=args.path, chunk=args.chunk, rate=args.rate)
    except ValueError as e:
        raise CliError(f"--path {args.path}: {e}") from None
    try:
        view = ViewProcess(live.scene, host=args.host, port=args.port, rate=args.rate, interactive=True)
    except ViewerError as e:
        raise CliError(str(e)) from None
    try:
        live.attach(view)
        if args.play:
            live.play()
        live.start()
        print(f"warp-rheo view: {view.url}  (over SSH: ssh -L {view.port}:localhost:{view.port} HOST; Ctrl-C stops)",
              flush=True)
        try:
            while not stop.wait(0.2) and view.alive():
                pass
        except KeyboardInterrupt:
            pass
    finally:
        live.stop()
        view.stop()
    return 0


def _serve(make):
    try:
        return make()
    except OSError as e:  # the port is taken, or the address is not this machine's
        raise CliError(f"cannot serve the page: {e.strerror or e} (try another --port)") from None
