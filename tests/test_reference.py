"""Checks of the float64 reference (tests/reference.py) against closed forms and MODEL.md's statements."""

import time
from pathlib import Path

import numpy as np
import pytest

try:
    from . import reference as ref
except ImportError:  # tests/ is not a package: pytest puts it on sys.path
    import reference as ref

SCENE = Path(__file__).resolve().parent.parent / "scenes" / "paper_sphere_drop.toml"
H = 0.6
CENTER = (-1.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def lattice():
    return ref.build_lattice(6, 6, 6, H, CENTER)


@pytest.fixture(scope="module")
def slope_images():
    return ref.paper_slope_images()


# --------------------------------------------------------------------------------------------
# section 1: lattice
# --------------------------------------------------------------------------------------------


def expected_counts(nx, ny, nz):
    cells = (nx - 1) * (ny - 1) * (nz - 1)
    cell_edges = (nx - 1) * ny * nz + nx * (ny - 1) * nz + nx * ny * (nz - 1)
    face_diagonals = nx * (ny - 1) * (nz - 1) + (nx - 1) * ny * (nz - 1) + (nx - 1) * (ny - 1) * nz
    squares = (nx - 1) * (ny - 1) + (ny - 1) * (nz - 1) + (nx - 1) * (nz - 1)
    return nx * ny * nz, cell_edges + face_diagonals, 5 * cells, 4 * squares


@pytest.mark.parametrize("dims,counts", [((6, 6, 6), (216, 990, 625, 300)), ((2, 3, 4), (24, 75, 30, 44))])
def test_lattice_counts(dims, counts):
    lat = ref.build_lattice(*dims, H, CENTER)
    got = (len(lat["points"]), len(lat["edges"]), len(lat["tets"]), len(lat["tris"]))
    assert got == counts == expected_counts(*dims)
    # Euler characteristic of a ball: V - E + F - T = 1 with F all distinct tet faces.
    all_faces = (4 * got[2] + got[3]) // 2
    assert got[0] - got[1] + all_faces - got[2] == 1


def test_lattice_points_index_and_centre():
    nx, ny, nz = 2, 3, 4
    lat = ref.build_lattice(nx, ny, nz, H, CENTER)
    pts = lat["points"]
    np.testing.assert_allclose(0.5 * (pts.min(0) + pts.max(0)), CENTER, atol=1e-12)
    for x, y, z in [(0, 0, 0), (1, 2, 3), (1, 0, 2), (0, 2, 1)]:
        idx = (z * ny + y) * nx + x
        np.testing.assert_allclose(pts[idx] - pts[0], (x * H, y * H, z * H), atol=1e-12)


def test_lattice_tet_order_follows_model(lattice):
    nx = ny = 6

    def p(x, y, z):
        return (z * ny + y) * nx + x

    def corners(x, y, z):
        return (p(x, y, z), p(x + 1, y, z), p(x + 1, y, z + 1), p(x, y, z + 1), p(x, y + 1, z), p(x + 1, y + 1, z),
                p(x + 1, y + 1, z + 1), p(x, y + 1, z + 1))

    v = corners(0, 0, 0)  # even cell
    even = [(v[1], v[2], v[5], v[0]), (v[3], v[0], v[7], v[2]), (v[4], v[7], v[0], v[5]), (v[6], v[5], v[2], v[7]),
            (v[5], v[2], v[7], v[0])]
    assert lattice["tets"][:5].tolist() == [list(t) for t in even]
    v = corners(1, 0, 0)  # odd cell, the second one (x fastest)
    odd = [(v[0], v[1], v[4], v[3]), (v[2], v[3], v[6], v[1]), (v[5], v[4], v[1], v[6]), (v[7], v[6], v[3], v[4]),
           (v[4], v[1], v[6], v[3])]
    assert lattice["tets"][5:10].tolist() == [list(t) for t in odd]
    v = corners(0, 1, 0)  # cell index 5 (after x = 0..4): odd
    assert lattice["tets"][25].tolist() == [v[0], v[1], v[4], v[3]]


@pytest.mark.parametrize("dims", [(6, 6, 6), (2, 3, 4)])
def test_every_tet_has_negative_volume_and_they_fill_the_box(dims):
    lat = ref.build_lattice(*dims, H, CENTER)
    vol = ref.tet_volumes(lat["points"], lat["tets"])
    assert np.all(vol < 0.0)
    box = np.prod([(n - 1) * H for n in dims])
    assert abs(-vol.sum() - box) < 1e-9 * box
    np.testing.assert_allclose(np.unique(np.round(-vol / H ** 3, 9)), [1 / 6, 1 / 3])  # 4 corner tets, 1 central


def test_edges_are_cell_edges_and_face_diagonals(lattice):
    e = lattice["edges"]
    assert np.all(e[:, 0] < e[:, 1])
    assert len(np.unique(e, axis=0)) == len(e)
    assert np.array_equal(e, e[np.lexsort((e[:, 1], e[:, 0]))])
    lengths = np.linalg.norm(lattice["points"][e[:, 1]] - lattice["points"][e[:, 0]], axis=1)
    n_cell = np.sum(np.isclose(lengths, H))
    n_diag = np.sum(np.isclose(lengths, H * np.sqrt(2.0)))
    assert (n_cell, n_diag) == (540, 450)  # no body diagonals


@pytest.mark.parametrize("dims", [(6, 6, 6), (2, 3, 4)])
def test_surface_is_closed_and_wound_outward(dims):
    lat = ref.build_lattice(*dims, H, CENTER)
    pts, tris = lat["points"], lat["tris"]
    a, b, c = (pts[tris[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    for face, (axis, sign) in ref.FACE_AXES.items():
        sel = lat["tri_face"] == face
        others = [k for k in range(3) if k != axis]
        assert sel.sum() == 2 * (dims[others[0]] - 1) * (dims[others[1]] - 1)
        expected = np.zeros(3)
        expected[axis] = sign * 0.5 * H * H * 2.0  # |n| = twice the area of half a square
        np.testing.assert_allclose(n[sel], np.broadcast_to(expected, n[sel].shape), atol=1e-12)
    # Every directed edge once: a closed, consistently oriented surface.
    directed = {(int(t[k]), int(t[(k + 1) % 3])) for t in tris for k in range(3)}
    assert len(directed) == 3 * len(tris)
    assert all((j, i) in directed for i, j in directed)
    # Divergence theorem with outward normals gives +volume.
    vol = np.sum(np.einsum("ij,ij->i", (a + b + c) / 3.0, n)) / 6.0
    assert vol == pytest.approx(np.prod([(k - 1) * H for k in dims]), rel=1e-12)


def test_texture_coordinates(lattice):
    pts, tris, uv = lattice["points"], lattice["tris"], lattice["tri_uv"]
    assert uv.min() == 0.0 and uv.max() == 1.0
    lo, ext = pts.min(0), pts.max(0) - pts.min(0)
    for face in ref.FACE_AXES:
        sel = lattice["tri_face"] == face
        ua, va = ref.FACE_UV_AXES[face[1]]
        q = pts[tris[sel]]
        np.testing.assert_allclose(uv[sel, :, 0], (q[..., ua] - lo[ua]) / ext[ua], atol=1e-12)
        np.testing.assert_allclose(uv[sel, :, 1], (q[..., va] - lo[va]) / ext[va], atol=1e-12)
        d1, d2 = uv[sel, 1] - uv[sel, 0], uv[sel, 2] - uv[sel, 0]
        assert np.sum(0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])) == pytest.approx(1.0)
    top = lattice["tri_face"] == "+y"
    q = pts[tris[top]]
    np.testing.assert_allclose(uv[top, :, 0], (q[..., 0] + 2.5) / 3.0, atol=1e-12)  # the paper: x in [-2.5, 0.5]
    np.testing.assert_allclose(uv[top, :, 1], (q[..., 2] + 1.5) / 3.0, atol=1e-12)


def test_point_masses(lattice):
    pts, tets = lattice["points"], lattice["tets"]
    m = ref.point_masses(pts, tets, 100.0)
    np.testing.assert_allclose(m, 100.0 / 216)
    mv = ref.point_masses(pts, tets, 100.0, "volume")
    assert mv.sum() == pytest.approx(100.0)
    g = lattice["grid"]
    corner = np.all((g == 0) | (g == 5), axis=1)
    interior = np.all((g > 0) & (g < 5), axis=1)
    assert mv[corner].mean() / mv[interior].mean() == pytest.approx(1.0 / 8.0)
    with pytest.raises(ValueError):
        ref.point_masses(pts, tets, 100.0, "bogus")


# --------------------------------------------------------------------------------------------
# section 5 step 3 and section 8: textures
# --------------------------------------------------------------------------------------------


def test_sample_bilinear_texel_centres_orientation_and_clamp():
    img = np.arange(12, dtype=np.uint8).reshape(3, 4) * 10  # row 0 is the top of the image (v near 1)
    h, w = img.shape
    for i in range(h):
        for j in range(w):
            assert ref.sample_bilinear(img, (j + 0.5) / w, 1.0 - (i + 0.5) / h) == pytest.approx(img[i, j])
    assert ref.sample_bilinear(img, 0.0, 0.0) == img[-1, 0]  # bottom-left corner, clamped
    assert ref.sample_bilinear(img, 1.0, 1.0) == img[0, -1]
    assert ref.sample_bilinear(img, -3.0, 7.0) == img[0, 0]
    # Half way between texel centres (0, 0), (0, 1), (1, 0), (1, 1).
    mid = ref.sample_bilinear(img, 1.0 / w, 1.0 - 1.0 / h)
    assert mid == pytest.approx(img[:2, :2].astype(float).mean())
    # A quarter of the way along u between columns 1 and 2 of row 2.
    assert ref.sample_bilinear(img, 1.75 / w, 0.5 / h) == pytest.approx(0.75 * img[2, 1] + 0.25 * img[2, 2])
    rgb = np.stack([img, 255 - img, np.full_like(img, 7)], axis=-1)
    np.testing.assert_allclose(ref.sample_bilinear(rgb, 1.0 / w, 1.0 - 1.0 / h),
                               [mid, 255.0 - mid, 7.0])
    uu = np.array([[0.125, 0.375], [0.625, 0.875]])
    vv = np.full_like(uu, 0.5)
    out = ref.sample_bilinear(img, uu, vv)
    assert out.shape == (2, 2)
    assert ref.sample_bilinear(rgb, uu, vv).shape == (2, 2, 3)
    np.testing.assert_allclose(out.ravel(), img[1].astype(float))


def test_paper_slope_images(slope_images):
    height, normal = slope_images
    assert height.shape == (256, 256) and height.dtype == np.uint8
    assert normal.shape == (256, 256, 3) and normal.dtype == np.uint8
    i, j = np.unravel_index(np.argmin(height), height.shape)
    assert abs((j + 0.5) / 256 - 0.35) < 0.01 and abs(1.0 - (i + 0.5) / 256 - 0.45) < 0.01
    assert height[i, j] == 0 and height[0, 0] == 255
    assert normal[i, j, 2] == 255 and abs(int(normal[i, j, 0]) - 128) <= 1 and abs(int(normal[i, j, 1]) - 128) <= 6
    # Where the sphere lands (u = 0.27, v = 0.5) the surface slopes down towards +u and -v.
    nt = ref.decode_normal(ref.sample_bilinear(normal, 0.27, 0.5))
    g = np.exp(-((0.27 - 0.35) ** 2 + (0.5 - 0.45) ** 2) / (2 * 0.15 ** 2))
    exact = np.array([-0.3 * g * (0.27 - 0.35) / 0.15 ** 2 / 3.0, -0.3 * g * (0.5 - 0.45) / 0.15 ** 2 / 3.0, 1.0])
    exact /= np.linalg.norm(exact)
    assert nt[0] > 0.0 > nt[1]
    assert np.degrees(np.arccos(np.clip(nt @ exact, -1, 1))) < 1.0
    delta = 0.3 * (255.0 - ref.sample_bilinear(height, 0.27, 0.5)) / 255.0
    assert delta == pytest.approx(0.3 * g, abs=2e-3)


# --------------------------------------------------------------------------------------------
# section 2: three-element edges
# --------------------------------------------------------------------------------------------

EDGE = np.array([[0, 1]])


def run_edge(kv, cv, cd, load, t_end, m=1e-3, dt=1e-4, damping="axial"):
    """One edge along +X, point 0 fixed, point mass m at point 1 pulled by load(t) [N]."""
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    v = np.zeros_like(x)
    a = np.array([0.5])
    rest = a * 1.0
    steps = int(round(t_end / dt))
    ext = np.empty(steps + 1)
    ext[0] = 0.0
    for k in range(steps):
        f, da = ref.edge_forces(x, v, a, EDGE, rest, kv, cv, cd, damping)
        f[1, 0] += load(k * dt)
        v[1] += dt * f[1] / m
        x[1] += dt * v[1]
        a = a + dt * da
        ext[k + 1] = x[1, 0] - 1.0
    return ext


def test_creep_matches_closed_form():
    kv, cv, cd, load = 10.0, 2.0, 20.0, 1.0
    tau = cv / kv
    ext = run_edge(kv, cv, cd, lambda t: load, 1.0)
    t = np.arange(len(ext)) * 1e-4
    exact = load * ((1.0 - np.exp(-t / tau)) / kv + t / cd)
    # The point mass lags the inertia-free closed form by about m / (cv cd / (cv + cd)) = 5.5e-4 s early on.
    for tt in (0.05, 0.2, 0.5, 1.0):
        k = int(round(tt / 1e-4))
        assert ext[k] == pytest.approx(exact[k], rel=2e-3, abs=2e-4), tt
    assert ext[-1] == pytest.approx(exact[-1], rel=2e-4)


def test_residual_deformation_after_release_is_load_time_over_cd():
    kv, cv, cd, load, release = 10.0, 2.0, 20.0, 1.0, 1.0
    ext = run_edge(kv, cv, cd, lambda t: load if t < release else 0.0, 3.0)
    at_release = load * ((1.0 - np.exp(-release * kv / cv)) / kv + release / cd)
    assert ext[int(round(release / 1e-4))] == pytest.approx(at_release, rel=2e-3)
    assert ext[-1] == pytest.approx(load * release / cd, rel=2e-3)  # 10 tau after the release


def test_paper_and_axial_readings_agree_in_one_dimension():
    args = (10.0, 2.0, 20.0, lambda t: 1.0, 0.3)
    np.testing.assert_allclose(run_edge(*args, damping="paper"), run_edge(*args, damping="axial"), rtol=1e-12,
                               atol=1e-15)


def test_series_identity_and_momentum():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(6, 3))
    v = rng.normal(size=(6, 3))
    edges = np.array([[0, 1], [1, 2], [2, 3], [0, 3], [3, 4], [4, 5], [1, 5]])
    a = rng.uniform(0.2, 0.8, len(edges))
    rest = rng.uniform(0.2, 0.8, len(edges))
    kv, cv, cd = 1000.0, 0.8, 1e5
    for k, (i, j) in enumerate(edges):
        one = edges[k:k + 1]
        f, da = ref.edge_forces(x, v, a[k:k + 1], one, rest[k:k + 1], kv, cv, cd, "axial")
        d = x[j] - x[i]
        length = np.linalg.norm(d)
        e1 = d / length
        xdot = (v[j] - v[i]) @ e1
        assert f[i] @ e1 == pytest.approx(cd * ((1.0 - a[k]) * xdot - da[0] * length), rel=1e-9)
        np.testing.assert_allclose(f[i], -f[j], atol=1e-12)
        np.testing.assert_allclose(np.cross(f[i], e1), 0.0, atol=1e-9)  # axial: along the edge only
    for mode in ("paper", "axial"):
        f, _ = ref.edge_forces(x, v, a, edges, rest, kv, cv, cd, mode)
        np.testing.assert_allclose(f.sum(0), 0.0, atol=1e-9)


def test_held_displacement_relaxes_with_time_constant():
    kv, cv, cd = 10.0, 2.0, 20.0
    x = np.array([[0.0, 0.0, 0.0], [1.2, 0.0, 0.0]])
    v = np.zeros_like(x)
    a = np.array([0.5])
    rest = np.array([0.5])  # stretched by 0.2 at t = 0, held
    dt, tau = 1e-4, (cv + cd) / kv
    f0, _ = ref.edge_forces(x, v, a, EDGE, rest, kv, cv, cd, "axial")
    for _ in range(int(round(tau / dt))):
        _, da = ref.edge_forces(x, v, a, EDGE, rest, kv, cv, cd, "axial")
        a = a + dt * da
    f1, _ = ref.edge_forces(x, v, a, EDGE, rest, kv, cv, cd, "axial")
    assert f1[0, 0] / f0[0, 0] == pytest.approx(np.exp(-1.0), rel=1e-3)


def test_rigid_rotation_is_damped_by_paper_form_only():
    x = np.array([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0]])
    v = np.array([[0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])  # spinning about Z, no length change
    a, rest = np.array([0.5]), np.array([0.5])
    f_axial, _ = ref.edge_forces(x, v, a, EDGE, rest, 1000.0, 0.8, 1e5, "axial")
    f_paper, _ = ref.edge_forces(x, v, a, EDGE, rest, 1000.0, 0.8, 1e5, "paper")
    np.testing.assert_allclose(f_axial, 0.0, atol=1e-12)
    np.testing.assert_allclose(f_paper[0], [0.0, 0.8 * 0.5 * 2.0, 0.0])  # cv a w: opposes the spin
    clamped, _ = ref.edge_forces(x, v, a, EDGE, rest, 1000.0, 0.8, 1e5, "paper", paper_force_clamp=True)
    np.testing.assert_allclose(clamped, 0.0)  # |f1| = 0 < |f2|


# --------------------------------------------------------------------------------------------
# sections 3 and 4: shape forces
# --------------------------------------------------------------------------------------------


def _random_tris(rng, count=8):
    x = rng.normal(size=(3 * count, 3))
    return x, np.arange(3 * count).reshape(count, 3)


def _area_rate(x, tris, f):
    return np.einsum("fki,fki->f", ref._area_gradients(x, tris), f[tris])


@pytest.mark.parametrize("mode", ["unit", "gradient"])
@pytest.mark.parametrize("scale", [1.3, 0.7])
def test_area_forces_sum_to_zero_and_restore(mode, scale):
    rng = np.random.default_rng(2)
    x0, tris = _random_tris(rng, 1)
    rest = ref.tri_areas(x0, tris)
    g0 = ref.rest_gradient_scale_area(x0, tris)
    centre = x0.mean(0)
    x = centre + scale * (x0 - centre) + 0.01 * rng.normal(size=x0.shape)
    f = ref.area_forces(x, tris, rest, 100.0, mode, rest_g0=g0)
    np.testing.assert_allclose(f.sum(0), 0.0, atol=1e-12)
    change = ref.tri_areas(x, tris) - rest
    assert np.sign(_area_rate(x, tris, f)[0]) == -np.sign(change[0]) != 0


def test_area_unit_form_closed_form():
    x = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]])  # right triangle, area 2
    f = ref.area_forces(x, np.array([[0, 1, 2]]), np.array([1.0]), 100.0)
    s = 100.0  # k (2 - 1) / 1
    fa = np.array([-1.0, -1.0, 0.0]) / np.sqrt(2.0)
    fb, fc = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(f[0], -s * (fa - (fb + fc) / 2.0), atol=1e-12)
    np.testing.assert_allclose(f[1], -s * (fb - (fc + fa) / 2.0), atol=1e-12)


def _torque(x, f):
    return np.cross(x, f).sum(0)


def test_gradient_shape_forces_conserve_angular_momentum():
    rng = np.random.default_rng(3)
    x0, tris = _random_tris(rng, 6)
    x = x0 + 0.2 * rng.normal(size=x0.shape)
    fa = ref.area_forces(x, tris, ref.tri_areas(x0, tris), 100.0, "gradient",
                         rest_g0=ref.rest_gradient_scale_area(x0, tris))
    assert np.abs(fa).max() > 1.0
    np.testing.assert_allclose(_torque(x, fa), 0.0, atol=1e-10)
    tets = np.arange(24).reshape(6, 4)
    y0 = rng.normal(size=(24, 3))
    y = y0 + 0.2 * rng.normal(size=y0.shape)
    fv = ref.volume_forces(y, tets, ref.tet_volumes(y0, tets), 100.0, "gradient",
                           rest_g0=ref.rest_gradient_scale_volume(y0, tets))
    assert np.abs(fv).max() > 1.0
    np.testing.assert_allclose(_torque(y, fv), 0.0, atol=1e-10)
    # The paper's unit-vector form does not (MODEL.md section 3): the test above can fail.
    fu = ref.volume_forces(y, tets, ref.tet_volumes(y0, tets), 100.0, "unit")
    assert np.abs(_torque(y, fu)).max() > 1e-3
    with pytest.raises(ValueError):
        ref.volume_forces(y, tets, ref.tet_volumes(y0, tets), 100.0, "gradient")


@pytest.mark.parametrize("mode", ["unit", "gradient"])
@pytest.mark.parametrize("flip", [False, True])
@pytest.mark.parametrize("scale", [1.2, 0.8])
def test_volume_forces_sum_to_zero_and_restore_for_either_sign(mode, flip, scale):
    rng = np.random.default_rng(4)
    x0 = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) + 0.05 * rng.normal(size=(4, 3))
    tets = np.array([[1, 0, 2, 3]]) if flip else np.array([[0, 1, 2, 3]])
    v0 = ref.tet_volumes(x0, tets)
    assert (v0[0] < 0) == (not flip)  # A=0 first gives V < 0 here; the flip makes it positive
    x = x0.mean(0) + scale * (x0 - x0.mean(0))
    f = ref.volume_forces(x, tets, v0, 100.0, mode, rest_g0=ref.rest_gradient_scale_volume(x0, tets))
    np.testing.assert_allclose(f.sum(0), 0.0, atol=1e-12)
    rate = np.einsum("tki,tki->t", ref._volume_gradients(x, tets), f[tets])[0]
    change = ref.tet_volumes(x, tets)[0] - v0[0]
    assert np.sign(rate) == -np.sign(change) != 0
    assert abs(ref.tet_volumes(x + 1e-4 * f, tets)[0] - v0[0]) < abs(change)


def test_shape_forces_vanish_at_rest(lattice):
    x, tris, tets = lattice["points"], lattice["tris"], lattice["tets"]
    for mode in ("unit", "gradient"):
        fa = ref.area_forces(x, tris, ref.tri_areas(x, tris), 100.0, mode,
                             rest_g0=ref.rest_gradient_scale_area(x, tris))
        fv = ref.volume_forces(x, tets, ref.tet_volumes(x, tets), 100.0, mode,
                               rest_g0=ref.rest_gradient_scale_volume(x, tets))
        assert np.abs(fa).max() == 0.0 and np.abs(fv).max() == 0.0


# --------------------------------------------------------------------------------------------
# section 5: floor and sphere contact
# --------------------------------------------------------------------------------------------


def test_floor_force():
    y = np.array([-1.9, -2.0, -2.1, -2.1, -2.1])
    vy = np.array([0.0, -5.0, 0.0, 5.0, 200.0])
    np.testing.assert_allclose(ref.floor_force(y, vy, -2.0, 1e5, 1e2), [0.0, 0.0, 1e4, 1e4 - 500.0, 0.0], atol=1e-9)


def test_floor_friction_opposes_slip_and_never_reverses_it():
    v = np.array([[3.0, -1.0, 4.0], [1e-4, 0.0, 0.0], [0.0, -2.0, 0.0]])
    f = ref.floor_friction(v, np.array([10.0, 10.0, 10.0]), 0.5, np.array([1.0, 1.0, 1.0]), 1e-3)
    np.testing.assert_allclose(f[0], [-3.0, 0.0, -4.0])  # mu Fn = 5 N against the slip
    np.testing.assert_allclose(f[1], [-0.1, 0.0, 0.0])  # m v / dt: stops it in one step
    np.testing.assert_allclose(f[2], 0.0)


def contact(lattice, p, x=None, textured=None, **kw):
    x = lattice["points"] if x is None else x
    textured = np.zeros(len(lattice["tris"]), bool) if textured is None else textured
    return ref.sphere_contact(x, np.zeros_like(x), lattice, np.asarray(p, float), np.zeros(3), 0.5, 1e4, 10.0,
                              textured, **kw)


def box_distance(p, lo, hi):
    q = np.clip(p, lo, hi)
    return np.linalg.norm(p - q), q


def test_sphere_on_flat_face_meets_exactly_one_triangle(lattice):
    pts = lattice["points"]
    top_y = pts[:, 1].max()
    tris = lattice["tris"]
    top = np.flatnonzero(lattice["tri_face"] == "+y")
    diag = [t for t in top for k in range(3)
            if np.all(np.abs(pts[tris[t, k], [0, 2]] - pts[tris[t, (k + 1) % 3], [0, 2]]) > 0.1)]
    t = diag[0]
    k = [k for k in range(3) if np.all(np.abs(pts[tris[t, k], [0, 2]] - pts[tris[t, (k + 1) % 3], [0, 2]]) > 0.1)][0]
    mid = 0.5 * (pts[tris[t, k]] + pts[tris[t, (k + 1) % 3]])
    vertex = pts[(2 * 6 + 5) * 6 + 2]  # an interior point of the top face: six triangles meet there
    cell_edge = 0.5 * (vertex + pts[(2 * 6 + 5) * 6 + 3])
    interior = pts[tris[top[7]]].mean(0)
    for xz in (interior, mid, vertex, cell_edge, (-1.7, 0, 0.0)):
        p = np.array([xz[0], top_y + 0.4, xz[2]])
        f_pts, f_s, cs = contact(lattice, p)
        assert len(cs) == 1 and cs[0]["kind"] == "face", (xz, cs)
        np.testing.assert_allclose(cs[0]["normal"], [0, 1, 0])
        assert cs[0]["phi"] == pytest.approx(0.1)
        np.testing.assert_allclose(f_s, [0.0, 1e4 * 0.1, 0.0], rtol=1e-12)
        np.testing.assert_allclose(f_pts.sum(0), -f_s, atol=1e-9)
    # Textured, over the same shared diagonal: still one contact.
    height, normal = ref.paper_slope_images()
    p = np.array([mid[0], top_y + 0.4, mid[2]])
    _, _, cs = contact(lattice, p, textured=lattice["tri_face"] == "+y", height_img=height, normal_img=normal,
                       h_max=0.3)
    assert len(cs) == 1 and cs[0]["kind"] == "face"


def test_sphere_contact_matches_distance_to_convex_box(lattice):
    lo, hi = lattice["points"].min(0), lattice["points"].max(0)
    rng = np.random.default_rng(5)
    positions = []
    while len(positions) < 200:
        p = rng.uniform(lo - 0.5, hi + 0.5)
        if 0.0 < box_distance(p, lo, hi)[0] < 0.5:
            positions.append(p)
    # Grid-aligned positions hit shared edges, vertices, box edges and corners exactly.
    for gx in np.arange(lo[0] - 0.3, hi[0] + 0.31, 0.3):
        for gz in np.arange(lo[2] - 0.3, hi[2] + 0.31, 0.3):
            for gy in (hi[1] + 0.2, hi[1] - 0.3):
                p = np.array([gx, gy, gz])
                if 0.0 < box_distance(p, lo, hi)[0] < 0.5:
                    positions.append(p)
    kinds = set()
    for p in positions:
        dist, q = box_distance(p, lo, hi)
        if _in_face_plane_beyond_a_corner(p, lo, hi):
            continue  # MODEL.md's strict (p - q) . n > 0 leaves these out: see test_vertex_contact_in_a_face_plane
        f_pts, f_s, cs = contact(lattice, p)
        assert len(cs) == 1, (p, cs)
        kinds.add(cs[0]["kind"])
        assert cs[0]["phi"] == pytest.approx(0.5 - dist, abs=1e-12)
        np.testing.assert_allclose(cs[0]["normal"], (p - q) / dist, atol=1e-12)
        np.testing.assert_allclose(f_s, 1e4 * (0.5 - dist) * (p - q) / dist, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(f_pts.sum(0), -f_s, atol=1e-9)
    assert kinds == {"face", "edge", "vertex"}


def _in_face_plane_beyond_a_corner(p, lo, hi):
    on_plane = (p == lo) | (p == hi)
    outside = (p < lo) | (p > hi)
    return bool(on_plane.any() and outside.sum() == 2)


@pytest.mark.parametrize("feature_test", ["pseudo_normal", "every_face"])
def test_vertex_contact_in_a_face_plane(lattice, feature_test):
    """In the plane of one face beyond a corner: the pseudo-normal is strictly positive there, and the
    every_face rule of MODEL.md 2026-12-17 takes (p - q) . n >= 0 (the earlier strict > 0 lost it)."""
    lo, hi = lattice["points"].min(0), lattice["points"].max(0)
    p = np.array([lo[0] - 0.3, hi[1] + 0.2, lo[2]])  # beyond the -X/+Y box edge, exactly in the -Z plane
    _, _, cs = contact(lattice, p, feature_test=feature_test)
    assert len(cs) == 1 and cs[0]["kind"] == "vertex"


def test_edge_and_vertex_contacts_at_box_edge_and_corner(lattice):
    hi = lattice["points"].max(0)
    _, _, cs = contact(lattice, [hi[0] + 0.3, hi[1] + 0.3, 0.1])
    assert [c["kind"] for c in cs] == ["edge"]
    np.testing.assert_allclose(cs[0]["normal"], np.array([1, 1, 0]) / np.sqrt(2))
    assert len(cs[0]["points"]) == 2 and cs[0]["weights"].sum() == pytest.approx(1.0)
    z_point = lattice["points"][6 * 6 * 4 - 1, 2]  # the lattice point (5, 5, 3) on the +X/+Y box edge
    _, _, cs = contact(lattice, [hi[0] + 0.3, hi[1] + 0.3, z_point])
    assert [c["kind"] for c in cs] == ["vertex"]
    _, _, cs = contact(lattice, hi + 0.25)
    assert [c["kind"] for c in cs] == ["vertex"] and cs[0]["phi"] == pytest.approx(0.5 - 0.25 * np.sqrt(3))
    # Damping uses the feature's velocity.
    x = lattice["points"]
    v = np.zeros_like(x)
    _, f_s, cs = ref.sphere_contact(x, v, lattice, hi + 0.25, -np.ones(3), 0.5, 1e4, 10.0, np.zeros(300, bool))
    assert np.linalg.norm(f_s) == pytest.approx(1e4 * cs[0]["phi"] + 10.0 * np.sqrt(3))


def test_concave_crease_counts_both_faces_and_never_pushes_inward(lattice):
    x = lattice["points"].copy()
    g = lattice["grid"]
    valley = (g[:, 1] == 5) & (g[:, 0] == 3)
    x[valley, 1] -= 0.2  # a V-shaped valley along Z at grid x = 3
    xc, top = x[valley, 0][0], x[:, 1].max()
    p = np.array([xc, top - 0.2 + 0.45, 0.1])  # the valley's bottom is 0.2 below the top face
    _, f_s, cs = contact(lattice, p, x=x)
    assert [c["kind"] for c in cs] == ["face", "face"]
    n0, n1 = cs[0]["normal"], cs[1]["normal"]
    assert n0[0] == pytest.approx(-n1[0]) and n0[1] == pytest.approx(n1[1])
    assert n0[1] > 0.9 and abs(n0[0]) > 0.1
    assert f_s[0] == pytest.approx(0.0, abs=1e-9) and f_s[1] > 0
    # Below the crease line, both closest points lie on the crease edge, but it must not push down.
    p = np.array([xc, top - 0.2 - 0.1, 0.1])
    _, _, cs = contact(lattice, p, x=x)
    assert all(c["kind"] == "face" for c in cs) and all(c["normal"][1] > 0 for c in cs)


def test_textured_face_contact(lattice, slope_images):
    height, normal = slope_images
    textured = lattice["tri_face"] == "+y"
    top = lattice["points"][:, 1].max()
    p = np.array([-1.7, top + 0.1, 0.05])
    uv = ((p[0] + 2.5) / 3.0, (p[2] + 1.5) / 3.0)
    delta = 0.3 * (255.0 - ref.sample_bilinear(height, *uv)) / 255.0
    nt = ref.decode_normal(ref.sample_bilinear(normal, *uv))
    nc = np.array([nt[0], nt[2], nt[1]])  # top face: T = +X, B = +Z, N = +Y
    phi = 0.5 - (p - np.array([p[0], top - delta, p[2]])) @ nc
    for use_h, use_n, want_phi, want_n in [(True, True, phi, nc), (True, False, 0.4 - delta, [0, 1, 0]),
                                           (False, False, 0.4, [0, 1, 0])]:
        _, f_s, cs = contact(lattice, p, textured=textured, height_img=height, normal_img=normal, h_max=0.3,
                             use_height=use_h, use_normal=use_n)
        assert len(cs) == 1
        assert cs[0]["phi"] == pytest.approx(want_phi, abs=1e-12)
        np.testing.assert_allclose(cs[0]["normal"], want_n, atol=1e-12)
    assert nc[0] > 0.05 and nc[2] < 0.0  # pushed towards the dimple's centre, +X and -Z
    # Untextured triangles ignore the maps.
    _, _, cs = contact(lattice, p, textured=~textured, height_img=height, normal_img=normal, h_max=0.3)
    assert cs[0]["phi"] == pytest.approx(0.4)


def test_tangent_frame_is_orthonormal_and_follows_uv():
    rng = np.random.default_rng(6)
    p0, p1, p2 = rng.normal(size=(3, 3))
    uv = rng.uniform(size=(3, 2))
    n = np.cross(p1 - p0, p2 - p0)
    n /= np.linalg.norm(n)
    t, b = ref.tangent_frame(p0, p1, p2, uv, n)
    frame = np.stack([t, b, n])
    np.testing.assert_allclose(np.abs(frame @ frame.T), np.eye(3), atol=1e-12)
    # T is the direction of increasing u within the plane: moving along T changes v not at all in-plane.
    m = np.stack([p1 - p0, p2 - p0])
    duv = np.stack([uv[1] - uv[0], uv[2] - uv[0]])
    coef = np.linalg.lstsq(m.T, t, rcond=None)[0]  # t = coef0 (p1 - p0) + coef1 (p2 - p0)
    assert (coef @ duv)[0] > 0 and abs((coef @ duv)[1]) < 1e-9
    raw_b = (np.linalg.inv(duv) @ m)[1]  # world displacement per unit v: the paper's B
    assert b @ raw_b > 0


# --------------------------------------------------------------------------------------------
# section 6 and 8: integration and the paper's experiment
# --------------------------------------------------------------------------------------------


def test_scene_overrides_are_checked():
    with pytest.raises(KeyError):
        ref.load_scene(SCENE, {"material.kvv": 1.0})
    scene = ref.load_scene(SCENE, {"texture.enabled": False})
    assert scene["texture"]["enabled"] is False and scene["material"]["kv"] == 1000.0


@pytest.fixture(scope="module")
def paper_runs(slope_images):
    runs = {}
    for enabled in (False, True):
        start = time.perf_counter()
        out = ref.simulate(SCENE, overrides={"texture.enabled": enabled}, textures=slope_images)
        out["wall_s"] = time.perf_counter() - start
        runs[enabled] = out
    return runs


def test_sphere_falls_freely_with_semi_implicit_euler(paper_runs):
    s = paper_runs[False]["sphere"]
    assert s.shape == (1001, 6)
    k = np.arange(401)
    np.testing.assert_allclose(s[:401, 1], 2.5 - 9.8 * 1e-6 * k * (k + 1) / 2.0, atol=1e-12)
    np.testing.assert_allclose(s[:401, 4], -9.8 * 1e-3 * k, atol=1e-12)


def test_paper_experiment_texture_pushes_sphere_sideways(paper_runs):
    report = []
    for enabled, out in paper_runs.items():
        s = out["sphere"]
        side = np.abs(s[:, 0] + 1.7).max()
        report.append(f"texture={enabled}: final {np.array2string(s[-1], precision=4)}, max |x + 1.7| {side:.4f} m, "
                      f"min y {s[:, 1].min():.4f} m, wall {out['wall_s']:.2f} s")
        assert np.all(np.isfinite(s))
    print("\n" + "\n".join(report))
    plain, tex = paper_runs[False]["sphere"], paper_runs[True]["sphere"]
    assert np.abs(plain[:, 0] + 1.7).max() < 0.15  # without texture it bounces back up ...
    assert plain[-1, 4] > 0.0 or plain[-1, 1] > 2.0
    assert np.abs(tex[:, 0] + 1.7).max() > 0.5  # ... with it, it is pushed sideways along the slope
    assert tex[-1, 0] > -1.7  # towards the dimple's centre at u = 0.35 (x = -1.45)


def test_end_of_step_edge_update_and_substeps_run_and_stay_close():
    base = ref.simulate(SCENE, overrides={"texture.enabled": False, "sphere.enabled": False}, steps=200)
    alt = ref.simulate(SCENE, overrides={"texture.enabled": False, "sphere.enabled": False,
                                         "simulation.edge_state_update": "end_of_step"}, steps=200)
    assert np.all(np.isnan(base["sphere"]))
    diff = np.abs(base["points"] - alt["points"]).max()
    assert 0.0 < diff < 1e-2
    sub = ref.simulate(SCENE, overrides={"texture.enabled": False, "sphere.enabled": False,
                                         "simulation.substeps": 2}, steps=200)
    assert 0.0 < np.abs(base["points"] - sub["points"]).max() < 1e-2
