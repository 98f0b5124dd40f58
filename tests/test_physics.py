"""Closed forms and conservation laws, run through the Warp kernels themselves."""

import numpy as np
import pytest
import reference as ref
import warp as wp
from warp_rheo.kernels.common import NO_FAILURE
from warp_rheo.kernels.edges import edge_kernel
from warp_rheo.kernels.features import Features
from warp_rheo.kernels.integrate import point_kernel
from warp_rheo.kernels.roles import fill, roles
from warp_rheo.kernels.tets import volume_kernel

import warp_rheo as wr
from warp_rheo.paper import PAPER_SCENE
from warp_rheo.scene import scene_from_dict


class OneEdge:
    """A single three-element edge along X: point 0 fixed (inverse mass 0), a small mass at point 1."""

    def __init__(self, device, kv=1000.0, cv=100.0, cd=1000.0, mass=1e-2, length=1.0, a0=0.5, axial=True):
        f64 = wp.float64
        R = roles(f64)
        self.device = device
        self.dt = 5e-5
        mk = lambda a, t: wp.array(a, dtype=t, device=device)  # noqa: E731
        world = np.zeros(1, dtype=R.WorldParams.numpy_dtype())
        world["kv"], world["cv"], world["cd"] = kv, cv, cd
        no_sphere = np.zeros(1, dtype=R.SphereParams.numpy_dtype())
        self.params = fill(R.Params, world=mk(world, R.WorldParams), sphere=mk(no_sphere, R.SphereParams))
        none2 = mk(np.zeros((1, 1)), f64)
        self.elements = fill(R.Elements, edge_indices=mk(np.array([[0, 1]]), wp.int32),
                             tri_indices=wp.zeros((0, 3), dtype=wp.int32, device=device),
                             tet_indices=wp.zeros((0, 4), dtype=wp.int32, device=device))
        self.rest = fill(R.Rest, edge_rest_voigt_length=mk(np.array([[a0 * length]]), f64), tri_rest_area=none2,
                         tri_rest_grad=none2, tet_rest_volume=none2, tet_rest_grad=none2,
                         particle_inv_mass=mk(np.array([[0.0, 1.0 / mass]]), f64))
        self.q = mk(np.array([[[0.0, 0, 0], [length, 0, 0]]]), wp.vec3d)
        self.f = wp.zeros((1, 2), dtype=wp.vec3d, device=device)
        self.a = mk(np.array([[a0]]), f64)
        self.obj = fill(R.ObjectState, particle_q=self.q, particle_qd=wp.zeros((1, 2), dtype=wp.vec3d, device=device),
                        particle_f=self.f, edge_voigt_fraction=self.a)
        counter = wp.zeros(1, dtype=wp.int32, device=device)
        self.watchdog = fill(R.Watchdog, world_step=counter, step_now=counter,
                             fail_step=wp.full(1, NO_FAILURE, dtype=wp.int32, device=device),
                             fail_kind=wp.zeros(1, dtype=wp.int32, device=device), force_limit=f64(1e30),
                             position_limit=f64(1e30), velocity_limit=f64(1e30))
        features = Features(f64, axial=axial, floor=False)
        self.k_edge = edge_kernel(features, watchdog=False)
        self.k_point = point_kernel(features, watchdog=False)
        self.length = length

    def run(self, steps, load):
        ext = np.zeros((1, 2, 3))
        ext[0, 1, 0] = load
        load_arr = wp.array(ext, dtype=wp.vec3d, device=self.device)
        dt = wp.float64(self.dt)
        out = []
        for _ in range(steps):
            wp.copy(self.f, load_arr)  # the applied force P at the free end
            wp.launch(self.k_edge, (1, 1), [self.elements, self.rest, self.params, self.obj, self.watchdog, dt],
                      device=self.device)
            wp.launch(self.k_point, (1, 2), [self.rest, self.params, self.obj, self.watchdog, dt], device=self.device)
            out.append(self.q.numpy()[0, 1, 0] - self.length)
        return np.array(out)


def test_creep_matches_closed_form(device):
    """Constant P from t = 0: x(t) = P ((1 - exp(-t / tau)) / kv + t / cd), tau = cv / kv (inertia neglected)."""
    kv, cv, cd, load = 1000.0, 100.0, 1000.0, 10.0
    e = OneEdge(device, kv, cv, cd)
    steps = 8000
    x = e.run(steps, load)
    t = (np.arange(steps) + 1) * e.dt
    tau = cv / kv
    closed = load * ((1.0 - np.exp(-t / tau)) / kv + t / cd)
    late = t > 2e-2  # after the inertial transient of the small mass
    np.testing.assert_allclose(x[late], closed[late], rtol=2e-3, atol=1e-5)


def test_residual_deformation_is_load_times_duration_over_cd(device):
    """Release at T: the Voigt part recovers and P T / cd stays (the plastic part)."""
    kv, cv, cd, load = 1000.0, 100.0, 1000.0, 10.0
    e = OneEdge(device, kv, cv, cd)
    hold = 4000  # T = 0.2 s
    e.run(hold, load)
    x = e.run(16000, 0.0)  # 8 tau of recovery
    residual = load * hold * e.dt / cd
    assert x[-1] == pytest.approx(residual, rel=2e-2)
    # and far from the elastic deflection P / kv + P T / cd the loaded edge reached
    assert x[-1] < 0.5 * (load / kv + residual)


def test_held_displacement_relaxes_with_series_time_constant(device):
    """Held at a stretch, the force relaxes to zero with time constant (cv + cd) / kv (axial reading)."""
    kv, cv, cd = 1000.0, 10.0, 100.0
    e = OneEdge(device, kv, cv, cd, mass=1e30)  # effectively held in place
    q = e.q.numpy()
    q[0, 1, 0] = 1.01  # stretched by 1 cm and held
    e.q.assign(q)
    forces = []
    for _ in range(3):
        e.run(2000, 0.0)  # 0.1 s each
        a = e.a.numpy()[0, 0]
        forces.append(kv * (a * 1.01 - 0.5))
    tau = (cv + cd) / kv
    assert forces[1] / forces[0] == pytest.approx(np.exp(-0.1 / tau), rel=1e-2)
    assert forces[2] / forces[1] == pytest.approx(np.exp(-0.1 / tau), rel=1e-2)


@pytest.mark.parametrize("flip", [False, True])
@pytest.mark.parametrize("gradient", [False, True])
def test_volume_force_sums_to_zero_and_restores_either_sign(device, flip, gradient):
    """One tet of either orientation: forces sum to zero and drive V back toward V0 (negative power)."""
    pts = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], [0.0, 0, 1]])
    tet = np.array([[0, 1, 2, 3]]) if not flip else np.array([[1, 0, 2, 3]])
    v0 = ref.tet_volumes(pts, tet)
    assert (v0[0] > 0) == flip
    R = roles(wp.float64)
    mk = lambda a, t: wp.array(a, dtype=t, device=device)  # noqa: E731
    world = np.zeros(1, dtype=R.WorldParams.numpy_dtype())
    world["k_volume"] = 100.0
    params = fill(R.Params, world=mk(world, R.WorldParams),
                  sphere=mk(np.zeros(1, dtype=R.SphereParams.numpy_dtype()), R.SphereParams))
    none2 = mk(np.zeros((1, 1)), wp.float64)
    no_index = wp.zeros((0, 2), dtype=wp.int32, device=device)
    elements = fill(R.Elements, edge_indices=no_index, tri_indices=no_index, tet_indices=mk(tet, wp.int32))
    rest = fill(R.Rest, edge_rest_voigt_length=none2, tri_rest_area=none2, tri_rest_grad=none2,
                tet_rest_volume=mk(v0[None], wp.float64),
                tet_rest_grad=mk(np.atleast_1d(ref.rest_gradient_scale_volume(pts, tet))[None], wp.float64),
                particle_inv_mass=none2)
    counter = wp.zeros(1, dtype=wp.int32, device=device)
    watchdog = fill(R.Watchdog, world_step=counter, step_now=counter, fail_step=mk([NO_FAILURE], wp.int32),
                    fail_kind=wp.zeros(1, dtype=wp.int32, device=device), force_limit=wp.float64(1e30),
                    position_limit=wp.float64(1e30), velocity_limit=wp.float64(1e30))
    k = volume_kernel(Features(wp.float64, gradient=gradient), watchdog=False)
    rng = np.random.default_rng(4)
    for trial in range(6):
        x = pts * (1.2 if trial % 2 else 0.8) + rng.normal(scale=0.05, size=pts.shape)
        f = wp.zeros((1, 4), dtype=wp.vec3d, device=device)
        obj = fill(R.ObjectState, particle_q=mk(x[None], wp.vec3d), particle_qd=mk(np.zeros((1, 4, 3)), wp.vec3d),
                   particle_f=f, edge_voigt_fraction=none2)
        wp.launch(k, (1, 1), [elements, rest, params, obj, watchdog], device=device)
        force = f.numpy()[0]
        assert np.abs(force.sum(0)).max() < 1e-12
        a, b, c, d = x[tet[0]]
        grads = np.array([np.cross(b - d, c - d), np.cross(c - d, a - d), np.cross(a - d, b - d)]) / 6.0
        grads = np.vstack([grads, -grads.sum(0)])
        order = tet[0]
        power = sum(grads[i] @ force[order[i]] for i in range(4))  # dV/dt under v = F
        vol = ref.tet_volumes(x, tet)[0]
        assert power * (vol - v0[0]) < 0


def test_area_forces_shrink_stretched_and_grow_shrunken(device):
    sc = scene_from_dict({"object": {"points_per_side": [2, 2, 2], "spacing": 1.0},
                          "material": {"kv": 0.0, "cv": 1.0, "k_volume": 0.0}, "floor": {"enabled": False},
                          "sphere": {"enabled": False}, "simulation": {"precision": "float64"}})
    for scale, sign in ((1.1, -1.0), (0.9, 1.0)):
        sim = wr.Simulator(sc, device=device, path="scatter")
        x = sim.points() * scale
        sim.state.particle_q.assign(x[None])
        sim.state.particle_f.zero_()
        for ln in sim.launches():
            if ln.name == "area_forces":
                ln(sim.device)
        f = sim.state.particle_f.numpy()[0]
        assert np.abs(f.sum(0)).max() < 1e-12
        radial = np.einsum("ij,ij->i", f, x - x.mean(0))
        assert (np.sign(radial) == sign).all()


def resting_scene(**sphere):
    base = {"simulation": {"precision": "float64"},
            "object": {"points_per_side": [4, 4, 4], "spacing": 0.4, "center": [0.0, -1.4, 0.0], "mass": 64.0},
            "material": {"cv": 50.0},
            "floor": {"y": -2.0, "damping": 400.0},
            "contact": {"damping": 20.0},
            "sphere": {"radius": 0.3, "mass": 1.0, "position": [0.13, -0.5 - 0.0, 0.07], **sphere}}
    return scene_from_dict(base)


def contact_force_now(sim):
    """Force on the sphere from the contact kernels alone, for the current state."""
    sim.state.particle_f.zero_()
    sim.state.sphere_f.zero_()
    from warp_rheo.paths import ScatterPath

    # the scatter path launches the contact kernels on their own
    for ln in ScatterPath(sim).force_launches(sim.environment()):
        if ln.name in ("face_contacts", "face_contacts_textured", "edge_contacts", "vertex_contacts"):
            ln(sim.device)
    return sim.state.sphere_f.numpy()[0, 0].astype(np.float64)


@pytest.mark.parametrize("side", [4, 5])
def test_sphere_resting_on_top_face_settles_at_its_weight(device, side):
    """Dropped gently on the top face, the sphere comes to rest carried by a contact force equal to m g.

    The centre is over the middle of the top face (a cell diagonal for 4 points per side, a lattice vertex for
    5), so a frictionless contact has no reason to slide. The dent under the sphere makes concave creases,
    where MODEL.md counts every face that really touches: the weight is shared between them, never doubled.
    """
    sc = resting_scene(position=[0.0, -0.5, 0.0]).with_overrides(
        {"object.points_per_side": [side] * 3, "object.spacing": 1.2 / (side - 1)})
    sim = wr.Simulator(sc, device=device)
    sim.run(3000)
    p, u = sim.sphere_state()
    assert np.abs(u).max() < 1e-3
    fs = contact_force_now(sim)
    np.testing.assert_allclose(fs, [0.0, 9.8 * sc.sphere.mass, 0.0], atol=2e-3 * 9.8)
    sim.state.particle_f.zero_()


def test_sphere_over_shared_diagonal_meets_exactly_one_triangle(device):
    """Centre exactly above a face diagonal of the flat top: the two triangles' contacts are one contact."""
    sc = resting_scene()
    lat = wr.Simulator(sc, device=device).model.lattice
    top = lat.points[:, 1].max()
    pts = lat.points
    diag = [e for e in lat.edges if np.isclose(pts[e, 1], top).all() and not np.isclose(*pts[e, 0])
            and not np.isclose(*pts[e, 2])][0]
    on_diag = 0.3 * pts[diag[0]] + 0.7 * pts[diag[1]]
    sc = sc.with_overrides({"sphere.position": [on_diag[0], top + 0.3 - 0.01, on_diag[2]]})
    sim = wr.Simulator(sc, device=device, path="scatter")
    sim.state.particle_f.zero_()
    for ln in sim.launches():
        if ln.name in ("face_contacts", "edge_contacts", "vertex_contacts"):
            ln(sim.device)
    fs = sim.state.sphere_f.numpy()[0, 0]
    assert fs[1] == pytest.approx(sc.contact.stiffness * 0.01, rel=1e-9)
    assert abs(fs[0]) < 1e-9 and abs(fs[2]) < 1e-9


def test_normal_map_tilts_contact_normal_by_tbn_frame(device, tmp_path):
    """A constant tangent-space normal on the top face tilts the contact force as T, B, N say."""
    from warp_rheo.textures import encode_normal, save_png

    nt = np.array([0.3, -0.2, 0.9])
    nt /= np.linalg.norm(nt)
    img = np.tile(encode_normal(nt), (8, 8, 1))
    save_png(tmp_path / "n.png", img)
    sc = resting_scene(position=[0.13, -0.8 + 0.3 - 0.02, 0.07])  # top face at y = -0.8
    sc = sc.with_overrides({"texture.enabled": True, "texture.use_height": False,
                            "texture.normal_map": str(tmp_path / "n.png")})
    sim = wr.Simulator(sc, device=device, path="scatter")
    sim.state.particle_f.zero_()
    for ln in sim.launches():
        if ln.name.startswith("face_contacts"):
            ln(sim.device)
    fs = sim.state.sphere_f.numpy()[0, 0]
    decoded = ref.decode_normal(encode_normal(nt).astype(float))
    # top face (+Y): u along +x, v along +z, so T = +x, B = +z, N = +y
    expected = decoded[0] * np.array([1.0, 0, 0]) + decoded[1] * np.array([0, 0, 1.0]) + decoded[2] * np.array(
        [0, 1.0, 0])
    np.testing.assert_allclose(fs / np.linalg.norm(fs), expected / np.linalg.norm(expected), atol=1e-9)
    phi = 0.3 - 0.28 * expected[1] / np.linalg.norm(expected)
    assert np.linalg.norm(fs) == pytest.approx(sc.contact.stiffness * phi, rel=1e-9)


def test_paper_experiment_without_texture_rebounds_almost_vertically():
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE, {"texture.enabled": False}), device="cpu")
    q = sim.run(1000).sphere_q[:, 0, 0]
    assert np.abs(q[:, 0] - (-1.7)).max() < 0.15
    assert q[-1, 1] > q[:, 1].min() + 0.5  # it bounced back up


def test_paper_experiment_with_texture_is_pushed_sideways():
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE), device="cpu")
    q = sim.run(1000).sphere_q[:, 0, 0]
    assert np.abs(q[:, 0] - (-1.7)).max() > 0.5
    assert q[-1, 0] > -1.7  # along the slope toward the dimple's centre (+u is +x)
