"""Vectorised lattice builder (MODEL.md section 1): points, edges, tets, surface triangles, uv, masses.

Everything is closed-form index arithmetic on NumPy arrays, so a 129^3 lattice (2.1 M points, 10.5 M tets)
builds in seconds; no Python loop runs per element.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Lattice", "build_lattice", "point_masses", "FACE_NAMES"]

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
    def counts(self) -> dict[str, int]:
        return {"points": len(self.points), "edges": len(self.edges), "tets": len(self.tets),
                "triangles": len(self.tris)}


def _grid_index(nx, ny, x, y, z):
    return (z * ny + y) * nx + x


def _tets(nx, ny, nz) -> np.ndarray:
    z, y, x = np.meshgrid(np.arange(nz - 1), np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    x, y, z = x.ravel(), y.ravel(), z.ravel()  # x fastest
    p = lambda dx, dy, dz: _grid_index(nx, ny, x + dx, y + dy, z + dz)  # noqa: E731
    v = [p(0, 0, 0), p(1, 0, 0), p(1, 0, 1), p(0, 0, 1), p(0, 1, 0), p(1, 1, 0), p(1, 1, 1), p(0, 1, 1)]
    odd_split = ((0, 1, 4, 3), (2, 3, 6, 1), (5, 4, 1, 6), (7, 6, 3, 4), (4, 1, 6, 3))
    even_split = ((1, 2, 5, 0), (3, 0, 7, 2), (4, 7, 0, 5), (6, 5, 2, 7), (5, 2, 7, 0))
    odd = ((x ^ y ^ z) & 1).astype(bool)
    tets = np.empty((len(x), 5, 4), dtype=np.int64)
    for t in range(5):
        for c in range(4):
            tets[:, t, c] = np.where(odd, v[odd_split[t][c]], v[even_split[t][c]])
    return tets.reshape(-1, 4)


def _axis_edges(nx, ny, nz) -> list[np.ndarray]:
    out = []
    n = (nx, ny, nz)
    for axis in range(3):
        rng = [np.arange(n[a] - (1 if a == axis else 0)) for a in range(3)]
        z, y, x = np.meshgrid(rng[2], rng[1], rng[0], indexing="ij")
        x, y, z = x.ravel(), y.ravel(), z.ravel()
        d = [0, 0, 0]
        d[axis] = 1
        out.append(np.stack([_grid_index(nx, ny, x, y, z), _grid_index(nx, ny, x + d[0], y + d[1], z + d[2])], 1))
    return out


def _face_squares(nx, ny, nz, axis, planes=None):
    """Face squares normal to ``axis``: min corners (x, y, z) and the square's 4 corners.

    The diagonal of the square with min corner (i, j, k) runs from its low-low to its high-high corner when
    i ^ j ^ k is even (the "main" diagonal) and crosses the other way when odd: this is the face diagonal
    the alternating 5-tet split puts there, consistent from both neighbouring cells.
    """
    n = (nx, ny, nz)
    rng = [np.arange(n[a] - (0 if a == axis else 1)) for a in range(3)]
    if planes is not None:
        rng[axis] = np.asarray(planes)
    z, y, x = np.meshgrid(rng[2], rng[1], rng[0], indexing="ij")
    x, y, z = x.ravel(), y.ravel(), z.ravel()
    a, b = [ax for ax in range(3) if ax != axis]
    da = [0, 0, 0]
    da[a] = 1
    db = [0, 0, 0]
    db[b] = 1

    def corner(sa, sb):
        return _grid_index(nx, ny, x + sa * da[0] + sb * db[0], y + sa * da[1] + sb * db[1],
                           z + sa * da[2] + sb * db[2])

    c00, c10, c01, c11 = corner(0, 0), corner(1, 0), corner(0, 1), corner(1, 1)
    main = ((x ^ y ^ z) & 1) == 0
    d0 = np.where(main, c00, c10)
    d1 = np.where(main, c11, c01)
    o0 = np.where(main, c10, c00)
    o1 = np.where(main, c01, c11)
    return (x, y, z), d0, d1, o0, o1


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


def build_lattice(dims, spacing: float, center=(0.0, 0.0, 0.0)) -> Lattice:
    """Build the 5-tets-per-cell box lattice of MODEL.md section 1.

    Args:
        dims: points per side (nx, ny, nz), each >= 2.
        spacing: point spacing h [m].
        center: bounding-box centre [m].
    """
    nx, ny, nz = (int(d) for d in dims)
    if min(nx, ny, nz) < 2:
        raise ValueError(f"a lattice needs at least 2 points per side, got {dims}")
    z, y, x = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    grid = np.stack([x.ravel(), y.ravel(), z.ravel()], 1).astype(np.float64)
    points = grid * spacing
    points += np.asarray(center, dtype=np.float64) - 0.5 * (points.min(0) + points.max(0))

    tets = _tets(nx, ny, nz)
    edge_parts = _axis_edges(nx, ny, nz)
    for axis in range(3):
        _, d0, d1, _, _ = _face_squares(nx, ny, nz, axis)
        edge_parts.append(np.stack([d0, d1], 1))
    edges = np.sort(np.concatenate(edge_parts), axis=1)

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
    return Lattice((nx, ny, nz), float(spacing), points, edges.astype(np.int32), tets.astype(np.int32),
                   tris.astype(np.int32), tri_face, tri_uv)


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
    svert, starts = np.unique(vt, return_index=True)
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
    pk = np.unique(pa * f + pb)
    pa, pb = pk // f, pk % f
    tri_nbr_offsets = np.searchsorted(pa, np.arange(f + 1))
    lattice.surface = {
        "sedge": sedge.astype(np.int32), "sedge_tris": sedge_tris.astype(np.int32),
        "svert": svert.astype(np.int32), "svert_offsets": svert_offsets.astype(np.int32),
        "svert_tris": vowner.astype(np.int32),
        "tri_nbr_offsets": tri_nbr_offsets.astype(np.int32), "tri_nbr": pb.astype(np.int32),
    }
    return lattice.surface
