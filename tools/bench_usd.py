"""What recording a USD stage costs on the paper scene: run time with and without ``--usd-every K``.

Runs the paper scene (``scenes/paper_sphere_drop.toml``) as ``warp-rheo run`` does (compile and capture first,
then the timed part), alternating plain runs and recorded runs, and keeps the best of ``--repeats`` of each:

- ``plain s``: ``Simulator.run`` as ``warp-rheo run`` calls it without ``--usd`` (chunks of 50 steps);
- ``rec. s``: making the recorder, ``Simulator.run`` sampling every K steps (chunks of K) and ``finish`` writing
  the file;
- ``wall +%``: rec. s / plain s - 1, what the user waits for;
- ``cpu +%``: the same in CPU time of this process; ``all cpu +%`` adds the writer process's CPU time. On a
  machine shared with other work, CPU time is the steadier figure: with a free core for the writer process
  (``background``), wall +% comes down to about cpu +%; ``in-process`` does everything here.

for a ``.usda`` (text, samples in a binary sublayer) and a ``.usdc`` stage. Importing ``pxr`` is a fixed cost
per process (the first stage), measured apart in a fresh interpreter. Prints a table and writes JSON with the
machine it ran on (default ``tools/results/bench_usd.json``)::

    python tools/bench_usd.py --steps 1000 10000 --repeats 7
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from warp_rheo import load_scene  # noqa: E402
from warp_rheo.io import machine_info, write_json  # noqa: E402

PAPER = ROOT / "scenes" / "paper_sphere_drop.toml"


def pxr_import_seconds() -> float:
    """Wall time of the first ``pxr`` import of the stage writer, in a fresh interpreter (best of 3)."""
    code = ("import time; t = time.perf_counter(); from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdPhysics, UsdShade, "
            "Vt; print(time.perf_counter() - t)")
    return min(float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
               for _ in range(3))


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def plain_run(scene, steps: int, device) -> dict:
    from warp_rheo.sim import Simulator

    sim = Simulator(scene, device=device)
    sim.run(0)
    c0, w0 = time.process_time(), time.perf_counter()
    sim.run(steps)  # the runner's default chunk without --usd; timed as a whole, like the recorded runs
    return {"wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0}


def recorded_run(scene, steps: int, every: int, path: Path, device, background) -> dict:
    """One recorded run as ``run_scene`` does it: wall and CPU seconds of set-up + loop and of the write."""
    from warp_rheo.sim import Simulator
    from warp_rheo.usd_io import UsdRecorder

    sim = Simulator(scene, device=device)
    sim.run(0)  # compiled and captured already: the runner does this after making the recorder
    k0, c0, w0 = _children_cpu(), time.process_time(), time.perf_counter()
    recorder = UsdRecorder(sim, path, every=every, background=background)
    result = sim.run(steps, on_chunk=recorder.on_chunk, chunk=every)
    c1, w1 = time.process_time(), time.perf_counter()
    recorder.finish(result)
    c2, w2 = time.process_time(), time.perf_counter()
    return {"loop_s": w1 - w0, "write_s": w2 - w1, "recorded_s": w2 - w0, "loop_cpu_s": c1 - c0,
            "write_cpu_s": c2 - c1, "writer_process_cpu_s": _children_cpu() - k0}


MODES = {"thread": "thread", "process": "process", "background": "process", "in-process": False}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, nargs="+", default=[1000, 10000])
    p.add_argument("--every", type=int, default=10, help="K: a sample every K steps")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--device", default="cpu")
    p.add_argument("--formats", nargs="+", default=["usda", "usdc"])
    p.add_argument("--modes", nargs="+", default=["in-process", "thread", "process"],
                   help="in-process: all at finish (the default of warp-rheo run on 2-3 cores); thread: a writer "
                        "thread; process: a writer process (the default on 4+ cores)")
    p.add_argument("--out", default=str(ROOT / "tools" / "results" / "bench_usd.json"))
    args = p.parse_args(argv)

    scene = load_scene(PAPER)
    cases = [(fmt, mode) for fmt in args.formats for mode in args.modes]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, mode in cases:  # warm-up: compile the kernels, import pxr, fill caches
            recorded_run(scene, 50, args.every, Path(tmp) / f"warm.{fmt}", args.device, MODES[mode])
        for steps in args.steps:
            plain: list[float] = []
            rec: dict[tuple, list[dict]] = {c: [] for c in cases}
            for _ in range(args.repeats):  # alternate, so that drifts of the machine hit every case alike
                plain.append(plain_run(scene, steps, args.device))
                for fmt, mode in cases:
                    rec[fmt, mode].append(recorded_run(scene, steps, args.every, Path(tmp) / f"{fmt}.{fmt}",
                                                       args.device, MODES[mode]))
            base = min(r["wall_s"] for r in plain)
            base_cpu = min(r["cpu_s"] for r in plain)
            for fmt, mode in cases:
                runs = rec[fmt, mode]
                best = {k: min(r[k] for r in runs) for k in runs[0]}
                cpu_here = min(r["loop_cpu_s"] + r["write_cpu_s"] for r in runs)
                cpu_all = min(r["loop_cpu_s"] + r["write_cpu_s"] + r["writer_process_cpu_s"] for r in runs)
                size = sum(f.stat().st_size for f in Path(tmp).glob(f"{fmt}*.usd*"))  # stage + samples layer
                rows.append({"steps": steps, "every": args.every, "format": fmt, "mode": mode,
                             "samples": steps // args.every + 1, "plain_s": base, "plain_cpu_s": base_cpu, **best,
                             "overhead": best["recorded_s"] / base - 1.0,
                             "cpu_overhead_this_process": cpu_here / base_cpu - 1.0,
                             "cpu_overhead_all_processes": cpu_all / base_cpu - 1.0, "bytes": size,
                             "plain_runs": plain, "recorded_runs": runs})
    imp = pxr_import_seconds()
    report = {"benchmark": "usd recording overhead", "scene": str(PAPER.relative_to(ROOT)), "device": args.device,
              "repeats": args.repeats, "statistic": "best of repeats (recorded_s: best set-up + loop + write)",
              "pxr_import_s": imp, "cpu_count": os.cpu_count(), "load_average": os.getloadavg(), "rows": rows,
              "machine": machine_info(args.device),
              "command": "python tools/bench_usd.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, report)

    print(f"paper scene on {report['machine']['device_name']} ({report['machine']['cpu']}, {os.cpu_count()} cores, "
          f"load {os.getloadavg()[0]:.1f}), best of {args.repeats}, a sample every {args.every} steps")
    print(f"{'steps':>6} {'format':>6} {'mode':>10} {'plain s':>8} {'rec. s':>8} {'wall +%':>8} {'cpu +%':>7} "
          f"{'all cpu +%':>10} {'MB':>6}")
    for r in rows:
        print(f"{r['steps']:>6} {r['format']:>6} {r['mode']:>10} {r['plain_s']:>8.3f} {r['recorded_s']:>8.3f} "
              f"{100 * r['overhead']:>8.1f} {100 * r['cpu_overhead_this_process']:>7.1f} "
              f"{100 * r['cpu_overhead_all_processes']:>10.1f} {r['bytes'] / 1e6:>6.2f}")
    print(f"not in the table: importing pxr, {imp:.3f} s once per process (in-process mode) -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
