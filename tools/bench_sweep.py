"""Sweep throughput: world-steps per second against the number of worlds W, for the paper scene.

Each row times the sweep's own stepping path (``warp_rheo.sweep.BatchRunner``: the Simulator's launches plus
the on-device outcome reduction, captured as graphs of ``--chunk`` steps, one host check per chunk) over
``--steps`` steps of W worlds that differ in kv (so every per-world parameter table is [W, ...], as in a real
sweep). Building the model, compiling and capturing the graphs happen before the clock starts; the clock
starts and stops on a synchronised device. The default 1000 steps are the whole paper run: the fall, the
contact and the rebound, so the figure is what a 1000-step paper sweep gets.

With ``--devices cuda:0,cuda:1,...`` each row is instead a sharded sweep, one process per device
(``warp_rheo.shard``), and the rate is the world-steps of all shards over the slowest shard's stepping time.

    python tools/bench_sweep.py --device cpu --worlds 1,4,16,64,256,1024
    python tools/bench_sweep.py --device cuda:0                      # W = 1 ... 16384
    python tools/bench_sweep.py --devices cuda:0,cuda:1,cuda:2,cuda:3 --worlds 4096,16384,65536
    python tools/bench_sweep.py --compare out/sweep_1gpu out/sweep_4gpu   # same table?
"""

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from warp_rheo import load_scene  # noqa: E402
from warp_rheo.io import machine_info, write_json  # noqa: E402

TARGET = 20e6  # world-steps per second for the paper scene on one H100 or H200 (issue 6)


def worlds_of(scene, W: int, textured: bool):
    kv = np.linspace(800.0, 1200.0, W) if W > 1 else [scene.material.kv]
    return [scene.with_overrides({"material.kv": float(k), "texture.enabled": textured}) for k in kv]


def bench_one(scene, W: int, steps: int, device, chunk: int, textured: bool, sim_options: dict) -> dict:
    from warp_rheo._warp import wp
    from warp_rheo.sweep import BatchRunner

    t0 = time.perf_counter()
    runner = BatchRunner(worlds_of(scene, W, textured), device=device, chunk=chunk, **sim_options)
    runner.prepare(steps)  # compile + capture: outside the clock
    wp.synchronize_device(runner.device)
    build = time.perf_counter() - t0
    cpu0 = time.process_time()
    runner.advance(steps)  # synchronised at both ends
    cpu = time.process_time() - cpu0
    t = runner.stepping_seconds
    out = runner.outcomes()
    return {"worlds": W, "steps": steps, "seconds": t, "world_steps_per_second": W * steps / t,
            # on the CPU Warp runs the kernels in this thread: per CPU-second is free of other load on the machine
            "cpu_seconds": cpu,
            "world_steps_per_cpu_second": W * steps / cpu if cpu > 0 and runner.device.is_cpu else None,
            "steps_per_second": steps / t, "build_seconds": build, "finite_worlds": int(out["finite"].sum()),
            "path": getattr(runner.sim, "path", "scatter"), "kernels": runner.sim.explain(),
            "device": str(runner.device)}


def bench_sharded(scene, W: int, steps: int, devices: list[str], chunk: int, textured: bool) -> dict:
    from warp_rheo.sweep import run_sweep

    kv = np.linspace(800.0, 1200.0, W) if W > 1 else np.array([scene.material.kv])
    base = scene.with_overrides({"texture.enabled": textured, "simulation.steps": steps})
    res = run_sweep(base, {"kv": kv}, devices=devices, chunk=chunk)
    r = res.info["run"]
    return {"worlds": W, "steps": steps, "seconds": r["stepping_seconds"],
            "world_steps_per_second": r["world_steps_per_second"], "wall_seconds": r["wall_seconds"],
            "finite_worlds": res.info["finite_worlds"], "shards": r["shards"], "devices": devices}


def compare(dir_a: str, dir_b: str, tolerance: float) -> int:
    """Print the largest difference of every column of two sweep tables; exit 1 if an outcome is off."""
    from warp_rheo.sweep import compare_tables, read_sweep_csv

    a, b = (read_sweep_csv(Path(d) / "sweep.csv") for d in (dir_a, dir_b))
    diff = compare_tables(a, b)
    bad = []
    print(f"{dir_a} vs {dir_b}: {len(a)} worlds")
    for name, d in diff.items():
        kind = "max |a - b|" if isinstance(d, float) else "rows differing"
        print(f"  {name:<24} {kind}: {d:.3g}" if isinstance(d, float) else f"  {name:<24} {kind}: {d}")
        if (isinstance(d, float) and d > tolerance) or (not isinstance(d, float) and d):
            bad.append(name)
    print("same table" + (f" within {tolerance:g} m" if not bad else "") if not bad else f"DIFFERENT: {', '.join(bad)}")
    return 1 if bad else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default=None, help="Warp device (default: Warp's default)")
    p.add_argument("--devices", help="comma-separated devices: one shard process each (sharded rows)")
    p.add_argument("--worlds", help="comma-separated W values (default 1..1024 on CPU, 1..16384 on GPU)")
    p.add_argument("--steps", type=int, default=1000, help="timed steps per row (default 1000, the paper run)")
    p.add_argument("--chunk", type=int, default=50, help="steps per captured graph")
    p.add_argument("--scene", default=str(REPO / "scenes" / "paper_sphere_drop.toml"))
    p.add_argument("--no-texture", action="store_true", help="texture off (the plain contact kernel)")
    p.add_argument("--no-graph", action="store_true", help="launch kernels directly instead of graphs")
    p.add_argument("--path", default="auto", choices=("auto", "fused", "scatter", "lattice", "persistent"),
                   help="step path")
    p.add_argument("--out", help="JSON path (default tools/results/bench_sweep_<cpu|gpu>.json)")
    p.add_argument("--compare", nargs=2, metavar="DIR", help="compare two sweep outputs (sweep.csv) and exit")
    p.add_argument("--tolerance", type=float, default=1e-5, help="[m] for --compare (default 1e-5)")
    args = p.parse_args(argv)
    if args.compare:
        return compare(*args.compare, args.tolerance)

    from warp_rheo._warp import wp

    scene = load_scene(args.scene)
    devices = [d.strip() for d in args.devices.split(",")] if args.devices else None
    device = wp.get_device(devices[0] if devices else args.device)
    kind = "cpu" if device.is_cpu else "gpu"
    if args.worlds:
        worlds = [int(w) for w in args.worlds.split(",")]
    else:
        worlds = [1, 4, 16, 64, 256, 1024] if device.is_cpu else [1, 4, 16, 64, 256, 1024, 4096, 16384]
    sim_options = {"use_graph": False} if args.no_graph else {}
    sim_options["path"] = args.path
    textured = not args.no_texture
    rows = []
    load_before = os.getloadavg()
    label = f"{len(devices)} x {device.name}" if devices else f"{device} ({device.name})"
    print(f"paper scene sweep throughput on {label}, {args.steps} steps, texture {'on' if textured else 'off'}")
    print(f"{'W':>7} {'seconds':>9} {'world-steps/s':>15} {'per CPU-s':>11} {'steps/s':>10} {'build s':>8}  finite")
    for W in worlds:
        if devices:
            r = bench_sharded(scene, W, args.steps, devices, args.chunk, textured)
            r.setdefault("build_seconds", r["wall_seconds"] - r["seconds"])
            r.setdefault("steps_per_second", args.steps / r["seconds"])
        else:
            r = bench_one(scene, W, args.steps, device, args.chunk, textured, sim_options)
        rows.append(r)
        per_cpu = r.get("world_steps_per_cpu_second")
        per_cpu = f"{per_cpu:>11,.0f}" if per_cpu else f"{'-':>11}"
        print(f"{W:>7} {r['seconds']:>9.3f} {r['world_steps_per_second']:>15,.0f} {per_cpu} "
              f"{r['steps_per_second']:>10,.1f} {r['build_seconds']:>8.2f}  {r['finite_worlds']}/{W}", flush=True)
    best = max(rows, key=lambda r: r["world_steps_per_second"])
    verdict = "met" if best["world_steps_per_second"] >= TARGET else "NOT met"
    print(f"best: {best['world_steps_per_second']:,.0f} world-steps/s at W = {best['worlds']}"
          + ("" if device.is_cpu else f" (target {TARGET:,.0f}: {verdict})"))
    out = Path(args.out) if args.out else REPO / "tools" / "results" / f"bench_sweep_{kind}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, {
        "benchmark": "sweep throughput, paper scene (warp_rheo.sweep.BatchRunner)",
        "command": "python tools/bench_sweep.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": machine_info(device), "devices": devices, "scene": args.scene, "steps": args.steps,
        "chunk": args.chunk, "texture": textured, "use_graph": not args.no_graph,
        "target_world_steps_per_second": TARGET, "results": rows,
        "best": {"worlds": best["worlds"], "world_steps_per_second": best["world_steps_per_second"]},
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        # other work on the machine slows the CPU rows: 1-minute load average before and after
        "load_average": [load_before[0], os.getloadavg()[0]], "cpu_count": os.cpu_count(),
    })
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
