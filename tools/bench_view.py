"""What the live view costs the solver: steps/s of ``Simulator.run`` with and without the viewer attached.

The paper scene (``scenes/paper_sphere_drop.toml``) run in chunks (the view looks at its requests between chunks),
each configuration alternated with the others ``--repeats`` times, the median kept:

- ``bare``: ``sim.run(steps, chunk=C)``, no callback;
- ``idle``: the sampler's callback attached, nobody watching (a closed browser): one flag test a chunk;
- ``sampler``: the sampler's thread asking for a frame at ``--rate`` Hz (copy, residual deformation, force);
- ``viewer``: the same plus the viser page drawing every frame (``ViewServer(always=True)``: the meshes, spheres,
  arrow, plot and status are built and queued as for a browser), no browser;
- ``budget``: ``viewer`` with the sampler's ``cpu_budget`` (``--budget``, 5 % of a core): it lowers its frame
  rate to keep its thread's CPU time within the budget (``warp-rheo view --cpu-budget``);
- ``browser`` (with ``--browser``): ``viewer`` with a headless chromium connected and rendering (SwiftShader: on a
  machine with few cores the browser's rendering competes with the solver for them).

``slowdown %`` is the median over the rounds of 100 (1 - steps/s / the same round's bare steps/s) (paired, so
that the drift of a shared machine cancels); ``best`` and ``best %`` the fastest run of each mode and its slowdown
against the fastest bare run (the runs least disturbed by other work); the target is within 5 %. ``view cpu %``:
the CPU time of the sampling thread (frames and drawing) per wall second of the run, the share of a core the view
takes (viser's own event-loop thread, which sends the messages, is not counted). Where the machine has no core to
spare for it, this is what the solver loses; with one, only the moments the two threads want Python's GIL
together. Prints a table
and writes JSON with the machine it ran on (default ``tools/results/bench_view.json``)::

    python tools/bench_view.py --steps 2000 --repeats 21 --rate 30
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from warp_rheo import load_scene  # noqa: E402
from warp_rheo.io import machine_info, write_json  # noqa: E402

PAPER = ROOT / "scenes" / "paper_sphere_drop.toml"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default=str(PAPER))
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--chunk", type=int, default=10)
    p.add_argument("--rate", type=float, default=60.0, help="[Hz] frames the view asks for")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--browser", action="store_true", help="also with a headless chromium on the page")
    p.add_argument("--budget", type=float, default=5.0, help="[%% of a core] the view's CPU budget of 'budget'")
    p.add_argument("--out", default=str(ROOT / "tools" / "results" / "bench_view.json"))
    a = p.parse_args(argv)

    from warp_rheo.view.sampler import LiveRun
    from warp_rheo.view.server import ViewServer

    scene = load_scene(a.scene)
    live = LiveRun(scene, device=a.device, chunk=a.chunk, rate=a.rate)
    sim, sampler = live.sim, live.sampler
    view = ViewServer(live=live, port=0, always=False)
    browser = None
    modes = ["bare", "idle", "sampler", "viewer", "budget"] + (["browser"] if a.browser else [])
    sim.run(a.steps, chunk=a.chunk)  # compile and capture
    rates: dict[str, list[float]] = {m: [] for m in modes}
    frames: dict[str, list[int]] = {m: [] for m in modes}
    cpu: dict[str, list[float]] = {m: [] for m in modes}
    try:
        for _ in range(a.repeats):
            for mode in modes:
                sim.reset()
                view.always = mode in ("viewer", "budget")
                sampler.cpu_budget = a.budget / 100.0 if mode == "budget" else None
                drawn0 = view.frames_drawn
                made0 = sampler.frames
                cpu0 = sampler.cpu_seconds
                if mode == "browser" and browser is None:
                    from warp_rheo.view.browser import HeadlessChromium

                    browser = HeadlessChromium(view.url(), size=(800, 600))
                    while view.frames_drawn == drawn0:
                        time.sleep(0.05)
                if mode == "sampler":
                    sampler.on_frame = None
                    sampler.active = lambda: True
                elif mode in ("viewer", "budget", "browser"):
                    sampler.on_frame = view.on_frame
                    sampler.active = view.watching
                if mode in ("sampler", "viewer", "budget", "browser"):
                    sampler.start()
                    time.sleep(0.2)
                cb = None if mode == "bare" else sampler.on_chunk
                t0 = time.perf_counter()
                res = sim.run(a.steps, chunk=a.chunk, callback=cb)
                wall = time.perf_counter() - t0
                sampler.stop()
                rates[mode].append(a.steps / wall)
                cpu[mode].append(100 * (sampler.cpu_seconds - cpu0) / wall)
                frames[mode].append((view.frames_drawn - drawn0) if mode in ("viewer", "budget", "browser")
                                    else sampler.frames - made0)
                assert res.finite
    finally:
        if browser is not None:
            browser.close()
        view.stop()
    rows = []
    for mode in modes:
        r = statistics.median(rates[mode])
        wall = a.steps / r
        # paired: each round's run against the same round's bare run (the machine's drift cancels), median
        paired = [100 * (1 - x / b) for x, b in zip(rates[mode], rates["bare"])]
        best = 100 * (1 - max(rates[mode]) / max(rates["bare"]))  # the runs least disturbed by other work
        rows.append({"mode": mode, "steps_per_second": r, "all": rates[mode], "best_steps_per_second": max(rates[mode]),
                     "slowdown_percent_best": best,
                     "slowdown_percent": statistics.median(paired), "slowdown_percent_rounds": paired,
                     "frames_per_second": statistics.median(frames[mode]) / wall,
                     "view_cpu_percent": statistics.median(cpu[mode])})
    print(f"{Path(a.scene).name} on {a.device}: {a.steps} steps in chunks of {a.chunk}, view at {a.rate:g} Hz, "
          f"median of {a.repeats}")
    print(f"{'mode':>8} {'steps/s':>9} {'slowdown %':>11} {'best':>7} {'best %':>7} {'frames/s':>9} {'view cpu %':>11}")
    for r in rows:
        print(f"{r['mode']:>8} {r['steps_per_second']:9.0f} {r['slowdown_percent']:11.1f} "
              f"{r['best_steps_per_second']:7.0f} {r['slowdown_percent_best']:7.1f} "
              f"{r['frames_per_second']:9.1f} {r['view_cpu_percent']:11.1f}")
    write_json(a.out, {"scene": Path(a.scene).name, "device": a.device, "steps": a.steps, "chunk": a.chunk,
                       "rate_hz": a.rate, "repeats": a.repeats, "results": rows, "machine": machine_info(sim.device)})
    print(f"-> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
