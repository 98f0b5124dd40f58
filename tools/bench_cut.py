"""Step time with fracture and cutting on vs off (issue 21, docs/cutting.md).

    python tools/bench_cut.py --device cpu --out tools/results/bench_cut_cpu.json
    python tools/bench_cut.py --device cuda:0 --sizes 6 17 33 65
    python tools/bench_cut.py --device cpu --sphere --out tools/results/bench_cut_sphere_cpu.json

For each box size (points a side, no sphere, on the floor) three variants on one path: ``off`` (no [fracture], no
[blade]: the kernels of today), ``fracture`` (a strain limit no edge reaches: the fracture pass and the element
flags, nothing breaks) and ``blade`` (a scripted blade sweeping through the box: the segment tests too, and edges
and tets going). Graph replays of ``--chunk`` steps, the variants interleaved round by round, the best round of
each (the machine's rate; the others carry whatever else shares it). Nothing is asserted: a measurement.

``--sphere``: a sphere rests on the box's top face in every variant, so the contacts run too: without fracture over
the boundary's triangles, edges and points, with it over the active surface (every declared tet face, lattice edge
and point, docs/cutting.md §4).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def scene_of(n: int, variant: str, precision: str, sphere: bool = False):
    from warp_rheo.scene import scene_from_dict

    spacing = 3.0 / (n - 1)
    # a sphere of 0.5 m on the top face (y = 1.5), a little off the middle (the blade passes x ~ 0)
    ball = {"enabled": True, "radius": 0.5, "position": [0.7, 2.0, 0.1]} if sphere else {"enabled": False}
    tables = {"object": {"points_per_side": [n, n, n], "spacing": spacing, "center": [0.0, 0.0, 0.0]},
              "sphere": ball, "texture": {"enabled": False}, "floor": {"y": -1.6},
              "simulation": {"precision": precision}}
    if variant == "fracture":
        tables["fracture"] = {"enabled": True, "max_strain": 10.0}
    elif variant == "blade":
        # the blade comes down through the box's middle over the run (a little off the lattice planes)
        tables["blade"] = {"enabled": True, "a": [0.3 * spacing, 2.0, -3.0], "b": [0.2 * spacing, 2.0, 3.0],
                           "velocity": [0.0, -2.0, 0.0]}
    return scene_from_dict(tables)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", type=int, nargs="+", default=[6, 17])
    ap.add_argument("--path", default="fused", choices=("fused", "scatter"))
    ap.add_argument("--precision", default="float32", choices=("float32", "float64"))
    ap.add_argument("--chunk", type=int, default=50, help="steps a graph replay")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--sphere", action="store_true", help="a sphere resting on the box: the contacts too")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)

    import warp as wp

    from warp_rheo.sim import Simulator

    wp.config.quiet = True
    results = []
    for n in args.sizes:
        variants = ("off", "fracture", "blade")
        sims = {v: Simulator(scene_of(n, v, args.precision, args.sphere), device=args.device, path=args.path)
                for v in variants}
        fns = {v: sims[v]._step_fn(None, args.chunk) for v in variants}
        best = {v: float("inf") for v in variants}
        for v in variants:
            fns[v]()  # warm (compiled and captured above)
        for _ in range(args.rounds):
            for v in variants:
                # the blade variant restarts when its blade has left the box (2 m/s over 4 m: 2 s)
                if sims[v].time > 1.5:
                    sims[v].reset()
                wp.synchronize_device(sims[v].device)
                t0 = time.perf_counter()
                fns[v]()
                wp.synchronize_device(sims[v].device)
                best[v] = min(best[v], (time.perf_counter() - t0) / args.chunk)
        row = {"points_per_side": n, "points": n ** 3, "path": args.path, "precision": args.precision,
               "sphere": args.sphere,
               "device": str(sims["off"].device), **{f"{v}_us_per_step": best[v] * 1e6 for v in variants},
               "fracture_overhead": best["fracture"] / best["off"] - 1.0,
               "blade_overhead": best["blade"] / best["off"] - 1.0,
               "edges_broken_by_blade": int(sims["blade"].edges_broken()[0])}
        results.append(row)
        what = f"{n}^3 {args.path} {args.precision}{' sphere' if args.sphere else ''}"
        print(f"{what} on {row['device']}: off {row['off_us_per_step']:.1f} us/step, "
              f"fracture {row['fracture_us_per_step']:.1f} ({100 * row['fracture_overhead']:+.1f} %), "
              f"blade {row['blade_us_per_step']:.1f} ({100 * row['blade_overhead']:+.1f} %)")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"command": " ".join(["python", "tools/bench_cut.py", *(argv or sys.argv[1:])]),
                                        "results": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
