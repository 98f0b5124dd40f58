"""What the live view costs the solver: steps/s of ``Simulator.run`` with and without the viewer attached.

The viewer runs in a process of its own (:class:`warp_rheo.view.process.ViewProcess`, nice 10); the solver's
callback copies the state into shared memory at the view's rate, only while a browser is connected. The paper scene
(``scenes/paper_sphere_drop.toml``) run in chunks, the modes alternated in each of ``--repeats`` rounds:

- ``bare``: ``sim.run(steps, chunk=C)``, no callback;
- ``idle``: ``callback=view.on_chunk`` with the viewer's process up and no browser (a closed page): a clock read a
  chunk, nothing copied;
- ``draw``: the same with the viewer told to draw as if a browser were there (``view.always``): the copy at
  ``--rate`` Hz and the viewer's process building and sending every frame, no browser;
- ``browser``: a headless chromium (SwiftShader WebGL) on the page, opened before the round and closed after it;
  on this machine the browser's rendering competes with the solver for the same cores (in use the browser runs on
  another machine, the one in front of you).

``slowdown %`` is the median over the rounds of 100 (1 - steps/s / the same round's bare steps/s) (paired, so the
drift of a shared machine cancels); ``best`` and ``best %`` the fastest run of each mode and its slowdown against
the fastest bare run (the runs least disturbed by other work); the target is within 5 %. ``viewer cpu %``: the
viewer's process's CPU time per wall second of the run; ``frames/s``: frames the solver wrote into the block;
``solver cpu us/step``: the solver's process's CPU time a step (median, and best), which the other work on a
shared machine does not inflate the way it does the wall time: what the view adds to the solver's own work.
Prints a table and writes JSON with the machine it ran on (default ``tools/results/bench_view.json``)::

    python tools/bench_view.py --steps 4000 --repeats 5 --rate 30
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from warp_rheo import Simulator, load_scene  # noqa: E402
from warp_rheo.io import machine_info, write_json  # noqa: E402

PAPER = ROOT / "scenes" / "paper_sphere_drop.toml"


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` [s] (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default=str(PAPER))
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--chunk", type=int, default=10)
    p.add_argument("--rate", type=float, default=30.0, help="[Hz] frames the view takes")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--no-browser", dest="browser", action="store_false", help="skip the headless-chromium mode")
    p.add_argument("--out", default=str(ROOT / "tools" / "results" / "bench_view.json"))
    a = p.parse_args(argv)

    from warp_rheo.view import shm as S
    from warp_rheo.view.browser import find_chromium
    from warp_rheo.view.process import ViewProcess

    scene = load_scene(a.scene)
    sim = Simulator(scene, device=a.device)
    view = ViewProcess(scene, port=0, rate=a.rate)
    modes = ["bare", "idle", "draw"] + (["browser"] if a.browser and find_chromium() else [])
    sim.run(a.steps, chunk=a.chunk)  # compile and capture
    view.on_chunk(sim)  # bind
    keys = ("rate", "frames", "cpu", "copies", "solver_cpu")
    rows: dict[str, dict[str, list]] = {m: {k: [] for k in keys} for m in modes}
    try:
        for _ in range(a.repeats):
            for mode in modes:
                sim.reset()
                view.always = mode == "draw"
                browser = None
                if mode == "browser":
                    from warp_rheo.view.browser import HeadlessChromium

                    browser = HeadlessChromium(view.url, size=(800, 600))
                    end = time.monotonic() + 60
                    while not view.control.ints[S.CLIENTS] and time.monotonic() < end:
                        time.sleep(0.1)
                    time.sleep(1.0)  # the page loaded and drawing
                elif mode != "bare":
                    time.sleep(0.2)
                frames0 = int(view.block.ints[S.FRAMES])
                copies0 = view.copies
                cpu0 = _cpu_seconds(view.proc.pid)
                cb = None if mode == "bare" else view.on_chunk
                t0, c0 = time.perf_counter(), time.process_time()
                res = sim.run(a.steps, chunk=a.chunk, callback=cb)
                wall = time.perf_counter() - t0
                rows[mode]["solver_cpu"].append(1e6 * (time.process_time() - c0) / a.steps)
                r = rows[mode]
                r["rate"].append(a.steps / wall)
                r["cpu"].append(100 * (_cpu_seconds(view.proc.pid) - cpu0) / wall)
                r["frames"].append((int(view.block.ints[S.FRAMES]) - frames0) / wall)
                r["copies"].append(view.copies - copies0)
                if browser is not None:
                    browser.close()
                assert res.finite
    finally:
        view.stop()
    out = []
    for mode in modes:
        r = rows[mode]
        paired = [100 * (1 - x / b) for x, b in zip(r["rate"], rows["bare"]["rate"])]
        out.append({"mode": mode, "steps_per_second": statistics.median(r["rate"]), "all": r["rate"],
                    "best_steps_per_second": max(r["rate"]),
                    "slowdown_percent": statistics.median(paired), "slowdown_percent_rounds": paired,
                    "slowdown_percent_best": 100 * (1 - max(r["rate"]) / max(rows["bare"]["rate"])),
                    "frames_per_second": statistics.median(r["frames"]), "copies": r["copies"],
                    "viewer_cpu_percent": statistics.median(r["cpu"]),
                    "solver_cpu_us_per_step": statistics.median(r["solver_cpu"]),
                    "solver_cpu_us_per_step_best": min(r["solver_cpu"])})
    print(f"{Path(a.scene).name} on {a.device}: {a.steps} steps in chunks of {a.chunk}, view at {a.rate:g} Hz, "
          f"{a.repeats} interleaved rounds, viewer in its own process (nice 10)")
    print(f"{'mode':>8} {'steps/s':>9} {'slowdown %':>11} {'best':>7} {'best %':>7} {'frames/s':>9} "
          f"{'viewer cpu %':>13} {'solver cpu us/step':>19} {'(best)':>7}")
    for r in out:
        print(f"{r['mode']:>8} {r['steps_per_second']:9.0f} {r['slowdown_percent']:11.1f} "
              f"{r['best_steps_per_second']:7.0f} {r['slowdown_percent_best']:7.1f} "
              f"{r['frames_per_second']:9.1f} {r['viewer_cpu_percent']:13.1f} {r['solver_cpu_us_per_step']:19.1f} "
              f"{r['solver_cpu_us_per_step_best']:7.1f}")
    write_json(a.out, {"scene": Path(a.scene).name, "device": a.device, "steps": a.steps, "chunk": a.chunk,
                       "rate_hz": a.rate, "repeats": a.repeats, "design": "viewer process (spawn, nice 10), "
                       "shared-memory frames", "results": out, "machine": machine_info(sim.device)})
    print(f"-> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
