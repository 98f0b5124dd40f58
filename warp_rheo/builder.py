"""Vectorised lattice builder (docs/model.md §1): points, edges, tets, surface triangles, uv, masses.

Everything is closed-form index arithmetic on NumPy arrays, so a 129^3 lattice (2.1 M points, 10.5 M tets)
builds in seconds; no Python loop runs per element. The edges and tets are made int32 a chunk of elements at a
time (:func:`box_edges`, :func:`box_tets`: any index range, in the lattice's global order), so no full-size int64
temporary is ever held; the lean box lattice (:class:`BoxLattice`, docs/performance.md "Memory") holds none of them
on the host and makes them only when a reader asks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Lattice", "BoxLattice", "build_lattice", "box_edges", "box_tets", "box_element_counts", "point_masses",
           "world_points", "row_edge_a0", "FACE_NAMES"]

FACE_NAMES = ("-x", "+x", "-y", "+y", "-z", "+z")  # face id = 2 * axis + (1 if + else 0)


@dataclass
class Lattice:
    """Topology and rest state of a box lattice. Shapes are given as [count, ...]."""

    dims: tuple[int, int, int]
    spacing: float
    points: np.ndarray  # [N, 3] float64 rest positions [m]
    edges: np.ndarray  # [E, 2] int32
    tets: np.ndarray  # [T, 4] int32, MODEL.md vertex order (negative signed volume)
    tris: np.ndarray  # [F, 3] int32, outward winding
    tri_face: np.ndarray  # [F] int8 box-face id (FACE_NAMES)
    tri_uv: np.ndarray  # [F, 3, 2] float64 texture coordinates
    surface: dict = field(default_factory=dict)  # surface edges / vertices adjacency (lazy)

    @property
    def point_count(self) -> int:
        return len(self.points)

    @property
    def edge_count(self) -> int:
        return len(self.edges)

    @property
    def tet_count(self) -> int:
        return len(self.tets)

    def edge_chunk(self, start: int, stop: int) -> np.ndarray:
        """[stop - start, 2] int32 the edges ``start:stop`` (a :class:`BoxLattice` makes them, others slice)."""
        return self.edges[start:stop]

    def tet_chunk(self, start: int, stop: int) -> np.ndarray:
        """[stop - start, 4] int32 the tets ``start:stop``."""
        return self.tets[start:stop]

    @property
    def counts(self) -> dict[str, int]:
        return {"points": len(self.points), "edges": self.edge_count, "tets": self.tet_count,
                "triangles": len(self.tris)}


class BoxLattice(Lattice):
    """A box lattice (:func:`build_lattice` with ``lean=True``) that does not hold its edges and tets on the host.

    ``edges`` and ``tets`` are properties: each read makes the full [E, 2] / [T, 4] int32 array afresh
    (:func:`box_edges`, :func:`box_tets`; 28 and 20 bytes a point, the reader's to drop), the same values as
    :func:`build_lattice` without ``lean``. The build itself reads them a chunk at a time only
    (:meth:`edge_chunk`, :meth:`tet_chunk`), and ``edge_count``, ``tet_count``, ``counts`` are closed form.
    Readers that make the full arrays: ``Model.restore_elements`` and ``Model.edge_indices_array`` (uploaded a
    chunk at a time: no full host array), ``Model.element_rest`` (chunked, but its [G, E or T] output is full),
    and every reader of ``lattice.edges`` / ``lattice.tets`` themselves: the energy monitor, the stability
    estimate, the USD writer's edge indices and rest lengths, the viewer's sampler, the batch sweeps.
    """

    @property
    def edges(self) -> np.ndarray:
        return box_edges(self.dims) if self._edges is None else self._edges

    @edges.setter
    def edges(self, value) -> None:
        self._edges = value

    @property
    def tets(self) -> np.ndarray:
        return box_tets(self.dims) if self._tets is None else self._tets

    @tets.setter
    def tets(self, value) -> None:
        self._tets = value

    @property
    def edge_count(self) -> int:
        return box_element_counts(self.dims)[0] if self._edges is None else len(self._edges)

    @property
    def tet_count(self) -> int:
        return box_element_counts(self.dims)[1] if self._tets is None else len(self._tets)

    def edge_chunk(self, start: int, stop: int) -> np.ndarray:
        return box_edges(self.dims, start, stop) if self._edges is None else self._edges[start:stop]

    def tet_chunk(self, start: int, stop: int) -> np.ndarray:
        return box_tets(self.dims, start, stop) if self._tets is None else self._tets[start:stop]


def _grid_index(nx, ny, x, y, z):
    return (z * ny + y) * nx + x


def _cell_bases(nx, ny, nz, counts):
    """Flat point index of the min corner of every (x fastest) cell/square of ``counts`` per axis, and parity."""
    cx, cy, cz = counts
    x = np.arange(cx, dtype=np.int64)
    y = np.arange(cy, dtype=np.int64)
    z = np.arange(cz, dtype=np.int64)
    base = (z[:, None, None] * ny + y[None, :, None]) * nx + x[None, None, :]
    parity = (z[:, None, None] ^ y[None, :, None] ^ x[None, None, :]) & 1
    return base.ravel(), parity.ravel().astype(bool)


_ODD_SPLIT = ((0, 1, 4, 3), (2, 3, 6, 1), (5, 4, 1, 6), (7, 6, 3, 4), (4, 1, 6, 3))
_EVEN_SPLIT = ((1, 2, 5, 0), (3, 0, 7, 2), (4, 7, 0, 5), (6, 5, 2, 7), (5, 2, 7, 0))
_CORNERS = ((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1), (0, 1, 0), (1, 1, 0), (1, 1, 1), (0, 1, 1))  # v0..v7


# elements one step of box_edges / box_tets makes (its int64 index temporaries are this long: a few MB)
GEN_CHUNK = 1 << 16


def _edge_blocks(nx, ny, nz):
    """The six blocks of the box lattice's edge order: (count per axis, the block's two end offsets or None for a
    face diagonal normal to ``axis``, axis): the axis edges along x, y, z, then the face diagonals normal to x, y, z
    (each block x fastest over its min corners)."""
    n = (nx, ny, nz)
    out = []
    for axis in range(3):
        out.append((tuple(n[a] - (1 if a == axis else 0) for a in range(3)), "axis", axis))
    for axis in range(3):
        out.append((tuple(n[a] - (0 if a == axis else 1) for a in range(3)), "diag", axis))
    return out


def box_element_counts(dims) -> tuple[int, int]:
    """(edges, tets) of the box lattice of ``dims`` points per side, closed form."""
    nx, ny, nz = (int(d) for d in dims)
    edges = sum(c[0] * c[1] * c[2] for c, _, _ in _edge_blocks(nx, ny, nz))
    return edges, 5 * (nx - 1) * (ny - 1) * (nz - 1)


def _range(dims, start, stop, count) -> tuple[int, int]:
    start = 0 if start is None else int(start)
    stop = count if stop is None else int(stop)
    if not 0 <= start <= stop <= count:
        raise ValueError(f"element range {start}:{stop} is outside 0:{count} of the {tuple(dims)} lattice")
    return start, stop


def box_edges(dims, start: int | None = None, stop: int | None = None) -> np.ndarray:
    """[stop - start, 2] int32 the edges ``start:stop`` (default all) of the box lattice of ``dims`` points per
    side, by index arithmetic: the axis edges along x, y, z, then the face diagonals normal to x, y, z (the one
    the alternating 5-tet split puts in each face square, :func:`_face_squares`), every pair (lower, higher).
    Made :data:`GEN_CHUNK` edges at a time: no int64 temporary is longer than that."""
    nx, ny, nz = (int(d) for d in dims)
    start, stop = _range(dims, start, stop, box_element_counts(dims)[0])
    out = np.empty((stop - start, 2), dtype=np.int32)
    stride = (1, nx, nx * ny)
    offset = 0  # the block's first global edge index
    for counts, kind, axis in _edge_blocks(nx, ny, nz):
        size = counts[0] * counts[1] * counts[2]
        lo, hi = max(start, offset), min(stop, offset + size)
        for a0 in range(lo, hi, GEN_CHUNK):
            a1 = min(a0 + GEN_CHUNK, hi)
            i = np.arange(a0 - offset, a1 - offset, dtype=np.int64)
            x = i % counts[0]
            i //= counts[0]
            y = i % counts[1]
            z = i // counts[1]
            base = (z * ny + y) * nx + x
            dst = out[a0 - start:a1 - start]
            if kind == "axis":
                dst[:, 0] = base
                dst[:, 1] = base + stride[axis]
                continue
            a, b = [ax for ax in range(3) if ax != axis]
            odd = ((x ^ y ^ z) & 1).astype(bool)  # the square's diagonal crosses (see _face_squares)
            dst[:, 0] = np.where(odd, base + stride[a], base)
            dst[:, 1] = np.where(odd, base + stride[b], base + stride[a] + stride[b])
        offset += size
    return out


def box_tets(dims, start: int | None = None, stop: int | None = None) -> np.ndarray:
    """[stop - start, 4] int32 the tets ``start:stop`` (default all) of the box lattice: 5 a cell, cells x fastest,
    each cell split by its parity (MODEL.md vertex order). Made :data:`GEN_CHUNK` tets at a time."""
    nx, ny, nz = (int(d) for d in dims)
    start, stop = _range(dims, start, stop, box_element_counts(dims)[1])
    out = np.empty((stop - start, 4), dtype=np.int32)
    offset = np.array([dx + nx * (dy + ny * dz) for dx, dy, dz in _CORNERS], dtype=np.int64)
    table = np.stack([offset[np.array(_EVEN_SPLIT)], offset[np.array(_ODD_SPLIT)]])  # [parity, 5, 4]
    cx, cy = nx - 1, ny - 1
    for a0 in range(start, stop, GEN_CHUNK):
        a1 = min(a0 + GEN_CHUNK, stop)
        t = np.arange(a0, a1, dtype=np.int64)
        k = t % 5
        cell = t // 5
        x = cell % cx
        cell //= cx
        y = cell % cy
        z = cell // cy
        base = (z * ny + y) * nx + x
        out[a0 - start:a1 - start] = base[:, None] + table[(x ^ y ^ z) & 1, k]
    return out


def _face_squares(nx, ny, nz, axis, planes=None):
    """Face squares normal to ``axis``: the two ends of each square's diagonal and its two other corners.

    The diagonal of the square with min corner (i, j, k) runs from its low-low to its high-high corner when
    i ^ j ^ k is even (the "main" diagonal) and crosses the other way when odd: this is the face diagonal
    the alternating 5-tet split puts there, consistent from both neighbouring cells. Each diagonal is returned
    with its lower point index first.
    """
    n = (nx, ny, nz)
    stride = (1, nx, nx * ny)
    counts = [n[a] - (0 if a == axis else 1) for a in range(3)]
    if planes is None:
        base, odd = _cell_bases(nx, ny, nz, counts)
    else:
        counts[axis] = 1
        base, odd = _cell_bases(nx, ny, nz, counts)
        shift = np.asarray(planes, dtype=np.int64)[0] * stride[axis]
        base = base + shift
        odd = odd ^ bool(planes[0] & 1)
    a, b = [ax for ax in range(3) if ax != axis]
    base = base.astype(np.int32)
    c00, c10, c01, c11 = base, base + stride[a], base + stride[b], base + stride[a] + stride[b]
    main = ~odd
    d0 = np.where(main, c00, c10)
    d1 = np.where(main, c11, c01)
    o0 = np.where(main, c10, c00)
    o1 = np.where(main, c01, c11)
    return None, d0, d1, o0, o1


def _uv(points: np.ndarray, tri_face_axis: np.ndarray, tris: np.ndarray) -> np.ndarray:
    lo, hi = points.min(0), points.max(0)
    ext = np.where(hi > lo, hi - lo, 1.0)
    # drop the face's normal axis; u from the lower remaining axis, v from the higher one
    u_axis = np.where(tri_face_axis == 0, 1, 0)
    v_axis = np.where(tri_face_axis == 2, 1, 2)
    p = points[tris]  # [F, 3, 3]
    f = np.arange(len(tris))[:, None]
    u = (p[f, np.arange(3)[None, :], u_axis[:, None]] - lo[u_axis][:, None]) / ext[u_axis][:, None]
    v = (p[f, np.arange(3)[None, :], v_axis[:, None]] - lo[v_axis][:, None]) / ext[v_axis][:, None]
    return np.stack([u, v], axis=-1)


def build_lattice(dims, spacing: float, center=(0.0, 0.0, 0.0), lean: bool = False) -> Lattice:
    """Build the 5-tets-per-cell box lattice of docs/model.md §1.

    Args:
        dims: points per side (nx, ny, nz), each >= 2.
        spacing: point spacing h [m].
        center: bounding-box centre [m].
        lean: a :class:`BoxLattice` that holds no edges or tets on the host (made on demand, the same values).
    """
    nx, ny, nz = (int(d) for d in dims)
    if min(nx, ny, nz) < 2:
        raise ValueError(f"a lattice needs at least 2 points per side, got {dims}")
    points = np.empty((nx * ny * nz, 3))
    points.reshape(nz, ny, nx, 3)[..., 0] = np.arange(nx)[None, None, :] * spacing
    points.reshape(nz, ny, nx, 3)[..., 1] = np.arange(ny)[None, :, None] * spacing
    points.reshape(nz, ny, nx, 3)[..., 2] = np.arange(nz)[:, None, None] * spacing
    points += np.asarray(center, dtype=np.float64) - 0.5 * spacing * (np.array([nx, ny, nz]) - 1.0)

    edges, tets = (None, None) if lean else (box_edges((nx, ny, nz)), box_tets((nx, ny, nz)))

    tris, face_ids = [], []
    for axis in range(3):
        for side, plane in ((0, 0), (1, (nx, ny, nz)[axis] - 1)):
            _, d0, d1, o0, o1 = _face_squares(nx, ny, nz, axis, planes=[plane])
            t = np.concatenate([np.stack([d0, d1, o0], 1), np.stack([d0, d1, o1], 1)])
            # wind each triangle so (p1 - p0) x (p2 - p0) points out of the box
            nrm = np.cross(points[t[:, 1]] - points[t[:, 0]], points[t[:, 2]] - points[t[:, 0]])
            outward = nrm[:, axis] * (1.0 if side else -1.0) > 0
            t = np.where(outward[:, None], t, t[:, [0, 2, 1]])
            tris.append(t)
            face_ids.append(np.full(len(t), 2 * axis + side, dtype=np.int8))
    tris = np.concatenate(tris)
    tri_face = np.concatenate(face_ids)
    tri_uv = _uv(points, tri_face // 2, tris)
    return (BoxLattice if lean else Lattice)((nx, ny, nz), float(spacing), points, edges, tets,
                                             tris.astype(np.int32), tri_face, tri_uv)


# points a slab of world_points(out=...) takes (its float64 temporary: 6 MB)
POINT_CHUNK = 1 << 18


def world_points(lat: Lattice, spacing: float, center, out: np.ndarray | None = None) -> np.ndarray:
    """The points of a rest-state (geometry) row: a box's unit lattice scaled to ``spacing`` and centred at
    ``center``, or, with ``center`` None (a mesh object, several objects), the lattice's own points.

    ``out``: an [N, 3] array (any float dtype) to write them into, :data:`POINT_CHUNK` points at a time (the same
    operations element by element, so the same values, then cast as ``out.astype`` would), without the full
    float64 temporaries; returned."""
    if out is None:
        if center is None:
            return lat.points
        unit = (lat.points - lat.points.mean(0)) / lat.spacing
        return unit * spacing + np.asarray(center)
    if center is None:
        out[...] = lat.points
        return out
    mean, center = lat.points.mean(0), np.asarray(center)
    for a in range(0, len(out), POINT_CHUNK):
        unit = lat.points[a:a + POINT_CHUNK] - mean
        unit /= lat.spacing
        unit *= spacing
        unit += center
        out[a:a + POINT_CHUNK] = unit
    return out


def row_edge_a0(a0, lat: Lattice) -> np.ndarray:
    """A rest-state (geometry) row's a0 as an array over the edges: [1] (one number, every edge) or, with one a0
    per object (several objects), [E] each edge's object's."""
    return np.atleast_1d(np.asarray(a0, dtype=np.float64)) if np.isscalar(a0) else np.asarray(a0)[lat.edge_object]


def tet_signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    a, b, c, d = (points[tets[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", a - d, np.cross(b - d, c - d)) / 6.0


def point_masses(lattice: Lattice, total_mass: float, distribution: str = "equal") -> np.ndarray:
    """Per-point masses [kg], shape [N]: equal shares (MODEL.md default) or lumped by tet volume."""
    n = lattice.point_count
    if distribution == "equal":
        return np.full(n, total_mass / n)
    if distribution == "volume":
        vol = np.abs(tet_signed_volumes(lattice.points, lattice.tets))
        m = np.zeros(n)
        np.add.at(m, lattice.tets.ravel(), np.repeat(vol / 4.0, 4))
        return m * (total_mass / m.sum())
    raise ValueError(f"unknown mass distribution '{distribution}'")


def surface_adjacency(lattice: Lattice) -> dict[str, np.ndarray]:
    """Surface features for edge/vertex contacts and the face-contact tie rule.

    Returns:
        sedge: [SE, 2] surface edges (point indices, sorted); sedge_tris: [SE, 2] the two triangles sharing it.
        svert: [SV] surface points; svert_offsets: [SV + 1], svert_tris: CSR of the triangles around each.
        tri_nbr_offsets: [F + 1], tri_nbr: CSR of the lower-index triangles sharing a vertex with each triangle.
    """
    if lattice.surface:
        return lattice.surface
    tris = lattice.tris.astype(np.int64)
    f = len(tris)
    n = lattice.point_count
    # surface edges: each appears in exactly two triangles of the closed surface
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    owner = np.tile(np.arange(f), 3)
    e = np.sort(e, axis=1)
    key = e[:, 0] * n + e[:, 1]
    order = np.argsort(key, kind="stable")
    key, owner, e = key[order], owner[order], e[order]
    if len(key) % 2 or not np.all(key[0::2] == key[1::2]):
        raise ValueError("surface is not closed: an edge is not shared by exactly two triangles")
    sedge = e[0::2]
    sedge_tris = np.stack([owner[0::2], owner[1::2]], 1)
    sedge_tris.sort(axis=1)
    # triangles around each surface vertex
    vt = tris.ravel()
    vowner = np.repeat(np.arange(f), 3)
    order = np.argsort(vt, kind="stable")
    vt, vowner = vt[order], vowner[order]
    starts = np.flatnonzero(np.r_[True, vt[1:] != vt[:-1]])  # vt is sorted: first entry of each vertex
    svert = vt[starts]
    svert_offsets = np.append(starts, len(vt))
    # lower-index triangles sharing a vertex with each triangle
    pairs_a, pairs_b = [], []
    counts = np.diff(svert_offsets)
    for c in np.unique(counts):
        sel = np.nonzero(counts == c)[0]
        ring = vowner[starts[sel][:, None] + np.arange(c)[None, :]]  # [k, c]
        a = np.repeat(ring, c, axis=1).ravel()
        b = np.tile(ring, (1, c)).ravel()
        keep = b < a
        pairs_a.append(a[keep])
        pairs_b.append(b[keep])
    pa, pb = np.concatenate(pairs_a), np.concatenate(pairs_b)
    pk = np.sort(pa * f + pb)
    pk = pk[np.r_[True, pk[1:] != pk[:-1]]]
    pa, pb = pk // f, pk % f
    tri_nbr_offsets = np.searchsorted(pa, np.arange(f + 1))
    lattice.surface = {
        "sedge": sedge.astype(np.int32), "sedge_tris": sedge_tris.astype(np.int32),
        "svert": svert.astype(np.int32), "svert_offsets": svert_offsets.astype(np.int32),
        "svert_tris": vowner.astype(np.int32),
        "tri_nbr_offsets": tri_nbr_offsets.astype(np.int32), "tri_nbr": pb.astype(np.int32),
    }
    return lattice.surface
