"""Work-precision of the integrators on the paper experiment: run time against error.

    python tools/work_precision.py reference        # float64 reference runs (long: about an hour on 2 CPU cores)
    python tools/work_precision.py bench            # every configuration against the reference -> JSON
    python tools/work_precision.py plot             # JSON -> tools/results/work_precision.png
    python tools/work_precision.py all              # the three in turn

Reference: the paper scene (``scenes/paper_sphere_drop.toml``, 1 s) in float64 with semi-implicit Euler (MODEL.md
section 6) at ``dt = 1e-3 / 2**14`` and at half that step (``dt_ref = 3.05e-8 s``), in parallel; the finer one is
the reference, and the largest sphere-position difference between the two (which must be under 1e-6 m) is its
error bound. The
sphere is recorded every ``1e-3 / 64`` s and the object's points at the end; the runs are cached under
``out/work_precision/`` (too large for the repository).

Configurations, float32 and float64 each, every step a multiple of ``1e-3 / 64`` s: semi-implicit Euler over
``dt`` (1.6e-5 .. 2e-3 s); semi-implicit Euler at ``dt = 1e-3``
with 2..64 substeps; semi-implicit Euler with ``edge_state_update = "end_of_step"`` (a named option that removes
the edge-state lag); explicit RK4 and Heun's RK2 (``warp_rheo.integrators``). Errors: the largest sphere-position
error over the run (at every recorded step) and, at the end, the largest point-position error and the shape
error (points relative to their centroid). Run time: the simulation alone (compile and capture excluded), the
smallest of ``--repeats`` runs (wall time; the process CPU time is recorded too).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SCENE = ROOT / "scenes" / "paper_sphere_drop.toml"
CACHE = ROOT / "out" / "work_precision"
RESULTS = ROOT / "tools" / "results"
T_END = 1.0  # [s] the paper experiment: 1000 steps of 1e-3 s
RECORD_DT = 1e-3 / 64  # [s] the reference's sphere record interval; every benchmarked dt is a multiple
REF_LEVEL = 14  # the reference is dt = 1e-3 / 2**(REF_LEVEL + 1), checked against 1e-3 / 2**REF_LEVEL
ERROR_LEVELS = (1e-1, 3e-2, 1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5)


def _scene(overrides=None):
    from warp_rheo.scene import load_scene

    return load_scene(SCENE, overrides or {})


# ---- reference ---------------------------------------------------------------------------------------------

def reference_run(level: int) -> Path:
    """Semi-implicit Euler, float64, dt = 1e-3 / 2**level over T_END; sphere every RECORD_DT; cached .npz."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from warp_rheo.sim import Simulator

    dt = 1e-3 / 2**level
    path = CACHE / f"reference_L{level}.npz"
    scene = _scene({"simulation.precision": "float64", "simulation.dt": dt})
    sim = Simulator(scene, device="cpu")
    per_record = int(round(RECORD_DT / dt))
    rows = int(round(T_END / RECORD_DT))
    q = np.empty((rows + 1, 3))
    q[0] = sim.sphere_state()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(rows):
        sim.step(per_record)
        q[k + 1] = sim.sphere_state()[0]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    CACHE.mkdir(parents=True, exist_ok=True)
    np.savez(path, dt=dt, t=np.arange(rows + 1) * RECORD_DT, sphere_q=q, points=sim.points(),
             failures=json.dumps(sim.failures()), wall=wall, cpu=cpu, steps=rows * per_record)
    print(f"reference L{level}: dt {dt:.4g} s, {rows * per_record} steps, wall {wall:.0f} s -> {path}", flush=True)
    return path


def load_reference() -> dict:
    fine, coarse = (CACHE / f"reference_L{REF_LEVEL + 1}.npz"), (CACHE / f"reference_L{REF_LEVEL}.npz")
    for p in (fine, coarse):
        if not p.is_file():
            raise SystemExit(f"missing {p}: run `python tools/work_precision.py reference` first")
    f, c = np.load(fine), np.load(coarse)
    halving = float(np.linalg.norm(f["sphere_q"] - c["sphere_q"], axis=1).max())
    return {"dt": float(f["dt"]), "t": f["t"], "sphere_q": f["sphere_q"], "points": f["points"],
            "halving_sphere_diff_m": halving,
            "halving_points_diff_m": float(np.linalg.norm(f["points"] - c["points"], axis=1).max()),
            "steps": int(f["steps"]), "wall_seconds": float(f["wall"]), "coarse_dt": float(c["dt"]),
            "failures": json.loads(str(f["failures"]))}


def cmd_reference(args) -> None:
    levels = [REF_LEVEL, REF_LEVEL + 1]
    todo = [lv for lv in levels if args.force or not (CACHE / f"reference_L{lv}.npz").is_file()]
    if todo:
        with mp.get_context("spawn").Pool(min(len(todo), args.jobs)) as pool:
            pool.map(reference_run, todo)
    ref = load_reference()
    print(f"reference dt {ref['dt']:.4g} s: halving changes the sphere trajectory by "
          f"{ref['halving_sphere_diff_m']:.3g} m (must be < 1e-6), the final points by "
          f"{ref['halving_points_diff_m']:.3g} m")


# ---- configurations ---------------------------------------------------------------------------------------

# every step is k * RECORD_DT with k dividing 64000, so that the reference is sampled at exactly the run's steps
STEP_MULTIPLES = (1, 2, 4, 5, 8, 10, 16, 20, 25, 32, 40, 50, 64, 80, 100, 125, 128)  # 1.5625e-5 .. 2e-3 s
RK_MULTIPLES = (4, 5, 8, 10, 16, 20, 25, 32, 40, 50, 64, 80, 100, 125, 128, 160, 200, 250, 256)  # .. 4e-3 s


def configurations(quick: bool = False) -> list[dict]:
    """Every benchmarked configuration: integrator, precision, dt, substeps."""
    out = []
    euler = [k * RECORD_DT for k in STEP_MULTIPLES]
    rk4 = [k * RECORD_DT for k in RK_MULTIPLES]
    rk2 = [k * RECORD_DT for k in RK_MULTIPLES if k <= 128]
    eos = [k * RECORD_DT for k in STEP_MULTIPLES if k >= 2]
    subs = (2, 4, 8, 16, 32, 64)
    if quick:
        euler, rk4, rk2, eos, subs = euler[-3:], rk4[-3:], rk2[-2:], eos[-2:], (2, 8)
    for prec in ("float32", "float64"):
        out += [{"integrator": "euler", "precision": prec, "dt": dt, "substeps": 1} for dt in euler]
        out += [{"integrator": "euler_substeps", "precision": prec, "dt": 1e-3, "substeps": n} for n in subs]
        out += [{"integrator": "euler_end_of_step", "precision": prec, "dt": dt, "substeps": 1} for dt in eos]
        out += [{"integrator": "rk4", "precision": prec, "dt": dt, "substeps": 1} for dt in rk4]
        out += [{"integrator": "rk2", "precision": prec, "dt": dt, "substeps": 1} for dt in rk2]
    return out


LABELS = {
    "euler": "semi-implicit Euler (MODEL.md 6)",
    "euler_substeps": "semi-implicit Euler, dt 1e-3 s with substeps",
    "euler_end_of_step": "semi-implicit Euler, edge_state_update=end_of_step",
    "rk4": "explicit RK4",
    "rk2": "explicit RK2 (Heun)",
}


def make_simulator(cfg: dict):
    from warp_rheo.integrators import RungeKuttaSimulator
    from warp_rheo.sim import Simulator

    over = {"simulation.precision": cfg["precision"], "simulation.dt": cfg["dt"],
            "simulation.substeps": cfg["substeps"]}
    if cfg["integrator"] == "euler_end_of_step":
        over["simulation.edge_state_update"] = "end_of_step"
    scene = _scene(over)
    if cfg["integrator"] in ("rk4", "rk2"):
        return scene, RungeKuttaSimulator(scene, device="cpu", method=cfg["integrator"])
    return scene, Simulator(scene, device="cpu")


def run_configuration(cfg: dict, ref: dict, repeats: int) -> dict:
    from warp_rheo.stability import estimate_dt

    steps = int(round(T_END / cfg["dt"]))
    stride = int(round(cfg["dt"] / RECORD_DT))
    if abs(steps * cfg["dt"] - T_END) > 1e-9 or abs(stride * RECORD_DT - cfg["dt"]) > 1e-12:
        raise ValueError(f"dt {cfg['dt']} must divide {T_END} s and be a multiple of {RECORD_DT} s")
    best_cpu = best_wall = math.inf
    for _ in range(repeats):
        scene, sim = make_simulator(cfg)
        sim.run(0)  # compile and capture before the clock starts
        c0 = time.process_time()
        res = sim.run(steps)
        cpu = time.process_time() - c0
        best_cpu, best_wall = min(best_cpu, cpu), min(best_wall, res.wall_seconds)
    q = res.sphere_q[:, 0, 0]
    qref = ref["sphere_q"][::stride][: len(q)]
    finite = bool(res.finite) and len(q) == steps + 1
    err_t = np.linalg.norm(q - qref, axis=1) if finite else np.array([np.inf])
    pts, pref = sim.points(), ref["points"]
    shape = (pts - pts.mean(0)) - (pref - pref.mean(0))
    out = dict(cfg)
    out.update({
        "label": LABELS[cfg["integrator"]], "steps": steps, "step_dt": cfg["dt"] / cfg["substeps"],
        "force_evaluations": steps * cfg["substeps"] * {"rk4": 4, "rk2": 2}.get(cfg["integrator"], 1),
        "cpu_seconds": best_cpu, "wall_seconds": best_wall, "finite": finite, "failures": res.failures,
        "sphere_max_error_m": float(err_t.max()),
        "sphere_max_error_at_s": float(np.argmax(err_t) * cfg["dt"]) if finite else None,
        "sphere_end_error_m": float(err_t[-1]),
        "points_end_max_error_m": float(np.linalg.norm(pts - pref, axis=1).max()) if finite else math.inf,
        "shape_end_max_error_m": float(np.linalg.norm(shape, axis=1).max()) if finite else math.inf,
    })
    if cfg["integrator"].startswith("euler"):
        out["stable_dt_estimate"] = estimate_dt(scene).dt_max
    return out


def family(r: dict) -> tuple:
    return (r["integrator"], r["precision"])


def reliable_error(rows: list[dict], key: str) -> dict[int, float]:
    """Per run: the largest error of its family at its step or any smaller tested step.

    The error does not fall smoothly with the step: the contact force jumps at first touch (MODEL.md 5, the
    damping term ``c v_n`` at ``phi = 0+``), so where a step lands against the moment of contact scatters the
    error by up to a few times. Taking the worst error at or below a step gives a level that every smaller step of
    that configuration also reaches: what a user choosing that step can rely on.
    """
    out = {}
    for r in rows:
        same = [o for o in rows if family(o) == family(r) and o["step_dt"] <= r["step_dt"] * (1 + 1e-9)]
        out[id(r)] = max(o[key] if o["finite"] else math.inf for o in same)
    return out


def best_per_level(rows: list[dict], key: str = "sphere_max_error_m", cost: str = "wall_seconds") -> list[dict]:
    """The cheapest configuration whose reliable error (see :func:`reliable_error`) reaches each level."""
    rel = reliable_error(rows, key)
    out = []
    for level in ERROR_LEVELS:
        ok = [r for r in rows if r["finite"] and rel[id(r)] <= level]
        if not ok:
            out.append({"error_level_m": level, "best": None})
            continue
        b = min(ok, key=lambda r: r[cost])
        out.append({"error_level_m": level, "best": _name(b), cost: b[cost], "error_m": b[key],
                    "reliable_error_m": rel[id(b)], "integrator": b["integrator"], "precision": b["precision"],
                    "dt": b["dt"], "substeps": b["substeps"]})
    return out


def _name(r: dict) -> str:
    sub = f" x{r['substeps']} substeps" if r["substeps"] > 1 else ""
    return f"{r['integrator']} {r['precision']} dt={r['dt']:.4g}{sub}"


def cmd_bench(args) -> None:
    from warp_rheo.io import machine_info, write_json

    ref = load_reference()
    rows = []
    cfgs = configurations(args.quick)
    for k, cfg in enumerate(cfgs):
        r = run_configuration(cfg, ref, args.repeats)
        rows.append(r)
        print(f"[{k + 1:2d}/{len(cfgs)}] {_name(r):<45s} wall {r['wall_seconds']:7.3f} s  sphere err "
              f"{r['sphere_max_error_m']:.3e} m  shape err {r['shape_end_max_error_m']:.3e} m", flush=True)
    data = {
        "benchmark": "work_precision", "scene": str(SCENE.relative_to(ROOT)), "t_end_s": T_END,
        "machine": machine_info("cpu"), "repeats": args.repeats,
        "reference": {k: v for k, v in ref.items() if k not in ("t", "sphere_q", "points")} | {
            "integrator": "euler", "precision": "float64", "criterion": "halving dt changes the sphere trajectory by "
            "less than 1e-6 m", "meets_criterion": ref["halving_sphere_diff_m"] < 1e-6},
        "definitions": {
            "sphere_max_error_m": "largest |sphere centre - reference| over every recorded step of the run",
            "points_end_max_error_m": "largest |point - reference point| at t = 1 s",
            "shape_end_max_error_m": "largest |(point - centroid) - (reference point - reference centroid)| at 1 s",
            "wall_seconds": "wall time of the 1 s simulation (Simulator.run: compile and capture excluded), the "
                            "smallest of the repeats; this is the cost in best_per_*",
            "cpu_seconds": "process CPU time around Simulator.run (includes the graph capture and copies)",
            "reliable_*": "the largest error of the same integrator and precision at this step or any smaller one "
                          "tested (the error scatters with the step: see best_per_sphere_error_level)",
            "best_per_*_error_level": "cheapest configuration whose reliable error is at most the level",
        },
        "runs": rows,
    }
    summarize(data)
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_json(RESULTS / "work_precision.json", data)
    print(f"-> {RESULTS / 'work_precision.json'}")


def summarize(data: dict) -> None:
    """Reliable errors per run and the cheapest configuration per error level (in place); print the verdict."""
    rows = data["runs"]
    for key in ("sphere_max_error_m", "shape_end_max_error_m"):
        rel = reliable_error(rows, key)
        for r in rows:
            r["reliable_" + key] = rel[id(r)]
    data["best_per_sphere_error_level"] = best_per_level(rows)
    data["best_per_shape_error_level"] = best_per_level(rows, key="shape_end_max_error_m")
    for what in ("sphere", "shape"):
        print(f"cheapest configuration per {what}-error level (wall time of the 1 s experiment):")
        for b in data[f"best_per_{what}_error_level"]:
            print(f"  <= {b['error_level_m']:.0e} m: " + (f"{b['best']} ({b['wall_seconds']:.3f} s)" if b["best"]
                                                            else "none tested"))


# ---- plot ----------------------------------------------------------------------------------------------------

def cmd_plot(args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from warp_rheo.io import write_json

    data = json.loads((RESULTS / "work_precision.json").read_text())
    summarize(data)
    write_json(RESULTS / "work_precision.json", data)
    rows = [r for r in data["runs"] if r["finite"]]
    colors = {"euler": "tab:blue", "euler_substeps": "tab:cyan", "euler_end_of_step": "tab:purple",
              "rk4": "tab:red", "rk2": "tab:orange"}
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.6), dpi=120)
    panels = ((axes[0], "sphere_max_error_m", "largest sphere-position error over the 1 s run"),
              (axes[1], "shape_end_max_error_m", "object shape error at t = 1 s"))
    for ax, key, title in panels:
        for integ, color in colors.items():
            for prec, ls, mk in (("float64", "-", "o"), ("float32", "--", "^")):
                sel = sorted((r for r in rows if r["integrator"] == integ and r["precision"] == prec),
                             key=lambda r: r["wall_seconds"])
                if not sel:
                    continue
                x = [r["wall_seconds"] for r in sel]
                ax.plot(x, [max(r[key], 1e-12) for r in sel], mk, ms=3.5, color=color, alpha=0.55, mfc="none")
                ax.plot(x, [max(r["reliable_" + key], 1e-12) for r in sel], ls, lw=1.4, color=color,
                        label=f"{LABELS[integ]}, {prec}")
                if prec == "float64":
                    for r in sel[::2]:
                        ax.annotate(f"{r['step_dt'] * 1e3:.3g}", (r["wall_seconds"], max(r[key], 1e-12)),
                                    fontsize=5.5, color=color, xytext=(2, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time of the 1 s experiment, one CPU core [s]   (labels: step in ms)")
        ax.set_ylabel("error [m]")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.axhline(data["reference"]["halving_sphere_diff_m"], color="grey", lw=0.8, ls=":")
    axes[0].text(0.99, 0.01, "markers: each run; lines: worst error at that step or any smaller one\n"
                 "dotted: reference accuracy (halving its step moves the sphere by this much)",
                 transform=axes[0].transAxes, fontsize=6.5, ha="right", va="bottom")
    axes[1].legend(fontsize=6.5, loc="upper right")
    m = data["machine"]
    fig.suptitle(f"Work-precision, paper experiment; reference float64 semi-implicit Euler, dt = "
                 f"{data['reference']['dt']:.3g} s; one core of {m.get('cpu', 'a CPU')}", fontsize=9)
    fig.tight_layout()
    out = RESULTS / "work_precision.png"
    fig.savefig(out)
    print(f"-> {out}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("reference", "bench", "plot", "all"))
    p.add_argument("--repeats", type=int, default=3, help="timed runs per configuration (the fastest counts)")
    p.add_argument("--jobs", type=int, default=2, help="reference runs in parallel")
    p.add_argument("--force", action="store_true", help="recompute the cached reference runs")
    p.add_argument("--quick", action="store_true", help="a few configurations only (smoke test)")
    args = p.parse_args(argv)
    if args.what in ("reference", "all"):
        cmd_reference(args)
    if args.what in ("bench", "all"):
        cmd_bench(args)
    if args.what in ("plot", "all"):
        cmd_plot(args)


if __name__ == "__main__":
    main()
