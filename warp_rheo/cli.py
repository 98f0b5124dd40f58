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
from .scene import load_scene

__all__ = ["main", "build_parser", "EXIT_BAD_INPUT", "EXIT_FAILED_RUN", "CliError"]

# kept for code that used the old private names of this module
_overrides, _load, _device = parse_overrides, load_scene_args, get_device


def _simulator(scene, args):
    from .sim import create_simulator

    try:
        return create_simulator(scene, device=get_device(args.device), path=args.path)
    except ValueError as e:
        raise CliError(f"--path {args.path}: {e}") from None


def cmd_run(args) -> int:
    scene_path = Path(args.scene)
    if scene_path.suffix.lower() in (".usd", ".usda", ".usdc"):
        from .usd_io import scene_from_stage

        overrides = parse_overrides(args.set)
        if args.dt is not None:
            overrides["simulation.dt"] = args.dt
        if args.steps is not None:
            overrides["simulation.steps"] = args.steps
        scene = scene_from_stage(scene_path, overrides)
    else:
        scene = load_scene_args(args)
    if args.explain:
        sim = _simulator(scene, args)
        print(f"{scene.name}: {sim.model.counts} (path {sim.path})")
        for line in sim.explain():
            print("  " + line)
        return 0
    from .runner import run_scene

    if not args.force:
        from .stability import check_dt

        check_dt(scene)
    try:
        out = run_scene(scene, args.out, device=get_device(args.device), progress=not args.quiet,
                        usd_path=args.usd, usd_every=args.usd_every, path=args.path)
    except ValueError as e:  # a step path that does not apply to this scene
        raise CliError(f"--path {args.path}: {e}") from None
    s = out.summary
    print(f"{s['steps']} steps of {s['dt']:g} s on {s['device']}: {s['wall_seconds']:.3f} s "
          f"({s['steps_per_second']:.0f} steps/s) -> {args.out}")
    if s["failure"]:
        f = s["failure"]
        print(f"error: the run went unstable at step {f['step']} ({f['kind']} produced a non-finite or runaway "
              f"value); results up to that step are in {args.out}", file=sys.stderr)
        return EXIT_FAILED_RUN
    return 0


def cmd_paper(args) -> int:
    from .paper import paper_scene_path, run_paper

    scene = load_scene(args.scene or paper_scene_path(), parse_overrides(args.set))
    rep = run_paper(args.out, device=get_device(args.device), scene=scene, progress=not args.quiet, usd=args.usd,
                    usd_every=args.usd_every)
    print(f"paper experiment on {rep['device']}: sideways displacement with texture {rep['sideways_texture_m']:.3f} m, "
          f"without {rep['sideways_notexture_m']:.3f} m -> {Path(args.out) / 'paper_xy.png'}")
    return 0 if rep["finite"] else EXIT_FAILED_RUN


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="warp-rheo", description="Haptic rheological soft-object simulation (Warp).")
    p.add_argument("--version", action="version", version=f"warp-rheo {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run a scene (TOML, or a USD stage written by --usd)")
    r.add_argument("scene")
    r.add_argument("--device", help="Warp device: cpu, cuda:0, ... (default: Warp's default)")
    r.add_argument("--steps", type=int, help="number of steps (default simulation.steps)")
    r.add_argument("--dt", type=float, help="time step [s] (default simulation.dt)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene key, e.g. material.kv=500")
    r.add_argument("--out", default="out/run", help="output folder (sphere.csv, summary.json)")
    r.add_argument("--usd", help="also write a USD stage (.usda or .usdc)")
    r.add_argument("--usd-every", type=int, default=10, help="time-sample every K steps")
    r.add_argument("--explain", action="store_true", help="list the kernels one step launches, then exit")
    r.add_argument("--path", default="auto", choices=("auto", "fused", "scatter", "lattice"),
                   help="step path (default auto: lattice on the CPU and on a GPU from 20k points, all worlds "
                        "together, else fused; see warp_rheo.sim.auto_path)")
    r.add_argument("--force", action="store_true", help="run even if dt exceeds the stable estimate")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_run)

    pp = sub.add_parser("paper", help="the paper's experiment with and without texture, and its figure")
    pp.add_argument("--device")
    pp.add_argument("--out", default="out/paper")
    pp.add_argument("--scene", help="scene file (default scenes/paper_sphere_drop.toml)")
    pp.add_argument("--set", action="append", metavar="KEY=VALUE")
    pp.add_argument("--usd", choices=("usda", "usdc", "usd"), help="also write paper_texture.EXT and "
                    "paper_notexture.EXT, USD stages of the two runs, into --out")
    pp.add_argument("--usd-every", type=int, default=10, help="time-sample every K steps")
    pp.add_argument("--quiet", action="store_true")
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


SUBCOMMANDS = (("check", _stability), ("sweep", _sweeps), ("haptic", _haptics))

# third-party packages that only an extra installs: top-level module name -> extra of pyproject.toml
OPTIONAL_PACKAGES = {"distributed": "cluster", "dask": "cluster"}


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
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
