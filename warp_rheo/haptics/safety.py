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

Pure Python floats (no NumPy): this runs in the 1 kHz loop and costs about 2 us.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SafetyConfig", "ForceSafety", "watchdog_gain", "FLAG_WATCHDOG", "FLAG_STALE", "FLAG_CLAMPED",
           "FLAG_RATE_LIMITED", "FLAG_NO_SOLVER"]

FLAG_WATCHDOG = 1  # the force is being ramped down (age > grace)
FLAG_STALE = 2  # age >= timeout: force is zero
FLAG_CLAMPED = 4  # |F| was limited to max_force
FLAG_RATE_LIMITED = 8  # the change of F was limited
FLAG_NO_SOLVER = 16  # no solver update ever received


@dataclass(frozen=True)
class SafetyConfig:
    """Safety limits. Defaults are a Novint Falcon's.

    Attributes:
        max_force: [N] force magnitude limit (Falcon: 9 N). The effective limit is the smaller of this
            and the device's own.
        max_force_rate: [N/s] limit on ``|dF/dt|``.
        timeout: [s] watchdog timeout: a force older than this is zero.
        grace: [s] age up to which the force passes unscaled; ``None`` means ``timeout / 2``.
    """

    max_force: float = 9.0
    max_force_rate: float = 2000.0
    timeout: float = 20e-3
    grace: float | None = None

    def __post_init__(self):
        if not (self.max_force > 0 and math.isfinite(self.max_force)):
            raise ValueError(f"max_force must be a positive number of newtons, got {self.max_force!r}")
        if not self.max_force_rate > 0:
            raise ValueError(f"max_force_rate must be positive [N/s], got {self.max_force_rate!r}")
        if not (self.timeout > 0 and math.isfinite(self.timeout)):
            raise ValueError(f"watchdog timeout must be a positive number of seconds, got {self.timeout!r}")
        if self.grace is not None and not 0 <= self.grace < self.timeout:
            raise ValueError(f"watchdog grace must lie in [0, timeout), got {self.grace!r}")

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

    def reset(self) -> None:
        self.prev = (0.0, 0.0, 0.0)

    def apply(self, fx: float, fy: float, fz: float, age: float, dt: float):
        """Filter one raw force.

        Args:
            fx, fy, fz: [N] raw force for the device.
            age: [s] age of the proxy state behind it (``math.inf`` if there is none).
            dt: [s] time since the previous tick (the slew-rate budget is ``max_rate * dt``).

        Returns:
            ``(fx, fy, fz, gain, flags)``: the force to send, the watchdog gain, and FLAG_* bits.
        """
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
