"""The fused step (four launches) computes exactly what the one-launch-per-element-type scatter path does."""

import numpy as np
import pytest

import warp_rheo as wr
from warp_rheo.paper import PAPER_SCENE

CASES = [{}, {"texture.enabled": False}, {"material.voigt_damping": "axial", "material.paper_force_clamp": True},
         {"material.shape_forces": "gradient", "floor.friction": 0.3}, {"simulation.substeps": 3},
         {"material.k_area": 0.0, "sphere.enabled": False}, {"pointer.enabled": True},
         {"contact.damping_model": "hunt_crossley", "pointer.enabled": True, "floor.friction": 0.3},
         {"contact.textured_contact": "nearest", "pointer.enabled": True}]


@pytest.mark.parametrize("over", CASES)
def test_fused_step_matches_scatter_path(device, over):
    scene = wr.load_scene(PAPER_SCENE, {"simulation.steps": 300, **over})
    runs = {}
    for path in ("scatter", "fused"):
        sim = wr.Simulator(scene, device=device, path=path)
        assert sim.path == path
        res = sim.run(300)
        runs[path] = (res.sphere_q, sim.points(), sim.voigt_fraction())
    # the CPU runs both in the same order (bitwise equal); CUDA atomics sum in any order (float32 rounding)
    tol = 0.0 if device == "cpu" else 1e-4
    for a, b in zip(runs["scatter"], runs["fused"]):
        np.testing.assert_allclose(a, b, atol=tol, rtol=0)


def test_auto_path_picks_scatter_for_end_of_step_edges():
    scene = wr.load_scene(PAPER_SCENE, {"simulation.edge_state_update": "end_of_step"})
    assert wr.Simulator(scene, device="cpu").path == "scatter"
    assert wr.Simulator(wr.load_scene(PAPER_SCENE), device="cpu").path == "lattice"
    for path in ("fused", "lattice"):
        with pytest.raises(ValueError, match="end_of_step"):
            wr.Simulator(scene, path=path)


def test_auto_path_takes_the_lattice_step_on_large_gpu_lattices():
    from warp_rheo.sim import AUTO_LATTICE_MIN_POINTS, auto_path

    assert auto_path(True, True, AUTO_LATTICE_MIN_POINTS) == "lattice"
    assert auto_path(True, True, AUTO_LATTICE_MIN_POINTS - 1) == "fused"
    assert auto_path(True, False, 216) == "lattice"  # the CPU: measured faster at every size but one (noise)
    assert auto_path(False, True, 10**8) == "scatter"


def test_fused_and_lattice_steps_explain_their_launches():
    def names(path, over=None):
        lines = wr.Simulator(wr.load_scene(PAPER_SCENE, over or {}), device="cpu", path=path).explain()
        return [ln.split("[")[0].split(" ")[0] for ln in lines]

    assert names("fused") == ["step_forces", "update_step"]
    assert names("lattice") == ["lattice_forces", "step_forces", "update_step"]
    assert names("fused", {"simulation.substeps": 2}) == ["step_forces", "update_step"] * 2
    # no triangles, nothing to touch: no step_forces, the cell kernel takes the step snapshot
    assert names("lattice", {"sphere.enabled": False, "material.k_area": 0.0}) == ["lattice_forces", "update_step"]


LATTICE_CASES = [{}, {"material.shape_forces": "gradient", "material.voigt_damping": "axial",
                      "material.paper_force_clamp": True},
                 {"object.points_per_side": [3, 4, 5], "sphere.position": [-1.2, 1.9, 0.1]},
                 {"object.points_per_side": [2, 2, 2], "object.mass": 10.0}, {"material.k_area": 0.0},
                 {"simulation.substeps": 2, "floor.friction": 0.3, "pointer.enabled": True}]


@pytest.mark.parametrize("over", LATTICE_CASES)
def test_lattice_step_matches_scatter_path(device, over):
    """One thread per cell, its elements found by index arithmetic, forces gathered per point: the same step."""
    scene = wr.load_scene(PAPER_SCENE, {"simulation.steps": 400, "simulation.precision": "float64", **over})
    runs = {}
    for path in ("scatter", "lattice"):
        sim = wr.Simulator(scene, device=device, path=path)
        res = sim.run(400)
        runs[path] = (res.sphere_q, sim.points(), sim.voigt_fraction())
    for a, b in zip(runs["scatter"], runs["lattice"]):
        np.testing.assert_allclose(a, b, atol=1e-9, rtol=0)  # summation order only


@pytest.mark.parametrize("path", ["fused", "lattice"])
def test_split_launches_match_the_scatter_path(device, path):
    """The large-scene launch split (point update apart from the spheres', elements apart from contacts)
    forced on the paper scene, with the pointer too: the same step on every device (on a GPU this is the
    layout every scene of 100k points or more takes)."""
    scene = wr.load_scene(PAPER_SCENE, {"simulation.steps": 300, "simulation.precision": "float64",
                                        "pointer.enabled": True})
    ref = wr.Simulator(scene, device=device, path="scatter")
    ref_q = ref.run(300).sphere_q
    sim = wr.Simulator(scene, device=device, path=path)
    sim.SPLIT_MIN_POINTS = 0
    if device != "cpu":
        assert any(ln.name.endswith("[spheres]") for ln in sim.launches())
    np.testing.assert_allclose(sim.run(300).sphere_q, ref_q, atol=1e-9, rtol=0)
    np.testing.assert_allclose(sim.points(), ref.points(), atol=1e-9, rtol=0)


@pytest.mark.parametrize("segment", [1, 3, 100])
def test_lattice_step_any_column_segment(segment):
    """A thread walking 1, 3 or all cells of its column (capped at the column) computes the same step."""
    scene = wr.load_scene(PAPER_SCENE, {"simulation.precision": "float64", "object.points_per_side": [4, 5, 7]})
    ref = wr.Simulator(scene, device="cpu", path="scatter").run(200).sphere_q
    sim = wr.Simulator(scene, device="cpu", path="lattice", lattice_segment=segment)
    assert sim.lattice_segment == min(segment, 7)
    np.testing.assert_allclose(sim.run(200).sphere_q, ref, atol=1e-9, rtol=0)


@pytest.mark.parametrize("bad", [0, -2, 1.5, True])
def test_lattice_segment_must_be_a_positive_integer(bad):
    with pytest.raises(ValueError, match="lattice_segment"):
        wr.Simulator(wr.load_scene(PAPER_SCENE), device="cpu", path="lattice", lattice_segment=bad)


def test_lattice_step_batched_worlds(device):
    base = wr.load_scene(PAPER_SCENE, {"simulation.precision": "float64"})
    worlds = [base.with_overrides({"material.kv": kv, "object.spacing": h})
              for kv, h in ((800.0, 0.6), (1200.0, 0.55), (1000.0, 0.65))]
    batch = wr.Simulator(worlds, device=device, path="lattice").run(300).sphere_q
    for w, scene in enumerate(worlds):
        alone = wr.Simulator(scene, device=device, path="scatter").run(300).sphere_q[:, 0]
        np.testing.assert_allclose(batch[:, w], alone, atol=1e-9, rtol=0)


def test_lattice_step_needs_a_uniform_rest_state():
    """The lattice step reads one rest constant per element class: a rest state that differs is refused."""
    from warp_rheo.paths import LatticePath

    sim = wr.Simulator(wr.load_scene(PAPER_SCENE), device="cpu", path="fused")
    vol = sim.model.tet_rest_volume.numpy()
    vol[0, 7] *= 1.01
    sim.model.tet_rest_volume.assign(vol)
    table, why_not = sim.model.lattice_rest_table()
    assert table is None and "not a uniform lattice" in why_not
    with pytest.raises(ValueError, match="not a uniform lattice"):
        LatticePath(sim, 1)


def test_lattice_step_watchdog_freezes_the_failed_world_like_the_fused_step(device):
    base = wr.load_scene(PAPER_SCENE)
    worlds = [base, base.with_overrides({"material.kv": 1e8})]
    runs = {}
    for path in ("fused", "lattice"):
        res = wr.Simulator(worlds, device=device, path=path).run(300)
        runs[path] = res
        assert [f["world"] for f in res.failures] == [1]
        assert res.steps_done[0] == 300 and np.isfinite(res.sphere_q[:, 0]).all()
    assert runs["lattice"].failures[0]["kind"] == runs["fused"].failures[0]["kind"]
    assert abs(runs["lattice"].failures[0]["step"] - runs["fused"].failures[0]["step"]) <= 1


def test_split_update_freezes_the_failed_world_like_the_one_update():
    """The large lattice's point update apart from the spheres' (GPU layout, run on the CPU): the same failure,
    the healthy world's trajectory unchanged."""
    base = wr.load_scene(PAPER_SCENE)
    worlds = [base, base.with_overrides({"material.kv": 1e8})]
    runs = []
    for split in (False, True):
        sim = wr.Simulator(worlds, device="cpu", path="lattice")
        sim.serial = False
        sim.SPLIT_MIN_POINTS = 0 if split else 10**9
        runs.append(sim.run(300))
    one, two = runs
    assert [f["world"] for f in two.failures] == [1] and two.failures[0]["kind"] == one.failures[0]["kind"]
    assert abs(two.failures[0]["step"] - one.failures[0]["step"]) <= 1
    np.testing.assert_array_equal(two.sphere_q[:, 0], one.sphere_q[:, 0])


LAYOUTS = [("fused", None), ("lattice", 1), ("lattice", 2), ("lattice", 4), ("lattice", None)]


@pytest.mark.parametrize("split", [False, True], ids=["one_update", "split_update"])
@pytest.mark.parametrize("path,segment", LAYOUTS)
@pytest.mark.parametrize("over", [{}, {"object.points_per_side": [3, 4, 5], "sphere.position": [-1.2, 1.9, 0.1],
                                       "pointer.enabled": True}, {"sphere.enabled": False},
                                  {"sphere.enabled": False, "material.k_area": 0.0}])
def test_gpu_thread_layout_runs_on_the_cpu_too(path, segment, over, split):
    """The one-thread-per-element / per-cell launches (the GPU layout) computed on the CPU: the same step.

    The CPU normally takes the serial variants; forcing the parallel ones checks their index arithmetic
    (parity grouping, column segments and their seams, slot layout, element/contact ranges) without a GPU;
    ``split`` takes the large lattice's point update apart from the spheres' (two launches).
    """
    scene = wr.load_scene(PAPER_SCENE, {"simulation.steps": 200, "simulation.precision": "float64", **over})
    ref = wr.Simulator(scene, device="cpu", path="scatter")
    ref_q = ref.run(200).sphere_q
    sim = wr.Simulator(scene, device="cpu", path=path, lattice_segment=segment)
    sim.serial = False
    if split:
        sim.SPLIT_MIN_POINTS = 0
    names = [ln.name for ln in sim.launches()]
    assert any(n.endswith("[spheres]") for n in names) == split
    if split and "sphere.enabled" not in over:  # elements and contacts in two launches
        assert sum(n.startswith("step_forces") for n in names) == 2
    assert all(ln.dim[0] == 1 and len(ln.dim) > 1 for ln in sim.launches())
    q = sim.run(200).sphere_q
    np.testing.assert_allclose(q, ref_q, atol=1e-9, rtol=0)
    np.testing.assert_allclose(sim.points(), ref.points(), atol=1e-9, rtol=0)
    np.testing.assert_allclose(sim.voigt_fraction(), ref.voigt_fraction(), atol=1e-9, rtol=0)


def test_a_failed_world_that_counted_its_failing_step_ends_where_it_failed():
    """On a GPU the point that fails and the thread that advances the counter run at once: the counter may
    count the failing step. The host reads min(world_step, fail_step), the next step clamps the counter."""
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE), device="cpu")
    sim.step(5)
    sim.state.fail_step.assign(np.array([3], dtype=np.int32))  # as if step 4 (0-based 3) had failed ...
    sim.state.world_step.assign(np.array([4], dtype=np.int32))  # ... and been counted anyway
    assert sim.completed_steps().tolist() == [3]
    sim.step(1)
    assert sim.state.world_step.numpy().tolist() == [3] and sim.completed_steps().tolist() == [3]


@pytest.mark.parametrize("path", ["fused", "lattice"])
def test_gpu_thread_layout_batched_worlds_on_the_cpu(path):
    base = wr.load_scene(PAPER_SCENE, {"simulation.precision": "float64", "pointer.enabled": True})
    worlds = [base.with_overrides({"material.kv": kv, "object.spacing": h})
              for kv, h in ((800.0, 0.6), (1200.0, 0.55), (1000.0, 0.65))]
    sim = wr.Simulator(worlds, device="cpu", path=path)
    sim.serial = False
    sim.SPLIT_MIN_POINTS = 0  # the large lattice's two update launches
    batch = sim.run(150).sphere_q
    for w, scene in enumerate(worlds):
        alone = wr.Simulator(scene, device="cpu", path="scatter").run(150).sphere_q[:, 0]
        np.testing.assert_allclose(batch[:, w], alone, atol=1e-9, rtol=0)


@pytest.mark.parametrize("over,path,match", [
    ({"simulation.integrator": "rk4"}, "lattice", "lattice path"),
    ({"simulation.integrator": "rk4", "simulation.edge_state_update": "end_of_step"}, "auto", "end_of_step"),
    ({"simulation.edge_state_update": "end_of_step"}, "fused", "end_of_step"),
    ({"simulation.edge_state_update": "end_of_step"}, "lattice", "end_of_step"),
])
def test_unsupported_combinations_are_refused_not_ignored(over, path, match):
    """A scene key or option no step path implements is a clear error, never silently dropped."""
    with pytest.raises(ValueError, match=match):
        wr.Simulator(wr.load_scene(PAPER_SCENE, over), device="cpu", path=path)


def test_runge_kutta_takes_the_scatter_force_launches_when_asked():
    """RK around either force layout computes the same step."""
    scene = wr.load_scene(PAPER_SCENE, {"simulation.integrator": "rk4", "simulation.precision": "float64"})
    fused = wr.Simulator(scene, device="cpu").run(150).sphere_q
    scatter_sim = wr.Simulator(scene, device="cpu", path="scatter")
    assert scatter_sim.path == "scatter" and any(ln.name == "edge_forces" for ln in scatter_sim.launches())
    np.testing.assert_allclose(scatter_sim.run(150).sphere_q, fused, atol=1e-9, rtol=0)


def test_launches_bind_every_argument_by_name():
    """Every launch's inputs come from the kernel's own argument names: a missing one is an error naming it."""
    from warp_rheo.launch import bind

    sim = wr.Simulator(wr.load_scene(PAPER_SCENE), device="cpu", path="scatter")
    env = sim.environment()
    ln = next(ln for ln in sim.launches() if ln.name == "edge_forces")
    assert [a.label for a in ln.kernel.adj.args] == ["elements", "rest", "params", "obj", "watchdog", "dt"]
    del env["rest"]
    with pytest.raises(KeyError, match="'rest'"):
        bind(ln.kernel, env)


def test_no_step_kernel_takes_more_than_a_dozen_parameters():
    """Role structs keep every kernel's parameter list short (the positional lists had up to 42)."""
    over = {"pointer.enabled": True}
    for path in ("scatter", "fused", "lattice"):
        for integrator in ("euler", "rk4") if path != "lattice" else ("euler",):
            sim = wr.Simulator(wr.load_scene(PAPER_SCENE, {**over, "simulation.integrator": integrator}),
                               device="cpu", path=path)
            for ln in sim.launches():
                assert len(ln.kernel.adj.args) <= 12, (ln.name, len(ln.kernel.adj.args))


def test_reset_and_saved_states_replay_the_same_run():
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE, {"simulation.precision": "float64"}), device="cpu")
    first = sim.run(120).sphere_q
    mid = sim.save_state()
    after = sim.run(60).sphere_q
    sim.reset()
    np.testing.assert_array_equal(sim.run(120).sphere_q, first)
    sim.load_state(mid)
    np.testing.assert_array_equal(sim.run(60).sphere_q, after)
    seen = []
    sim.run(20, chunk=10, callback=lambda s, done: seen.append((s is sim, done)))
    assert seen == [(True, 10), (True, 20)]
    with pytest.raises(ValueError, match="particle_q"):
        sim.load_state({**mid, "particle_q": mid["particle_q"][:, :3]})


@pytest.mark.parametrize("bad,err", [(-1, ValueError), (2.5, TypeError), ("10", TypeError), (True, TypeError)])
def test_run_and_step_validate_their_step_counts(bad, err):
    sim = wr.Simulator(wr.load_scene(PAPER_SCENE), device="cpu")
    with pytest.raises(err, match="steps"):
        sim.run(bad)
    with pytest.raises(err, match="n must"):
        sim.step(bad)


@pytest.mark.parametrize("path", ["scatter", "fused", "lattice"])
def test_a_failed_world_is_frozen_voigt_fractions_included(path):
    """After the watchdog stops a world, nothing of its state changes: points, spheres and edge states."""
    base = wr.load_scene(PAPER_SCENE)
    sim = wr.Simulator([base, base.with_overrides({"material.kv": 1e8})], device="cpu", path=path)
    sim.run(300)
    assert [f["world"] for f in sim.failures()] == [1]
    frozen = sim.save_state()
    sim.run(20)
    after = sim.save_state()
    for k in ("particle_q", "particle_qd", "edge_voigt_fraction", "sphere_q", "sphere_qd"):
        np.testing.assert_array_equal(after[k][1], frozen[k][1], err_msg=k)
    assert not np.array_equal(after["particle_q"][0], frozen["particle_q"][0])  # the healthy world went on


def test_initial_state_names_every_state_array():
    """reset() rebuilds every State array: a field added to State must be given its initial value there too."""
    from dataclasses import fields

    from warp_rheo.model import initial_state

    sim = wr.Simulator(wr.load_scene(PAPER_SCENE, {"pointer.enabled": True}), device="cpu")
    start = initial_state(sim.model)
    assert set(start) == {f.name for f in fields(sim.state)}
    for k, v in sim.save_state().items():
        np.testing.assert_array_equal(start[k], v, err_msg=k)
