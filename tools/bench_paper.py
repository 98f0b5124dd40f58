"""The paper scene on one device: steps per second (graph replay) and agreement with the CPU trajectory.

    python tools/bench_paper.py --device cuda:0 --out tools/results/bench_paper_gpu.json

For each of texture on and off: the 1000-step experiment on ``--device`` and on the CPU (float32), the largest
sphere-position difference between the two over the 1000 steps, and the float64 CPU run as the reference
for both. Then the steady-state rate: graphs of ``--chunk`` steps replayed back to back for ``--seconds``,
the best of five equal windows.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def trajectory(scene, device, path="auto"):
    from warp_rheo.sim import Simulator

    sim = Simulator(scene, device=device, path=path)
    return sim.run(scene.simulation.steps).sphere_q[:, 0, 0]


def rate(scene, device, seconds, chunk, path="auto", windows=5):
    """Steps per second of graph replay: the best of ``windows`` windows of ``seconds / windows`` each
    (the best window is the machine's rate; the others carry the noise of whatever else shares it)."""
    import warp as wp

    from warp_rheo.sim import Simulator

    sim = Simulator(scene, device=device, path=path)
    fn = sim._step_fn(None, chunk)
    fn()
    wp.synchronize_device(sim.device)
    best = 0.0
    for _ in range(windows):
        reps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / windows:
            for _ in range(10):
                fn()
            reps += 10
            wp.synchronize_device(sim.device)
        best = max(best, reps * chunk / (time.perf_counter() - t0))
    return best, sim.explain()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None)
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument("--chunk", type=int, default=50)
    p.add_argument("--paths", default="fused,lattice,scatter", help="step paths to time (comma-separated)")
    args = p.parse_args(argv)

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from warp_rheo import load_scene
    from warp_rheo.io import machine_info
    from warp_rheo.paper import PAPER_SCENE

    device = wp.get_device(args.device)
    rows = []
    print(f"paper scene on {device} ({device.name})")
    print(f"{'texture':>8} {'path':>8} {'steps/s':>10} {'max |dx| vs cpu f32 [m]':>24} {'vs cpu f64 [m]':>15}")
    for textured in (True, False):
        scene = load_scene(PAPER_SCENE, {"texture.enabled": textured})
        ref64 = trajectory(scene.with_overrides({"simulation.precision": "float64"}), "cpu")
        cpu32 = trajectory(scene, "cpu")
        for path in args.paths.split(","):
            q = trajectory(scene, device, path)
            sps, kernels = rate(scene, device, args.seconds, args.chunk, path)
            row = {"texture": textured, "path": path, "steps_per_second": sps,
                   "max_position_diff_vs_cpu_float32_m": float(np.abs(q - cpu32).max()),
                   "max_position_diff_vs_cpu_float64_m": float(np.abs(q - ref64).max()),
                   "final_sphere": q[-1].tolist(), "kernels": kernels}
            rows.append(row)
            print(f"{str(textured):>8} {path:>8} {sps:>10.0f} {row['max_position_diff_vs_cpu_float32_m']:>24.3e} "
                  f"{row['max_position_diff_vs_cpu_float64_m']:>15.3e}", flush=True)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"benchmark": "bench_paper", "machine": machine_info(device), "chunk": args.chunk,
                                   "results": rows}, indent=2) + "\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
