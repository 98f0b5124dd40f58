"""UDP packet format between the bridge and an external device driver, and a reference driver.

An external driver (a libnifalcon or SPIDAR-G servo loop, in any language) plugs in without
touching warp_rheo: it sends **pose** datagrams to ``127.0.0.1:PORT`` (default 47011) and receives
one **force** datagram per bridge tick (1 kHz) back at the address it sent from. Both sides keep only
the latest datagram; nobody waits. All fields are **little-endian**, packed without padding.

Pose, driver -> warp_rheo (68 bytes, ``struct`` format ``<4sHHIQ3f4f3fII``)::

    off size type     field
      0    4 char[4]  magic "WRHP"
      4    2 u16      version = 1
      6    2 u16      flags: 1 orientation valid (6-DOF), 2 velocity valid, 4 goodbye (driver closing)
      8    4 u32      seq: pose counter of the driver (wraps)
     12    8 u64      t_us: driver clock [us] (informational)
     20   12 f32[3]   position [m], device frame: x right, y up, z toward the user; origin at the
                      centre of the workspace
     32   16 f32[4]   orientation quaternion (w, x, y, z); (1, 0, 0, 0) for 3-DOF devices
     48   12 f32[3]   linear velocity [m/s] (if flag 2; else warp_rheo differentiates the position)
     60    4 u32      buttons (bit i = button i)
     64    4 u32      reserved, 0

Force, warp_rheo -> driver (56 bytes, ``<4sHHIIQ3f3fII``)::

      0    4 char[4]  magic "WRHF"
      4    2 u16      version = 1
      6    2 u16      flags: 1 watchdog ramping, 2 stale (force is zero), 4 clamped, 8 rate-limited,
                      16 no solver update yet, 32 safety stop: latched, the force ramps to zero and
                      stays zero until the session ends (the FLAG_* bits of warp_rheo.haptics.safety)
      8    4 u32      seq: bridge tick
     12    4 u32      ack: seq of the latest pose datagram received
     16    8 u64      t_us: bridge clock [us] (CLOCK_MONOTONIC)
     24   12 f32[3]   force [N] to apply, device frame, already clamped / rate-limited / watchdogged
     36   12 f32[3]   torque [N m] (0: the proxy is a sphere)
     48    4 u32      age_us: age of the solver state behind the force [us]
     52    4 u32      reserved, 0

Driver obligations: send a pose every servo tick; apply the latest force; and keep **its own**
watchdog: if no force datagram arrived for 20 ms, command zero force (the link, or warp_rheo, is
gone). On flag 32 (safety stop) the session is over: keep zero force. When the session ends, the
last datagram is a zero force with flag 2 (and 32 after a safety stop); if the bridge process dies,
the solver process sends such zero-force datagrams from the bridge's port in its place. A minimal
C driver for libnifalcon is in ``docs/haptics.md``.
"""

from __future__ import annotations

import math
import socket
import struct
import time

__all__ = ["POSE", "FORCE", "POSE_MAGIC", "FORCE_MAGIC", "VERSION", "DEFAULT_PORT", "pack_pose", "unpack_pose",
           "pack_force", "unpack_force", "UdpDriver", "POSE_ORIENTATION", "POSE_VELOCITY", "POSE_GOODBYE"]

POSE = struct.Struct("<4sHHIQ3f4f3fII")
FORCE = struct.Struct("<4sHHIIQ3f3fII")
POSE_MAGIC = b"WRHP"
FORCE_MAGIC = b"WRHF"
VERSION = 1
DEFAULT_PORT = 47011
POSE_ORIENTATION = 1
POSE_VELOCITY = 2
POSE_GOODBYE = 4
_U32 = 0xFFFFFFFF
assert POSE.size == 68 and FORCE.size == 56


def pack_pose(seq: int, t_us: int, position, orientation=(1.0, 0.0, 0.0, 0.0), velocity=None, buttons: int = 0,
              flags: int = 0) -> bytes:
    flags |= POSE_VELOCITY if velocity is not None else 0
    flags |= POSE_ORIENTATION if tuple(orientation) != (1.0, 0.0, 0.0, 0.0) else 0
    v = velocity if velocity is not None else (0.0, 0.0, 0.0)
    return POSE.pack(POSE_MAGIC, VERSION, flags, seq & _U32, t_us & 0xFFFFFFFFFFFFFFFF, *position, *orientation, *v,
                     buttons & _U32, 0)


def unpack_pose(data: bytes, finite: bool = True):
    """``(seq, t_us, position, orientation, velocity or None, buttons, flags)``, or None if not a valid pose.

    With ``finite=False`` a well-formed datagram carrying NaN or infinite numbers is returned as it is (the
    bridge turns it into a safety stop); by default it is invalid."""
    if len(data) != POSE.size:
        return None
    magic, version, flags, seq, t_us, px, py, pz, qw, qx, qy, qz, vx, vy, vz, buttons, _ = POSE.unpack(data)
    if magic != POSE_MAGIC or version != VERSION:
        return None
    vals = (px, py, pz, qw, qx, qy, qz, vx, vy, vz)
    q = (qw, qx, qy, qz) if flags & POSE_ORIENTATION else (1.0, 0.0, 0.0, 0.0)
    if not all(math.isfinite(c) for c in vals):
        if finite:
            return None
        v = (vx, vy, vz) if flags & POSE_VELOCITY else None
        return seq, t_us, (px, py, pz), q, v, buttons, flags
    n = math.sqrt(sum(c * c for c in q))
    if not n > 0:
        return None
    q = tuple(c / n for c in q)
    v = (vx, vy, vz) if flags & POSE_VELOCITY else None
    return seq, t_us, (px, py, pz), q, v, buttons, flags


def pack_force(seq: int, ack: int, t_us: int, force, torque=(0.0, 0.0, 0.0), age_us: int = 0, flags: int = 0) -> bytes:
    return FORCE.pack(FORCE_MAGIC, VERSION, flags & 0xFFFF, seq & _U32, ack & _U32, t_us & 0xFFFFFFFFFFFFFFFF,
                      *force, *torque, min(max(int(age_us), 0), _U32), 0)


def unpack_force(data: bytes):
    """``(seq, ack, t_us, force, torque, age_us, flags)``, or None if not a valid force datagram."""
    if len(data) != FORCE.size:
        return None
    magic, version, flags, seq, ack, t_us, fx, fy, fz, tx, ty, tz, age_us, _ = FORCE.unpack(data)
    if magic != FORCE_MAGIC or version != VERSION:
        return None
    return seq, ack, t_us, (fx, fy, fz), (tx, ty, tz), age_us, flags


class UdpDriver:
    """Reference external driver (what a libnifalcon / SPIDAR-G program does), in Python.

    Sends poses to the bridge and keeps the latest force it got back. For tests and as a template.
    """

    def __init__(self, port: int = DEFAULT_PORT, host: str = "127.0.0.1"):
        self.addr = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.seq = 0
        self.latest = None  # last unpacked force datagram
        self.received = 0

    def send_pose(self, position, orientation=(1.0, 0.0, 0.0, 0.0), velocity=None, buttons: int = 0,
                  flags: int = 0) -> None:
        self.seq += 1
        self.sock.sendto(pack_pose(self.seq, time.perf_counter_ns() // 1000, position, orientation, velocity,
                                   buttons, flags), self.addr)

    def poll(self):
        """Drain pending force datagrams; returns the latest (or the previous one if none arrived)."""
        while True:
            try:
                data = self.sock.recv(256)
            except (BlockingIOError, InterruptedError):
                return self.latest
            except ConnectionRefusedError:  # ICMP from a closed bridge port
                continue
            f = unpack_force(data)
            if f is not None:
                self.latest = f
                self.received += 1

    def goodbye(self) -> None:
        try:
            self.send_pose((0.0, 0.0, 0.0), flags=POSE_GOODBYE)
        except OSError:
            pass

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
