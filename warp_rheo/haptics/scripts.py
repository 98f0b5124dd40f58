"""Scripted virtual hands for the ``sim`` device: keyframed device poses, smooth in between.

A script is a list of keyframes ``(t, position, orientation)`` in **device space**: metres in the
device frame (x right, y up, z toward the user; origin at the centre of the workspace), orientation
a unit quaternion ``(w, x, y, z)``. Between keyframes the pose follows a minimum-jerk profile
(``s = 10 tau^3 - 15 tau^4 + 6 tau^5``, zero velocity and acceleration at each keyframe; the
orientation is slerped with the same ``s``), and the device velocity is the analytic derivative, so
the pose at a tick is a pure function of the tick's time: the sim device's trace is deterministic.

Built-in scripts (``builtin_script(name, **params)``; times are for the natural duration and are
stretched to ``--duration``):

``press_slide`` (3-DOF, natural duration 4.0 s; the issue's experiment)
    hold 0.3 s at the start pose; press down ``approach + 0.05 m`` in 1.0 s (``approach`` is the
    device-space gap between the proxy and the rendered top face under it, so the device ends **5 cm
    into the top face**); hold 0.3 s; slide **10 cm** along +x in 1.6 s; hold 0.2 s; release (back up
    to the start height) in 0.6 s.
``press_slide_z``
    the same along +z (toward the user).
``press_slide_6dof``
    the same path with the handle rolled 30 degrees about the slide direction while sliding: a
    SPIDAR-G-like 6-DOF pose, whose orientation the trace records (the proxy is a sphere, so
    orientation does not change the force).
``press_hold``
    press 5 cm into the top face and hold (feel the creep of the rheological object).
``idle``
    hold the start pose.
``cut_down`` (haptic cutting, ``[haptic] tool = "blade"``; natural duration 4.0 s; suggested scale ``CUT_SCALE``)
    hold 0.8 s (the object settles on the floor); move down ``CUT_DEPTH`` (11 cm) in 2.0 s, a minimum-jerk stroke
    that takes ``scenes/haptic_cut.toml``'s blade from 1 m above the box to just above the floor; hold 0.3 s;
    back up in 0.9 s.
``cut_down_6dof``
    the same stroke with the handle yawed 30 degrees about the vertical while cutting (a 6-DOF device turns the
    blade: the cut plane turns with it).

A **script file** is TOML::

    name = "my_probe"            # optional
    dof = 3                      # 3 (default) or 6
    workspace_scale = 5.0        # optional: suggested device-to-world scale (world m per device m)
    [[keyframe]]
    t = 0.0                      # [s], increasing
    position = [0.0, 0.0, 0.0]   # [m] device frame
    orientation = [1.0, 0.0, 0.0, 0.0]   # optional (w, x, y, z), default identity

Workspace scale: the device-to-world map is ``x_world = pointer.position + scale * R x_device``
(see :class:`warp_rheo.haptics.bridge.Workspace`). The paper's object is 3 m wide and a Falcon's
workspace is about 10 cm, so ``press_slide`` suggests ``scale = PRESS_SLIDE_SCALE`` (2, documented
there), which maps the 10 cm slide onto a path across the bottom of the ``paper_slope`` dimple.
"""

from __future__ import annotations

import bisect
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Script", "ScriptError", "builtin_script", "load_script", "BUILTIN_SCRIPTS", "PRESS_SLIDE_SCALE",
           "CUT_SCALE"]

#: Device-to-world scale suggested by ``press_slide`` [world m per device m]. The press of 5 cm (device)
#: becomes 0.1 m in the world and the 10 cm slide 0.2 m: with ``scenes/haptic_poke.toml`` the slide runs
#: from x = -1.6 m to -1.4 m over the bottom of the ``paper_slope`` dimple (deepest at x = -1.45 m), whose
#: slope pushes the proxy toward the deepest point from either side: the texture's lateral force.
#: Why not larger, to cross the whole 3 m object: the coupling force on the proxy is ``k_vc`` (2000 N/m)
#: times the *world* press depth, and at 0.25 m (scale 5) it reaches 300 N, which dents the soft lattice so
#: much that the proxy, whose centre sits up to 0.3 m below the mesh inside the height-mapped dimple, falls
#: through at concave creases (MODEL.md 5: a face contact needs the centre's projection inside a triangle).
#: The device feels at most ``max_force`` (9 N) either way.
PRESS_SLIDE_SCALE = 2.0

#: Device-to-world scale suggested by ``cut_down``: its 11 cm stroke becomes 4.4 m in the world, the blade of
#: ``scenes/haptic_cut.toml`` from y = 2.5 m (1 m above the box) to -1.9 m (the floor is at -2 m).
CUT_SCALE = 40.0
CUT_DEPTH = 0.11  # [m] device space

PRESS_DEPTH = 0.05  # [m] device space, the 5 cm
SLIDE_LENGTH = 0.10  # [m] device space, the 10 cm

IDENTITY = (1.0, 0.0, 0.0, 0.0)


class ScriptError(ValueError):
    """A script that cannot be used; one line naming the file or script and the problem."""


def _normalize_quat(q) -> tuple[float, float, float, float]:
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0:
        raise ScriptError("orientation quaternion must not be zero")
    return w / n, x / n, y / n, z / n


def _slerp(q0, q1, s: float):
    dot = sum(a * b for a, b in zip(q0, q1, strict=True))
    if dot < 0:  # the short way round
        q1, dot = tuple(-c for c in q1), -dot
    if dot > 0.9995:
        return _normalize_quat(tuple(a + s * (b - a) for a, b in zip(q0, q1, strict=True)))
    th = math.acos(min(1.0, dot))
    s0, s1 = math.sin((1 - s) * th) / math.sin(th), math.sin(s * th) / math.sin(th)
    return tuple(s0 * a + s1 * b for a, b in zip(q0, q1, strict=True))


@dataclass(frozen=True)
class Script:
    """Keyframed device motion.

    Attributes:
        name: script name.
        times: [s] keyframe times, strictly increasing, first 0.
        positions: [m] device-frame positions, one (x, y, z) per keyframe.
        orientations: unit quaternions (w, x, y, z), one per keyframe.
        dof: 3 (position only) or 6 (the orientation is part of the pose).
        workspace_scale: suggested device-to-world scale, or None.
        phases: ``(name, t_start, t_end)`` of the script's phases, for plots.
    """

    name: str
    times: tuple[float, ...]
    positions: tuple[tuple[float, float, float], ...]
    orientations: tuple[tuple[float, float, float, float], ...]
    dof: int = 3
    workspace_scale: float | None = None
    phases: tuple[tuple[str, float, float], ...] = ()

    def __post_init__(self):
        if len(self.times) < 1 or len(self.times) != len(self.positions) or len(self.times) != len(self.orientations):
            raise ScriptError(f"script '{self.name}': needs keyframes with one position and orientation each")
        if any(b <= a for a, b in zip(self.times, self.times[1:], strict=False)):
            raise ScriptError(f"script '{self.name}': keyframe times must be strictly increasing")
        if self.dof not in (3, 6):
            raise ScriptError(f"script '{self.name}': dof must be 3 or 6, got {self.dof!r}")

    @property
    def duration(self) -> float:
        return self.times[-1]

    def stretched(self, duration: float) -> Script:
        """The same motion played over ``duration`` seconds."""
        if not duration > 0:
            raise ScriptError(f"script duration must be positive, got {duration!r}")
        if self.duration <= 0:
            return self
        f = duration / self.duration
        return Script(self.name, tuple(t * f for t in self.times), self.positions, self.orientations, self.dof,
                      self.workspace_scale, tuple((n, a * f, b * f) for n, a, b in self.phases))

    def pose(self, t: float):
        """Pose at time ``t`` [s]: ``(position, velocity, orientation)``; held before 0 and after the end."""
        ts = self.times
        if t <= ts[0]:
            return self.positions[0], (0.0, 0.0, 0.0), self.orientations[0]
        if t >= ts[-1]:
            return self.positions[-1], (0.0, 0.0, 0.0), self.orientations[-1]
        i = bisect.bisect_right(ts, t) - 1
        t0, t1 = ts[i], ts[i + 1]
        T = t1 - t0
        tau = (t - t0) / T
        s = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
        ds = 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau) / T
        p0, p1 = self.positions[i], self.positions[i + 1]
        pos = (p0[0] + s * (p1[0] - p0[0]), p0[1] + s * (p1[1] - p0[1]), p0[2] + s * (p1[2] - p0[2]))
        vel = ((p1[0] - p0[0]) * ds, (p1[1] - p0[1]) * ds, (p1[2] - p0[2]) * ds)
        q0, q1 = self.orientations[i], self.orientations[i + 1]
        quat = q0 if q0 == q1 else _slerp(q0, q1, s)
        return pos, vel, quat

    def to_dict(self) -> dict:
        return {"name": self.name, "times": list(self.times), "positions": [list(p) for p in self.positions],
                "orientations": [list(q) for q in self.orientations], "dof": self.dof,
                "workspace_scale": self.workspace_scale, "phases": [list(p) for p in self.phases]}

    @staticmethod
    def from_dict(d: dict) -> Script:
        return Script(d["name"], tuple(d["times"]), tuple(tuple(p) for p in d["positions"]),
                      tuple(tuple(q) for q in d["orientations"]), d.get("dof", 3), d.get("workspace_scale"),
                      tuple(tuple(p) for p in d.get("phases", ())))


def _quat_about(axis, angle_deg: float):
    a = math.radians(angle_deg) / 2
    n = math.sqrt(sum(c * c for c in axis))
    return (math.cos(a),) + tuple(math.sin(a) * c / n for c in axis)


def _press_slide(approach: float, roll_deg: float = 0.0, name: str = "press_slide", axis: int = 0) -> Script:
    down = -(approach + PRESS_DEPTH)
    keys = [  # (t, x, y, phase ending here)
        (0.0, 0.0, 0.0, None),
        (0.3, 0.0, 0.0, "settle"),
        (1.3, 0.0, down, "press"),
        (1.6, 0.0, down, "hold"),
        (3.2, SLIDE_LENGTH, down, "slide"),
        (3.4, SLIDE_LENGTH, down, "hold"),
        (4.0, SLIDE_LENGTH, 0.0, "release"),
    ]
    roll = _quat_about((1.0, 0.0, 0.0), roll_deg)
    quats = [IDENTITY, IDENTITY, IDENTITY, IDENTITY, roll, roll, IDENTITY]
    phases = tuple((keys[i][3], keys[i - 1][0], keys[i][0]) for i in range(1, len(keys)))
    pos = tuple((k[1], k[2], 0.0) if axis == 0 else (0.0, k[2], k[1]) for k in keys)
    return Script(name, tuple(k[0] for k in keys), pos, tuple(quats),
                  6 if roll_deg else 3, PRESS_SLIDE_SCALE, phases)


def _press_hold(approach: float) -> Script:
    down = -(approach + PRESS_DEPTH)
    keys = [(0.0, 0.0), (0.3, 0.0), (1.3, down), (4.0, down)]
    return Script("press_hold", tuple(k[0] for k in keys), tuple((0.0, k[1], 0.0) for k in keys), (IDENTITY,) * 4,
                  3, PRESS_SLIDE_SCALE, (("settle", 0.0, 0.3), ("press", 0.3, 1.3), ("hold", 1.3, 4.0)))


def _idle(approach: float) -> Script:
    return Script("idle", (0.0, 1.0), ((0.0, 0.0, 0.0),) * 2, (IDENTITY,) * 2, 3, PRESS_SLIDE_SCALE,
                  (("idle", 0.0, 1.0),))


def _cut_down(yaw_deg: float = 0.0, name: str = "cut_down") -> Script:
    keys = [(0.0, 0.0, None), (0.8, 0.0, "settle"), (2.8, -CUT_DEPTH, "cut"), (3.1, -CUT_DEPTH, "hold"),
            (4.0, 0.0, "release")]
    yaw = _quat_about((0.0, 1.0, 0.0), yaw_deg)
    quats = (IDENTITY, IDENTITY, yaw, yaw, yaw)
    phases = tuple((keys[i][2], keys[i - 1][0], keys[i][0]) for i in range(1, len(keys)))
    return Script(name, tuple(k[0] for k in keys), tuple((0.0, k[1], 0.0) for k in keys), quats,
                  6 if yaw_deg else 3, CUT_SCALE, phases)


BUILTIN_SCRIPTS = {
    "press_slide": lambda approach=0.0: _press_slide(approach),
    "press_slide_6dof": lambda approach=0.0: _press_slide(approach, 30.0, "press_slide_6dof"),
    "press_slide_z": lambda approach=0.0: _press_slide(approach, 0.0, "press_slide_z", axis=2),
    "press_hold": _press_hold,
    "idle": _idle,
    "cut_down": lambda approach=0.0: _cut_down(),  # (the approach of a press does not apply to a blade)
    "cut_down_6dof": lambda approach=0.0: _cut_down(30.0, "cut_down_6dof"),
}


def builtin_script(name: str, approach: float = 0.0) -> Script:
    """A built-in script; ``approach`` [m, device space] is the gap from the start pose down to the
    surface, so that "5 cm into the top face" is measured from the surface."""
    try:
        return BUILTIN_SCRIPTS[name](approach)
    except KeyError:
        raise ScriptError(f"unknown script '{name}' (built-in: {', '.join(BUILTIN_SCRIPTS)}; or a .toml file)") \
            from None


def load_script(path: str | Path) -> Script:
    """Load a TOML script file (format in the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise ScriptError(f"script file not found: {path}")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ScriptError(f"{path}: not a valid TOML script: {e}") from None
    frames = raw.get("keyframe")
    if not isinstance(frames, list) or not frames:
        raise ScriptError(f"{path}: needs at least one [[keyframe]] with t and position")
    times, positions, quats = [], [], []
    for i, k in enumerate(frames):
        try:
            t = float(k["t"])
            p = tuple(float(c) for c in k["position"])
            q = _normalize_quat(k.get("orientation", IDENTITY))
        except (KeyError, TypeError, ValueError) as e:
            raise ScriptError(f"{path}: keyframe {i}: needs t (s) and position [x, y, z] (m): {e}") from None
        if len(p) != 3 or not all(math.isfinite(c) for c in p + (t,)):
            raise ScriptError(f"{path}: keyframe {i}: position must be 3 finite numbers")
        times.append(t)
        positions.append(p)
        quats.append(q)
    if times[0] != 0.0:
        raise ScriptError(f"{path}: the first keyframe must be at t = 0")
    scale = raw.get("workspace_scale")
    if scale is not None and not (isinstance(scale, int | float) and scale > 0):
        raise ScriptError(f"{path}: workspace_scale must be a positive number")
    try:
        return Script(str(raw.get("name", path.stem)), tuple(times), tuple(positions), tuple(quats),
                      int(raw.get("dof", 3)), float(scale) if scale else None)
    except (TypeError, ValueError) as e:
        raise ScriptError(f"{path}: {e}") from None
