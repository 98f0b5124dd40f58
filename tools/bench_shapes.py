"""Mesh objects against boxes: build time and step time of the organ (scenes/meshes/organ.obj) voxelised to a
given cell count, on the fused path and on the masked lattice path, against boxes on one device (issue 18).

    python tools/bench_shapes.py --device cuda:0 --organ-cells 210 --out tools/results/bench_shapes_gpu.json
    python tools/bench_shapes.py --device cpu --organ-cells 24 --min-seconds 0.3  # a small check on the CPU
    python tools/bench_shapes.py --registers 90 --organ-cells 24   # the cell kernels' CUDA registers (no GPU)

The organ is scaled to the paper's point mass (100 kg / 216 points a point) and spacing 0.6 m, so its dynamics
are the paper's; the textured sphere falls on it (``--bare``: no sphere and no area term, the step is then the
cell kernel and the point update). Build time: mesh read, voxelisation (winding numbers on the device), lattice,
surface snap, model upload. Step time: a graph-captured step, synchronised (tools/bench_lattice.py's timer),
the least of ``--repeat`` rounds over all rows, the rows interleaved within each round.

Rows: the organ on the fused and on the lattice path (the masked cell kernel: a thread per active column segment
of its bounding grid), the box of the organ's bounding lattice (its grid's points per side) on the lattice path,
and the box of about the organ's cell count on the lattice and fused paths. ``ns/cell-step``: the step's time per
active cell (the organ's voxels, the box's cells); ``vs box``: the box of the bounding lattice's time per cell over
the row's (issue 18 asks >= 80 % for the organ's lattice path on a GPU).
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

from bench_lattice import PAPER_POINT_MASS, time_steps  # noqa: E402


def organ_scene(cells: int, bare: bool = False):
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
    if bare:
        tables["sphere"]["enabled"] = False
        tables["material"] = {"k_area": 0.0}
    return scene_from_dict(tables, ROOT / "scenes" / "bench_organ.toml")


def box_scene(dims, bare=False):
    """A box of ``dims`` points per side at the paper's spacing and point mass, the textured sphere above it."""
    from warp_rheo.scene import scene_from_dict

    h = 0.6
    nx, ny, nz = dims
    top = h * (ny - 1) - 1.5
    tables = {
        "object": {"points_per_side": [nx, ny, nz], "spacing": h, "center": [0.0, top - 0.5 * h * (ny - 1), 0.0],
                   "mass": PAPER_POINT_MASS * nx * ny * nz},
        "sphere": {"enabled": not bare, "position": [-0.2 * h * (nx - 1), top + 1.0, 0.05]},
        "texture": {"enabled": True, "height_map": str(ROOT / "textures/paper_slope_height.png"),
                    "normal_map": str(ROOT / "textures/paper_slope_normal.png")},
    }
    if bare:
        tables["material"] = {"k_area": 0.0}
    return scene_from_dict(tables, ROOT / "scenes" / f"bench_box_{nx}x{ny}x{nz}.toml")


def build(wp, scene, device, path, mass_per_point=True):
    """(row, step function) of one object and path: built, compiled and graph-captured, not yet timed."""
    from warp_rheo.sim import Simulator

    t0 = time.perf_counter()
    if mass_per_point:  # the paper's point mass: build once to count the points, then with the right mass
        from warp_rheo.model import object_lattice

        n = object_lattice(scene, device).point_count
        scene = scene.with_overrides({"object.mass": PAPER_POINT_MASS * n})
    sim = Simulator(scene, device=device, path=path)
    wp.synchronize_device(device)
    build_s = time.perf_counter() - t0
    sim.step(1)
    fn = sim._step_fn(None, 1)
    lat = sim.model.lattice
    cells = len(lat.tets) // 5  # active cells: 5 tets each
    nx, ny, nz = lat.dims
    extra = {}
    if getattr(sim.step_path, "masked", False):
        extra = {"masked": True, "active_segments": sim.step_path.active_segments,
                 "lattice_segment": sim.step_path.segment, "launched_cells": sim.step_path.mask_info["slots"]}
    row = {"path": sim.path, "build_seconds": build_s, "cells": cells, "grid_cells": (nx - 1) * (ny - 1) * (nz - 1),
           "grid_dims": [nx, ny, nz], **extra, **sim.model.counts}
    return row, sim, fn


def time_rows(wp, device, built, min_seconds, repeat):
    """Each row's step time: the least of ``repeat`` rounds, the rows interleaved within a round (a shared
    machine's load then slows every row alike, and only slows a run down)."""
    best = [None] * len(built)
    for _ in range(repeat):
        for i, (_, _, fn) in enumerate(built):
            t = time_steps(fn, lambda: wp.synchronize_device(device), min_seconds)
            best[i] = t if best[i] is None or t[0] < best[i][0] else best[i]
    for (row, sim, _), (per_step, reps) in zip(built, best):
        row.update(seconds_per_step=per_step, steps_timed=reps, seconds_per_cell_step=per_step / row["cells"],
                   failures=len(sim.failures()))


def registers(arch: int, organ_cells: int) -> list[dict]:
    """CUDA registers of the cell kernel (the GPU variant, compiled ahead of time: no GPU needed) of the organ's
    masked lattice path and of the box of its bounding lattice (tools/kernel_registers.py's reader)."""
    import tempfile

    import warp as wp
    from kernel_registers import cubin_registers

    from warp_rheo.model import object_lattice
    from warp_rheo.sim import Simulator

    organ = organ_scene(organ_cells)
    rows = []
    for name, scene in (("organ", organ), ("box", box_scene(object_lattice(organ, "cpu").dims))):
        sim = Simulator(scene, device="cpu", path="lattice")
        sim.serial = False
        ln = sim.launches()[0]
        with tempfile.TemporaryDirectory() as tmp:
            wp.compile_aot_module(ln.kernel.module, arch=arch, module_dir=tmp)
            r, frame = max(r for c in sorted(Path(tmp).glob("*.cubin")) for r in cubin_registers(c))
        rows.append({"object": name, "kernel": ln.name, "registers": r, "frame_bytes": frame})
        print(f"sm_{arch} {name}: {r} registers, {frame} B spilled  {ln.name}", flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--organ-cells", type=int, default=40, help="cells along the organ's longest axis")
    p.add_argument("--min-seconds", type=float, default=0.5)
    p.add_argument("--repeat", type=int, default=3, help="timings of each row; the least is kept")
    p.add_argument("--bare", action="store_true", help="no sphere and no area term: the cell kernel and the update")
    p.add_argument("--registers", type=int, default=None, metavar="ARCH",
                   help="only print the cell kernels' CUDA registers for sm_ARCH (compiled on this machine)")
    p.add_argument("--out", default=None, help="JSON (default tools/results/bench_shapes_<device>.json)")
    a = p.parse_args(argv)
    if a.organ_cells < 2:
        p.error(f"--organ-cells must be at least 2, got {a.organ_cells}")
    if a.repeat < 1:
        p.error(f"--repeat must be at least 1, got {a.repeat}")
    import warp as wp

    wp.config.quiet = True
    wp.init()
    if a.registers is not None:
        rows = registers(a.registers, a.organ_cells)
        if a.out:
            Path(a.out).write_text(json.dumps({"arch": a.registers, "organ_cells": a.organ_cells, "kernels": rows},
                                              indent=1))
        return
    organ_scn = organ_scene(a.organ_cells, a.bare)
    built = []
    for path in ("fused", "lattice"):
        row, sim, fn = build(wp, organ_scn, a.device, path)
        row["object"] = "organ"
        built.append((row, sim, fn))
        print(f"organ: {row['cells']:,} cells of a {row['grid_cells']:,}-cell grid, {row['points']:,} points, "
              f"build {row['build_seconds']:.2f} s ({row['path']})", flush=True)
    dims = built[0][0]["grid_dims"]
    boxes = [(tuple(dims), "lattice")]  # the organ's bounding lattice
    n = round(built[0][0]["cells"] ** (1 / 3)) + 1  # a box of about the organ's cell count
    boxes += [((n, n, n), "lattice"), ((n, n, n), "fused")]
    for d, path in boxes:
        row, sim, fn = build(wp, box_scene(d, a.bare), a.device, path, mass_per_point=False)
        row["object"] = "box " + "x".join(str(v) for v in d)
        row["bounding"] = list(d) == list(dims)
        built.append((row, sim, fn))
        print(f"{row['object']}: {row['cells']:,} cells, build {row['build_seconds']:.2f} s ({row['path']})",
              flush=True)
    time_rows(wp, a.device, built, a.min_seconds, a.repeat)
    rows = [row for row, _, _ in built]
    ref = next(r for r in rows if r.get("bounding"))["seconds_per_cell_step"]
    for r in rows:
        r["box_per_cell_over_this"] = ref / r["seconds_per_cell_step"]
    print(f"{'object':<14} {'path':<8} {'cells':>10} {'grid cells':>11} {'build s':>8} {'ms/step':>9} "
          f"{'ns/cell-step':>13} {'vs box':>7}")
    for r in rows:
        print(f"{r['object']:<14} {r['path']:<8} {r['cells']:>10,} {r['grid_cells']:>11,} {r['build_seconds']:>8.2f} "
              f"{r['seconds_per_step'] * 1e3:>9.3f} {r['seconds_per_cell_step'] * 1e9:>13.2f} "
              f"{r['box_per_cell_over_this'] * 100:>6.0f}%")
    device = wp.get_device(a.device)
    out = {"device": a.device, "device_name": device.name, "warp": wp.config.version, "organ_cells": a.organ_cells,
           "bare": a.bare, "repeat": a.repeat, "min_seconds": a.min_seconds, "rows": rows}
    path = Path(a.out or f"tools/results/bench_shapes_{'cpu' if device.is_cpu else 'gpu'}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(f"-> {path}")


if __name__ == "__main__":
    main()
