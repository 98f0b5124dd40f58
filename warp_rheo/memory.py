"""The memory a scene's lattice needs, estimated from its counts before anything is allocated.

:func:`estimate_bytes` counts the arrays of the Model, the State and the Simulator from the lattice counts
(points ``N = nx ny nz``, edges, surface triangles, tets; per world where they differ between worlds) in the
scene's precision, and the host's NumPy arrays of the build (the lattice and its largest transient; the lean box
holds no edges or tets on the host, ``builder.BoxLattice``).
:func:`check_memory` compares them with what is available (``MemAvailable`` of ``/proc/meminfo``, else
``os.sysconf``; a CUDA device's free memory) and raises :class:`MemoryLimitError` with both figures, so a
lattice that cannot fit is refused in one line instead of ending in a NumPy or CUDA allocation traceback.

The figures follow ``model.build_model`` and ``sim.Simulator`` as they allocate today, path-aware: the lattice
path's force slots only where the step path is the lattice's (in the Simulator's column segment), and the lean
box lattice (:func:`lean_planned`, docs/performance.md "Memory") without the per-element arrays its step does not
read. The tests ``tests/test_safety_runs.py`` and ``tests/test_memory_lean.py`` hold them to within 30 % of the
arrays a small lattice really allocates, and the host figure to within 0.6x - 1.6x of its ``tracemalloc`` peak.
"""

from __future__ import annotations

import math
import os

from .errors import UserError
from .scene import Scene

__all__ = ["MemoryLimitError", "lattice_counts", "estimate_bytes", "available_bytes", "check_memory",
           "format_bytes", "HEADROOM", "LEAN_MIN_POINTS", "lean_applies", "planned_path", "lean_planned"]

HEADROOM = 0.9  # of the available memory a run may plan to use (the OS, Python and Warp need the rest)
# points of a world from which a box lattice on the lattice path is lean by default (Simulator(lean=None)): below,
# its per-element arrays take less than 200 MB and every reader finds them as it always did
LEAN_MIN_POINTS = 1_000_000
# elements of one kind a lattice may have: the kernels index edges, tets and points with 32-bit integers (the
# lattice step computes edge ids by index arithmetic), so a 711^3 box (2.15 G edges) cannot run on any path
MAX_ELEMENTS = 2**31 - 1


class MemoryLimitError(UserError):
    """A lattice that needs more memory than the machine has; the message gives both figures."""


def lattice_counts(dims) -> dict[str, int]:
    """Element counts of the box lattice of ``dims`` points per side (``builder.build_lattice``), closed form."""
    nx, ny, nz = (int(d) for d in dims)
    cx, cy, cz = nx - 1, ny - 1, nz - 1
    cells = cx * cy * cz
    axis_edges = cx * ny * nz + nx * cy * nz + nx * ny * cz
    diagonals = nx * cy * cz + cx * ny * cz + cx * cy * nz  # one per face square, normal to each axis
    faces = cy * cz + cx * cz + cx * cy
    tris = 4 * faces
    inner = max(nx - 2, 0) * max(ny - 2, 0) * max(nz - 2, 0)
    return {"points": nx * ny * nz, "edges": axis_edges + diagonals, "tets": 5 * cells, "triangles": tris,
            "cells": cells, "surface_points": nx * ny * nz - inner, "surface_edges": 3 * tris // 2}


def lean_applies(scene: Scene) -> str | None:
    """Why the lean box lattice does not apply to ``scene`` (None: it does): one box object, no mesh, no fracture
    (a mesh object's masked kernel and fracture read the per-element arrays)."""
    if len(scene.objects) > 1:
        return "the scene has several objects ([[objects]])"
    if scene.object.mesh is not None:
        return "the object is a mesh (object.mesh)"
    from .fracture import fracture_enabled

    if fracture_enabled(scene):
        return "the scene has fracture or a blade (docs/cutting.md)"
    if min(int(d) for d in scene.object.points_per_side) < 2:
        return "the lattice has fewer than 2 points along an axis"
    return None


def planned_path(scene: Scene, worlds: int = 1, device=None, path: str | None = "auto",
                 integrator: str | None = None) -> str | None:
    """The step path ``Simulator(scene, path=path)`` takes where it is known before the build (a box lattice):
    ``path`` itself, or the rule of ``paths.auto_path``; None where only the built Simulator can tell (the CPU's
    measured choice below ``autotune.MAX_POINTS``, a mesh object)."""
    if path not in (None, "auto"):
        return path
    integrator = integrator or scene.simulation.integrator
    if scene.simulation.edge_state_update == "end_of_step":
        return "scatter"
    if integrator != "euler":
        return "fused"
    from . import autotune
    from .paths import AUTO_LATTICE_MIN_POINTS, AUTO_PERSISTENT_MAX_POINTS

    N = lattice_counts(scene.object.points_per_side)["points"]
    points = max(int(worlds), 1) * N
    cuda = device is not None and str(device).startswith("cuda")
    if cuda and points < AUTO_LATTICE_MIN_POINTS:
        return "fused"
    if lean_applies(scene) is not None or (cuda and N <= AUTO_PERSISTENT_MAX_POINTS):
        return None
    if cuda or points > autotune.MAX_POINTS:
        return "lattice"
    return None


def lean_planned(scene: Scene, worlds: int = 1, device=None, path: str | None = "auto",
                 integrator: str | None = None, lean: bool | None = None) -> bool:
    """Whether ``Simulator(scene, path=path, lean=lean)`` builds the lean box lattice from the start: the lattice
    path (:func:`planned_path`) on a box (:func:`lean_applies`), and ``lean`` True, or None with at least
    :data:`LEAN_MIN_POINTS` points a world. (A Simulator whose path only its build decides may still drop the
    arrays after it: ``Model.release_elements``.)"""
    if lean is False or lean_applies(scene) is not None:
        return False
    if planned_path(scene, worlds, device, path, integrator) != "lattice":
        return False
    return lean is True or lattice_counts(scene.object.points_per_side)["points"] >= LEAN_MIN_POINTS


# the Simulator's default lattice segment on a GPU (Simulator.GPU_SEGMENT, GPU_SEGMENT_MIN_POINTS; sim imports
# this module's importers, so the figures are repeated here and a test holds them equal)
GPU_SEGMENT = 8
GPU_SEGMENT_MIN_POINTS = 1_000_000
# elements a launch of the lean build's rest kernels takes (model._rest_chunks: its index and output buffers)
REST_CHUNK = 1 << 20


def lattice_segment_of(dims, device=None, segment: int | None = None) -> int:
    """The cells along z a lattice-path thread walks: ``Simulator``'s default (the whole column on the CPU; on a
    GPU ``GPU_SEGMENT`` from ``GPU_SEGMENT_MIN_POINTS`` points, else 1), or ``segment`` (at most nz)."""
    nx, ny, nz = (int(d) for d in dims)
    if segment is None:
        cpu = device is None or str(device).startswith("cpu")
        big = nx * ny * nz >= GPU_SEGMENT_MIN_POINTS
        segment = nz if cpu else (GPU_SEGMENT if big else 1)
    return max(1, min(int(segment), nz))


def _texture_bytes(scene: Scene, real: int) -> int:
    tex = scene.texture
    if not (tex.enabled and (scene.sphere.enabled or scene.pointer.enabled)):
        return 0
    total = 0
    for path, channels in ((tex.height_map if tex.use_height else None, 1),
                           (tex.normal_map if tex.use_normal else None, 3)):
        if not path:
            continue
        try:
            from PIL import Image

            with Image.open(path) as im:  # reads the header only
                w, h = im.size
        except Exception:  # a missing or bad image is reported by the texture loader, not here
            continue
        total += w * h * channels * (real + 8 + 1)  # device array, float64 and uint8 host copies
    return total


def estimate_bytes(scene: Scene, worlds: int = 1, steps: int | None = None, worlds_differ: bool = False,
                   device=None, path: str | None = None, lean: bool | None = None,
                   lattice_segment: int | None = None) -> dict:
    """Bytes the simulation of ``scene`` needs, by part.

    Args:
        scene: the scene (its lattice size and precision are what count).
        worlds: W, batched worlds of this scene's structure.
        steps: steps one ``Simulator.run`` call records (the sphere history), default ``simulation.steps``.
        worlds_differ: the worlds differ in geometry (spacing, centre, mass, a0), so the rest-state arrays are
            [W, ...] instead of one broadcast row.
        device: the Warp device (a CPU's lattice path keeps one force slot per column, a GPU's one per cell).
        path: the Simulator's ``path`` (None: "auto"); the lattice path's force slots are counted where it is the
            lattice's or only the build can tell (:func:`planned_path` None: counted, as the larger).
        lean: the Simulator's ``lean`` (None: its default); the lean box lattice is counted where
            :func:`lean_planned` says the build makes it.
        lattice_segment: the Simulator's ``lattice_segment`` (None: its default, :func:`lattice_segment_of`).

    Returns:
        ``{"device": bytes of the Warp arrays, "host": peak bytes of the host's NumPy arrays, "counts": the
        lattice counts, "real_bytes": 4 or 8, "worlds": W, "path": the planned path or None, "lean": bool,
        "parts": device bytes by part}``. On the CPU device the Warp arrays are host memory too.
    """
    c = lattice_counts(scene.object.points_per_side)
    real = 8 if scene.simulation.precision == "float64" else 4
    W = max(int(worlds), 1)
    G = W if worlds_differ else 1
    N, E, T, F, C = c["points"], c["edges"], c["tets"], c["triangles"], c["cells"]
    SV, SE = c["surface_points"], c["surface_edges"]
    S = int(scene.sphere.enabled) + int(scene.pointer.enabled)
    steps = scene.simulation.steps if steps is None else int(steps)
    vec = 3 * real
    planned = planned_path(scene, W, device, path)
    lean = lean_planned(scene, W, device, path, lean=lean)
    # ---- device (Warp arrays): Model, State, the Simulator's cell slots and the run's sphere history
    if lean:  # only the surface triangles' topology and rest data, the inverse masses (docs/performance.md)
        topology = 4 * 3 * F
        rest = real * G * (2 * F + N)
    else:
        topology = 4 * (2 * E + 3 * F + 4 * T)  # int32 edge, triangle, tet indices
        rest = real * G * (E + 2 * F + 2 * T + N)  # rest lengths, areas and grads, volumes and grads, inverse masses
    surface = 4 * (2 * SE + 2 * SE + SV + SV + 1 + 3 * F + F + 1 + 7 * F + F)  # sedge(_tris), svert CSR, tri_nbr, flags
    uv = F * 3 * 2 * real
    state = W * (3 * N * vec + E * real) + 6 * W * S * vec
    build_temp = G * N * (vec + real)  # rest-state kernel input points and lumped volumes
    if lean:  # and the chunk buffers of the lean build's rest kernels: tet indices, two outputs
        build_temp += min(REST_CHUNK, T) * (16 + 2 * real * G)
    nx, ny, nz = (int(d) for d in scene.object.points_per_side)
    row = 2 * ((nx + 1) // 2) * ny
    cells = 0
    if planned in (None, "lattice", "persistent"):  # lattice-path force slots: [W, 4, row nz], [W, 4, row segments]
        segments = -(-nz // lattice_segment_of((nx, ny, nz), device, lattice_segment))
        cells = 4 * W * row * (nz + segments) * vec
    history = 2 * (steps + 1) * W * S * vec
    images = _texture_bytes(scene, real)
    parts = {"topology": topology, "rest": rest, "surface": surface + uv, "state": state, "build_temp": build_temp,
             "cells": cells, "history": history, "images": images}
    # the peak: the build's transients are freed before the State, the force slots and the history are allocated
    device = topology + rest + surface + uv + images + max(build_temp, state + cells + history)
    # ---- host (NumPy, docs/performance.md "Memory"): what the build holds (float64 points, the surface
    # triangles, their uv and adjacency; int32 edges and tets but for the lean box, builder.BoxLattice) plus its
    # largest transient: the surface adjacency's sort keys, the rest-state input points, the masses, the initial
    # state (the lean build's in slabs of builder.POINT_CHUNK points and chunks of REST_CHUNK elements), the
    # lattice path's rest check of a full build
    from .builder import POINT_CHUNK

    held = 28 * N + 145 * F + (0 if lean else 8 * E + 16 * T)
    slab = 48 * min(POINT_CHUNK, N)  # world_points' float64 slab and its cast
    volume = scene.objects[0].mass_distribution == "volume"
    transients = [890 * F, G * N * (8 + real) * (2 if volume else 1)]
    if lean:
        chunk = max(60 * min(REST_CHUNK, E), 90 * min(REST_CHUNK, T))  # a chunk's indices, values and check
        transients += [G * N * vec + slab + chunk, N * vec + slab]
    else:
        transients += [G * N * vec + 48 * N, W * N * (24 + vec) + 48 * N + W * E * (8 + real)]
        if planned in (None, "lattice"):  # Model.lattice_rest_table's check of every element's rest constant
            cuda = device is not None and str(device).startswith("cuda")
            transients.append(40 * C + 48 * T + (real * G * (E + 2 * T) if cuda else 0))
    records = 2 * (steps + 1) * W * S * 3 * (8 + real)  # RunResult copies of the history
    host = held + max(transients) + records
    return {"device": int(device), "host": int(host), "counts": c, "real_bytes": real, "worlds": W,
            "path": planned, "lean": bool(lean), "parts": {k: int(v) for k, v in parts.items()}}


def available_bytes(device=None) -> dict:
    """``{"host": available host RAM, "device": free memory of a CUDA device or None}`` in bytes (None where
    unknown)."""
    host = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    host = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if host is None:
        try:
            host = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            host = None
    dev = None
    if device is not None:
        from ._warp import wp

        d = wp.get_device(device)
        if d.is_cuda:
            dev = int(getattr(d, "free_memory", 0) or getattr(d, "total_memory", 0)) or None
    return {"host": host, "device": dev}


def format_bytes(n: float) -> str:
    if n < 1024:
        return f"{int(n)} B"
    units = ("KB", "MB", "GB", "TB", "PB", "EB")
    e = min(int(math.log(n, 1000)), len(units))
    return f"{n / 1000**e:.3g} {units[e - 1]}" if e else f"{n:.0f} B"


def check_memory(scene: Scene, worlds: int = 1, device=None, steps: int | None = None,
                 worlds_differ: bool = False, available: dict | None = None, path: str | None = None,
                 lean: bool | None = None) -> dict:
    """Raise :class:`MemoryLimitError` if ``scene`` (``worlds`` worlds) cannot fit; return the estimate.

    On the CPU device host and device arrays share the host's RAM; on a CUDA device the Warp arrays must fit
    its free memory and the host's NumPy arrays the host's RAM. A limit that cannot be read is not checked.
    ``available``: the figures to check against (default :func:`available_bytes`; tests pass their own).
    ``path``, ``lean``: the Simulator's (:func:`estimate_bytes`).
    """
    from ._warp import wp

    d = wp.get_device(device)
    est = estimate_bytes(scene, worlds, steps, worlds_differ, d, path=path, lean=lean)
    avail = available_bytes(d) if available is None else available
    n = "x".join(str(int(v)) for v in scene.object.points_per_side)
    what = f"object.points_per_side = {n} ({est['counts']['points']:,} points" + (
        f", {est['worlds']} worlds" if est["worlds"] > 1 else "") + f", {scene.simulation.precision})"
    hint = "; use fewer points per side" + (" or fewer worlds" if est["worlds"] > 1 else "")
    if d.is_cuda:
        need_host, need_dev = est["host"], est["device"]
    else:
        need_host, need_dev = est["host"] + est["device"], 0
    if avail.get("host") is not None and need_host > HEADROOM * avail["host"]:
        raise MemoryLimitError(f"{what} needs about {format_bytes(need_host)} of host memory, more than the "
                               f"{format_bytes(avail['host'])} available{hint}")
    if need_dev and avail.get("device") is not None and need_dev > HEADROOM * avail["device"]:
        raise MemoryLimitError(f"{what} needs about {format_bytes(need_dev)} of memory on {d}, more than its "
                               f"{format_bytes(avail['device'])} free{hint}")
    c = est["counts"]
    kind, count = max(((k, c[k]) for k in ("points", "edges", "tets")), key=lambda kc: kc[1])
    if count > MAX_ELEMENTS:
        raise MemoryLimitError(f"{what} has {count:,} {kind}, more than the {MAX_ELEMENTS:,} a 32-bit index of "
                               f"the kernels reaches{hint}")
    real = est["real_bytes"]
    row = max(c["points"] * 3 * real, c["edges"] * real)  # a world's row of the [W, N] and [W, E] state arrays
    if est["worlds"] > 1 and row >= 2**31:
        raise MemoryLimitError(f"{what}: a world's row of the state arrays is {row:,} bytes, more than Warp's "
                               f"32-bit array strides reach{hint}")
    return est
