"""The safety stop (issue 15): a failed or frozen world, an absurd or jumping device pose, a non-finite or
ejected proxy, a dead bridge -> the device force ramps to zero within the watchdog timeout, stays exactly zero,
carries FLAG_FAULT, the session ends (exit code 3) and says why (trace, summary, one line on stderr).

On the ``sim`` backend (lockstep: deterministic, in-process; realtime for the bridge's death) the force the
device received is the trace's; on the ``udp`` backend it is what a driver on 127.0.0.1 received, datagram by
datagram. No timing is asserted: every wait is bounded, the sessions are short.
"""

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from warp_rheo.haptics import udp
from warp_rheo.haptics.bridge import TRACE_COLUMNS, Bridge, BridgeConfig, Workspace
from warp_rheo.haptics.mock import MockSolver
from warp_rheo.haptics.safety import (
    FAULT_POSE_JUMP,
    FAULT_POSE_NONFINITE,
    FAULT_POSE_OUTSIDE,
    FAULT_SOLVER_FAILED,
    FAULT_SOLVER_FROZEN,
    FLAG_FAULT,
    FLAG_STALE,
    ForceSafety,
    PoseGuard,
    SafetyConfig,
)
from warp_rheo.haptics.scripts import Script, builtin_script
from warp_rheo.haptics.session import device_spec, make_workspace, run_session, surface_gap
from warp_rheo.scene import load_scene

ROOT = Path(__file__).resolve().parent.parent
SCENE = ROOT / "scenes" / "haptic_poke.toml"
C = TRACE_COLUMNS.index
ID = (1.0, 0.0, 0.0, 0.0)
TIMEOUT_TICKS = 20  # the default 20 ms watchdog at 1 kHz


def _scene():
    return load_scene(SCENE)


def _press_depth(scene, scale=2.0, extra=0.004):
    """Device y [m] that presses ``extra`` (device) below the rendered face: a steady force of a few N."""
    return -(surface_gap(scene) / scale + extra)


def _assert_ramped_to_zero(force, flags, seq, trip_tick, received_before=1.0):
    """The force the device received: non-zero before the trip, non-increasing from the trip tick on, exactly
    zero from trip + timeout on and to the end, FLAG_FAULT on every one from the trip tick on."""
    force, flags, seq = np.asarray(force, float), np.asarray(flags, np.int64), np.asarray(seq)
    mag = np.linalg.norm(force, axis=1)
    before, after = seq < trip_tick, seq >= trip_tick
    if received_before is not None:  # a real-time run on a loaded machine may fail before its first force
        assert mag[before].max() > received_before, "the device should have been pushed before the stop"
    assert after.sum() >= 2, "the device must go on receiving (zero) forces after the stop"
    assert np.all(flags[after] & FLAG_FAULT), "every force from the trip on carries the safety-stop flag"
    m = mag[after]
    assert np.all(np.diff(m) <= 1e-9), "after the stop the force only goes down"
    late = seq >= trip_tick + TIMEOUT_TICKS
    assert late.any() and np.all(force[late] == 0.0), "zero within the timeout, and exactly zero from then on"
    assert np.all(flags[late] & FLAG_STALE)
    assert np.all(force[-1] == 0.0)


def _assert_trace_ramped(res):
    stop = res.summary["safety_stop"]
    rows = res.trace
    _assert_ramped_to_zero(rows[:, [C("fx"), C("fy"), C("fz")]], rows[:, C("flags")], rows[:, C("tick")],
                           stop["tick"])
    after = rows[:, C("tick")] >= stop["tick"]
    assert np.all(rows[after, C("fault")] == stop["code"]) and np.all(rows[~after, C("fault")] == 0)
    assert stop["force_zero_after_ms"] <= TIMEOUT_TICKS
    return stop


def _lockstep(scene, script, duration=1.5, make_solver=MockSolver, **kw):
    return run_session(scene, device_spec("sim", script=script), duration, clock="lockstep", make_solver=make_solver,
                       warmup=False, workspace=make_workspace(scene, 2.0), **kw)


def _hold_then(scene, t_event, pos_after, t_after=None):
    """Settle, press to a steady few newtons by 0.6 s, hold, then move to ``pos_after`` between ``t_event`` and
    ``t_after``."""
    y = _press_depth(scene)
    times = (0.0, 0.1, 0.6, t_event) + ((t_after,) if t_after else ())
    pos = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, y, 0.0), (0.0, y, 0.0)) + ((pos_after,) if t_after else ())
    return Script("hold_then", times, pos, (ID,) * len(times))


# ---- the pure parts -------------------------------------------------------------------------------------
def test_a_tripped_force_ramps_from_the_last_force_to_exactly_zero_and_stays_there():
    cfg = SafetyConfig(max_force=9.0, timeout=20e-3)
    s = ForceSafety(cfg)
    for _ in range(20):
        s.apply(0.0, 6.0, 0.0, age=0.0, dt=1e-3)
    assert s.trip(FAULT_POSE_JUMP) and not s.trip(FAULT_SOLVER_FAILED), "the first stop wins"
    out = [s.apply(0.0, 9.0, 0.0, age=0.0, dt=1e-3) for _ in range(40)]  # a fresh, large raw force: ignored
    mags = [math.hypot(o[0], o[1]) for o in out]
    assert mags[0] == pytest.approx(6.0 * 0.9)  # ramp over timeout - grace = 10 ms
    assert all(b <= a for a, b in zip(mags, mags[1:], strict=False))
    assert all(o[:3] == (0.0, 0.0, 0.0) and o[4] & FLAG_FAULT and o[4] & FLAG_STALE for o in out[10:])
    s.reset()
    assert s.apply(0.0, 9.0, 0.0, age=0.0, dt=1e-3)[:3] == (0.0, 0.0, 0.0), "reset does not un-latch"
    assert s.fault == FAULT_POSE_JUMP


def test_pose_guard_limits():
    g = PoseGuard(0.06, max_speed=5.0, jump_tolerance=2e-3)
    assert g.check_pose((0.0, 0.0, 0.0), None, ID, 0.0) == 0
    assert g.check_pose((0.004, 0.0, 0.0), None, ID, 1e-3) == 0  # 4 mm in 1 ms: 5 mm/ms + 2 mm allowed
    assert g.check_pose((0.02, 0.0, 0.0), None, ID, 2e-3) == FAULT_POSE_JUMP
    assert g.check_pose((0.02, 0.0, 0.0), None, ID, 5e-3, 5e-3) == 0  # a stalled driver: 4 ms elapsed
    assert g.check_pose((0.0, -1e6, 0.0), None, ID, 1.0) == FAULT_POSE_OUTSIDE
    assert g.check_pose((math.nan, 0.0, 0.0), None, ID, 1.0) == FAULT_POSE_NONFINITE
    assert g.check_pose((0.0, 0.0, 0.0), (math.inf, 0.0, 0.0), ID, 1.0) == FAULT_POSE_NONFINITE
    assert g.check_proxy((0.0, 0.13, 0.0), (0.0, 0.0, 0.0)) != 0 and g.check_proxy((0.0, 0.1, 0.0), (0, 0, 0)) == 0
    with pytest.raises(ValueError):
        SafetyConfig(workspace=-1.0)
    with pytest.raises(ValueError):
        SafetyConfig(max_speed=0.0)


def test_udp_device_does_not_let_a_burst_hide_a_bad_pose():
    """Several datagrams drained in one tick: a non-finite or out-of-workspace one is passed on, not the newest."""
    from warp_rheo.haptics.devices import UdpDevice

    dev = UdpDevice(port=0)
    dev.open()
    try:
        dev.set_limits((0.06, 0.06, 0.06))
        with udp.UdpDriver(dev.port) as drv:
            for bad in ((math.nan, 0.0, 0.0), (0.0, -1e6, 0.0)):
                drv.send_pose((0.0, 0.0, 0.0))
                drv.send_pose(bad)
                drv.send_pose((0.001, 0.0, 0.0))
                time.sleep(0.05)
                p = dev.read(1, 0.0).position
                assert not math.isfinite(p[0]) if math.isnan(bad[0]) else p[1] == -1e6
            drv.send_pose((0.0, 0.0, 0.0))
            drv.send_pose((0.001, 0.0, 0.0))
            time.sleep(0.05)
            assert dev.read(2, 0.0).position == pytest.approx((0.001, 0.0, 0.0))  # all good: the newest
    finally:
        dev.close()


# ---- sim backend (lockstep) -------------------------------------------------------------------------------
def test_sim_failed_world_ramps_the_force_to_zero_and_ends_the_session():
    scene = _scene()
    res = _lockstep(scene, _hold_then(scene, 1.5, None), 1.5, make_solver=lambda sc: MockSolver(sc, fail_at_step=900))
    stop = _assert_trace_ramped(res)
    assert stop["reason"] == "solver_failed" and stop["detected_by"] == "solver"
    assert "failed at step 901" in stop["message"]
    assert res.trace[-1, C("tick")] < 1000, "the session ends after the ramp"


def test_sim_pose_out_of_workspace():
    scene = _scene()
    res = _lockstep(scene, _hold_then(scene, 0.8, (0.0, -0.3, 0.0), 1.4))  # 0.3 m down, slowly: no jump
    stop = _assert_trace_ramped(res)
    assert stop["reason"] == "pose_out_of_workspace" and "outside its workspace" in stop["message"]
    i = int(np.nonzero(res.trace[:, C("tick")] == stop["tick"])[0][0])
    assert res.trace[i, C("dev_y")] < -0.15, "the trace records the pose that tripped it"
    assert np.all(res.trace[i:, C("target_y")] == res.trace[i - 1, C("target_y")]), \
        "the solver's target holds at the last good pose"
    assert res.trace[i - 1, C("target_y")] >= scene.pointer.position[1] - 2.0 * 0.15 - 1e-9


def test_sim_non_finite_pose():
    scene = _scene()
    res = _lockstep(scene, _hold_then(scene, 0.8, (0.0, math.nan, 0.0), 1.0))
    stop = _assert_trace_ramped(res)
    assert stop["reason"] == "pose_nonfinite"
    assert np.all(np.isfinite(res.trace[:, C("target_y")])), "a NaN pose never reaches the solver"


def test_sim_pose_jump():
    scene = _scene()
    y = _press_depth(scene)
    res = _lockstep(scene, _hold_then(scene, 0.8, (0.03, y, 0.0), 0.802))  # 3 cm in 2 ms, inside the workspace
    stop = _assert_trace_ramped(res)
    assert stop["reason"] == "pose_jump" and "5 m/s" in stop["message"]


def test_sim_non_finite_proxy():
    scene = _scene()

    class Diverging(MockSolver):
        def pointer_state(self):
            x, v = super().pointer_state()
            return (x * math.nan, v) if self.steps >= 800 else (x, v)

    stop = _assert_trace_ramped(_lockstep(scene, _hold_then(scene, 1.5, None), make_solver=Diverging))
    assert stop["reason"] == "proxy_nonfinite"


def test_sim_frozen_world_that_keeps_publishing_is_a_safety_stop():
    """A solver whose world froze but which republishes the frozen proxy with fresh time stamps (issue 15):
    the force ages from the frozen step, the watchdog takes it to zero, and the bridge latches."""
    hold = Script("hold", (0.0,), ((0.0, -0.002, 0.0),), (ID,))  # 4 N against a proxy at the origin
    cfg = BridgeConfig(device=device_spec("sim", script=hold), workspace=Workspace(), coupling_stiffness=2000.0,
                       coupling_damping=0.0, safety=SafetyConfig(max_force=9.0, timeout=20e-3), cpu=None,
                       rt_priority=None, nice=0, lock_memory=False, trace_capacity=20_000)
    with Bridge(cfg) as bridge:
        bridge.start()
        bridge.begin()
        rec = bridge.block["proxy"]
        end = time.perf_counter() + 10.0
        step = 0
        while time.perf_counter() < end and not bridge.block.cell("trip"):
            step = step + 1 if step < 200 else step  # the world freezes at step 200, the stamps stay fresh
            rec.write(step, time.perf_counter_ns(), 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.001)
        end = time.perf_counter() + 2.0
        while time.perf_counter() < end:  # keep republishing: the stop must hold
            rec.write(step, time.perf_counter_ns(), 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.001)
            if bridge.trace.count > bridge.block.cell("trip_tick") + 60:
                break
        trip, tick = bridge.block.cell("trip"), bridge.block.cell("trip_tick")
        bridge.stop()
        rows = bridge.trace_rows
    assert trip == FAULT_SOLVER_FROZEN
    f = rows[:, [C("fx"), C("fy"), C("fz")]]
    _assert_ramped_to_zero(f, rows[:, C("flags")], rows[:, C("tick")], tick)
    # the watchdog saw the frozen state age: the force was never older than the timeout, and it was
    # zero by the timeout after the last fresh step (the trip comes just after)
    nonzero = np.linalg.norm(f, axis=1) > 0
    assert np.all(rows[nonzero, C("force_age_ms")] <= 20.0)
    assert np.all(rows[rows[:, C("tick")] >= tick, C("fault")] == FAULT_SOLVER_FROZEN)


# ---- sim backend (realtime): the bridge dies --------------------------------------------------------------
def test_sim_bridge_death_ends_the_session_at_once():
    scene = _scene()
    res = run_session(scene, device_spec("sim", script=builtin_script("idle").stretched(3.0)), 3.0,
                      make_solver=MockSolver, rt=False, warmup=False, kill_bridge_at=0.3)
    stop = res.summary["safety_stop"]
    assert stop["reason"] == "bridge_dead" and stop["detected_by"] == "session" and stop["t_s"] >= 0.3
    assert res.summary["solver_sim_time_s"] < 1.5, "the solver is not stepped on after the bridge died"
    assert stop["zero_datagrams_sent"] == 0  # not a udp device


# ---- udp backend (realtime, a driver on 127.0.0.1) --------------------------------------------------------
class _Driver(threading.Thread):
    """Sends ``pose(i)`` every millisecond (None: nothing; a tuple with NaN: a NaN datagram), records every
    force datagram received, in order, until told to stop."""

    def __init__(self, pose):
        super().__init__(daemon=True)
        self.pose = pose
        self.port = None
        self.ready = threading.Event()
        self.done = threading.Event()
        self.got = []  # (seq, force, flags)

    def on_ready(self, report):
        self.port = report["device"]["port"]
        self.ready.set()

    def run(self):
        if not self.ready.wait(60):
            return
        with udp.UdpDriver(self.port) as drv:
            i, nxt = 0, time.perf_counter()
            while not self.done.is_set():
                p = self.pose(i)
                if p is not None:
                    drv.seq += 1
                    drv.sock.sendto(udp.pack_pose(drv.seq, 0, p), drv.addr)
                while True:
                    try:
                        data = drv.sock.recv(256)
                    except (BlockingIOError, InterruptedError):
                        break
                    except ConnectionRefusedError:
                        continue
                    f = udp.unpack_force(data)
                    if f is not None:
                        self.got.append((f[0], f[3], f[6]))
                i += 1
                nxt += 1e-3
                time.sleep(max(0.0, nxt - time.perf_counter()))

    def finish(self):
        time.sleep(0.05)
        self.done.set()
        self.join(5.0)
        assert self.got, "the driver received no force datagram"
        seq = np.array([g[0] for g in self.got])
        force = np.array([g[1] for g in self.got])
        flags = np.array([g[2] for g in self.got])
        return seq, force, flags


def _udp_session(pose, duration=3.0, make_solver=MockSolver, **kw):
    scene = kw.pop("scene", None) or _scene()
    drv = _Driver(pose)
    drv.start()
    try:
        res = run_session(scene, device_spec("udp", port=0), duration, make_solver=make_solver, rt=False,
                          warmup=kw.pop("warmup", False), workspace=make_workspace(scene, 2.0),
                          on_ready=drv.on_ready, **kw)
    finally:
        got = drv.finish()
    return res, got


def _assert_udp_ramped(res, got, reason, duration=3.0):
    stop = res.summary["safety_stop"]
    assert stop is not None and stop["reason"] == reason, res.summary.get("safety_stop")
    seq, force, flags = got
    _assert_ramped_to_zero(force, flags, seq, stop["tick"])
    assert flags[-1] & FLAG_FAULT and flags[-1] & FLAG_STALE and np.all(force[-1] == 0.0), \
        "the last datagram is a zero force flagged stale and safety stop"
    assert res.summary["solver_sim_time_s"] < duration * 0.8, "the session ends at the stop"
    return stop


def _press_then(scene, bad_from, bad, n_bad=3, after=None):
    y = _press_depth(scene)
    press = (0.0, y, 0.0)

    def pose(i):
        if i < 100:
            return (0.0, y * i / 100, 0.0)
        if bad_from <= i < bad_from + n_bad:
            return bad
        return press if after is None else after

    return pose


def test_udp_absurd_poses_stop_the_session():
    """Issue 15: three finite but absurd poses (y = -1e6 m) turned a 4 N press into 9 N for 5 s."""
    scene = _scene()
    res, got = _udp_session(_press_then(scene, 600, (0.0, -1e6, 0.0)), scene=scene)
    stop = _assert_udp_ramped(res, got, "pose_out_of_workspace")
    assert "(0, -1e+06, 0)" in stop["message"]
    assert res.summary["bridge"]["final"]["safety_stop"]["code"] == FAULT_POSE_OUTSIDE


def test_udp_non_finite_pose():
    scene = _scene()
    res, got = _udp_session(_press_then(scene, 600, (math.nan, 0.0, 0.0), n_bad=1), scene=scene)
    _assert_udp_ramped(res, got, "pose_nonfinite")
    assert res.summary["bridge"]["final"]["device"]["nonfinite"] >= 1
    assert res.summary["bridge"]["final"]["safety_stop"]["code"] == FAULT_POSE_NONFINITE


def test_udp_pose_jump():
    scene = _scene()
    y = _press_depth(scene)
    res, got = _udp_session(_press_then(scene, 600, (0.04, y, 0.0), n_bad=1, after=(0.04, y, 0.0)), scene=scene)
    _assert_udp_ramped(res, got, "pose_jump")
    assert res.summary["bridge"]["final"]["safety_stop"]["code"] == FAULT_POSE_JUMP


def test_udp_failed_world():
    scene = _scene()
    res, got = _udp_session(_press_then(scene, 10**9, None), scene=scene,
                            make_solver=lambda sc: MockSolver(sc, fail_at_step=700))
    stop = _assert_udp_ramped(res, got, "solver_failed")
    assert stop["detected_by"] == "solver"


def test_udp_bridge_death_zeroes_the_driver():
    """Issue 15: the driver's last datagram said 7.1 N and no zero-force datagram followed."""
    scene = _scene()
    res, (seq, force, flags) = _udp_session(_press_then(scene, 10**9, None), scene=scene, kill_bridge_at=0.6)
    stop = res.summary["safety_stop"]
    assert stop["reason"] == "bridge_dead" and stop["zero_datagrams_sent"] >= 1
    assert np.linalg.norm(force, axis=1).max() > 1.0
    last = np.nonzero(np.linalg.norm(force, axis=1) > 0)[0][-1]
    tail = slice(last + 1, None)
    assert len(force[tail]) >= 1 and np.all(force[tail] == 0.0)
    assert np.all(flags[-stop["zero_datagrams_sent"]:] & FLAG_FAULT) and flags[-1] & FLAG_STALE
    assert res.summary["solver_sim_time_s"] < 2.0


# ---- the command line --------------------------------------------------------------------------------------
def _cli(*args, timeout=180):
    return subprocess.run([sys.executable, "-m", "warp_rheo.haptics.cli", "haptic", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def _error_lines(stderr):
    """stderr less Warp's own start-up notes (a CUDA-less machine prints one)."""
    return [ln for ln in stderr.strip().splitlines() if ln.strip() and not ln.startswith("Warp ")]


@pytest.mark.parametrize("backend", ["sim", "udp"])
def test_cli_refuses_an_unstable_time_step_like_run(backend, tmp_path):
    r = _cli(str(SCENE), "--set", "pointer.coupling_stiffness=1e7", "--device-backend", backend, "--udp-port", "0",
             "--out", str(tmp_path / "o"), "--solver", "mock", "--duration", "0.2")
    lines = _error_lines(r.stderr)
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "exceeds the stable estimate" in lines[0] and "--force" in lines[0] and "Traceback" not in r.stderr


@pytest.mark.parametrize("backend", ["sim", "udp"])
def test_cli_missing_warp_device_is_one_line(backend, tmp_path):
    pytest.importorskip("warp")
    import warp as wp

    if any(str(d).startswith("cuda") for d in wp.get_devices()):
        pytest.skip("this machine has a GPU")
    r = _cli(str(SCENE), "--device", "cuda:0", "--device-backend", backend, "--udp-port", "0", "--out",
             str(tmp_path / "o"), "--duration", "0.2")
    lines = _error_lines(r.stderr)
    assert r.returncode == 2 and len(lines) == 1 and "no Warp device 'cuda:0'" in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_cli_failed_world_with_force_is_a_safety_stop_sim(tmp_path):
    """Issue 15's trigger: `haptic --set pointer.coupling_stiffness=1e7` (refused by `check`; with --force the
    world fails): the force ramps to zero, exit 3, one line, the summary says why, no untextured twin."""
    pytest.importorskip("warp")
    out = tmp_path / "h"
    r = _cli(str(SCENE), "--set", "pointer.coupling_stiffness=1e7", "--force", "--clock", "lockstep",
             "--duration", "1.0", "--out", str(out), "--quiet")
    lines = _error_lines(r.stderr)
    assert r.returncode == 3 and len(lines) == 1, r.stderr
    assert lines[0].startswith("error: safety stop (solver_failed)") and "ramped to zero" in lines[0]
    summary = json.loads((out / "haptic_summary.json").read_text())
    stop = summary["safety_stop"]
    assert stop["reason"] == "solver_failed" and stop["run"] == "textured" and stop["tick"] is not None
    assert list(summary["runs"]) == ["textured"] and not (out / "haptic_trace_untextured.csv").exists()
    rows = np.loadtxt(out / "haptic_trace.csv", delimiter=",", skiprows=1)
    _assert_ramped_to_zero(rows[:, [C("fx"), C("fy"), C("fz")]], rows[:, C("flags")], rows[:, C("tick")],
                           stop["tick"], received_before=0.0)
    assert rows[-1, C("fault")] == FAULT_SOLVER_FAILED


def test_cli_failed_world_with_force_is_a_safety_stop_udp(tmp_path):
    """The same trigger with the warp solver in real time and an external driver on the udp device."""
    pytest.importorskip("warp")
    out = tmp_path / "h"
    proc = subprocess.Popen([sys.executable, "-m", "warp_rheo.haptics.cli", "haptic", str(SCENE), "--set",
                             "pointer.coupling_stiffness=1e7", "--force", "--device-backend", "udp", "--udp-port",
                             "0", "--duration", "4", "--no-rt", "--out", str(out)], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    drv = _Driver(lambda i: (0.0, -0.01 * min(i, 100) / 100, 0.0))
    drv.start()
    try:
        for line in proc.stdout:
            if "udp device listening on 127.0.0.1:" in line:
                drv.on_ready({"device": {"port": int(line.split("127.0.0.1:")[1].split()[0])}})
                break
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
        seq, force, flags = drv.finish()
    lines = _error_lines(stderr)
    assert proc.returncode == 3 and len(lines) == 1 and "safety stop (solver_failed)" in lines[0], stderr
    stop = json.loads((out / "haptic_summary.json").read_text())["safety_stop"]
    _assert_ramped_to_zero(force, flags, seq, stop["tick"], received_before=None)
    assert flags[-1] & FLAG_FAULT and np.all(force[-1] == 0.0)
