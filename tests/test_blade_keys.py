"""A keyed blade (docs/cutting.md §1): ``[blade] keys = [[t, ax, ay, az, bx, by, bz], ...]``, linear between keys,
held outside them. It equals the velocity blade where the two describe the same motion, a two-segment cut matches
the float64 reference (tests/reference.py ``blade_at``), and bad keys are one line."""

import cut_scenes
import numpy as np
import pytest
import reference as ref
from conftest import DEVICES

import warp_rheo as wr
from warp_rheo.fracture import blade_pose
from warp_rheo.scene import SceneError, scene_from_dict

BASE = cut_scenes.BOX + cut_scenes.NO_SPHERE + cut_scenes.NO_TEXTURE
VELOCITY = cut_scenes.CUT_SCENE
# the same motion as keys: at start the blade is at a, b; at stop it has moved velocity * (stop - start)
SAME_AS_KEYS = BASE + """
[blade]
enabled = true
keys = [[0.02, 0.03, 1.0, -2.0, -0.04, 1.0, 2.0], [0.5, 0.03, -2.84, -2.0, -0.04, -2.84, 2.0]]
"""
# two segments: down into the box to mid-height, then across it along +z (a second cut plane, turned)
TWO_SEGMENTS = BASE + """
[blade]
enabled = true
keys = [[0.01, 0.07, 1.0, -2.0, -0.06, 1.0, 2.0],
        [0.12, 0.07, -1.1, -2.0, -0.06, -1.1, 2.0],
        [0.20, -2.0, -1.3, 0.11, 2.0, -1.25, 0.12],
        [0.30, -2.0, -1.3, 1.5, 2.0, -1.25, 1.5]]
"""


def write(tmp_path, name, text):
    p = tmp_path / f"{name}.toml"
    p.write_text(text)
    return p


def edge_map(lat, ref_edges):
    """Index of each Warp edge in the reference's edge list (the two lattices list them in different orders)."""
    n = lat.point_count
    key = lambda e: np.minimum(e[:, 0], e[:, 1]).astype(np.int64) * n + np.maximum(e[:, 0], e[:, 1])  # noqa: E731
    rk = key(ref_edges)
    order = np.argsort(rk)
    return order[np.searchsorted(rk[order], key(lat.edges))]


def test_the_pose_is_linear_between_keys_and_held_outside(tmp_path):
    """Host rule = reference rule at key times, between them and outside them; the kernels' end-of-step pose (what
    the next step sweeps from) = the host rule at (n + 1) dt after each step n."""
    scene = wr.load_scene(write(tmp_path, "two", TWO_SEGMENTS))
    keys = np.array(scene.blade.keys)
    for t in (0.0, 0.005, 0.01, 0.05, 0.12, 0.15, 0.2, 0.25, 0.3, 0.31, 2.0):
        a, b = blade_pose(scene, t)
        ra, rb = ref.blade_at({"keys": keys.tolist()}, t)
        np.testing.assert_allclose(a, ra, atol=1e-15, rtol=0)
        np.testing.assert_allclose(b, rb, atol=1e-15, rtol=0)
    np.testing.assert_array_equal(np.concatenate(blade_pose(scene, 0.0)), keys[0, 1:])  # held before the first key
    np.testing.assert_array_equal(np.concatenate(blade_pose(scene, 9.0)), keys[-1, 1:])  # and after the last
    np.testing.assert_allclose(np.concatenate(blade_pose(scene, 0.16)), (keys[1, 1:] + keys[2, 1:]) / 2, atol=1e-15)
    for path in ("fused", "scatter"):
        sim = wr.Simulator(scene, device="cpu", path=path)
        for n in (1, 9, 30, 60, 120, 200, 320):
            sim.step(n - int(sim.completed_steps()[0]))
            used = sim.state.blade_used.numpy()[0]
            a, b = blade_pose(scene, n * scene.dt)
            np.testing.assert_allclose(used, np.stack([a, b]), atol=1e-12, rtol=0)


@pytest.mark.parametrize("device", DEVICES)
def test_a_keyed_blade_equals_the_velocity_blade_it_restates(tmp_path, device):
    """Keys at start and stop = velocity/start/stop: the same edges cut, the same points (to rounding)."""
    out = []
    for name, text in (("velocity", VELOCITY), ("keys", SAME_AS_KEYS)):
        scene = wr.load_scene(write(tmp_path, name, text))
        for t in (0.0, 0.02, 0.1, 0.37, 0.5, 0.8):
            np.testing.assert_allclose(np.concatenate(blade_pose(scene, t)),
                                       np.concatenate(ref.blade_at({"a": [0.03, 1.0, -2.0], "b": [-0.04, 1.0, 2.0],
                                                                    "velocity": [0.0, -8.0, 0.0], "start": 0.02,
                                                                    "stop": 0.5}, t)), atol=1e-12, rtol=0)
        sim = wr.Simulator(scene, device=device)
        sim.step(300)
        out.append((sim.state.edge_active.numpy()[0].copy(), sim.state.tet_active.numpy()[0].copy(), sim.points()))
    assert (out[0][0] == 0).sum() > 0
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])
    np.testing.assert_allclose(out[0][2], out[1][2], atol=1e-9, rtol=0)


@pytest.mark.parametrize("device", DEVICES)
def test_a_two_segment_keyed_cut_matches_the_float64_reference(tmp_path, device):
    """Down, then across (the blade turned between the keys): Warp float64 on both paths = the reference, the same
    edges and tets gone, every point to 1e-9 m; both segments cut."""
    path = write(tmp_path, "two", TWO_SEGMENTS)
    steps = 350
    r = ref.simulate(path, steps=steps)
    assert (~r["edge_active"]).sum() > 0
    for p in ("scatter", "fused"):
        sim = wr.Simulator(wr.load_scene(path), device=device, path=p)
        sim.step(steps)
        to_ref = edge_map(sim.model.lattice, r["lattice"]["edges"])
        np.testing.assert_array_equal(sim.state.edge_active.numpy()[0].astype(bool), r["edge_active"][to_ref])
        np.testing.assert_array_equal(sim.state.tet_active.numpy()[0].astype(bool), r["tet_active"])
        np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9, rtol=0)
    sim = wr.Simulator(wr.load_scene(path), device=device)
    sim.step(125)  # the first segment's cut is done
    first = int(sim.edges_broken()[0])
    sim.step(steps - 125)
    assert 0 < first < int(sim.edges_broken()[0])


@pytest.mark.parametrize("keys,match", [
    ([[0.0, 0, 1, 0, 0, 1, 1]], "at least two"),
    ([[]], "at least two"),
    ([[0.0, 0, 1, 0, 0, 1, 1], [0.0, 0, 0, 0, 0, 0, 1]], "strictly increasing"),
    ([[0.0, 0, 1, 0, 0, 1, 1], [1.0, 0, 0, 0, 0, 0]], r"keys\[1\]: expected"),
    ([[0.0, 0, 1, 0, 0, 1, 0], [1.0, 0, 0, 0, 0, 0, 1]], "two ends must differ"),
    ([[0.0, 0, 1, 0, 0, 1, 1], [1.0, 0, 0, 0, 0, "x", 1]], r"keys\[1\]\[5\]"),
    ("fast", "at least two"),
])
def test_bad_keys_are_one_line(keys, match):
    with pytest.raises(SceneError, match=match) as e:
        scene_from_dict({"blade": {"enabled": True, "keys": keys}})
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("other", ["velocity", "start", "stop", "a"])
def test_keys_and_a_velocity_blade_together_are_refused(other):
    value = {"velocity": [0.0, -1.0, 0.0], "start": 0.1, "stop": 1.0, "a": [0.0, 1.0, 0.0]}[other]
    with pytest.raises(SceneError, match=f"blade.keys: give either keys or blade.{other}, not both"):
        scene_from_dict({"blade": {"enabled": True, "keys": [[0, 0, 1, 0, 0, 1, 1], [1, 0, 0, 0, 0, 0, 1]],
                                   other: value}})


def test_the_cli_refuses_bad_keys_in_one_line(tmp_path):
    import subprocess
    import sys

    keys = "keys = [[0.5, 0, 1, 0, 0, 1, 1], [0.2, 0, 0, 0, 0, 0, 1]]"
    p = write(tmp_path, "bad", BASE + f"[blade]\nenabled = true\n{keys}\n")
    r = subprocess.run([sys.executable, "-m", "warp_rheo", "run", str(p), "--steps", "2", "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "strictly increasing" in r.stderr


def test_a_keyed_scene_reads_back_from_its_usd_stage(tmp_path):
    """The stage records every scene key; a keyed blade's keys come back as they were (and an unkeyed scene's
    empty keys stay empty)."""
    pytest.importorskip("pxr")
    import subprocess
    import sys

    from warp_rheo.usd_io import scene_from_stage

    path = write(tmp_path, "two", TWO_SEGMENTS)
    usd = tmp_path / "two.usda"
    r = subprocess.run([sys.executable, "-m", "warp_rheo", "run", str(path), "--steps", "20", "--out",
                        str(tmp_path / "o"), "--usd", str(usd)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    back = scene_from_stage(usd)
    assert back.blade.keys == wr.load_scene(path).blade.keys and len(back.blade.keys) == 4
    assert back.haptic.tool == "pointer"
