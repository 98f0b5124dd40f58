"""Mesh objects (warp_rheo.shapes, docs/shapes.md): loading and validation, voxelisation, the masked lattice,
snapping and uv. Small resolutions throughout; references in float64 NumPy."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")

from warp_rheo.builder import build_lattice, surface_adjacency, tet_signed_volumes  # noqa: E402
from warp_rheo.shapes import (  # noqa: E402
    MeshError,
    build_mesh_lattice,
    lattice_from_mask,
    load_mesh,
    mesh_from_arrays,
    voxelize,
)
from warp_rheo.shapes import lattice as shapes_lattice  # noqa: E402
from warp_rheo.shapes.voxel import (  # noqa: E402
    BAD_BLOCK,
    _block_codes,
    grid_for,
    inside_cells,
    largest_component,
    make_manifold,
)

ROOT = Path(__file__).resolve().parent.parent
MESHES = ROOT / "scenes" / "meshes"
EXAMPLES = {"organ": 0, "torus": 1, "pudding": 0}  # name: genus


def _tm(m, name="mesh"):
    return mesh_from_arrays(m.vertices, m.faces, name=name)


def winding_numbers(points, v, f):
    """Exact generalised winding numbers (float64, Van Oosterom & Strackee solid angles)."""
    a = v[f[:, 0]][None] - points[:, None]
    b = v[f[:, 1]][None] - points[:, None]
    c = v[f[:, 2]][None] - points[:, None]
    la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
    det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la
           + np.einsum("pfi,pfi->pf", c, a) * lb)
    return (2.0 * np.arctan2(det, den)).sum(1) / (4.0 * math.pi)


def cell_centres(h, counts, origin):
    cx, cy, cz = counts
    z, y, x = np.meshgrid(np.arange(cz), np.arange(cy), np.arange(cx), indexing="ij")
    return origin + (np.stack([x, y, z], -1).reshape(-1, 3) + 0.5) * h


# ---------------------------------------------------------------- voxeliser

def test_voxel_mask_matches_brute_force_winding_number():
    tor = _tm(trimesh.creation.torus(1.0, 0.45, major_sections=24, minor_sections=10), "torus")
    h, counts, origin, center = grid_for(tor, cells=14)
    got = inside_cells(tor, h, counts, origin, center)
    w = winding_numbers(cell_centres(h, counts, origin), tor.vertices, tor.faces)
    ref = (w >= 0.5).reshape(got.shape)
    assert np.all(np.abs(w - np.round(w)) < 1e-6)  # a closed mesh: 0 or 1 everywhere off the surface
    assert ref.sum() > 50 and (~ref).sum() > 50
    assert np.array_equal(got, ref)


def test_voxelised_sphere_volume_converges():
    """|V_voxels - V_mesh| / V_mesh falls with the cells across; the observed rate is about first order."""
    s = _tm(trimesh.creation.icosphere(subdivisions=4, radius=1.0), "sphere")
    ns = (8, 16, 32)
    err = []
    for n in ns:
        vox = voxelize(s, cells=n)
        err.append(abs(vox.volume - s.volume) / s.volume)
    assert err[0] > err[1] > err[2]
    assert err[2] < 0.01
    rate = -np.polyfit(np.log(ns), np.log(err), 1)[0]
    assert rate > 0.9
    assert abs(s.volume - 4.0 / 3.0 * math.pi) / (4.0 / 3.0 * math.pi) < 0.01  # the polyhedron is a sphere


def test_grid_spacing_rule_and_too_coarse():
    box = _tm(trimesh.creation.box(extents=(3.0, 1.8, 1.2)), "box")
    h, counts, origin, center = grid_for(box, spacing=0.6)
    assert counts == (5, 3, 2) and h == 0.6
    assert np.allclose(origin, [-1.5, -0.9, -0.6]) and np.allclose(center, 0)
    h, counts, _, _ = grid_for(box, cells=10)
    assert counts == (10, 6, 4) and h == pytest.approx(0.3)
    with pytest.raises(MeshError, match="box: a scale that makes fewer than 2 cells across"):
        voxelize(box, spacing=1.0)


def _is_vertex_manifold(lat) -> bool:
    """Every surface vertex's triangles form one fan (their opposite edges one cycle)."""
    tris = lat.tris
    link: dict[int, list[tuple[int, int]]] = {}
    for t in tris:
        for k in range(3):
            link.setdefault(int(t[k]), []).append((int(t[(k + 1) % 3]), int(t[(k + 2) % 3])))
    for edges in link.values():
        nxt = dict(edges)
        if len(nxt) != len(edges):
            return False
        start = edges[0][0]
        cur, steps = nxt[start], 1
        while cur != start and steps <= len(edges):
            cur, steps = nxt.get(cur, start), steps + 1
        if steps != len(edges):
            return False
    return True


def test_manifold_repair_edge_and_corner_joins():
    edge = np.zeros((3, 3, 3), bool)
    edge[1, 1, 1] = edge[1, 2, 2] = True  # two cells sharing only an edge
    corner = np.zeros((3, 3, 3), bool)
    corner[0, 0, 0] = corner[1, 1, 1] = True  # sharing only a vertex
    for m in (edge, corner):
        assert BAD_BLOCK[_block_codes(np.pad(m.astype(np.uint8), 1))].any()
        fixed, added = make_manifold(m)
        assert added > 0 and np.all(fixed >= m)
        assert not BAD_BLOCK[_block_codes(np.pad(fixed.astype(np.uint8), 1))].any()
        kept, dropped = largest_component(fixed)
        assert dropped == 0  # the repair joined the two cells through faces
        lat = lattice_from_mask(kept, 1.0, (0.0, 0.0, 0.0))
        surface_adjacency(lat)
        assert _is_vertex_manifold(lat)


def test_random_masks_give_closed_manifold_surfaces():
    rng = np.random.default_rng(7)
    for _ in range(6):
        m = rng.random((5, 6, 7)) < 0.55
        fixed, _ = make_manifold(m)
        kept, _ = largest_component(fixed)
        assert not BAD_BLOCK[_block_codes(np.pad(kept.astype(np.uint8), 1))].any()
        lat = lattice_from_mask(kept, 0.5, (0.0, 0.0, 0.0))
        surface_adjacency(lat)  # raises unless every surface edge is in exactly two triangles
        assert _is_vertex_manifold(lat)
        _check_lattice_against_tets(lat)


def test_no_cell_inside_is_refused():
    outer = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    inner = trimesh.creation.icosphere(subdivisions=3, radius=0.95)
    v = np.concatenate([outer.vertices, inner.vertices])
    f = np.concatenate([outer.faces, inner.faces[:, ::-1] + len(outer.vertices)])  # a hollow shell 0.05 m thick
    shell = mesh_from_arrays(v, f, name="shell")
    assert shell.volume == pytest.approx(4 / 3 * math.pi * (1 - 0.95**3), rel=0.02)
    with pytest.raises(MeshError, match="shell: no cell centre lies inside the mesh"):
        voxelize(shell, cells=4)
    vox = voxelize(shell, cells=40)  # fine enough: a hollow ball, its cavity a second closed surface
    lat = lattice_from_mask(vox.mask, vox.spacing, vox.origin)
    adj = surface_adjacency(lat)
    assert len(adj["svert"]) - len(adj["sedge"]) + len(lat.tris) == 4  # two spheres


def test_largest_component_is_face_connected():
    m = np.zeros((4, 4, 8), bool)
    m[1:3, 1:3, 0:3] = True  # 12 cells
    m[1:3, 1:3, 4:8] = True  # 16 cells, apart
    kept, dropped = largest_component(m)
    assert dropped == 12 and kept.sum() == 16 and kept[1, 1, 5]


# ---------------------------------------------------------------- the masked lattice

FIELDS = ("points", "edges", "tets", "tris", "tri_face", "tri_uv")


@pytest.mark.parametrize("dims", [(6, 6, 6), (2, 2, 2), (4, 3, 5)])
def test_full_mask_is_the_box_lattice_on_both_paths(dims):
    h, center = 0.6, np.array([-1.0, 0.25, 0.5])
    ref = build_lattice(dims, h, center)
    mask = np.ones((dims[2] - 1, dims[1] - 1, dims[0] - 1), bool)
    offset = shapes_lattice._grid_offset(dims, h, center)
    for lat in (lattice_from_mask(mask, h, offset, center=center), shapes_lattice._masked_lattice(mask, h, offset, {})):
        for name in FIELDS:
            a, b = getattr(ref, name), getattr(lat, name)
            assert a.dtype == b.dtype and np.array_equal(a, b), name
        assert lat.dims == ref.dims


def _check_lattice_against_tets(lat):
    """The masked lattice against its own tets: edges = the tets' edges, surface = the tet faces used once (same
    orientation as the tet gives them, outward), tets negative like the builder's, points all used."""
    P, T = lat.points, lat.tets.astype(np.int64)
    vol = tet_signed_volumes(P, T)
    assert np.all(vol < 0) and np.allclose(np.abs(vol).sum(), lat.cell_mask.sum() * lat.spacing**3)
    assert np.array_equal(np.unique(T), np.arange(len(P)))
    e = np.sort(np.concatenate([T[:, [i, j]] for i in range(4) for j in range(i + 1, 4)]), 1)
    e = np.unique(e, axis=0)
    got = np.sort(lat.edges, 1)
    assert np.all(lat.edges[:, 0] < lat.edges[:, 1])
    assert len(np.unique(got, axis=0)) == len(got)
    assert np.array_equal(np.unique(got, axis=0), e)
    # tet faces wound outward from the tet (away from the opposite vertex), used once = the surface
    faces = []
    for k in range(4):
        f = np.delete(T, k, axis=1)
        n = np.cross(P[f[:, 1]] - P[f[:, 0]], P[f[:, 2]] - P[f[:, 0]])
        out = np.einsum("ij,ij->i", n, P[f[:, 0]] - P[T[:, k]]) > 0
        faces.append(np.where(out[:, None], f, f[:, [0, 2, 1]]))
    faces = np.concatenate(faces)
    key = np.sort(faces, 1)
    uniq, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = faces[cnt[inv.ravel()] == 1]

    def canon(t):
        t = np.asarray(t)
        r = np.argmin(t, 1)
        return {tuple(np.roll(row, -k)) for row, k in zip(t, r)}

    assert canon(lat.tris) == canon(boundary)  # same triangles, same (outward) winding
    # tri_face: the normal's axis and sign
    n = np.cross(P[lat.tris[:, 1]] - P[lat.tris[:, 0]], P[lat.tris[:, 2]] - P[lat.tris[:, 0]])
    axis = np.abs(n).argmax(1)
    assert np.array_equal(lat.tri_face, (2 * axis + (n[np.arange(len(n)), axis] > 0)).astype(np.int8))


def test_masked_lattice_matches_its_tets_and_box_sets():
    s = _tm(trimesh.creation.torus(1.0, 0.4, major_sections=32, minor_sections=12), "torus")
    vox = voxelize(s, cells=10)
    lat = lattice_from_mask(vox.mask, vox.spacing, vox.origin, center=vox.center)
    _check_lattice_against_tets(lat)
    # the same sets as the box lattice over the grid, filtered to the active cells
    box = build_lattice(vox.dims, vox.spacing, vox.center)
    active = np.repeat(vox.mask.ravel(), 5)
    ref_tets = box.tets[active]
    assert np.array_equal(lat.grid_index[lat.tets], ref_tets)  # same tets in the same order
    assert np.array_equal(lat.points, box.points[lat.grid_index])


# ---------------------------------------------------------------- generated examples

def test_generated_meshes_are_deterministic(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_meshes", ROOT / "tools" / "make_meshes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(["--out", str(tmp_path)])
    for name in EXAMPLES:
        new = (tmp_path / f"{name}.obj").read_bytes()
        assert new == (MESHES / f"{name}.obj").read_bytes(), name
        assert len(new) < 300_000


@pytest.mark.parametrize("name", sorted(EXAMPLES))
@pytest.mark.parametrize("snap", [False, True])
def test_example_objects_closed_outward_genus(name, snap):
    m = load_mesh(MESHES / f"{name}.obj")
    ext = m.bounds[1] - m.bounds[0]
    assert 2.0 <= ext.max() <= 3.0 and m.uv is not None and m.volume > 0
    genus = EXAMPLES[name]
    V_, E_, F_ = len(m.vertices), len(m.faces) * 3 // 2, len(m.faces)
    assert V_ - E_ + F_ == 2 - 2 * genus  # the source mesh's own genus
    lat = build_mesh_lattice(m, cells=14, snap=snap)
    adj = surface_adjacency(lat)
    chi = len(adj["svert"]) - len(adj["sedge"]) + len(lat.tris)
    assert chi == 2 - 2 * genus
    assert _is_vertex_manifold(lat)
    P, T = lat.points, lat.tris
    vol = tet_signed_volumes(P, lat.tets)
    assert np.all(vol < -1e-3 * lat.spacing**3)
    surf = np.einsum("ij,ij->i", P[T[:, 0]], np.cross(P[T[:, 1]], P[T[:, 2]])).sum() / 6.0
    assert surf > 0 and surf == pytest.approx(-vol.sum(), rel=1e-9)  # the surface encloses exactly the tets
    if not snap:
        # each triangle's normal leaves the object: a step along it from the centroid lands in an inactive cell
        c = P[T].mean(1)
        n = np.cross(P[T[:, 1]] - P[T[:, 0]], P[T[:, 2]] - P[T[:, 0]])
        n /= np.linalg.norm(n, axis=1)[:, None]
        pad = np.pad(lat.cell_mask, 1)
        for sign, want in ((1.0, False), (-1.0, True)):
            q = c + sign * 0.5 * lat.spacing * n
            ijk = np.floor((q - lat.origin) / lat.spacing).astype(int) + 1
            assert np.all(pad[ijk[:, 2], ijk[:, 1], ijk[:, 0]] == want)
    else:
        assert lat.snap["moved"] > 0
        # the snapped surface faces the way the source does: every triangle's normal against the source face's
        # normal at its centroid's closest point
        from warp_rheo.shapes.lattice import closest_points

        _, f, _ = closest_points(m, P[T].mean(1))
        src = np.cross(m.vertices[m.faces[f, 1]] - m.vertices[m.faces[f, 0]],
                       m.vertices[m.faces[f, 2]] - m.vertices[m.faces[f, 0]])
        n = np.cross(P[T[:, 1]] - P[T[:, 0]], P[T[:, 2]] - P[T[:, 0]])
        assert np.all(np.einsum("ij,ij->i", n, src) > 0)
    assert np.all(np.isfinite(lat.tri_uv)) and lat.tri_uv.min() >= -1e-9 and lat.tri_uv.max() <= 1 + 1e-9


# ---------------------------------------------------------------- box as a mesh

@pytest.mark.parametrize("snap", [False, True])
@pytest.mark.parametrize("by", ["spacing", "cells"])
def test_box_mesh_is_the_box_lattice(snap, by):
    dims, h, center = (6, 6, 6), 0.6, np.array([-1.0, 0.0, 0.0])
    box = trimesh.creation.box(extents=(np.array(dims) - 1) * h)
    box.apply_translation(center)
    m = mesh_from_arrays(box.vertices, box.faces, name="box")
    kw = {"spacing": h} if by == "spacing" else {"cells": 5}
    lat = build_mesh_lattice(m, snap=snap, **kw)
    ref = build_lattice(dims, h, center)
    for name in FIELDS:
        a, b = getattr(ref, name), getattr(lat, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    if snap:
        assert lat.snap["moved"] == 0


def test_box_mesh_not_cubic():
    dims, h = (4, 3, 5), 0.5
    box = trimesh.creation.box(extents=(np.array(dims) - 1) * h)
    lat = build_mesh_lattice(_tm(box, "box"), spacing=h)
    ref = build_lattice(dims, h, (0.0, 0.0, 0.0))
    for name in FIELDS:
        assert np.array_equal(getattr(ref, name), getattr(lat, name)), name


# ---------------------------------------------------------------- snapping and uv

def test_snapped_sphere_points_on_the_surface():
    R = 1.0
    s = _tm(trimesh.creation.icosphere(subdivisions=4, radius=R), "sphere")
    lat = build_mesh_lattice(s, cells=10)
    sv = lat.surface_points
    closest, _, _ = shapes_lattice.closest_points(s, lat.points[sv])
    d = np.linalg.norm(closest - lat.points[sv], axis=1)
    assert lat.snap["moved"] == len(sv) - int((d == 0).sum()) or lat.snap["moved"] > 0.9 * len(sv)
    on = d < 1e-9
    assert on.sum() >= len(sv) - lat.snap["relaxed"]
    inner = np.setdiff1d(np.arange(lat.point_count), sv)  # interior points stay on the grid
    g = lat.grid_index[inner]
    nx, ny, _ = lat.grid_dims
    grid = lat.origin + np.stack([g % nx, g // nx % ny, g // (nx * ny)], 1) * lat.spacing
    assert np.allclose(lat.points[inner], grid, atol=1e-12)
    vol = tet_signed_volumes(lat.points, lat.tets)
    assert np.all(vol < -1e-3 * lat.spacing**3)
    # a strict snap refuses where a relaxation was needed
    if lat.snap["relaxed"]:
        with pytest.raises(MeshError, match="sphere: snapping the surface onto the mesh would invert or flatten"):
            build_mesh_lattice(s, cells=10, snap="strict")


def test_closest_points_float64():
    box = _tm(trimesh.creation.box(extents=(2.0, 2.0, 2.0)), "box")
    p = np.array([[3.0, 0.2, 0.1], [0.5, 0.5, 0.9], [2.0, 2.0, 2.0], [1.0, 0.3, -0.4]])
    c, face, bary = shapes_lattice.closest_points(box, p)
    ref = np.array([[1.0, 0.2, 0.1], [0.5, 0.5, 1.0], [1.0, 1.0, 1.0], [1.0, 0.3, -0.4]])
    assert np.allclose(c, ref, atol=1e-14)
    assert np.allclose(np.einsum("pk,pki->pi", bary, box.vertices[box.faces[face]]), c, atol=1e-14)


def test_uv_from_source_mesh():
    """A sphere whose uv is a linear function of position: every lattice corner's uv is that function at its
    (snapped) point."""
    s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    v = s.vertices

    def f(x):
        return np.stack([0.5 + 0.3 * x[..., 0] - 0.1 * x[..., 2], 0.5 + 0.4 * x[..., 1]], -1)

    m = mesh_from_arrays(v, s.faces, uv=f(v[s.faces]), name="uvsphere")
    lat = build_mesh_lattice(m, cells=8)
    want = f(lat.points[lat.tris])
    sv = lat.surface_points
    closest, _, _ = shapes_lattice.closest_points(m, lat.points[sv])
    cp = np.zeros_like(lat.points)
    cp[sv] = closest
    assert np.allclose(lat.tri_uv, f(cp[lat.tris]), atol=1e-9)
    moved = np.linalg.norm(cp[lat.tris] - lat.points[lat.tris], axis=-1) < 1e-9
    assert np.allclose(lat.tri_uv[moved], want[moved], atol=1e-9)


# ---------------------------------------------------------------- files and bad input

def _write_obj(path, v, f):
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in v]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_file_formats_round_trip(tmp_path):
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    ref = _tm(box)
    for ext in ("obj", "stl", "ply", "glb"):
        p = tmp_path / f"b.{ext}"
        box.export(p)
        m = load_mesh(p)
        assert len(m.faces) == 12 and len(m.vertices) == 8
        assert m.volume == pytest.approx(6.0) and np.allclose(m.bounds, ref.bounds)


def test_glb_scene_is_concatenated_with_transforms(tmp_path):
    a = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="a", transform=trimesh.transformations.translation_matrix([-2.0, 0, 0]))
    scene.add_geometry(b, node_name="b", transform=trimesh.transformations.translation_matrix([2.0, 0, 0]))
    p = tmp_path / "two.glb"
    scene.export(p)
    m = load_mesh(p)
    assert len(m.faces) == len(a.faces) + len(b.faces)
    assert m.bounds[0][0] == pytest.approx(-2.5) and m.bounds[1][0] == pytest.approx(2.5)
    assert m.volume == pytest.approx(a.volume + b.volume)
    vox = voxelize(m, spacing=0.25)
    assert vox.removed > 0 and vox.volume == pytest.approx(1.0)  # the larger piece, the box, is kept


def test_inward_mesh_is_turned_outward(tmp_path):
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    p = _write_obj(tmp_path / "inward.obj", box.vertices, box.faces[:, ::-1])
    m = load_mesh(p)
    assert m.volume == pytest.approx(1.0)


def test_transformed_order():
    box = _tm(trimesh.creation.box(extents=(1.0, 2.0, 3.0)))
    m = box.transformed(scale=(2.0, 1.0, 1.0), rotate=(90.0, 90.0, 0.0), translate=(0.0, 0.0, 5.0))
    # scale x by 2 -> 2 x 2 x 3; Rx(90): y -> z, z -> -y -> 2 x 3 x 2; Ry(90): x -> -z, z -> x -> 2 x 3 x 2
    assert np.allclose(m.bounds[1] - m.bounds[0], [2.0, 3.0, 2.0])
    assert np.allclose(0.5 * (m.bounds[0] + m.bounds[1]), [0, 0, 5])
    p = _tm(trimesh.creation.box(extents=(1.0, 1.0, 1.0)).apply_translation([3.0, 0, 0]))
    q = p.transformed(rotate=(90.0, 90.0, 0.0))
    assert np.allclose(0.5 * (q.bounds[0] + q.bounds[1]), [0.0, 0.0, -3.0])  # (1,0,0) -Rx-> same -Ry-> (0,0,-1)
    assert q.volume == pytest.approx(1.0)
    mirrored = p.transformed(scale=(-1.0, 1.0, 1.0))
    assert mirrored.volume == pytest.approx(1.0)  # still outward


def _usd_cube(path, prim_type="Mesh", with_uv=True):
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.Xform.Define(stage, "/World")
    x = UsdGeom.Xform.Define(stage, "/World/Obj")
    x.AddTranslateOp().Set(Gf.Vec3d(1.0, 2.0, 3.0))
    x.AddScaleOp().Set(Gf.Vec3f(2.0, 2.0, 2.0))
    if prim_type == "Mesh":
        mesh = UsdGeom.Mesh.Define(stage, "/World/Obj/Cube")
        pts = [(-0.5, -0.5, -0.5), (0.5, -0.5, -0.5), (0.5, 0.5, -0.5), (-0.5, 0.5, -0.5),
               (-0.5, -0.5, 0.5), (0.5, -0.5, 0.5), (0.5, 0.5, 0.5), (-0.5, 0.5, 0.5)]
        quads = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (2, 3, 7, 6), (1, 2, 6, 5), (0, 4, 7, 3)]
        mesh.CreatePointsAttr(pts)
        mesh.CreateFaceVertexCountsAttr([4] * 6)
        mesh.CreateFaceVertexIndicesAttr([i for q in quads for i in q])
        if with_uv:
            st = UsdGeom.PrimvarsAPI(mesh.GetPrim()).CreatePrimvar(
                "st", __import__("pxr").Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
            st.Set([(0, 0), (1, 0), (1, 1), (0, 1)] * 6)
    else:
        UsdGeom.Cube.Define(stage, "/World/Obj/Cube")
    stage.GetRootLayer().Save()
    return path


def test_usd_mesh_prim(tmp_path):
    p = _usd_cube(tmp_path / "cube.usda")
    m = load_mesh(p)
    assert len(m.faces) == 12 and m.volume == pytest.approx(8.0)  # scaled 2x
    assert np.allclose(m.bounds, [[0.0, 1.0, 2.0], [2.0, 3.0, 4.0]])  # translated
    assert m.uv is not None and m.uv.shape == (12, 3, 2) and set(np.unique(m.uv)) <= {0.0, 1.0}
    m2 = load_mesh(p, prim="/World/Obj/Cube")
    assert np.array_equal(m.vertices, m2.vertices)
    lat = build_mesh_lattice(m, cells=4)
    assert lat.tri_uv.min() >= 0 and lat.tri_uv.max() <= 1


def test_usd_polygons_fanned_with_vertex_uv_and_left_handed(tmp_path, caplog):
    import logging

    from pxr import Sdf, Usd, UsdGeom

    caplog.set_level(logging.INFO, logger="warp_rheo")

    k = 5  # a pentagonal prism: two pentagons and five quads
    ang = 2 * math.pi * np.arange(k) / k
    ring = np.stack([np.cos(ang), np.sin(ang)], 1)
    pts = [(x, y, 0.0) for x, y in ring] + [(x, y, 1.0) for x, y in ring]
    polys = [list(range(k))[::-1], list(range(k, 2 * k))]
    polys += [[i, (i + 1) % k, k + (i + 1) % k, k + i] for i in range(k)]
    for left in (False, True):
        path = tmp_path / f"prism{int(left)}.usda"
        stage = Usd.Stage.CreateNew(str(path))
        mesh = UsdGeom.Mesh.Define(stage, "/Prism")
        mesh.CreatePointsAttr(pts)
        mesh.CreateFaceVertexCountsAttr([len(q) for q in polys])
        wound = [q[::-1] for q in polys] if left else polys  # left-handed: the same faces listed clockwise
        mesh.CreateFaceVertexIndicesAttr([i for q in wound for i in q])
        if left:
            mesh.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
        st = UsdGeom.PrimvarsAPI(mesh.GetPrim()).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                               UsdGeom.Tokens.vertex)
        st.Set([(0.5 + 0.5 * p[0], p[2]) for p in pts])
        stage.GetRootLayer().Save()
        caplog.clear()
        m = load_mesh(path)
        assert "wound inward" not in caplog.text  # the orientation attribute was read, not guessed
        assert len(m.faces) == 2 * (k - 2) + 2 * k
        area = 0.5 * k * math.sin(2 * math.pi / k)
        assert m.volume == pytest.approx(area)
        # the uv of every corner is the primvar of its vertex
        corner = m.vertices[m.faces]
        assert np.allclose(m.uv, np.stack([0.5 + 0.5 * corner[..., 0], corner[..., 2]], -1), atol=1e-6)


def _box_parts():
    b = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(b.vertices), np.asarray(b.faces)


def _bad_inputs(tmp_path):
    v, f = _box_parts()
    cases = {}
    cases["missing.obj"] = (tmp_path / "missing.obj", None, "no such file")
    (tmp_path / "empty.obj").write_text("")
    cases["empty.obj"] = (tmp_path / "empty.obj", None, "empty")
    (tmp_path / "nofaces.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    cases["nofaces.obj"] = (tmp_path / "nofaces.obj", None, "")
    vn = v.copy()
    vn[3, 1] = np.nan
    cases["nan.obj"] = (_write_obj(tmp_path / "nan.obj", vn, f), None, "NaN")
    cases["open.obj"] = (_write_obj(tmp_path / "open.obj", v, f[:-1]), None, "not watertight")
    fl = f.copy()
    fl[0] = fl[0, ::-1]
    cases["flipped.obj"] = (_write_obj(tmp_path / "flipped.obj", v, fl), None, "not a closed 2-manifold")
    # two cubes sharing one edge: four triangles on that edge
    v2 = np.concatenate([v, v + [1.0, 1.0, 0.0]])
    f2 = np.concatenate([f, f + 8])
    cases["bowtie.obj"] = (_write_obj(tmp_path / "bowtie.obj", v2, f2), None, "not a closed 2-manifold")
    flat_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)  # a flat tetrahedron
    flat_f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    cases["flat.obj"] = (_write_obj(tmp_path / "flat.obj", flat_v, flat_f), None, "zero volume")
    (tmp_path / "junk.stl").write_bytes(b"\x00\x01garbage" * 3)
    cases["junk.stl"] = (tmp_path / "junk.stl", None, "")
    usd = _usd_cube(tmp_path / "cube.usda")
    cases["cube.usda:prim"] = (usd, "/World/Nope", "no prim at /World/Nope")
    cases["cube.usda:xform"] = (usd, "/World/Obj", "prim /World/Obj is a Xform, not a Mesh")
    cases["shape.usda"] = (_usd_cube(tmp_path / "shape.usda", prim_type="Cube"), None, "no UsdGeom.Mesh prim")
    cases["shape.usda:cube"] = (tmp_path / "shape.usda", "/World/Obj/Cube", "is a Cube, not a Mesh")
    return cases


def test_bad_files_give_one_line_mesh_errors(tmp_path):
    for key, (path, prim, words) in _bad_inputs(tmp_path).items():
        with pytest.raises(MeshError) as e:
            load_mesh(path, prim=prim)
        msg = str(e.value)
        assert msg.startswith(str(path) + ": ") and "\n" not in msg, (key, msg)
        assert words in msg, (key, msg)


def test_bad_resolutions(tmp_path):
    v, f = _box_parts()
    p = _write_obj(tmp_path / "cube.obj", v, f)
    m = load_mesh(p)
    with pytest.raises(MeshError, match=r"cube\.obj: a scale that makes fewer than 2 cells across"):
        build_mesh_lattice(m, spacing=0.7)
    with pytest.raises(MeshError, match=r"cube\.obj: .* needs about .* of memory, more than the 1000 B available"):
        voxelize(m, cells=8, available={"host": 1000})
    with pytest.raises(MeshError, match=r"cube\.obj: .*lattice of 512 active cells.* more than the"):
        voxelize(m, cells=8, available={"host": 60_000})
    from warp_rheo.shapes.voxel import _check_memory, estimate_cell_bytes

    with pytest.raises(MeshError, match=r"cube\.obj: a lattice of 512 active cells .* of memory on cuda:0, more than"):
        _check_memory("cube.obj", 512, 512, 0.125, "cuda:0", {"host": 10**12, "device": 1000})
    host_cpu, dev_cpu = estimate_cell_bytes("cpu")
    host_gpu, dev_gpu = estimate_cell_bytes("cuda:0")
    assert dev_cpu == 0 and host_cpu > host_gpu > 0 and dev_gpu > 0
    with pytest.raises(MeshError, match=r"cube\.obj: give either a spacing or a number of cells"):
        voxelize(m)
    with pytest.raises(MeshError, match=r"cube\.obj: spacing = -1"):
        voxelize(m, spacing=-1)
    with pytest.raises(MeshError, match="scale"):
        m.transformed(scale=0.0)


# ---------------------------------------------------------------- devices

def test_cpu_and_cuda_voxelisation_agree():
    from warp_rheo._warp import wp

    if not wp.is_cuda_available():
        pytest.skip("no CUDA device")
    m = load_mesh(MESHES / "organ.obj")
    a = voxelize(m, cells=24, device="cpu")
    b = voxelize(m, cells=24, device="cuda:0")
    assert np.array_equal(a.mask, b.mask)
    la = build_mesh_lattice(m, voxels=a, device="cpu")
    lb = build_mesh_lattice(m, voxels=b, device="cuda:0")
    assert np.allclose(la.points, lb.points, atol=1e-12) and np.allclose(la.tri_uv, lb.tri_uv, atol=1e-12)
