"""Haptic cutting (docs/haptics.md "Cutting", docs/cutting.md §7-§8): the energy a step cuts
(``Simulator.cut_energy``) against the float64 reference, the cutting force ``-(E / |d|) d_hat`` by hand for a cut
through one layer of edges, zero when nothing breaks, opposite the motion when it cuts, a 6-DOF device turning the
blade, a dead solver mid-cut ramping the device force to exactly zero, the scripted headless run, bad input."""

import math
import subprocess
import sys
from pathlib import Path

import cut_scenes
import numpy as np
import pytest
import reference as ref
from conftest import DEVICES
from test_blade_keys import TWO_SEGMENTS, edge_map
from test_haptics_stop import _assert_ramped_to_zero

import warp_rheo as wr
from warp_rheo.haptics.bridge import TRACE_COLUMNS, BridgeConfig, BridgeCore, Workspace
from warp_rheo.haptics.cutting import BladeTool, CutForce, quat_matrix
from warp_rheo.haptics.safety import FLAG_FAULT, FLAG_STALE, SafetyConfig
from warp_rheo.haptics.scripts import Script, builtin_script
from warp_rheo.haptics.session import device_spec, make_workspace, run_session
from warp_rheo.haptics.shm import SharedBlock, TraceRing
from warp_rheo.scene import SceneError, scene_from_dict

ROOT = Path(__file__).resolve().parent.parent
SCENE = ROOT / "scenes" / "haptic_cut.toml"
C = TRACE_COLUMNS.index
ID = (1.0, 0.0, 0.0, 0.0)

# a box falling onto the floor, cut while it lands (its edges hold energy), float64
CUT_SCENE = cut_scenes.CUT_SCENE + "[material]\nkv = 300.0\n"

# a free box (no gravity, no floor), float64: for the cut by hand
FREE = {"object": {"points_per_side": [4, 4, 4], "spacing": 0.5, "center": [0.0, 0.0, 0.0], "mass": 10.0},
        "simulation": {"precision": "float64", "gravity": [0.0, 0.0, 0.0]}, "floor": {"enabled": False},
        "sphere": {"enabled": False}, "blade": {"enabled": True}, "haptic": {"tool": "blade"}}


# ---- the energy a step cuts ------------------------------------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("which", ["velocity", "keys"])
def test_cut_energy_matches_the_float64_reference_step_by_step(tmp_path, device, which):
    """Every step's cut energy (the blade's edges at the step's start, the tets and surface triangles that go at
    its start) = the reference's, on both paths and in the GPU layout on the CPU."""
    path = tmp_path / f"{which}.toml"
    path.write_text(CUT_SCENE if which == "velocity" else TWO_SEGMENTS.replace("[sphere]", "[material]\nkv = 300.0\n"
                                                                                "[sphere]"))
    steps = 260
    r = ref.simulate(path, steps=steps)
    want = r["cut_energy"]
    assert (want > 0).sum() >= 3 and want.sum() > 1e-3
    layouts = [("fused", True), ("scatter", True)] + ([("fused", False)] if device == "cpu" else [])
    for p, serial in layouts:
        sim = wr.Simulator(wr.load_scene(path), device=device, path=p)
        sim.serial = serial
        got = np.zeros(steps)
        for n in range(steps):
            sim.step(1)
            got[n] = sim.cut_energy()[0]
        np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-12)
        to_ref = edge_map(sim.model.lattice, r["lattice"]["edges"])
        np.testing.assert_array_equal(sim.state.edge_active.numpy()[0].astype(bool), r["edge_active"][to_ref])


def test_cut_energy_is_zero_without_a_cut_and_before_the_first_step():
    sim = wr.Simulator(scene_from_dict(FREE), device="cpu")
    assert np.all(sim.cut_energy() == 0.0)
    sim.step(5)
    assert np.all(sim.cut_energy() == 0.0)  # the blade never moved
    plain = wr.Simulator(scene_from_dict({k: v for k, v in FREE.items() if k not in ("blade", "haptic")}), device="cpu")
    plain.step(2)
    assert np.all(plain.cut_energy() == 0.0)


# ---- the cutting force by hand --------------------------------------------------------------------------------
def stretched_free_box(sim, factors=(1.05, 1.12, 0.97)):
    p = sim.model.rest_points(0)
    c = p.mean(0)
    sim.state.particle_q.assign(((c + (p - c) * np.asarray(factors)))[None])
    return sim.points()


def test_the_cutting_force_of_one_layer_of_edges_is_its_energy_over_the_travel_by_hand():
    """A horizontal blade swept in one step across a stretched box, between two lattice planes: it severs exactly
    the edges that cross its height (one layer), their energy is sum kv (a X - L)^2 / 2 by hand, and the force is
    -(E / |d|) d_hat along its motion; the next step, held still, adds the tets that went (sum |d| unchanged)."""
    scene = scene_from_dict({**FREE, "blade": {"enabled": True, "a": [-2.0, 0.1, -2.0], "b": [-2.0, 0.1, 2.0]}})
    sim = wr.Simulator(scene, device="cpu")
    tool = BladeTool(scene, make_workspace(scene, 1.0))
    tool.place(sim)
    x = stretched_free_box(sim)
    e = sim.model.lattice.edges
    a = sim.voigt_fraction()
    rest = sim.model.edge_rest_voigt_length.numpy()[0]
    y = 0.1  # between the lattice planes y = -0.28 and 0.28 of the stretched box (h = 0.5 * 1.12)
    layer = (x[e[:, 0], 1] - y) * (x[e[:, 1], 1] - y) < 0
    length = np.linalg.norm(x[e[:, 1]] - x[e[:, 0]], axis=1)
    e_hand = 0.5 * scene.material.kv * float(np.sum((a[layer] * length[layer] - rest[layer]) ** 2))
    assert layer.sum() >= 16 and e_hand > 1e-3
    d = np.array([4.0, 0.0, 0.0])
    energy = tool.drive(sim, tool.centre + d)  # one solver step, the blade from x = -2 to x = +2
    np.testing.assert_array_equal(sim.state.edge_active.numpy()[0] == 0, layer)
    np.testing.assert_allclose(energy, e_hand, rtol=1e-12)
    np.testing.assert_allclose(tool.force, -(e_hand / 4.0) * d / 4.0, rtol=1e-12, atol=0)
    assert np.dot(tool.force, d) < 0  # opposite the motion
    energy2 = tool.drive(sim, tool.centre)  # held: no new edge; the layer's tets go with their energy
    assert energy2 > 0 and sim.state.tet_active.numpy()[0].sum() < len(sim.model.lattice.tets)
    np.testing.assert_allclose(tool.force, -((e_hand + energy2) / 4.0) * d / 4.0, rtol=1e-12)


def test_the_cutting_force_is_exactly_zero_when_nothing_breaks():
    """A blade moving through the air above the box, then at rest in it: no energy, no force."""
    scene = scene_from_dict({**FREE, "blade": {"enabled": True, "a": [-2.0, 3.0, -2.0], "b": [-2.0, 3.0, 2.0]}})
    sim = wr.Simulator(scene, device="cpu")
    tool = BladeTool(scene, make_workspace(scene, 1.0))
    tool.place(sim)
    stretched_free_box(sim)
    for k in range(12):
        tool.drive(sim, tool.centre + np.array([0.3, 0.0, 0.01 * k]))
        assert tool.force == (0.0, 0.0, 0.0) and sim.cut_energy()[0] == 0.0
    assert sim.edges_broken()[0] == 0


def test_cut_force_window():
    f = CutForce(3)
    assert f.update(0.0, (0.0, -0.01, 0.0)) == (0.0, 0.0, 0.0)
    assert f.update(2.0, (0.0, -0.01, 0.0)) == pytest.approx((0.0, 2.0 / 0.02, 0.0))
    assert f.update(0.0, (0.0, -0.01, 0.0)) == pytest.approx((0.0, 2.0 / 0.03, 0.0))
    assert f.update(0.0, (0.0, -0.01, 0.0)) == pytest.approx((0.0, 2.0 / 0.03, 0.0))
    assert f.update(0.0, (0.0, -0.01, 0.0)) == (0.0, 0.0, 0.0)  # out of the window
    assert f.update(5.0, (0.0, 0.0, 0.0)) == pytest.approx((0.0, 5.0 / 0.02, 0.0))  # over the window's travel
    assert CutForce(3).update(5.0, (0.0, 0.0, 0.0)) == (0.0, 0.0, 0.0)  # a blade that has not moved: no force
    with pytest.raises(ValueError):
        CutForce(0)


def test_a_6dof_device_turns_the_blade_and_a_3dof_keeps_its_direction():
    scene = scene_from_dict({**FREE, "blade": {"enabled": True, "a": [-2.0, 3.0, -2.0], "b": [-2.0, 3.0, 2.0]}})
    sim = wr.Simulator(scene, device="cpu")
    tool = BladeTool(scene, make_workspace(scene, 1.0))
    tool.place(sim)
    q = (math.cos(math.radians(15)), 0.0, math.sin(math.radians(15)), 0.0)  # 30 degrees about +y
    tool.drive(sim, tool.centre, q, oriented=True)
    a, b = sim.state.blade_set.numpy()[0]
    h = quat_matrix(q) @ np.array([0.0, 0.0, 2.0])
    np.testing.assert_allclose(b - a, 2 * h, atol=1e-12)
    assert abs(np.degrees(np.arctan2((b - a)[0], (b - a)[2])) - 30.0) < 1e-9
    tool.drive(sim, tool.centre, q, oriented=False)  # a 3-DOF device: the scene's direction
    a, b = sim.state.blade_set.numpy()[0]
    np.testing.assert_allclose(b - a, [0.0, 0.0, 4.0], atol=1e-12)


# ---- the device side: the bridge's safety rules ----------------------------------------------------------------
def test_a_dead_solver_during_cutting_ramps_the_cutting_force_to_exactly_zero():
    """The bridge in blade mode sends the published cutting force; when the solver stops publishing mid-cut the
    watchdog ramps it to exactly zero within the timeout, and it stays zero."""
    hold = Script("hold", (0.0,), ((0.0, -0.01, 0.0),), (ID,))
    cfg = BridgeConfig(device=device_spec("sim", script=hold), workspace=Workspace(), safety=SafetyConfig(
        max_force=9.0, timeout=20e-3), cpu=None, rt_priority=None, nice=0, lock_memory=False, trace_capacity=400,
        tool="blade")
    from warp_rheo.haptics.bridge import LAYOUT
    from warp_rheo.haptics.devices import make_device

    block = SharedBlock(LAYOUT, create=True)
    trace = TraceRing(TRACE_COLUMNS, 400, create=True)
    dev = make_device(cfg.device)
    dev.open()
    try:
        core = BridgeCore(cfg, block, trace, dev, t0_ns=0)
        period = cfg.period_ns
        for tick in range(300):
            now = tick * period
            if tick < 100:  # the solver publishes a cutting force of 6 N upward (resisting a downward cut)
                block["proxy"].write(tick, now, tick * 1e-3, 0.0, -0.01, 0.0, 0.0, -0.2, 0.0, 0.0, 6.0, 0.0)
            core.step(tick, now, period * 1e-9, 0)
        rows = trace.snapshot()
    finally:
        dev.close()
        trace.close()
        block.close()
    f = rows[:, [C("fx"), C("fy"), C("fz")]]
    assert f[60:100, 1].min() == pytest.approx(6.0)  # slew-limited up to it, then held
    assert np.all(np.diff(np.linalg.norm(f[100:], axis=1)) <= 1e-12)
    dead = rows[:, C("tick")] >= 99 + 20
    assert np.all(f[dead] == 0.0) and np.all(rows[dead, C("flags")].astype(int) & FLAG_STALE)
    assert np.all(rows[rows[:, C("tick")] < 100, C("raw_fy")] == 6.0)


class DiesMidCut:
    """The Warp solver, whose world stops advancing a few steps after the blade first cuts something."""

    def __init__(self, scene, after=4):
        self.sim = wr.Simulator(scene, device="cpu")
        self.after, self.cut_at, self.frozen = after, None, False

    def step(self, n=1):
        for _ in range(n):
            if self.cut_at is not None and self.sim.completed_steps()[0] >= self.cut_at + self.after:
                self.frozen = True
                return
            self.sim.step(1)
            if self.cut_at is None and self.sim.cut_energy()[0] > 0:
                self.cut_at = int(self.sim.completed_steps()[0])

    def __getattr__(self, name):
        return getattr(self.sim, name)


def _fast_cut():
    """Settle 0.4 s, then down 11 cm (device) in 1.2 s."""
    return Script("fast_cut", (0.0, 0.4, 1.6), ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, -0.11, 0.0)), (ID,) * 3)


def test_a_solver_that_dies_mid_cut_is_a_safety_stop_and_the_force_ramps_to_exactly_zero():
    scene = wr.load_scene(SCENE)
    holder = {}

    def make(sc):
        holder["sim"] = DiesMidCut(sc)
        return holder["sim"]

    res = run_session(scene, device_spec("sim", script=_fast_cut()), 1.6, clock="lockstep", make_solver=make,
                      warmup=False, workspace=make_workspace(scene, 40.0))
    stop = res.safety_stop
    assert holder["sim"].frozen and stop is not None and stop["reason"] == "solver_failed"
    rows = res.trace
    f = rows[:, [C("fx"), C("fy"), C("fz")]]
    at = rows[:, C("tick")] == stop["tick"]
    assert np.linalg.norm(f[np.nonzero(at)[0][0] - 1]) > 0.0, "the device felt the cut when the solver died"
    _assert_ramped_to_zero(f, rows[:, C("flags")], rows[:, C("tick")], stop["tick"], received_before=None)
    assert np.all(rows[rows[:, C("tick")] >= stop["tick"], C("flags")].astype(int) & FLAG_FAULT)


# ---- a scripted session ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cut_session():
    scene = wr.load_scene(SCENE)
    return scene, run_session(scene, device_spec("sim", script=_fast_cut()), 1.6, clock="lockstep", warmup=False,
                              workspace=make_workspace(scene, 40.0))


def test_a_scripted_downward_cut_resists_the_motion_and_is_zero_in_the_air(cut_session):
    scene, res = cut_session
    rows, log = res.trace, res.solver
    raw = rows[:, [C("raw_fx"), C("raw_fy"), C("raw_fz")]]
    assert res.safety_stop is None and res.summary["cutting"]["edges_broken"] > 20
    assert res.summary["cutting"]["energy_cut_j"] > 0.1
    # before the blade reaches the box (y 1.0 once it lies on the floor) the force is exactly zero
    air = rows[:, C("proxy_y")] > 1.2
    assert air.sum() > 300 and np.all(raw[air] == 0.0)
    # a vertical stroke: the force is vertical and upward (against the downward motion), never downward
    assert np.all(raw[:, [0, 2]] == 0.0) and raw[:, 1].min() >= 0.0 and raw[:, 1].max() > 0.5
    # every tick with a force has had a cut within the last 10 ms of solver steps, and each cut is felt
    cut_steps = log[log[:, 15] > 0, 2].astype(int)
    felt = rows[raw[:, 1] > 0, C("proxy_step")].astype(int)
    assert np.all([np.any((s - cut_steps >= 0) & (s - cut_steps < 10)) for s in felt])
    # the device never gets more than its limit, nor a force older than the watchdog allows
    assert np.linalg.norm(rows[:, [C("fx"), C("fy"), C("fz")]], axis=1).max() <= 9.0 + 1e-9
    assert res.summary["stale_force_violations"] == 0


def test_the_lockstep_cut_is_deterministic(cut_session):
    scene, res = cut_session
    again = run_session(scene, device_spec("sim", script=_fast_cut()), 1.6, clock="lockstep", warmup=False,
                        workspace=make_workspace(scene, 40.0))
    np.testing.assert_array_equal(np.nan_to_num(again.trace[:, :C("work_us")]),
                                  np.nan_to_num(res.trace[:, :C("work_us")]))


def test_the_cli_runs_the_scripted_cut_headless(tmp_path):
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "warp_rheo", "haptic", str(SCENE), "--script", "cut_down", "--clock",
                        "lockstep", "--duration", "2.0", "--out", str(out), "--quiet"], capture_output=True,
                       text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    import json

    summary = json.loads((out / "haptic_summary.json").read_text())
    assert summary["runs"]["run"]["cutting"]["edges_broken"] > 20
    assert (out / "haptic_force.png").stat().st_size > 10_000 and (out / "haptic_trace.csv").is_file()
    assert builtin_script("cut_down").workspace_scale == summary["workspace_scale"]


def test_a_realtime_cut_keeps_the_safety_invariants():
    """The bridge in its own process at 1 kHz, the Warp solver paced beside it: whatever the load, no force older
    than the watchdog allows and none above the limit reaches the device, and the blade went down through the box."""
    scene = wr.load_scene(SCENE)
    fast = Script("fast_cut", (0.0, 0.2, 1.2), ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, -0.11, 0.0)), (ID,) * 3)
    res = run_session(scene, device_spec("sim", script=fast), 1.2, rt=False, warmup=True,
                      workspace=make_workspace(scene, 40.0))
    s = res.summary
    assert not s["bridge_dead"] and s["safety_stop"] is None
    assert s["ticks"] > 100 and s["solver_updates"] > 10
    assert s["stale_force_violations"] == 0 and s["force_max_n"] <= 9.0 + 1e-9
    assert res.solver[-1, 9] < 2.0 and s["cutting"]["edges_broken"] >= 0  # the blade centre came down


# ---- bad input -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("tables,match", [
    ({"haptic": {"tool": "blade"}}, "set blade.enabled"),
    ({"haptic": {"tool": "blade"}, "blade": {"enabled": True, "velocity": [0, -1, 0]}}, "drop blade.velocity"),
    ({"haptic": {"tool": "blade"}, "blade": {"enabled": True}, "pointer": {"enabled": True}}, "no contact body"),
    ({"haptic": {"tool": "knife"}}, "haptic.tool"),
    ({"haptic": {"cut_window": 0.0}}, "haptic.cut_window"),
])
def test_bad_haptic_cutting_tables_are_one_line(tables, match):
    with pytest.raises(SceneError, match=match) as e:
        scene_from_dict(tables)
    assert "\n" not in str(e.value)


def test_the_cli_refuses_the_mock_solver_for_a_blade_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "warp_rheo", "haptic", str(SCENE), "--solver", "mock", "--clock",
                        "lockstep", "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "needs --solver warp" in r.stderr
