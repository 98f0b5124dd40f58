"""A haptic session: the solver (this process) and the bridge (its own process) running together.

Two clocks:

``realtime`` (default)
    The bridge serves the device at 1 kHz in its own process; the solver runs here, paced to the wall
    clock (it steps ``scene.dt`` at a time, in batches when it falls behind, and sleeps when ahead), and
    exchanges with the bridge only through the lock-free shared block. What a user touches.
``lockstep``
    Deterministic: one process, a virtual clock; every device tick runs the very same
    :class:`~warp_rheo.haptics.bridge.BridgeCore`, then the solver advances to the tick's end. The proxy
    state the next tick uses is stamped one tick old (1 ms), like a solver that keeps up. The same
    inputs give the same trace bit for bit: for tests, papers and regression plots.

Solver pacing in ``realtime``: ``"realtime"`` (sim time follows the wall clock) or ``"free"`` (step as
fast as possible: the heaviest load, for the benchmark).

Failure handling (docs/haptics.md, "Safety stop"). A solver that stops updating: the bridge's
watchdog takes the device force to zero (and back up when it resumes). A **safety stop** ends the
session instead, with ``summary["safety_stop"]`` (reason, message, time, tick, who detected it):

- the solver's world failed (``Simulator.failures()``, ``completed_steps`` short of the steps asked for):
  detected here, right after the step, and passed to the bridge through the ``fault`` cell;
- a frozen world, a non-finite or out-of-workspace proxy, a non-finite, out-of-workspace or jumping
  device pose: detected by the bridge (:mod:`~warp_rheo.haptics.bridge`), which latches and raises
  the ``trip`` cell;
- the bridge process died or stopped beating for ``bridge_timeout``: a silent bridge is killed, and for
  the ``udp`` device this process sends the driver zero-force datagrams (flags stale and safety stop)
  from the bridge's port in its place.

After a stop the solver is stepped no more; the session waits (bounded) until the bridge has ramped
the force to exactly zero, stops it (a final zero force) and returns.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from .bridge import LAYOUT, POSE_ORIENTED, TRACE_COLUMNS, Bridge, BridgeConfig, BridgeCore, Workspace, unpack_peer
from .safety import (
    FAULT_BRIDGE_DEAD,
    FAULT_POSE_JUMP,
    FAULT_POSE_NONFINITE,
    FAULT_POSE_OUTSIDE,
    FAULT_PROXY_NONFINITE,
    FAULT_PROXY_OUTSIDE,
    FAULT_SOLVER_FAILED,
    FAULT_SOLVER_FROZEN,
    FLAG_CLAMPED,
    FLAG_FAULT,
    FLAG_RATE_LIMITED,
    FLAG_STALE,
    FLAG_WATCHDOG,
    SafetyConfig,
    fault_name,
)
from .shm import SharedBlock, TraceRing

__all__ = ["SessionResult", "run_session", "make_workspace", "surface_gap", "untextured_twin", "trace_stats",
           "write_trace_csv", "solver_factory", "SOLVER_COLUMNS", "device_spec"]

SOLVER_COLUMNS = ("wall_t", "sim_time", "steps", "batch", "step_ms", "target_x", "target_y", "target_z",
                  "proxy_x", "proxy_y", "proxy_z", "fvc_x", "fvc_y", "fvc_z", "pose_age_ms", "cut_j", "edges_cut")


@dataclass
class SessionResult:
    """What a session produced.

    Attributes:
        trace: bridge trace, one row per device tick, columns ``TRACE_COLUMNS``, NumPy ``[ticks, ncols]``.
        solver: solver log, one row per solver update, columns ``SOLVER_COLUMNS``.
        summary: statistics and reports (JSON-serialisable); ``summary["safety_stop"]`` is None, or the
            safety stop that ended the session (:func:`run_session`).
        events: ``(wall time [s], message)`` of notable events (bridge death, a safety stop, ...).
    """

    trace: object
    solver: object
    summary: dict
    events: list = field(default_factory=list)
    columns: tuple = TRACE_COLUMNS

    def col(self, name: str):
        return self.trace[:, self.columns.index(name)]

    @property
    def safety_stop(self) -> dict | None:
        return self.summary.get("safety_stop")


def solver_factory(device: str = "cpu"):
    """The real solver: ``warp_rheo.Simulator(scene, device=device)``."""

    def make(scene):
        from warp_rheo import Simulator

        return Simulator(scene, device=device)

    return make


def surface_gap(scene, textured: bool = True) -> float:
    """[m] world distance from the proxy's bottom down to the object's top face (+Y) at rest, right under
    the proxy; with ``textured`` the face is the rendered one, lowered by the height map there (MODEL.md
    5.3: ``h_max (255 - x) / 255``, bilinear, ``uv = (0, 0)`` at the image's bottom-left)."""
    o, p = scene.object, scene.pointer
    if o.mesh is not None or len(scene.objects) > 1:  # any shape: the highest rest point under the proxy
        return p.position[1] - p.radius - _top_under(scene)
    nx, ny, nz = o.points_per_side
    top = o.center[1] + (ny - 1) * o.spacing / 2
    tex = scene.texture
    if textured and tex.enabled and tex.use_height and tex.height_map is not None and "+y" in tex.faces:
        from warp_rheo.textures import load_height_map

        from .mock import _Bilinear

        xmin, zmin = o.center[0] - (nx - 1) * o.spacing / 2, o.center[2] - (nz - 1) * o.spacing / 2
        u = min(max((p.position[0] - xmin) / ((nx - 1) * o.spacing), 0.0), 1.0)
        v = min(max((p.position[2] - zmin) / ((nz - 1) * o.spacing), 0.0), 1.0)
        top -= tex.height_scale * (255.0 - float(_Bilinear(load_height_map(tex.height_map))(u, v))) / 255.0
    return p.position[1] - p.radius - top


def _top_under(scene) -> float:
    """[m] a mesh object's (or several objects') highest rest point within one spacing of the proxy's vertical
    line (the texture's lowering is not taken off: the mesh's uv are its own), else its highest point."""
    import numpy as np

    from warp_rheo.model import object_lattice

    lat = object_lattice(scene)
    p = scene.pointer.position
    near = np.hypot(lat.points[:, 0] - p[0], lat.points[:, 2] - p[2]) <= lat.spacing
    return float(lat.points[near, 1].max() if near.any() else lat.points[:, 1].max())


def untextured_twin(scene):
    """The scene with its texture off and the pointer starting at the same gap above the (now flat) top face,
    so that a scripted press goes equally deep into the face it touches: the comparison run."""
    o, p = scene.object, scene.pointer
    if o.mesh is not None or len(scene.objects) > 1:
        y = _top_under(scene) + p.radius + surface_gap(scene, textured=True)
        return scene.with_overrides({"texture.enabled": False, "pointer.position": [p.position[0], y, p.position[2]]})
    top = o.center[1] + (o.points_per_side[1] - 1) * o.spacing / 2
    y = top + p.radius + surface_gap(scene, textured=True)
    return scene.with_overrides({"texture.enabled": False, "pointer.position": [p.position[0], y, p.position[2]]})


def make_workspace(scene, scale: float, force_scale: float = 1.0) -> Workspace:
    """Device workspace centre at the proxy's initial position (haptic cutting: the blade's centre), ``scale``
    world m per device m."""
    from .cutting import blade_centre, is_blade_scene

    origin = blade_centre(scene) if is_blade_scene(scene) else tuple(scene.pointer.position)
    return Workspace(origin=origin, scale=scale, force_scale=force_scale)


def device_spec(backend: str, *, script=None, replay=None, port=None, period: float = 1e-3, **extra) -> dict:
    """A picklable device spec for the bridge (see :func:`~warp_rheo.haptics.devices.make_device`)."""
    spec = {"backend": backend, "period": period, **extra}
    if backend == "sim":
        spec["script"] = script.to_dict()
    elif backend == "replay":
        spec["path"] = str(replay)
    elif backend == "udp" and port is not None:
        spec["port"] = int(port)
    return spec


def _bridge_config(scene, spec, workspace, safety, period_ns, rt, ticks, trace_capacity=None) -> BridgeConfig:
    import os

    p = scene.pointer
    safety = safety or SafetyConfig(max_force=p.max_force)
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    cpu = cpus[-1] if rt and len(cpus) >= 2 else None
    from .cutting import is_blade_scene

    return BridgeConfig(device=spec, workspace=workspace, coupling_stiffness=p.coupling_stiffness,
                        coupling_damping=p.coupling_damping, safety=safety, period_ns=period_ns, cpu=cpu,
                        rt_priority=80 if rt else None, nice=-20 if rt else 0, lock_memory=rt,
                        trace_capacity=trace_capacity or ticks + 2000, max_ticks=None,
                        tool="blade" if is_blade_scene(scene) else "pointer")


def run_session(scene, spec: dict, duration: float, *, clock: str = "realtime", make_solver=None,
                workspace: Workspace | None = None, safety: SafetyConfig | None = None, pacing: str = "realtime",
                rt: bool = True, period: float = 1e-3, bridge_timeout: float = 0.1, max_batch: int = 20,
                warmup: bool = True, on_event=None, kill_bridge_at: float | None = None,
                bridge_options: dict | None = None, on_ready=None) -> SessionResult:
    """Run the solver and the device loop together for ``duration`` seconds.

    Args:
        scene: a Scene with ``[pointer] enabled = true``, or ``[haptic] tool = "blade"`` (haptic cutting: the
            device moves the blade, :mod:`~warp_rheo.haptics.cutting`).
        spec: device spec (:func:`device_spec`).
        duration: [s] wall time (realtime) or virtual time (lockstep).
        clock: "realtime" or "lockstep" (module docstring).
        make_solver: ``scene -> solver`` (default: the Warp :class:`~warp_rheo.Simulator` on CPU).
        workspace: device-to-world map (default: centre at ``pointer.position``, scale 1).
        safety: limits (default: the scene's ``pointer.max_force``, 2000 N/s, 20 ms watchdog).
        pacing: solver pacing in realtime: "realtime" or "free".
        rt: ask for SCHED_FIFO, a CPU of its own for the bridge and the other CPUs for the solver.
        period: [s] device-loop period.
        bridge_timeout: [s] heartbeat age after which the bridge is declared dead.
        max_batch: most solver steps per update when catching up.
        warmup: step a throwaway solver once first, so kernel compilation does not land in the session.
        on_event: callable(message) for notable events (the CLI prints them).
        kill_bridge_at: [s] test hook: SIGKILL the bridge at this session time.
        bridge_options: fields of :class:`~warp_rheo.haptics.bridge.BridgeConfig` to override
            (e.g. ``{"spin_ns": 500_000}``).
        on_ready: callable(report) once the device is open (report: device, realtime setup).
    """
    if clock not in ("realtime", "lockstep"):
        raise ValueError(f"clock must be 'realtime' or 'lockstep', got {clock!r}")
    if pacing not in ("realtime", "free"):
        raise ValueError(f"pacing must be 'realtime' or 'free', got {pacing!r}")
    if not duration > 0:
        raise ValueError(f"duration must be positive, got {duration!r}")
    make_solver = make_solver or solver_factory("cpu")
    workspace = workspace or make_workspace(scene, 1.0)
    period_ns = int(round(period * 1e9))
    ticks = int(math.ceil(duration / period))
    cfg = _bridge_config(scene, spec, workspace, safety, period_ns, rt and clock == "realtime", ticks)
    if bridge_options:
        cfg = dataclasses.replace(cfg, **bridge_options)
    from .cutting import is_blade_scene

    if warmup:
        w = make_solver(scene)
        if not is_blade_scene(scene):
            w.set_pointer_target(scene.pointer.position, (0.0, 0.0, 0.0))
        w.step(1)
        del w
    sim = make_solver(scene)
    if clock == "lockstep":
        return _run_lockstep(scene, sim, cfg, ticks, on_ready)
    return _run_realtime(scene, sim, cfg, duration, pacing, rt, bridge_timeout, max_batch, on_event, kill_bridge_at,
                         on_ready)


def _blade_tool(scene, cfg: BridgeConfig, sim):
    """Haptic cutting's blade (placed at its scene pose), or None for the pointer."""
    if cfg.tool != "blade":
        return None
    from .cutting import BladeTool

    tool = BladeTool(scene, cfg.workspace)
    tool.place(sim)
    return tool


def _cut_log(blade, sim) -> tuple[float, float]:
    """The solver log's cutting columns: the energy cut in the update [J], the edges broken so far."""
    if blade is None:
        return 0.0, 0.0
    return blade.last_energy, float(sim.edges_broken()[0])


def _cut_summary(blade, sim) -> dict:
    """Haptic cutting's summary entry: the energy cut [J], the edges broken, the window of the force."""
    if blade is None:
        return {}
    return {"cutting": {"energy_cut_j": blade.energy_total, "edges_broken": int(sim.edges_broken()[0]),
                        "window_steps": blade.filter.window}}


def _completed(sim, requested: int) -> int:
    """Steps world 0 has really completed (a failed world stops counting); ``requested`` if the solver
    cannot say."""
    f = getattr(sim, "completed_steps", None)
    return int(f()[0]) if f is not None else int(requested)


def _publish(rec, sim, steps, t_ns, target, tvel, k, c):
    """Publish the proxy state, stamped with ``steps``: the solver's *completed* steps (:func:`_completed`), so
    that a frozen world shows as one to the bridge."""
    pos, vel = sim.pointer_state()
    x = [float(a) for a in pos]
    v = [float(a) for a in vel]
    f = [k * (target[i] - x[i]) - c * (v[i] - tvel[i]) for i in range(3)]
    rec.write(int(steps), t_ns, float(sim.time), *x, *v, *f)
    return x, f


def _solver_failure(sim, done: int, requested: int) -> str:
    fails = getattr(sim, "failures", lambda: [])()
    if fails:
        f = fails[0]
        return (f"the solver's world failed at step {f['step']} ({f['kind']} produced a non-finite or runaway "
                f"value)")
    return f"the solver's world stopped advancing at step {done} of {requested}"


def _fmt3(v) -> str:
    return "(" + ", ".join(f"{float(c):.4g}" for c in v) + ")"


def _describe_trip(code: int, row, cfg: BridgeConfig, device: dict) -> str:
    """One sentence for a safety stop the bridge latched, from its trace row at the trip tick."""
    C = TRACE_COLUMNS.index
    pose = row[[C("dev_x"), C("dev_y"), C("dev_z")]] if row is not None else None
    proxy = row[[C("proxy_x"), C("proxy_y"), C("proxy_z")]] if row is not None else None
    sc = cfg.safety
    ws = sc.workspace if sc.workspace is not None else device.get("workspace_m")
    speed = sc.max_speed if sc.max_speed is not None else device.get("max_speed_m_s")
    at = f" {_fmt3(pose)} m" if pose is not None else ""
    if code == FAULT_SOLVER_FROZEN:
        step = int(row[C("proxy_step")]) if row is not None else -1
        return (f"the solver's world stopped advancing at step {step} while its state kept being published "
                f"(frozen for over {sc.timeout * 1e3:g} ms)")
    if code == FAULT_PROXY_NONFINITE:
        return "the proxy state is not finite (the solver diverged)"
    if code == FAULT_PROXY_OUTSIDE:
        return (f"the proxy left the workspace: at {_fmt3(proxy)} m (world), beyond {sc.proxy_slack:g} x the "
                f"device's +-{ws} m mapped to the world" if proxy is not None else "the proxy left the workspace")
    if code == FAULT_POSE_NONFINITE:
        return f"the device reported a non-finite pose{at}"
    if code == FAULT_POSE_OUTSIDE:
        return f"the device pose{at} lies outside its workspace (+-{ws} m, device frame; --workspace)"
    if code == FAULT_POSE_JUMP:
        return f"the device pose jumped to{at}, faster than the device can move ({speed:g} m/s; --max-speed)"
    if code == FAULT_SOLVER_FAILED:
        return "the solver's world failed"
    return f"safety stop {fault_name(code)}"


def _stop_record(code, t_s, tick, by, message) -> dict:
    return {"reason": fault_name(code), "code": int(code), "message": message, "t_s": round(float(t_s), 6),
            "tick": None if tick is None else int(tick), "detected_by": by}


def _finish_stop(stop: dict | None, rows, cfg: BridgeConfig) -> None:
    """Fill in the trip tick and when the force reached exactly zero for good, from the trace."""
    if stop is None or rows is None or len(rows) == 0:
        return
    import numpy as np

    C = TRACE_COLUMNS.index
    flagged = np.nonzero(rows[:, C("flags")].astype(np.int64) & FLAG_FAULT)[0]
    if len(flagged):
        i = int(flagged[0])
        if stop.get("tick") is None:
            stop["tick"] = int(rows[i, C("tick")])
            stop["t_s"] = round(float(rows[i, C("t")]), 6)
        f = np.abs(rows[i:, [C("fx"), C("fy"), C("fz")]]).sum(axis=1)
        nz = np.nonzero(f > 0)[0]
        j = i + (int(nz[-1]) + 1 if len(nz) else 0)
        if j < len(rows):
            stop["force_zero_tick"] = int(rows[j, C("tick")])
            stop["force_zero_after_ms"] = round(float(rows[j, C("t")] - rows[i, C("t")]) * 1e3, 3)
        stop["force_at_trip_n"] = float(np.linalg.norm(rows[max(i - 1, 0), [C("fx"), C("fy"), C("fz")]]))


def _run_lockstep(scene, sim, cfg: BridgeConfig, ticks: int, on_ready=None) -> SessionResult:
    import numpy as np

    from .devices import make_device

    block = SharedBlock(LAYOUT, create=True)
    trace = TraceRing(TRACE_COLUMNS, ticks + 16, create=True)
    device = make_device(cfg.device)
    device.open()
    if on_ready is not None:
        on_ready({"device": device.describe(), "realtime": {"policy": "lockstep (in-process)"}})
    log = []
    try:
        core = BridgeCore(cfg, block, trace, device, t0_ns=0)
        k, c = cfg.coupling_stiffness, cfg.coupling_damping
        dt_ns = int(round(scene.dt * 1e9))
        period_ns = cfg.period_ns
        blade = _blade_tool(scene, cfg, sim)
        if blade is None:
            target, tvel = list(scene.pointer.position), [0.0, 0.0, 0.0]
            sim.set_pointer_target(target, tvel)
            _publish(block["proxy"], sim, 0, 0, target, tvel, k, c)
        else:
            target, tvel = [float(v) for v in blade.centre], [0.0, 0.0, 0.0]
            blade.publish(block["proxy"], 0, 0, 0.0)
        steps = 0
        stop = None
        zero_since = None
        hold = _zero_hold_ticks(cfg)
        for tick in range(ticks):
            now = tick * period_ns
            core.step(tick, now, period_ns * 1e-9, 0)
            if stop is None and core.safety.fault:
                stop = _stop_record(core.safety.fault, now * 1e-9, core.trip_tick, "bridge", None)
            if stop is not None:  # the solver is stepped no more; ramp to zero, serve zero a while, end
                if core.safety.fault and core.last_force == (0.0, 0.0, 0.0):
                    zero_since = tick if zero_since is None else zero_since
                    if tick >= zero_since + hold:
                        break
                continue
            _, pose = block["pose"].read()
            target, tvel = list(pose[12:15]), list(pose[15:18])
            due = ((tick + 1) * period_ns) // dt_ns
            if blade is None:
                sim.set_pointer_target(target, tvel)
            if due > steps:
                if blade is None:
                    sim.step(due - steps)
                else:
                    blade.drive(sim, target, pose[5:9], int(pose[19]) & POSE_ORIENTED != 0, due - steps)
                n, steps = due - steps, due
                done = _completed(sim, steps)
                if done < steps:  # the world failed: the bridge latches at the next tick
                    block.set_cell("fault", FAULT_SOLVER_FAILED)
                    stop = _stop_record(FAULT_SOLVER_FAILED, now * 1e-9, None, "solver",
                                        _solver_failure(sim, done, steps))
                    continue
                if blade is None:
                    x, f = _publish(block["proxy"], sim, done, now, target, tvel, k, c)
                else:
                    x, f = blade.publish(block["proxy"], done, now, sim.time)
                log.append((now * 1e-9, float(sim.time), steps, n, 0.0, *target, *x, *f, 0.0, *_cut_log(blade, sim)))
        device.write((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), math.inf, core.final_flags())
        rows = trace.snapshot()
        if stop is not None:
            if stop["message"] is None:
                C = TRACE_COLUMNS.index
                hit = rows[rows[:, C("tick")] == stop["tick"]]
                stop["message"] = _describe_trip(stop["code"], hit[0] if len(hit) else None, cfg, device.describe())
            stop["tick"] = core.trip_tick
            _finish_stop(stop, rows, cfg)
    finally:
        device.close()
        trace.close()
        block.close()
    solver = np.array(log, dtype=float).reshape(-1, len(SOLVER_COLUMNS))
    summary = {"clock": "lockstep", "device": device.describe(), "safety_stop": stop, **trace_stats(rows, cfg),
               **_solver_stats(solver), **_cut_summary(blade, sim)}
    events = [(stop["t_s"], f"safety stop ({stop['reason']}): {stop['message']}")] if stop else []
    return SessionResult(rows, solver, summary, events)


def _run_realtime(scene, sim, cfg: BridgeConfig, duration, pacing, rt, bridge_timeout, max_batch, on_event,
                  kill_bridge_at, on_ready=None) -> SessionResult:
    import os

    import numpy as np

    events = []

    def event(t, msg, notify=True):
        events.append((round(t, 4), msg))
        if notify and on_event is not None:
            on_event(msg)

    prev_affinity = None
    if rt and cfg.cpu is not None and hasattr(os, "sched_setaffinity"):
        prev_affinity = os.sched_getaffinity(0)
        others = prev_affinity - {cfg.cpu}
        if others:
            try:
                os.sched_setaffinity(0, others)  # the solver keeps off the bridge's CPU
            except OSError:
                prev_affinity = None
    prev_nice = None
    if rt:
        try:  # the solver outweighs ordinary processes on its CPU (SCHED_OTHER, weight of nice -10)
            prev_nice = os.getpriority(os.PRIO_PROCESS, 0)
            os.setpriority(os.PRIO_PROCESS, 0, min(prev_nice, -10))
        except OSError:
            prev_nice = None
    solver_policy = f"nice {os.getpriority(os.PRIO_PROCESS, 0)}"
    prev_sched = None
    bridge = Bridge(cfg)
    log = []
    blade = None
    dead_at = None
    stop = None
    ready: dict = {}
    final: dict = {}
    gc.collect()
    gc.freeze()  # the solver's long-lived objects leave the collector's generations: shorter pauses
    try:
        ready = bridge.start()
        if on_ready is not None:
            on_ready(ready)
        if rt and pacing == "realtime":
            # a paced solver sleeps most of each millisecond: SCHED_FIFO below the bridge (80) lets it wake on
            # time despite other processes on its CPU; children do not inherit it (SCHED_RESET_ON_FORK)
            try:
                prev_sched = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(10))
                solver_policy = "SCHED_FIFO:10"
            except (OSError, AttributeError):
                prev_sched = None
        k, c = cfg.coupling_stiffness, cfg.coupling_damping
        dt = scene.dt
        clock = time.perf_counter_ns
        blade = _blade_tool(scene, cfg, sim)
        orientation, oriented = (1.0, 0.0, 0.0, 0.0), False
        if blade is None:
            target, tvel = list(scene.pointer.position), [0.0, 0.0, 0.0]
            sim.set_pointer_target(target, tvel)
        else:
            target, tvel = [float(v) for v in blade.centre], [0.0, 0.0, 0.0]
        start = bridge.begin(clock() + 30_000_000)
        proxy = bridge.block["proxy"]
        pose_rec = bridge.block["pose"]
        block = bridge.block

        def publish(steps, t_ns):
            if blade is None:
                return _publish(proxy, sim, steps, t_ns, target, tvel, k, c)
            return blade.publish(proxy, steps, t_ns, sim.time)

        publish(0, clock())
        steps = 0
        end = start + int(duration * 1e9)
        while True:
            now = clock()
            if now >= end:
                break
            t_rel = (now - start) * 1e-9
            if t_rel < 0:  # keep the initial state fresh until tick 0
                publish(0, now)
                time.sleep(min(-t_rel, 0.001))
                continue
            _, pose = pose_rec.read()
            if pose is not None:
                target, tvel = list(pose[12:15]), list(pose[15:18])
                orientation, oriented = pose[5:9], int(pose[19]) & POSE_ORIENTED != 0
                pose_age = (now - pose[1]) * 1e-6
            else:
                pose_age = math.nan
            if kill_bridge_at is not None and t_rel >= kill_bridge_at:
                kill_bridge_at = None
                bridge.kill()
            hb = bridge.heartbeat_age(now)  # inf until the first tick's status
            silent = hb > bridge_timeout if math.isfinite(hb) else t_rel > 1.0
            if silent or not bridge.alive():
                dead_at = t_rel
                why = "exited" if not bridge.alive() else f"was silent for over {bridge_timeout * 1e3:.0f} ms"
                bridge.kill()  # a silent bridge must not come back and push a force
                zeroed = _zero_udp_driver(bridge, cfg)
                msg = f"the bridge process {why}" + (
                    f"; {zeroed} zero-force datagrams sent to the udp driver in its place" if zeroed else "")
                falcon = _zero_falcon(cfg)
                msg += f"; {falcon}" if falcon else ""
                stop = _stop_record(FAULT_BRIDGE_DEAD, t_rel, None, "session", msg)
                stop["zero_datagrams_sent"] = zeroed
                break
            trip = block.cell("trip")
            if trip:  # the bridge latched a safety stop: step no more, let it ramp the force to zero
                stop = _stop_record(trip, block.cell("trip_tick") * cfg.period_ns * 1e-9, block.cell("trip_tick"),
                                    "bridge", None)
                _wind_down(bridge, cfg)
                break
            if pacing == "free":
                n = 1
            else:
                due = int(t_rel / dt) + 1
                n = due - steps
                if n <= 0:
                    time.sleep(max(0.0, (steps * dt - t_rel)))
                    continue
                if n > max_batch:  # behind real time: catch up in batches, and let other processes breathe
                    n = max_batch
                    time.sleep(2e-5)
            if blade is None:
                sim.set_pointer_target(target, tvel)
            s0 = clock()
            if blade is None:
                sim.step(n)
            else:  # one set_blade a solver step, the pose moving linearly over the batch
                blade.drive(sim, target, orientation, oriented, n)
            s1 = clock()
            steps += n
            done = _completed(sim, steps)
            if done < steps:  # the world failed (the watchdog froze it): tell the bridge, publish no more
                block.set_cell("fault", FAULT_SOLVER_FAILED)
                stop = _stop_record(FAULT_SOLVER_FAILED, t_rel, None, "solver", _solver_failure(sim, done, steps))
                _wind_down(bridge, cfg)
                break
            x, f = publish(done, clock())
            log.append((t_rel, float(sim.time), steps, n, (s1 - s0) * 1e-6, *target, *x, *f, pose_age,
                        *_cut_log(blade, sim)))
        final = bridge.stop()
        rows = bridge.trace.snapshot()
    finally:
        bridge.close()
        gc.unfreeze()
        if prev_sched is not None:
            try:
                os.sched_setscheduler(0, prev_sched[0], prev_sched[1])
            except OSError:
                pass
        if prev_nice is not None:
            try:
                os.setpriority(os.PRIO_PROCESS, 0, prev_nice)
            except OSError:
                pass
        if prev_affinity is not None:
            try:
                os.sched_setaffinity(0, prev_affinity)
            except OSError:
                pass
    solver = np.array(log, dtype=float).reshape(-1, len(SOLVER_COLUMNS))
    if stop is None and final.get("safety_stop"):  # latched in the session's last moments
        fs = final["safety_stop"]
        stop = _stop_record(fs["code"], (fs.get("tick") or 0) * cfg.period_ns * 1e-9, fs.get("tick"), "bridge", None)
    if stop is not None:
        if stop["message"] is None:
            C = TRACE_COLUMNS.index
            hit = rows[rows[:, C("tick")] == stop["tick"]] if len(rows) else rows
            stop["message"] = _describe_trip(stop["code"], hit[0] if len(hit) else None, cfg,
                                             ready.get("device", {}))
        if stop["code"] != FAULT_BRIDGE_DEAD:
            if stop["tick"] is None and final.get("safety_stop"):
                stop["tick"] = final["safety_stop"].get("tick")
            _finish_stop(stop, rows, cfg)
        event(stop["t_s"], f"safety stop ({stop['reason']}): {stop['message']}", notify=False)
    summary = {"clock": "realtime", "pacing": pacing, "duration_s": duration, "solver_policy": solver_policy,
               "bridge": {"ready": ready, "final": final}, "bridge_dead": dead_at is not None,
               "bridge_dead_at_s": dead_at, "safety_stop": stop, **trace_stats(rows, cfg), **_solver_stats(solver),
               **_cut_summary(blade, sim)}
    return SessionResult(rows, solver, summary, events)


def _zero_hold_ticks(cfg: BridgeConfig) -> int:
    """Ticks of exactly zero force served after a safety stop's ramp, before the session ends: one watchdog
    timeout (at least 3)."""
    return max(3, int(math.ceil(cfg.safety.timeout * 1e9 / cfg.period_ns)))


def _wind_down(bridge: Bridge, cfg: BridgeConfig, limit: float | None = None) -> bool:
    """After a safety stop: wait until the bridge has latched and sends exactly zero, for
    :func:`_zero_hold_ticks`. Bounded by ``limit`` [s] (default ten watchdog timeouts, at least 0.5 s);
    returns whether it got there."""
    limit = limit if limit is not None else max(0.5, 10 * cfg.safety.timeout)
    hold = _zero_hold_ticks(cfg)
    end = time.perf_counter() + limit
    status = bridge.block["status"]
    zero_since = None
    while time.perf_counter() < end and bridge.alive():
        _, st = status.read()
        if st is not None and bridge.block.cell("trip") and int(st[10]) & FLAG_FAULT:
            if st[2] == 0.0 and st[3] == 0.0 and st[4] == 0.0:
                zero_since = st[0] if zero_since is None else zero_since
                if st[0] >= zero_since + hold:
                    return True
        time.sleep(0.001)
    return False


def _zero_falcon(cfg: BridgeConfig) -> str | None:
    """The bridge is dead: open the Falcon from this process and command zero force (best effort; untested on
    hardware). Returns what happened, or None for other devices."""
    if cfg.device.get("backend") != "falcon":
        return None
    try:
        from .devices import make_device

        dev = make_device(cfg.device)
        dev.open()
        try:
            dev.write((0.0, 0.0, 0.0))
        finally:
            dev.close()
        return "zero force commanded to the Falcon from the solver process"
    except Exception as e:  # whatever the SDK raises: say so, never mask the stop
        return f"the Falcon could not be reached to zero it ({type(e).__name__}: {e}); its own firmware must"


def _zero_udp_driver(bridge: Bridge, cfg: BridgeConfig, count: int = 5) -> int:
    """The bridge is dead: send the udp driver (if it ever sent a pose) ``count`` zero-force datagrams with
    flags stale and safety stop, from the bridge's own port where it is free. Returns how many were sent."""
    if cfg.device.get("backend") != "udp":
        return 0
    import socket

    from . import udp

    try:
        peer = unpack_peer(bridge.block.cell("peer"))
    except (OSError, ValueError):
        peer = None
    if peer is None:
        return 0
    _, st = bridge.block["status"].read()
    seq = int(st[0]) + 1 if st is not None else 0
    port = bridge.ready_report.get("device", {}).get("port", 0)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    try:
        try:
            sock.bind(("127.0.0.1", int(port)))
        except OSError:
            sock.bind(("127.0.0.1", 0))
        for i in range(count):
            pkt = udp.pack_force(seq + i, 0, time.perf_counter_ns() // 1000, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                 0xFFFFFFFF, FLAG_STALE | FLAG_FAULT)
            try:
                sock.sendto(pkt, peer)
                sent += 1
            except OSError:
                pass
            time.sleep(0.001)
    finally:
        sock.close()
    return sent


def _pct(a, qs):
    import numpy as np

    if len(a) == 0:
        return {f"p{q:g}": None for q in qs}
    return {f"p{q:g}": float(np.percentile(a, q)) for q in qs}


def trace_stats(rows, cfg: BridgeConfig | None = None, skip_s: float = 0.0) -> dict:
    """Loop rate, period and jitter, wake-up lateness, force age, safety activity of a bridge trace."""
    import numpy as np

    C = TRACE_COLUMNS.index
    if len(rows) < 2:
        return {"ticks": int(len(rows))}
    rows = rows[rows[:, C("t")] >= skip_s] if skip_s else rows
    t, tick = rows[:, C("t")], rows[:, C("tick")]
    period_ms = np.diff(t) * 1e3
    nominal = (cfg.period_ns * 1e-6) if cfg else 1.0
    jitter = np.abs(period_ms - nominal)
    age = rows[:, C("force_age_ms")]
    f = np.linalg.norm(rows[:, [C("fx"), C("fy"), C("fz")]], axis=1)
    flags = rows[:, C("flags")].astype(np.int64)
    finite = np.isfinite(age)
    nonzero = f > 0
    timeout_ms = (cfg.safety.timeout * 1e3) if cfg else 20.0
    out = {
        "ticks": int(len(rows)),
        "span_s": float(t[-1] - t[0]),
        "rate_hz": float((len(rows) - 1) / (t[-1] - t[0])) if t[-1] > t[0] else None,
        "missed_slots": int(np.sum(np.diff(tick) - 1)),
        "period_ms": {**_pct(period_ms, (0.1, 1, 50, 99, 99.9)), "min": float(period_ms.min()),
                      "max": float(period_ms.max()), "mean": float(period_ms.mean())},
        "jitter_ms": {**_pct(jitter, (50, 99, 99.9)), "max": float(jitter.max())},
        "late_us": {**_pct(rows[:, C("late_us")], (50, 99)), "max": float(rows[:, C("late_us")].max())},
        "work_us": {**_pct(rows[:, C("work_us")], (50, 99)), "max": float(rows[:, C("work_us")].max())},
        "force_age_ms": {**_pct(age[finite], (50, 99, 99.9)),
                         "max": float(age[finite].max()) if finite.any() else None},
        "force_age_nonzero_max_ms": float(age[nonzero].max()) if nonzero.any() else None,
        "watchdog_timeout_ms": timeout_ms,
        "stale_force_violations": int(np.sum(nonzero & ~(age <= timeout_ms))),
        "force_max_n": float(f.max()),
        "ticks_clamped": int(np.sum(flags & FLAG_CLAMPED > 0)),
        "ticks_rate_limited": int(np.sum(flags & FLAG_RATE_LIMITED > 0)),
        "ticks_watchdog": int(np.sum(flags & FLAG_WATCHDOG > 0)),
        "ticks_stale": int(np.sum(flags & FLAG_STALE > 0)),
    }
    return out


def _solver_stats(solver) -> dict:
    import numpy as np

    if len(solver) == 0:
        return {"solver_updates": 0}
    wall = solver[-1, 0] - solver[0, 0]
    return {"solver_updates": int(len(solver)), "solver_steps": int(solver[-1, 2]),
            "solver_sim_time_s": float(solver[-1, 1]),
            "solver_realtime_factor": float(solver[-1, 1] / solver[-1, 0]) if solver[-1, 0] > 0 else None,
            "solver_update_hz": float((len(solver) - 1) / wall) if wall > 0 else None,
            "solver_step_ms": _pct(solver[:, 4] / np.maximum(solver[:, 3], 1), (50, 99))}


def write_trace_csv(path, rows, columns=TRACE_COLUMNS) -> None:
    """Write a trace as CSV with a header line (``inf`` for a force age with no solver state yet)."""
    import numpy as np

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, delimiter=",", header=",".join(columns), comments="", fmt="%.9g")
