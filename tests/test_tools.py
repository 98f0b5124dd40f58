"""Tools other than a sphere (issue 18): the capsule, as the dropped body and as the haptic pointer.

A capsule is the segment [c - h, c + h] swept by its radius (docs/model.md §5.11); against each contact feature it
acts as the sphere centred at the segment point that counts for that feature. Checked against the float64
reference (tests/reference.py ``capsule_contact``, written from docs/model.md's text), against the sphere it
reduces to, and CPU against CUDA.
"""

import numpy as np
import pytest
import reference as ref
from conftest import DEVICES
from test_kernels_reference import assign, kernel_forces, tiny_scene

import warp_rheo as wr
from warp_rheo.paper import PAPER_SCENE
from warp_rheo.scene import SceneError, scene_from_dict
from warp_rheo.textures import save_png

CONTACT_NAMES = {"face_contacts", "face_contacts_textured", "edge_contacts", "vertex_contacts"}
# capsule poses (centre, half axis) about the tiny scene's box (x, y in [-0.5, 0.5], z in [-0.75, 0.75])
POSES = {
    "flat_on_top": ((0.1, 0.5 + 0.5 - 0.04, 0.05), (0.35, 0.0, 0.1)),
    "tilted_on_top": ((-0.05, 0.5 + 0.5 + 0.2, 0.1), (0.2, 0.3, -0.1)),
    "across_edge": ((0.55, 0.55 + 0.2, 0.0), (0.0, 0.0, 0.3)),
    "at_corner": ((0.75, 0.7, 0.95), (0.3, 0.1, 0.0)),
    "vertical_on_side": ((0.5 + 0.5 - 0.03, 0.1, 0.2), (0.0, 0.3, 0.0)),
}


def _capsule_sim(device, centre, half, textured=False, tmp_path=None):
    tex = {"enabled": False}
    if textured:
        h, n = ref.paper_slope_images(64, 0.3, 1.0)
        save_png(tmp_path / "h.png", h)
        save_png(tmp_path / "n.png", n)
        tex = {"enabled": True, "faces": ["+y", "+x"], "height_map": str(tmp_path / "h.png"),
               "normal_map": str(tmp_path / "n.png"), "height_scale": 0.05}
    half = np.asarray(half, dtype=np.float64)
    sc = tiny_scene("float64", sphere={"enabled": True, "radius": 0.5, "position": list(centre), "shape": "capsule",
                                       "half_length": float(np.linalg.norm(half)), "axis": list(half)},
                    texture=tex)
    return wr.Simulator(sc, device=device, path="scatter"), tex


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("textured", [False, True])
@pytest.mark.parametrize("pose", sorted(POSES))
def test_capsule_contact_matches_reference(device, pose, textured, tmp_path):
    centre, half = (np.asarray(z, dtype=np.float64) for z in POSES[pose])
    sim, tex = _capsule_sim(device, centre, half, textured, tmp_path)
    rng = np.random.default_rng(5)
    x = sim.points() + rng.normal(scale=0.004, size=sim.points().shape)
    v = rng.normal(scale=0.2, size=x.shape)
    assign(sim, x, v, sim.voigt_fraction())
    u = np.array([0.1, -1.0, 0.05])
    sim.state.sphere_qd.assign(u[None, None])
    fp, fs = kernel_forces(sim, CONTACT_NAMES)
    lat = sim.model.lattice
    h, n = ref.paper_slope_images(64, 0.3, 1.0) if textured else (None, None)
    fp_ref, fs_ref, contacts = ref.capsule_contact(
        x, v, {"tris": lat.tris.astype(np.int64), "tri_uv": lat.tri_uv}, centre - half, centre + half, u, 0.5, 1e4,
        10.0, sim.model.tri_textured.numpy().astype(bool), h, n, 0.05 if textured else 0.0)
    assert contacts, "the pose must produce a contact"
    scale = max(1.0, np.abs(fs_ref).max())
    np.testing.assert_allclose(fs[0], fs_ref, atol=1e-9 * scale)
    np.testing.assert_allclose(fp, fp_ref, atol=1e-9 * scale)
    # Newton's third law: what the object gets, the capsule gets back
    np.testing.assert_allclose(fp.sum(0), -fs[0], atol=1e-9 * scale)
    if pose == "flat_on_top":  # parallel to the top face: one contact per triangle its axis crosses, each phi
        phi = 0.04
        assert {c["kind"] for c in contacts} == {"face"}
        assert len(contacts) >= 2
        if not textured:
            np.testing.assert_allclose([c["phi"] for c in contacts], phi, atol=2e-2)


def test_reference_capsule_of_length_zero_is_the_sphere():
    lat = ref.build_lattice(3, 3, 4, 0.5, (0.0, 0.0, 0.0))
    r_lat = {"tris": lat["tris"], "tri_uv": lat["tri_uv"]}
    rng = np.random.default_rng(0)
    x = lat["points"] + rng.normal(scale=0.01, size=lat["points"].shape)
    v = rng.normal(scale=0.1, size=x.shape)
    textured = np.zeros(len(lat["tris"]), dtype=bool)
    hits = 0
    for _ in range(40):
        p = rng.uniform(-1.1, 1.1, 3) * np.array([1.0, 1.0, 1.3])
        u = rng.normal(size=3)
        a = ref.sphere_contact(x, v, r_lat, p, u, 0.5, 1e4, 10.0, textured)
        b = ref.capsule_contact(x, v, r_lat, p, p, u, 0.5, 1e4, 10.0, textured)
        np.testing.assert_allclose(b[1], a[1], atol=1e-9)
        np.testing.assert_allclose(b[0], a[0], atol=1e-9)
        hits += bool(a[2])
    assert hits >= 5


def test_vertical_capsule_over_a_face_is_its_lower_sphere():
    """Closed form: a vertical capsule over the top face touches it with its lower end's sphere only."""
    lat = ref.build_lattice(3, 3, 4, 0.5, (0.0, 0.0, 0.0))
    r_lat = {"tris": lat["tris"], "tri_uv": lat["tri_uv"]}
    x, v = lat["points"], np.zeros_like(lat["points"])
    textured = np.zeros(len(lat["tris"]), dtype=bool)
    low, high = np.array([0.1, 0.5 + 0.5 - 0.03, 0.2]), np.array([0.1, 1.6, 0.2])
    fp, fc, contacts = ref.capsule_contact(x, v, r_lat, low, high, np.zeros(3), 0.5, 1e4, 10.0, textured)
    assert len(contacts) == 1 and contacts[0]["kind"] == "face"
    np.testing.assert_allclose(fc, [0.0, 1e4 * 0.03, 0.0], atol=1e-9)


def test_sphere_in_a_capsule_scene_is_bitwise_the_sphere():
    """A scene with a capsule compiles the capsule contact; its sphere (half axis 0) moves exactly as without."""
    over = {"simulation.precision": "float64", "pointer.enabled": True, "pointer.position": [6.0, 6.0, 6.0],
            "texture.enabled": False}
    plain = wr.Simulator(wr.load_scene(PAPER_SCENE, over), device="cpu", path="scatter")
    caps = wr.Simulator(wr.load_scene(PAPER_SCENE, {**over, "pointer.shape": "capsule", "pointer.half_length": 0.2}),
                        device="cpu", path="scatter")
    assert caps.model.features.capsules and not plain.model.features.capsules
    a, b = plain.run(500), caps.run(500)
    assert np.array_equal(a.sphere_q[:, 0, 0], b.sphere_q[:, 0, 0])
    assert np.array_equal(plain.points(), caps.points())


CAPSULE_DROP = {"simulation.precision": "float64", "object.points_per_side": [4, 4, 4], "object.spacing": 0.9,
                "sphere.shape": "capsule", "sphere.radius": 0.3, "sphere.half_length": 0.6,
                "sphere.axis": [1.0, 0.0, 0.3], "sphere.position": [-1.3, 1.2, 0.1],
                "object.center": [-1.0, -0.65, 0.0]}


@pytest.mark.parametrize("textured", [False, True])
def test_capsule_drop_float64_matches_reference(textured):
    """The paper's drop with a tilted capsule, Warp float64 against the reference, through the impact."""
    over = {**CAPSULE_DROP, "texture.enabled": textured}
    steps = 350
    r = ref.simulate(PAPER_SCENE, over, steps=steps)
    res = {}
    for path in ("scatter", "fused"):
        sim = wr.Simulator(wr.load_scene(PAPER_SCENE, over), device="cpu", path=path)
        res[path] = sim.run(steps).sphere_q[:, 0, 0]
        np.testing.assert_allclose(res[path], r["sphere"][:, :3], atol=1e-9)
        np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9)
    # it did land: the object (resting on the floor, its top at 0.7 m) stopped the capsule's fall
    assert r["sphere"][:, 1].min() - 0.3 < 0.7 and r["sphere"][-1, 4] > -9.8 * steps * 1e-3 + 1.0


@pytest.mark.parametrize("device", DEVICES)
def test_capsule_drop_float32_near_float64(device):
    over = dict(CAPSULE_DROP)
    r = ref.simulate(PAPER_SCENE, over, steps=350)
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE, {**over, "simulation.precision": "float32"}), device=device)
    q = sim.run(350).sphere_q[:, 0, 0]
    assert np.abs(q - r["sphere"][:, :3]).max() < 1e-4


def test_capsule_on_the_floor_rests_at_its_radius():
    """No object under it: a horizontal capsule settles on the floor with its axis a radius (plus the sag) up."""
    sc = wr.load_scene(PAPER_SCENE, {**CAPSULE_DROP, "sphere.position": [5.0, 0.0, 0.0], "sphere.axis": [0, 0, 1],
                                     "texture.enabled": False})
    sim = wr.Simulator(sc, device="cpu")
    q = sim.run(3000).sphere_q[-1, 0, 0]
    sag = 1.0 * 9.8 / 1e5  # m g / k_floor
    assert abs(q[1] - (-2.0 + 0.3 - sag)) < 1e-4
    # a vertical one rests on its lower end
    sc = wr.load_scene(PAPER_SCENE, {**CAPSULE_DROP, "sphere.position": [5.0, 0.0, 0.0], "sphere.axis": [0, 1, 0],
                                     "texture.enabled": False})
    q = wr.Simulator(sc, device="cpu").run(3000).sphere_q[-1, 0, 0]
    assert abs(q[1] - (-2.0 + 0.3 + 0.6 - sag)) < 1e-4


@pytest.mark.parametrize("over,message", [
    ({"sphere.shape": "capsule"}, "sphere.half_length"),
    ({"sphere.shape": "capsule", "sphere.half_length": 0.2, "sphere.axis": [0, 0, 0]}, "sphere.axis"),
    ({"sphere.half_length": 0.2}, "only a capsule"),
    ({"pointer.enabled": True, "pointer.shape": "capsule", "pointer.half_length": 0.1,
      "contact.textured_contact": "nearest"}, "supports spheres only"),
    ({"sphere.shape": "cube"}, "sphere.shape"),
])
def test_bad_capsule_settings_are_one_line(over, message):
    tables = {}
    for k, v in over.items():
        s, key = k.split(".")
        tables.setdefault(s, {})[key] = v
    with pytest.raises(SceneError, match=message):
        scene_from_dict(tables)
