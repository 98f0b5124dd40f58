"""Observed convergence order of the integrators through contact, per contact damping law (issue 16).

    python tools/contact_order.py [--t-end 0.65] [--levels 4]

The paper scene without texture, float64, from rest to ``--t-end`` (the object lands on the floor at about
0.3 s, the sphere on the object at about 0.5 s), each integrator at dt = 1e-3 / 2**k, k = 0 .. levels - 1.
``--no-sphere``: the object alone (floor contacts only). Self-convergence: e_k = max |x_k - x_{k+1}| over
the sphere positions at the common times and the final points; the observed order is log2(e_k / e_{k+1}).
The linear law's damping jumps to c |v_n| at first touch (a force discontinuity: first order for every
method); Hunt-Crossley's force is continuous, with a kink.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def run(integrator: str, damping_model: str, level: int, t_end: float, sphere: bool = True):
    import warp_rheo as wr

    dt = 1e-3 / 2**level
    steps = round(t_end / dt)
    scene = wr.load_scene(ROOT / "scenes" / "paper_sphere_drop.toml",
                          {"texture.enabled": False, "simulation.precision": "float64", "simulation.dt": dt,
                           "contact.damping_model": damping_model, "sphere.enabled": sphere})
    sim = wr.Simulator(scene, device="cpu", integrator=integrator)
    res = sim.run(steps)
    stride = 2**level  # common times: every 1e-3 s
    return (res.sphere_q[::stride, 0, 0] if sphere else np.zeros(1)), sim.points()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--t-end", type=float, default=0.65)
    p.add_argument("--levels", type=int, default=4)
    p.add_argument("--no-sphere", action="store_true", help="the object on the floor alone (floor contacts only)")
    p.add_argument("--integrators", default="euler,rk2,rk4")
    a = p.parse_args(argv)
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    for integrator in a.integrators.split(","):
        for model in ("linear", "hunt_crossley"):
            runs = [run(integrator, model, k, a.t_end, not a.no_sphere) for k in range(a.levels)]
            errs = [max(np.abs(s0 - s1).max(), np.abs(p0 - p1).max())
                    for (s0, p0), (s1, p1) in zip(runs, runs[1:])]
            orders = [math.log2(e0 / e1) if e1 > 0 else float("nan") for e0, e1 in zip(errs, errs[1:])]
            print(f"{integrator:6s} {model:14s} differences " + " ".join(f"{e:.2e}" for e in errs)
                  + "  observed order " + " ".join(f"{o:.2f}" for o in orders), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
