"""The stable-step estimate, the refusal of `warp-rheo run`, the watchdog, and the Runge-Kutta integrators."""

import csv
import json
import math

import numpy as np
import pytest

import warp_rheo as wr
from warp_rheo import cli
from warp_rheo.stability import StabilityError, _power_max, check_dt, estimate_dt, mechanical_energy, single_mode_dt


@pytest.fixture(scope="module")
def paper(paper_scene_path):
    return wr.load_scene(paper_scene_path)


@pytest.fixture(scope="module")
def paper_scene_path():
    from conftest import PAPER_SCENE

    return PAPER_SCENE


# ---- the estimate against closed forms ------------------------------------------------------------------------

def test_single_mode_limit_is_the_model_md_floor_value():
    # MODEL.md section 6: the floor on one 0.463 kg point needs dt < 3.42e-3 s
    m = 100.0 / 216
    dt = single_mode_dt(1e5 / m, 1e2 / m)
    assert dt == pytest.approx(3.42e-3, abs=5e-6)
    assert (1e5 / m) * dt**2 + 2 * (1e2 / m) * dt == pytest.approx(4.0)
    assert single_mode_dt(4.0, 0.0) == pytest.approx(1.0)  # undamped: dt < 2 / w
    assert single_mode_dt(0.0, 10.0) == pytest.approx(0.2)  # pure damping: dt < 2 / gamma


def _chain_operator(n, k):
    """Fixed-fixed chain of n masses and n + 1 springs k along x (y, z carry the same chain)."""

    def op(v):
        out = 2.0 * k * v
        out[1:] -= k * v[:-1]
        out[:-1] -= k * v[1:]
        return out

    return op


def _euler_chain_grows(n, k, m, dt, steps=400):
    """Semi-implicit Euler on the chain from a random start: does the amplitude grow?"""
    op = _chain_operator(n, k)
    rng = np.random.default_rng(1)
    x, v = rng.standard_normal((n, 3)), np.zeros((n, 3))
    amp = []
    for _ in range(steps):
        v -= dt * op(x) / m
        x += dt * v
        amp.append(np.abs(x).max())
    return max(amp[-100:]) > 100 * max(amp[:100])


def test_power_iteration_matches_a_spring_mass_chain():
    n, k, m = 12, 1000.0, 0.5
    exact = 4.0 * k / m * math.sin(n * math.pi / (2 * (n + 1))) ** 2
    lam = _power_max(_chain_operator(n, k), n, np.full(n, 1.0 / math.sqrt(m)), iterations=400)
    assert lam == pytest.approx(exact, rel=0.02)
    assert lam <= exact * (1 + 1e-9)  # the Rayleigh quotient approaches from below
    dt = single_mode_dt(exact, 0.0)
    assert not _euler_chain_grows(n, k, m, 0.98 * dt)
    assert _euler_chain_grows(n, k, m, 1.02 * dt)


def test_lattice_eigenvalue_power_iteration_agrees_with_dense(paper):
    modal = estimate_dt(paper, method="modal")
    bound = estimate_dt(paper, method="bound")
    lm = next(t for t in modal.terms if t.key == "lattice")
    lb = next(t for t in bound.terms if t.key == "lattice")
    # bound: power iteration x 1.05; it may only be more conservative, and not by much
    assert lm.dt_max * 0.93 < lb.dt_max <= lm.dt_max * 1.001
    for m, b in zip(modal.terms, bound.terms):
        assert b.dt_max <= m.dt_max * 1.001


def test_gershgorin_bound_is_above_the_eigenvalue(paper):
    from warp_rheo.stability import _gershgorin, _Linearised

    lin = _Linearised(paper)
    ism = 1.0 / np.sqrt(lin.mass)
    fk = lin.floor_diag(paper.floor.stiffness)
    for g, op in ((_gershgorin(lin, lin.k_axial, 0.0, True), lin.stiffness),
                  (_gershgorin(lin, lin.k_axial, 0.0, True, fk), lambda v: lin.stiffness(v) + fk * v),
                  (_gershgorin(lin, lin.c_axial, lin.c_transverse, False), lin.damping)):
        lam = _power_max(op, lin.n, ism, iterations=300)
        assert lam <= g <= 3.0 * lam


def test_rk4_estimate_has_no_edge_state_lag(paper):
    euler, rk4 = estimate_dt(paper), estimate_dt(paper, integrator="rk4")
    assert rk4.limiting.key == "combined" and rk4.dt_max > euler.dt_max
    assert next(t for t in rk4.terms if t.key == "edge_state").dt_max == math.inf
    with pytest.raises(ValueError):
        estimate_dt(paper, integrator="rk2")


def test_edge_state_term_is_the_closed_form_for_axial_damping(paper):
    s = paper.with_overrides({"material.voigt_damping": "axial"})
    est = estimate_dt(s)
    mat = s.material
    rho = mat.cd / (mat.cv + mat.cd)
    a_eff = (mat.a0 - 0.1) / 0.9
    term = next(t for t in est.terms if t.key == "edge_state")
    assert term.dt_max == pytest.approx(mat.cv / ((rho - a_eff) * mat.kv), rel=1e-9)
    relax = next(t for t in est.terms if t.key == "edge_relaxation")
    assert relax.dt_max == pytest.approx(2 * (mat.cv + mat.cd) / mat.kv)


def test_paper_estimate_is_honest_about_model_md(paper):
    # MODEL.md 6: paper damping stable to 2.25e-3 s, axial to 1.5e-3 s, dt = 1e-3 s safe for both
    paper_est = estimate_dt(paper)
    axial_est = estimate_dt(paper.with_overrides({"material.voigt_damping": "axial"}))
    assert 1e-3 < paper_est.dt_max <= 2.25e-3 and paper_est.limiting.key == "edge_state"
    assert 1e-3 < axial_est.dt_max <= 1.5e-3
    assert paper_est.dt_max > 0.5 * 2.25e-3 and axial_est.dt_max > 0.5 * 1.5e-3
    eos = estimate_dt(paper.with_overrides({"simulation.edge_state_update": "end_of_step"}))
    assert eos.limiting.key != "edge_state" and eos.dt_max > paper_est.dt_max
    check_dt(paper)  # the paper scene is accepted


def test_volume_lumped_masses_need_a_smaller_step(paper):
    # MODEL.md 1: corner points get 1/8 of an interior point's mass and need a time step about 8x smaller
    est = estimate_dt(paper.with_overrides({"object.mass_distribution": "volume"}))
    assert est.dt_max < 1e-3 and est.limiting.key in ("floor", "combined")
    with pytest.raises(StabilityError):
        check_dt(paper.with_overrides({"object.mass_distribution": "volume"}))


def _free_lattice(dt, damping="axial"):
    """3x3x3 lattice of edges only, no floor, sphere or gravity: the edge-state term alone limits it."""
    return wr.scene_from_dict({
        "simulation": {"dt": dt, "precision": "float64", "gravity": [0.0, 0.0, 0.0]},
        "object": {"points_per_side": [3, 3, 3], "mass": 5.0},
        "material": {"k_area": 0.0, "k_volume": 0.0, "voigt_damping": damping},
        "floor": {"enabled": False}, "sphere": {"enabled": False}})


def _kinetic_growth(scene, steps):
    from warp_rheo.sim import Simulator

    sim = Simulator(scene, device="cpu")
    rng = np.random.default_rng(3)
    v = rng.standard_normal((1, sim.model.lattice.point_count, 3)) * 0.01
    sim.state.particle_qd.assign(v)
    k0 = mechanical_energy(sim)["kinetic"]
    sim.step(steps)
    return mechanical_energy(sim)["kinetic"] / k0


def test_edge_state_instability_sets_in_where_the_analysis_says():
    mat = _free_lattice(1e-3).material
    limit_at_rest = mat.cv / ((mat.cd / (mat.cv + mat.cd) - mat.a0) * mat.kv)  # 1.6e-3 s
    est = estimate_dt(_free_lattice(1e-3))
    assert est.limiting.key == "edge_state" and est.dt_max < limit_at_rest
    assert _kinetic_growth(_free_lattice(0.85 * limit_at_rest), 2000) < 0.5
    assert _kinetic_growth(_free_lattice(1.2 * limit_at_rest), 2000) > 5.0


# ---- refusal and check (CLI) -----------------------------------------------------------------------------------

def test_run_refuses_a_step_above_the_estimate(paper_scene_path, tmp_path, capsys):
    code = cli.main(["run", str(paper_scene_path), "--dt", "3e-3", "--steps", "5", "--quiet",
                     "--out", str(tmp_path / "refused")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1
    assert "stable estimate" in err and "--dt" in err and "substeps=2" in err and "edge state" in err
    assert not (tmp_path / "refused" / "sphere.csv").exists()
    # the suggested substeps are accepted
    code = cli.main(["run", str(paper_scene_path), "--dt", "3e-3", "--set", "simulation.substeps=2", "--steps", "5",
                     "--quiet", "--out", str(tmp_path / "substeps")])
    assert code == 0


def test_check_prints_the_estimate_and_its_terms(paper_scene_path, capsys):
    assert cli.main(["check", str(paper_scene_path)]) == 0
    out = capsys.readouterr().out
    assert "stable time step estimate" in out
    for name in ("floor penalty", "contact penalty", "lattice stiffness eigenvalue", "edge state", "edge relaxation"):
        assert name in out
    assert cli.main(["check", str(paper_scene_path), "--dt", "5e-3"]) == 2
    assert "exceeds the stable estimate" in capsys.readouterr().err
    assert cli.main(["check", str(paper_scene_path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["stable"] and data["limiting"] == "edge_state" and data["dt_max"] > 1e-3


def test_unstable_at_any_step_without_edge_damping(paper):
    s = paper.with_overrides({"material.cv": 0.0})
    est = estimate_dt(s)
    assert est.dt_max == 0.0
    with pytest.raises(StabilityError, match="end_of_step"):
        check_dt(s)
    check_dt(s.with_overrides({"simulation.edge_state_update": "end_of_step"}))


# ---- watchdog ------------------------------------------------------------------------------------------------

def test_watchdog_stops_at_the_first_bad_step_and_keeps_the_results(paper_scene_path, tmp_path, capsys):
    out = tmp_path / "blowup"
    code = cli.main(["run", str(paper_scene_path), "--dt", "0.05", "--steps", "100", "--force", "--quiet",
                     "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 3
    summary = json.loads((out / "summary.json").read_text())
    fail = summary["failure"]
    assert fail is not None and fail["kind"] in ("mass point", "edge", "tet", "surface triangle", "contact", "sphere")
    assert f"step {fail['step']}" in err and fail["kind"] in err
    with open(out / "sphere.csv") as f:
        rows = list(csv.reader(f))[1:]
    assert len(rows) == fail["step"]  # rows 0 .. step - 1: the state before the failing step, all finite
    assert summary["steps"] == fail["step"] - 1
    assert all(math.isfinite(float(x)) for row in rows for x in row)


def test_watchdog_freezes_only_the_failed_world(paper):
    from warp_rheo.sim import Simulator

    bad = paper.with_overrides({"material.kv": 1e8})  # round-off in the rest lengths explodes within a few steps
    sim = Simulator([paper, bad], device="cpu")
    res = sim.run(400)
    fails = res.failures
    assert [f["world"] for f in fails] == [1] and fails[0]["kind"] == "mass point"
    assert res.steps_done[0] == 400 and res.steps_done[1] == fails[0]["step"] - 1
    assert np.isfinite(res.sphere_q[:, 0]).all()


# ---- Runge-Kutta -------------------------------------------------------------------------------------------------

def _free_start(method, dt, steps):
    from warp_rheo.integrators import RungeKuttaSimulator

    s = _free_lattice(dt, damping="paper").with_overrides({"material.k_area": 100.0, "material.k_volume": 100.0})
    sim = RungeKuttaSimulator(s, device="cpu", method=method)
    rng = np.random.default_rng(0)
    sim.state.particle_qd.assign(rng.standard_normal((1, sim.model.lattice.point_count, 3)) * 0.3)
    sim.step(steps)
    return np.concatenate([sim.points().ravel(), sim.voigt_fraction()])


@pytest.mark.parametrize("method,order", [("rk4", 4), ("rk2", 2)])
def test_runge_kutta_converges_at_its_order(method, order):
    t = 0.02
    ys = [_free_start(method, t / n, n) for n in (40, 80, 160)]
    d1, d2 = np.abs(ys[0] - ys[1]).max(), np.abs(ys[1] - ys[2]).max()
    assert d1 / d2 == pytest.approx(2**order, rel=0.25)


def test_runge_kutta_follows_the_euler_reference_on_the_paper_scene(paper):
    from warp_rheo.integrators import RungeKuttaSimulator
    from warp_rheo.sim import Simulator

    s = paper.with_overrides({"simulation.precision": "float64"})
    q_rk = RungeKuttaSimulator(s.with_overrides({"simulation.dt": 2e-3}), device="cpu").run(500).sphere_q[:, 0, 0]
    q_se = Simulator(s.with_overrides({"simulation.dt": 2.5e-4}), device="cpu").run(4000).sphere_q[::8, 0, 0]
    assert np.abs(q_rk - q_se).max() < 2e-2  # Euler at 2.5e-4 s is itself about 3e-3 m off
