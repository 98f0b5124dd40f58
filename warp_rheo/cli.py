"""The ``warp-rheo`` command line (also ``python -m warp_rheo``).

Bad input (a malformed scene, a missing texture, an unwritable folder) is one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import __version__
from .errors import UserError
from .scene import load_scene, parse_value

EXIT_BAD_INPUT = 2
EXIT_FAILED_RUN = 3


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


def _overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise CliError(f"--set expects key=value, got '{pair}'")
        out[key.strip()] = parse_value(value.strip())
    return out


def _load(args) -> object:
    overrides = _overrides(getattr(args, "set", None))
    if getattr(args, "dt", None) is not None:
        overrides["simulation.dt"] = args.dt
    if getattr(args, "steps", None) is not None:
        overrides["simulation.steps"] = args.steps
    return load_scene(args.scene, overrides)


def _device(name):
    from ._warp import wp

    if name is None:
        return None
    try:
        return wp.get_device(name)
    except Exception:
        available = ", ".join(str(d) for d in wp.get_devices())
        raise CliError(f"--device: no Warp device '{name}' here (available: {available})") from None


def _simulator(scene, args):
    from .sim import create_simulator

    try:
        return create_simulator(scene, device=_device(args.device), path=args.path)
    except ValueError as e:
        raise CliError(f"--path {args.path}: {e}") from None


def cmd_run(args) -> int:
    scene_path = Path(args.scene)
    if scene_path.suffix.lower() in (".usd", ".usda", ".usdc"):
        from .usd_io import scene_from_stage

        overrides = _overrides(args.set)
        if args.dt is not None:
            overrides["simulation.dt"] = args.dt
        if args.steps is not None:
            overrides["simulation.steps"] = args.steps
        scene = scene_from_stage(scene_path, overrides)
    else:
        scene = _load(args)
    if args.explain:
        sim = _simulator(scene, args)
        print(f"{scene.name}: {sim.model.counts} (path {sim.path})")
        for line in sim.explain():
            print("  " + line)
        return 0
    from .runner import run_scene

    if not args.force:
        try:
            from .stability import check_dt
        except ImportError:  # pragma: no cover
            check_dt = None
        if check_dt is not None:
            check_dt(scene)
    try:
        out = run_scene(scene, args.out, device=_device(args.device), progress=not args.quiet,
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

    scene = load_scene(args.scene or paper_scene_path(), _overrides(args.set))
    rep = run_paper(args.out, device=_device(args.device), scene=scene, progress=not args.quiet, usd=args.usd,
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

    for mod in ("stability", "sweep", "haptics.cli"):
        try:
            module = __import__(f"warp_rheo.{mod}", fromlist=["register"])
        except ImportError:
            continue
        if hasattr(module, "register"):
            module.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CliError, UserError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
