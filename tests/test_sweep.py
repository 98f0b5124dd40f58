"""Sweeps: batched worlds equal single runs, the grid syntax, failures, shards and Dask (CPU), shard lifetimes.

Tolerance: on CPU a world of a batch follows the same scene run alone **bitwise** (the kernels are the same and
each world's sums run in the same order); the tests allow 1e-6 m, the float32 size of a few round-offs on the
paper scene's metres, so they also hold where atomics reorder sums (CUDA).
"""

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from warp_rheo import load_scene
from warp_rheo.analysis import plastic_deformation
from warp_rheo.cli import main
from warp_rheo.errors import UserError
from warp_rheo.scene import SceneError
from warp_rheo.sim import Simulator
from warp_rheo.sweeps import (
    OUTCOME_DOCS,
    BatchRunner,
    ShardError,
    SweepError,
    make_grid,
    parse_param,
    read_sweep_csv,
    resolve_key,
    run_sweep,
)
from warp_rheo.sweeps.shard import _pack_exception, _unpack_exception

SCENE = Path(__file__).resolve().parent.parent / "scenes" / "paper_sphere_drop.toml"
STEPS = 700  # the sphere touches the object at about step 500 and has rebounded by 700
TOL = 1e-6  # [m]
# kv = 1e9 is far beyond the explicit step's stability limit: those worlds blow up when the object lands
PARAMS = ["kv=600,1400,1e9", "texture=on,off"]


@pytest.fixture(scope="module")
def base():
    return load_scene(SCENE, {"simulation.steps": STEPS})


@pytest.fixture(scope="module")
def swept(base):
    return run_sweep(base, PARAMS, device="cpu", force=True)  # kv = 1e9 is over the stable step on purpose


def reference_outcomes(scene, steps):
    """One world alone, stepped one step at a time, outcomes by their definitions (OUTCOME_DOCS) on the host."""
    sim = Simulator(scene, device="cpu")
    x0 = np.array(scene.sphere.position)
    side, contact, rebound, apex = 0.0, -1, -1, math.nan
    for k in range(1, steps + 1):
        sim.step(1)
        if sim.failures():
            return {"finite": False, "fail_step": sim.failures()[0]["step"]}
        q, v = sim.sphere_state()
        side = max(side, math.hypot(q[0] - x0[0], q[2] - x0[2]))
        if contact < 0 and sim.state.sphere_depth_max.numpy()[0, 0] > 0:
            contact = k
        if contact >= 0:
            if rebound < 0 and v[1] > 0:
                rebound, apex = k, q[1]
            elif rebound >= 0:
                apex = max(apex, q[1])
    q, _ = sim.sphere_state()
    return {"finite": True, "sideways_max_m": side, "contact_step": contact, "rebound_step": rebound,
            "rebound_apex_y_m": apex, "penetration_max_m": float(sim.state.sphere_depth_max.numpy()[0, 0]),
            "residual_deformation_m": plastic_deformation(sim, 0)["max"], "final": q}


# ---- batched worlds ----------------------------------------------------------------------------------


def test_batched_trajectories_equal_single_runs(base):
    scenes = [base.with_overrides({"material.kv": 700.0, "material.cd": 3e4}),
              base.with_overrides({"material.kv": 1300.0, "contact.stiffness": 2e4, "contact.damping": 5.0}),
              base.with_overrides({"material.cv": 2.0, "sphere.position": [-1.5, 2.4, 0.1], "texture.height_scale": 0.2,
                                   "object.mass": 80.0, "material.a0": 0.4})]
    batch = Simulator(scenes, device="cpu").run(STEPS)
    assert not batch.failures
    for w, s in enumerate(scenes):
        alone = Simulator(s, device="cpu").run(STEPS)
        assert np.abs(batch.sphere_q[:, w] - alone.sphere_q[:, 0]).max() <= TOL
        assert np.abs(batch.sphere_qd[:, w] - alone.sphere_qd[:, 0]).max() <= 10 * TOL  # [m/s]


def test_sweep_rows_equal_single_runs(base, swept):
    t = swept.table
    assert t.shape == (6,)
    assert list(t["material.kv"]) == [600.0, 600.0, 1400.0, 1400.0, 1e9, 1e9]
    assert list(t["texture.enabled"]) == [True, False] * 3
    assert len(swept.info["batches"]) == 2  # texture on and off use different kernels
    for row in t[t["finite"]]:
        ref = reference_outcomes(base.with_overrides({"material.kv": float(row["material.kv"]),
                                                      "texture.enabled": bool(row["texture.enabled"])}), STEPS)
        assert ref["finite"]
        for name in ("sideways_max_m", "rebound_apex_y_m", "penetration_max_m"):
            assert abs(row[name] - ref[name]) <= TOL, name
        assert row["contact_step"] == ref["contact_step"] > 0
        assert row["rebound_step"] == ref["rebound_step"] > ref["contact_step"]
        assert abs(row["residual_deformation_m"] - ref["residual_deformation_m"]) <= 1e-9
        assert np.abs(np.array([row["final_x_m"], row["final_y_m"], row["final_z_m"]]) - ref["final"]).max() <= TOL
        assert row["steps"] == STEPS and row["fail_step"] == -1 and row["fail_kind"] == ""
    # the paper's result, in the table: the texture pushes the sphere sideways
    assert (t["sideways_max_m"][0::2][:2] > 10 * t["sideways_max_m"][1::2][:2]).all()


def test_blown_up_worlds_are_reported_and_the_others_go_on(base, swept):
    t = swept.table
    bad = t[t["material.kv"] == 1e9]
    assert not bad["finite"].any()
    assert (bad["fail_step"] > 0).all() and (bad["steps"] < STEPS).all() and all(bad["fail_kind"])
    assert np.isnan(bad["sideways_max_m"]).all() and np.isnan(bad["residual_deformation_m"]).all()
    alone = reference_outcomes(base.with_overrides({"material.kv": 1e9}), STEPS)
    assert not alone["finite"] and alone["fail_step"] == bad["fail_step"][0]
    assert t["finite"][:4].all()  # and test_sweep_rows_equal_single_runs checks them against single runs
    assert [f["world"] for f in swept.info["failures"]] == [4, 5]


def test_residual_deformation_matches_analysis(base):
    scenes = [base.with_overrides({"material.cd": cd, "object.spacing": h, "material.a0": a0})
              for cd, h, a0 in ((1e4, 0.6, 0.5), (1e5, 0.5, 0.3))]
    runner = BatchRunner(scenes, device="cpu")
    runner.advance(400)
    got = runner.residual_deformation()
    want = [plastic_deformation(runner.sim, w)["max"] for w in range(2)]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    assert got[0] > 0


def test_row_does_not_depend_on_its_launch(base, swept):
    small = run_sweep(base, PARAMS, device="cpu", max_batch=2, force=True)
    assert len(small.info["run"]["launch_sets"]) == 4  # 2 batches of 3 worlds, 2 + 1 each
    assert_same_table(small.table, swept.table)


# ---- grid syntax -------------------------------------------------------------------------------------


def test_param_ranges_lists_and_aliases():
    assert parse_param("kv=500:2000:4") == ("material.kv", [500.0, 1000.0, 1500.0, 2000.0])
    assert parse_param("cd=1e4,1e5,1e6") == ("material.cd", [1e4, 1e5, 1e6])
    key, vals = parse_param("cd=1e4:1e6:3:log")
    assert key == "material.cd" and np.allclose(vals, [1e4, 1e5, 1e6])
    assert parse_param("texture=on,off") == ("texture.enabled", [True, False])
    assert parse_param("floor=true,false")[0] == "floor.enabled"
    assert parse_param("k_contact=1e4")[0] == "contact.stiffness"
    assert parse_param("material.voigt_damping=paper,axial") == ("material.voigt_damping", ["paper", "axial"])
    assert parse_param("substeps=1:3:3") == ("simulation.substeps", [1, 2, 3])
    assert parse_param("sphere.position=[-1.7,2.5,0],[-1.5, 2.5, 0.2]")[1] == [[-1.7, 2.5, 0], [-1.5, 2.5, 0.2]]
    assert resolve_key("dt") == "simulation.dt" and resolve_key("h_max") == "texture.height_scale"
    g = make_grid(["kv=1,2", "cd=3,4,5"])
    assert g.worlds == 6 and g.shape() == (2, 3)
    assert g.overrides[:4] == [{"material.kv": 1.0, "material.cd": 3.0}, {"material.kv": 1.0, "material.cd": 4.0},
                               {"material.kv": 1.0, "material.cd": 5.0}, {"material.kv": 2.0, "material.cd": 3.0}]
    assert make_grid({"kv": np.array([1.0, 2.0]), "texture": "on,off"}).worlds == 4


@pytest.mark.parametrize("text,message", [
    ("kv=500:2000", "start:stop:count"),
    ("kv=500:2000:2.5", "whole number"),
    ("kv=500:2000:0", "whole number"),
    ("kv=a:b:3", "numbers"),
    ("kv=", "KEY="),
    ("kv=1,,2", "empty value"),
    ("kv=1,1", "twice"),
    ("texture=maybe", "on/off"),
    ("kv=soft", "expects a number"),
    ("stiffness=1,2", "ambiguous"),
    ("bogus=1,2", "unknown parameter"),
    ("material.bogus=1", "unknown scene key"),
    ("substeps=1:2:3", "integer"),
])
def test_bad_params_are_one_line_user_errors(text, message):
    with pytest.raises(SweepError, match=message) as e:
        make_grid([text])
    assert isinstance(e.value, UserError) and "\n" not in str(e.value)


def test_bad_grid_point_and_cli_errors(base, capsys, tmp_path):
    with pytest.raises(SweepError, match=r"world 0 \(material.kv=0.0\): material.kv, material.cv"):
        run_sweep(base.with_overrides({"material.cv": 0.0}), ["kv=0,1"], device="cpu")
    with pytest.raises(SweepError, match="more than once"):
        make_grid(["kv=1,2", "material.kv=3"])
    assert main(["sweep", str(SCENE), "--param", "kv=1:2", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --param kv=1:2")
    assert main(["sweep", str(SCENE), "--param", "kv=1,2", "--shards", "0", "--device", "cpu",
                 "--out", str(tmp_path)]) == 2
    assert "--shards" in capsys.readouterr().err
    assert main(["sweep", str(SCENE), "--param", "kv=1,2", "--devices", "cpu,tpu:0", "--out", str(tmp_path)]) == 2
    assert "expected cpu or cuda:N" in capsys.readouterr().err


def test_cli_writes_table_json_and_plot(tmp_path, capsys):
    out = tmp_path / "sw"
    rc = main(["sweep", str(SCENE), "--param", "kv=800,1600", "--steps", "250", "--device", "cpu", "--quiet",
               "--out", str(out)])
    assert rc == 0
    import json

    info = json.loads((out / "sweep.json").read_text())
    assert info["worlds"] == 2 and info["grid"][0]["key"] == "material.kv"
    assert info["scene"]["values"]["simulation"]["steps"] == 250
    assert set(OUTCOME_DOCS) <= set(info["outcomes"]) and info["run"]["world_steps"] == 500
    assert info["plot"] == "sweep.png" and (out / "sweep.png").stat().st_size > 1000
    text = (out / "sweep.csv").read_text()
    assert not text.startswith("#") and text.splitlines()[0].split(",")[:2] == ["world", "batch"]
    assert "rebound_apex_y_m" in info["table_columns"]["columns"]  # the definitions live in sweep.json
    plain = np.genfromtxt(out / "sweep.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert len(plain) == 2 and list(plain["materialkv"]) == [800.0, 1600.0]  # a plain CSV for any reader
    pd = pytest.importorskip("pandas")
    frame = pd.read_csv(out / "sweep.csv")
    assert list(frame["material.kv"]) == [800.0, 1600.0] and frame["finite"].all()
    table = read_sweep_csv(out / "sweep.csv")
    assert list(table["material.kv"]) == [800.0, 1600.0] and table["finite"].all()
    assert (table["steps"] == 250).all() and (table["contact_step"] == -1).all()  # not yet landed
    assert "world-steps/s" in capsys.readouterr().out


# ---- beyond one process --------------------------------------------------------------------------------


def assert_same_table(a, b):
    assert a.dtype.names == b.dtype.names
    for name in a.dtype.names:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)  # nan == nan here


def test_two_shard_processes_give_the_single_run_table(base, swept):
    res = run_sweep(base, PARAMS, device="cpu", shards=2, force=True)
    assert res.info["run"]["mode"] == "processes"
    shards = res.info["run"]["shards"]
    assert len(shards) == 2 and len({s["pid"] for s in shards}) == 2 and sum(s["worlds"] for s in shards) == 6
    assert_same_table(res.table, swept.table)


def test_dask_local_cluster_gives_the_single_run_table(base, swept):
    pytest.importorskip("distributed")
    res = run_sweep(base, PARAMS, device="cpu", dask="local:2", force=True)
    assert res.info["run"]["mode"] == "dask" and len(res.info["run"]["shards"]) == 2
    assert_same_table(res.table, swept.table)


def test_old_module_names_still_import():
    import warp_rheo.sweep as old

    assert old.run_sweep is run_sweep and old.BatchRunner is BatchRunner and set(old.__all__) >= {"sweep", "register"}


# ---- errors across processes ---------------------------------------------------------------------------


def test_a_shard_error_is_raised_as_itself(base):
    # shard 1 runs on a device that does not exist: the ValueError Warp raises there, not a string about it
    with pytest.raises(ValueError) as alone:
        BatchRunner([base], device="nonesuch")
    with pytest.raises(ValueError) as e:
        run_sweep(base.with_overrides({"simulation.steps": 5}), ["kv=800,1600"], devices="cpu,nonesuch")
    assert type(e.value) is type(alone.value) and str(e.value) == str(alone.value)
    notes = "\n".join(getattr(e.value, "__notes__", []))
    assert "sweep shard 1" in notes and "Traceback" in notes


class _HoldsALock(Exception):
    def __init__(self, message):
        super().__init__(message)
        self.lock = threading.Lock()  # no pickling this, with or without tblib's exception pickling


def test_exceptions_cross_as_their_type_or_a_named_shard_error():
    err = SceneError("texture.height_map: file not found: /x.png")
    back = _unpack_exception(3, _pack_exception(err), "SceneError", str(err), "tb")
    assert type(back) is SceneError and str(back) == str(err) and isinstance(back, UserError)
    assert any("sweep shard 3" in n for n in back.__notes__)
    odd = _HoldsALock("held")
    assert _pack_exception(odd) is None
    back = _unpack_exception(0, None, "_HoldsALock", str(odd), "tb")
    assert type(back) is ShardError and "sweep shard 0 failed: _HoldsALock: held" in str(back)
    back = _unpack_exception(1, b"not a pickle", "Gone", "its class is not importable here", "tb")
    assert type(back) is ShardError and "Gone: its class" in str(back)


# ---- shard processes die with the sweep ----------------------------------------------------------------


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rpartition(")")[2].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def _cmdline(pid: int) -> str:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    """Running (a zombie nobody has reaped yet counts as gone)."""
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rpartition(")")[2].split()[0]
    except OSError:
        return False
    return state != "Z"


def _threads(pid: int) -> int:
    try:
        return len(list((Path("/proc") / str(pid) / "task").iterdir()))
    except OSError:
        return 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_killed_sweep_takes_its_shard_processes_along(tmp_path, sig):
    # issue 15 item 6: both shard processes used to run on under init, and a reader of the sweep's output hung
    cmd = [sys.executable, "-m", "warp_rheo", "sweep", str(SCENE), "--param", "kv=800,1600", "--steps", "100000000",
           "--shards", "2", "--device", "cpu", "--quiet", "--no-plot", "--out", str(tmp_path / "sw")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    workers: list[int] = []
    others: list[int] = []
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            workers = [c for c in _children(proc.pid) if "spawn_main" in _cmdline(c)]
            # a second thread in a worker: it has started its parent watch (and the run)
            if len(workers) == 2 and all(_threads(w) >= 2 for w in workers):
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[1].decode()[-2000:]
        assert len(workers) == 2, f"shard processes not found under {proc.pid}"
        others = [c for c in _children(proc.pid) if c not in workers]  # multiprocessing's resource tracker
        time.sleep(1.0)
        os.kill(proc.pid, sig)
        try:  # returns once no process holds the pipes: the workers are gone too
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            pytest.fail("the sweep's output pipes stayed open 30 s after it was killed (its shards hold them)")
        assert proc.returncode == (128 + sig if sig == signal.SIGTERM else -sig), err.decode()[-2000:]
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(p) for p in workers + others):
            time.sleep(0.1)
        left = [(p, _cmdline(p)) for p in workers + others if _alive(p)]
        assert not left, f"still running after the sweep was killed: {left}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in workers + others:  # only if the test failed: leave no process of ours behind
            if _alive(p) and "multiprocessing" in _cmdline(p):  # still ours, not a reused pid
                os.kill(p, signal.SIGKILL)


def test_sweep_refuses_worlds_over_their_stable_step_unless_forced(tmp_path):
    """issue 15 item 8: the dt refusal applies to sweeps too; --force runs them and sweep.json says so."""
    from warp_rheo.cli import main

    args = ["sweep", str(SCENE), "--param", "dt=0.001,0.01", "--steps", "30", "--device", "cpu", "--quiet",
            "--no-plot", "--out", str(tmp_path / "a")]
    assert main(args) == 2 and not (tmp_path / "a" / "sweep.csv").exists()
    assert main([*args[:-1], str(tmp_path / "b"), "--force"]) == 0
    import json

    checks = json.loads((tmp_path / "b" / "sweep.json").read_text())["checks"]
    assert checks["forced"] and checks["over_stable_estimate"] == [1]


def test_sweep_into_a_folder_of_an_earlier_sweep_replaces_its_files(tmp_path):
    from warp_rheo.cli import main

    out = tmp_path / "sw"
    out.mkdir()
    (out / "sweep.png").write_bytes(b"old")
    assert main(["sweep", str(SCENE), "--param", "kv=800,1600", "--steps", "20", "--device", "cpu", "--quiet",
                 "--no-plot", "--out", str(out)]) == 0
    assert not (out / "sweep.png").exists() and (out / "sweep.csv").exists()
