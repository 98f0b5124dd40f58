"""The rigid box tool (issue 18): ``sphere.shape = "box"`` and ``pointer.shape = "box"``.

A rounded box is a core box (centre c, axes R, half extents h) swept by its radius (docs/model.md §5.11b); against
each contact feature it acts as the sphere centred at the core point that counts for that feature. Checked against
the float64 reference (tests/reference.py ``box_contact``, written from docs/model.md's text, with its own
vertex enumeration and closed-form segment distance), against closed forms (flat on the floor, flat on the
object's top face), against the sphere it reduces to, and CPU against CUDA.
"""

import functools
from pathlib import Path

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
BOX_SCENE = Path(__file__).resolve().parent.parent / "scenes" / "box_drop.toml"
RADIUS = 0.1  # the rounding of the test boxes [m]
# box poses (centre, half extents, rotate [deg]) about the tiny scene's object (x, y in [-0.5, 0.5],
# z in [-0.75, 0.75], spacing 0.5)
POSES = {
    "flat_on_top": ((0.07, 0.5 + RADIUS - 0.03 + 0.1, 0.03), (0.3, 0.1, 0.25), (0.0, 0.0, 0.0)),
    "tilted_on_top": ((-0.04, 0.5 + 0.23, 0.11), (0.25, 0.1, 0.2), (15.0, 30.0, 20.0)),
    "corner_down": ((0.12, 0.5 + 0.27, -0.06), (0.15, 0.15, 0.15), (45.0, 35.26, 0.0)),
    "edge_on_rim": ((0.5 + 0.2, 0.5 + 0.2, 0.05), (0.25, 0.18, 0.3), (3.0, 4.0, 45.0)),
    "on_side": ((0.5 + 0.22, 0.05, -0.1), (0.15, 0.3, 0.2), (10.0, 0.0, 8.0)),
    "at_corner": ((0.5 + 0.12, 0.5 + 0.12, 0.75 + 0.12), (0.1, 0.12, 0.08), (20.0, 40.0, 10.0)),
}


def _textures(tmp_path):
    h, n = ref.paper_slope_images(64, 0.3, 1.0)
    save_png(tmp_path / "h.png", h)
    save_png(tmp_path / "n.png", n)
    return {"enabled": True, "faces": ["+y", "+x"], "height_map": str(tmp_path / "h.png"),
            "normal_map": str(tmp_path / "n.png"), "height_scale": 0.05}


def _box_sim(device, centre, half, rotate, textured=False, tmp_path=None, precision="float64"):
    tex = _textures(tmp_path) if textured else {"enabled": False}
    sc = tiny_scene(precision, sphere={"enabled": True, "radius": RADIUS, "position": list(centre), "shape": "box",
                                       "half_extents": list(half), "rotate": list(rotate)}, texture=tex)
    return wr.Simulator(sc, device=device, path="scatter")


def _reference(sim, x, v, u, centre, half, rotate, textured):
    lat = sim.model.lattice
    h_img, n_img = ref.paper_slope_images(64, 0.3, 1.0) if textured else (None, None)
    rot, h = ref.box_frame(half, rotate)
    return ref.box_contact(x, v, {"tris": lat.tris.astype(np.int64), "tri_uv": lat.tri_uv}, centre, rot, h, u,
                           RADIUS, 1e4, 10.0, sim.model.tri_textured.numpy().astype(bool), h_img, n_img,
                           0.05 if textured else 0.0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("textured", [False, True])
@pytest.mark.parametrize("pose", sorted(POSES))
def test_box_contact_matches_reference(device, pose, textured, tmp_path):
    centre, half, rotate = (np.asarray(z, dtype=np.float64) for z in POSES[pose])
    sim = _box_sim(device, centre, half, rotate, textured, tmp_path)
    rng = np.random.default_rng(7)
    x = sim.points() + rng.normal(scale=0.004, size=sim.points().shape)
    v = rng.normal(scale=0.2, size=x.shape)
    assign(sim, x, v, sim.voigt_fraction())
    u = np.array([0.1, -1.0, 0.05])
    sim.state.sphere_qd.assign(u[None, None])
    fp, fs = kernel_forces(sim, CONTACT_NAMES)
    fp_ref, fs_ref, contacts = _reference(sim, x, v, u, centre, half, rotate, textured)
    assert contacts, "the pose must produce a contact"
    scale = max(1.0, np.abs(fs_ref).max())
    np.testing.assert_allclose(fs[0], fs_ref, atol=1e-9 * scale)
    np.testing.assert_allclose(fp, fp_ref, atol=1e-9 * scale)
    # Newton's third law: what the object gets, the box gets back
    np.testing.assert_allclose(fp.sum(0), -fs[0], atol=1e-9 * scale)


def test_pointer_box_contact_matches_reference():
    """The haptic proxy as a box (sphere index 1, its frame row after the dropped sphere's): the same contact."""
    centre, half, rotate = (np.asarray(z, dtype=np.float64) for z in POSES["tilted_on_top"])
    sc = tiny_scene("float64", sphere={"enabled": True, "position": [5.0, 5.0, 5.0]},
                    pointer={"enabled": True, "radius": RADIUS, "position": list(centre), "shape": "box",
                             "half_extents": list(half), "rotate": list(rotate)})
    sim = wr.Simulator(sc, device="cpu", path="scatter")
    assert sim.model.sphere_names == ["sphere", "pointer"]
    x = sim.points()
    v = np.zeros_like(x)
    fp, _ = kernel_forces(sim, CONTACT_NAMES)
    fs = sim.state.sphere_f.numpy()[0].astype(np.float64)
    fp_ref, fs_ref, contacts = _reference(sim, x, v, np.zeros(3), centre, half, rotate, False)
    assert contacts
    np.testing.assert_allclose(fs[1], fs_ref, atol=1e-9 * np.abs(fs_ref).max())
    np.testing.assert_allclose(fs[0], 0.0)
    np.testing.assert_allclose(fp, fp_ref, atol=1e-9 * np.abs(fs_ref).max())


def test_reference_box_of_size_zero_is_the_sphere():
    lat = ref.build_lattice(3, 3, 4, 0.5, (0.0, 0.0, 0.0))
    r_lat = {"tris": lat["tris"], "tri_uv": lat["tri_uv"]}
    rng = np.random.default_rng(0)
    x = lat["points"] + rng.normal(scale=0.01, size=lat["points"].shape)
    v = rng.normal(scale=0.1, size=x.shape)
    textured = np.zeros(len(lat["tris"]), dtype=bool)
    rot, h = ref.box_frame((0.0, 0.0, 0.0), (10.0, 20.0, 30.0))
    hits = 0
    for _ in range(40):
        p = rng.uniform(-1.1, 1.1, 3) * np.array([1.0, 1.0, 1.3])
        u = rng.normal(size=3)
        a = ref.sphere_contact(x, v, r_lat, p, u, 0.5, 1e4, 10.0, textured)
        b = ref.box_contact(x, v, r_lat, p, rot, h, u, 0.5, 1e4, 10.0, textured)
        np.testing.assert_allclose(b[1], a[1], atol=1e-9)
        np.testing.assert_allclose(b[0], a[0], atol=1e-9)
        hits += bool(a[2])
    assert hits >= 5


@pytest.mark.parametrize("device", DEVICES)
def test_box_flat_on_the_top_face_by_hand(device):
    """Closed form: a box lying flat over the whole top face, its core a gap g above it: every top triangle (2 per
    top cell, 12) makes one face contact of depth r - g straight up, nothing else touches; the total is
    12 k (r - g) and the object gets it back."""
    gap = 0.03
    half = (0.62, 0.12, 0.91)  # wider than the top face (x in [-0.5, 0.5], z in [-0.75, 0.75])
    centre = (0.013, 0.5 + gap + half[1], -0.021)
    sim = _box_sim(device, centre, half, (0.0, 0.0, 0.0))
    fp, fs = kernel_forces(sim, CONTACT_NAMES)
    expected = 12 * 1e4 * (RADIUS - gap)
    np.testing.assert_allclose(fs[0], [0.0, expected, 0.0], atol=1e-9 * expected)
    np.testing.assert_allclose(fp.sum(0), [0.0, -expected, 0.0], atol=1e-9 * expected)
    top = np.flatnonzero(np.isclose(sim.points()[:, 1], 0.5))
    assert np.abs(np.delete(fp, top, axis=0)).max() == 0.0  # only the top face's points are pushed
    # the reference agrees, contact by contact
    _, fs_ref, contacts = _reference(sim, sim.points(), np.zeros_like(fp), np.zeros(3), np.asarray(centre),
                                     half, (0.0, 0.0, 0.0), False)
    assert len(contacts) == 12 and {c["kind"] for c in contacts} == {"face"}
    np.testing.assert_allclose([c["phi"] for c in contacts], RADIUS - gap, atol=1e-12)
    np.testing.assert_allclose(fs_ref, fs[0], atol=1e-9 * expected)


def test_sphere_in_a_box_scene_is_bitwise_the_sphere():
    """A scene with a box compiles the box contact; its sphere (a core of size 0) moves exactly as without."""
    over = {"simulation.precision": "float64", "pointer.enabled": True, "pointer.position": [6.0, 6.0, 6.0],
            "texture.enabled": False}
    plain = wr.Simulator(wr.load_scene(PAPER_SCENE, over), device="cpu", path="scatter")
    boxed = wr.Simulator(wr.load_scene(PAPER_SCENE, {**over, "pointer.shape": "box",
                                                     "pointer.half_extents": [0.2, 0.1, 0.15],
                                                     "pointer.rotate": [10.0, 0.0, 30.0]}),
                         device="cpu", path="scatter")
    assert boxed.model.features.boxes and not plain.model.features.boxes
    a, b = plain.run(500), boxed.run(500)
    assert np.array_equal(a.sphere_q[:, 0, 0], b.sphere_q[:, 0, 0])
    assert np.array_equal(plain.points(), boxed.points())


BOX_DROP = {"simulation.precision": "float64", "object.points_per_side": [4, 4, 4], "object.spacing": 0.9,
            "sphere.shape": "box", "sphere.radius": 0.1, "sphere.half_extents": [0.45, 0.15, 0.3],
            "sphere.rotate": [12.0, 25.0, 8.0], "sphere.position": [-1.3, 1.2, 0.1],
            "object.center": [-1.0, -0.65, 0.0]}


@functools.cache
def _reference_drop(textured: bool, steps: int = 300) -> dict:
    return ref.simulate(PAPER_SCENE, {**BOX_DROP, "texture.enabled": textured}, steps=steps)


@pytest.mark.parametrize("textured", [False, True])
def test_box_drop_float64_matches_reference(textured):
    """The paper's drop with a tilted box, Warp float64 against the reference, through the impact."""
    over = {**BOX_DROP, "texture.enabled": textured}
    steps = 300
    r = _reference_drop(textured, steps)
    for path in ("scatter", "fused"):
        sim = wr.Simulator(wr.load_scene(PAPER_SCENE, over), device="cpu", path=path)
        q = sim.run(steps).sphere_q[:, 0, 0]
        np.testing.assert_allclose(q, r["sphere"][:, :3], atol=1e-9)
        np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9)
    # it did land: the object (resting on the floor, its top at 0.7 m) stopped the box's fall
    reach = float(np.abs(ref.box_frame((0.45, 0.15, 0.3), (12.0, 25.0, 8.0))[0][1]) @ [0.45, 0.15, 0.3])
    assert r["sphere"][:, 1].min() - 0.1 - reach < 0.7 and r["sphere"][-1, 4] > -9.8 * steps * 1e-3 + 1.0


@pytest.mark.parametrize("device", DEVICES)
def test_box_drop_float32_near_float64(device):
    r = _reference_drop(True)  # the paper scene's texture
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE, {**BOX_DROP, "simulation.precision": "float32",
                                                   "texture.enabled": True}), device=device)
    q = sim.run(300).sphere_q[:, 0, 0]
    assert np.abs(q - r["sphere"][:, :3]).max() < 1e-4


@pytest.mark.parametrize("rotate", [(0.0, 0.0, 0.0), (30.0, 0.0, 20.0)])
def test_box_on_the_floor_rests_on_its_lowest_point(rotate):
    """No object under it: the box settles with its lowest point on the floor, the floor's force its weight:
    c_y = floor_y + r + sum_i h_i |R_yi| - m g / k_floor."""
    sc = wr.load_scene(PAPER_SCENE, {**BOX_DROP, "sphere.position": [5.0, 0.0, 0.0], "sphere.rotate": list(rotate),
                                     "texture.enabled": False})
    q = wr.Simulator(sc, device="cpu").run(3000).sphere_q[-1, 0, 0]
    rot, h = ref.box_frame(BOX_DROP["sphere.half_extents"], rotate)
    sag = 1.0 * 9.8 / 1e5  # m g / k_floor
    assert abs(q[1] - (-2.0 + 0.1 + float(np.abs(rot[1]) @ h) - sag)) < 1e-6


@pytest.mark.parametrize("over,message", [
    ({"sphere.shape": "box"}, "sphere.half_extents: a box needs three half extents > 0"),
    ({"sphere.shape": "box", "sphere.half_extents": [0.1, -0.2, 0.1]}, "sphere.half_extents"),
    ({"sphere.shape": "box", "sphere.half_extents": [0.1, 0.0, 0.1]}, "sphere.half_extents"),
    ({"sphere.shape": "box", "sphere.half_extents": [0.1, float("nan"), 0.1]}, "must be finite"),
    ({"sphere.shape": "box", "sphere.half_extents": [0.1, 0.1]}, "list of 3 numbers"),
    ({"sphere.shape": "box", "sphere.half_extents": [0.1, 0.1, 0.1], "sphere.rotate": [0.0, float("inf"), 0.0]},
     "must be finite"),
    ({"sphere.half_extents": [0.1, 0.1, 0.1]}, "only a box has one"),
    ({"pointer.rotate": [0.0, 10.0, 0.0]}, "only a box has one"),
    ({"sphere.shape": "box", "sphere.half_extents": [0.1, 0.1, 0.1], "sphere.half_length": 0.2}, "only a capsule"),
    ({"pointer.enabled": True, "pointer.shape": "box", "pointer.half_extents": [0.1, 0.1, 0.1],
      "contact.textured_contact": "nearest"}, "supports spheres only"),
    ({"sphere.shape": "capsule", "sphere.half_length": 0.2, "pointer.enabled": True, "pointer.shape": "box",
      "pointer.half_extents": [0.1, 0.1, 0.1]}, "a capsule and a box in one scene"),
])
def test_bad_box_settings_are_one_line(over, message):
    tables = {}
    for k, v in over.items():
        s, key = k.split(".")
        tables.setdefault(s, {})[key] = v
    with pytest.raises(SceneError, match=message) as err:
        scene_from_dict(tables)
    assert "\n" not in str(err.value)


def test_box_stage_is_a_scaled_cube(tmp_path):
    """USD: the box is a Cube (size 2) with a fixed orient and scale (its outside, half extents + radius) under
    the time-sampled translate; the stage re-reads as the same scene."""
    pxr = pytest.importorskip("pxr")
    from warp_rheo.runner import run_scene
    from warp_rheo.usd_io import scene_from_stage

    scene = wr.load_scene(BOX_SCENE, {"simulation.steps": 30, "pointer.enabled": True, "pointer.shape": "box",
                                      "pointer.half_extents": [0.05, 0.02, 0.04], "pointer.position": [3.0, 3.0, 3.0]})
    stage_path = tmp_path / "box.usda"
    run_scene(scene, tmp_path, device="cpu", usd_path=stage_path, usd_every=10)
    stage = pxr.Usd.Stage.Open(str(stage_path))
    for name, body in (("Sphere", scene.sphere), ("Pointer", scene.pointer)):
        cube = pxr.UsdGeom.Cube(stage.GetPrimAtPath(f"/World/{name}"))
        assert cube and cube.GetSizeAttr().Get() == 2.0
        ops = cube.GetOrderedXformOps()
        assert [op.GetOpName() for op in ops] == ["xformOp:translate", "xformOp:orient", "xformOp:scale"]
        assert ops[0].GetTimeSamples() == [0.0, 1.0, 2.0, 3.0]
        m = cube.ComputeLocalToWorldTransform(pxr.Usd.TimeCode(0.0))
        rot, h = ref.box_frame(body.half_extents, body.rotate)
        corner = np.array(m.Transform(pxr.Gf.Vec3d(1.0, 1.0, 1.0))) - np.array(m.ExtractTranslation())
        np.testing.assert_allclose(corner, rot @ (h + body.radius), atol=1e-6)
    again = scene_from_stage(stage_path)
    assert again.sphere.shape == "box" and again.sphere.half_extents == scene.sphere.half_extents
    assert again.sphere.rotate == scene.sphere.rotate


def test_box_drop_scene_runs_from_the_cli(tmp_path):
    """``warp-rheo run scenes/box_drop.toml``: the box lands on the textured top face and stays on it."""
    from warp_rheo.cli import main
    from warp_rheo.io import read_sphere_csv

    assert main(["run", str(BOX_SCENE), "--device", "cpu", "--steps", "700", "--out", str(tmp_path), "--quiet"]) == 0
    q = read_sphere_csv(tmp_path / "sphere.csv")
    scene = wr.load_scene(BOX_SCENE)
    rot, h = ref.box_frame(scene.sphere.half_extents, scene.sphere.rotate)
    lowest = q[:, 3] - scene.sphere.radius - float(np.abs(rot[1]) @ h)
    top = 1.0  # the object's top face (centre -0.5, 3 m tall) at rest
    assert lowest[0] > top + 0.9 and lowest.min() < top and lowest[-1] > top - 0.3 - 0.1  # on it, in the texture
    assert np.isfinite(q).all()


def test_bad_box_settings_exit_2_with_one_line(capsys):
    from warp_rheo.cli import main

    assert main(["run", str(BOX_SCENE), "--steps", "1", "--set", "sphere.half_extents=[0.1, -1, 0.1]"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "sphere.half_extents" in err


def test_haptic_box_proxy_presses_the_object_in_lockstep():
    """The haptic pointer as a box (scenes/haptic_poke.toml with a box proxy, lifted by its reach so that its
    lowest point keeps the scene's gap): the scripted press touches the face and the device force stays safe."""
    from warp_rheo.haptics.bridge import TRACE_COLUMNS
    from warp_rheo.haptics.scripts import builtin_script
    from warp_rheo.haptics.session import (
        device_spec,
        make_workspace,
        run_session,
        solver_factory,
        surface_gap,
        untextured_twin,
    )

    poke = Path(__file__).resolve().parent.parent / "scenes" / "haptic_poke.toml"
    sphere = wr.load_scene(poke, {"contact.textured_contact": "face_region"})  # "nearest" is for spheres only
    half, rotate = [0.06, 0.03, 0.05], [0.0, 20.0, 0.0]
    rot, h = ref.box_frame(half, rotate)
    reach = float(np.abs(rot[1]) @ h)
    p = sphere.pointer.position
    scene = sphere.with_overrides({"pointer.shape": "box", "pointer.half_extents": half, "pointer.rotate": rotate,
                                   "pointer.position": [p[0], p[1] + reach, p[2]]})
    # the gap is measured from the proxy's lowest point: the same as the sphere's
    assert surface_gap(scene) == pytest.approx(surface_gap(sphere), abs=1e-12)
    twin = untextured_twin(scene)
    assert surface_gap(twin, textured=False) == pytest.approx(surface_gap(scene), abs=1e-12)
    script = builtin_script("press_slide", approach=surface_gap(scene) / 2.0).stretched(1.2)
    res = run_session(scene, device_spec("sim", script=script), 1.2, clock="lockstep",
                      make_solver=solver_factory("cpu"), warmup=False, workspace=make_workspace(scene, 2.0))
    s = res.summary
    assert s["force_max_n"] <= 9.0 + 1e-9 and s["stale_force_violations"] == 0
    raw = np.linalg.norm(res.trace[:, [TRACE_COLUMNS.index(n) for n in ("raw_fx", "raw_fy", "raw_fz")]], axis=1)
    assert raw.max() > 5.0  # pressed into the object


def test_worlds_with_different_boxes_each_run_as_alone():
    """A batch of worlds whose boxes differ in size and orientation (and a box pointer, far away): each world's
    frame rows are its own, so each runs bitwise as it does alone."""
    base = wr.load_scene(PAPER_SCENE, {**BOX_DROP, "texture.enabled": False, "pointer.enabled": True,
                                       "pointer.position": [6.0, 6.0, 6.0], "pointer.shape": "box",
                                       "pointer.half_extents": [0.1, 0.05, 0.1]})
    other = base.with_overrides({"sphere.half_extents": [0.3, 0.25, 0.2], "sphere.rotate": [0.0, 40.0, 15.0],
                                 "pointer.half_extents": [0.1, 0.1, 0.1]})
    batch = wr.Simulator([base, other], device="cpu", path="scatter").run(250).sphere_q
    assert not np.array_equal(batch[:, 0], batch[:, 1])  # the boxes landed differently
    for w, scene in enumerate((base, other)):
        alone = wr.Simulator(scene, device="cpu", path="scatter").run(250).sphere_q
        assert np.array_equal(batch[:, w], alone[:, 0])
