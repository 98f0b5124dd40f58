"""The bridge: a thin device-loop process serving the haptic device at 1 kHz, whatever the solver does.

Process model. The solver runs in the caller's process; the bridge is a child process started with
the **spawn** start method, deliberately: ``fork`` after Warp has initialised (LLVM JIT threads, a CUDA
context) is unsafe, and a forked child would inherit the solver's whole heap, whose copy-on-write page
faults and garbage collection would land in the 1 kHz loop. A spawned bridge imports only the standard
library, NumPy and this package, and allocates nothing per tick.

Exchange (:mod:`warp_rheo.haptics.shm`): one shared block holds three seqlock records, each with one
writer, each stamped with a sequence number (its version) and a ``perf_counter_ns`` time:

==========  ========  =====================================================================
record      writer    payload
==========  ========  =====================================================================
``pose``    bridge    latest device pose (position, orientation, velocity; device frame) and its
                      world-space coupling target (position, velocity), buttons, flags
``proxy``   solver    latest proxy state (position, velocity), the solver's own ``F_vc``, sim time
``status``  bridge    force sent (device and world frame), its age, watchdog gain, flags, the
                      number of missed ticks; its time stamp is the bridge's heartbeat
==========  ========  =====================================================================

plus plain cells ``stop`` and ``fault`` (solver -> bridge: a safety stop the solver side detected),
``state``, ``start_ns``, ``trip`` and ``trip_tick`` (bridge: the latched safety stop and its tick) and
``peer`` (bridge: the UDP driver's port, so that the solver side can zero it if the bridge dies). Nobody
waits: a reader that catches a write in progress retries a few times and otherwise keeps its last
snapshot.

Each tick (``BridgeCore.step``): read the device; publish its pose; read the latest proxy state;
**recompute** the virtual-coupling force from that proxy state and the *current* device pose
(MODEL.md 5: ``F_vc = k_vc (x_dev - x_proxy) - c_vc (v_proxy - v_dev)``; the device gets ``-F_vc``),
so between solver updates the device feels its own motion against the proxy, never a stale constant;
make it safe (:mod:`~warp_rheo.haptics.safety`: watchdog, clamp, slew limit); send it; publish the
status; append a trace row.

Safety stop: each tick also checks the device pose (finite, inside the device's workspace, no jump
faster than the device can move), the proxy (finite, inside ``proxy_slack`` times the workspace mapped
to the world), that the solver's step keeps advancing while it publishes (a frozen world), and the
solver's ``fault`` cell. The first failure latches (:meth:`~warp_rheo.haptics.safety.ForceSafety.trip`):
the force ramps to zero within the timeout and stays zero, every later force carries ``FLAG_FAULT``,
the target the solver sees is held at the last good pose, and the ``trip`` cell tells the solver side,
which ends the session. The force age is measured from the publish time of the first proxy state of
the current solver step, so a solver that republishes a frozen state with fresh time stamps is seen
ageing like a dead one.

Timing: absolute deadlines ``start + k * period`` on ``perf_counter_ns``; sleep until ``spin`` before
the deadline (0.6 ms under SCHED_FIFO, 0.15 ms without), then spin. A tick more than half a period
late skips to the next slot (the skipped tick numbers are never used; a device wants the current
force, not a burst of old ones), so tick ``k`` always belongs to the time ``start + k * period`` and
the sim device's pose stays a function of the tick. The
process asks for ``SCHED_FIFO`` and a CPU of its own, zero timer slack and locked memory, and falls
back gracefully (``nice -20``, then nothing) where not permitted; it disables the garbage collector
in the loop. If the parent dies, the bridge zeroes the force and exits.
"""

from __future__ import annotations

import ctypes
import gc
import math
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field

from .safety import FAULT_SOLVER_FROZEN, FLAG_FAULT, FLAG_NO_SOLVER, FLAG_STALE, ForceSafety, PoseGuard, SafetyConfig
from .shm import SharedBlock, TraceRing, check_platform

__all__ = ["Workspace", "BridgeConfig", "BridgeCore", "Bridge", "BridgeError", "LAYOUT", "TRACE_COLUMNS",
           "POSE_FIELDS", "PROXY_FIELDS", "STATUS_FIELDS", "STATE_NEW", "STATE_READY", "STATE_RUNNING",
           "STATE_STOPPED", "STATE_ERROR", "setup_realtime"]

POSE_FIELDS = ("tick", "t_ns", "dev_x", "dev_y", "dev_z", "dev_qw", "dev_qx", "dev_qy", "dev_qz",
               "dev_vx", "dev_vy", "dev_vz", "target_x", "target_y", "target_z", "target_vx", "target_vy",
               "target_vz", "buttons", "flags")
PROXY_FIELDS = ("step", "t_ns", "sim_time", "proxy_x", "proxy_y", "proxy_z", "proxy_vx", "proxy_vy", "proxy_vz",
                "fvc_x", "fvc_y", "fvc_z")
STATUS_FIELDS = ("tick", "t_ns", "fx", "fy", "fz", "fwx", "fwy", "fwz", "age_ns", "gain", "flags", "missed",
                 "proxy_version")
LAYOUT = {
    "stop": None,  # solver -> bridge: 1 = stop
    "state": None,  # bridge: STATE_*
    "start_ns": None,  # solver -> bridge: perf_counter_ns of tick 0 (0 = not yet)
    "fault": None,  # solver -> bridge: FAULT_* code of a safety stop detected by the solver side (0 = none)
    "trip": None,  # bridge: FAULT_* code of the latched safety stop (0 = none)
    "trip_tick": None,  # bridge: the tick it latched at
    "peer": None,  # bridge: UDP driver address, (IPv4 as u32) << 16 | port (0 = none)
    "pose": ("qq3d4d3d3d3dqq", POSE_FIELDS),
    "proxy": ("qqd3d3d3d", PROXY_FIELDS),
    "status": ("qq3d3dqdqqq", STATUS_FIELDS),
}
POSE_CONNECTED = 1  # pose flag: the device delivers poses
POSE_ORIENTED = 2  # pose flag: the orientation is measured (6-DOF)

#: Columns of the bridge's trace (one row per device tick) and of ``haptic_trace.csv``.
TRACE_COLUMNS = (
    "t",  # [s] tick start since the session's start
    "tick",  # tick number (missed slots are skipped)
    "period_ms",  # [ms] since the previous executed tick
    "late_us",  # [us] wake-up after the deadline
    "dev_x", "dev_y", "dev_z",  # [m] device pose, device frame
    "dev_qw", "dev_qx", "dev_qy", "dev_qz",  # orientation (6-DOF; identity for 3-DOF)
    "dev_vx", "dev_vy", "dev_vz",  # [m/s] device frame
    "target_x", "target_y", "target_z",  # [m] world-space coupling target (device pose mapped)
    "proxy_x", "proxy_y", "proxy_z",  # [m] latest proxy centre the force used (world)
    "raw_fx", "raw_fy", "raw_fz",  # [N] -F_vc in the device frame, before safety
    "fx", "fy", "fz",  # [N] force sent to the device (device frame)
    "force_age_ms",  # [ms] age of the proxy state behind the force (inf: none yet)
    "wd_gain",  # watchdog gain in [0, 1]
    "flags",  # safety FLAG_* bits
    "proxy_step",  # solver step of the proxy state used
    "sim_time",  # [s] solver time of that proxy state
    "work_us",  # [us] compute time of this tick
    "buttons",
    "fault",  # FAULT_* code of the latched safety stop (0: none; FLAG_FAULT is set from then on)
)

STATE_NEW, STATE_READY, STATE_RUNNING, STATE_STOPPED, STATE_ERROR = 0, 1, 2, 3, 4


class BridgeError(RuntimeError):
    """The bridge could not start or failed; the message says why in one line."""


@dataclass(frozen=True)
class Workspace:
    """Map from device space to the world: ``x_world = origin + scale * R x_device``.

    Attributes:
        origin: [m] world point of the device's workspace centre (normally ``pointer.position``).
        scale: world metres per device metre (a Falcon's workspace is about 0.1 m).
        rotation: R, row-major 3x3, device axes to world axes (identity: device x right, y up, z toward
            the user are the world's +X, +Y, +Z).
        force_scale: device newtons per world newton (1: the device feels the coupling force itself).
    """

    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    scale: float = 1.0
    rotation: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    force_scale: float = 1.0

    def __post_init__(self):
        if not (self.scale > 0 and math.isfinite(self.scale)):
            raise ValueError(f"workspace scale must be positive, got {self.scale!r}")
        if len(self.rotation) != 9:
            raise ValueError("workspace rotation must have 9 entries (row-major 3x3)")

    def to_world(self, p):
        R, s, o = self.rotation, self.scale, self.origin
        return tuple(o[i] + s * (R[3 * i] * p[0] + R[3 * i + 1] * p[1] + R[3 * i + 2] * p[2]) for i in range(3))

    def to_device(self, x):
        R, s, o = self.rotation, self.scale, self.origin
        d = [(x[i] - o[i]) / s for i in range(3)]
        return tuple(R[i] * d[0] + R[3 + i] * d[1] + R[6 + i] * d[2] for i in range(3))


@dataclass(frozen=True)
class BridgeConfig:
    """Everything the bridge process needs (picklable).

    Attributes:
        device: device spec for :func:`~warp_rheo.haptics.devices.make_device`.
        workspace: device-to-world map.
        coupling_stiffness: k_vc [N/m] (scene ``pointer.coupling_stiffness``).
        coupling_damping: c_vc [N s/m] (scene ``pointer.coupling_damping``).
        safety: clamp, slew limit, watchdog.
        period_ns: device-loop period [ns] (1 kHz).
        spin_ns: how long before a deadline the loop stops sleeping and spins [ns], under SCHED_FIFO (long
            enough for the tail of the sleep overshoot).
        spin_ns_normal: the same without SCHED_FIFO: shorter, since a task that spins much is penalised by
            the fair scheduler (measured on 2 loaded cores: 977 Hz at 150 us against 832 Hz at 600 us).
        cpu: CPU to pin the loop to (None: leave the affinity alone).
        rt_priority: SCHED_FIFO priority (None or 0: do not ask for real-time scheduling).
        nice: fallback niceness if SCHED_FIFO is refused.
        lock_memory: mlockall(), so the loop never page-faults.
        trace_capacity: rows kept in the trace ring (older rows are overwritten).
        max_ticks: stop by itself after this many tick slots (None: until told to stop).
        velocity_cutoff_hz: low-pass of the differentiated device velocity (devices without one).
        start_timeout: [s] how long to wait for the start signal before giving up.
        tool: "pointer" (the device gets ``-F_vc``, recomputed every tick from the proxy state and the current
            device pose) or "blade" (haptic cutting, :mod:`~warp_rheo.haptics.cutting`: the device gets the
            cutting force the solver published in the proxy record's ``fvc`` cells, world frame; the "proxy" is
            the blade's centre). Every safety rule applies alike.
    """

    device: dict = field(default_factory=lambda: {"backend": "sim"})
    workspace: Workspace = Workspace()
    coupling_stiffness: float = 2000.0
    coupling_damping: float = 5.0
    safety: SafetyConfig = SafetyConfig()
    period_ns: int = 1_000_000
    spin_ns: int = 600_000
    spin_ns_normal: int = 150_000
    cpu: int | None = None
    rt_priority: int | None = 80
    nice: int = -20
    lock_memory: bool = True
    trace_capacity: int = 120_000
    max_ticks: int | None = None
    velocity_cutoff_hz: float = 100.0
    start_timeout: float = 60.0
    tool: str = "pointer"


def setup_realtime(cpu: int | None, rt_priority: int | None, nice: int, lock_memory: bool) -> dict:
    """Ask for a CPU of our own, SCHED_FIFO, zero timer slack, locked memory; report what was granted."""
    out: dict = {"pid": os.getpid()}
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            out["cpu"] = cpu
        except (OSError, ValueError) as e:
            out["cpu_error"] = str(e)
    out["policy"] = "SCHED_OTHER"
    if rt_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(rt_priority)))
            out["policy"] = f"SCHED_FIFO:{int(rt_priority)}"
        except (OSError, AttributeError) as e:
            out["fifo_error"] = str(e)
    if out["policy"] == "SCHED_OTHER" and nice:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, int(nice))
            out["nice"] = int(nice)
        except OSError as e:
            out["nice_error"] = str(e)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        out["timer_slack_ns"] = 1 if libc.prctl(29, 1, 0, 0, 0) == 0 else None  # PR_SET_TIMERSLACK
        if lock_memory:
            out["mlockall"] = libc.mlockall(3) == 0  # MCL_CURRENT | MCL_FUTURE
    except (OSError, AttributeError):
        pass
    return out


class BridgeCore:
    """One device tick's work; used by the bridge process and, in-process, by the lockstep mode."""

    def __init__(self, config: BridgeConfig, block: SharedBlock, trace: TraceRing | None, device, t0_ns: int):
        self.config = config
        self.block = block
        self.pose_rec = block["pose"]
        self.proxy_rec = block["proxy"]
        self.status_rec = block["status"]
        self.trace = trace
        self.device = device
        self.t0_ns = t0_ns
        sc = config.safety
        self.safety = ForceSafety(sc, getattr(device, "max_force", None))
        self.guard = PoseGuard(sc.workspace if sc.workspace is not None else getattr(device, "workspace", 0.06),
                               sc.max_speed if sc.max_speed is not None else getattr(device, "max_speed", 5.0),
                               sc.jump_tolerance, sc.proxy_slack)
        if hasattr(device, "set_limits"):  # a device that batches readings screens them with the same box
            device.set_limits(self.guard.workspace)
        self._timeout_ns = int(sc.timeout * 1e9)
        self._period_s = config.period_ns * 1e-9
        self._step = None  # solver step of the latest proxy state, and since when [ns] / which version it holds
        self._step_since = 0
        self._step_version = 0
        self._hold = None  # after a safety stop: the target held (last good pose)
        self._peer = None
        self.trip_tick = None
        ws = config.workspace
        self._R = tuple(float(c) for c in ws.rotation)
        self._s = float(ws.scale)
        self._o = tuple(float(c) for c in ws.origin)
        self._fs = float(ws.force_scale)
        self._k = float(config.coupling_stiffness)
        self._c = float(config.coupling_damping)
        self._blade = config.tool == "blade"
        self._prev_pos = None
        self._vel = (0.0, 0.0, 0.0)
        self._wc = 2 * math.pi * config.velocity_cutoff_hz
        self.missed = 0
        self.last_force = (0.0, 0.0, 0.0)

    def _trip(self, code: int, tick: int) -> None:
        if self.safety.trip(code):
            self.trip_tick = tick
            self.block.set_cell("trip_tick", tick)
            self.block.set_cell("trip", code)

    def step(self, tick: int, now_ns: int, dt: float, late_ns: int) -> None:
        """Serve one tick at time ``now_ns`` [ns]; ``dt`` [s] since the previous tick."""
        work0 = time.perf_counter_ns()
        t_dev = (now_ns - self.t0_ns) * 1e-9
        pose = self.device.read(tick, t_dev)
        safety = self.safety
        if not safety.fault:
            code = self.block.cell("fault")  # a safety stop the solver side detected
            if not code and pose.connected:
                code = self.guard.check_pose(pose.position, pose.velocity, pose.orientation, t_dev,
                                             tick * self._period_s)
            if code:
                self._trip(code, tick)
        px, py, pz = pose.position  # what the device reported (the trace records it, bad or not)
        if safety.fault:  # the world is driven no further: the target stays at the last good pose, at rest
            if self._hold is None:
                self._hold = self._prev_pos if self._prev_pos is not None else (0.0, 0.0, 0.0)
            ux, uy, uz = self._hold
            vx = vy = vz = 0.0
        else:
            ux, uy, uz = px, py, pz
            if not pose.connected:
                vx = vy = vz = 0.0
            elif pose.velocity is not None:
                vx, vy, vz = pose.velocity
            elif self._prev_pos is None or dt <= 0:
                vx = vy = vz = 0.0
            else:  # finite difference through a first-order low-pass
                a = 1.0 - math.exp(-self._wc * dt)
                q = self._prev_pos
                wx, wy, wz = self._vel
                vx = wx + a * ((px - q[0]) / dt - wx)
                vy = wy + a * ((py - q[1]) / dt - wy)
                vz = wz + a * ((pz - q[2]) / dt - wz)
            self._prev_pos = (px, py, pz)
        self._vel = (vx, vy, vz)
        R, s, o = self._R, self._s, self._o
        tx = o[0] + s * (R[0] * ux + R[1] * uy + R[2] * uz)
        ty = o[1] + s * (R[3] * ux + R[4] * uy + R[5] * uz)
        tz = o[2] + s * (R[6] * ux + R[7] * uy + R[8] * uz)
        tvx = s * (R[0] * vx + R[1] * vy + R[2] * vz)
        tvy = s * (R[3] * vx + R[4] * vy + R[5] * vz)
        tvz = s * (R[6] * vx + R[7] * vy + R[8] * vz)
        qw, qx, qy, qz = pose.orientation
        pflags = (1 if pose.connected else 0) | (2 if self.device.dof == 6 else 0)
        self.pose_rec.write(tick, now_ns, ux, uy, uz, qw, qx, qy, qz, vx, vy, vz, tx, ty, tz, tvx, tvy, tvz,
                            pose.buttons, pflags)
        peer = getattr(self.device, "peer", None)
        if peer != self._peer:
            self._peer = peer
            self.block.set_cell("peer", _pack_peer(peer))

        version, prox = self.proxy_rec.read()
        if prox is None:
            age = math.inf
            xpx = xpy = xpz = math.nan
            rwx = rwy = rwz = 0.0
            step = -1
            sim_time = math.nan
        else:
            step, t_pub, sim_time, xpx, xpy, xpz, vpx, vpy, vpz = prox[:9]
            if step != self._step:  # the age counts from the first state of this solver step
                self._step, self._step_since, self._step_version = step, t_pub, version
            age = max(0, now_ns - self._step_since) * 1e-9
            if not safety.fault:
                # proxy in device coordinates: R^T (x - o) / s
                ex, ey, ez = (xpx - o[0]) / s, (xpy - o[1]) / s, (xpz - o[2]) / s
                code = self.guard.check_proxy((R[0] * ex + R[3] * ey + R[6] * ez, R[1] * ex + R[4] * ey + R[7] * ez,
                                               R[2] * ex + R[5] * ey + R[8] * ez), (vpx, vpy, vpz))
                if not code and version != self._step_version and now_ns - self._step_since > self._timeout_ns:
                    code = FAULT_SOLVER_FROZEN  # republished, fresh time stamps, but the world no longer steps
                if code:
                    self._trip(code, tick)
            if self._blade:  # haptic cutting: the solver's cutting force on the device (world frame)
                rwx, rwy, rwz = prox[9], prox[10], prox[11]
            else:
                k, c = self._k, self._c
                # -F_vc: the device is pulled toward the proxy (MODEL.md 5, virtual coupling)
                rwx = -(k * (tx - xpx) - c * (vpx - tvx))
                rwy = -(k * (ty - xpy) - c * (vpy - tvy))
                rwz = -(k * (tz - xpz) - c * (vpz - tvz))
        fs = self._fs
        rdx = fs * (R[0] * rwx + R[3] * rwy + R[6] * rwz)  # R^T: world -> device frame
        rdy = fs * (R[1] * rwx + R[4] * rwy + R[7] * rwz)
        rdz = fs * (R[2] * rwx + R[5] * rwy + R[8] * rwz)
        fx, fy, fz, gain, flags = safety.apply(rdx, rdy, rdz, age, dt)
        if prox is None:
            flags |= FLAG_NO_SOLVER
        self.device.write((fx, fy, fz), (0.0, 0.0, 0.0), age, flags)
        self.last_force = (fx, fy, fz)
        age_ns = int(age * 1e9) if age != math.inf else -1
        self.status_rec.write(tick, now_ns, fx, fy, fz, rwx, rwy, rwz, age_ns, gain, flags, self.missed, version)
        if self.trace is not None:
            self.trace.append((
                t_dev, tick, dt * 1e3, late_ns * 1e-3, px, py, pz, qw, qx, qy, qz, vx, vy, vz,
                tx, ty, tz, xpx, xpy, xpz, rdx, rdy, rdz, fx, fy, fz, age * 1e3, gain, flags, step, sim_time,
                (time.perf_counter_ns() - work0) * 1e-3, pose.buttons, safety.fault))

    def final_flags(self) -> int:
        """Flags of the zero force sent when the loop ends: stale, and the safety stop if one latched."""
        return FLAG_STALE | (FLAG_FAULT if self.safety.fault else 0)


def _pack_peer(peer) -> int:
    if not peer:
        return 0
    try:
        import socket

        return int.from_bytes(socket.inet_aton(peer[0]), "big") << 16 | (int(peer[1]) & 0xFFFF)
    except (OSError, ValueError, TypeError, IndexError):
        return 0


def unpack_peer(value: int):
    """``(host, port)`` of a ``peer`` cell, or None."""
    if not value:
        return None
    import socket

    return socket.inet_ntoa(int(value >> 16).to_bytes(4, "big")), int(value & 0xFFFF)


def _bridge_main(config: BridgeConfig, block_name: str, trace_name: str, conn, parent_pid: int) -> None:
    """Entry point of the bridge process (spawned)."""
    from .devices import DeviceError, make_device

    report: dict = {"platform_tso": check_platform()}
    block = trace = device = None
    exit_state = STATE_ERROR
    try:
        block = SharedBlock(LAYOUT, name=block_name)
        trace = TraceRing(TRACE_COLUMNS, config.trace_capacity, name=trace_name)
        report["realtime"] = setup_realtime(config.cpu, config.rt_priority, config.nice, config.lock_memory)
        try:
            device = make_device(config.device)
            device.open()
        except DeviceError as e:
            device = None
            report["error"] = str(e)
            conn.send(("error", report))
            return
        report["device"] = device.describe()
        block.set_cell("state", STATE_READY)
        conn.send(("ready", report))
        exit_state = _loop(config, block, trace, device, parent_pid, report)
    except Exception as e:  # report, never leave a force on the device
        report["error"] = f"{type(e).__name__}: {e}"
        exit_state = STATE_ERROR
    finally:
        gc.enable()
        if device is not None:
            try:
                tripped = block is not None and block.shm is not None and block.cell("trip")
                device.write((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), math.inf, FLAG_STALE | (FLAG_FAULT if tripped else 0))
                device.close()
            except Exception as e:
                report.setdefault("error", f"closing the device: {e}")
        if block is not None and block.shm is not None:
            block.set_cell("state", exit_state)
        try:
            if device is not None:
                report["device"] = device.describe()
            conn.send(("done", report))
        except (OSError, BrokenPipeError):
            pass
        for b in (trace, block):
            if b is not None:
                b.close()


def _loop(config: BridgeConfig, block: SharedBlock, trace: TraceRing, device, parent_pid: int, report: dict) -> int:
    clock = time.perf_counter_ns
    sleep = time.sleep
    deadline = clock() + int(config.start_timeout * 1e9)
    while block.cell("start_ns") == 0:  # wait for the solver's start signal (before the loop: may sleep)
        if block.cell("stop") or clock() > deadline or os.getppid() != parent_pid:
            report["stopped"] = "before start"
            return STATE_STOPPED
        sleep(0.001)
    start = block.cell("start_ns")
    period = config.period_ns
    fifo = report.get("realtime", {}).get("policy", "").startswith("SCHED_FIFO")
    spin = config.spin_ns if fifo else min(config.spin_ns, config.spin_ns_normal)
    report["spin_ns"] = spin
    core = BridgeCore(config, block, trace, device, start)
    block.set_cell("state", STATE_RUNNING)
    gc.collect()
    gc.freeze()
    gc.disable()
    tick = 0
    nxt = start
    prev = None
    max_ticks = config.max_ticks
    reason = "stop requested"
    while True:
        rem = nxt - clock()
        if rem > spin:
            sleep((rem - spin) * 1e-9)
        now = clock()
        while now < nxt:
            now = clock()
        late = now - nxt
        core.step(tick, now, (now - prev) * 1e-9 if prev is not None else period * 1e-9, late)
        prev = now
        # next slot; skip slots already past (never burst old ticks)
        tick += 1
        nxt += period
        lag = clock() - nxt
        if lag > period // 2:  # late by more than half a period: that slot is lost, take the next one
            skip = lag // period + 1
            tick += skip
            nxt += skip * period
            core.missed += skip
        if max_ticks is not None and tick >= max_ticks:
            reason = "max_ticks"
            break
        if block.cell("stop"):
            break
        if not tick & 15 and os.getppid() != parent_pid:
            reason = "parent died"
            break
    device.write((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), math.inf, core.final_flags())
    wall = (clock() - start) * 1e-9
    if core.safety.fault:
        report["safety_stop"] = {"code": core.safety.fault, "tick": core.trip_tick}
    report.update(stopped=reason, ticks=tick, missed=core.missed, seqlock_retries=core.proxy_rec.retries,
                  seqlock_failures=core.proxy_rec.failures, loop_wall_s=wall, cpu_s=time.process_time(),
                  cpu_share=time.process_time() / wall if wall > 0 else None)
    return STATE_STOPPED


class Bridge:
    """Owner-side handle of the bridge process and its shared memory.

    Usage::

        with Bridge(config) as bridge:
            info = bridge.start()          # spawns the process, returns its report (device, realtime setup)
            bridge.begin(start_ns)         # tick 0 at start_ns (perf_counter_ns)
            ... bridge.block["pose"].read(); bridge.block["proxy"].write(...) ...
            report = bridge.stop()
        trace = bridge.trace_rows          # every tick's row (TRACE_COLUMNS)
    """

    def __init__(self, config: BridgeConfig, start_method: str = "spawn"):
        self.config = config
        self.ctx = mp.get_context(start_method)
        self.block = SharedBlock(LAYOUT, create=True)
        self.trace = TraceRing(TRACE_COLUMNS, config.trace_capacity, create=True)
        self.process = None
        self._conn = None
        self.ready_report: dict = {}
        self.final_report: dict = {}
        self.trace_rows = None

    def start(self, timeout: float = 60.0) -> dict:
        """Spawn the bridge and wait (setup only, never in the loop) until its device is open."""
        parent_conn, child_conn = self.ctx.Pipe(duplex=False)
        self.process = self.ctx.Process(target=_bridge_main, name="warp-rheo-bridge", daemon=True,
                                        args=(self.config, self.block.name, self.trace.name, child_conn, os.getpid()))
        self.process.start()
        child_conn.close()
        self._conn = parent_conn
        if not parent_conn.poll(timeout):
            self.kill()
            raise BridgeError(f"the bridge process did not report ready within {timeout:.0f} s")
        try:
            kind, report = parent_conn.recv()
        except EOFError:
            self.process.join(1.0)
            raise BridgeError(f"the bridge process exited during setup (exit code {self.process.exitcode})") from None
        self.ready_report = report
        if kind != "ready":
            self.process.join(2.0)
            raise BridgeError(report.get("error", "the bridge failed during setup"))
        return report

    def begin(self, start_ns: int | None = None) -> int:
        """Let the loop run: tick 0 at ``start_ns`` (default: 20 ms from now). Returns ``start_ns``."""
        start_ns = time.perf_counter_ns() + 20_000_000 if start_ns is None else int(start_ns)
        self.block.set_cell("start_ns", start_ns)
        return start_ns

    @property
    def state(self) -> int:
        return self.block.cell("state")

    def alive(self) -> bool:
        return self.process is not None and self.process.is_alive()

    def heartbeat_age(self, now_ns: int | None = None) -> float:
        """Seconds since the bridge last published its status (inf before the first tick)."""
        _, st = self.block["status"].read()
        if st is None:
            return math.inf
        now_ns = time.perf_counter_ns() if now_ns is None else now_ns
        return max(0, now_ns - st[1]) * 1e-9

    def stop(self, timeout: float = 5.0) -> dict:
        """Ask the loop to stop, collect its final report and trace; kill it if it does not stop."""
        if self.process is None:
            return self.final_report
        self.block.set_cell("stop", 1)
        if self._conn is not None:
            try:
                if self._conn.poll(timeout):
                    kind, report = self._conn.recv()
                    self.final_report = report
            except (EOFError, OSError):
                pass
        self.process.join(timeout)
        if self.process.is_alive():
            self.kill()
        self.final_report.setdefault("exitcode", self.process.exitcode)
        self.trace_rows = self.trace.snapshot()
        return self.final_report

    def kill(self) -> None:
        """SIGKILL the bridge (tests: a dead bridge). The trace written so far stays readable."""
        if self.process is not None and self.process.is_alive():
            self.process.kill()
            self.process.join(5.0)

    def close(self) -> None:
        """Stop the process if needed and unlink the shared memory. Safe to call twice."""
        if self.process is not None and self.process.is_alive():
            self.stop()
        if self.trace_rows is None and self.trace.shm is not None:
            self.trace_rows = self.trace.snapshot()
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        self.trace.close()
        self.block.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
