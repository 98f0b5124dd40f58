"""The tile step (thread blocks of bricks, the point update fused in: kernels/tile_lattice.py, warp_rheo/tile_path.py)
computes what the lattice path computes: float64 to 1e-9 m, float32 to 1e-5 m, on every device
(``WARP_RHEO_TEST_DEVICES=cuda:0`` on a GPU). On the CPU Warp runs each block of several threads as cooperative
fibers (``wp.config.enable_cpu_blocks``), each barrier a real one: the layouts below put brick faces in every
direction, bricks that overhang the lattice (sizes no multiple of the tile) and one-layer segments.

Every case drops a textured sphere from just above the object's top face and the object on the floor, from random
initial velocities: edges, tets, surface triangles, contacts and the floor all act.
"""

import numpy as np
import pytest

import warp_rheo as wr
from warp_rheo.paper import PAPER_SCENE
from warp_rheo.tile_path import TilePath, tile_bytes

STEPS = 120


def _scene(n: int, precision: str = "float64", **over):
    h = 0.6
    bottom = -1.9  # the floor is at -2: the object lands on it
    top = bottom + h * (n - 1)
    keys = {"simulation.precision": precision, "object.points_per_side": [n, n, n],
            "object.center": [-1.0, bottom + 0.5 * h * (n - 1), 0.0], "object.mass": 100.0 * n**3 / 216,
            "sphere.position": [-1.7, top + 0.2, 0.0]}
    keys.update(over)
    return wr.load_scene(PAPER_SCENE, keys)


def _run(scenes, device, path, tile=None, steps=STEPS, seed=1):
    sim = wr.Simulator(scenes, device=device, path=path)
    assert sim.path == path
    if tile is not None:
        sim.step_path.tile = tile
    rng = np.random.default_rng(seed)
    qd = sim.state.particle_qd.numpy()
    sim.state.particle_qd.assign(qd + rng.normal(0.0, 0.3, qd.shape))
    res = sim.run(steps)
    return sim, res


def _state(sim):
    s = sim.state
    return {"q": s.particle_q.numpy(), "qd": s.particle_qd.numpy(), "a": s.edge_voigt_fraction.numpy(),
            "f": s.particle_f.numpy(), "sq": s.sphere_q.numpy(), "sqd": s.sphere_qd.numpy(),
            "depth": s.sphere_depth_max.numpy()}


def _assert_same(a, b, atol):
    (sim_a, res_a), (sim_b, res_b) = a, b
    np.testing.assert_allclose(res_a.sphere_q, res_b.sphere_q, atol=atol, rtol=0)  # the recording, every step
    np.testing.assert_array_equal(res_a.steps_done, res_b.steps_done)
    sa, sb = _state(sim_a), _state(sim_b)
    for k in sa:
        scale = 1e3 if k in ("qd", "sqd") else (1e6 if k == "f" else 1.0)  # m/s at dt = 1 ms; N
        np.testing.assert_allclose(sa[k], sb[k], atol=atol * scale, rtol=0, err_msg=k)
    np.testing.assert_array_equal(sim_a.completed_steps(), sim_b.completed_steps())


def _acted(sim):
    """The case exercised what it means to: the sphere pressed into the object, the Voigt fractions moved."""
    s = sim.state
    assert (s.sphere_depth_max.numpy() > 1e-4).all(), "the sphere never met the object"
    assert np.abs(s.edge_voigt_fraction.numpy() - 0.5).max() > 1e-4


@pytest.mark.parametrize("n,tile", [(5, (2, 1, 1)), (6, (4, 2, 3)), (7, (4, 4, 4)), (9, (4, 2, 4)), (9, (6, 3, 5)),
                                    (6, (6, 6, 6))],
                         ids=["5^3 2x1x1", "6^3 4x2x3", "7^3 4x4x4", "9^3 4x2x4", "9^3 6x3x5", "6^3 one brick"])
def test_tile_step_matches_the_lattice_path_float64(device, n, tile):
    scene = _scene(n)
    lattice = _run(scene, device, "lattice")
    tiled = _run(scene, device, "tile", tile)
    _acted(tiled[0])
    _assert_same(lattice, tiled, 1e-9)
    assert tiled[0].step_path.layout() == tile


def test_tile_step_matches_the_fused_path_float64(device):
    scene = _scene(6)
    _assert_same(_run(scene, device, "fused"), _run(scene, device, "tile", (4, 2, 3)), 1e-9)


@pytest.mark.parametrize("over", [
    {"texture.enabled": False, "simulation.substeps": 2, "floor.friction": 0.3,
     "material.voigt_damping": "axial", "contact.damping_model": "hunt_crossley"},
    {"sphere.enabled": False, "material.k_area": 0.0, "material.shape_forces": "gradient"},
], ids=["untextured_substeps_friction_axial", "no_sphere_no_area_gradient"])
def test_tile_step_other_features(device, over):
    """Substeps, friction, the axial damper, Hunt-Crossley; and a scene without any step_forces launch, whose tile
    launch takes the step snapshot and whose points read no force accumulator."""
    scene = _scene(7, **over)
    tiled = _run(scene, device, "tile", (4, 2, 3))
    if not over.get("sphere.enabled", True):
        names = [ln.name.split("[")[0] for ln in tiled[0].launches()]
        assert names == ["tile_step", "tile_faces"]
    _assert_same(_run(scene, device, "lattice"), tiled, 1e-9)


def test_tile_step_float32(device):
    scene = _scene(7, precision="float32")
    tiled = _run(scene, device, "tile", (4, 2, 3))
    _acted(tiled[0])
    _assert_same(_run(scene, device, "lattice"), tiled, 1e-5)


def test_tile_step_batched_worlds_with_their_own_parameters(device):
    worlds = [_scene(6), _scene(6, **{"material.kv": 3000.0, "sphere.position": [-0.8, 2.0, -0.3]})]
    batch = _run(worlds, device, "tile", (4, 2, 2))
    _assert_same(_run(worlds, device, "lattice"), batch, 1e-9)
    q = batch[0].state.particle_q.numpy()
    assert np.abs(q[0] - q[1]).max() > 1e-3  # the worlds differ


def test_tile_step_freezes_a_failed_world_like_the_lattice_path(device):
    """A runaway world (a stiff spring at dt = 1 ms) stops where the lattice path's stops; its neighbour runs on."""
    worlds = [_scene(6), _scene(6, **{"material.kv": 5.0e7})]
    lattice = _run(worlds, device, "lattice", steps=60)
    tiled = _run(worlds, device, "tile", (4, 2, 3), steps=60)
    fl, ft = lattice[0].failures(), tiled[0].failures()
    assert [f["world"] for f in ft] == [f["world"] for f in fl] == [1]
    assert abs(ft[0]["step"] - fl[0]["step"]) <= 1
    np.testing.assert_allclose(lattice[0].state.particle_q.numpy()[0], tiled[0].state.particle_q.numpy()[0],
                               atol=1e-9, rtol=0)
    assert np.isfinite(tiled[0].state.particle_q.numpy()[1]).all()


def test_tile_step_launches():
    sim = wr.Simulator(_scene(9), device="cpu", path="tile")
    sim.step_path.tile = (4, 2, 4)
    names = [ln.name for ln in sim.launches()]
    assert names[0].startswith("step_forces")
    # 3 x 5 tiles of 4 x 2 columns, 3 segments of 4 layers (the last one layer); 729 - 7 x 5 x 7 face points
    assert names[1] == "tile_step[tile=4x2x4,blocks=45,faces=484]"
    assert names[2] == "tile_faces[faces=484]"
    assert sim.launches()[1].block_dim == 8


@pytest.mark.parametrize("dims,tile", [((9, 9, 9), (4, 2, 4)), ((5, 7, 6), (2, 3, 2)), ((17, 17, 17), (16, 8, 16))])
def test_face_points_are_the_points_with_columns_or_layers_in_two_blocks(dims, tile):
    """A point is on a face when the cells around it (origins x - 1 .. x, y - 1 .. y, z - 1 .. z) are not all in
    one brick: brute force over the cells."""
    from warp_rheo.kernels.tile_lattice import face_points

    nx, ny, nz = dims
    tx, ty, seg = tile
    want = []
    for z in range(nz):
        for y in range(ny):
            for x in range(nx):
                bricks = {(cx // tx, cy // ty, cz // seg) for cx in (x - 1, x) for cy in (y - 1, y)
                          for cz in (z - 1, z) if cx >= 0 and cy >= 0 and cz >= 0}
                if len(bricks) > 1:
                    want.append((z * ny + y) * nx + x)
    np.testing.assert_array_equal(face_points(dims, tx, ty, seg), want)


def test_tile_bytes_count():
    """The per-kernel byte count: the tile path moves less than the lattice path; its face share is the layout's."""
    lat = wr.Simulator(_scene(9, precision="float32"), device="cpu", path="lattice").model
    b = tile_bytes(lat.counts, (9, 9, 9), (4, 2, 4))
    assert b["face_points"] == 484 and b["face_fraction"] == pytest.approx(484 / 729)
    assert b["tile_total"] == sum(b["tile"].values())
    n, e = lat.counts["points"], lat.counts["edges"]
    # no face at all (one brick): positions and velocities and the accumulator read, written once; Voigt once
    one = tile_bytes(lat.counts, (9, 9, 9), (10, 9, 9))
    assert one["face_points"] == 0 and one["tile"]["tile_faces"] == 0
    assert one["tile_total"] == (2 * 12 + 4 + 24 + 24) * n + 8 * e
    assert one["tile_total"] < b["tile_total"] < b["lattice_total"]


@pytest.mark.parametrize("over,why", [
    ({"simulation.integrator": "rk4"}, "semi-implicit Euler"),
    ({"simulation.edge_state_update": "end_of_step"}, "end_of_step"),
    ({"fracture.enabled": True, "fracture.max_strain": 0.5}, "fracture"),
])
def test_tile_step_refuses_what_it_does_not_implement(over, why):
    with pytest.raises(ValueError, match=why):
        wr.Simulator(_scene(5, **over), device="cpu", path="tile")


def test_tile_step_refuses_a_mesh_object():
    with pytest.raises(ValueError, match="cell-masked lattice"):
        wr.Simulator(wr.load_scene(wr.builtin_scene_path("torus_drop")), device="cpu", path="tile")


@pytest.mark.parametrize("tile", [(3, 2, 2), (0, 1, 1), (4, 0, 2), (4, 2, 0), (2.0, 1, 1), (True, 1, 1), (4, 2),
                                  (64, 32, 1)])
def test_tile_layout_is_checked(tile):
    sim = wr.Simulator(_scene(5), device="cpu", path="tile")
    sim.step_path.tile = tile
    with pytest.raises(ValueError, match="tile"):
        sim.launches()


def test_tile_path_is_a_simulator_path():
    assert "tile" in str(pytest.raises(ValueError, wr.Simulator, _scene(5), device="cpu", path="tiles").value)
    assert isinstance(wr.Simulator(_scene(5), device="cpu", path="tile").step_path, TilePath)


def test_tile_step_without_barriers_is_wrong():
    """The tests above can fail: the same launch with Warp's CPU default, one thread a block (each thread runs its
    whole column before the next starts, no barrier orders the block's phases), leaves the lattice path behind."""
    from warp_rheo.launch import Launch

    scene = _scene(6)
    lattice = wr.Simulator(scene, device="cpu", path="lattice")
    lattice.step(20)
    sim = wr.Simulator(scene, device="cpu", path="tile")
    sim.step_path.tile = (4, 2, 3)
    for _ in range(20):
        for ln in sim.launches():
            Launch.__call__(ln, sim.device)  # the plain launch
    assert np.abs(sim.points() - lattice.points()).max() > 1e-3


def test_tile_kernel_compiles_for_cuda_ahead_of_time(tmp_path):
    """sm_90 by Warp's NVRTC (no GPU needed; tools/kernel_registers.py): every kernel of the step compiles, and the
    tile kernel's static shared memory is the layout's (built for its block of 8 threads)."""
    import json
    import sys

    from warp_rheo.kernels.tile_lattice import shared_bytes

    sys.path.insert(0, str(PAPER_SCENE.parent.parent / "tools"))
    import kernel_registers

    out = tmp_path / "regs.json"
    try:
        kernel_registers.main(["--n", "9", "--path", "tile", "--tile", "4,2,4", "--out", str(out)])
    except Exception as e:  # pragma: no cover - a Warp build without NVRTC
        pytest.skip(f"no ahead-of-time CUDA compile here: {e}")
    rows = {r["kernel"].split("[")[0]: r for r in json.loads(out.read_text())["kernels"]}
    assert set(rows) == {"step_forces", "tile_step", "tile_faces"}
    assert all(r["registers"] for r in rows.values())
    import warp as wp

    # the kernel's buffer and 1 KiB of Warp's own (its tile runtime's, whatever the block size)
    assert rows["tile_step"]["shared_bytes"] == shared_bytes(wp.float32, 4, 2) + 1024
    assert rows["tile_step"]["block_dim"] == 8
