"""The persistent step against the graph-captured paths: paper-scene steps/s (1 world) and sweep world-steps/s.

    python tools/bench_persistent.py --device cuda:0 --worlds 1 --out tools/results/bench_persistent_h100_1.json
    python tools/bench_persistent.py --device cuda:0 --worlds 1024,16384 --paths fused,lattice,persistent \\
        --layouts 32x1,32x2,64x1,64x2 --out tools/results/bench_persistent_h100_sweeps.json
    python tools/bench_persistent.py --device cpu --worlds 1,4 --seconds 0.5            # does it run

Each row: one scene shape (the paper scene, textured unless ``--untextured``; W worlds that differ in kv, as in
tools/bench_sweep.py), one path and, for the persistent path, one layout ``LANESxWORLDS_PER_BLOCK``
(``--layouts``; a trailing ``s``, e.g. ``256x1s``: the force accumulators in shared memory; ``default``: the
path's own choice; the defaults of 1 world are 128x1, 256x1, 512x1, 256x1s). The rate:
the Simulator's own stepping function of ``--chunk`` steps (``Simulator._step_fn``: a graph of ``chunk`` steps of
the fused and lattice paths' launches, or the persistent path's one launch of ``chunk`` steps), replayed back to
back, the best of five windows over ``--seconds``; compiling and capturing happen before the clock. W = 1 rows
also give the largest sphere-position difference over the paper run (1000 steps, recorded) of each path from
the fused path on the same device (float32; ``--check-float64``: in float64 too, the 1e-9 m of
tests/test_persistent.py).

The targets (issue 19): the paper scene >= 250k steps/s on one H100 (the fused path ~95k), 16,384 paper worlds
>= 20M world-steps/s.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

TARGETS = {1: 250e3, 16384: 20e6}  # steps/s of one world, world-steps/s of 16,384 (issue 19)
DEFAULT_LAYOUTS = {1: ["128x1", "256x1", "512x1", "256x1s"]}


def worlds_of(scene, W: int):
    kv = np.linspace(800.0, 1200.0, W) if W > 1 else [scene.material.kv]
    return [scene.with_overrides({"material.kv": float(k)}) for k in kv] if W > 1 else scene


def make_sim(scenes, device, path: str, layout: str | None):
    from warp_rheo.sim import Simulator

    sim = Simulator(scenes, device=device, path=path)
    if path == "persistent" and layout not in (None, "default"):
        text = layout.lower()
        shared = text.endswith("s")
        lanes, per_block = (int(v) for v in text.rstrip("s").split("x"))
        sim.step_path.lanes, sim.step_path.worlds_per_block = lanes, per_block
        sim.step_path.shared_forces = shared
        if shared and not sim.step_path.shared_points():
            raise ValueError(f"layout {layout}: the block's force accumulators do not fit its shared memory")
    return sim


def rate(sim, seconds: float, chunk: int, windows: int = 5) -> float:
    """World-steps per second: the best of ``windows`` windows of ``seconds / windows``."""
    from warp_rheo._warp import wp

    fn = sim._step_fn(None, chunk)
    fn()  # compile, capture, warm
    wp.synchronize_device(sim.device)
    best = 0.0
    for _ in range(windows):
        reps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / windows:
            fn()
            reps += 1
            if reps % 4 == 0:
                wp.synchronize_device(sim.device)
        wp.synchronize_device(sim.device)
        best = max(best, reps * chunk / (time.perf_counter() - t0))
    return best * sim.model.worlds


def trajectory(scene, device, path, layout, steps):
    sim = make_sim(scene, device, path, layout)
    return sim.run(steps, chunk=50).sphere_q[:, 0, 0]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default=None, help="Warp device (default: Warp's default)")
    p.add_argument("--worlds", default="1,1024,16384", help="comma-separated W values")
    p.add_argument("--paths", default="fused,persistent", help="step paths (comma-separated)")
    p.add_argument("--layouts", default=None,
                   help="persistent layouts LANESxWORLDS_PER_BLOCK[s] (s: shared-memory accumulators), "
                        "comma-separated, or 'default' (default: 128x1,256x1,512x1,256x1s for 1 world, the "
                        "path's own choice for more)")
    p.add_argument("--seconds", type=float, default=2.0, help="timed seconds per row")
    p.add_argument("--chunk", type=int, default=50, help="steps per stepping call")
    p.add_argument("--untextured", action="store_true")
    p.add_argument("--check-float64", action="store_true", help="W = 1: also compare the paths in float64")
    p.add_argument("--out", default=None, help="JSON file (e.g. tools/results/bench_persistent_h100.json)")
    args = p.parse_args(argv)
    try:
        worlds = [int(w) for w in args.worlds.split(",")]
        paths = args.paths.split(",")
        if min(worlds) < 1 or args.chunk < 1 or args.seconds <= 0:
            raise ValueError
    except ValueError:
        print(f"bench_persistent: bad --worlds/--chunk/--seconds: {args.worlds!r}, {args.chunk}, {args.seconds}",
              file=sys.stderr)
        return 2
    bad = [q for q in paths if q not in ("fused", "lattice", "scatter", "persistent")]
    if bad:
        print(f"bench_persistent: unknown path {bad[0]!r}", file=sys.stderr)
        return 2

    from warp_rheo import load_scene
    from warp_rheo._warp import wp
    from warp_rheo.io import machine_info, write_json
    from warp_rheo.paper import PAPER_SCENE

    wp.config.log_level = wp.LOG_WARNING
    device = wp.get_device(args.device)
    scene = load_scene(PAPER_SCENE, {"texture.enabled": not args.untextured})
    rows = []
    print(f"paper scene ({'untextured' if args.untextured else 'textured'}) on {device} ({device.name}), "
          f"chunk {args.chunk}")
    print(f"{'worlds':>7} {'path':>10} {'layout':>8} {'world-steps/s':>14} {'steps/s':>10} {'vs fused':>8} "
          f"{'max |dx| vs fused [m]':>22} {'failed':>6}")
    for W in worlds:
        scenes = worlds_of(scene, W)
        layouts = (args.layouts.split(",") if args.layouts else DEFAULT_LAYOUTS.get(W, ["default"]))
        ref_q = trajectory(scene, device, "fused", None, 1000) if W == 1 else None
        ref64 = None
        if W == 1 and args.check_float64:
            ref64 = trajectory(scene.with_overrides({"simulation.precision": "float64"}), device, "fused", None, 1000)
        fused_rate = None
        for path in paths:
            for layout in (layouts if path == "persistent" else [None]):
                try:
                    sim = make_sim(scenes, device, path, layout)
                    r = rate(sim, args.seconds, args.chunk)
                except (ValueError, RuntimeError) as e:  # a path that does not apply, a block that cannot launch
                    print(f"{W:>7} {path:>10} {layout or '-':>8}  skipped: {str(e).splitlines()[0]}")
                    rows.append({"worlds": W, "path": path, "layout": layout, "skipped": str(e)})
                    continue
                if path == "fused":
                    fused_rate = r
                row = {"worlds": W, "path": path, "layout": layout, "world_steps_per_second": r,
                       "steps_per_second": r / W, "failed_worlds": len(sim.failures()),
                       "kernels": sim.explain(), "target": TARGETS.get(W)}
                if path == "persistent":
                    row["layout_used"] = "{}x{}".format(*sim.step_path.layout()) + (
                        "s" if sim.step_path.shared_points() else "")
                if ref_q is not None:
                    q = trajectory(scene, device, path, layout, 1000)
                    row["max_position_diff_vs_fused_m"] = float(np.abs(q - ref_q).max())
                    if ref64 is not None:
                        q64 = trajectory(scene.with_overrides({"simulation.precision": "float64"}), device, path,
                                         layout, 1000)
                        row["max_position_diff_vs_fused_float64_m"] = float(np.abs(q64 - ref64).max())
                rows.append(row)
                rel = f"{r / fused_rate:.2f}x" if fused_rate else "-"
                dx = row.get("max_position_diff_vs_fused_m")
                dx64 = row.get("max_position_diff_vs_fused_float64_m")
                dxs = "-" if dx is None else f"{dx:.2e}" + ("" if dx64 is None else f" ({dx64:.1e} f64)")
                print(f"{W:>7} {path:>10} {row.get('layout_used', '-'):>8} {r:>14.4g} {r / W:>10.4g} {rel:>8} "
                      f"{dxs:>22} {row['failed_worlds']:>6}", flush=True)
                del sim
    for W, target in TARGETS.items():
        best = max((r["world_steps_per_second"] for r in rows if r["worlds"] == W and "skipped" not in r),
                   default=None)
        if best is not None:
            print(f"target W={W}: {target:.3g} {'world-' if W > 1 else ''}steps/s, best here {best:.3g}"
                  f" ({'met' if best >= target else 'not met'})")
    if args.out:
        write_json(args.out, {"benchmark": "bench_persistent", "machine": machine_info(device), "chunk": args.chunk,
                              "textured": not args.untextured, "seconds": args.seconds, "results": rows})
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
