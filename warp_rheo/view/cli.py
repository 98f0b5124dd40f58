"""``warp-rheo view SCENE`` (a live run) and ``warp-rheo view STAGE.usdc`` (a replay): the page in the browser.

This module imports nothing heavy: viser only when the command runs, so ``warp-rheo view --help`` works without
it and the command says in one line what to install (exit 2).
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

from ..cli_common import CliError, get_device, load_scene_args

__all__ = ["register", "cmd_view", "INSTALL_HINT"]

INSTALL_HINT = ("'warp-rheo view' needs the optional package 'viser', which is not installed "
                "(pip install 'warp-rheo[view]')")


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
    v.add_argument("--path", default="auto", choices=("auto", "fused", "scatter", "lattice"), help="step path")
    v.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (127.0.0.1: this machine only; use SSH port forwarding)")
    v.add_argument("--port", type=int, default=8080, help="port of the page (0: any free one)")
    v.add_argument("--rate", type=float, default=30.0, help="[Hz] frames the page samples from the run")
    v.add_argument("--cpu-budget", type=float, metavar="PERCENT",
                   help="keep the view's thread within this share of a core, lowering its rate (default: no limit)")
    v.add_argument("--chunk", type=int, default=10, help="steps between two looks at the page's requests")
    v.add_argument("--play", action="store_true", help="start playing at once")
    v.set_defaults(func=cmd_view)
    return v


def _check_viser() -> None:
    try:
        found = importlib.util.find_spec("viser") is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        raise CliError(INSTALL_HINT)


def cmd_view(args) -> int:
    _check_viser()
    if not 0 <= args.port <= 65535:
        raise CliError(f"--port must be 0..65535, got {args.port}")
    if not args.rate > 0 or args.rate > 240:
        raise CliError(f"--rate must be in (0, 240] Hz, got {args.rate}")
    if args.cpu_budget is not None and not 0 < args.cpu_budget <= 100:
        raise CliError(f"--cpu-budget must be a percentage in (0, 100], got {args.cpu_budget}")
    if args.chunk < 1:
        raise CliError(f"--chunk must be >= 1, got {args.chunk}")
    path = Path(args.scene)
    from .server import ViewServer, serve_forever

    if path.suffix.lower() in (".usd", ".usda", ".usdc"):
        if args.set or args.dt is not None:
            raise CliError("--set and --dt apply to a scene, not to a replayed stage")
        from .replay import StageReplay

        view = _serve(lambda: ViewServer(replay=StageReplay(path), host=args.host, port=args.port))
        live = None
    else:
        from .sampler import LiveRun

        scene = load_scene_args(args)
        try:
            live = LiveRun(scene, device=get_device(args.device), path=args.path, chunk=args.chunk, rate=args.rate,
                           cpu_budget=None if args.cpu_budget is None else args.cpu_budget / 100.0)
        except ValueError as e:
            raise CliError(f"--path {args.path}: {e}") from None
        view = _serve(lambda: ViewServer(live=live, host=args.host, port=args.port))
        if args.play:
            live.play()
        live.start()
    try:
        serve_forever(view, stop=getattr(args, "stop_event", None))  # a test's threading.Event
    finally:
        if live is not None:
            live.stop()
        view.stop()
    return 0


def _serve(make):
    try:
        return make()
    except OSError as e:  # the port is taken, or the address is not this machine's
        raise CliError(f"cannot serve the page: {e.strerror or e} (try another --port)") from None
