"""What a user gets on the CPU: ``warp-rheo run`` of the paper scene against the bare step loop, interleaved.

    python tools/bench_cli.py --out tools/results/bench_cli.json

For the paper scene textured and untextured, ``--rounds`` interleaved rounds (best of them) of

* ``cli auto``: ``python -m warp_rheo run scenes/paper_sphere_drop.toml --steps N`` (progress bar on, its stderr
  captured), the rate the command reports (``steps_per_second`` of summary.json: the stepping loop, recording,
  callbacks and checks) and the command's whole wall time (start-up, compile cache, outputs);
* ``cli fused``: the same with ``--path fused``;
* ``loop <path>``: tools/bench_paper.py's loop in this process: a Simulator of the path, graphs of 50 steps
  replayed back to back without recording, N steps (reset to the initial state each round); for the fused path
  and for the one ``auto`` took;
* ``in-process auto``, ``in-process fused``: ``warp_rheo.cli.main(["run", ...])`` in this process (the command's
  code without the interpreter's start-up), ``--inproc-rounds`` rounds interleaved with the loop: the ratio of the
  rate it reports to the loop's in the same round, whose median is the overhead figure least spoilt by the load;
* with ``--baseline TREE``: ``base cli auto`` and ``base cli fused``, the command of another source tree
  (``git archive COMMIT | tar -x -C TREE``), in the same rounds (before/after figures).

The CLI's reported rate over the loop's on the same path and in the same round (the median over the rounds) is
the CLI's overhead (the target: within 10 %); the
commands' CPU seconds (``command_cpu_seconds``, start-up included) compare two trees.
Where ``newton`` imports, each command round also times Newton's ``SolverSemiImplicit`` on the paper scene's lattice
(``newton 6^3``: tools/bench_lattice.py's model from arrays, the object alone: its tets and a spring an edge, no sphere
and no area term, graph-captured 2-step replays, in a child process), and ``cli auto`` over it in the same round
is the issue-19 figure (target 1.5).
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
sys.path.insert(0, str(ROOT / "tools"))
SCENE = ROOT / "scenes" / "paper_sphere_drop.toml"


def path_of(kernels: list[str]) -> str:
    """The step path of a summary's kernel list."""
    if any(k.startswith("lattice_forces") for k in kernels):
        return "lattice"
    if any(k.startswith("persistent_step") for k in kernels):
        return "persistent"
    return "fused" if any(k.startswith("step_forces") for k in kernels) else "scatter"


def cli_run(textured: bool, path: str, steps: int, tmp: Path, tree: Path = ROOT) -> dict:
    """``python -m warp_rheo run`` of the source tree ``tree``: the rate it reports, its wall and CPU seconds."""
    import resource

    out = tmp / f"run_{path}_{int(textured)}"
    cmd = [sys.executable, "-m", "warp_rheo", "run", str(tree / "scenes" / SCENE.name), "--steps", str(steps),
           "--out", str(out), "--set", f"texture.enabled={'true' if textured else 'false'}", "--path", path]
    env = {**os.environ, "PYTHONPATH": str(tree) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tree)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}: {p.stderr.strip()[-400:]}")
    s = json.loads((out / "summary.json").read_text())
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return {"steps_per_second": s["steps_per_second"], "command_seconds": wall, "command_cpu_seconds": cpu,
            "path": path_of(s["kernels"])}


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


def inproc_cli(textured: bool, path: str, steps: int, tmp: Path) -> dict:
    """``warp_rheo.cli.main(["run", ...])`` in this process (the command's code, without the interpreter's
    start-up): the rate it reports."""
    import contextlib
    import io

    from warp_rheo.cli import main as cli_main

    out = tmp / f"inproc_{path}_{int(textured)}"
    argv = ["run", str(SCENE), "--steps", str(steps), "--out", str(out), "--set",
            f"texture.enabled={'true' if textured else 'false'}", "--path", path]
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        rc = cli_main(argv)
    if rc != 0:
        raise RuntimeError(f"warp-rheo {' '.join(argv)} exited {rc}")
    s = json.loads((out / "summary.json").read_text())
    return {"steps_per_second": s["steps_per_second"], "path": path_of(s["kernels"])}


def collect(best: dict, textured: bool, rows: dict) -> None:
    """Keep every round; each figure's best round (the highest rate, the shortest command)."""
    for name, row in rows.items():
        b = best.setdefault((textured, name), {"path": row["path"], "rounds": []})
        b["rounds"].append({k: v for k, v in row.items() if k != "path"})
        for k, v in row.items():
            if k != "path":
                b[k] = (min if k.startswith("command") else max)(b.get(k, v), v)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=4000, help="steps a run (the paper scene's 1000 is 0.1 s)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of the commands (a new interpreter each)")
    p.add_argument("--inproc-rounds", type=int, default=7, help="rounds of the in-process CLI against the loop")
    p.add_argument("--out", default=None)
    p.add_argument("--baseline", type=Path, default=None,
                   help="another source tree (e.g. `git archive` of an earlier commit): its `run` too, interleaved")
    args = p.parse_args(argv)

    import statistics

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from warp_rheo.io import machine_info

    try:
        import newton  # noqa: F401
        newton_note = (f"newton {newton.__version__}: SolverSemiImplicit on the paper lattice (6^3, object alone), "
                       "tools/bench_lattice.py's model from arrays")
    except ImportError:
        newton = None
        newton_note = "newton is not importable here: no Newton comparison"
    vs_newton = {}  # per round: cli auto's rate over Newton's
    best: dict = {}
    ratios: dict = {}  # per round: the CLI's reported rate over the loop's of the same path, same round
    t_start = time.perf_counter()
    loops = {}

    def loop_rows(textured, paths):
        rows = {}
        for path in sorted(paths):
            if (textured, path) not in loops:
                loops[textured, path] = Loop(textured, path)
            sps, cpu = loops[textured, path].rate(args.steps)
            rows[f"loop {path}"] = {"steps_per_second": sps, "steps_per_cpu_second": cpu, "path": path}
        return rows

    def show(label, rows):
        print(f"{label}: " + ", ".join(f"{k} {v['steps_per_second']:.0f}/s" for k, v in rows.items()), flush=True)

    with tempfile.TemporaryDirectory(prefix="bench_cli_") as tmp:
        tmp = Path(tmp)
        for r in range(args.rounds):  # the command as a user runs it
            for textured in (True, False):
                rows = {"cli auto": cli_run(textured, "auto", args.steps, tmp),
                        "cli fused": cli_run(textured, "fused", args.steps, tmp)}
                if args.baseline is not None:
                    for path in ("auto", "fused"):
                        rows[f"base cli {path}"] = cli_run(textured, path, args.steps, tmp, args.baseline.resolve())
                rows.update(loop_rows(textured, {"fused"} | {v["path"] for v in rows.values()}))
                if newton is not None and textured:  # Newton has no texture: one figure a round
                    from bench_lattice import newton_in_subprocess

                    nr = newton_in_subprocess(6, "cpu", 1.0, 600)
                    if nr.get("seconds_per_step"):
                        rows["newton 6^3"] = {"steps_per_second": 1.0 / nr["seconds_per_step"], "path": "newton"}
                        ratio = rows["cli auto"]["steps_per_second"] / rows["newton 6^3"]["steps_per_second"]
                        vs_newton.setdefault(True, []).append(ratio)
                    else:
                        print(f"newton: {nr}", flush=True)
                collect(best, textured, rows)
                for name in [k for k in rows if "cli" in k]:
                    ratios.setdefault((textured, name), []).append(
                        rows[name]["steps_per_second"] / rows[f"loop {rows[name]['path']}"]["steps_per_second"])
                show(f"round {r + 1} texture={textured}", rows)
        for r in range(args.inproc_rounds):  # the CLI's code in this process, many rounds
            for textured in (True, False):
                rows = {"in-process auto": inproc_cli(textured, "auto", args.steps, tmp),
                        "in-process fused": inproc_cli(textured, "fused", args.steps, tmp)}
                rows.update(loop_rows(textured, {"fused", rows["in-process auto"]["path"]}))
                collect(best, textured, rows)
                for name in ("in-process auto", "in-process fused"):
                    ratios.setdefault((textured, name), []).append(
                        rows[name]["steps_per_second"] / rows[f"loop {rows[name]['path']}"]["steps_per_second"])
                show(f"in-process round {r + 1} texture={textured}", rows)
    results = []
    for (textured, name), b in best.items():
        loop = best.get((textured, f"loop {b['path']}"))
        b = {"texture": textured, "variant": name, **b}
        if ("cli" in name or "in-process" in name) and loop:
            b["vs_loop_same_path"] = b["steps_per_second"] / loop["steps_per_second"]
        if (textured, name) in ratios:
            b["vs_loop_same_round_median"] = statistics.median(ratios[textured, name])
        results.append(b)
    print(f"\npaper scene on the CPU, {args.steps} steps a run; best of {args.rounds} interleaved rounds of the "
          f"commands, {args.inproc_rounds} in-process ({time.perf_counter() - t_start:.0f} s)")
    print(f"{'texture':>8} {'variant':>17} {'path':>8} {'steps/s':>9} {'vs loop':>8} {'median':>7} "
          f"{'command s':>10} {'cpu s':>6}")
    for b in results:
        vs = f"{b['vs_loop_same_path']:.2f}" if "vs_loop_same_path" in b else ""
        med = f"{b['vs_loop_same_round_median']:.2f}" if "vs_loop_same_round_median" in b else ""
        cs = f"{b['command_seconds']:.2f}" if "command_seconds" in b else ""
        ccs = f"{b['command_cpu_seconds']:.2f}" if "command_cpu_seconds" in b else ""
        print(f"{str(b['texture']):>8} {b['variant']:>17} {b['path']:>8} {b['steps_per_second']:>9.0f} {vs:>8} "
              f"{med:>7} {cs:>10} {ccs:>6}")
    print("vs loop: best round over the loop's best round (same path); median: the median over the rounds of the "
          "ratio to the loop of the same round")
    print(newton_note)
    if vs_newton.get(True):
        print(f"cli auto (textured) over Newton, same round: {', '.join(f'{v:.2f}' for v in vs_newton[True])} "
              f"(median {statistics.median(vs_newton[True]):.2f}; target 1.5)")
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"benchmark": "bench_cli", "machine": machine_info("cpu"), "steps": args.steps,
                                   "rounds": args.rounds, "inproc_rounds": args.inproc_rounds,
                                   "baseline": str(args.baseline) if args.baseline else None,
                                   "load_average": os.getloadavg(), "newton": newton_note,
                                   "cli_auto_textured_over_newton_per_round": vs_newton.get(True, []),
                                   "results": results},
                                  indent=2) + "\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
