"""The persistent step (a chunk of steps in one launch, a thread block per world, warp_rheo/persistent.py) computes
what the fused path computes: float64, to 1e-9 m, on every device (``WARP_RHEO_TEST_DEVICES=cuda:0`` on a GPU).

On the CPU the default layout is one lane a world, the fused serial kernel's order: bitwise equal. Several lanes
(Warp's cooperative CPU blocks, each barrier a real one) sum in another order: equal to rounding. On a GPU the
default layouts (256 lanes a world; 64 lanes and 2 worlds a block for sweeps) sum in the atomics' order.
"""

import numpy as np
import pytest

import warp_rheo as wr
from warp_rheo.paper import PAPER_SCENE
from warp_rheo.persistent import PersistentPath

F64 = {"simulation.precision": "float64"}
STEPS = 700  # the paper scene's sphere meets the object at step ~525: contacts and texture act from there
NEAR = {"sphere.position": [-1.7, 1.65, 0.0]}  # it meets it at step ~90


def _run(scenes, device, path, steps=STEPS, lanes=None, worlds_per_block=None, shared=None, **run):
    sim = wr.Simulator(scenes, device=device, path=path)
    assert sim.path == path
    if path == "persistent":
        sim.step_path.lanes, sim.step_path.worlds_per_block = lanes, worlds_per_block
        sim.step_path.shared_forces = shared
        if shared:
            assert sim.step_path.shared_points() == sim.model.lattice.point_count
            assert sim.launches()[0].name.endswith(",shared_forces]")
    res = sim.run(steps, **run)
    return sim, res


def _state(sim):
    s = sim.state
    return {"q": s.particle_q.numpy(), "qd": s.particle_qd.numpy(), "a": s.edge_voigt_fraction.numpy(),
            "sq": s.sphere_q.numpy(), "sqd": s.sphere_qd.numpy(), "depth": s.sphere_depth_max.numpy()}


def _assert_same(sim_a, res_a, sim_b, res_b, atol):
    np.testing.assert_allclose(res_a.sphere_q, res_b.sphere_q, atol=atol, rtol=0)  # the recording, every step
    np.testing.assert_allclose(res_a.sphere_qd, res_b.sphere_qd, atol=atol * 1e3, rtol=0)  # [m/s]: dt = 1 ms
    np.testing.assert_array_equal(res_a.steps_done, res_b.steps_done)
    np.testing.assert_allclose(res_a.time, res_b.time, rtol=0, atol=0)
    a, b = _state(sim_a), _state(sim_b)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=atol * (1e3 if k in ("qd", "sqd") else 1), rtol=0, err_msg=k)
    np.testing.assert_array_equal(sim_a.completed_steps(), sim_b.completed_steps())


CASES = [{}, {"texture.enabled": False},
         {"simulation.substeps": 3, "pointer.enabled": True, "floor.friction": 0.3,
          "contact.damping_model": "hunt_crossley", "material.voigt_damping": "axial"},
         {"sphere.enabled": False, "material.k_area": 0.0, "material.shape_forces": "gradient"}]
IDS = ["textured", "untextured", "substeps_pointer_friction", "no_sphere"]


@pytest.mark.parametrize("over", CASES, ids=IDS)
def test_persistent_step_matches_the_fused_path(device, over):
    scene = wr.load_scene(PAPER_SCENE, {**F64, **over})
    fused = _run(scene, device, "fused")
    pers = _run(scene, device, "persistent")
    (ln,) = pers[0].launches(steps=50)  # one launch a chunk, in blocks of its layout (on a GPU too)
    lanes, per_block = pers[0].step_path.layout()
    assert (lanes, per_block) == ((1, 1) if device == "cpu" else (PersistentPath.GPU_LANES, 1))
    assert ln.block_dim == lanes * per_block and tuple(ln.dim) == (per_block, lanes)
    # the CPU's one lane a world is the fused serial kernel's order: bitwise
    _assert_same(*fused, *pers, atol=0.0 if device == "cpu" else 1e-9)
    if "sphere.enabled" not in over:  # the sphere has met the object: every contact kind had its chance
        assert (pers[0].state.sphere_depth_max.numpy() > 0).any()


@pytest.mark.parametrize("lanes,per_block,worlds", [(3, 1, 1), (32, 2, 3), (64, 2, 2), (256, 1, 1)])
def test_persistent_step_any_layout(lanes, per_block, worlds):
    """Several lanes a world (a stride that divides nothing, lanes left without points), several worlds a block
    (the last block padded), the GPU's default layouts (256 x 1, 64 x 2): Warp's cooperative CPU blocks run the
    barriers; the same step to rounding."""
    base = wr.load_scene(PAPER_SCENE, F64)
    scenes = [base.with_overrides({"material.kv": kv, **NEAR}) for kv in (1000.0, 800.0, 1300.0)[:worlds]]
    steps = 200
    fused = _run(scenes, "cpu", "fused", steps)
    pers = _run(scenes, "cpu", "persistent", steps, lanes=lanes, worlds_per_block=per_block)
    ln = pers[0].launches()[0]
    blocks = -(-worlds // per_block)
    assert ln.block_dim == lanes * per_block and tuple(ln.dim) == (blocks * per_block, lanes)
    _assert_same(*fused, *pers, atol=1e-9)
    assert (pers[0].state.sphere_depth_max.numpy() > 0).all()


def test_persistent_step_without_barriers_is_wrong():
    """The test above can fail: the same launch with each thread its own block (no barrier orders the phases)
    leaves the fused path's step far behind."""
    from warp_rheo.launch import Launch

    scene = wr.load_scene(PAPER_SCENE, F64)
    fused = _run(scene, "cpu", "fused", 150)[0]
    sim = wr.Simulator(scene, device="cpu", path="persistent")
    sim.step_path.lanes = 4
    ln = sim.launches(steps=150)[0]
    Launch.__call__(ln, sim.device)  # the plain launch: Warp's CPU default, one thread a block
    assert np.abs(sim.points() - fused.points()).max() > 1e-3


def test_persistent_step_batched_worlds_with_their_own_parameters(device):
    base = wr.load_scene(PAPER_SCENE, F64)
    worlds = [base.with_overrides(o) for o in (
        {"material.kv": 800.0, "object.spacing": 0.6}, {"material.kv": 1200.0, "object.spacing": 0.55},
        {"material.cv": 2.0, "sphere.position": [-0.2, 1.9, 0.1]}, {"floor.friction": 0.3, "sphere.mass": 2.0})]
    # on a GPU more worlds than SWEEP_MIN_WORLDS take the sweep layout: the batch repeated
    reps = 1 if device == "cpu" else PersistentPath.SWEEP_MIN_WORLDS // len(worlds) + 1
    scenes = worlds * reps
    fused = _run(scenes, device, "fused")
    pers = _run(scenes, device, "persistent")
    if device != "cpu":
        sweep = (PersistentPath.SWEEP_LANES, PersistentPath.SWEEP_WORLDS_PER_BLOCK)
        assert pers[0].step_path.layout() == sweep and pers[0].launches()[0].block_dim == sweep[0] * sweep[1]
    _assert_same(*fused, *pers, atol=0.0 if device == "cpu" else 1e-9)
    for w, scene in enumerate(worlds):  # and each world as it runs alone
        alone = _run(scene, device, "fused")[1].sphere_q[:, 0]
        np.testing.assert_allclose(pers[1].sphere_q[:, w], alone, atol=1e-9, rtol=0)


def test_persistent_step_freezes_a_failed_world_like_the_fused_path(device):
    base = wr.load_scene(PAPER_SCENE, F64)
    worlds = [base, base.with_overrides({"material.kv": 1e8})]
    fused = _run(worlds, device, "fused")
    pers = _run(worlds, device, "persistent")
    for _, res in (fused, pers):
        assert [f["world"] for f in res.failures] == [1]
        assert res.steps_done[0] == STEPS and np.isfinite(res.sphere_q[:, 0]).all()
        assert np.isnan(res.sphere_q[res.steps_done[1] + 1:, 1]).all()
    assert pers[1].failures[0]["kind"] == fused[1].failures[0]["kind"]
    if device == "cpu":  # the same order: the same failure, the same frozen state
        assert pers[1].failures == fused[1].failures
        _assert_same(*fused, *pers, atol=0.0)
    else:
        assert abs(pers[1].failures[0]["step"] - fused[1].failures[0]["step"]) <= 1
    np.testing.assert_allclose(pers[1].sphere_q[:, 0], fused[1].sphere_q[:, 0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(pers[0].points(0), fused[0].points(0), atol=1e-9, rtol=0)


def test_persistent_step_stops_a_single_world_run_at_its_failure(device):
    scene = wr.load_scene(PAPER_SCENE, {**F64, "material.kv": 1e8})
    fused = _run(scene, device, "fused", chunk=20)
    pers = _run(scene, device, "persistent", chunk=20)
    for _, res in (fused, pers):
        assert res.failures and res.steps_done[0] < STEPS
    # the same step on the CPU; on a GPU the step a failure is recorded in may differ by one (the fused path's
    # own GPU tolerance, tests/test_step_paths.py)
    slack = 0 if device == "cpu" else 1
    assert abs(int(pers[1].steps_done[0]) - int(fused[1].steps_done[0])) <= slack
    assert abs(pers[1].sphere_q.shape[0] - fused[1].sphere_q.shape[0]) <= slack


def test_persistent_step_records_across_chunks_and_runs(device):
    """Chunks of 50 and a remainder of 17, a run after ``step(37)`` (a chunk of 16 replayed twice, then 5 single
    steps), a second run: the recording and the state of the fused path."""
    scene = wr.load_scene(PAPER_SCENE, {**F64, "pointer.enabled": True})
    sims = {p: wr.Simulator(scene, device=device, path=p) for p in ("fused", "persistent")}
    out = {}
    for p, sim in sims.items():
        sim.step(37)
        first = sim.run(117, chunk=50)
        second = sim.run(60, chunk=25)
        out[p] = (first, second)
    tol = 0.0 if device == "cpu" else 1e-9
    for a, b in zip(out["fused"], out["persistent"]):
        assert a.sphere_q.shape == b.sphere_q.shape
        np.testing.assert_allclose(a.sphere_q, b.sphere_q, atol=tol, rtol=0)
        np.testing.assert_allclose(a.time, b.time, atol=0, rtol=0)
        np.testing.assert_array_equal(a.steps_done, b.steps_done)
    assert int(sims["persistent"].completed_steps()[0]) == 37 + 117 + 60
    np.testing.assert_allclose(sims["persistent"].points(), sims["fused"].points(), atol=tol, rtol=0)


@pytest.mark.parametrize("over,why", [
    ({"simulation.edge_state_update": "end_of_step"}, "end_of_step"),
    ({"simulation.integrator": "rk4"}, "euler"),
    ({"contact.textured_contact": "nearest"}, "nearest"),
    ({"fracture.enabled": True, "fracture.max_strain": 0.5}, "fracture")])
def test_persistent_step_refuses_what_it_does_not_implement(over, why):
    scene = wr.load_scene(PAPER_SCENE, over)
    with pytest.raises(ValueError, match=why):
        wr.Simulator(scene, device="cpu", path="persistent")
    from warp_rheo.persistent import why_not_persistent

    sim = wr.Simulator(scene, device="cpu", path="scatter" if "end_of_step" in why else "auto")
    assert why_not_persistent(sim) is not None


@pytest.mark.parametrize("lanes,per_block", [(0, 1), (2.5, 1), (True, 1), (1, -1), (512, 4)])
def test_persistent_layout_is_checked(lanes, per_block):
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE), device="cpu", path="persistent")
    sim.step_path.lanes, sim.step_path.worlds_per_block = lanes, per_block
    with pytest.raises(ValueError, match="persistent path"):
        sim.launches()


def test_auto_takes_the_persistent_step_only_on_a_gpu_below_its_threshold(monkeypatch):
    from warp_rheo import paths

    sim = wr.Simulator(wr.load_scene(PAPER_SCENE), device="cpu", path="fused")
    assert paths.AUTO_PERSISTENT_MAX_POINTS == 0  # off until measured on a GPU
    assert paths.auto_path(True, True, 216, sim=sim) == "fused"
    monkeypatch.setattr(paths, "AUTO_PERSISTENT_MAX_POINTS", 4096)
    assert paths.auto_path(True, True, 216, sim=sim) == "persistent"
    assert paths.auto_path(True, False, 216) != "persistent"  # the CPU's rule (nothing measured): never it
    nearest = wr.Simulator(wr.load_scene(PAPER_SCENE, {"contact.textured_contact": "nearest"}), device="cpu",
                           path="fused")
    assert paths.auto_path(True, True, 216, sim=nearest) == "fused"
    monkeypatch.setattr(paths, "AUTO_PERSISTENT_MAX_POINTS", 100)
    assert paths.auto_path(True, True, 216, sim=sim) == "fused"


def test_persistent_step_without_the_watchdog(device):
    scene = wr.load_scene(PAPER_SCENE, {**F64, **NEAR})
    runs = []
    for path in ("fused", "persistent"):
        sim = wr.Simulator(scene, device=device, path=path, watchdog=False)
        runs.append((sim, sim.run(200)))
    _assert_same(*runs[0], *runs[1], atol=0.0 if device == "cpu" else 1e-9)


@pytest.mark.parametrize("over", [CASES[0], CASES[2]], ids=[IDS[0], IDS[2]])
def test_persistent_step_with_shared_force_accumulators(device, over):
    """The points' force accumulators in the block's shared memory for the launch (on the CPU a global scratch
    array stands in for it): the same step, the accumulators copied back at the end of each launch."""
    scene = wr.load_scene(PAPER_SCENE, {**F64, **over})
    fused = _run(scene, device, "fused", chunk=64)
    pers = _run(scene, device, "persistent", shared=True, chunk=64)
    _assert_same(*fused, *pers, atol=0.0 if device == "cpu" else 1e-9)
    np.testing.assert_array_equal(pers[0].state.particle_f.numpy(), fused[0].state.particle_f.numpy())


@pytest.mark.parametrize("lanes,per_block", [(1, 1), (32, 2)])
def test_shared_force_accumulators_keep_a_failed_worlds_frozen_sums(lanes, per_block):
    base = wr.load_scene(PAPER_SCENE, {**F64, **NEAR})
    worlds = [base, base.with_overrides({"material.kv": 1e8}), base.with_overrides({"material.kv": 900.0})]
    runs = [_run(worlds, "cpu", "persistent", 200, lanes=lanes, worlds_per_block=per_block, shared=shared, chunk=50)
            for shared in (False, True)]
    for _, res in runs:
        assert [f["world"] for f in res.failures] == [1] and res.steps_done[0] == res.steps_done[2] == 200
    if lanes == 1:  # one order: the same step, the failed world's frozen state and sums too
        _assert_same(*runs[0], *runs[1], atol=0.0)
        f = [r[0].state.particle_f.numpy() for r in runs]
        assert np.abs(f[0][1]).max() > 0  # a failed world's accumulators are not cleared ...
        np.testing.assert_array_equal(f[1], f[0])  # ... and come back from shared memory as they are
    else:  # which of a failing world's points still move depends on the lanes' order: the healthy worlds
        for w in (0, 2):
            np.testing.assert_allclose(runs[1][1].sphere_q[:, w], runs[0][1].sphere_q[:, w], atol=1e-9, rtol=0)
            np.testing.assert_allclose(runs[1][0].points(w), runs[0][0].points(w), atol=1e-9, rtol=0)


def test_shared_force_accumulators_need_room():
    from warp_rheo.kernels.persistent import SHARED_FORCE_BYTES

    sim = wr.Simulator(wr.load_scene(PAPER_SCENE, F64), device="cpu", path="persistent")
    sp = sim.step_path
    assert sp.shared_points() == 0  # off by default until measured on a GPU
    sp.shared_forces = True
    fits = SHARED_FORCE_BYTES // (216 * 24)
    sp.lanes, sp.worlds_per_block = 1, fits
    assert sp.shared_points() == 216
    sp.worlds_per_block = fits + 1
    assert sp.shared_points() == 0


def test_profile_parts_add_up_to_the_fused_step_forces():
    """tools/profile_step.py --parts: the step_forces launch cut to its edges, triangles, tets and contacts, each
    from the same state, scatters forces that sum to the whole launch's (so the parts' times tell where a step goes)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("profile_step", PAPER_SCENE.parent.parent / "tools" /
                                                  "profile_step.py")
    prof = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(prof)
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE, {"simulation.precision": "float64"}), device="cpu", path="fused")

    def forces_of(ln):
        for k, v in saved.items():
            getattr(sim.state, k).assign(v)
        sim.state.particle_f.zero_()
        ln(sim.device)
        return sim.state.particle_f.numpy().copy()

    for _ in range(80):  # on to a step where the sphere presses on the object (the launches bind the state now)
        sim.step(10)
        launches = sim.launches()
        parts = prof.part_launches(sim, launches)
        saved = prof.state_arrays(sim)
        if np.abs(forces_of(parts["contacts"])).max() > 0.0:
            break
    assert list(parts) == ["edges", "triangles", "tets", "contacts", "none"]
    whole = forces_of(launches[0])
    np.testing.assert_array_equal(forces_of(launches[0]), whole)  # the reset puts back every input
    each = {k: forces_of(ln) for k, ln in parts.items()}
    assert np.abs(each["none"]).max() == 0.0
    for k in ("edges", "triangles", "tets", "contacts"):
        assert np.abs(each[k]).max() > 0.0, k
    np.testing.assert_allclose(sum(each.values()), whole, rtol=0, atol=1e-9 * np.abs(whole).max())
