"""Closed triangle meshes from files (OBJ, STL, PLY, GLB through trimesh; UsdGeom.Mesh through usd-core).

:func:`load_mesh` reads a file into a :class:`SourceMesh` and validates it: finite vertices, at least one face, a
closed 2-manifold (every edge in exactly two faces, once in each direction), a non-zero volume. A closed mesh
wound inward (negative signed volume) is turned outward. Every refusal is a :class:`MeshError` whose one-line
message is ``"<file>: <problem>"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..log import get_logger

__all__ = ["MeshError", "SourceMesh", "load_mesh", "mesh_from_arrays", "MESH_SUFFIXES", "USD_SUFFIXES"]

_log = get_logger(__name__)

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")
USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")


class MeshError(UserError):
    """A mesh file that cannot be an object; the message is ``"<file>: <problem>"``."""


@dataclass(frozen=True)
class SourceMesh:
    """A validated closed, outward-wound triangle mesh.

    Attributes:
        vertices: [V, 3] float64 positions [m].
        faces: [F, 3] int64 vertex indices, outward winding (right hand).
        uv: [F, 3, 2] float64 texture coordinates per face corner, or None where the file has none.
        name: a short name (the file stem or the USD prim's name).
        path: the file it came from ("" for arrays).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    name: str = "mesh"
    path: str = ""

    @property
    def label(self) -> str:
        return self.path or self.name

    @property
    def bounds(self) -> np.ndarray:
        """[2, 3] min and max corner [m]."""
        return np.stack([self.vertices.min(0), self.vertices.max(0)])

    @property
    def volume(self) -> float:
        """Signed enclosed volume [m^3] (positive: outward winding)."""
        return signed_volume(self.vertices, self.faces)

    def transformed(self, scale=1.0, rotate=(0.0, 0.0, 0.0), translate=(0.0, 0.0, 0.0)) -> SourceMesh:
        """The mesh scaled (a float or a 3-vector), then rotated by ``rotate`` = (rx, ry, rz) degrees about the
        fixed X, then Y, then Z axes, then translated by ``translate`` [m]. A mirroring scale keeps the winding
        outward."""
        s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,)).copy()
        if not np.all(np.isfinite(s)) or np.any(s == 0.0):
            raise MeshError(f"{self.label}: scale {tuple(s)} must be finite and non-zero")
        rx, ry, rz = (math.radians(float(a)) for a in rotate)
        m = rotation_matrix(rx, ry, rz) @ np.diag(s)
        v = self.vertices @ m.T + np.asarray(translate, dtype=np.float64)
        faces, uv = self.faces, self.uv
        if np.linalg.det(m) < 0:
            faces = faces[:, [0, 2, 1]]
            uv = None if uv is None else uv[:, [0, 2, 1]]
        return replace(self, vertices=v, faces=np.ascontiguousarray(faces),
                       uv=None if uv is None else np.ascontiguousarray(uv))


def rotation_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """R = Rz Ry Rx (radians): a rotation about X, then Y, then Z (fixed axes)."""
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _fail(label: str, problem: str):
    raise MeshError(f"{label}: {problem}")


def mesh_from_arrays(vertices, faces, uv=None, name: str = "mesh", path: str = "") -> SourceMesh:
    """Validate vertices [V, 3] and triangles [F, 3] (and per-corner uv [F, 3, 2]) into a SourceMesh.

    Vertices at the same position are merged first (files split them at uv seams and STL stores triangle
    soups); triangles that repeat a vertex are dropped.
    """
    label = path or name
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3) if np.size(vertices) else np.zeros((0, 3))
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3) if np.size(faces) else np.zeros((0, 3), np.int64)
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64).reshape(len(f), 3, 2)
    if len(f) == 0 or len(v) == 0:
        _fail(label, "the mesh is empty (no triangles)")
    if f.min() < 0 or f.max() >= len(v):
        _fail(label, f"a triangle refers to a vertex outside 0..{len(v) - 1}")
    if not np.all(np.isfinite(v)):
        bad = int((~np.isfinite(v)).any(1).sum())
        _fail(label, f"{bad} vertices are NaN or infinite" if bad > 1 else "a vertex is NaN or infinite")
    used = np.unique(f)
    v_used = v[used]
    if uv is not None and not np.all(np.isfinite(uv)):
        _log.info("%s: texture coordinates with NaN/inf ignored", label)
        uv = None
    # merge vertices at identical positions (uv seams, triangle soups); keep the first occurrence's order
    uniq, first, inverse = np.unique(v_used, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = rank[inverse.ravel()]
    v = uniq[order]
    f = remap[f]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    if not keep.all():
        _log.debug("%s: %d triangles that repeat a vertex dropped", label, int((~keep).sum()))
        f = f[keep]
        uv = None if uv is None else uv[keep]
    if len(f) == 0:
        _fail(label, "the mesh is empty (every triangle is degenerate)")
    _check_closed(label, f, len(v))
    vol = signed_volume(v, f)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    if not abs(vol) > 1e-9 * diag**3:
        _fail(label, f"the mesh encloses zero volume ({vol:.3g} m^3)")
    if vol < 0:
        _log.info("%s: the mesh is wound inward (signed volume %.6g m^3): turned outward", label, vol)
        f = f[:, [0, 2, 1]]
        uv = None if uv is None else uv[:, [0, 2, 1]]
    return SourceMesh(np.ascontiguousarray(v), np.ascontiguousarray(f),
                      None if uv is None else np.ascontiguousarray(uv), name, str(path))


def _check_closed(label: str, f: np.ndarray, n: int) -> None:
    """Every directed edge once, and its reverse once: a closed, consistently oriented 2-manifold."""
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    directed = np.sort(a * n + b)
    dup = directed[1:] == directed[:-1]
    if dup.any():
        k = int(directed[1:][dup][0])
        _fail(label, f"not a closed 2-manifold: {int(dup.sum())} edges are used twice in the same direction "
                     f"(e.g. vertices {k // n}-{k % n}: inconsistent winding or more than two triangles on an edge)")
    rev = b * n + a
    pos = np.searchsorted(directed, rev)
    pos = np.minimum(pos, len(directed) - 1)
    missing = directed[pos] != rev
    if missing.any():
        i = int(np.nonzero(missing)[0][0])
        _fail(label, f"not watertight: {int(missing.sum())} edges have only one triangle "
                     f"(a hole, e.g. at the edge of vertices {int(a[i])}-{int(b[i])})")


def load_mesh(path, prim: str | None = None) -> SourceMesh:
    """Read and validate a closed triangle mesh.

    Args:
        path: an OBJ, STL, PLY, GLB/glTF or OFF file (trimesh; a scene's meshes concatenated with their
            transforms), or a .usd/.usda/.usdc/.usdz file (usd-core) holding a ``UsdGeom.Mesh``.
        prim: the USD prim path of the mesh (None: the only, else the first, Mesh prim of the stage).

    Raises:
        MeshError: one line "<file>: <problem>".
    """
    p = Path(path)
    label = str(path)
    if not p.is_file():
        _fail(label, "no such file" if not p.exists() else "not a file")
    suffix = p.suffix.lower()
    if suffix in USD_SUFFIXES:
        return _load_usd(p, label, prim)
    if prim is not None:
        _fail(label, "a prim path is only for USD files")
    return _load_trimesh(p, label)


def _load_trimesh(p: Path, label: str) -> SourceMesh:
    try:
        import trimesh
    except ImportError:  # pragma: no cover - a dependency
        _fail(label, "reading meshes needs the trimesh package (pip install trimesh)")
    try:
        if p.stat().st_size == 0:
            _fail(label, "the file is empty")
        m = trimesh.load(str(p), force="mesh", process=False)
    except MeshError:
        raise
    except Exception as e:  # trimesh raises many kinds on a bad file
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        _fail(label, f"cannot read the mesh ({msg})")
    if isinstance(m, trimesh.Scene):  # an older trimesh without force="mesh" concatenation
        geoms = [g for g in m.dump() if isinstance(g, trimesh.Trimesh)]
        m = trimesh.util.concatenate(geoms) if geoms else trimesh.Trimesh()
    if not isinstance(m, trimesh.Trimesh):
        _fail(label, f"holds no triangle mesh (read as {type(m).__name__})")
    faces = np.asarray(m.faces, dtype=np.int64)
    verts = np.asarray(m.vertices, dtype=np.float64)
    uv = None
    vis_uv = getattr(getattr(m, "visual", None), "uv", None)
    if vis_uv is not None and len(vis_uv) == len(verts) and len(faces):
        uv = np.asarray(vis_uv, dtype=np.float64)[faces]
    return mesh_from_arrays(verts, faces, uv, name=p.stem, path=label)


def _load_usd(p: Path, label: str, prim_path: str | None) -> SourceMesh:
    try:
        from pxr import Usd, UsdGeom
    except ImportError:  # pragma: no cover - a dependency
        _fail(label, "reading USD needs usd-core (pip install usd-core)")
    try:
        stage = Usd.Stage.Open(str(p))
    except Exception as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        _fail(label, f"cannot open the USD stage ({msg})")
    if stage is None:
        _fail(label, "cannot open the USD stage")
    if prim_path is None:
        meshes = [q for q in stage.Traverse() if q.IsA(UsdGeom.Mesh)]
        if not meshes:
            _fail(label, "the stage has no UsdGeom.Mesh prim")
        if len(meshes) > 1:
            _log.info("%s: %d Mesh prims, using the first, %s", label, len(meshes), meshes[0].GetPath())
        prim = meshes[0]
    else:
        try:
            prim = stage.GetPrimAtPath(prim_path)
        except Exception:
            prim = None
        if prim is None or not prim.IsValid():
            _fail(label, f"no prim at {prim_path}")
        if not prim.IsA(UsdGeom.Mesh):
            _fail(label, f"prim {prim_path} is a {prim.GetTypeName() or 'typeless prim'}, not a Mesh")
    mesh = UsdGeom.Mesh(prim)
    where = f"{label} {prim.GetPath()}"
    t = Usd.TimeCode.Default()
    pts = mesh.GetPointsAttr().Get(t)
    counts = mesh.GetFaceVertexCountsAttr().Get(t)
    idx = mesh.GetFaceVertexIndicesAttr().Get(t)
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3) if pts is not None and len(pts) else np.zeros((0, 3))
    counts = np.asarray(counts, dtype=np.int64) if counts is not None else np.zeros(0, np.int64)
    idx = np.asarray(idx, dtype=np.int64) if idx is not None else np.zeros(0, np.int64)
    if len(counts) == 0 or len(idx) == 0:
        _fail(where, "the mesh is empty (no faces)")
    if counts.min() < 3 or counts.sum() != len(idx):
        _fail(where, "faceVertexCounts and faceVertexIndices do not agree")
    # fan triangulation: corner offsets (o, o + i, o + i + 1) of each polygon
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ntri = counts - 2
    poly = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    corners = np.stack([starts[poly], starts[poly] + k + 1, starts[poly] + k + 2], 1)  # into faceVertexIndices
    faces = idx[corners]
    if mesh.GetOrientationAttr().Get(t) == UsdGeom.Tokens.leftHanded:
        faces, corners = faces[:, [0, 2, 1]], corners[:, [0, 2, 1]]
    uv = _usd_uv(mesh, prim, len(pts), len(counts), len(idx), faces, corners, poly, t)
    m = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t), dtype=np.float64)  # row vectors
    if len(pts):
        pts = pts @ m[:3, :3] + m[3, :3]
    return mesh_from_arrays(pts, faces, uv, name=prim.GetName(), path=label)


def _usd_uv(mesh, prim, npts, nfaces, ncorners, faces, corners, poly, t):
    from pxr import UsdGeom

    api = UsdGeom.PrimvarsAPI(prim)
    for name in ("st", "UVs", "uv", "st0", "map1"):
        pv = api.GetPrimvar(name)
        if not pv or not pv.HasValue():
            continue
        vals = pv.ComputeFlattened(t)
        if vals is None or len(vals) == 0:
            continue
        vals = np.asarray(vals, dtype=np.float64)
        if vals.ndim != 2 or vals.shape[1] < 2:
            continue
        vals = vals[:, :2]
        interp = pv.GetInterpolation()
        if interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(vals) == npts:
            return vals[faces]
        if interp == UsdGeom.Tokens.faceVarying and len(vals) == ncorners:
            return vals[corners]
        if interp == UsdGeom.Tokens.uniform and len(vals) == nfaces:
            return np.repeat(vals[poly][:, None, :], 3, axis=1)
        if interp == UsdGeom.Tokens.constant:
            return np.broadcast_to(vals[0], (len(faces), 3, 2)).copy()
    return None
