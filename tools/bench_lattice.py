"""Large-lattice scaling benchmark: steps per second, bytes a step must move, achieved bandwidth.

    python tools/bench_lattice.py --device cuda:0 --sizes 6,17,33,65,129 --out tools/results/bench_lattice_gpu.json

Each size n is a cube of n^3 points at the paper's spacing (0.6 m) and the paper's per-point mass
(100 kg / 216 points), so the paper's material, floor and contact constants are stable at the paper's
dt = 1e-3 s for every n (the local dynamics of a point do not change with n). The textured sphere falls on
the top face, so every kernel of the paper scene runs. The step is graph-captured; timings synchronise.

Bytes a step must move at the least (float32): the state read and written once (positions and velocities of
every point, the Voigt fraction of every edge) plus the constants the path must read: the general path's
per-element indices and rest constants (edge indices and rest lengths, triangle indices and rest areas, tet
indices and rest volumes) and inverse masses; the lattice path (index arithmetic, one row of class constants)
only the inverse masses.
The achieved bandwidth divides that by the time per step and is compared with a device-to-device copy
measured in the same run. Optional: ``--newton`` times Newton's SolverSemiImplicit on the same lattice.

``--path tile`` (warp_rheo/tile_path.py; ``--tile X,Y,SEG`` its layout): the same least bytes as the lattice path.
On the lattice and tile paths each result also carries the bytes each kernel moves, counted from its loads and
stores (``warp_rheo.tile_path.tile_bytes``), and on a GPU with ``--kernels`` each kernel's own time (CUDA
activity timing over direct steps) and its fraction of the copy bandwidth:

    python tools/bench_lattice.py --device cuda:0 --sizes 65,129 --path tile --kernels --out OUT.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PAPER_POINT_MASS = 100.0 / 216.0


def lattice_scene(n: int, precision: str = "float32", sphere: bool = True):
    from warp_rheo.scene import scene_from_dict

    h = 0.6
    top = h * (n - 1) - 1.5
    tables = {
        "simulation": {"precision": precision},
        "object": {"points_per_side": [n, n, n], "spacing": h, "center": [0.0, top - 0.5 * h * (n - 1), 0.0],
                   "mass": PAPER_POINT_MASS * n**3},
        "sphere": {"enabled": sphere, "position": [-0.2 * h * (n - 1), top + 1.0, 0.05]},
        "texture": {"enabled": True, "height_map": str(ROOT / "textures/paper_slope_height.png"),
                    "normal_map": str(ROOT / "textures/paper_slope_normal.png")},
    }
    return scene_from_dict(tables, ROOT / "scenes" / f"bench_{n}.toml")


def least_bytes(counts: dict, path: str, scalar_bytes: int = 4) -> dict:
    """The least bytes a step moves: state read and written once, plus the constants the path must read.

    The general (scatter / fused) paths read per-element indices and rest constants; the lattice path finds
    its elements by index arithmetic and reads one row of class constants, so only the inverse masses remain.
    """
    n, e, f, t = counts["points"], counts["edges"], counts["triangles"], counts["tets"]
    vec = 3 * scalar_bytes
    state = 2 * (2 * vec * n) + 2 * scalar_bytes * e  # x, v, a: read and written once
    if path in ("lattice", "tile"):
        constants = scalar_bytes * n
    else:
        constants = (8 + scalar_bytes) * e + (12 + scalar_bytes) * f + (16 + scalar_bytes) * t + scalar_bytes * n
    return {"state": state, "constants": constants, "total": state + constants}


def copy_bandwidth(wp, device, nbytes: int) -> float:
    """Device-to-device copy bandwidth [B/s], counting bytes read and written."""
    a = wp.zeros(nbytes // 4, dtype=wp.float32, device=device)
    b = wp.zeros_like(a)
    for _ in range(3):
        wp.copy(b, a)
    wp.synchronize_device(device)
    reps = 20
    t0 = time.perf_counter()
    for _ in range(reps):
        wp.copy(b, a)
    wp.synchronize_device(device)
    return 2 * nbytes * reps / (time.perf_counter() - t0)


def time_steps(step, sync, min_seconds: float) -> tuple[float, int]:
    step()
    sync()
    k = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(k):
            step()
        sync()
        dt = time.perf_counter() - t0
        if dt >= min_seconds or k >= 1 << 20:
            return dt / k, k
        k = max(2 * k, int(k * min_seconds / max(dt, 1e-6) * 1.2))


def kernel_seconds(wp, sim, device, steps: int = 20) -> list[dict]:
    """Each launch's own time per step on a GPU: CUDA activity timing over ``steps`` direct steps (one record per
    launch, in launch order)."""
    launches = sim.launches()
    for ln in launches:
        ln(device)
    wp.synchronize_device(device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    for _ in range(steps):
        for ln in launches:
            ln(device)
    wp.synchronize_device(device)
    seconds = [0.0] * len(launches)
    for i, r in enumerate(wp.timing_end()):
        seconds[i % len(launches)] += 1e-3 * r.elapsed / steps
    return [{"kernel": ln.name, "seconds": t} for ln, t in zip(launches, seconds)]


def moved_bytes(sim, scalar_bytes: int = 4) -> dict | None:
    """The bytes each kernel of the lattice or tile path moves (``tile_path.tile_bytes``), None on other paths."""
    if sim.path not in ("lattice", "tile"):
        return None
    from warp_rheo.tile_path import TilePath, tile_bytes

    f = sim.model.features
    tile = sim.step_path.layout() if sim.path == "tile" else TilePath.GPU_TILE
    b = tile_bytes(sim.model.counts, sim.model.lattice.dims, tile, scalar_bytes, bool(f.area or f.spheres),
                   sim.lattice_segment)
    return {"tile": list(tile), **b}


def bench_warp_rheo(wp, n, device, min_seconds, path="auto", segment=None, sphere=True, tile=None):
    from warp_rheo.sim import Simulator

    t0 = time.perf_counter()
    scene = lattice_scene(n, sphere=sphere)
    sim = Simulator(scene, device=device, path=path, lattice_segment=segment)
    if tile is not None and sim.path == "tile":
        sim.step_path.tile = tile
    wp.synchronize_device(device)
    build_s = time.perf_counter() - t0
    sim.step(1)  # compile and capture
    t1 = time.perf_counter()
    fn = sim._step_fn(None, 1)
    per_step, reps = time_steps(fn, lambda: wp.synchronize_device(device), min_seconds)
    finite = bool(np.isfinite(sim.points()).all()) and not sim.failures()
    arrays = sim.device_arrays()
    mem = sum(a.capacity for a in {id(a): a for a in arrays}.values())
    return {"n": n, "build_seconds": build_s, "seconds_per_step": per_step, "steps_timed": reps,
            "timing_wall_seconds": time.perf_counter() - t1, "finite": finite, "device_bytes": mem,
            "device_bytes_per_point": mem / sim.model.counts["points"], "kernels": sim.explain(),
            "path": sim.path, "lattice_segment": sim.lattice_segment if sim.path == "lattice" else None,
            "lattice_max_registers": sim.LATTICE_MAX_REGISTERS if sim.path == "lattice" else None,
            "lattice_fast_math": sim.LATTICE_FAST_MATH if sim.path == "lattice" else None,
            "tile": list(sim.step_path.layout()) if sim.path == "tile" else None,
            "moved_bytes_per_step": moved_bytes(sim), "_sim": sim, **sim.model.counts}


def newton_model_from_arrays(newton, wp, lat, device, mass, k_mu=1000.0, k_lambda=1000.0):
    """Newton's ``Model`` of a warp_rheo lattice built from NumPy arrays: Newton's ``ModelBuilder`` adds one
    element at a time in Python (minutes at 65^3, hours at 129^3), so a one-tet model is finalised for the
    structure and its particle, spring and tet arrays are replaced by the lattice's. Every warp_rheo tet (wound
    to a positive volume, as ``add_tetrahedron`` needs), one spring per lattice edge and the surface triangles as
    membrane triangles (Newton's default triangle material; ``add_soft_grid`` adds them too, with bending edges,
    which warp_rheo has no counterpart of and this model leaves out); rest matrices as ``add_tetrahedron`` and
    ``add_triangle`` compute them."""
    b = newton.ModelBuilder()
    for p in lat.points[lat.tets[0]]:
        b.add_particle(wp.vec3(*p), wp.vec3(0.0, 0.0, 0.0), mass)
    b.add_tetrahedron(0, 1, 2, 3, k_mu=k_mu, k_lambda=k_lambda, k_damp=0.0)
    b.add_triangle(0, 1, 2)
    b.add_spring(0, 1, 1000.0, 0.8, 0.0)
    tri_material = b.tri_materials[0]
    model = b.finalize(device=device)
    like = {k: (getattr(model, k).dtype, getattr(model, k).ndim)
            for k in ("tet_indices", "tet_materials", "spring_indices", "tet_poses", "tri_indices", "tri_poses",
                      "tri_materials", "tri_areas", "tri_activations")}
    x = lat.points.astype(np.float64)
    tets = lat.tets.astype(np.int32).copy()
    dm = np.stack([x[tets[:, k]] - x[tets[:, 0]] for k in (1, 2, 3)], axis=-1)
    flip = np.linalg.det(dm) < 0
    tets[flip, 1], tets[flip, 2] = tets[flip, 2].copy(), tets[flip, 1].copy()
    dm = np.stack([x[tets[:, k]] - x[tets[:, 0]] for k in (1, 2, 3)], axis=-1)
    n, e, t = len(x), len(lat.edges), len(tets)

    def arr(a, dtype):
        return wp.array(np.ascontiguousarray(a), dtype=dtype, device=device)

    model.particle_q = arr(x.astype(np.float32), wp.vec3)
    model.particle_qd = arr(np.zeros((n, 3), np.float32), wp.vec3)
    model.particle_mass = arr(np.full(n, mass, np.float32), wp.float32)
    model.particle_inv_mass = arr(np.full(n, 1.0 / mass, np.float32), wp.float32)
    model.particle_radius = arr(np.full(n, 0.1, np.float32), wp.float32)
    model.particle_flags = arr(np.full(n, model.particle_flags.numpy()[0], np.int32), wp.int32)
    model.particle_world = arr(np.zeros(n, np.int32), wp.int32)
    model.particle_world_start = arr(np.array([0, n], np.int32), wp.int32)
    rest = np.linalg.norm(x[lat.edges[:, 1]] - x[lat.edges[:, 0]], axis=1)
    model.spring_indices = arr(lat.edges.astype(np.int32).ravel(), wp.int32)
    model.spring_rest_length = arr(rest.astype(np.float32), wp.float32)
    model.spring_stiffness = arr(np.full(e, 1000.0, np.float32), wp.float32)
    model.spring_damping = arr(np.full(e, 0.8, np.float32), wp.float32)
    model.spring_control = arr(np.zeros(e, np.float32), wp.float32)
    model.tet_indices = arr(tets, wp.int32)
    model.tet_poses = arr(np.linalg.inv(dm).astype(np.float32), wp.mat33)
    model.tet_activations = arr(np.zeros(t, np.float32), wp.float32)
    model.tet_materials = arr(np.tile(np.array([[k_mu, k_lambda, 0.0]], np.float32), (t, 1)), wp.float32)
    # the surface triangles (warp_rheo's area terms) as Newton's membrane triangles: the 2-D rest frame of
    # ``ModelBuilder.add_triangle``
    tri = lat.tris.astype(np.int32)
    qp, rp = x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]]
    nrm = np.cross(qp, rp)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    e1 = qp / np.linalg.norm(qp, axis=1, keepdims=True)
    e2 = np.cross(nrm, e1)
    d = np.stack([np.stack([np.sum(e1 * qp, 1), np.sum(e1 * rp, 1)], -1),
                  np.stack([np.sum(e2 * qp, 1), np.sum(e2 * rp, 1)], -1)], 1)
    f = len(tri)
    model.tri_indices = arr(tri, wp.int32)
    model.tri_poses = arr(np.linalg.inv(d).astype(np.float32), wp.mat22)
    model.tri_activations = arr(np.zeros(f, np.float32), wp.float32)
    model.tri_materials = arr(np.tile(np.array([tri_material], np.float32), (f, 1)), wp.float32)
    model.tri_areas = arr((0.5 * np.linalg.det(d)).astype(np.float32), wp.float32)
    model.tri_color = arr(np.ones((f, 3), np.float32), wp.vec3)
    model.tri_opacity = arr(np.ones(f, np.float32), wp.float32)
    model.particle_count, model.spring_count, model.tet_count, model.tri_count = n, e, t, f
    for k, (dtype, ndim) in like.items():  # the layout this Newton version's kernels expect
        a = getattr(model, k)
        if (a.dtype, a.ndim) != (dtype, ndim):
            raise RuntimeError(f"Newton's {k} is {dtype} of {ndim} dims here, not {a.dtype} of {a.ndim}")
    return model


def bench_newton(wp, n, device, min_seconds, build="arrays"):
    """Newton's SolverSemiImplicit on the same lattice: its tets plus one spring per lattice edge. ``build``:
    ``arrays`` (the lattice's own tets, any n) or ``grid`` (Newton's ``add_soft_grid``, its Python builder)."""
    import newton

    from warp_rheo.builder import build_lattice

    t0 = time.perf_counter()
    h = 0.6
    lat = build_lattice((n, n, n), h)
    if build == "arrays":
        model = newton_model_from_arrays(newton, wp, lat, device, PAPER_POINT_MASS)
    else:
        b = newton.ModelBuilder()
        density = PAPER_POINT_MASS / h**3
        b.add_soft_grid(pos=wp.vec3(0.0, 0.5, 0.0), rot=wp.quat_identity(), vel=wp.vec3(0.0, 0.0, 0.0),
                        dim_x=n - 1, dim_y=n - 1, dim_z=n - 1, cell_x=h, cell_y=h, cell_z=h, density=density,
                        k_mu=1000.0, k_lambda=1000.0, k_damp=0.0)
        b.spring_indices.extend(lat.edges.ravel().tolist())
        rest = np.linalg.norm(lat.points[lat.edges[:, 1]] - lat.points[lat.edges[:, 0]], axis=1)
        b.spring_rest_length.extend(rest.tolist())
        b.spring_stiffness.extend([1000.0] * len(rest))
        b.spring_damping.extend([0.8] * len(rest))
        b.spring_control.extend([0.0] * len(rest))
        model = b.finalize(device=device)
    model.particle_grid = None
    solver = newton.solvers.SolverSemiImplicit(model, enable_tri_contact=False)
    s0, s1 = model.state(), model.state()
    control = model.control()
    build_s = time.perf_counter() - t0
    dt = 1e-3

    def two_steps():
        s0.clear_forces()
        solver.step(s0, s1, control, None, dt)
        s1.clear_forces()
        solver.step(s1, s0, control, None, dt)

    two_steps()  # loads the modules it uses: the capture need not load every imported Newton module
    graph = None
    try:
        with wp.ScopedCapture(device=device, force_module_load=False) as cap:
            two_steps()
        graph = cap.graph
    except Exception:  # pragma: no cover
        graph = None
    fn = (lambda: wp.capture_launch(graph)) if graph is not None else two_steps
    per_two, reps = time_steps(fn, lambda: wp.synchronize_device(device), min_seconds)
    return {"n": n, "build_seconds": build_s, "seconds_per_step": per_two / 2, "steps_timed": 2 * reps,
            "particles": model.particle_count, "springs": model.spring_count, "tets": model.tet_count,
            "graph": graph is not None, "build": build}


def newton_in_subprocess(n, device, min_seconds, timeout, build="arrays"):
    """Newton in a child process with a time limit (its first use compiles every Newton module)."""
    import subprocess

    cmd = [sys.executable, __file__, "--newton-only", str(n), "--device", device, "--min-seconds", str(min_seconds),
           "--newton-build", build]
    t0 = time.perf_counter()
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"status": f"timeout>{timeout}s"}
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if out.returncode != 0 or not lines:
        tail = (out.stderr or out.stdout).strip().splitlines()[-1:] or [""]
        return {"status": "no newton" if "No module named 'newton'" in tail[0] else "failed", "error": tail[0]}
    r = json.loads(lines[-1])
    r["status"] = "ok"
    r["wall_seconds_with_compile"] = time.perf_counter() - t0
    return r


def plot(series, path, title):
    """Log-log time per step against points: ``series`` is [(label, results)], one line each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2), dpi=120)
    for label, results in series:
        ax.loglog([r["points"] for r in results], [1e3 * r["seconds_per_step"] for r in results], "o-", label=label)
    results = series[-1][1]
    pts = [r["points"] for r in results]
    ms = [1e3 * r["seconds_per_step"] for r in results]
    newton_rows = [r for _, res in series for r in res if r.get("newton", {}).get("seconds_per_step")]
    if newton_rows:
        ax.loglog([r["points"] for r in newton_rows], [1e3 * r["newton"]["seconds_per_step"] for r in newton_rows],
                  "s--", label="Newton SolverSemiImplicit")
    ref = np.array(pts, dtype=float)
    ax.loglog(ref, ms[-1] * ref / ref[-1], ":", color="grey", label="linear in points")
    ax.set_xlabel("points")
    ax.set_ylabel("ms per step")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--sizes", default="6,17,33,41")
    p.add_argument("--out", default="tools/results/bench_lattice_cpu.json")
    p.add_argument("--min-seconds", type=float, default=0.5, help="time each size at least this long")
    p.add_argument("--newton", action="store_true", help="also time Newton's SolverSemiImplicit (if installed)")
    p.add_argument("--newton-max", type=int, default=129, help="largest n for Newton")
    p.add_argument("--newton-build", default="arrays", choices=("arrays", "grid"),
                   help="Newton's model from the lattice's arrays (any n), or its add_soft_grid builder (Python "
                        "loops: minutes at 65^3)")
    p.add_argument("--newton-timeout", type=float, default=300.0, help="seconds per Newton size, compile included")
    p.add_argument("--newton-only", type=int, metavar="N", help=argparse.SUPPRESS)
    p.add_argument("--path", default="auto", choices=("auto", "fused", "scatter", "lattice", "tile"))
    p.add_argument("--tile", default=None, help="tile path: tile_x,tile_y,segment (default the path's GPU_TILE)")
    p.add_argument("--kernels", action="store_true",
                   help="GPU: each kernel's own time (CUDA activity timing) and fraction of the copy bandwidth")
    p.add_argument("--no-sphere", action="store_true",
                   help="no sphere (and so no contact kernels): the element set Newton's model has")
    p.add_argument("--segment", type=int, default=None,
                   help="lattice path: cells a thread walks along z (default: the Simulator's)")
    p.add_argument("--max-registers", type=int, default=None,
                   help="lattice and tile paths: CUDA register cap of the cell kernel (default: the Simulator's)")
    p.add_argument("--fast-math", action="store_true",
                   help="lattice path: compile the cell kernel with CUDA's approximate division and sqrt")
    p.add_argument("--plot-only", metavar="JSON[,JSON...]",
                   help="redraw the plot of results files (one line each), then exit")
    p.add_argument("--plot-out", help="with --plot-only: the PNG (default: the first JSON's name)")
    args = p.parse_args(argv)
    if args.plot_only:
        files = [Path(f) for f in args.plot_only.split(",")]
        series, cards = [], []
        for f in files:
            doc = json.loads(f.read_text())
            card = doc["machine"]["device_name"]
            cards.append(card)
            series.append((f"{doc['results'][0].get('path', '?')} path, {card}", doc["results"]))
        title = f"Lattice scaling on {', '.join(dict.fromkeys(cards))}"
        plot(series, Path(args.plot_out) if args.plot_out else files[0].with_suffix(".png"), title)
        return

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    if args.newton_only:
        print(json.dumps(bench_newton(wp, args.newton_only, wp.get_device(args.device), args.min_seconds,
                                      args.newton_build)))
        return
    from warp_rheo.io import machine_info
    from warp_rheo.sim import Simulator

    if args.max_registers:
        Simulator.LATTICE_MAX_REGISTERS = args.max_registers
    Simulator.LATTICE_FAST_MATH = args.fast_math
    device = wp.get_device(args.device)
    copy_bytes = (1 << 30) if device.is_cuda else (1 << 28)
    bw = copy_bandwidth(wp, device, copy_bytes)
    results = []
    print(f"device {device} ({device.name}); copy bandwidth {bw / 1e9:.1f} GB/s")
    print(f"{'n':>5} {'points':>9} {'edges':>10} {'tets':>10} {'ms/step':>9} {'steps/s':>10} {'MB/step':>8} "
          f"{'GB/s':>7} {'%copy':>6} {'build s':>7} {'newton x':>8}")
    for n in [int(s) for s in args.sizes.split(",")]:
        tile = tuple(int(v) for v in args.tile.split(",")) if args.tile else None
        r = bench_warp_rheo(wp, n, device, args.min_seconds, args.path, args.segment, sphere=not args.no_sphere,
                            tile=tile)
        sim = r.pop("_sim")
        r["sphere"] = not args.no_sphere
        if args.kernels and device.is_cuda:
            r["kernel_seconds"] = kernel_seconds(wp, sim, device)
            moved = r["moved_bytes_per_step"]
            own = (moved or {}).get(sim.path, {})
            for k in r["kernel_seconds"]:
                b = None if "[spheres]" in k["kernel"] else own.get(k["kernel"].split("[")[0])
                if b is not None and k["seconds"] > 0:
                    k["moved_bytes"] = b
                    k["fraction_of_copy_bandwidth"] = b / k["seconds"] / bw
                frac = f"{100 * k['fraction_of_copy_bandwidth']:5.1f}% copy" if "moved_bytes" in k else ""
                print(f"      {1e3 * k['seconds']:8.4f} ms {frac:>12}  {k['kernel']}")
        del sim
        b = least_bytes(r, r["path"])
        r["least_bytes_per_step"] = b
        r["achieved_bandwidth"] = b["total"] / r["seconds_per_step"]
        r["fraction_of_copy_bandwidth"] = r["achieved_bandwidth"] / bw
        r["steps_per_second"] = 1.0 / r["seconds_per_step"]
        ratio = ""
        if args.newton and n <= args.newton_max:
            r["newton"] = newton_in_subprocess(n, args.device, args.min_seconds, args.newton_timeout,
                                              args.newton_build)
            if "seconds_per_step" in r["newton"]:
                r["newton_over_warp_rheo"] = r["newton"]["seconds_per_step"] / r["seconds_per_step"]
                ratio = f"{r['newton_over_warp_rheo']:.2f}"
            else:
                ratio = r["newton"]["status"]
        results.append(r)
        print(f"{n:>5} {r['points']:>9} {r['edges']:>10} {r['tets']:>10} {1e3 * r['seconds_per_step']:>9.3f} "
              f"{r['steps_per_second']:>10.0f} {b['total'] / 1e6:>8.1f} {r['achieved_bandwidth'] / 1e9:>7.1f} "
              f"{100 * r['fraction_of_copy_bandwidth']:>5.0f}% {r['build_seconds']:>7.2f} {ratio:>8}", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "benchmark": "bench_lattice", "machine": machine_info(device), "copy_bandwidth": bw,
        "setup": "cube of n^3 points, spacing 0.6 m, per-point mass 100/216 kg (paper constants stable at "
                 "dt = 1e-3 s for every n), textured sphere dropped on the top face, float32, graph-captured step",
        "results": results,
    }
    out.write_text(json.dumps(doc, indent=2) + "\n")
    try:
        plot([(f"{results[0]['path']} path", results)], out.with_suffix(".png"),
             f"Lattice scaling on {device.name} ({device})")
        print(f"wrote {out} and {out.with_suffix('.png')}")
    except ImportError:  # no matplotlib here: plot later with tools/bench_lattice.py --plot-only FILE.json
        print(f"wrote {out} (no matplotlib: no plot)")


if __name__ == "__main__":
    main()
