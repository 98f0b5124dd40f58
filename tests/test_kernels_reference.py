"""Every Warp force kernel against the float64 NumPy reference on a tiny, randomly deformed mesh."""

import numpy as np
import pytest
import reference as ref

import warp_rheo as wr
from warp_rheo.paper import PAPER_SCENE
from warp_rheo.scene import scene_from_dict
from warp_rheo.textures import save_png


def tiny_scene(precision="float64", **tables):
    base = {
        "simulation": {"precision": precision, "gravity": [0.0, 0.0, 0.0]},
        "object": {"points_per_side": [3, 3, 4], "spacing": 0.5, "center": [0.0, 0.0, 0.0], "mass": 18.0},
        "floor": {"enabled": False},
        "sphere": {"enabled": False},
    }
    for k, v in tables.items():
        base.setdefault(k, {}).update(v)
    return scene_from_dict(base)


def deformed_state(sim, seed=0, scale=0.05):
    rng = np.random.default_rng(seed)
    x = sim.points() + rng.normal(scale=scale, size=sim.points().shape)
    v = rng.normal(scale=0.5, size=x.shape)
    a = 0.5 + rng.uniform(-0.1, 0.1, size=len(sim.model.lattice.edges))
    return x, v, a


def kernel_forces(sim, names):
    """Run only the named launches of one step and return the accumulated point forces [N, 3]."""
    sim.state.particle_f.zero_()
    sim.state.sphere_f.zero_()
    for ln in sim.launches():
        if ln.name in names:
            ln(sim.device)
    return sim.state.particle_f.numpy()[0].astype(np.float64), sim.state.sphere_f.numpy()[0].astype(np.float64)


def assign(sim, x, v, a):
    st = sim.state
    st.particle_q.assign(x[None])
    st.particle_qd.assign(v[None])
    st.edge_voigt_fraction.assign(a[None])


@pytest.mark.parametrize("voigt_damping", ["paper", "axial"])
@pytest.mark.parametrize("clamp", [False, True])
@pytest.mark.parametrize("precision,tol", [("float64", 1e-10), ("float32", 2e-3)])
def test_edge_forces_match_reference(device, voigt_damping, clamp, precision, tol):
    sc = tiny_scene(precision, material={"voigt_damping": voigt_damping, "paper_force_clamp": clamp,
                                         "k_area": 0.0, "k_volume": 0.0})
    sim = wr.Simulator(sc, device=device, path="scatter")
    x, v, a = deformed_state(sim)
    assign(sim, x, v, a)
    f, _ = kernel_forces(sim, {"edge_forces"})
    lat = sim.model.lattice
    rest = sim.model.edge_rest_voigt_length.numpy()[0].astype(np.float64)
    f_ref, da_ref = ref.edge_forces(x, v, a, lat.edges, rest, 1000.0, 0.8, 100000.0, voigt_damping, clamp)
    scale = np.abs(f_ref).max()
    np.testing.assert_allclose(f, f_ref, atol=tol * scale)
    # the state update of the same launch: a <- a + dt da
    np.testing.assert_allclose(sim.voigt_fraction(), a + sc.dt * da_ref, atol=tol * 1e-2)


@pytest.mark.parametrize("mode", ["unit", "gradient"])
@pytest.mark.parametrize("precision,tol", [("float64", 1e-10), ("float32", 1e-4)])
def test_area_and_volume_forces_match_reference(device, mode, precision, tol):
    sc = tiny_scene(precision, material={"kv": 0.0, "cv": 1.0, "k_area": 100.0, "k_volume": 50.0,
                                         "shape_forces": mode})
    sim = wr.Simulator(sc, device=device, path="scatter")
    x, v, a = deformed_state(sim, seed=1, scale=0.08)
    assign(sim, x, v, a)
    lat = sim.model.lattice
    rest_pts = lat.points
    fa, _ = kernel_forces(sim, {"area_forces"})
    fv, _ = kernel_forces(sim, {"volume_forces"})
    rest_area = ref.tri_areas(rest_pts, lat.tris)
    rest_vol = ref.tet_volumes(rest_pts, lat.tets)
    g0a = ref.rest_gradient_scale_area(rest_pts, lat.tris) if mode == "gradient" else None
    g0v = ref.rest_gradient_scale_volume(rest_pts, lat.tets) if mode == "gradient" else None
    fa_ref = ref.area_forces(x, lat.tris, rest_area, 100.0, mode, rest_g0=g0a)
    fv_ref = ref.volume_forces(x, lat.tets, rest_vol, 50.0, mode, rest_g0=g0v)
    np.testing.assert_allclose(fa, fa_ref, atol=tol * np.abs(fa_ref).max())
    np.testing.assert_allclose(fv, fv_ref, atol=tol * np.abs(fv_ref).max())
    # both conserve linear momentum exactly (up to rounding)
    assert np.abs(fa.sum(0)).max() < 1e-9 * 1e5 * (1 if precision == "float64" else 1e4)
    assert np.abs(fv.sum(0)).max() < 1e-9 * 1e5 * (1 if precision == "float64" else 1e4)
    if mode == "gradient":  # the gradient form also conserves angular momentum
        assert np.abs(np.cross(x, fa).sum(0)).max() < 1e-6 * np.abs(fa).max() * (1 if precision == "float64" else 1e3)
        assert np.abs(np.cross(x, fv).sum(0)).max() < 1e-6 * np.abs(fv).max() * (1 if precision == "float64" else 1e3)


@pytest.mark.parametrize("damping_model", ["linear", "hunt_crossley"])
@pytest.mark.parametrize("integrator", ["euler", "forward_euler"])
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_one_step_with_floor_matches_reference(device, precision, integrator, damping_model):
    """Integrator and floor: one full step of a lattice partly below the floor, with gravity; the semi-implicit
    Euler step and the Runge-Kutta path's stage update (the one-stage tableau: explicit Euler), each with both
    contact damping laws (docs/model.md §5.8; the floor's reference depth 3 cm: some points deeper, some not)."""
    sc = tiny_scene(precision, simulation={"gravity": [0.0, -9.8, 0.0], "steps": 5},
                    floor={"enabled": True, "y": -0.48, "damping_depth": 0.03},
                    contact={"damping_model": damping_model})
    sim = wr.Simulator(sc, device=device, integrator=integrator)
    x, v, a = deformed_state(sim, seed=2)
    assign(sim, x, v, a)
    sim.step(1)
    lat = sim.model.lattice
    m = ref.point_masses(lat.points, lat.tets, 18.0)
    rest = sim.model.edge_rest_voigt_length.numpy()[0].astype(np.float64)
    f, da = ref.edge_forces(x, v, a, lat.edges, rest, 1000.0, 0.8, 100000.0)
    f += ref.area_forces(x, lat.tris, ref.tri_areas(lat.points, lat.tris), 100.0)
    f += ref.volume_forces(x, lat.tets, ref.tet_volumes(lat.points, lat.tets), 100.0)
    f_floor = ref.floor_force(x[:, 1], v[:, 1], -0.48, 1e5, 1e2, damping_model, 0.03)
    f[:, 1] += f_floor
    depth = -0.48 - x[:, 1]
    assert (depth > 0.03).any() and ((depth > 0) & (depth < 0.03)).any()
    if damping_model == "hunt_crossley":  # the test can fail: the two laws differ on these points
        assert np.abs(f_floor - ref.floor_force(x[:, 1], v[:, 1], -0.48, 1e5, 1e2)).max() > 1.0
    v1 = v + sc.dt * (f / m[:, None] + np.array([0.0, -9.8, 0.0]))
    x1 = x + sc.dt * (v1 if integrator == "euler" else v)
    tol = 1e-12 if precision == "float64" else 1e-5
    np.testing.assert_allclose(sim.velocities(), v1, atol=tol * 100)
    np.testing.assert_allclose(sim.points(), x1, atol=tol)


CONTACT_CASES = {
    # sphere centre placements relative to the tiny object's +Y face (y = 0.5 at rest, x in [-0.5, 0.5])
    "face": [0.13, 0.9, -0.07],
    "shared_diagonal": [0.25, 0.9, 0.0],  # over a face diagonal: exactly one face contact
    "grid_vertex_on_face": [0.0, 0.9, 0.25],
    "box_edge": [0.58, 0.58, 0.1],  # beside the +X/+Y edge: an edge contact
    "box_corner": [0.56, 0.56, 1.06],  # beyond the corner: a vertex contact
    "deep_face": [0.2, 0.75, -0.3],
}


@pytest.mark.parametrize("damping_model,textured_contact", [("linear", "face_region"), ("hunt_crossley", "face_region"),
                                                             ("linear", "nearest")])
@pytest.mark.parametrize("case", sorted(CONTACT_CASES))
@pytest.mark.parametrize("textured", [False, True])
def test_sphere_contact_matches_reference(device, case, textured, damping_model, textured_contact, tmp_path):
    h, n = ref.paper_slope_images(64, 0.3, 1.0)
    tmp = tmp_path
    save_png(tmp / "h.png", h)
    save_png(tmp / "n.png", n)
    sc = tiny_scene("float64", object={"points_per_side": [3, 3, 4]},
                    sphere={"enabled": True, "radius": 0.5, "position": CONTACT_CASES[case]},
                    texture={"enabled": textured, "faces": ["+y", "+x"], "height_map": str(tmp / "h.png"),
                             "normal_map": str(tmp / "n.png"), "height_scale": 0.05},
                    contact={"damping_model": damping_model, "damping_depth": 0.02,
                             "textured_contact": textured_contact})
    sim = wr.Simulator(sc, device=device, path="scatter")
    rng = np.random.default_rng(3)
    flat = case == "shared_diagonal"  # on a flat face the two triangles' contact points coincide
    x = sim.points() + rng.normal(scale=0.0 if flat else 0.005, size=sim.points().shape)
    v = rng.normal(scale=0.2, size=x.shape)
    assign(sim, x, v, sim.voigt_fraction())
    u = np.array([0.1, -1.0, 0.05])
    sim.state.sphere_qd.assign(u[None, None])
    names = {"nearest_distance", "nearest_triangle", "nearest_inside", "face_contacts", "face_contacts_textured",
             "edge_contacts", "vertex_contacts"}
    fp, fs = kernel_forces(sim, names)
    lat = sim.model.lattice
    tex_mask = sim.model.tri_textured.numpy().astype(bool)
    r_lat = {"tris": lat.tris.astype(np.int64), "tri_uv": lat.tri_uv}
    fp_ref, fs_ref, contacts = ref.sphere_contact(x, v, r_lat, np.array(CONTACT_CASES[case]), u, 0.5, 1e4, 10.0,
                                                  tex_mask, h, n, 0.05 if textured else 0.0,
                                                  contact_damping=damping_model, damping_depth=0.02,
                                                  textured_contact=textured_contact)
    assert contacts, "the case must produce a contact"
    np.testing.assert_allclose(fs[0], fs_ref, atol=1e-9 * max(1.0, np.abs(fs_ref).max()))
    np.testing.assert_allclose(fp, fp_ref, atol=1e-9 * max(1.0, np.abs(fs_ref).max()))
    kinds = {c["kind"] for c in contacts}
    if case == "box_edge":
        assert kinds == {"edge"}
    if case == "box_corner":
        assert kinds == {"vertex"}
    if case == "shared_diagonal":
        assert len(contacts) == 1


@pytest.mark.parametrize("textured", [False, True])
def test_paper_trajectory_float64_matches_reference(textured):
    """The whole experiment: Warp float64 and the NumPy reference compute the same thing."""
    over = {"texture.enabled": textured, "simulation.precision": "float64", "simulation.steps": 400}
    r = ref.simulate(PAPER_SCENE, over)
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE, over), device="cpu")
    res = sim.run(400)
    np.testing.assert_allclose(res.sphere_q[:, 0, 0], r["sphere"][:, :3], atol=1e-10)
    np.testing.assert_allclose(sim.points(), r["points"], atol=1e-10)


@pytest.mark.parametrize("textured", [True, False])
def test_paper_trajectory_textured_contact_rules_match_reference(textured):
    """The paper run (1000 steps) under either textured_contact rule is the reference's (MODEL.md's face_region
    rule): the sphere meets face contacts only, none from behind a textured plane outside the object
    (docs/contact.md); without texture the nearest pass is not launched at all."""
    base = {"simulation.precision": "float64", "simulation.steps": 1000, "texture.enabled": textured}
    r = ref.simulate(PAPER_SCENE, base)
    for rule in ("face_region", "nearest"):
        sim = wr.Simulator(wr.load_scene(PAPER_SCENE, {**base, "contact.textured_contact": rule}), device="cpu")
        res = sim.run(1000)
        np.testing.assert_allclose(res.sphere_q[:, 0, 0], r["sphere"][:, :3], atol=1e-10)
        np.testing.assert_allclose(sim.points(), r["points"], atol=1e-10)
        assert ("nearest_inside" in {ln.name for ln in sim.launches()}) == (rule == "nearest" and textured)


@pytest.mark.parametrize("textured", [False, True])
def test_paper_trajectory_hunt_crossley_matches_reference(textured):
    """contact.damping_model = "hunt_crossley" on the sphere and the floor, through the sphere's landing (about
    0.5 s: 650 steps), Warp float64 vs the reference; the test can fail: the linear run differs by centimetres."""
    over = {"texture.enabled": textured, "simulation.precision": "float64", "simulation.steps": 650,
            "contact.damping_model": "hunt_crossley"}
    r = ref.simulate(PAPER_SCENE, over)
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE, over), device="cpu")
    res = sim.run(650)
    np.testing.assert_allclose(res.sphere_q[:, 0, 0], r["sphere"][:, :3], atol=1e-10)
    np.testing.assert_allclose(sim.points(), r["points"], atol=1e-10)
    linear = wr.Simulator(wr.load_scene(PAPER_SCENE, {**over, "contact.damping_model": "linear"}), device="cpu")
    assert np.abs(linear.run(650).sphere_q[:, 0, 0] - r["sphere"][:, :3]).max() > 1e-2


def test_floor_friction_matches_reference():
    """Coulomb floor friction (option mu_floor) on the object and the sphere, against the reference."""
    over = {"texture.enabled": False, "simulation.precision": "float64", "simulation.steps": 700,
            "floor.friction": 0.5, "sphere.velocity": [1.0, 0.0, 0.5]}
    r = ref.simulate(PAPER_SCENE, over)
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE, over), device="cpu")
    res = sim.run(700)
    np.testing.assert_allclose(res.sphere_q[:, 0, 0], r["sphere"][:, :3], atol=1e-9)
    np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9)


@pytest.mark.parametrize("over", [{"material.voigt_damping": "axial"}, {"simulation.edge_state_update": "end_of_step"},
                                  {"simulation.substeps": 2}, {"material.shape_forces": "gradient"},
                                  {"contact.damping_model": "hunt_crossley", "floor.friction": 0.4,
                                   "sphere.velocity": [1.0, 0.0, 0.5], "simulation.steps": 650},
                                  {"object.mass_distribution": "volume", "simulation.dt": 2.5e-4,
                                   "simulation.steps": 800}])
def test_options_match_reference(over):
    over = {"simulation.precision": "float64", "simulation.steps": 300, **over}
    r = ref.simulate(PAPER_SCENE, over)
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE, over), device="cpu")
    res = sim.run(over["simulation.steps"])
    np.testing.assert_allclose(res.sphere_q[:, 0, 0], r["sphere"][:, :3], atol=1e-9)
    np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9)
