"""Voxelisation of a closed mesh into the paper's cube cells (docs/shapes.md).

A grid of cubes of side h is laid over the mesh's bounding box (centred on it); a cell is active when its centre
is inside the mesh by the generalised winding number (a Warp kernel, one thread per cell). The active set is then
made a solid whose surface is a closed 2-manifold: cells are added (never removed) wherever two active cells meet
only along an edge or at a corner, and the largest face-connected component is kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..log import get_logger
from .mesh import MeshError, SourceMesh

__all__ = ["Voxels", "voxelize", "inside_cells", "grid_for", "largest_component", "make_manifold", "block_is_manifold",
           "estimate_cell_bytes", "BAD_BLOCK", "BLOCK_FILL"]

_log = get_logger(__name__)


@dataclass
class Voxels:
    """A cell mask on a grid of cubes.

    Attributes:
        mask: [cz, cy, cx] bool active cells (z slowest, x fastest, like the lattice points).
        spacing: cube side h [m].
        origin: [3] min corner point of the grid [m].
        center: [3] centre of the grid [m] (the bounding-box centre of the mesh).
        source: the mesh it came from (or None).
        filled: cells activated by the manifold repair; removed: active cells dropped outside the largest component.
    """

    mask: np.ndarray
    spacing: float
    origin: np.ndarray
    center: np.ndarray
    source: SourceMesh | None = None
    filled: int = 0
    removed: int = 0

    @property
    def dims(self) -> tuple[int, int, int]:
        """Grid points per axis (nx, ny, nz) = cells + 1."""
        cz, cy, cx = self.mask.shape
        return (cx + 1, cy + 1, cz + 1)

    @property
    def cells(self) -> int:
        return int(self.mask.sum())

    @property
    def volume(self) -> float:
        return self.cells * self.spacing**3


def grid_for(mesh: SourceMesh, spacing: float | None = None, cells: int | None = None):
    """(h, cell counts (cx, cy, cz), origin, center) of the grid over ``mesh``'s bounding box."""
    label = mesh.label
    if (spacing is None) == (cells is None):
        raise MeshError(f"{label}: give either a spacing or a number of cells along the longest axis")
    lo, hi = mesh.bounds
    ext = hi - lo
    center = 0.5 * (lo + hi)
    if cells is not None:
        if not (isinstance(cells, int | np.integer) and cells >= 1):
            raise MeshError(f"{label}: cells = {cells!r} must be a positive integer")
        h = float(ext.max()) / int(cells)
    else:
        h = float(spacing)
        if not (math.isfinite(h) and h > 0):
            raise MeshError(f"{label}: spacing = {spacing!r} must be a positive length")
    n = np.maximum(1, np.round(ext / h)).astype(np.int64)
    if n.min() < 2:
        axis = "xyz"[int(np.argmin(n))]
        raise MeshError(f"{label}: a scale that makes fewer than 2 cells across ({int(n.min())} along {axis}: "
                        f"extent {ext[int(np.argmin(n))]:.4g} m at spacing {h:.4g} m); use a finer resolution or a "
                        "larger scale")
    origin = center - 0.5 * h * n.astype(np.float64)
    return h, tuple(int(v) for v in n), origin, center


# ---------------------------------------------------------------- memory

_CELL_BYTES: dict[str, tuple[float, float]] = {}


def estimate_cell_bytes(device: str = "cpu") -> tuple[float, float]:
    """(host, device) bytes a simulated lattice needs per cell, the slope of ``warp_rheo.memory.estimate_bytes``
    between two box scenes (so fixed costs drop out). On the CPU the Warp arrays are host memory: (host + device,
    0)."""
    key = "cuda" if str(device).startswith("cuda") else "cpu"
    if key not in _CELL_BYTES:
        from ..memory import estimate_bytes
        from ..scene import scene_from_dict

        est = []
        for n in (17, 33):
            s = scene_from_dict({"object": {"points_per_side": [n, n, n]}})
            e = estimate_bytes(s, steps=1, device="cpu" if key == "cpu" else "cuda")
            est.append((e["host"] + e["device"], 0) if key == "cpu" else (e["host"], e["device"]))
        cells = 32**3 - 16**3
        _CELL_BYTES[key] = ((est[1][0] - est[0][0]) / cells, (est[1][1] - est[0][1]) / cells)
    return _CELL_BYTES[key]


_GRID_BYTES = 1 + 1 + 1 + 8 + 8  # per grid cell: mask, padded mask, block code, component labels (int64, twice)


def _check_memory(label: str, n_cells: int, active: int | None, h: float, device: str, available: dict | None):
    """Refuse a grid (active None) or a lattice of ``active`` cells that needs more memory than is available."""
    from ..memory import HEADROOM, available_bytes, format_bytes

    if available is None:
        try:
            avail = available_bytes(device if str(device).startswith("cuda") and active is not None else None)
        except Exception:  # a device that cannot be asked: check the host only
            avail = available_bytes(None)
    else:
        avail = available
    host_cell, dev_cell = estimate_cell_bytes(device) if active is not None else (0.0, 0.0)
    what = (f"a grid of {n_cells:,} cells" if active is None
            else f"a lattice of {active:,} active cells (grid of {n_cells:,})")
    need = _GRID_BYTES * n_cells + host_cell * (active or 0)
    host = avail.get("host")
    if host is not None and need > HEADROOM * host:
        raise MeshError(f"{label}: {what} at spacing {h:.4g} m needs about {format_bytes(need)} of memory, more "
                        f"than the {format_bytes(host)} available; use a coarser resolution")
    dev = avail.get("device")
    need_dev = dev_cell * (active or 0)
    if dev is not None and need_dev > HEADROOM * dev:
        raise MeshError(f"{label}: {what} at spacing {h:.4g} m needs about {format_bytes(need_dev)} of memory on "
                        f"{device}, more than its {format_bytes(dev)} free; use a coarser resolution")


# ---------------------------------------------------------------- the 2x2x2 block rule

_BLOCK = [(dx, dy, dz) for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)]  # bit b = dx + 2 dy + 4 dz


def _connected(bits: list[int]) -> bool:
    if not bits:
        return True
    seen, todo = {bits[0]}, [bits[0]]
    s = set(bits)
    while todo:
        b = todo.pop()
        for k in (1, 2, 4):
            nb = b ^ k
            if nb in s and nb not in seen:
                seen.add(nb)
                todo.append(nb)
    return len(seen) == len(s)


def block_is_manifold(code: int) -> bool:
    """Whether the 8 cells around a lattice vertex (bit dx + 2 dy + 4 dz set = active) give a manifold surface
    there: the active cells face-connected within the block, the inactive ones too, and around each of the 6
    half-edges from the vertex the 4 cells not in the diagonal pattern (two active cells sharing only that edge)."""
    on = [b for b in range(8) if code >> b & 1]
    off = [b for b in range(8) if not code >> b & 1]
    if not (_connected(on) and _connected(off)):
        return False
    for axis in range(3):
        for side in (0, 1):
            ring = [b for b in range(8) if _BLOCK[b][axis] == side]  # the 4 cells around the half-edge
            a = [code >> b & 1 for b in ring]
            # ring in bit order: (p, q) = (0,0), (1,0), (0,1), (1,1) of the two other axes
            if a == [1, 0, 0, 1] or a == [0, 1, 1, 0]:
                return False
    return True


def _tables():
    good = np.array([block_is_manifold(c) for c in range(256)])
    fill = np.zeros(256, dtype=np.uint8)
    for c in range(256):
        if good[c]:
            continue
        free = [b for b in range(8) if not c >> b & 1]
        best = None
        for k in range(1, len(free) + 1):  # fewest added cells, then the lowest code
            cands = sorted(c | sum(1 << b for b in combo) for combo in _combinations(free, k))
            cands = [s for s in cands if good[s]]
            if cands:
                best = cands[0]
                break
        fill[c] = best & ~c
    return ~good, fill


def _combinations(items, k):
    from itertools import combinations

    return combinations(items, k)


BAD_BLOCK, BLOCK_FILL = _tables()  # [256] bool, [256] uint8: the cells the repair adds to a bad block


def _block_codes(p: np.ndarray) -> np.ndarray:
    """Codes of every 2x2x2 block of the padded uint8 mask p (one per lattice vertex)."""
    sz, sy, sx = (s - 1 for s in p.shape)
    code = np.zeros((sz, sy, sx), dtype=np.uint8)
    for b, (dx, dy, dz) in enumerate(_BLOCK):
        code |= p[dz:dz + sz, dy:dy + sy, dx:dx + sx] << np.uint8(b)
    return code


def make_manifold(mask: np.ndarray, max_rounds: int = 1000) -> tuple[np.ndarray, int]:
    """Add cells to ``mask`` until every lattice vertex's block passes :func:`block_is_manifold`.

    Each round adds, at every bad block, the fewest cells that make that block good (a fixed table), never
    outside the grid; a round that adds nothing adds every inactive cell of the bad blocks instead. The mask only
    grows, so this ends. Returns (mask, cells added)."""
    p = np.pad(mask.astype(np.uint8), 1)
    start = int(mask.sum())
    inner = (slice(1, -1),) * 3
    for _ in range(max_rounds):
        code = _block_codes(p)
        bad = BAD_BLOCK[code]
        if not bad.any():
            break
        before = int(p[inner].sum())
        zs, ys, xs = np.nonzero(bad)
        for allc in (False, True):
            add = np.full(len(zs), 255, np.uint8) & ~code[zs, ys, xs] if allc else BLOCK_FILL[code[zs, ys, xs]]
            for b, (dx, dy, dz) in enumerate(_BLOCK):
                sel = (add >> b & 1).astype(bool)
                p[zs[sel] + dz, ys[sel] + dy, xs[sel] + dx] = 1
            p[0, :, :] = p[-1, :, :] = 0
            p[:, 0, :] = p[:, -1, :] = 0
            p[:, :, 0] = p[:, :, -1] = 0
            if int(p[inner].sum()) > before:
                break
        else:  # pragma: no cover - cannot happen: a bad block always has an inactive cell inside the grid
            raise RuntimeError("manifold repair made no progress")
    out = p[inner].astype(bool)
    return out, int(out.sum()) - start


def largest_component(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """The largest 6-connected (face-connected) component of ``mask`` (ties: the one with the lowest cell index).

    Vectorised union-find: hook the larger root onto the smaller across every active face pair, then pointer
    jumping, until no pair has two roots. Returns (mask, cells removed)."""
    flat = mask.ravel()
    idx = np.flatnonzero(flat)
    if len(idx) == 0:
        return mask.copy(), 0
    cz, cy, cx = mask.shape
    rank = np.full(flat.size, -1, dtype=np.int64)
    rank[idx] = np.arange(len(idx))
    pa, pb = [], []
    for axis, stride in ((2, 1), (1, cx), (0, cx * cy)):
        sl_a = [slice(None)] * 3
        sl_b = [slice(None)] * 3
        sl_a[axis] = slice(0, -1)
        sl_b[axis] = slice(1, None)
        both = mask[tuple(sl_a)] & mask[tuple(sl_b)]
        # flat index of the low cell of each pair
        grid = np.arange(flat.size, dtype=np.int64).reshape(mask.shape)[tuple(sl_a)]
        lo = grid[both]
        pa.append(rank[lo])
        pb.append(rank[lo + stride])
    a, b = np.concatenate(pa), np.concatenate(pb)
    parent = np.arange(len(idx), dtype=np.int64)
    while True:
        ra, rb = parent[a], parent[b]
        diff = ra != rb
        if not diff.any():
            break
        a, b, ra, rb = a[diff], b[diff], ra[diff], rb[diff]
        np.minimum.at(parent, np.maximum(ra, rb), np.minimum(ra, rb))
        while True:
            pp = parent[parent]
            if np.array_equal(pp, parent):
                break
            parent = pp
    sizes = np.bincount(parent, minlength=len(idx))
    keep_root = int(np.argmax(sizes))
    keep = parent == keep_root
    out = np.zeros(flat.size, dtype=bool)
    out[idx[keep]] = True
    return out.reshape(mask.shape), int((~keep).sum())


# ---------------------------------------------------------------- voxelize

def inside_cells(mesh: SourceMesh, spacing: float, counts, origin, center, device: str = "cpu",
                 accuracy: float = 2.0) -> np.ndarray:
    """[cz, cy, cx] bool: the cells of the grid (``counts`` = (cx, cy, cz) cubes of side ``spacing`` from
    ``origin``) whose centre has generalised winding number >= 0.5 (Warp's fast winding number, one thread per
    cell; the mesh is shifted by ``center`` so float32 keeps its precision far from the origin)."""
    from .._warp import wp
    from ._kernels import cells_inside

    cx, cy, cz = (int(c) for c in counts)
    n_cells = cx * cy * cz
    rel = (mesh.vertices - center).astype(np.float32)
    diag = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    with wp.ScopedDevice(device):
        wmesh = wp.Mesh(points=wp.array(rel, dtype=wp.vec3), indices=wp.array(mesh.faces.astype(np.int32).ravel(),
                        dtype=wp.int32), support_winding_number=True)
        out = wp.zeros(n_cells, dtype=wp.uint8)
        o = (np.asarray(origin) - center).astype(np.float32)
        wp.launch(cells_inside, dim=n_cells, inputs=[wmesh.id, wp.vec3(*o), float(spacing), cx, cy, 4.0 * diag + 1.0,
                                                     float(accuracy)], outputs=[out])
        return out.numpy().astype(bool).reshape(cz, cy, cx)


def voxelize(mesh: SourceMesh, spacing: float | None = None, cells: int | None = None, device: str = "cpu",
             accuracy: float = 2.0, available: dict | None = None) -> Voxels:
    """Voxelise a closed mesh into cubes of side h.

    Args:
        mesh: a validated closed mesh (:func:`load_mesh`).
        spacing: the cube side h [m]; per axis n = max(1, round(extent / h)) cells, centred on the bounding box.
        cells: instead of spacing, the number of cells along the longest axis (h = longest extent / cells).
        device: the Warp device of the winding-number kernel ("cpu", "cuda:0").
        accuracy: the fast winding number's beta (Warp's ``accuracy``; larger is more exact and slower).
        available: {"host": bytes} to check the memory against (default: this machine's free memory).

    Raises:
        MeshError: fewer than 2 cells across an axis, no cell inside, or a lattice that would not fit in memory.
    """
    label = mesh.label
    h, (cx, cy, cz), origin, center = grid_for(mesh, spacing, cells)
    n_cells = cx * cy * cz
    _check_memory(label, n_cells, None, h, device, available)
    if n_cells >= 2**31:
        raise MeshError(f"{label}: a grid of {n_cells:,} cells is more than one launch can index; use a coarser "
                        "resolution")
    inside = inside_cells(mesh, h, (cx, cy, cz), origin, center, device=device, accuracy=accuracy)
    if not inside.any():
        raise MeshError(f"{label}: no cell centre lies inside the mesh at spacing {h:.4g} m; use a finer resolution")
    mask, filled, removed = inside, 0, 0
    for _ in range(100):
        mask, add = make_manifold(mask)
        mask, drop = largest_component(mask)
        filled += add
        removed += drop
        if not BAD_BLOCK[_block_codes(np.pad(mask.astype(np.uint8), 1))].any():
            break
    if filled or removed:
        _log.info("%s: voxel surface repaired: %d cells added at edge/corner-only joins, %d cells outside the "
                  "largest connected piece dropped", label, filled, removed)
    _check_memory(label, n_cells, int(mask.sum()), h, device, available)
    return Voxels(mask, h, origin, center, mesh, filled, removed)
