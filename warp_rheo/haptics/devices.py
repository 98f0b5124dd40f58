"""Haptic devices behind one interface, driven by the bridge's 1 kHz loop.

Every backend implements :class:`Device`: ``open()``; then each tick ``read(tick, t)`` returns the
current :class:`Pose` in **device space** (metres, device frame: x right, y up, z toward the user,
origin at the workspace centre; orientation a quaternion (w, x, y, z)) and ``write(force, torque,
age, flags)`` applies a force that the bridge has already made safe (clamped, rate-limited,
watchdogged); ``close()`` leaves the device at zero force. A device is built **inside** the bridge
process from a picklable spec (:func:`make_device`), so hardware handles never cross processes.

Backends:

``sim``     a scripted virtual hand (:mod:`warp_rheo.haptics.scripts`); pose = script(tick * period),
            a pure function of the tick, so its trace is deterministic.
``replay``  poses from a recorded CSV, linearly interpolated in time. Columns ``t, x, y, z`` and
            optionally ``qw, qx, qy, qz``; a ``haptic_trace.csv`` (``t, dev_x, ...``) replays as well.
``udp``     an external driver on localhost (:mod:`warp_rheo.haptics.udp` documents the packets).
``falcon``  a Novint Falcon, through the Force Dimension SDK's Python bindings
            (``forcedimension-core``, which drives Falcons) or through libnifalcon via ctypes; the
            latter needs the small C shim ``falcon_c`` (``libfalcon_c.so``: ``falcon_init``,
            ``falcon_run_io_loop``, ``falcon_get_pos_x/y/z``, ``falcon_set_force``, ``falcon_exit``)
            because libnifalcon's own API is C++. Untested without hardware.
"""

from __future__ import annotations

import csv
import ctypes
import ctypes.util
import math
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from . import udp as _udp

__all__ = ["Pose", "Device", "DeviceError", "DeviceUnavailable", "SimDevice", "ReplayDevice", "UdpDevice",
           "FalconDevice", "make_device", "falcon_available", "BACKENDS", "load_replay_csv"]

BACKENDS = ("sim", "replay", "udp", "falcon")
IDENTITY = (1.0, 0.0, 0.0, 0.0)
ZERO3 = (0.0, 0.0, 0.0)


class DeviceError(RuntimeError):
    """A device failed while running (lost connection, SDK error)."""


class DeviceUnavailable(DeviceError):
    """The backend cannot be used on this machine (no SDK, no device); the message says what to install."""


@dataclass
class Pose:
    """One device reading.

    Attributes:
        position: [m] device frame.
        orientation: unit quaternion (w, x, y, z); identity for 3-DOF devices.
        velocity: [m/s] device frame, or None (the bridge then differentiates the position).
        buttons: bit mask.
        connected: False while the device (or its driver) is not delivering poses.
    """

    position: tuple[float, float, float] = ZERO3
    orientation: tuple[float, float, float, float] = IDENTITY
    velocity: tuple[float, float, float] | None = None
    buttons: int = 0
    connected: bool = True


class Device:
    """Interface of every backend."""

    name = "device"
    dof = 3  # 3: position; 6: position and orientation
    max_force = 9.0  # [N] the device's own limit
    workspace = 0.06  # [m] half-extent of its workspace box (device frame); a pose outside it is a safety stop
    max_speed = 5.0  # [m/s] fastest it can move; a pose that jumped faster is a safety stop

    def open(self) -> None:
        pass

    def read(self, tick: int, t: float) -> Pose:  # pragma: no cover - interface
        raise NotImplementedError

    def write(self, force, torque=ZERO3, age: float = 0.0, flags: int = 0) -> None:
        pass

    def close(self) -> None:
        pass

    def describe(self) -> dict:
        return {"backend": self.name, "dof": self.dof, "max_force": self.max_force, "workspace_m": self.workspace,
                "max_speed_m_s": self.max_speed}


class SimDevice(Device):
    """A scripted virtual hand: the pose at tick ``k`` is ``script.pose(k * period)``.

    Args:
        script: a :class:`~warp_rheo.haptics.scripts.Script`.
        period: [s] device-loop period, so that the pose is a function of the tick, not of wall time.
    """

    name = "sim"
    workspace = 0.15  # the built-in scripts reach 0.1 m (the slide) and 0.06 m (the press)

    def __init__(self, script, period: float = 1e-3, max_force: float = 9.0):
        self.script = script
        self.period = period
        self.dof = script.dof
        self.max_force = max_force
        self.forces = 0  # number of forces written (a virtual hand feels nothing)

    def read(self, tick: int, t: float) -> Pose:
        pos, vel, quat = self.script.pose(tick * self.period)
        return Pose(pos, quat, vel)

    def write(self, force, torque=ZERO3, age: float = 0.0, flags: int = 0) -> None:
        self.forces += 1


def load_replay_csv(path):
    """Read a pose CSV: ``(times, positions, orientations or None)`` as lists; raises DeviceError."""
    path = Path(path)
    if not path.is_file():
        raise DeviceError(f"replay file not found: {path}")
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(row for row in f if not row.startswith("#")))
    if len(rows) < 2:
        raise DeviceError(f"{path}: needs a header and at least one row of poses")
    header = [h.strip() for h in rows[0]]
    for cols in (("t", "x", "y", "z"), ("t", "dev_x", "dev_y", "dev_z")):
        if all(c in header for c in cols):
            break
    else:
        raise DeviceError(f"{path}: needs columns t, x, y, z (or a haptic_trace.csv's t, dev_x, dev_y, dev_z)")
    qcols = next((q for q in (("qw", "qx", "qy", "qz"), ("dev_qw", "dev_qx", "dev_qy", "dev_qz"))
                  if all(c in header for c in q)), None)
    idx = [header.index(c) for c in cols]
    qidx = [header.index(c) for c in qcols] if qcols else None
    times, pos, quats = [], [], []
    for n, row in enumerate(rows[1:], start=2):
        try:
            vals = [float(row[i]) for i in idx]
            q = [float(row[i]) for i in qidx] if qidx else None
        except (ValueError, IndexError):
            raise DeviceError(f"{path}: line {n}: expected numbers in columns {', '.join(cols)}") from None
        if not all(math.isfinite(v) for v in vals):
            raise DeviceError(f"{path}: line {n}: non-finite value")
        if times and vals[0] <= times[-1]:
            raise DeviceError(f"{path}: line {n}: time must increase")
        times.append(vals[0])
        pos.append(tuple(vals[1:]))
        if q is not None:
            nq = math.sqrt(sum(c * c for c in q)) or 1.0
            quats.append(tuple(c / nq for c in q))
    return times, pos, (quats if qidx else None)


class ReplayDevice(Device):
    """Poses from a recorded CSV, linearly interpolated; time 0 of the file is the first tick.

    The velocity is the slope of the interpolant (exact for the recording's own segments).
    """

    name = "replay"
    workspace = 0.15

    def __init__(self, path, period: float = 1e-3, max_force: float = 9.0):
        self.path = str(path)
        self.period = period
        self.max_force = max_force
        times, pos, quats = load_replay_csv(path)
        t0 = times[0]
        self.times = [t - t0 for t in times]
        self.positions = pos
        self.orientations = quats
        self.dof = 6 if quats else 3
        self._i = 0

    @property
    def duration(self) -> float:
        return self.times[-1]

    def read(self, tick: int, t: float) -> Pose:
        tt = tick * self.period
        ts = self.times
        if tt <= ts[0] or len(ts) == 1:
            return Pose(self.positions[0], self.orientations[0] if self.orientations else IDENTITY, ZERO3)
        if tt >= ts[-1]:
            return Pose(self.positions[-1], self.orientations[-1] if self.orientations else IDENTITY, ZERO3)
        i = self._i if self._i < len(ts) - 1 and ts[self._i] <= tt else 0
        while ts[i + 1] < tt:
            i += 1
        self._i = i
        T = ts[i + 1] - ts[i]
        s = (tt - ts[i]) / T
        p0, p1 = self.positions[i], self.positions[i + 1]
        pos = tuple(a + s * (b - a) for a, b in zip(p0, p1, strict=True))
        vel = tuple((b - a) / T for a, b in zip(p0, p1, strict=True))
        quat = IDENTITY
        if self.orientations:
            q0, q1 = self.orientations[i], self.orientations[i + 1]
            if sum(a * b for a, b in zip(q0, q1, strict=True)) < 0:
                q1 = tuple(-c for c in q1)
            q = [a + s * (b - a) for a, b in zip(q0, q1, strict=True)]  # nlerp: fine at 1 kHz spacing
            nq = math.sqrt(sum(c * c for c in q)) or 1.0
            quat = tuple(c / nq for c in q)
        return Pose(pos, quat, vel)


class UdpDevice(Device):
    """An external driver on localhost: poses in, forces out, as :mod:`~warp_rheo.haptics.udp` datagrams.

    Binds ``127.0.0.1:port`` only. Each tick drains the socket and keeps the newest pose; a pose older
    than ``stale_after`` [s] marks the device disconnected (the bridge then holds the last position with
    zero velocity). Forces go to the address of the latest pose datagram. A well-formed pose datagram
    with a non-finite number is passed on as a non-finite pose (the bridge's safety stop), not dropped;
    and where one tick drains several datagrams, a non-finite or out-of-workspace one among them is
    passed on rather than the newest (a burst must not hide a bad pose from the bridge's checks).
    ``workspace`` and ``max_speed`` are the driven device's (default: a Falcon's, 0.06 m and 5 m/s).
    """

    name = "udp"

    def __init__(self, port: int = _udp.DEFAULT_PORT, host: str = "127.0.0.1", stale_after: float = 0.05,
                 max_force: float = 9.0, dof: int = 6, workspace: float | None = None, max_speed: float | None = None):
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise DeviceError(f"udp device binds to localhost only, got host {host!r}")
        self.port = int(port)
        self.host = "127.0.0.1" if host == "localhost" else host
        self.stale_after = stale_after
        self.max_force = max_force
        self.dof = dof
        self.sock = None
        self.peer = None
        self.ack = 0
        self.tick = 0
        self.pose = Pose(connected=False)
        self.last_rx = None  # time [s] of the last pose datagram
        self.received = 0
        self.rejected = 0
        self.nonfinite = 0
        self.last_flags = 0
        self._box = None  # workspace half-extents the bridge checks (set_limits), to screen drained datagrams
        if workspace is not None:
            self.workspace = workspace
        if max_speed is not None:
            self.max_speed = max_speed

    def open(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((self.host, self.port))
        except OSError as e:
            self.sock.close()
            raise DeviceError(f"udp device: cannot bind {self.host}:{self.port}: {e.strerror or e}") from None
        self.port = self.sock.getsockname()[1]
        self.sock.setblocking(False)

    def set_limits(self, workspace) -> None:
        """The workspace box [m] the bridge's pose checks use: a drained datagram outside it is passed on."""
        self._box = tuple(float(c) for c in workspace)

    def _bad(self, pos, vel, quat) -> bool:
        vals = (*pos, *quat, *(vel or ()))
        if not all(math.isfinite(c) for c in vals):
            return True
        b = self._box
        return b is not None and (abs(pos[0]) > b[0] or abs(pos[1]) > b[1] or abs(pos[2]) > b[2])

    def read(self, tick: int, t: float) -> Pose:
        self.tick = tick
        got = bad = None
        for _ in range(256):  # bounded drain: never spin on a flood
            try:
                data, addr = self.sock.recvfrom(256)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:  # ICMP after a force to a closed driver port
                continue
            p = _udp.unpack_pose(data)
            if p is None:
                p = _udp.unpack_pose(data, finite=False)
                if p is None:
                    self.rejected += 1
                    continue
                self.nonfinite += 1
            got, self.peer = p, addr
            self.received += 1
            if bad is None and not p[6] & _udp.POSE_GOODBYE and self._bad(p[2], p[4], p[3]):
                bad = p
        if bad is not None:
            got = bad
        if got is not None:
            seq, _t_us, pos, quat, vel, buttons, flags = got
            self.ack = seq
            self.last_rx = t
            if flags & _udp.POSE_GOODBYE:
                self.pose = Pose(self.pose.position, self.pose.orientation, ZERO3, 0, False)
                self.peer = None
                self.last_rx = None
            else:
                self.pose = Pose(pos, quat, vel, buttons, True)
        elif self.pose.connected and (self.last_rx is None or t - self.last_rx > self.stale_after):
            self.pose = Pose(self.pose.position, self.pose.orientation, ZERO3, self.pose.buttons, False)
        return self.pose

    def write(self, force, torque=ZERO3, age: float = 0.0, flags: int = 0) -> None:
        if self.peer is None:
            return
        self.last_flags = flags
        age_us = int(age * 1e6) if math.isfinite(age) else 0xFFFFFFFF
        pkt = _udp.pack_force(self.tick, self.ack, time.perf_counter_ns() // 1000, force, torque, age_us, flags)
        try:
            self.sock.sendto(pkt, self.peer)
        except (BlockingIOError, ConnectionRefusedError, InterruptedError):
            pass  # a full socket buffer or a gone driver must not stall the loop

    def close(self) -> None:
        if self.sock is not None:
            if self.peer is not None:
                try:
                    # zero force, stale (2), and the latched safety stop (32) if there was one
                    flags = 2 | (self.last_flags & 32)
                    self.sock.sendto(_udp.pack_force(self.tick + 1, self.ack, time.perf_counter_ns() // 1000, ZERO3,
                                                     ZERO3, 0xFFFFFFFF, flags), self.peer)
                except OSError:
                    pass
            self.sock.close()
            self.sock = None

    def describe(self) -> dict:
        return {**super().describe(), "port": self.port, "received": self.received, "rejected": self.rejected,
                "nonfinite": self.nonfinite}


def _find_falcon_c() -> str | None:
    env = os.environ.get("WARP_RHEO_FALCON_C_LIB")
    if env:
        return env if Path(env).is_file() else None
    return ctypes.util.find_library("falcon_c")


def falcon_available() -> tuple[bool, str]:
    """Whether a Falcon backend is installed (not whether a Falcon is plugged in), and which or why not."""
    try:
        import forcedimension_core.dhd  # noqa: F401

        return True, "forcedimension-core (Force Dimension SDK)"
    except Exception:  # ImportError, or the bindings' OSError when libdhd is missing
        pass
    lib = _find_falcon_c()
    if lib:
        return True, f"libnifalcon via falcon_c ({lib})"
    return False, ("no Falcon backend installed: install the Force Dimension SDK and `pip install "
                   "forcedimension-core`, or build libnifalcon with the falcon_c shim (libfalcon_c.so; set "
                   "WARP_RHEO_FALCON_C_LIB to its path); or drive the Falcon from your own program with "
                   "--device-backend udp")


class FalconDevice(Device):
    """A Novint Falcon (3-DOF, 9 N).

    Frames: warp_rheo's device frame is x right, y up, z toward the user. The Force Dimension SDK
    reports x toward the user, y right, z up, so ``ours = (y, z, x)``; libnifalcon reports metres
    with the workspace centre near ``z = 0.11 m``, removed by ``nifalcon_center``.
    """

    name = "falcon"
    dof = 3
    max_force = 9.0

    def __init__(self, backend: str = "auto", nifalcon_center=(0.0, 0.0, 0.11), firmware: str | None = None):
        self.backend = backend
        self.center = tuple(nifalcon_center)
        self.firmware = firmware
        self._dhd = None
        self._lib = None
        self._h = None
        self._prev = None

    def open(self) -> None:
        if self.backend in ("auto", "dhd"):
            try:
                from forcedimension_core import dhd

                if dhd.open() < 0:
                    raise DeviceUnavailable(f"falcon: Force Dimension SDK found no device: {dhd.errorGetLastStr()}")
                dhd.enableForce(True)
                self._dhd = dhd
                self._buf = [0.0, 0.0, 0.0]
                self._vbuf = [0.0, 0.0, 0.0]
                return
            except ImportError:
                if self.backend == "dhd":
                    raise DeviceUnavailable("falcon: forcedimension-core is not installed") from None
            except OSError as e:  # bindings present, libdhd missing
                if self.backend == "dhd":
                    raise DeviceUnavailable(f"falcon: Force Dimension SDK library not found: {e}") from None
        lib = _find_falcon_c()
        if not lib:
            raise DeviceUnavailable(falcon_available()[1])
        L = ctypes.CDLL(lib)
        L.falcon_init.restype = ctypes.c_void_p
        L.falcon_init.argtypes = [ctypes.c_int]
        for name in ("falcon_get_pos_x", "falcon_get_pos_y", "falcon_get_pos_z"):
            getattr(L, name).restype = ctypes.c_double
            getattr(L, name).argtypes = [ctypes.c_void_p]
        L.falcon_run_io_loop.argtypes = [ctypes.c_void_p]
        L.falcon_set_force.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_double]
        L.falcon_exit.argtypes = [ctypes.c_void_p]
        h = L.falcon_init(0)
        if not h:
            raise DeviceUnavailable("falcon: libnifalcon found no Falcon (falcon_init returned NULL)")
        if self.firmware:
            L.falcon_load_firmware.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
            L.falcon_load_firmware(h, self.firmware.encode())
        self._lib, self._h = L, h

    def read(self, tick: int, t: float) -> Pose:
        if self._dhd is not None:
            d = self._dhd
            if d.getPosition(out=self._buf) < 0:
                raise DeviceError(f"falcon: getPosition failed: {d.errorGetLastStr()}")
            d.getLinearVelocity(out=self._vbuf)
            x, y, z = self._buf
            vx, vy, vz = self._vbuf
            return Pose((y, z, x), IDENTITY, (vy, vz, vx), int(d.getButtonMask()) if hasattr(d, "getButtonMask")
                        else 0)
        L, h = self._lib, self._h
        L.falcon_run_io_loop(h)
        c = self.center
        return Pose((L.falcon_get_pos_x(h) - c[0], L.falcon_get_pos_y(h) - c[1], L.falcon_get_pos_z(h) - c[2]))

    def write(self, force, torque=ZERO3, age: float = 0.0, flags: int = 0) -> None:
        fx, fy, fz = force
        if self._dhd is not None:
            self._dhd.setForce([fz, fx, fy])  # ours (x, y, z) -> SDK (z, x, y)
        elif self._h:
            self._lib.falcon_set_force(self._h, fx, fy, fz)

    def close(self) -> None:
        if self._dhd is not None:
            try:
                self._dhd.setForce([0.0, 0.0, 0.0])
                self._dhd.close()
            finally:
                self._dhd = None
        elif self._h:
            self._lib.falcon_set_force(self._h, 0.0, 0.0, 0.0)
            self._lib.falcon_run_io_loop(self._h)
            self._lib.falcon_exit(self._h)
            self._h = None

    def describe(self) -> dict:
        return {**super().describe(), "sdk": "dhd" if self._dhd is not None else "nifalcon"}


def make_device(spec: dict) -> Device:
    """Build a device from a picklable spec: ``{"backend": ..., ...backend options}``.

    ``sim``: ``script`` (a Script dict), ``period``; ``replay``: ``path``, ``period``; ``udp``: ``port``,
    ``stale_after``, ``workspace``, ``max_speed``; ``falcon``: ``sdk`` ("auto" | "dhd" | "nifalcon"), ``firmware``.
    """
    backend = spec.get("backend")
    if backend == "sim":
        from .scripts import Script

        return SimDevice(Script.from_dict(spec["script"]), spec.get("period", 1e-3), spec.get("max_force", 9.0))
    if backend == "replay":
        return ReplayDevice(spec["path"], spec.get("period", 1e-3), spec.get("max_force", 9.0))
    if backend == "udp":
        return UdpDevice(spec.get("port", _udp.DEFAULT_PORT), spec.get("host", "127.0.0.1"),
                         spec.get("stale_after", 0.05), spec.get("max_force", 9.0), spec.get("dof", 6),
                         spec.get("workspace"), spec.get("max_speed"))
    if backend == "falcon":
        return FalconDevice(spec.get("sdk", "auto"), firmware=spec.get("firmware"))
    raise DeviceError(f"unknown device backend {backend!r} (backends: {', '.join(BACKENDS)})")
