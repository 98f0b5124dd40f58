"""Runs that stop early, share a folder, cannot fit or blow up (issue 15: items 3, 4, 5, 7, 8, 9).

Each test reproduces one case of the issue; the CLI cases run ``python -m warp_rheo`` in a subprocess. A few
CLI cases need the cli.py glue that this branch cannot edit (``paper --force``, errors not prefixed with
``--path auto:``): they are marked xfail until that glue is there, and pass with it.
"""

import csv
import errno
import inspect
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import warp_rheo as wr
from warp_rheo import cli
from warp_rheo.io import OutputError

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenes" / "paper_sphere_drop.toml"

_CMD_RUN = inspect.getsource(cli.cmd_run)
GLUE_ERRORS = 'CliError(f"--path {args.path}: {e}")' not in _CMD_RUN  # cmd_run no longer prefixes every ValueError
GLUE_PAPER_FORCE = "force" in inspect.getsource(cli.cmd_paper)
needs_error_glue = pytest.mark.xfail(not GLUE_ERRORS, strict=True,
                                     reason="needs the cli.py edit of h4's report (cmd_run: no --path prefix)")
needs_paper_glue = pytest.mark.xfail(not GLUE_PAPER_FORCE, strict=True,
                                     reason="needs the cli.py edit of h4's report (paper --force)")


def _env():
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    env.pop("WARP_RHEO_TEST_DEVICES", None)
    return env


def _cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "warp_rheo", *map(str, args)], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=timeout)


def _error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.strip() and "CUDA" not in ln]


def _rows(path: Path) -> list[list[str]]:
    with open(path) as f:
        return list(csv.reader(f))


def _check_complete_csv(path: Path, rows_expected: int):
    rows = _rows(path)
    assert rows[0] == "step,t,x,y,z,vx,vy,vz".split(",")
    body = rows[1:]
    assert len(body) == rows_expected
    assert all(len(r) == 8 for r in body)
    assert [int(r[0]) for r in body] == list(range(rows_expected))
    assert all(math.isfinite(float(x)) for r in body for x in r)
    return body


def _wait_for(pred, timeout=120.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.05)
    return False


# ---- 3: interrupts and truncated files ------------------------------------------------------------------------

@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupt_writes_the_rows_computed_and_an_interrupted_summary(tmp_path, sig):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "warp_rheo", "run", str(PAPER), "--steps", "400000", "--quiet",
                             "--out", str(out)], cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        # rows stream into a hidden partial file; the final name appears only when the run ends
        assert _wait_for(lambda: any(p.stat().st_size > 2000 for p in out.glob(".sphere.*.partial.csv"))
                         if out.is_dir() else False)
        assert not (out / "sphere.csv").exists() and not (out / "summary.json").exists()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    # SIGINT: the CLI's 130; SIGTERM: the process ends terminated by SIGTERM (143 in a shell), as without us
    assert proc.returncode == (130 if sig == signal.SIGINT else -signal.SIGTERM)
    lines = _error_lines(err)
    assert len(lines) == 1 and lines[0].startswith(f"interrupted by {sig.name} at step ")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["interrupt_signal"] == sig.name
    assert summary["complete"] is False and 0 < summary["steps"] < 400000
    assert f"at step {summary['steps']} of 400000" in lines[0]
    body = _check_complete_csv(out / "sphere.csv", summary["steps"] + 1)
    assert float(body[-1][1]) == pytest.approx(summary["steps"] * 1e-3, abs=1e-6)
    assert not list(out.glob(".*partial*"))  # the partial file became sphere.csv
    assert not (out / ".warp_rheo.lock").exists()


def test_a_signal_waits_while_deferred_and_a_second_one_stops_at_once():
    """What keeps an interrupt out of the middle of a write: once deferred, the first signal is only recorded."""
    from warp_rheo.interrupts import Interrupts, RunInterrupted

    before = signal.getsignal(signal.SIGINT)  # Python's default, or SIG_IGN in a shell's background job
    with pytest.raises(RunInterrupted) as e, Interrupts() as irq:
        os.kill(os.getpid(), signal.SIGINT)  # not deferred yet: raises at once
    assert e.value.exit_code == 130 and e.value.signal_name == "SIGINT"
    with Interrupts() as irq:
        irq.defer()
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        assert irq.pending and irq.signum == signal.SIGINT  # recorded, nothing raised
        with pytest.raises(RunInterrupted):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
    assert signal.getsignal(signal.SIGINT) == before  # restored


def test_a_full_disk_is_one_line_and_leaves_no_partial_file(tmp_path, monkeypatch):
    from warp_rheo.runner import run_scene

    real = np.savetxt
    calls = {"n": 0}

    def savetxt(fname, *a, **k):
        calls["n"] += 1
        if calls["n"] > 2:  # a few rows get out, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fname, *a, **k)

    monkeypatch.setattr(np, "savetxt", savetxt)
    scene = wr.load_scene(PAPER, {"simulation.steps": 3000})
    with pytest.raises(OutputError) as e:
        run_scene(scene, tmp_path / "full", device="cpu", notify=None)
    msg = str(e.value)
    assert msg == f"cannot write {tmp_path / 'full' / 'sphere.csv'}: the disk is full"
    assert sorted(p.name for p in (tmp_path / "full").iterdir()) == []  # no CSV, no partial, no lock


def test_json_and_csv_writes_go_through_a_temporary_name(tmp_path, monkeypatch):
    from warp_rheo.io import write_json, write_sphere_csv

    seen = []
    real = os.replace

    def replace(src, dst):
        seen.append((Path(src).name, Path(dst).name, Path(src).parent == Path(dst).parent))
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    write_json(tmp_path / "a.json", {"x": 1})
    write_sphere_csv(tmp_path / "s.csv", np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3)))
    assert [s[1] for s in seen] == ["a.json", "s.csv"] and all(s[2] for s in seen)
    assert all(s[0].startswith(".") and ".partial" in s[0] for s in seen)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "s.csv"]


def test_segmented_run_matches_one_simulator_run(tmp_path):
    """The runner advances in segments (so that it can stop between them): the rows are the same as one run's."""
    from warp_rheo.runner import run_scene
    from warp_rheo.sim import create_simulator

    scene = wr.load_scene(PAPER, {"simulation.steps": 1500})
    out = run_scene(scene, tmp_path, device="cpu", notify=None)
    ref = create_simulator(scene, device="cpu").run(1500)
    assert np.array_equal(out.result.sphere_q, ref.sphere_q)
    body = np.array(_check_complete_csv(tmp_path / "sphere.csv", 1501), dtype=float)
    assert np.allclose(body[:, 2:5], ref.sphere_q[:, 0, 0], rtol=1e-8, atol=1e-8)


# ---- 4: one writer per folder, stale outputs ---------------------------------------------------------------------

def test_two_concurrent_runs_into_one_folder_one_refuses(tmp_path):
    out = tmp_path / "shared"
    first = subprocess.Popen([sys.executable, "-m", "warp_rheo", "run", str(PAPER), "--steps", "100000", "--quiet",
                              "--out", str(out)], cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        assert _wait_for(lambda: any(out.glob(".sphere.*.partial.csv")) if out.is_dir() else False)
        pid = int((out / ".warp_rheo.lock").read_text().split()[0])
        assert pid == first.pid
        second = _cli("run", PAPER, "--steps", "100", "--quiet", "--out", out)
        still_running = first.poll() is None
        first.communicate(timeout=300)
    finally:
        first.kill()
    assert second.returncode == 2
    lines = _error_lines(second.stderr)
    assert len(lines) == 1 and "is in use by another warp-rheo run" in lines[0] and f"PID {first.pid}" in lines[0]
    assert still_running, "the first run ended before the second started: the test proves nothing"
    assert first.returncode == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 100000 and summary["complete"]
    _check_complete_csv(out / "sphere.csv", 100001)
    assert not (out / ".warp_rheo.lock").exists()


def test_a_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    from warp_rheo.runner import run_scene

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "stale"
    out.mkdir()
    (out / ".warp_rheo.lock").write_text(f"{dead.pid} {os.uname().nodename}\n")
    run_scene(wr.load_scene(PAPER, {"simulation.steps": 20}), out, device="cpu", notify=None)
    assert (out / "sphere.csv").exists() and not (out / ".warp_rheo.lock").exists()


def test_a_live_lock_refuses_in_one_line(tmp_path):
    from warp_rheo.outputs import FolderBusyError
    from warp_rheo.runner import run_scene

    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        out = tmp_path / "busy"
        out.mkdir()
        (out / ".warp_rheo.lock").write_text(f"{holder.pid} {os.uname().nodename}\n")
        with pytest.raises(FolderBusyError, match=f"PID {holder.pid}"):
            run_scene(wr.load_scene(PAPER, {"simulation.steps": 20}), out, device="cpu", notify=None)
        assert not (out / "sphere.csv").exists()
    finally:
        holder.kill()
        holder.wait()


def test_an_earlier_runs_results_are_removed_with_one_line(tmp_path):
    from warp_rheo.runner import run_scene

    out = tmp_path / "reused"
    out.mkdir()
    for name in ("sphere.csv", "paper_xy.png", "sphere_texture.csv", "paper_summary.json"):
        (out / name).write_text("old\n")
    (out / "old_stage.usda").write_text("#usda 1.0\n")
    (out / "summary.json").write_text(json.dumps({"outputs": ["old_stage.usda", "sphere.csv", "summary.json"]}))
    (out / "notes.txt").write_text("mine\n")  # not a result file: kept
    scene_copy = out / "scene.toml"
    scene_copy.write_text(PAPER.read_text().replace("../textures/", str(ROOT / "textures") + "/"))
    notes = []
    run_scene(wr.load_scene(scene_copy, {"simulation.steps": 20}), out, device="cpu", notify=notes.append)
    assert len(notes) == 1 and notes[0].startswith("note: removed 6 file(s) of an earlier run from ")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "scene.toml", "sphere.csv", "summary.json"]
    _check_complete_csv(out / "sphere.csv", 21)


# ---- 5: memory -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("lean", [None, True])
@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_memory_estimate_matches_what_a_lattice_allocates(precision, lean):
    import tracemalloc

    from warp_rheo.memory import estimate_bytes, lattice_counts
    from warp_rheo.sim import Simulator

    n = 30
    scene = wr.load_scene(PAPER, {"object.points_per_side": [n, n, n], "texture.enabled": False,
                                  "simulation.precision": precision, "simulation.steps": 10})
    tracemalloc.start()
    # lean=True: the lean box lattice on the lattice path (docs/performance.md, "Memory")
    sim = Simulator(scene, device="cpu", **({} if lean is None else {"path": "lattice", "lean": lean}))
    assert sim.lean == bool(lean)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert lattice_counts([n, n, n]) | sim.model.counts == lattice_counts([n, n, n])  # the closed-form counts
    device = sum(a.capacity for a in sim.device_arrays())
    est = estimate_bytes(scene, device="cpu", **({} if lean is None else {"path": "lattice", "lean": lean}))
    assert est["lean"] == bool(lean)
    # the estimate counts what the arrays hold, plus the build's transients: within 0.9x - 1.5x of the arrays
    assert 0.9 * device <= est["device"] <= 1.5 * device
    assert 0.6 * peak <= est["host"] <= 1.6 * peak  # NumPy's peak during the build (tracemalloc)


def test_a_huge_lattice_is_refused_in_one_line_naming_the_bytes(tmp_path):
    from warp_rheo.memory import MemoryLimitError, check_memory, estimate_bytes
    from warp_rheo.runner import run_scene

    scene = wr.load_scene(PAPER, {"object.points_per_side": [2000, 2000, 2000]})
    est = estimate_bytes(scene)
    assert est["counts"]["points"] == 8_000_000_000 and est["device"] > 5e11  # lean: 112 B a point
    assert est["lean"] and estimate_bytes(scene, lean=False)["device"] > 2e12  # 304 B a point
    with pytest.raises(MemoryLimitError) as e:
        run_scene(scene, tmp_path / "huge", device="cpu", force=True, notify=None)
    msg = str(e.value)
    assert "\n" not in msg and "needs about" in msg and "TB of host memory" in msg and "available" in msg
    assert not (tmp_path / "huge" / "sphere.csv").exists()
    # a lattice that fits a given limit passes, one that does not is refused
    small = wr.load_scene(PAPER)
    check_memory(small, 1, "cpu", available={"host": 10**9, "device": None})
    with pytest.raises(MemoryLimitError, match="more than the 1 MB available"):
        check_memory(small, 1, "cpu", available={"host": 10**6, "device": None})


def test_the_large_lattice_bound_is_the_full_lattices_bound():
    """Above POWER_MAX_POINTS the estimate uses the Gershgorin bound on a representative sub-lattice: the same
    number (to 1e-12) as on the full lattice, for equal and volume-lumped masses and an odd/even mix of sides;
    and that bound lies within [1, 3] x the largest eigenvalue (power iteration on the full lattice)."""
    from warp_rheo.stability import _gershgorin, _Linearised, _power_max, representative_dims

    for dims, dist in (([28, 28, 28], "equal"), ([31, 22, 27], "volume"), ([12, 9, 11], "equal")):
        s = wr.load_scene(PAPER, {"object.points_per_side": dims, "object.mass_distribution": dist})
        full, rep = _Linearised(s), _Linearised(s, representative_dims(dims))
        assert rep.n < 400 and full.mass.min() == pytest.approx(rep.mass.min(), rel=1e-12)
        fk, rk = full.floor_diag(s.floor.stiffness), rep.floor_diag(s.floor.stiffness)
        for args in ((full.k_axial, 0.0, True), (full.c_axial, full.c_transverse, False)):
            assert _gershgorin(rep, *args) == pytest.approx(_gershgorin(full, *args), rel=1e-12)
            assert _gershgorin(rep, *args, rk) == pytest.approx(_gershgorin(full, *args, fk), rel=1e-12)
        if dims == [12, 9, 11]:
            lam = _power_max(full.stiffness, full.n, 1.0 / np.sqrt(full.mass), iterations=300)
            assert lam <= _gershgorin(rep, full.k_axial, 0.0, True) <= 3.0 * lam


def test_a_150_cubed_estimate_builds_no_full_lattice(monkeypatch):
    from warp_rheo import builder, stability

    built = []
    real = builder.build_lattice

    def spy(dims, *a, **k):
        built.append(tuple(dims))
        return real(dims, *a, **k)

    monkeypatch.setattr(builder, "build_lattice", spy)
    est = stability.estimate_dt(wr.load_scene(PAPER, {"object.points_per_side": [150, 150, 150]}))
    assert built == [(6, 6, 6)] and est.dt_max > 0
    with pytest.raises(stability.StabilityError, match="dense eigen-solve"):
        stability.estimate_dt(wr.load_scene(PAPER, {"object.points_per_side": [40, 40, 40]}), method="modal")


# ---- 7: energy watchdog ------------------------------------------------------------------------------------------

def test_a_bounded_explosion_is_stopped_by_the_energy_check(tmp_path):
    from warp_rheo.runner import failure_line, run_exit_code, run_scene

    scene = wr.load_scene(PAPER, {"floor.stiffness": 1e9})
    out = run_scene(scene, tmp_path / "stiff", device="cpu", force=True, notify=None)
    s = out.summary
    assert s["finite"]  # the kernels' watchdog does not see it: everything stays finite
    f = s["failure"]
    assert f["kind"] == "energy" and 0 < f["step"] < 1000 and f["step"] == s["steps"]
    assert "energy grew from 2004 J to" in f["message"]
    assert s["energy"]["peak_J"] > 1.5 * s["energy"]["initial_J"]
    assert s["forced"] is True and s["stability_estimate"]["dt_max"] < scene.dt  # what --force overrode
    assert run_exit_code(s) == 3 and failure_line(s).startswith("the mechanical energy grew from")
    _check_complete_csv(tmp_path / "stiff" / "sphere.csv", f["step"] + 1)
    saved = json.loads((tmp_path / "stiff" / "summary.json").read_text())
    assert saved["forced"] is True and saved["failure"]["kind"] == "energy"


def test_the_cli_exits_3_on_the_stiff_floor(tmp_path):
    r = _cli("run", PAPER, "--force", "--set", "floor.stiffness=1e9", "--quiet", "--out", tmp_path)
    assert r.returncode == 3
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["failure"]["kind"] == "energy"


def _slide(speed, steps):
    # the sphere sliding on the frictionless floor, away from the object
    return wr.load_scene(PAPER, {"sphere.position": [2.0, -1.5, 0.0], "sphere.velocity": [speed, 0.0, 0.0],
                                 "simulation.steps": steps})


def test_steady_motion_far_away_is_not_an_energy_failure(tmp_path):
    from warp_rheo.runner import run_scene

    out = run_scene(_slide(20.0, 20000), tmp_path, device="cpu", notify=None)
    s = out.summary
    assert s["failure"] is None and s["complete"] and s["energy"]["checks"] >= 2
    assert s["final"]["sphere"]["position"][0] > 350.0  # 400 m away, same energy


def test_a_sphere_sliding_past_ten_km_is_not_unstable(tmp_path):
    from warp_rheo.runner import run_scene

    out = run_scene(_slide(700.0, 16000), tmp_path, device="cpu", notify=None)
    assert out.summary["failure"] is None and out.summary["final"]["sphere"]["position"][0] > 1.0e4


def test_energy_monitor_counts_what_mechanical_energy_counts():
    from warp_rheo.energy import EnergyMonitor
    from warp_rheo.sim import create_simulator
    from warp_rheo.stability import mechanical_energy

    scene = wr.load_scene(PAPER, {"simulation.precision": "float64", "material.shape_forces": "gradient"})
    sim = create_simulator(scene, device="cpu")
    mon = EnergyMonitor(sim)
    offset = mechanical_energy(sim)["total"] - mon.initial["total"]  # only the gravity reference differs
    assert mon.initial["gravity"] == pytest.approx(100 * 9.8 * 2.0 + 9.8 * 4.5, rel=1e-9)  # above the floor
    sim.run(600)
    now, ref = mon.parts(), mechanical_energy(sim)
    for key in ("kinetic", "edges", "floor", "area", "volume"):
        assert now[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-9)
    assert now["total"] + offset == pytest.approx(ref["total"], rel=1e-9)
    assert now["total"] < mon.initial["total"]  # damped: the energy went down


# ---- 8: paper validates like run ---------------------------------------------------------------------------------

def test_paper_refuses_an_unstable_dt_in_one_line(tmp_path):
    r = _cli("paper", "--set", "simulation.dt=0.01", "--quiet", "--out", tmp_path / "p")
    assert r.returncode == 2
    lines = _error_lines(r.stderr)
    assert len(lines) == 1 and "exceeds the stable estimate" in lines[0] and "--force" in lines[0]
    assert not (tmp_path / "p" / "paper_xy.png").exists()


def test_a_forced_paper_run_that_fails_draws_no_figure(tmp_path):
    from warp_rheo.paper import failure_line, run_paper

    scene = wr.load_scene(PAPER, {"simulation.dt": 0.01})
    rep = run_paper(tmp_path, device="cpu", scene=scene, progress=False, force=True, notify=lambda line: None)
    assert rep["failure"]["run"] == "texture" and rep["figure"] is None and not rep["finite"]
    assert not (tmp_path / "paper_xy.png").exists()
    assert rep["forced"] is True
    saved = json.loads((tmp_path / "paper_summary.json").read_text())
    assert saved["failure"]["run"] == "texture" and saved["figure"] is None
    run = json.loads((tmp_path / "summary_texture.json").read_text())
    assert run["forced"] is True and run["stability_estimate"]["dt_max"] < 0.01
    assert "no figure was drawn" in failure_line(rep, tmp_path)


@needs_paper_glue
def test_paper_force_from_the_cli(tmp_path):
    r = _cli("paper", "--set", "simulation.dt=0.01", "--force", "--quiet", "--out", tmp_path / "p")
    assert r.returncode == 3
    lines = _error_lines(r.stderr)
    assert len(lines) == 1 and "no figure was drawn" in lines[0]
    assert not (tmp_path / "p" / "paper_xy.png").exists()


# ---- 9: one line, not a traceback or a wrong prefix ------------------------------------------------------------------

def test_paper_without_the_sphere_is_one_line(tmp_path):
    r = _cli("paper", "--set", "sphere.enabled=false", "--quiet", "--out", tmp_path / "p")
    assert r.returncode == 2
    lines = _error_lines(r.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: sphere.enabled = false")


def test_runner_errors_name_their_own_option(tmp_path):
    from warp_rheo.runner import StepPathError, run_scene

    bad_image = tmp_path / "bad.png"
    bad_image.write_text("not a png")
    scene = wr.load_scene(PAPER, {"texture.height_map": str(bad_image), "simulation.steps": 5})
    with pytest.raises(ValueError) as e:
        run_scene(scene, tmp_path / "o", device="cpu", notify=None)
    assert not str(e.value).startswith("--path") and "height map" in str(e.value)
    with pytest.raises(OutputError) as e:
        run_scene(wr.load_scene(PAPER), "/dev/null/x", device="cpu", notify=None)
    assert str(e.value).startswith("cannot create output folder /dev/null/x")
    flat = wr.load_scene(PAPER, {"simulation.edge_state_update": "end_of_step", "simulation.steps": 5})
    with pytest.raises(StepPathError, match="^--path lattice: "):
        run_scene(flat, tmp_path / "p", device="cpu", path="lattice", notify=None)


@needs_error_glue
@pytest.mark.parametrize("args,start", [
    (["--out", "/dev/null/x"], "error: cannot create output folder /dev/null/x"),
    (["--usd", "/nonexistent_folder/x.usda"], "error: --usd /nonexistent_folder/x.usda: folder"),
])
def test_cli_run_errors_do_not_start_with_path_auto(tmp_path, args, start):
    r = _cli("run", PAPER, "--steps", "5", "--quiet", *([] if "--out" in args else ["--out", tmp_path]), *args)
    assert r.returncode == 2
    lines = _error_lines(r.stderr)
    assert len(lines) == 1 and lines[0].startswith(start)
