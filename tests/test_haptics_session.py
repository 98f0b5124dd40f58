"""Haptic sessions, scripts, devices and the `warp-rheo haptic` command (deterministic parts only)."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warp_rheo.haptics.bridge import TRACE_COLUMNS, Workspace
from warp_rheo.haptics.devices import ReplayDevice, falcon_available, make_device
from warp_rheo.haptics.mock import MockSolver
from warp_rheo.haptics.scripts import PRESS_DEPTH, SLIDE_LENGTH, ScriptError, builtin_script, load_script
from warp_rheo.haptics.session import (
    device_spec,
    make_workspace,
    run_session,
    surface_gap,
    untextured_twin,
    write_trace_csv,
)
from warp_rheo.scene import load_scene

ROOT = Path(__file__).resolve().parent.parent
SCENE = ROOT / "scenes" / "haptic_poke.toml"
C = TRACE_COLUMNS.index
POSE_COLS = [C(n) for n in ("tick", "dev_x", "dev_y", "dev_z", "dev_qw", "dev_qx", "dev_qy", "dev_qz",
                            "dev_vx", "dev_vy", "dev_vz", "target_x", "target_y", "target_z")]
WALL_COLS = [C("work_us")]  # the only column that measures the host


def _press_slide(scene, scale=2.0, duration=None):
    s = builtin_script("press_slide", approach=surface_gap(scene) / scale)
    return s.stretched(duration) if duration else s


def test_press_slide_presses_5_cm_into_the_face_and_slides_10_cm():
    scene = load_scene(SCENE)
    approach = surface_gap(scene) / 2.0
    s = _press_slide(scene)
    ys = [s.pose(t)[0][1] for t in np.linspace(0, s.duration, 801)]
    xs = [s.pose(t)[0][0] for t in np.linspace(0, s.duration, 801)]
    assert min(ys) == pytest.approx(-(approach + PRESS_DEPTH))
    assert max(xs) - min(xs) == pytest.approx(SLIDE_LENGTH)
    assert s.pose(s.duration)[0][1] == pytest.approx(0.0)  # released
    assert [p[0] for p in s.phases] == ["settle", "press", "hold", "slide", "hold", "release"]
    # the face it presses is the rendered one: 2 cm below the pointer's bottom in haptic_poke.toml
    assert surface_gap(scene) == pytest.approx(0.02, abs=2e-3)
    # velocity is the derivative of the position
    t, h = 2.0, 1e-6
    (p0, _, _), (p1, v, _) = s.pose(t - h), s.pose(t)
    assert np.allclose((np.array(p1) - p0) / h, v, atol=1e-4)
    assert s.stretched(8.0).pose(4.0)[0] == pytest.approx(s.pose(2.0)[0])


def test_script_files_load_and_bad_ones_say_why(tmp_path):
    good = tmp_path / "probe.toml"
    good.write_text('dof = 6\nworkspace_scale = 3.0\n[[keyframe]]\nt = 0.0\nposition = [0, 0, 0]\n'
                    '[[keyframe]]\nt = 1.0\nposition = [0.01, -0.02, 0]\norientation = [0.0, 1.0, 0.0, 0.0]\n')
    s = load_script(good)
    assert s.dof == 6 and s.workspace_scale == 3.0 and s.duration == 1.0
    assert s.pose(1.0)[2] == pytest.approx((0.0, 1.0, 0.0, 0.0))
    bad = tmp_path / "bad.toml"
    bad.write_text("[[keyframe]]\nt = 0.5\nposition = [0, 0, 0]\n")
    with pytest.raises(ScriptError, match="t = 0"):
        load_script(bad)
    with pytest.raises(ScriptError, match="unknown script"):
        builtin_script("no_such_script")


def test_sim_trace_is_deterministic_in_lockstep():
    scene = load_scene(SCENE)
    spec = device_spec("sim", script=_press_slide(scene, duration=1.5))
    runs = [run_session(scene, spec, 1.5, clock="lockstep", make_solver=MockSolver, warmup=False,
                        workspace=make_workspace(scene, 2.0)).trace for _ in range(2)]
    keep = [i for i in range(len(TRACE_COLUMNS)) if i not in WALL_COLS]
    assert runs[0].shape == (1500, len(TRACE_COLUMNS))
    assert np.array_equal(runs[0][:, keep], runs[1][:, keep], equal_nan=True)
    f = np.linalg.norm(runs[0][:, [C("fx"), C("fy"), C("fz")]], axis=1)
    assert f.max() > 1.0, "the scripted press should touch the object"


def test_sim_device_poses_are_deterministic_in_realtime():
    """In realtime the forces depend on timing, but the scripted hand's pose at tick k does not."""
    scene = load_scene(SCENE)
    spec = device_spec("sim", script=_press_slide(scene, duration=0.5))
    traces = [run_session(scene, spec, 0.5, make_solver=MockSolver, rt=False, warmup=False,
                          workspace=make_workspace(scene, 2.0)).trace for _ in range(2)]
    a, b = traces
    common = np.intersect1d(a[:, C("tick")], b[:, C("tick")])
    assert len(common) > 100
    ra = a[np.isin(a[:, C("tick")], common)][:, POSE_COLS]
    rb = b[np.isin(b[:, C("tick")], common)][:, POSE_COLS]
    assert np.array_equal(ra, rb)


def test_lockstep_with_the_warp_solver_is_deterministic_and_touches_the_object():
    pytest.importorskip("warp")
    from warp_rheo.haptics.session import solver_factory

    scene = load_scene(SCENE)
    spec = device_spec("sim", script=_press_slide(scene, duration=1.2))
    runs = [run_session(scene, spec, 1.2, clock="lockstep", make_solver=solver_factory("cpu"), warmup=False,
                        workspace=make_workspace(scene, 2.0)) for _ in range(2)]
    keep = [i for i in range(len(TRACE_COLUMNS)) if i not in WALL_COLS]
    assert np.array_equal(runs[0].trace[:, keep], runs[1].trace[:, keep], equal_nan=True)
    s = runs[0].summary
    assert s["force_max_n"] <= 9.0 + 1e-9 and s["stale_force_violations"] == 0
    raw = np.linalg.norm(runs[0].trace[:, [C("raw_fx"), C("raw_fy"), C("raw_fz")]], axis=1)
    assert raw.max() > 5.0  # pressed into the object


def test_realtime_session_keeps_the_safety_invariants():
    scene = load_scene(SCENE)
    spec = device_spec("sim", script=_press_slide(scene, duration=1.0))
    res = run_session(scene, spec, 1.0, make_solver=MockSolver, rt=False, warmup=False,
                      workspace=make_workspace(scene, 2.0))
    s = res.summary
    assert not s["bridge_dead"]
    assert s["ticks"] > 100 and s["solver_updates"] > 10
    assert s["stale_force_violations"] == 0
    assert s["force_max_n"] <= 9.0 + 1e-9


def test_untextured_twin_starts_at_the_same_gap_above_its_face():
    scene = load_scene(SCENE)
    twin = untextured_twin(scene)
    assert not twin.texture.enabled
    assert surface_gap(twin) == pytest.approx(surface_gap(scene))
    assert twin.pointer.position[0] == scene.pointer.position[0]


def test_replay_device_interpolates_a_recording_and_replays_a_trace(tmp_path):
    rec = tmp_path / "poses.csv"
    rec.write_text("t,x,y,z\n0.0,0,0,0\n0.010,0.01,0,0\n0.020,0.01,-0.01,0\n")
    dev = ReplayDevice(rec, period=1e-3)
    assert dev.read(5, 0.0).position == pytest.approx((0.005, 0.0, 0.0))
    assert dev.read(5, 0.0).velocity == pytest.approx((1.0, 0.0, 0.0))
    assert dev.read(15, 0.0).position == pytest.approx((0.01, -0.005, 0.0))
    assert dev.read(99, 0.0).position == pytest.approx((0.01, -0.01, 0.0))
    # a haptic_trace.csv is itself a replayable recording, orientation included
    scene = load_scene(SCENE)
    s = builtin_script("press_slide_6dof", approach=surface_gap(scene) / 2.0).stretched(0.3)
    res = run_session(scene, device_spec("sim", script=s), 0.3, clock="lockstep", make_solver=MockSolver,
                      warmup=False, workspace=make_workspace(scene, 2.0))
    path = tmp_path / "haptic_trace.csv"
    write_trace_csv(path, res.trace)
    again = make_device({"backend": "replay", "path": str(path)})
    assert again.dof == 6
    k = 200
    assert again.read(k, 0.0).position == pytest.approx(tuple(res.trace[k, [C("dev_x"), C("dev_y"), C("dev_z")]]),
                                                        abs=1e-8)


def test_workspace_maps_device_to_world_and_back():
    ws = Workspace(origin=(-1.6, 0.8, -0.15), scale=2.0, rotation=(0, 0, 1, 0, 1, 0, -1, 0, 0))
    p = (0.01, -0.02, 0.03)
    assert ws.to_device(ws.to_world(p)) == pytest.approx(p)
    assert ws.to_world((0.0, 0.0, 0.0)) == pytest.approx((-1.6, 0.8, -0.15))


def test_falcon_backend_or_a_clear_message():
    ok, msg = falcon_available()
    if ok:
        pytest.skip(f"a Falcon backend is installed ({msg}); this test checks the message when it is not")
    assert "forcedimension-core" in msg and "libnifalcon" in msg


@pytest.mark.skipif(not falcon_available()[0], reason="no Falcon backend (Force Dimension SDK or libnifalcon)")
def test_falcon_opens_when_a_backend_is_installed():
    from warp_rheo.haptics.devices import DeviceUnavailable, FalconDevice

    dev = FalconDevice()
    try:
        dev.open()
    except DeviceUnavailable as e:
        pytest.skip(f"backend installed but no device: {e}")
    try:
        pose = dev.read(0, 0.0)
        assert all(math.isfinite(c) for c in pose.position)
        dev.write((0.0, 0.0, 0.0))
    finally:
        dev.close()


# ---- the command line --------------------------------------------------------------------------------
def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "warp_rheo.haptics.cli", "haptic", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_cli_writes_the_trace_the_plot_and_a_summary(tmp_path):
    out = tmp_path / "h"
    r = _cli(str(SCENE), "--device-backend", "sim", "--script", "press_slide", "--duration", "1.0", "--out",
             str(out), "--clock", "lockstep", "--solver", "mock", "--quiet")
    assert r.returncode == 0, r.stderr
    with open(out / "haptic_trace.csv") as f:
        header = next(csv.reader(f))
    assert tuple(header) == TRACE_COLUMNS
    for name in ("time", "device pose", "proxy position", "force sent", "force age"):
        assert {"time": "t", "device pose": "dev_x", "proxy position": "proxy_x", "force sent": "fx",
                "force age": "force_age_ms"}[name] in header
    assert (out / "haptic_trace_untextured.csv").is_file()
    assert (out / "haptic_force.png").stat().st_size > 10_000
    summary = json.loads((out / "haptic_summary.json").read_text())
    assert set(summary["runs"]) == {"textured", "untextured"}
    assert summary["runs"]["textured"]["ticks"] == 1000


@pytest.mark.parametrize("args, message", [
    (["no_such_scene.toml"], "scene file not found"),
    ([str(ROOT / "scenes" / "paper_sphere_drop.toml")], "no haptic pointer"),
    ([str(SCENE), "--duration", "-1"], "--duration must be a positive number"),
    ([str(SCENE), "--device-backend", "replay"], "needs --replay"),
    ([str(SCENE), "--device-backend", "replay", "--replay", "missing.csv"], "replay file not found"),
    ([str(SCENE), "--script", "no_such_script"], "unknown script"),
    ([str(SCENE), "--set", "pointer.radius=-1"], "pointer.radius"),
    ([str(SCENE), "--udp-port", "70000"], "--udp-port"),
])
def test_cli_bad_input_is_one_line_and_exit_2(args, message, tmp_path):
    r = _cli(*args, "--out", str(tmp_path / "o"), "--solver", "mock")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_cli_falcon_without_a_backend_says_what_to_install(tmp_path):
    if falcon_available()[0]:
        pytest.skip("a Falcon backend is installed")
    r = _cli(str(SCENE), "--device-backend", "falcon", "--out", str(tmp_path / "o"), "--solver", "mock")
    assert r.returncode == 2 and "forcedimension-core" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_press_slide_over_the_dimple_never_drops_or_spikes_with_the_nearest_rule():
    """issue 16: the 0.1 m proxy pressed into the dimple and slid across a crease of the height-mapped surface.
    Under MODEL.md's face-region rule it meets the wedge behind the crease: the raw coupling force drops and spikes
    (tens of N within a 1 ms tick); under textured_contact = "nearest" (haptic_poke's setting) it changes by at most
    a few N a tick. tools/haptic_crease.py draws both (docs/haptic_crease.png)."""
    pytest.importorskip("warp")
    from warp_rheo.haptics.session import solver_factory

    jumps, lows = {}, {}
    for rule in ("face_region", "nearest"):
        scene = load_scene(SCENE, {"contact.textured_contact": rule})
        script = _press_slide(scene)
        res = run_session(scene, device_spec("sim", script=script), script.duration, clock="lockstep",
                          make_solver=solver_factory("cpu"), warmup=False, workspace=make_workspace(scene, 2.0))
        t = res.trace[:, C("t")]
        raw = np.linalg.norm(res.trace[:, [C("raw_fx"), C("raw_fy"), C("raw_fz")]], axis=1)
        phases = {p[0]: p[1] for p in reversed(script.phases)}
        pressed = (t > phases["hold"]) & (t < phases["release"] - 0.2)  # pressed in, holding and sliding
        lows[rule] = raw[pressed].min()
        jumps[rule] = np.abs(np.diff(raw))[pressed[1:]].max()
    assert lows["nearest"] > 10.0 and jumps["nearest"] < 5.0, (lows, jumps)  # no dropout, no spike
    # the test sees the crease the old rule drops: the force falls to about nothing and spikes back
    assert lows["face_region"] < 0.1 * lows["nearest"] and jumps["face_region"] > 4 * jumps["nearest"], (lows, jumps)
