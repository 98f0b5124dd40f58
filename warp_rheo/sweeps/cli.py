"""``warp-rheo sweep``: the subcommand's parser and its run."""

import argparse
from pathlib import Path

from ..cli_common import get_device, parse_overrides
from ..scene import load_scene
from .grid import SweepError, make_grid, plan_batches, world_scenes
from .run import run_sweep
from .shard import visible_gpu_count
from .table import label

__all__ = ["register", "cmd_sweep", "check_device_name"]


def check_device_name(name: str, option: str) -> None:
    """A shard's device name is 'cpu' or 'cuda:N' with N among the visible GPUs (checked without CUDA contexts)."""
    import re

    if name == "cpu":
        return
    m = re.fullmatch(r"cuda(?::(\d+))?", name)
    if not m:
        raise SweepError(f"{option}: expected cpu or cuda:N, got '{name}'")
    count = visible_gpu_count()
    if int(m.group(1) or 0) >= count:
        raise SweepError(f"{option}: no CUDA device '{name}' here ({count} visible)")


def register(subparsers) -> None:
    """Add ``warp-rheo sweep`` to the CLI."""
    p = subparsers.add_parser(
        "sweep", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="run a scene over a grid of parameter values as batched worlds; write sweep.csv/json/png",
        description="Run SCENE for every point of the grid of --param values (the first varies slowest), as "
                    "batched worlds in one launch per batch, and write DIR/sweep.csv (one row per world), "
                    "DIR/sweep.json (scene, grid, definitions, throughput) and DIR/sweep.png.")
    p.add_argument("scene", help="scene file (TOML)")
    p.add_argument("--param", action="append", metavar="KEY=VALUES", required=True,
                   help="swept key: start:stop:count (linear), start:stop:count:log, or v1,v2,... ; KEY is a "
                        "dotted key (material.kv) or a short name (kv, cd, texture=on,off, k_contact, h_max)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a base-scene key")
    p.add_argument("--steps", type=int, help="steps per world (default simulation.steps)")
    p.add_argument("--device", help="Warp device: cpu, cuda:0, ...; 'cuda' shards over every visible GPU")
    p.add_argument("--devices", help="comma-separated devices, one shard process each (cuda:0,cuda:1)")
    p.add_argument("--shards", type=int, help="number of shard processes (on --device, or cycling --devices)")
    p.add_argument("--dask", metavar="ADDRESS",
                   help="run shards as Dask tasks: a scheduler address (tcp://host:8786) or local:N")
    p.add_argument("--chunk", type=int, default=50, help="steps per captured graph and progress update")
    p.add_argument("--max-batch", type=int, help="most worlds in one launch (default: a whole batch)")
    p.add_argument("--out", default="out/sweep", help="output folder")
    p.add_argument("--no-plot", action="store_true", help="skip sweep.png")
    p.add_argument("--dry-run", action="store_true", help="print the grid and its batches, then exit")
    p.add_argument("--force", action="store_true",
                   help="run worlds whose time step exceeds their stable estimate (recorded in sweep.json)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args) -> int:
    import sys

    overrides = parse_overrides(args.set)
    scene = load_scene(args.scene, overrides)
    if args.steps is not None:
        if args.steps < 1:
            raise SweepError(f"--steps must be >= 1, got {args.steps}")
        scene = scene.with_overrides({"simulation.steps": args.steps})
    if args.max_batch is not None and args.max_batch < 1:
        raise SweepError(f"--max-batch must be >= 1, got {args.max_batch}")
    if args.dry_run:
        grid = make_grid(args.param)
        scenes = world_scenes(scene, grid)
        batches = plan_batches(scenes)
        print(f"{grid.worlds} worlds ({' x '.join(map(str, grid.shape()))}), {len(set(batches))} batches")
        for g in grid.to_dict():
            print(f"  {g['key']} ({g['given']}): {', '.join(label(v) for v in g['values'])}")
        return 0
    device = args.device
    sharded = bool(args.devices or args.shards or args.dask)
    if args.devices:
        for d in args.devices.split(","):
            check_device_name(d.strip(), "--devices")
    elif device is not None and not args.dask:
        if sharded or device == "cuda":
            check_device_name(device, "--device")  # without starting CUDA here: the shards do
        else:
            get_device(device)
    res = run_sweep(scene, args.param, device=device, devices=args.devices, shards=args.shards, dask=args.dask,
                    out=args.out, progress=not args.quiet, plot=not args.no_plot, chunk=args.chunk,
                    max_batch=args.max_batch, force=args.force, notify=lambda line: print(line, file=sys.stderr))
    r, t = res.info["run"], res.table
    nshards = len(r.get("shards", [])) or 1
    rate = r["world_steps_per_second"]
    print(f"{res.info['worlds']} worlds in {len(res.info['batches'])} batches, {nshards} shard(s) on "
          f"{', '.join(r.get('devices', [])) or 'default'}: {r['world_steps']:,} world-steps, stepping "
          f"{r['stepping_seconds']:.2f} s ({rate:,.0f} world-steps/s), total {r['wall_seconds']:.1f} s "
          f"-> {Path(args.out) / 'sweep.csv'}")
    bad = int((~t["finite"]).sum())
    if bad:
        print(f"warning: {bad} of {len(t)} worlds went unstable (finite=false; fail_step and fail_kind in "
              f"sweep.csv)", file=sys.stderr)
    return 0
