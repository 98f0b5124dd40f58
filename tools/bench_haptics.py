"""Benchmark the haptic bridge: device-loop rate, period jitter and force age while the solver runs.

Each configuration runs a realtime session (the bridge process at 1 kHz with the ``sim`` device playing
``press_slide`` stretched to ``--duration``, the solver in this process) and measures, from the bridge's
own per-tick trace:

- rate: executed ticks per second;
- period: time between consecutive tick starts, p50 / p99 / p99.9 / max (and p1), and jitter
  ``|period - 1 ms|`` p50 / p99 / max;
- force age: age of the solver state behind the force the device receives, p50 / p99 / max, and the
  largest age of any non-zero force (the watchdog allows 20 ms).

Configurations (``--configs``):

``idle``              the bridge with a trivial solver (rigid-face mock): the floor of what the loop does.
``solver_realtime``   the Warp solver on the scene (default ``scenes/haptic_poke.toml``: the paper's object,
                      material and texture with the pointer), paced to the wall clock: what a user touches.
``solver_free``       the same solver stepping as fast as it can: one core saturated by the solver.
``solver_free+paper`` as ``solver_free`` plus a second process running the paper experiment
                      (``scenes/paper_sphere_drop.toml``) flat out: both cores loaded.
``solver_free_no_rt`` as ``solver_free`` without SCHED_FIFO and CPU pinning (where not permitted).

Writes JSON (with the machine: platform, CPU model, core count, load) to ``--out`` and prints a table.
Usage: ``python tools/bench_haptics.py [--duration 10] [--configs idle,solver_free] [--out PATH]``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

CONFIGS = ("idle", "solver_realtime", "solver_free", "solver_free+paper", "solver_free_no_rt")


def _machine() -> dict:
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"platform": platform.platform(), "machine": platform.machine(), "cpu_model": model,
            "cpu_count": os.cpu_count(), "python": platform.python_version()}
    try:
        info["cpus_usable"] = len(os.sched_getaffinity(0))
        info["rt_runtime_us"] = int(Path("/proc/sys/kernel/sched_rt_runtime_us").read_text())
    except (OSError, AttributeError, ValueError):
        pass
    try:
        import importlib.metadata as md

        info["warp"] = md.version("warp-lang")
    except Exception:
        pass
    return info


def _paper_load(scene_path: str, seconds: float, rate) -> None:
    """A second process running the paper experiment flat out (load on the other core); ``rate`` gets steps/s."""
    from warp_rheo import Simulator, load_scene

    sim = Simulator(load_scene(scene_path), device="cpu")
    sim.step(1)
    t0 = time.perf_counter()
    steps = 0
    while time.perf_counter() - t0 < seconds:
        sim.step(50)
        steps += 50
        rate.value = steps / (time.perf_counter() - t0)


def _run(config: str, scene, duration: float, scale: float) -> dict:
    from warp_rheo.haptics.mock import MockSolver
    from warp_rheo.haptics.scripts import builtin_script
    from warp_rheo.haptics.session import device_spec, make_workspace, run_session, solver_factory, surface_gap

    script = builtin_script("press_slide", approach=surface_gap(scene) / scale).stretched(duration)
    spec = device_spec("sim", script=script)
    solver = MockSolver if config == "idle" else solver_factory("cpu")
    pacing = "realtime" if config in ("idle", "solver_realtime") else "free"
    rt = not config.endswith("no_rt")
    load = rate = None
    if config.endswith("+paper"):
        ctx = mp.get_context("spawn")
        rate = ctx.Value("d", 0.0)
        load = ctx.Process(target=_paper_load, args=(str(ROOT / "scenes" / "paper_sphere_drop.toml"),
                                                     duration + 30.0, rate), daemon=True)
        load.start()
        time.sleep(3.0)  # let it import Warp and start stepping before the measurement
    load0 = os.getloadavg()[0]
    try:
        res = run_session(scene, spec, duration, make_solver=solver, workspace=make_workspace(scene, scale),
                          pacing=pacing, rt=rt)
    finally:
        if load is not None:
            load.kill()
            load.join(5)
    s = res.summary
    out = {k: s.get(k) for k in ("ticks", "span_s", "rate_hz", "missed_slots", "period_ms", "jitter_ms", "late_us",
                                 "work_us", "force_age_ms", "force_age_nonzero_max_ms", "stale_force_violations",
                                 "watchdog_timeout_ms", "force_max_n", "ticks_clamped", "ticks_rate_limited",
                                 "ticks_watchdog", "ticks_stale", "solver_updates", "solver_steps",
                                 "solver_realtime_factor", "solver_update_hz", "solver_step_ms", "bridge_dead")}
    out["solver_steps_per_s"] = s["solver_steps"] / duration if s.get("solver_steps") else None
    out["pacing"] = pacing
    out["bridge_realtime"] = s["bridge"]["ready"].get("realtime")
    fin = s["bridge"]["final"]
    out["bridge_cpu_share"] = fin.get("cpu_share")
    out["seqlock_retries"] = fin.get("seqlock_retries")
    out["loadavg_1min_before"] = load0
    out["loadavg_1min_after"] = os.getloadavg()[0]
    if rate is not None:
        out["paper_load_steps_per_s"] = rate.value
    p, j = out["period_ms"], out["jitter_ms"]
    out["pass_period_p99_within_0.2ms"] = bool(abs(p["p99"] - 1.0) <= 0.2 and abs(p["p1"] - 1.0) <= 0.2)
    out["pass_no_stale_force"] = out["stale_force_violations"] == 0
    out["pass_rate_1khz"] = bool(abs(out["rate_hz"] - 1000.0) <= 1.0)
    out["pass_jitter_p99_within_0.2ms"] = bool(j["p99"] <= 0.2)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "haptic_poke.toml"))
    ap.add_argument("--duration", type=float, default=10.0, help="[s] per configuration")
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated among {', '.join(CONFIGS)}")
    ap.add_argument("--scale", type=float, default=2.0, help="workspace scale of press_slide")
    ap.add_argument("--out", default=str(ROOT / "tools" / "results" / "bench_haptics.json"))
    args = ap.parse_args(argv)
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    bad = [c for c in configs if c not in CONFIGS]
    if bad or not args.duration > 0:
        print(f"error: unknown config {bad[0]!r} (choose among {', '.join(CONFIGS)})" if bad else
              "error: --duration must be positive", file=sys.stderr)
        return 2
    from warp_rheo import load_scene

    scene = load_scene(args.scene)
    result = {"benchmark": "bench_haptics", "scene": str(args.scene), "duration_s_per_config": args.duration,
              "device_period_ms": 1.0, "machine": _machine(), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "configs": {}}
    for c in configs:
        print(f"running {c} ({args.duration:g} s) ...", flush=True)
        result["configs"][c] = _run(c, scene, args.duration, args.scale)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    m = result["machine"]
    print(f"\n{m['cpu_model']}, {m['cpu_count']} cores, {m['platform']}")
    hdr = (f"{'config':<19}{'rate Hz':>9}{'per p50':>9}{'p99':>7}{'p99.9':>7}{'max':>7}{'jit p99':>8}"
           f"{'missed':>7}{'age p50':>8}{'p99':>7}{'max':>7}{'solver st/s':>12}{'bridge cpu':>11}")
    print(hdr)
    print("-" * len(hdr))
    for c, r in result["configs"].items():
        p, j, a = r["period_ms"], r["jitter_ms"], r["force_age_ms"]
        print(f"{c:<19}{r['rate_hz']:>9.2f}{p['p50']:>9.3f}{p['p99']:>7.3f}{p['p99.9']:>7.3f}{p['max']:>7.2f}"
              f"{j['p99']:>8.3f}{r['missed_slots']:>7d}{a['p50']:>8.3f}{a['p99']:>7.3f}{a['max']:>7.2f}"
              f"{(r['solver_steps_per_s'] or 0):>12.0f}{(r['bridge_cpu_share'] or 0):>10.0%}")
    print("(period, jitter and age in ms; max age is of any force, the watchdog zeroes forces older than "
          f"{next(iter(result['configs'].values()))['watchdog_timeout_ms']:g} ms)")
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
