"""The paper's lattice restricted to a cell mask, and a mesh object's lattice with its surface on the mesh.

:func:`lattice_from_mask` keeps, of the box lattice over the whole grid, what the active cells use: their five
tets each (the same alternating split, by the cell's parity in the grid), their axis edges and face diagonals
(each once), and as surface the faces between an active cell and an inactive or outside one, split by the
diagonal the split puts there and wound outward. A full mask gives exactly :func:`builder.build_lattice`.

:func:`build_mesh_lattice` voxelises a mesh, builds that lattice and moves the surface points onto the mesh
(closest points, float64) before any rest state is computed; texture coordinates come from the mesh's uv at
those closest points, or from the box projection where it has none.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..builder import _CORNERS, _EVEN_SPLIT, _ODD_SPLIT, Lattice, _uv, build_lattice, tet_signed_volumes
from ..log import get_logger
from .mesh import MeshError, SourceMesh
from .voxel import Voxels, voxelize

__all__ = ["MeshLattice", "lattice_from_mask", "build_mesh_lattice", "closest_points"]

_log = get_logger(__name__)


@dataclass
class MeshLattice(Lattice):
    """A :class:`builder.Lattice` of the active cells of a grid; ``dims`` are the grid's points per axis.

    Extra attributes:
        cell_mask: [cz, cy, cx] bool active cells (z slowest).
        grid_dims: (nx, ny, nz) points per axis of the bounding grid (= ``dims``).
        origin: [3] the grid's min corner [m] (its point (0, 0, 0), before snapping).
        grid_index: [N] int64 flat grid index (x fastest) of each point: point i sits at grid point
            (g % nx, g // nx % ny, g // (nx ny)) with g = grid_index[i].
        source: the mesh it was built from (or None).
        snap: what the snapping did (counts, distances), empty when not snapped.
    """

    cell_mask: np.ndarray | None = None
    grid_dims: tuple[int, int, int] | None = None
    origin: np.ndarray | None = None
    grid_index: np.ndarray | None = None
    source: SourceMesh | None = None
    snap: dict = field(default_factory=dict)

    @property
    def cell_count(self) -> int:
        return int(self.cell_mask.sum())

    @property
    def surface_points(self) -> np.ndarray:
        """[SV] indices of the points on the surface triangles."""
        return np.unique(self.tris)


def _grid_offset(dims, spacing, center) -> np.ndarray:
    # exactly build_lattice's arithmetic, so the points are bitwise the same
    return np.asarray(center, dtype=np.float64) - 0.5 * spacing * (np.array(dims) - 1.0)


def _grid_points(g: np.ndarray, dims, spacing, offset) -> np.ndarray:
    nx, ny, _ = dims
    pts = np.empty((len(g), 3))
    pts[:, 0] = (g % nx) * spacing
    pts[:, 1] = (g // nx % ny) * spacing
    pts[:, 2] = (g // (nx * ny)) * spacing
    return pts + offset


def _shifted_or(p: np.ndarray, shape, picks) -> np.ndarray:
    """OR over ``picks`` (tuples of per-axis start offsets into the padded mask p, z y x) of windows of ``shape``."""
    out = np.zeros(shape, dtype=bool)
    for oz, oy, ox in picks:
        out |= p[oz:oz + shape[0], oy:oy + shape[1], ox:ox + shape[2]]
    return out


def lattice_from_mask(mask, spacing: float, origin, center=None, source: SourceMesh | None = None) -> MeshLattice:
    """The box lattice of the grid restricted to the active cells of ``mask``.

    Args:
        mask: [cz, cy, cx] bool active cells.
        spacing: h [m].
        origin: [3] the grid's min corner [m].
        center: [3] the grid's centre (default origin + h cells / 2); give the value the grid was made from to get
            bitwise the points of ``build_lattice(dims, h, center)``.
        source: the mesh, kept on the result.

    Returns:
        A MeshLattice: points compacted to those the active tets use (grid order, x fastest), edges the axis edges
        and face diagonals of active cells (lower index first), surface triangles the faces towards inactive or
        outside cells wound outward, ``tri_face`` = 2 axis + (1 if the outward normal points +), ``tri_uv`` the
        builder's box projection over the object's bounding box.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 3 or not mask.any():
        raise ValueError("a cell mask must be 3-D with at least one active cell")
    cz, cy, cx = mask.shape
    dims = (cx + 1, cy + 1, cz + 1)
    nx, ny, nz = dims
    h = float(spacing)
    if center is None:
        center = np.asarray(origin, dtype=np.float64) + 0.5 * h * np.array([cx, cy, cz], dtype=np.float64)
    center = np.asarray(center, dtype=np.float64)
    offset = _grid_offset(dims, h, center)
    extra = dict(cell_mask=mask.copy(), grid_dims=dims, origin=offset.copy(), source=source)
    if mask.all():
        lat = build_lattice(dims, h, center)
        return MeshLattice(lat.dims, lat.spacing, lat.points, lat.edges, lat.tets, lat.tris, lat.tri_face, lat.tri_uv,
                           grid_index=np.arange(nx * ny * nz, dtype=np.int64), **extra)
    return _masked_lattice(mask, h, offset, extra)


def _masked_lattice(mask: np.ndarray, h: float, offset: np.ndarray, extra: dict) -> MeshLattice:
    """The general path of :func:`lattice_from_mask` (the tests run it on full masks too)."""
    cz, cy, cx = mask.shape
    dims = (cx + 1, cy + 1, cz + 1)
    nx, ny, nz = dims
    stride = (1, nx, nx * ny)
    n = (nx, ny, nz)
    it = np.int32 if nx * ny * nz < 2**31 else np.int64  # grid point indices (int32 halves the memory traffic)
    # ---- tets of the active cells, in grid point indices
    z, y, x = (a.astype(it) for a in np.nonzero(mask))
    base = (z * ny + y) * nx + x
    odd = ((x ^ y ^ z) & 1).astype(bool)
    off = np.array([dx + nx * (dy + ny * dz) for dx, dy, dz in _CORNERS], dtype=it)
    tets = np.where(odd[:, None, None], off[np.array(_ODD_SPLIT)], off[np.array(_EVEN_SPLIT)])
    tets += base[:, None, None]
    tets = tets.reshape(-1, 4)
    used = np.zeros(nx * ny * nz, dtype=bool)
    used[tets.ravel()] = True
    grid_index = np.flatnonzero(used)
    remap = np.full(nx * ny * nz, -1, dtype=np.int32)  # compacted indices: int32 like the Lattice's arrays
    remap[grid_index] = np.arange(len(grid_index), dtype=np.int32)
    points = _grid_points(grid_index, dims, h, offset)
    p = np.pad(mask, 1)  # p[z + 1, y + 1, x + 1] = cell (x, y, z); outside the grid inactive

    def flat(zz, yy, xx):
        return (zz.astype(it) * ny + yy.astype(it)) * nx + xx.astype(it)

    # ---- axis edges: an edge is kept when any of the (up to) 4 cells around it is active
    edge_parts = []
    for axis in range(3):
        shape_xyz = [n[a] - (1 if a == axis else 0) for a in range(3)]
        shape = (shape_xyz[2], shape_xyz[1], shape_xyz[0])
        picks = []
        for d1 in (0, 1):
            for d2 in (0, 1):
                o = [d1, d2]
                oxyz = [0, 0, 0]
                oxyz[axis] = 1
                others = [a for a in range(3) if a != axis]
                oxyz[others[0]], oxyz[others[1]] = o
                picks.append((oxyz[2], oxyz[1], oxyz[0]))
        zz, yy, xx = np.nonzero(_shifted_or(p, shape, picks))
        b = flat(zz, yy, xx)
        edge_parts.append(np.stack([b, b + stride[axis]], 1))
    # ---- face diagonals and surface faces, per axis: squares normal to the axis
    tris_parts, face_parts = [], []
    for axis in range(3):
        shape_xyz = [n[a] - (0 if a == axis else 1) for a in range(3)]
        shape = (shape_xyz[2], shape_xyz[1], shape_xyz[0])
        lo_off = [1, 1, 1]  # the cell below the square along the axis: padded offset 0 on that axis
        lo_off[axis] = 0
        hi_off = [1, 1, 1]
        lo_cell = _shifted_or(p, shape, [(lo_off[2], lo_off[1], lo_off[0])])
        hi_cell = _shifted_or(p, shape, [(hi_off[2], hi_off[1], hi_off[0])])
        a_ax, b_ax = [a for a in range(3) if a != axis]

        def square_corners(zz, yy, xx, a_ax=a_ax, b_ax=b_ax):
            bb = flat(zz, yy, xx)
            main = ((xx ^ yy ^ zz) & 1) == 0
            c00, c10, c01 = bb, bb + stride[a_ax], bb + stride[b_ax]
            c11 = c10 + stride[b_ax]
            return (np.where(main, c00, c10), np.where(main, c11, c01), np.where(main, c10, c00),
                    np.where(main, c01, c11))

        zz, yy, xx = np.nonzero(lo_cell | hi_cell)
        d0, d1, _, _ = square_corners(zz, yy, xx)
        edge_parts.append(np.stack([d0, d1], 1))
        for side in (0, 1):
            # side 0: the low face of the active cell above the square; side 1: the high face of the one below
            sel = (hi_cell & ~lo_cell) if side == 0 else (lo_cell & ~hi_cell)
            zz, yy, xx = np.nonzero(sel)
            d0, d1, o0, o1 = square_corners(zz, yy, xx)
            t = np.concatenate([np.stack([d0, d1, o0], 1), np.stack([d0, d1, o1], 1)])
            q = _grid_points(t.ravel(), dims, h, offset).reshape(-1, 3, 3)
            nrm = np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
            outward = nrm[:, axis] * (1.0 if side else -1.0) > 0
            t = np.where(outward[:, None], t, t[:, [0, 2, 1]])
            tris_parts.append(t)
            face_parts.append(np.full(len(t), 2 * axis + side, dtype=np.int8))
    edges = remap[np.concatenate(edge_parts)]
    tris = remap[np.concatenate(tris_parts)]
    tri_face = np.concatenate(face_parts)
    tets = remap[tets]
    tri_uv = _uv(points, tri_face // 2, tris)
    return MeshLattice(dims, h, points, edges, tets, tris, tri_face, tri_uv, grid_index=grid_index, **extra)


def closest_points(mesh: SourceMesh, points: np.ndarray, device: str = "cpu"):
    """Closest points of ``mesh`` to ``points`` [P, 3] in float64: (closest [P, 3], face [P], barycentric [P, 3]).

    A Warp kernel: the float32 BVH query finds the distance, then the faces near it are measured in float64."""
    from .._warp import wp
    from ._kernels import closest_points as kernel

    center = 0.5 * (mesh.bounds[0] + mesh.bounds[1])
    rel = mesh.vertices - center
    diag = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    pts = np.asarray(points, dtype=np.float64) - center
    far = float(np.abs(pts).max(initial=0.0))
    with wp.ScopedDevice(device):
        wmesh = wp.Mesh(points=wp.array(rel.astype(np.float32), dtype=wp.vec3),
                        indices=wp.array(mesh.faces.astype(np.int32).ravel(), dtype=wp.int32))
        verts = wp.array(rel, dtype=wp.vec3d)
        faces = wp.array(mesh.faces.astype(np.int32).ravel(), dtype=wp.int32)
        q = wp.array(pts, dtype=wp.vec3d)
        face = wp.zeros(len(pts), dtype=wp.int32)
        bary = wp.zeros(len(pts), dtype=wp.vec3d)
        closest = wp.zeros(len(pts), dtype=wp.vec3d)
        wp.launch(kernel, dim=len(pts), inputs=[wmesh.id, verts, faces, q, 4.0 * (diag + far) + 1.0, 1e-5 * diag],
                  outputs=[face, bary, closest])
        return closest.numpy() + center, face.numpy().astype(np.int64), bary.numpy()


def build_mesh_lattice(mesh: SourceMesh, spacing: float | None = None, cells: int | None = None, snap=True,
                       device: str = "cpu", min_tet_volume: float = 1e-3, available: dict | None = None,
                       voxels: Voxels | None = None) -> MeshLattice:
    """The lattice of a closed mesh: voxelise, restrict the box lattice, snap the surface onto the mesh.

    Args:
        mesh: a validated closed mesh (:func:`load_mesh`, already transformed).
        spacing, cells: the resolution (see :func:`voxelize`).
        snap: True (default): move each surface point to its closest point on the mesh, relaxing moves that
            would invert or flatten a tet; "strict": refuse instead of relaxing; False: keep the voxel staircase.
        device: the Warp device of the kernels.
        min_tet_volume: the smallest |tet volume| a snapped tet may have, as a fraction of h^3.
        available: memory figures for the check (see :func:`voxelize`).
        voxels: a voxelisation of ``mesh`` already made (skips :func:`voxelize`).

    Returns:
        A :class:`MeshLattice`; ``snap`` holds what the snapping did.

    Raises:
        MeshError: from :func:`voxelize`; with snap="strict", snapping that would invert or flatten tets.
    """
    vox = voxels if voxels is not None else voxelize(mesh, spacing, cells, device=device, available=available)
    lat = lattice_from_mask(vox.mask, vox.spacing, vox.origin, center=vox.center, source=mesh)
    if not snap and mesh.uv is None:
        return lat
    h = lat.spacing
    sv = lat.surface_points
    closest, face, bary = closest_points(mesh, lat.points[sv], device=device)
    if snap:
        disp = closest - lat.points[sv]
        dist = np.linalg.norm(disp, axis=1)
        moving = dist >= 1e-9 * h
        disp[~moving] = 0.0
        new, stats = _relax(lat, sv, disp, h, min_tet_volume, strict=(snap == "strict"), label=mesh.label)
        stats.update(points=int(len(sv)), moved=int(moving.sum()), max_distance=float(dist.max(initial=0.0)),
                     mean_distance=float(dist.mean()) if len(dist) else 0.0)
        for k in ("max_distance", "mean_distance", "max_residual", "mean_residual"):
            stats[k] /= h  # in units of h
        lat.points = new
        lat.snap = stats
        if stats["relaxed"]:
            _log.info("%s: snapping relaxed %d of %d surface points (%d left on the voxel surface) to keep every tet "
                      "positive and above %.3g h^3", mesh.label, stats["relaxed"], len(sv), stats["kept"],
                      min_tet_volume)
    if mesh.uv is not None:
        uvp = np.zeros((lat.point_count, 2))
        uvp[sv] = np.einsum("pk,pkc->pc", bary, mesh.uv[face])
        lat.tri_uv = uvp[lat.tris]
    else:
        lat.tri_uv = _uv(lat.points, lat.tri_face // 2, lat.tris)
    return lat


def _relax(lat: MeshLattice, sv: np.ndarray, disp: np.ndarray, h: float, min_vol: float, strict: bool, label: str):
    """Points + alpha * disp with alpha in [0, 1] per surface point: 1 where every tet stays negative with
    |V| > min_vol h^3; in each round, of every failing tet the point moving farthest has its move halved (20 rounds),
    then every moving point of a tet still failing goes back to the voxel surface (alpha = 0 is the voxel lattice,
    valid)."""
    tets = lat.tets
    base = lat.points
    limit = -min_vol * h**3  # tets keep the builder's negative sign
    alpha = np.ones(len(sv))
    alpha[np.all(disp == 0.0, axis=1)] = 0.0
    full = np.zeros_like(base)
    full[sv] = disp
    surf = np.zeros(len(base), dtype=bool)
    surf[sv] = True
    touching = surf[tets].any(1)
    tt = tets[touching]  # only the tets with a surface point can change
    pos_of = np.full(len(base), -1, dtype=np.int64)
    pos_of[sv] = np.arange(len(sv))
    first_bad = None
    round_ = 0
    dnorm = np.linalg.norm(disp, axis=1)
    while True:
        a = np.zeros(len(base))
        a[sv] = alpha
        new = base + a[:, None] * full
        vol = tet_signed_volumes(new, tt)
        bad = ~(vol < limit)
        if not bad.any():
            break
        if first_bad is None:
            first_bad = int(bad.sum())
            if strict:
                raise MeshError(f"{label}: snapping the surface onto the mesh would invert or flatten {first_bad} tets "
                                f"(|V| <= {min_vol:g} h^3); use a finer resolution or snap = false")
        if round_ < 20:
            # the moving point of each failing tet that moves farthest goes half way back
            bt = tt[bad]
            pos = pos_of[bt]  # [B, 4], -1 for interior points
            step = np.where(pos >= 0, alpha[np.maximum(pos, 0)] * dnorm[np.maximum(pos, 0)], 0.0)
            pick = pos[np.arange(len(bt)), np.argmax(step, 1)]
            pts = np.unique(pick[step.max(1) > 0])
        else:
            pts = np.unique(pos_of[tt[bad].ravel()])
            pts = pts[(pts >= 0)]
            pts = pts[alpha[pts] > 0]
        if len(pts) == 0:  # pragma: no cover - alpha = 0 restores the voxel lattice, whose tets are all valid
            raise MeshError(f"{label}: snapping left {int(bad.sum())} inverted tets")
        # halve those moves, 20 rounds; after that put every point of a failing tet back on the voxel surface
        alpha[pts] = alpha[pts] * 0.5 if round_ < 20 else 0.0
        round_ += 1
    full_moves = disp.any(1)
    residual = (1.0 - alpha) * dnorm  # how far each surface point stays from the mesh
    e = lat.edges
    return new, {"relaxed": int((full_moves & (alpha < 1.0)).sum()), "kept": int((full_moves & (alpha == 0)).sum()),
                 "bad_tets_unrelaxed": first_bad or 0,
                 "max_residual": float(residual.max(initial=0.0)), "mean_residual": float(residual.mean()) if len(
                     residual) else 0.0,
                 "min_tet_volume": float(-tet_signed_volumes(new, tets).max() / h**3),
                 "min_edge": float(np.linalg.norm(new[e[:, 1]] - new[e[:, 0]], axis=1).min() / h)}
