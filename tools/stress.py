"""Stress suite for numerical stability: what survives, compared with ``warp-rheo check``'s estimate.

    python tools/stress.py all            # every section below -> tools/results/stress.json and a table
    python tools/stress.py dt             # one section: dt | decades | perturb | drop | long
    python tools/stress.py table          # print the table of the last JSON

Sections (all on the CPU, the paper scene ``scenes/paper_sphere_drop.toml`` unless said):

* ``dt``: a ``dt`` sweep up to blow-up, for the paper's damping, ``voigt_damping = "axial"``,
  ``edge_state_update = "end_of_step"`` and the RK4 integrator, refined by bisection at both limits (the first
  unstable and the first blown-up step), compared with the estimate.
* ``decades``: each stiffness and damping constant (kv, cv, cd, k_area = k_volume, floor and contact stiffness and
  damping) over six decades (x1e-3 .. x1e3 of the paper value); every one runs at the estimate (which calls it
  stable: it must survive) and at twice the estimate (which shows how tight the estimate is).
* ``perturb``: random perturbations of the initial state (point displacements and velocities), batched worlds.
* ``drop``: the sphere dropped from ten times the height (gap between sphere and object 5 m instead of 0.5 m).
* ``long``: 1,000,000 steps of the paper scene (1000 s, float32 and float64) with the drift of volume and energy.

A run **blows up** when the watchdog stops it (a non-finite or runaway value, with the step and element kind). It
**gains energy** when the mechanical energy (``warp_rheo.stability.mechanical_energy``, sampled every 10 ms while
the sphere is away from the object, where the energy is well defined; the minimum of each 0.25 s window, so that
the O(h w) overshoot of the sampled energy during an impact does not count) rises above its starting value, or,
after ``settle`` seconds, above its running minimum, by more than 1 % of what the run has dissipated (at least
1 J): a passive, damped model never does, so that is instability even while the nonlinearity still bounds it.
**Stable** = neither.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SCENE = ROOT / "scenes" / "paper_sphere_drop.toml"
RESULTS = ROOT / "tools" / "results" / "stress.json"
SAMPLE_DT = 0.01  # [s] energy sample interval
GAIN_FRACTION = 0.01  # energy gain threshold, as a fraction of the energy dissipated so far
GAIN_FLOOR = 1.0  # [J] and never below this
GAIN_WINDOW = 0.25  # [s] the energy of a window is its smallest sample


def _scene(overrides=None):
    from warp_rheo.scene import load_scene

    return load_scene(SCENE, overrides or {})


def energy_gain(ts: np.ndarray, es: np.ndarray, valid: np.ndarray, settle: float) -> tuple[float | None, float]:
    """(the energy gain [J], the threshold [J]).

    The gain is the larger of: how far the energy ever rises above its starting value (a passive model never
    does), and, after ``settle`` seconds, how far it rises above its running minimum. The energy is taken as the
    minimum over windows of ``GAIN_WINDOW`` s: a penalty contact under semi-implicit Euler makes the sampled
    energy overshoot by O(h w) for the few milliseconds of an impact (positions and velocities are half a step
    apart), which is not a gain; a growing mode raises every window's minimum.
    """
    finite = np.isfinite(es)
    dissipated = float(es[0] - np.min(es[finite])) if finite.any() else 0.0
    tol = max(GAIN_FLOOR, GAIN_FRACTION * dissipated)
    sel = valid & finite
    if sel.sum() < 10:
        return None, tol
    t, e = ts[sel], es[sel]
    win = np.floor(t / GAIN_WINDOW).astype(int)
    keys = np.unique(win)
    mins = np.array([e[win == k].min() for k in keys])
    starts = np.array([t[win == k].min() for k in keys])
    above_start = float(np.max(mins) - es[0])
    late = mins[starts >= settle]
    rise = float(np.max(late - np.minimum.accumulate(late))) if len(late) >= 2 else 0.0
    return max(above_start, rise), tol


def probe(scene, seconds: float, max_steps: int = 200_000, settle: float = 2.0, sim=None, worlds=1) -> list[dict]:
    """Run ``scene`` (or a prepared ``sim``) for ``seconds`` (at most ``max_steps``) and classify every world."""
    from warp_rheo.sim import Simulator
    from warp_rheo.stability import mechanical_energy

    sim = sim or Simulator(scene, device="cpu")
    W = sim.model.worlds
    dt = scene.dt
    steps = min(int(round(seconds / dt)), max_steps)
    every = max(1, int(round(SAMPLE_DT / dt)))
    settle = min(settle, 0.5 * steps * dt)
    ts, es, valid = [], [[] for _ in range(W)], [[] for _ in range(W)]
    e0 = [mechanical_energy(sim, w) for w in range(W)]
    done = 0
    t0 = time.perf_counter()
    while done < steps:
        n = min(every, steps - done)
        sim.step(n)
        done += n
        ts.append(done * dt)
        for w in range(W):
            e = mechanical_energy(sim, w)
            es[w].append(e["total"])
            valid[w].append(not e["contact_possible"])
        if len(sim.failures()) == W:
            break
    wall = time.perf_counter() - t0
    fails = {f["world"]: f for f in sim.failures()}
    out = []
    for w in range(W):
        e = np.array([e0[w]["total"]] + es[w])
        v = np.array([not e0[w]["contact_possible"]] + valid[w])
        t = np.array([0.0] + ts)
        rise, tol = energy_gain(t, e, v, settle)
        f = fails.get(w)
        outcome = "blow-up" if f else ("energy gain" if rise is not None and rise > tol else "stable")
        out.append({"outcome": outcome, "dt": dt, "steps": done, "seconds": done * dt,
                    "failure": {"step": f["step"], "kind": f["kind"], "t": f["step"] * dt} if f else None,
                    "energy_rise_J": rise, "energy_tol_J": tol, "energy_start_J": float(e[0]),
                    "energy_end_J": float(e[np.isfinite(e)][-1]), "wall_seconds": wall})
    return out


def _estimate(scene) -> dict:
    from warp_rheo.stability import estimate_dt

    est = estimate_dt(scene)
    return {"dt_max": est.dt_max, "limiting": est.limiting.key, "method": est.method}


# ---- dt sweep ------------------------------------------------------------------------------------------------

def _bisect(run_at, lo: float, hi: float, ok, iterations: int) -> tuple[float, float, list]:
    """Shrink (lo ok, hi not ok) by bisection in log dt."""
    runs = []
    for _ in range(iterations):
        mid = math.sqrt(lo * hi)
        r = run_at(mid)
        runs.append(r)
        if ok(r):
            lo = mid
        else:
            hi = mid
    return lo, hi, runs


def section_dt(seconds: float = 10.0, bisections: int = 3) -> dict:
    from warp_rheo.integrators import RungeKuttaSimulator
    from warp_rheo.stability import estimate_dt

    grid = [1e-3, 1.5e-3, 2e-3, 2.25e-3, 2.5e-3, 3e-3, 3.5e-3, 4e-3, 5e-3, 6e-3, 8e-3, 1.2e-2]
    variants = {"paper": ({}, "euler"), "axial": ({"material.voigt_damping": "axial"}, "euler"),
                "end_of_step": ({"simulation.edge_state_update": "end_of_step"}, "euler"), "rk4": ({}, "rk4")}
    out = {}
    for name, (over, integrator) in variants.items():
        e = estimate_dt(_scene(over), integrator=integrator)
        est = {"dt_max": e.dt_max, "limiting": e.limiting.key, "method": e.method, "integrator": integrator}

        def run_at(dt, over=over, integrator=integrator):
            scene = _scene({**over, "simulation.dt": dt})
            sim = RungeKuttaSimulator(scene, device="cpu") if integrator == "rk4" else None
            return probe(scene, seconds, sim=sim)[0]

        runs = []
        for dt in sorted(set(grid + [est["dt_max"]])):
            r = run_at(dt)
            runs.append(r)
            print(f"  dt sweep {name:12s} dt {dt:.4g} s: {r['outcome']}"
                  + (f" (step {r['failure']['step']}, {r['failure']['kind']})" if r["failure"] else "")
                  + (f", energy rise {r['energy_rise_J']:.3g} J" if r["energy_rise_J"] is not None else ""), flush=True)
            if r["outcome"] == "blow-up":
                break
        stable = [r["dt"] for r in runs if r["outcome"] == "stable"]
        first_bad = next((r["dt"] for r in runs if r["outcome"] != "stable"), None)
        first_blow = next((r["dt"] for r in runs if r["outcome"] == "blow-up"), None)
        last_ok_before_bad = max([d for d in stable if first_bad is None or d < first_bad], default=None)
        res = {"estimate": est, "seconds": seconds, "runs": runs}
        if first_bad is not None and last_ok_before_bad is not None:
            lo, hi, extra = _bisect(run_at, last_ok_before_bad, first_bad, lambda r: r["outcome"] == "stable",
                                    bisections)
            runs += extra
            res["observed_stable_limit"] = {"last_stable": lo, "first_unstable": hi}
        if first_blow is not None:
            no_blow = max([r["dt"] for r in runs if r["outcome"] != "blow-up" and r["dt"] < first_blow], default=None)
            if no_blow is not None:
                lo, hi, extra = _bisect(run_at, no_blow, first_blow, lambda r: r["outcome"] != "blow-up", bisections)
                runs += extra
                res["observed_blowup_limit"] = {"last_without_blowup": lo, "first_blowup": hi}
        called_stable = [r for r in runs if r["dt"] <= est["dt_max"]]
        res["called_stable_all_survive"] = all(r["outcome"] != "blow-up" for r in called_stable)
        res["called_stable_all_stable"] = all(r["outcome"] == "stable" for r in called_stable)
        if "observed_stable_limit" in res:
            res["observed_over_estimate_stable"] = res["observed_stable_limit"]["first_unstable"] / est["dt_max"]
        if "observed_blowup_limit" in res:
            res["observed_over_estimate_blowup"] = res["observed_blowup_limit"]["first_blowup"] / est["dt_max"]
        runs.sort(key=lambda r: r["dt"])
        out[name] = res
    return out


# ---- six decades ---------------------------------------------------------------------------------------------

DECADE_KEYS = {
    "kv": ("material.kv",), "cv": ("material.cv",), "cd": ("material.cd",),
    "k_shape": ("material.k_area", "material.k_volume"), "k_floor": ("floor.stiffness",),
    "c_floor": ("floor.damping",), "k_contact": ("contact.stiffness",), "c_contact": ("contact.damping",),
}


def section_decades(seconds: float = 5.0, max_steps: int = 50_000, factors=(1e-3, 1e-2, 1e-1, 1.0, 1e1, 1e2, 1e3)):
    base = _scene()
    out = []
    for name, keys in DECADE_KEYS.items():
        for fac in factors:
            over = {k: base.get(k) * fac for k in keys}
            scene = _scene(over)
            est = _estimate(scene)
            row = {"parameter": name, "factor": fac, "values": over, "estimate": est, "runs": {}}
            for mult in (1.0, 2.0):
                dt = est["dt_max"] * mult
                if not (dt > 0 and math.isfinite(dt)):
                    continue
                r = probe(_scene({**over, "simulation.dt": dt}), seconds, max_steps=max_steps)[0]
                row["runs"][f"{mult:g}x"] = r
            r1, r2 = row["runs"].get("1x"), row["runs"].get("2x")
            print(f"  {name:9s} x{fac:<6g} estimate {est['dt_max']:.3g} s ({est['limiting']}): at 1x "
                  f"{r1['outcome'] if r1 else '-'} ({r1['seconds'] if r1 else 0:.3g} s), at 2x "
                  f"{r2['outcome'] if r2 else '-'}", flush=True)
            out.append(row)
    return out


# ---- random perturbations ------------------------------------------------------------------------------------

def section_perturb(seconds: float = 5.0, seeds: int = 8, amplitudes=(1e-3, 1e-2, 5e-2)) -> list[dict]:
    from warp_rheo.sim import Simulator

    out = []
    base = _scene()
    est = _estimate(base)
    for dt in (1e-3, est["dt_max"]):
        for amp in amplitudes:
            scene = _scene({"simulation.dt": dt})
            sim = Simulator([scene] * seeds, device="cpu")
            q = sim.state.particle_q.numpy()
            rng = np.random.default_rng(7)
            # displacement of amplitude amp * spacing and a velocity of amp * spacing / 10 ms per point
            h = scene.object.spacing
            q = q + amp * h * rng.uniform(-1, 1, q.shape)
            v = amp * h / 0.01 * rng.uniform(-1, 1, q.shape)
            sim.state.particle_q.assign(q.astype(q.dtype))
            sim.state.particle_qd.assign(v.astype(q.dtype))
            runs = probe(scene, seconds, sim=sim)
            row = {"dt": dt, "amplitude_of_spacing": amp, "worlds": seeds, "estimate": est,
                   "outcomes": {k: sum(r["outcome"] == k for r in runs) for k in ("stable", "energy gain", "blow-up")},
                   "runs": runs}
            print(f"  perturb dt {dt:.4g} amplitude {amp:g} h: {row['outcomes']}", flush=True)
            out.append(row)
    return out


# ---- the sphere from ten times the height ------------------------------------------------------------------

def section_drop(seconds: float = 5.0) -> list[dict]:
    from warp_rheo.sim import Simulator

    base = _scene()
    top = base.object.center[1] + 0.5 * (base.object.points_per_side[1] - 1) * base.object.spacing
    gap = base.sphere.position[1] - base.sphere.radius - top  # 0.5 m in the paper
    out = []
    for factor in (1.0, 10.0):
        pos = list(base.sphere.position)
        pos[1] = top + base.sphere.radius + factor * gap
        for dt_name in ("1e-3", "estimate"):
            over = {"sphere.position": pos}
            est = _estimate(_scene(over))
            dt = 1e-3 if dt_name == "1e-3" else est["dt_max"]
            scene = _scene({**over, "simulation.dt": dt})
            sim = Simulator(scene, device="cpu")
            r = probe(scene, seconds, sim=sim)[0]
            depth = float(sim.state.sphere_depth_max.numpy()[0, 0])
            p = sim.sphere_state()[0]
            pts = sim.points()
            inside = bool(np.all(p >= pts.min(0)) and np.all(p <= pts.max(0)))
            r.update({"gap_m": factor * gap, "drop_factor": factor, "estimate": est, "max_penetration_m": depth,
                      "sphere_end": p.tolist(), "sphere_ends_inside_object_box": inside})
            print(f"  drop x{factor:g} (gap {factor * gap:.2f} m) dt {dt:.4g}: {r['outcome']}, deepest contact "
                  f"{depth:.3f} m, sphere inside the object's box at the end: {inside}", flush=True)
            out.append(r)
    return out


# ---- 1,000,000 steps -------------------------------------------------------------------------------------------

def section_long(steps: int = 1_000_000, every: int = 1000, precisions=("float32", "float64")) -> list[dict]:
    from warp_rheo.sim import Simulator
    from warp_rheo.stability import mechanical_energy

    out = []
    for prec in precisions:
        scene = _scene({"simulation.precision": prec})
        sim = Simulator(scene, device="cpu")
        rows = []
        e = mechanical_energy(sim)
        rows.append((0.0, e["total"], e["volume_total"], e["kinetic"], not e["contact_possible"]))
        t0 = time.perf_counter()
        done = 0
        while done < steps:
            sim.step(every)
            done += every
            e = mechanical_energy(sim)
            rows.append((done * scene.dt, e["total"], e["volume_total"], e["kinetic"], not e["contact_possible"]))
            if sim.failures():
                break
        wall = time.perf_counter() - t0
        a = np.array(rows)
        t, E, V, K, ok = a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4].astype(bool)
        rise, tol = energy_gain(t, E, ok, 2.0)
        i10 = int(np.searchsorted(t, 10.0))
        res = {
            "precision": prec, "dt": scene.dt, "steps": done, "seconds": done * scene.dt, "wall_seconds": wall,
            "steps_per_second": done / wall, "failures": sim.failures(),
            "volume_m3": {"start": V[0], "at_10s": V[i10], "end": V[-1], "min": V.min(), "max": V.max()},
            "volume_drift_after_10s_rel": float(V[-1] / V[i10] - 1.0),
            "energy_J": {"start": E[0], "at_10s": E[i10], "end": E[-1], "min": float(np.nanmin(E))},
            "energy_rise_after_2s_J": rise, "energy_gain_tol_J": tol,
            "energy_drift_after_10s_J": float(E[-1] - E[i10]),
            "kinetic_end_J": K[-1],
            "series": {"t": t[::10].tolist(), "energy": E[::10].tolist(), "volume": V[::10].tolist()},
        }
        print(f"  long run {prec}: {done} steps in {wall:.0f} s; volume {V[0]:.4f} -> {V[i10]:.4f} (10 s) -> "
              f"{V[-1]:.4f} m^3; energy {E[0]:.1f} -> {E[i10]:.1f} (10 s) -> {E[-1]:.1f} J; rise after 2 s "
              f"{rise if rise is None else round(rise, 3)} J", flush=True)
        out.append(res)
    return out


# ---- table ------------------------------------------------------------------------------------------------------

def table(data: dict) -> list[str]:
    lines = ["| test | configuration | estimate [s] | run | outcome |", "|---|---|---|---|---|"]
    for name, res in data.get("dt", {}).items():
        est = res["estimate"]["dt_max"]
        lim = res.get("observed_stable_limit", {})
        blow = res.get("observed_blowup_limit", {})
        nan = float("nan")
        r_stable = res.get("observed_over_estimate_stable", nan)
        r_blow = res.get("observed_over_estimate_blowup", nan)
        lines.append(f"| dt sweep | {name} | {est:.3g} ({res['estimate']['limiting']}) | "
                     f"dt {min(r['dt'] for r in res['runs']):.3g} .. {max(r['dt'] for r in res['runs']):.3g} s, "
                     f"{res['seconds']:g} s each | stable up to {lim.get('last_stable', nan):.3g} s; energy gain from "
                     f"{lim.get('first_unstable', nan):.3g} s ({r_stable:.2f} x est.); "
                     + (f"blow-up from {blow['first_blowup']:.3g} s ({r_blow:.2f} x est.) |" if blow else
                        f"no blow-up up to {max(r['dt'] for r in res['runs']):.3g} s |"))
    decades = data.get("decades", [])
    if decades:
        n1 = {k: sum(1 for r in decades if r["runs"].get("1x", {}).get("outcome") == k)
              for k in ("stable", "energy gain", "blow-up")}
        n2 = {k: sum(1 for r in decades if r["runs"].get("2x", {}).get("outcome") == k)
              for k in ("stable", "energy gain", "blow-up")}
        lines.append(f"| six decades | 8 constants x 7 factors (table below) | per configuration | at the estimate; "
                     f"at 2x | at 1x: {n1['stable']} stable, {n1['energy gain']} energy gain, {n1['blow-up']} "
                     f"blow-up; at 2x: {n2['stable']} stable, {n2['energy gain']} energy gain, {n2['blow-up']} "
                     f"blow-up |")
    for row in data.get("perturb", []):
        o = row["outcomes"]
        lines.append(f"| perturbed start | {row['worlds']} seeds, {row['amplitude_of_spacing']:g} h | "
                     f"{row['estimate']['dt_max']:.3g} | dt {row['dt']:.3g} s | {o['stable']} stable, "
                     f"{o['energy gain']} energy gain, {o['blow-up']} blow-up |")
    for r in data.get("drop", []):
        lines.append(f"| sphere drop | gap {r['gap_m']:.2f} m | {r['estimate']['dt_max']:.3g} | dt {r['dt']:.3g} s | "
                     f"{r['outcome']}, deepest contact {r['max_penetration_m']:.3f} m |")
    for r in data.get("long", []):
        lines.append(f"| 1,000,000 steps | paper, {r['precision']} | - | dt {r['dt']:g} s, {r['seconds']:.0f} s | "
                     f"{'blow-up' if r['failures'] else 'survived'}; volume {r['volume_m3']['at_10s']:.4f} -> "
                     f"{r['volume_m3']['end']:.4f} m^3 after 10 s; energy {r['energy_J']['at_10s']:.1f} -> "
                     f"{r['energy_J']['end']:.1f} J |")
    if decades:
        factors = sorted({r["factor"] for r in decades})
        letter = {"stable": "S", "energy gain": "G", "blow-up": "B"}
        lines += ["", "Six decades: outcome at the estimate / at twice the estimate (S stable, G energy gain, "
                  "B blow-up; the estimate in ms below)", "",
                  "| constant | " + " | ".join(f"x{f:g}" for f in factors) + " |",
                  "|---|" + "---|" * len(factors)]
        for name in dict.fromkeys(r["parameter"] for r in decades):
            cells = []
            for f in factors:
                row = next((r for r in decades if r["parameter"] == name and r["factor"] == f), None)
                if row is None:
                    cells.append("-")
                    continue
                o1 = letter.get(row["runs"].get("1x", {}).get("outcome"), "-")
                o2 = letter.get(row["runs"].get("2x", {}).get("outcome"), "-")
                cells.append(f"{o1}/{o2} {row['estimate']['dt_max'] * 1e3:.3g}")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("all", "dt", "decades", "perturb", "drop", "long", "table"))
    p.add_argument("--long-steps", type=int, default=1_000_000)
    args = p.parse_args(argv)
    from warp_rheo.io import machine_info, write_json

    data = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    if args.what == "table":
        print("\n".join(table(data)))
        return
    sections = {"dt": section_dt, "decades": section_decades, "perturb": section_perturb, "drop": section_drop,
                "long": lambda: section_long(args.long_steps)}
    todo = list(sections) if args.what == "all" else [args.what]
    for name in todo:
        print(f"[{name}]", flush=True)
        t0 = time.perf_counter()
        data[name] = sections[name]()
        data.setdefault("section_seconds", {})[name] = time.perf_counter() - t0
        data["machine"] = machine_info("cpu")
        data["definitions"] = {
            "blow-up": "the watchdog stopped the run (non-finite or runaway value): step and element kind given",
            "energy gain": f"the mechanical energy (minimum per {GAIN_WINDOW:g} s window, sphere away from the object) "
                           f"rose above its starting value, or after the settling time above its running minimum, by "
                           f"more than {GAIN_FRACTION:.0%} of the energy dissipated (at least {GAIN_FLOOR:g} J)",
            "stable": "neither", "estimate": "warp_rheo.stability.estimate_dt (warp-rheo check)"}
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        write_json(RESULTS, data)
    called_stable_blowups = []
    for name, res in data.get("dt", {}).items():
        called_stable_blowups += [f"dt/{name}/{r['dt']:.3g}" for r in res["runs"]
                                  if r["dt"] <= res["estimate"]["dt_max"] and r["outcome"] == "blow-up"]
    for row in data.get("decades", []):
        r1 = row["runs"].get("1x")
        if r1 and r1["outcome"] == "blow-up":
            called_stable_blowups.append(f"decades/{row['parameter']}/x{row['factor']:g}")
    data["called_stable_blowups"] = called_stable_blowups
    write_json(RESULTS, data)
    print("\n".join(table(data)))
    print(f"configurations the estimate calls stable that blew up: {called_stable_blowups or 'none'}")
    print(f"-> {RESULTS}")


if __name__ == "__main__":
    main()
