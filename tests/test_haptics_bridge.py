"""The bridge process: coupling recomputed every tick, watchdog on a dead solver, a dead bridge detected.

No timing is asserted (timings belong to tools/bench_haptics.py); every wait is bounded and every
process and shared-memory segment is cleaned up.
"""

import math
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import pytest

from warp_rheo.haptics.bridge import TRACE_COLUMNS, Bridge, BridgeConfig, Workspace
from warp_rheo.haptics.mock import MockSolver, fake_solver_process
from warp_rheo.haptics.safety import FLAG_STALE, SafetyConfig
from warp_rheo.haptics.scripts import Script, builtin_script
from warp_rheo.haptics.session import device_spec, run_session
from warp_rheo.scene import load_scene

ROOT = Path(__file__).resolve().parent.parent
SCENE = ROOT / "scenes" / "haptic_poke.toml"
C = TRACE_COLUMNS.index
K, CD = 2000.0, 5.0


def _config(script, **kw):
    base = dict(device=device_spec("sim", script=script), workspace=Workspace(origin=(0.0, 0.0, 0.0), scale=1.0),
                coupling_stiffness=K, coupling_damping=CD, safety=SafetyConfig(max_force=9.0, timeout=20e-3),
                cpu=None, rt_priority=None, nice=0, lock_memory=False, trace_capacity=20_000)
    base.update(kw)
    return BridgeConfig(**base)


def _wait(cond, timeout=10.0):
    end = time.perf_counter() + timeout
    while not cond():
        if time.perf_counter() > end:
            return False
        time.sleep(0.002)
    return True


def _slide():
    """Device moving +x at a steady pace (a ramp), so that its pose changes every tick."""
    return Script("ramp", (0.0, 2.0), ((0.0, 0.0, 0.0), (0.02, 0.0, 0.0)), ((1.0, 0.0, 0.0, 0.0),) * 2)


def test_bridge_recomputes_the_coupling_force_every_tick_from_the_latest_proxy_state():
    cfg = _config(_slide())
    with Bridge(cfg) as bridge:
        bridge.start()
        bridge.begin()
        assert _wait(lambda: bridge.block["pose"].read()[1] is not None)
        # one proxy update only, then silence: between updates the force must follow the device
        proxy = (0.0, -0.001, 0.0)
        bridge.block["proxy"].write(1, time.perf_counter_ns(), 0.0, *proxy, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        assert _wait(lambda: bridge.trace.count > 60)
        bridge.stop()
        rows = bridge.trace_rows
    used = rows[rows[:, C("proxy_step")] == 1]
    assert len(used) > 5
    for r in used:
        target = r[[C("target_x"), C("target_y"), C("target_z")]]
        vdev = r[[C("dev_vx"), C("dev_vy"), C("dev_vz")]]
        expect = -(K * (target - np.array(proxy)) - CD * (0.0 - vdev))  # -F_vc, proxy at rest
        assert np.allclose(r[[C("raw_fx"), C("raw_fy"), C("raw_fz")]], expect, rtol=1e-9, atol=1e-9)
    fresh = used[used[:, C("force_age_ms")] < 10.0]
    assert len(np.unique(fresh[:, C("raw_fx")])) > 1, "the force must not be a stale constant between updates"


def test_solver_process_death_zeroes_the_device_force_within_the_timeout():
    hold = Script("hold", (0.0,), ((0.0, -0.01, 0.0),), ((1.0, 0.0, 0.0, 0.0),))  # 20 N asked: clamped to 9 N
    cfg = _config(hold)
    with Bridge(cfg) as bridge:
        bridge.start()
        solver = mp.get_context("spawn").Process(target=fake_solver_process, args=(bridge.block.name, (0.0, 0.0, 0.0)),
                                                 kwargs={"max_time": 20.0}, daemon=True)
        solver.start()
        try:
            bridge.begin()
            # the bridge has served 30 ticks from the live solver's states
            assert _wait(lambda: (bridge.block["status"].read()[1] or (0,) * 13)[12] >= 30, timeout=20.0)
            solver.kill()
            solver.join(5)
            kill_t = (time.perf_counter_ns() - bridge.block.cell("start_ns")) * 1e-9
            n_at_kill = bridge.trace.count
            assert _wait(lambda: bridge.trace.count > n_at_kill + 80)  # at least 80 ticks after the kill
            bridge.stop()
        finally:
            if solver.is_alive():
                solver.kill()
        rows = bridge.trace_rows
    f = np.linalg.norm(rows[:, [C("fx"), C("fy"), C("fz")]], axis=1)
    age = rows[:, C("force_age_ms")]
    before = rows[:, C("t")] < kill_t - 0.005
    assert f[before].max() == pytest.approx(9.0), "alive: the clamp holds the 20 N pull at 9 N"
    assert np.all(f[age >= 20.0] == 0.0), "a force older than the watchdog timeout reached the device"
    assert np.all(f <= 9.0 + 1e-9)
    assert np.any(age >= 20.0) and f[-1] == 0.0 and int(rows[-1, C("flags")]) & FLAG_STALE
    late = rows[(age > 10.0) & (rows[:, C("t")] > kill_t)]
    if len(late) > 1:  # inside the ramp the force only goes down
        assert np.all(np.diff(np.linalg.norm(late[:, [C("fx"), C("fy"), C("fz")]], axis=1)) <= 1e-9)


def test_clamp_holds_in_the_running_loop():
    press = Script("deep", (0.0, 0.2), ((0.0, 0.0, 0.0), (0.0, -0.5, 0.0)), ((1.0, 0.0, 0.0, 0.0),) * 2)
    cfg = _config(press, safety=SafetyConfig(max_force=9.0, timeout=20e-3, workspace=1.0))  # 0.5 m: inside
    with Bridge(cfg) as bridge:
        bridge.start()
        bridge.begin()
        end = time.perf_counter() + 5.0
        step = 0
        while bridge.trace.count < 300 and time.perf_counter() < end:
            step += 1  # a live solver: its step advances (a frozen one is a safety stop)
            bridge.block["proxy"].write(step, time.perf_counter_ns(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            time.sleep(0.001)
        bridge.stop()
        rows = bridge.trace_rows
    raw = np.linalg.norm(rows[:, [C("raw_fx"), C("raw_fy"), C("raw_fz")]], axis=1)
    f = np.linalg.norm(rows[:, [C("fx"), C("fy"), C("fz")]], axis=1)
    assert raw.max() > 500.0  # 0.5 m at 2000 N/m asked
    assert f.max() <= 9.0 + 1e-9
    step = np.linalg.norm(np.diff(rows[:, [C("fx"), C("fy"), C("fz")]], axis=0), axis=1)
    dt = np.diff(rows[:, C("t")])
    assert np.all(step <= cfg.safety.max_force_rate * dt + 1e-9)


def test_a_dead_bridge_is_detected_and_ends_the_session():
    scene = load_scene(SCENE)
    spec = device_spec("sim", script=builtin_script("idle"))
    t0 = time.perf_counter()
    res = run_session(scene, spec, 3.0, make_solver=MockSolver, rt=False, warmup=False, kill_bridge_at=0.25)
    assert time.perf_counter() - t0 < 2.5, "the session must end when the bridge dies, not run on"
    assert res.summary["bridge_dead"] is True
    stop = res.summary["safety_stop"]
    assert stop["reason"] == "bridge_dead" and stop["detected_by"] == "session" and stop["t_s"] >= 0.25
    assert res.summary["bridge_dead_at_s"] >= 0.25
    assert res.summary["solver_sim_time_s"] < 1.0, "the solver must not carry on after the bridge died"
    assert len(res.trace) > 0  # the trace up to the death survives
    assert any("bridge" in m for _, m in res.events)


def test_bridge_reports_a_device_that_cannot_open():
    import socket

    from warp_rheo.haptics.bridge import BridgeError

    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    try:
        cfg = _config(_slide(), device={"backend": "udp", "host": "127.0.0.1", "port": taken.getsockname()[1]})
        with Bridge(cfg) as bridge:
            with pytest.raises(BridgeError, match="udp device: cannot bind"):
                bridge.start()
        assert not bridge.alive()
    finally:
        taken.close()


def test_bridge_exits_when_told_before_start():
    cfg = _config(_slide())
    with Bridge(cfg) as bridge:
        bridge.start()
        report = bridge.stop()
    assert report.get("stopped") == "before start"
    assert not math.isnan(report.get("exitcode", 0))
