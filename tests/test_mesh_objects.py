"""Mesh objects in scenes (issue 18): `[object] mesh = ...` through the Simulator, against the float64 reference
(tests/reference.py, given the voxelised lattice), the box given as a mesh, the CLI's errors, CPU against CUDA.

The voxeliser and lattice themselves are tested in tests/test_shapes.py."""

import subprocess
import sys

import numpy as np
import pytest
import reference as ref
import trimesh
from conftest import DEVICES, ROOT

import warp_rheo as wr
from warp_rheo.builder import FACE_NAMES
from warp_rheo.paper import PAPER_SCENE

EXAMPLES = {  # coarser than the shipped scenes, so the reference runs in seconds
    "organ_drop": {"object.spacing": 0.45},
    "torus_drop": {"object.spacing": 0.3, "simulation.substeps": 1, "simulation.dt": 5e-4,
                   "sphere.position": [0.0, -0.8, 0.0], "sphere.half_length": 0.25},
    "pudding_drop": {"object.spacing": 0.4},
}


def reference_lattice(lat) -> dict:
    return {"points": lat.points.astype(np.float64), "edges": lat.edges.astype(np.int64),
            "tets": lat.tets.astype(np.int64), "tris": lat.tris.astype(np.int64),
            "tri_face": np.array([FACE_NAMES[i] for i in lat.tri_face]), "tri_uv": lat.tri_uv}


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_drop_on_example_shape_matches_reference(name):
    """The sphere (the torus: a short capsule) dropped on each example shape with texture: Warp float64 = the
    reference."""
    path = ROOT / "scenes" / f"{name}.toml"
    over = {**EXAMPLES[name], "simulation.precision": "float64"}
    sim = wr.Simulator(wr.load_scene(path, over), device="cpu", path="scatter")
    assert sim.model.features.textured
    steps = 500
    res = sim.run(steps)
    r = ref.simulate(path, over, steps=steps, lattice=reference_lattice(sim.model.lattice))
    np.testing.assert_allclose(res.sphere_q[:, 0, 0], r["sphere"][:, :3], atol=1e-9)
    np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9)
    # it met the object: the sphere's fall was stopped (free fall would be at -g t)
    assert r["sphere"][-1, 4] > -9.8 * steps * sim.model.dt + 0.5


def test_box_given_as_mesh_is_the_box(tmp_path):
    """A box mesh of the paper object's size gives the paper's lattice and, in float64, its run."""
    box = trimesh.creation.box(extents=(3.0, 3.0, 3.0))
    box.apply_translation((-1.0, 0.0, 0.0))
    box.export(tmp_path / "box.obj")
    over = {"simulation.precision": "float64", "texture.enabled": False}
    a = wr.Simulator(wr.load_scene(PAPER_SCENE, over), device="cpu")
    scene = wr.load_scene(PAPER_SCENE, over).to_dict()
    del scene["object"]["points_per_side"], scene["object"]["center"]
    scene["object"]["mesh"] = str(tmp_path / "box.obj")
    b = wr.Simulator(wr.scene_from_dict(scene), device="cpu")
    la, lb = a.model.lattice, b.model.lattice
    for key in ("edges", "tets", "tris", "tri_face"):
        assert np.array_equal(getattr(la, key), getattr(lb, key)), key
    np.testing.assert_allclose(lb.points, la.points, atol=1e-12)
    assert b.path == a.path == "lattice"  # the full box keeps the lattice path
    qa, qb = a.run(600).sphere_q, b.run(600).sphere_q
    np.testing.assert_allclose(qb, qa, atol=1e-10)


@pytest.mark.parametrize("device", DEVICES)
def test_mesh_object_float32_near_float64(device):
    path = ROOT / "scenes" / "pudding_drop.toml"
    q64 = wr.Simulator(wr.load_scene(path, {"simulation.precision": "float64"}), device="cpu").run(600).sphere_q
    q32 = wr.Simulator(wr.load_scene(path), device=device).run(600).sphere_q
    assert np.abs(q32 - q64).max() < 1e-4


def _run_cli(*args):
    return subprocess.run([sys.executable, "-m", "warp_rheo", *args], capture_output=True, text=True, timeout=300)


def test_cli_refuses_an_open_mesh_in_one_line(tmp_path):
    m = trimesh.creation.icosphere(subdivisions=1)
    m.update_faces(np.arange(len(m.faces)) != 0)  # a hole
    m.export(tmp_path / "open.stl")
    (tmp_path / "s.toml").write_text('[object]\nmesh = "open.stl"\n')
    r = _run_cli("run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "out"))
    assert r.returncode == 2
    lines = [x for x in r.stderr.strip().splitlines() if x]
    assert len(lines) == 1 and "open.stl" in lines[0] and "Traceback" not in r.stderr


def test_scene_keys_of_the_other_object_kind_are_refused(tmp_path):
    (tmp_path / "m.obj").write_text("")
    with pytest.raises(wr.SceneError, match="a mesh key"):
        wr.scene_from_dict({"object": {"translate": [1.0, 0.0, 0.0]}})
    with pytest.raises(wr.SceneError, match="file not found"):
        wr.scene_from_dict({"object": {"mesh": str(tmp_path / "missing.obj")}})
    with pytest.raises(wr.SceneError, match="a box key"):
        wr.scene_from_dict({"object": {"mesh": str(tmp_path / "m.obj"), "points_per_side": [4, 4, 4]}})
    with pytest.raises(wr.SceneError, match="object.scale"):
        wr.scene_from_dict({"object": {"mesh": str(tmp_path / "m.obj"), "scale": -1.0}})
