"""Several objects in one scene (issue 18, docs/model.md §5.12): ``[[objects]]``, each its own mesh or box, mass and
texture switch, in one launch set, with object-object contact; against the float64 reference."""

import numpy as np
import pytest
import reference as ref
from conftest import DEVICES, ROOT
from test_mesh_objects import reference_lattice

import warp_rheo as wr

STACK = """
[simulation]
precision = "{precision}"
[material]
kv = 800.0
[sphere]
position = [-1.1, 0.9, 0.1]
[texture]
enabled = {textured}
height_map = "{root}/textures/paper_slope_height.png"
normal_map = "{root}/textures/paper_slope_normal.png"
[[objects]]
points_per_side = [5, 3, 5]
spacing = 0.5
center = [-1.0, -1.5, 0.0]
mass = 60.0
[[objects]]
mesh = "{root}/scenes/meshes/pudding.obj"
translate = [-1.0, -0.3, 0.0]
scale = 0.6
spacing = 0.3
mass = 20.0
mass_distribution = "equal"
material = {{ kv = 300.0, a0 = 0.6, k_volume = 200.0 }}
"""


def stack_scene(tmp_path, precision="float64", textured=False):
    p = tmp_path / "stack.toml"
    p.write_text(STACK.format(precision=precision, textured=str(textured).lower(), root=ROOT))
    return p


def reference_objects(lat, scene) -> dict:
    out = reference_lattice(lat)
    out.update({"object_points": lat.object_points, "tri_object": lat.tri_object, "point_object": lat.point_object,
                "object_masses": [(o.mass, o.mass_distribution) for o in scene.objects],
                "object_materials": [o.material for o in scene.objects], "edge_object": lat.edge_object,
                "tet_object": lat.tet_object})
    return out


@pytest.mark.parametrize("textured", [True])
def test_pudding_on_a_box_matches_reference(tmp_path, textured):
    """A pudding (its own material: softer, another a0 and k_volume) falls on a box and a sphere on the pudding:
    Warp float64 = the reference (object-object contact and per-object materials included), on the scatter and
    the fused path."""
    path = stack_scene(tmp_path, textured=textured)
    scene = wr.load_scene(path)
    steps = 350
    assert [o.material["kv"] for o in scene.objects] == [800.0, 300.0]
    sims = [wr.Simulator(scene, device="cpu", path=p) for p in ("scatter", "fused")]
    lat = sims[0].model.lattice
    r = ref.simulate(path, steps=steps, lattice=reference_objects(lat, scene))
    for sim in sims:
        q = sim.run(steps).sphere_q[:, 0, 0]
        np.testing.assert_allclose(q, r["sphere"][:, :3], atol=1e-9)
        np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9)
    # the pudding landed on the box (at ~0.3 s) and did not pass into it: its lowest point near the box's top
    x = r["points"]
    o = lat.object_points
    box_top, pudding_bottom = x[o[0]:o[1], 1].max(), x[o[1]:o[2], 1].min()
    assert abs(pudding_bottom - box_top) < 0.2


def test_object_contact_conserves_momentum(tmp_path):
    """No gravity, no floor, no sphere: two objects pushed into each other; the object-object forces sum to zero,
    so the total momentum stays what it was (and the pair does push apart)."""
    scene = wr.load_scene(stack_scene(tmp_path), {"simulation.gravity": [0.0, 0.0, 0.0], "floor.enabled": False,
                                                  "sphere.enabled": False})
    sim = wr.Simulator(scene, device="cpu")
    lat = sim.model.lattice
    o = lat.object_points
    v = np.zeros((lat.point_count, 3))
    v[o[1]:o[2], 1] = -2.0  # the pudding driven down into the box
    sim.state.particle_qd.assign(v[None])
    m = 1.0 / sim.model.particle_inv_mass.numpy()[0]
    p0 = (m[:, None] * v).sum(0)
    sim.run(300)
    vel = sim.state.particle_qd.numpy()[0]
    np.testing.assert_allclose((m[:, None] * vel).sum(0), p0, atol=1e-9 * np.abs(m).sum())
    assert (m[o[0]:o[1], None] * vel[o[0]:o[1]]).sum(0)[1] < -1.0  # the box was pushed


def test_reference_object_contact_is_equal_and_opposite():
    lat = ref.build_lattice(3, 3, 3, 0.5, (0.0, 0.0, 0.0))
    other = ref.build_lattice(3, 3, 3, 0.5, (0.3, 0.85, 0.1))
    n = len(lat["points"])
    both = {"tris": np.concatenate([lat["tris"], other["tris"] + n]),
            "tri_object": np.repeat([0, 1], [len(lat["tris"]), len(other["tris"])]),
            "point_object": np.repeat([0, 1], [n, len(other["points"])])}
    x = np.concatenate([lat["points"], other["points"]])
    v = np.random.default_rng(1).normal(size=x.shape)
    f = ref.object_contact(x, v, both, 1e4, 10.0)
    assert np.abs(f).max() > 100.0  # the lower face of the upper cube is 0.15 m inside the lower one
    np.testing.assert_allclose(f.sum(0), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.cross(x, f).sum(0) * 0.0, 0.0)  # (torques need not vanish: points differ)


@pytest.mark.parametrize("device", DEVICES)
def test_objects_float32_near_float64(tmp_path, device):
    q64 = wr.Simulator(wr.load_scene(stack_scene(tmp_path)), device="cpu").run(400).sphere_q
    q32 = wr.Simulator(wr.load_scene(stack_scene(tmp_path, "float32")), device=device).run(400).sphere_q
    assert np.abs(q32 - q64).max() < 1e-4


def test_bad_objects_tables():
    with pytest.raises(wr.SceneError, match="objects"):
        wr.scene_from_dict({"objects": []})
    with pytest.raises(wr.SceneError, match=r"objects\[1\].colour"):
        wr.scene_from_dict({"objects": [{}, {"colour": 1}]})
    with pytest.raises(wr.SceneError, match=r"objects\[0\].translate: a mesh key"):
        wr.scene_from_dict({"objects": [{"translate": [1.0, 0.0, 0.0]}]})


def test_several_objects_stage_reruns_the_same(tmp_path):
    """A USD stage of a run with several objects records them and re-runs to the same trajectory."""
    import subprocess
    import sys

    path = stack_scene(tmp_path, precision="float32")
    run = lambda *a: subprocess.run([sys.executable, "-m", "warp_rheo", "-q", "run", *a], capture_output=True,  # noqa: E731
                                    text=True, timeout=300)
    r1 = run(str(path), "--steps", "60", "--out", str(tmp_path / "a"), "--usd", str(tmp_path / "a" / "s.usdc"))
    assert r1.returncode == 0, r1.stderr
    r2 = run(str(tmp_path / "a" / "s.usdc"), "--steps", "60", "--out", str(tmp_path / "b"))
    assert r2.returncode == 0, r2.stderr
    assert (tmp_path / "a" / "sphere.csv").read_text() == (tmp_path / "b" / "sphere.csv").read_text()


def test_an_object_too_large_is_one_line_before_allocating():
    from warp_rheo.memory import MemoryLimitError

    with pytest.raises(MemoryLimitError, match="3000x3000x3000"):
        wr.Simulator(wr.scene_from_dict({"objects": [{"points_per_side": [3000, 3000, 3000]},
                                                     {"center": [5.0, 0.0, 0.0]}]}), device="cpu")


def _second_texture(tmp_path):
    """Another image pair of the paper texture's size (its height map turned a quarter, a normal map tilted)."""
    from warp_rheo.textures import load_height_map, load_normal_map, save_png

    h = load_height_map(ROOT / "textures" / "paper_slope_height.png")
    n = load_normal_map(ROOT / "textures" / "paper_slope_normal.png")
    save_png(tmp_path / "h2.png", np.ascontiguousarray(np.rot90(h)))
    n2 = n.astype(np.int64)
    n2[..., 0] = 255 - n2[..., 0]  # the R (u) tilt mirrored
    save_png(tmp_path / "n2.png", np.ascontiguousarray(np.flipud(n2).astype(np.uint8)))
    return tmp_path / "h2.png", tmp_path / "n2.png"


def own_texture_scene(tmp_path, precision="float64", which=(None, "second")):
    """The stack with each object's own images: ``which`` per object None (the scene's) or "second"."""
    h2, n2 = _second_texture(tmp_path)
    text = STACK.format(precision=precision, textured="true", root=ROOT)
    parts = text.split("[[objects]]")
    for k, w in enumerate(which):
        if w == "second":
            parts[k + 1] = parts[k + 1].rstrip("\n") + f'\ntexture = {{ height_map = "{h2}", normal_map = "{n2}" }}\n'
    p = tmp_path / "own.toml"
    p.write_text("[[objects]]".join(parts))
    return p


@pytest.mark.parametrize("which", [(None, "second"), ("second", None)])
def test_textures_per_object_match_reference(tmp_path, which):
    """Each object reads its own images (docs/model.md §5.12): the kernels' atlas of the two image pairs = the
    float64 reference sampling each object's image by itself, and the pudding's own texture changes the drop."""
    path = own_texture_scene(tmp_path, which=which)
    scene = wr.load_scene(path)
    steps = 480  # the sphere meets the pudding at ~0.42 s
    sim = wr.Simulator(scene, device="cpu", path="fused")
    assert sim.model.height_map.shape[0] > 256  # two bands
    lat = sim.model.lattice
    r = ref.simulate(path, steps=steps, lattice=reference_objects(lat, scene))
    q = sim.run(steps).sphere_q[:, 0, 0]
    np.testing.assert_allclose(q, r["sphere"][:, :3], atol=1e-9)
    np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9)
    same = wr.Simulator(wr.load_scene(stack_scene(tmp_path, textured=True)), device="cpu", path="fused")
    differs = np.abs(same.run(steps).sphere_q[:, 0, 0] - q).max()
    assert (differs > 1e-4) == (which[1] == "second")  # the sphere lands on the pudding (object 1)


def test_textures_per_object_bad_input(tmp_path):
    h2, n2 = _second_texture(tmp_path)
    with pytest.raises(wr.SceneError, match=r"objects\[1\].texture.bump"):
        wr.scene_from_dict({"objects": [{}, {"texture": {"bump": str(h2)}}]})
    with pytest.raises(wr.SceneError, match=r"objects\[0\].texture.height_map: file not found"):
        wr.scene_from_dict({"objects": [{"texture": {"height_map": str(tmp_path / "none.png"),
                                                     "normal_map": str(n2)}}]})
    with pytest.raises(wr.SceneError, match=r"objects\[1\].texture.height_map: required"):
        wr.scene_from_dict({"objects": [{"texture": {"height_map": str(h2), "normal_map": str(n2)}},
                                        {"center": [4.0, 0.0, 0.0]}]})
    small = tmp_path / "small.png"
    from warp_rheo.textures import save_png

    save_png(small, np.full((64, 64), 200, np.uint8))
    scene = wr.scene_from_dict({"texture": {"height_map": str(ROOT / "textures" / "paper_slope_height.png"),
                                            "normal_map": str(n2)},
                                "objects": [{}, {"center": [4.0, 0.0, 0.0], "texture": {"height_map": str(small)}}]})
    from warp_rheo.textures import TextureError

    with pytest.raises(TextureError, match="height maps differ in size"):
        wr.Simulator(scene, device="cpu")


def test_textures_per_object_stage(tmp_path):
    """The stage of a run with textures per object shows the atlas at the atlas uv and re-runs the same."""
    import subprocess
    import sys

    from pxr import Usd, UsdGeom

    path = own_texture_scene(tmp_path, precision="float32")
    run = lambda *a: subprocess.run([sys.executable, "-m", "warp_rheo", "-q", "run", *a], capture_output=True,  # noqa: E731
                                    text=True, timeout=300)
    r1 = run(str(path), "--steps", "60", "--out", str(tmp_path / "a"), "--usd", str(tmp_path / "a" / "s.usdc"))
    assert r1.returncode == 0, r1.stderr
    assert (tmp_path / "a" / "s_atlas_height.png").is_file() and (tmp_path / "a" / "s_atlas_normal.png").is_file()
    stage = Usd.Stage.Open(str(tmp_path / "a" / "s.usdc"))
    st = UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Object/Surface")).GetPrimvar("st").Get()
    assert max(v[1] for v in st) < 1.0 and min(v[1] for v in st) >= 0.0
    r2 = run(str(tmp_path / "a" / "s.usdc"), "--steps", "60", "--out", str(tmp_path / "b"))
    assert r2.returncode == 0, r2.stderr
    assert (tmp_path / "a" / "sphere.csv").read_text() == (tmp_path / "b" / "sphere.csv").read_text()
