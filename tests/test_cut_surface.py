"""Contacts on the active surface after a cut (docs/cutting.md §4): a sphere (and a capsule) dropped into a notch a
blade cut in the box touches the cut faces, pushed outward, and agrees with the float64 reference (which contacts
the active surface of its own tets) to 1e-9 m; a sphere where gone tets' faces were feels nothing; textured cut
faces (fracture.cut_height_map, cut_normal_map, their box-projected uv) against the reference; a scene without
fracture keeps the original boundary; bad input is one line."""

import functools
import tempfile
from pathlib import Path

import cut_scenes
import numpy as np
import pytest
import reference as ref
from conftest import DEVICES

import warp_rheo as wr
from warp_rheo.fracture import active_surface, contact_surface, cut_face_uv, topology
from warp_rheo.scene import SceneError, scene_from_dict
from warp_rheo.textures import TextureError, normal_map_from_height, save_png

# a blade cuts a notch down the middle of the box's top half in the first 40 steps (x = 0.03 .. -0.04, down to
# y = -1.0; the box spans y -1.95 .. -0.45); the sphere, thrown down at 3 m/s, passes the old top face at ~0.1 s
# and lands on the notch's cut faces
NOTCH = cut_scenes.BOX + """[sphere]
enabled = true
radius = 0.15
mass = 1.0
position = [0.02, 0.0, 0.1]
velocity = [0.0, -3.0, 0.0]
{shape}
""" + cut_scenes.NO_TEXTURE + cut_scenes.blade(50.0, 0.0, 0.04) + "{fracture}\n"
CAPSULE = 'shape = "capsule"\nhalf_length = 0.1\naxis = [0.0, 0.2, 1.0]'
CUT_TEXTURE = ('[fracture]\ncut_height_map = "cut_height.png"\ncut_normal_map = "cut_normal.png"\n'
               'cut_height_scale = 0.06')
STEPS = 300


def cut_images(folder: Path):
    """A 32 x 32 cross-section texture: bumps in the height map and the normal map of that height."""
    u = (np.arange(32) + 0.5) / 32
    height = np.clip(np.round(150 + 100 * np.sin(6 * np.pi * u)[None, :] * np.cos(4 * np.pi * u)[:, None]), 0,
                     255).astype(np.uint8)
    save_png(folder / "cut_height.png", height)
    save_png(folder / "cut_normal.png", normal_map_from_height(height, 0.06, 1.5, 1.5))


@functools.cache
def scene_file(shape: str = "", fracture: str = "") -> Path:
    folder = Path(tempfile.mkdtemp(prefix="cut_surface_"))
    cut_images(folder)
    path = folder / "notch.toml"
    path.write_text(NOTCH.format(shape=shape, fracture=fracture))
    return path


@functools.cache
def reference_run(shape: str = "", fracture: str = ""):
    """The float64 reference of the notch scene, and every face contact it made on a cut face along the way."""
    path = scene_file(shape, fracture)
    cut_contacts = []
    faces, face_tets, face_tri = None, None, None

    def observe(step, st):
        nonlocal faces, face_tets, face_tri
        if st["sphere"][1] > -0.5:
            return
        if faces is None:
            faces, face_tets, face_tri = ref.declared_faces(r0["points"], r0["tets"], r0["tris"])
        tris, ids, _ = ref.active_surface(faces, face_tets, st["tet_active"])
        lat = {"tris": tris, "tri_uv": np.zeros((len(tris), 3, 2)), "topology": ref.surface_topology(tris)}
        _, _, contacts = ref.sphere_contact(st["points"], st["velocities"], lat, st["sphere"][:3], st["sphere"][3:],
                                            0.15, 1.0e4, 0.0, np.zeros(len(tris), bool), manifold_edges=True)
        for c in contacts:
            if c["kind"] == "face" and face_tri[ids[c["tri"]]] < 0:
                a, b, cc = st["points"][tris[c["tri"]]]
                n = np.cross(b - a, cc - a)
                cut_contacts.append(float(c["force"] @ (n / np.linalg.norm(n))))

    r0 = ref.build_lattice(4, 4, 4, 0.5, [0.0, -1.2, 0.0])
    r = ref.simulate(path, steps=STEPS, on_step=None if (shape or fracture) else observe)
    return r, cut_contacts


def run(path, device, step_path, steps=STEPS):
    sim = wr.Simulator(wr.load_scene(path), device=device, path=step_path)
    sim.step(steps)
    return sim


# ---- the sphere against the cut faces -------------------------------------------------------------------------
def test_the_reference_sphere_lands_on_cut_faces_pushed_outward():
    """The reference sphere falls past the old top face (y -0.45) into the notch and meets its cut faces: face
    contacts on declared faces that were interior, each pushing the sphere out along the face's outward normal."""
    r, cut_contacts = reference_run()
    assert r["sphere"][:, 1].min() < -1.0  # past the old top face, down into the notch
    assert len(cut_contacts) > 10
    assert min(cut_contacts) > 0.0
    assert (~r["tet_active"]).sum() > 0
    whole = ref.simulate(scene_file(), steps=150, overrides={"blade.enabled": False})
    assert whole["sphere"][:, 1].min() > -0.45  # the same fall on the uncut box stops on its top face


def assert_matches_reference(sim, r):
    """The run's last sphere state and points equal the float64 reference run ``r`` to 1e-9."""
    q, qd = sim.sphere_state()
    np.testing.assert_allclose(q, r["sphere"][-1, :3], atol=1e-9, rtol=0)
    np.testing.assert_allclose(qd, r["sphere"][-1, 3:], atol=1e-9, rtol=0)
    np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9, rtol=0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("step_path", ["scatter", "fused"])
def test_sphere_in_a_notch_matches_the_float64_reference(device, step_path):
    r, _ = reference_run()
    sim = run(scene_file(), device, step_path)
    assert_matches_reference(sim, r)
    np.testing.assert_array_equal(sim.state.tet_active.numpy()[0].astype(bool), r["tet_active"])


def test_gpu_layout_on_the_cpu_matches_the_float64_reference():
    """The contacts' parallel layout (a thread a (sphere, face / edge / point), the GPU's) run on the CPU, on the
    fused path: the notch run = the float64 reference as the serial layout."""
    r, _ = reference_run()
    sim = wr.Simulator(wr.load_scene(scene_file()), device="cpu", path="fused")
    sim.serial = False
    assert any(ln.name == "break_tets" for ln in sim.launches())
    sim.step(STEPS)
    np.testing.assert_allclose(sim.sphere_state()[0], r["sphere"][-1, :3], atol=1e-9, rtol=0)
    np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9, rtol=0)


@pytest.mark.parametrize("device", DEVICES)
def test_capsule_in_a_notch_matches_the_float64_reference(device):
    r, _ = reference_run(CAPSULE)
    assert r["sphere"][:, 1].min() < -0.8  # down in the notch
    sim = run(scene_file(CAPSULE), device, "fused")
    assert_matches_reference(sim, r)


@pytest.mark.parametrize("device", DEVICES)
def test_textured_cut_faces_match_the_float64_reference(device):
    """The cut faces with their own height and normal maps in their box-projected uv: Warp = the reference, and
    the texture changes the run (the sphere ends elsewhere than on the plain cut faces)."""
    r, _ = reference_run("", CUT_TEXTURE)
    plain, _ = reference_run()
    assert np.abs(r["sphere"][-1] - plain["sphere"][-1]).max() > 1e-3
    for step_path in ("scatter", "fused"):
        sim = run(scene_file("", CUT_TEXTURE), device, step_path)
        assert_matches_reference(sim, r)


@pytest.mark.parametrize("device", DEVICES)
def test_faces_of_gone_tets_do_not_push(device):
    """After the cut, a sphere at rest where the old top face was (inside the notch, clear of every active face)
    falls freely: no contact force. The same sphere on the uncut box is pushed up by that face."""
    forces = {}
    for cut in (True, False):
        tables = {"simulation": {"precision": "float64", "gravity": [0.0, 0.0, 0.0]},
                  "object": {"points_per_side": [4, 4, 4], "spacing": 0.5, "center": [0.0, -1.2, 0.0], "mass": 20.0},
                  "floor": {"enabled": False}, "texture": {"enabled": False},
                  "sphere": {"enabled": True, "radius": 0.15, "mass": 1.0, "position": [0.02, 5.0, 0.1]},
                  "blade": {"enabled": cut, "a": [0.03, 1.0, -2.0], "b": [-0.04, 1.0, 2.0],
                            "velocity": [0.0, -50.0, 0.0], "start": 0.0, "stop": 0.04}}
        sim = wr.Simulator(scene_from_dict(tables), device=device, path="fused")
        sim.step(60)
        q = sim.state.sphere_q.numpy()
        q[0, 0] = (0.02, -0.35, 0.1)  # its bottom 0.05 below the old top face (y = -0.45), over the notch
        sim.state.sphere_q.assign(q)
        sim.state.sphere_qd.zero_()
        sim.step(1)
        forces[cut] = sim.sphere_state()[1] * 1.0 / 1e-3  # m dv / dt, gravity off
        if cut:
            tris = sim.surface_triangles()
            assert len(tris) > len(sim.model.lattice.tris)  # the cut opened faces
    np.testing.assert_array_equal(forces[True], 0.0)
    assert forces[False][1] > 1.0


def test_cut_faces_are_contact_faces_once_opened():
    """The contacts' declared faces: after the cut, the active faces the contacts take are the surface triangles
    of Simulator.surface_triangles (the same set, wound the same), among them cut faces (no boundary triangle)."""
    sim = run(scene_file(), "cpu", "fused", steps=60)
    surf = contact_surface(sim.model, sim.state)
    faces = surf.face_indices.numpy()
    side = sim.state.face_side.numpy()[0]
    wound = faces[side != 0].copy()
    wound[side[side != 0] < 0] = wound[side[side != 0] < 0][:, [0, 2, 1]]
    np.testing.assert_array_equal(wound, active_surface(sim, 0))
    face_tri = topology(sim.model.lattice)["face_tri"]
    assert np.sum((side != 0) & (face_tri < 0)) > 0


def test_cut_face_uv_is_the_box_projection():
    """A face across x takes (z, y), across y (x, z), across z (x, y), each over the rest bounding box."""
    pts = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 8.0], [1.0, 2.0, 4.0]])
    faces = np.array([[0, 2, 3], [0, 1, 3], [0, 1, 2], [1, 2, 4]])
    uv = cut_face_uv(pts, faces)
    np.testing.assert_allclose(uv[0], [[0, 0], [0, 1], [1, 0]])  # x = 0: (z / 8, y / 4)
    np.testing.assert_allclose(uv[1], [[0, 0], [1, 0], [0, 1]])  # y = 0: (x / 2, z / 8)
    np.testing.assert_allclose(uv[2], [[0, 0], [1, 0], [0, 1]])  # z = 0: (x / 2, y / 4)
    n = np.abs(np.cross(pts[2] - pts[1], pts[4] - pts[1]))  # (16, 8, 8): across x
    assert np.argmax(n) == 0
    np.testing.assert_allclose(uv[3], [[0, 0], [0, 1], [0.5, 0.5]])
    ref_uv = ref.box_projection_uv(pts, faces)
    np.testing.assert_allclose(uv, ref_uv, atol=0, rtol=0)


def test_without_fracture_the_contacts_keep_the_boundary():
    """No [fracture] or [blade]: the step binds the Model's own Surface and launches its contacts over the
    boundary triangles, surface edges and points, as before."""
    sim = wr.Simulator(wr.load_scene(scene_file()), device="cpu", path="scatter")
    assert sim.environment()["surface"] is not sim.model.surface  # with the blade: the active surface
    plain = wr.Simulator(scene_from_dict({"sphere": {"enabled": True}, "texture": {"enabled": False}}), device="cpu",
                         path="scatter")
    assert plain.environment()["surface"] is plain.model.surface
    m = plain.model
    dims = {ln.name: ln.dim for ln in plain.launches()}
    assert dims["face_contacts"][2] == len(m.lattice.tris)
    assert dims["edge_contacts"][2] == m.sedge.shape[0]
    assert dims["vertex_contacts"][2] == m.svert.shape[0]
    assert m.contact_sizes() == (len(m.lattice.tris), m.sedge.shape[0], m.svert.shape[0])


# ---- bad input ------------------------------------------------------------------------------------------------
def test_bad_cut_textures_are_one_line(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(NOTCH.format(shape="", fracture='[fracture]\ncut_height_map = "missing.png"'))
    with pytest.raises(TextureError, match="missing.png") as err:
        wr.Simulator(wr.load_scene(path), device="cpu")
    assert "\n" not in str(err.value)
    with pytest.raises(SceneError, match="fracture.cut_height_map"):
        scene_from_dict({"fracture": {"cut_height_map": "x.png"}})
    with pytest.raises(SceneError, match="textured_contact"):
        scene_from_dict({"blade": {"enabled": True}, "sphere": {"enabled": True},
                         "contact": {"textured_contact": "nearest"}})
    with pytest.raises(SceneError, match="cut_height_scale"):
        scene_from_dict({"blade": {"enabled": True}, "fracture": {"cut_height_scale": -1.0}})


# ---- object-object contact on the active surface --------------------------------------------------------------
TWO_OBJECTS = """
[simulation]
precision = "float64"
gravity = [0.0, -40.0, 0.0]
[sphere]
enabled = false
[texture]
enabled = false
[blade]
enabled = true
a = [0.03, -0.42, -2.0]
b = [-0.04, -0.42, 2.0]
velocity = [0.0, -50.0, 0.0]
start = 0.0
stop = 0.008
[[objects]]
points_per_side = [4, 4, 4]
spacing = 0.5
center = [0.0, -1.2, 0.0]
mass = 20.0
[[objects]]
points_per_side = [2, 2, 2]
spacing = 0.2
center = [0.0, -0.30, 0.1]
mass = 1.0
"""


@functools.cache
def two_objects_reference():
    from test_objects import reference_objects

    path = Path(tempfile.mkdtemp(prefix="cut_objects_")) / "two.toml"
    path.write_text(TWO_OBJECTS)
    sim = wr.Simulator(wr.load_scene(path), device="cpu", path="fused")
    return path, ref.simulate(path, steps=250, lattice=reference_objects(sim.model.lattice, sim.model.scene))


@pytest.mark.parametrize("device", DEVICES)
def test_an_object_falls_into_a_cut_notch_and_meets_its_cut_faces(device):
    """A small box falls into the notch a blade cut in a big one (past the big box's old top face, y -0.45) and is
    stopped by the notch's cut faces through the object-object contact: Warp = the float64 reference."""
    path, r = two_objects_reference()
    sim = wr.Simulator(wr.load_scene(path), device=device, path="fused")
    small = sim.model.lattice.point_object == 1
    assert r["points"][small, 1].min() < -0.6  # in the notch
    assert r["velocities"][small, 1].mean() > -40.0 * 0.25 + 5.0  # stopped (free fall: -10 m/s)
    sim.step(250)
    np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9, rtol=0)
    np.testing.assert_allclose(sim.velocities(), r["velocities"], atol=1e-9, rtol=0)


# ---- USD ------------------------------------------------------------------------------------------------------
def test_usd_time_samples_the_uv_with_the_topology(tmp_path):
    """A cut recorded to USD: primvars:st (face-varying) has a sample wherever faceVertexIndices has one, as many
    values as face vertices, the boundary faces' own uv and the cut faces' box projection."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    from warp_rheo.fracture import declared_face_uv
    from warp_rheo.usd_io import UsdRecorder

    sim = wr.Simulator(wr.load_scene(scene_file()), device="cpu")
    rec = UsdRecorder(sim, tmp_path / "cut.usda", every=10)
    sim.run(80, on_chunk=rec.on_chunk, chunk=10)
    stage = Usd.Stage.Open(str(rec.finish()))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Object/Surface"))
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    times = mesh.GetFaceVertexIndicesAttr().GetTimeSamples()
    assert len(times) > 1 and st.GetAttr().GetTimeSamples() == times
    lat = sim.model.lattice
    first = np.array(st.Get(times[0])).reshape(-1, 3, 2)
    tris0 = np.array(mesh.GetFaceVertexIndicesAttr().Get(times[0])).reshape(-1, 3)
    # at the start: the boundary triangles with their own uv (per corner, whatever the corner order)
    key = {tuple(sorted(t)): (t, uv) for t, uv in zip(lat.tris.tolist(), lat.tri_uv)}
    for t, uv in zip(tris0.tolist(), first):
        tri, tri_uv = key[tuple(sorted(t))]
        np.testing.assert_allclose(uv, tri_uv[[tri.index(v) for v in t]], atol=1e-6)
    last = np.array(st.Get(times[-1])).reshape(-1, 3, 2)
    tris = np.array(mesh.GetFaceVertexIndicesAttr().Get(times[-1])).reshape(-1, 3)
    assert len(last) == len(tris) == len(sim.surface_triangles())
    side = sim.state.face_side.numpy()[0]
    uv = declared_face_uv(lat)[side != 0]
    flip = side[side != 0] < 0
    uv[flip] = uv[flip][:, [0, 2, 1]]
    np.testing.assert_allclose(last, uv, atol=1e-6)
