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
                                 "solver_realtime_factor", "solver_update_hz", "solver_step_ms", "bridge_dead",
                                 "safety_stop")}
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
    out["pass_no_safety_stop"] = out["safety_stop"] is None
    out["pass_rate_1khz"] = bool(abs(out["rate_hz"] - 1000.0) <= 1.0)
    out["pass_jitter_p99_within_0.2ms"] = bool(j["p99"] <= 0.2)
    return out


# ---- --safety: issue 15's triggers, end to end through `warp-rheo haptic` ---------------------------------
SAFETY_SCENARIOS = ("stiff_sim", "stiff_sim_no_force", "udp_absurd", "bridge_death_sim", "bridge_death_udp")
#: [m, device] how far the udp scenarios press beyond the rendered face at rest: the soft object sags under its
#: own weight and the 50 g proxy chatters on it, so the force is a few newtons on average, up to the 9 N clamp
PRESS = 0.024


class _Collector:
    """A udp driver thread: sends ``pose(t)`` every ms, records every force datagram (time, seq, |F|, flags)."""

    def __init__(self, pose):
        import threading

        self.pose = pose
        self.port = None
        self.got = []
        self.t0 = None
        self._ready = threading.Event()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def connect(self, port: int) -> None:
        self.port = port
        self._ready.set()

    def _run(self) -> None:
        import math

        from warp_rheo.haptics import udp

        if not self._ready.wait(120):
            return
        with udp.UdpDriver(self.port) as drv:
            self.t0 = nxt = time.perf_counter()
            while not self._done.is_set():
                t = time.perf_counter() - self.t0
                p = self.pose(t)
                if p is not None:
                    drv.send_pose(p)
                while True:
                    try:
                        data = drv.sock.recv(256)
                    except (BlockingIOError, InterruptedError):
                        break
                    except ConnectionRefusedError:
                        continue
                    f = udp.unpack_force(data)
                    if f is not None:
                        self.got.append((t, f[0], math.sqrt(sum(c * c for c in f[3])), f[6]))
                nxt += 1e-3
                time.sleep(max(0.0, nxt - time.perf_counter()))

    def finish(self) -> list:
        time.sleep(0.1)
        self._done.set()
        self._thread.join(5.0)
        return self.got


def _haptic_cli(checkout: Path, args: list, on_line=None, timeout: float = 120.0) -> dict:
    """Run ``python -m warp_rheo haptic ARGS`` of ``checkout``; ``on_line(line, t)`` sees each stdout line."""
    import subprocess
    import threading

    env = {**os.environ, "PYTHONPATH": str(checkout)}
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "warp_rheo", "haptic", *args], cwd=checkout, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    err: list = []
    reader = threading.Thread(target=lambda: err.extend(proc.stderr), daemon=True)
    reader.start()
    for line in proc.stdout:
        if on_line is not None:
            on_line(line, time.perf_counter() - t0)
    try:
        proc.wait(timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(5.0)
    lines = [ln.rstrip() for ln in err if ln.strip() and not ln.startswith("Warp ")]
    return {"exit_code": proc.returncode, "wall_s": round(time.perf_counter() - t0, 2), "stderr": lines}


def _trace_facts(out: Path, t_event: float | None = None) -> dict:
    import numpy as np

    from warp_rheo.haptics.bridge import TRACE_COLUMNS

    path = out / "haptic_trace.csv"
    if not path.is_file():
        return {}
    with path.open() as f:
        header = f.readline().strip().split(",")
    rows = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    C = header.index
    f = np.linalg.norm(rows[:, [C("fx"), C("fy"), C("fz")]], axis=1)
    t = rows[:, C("t")]
    nz = np.nonzero(f > 0)[0]
    facts = {"trace_s": round(float(t[-1]), 3), "ticks_at_max_force": int(np.sum(f >= 8.9)),
             "s_at_max_force": round(float(np.sum(f >= 8.9)) * 1e-3, 3),
             "last_nonzero_force_s": round(float(t[nz[-1]]), 3) if len(nz) else None,
             "final_force_n": round(float(f[-1]), 3),
             "columns_match": tuple(header) == TRACE_COLUMNS}
    sim_t = rows[:, C("sim_time")]
    frozen = np.nonzero(sim_t >= np.nanmax(sim_t))[0]
    facts["solver_sim_time_s"] = round(float(np.nanmax(sim_t)), 3)
    facts["solver_stopped_at_s"] = round(float(t[frozen[0]]), 3) if len(frozen) else None
    if t_event is not None:
        after = t >= t_event
        facts["max_force_after_event_n"] = round(float(f[after].max()), 3) if after.any() else None
    return facts


def _summary_stop(out: Path):
    p = out / "haptic_summary.json"
    if not p.is_file():
        return None
    s = json.loads(p.read_text())
    return s.get("safety_stop", "absent (no such entry)"), {k: {"solver_sim_time_s": r.get("solver_sim_time_s"),
                                                               "ticks": r.get("ticks")}
                                                           for k, r in s.get("runs", {}).items()}


def _datagram_facts(got: list, t_event: float) -> dict:
    if not got:
        return {"datagrams": 0}
    after = [g for g in got if g[0] >= t_event]
    nz = [g for g in after if g[2] > 0]
    last = got[-1]
    return {"datagrams": len(got), "max_force_after_event_n": round(max((g[2] for g in after), default=0.0), 3),
            "nonzero_after_event_s": round(nz[-1][0] - t_event, 3) if nz else 0.0,
            "last_datagram_force_n": round(last[2], 3), "last_datagram_flags": int(last[3]),
            "zero_datagrams_at_end": next((i for i, g in enumerate(reversed(got)) if g[2] > 0), len(got))}


def _kill_bridge_after(delay: float):
    """on_line hook: SIGKILL the bridge process (its pid is on the CLI's 'bridge pid N' line) ``delay`` s later."""
    import re
    import signal
    import threading

    state = {"killed_at": None}

    def on_line(line, t):
        m = re.match(r".*bridge pid (\d+)", line)
        if m and state["killed_at"] is None:
            pid = int(m.group(1))

            def kill():
                time.sleep(delay)
                try:
                    os.kill(pid, signal.SIGKILL)
                    state["killed_at"] = time.perf_counter()
                except ProcessLookupError:
                    pass
            threading.Thread(target=kill, daemon=True).start()

    return on_line, state


def run_safety(checkout: Path, scenarios, out_root: Path) -> dict:
    """Issue 15's triggers against ``checkout`` (this one, or another, for a before/after)."""
    import re

    from warp_rheo import load_scene
    from warp_rheo.haptics.session import surface_gap

    scene_path = "scenes/haptic_poke.toml"
    gap = surface_gap(load_scene(checkout / scene_path)) / 2.0  # [m] device, at press_slide's scale 2
    lines: list = []
    _haptic_cli(checkout, ["--help"], lambda line, t: lines.append(line))
    has_force = any("--force" in ln for ln in lines)  # a checkout from before issue 15 has no --force
    res: dict = {}
    for name in scenarios:
        out = out_root / name
        base = [scene_path, "--out", str(out), "--no-rt"]
        print(f"  {name} ...", flush=True)
        if name in ("stiff_sim", "stiff_sim_no_force"):
            args = base + ["--set", "pointer.coupling_stiffness=1e7", "--duration", "3", "--no-compare"]
            if name == "stiff_sim" and has_force:
                args.append("--force")
            r = _haptic_cli(checkout, args)
            r.update(_trace_facts(out) if r["exit_code"] != 2 else {})
        elif name == "udp_absurd":  # a press; at 1 s three poses at y = -1e6 m; then the press again
            y = -(gap + PRESS)

            def pose(t, y=y):
                if 1.0 <= t < 1.003:
                    return (0.0, -1e6, 0.0)
                return (0.0, y * min(t / 0.3, 1.0), 0.0)

            drv = _Collector(pose)

            def on_line(line, t, drv=drv):
                m = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
                if m:
                    drv.connect(int(m.group(1)))
            r = _haptic_cli(checkout, base + ["--device-backend", "udp", "--udp-port", "0", "--duration", "6"],
                            on_line)
            got = drv.finish()
            r.update(_datagram_facts(got, 1.0))
            before = [g[2] for g in got if 0.6 <= g[0] < 1.0]
            r["force_before_event_n"] = round(sum(before) / len(before), 3) if before else None
        elif name == "bridge_death_sim":
            on_line, state = _kill_bridge_after(1.0)
            r = _haptic_cli(checkout, base + ["--script", "press_hold", "--duration", "3"], on_line)
            r["untextured_twin_ran"] = (out / "haptic_trace_untextured.csv").is_file()
            r.update(_trace_facts(out))
        elif name == "bridge_death_udp":  # a press, the bridge killed 1 s into it
            y = -(gap + PRESS)
            drv = _Collector(lambda t, y=y: (0.0, y * min(t / 0.3, 1.0), 0.0))
            on_kill, state = _kill_bridge_after(1.0)

            def on_line(line, t, drv=drv, on_kill=on_kill):
                m = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
                if m:
                    drv.connect(int(m.group(1)))
                on_kill(line, t)
            r = _haptic_cli(checkout, base + ["--device-backend", "udp", "--udp-port", "0", "--duration", "4"],
                            on_line)
            got = drv.finish()
            t_kill = (state["killed_at"] - drv.t0) if state["killed_at"] and drv.t0 else None
            r.update(_datagram_facts(got, t_kill) if t_kill is not None else {"datagrams": len(got)})
            r["killed_at_driver_s"] = round(t_kill, 3) if t_kill is not None else None
            before = [g[2] for g in got if 0.6 <= g[0] < (t_kill or 1.0)]
            r["force_before_event_n"] = round(sum(before) / len(before), 3) if before else None
        else:
            raise ValueError(name)
        stop = _summary_stop(out)
        r["summary_safety_stop"], r["runs"] = stop if stop else (None, None)
        res[name] = r
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "haptic_poke.toml"))
    ap.add_argument("--duration", type=float, default=10.0, help="[s] per configuration")
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated among {', '.join(CONFIGS)}")
    ap.add_argument("--scale", type=float, default=2.0, help="workspace scale of press_slide")
    ap.add_argument("--out", default=None, help="JSON path (default tools/results/bench_haptics.json, with "
                                                "--safety tools/results/haptics_safety.json)")
    ap.add_argument("--safety", action="store_true",
                    help="instead: issue 15's safety triggers through `warp-rheo haptic` (stiff coupling, absurd udp "
                         "poses, a killed bridge), reporting the force the device got, the exit code and the summary")
    ap.add_argument("--checkout", default=str(ROOT), help="--safety: the checkout whose `warp-rheo haptic` to run "
                                                          "(another one for a before/after)")
    ap.add_argument("--scenarios", default=",".join(SAFETY_SCENARIOS), help="--safety: comma-separated")
    args = ap.parse_args(argv)
    if args.safety:
        import tempfile

        names = [c.strip() for c in args.scenarios.split(",") if c.strip()]
        with tempfile.TemporaryDirectory() as tmp:
            print(f"safety scenarios on {args.checkout}:", flush=True)
            res = run_safety(Path(args.checkout).resolve(), names, Path(tmp))
        out = Path(args.out or ROOT / "tools" / "results" / "haptics_safety.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"benchmark": "bench_haptics --safety", "checkout": str(args.checkout),
                                   "machine": _machine(), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                   "scenarios": res}, indent=2, default=str) + "\n")
        print(json.dumps(res, indent=1, default=str))
        print(f"-> {out}")
        return 0
    args.out = args.out or str(ROOT / "tools" / "results" / "bench_haptics.json")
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
