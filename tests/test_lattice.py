"""The vectorised lattice builder against MODEL.md section 1 and the brute-force reference builder."""

import numpy as np
import pytest
import reference as ref

from warp_rheo.builder import FACE_NAMES, build_lattice, point_masses, surface_adjacency, tet_signed_volumes


@pytest.mark.parametrize("dims,counts", [((6, 6, 6), (216, 990, 625, 300)), ((2, 3, 4), (24, 75, 30, 44)),
                                         ((2, 2, 2), (8, 18, 5, 12))])
def test_lattice_counts(dims, counts):
    lat = build_lattice(dims, 0.6, (-1.0, 0.0, 0.0))
    assert tuple(lat.counts.values()) == counts


@pytest.mark.parametrize("dims", [(6, 6, 6), (2, 3, 4), (4, 3, 5)])
def test_lattice_matches_brute_force_reference(dims):
    lat = build_lattice(dims, 0.6, (-1.0, 0.0, 0.0))
    r = ref.build_lattice(*dims, 0.6, (-1.0, 0.0, 0.0))
    np.testing.assert_allclose(lat.points, r["points"], atol=1e-12)
    np.testing.assert_array_equal(lat.tets, r["tets"])  # same order, same vertex order
    assert np.array_equal(np.unique(lat.edges, axis=0), r["edges"])

    def canon(tris):  # rotate each triangle so its smallest index comes first: keeps the winding
        k = np.argmin(tris, axis=1)
        return np.stack([np.roll(t, -i) for t, i in zip(tris, k)])

    mine = {tuple(t): i for i, t in enumerate(canon(lat.tris))}
    theirs = canon(r["tris"])
    assert len(mine) == len(theirs)
    for j, t in enumerate(theirs):
        i = mine[tuple(t)]  # KeyError: missing triangle or opposite winding
        assert FACE_NAMES[lat.tri_face[i]] == r["tri_face"][j]
        # uv follow the corners: compare as corner -> uv maps
        uv_mine = {int(c): tuple(lat.tri_uv[i, k]) for k, c in enumerate(lat.tris[i])}
        uv_ref = {int(c): tuple(r["tri_uv"][j, k]) for k, c in enumerate(r["tris"][j])}
        for c in uv_mine:
            np.testing.assert_allclose(uv_mine[c], uv_ref[c], atol=1e-12)


def test_tets_negative_and_triangles_outward():
    lat = build_lattice((5, 4, 3), 0.5, (1.0, 2.0, 3.0))
    assert (tet_signed_volumes(lat.points, lat.tets) < 0).all()
    p = lat.points
    n = np.cross(p[lat.tris[:, 1]] - p[lat.tris[:, 0]], p[lat.tris[:, 2]] - p[lat.tris[:, 0]])
    axis = lat.tri_face // 2
    sign = np.where(lat.tri_face % 2 == 1, 1.0, -1.0)
    assert (n[np.arange(len(n)), axis] * sign > 0).all()
    np.testing.assert_allclose(0.5 * (p.min(0) + p.max(0)), (1.0, 2.0, 3.0))


def test_top_face_uv_follows_model():
    lat = build_lattice((6, 6, 6), 0.6, (-1.0, 0.0, 0.0))
    top = lat.tri_face == FACE_NAMES.index("+y")
    p = lat.points[lat.tris[top]]
    np.testing.assert_allclose(lat.tri_uv[top][..., 0], (p[..., 0] + 2.5) / 3.0, atol=1e-12)
    np.testing.assert_allclose(lat.tri_uv[top][..., 1], (p[..., 2] + 1.5) / 3.0, atol=1e-12)


def test_masses_equal_and_volume_lumped():
    lat = build_lattice((3, 3, 3), 1.0)
    eq = point_masses(lat, 27.0, "equal")
    np.testing.assert_allclose(eq, 1.0)
    lumped = point_masses(lat, 27.0, "volume")
    assert lumped.sum() == pytest.approx(27.0)
    np.testing.assert_allclose(lumped, ref.point_masses(lat.points, lat.tets, 27.0, "volume"), rtol=1e-12)
    # Lumping by tet volume over the 5-tet split is not 1:8 between a corner and an interior point, as
    # MODEL.md section 1 says: a point that is a central-tet vertex of a cell (even x+y+z) takes 5/24 of the
    # cell's volume, one that is the apex of a corner tet only 1/24. Corner (0,0,0): 5/24; centre (1,1,1): 8/24.
    corner, centre = 0, 13
    assert lumped[corner] / lumped[centre] == pytest.approx(5.0 / 8.0)


def test_surface_adjacency_is_closed_and_consistent():
    lat = build_lattice((4, 3, 5), 0.3)
    s = surface_adjacency(lat)
    # every surface edge is shared by exactly two triangles that both contain it
    for (i, j), (a, b) in zip(s["sedge"], s["sedge_tris"]):
        assert a != b and {i, j} <= set(lat.tris[a]) and {i, j} <= set(lat.tris[b])
    # Euler characteristic of a closed genus-0 surface: V - E + F = 2
    assert len(s["svert"]) - len(s["sedge"]) + len(lat.tris) == 2
