"""Force safety of the device loop: watchdog ramp, magnitude clamp, slew-rate limit.

Applied every device tick, in this order, to the raw coupling force ``-F_vc`` (device frame):

1. **Watchdog.** ``age`` is how old the proxy state behind the force is (now minus the solver's
   publish time). Up to ``grace`` the force passes; from ``grace`` to ``timeout`` it is scaled by a
   linear ramp to 0; from ``timeout`` on (and before the first solver update) it is **exactly 0**.
   So if the solver dies, the device force is zero ``timeout`` after its last update, and the device
   never receives a force older than ``timeout``.
2. **Clamp.** ``|F| <= max_force`` (the device's maximum: Falcon 9 N). The vector is scaled, so the
   direction (and a texture's lateral component relative to the normal one) is kept.
3. **Slew-rate limit.** ``|F - F_prev| <= max_rate * dt_tick``: no step jolts (contact onset,
   solver restarts, watchdog recovery). Moving in a straight line between two forces inside the
   clamp ball stays inside it, so the clamp still holds afterwards. The watchdog's hard zero
   overrides the limiter (zero is always safe), and the ramp of step 1 is shallower than the default
   limit (``max_force / (timeout - grace)`` = 0.9 N/ms against 2 N/ms), so in practice it is smooth.

**Safety stop (latched).** Some events mean the force can no longer be trusted at all, and a recovering
watchdog is not enough: a failed or frozen solver world (its step count stops advancing while it keeps
publishing), a non-finite or out-of-workspace proxy, a non-finite or out-of-workspace device pose, a
device pose jump faster than the device can physically move (:class:`PoseGuard`), the solver's own
report of a failed world, a dead bridge. :meth:`ForceSafety.trip` latches the first one (its ``FAULT_*``
code): from then on the force ramps linearly from the last force sent to zero over ``timeout - grace``
(within the watchdog timeout; faster where the watchdog's own gain is lower, so no force older than the
timeout is sent either), and stays **exactly 0** with :data:`FLAG_FAULT` set until the session ends;
nothing un-latches it.

Pure Python floats (no NumPy): this runs in the 1 kHz loop and costs about 2 us.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SafetyConfig", "ForceSafety", "PoseGuard", "watchdog_gain", "FLAG_WATCHDOG", "FLAG_STALE",
           "FLAG_CLAMPED", "FLAG_RATE_LIMITED", "FLAG_NO_SOLVER", "FLAG_FAULT", "FAULT_NAMES", "FAULT_SOLVER_FAILED",
           "FAULT_SOLVER_FROZEN", "FAULT_PROXY_NONFINITE", "FAULT_PROXY_OUTSIDE", "FAULT_POSE_NONFINITE",
           "FAULT_POSE_OUTSIDE", "FAULT_POSE_JUMP", "FAULT_BRIDGE_DEAD", "fault_name"]

FLAG_WATCHDOG = 1  # the force is being ramped down (age > grace)
FLAG_STALE = 2  # age >= timeout: force is zero
FLAG_CLAMPED = 4  # |F| was limited to max_force
FLAG_RATE_LIMITED = 8  # the change of F was limited
FLAG_NO_SOLVER = 16  # no solver update ever received
FLAG_FAULT = 32  # latched safety stop: the force ramps to zero and stays zero until the session ends

#: Safety-stop codes (trace column ``fault``, the shared cells ``fault`` and ``trip``) and their names
#: (``haptic_summary.json``: ``safety_stop.reason``).
FAULT_SOLVER_FAILED = 1  # the solver reported a failed world (Simulator.failures(), completed_steps stopped)
FAULT_SOLVER_FROZEN = 2  # the proxy state keeps being published but its solver step no longer advances
FAULT_PROXY_NONFINITE = 3  # the proxy position or velocity is NaN or infinite
FAULT_PROXY_OUTSIDE = 4  # the proxy is far outside the device's workspace (mapped to the world)
FAULT_POSE_NONFINITE = 5  # the device reported a NaN or infinite pose
FAULT_POSE_OUTSIDE = 6  # the device reported a pose outside its workspace
FAULT_POSE_JUMP = 7  # the device pose moved faster than the device can (max_speed)
FAULT_BRIDGE_DEAD = 8  # the bridge process died or stopped beating (detected by the solver side)
FAULT_NAMES = {FAULT_SOLVER_FAILED: "solver_failed", FAULT_SOLVER_FROZEN: "solver_frozen",
               FAULT_PROXY_NONFINITE: "proxy_nonfinite", FAULT_PROXY_OUTSIDE: "proxy_out_of_workspace",
               FAULT_POSE_NONFINITE: "pose_nonfinite", FAULT_POSE_OUTSIDE: "pose_out_of_workspace",
               FAULT_POSE_JUMP: "pose_jump", FAULT_BRIDGE_DEAD: "bridge_dead"}


def fault_name(code: int) -> str:
    return FAULT_NAMES.get(int(code), f"fault_{int(code)}")


@dataclass(frozen=True)
class SafetyConfig:
    """Safety limits. Defaults are a Novint Falcon's.

    Attributes:
        max_force: [N] force magnitude limit (Falcon: 9 N). The effective limit is the smaller of this
            and the device's own.
        max_force_rate: [N/s] limit on ``|dF/dt|``.
        timeout: [s] watchdog timeout: a force older than this is zero.
        grace: [s] age up to which the force passes unscaled; ``None`` means ``timeout / 2``.
        workspace: [m] half-extent of the device's workspace box, device frame (a number, or one per axis);
            a pose outside it is a safety stop. ``None``: the device's own (Falcon 0.06 m).
        max_speed: [m/s] fastest the device can move (device frame); a pose that moved faster since the
            last different pose (plus ``jump_tolerance``) is a safety stop. ``None``: the device's own.
        jump_tolerance: [m] jitter allowed on top of ``max_speed * elapsed``.
        proxy_slack: a proxy whose device-frame position (mapped back from the world) lies outside
            ``proxy_slack`` times the workspace box is a safety stop (a diverged or ejected proxy).
    """

    max_force: float = 9.0
    max_force_rate: float = 2000.0
    timeout: float = 20e-3
    grace: float | None = None
    workspace: float | tuple[float, float, float] | None = None
    max_speed: float | None = None
    jump_tolerance: float = 2e-3
    proxy_slack: float = 2.0

    def __post_init__(self):
        if not (self.max_force > 0 and math.isfinite(self.max_force)):
            raise ValueError(f"max_force must be a positive number of newtons, got {self.max_force!r}")
        if not self.max_force_rate > 0:
            raise ValueError(f"max_force_rate must be positive [N/s], got {self.max_force_rate!r}")
        if not (self.timeout > 0 and math.isfinite(self.timeout)):
            raise ValueError(f"watchdog timeout must be a positive number of seconds, got {self.timeout!r}")
        if self.grace is not None and not 0 <= self.grace < self.timeout:
            raise ValueError(f"watchdog grace must lie in [0, timeout), got {self.grace!r}")
        if self.workspace is not None:
            ws = self.workspace if isinstance(self.workspace, tuple | list) else (self.workspace,)
            if len(ws) not in (1, 3) or not all(isinstance(c, int | float) and c > 0 and math.isfinite(c)
                                                for c in ws):
                raise ValueError(f"workspace must be a positive half-extent in metres (or three), "
                                 f"got {self.workspace!r}")
        if self.max_speed is not None and not (self.max_speed > 0 and math.isfinite(self.max_speed)):
            raise ValueError(f"max_speed must be a positive number of m/s, got {self.max_speed!r}")
        if not (self.jump_tolerance >= 0 and math.isfinite(self.jump_tolerance)):
            raise ValueError(f"jump_tolerance must be a non-negative number of metres, got {self.jump_tolerance!r}")
        if not (self.proxy_slack >= 1 and math.isfinite(self.proxy_slack)):
            raise ValueError(f"proxy_slack must be at least 1, got {self.proxy_slack!r}")

    @property
    def grace_s(self) -> float:
        return self.timeout / 2 if self.grace is None else self.grace


def watchdog_gain(age: float, grace: float, timeout: float) -> float:
    """1 up to ``grace``, linear down to 0 at ``timeout``, 0 from there on (and for ``age = inf``)."""
    if age <= grace:
        return 1.0
    if age >= timeout:
        return 0.0
    return (timeout - age) / (timeout - grace)


class ForceSafety:
    """Stateful per-tick filter; one instance per device loop.

    Args:
        config: the limits.
        device_max_force: [N] the device's own limit (the smaller one wins), or None.
    """

    def __init__(self, config: SafetyConfig, device_max_force: float | None = None):
        self.config = config
        self.max_force = min(config.max_force, device_max_force) if device_max_force else config.max_force
        self.grace = config.grace_s
        self.timeout = config.timeout
        self.max_rate = config.max_force_rate
        self.prev = (0.0, 0.0, 0.0)
        self.ramp = self.timeout - self.grace  # [s] a safety stop's ramp to zero (> 0: grace < timeout)
        self.fault = 0  # FAULT_* code of the latched safety stop, 0 while none
        self._fault_force = (0.0, 0.0, 0.0)
        self._fault_elapsed = 0.0
        self._fault_gain = 1.0

    def reset(self) -> None:
        """Forget the last force (not a latched safety stop: that lasts until the session ends)."""
        self.prev = (0.0, 0.0, 0.0)

    def trip(self, code: int) -> bool:
        """Latch a safety stop (``FAULT_*``); the first one wins. Returns True if this call latched it."""
        if self.fault or not code:
            return False
        self.fault = int(code)
        self._fault_force = self.prev
        self._fault_elapsed = 0.0
        self._fault_gain = 1.0
        return True

    def apply(self, fx: float, fy: float, fz: float, age: float, dt: float):
        """Filter one raw force.

        Args:
            fx, fy, fz: [N] raw force for the device.
            age: [s] age of the proxy state behind it (``math.inf`` if there is none).
            dt: [s] time since the previous tick (the slew-rate budget is ``max_rate * dt``).

        Returns:
            ``(fx, fy, fz, gain, flags)``: the force to send, the watchdog gain, and FLAG_* bits.
        """
        if self.fault:  # latched: ramp the last force sent down to zero, then exactly zero for good
            self._fault_elapsed += max(dt, 0.0)
            # the ramp, never above the watchdog's gain (no force older than the timeout) nor above its last value
            g = min(self._fault_gain, 1.0 - self._fault_elapsed / self.ramp,
                    watchdog_gain(age, self.grace, self.timeout))
            self._fault_gain = g
            if not g > 0.0:
                self.prev = (0.0, 0.0, 0.0)
                return 0.0, 0.0, 0.0, 0.0, FLAG_FAULT | FLAG_STALE
            f0 = self._fault_force
            self.prev = (f0[0] * g, f0[1] * g, f0[2] * g)
            return self.prev[0], self.prev[1], self.prev[2], g, FLAG_FAULT | FLAG_WATCHDOG
        flags = 0
        gain = watchdog_gain(age, self.grace, self.timeout)
        if gain <= 0.0:
            self.prev = (0.0, 0.0, 0.0)
            return 0.0, 0.0, 0.0, 0.0, FLAG_STALE | FLAG_WATCHDOG | (FLAG_NO_SOLVER if math.isinf(age) else 0)
        if gain < 1.0:
            flags |= FLAG_WATCHDOG
            fx, fy, fz = fx * gain, fy * gain, fz * gain
        if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
            self.prev = (0.0, 0.0, 0.0)  # a NaN from a diverged solver must never reach a motor
            return 0.0, 0.0, 0.0, 0.0, FLAG_STALE
        mag = math.sqrt(fx * fx + fy * fy + fz * fz)
        if mag > self.max_force:
            s = self.max_force / mag
            fx, fy, fz = fx * s, fy * s, fz * s
            flags |= FLAG_CLAMPED
        px, py, pz = self.prev
        dx, dy, dz = fx - px, fy - py, fz - pz
        step = math.sqrt(dx * dx + dy * dy + dz * dz)
        budget = self.max_rate * max(dt, 0.0)
        if step > budget:
            s = budget / step
            fx, fy, fz = px + dx * s, py + dy * s, pz + dz * s
            flags |= FLAG_RATE_LIMITED
        self.prev = (fx, fy, fz)
        return fx, fy, fz, gain, flags


class PoseGuard:
    """Physical plausibility of device poses and of the proxy (device frame), for the safety stop.

    Args:
        workspace: [m] half-extents ``(hx, hy, hz)`` of the device's workspace box around its centre.
        max_speed: [m/s] fastest the device can move.
        jump_tolerance: [m] allowed on top of ``max_speed * elapsed``.
        proxy_slack: the proxy may lie within ``proxy_slack`` times the box.

    A pose is compared with the last *different* accepted pose, over the time since that one arrived, so
    a driver that sends at a lower rate than 1 kHz, or stalls, is not mistaken for a jump. Two clocks are
    given, the wall time of the read and the tick's nominal time (a scripted device's pose is a function of
    the tick); the longer elapsed time of the two counts, so neither a late tick nor skipped slots trip it.
    """

    def __init__(self, workspace, max_speed: float, jump_tolerance: float = 2e-3, proxy_slack: float = 2.0):
        ws = tuple(float(c) for c in workspace) if isinstance(workspace, tuple | list) else (float(workspace),) * 3
        self.workspace = ws if len(ws) == 3 else ws * 3
        self.max_speed = float(max_speed)
        self.tol = float(jump_tolerance)
        self.proxy_box = tuple(proxy_slack * c for c in self.workspace)
        self.good = None  # last accepted position (device frame)
        self._good_t = 0.0
        self._good_t2 = 0.0

    def check_pose(self, p, v, q, t: float, t_nominal: float | None = None) -> int:
        """0 if the pose is plausible (and remember it), else the ``FAULT_*`` code. ``t``: wall time [s] of the
        read; ``t_nominal``: the tick's nominal time [s] (default ``t``)."""
        t2 = t if t_nominal is None else t_nominal
        x, y, z = p
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)) \
                or (v is not None and not all(math.isfinite(c) for c in v)) \
                or not all(math.isfinite(c) for c in q):
            return FAULT_POSE_NONFINITE
        hx, hy, hz = self.workspace
        if abs(x) > hx or abs(y) > hy or abs(z) > hz:
            return FAULT_POSE_OUTSIDE
        g = self.good
        if g is None:
            self.good, self._good_t, self._good_t2 = (x, y, z), t, t2
            return 0
        if x == g[0] and y == g[1] and z == g[2]:
            return 0
        dx, dy, dz = x - g[0], y - g[1], z - g[2]
        elapsed = max(t - self._good_t, t2 - self._good_t2, 0.0)
        if math.sqrt(dx * dx + dy * dy + dz * dz) > self.max_speed * elapsed + self.tol:
            return FAULT_POSE_JUMP
        self.good, self._good_t, self._good_t2 = (x, y, z), t, t2
        return 0

    def check_proxy(self, d, v) -> int:
        """0, or the ``FAULT_*`` code of a proxy at device-frame position ``d`` with world velocity ``v``."""
        if not (all(math.isfinite(c) for c in d) and all(math.isfinite(c) for c in v)):
            return FAULT_PROXY_NONFINITE
        bx, by, bz = self.proxy_box
        if abs(d[0]) > bx or abs(d[1]) > by or abs(d[2]) > bz:
            return FAULT_PROXY_OUTSIDE
        return 0
