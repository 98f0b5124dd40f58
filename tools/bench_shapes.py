"""Mesh objects against boxes: build time and step time of the organ (scenes/meshes/organ.obj) voxelised to a
given cell count, against a box lattice with the same number of cells, on one device (issue 18).

    python tools/bench_shapes.py --device cuda:0 --organ-cells 210 --out tools/results/bench_shapes_gpu.json
    python tools/bench_shapes.py --device cpu --organ-cells 40            # a small check on the CPU

The organ is scaled to the paper's point mass (100 kg / 216 points a point) and spacing 0.6 m, so its dynamics
are the paper's; the textured sphere falls on it. Build time: mesh read, voxelisation (winding numbers on the
device), lattice, surface snap, model upload. Step time: a graph-captured step, synchronised (tools/
bench_lattice.py's timer). The box of the same cell count runs the lattice path and the fused path; a mesh
object takes the fused path (the lattice path needs the full box).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from bench_lattice import PAPER_POINT_MASS, lattice_scene, time_steps  # noqa: E402


def organ_scene(cells: int):
    from warp_rheo.scene import scene_from_dict
    from warp_rheo.shapes import load_mesh

    mesh = load_mesh(ROOT / "scenes/meshes/organ.obj")
    extent = float((mesh.bounds[1] - mesh.bounds[0]).max())
    scale = 0.6 * cells / extent  # spacing 0.6 m at `cells` along the longest axis
    lo, hi = mesh.bounds * scale
    tables = {
        "object": {"mesh": str(ROOT / "scenes/meshes/organ.obj"), "scale": scale, "cells": cells,
                   "translate": [0.0, -2.0 - lo[1] + 0.01, 0.0], "mass": 1.0},
        "sphere": {"position": [0.0, hi[1] - lo[1] - 2.0 + 1.5, 0.0]},
        "texture": {"enabled": True, "height_map": str(ROOT / "textures/paper_slope_height.png"),
                    "normal_map": str(ROOT / "textures/paper_slope_normal.png")},
    }
    return scene_from_dict(tables, ROOT / "scenes" / "bench_organ.toml")


def bench(wp, scene, device, path, min_seconds, mass_per_point=True):
    from warp_rheo.sim import Simulator

    t0 = time.perf_counter()
    if mass_per_point:  # the paper's point mass: build once to count the points, then with the right mass
        from warp_rheo.model import object_lattice

        n = object_lattice(scene, device).point_count
        scene = scene.with_overrides({"object.mass": PAPER_POINT_MASS * n})
    sim = Simulator(scene, device=device, path=path)
    wp.synchronize_device(device)
    build = time.perf_counter() - t0
    sim.step(1)
    fn = sim._step_fn(None, 1)
    per_step, reps = time_steps(fn, lambda: wp.synchronize_device(device), min_seconds)
    lat = sim.model.lattice
    cells = int(getattr(lat, "cell_mask", None).sum()) if getattr(lat, "cell_mask", None) is not None else (
        len(lat.tets) // 5)
    return {"path": sim.path, "build_seconds": build, "seconds_per_step": per_step, "steps_timed": reps,
            "cells": cells, "seconds_per_cell_step": per_step / cells, "failures": len(sim.failures()),
            **sim.model.counts}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--organ-cells", type=int, default=40, help="cells along the organ's longest axis")
    p.add_argument("--min-seconds", type=float, default=0.5)
    p.add_argument("--out", default="tools/results/bench_shapes_cpu.json")
    a = p.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    wp.init()
    rows = []
    organ = bench(wp, organ_scene(a.organ_cells), a.device, "auto", a.min_seconds)
    organ["object"] = "organ"
    rows.append(organ)
    print(f"organ: {organ['cells']:,} cells, {organ['points']:,} points, build {organ['build_seconds']:.2f} s, "
          f"{organ['seconds_per_step'] * 1e3:.3f} ms a step ({organ['path']})", flush=True)
    n = round(organ["cells"] ** (1 / 3)) + 1  # a box of about the same number of cells
    for path in ("lattice", "fused"):
        box = bench(wp, lattice_scene(n), a.device, path, a.min_seconds, mass_per_point=False)
        box["object"] = f"box {n}^3"
        rows.append(box)
        print(f"box {n}^3: {box['cells']:,} cells, build {box['build_seconds']:.2f} s, "
              f"{box['seconds_per_step'] * 1e3:.3f} ms a step ({box['path']})", flush=True)
    print(f"{'object':<10} {'path':<8} {'cells':>10} {'build s':>8} {'ms/step':>9} {'ns/cell-step':>13}")
    for r in rows:
        print(f"{r['object']:<10} {r['path']:<8} {r['cells']:>10,} {r['build_seconds']:>8.2f} "
              f"{r['seconds_per_step'] * 1e3:>9.3f} {r['seconds_per_cell_step'] * 1e9:>13.2f}")
    device = wp.get_device(a.device)
    out = {"device": a.device, "device_name": device.name, "warp": wp.config.version, "rows": rows}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"-> {a.out}")


if __name__ == "__main__":
    main()
