"""The ``warp-rheo`` command line (also ``python -m warp_rheo``).

Bad input (a malformed scene, a missing texture, an unwritable folder) is one line on stderr and exit code 2.

This module is the top of the package's import graph: nothing imports it but ``__main__``. What subcommands
share (exit codes, ``--set`` parsing, scene loading, device lookup, CliError) is in :mod:`warp_rheo.cli_common`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import __version__
from .cli_common import (
    EXIT_BAD_INPUT,
    EXIT_FAILED_RUN,
    USER_ERRORS,
    CliError,
    get_device,
    load_scene_args,
    parse_overrides,
)
from .errors import UserError
from .scene import load_scene
from .view.cli import add_view_arguments, attached_view

__all__ = ["main", "build_parser", "EXIT_BAD_INPUT", "EXIT_FAILED_RUN", "CliError"]

# kept for code that used the old private names of this module
_overrides, _load, _device = parse_overrides, load_scene_args, get_device


def _simulator(scene, args):
    from .sim import create_simulator

    try:
        return create_simulator(scene, device=get_device(args.device), path=args.path)
    except UserError:  # a texture, a folder, the memory: its own one line, not the step path's
        raise
    except ValueError as e:
        raise CliError(f"--path {args.path}: {e}") from None


def cmd_run(args) -> int:
    scene_path = Path(args.scene)
    scene = load_scene_args(args)  # a scene file, a built-in name, or a USD stage
    if args.explain:
        from .memory import check_memory

        check_memory(scene, 1, get_device(args.device), path=args.path)
        sim = _simulator(scene, args)
        print(f"{scene.name}: {sim.model.counts} (path {sim.path})")
        for line in sim.explain():
            print("  " + line)
        return 0
    from .runner import failure_line, run_exit_code, run_scene

    with attached_view(args, scene) as view:
        out = run_scene(scene, args.out, device=get_device(args.device), progress=not args.quiet,
                        usd_path=args.usd, usd_every=args.usd_every, path=args.path, force=args.force,
                        inputs=[scene_path], callback=view.on_chunk if view else None)
    s = out.summary
    rate = f"{s['steps_per_second']:.0f} steps/s" if s["steps_per_second"] else "no steps"
    print(f"{s['steps']} steps of {s['dt']:g} s on {s['device']}: {s['wall_seconds']:.3f} s ({rate}) -> {args.out}")
    line = failure_line(s, args.out)
    if line:
        print(f"error: {line}", file=sys.stderr)
    return run_exit_code(s)


def cmd_paper(args) -> int:
    from .paper import failure_line, paper_scene_path, run_paper

    scene = load_scene(args.scene or paper_scene_path(), parse_overrides(args.set))
    with attached_view(args, scene) as view:
        rep = run_paper(args.out, device=get_device(args.device), scene=scene, progress=not args.quiet, usd=args.usd,
                        usd_every=args.usd_every, force=args.force, callback=view.on_chunk if view else None)
    line = failure_line(rep, args.out)
    if line:
        print(f"error: {line}", file=sys.stderr)
        return EXIT_FAILED_RUN
    print(f"paper experiment on {rep['device']}: sideways displacement (X only) with texture "
          f"{rep['sideways_texture_m']:.3f} m, without {rep['sideways_notexture_m']:.3f} m "
          f"-> {Path(args.out) / 'paper_xy.png'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="warp-rheo", description="Haptic rheological soft-object simulation (Warp).",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--version", action="version", version=f"warp-rheo {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="more messages on stderr (-v: what warp_rheo does; -vv: also Warp's own, with compile times)")
    p.add_argument("-q", "--silent", dest="silent", action="count", default=0, help="errors only on stderr")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a scene (TOML, or a USD stage written by --usd)",
                       description="Run a scene and write sphere.csv and summary.json (and a USD stage with --usd).",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument("scene", help="scene file (.toml), built-in scene name (e.g. paper_sphere_drop) or USD stage")
    r.add_argument("--device", help="Warp device: cpu, cuda:0, ... (default: Warp's default)")
    r.add_argument("--steps", type=int, help="number of steps (default simulation.steps)")
    r.add_argument("--dt", type=float, help="time step [s] (default simulation.dt)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene key, e.g. material.kv=500")
    r.add_argument("--out", default="out/run", help="output folder (sphere.csv, summary.json)")
    r.add_argument("--usd", help="also write a USD stage (.usda or .usdc)")
    r.add_argument("--usd-every", type=int, default=10, help="time-sample every K steps")
    r.add_argument("--explain", action="store_true", help="list the kernels one step launches, then exit")
    r.add_argument("--path", default="auto", choices=("auto", "fused", "scatter", "lattice", "persistent", "tile"),
                   help="step path (default auto: on the CPU the one measured fastest on this machine for this "
                        "scene shape, cached (WARP_RHEO_AUTOTUNE=0: lattice); on a GPU lattice from 20k points, "
                        "all worlds together, else fused; see warp_rheo.paths.auto_path)")
    r.add_argument("--force", action="store_true", help="run even if dt exceeds the stable estimate")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    add_view_arguments(r)
    r.set_defaults(func=cmd_run)

    pp = sub.add_parser("paper", help="the paper's experiment with and without texture, and its figure",
                        description="The sphere dropped on the object with and without texture (paper Fig. 10): "
                                    "paper_xy.png, both runs' CSV and summaries.",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    pp.add_argument("--device", help="Warp device: cpu, cuda:0, ... (default: Warp's default)")
    pp.add_argument("--out", default="out/paper", help="output folder")
    pp.add_argument("--scene", help="scene file or built-in name (default: the built-in paper_sphere_drop)")
    pp.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene key")
    pp.add_argument("--force", action="store_true",
                    help="run even if dt exceeds the stable estimate (recorded in the summaries)")
    pp.add_argument("--usd", choices=("usda", "usdc", "usd"), help="also write paper_texture.EXT and "
                    "paper_notexture.EXT, USD stages of the two runs, into --out")
    pp.add_argument("--usd-every", type=int, default=10, help="time-sample every K steps")
    pp.add_argument("--quiet", action="store_true", help="no progress bar")
    add_view_arguments(pp)
    pp.set_defaults(func=cmd_paper)

    for name, importer in SUBCOMMANDS:
        register_subcommand(sub, name, importer)
    return p


# ---- subcommands of other modules --------------------------------------------------------------------------
# Each module is imported by a plain import statement (so tests/test_imports.py sees the edge) and must have
# ``register(subparsers)``. An ImportError is a bug and stops the CLI, except a ModuleNotFoundError for one of
# OPTIONAL_PACKAGES: then the command is still listed and says what to install when it is called.

def _stability():
    from . import stability

    return stability


def _sweeps():
    from .sweeps import cli

    return cli


def _haptics():
    from .haptics import cli

    return cli


def _view():
    from .view import cli

    return cli


SUBCOMMANDS = (("check", _stability), ("sweep", _sweeps), ("haptic", _haptics), ("view", _view))

# third-party packages that only an extra installs: top-level module name -> extra of pyproject.toml
OPTIONAL_PACKAGES = {"distributed": "cluster", "dask": "cluster", "viser": "view"}


def register_subcommand(subparsers, name: str, importer) -> None:
    """``importer().register(subparsers)``; for a missing optional package, a stub ``name`` that says so."""
    try:
        module = importer()
    except ModuleNotFoundError as e:
        top = (e.name or "").partition(".")[0]
        if top not in OPTIONAL_PACKAGES:
            raise
        _register_unavailable(subparsers, name, e.name, OPTIONAL_PACKAGES[top])
        return
    module.register(subparsers)


def _register_unavailable(subparsers, name: str, missing: str, extra: str) -> None:
    message = (f"'warp-rheo {name}' needs the optional package '{missing}', which is not installed "
               f"(pip install 'warp-rheo[{extra}]')")
    p = subparsers.add_parser(name, help=f"(unavailable: needs {missing}, pip install 'warp-rheo[{extra}]')",
                              add_help=False)
    p.add_argument("args", nargs=argparse.REMAINDER)

    def unavailable(args) -> int:
        raise CliError(message)

    p.set_defaults(func=unavailable)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .log import set_verbosity

    set_verbosity(args.verbose, args.silent)
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
