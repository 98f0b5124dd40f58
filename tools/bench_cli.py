"""What a user gets on the CPU: ``warp-rheo run`` of the paper scene against the bare step loop, interleaved.

    python tools/bench_cli.py --out tools/results/bench_cli.json

For the paper scene textured and untextured, ``--rounds`` interleaved rounds (best of them) of

* ``cli auto``: ``python -m warp_rheo run scenes/paper_sphere_drop.toml --steps N`` (progress bar on, its stderr
  captured), the rate the command reports (``steps_per_second`` of summary.json: the stepping loop, recording,
  callbacks and checks) and the command's whole wall time (start-up, compile cache, outputs);
* ``cli fused``: the same with ``--path fused``;
* ``loop <path>``: tools/bench_paper.py's loop in this process: a Simulator of the path, graphs of 50 steps
  replayed back to back without recording, N steps (reset to the initial state each round); for the fused path
  and for the one ``auto`` took.

The CLI's reported rate over the loop's on the same path is the CLI's overhead (the target: within 10 %).
Newton (``SolverSemiImplicit``) is timed only where ``newton`` imports (it is not installed here).
The machine is shared: the figures are the best round, and the rounds interleave the variants.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
SCENE = ROOT / "scenes" / "paper_sphere_drop.toml"


def path_of(kernels: list[str]) -> str:
    """The step path of a summary's kernel list."""
    if any(k.startswith("lattice_forces") for k in kernels):
        return "lattice"
    return "fused" if any(k.startswith("step_forces") for k in kernels) else "scatter"


def cli_run(textured: bool, path: str, steps: int, tmp: Path) -> dict:
    out = tmp / f"run_{path}_{int(textured)}"
    cmd = [sys.executable, "-m", "warp_rheo", "run", str(SCENE), "--steps", str(steps), "--out", str(out),
           "--set", f"texture.enabled={'true' if textured else 'false'}", "--path", path]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}: {p.stderr.strip()[-400:]}")
    s = json.loads((out / "summary.json").read_text())
    return {"steps_per_second": s["steps_per_second"], "command_seconds": wall, "path": path_of(s["kernels"])}


class Loop:
    """tools/bench_paper.py's rate loop: graphs of ``chunk`` steps without recording, ``steps`` steps a round."""

    def __init__(self, textured: bool, path: str, chunk: int = 50):
        from warp_rheo import load_scene
        from warp_rheo.sim import Simulator

        self.sim = Simulator(load_scene(SCENE, {"texture.enabled": textured}), device="cpu", path=path)
        self.fn = self.sim._step_fn(None, chunk)
        self.chunk = chunk
        self.fn()

    def rate(self, steps: int) -> tuple[float, float]:
        """(steps per wall second, steps per CPU second of this thread)."""
        import warp as wp

        self.sim.reset()
        reps = max(1, steps // self.chunk)
        wp.synchronize_device(self.sim.device)
        t0, c0 = time.perf_counter(), time.thread_time()
        for _ in range(reps):
            self.fn()
        wp.synchronize_device(self.sim.device)
        return reps * self.chunk / (time.perf_counter() - t0), reps * self.chunk / (time.thread_time() - c0)


def runner_cpu_rate(textured: bool, path: str, steps: int, tmp: Path) -> float:
    """Steps per CPU second of the CLI's runner in this process (``run_scene``, progress bar on, outputs written):
    everything the command does for a run but the interpreter's start-up, free of the other processes' load."""
    from warp_rheo import load_scene
    from warp_rheo.runner import run_scene

    scene = load_scene(SCENE, {"texture.enabled": textured})
    c0 = time.thread_time()
    run_scene(scene, tmp / f"runner_{path}_{int(textured)}", device="cpu", steps=steps, path=path, progress=True,
              notify=None)
    return steps / (time.thread_time() - c0)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=4000, help="steps a run (the paper scene's 1000 is 0.1 s)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from warp_rheo.io import machine_info

    try:
        import newton  # noqa: F401
        newton_note = "newton imports, but no paper-scene Newton model is built by this tool"
    except ImportError:
        newton_note = "newton is not importable here: no Newton comparison"
    best: dict = {}
    t_start = time.perf_counter()
    loops = {}
    with tempfile.TemporaryDirectory(prefix="bench_cli_") as tmp:
        tmp = Path(tmp)
        for r in range(args.rounds):
            for textured in (True, False):
                rows = {"cli auto": cli_run(textured, "auto", args.steps, tmp),
                        "cli fused": cli_run(textured, "fused", args.steps, tmp)}
                auto_path = rows["cli auto"]["path"]
                for path in sorted({"fused", auto_path}):
                    if (textured, path) not in loops:
                        loops[textured, path] = Loop(textured, path)
                    sps, cpu = loops[textured, path].rate(args.steps)
                    rows[f"loop {path}"] = {"steps_per_second": sps, "steps_per_cpu_second": cpu, "path": path}
                rows["runner fused"] = {"path": "fused",
                                        "steps_per_cpu_second": runner_cpu_rate(textured, "fused", args.steps, tmp)}
                for name, row in rows.items():
                    b = best.setdefault((textured, name), {"path": row["path"], "rounds": []})
                    b["rounds"].append({k: v for k, v in row.items() if k != "path"})
                    for k, v in row.items():  # the best round of each figure
                        if k != "path":
                            b[k] = (min if k == "command_seconds" else max)(b.get(k, v), v)
                print(f"round {r + 1} texture={textured}: " + ", ".join(
                    f"{k} " + " ".join(f"{v[f]:.0f}{u}" for f, u in (("steps_per_second", "/s"),
                                                                     ("steps_per_cpu_second", "/cpu s")) if f in v)
                    for k, v in rows.items()), flush=True)
    results = []
    for (textured, name), b in best.items():
        loop = best.get((textured, f"loop {b['path']}"))
        b = {"texture": textured, "variant": name, **b}
        if name.startswith("cli") and loop:
            b["vs_loop_same_path"] = b["steps_per_second"] / loop["steps_per_second"]
        if name.startswith("runner") and loop:
            b["cpu_vs_loop_same_path"] = b["steps_per_cpu_second"] / loop["steps_per_cpu_second"]
        results.append(b)
    print(f"\npaper scene on the CPU, {args.steps} steps a run, best of {args.rounds} interleaved rounds "
          f"({time.perf_counter() - t_start:.0f} s)")
    print(f"{'texture':>8} {'variant':>14} {'path':>8} {'steps/s':>9} {'vs loop':>8} {'command s':>10} "
          f"{'steps/cpu s':>12} {'vs loop':>8}")
    for b in results:
        vs = f"{b['vs_loop_same_path']:.2f}" if "vs_loop_same_path" in b else ""
        cs = f"{b['command_seconds']:.2f}" if "command_seconds" in b else ""
        cpu = f"{b['steps_per_cpu_second']:.0f}" if "steps_per_cpu_second" in b else ""
        cvs = f"{b['cpu_vs_loop_same_path']:.2f}" if "cpu_vs_loop_same_path" in b else ""
        sps = f"{b['steps_per_second']:.0f}" if "steps_per_second" in b else ""
        print(f"{str(b['texture']):>8} {b['variant']:>14} {b['path']:>8} {sps:>9} {vs:>8} {cs:>10} {cpu:>12} "
              f"{cvs:>8}")
    print(newton_note)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"benchmark": "bench_cli", "machine": machine_info("cpu"), "steps": args.steps,
                                   "rounds": args.rounds, "newton": newton_note, "results": results},
                                  indent=2) + "\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
