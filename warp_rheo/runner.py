"""Run a scene end to end and write its results (shared by the CLI and the Python API)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import ensure_dir, machine_info, write_json, write_sphere_csv
from .scene import Scene


@dataclass
class RunOutput:
    result: object  # sim.RunResult
    summary: dict
    simulator: object


def run_scene(scene: Scene, out_dir: str | Path | None = None, device=None, steps: int | None = None,
              progress: bool = False, csv_name: str = "sphere.csv", summary_name: str = "summary.json",
              usd_path: str | Path | None = None, usd_every: int = 10, path: str = "auto") -> RunOutput:
    """Run ``steps`` (default ``simulation.steps``) of one scene; write the sphere CSV and summary JSON.

    Returns the RunResult, the summary dict and the Simulator (for its final state).
    """
    from .sim import create_simulator

    steps = scene.simulation.steps if steps is None else int(steps)
    out = ensure_dir(out_dir) if out_dir is not None else None
    sim = create_simulator(scene, device=device, path=path)
    recorder = None
    if usd_path is not None:
        from .usd_io import UsdRecorder

        recorder = UsdRecorder(sim, usd_path, every=usd_every)
    # sim.run compiles and captures before its clock starts: the wall time is the simulation alone
    result = sim.run(steps, progress=progress, on_chunk=recorder.on_chunk if recorder else None,
                     chunk=usd_every if recorder else 50)
    if recorder is not None:
        recorder.finish(result)
    s_names = sim.model.sphere_names
    final = {}
    for k, name in enumerate(s_names):
        final[name] = {"position": result.sphere_q[-1, 0, k], "velocity": result.sphere_qd[-1, 0, k]}
    pts = sim.points()
    done = int(result.steps_done[0])
    summary = {
        "scene": str(scene.path) if scene.path else scene.name,
        "device": str(sim.device),
        "steps": done,
        "steps_requested": steps,
        "dt": scene.dt,
        "wall_seconds": result.wall_seconds,
        "steps_per_second": done / result.wall_seconds if result.wall_seconds > 0 else None,
        **sim.model.counts,
        "final": final,
        "finite": bool(result.finite and np.isfinite(pts).all()),
        "failure": result.failures[0] if result.failures else None,
        "kernels": sim.explain(),
        "machine": machine_info(sim.device),
        "parameters": scene.to_dict(),
    }
    if out is not None:
        if s_names:
            write_sphere_csv(out / csv_name, result.time, result.sphere_q[:, 0, 0], result.sphere_qd[:, 0, 0])
        write_json(out / summary_name, summary)
    return RunOutput(result, summary, sim)
