"""Haptic cutting (docs/haptics.md, "Cutting"; docs/cutting.md §8): the device moves the scene's blade, and feels
the energy of what the blade cuts.

``[haptic] tool = "blade"`` (with ``[blade] enabled`` and no scripted motion, ``[pointer]`` off): the device's
position moves the blade segment, through :meth:`~warp_rheo.Simulator.set_blade` before every solver step; a 6-DOF
device's orientation turns it about its centre (in the world, ``R q R^T`` of the workspace rotation ``R``), a 3-DOF
device keeps the scene's blade direction. The blade has **no contact body**: no proxy, no coupling; it touches the
object only by severing edges.

The cutting force: with ``E_k`` the energy of what solver step ``k`` cut (:meth:`~warp_rheo.Simulator.cut_energy`:
the Voigt springs of the edges the blade severed, the volume and area terms of the tets and surface triangles that
went) and ``d_k`` the blade centre's displacement in that step, over the steps of the last ``haptic.cut_window``
seconds (10 ms by default, ``W`` steps)::

    F = -(sum E_k / sum |d_k|) * unit(sum d_k)

the energy released per metre the blade travelled, against the motion: for one step alone ``-(E / |d|) d_hat``, and
at a steady cutting speed the device does the work ``sum E`` against it. Nothing cut in the window, or a blade at
rest: exactly zero. The force, in the world frame, is what the solver publishes to the bridge in the proxy record's
``fvc`` cells (with the blade centre as the "proxy"); the bridge sends it through every safety rule of the pointer
(watchdog ramp on an old or frozen state, the proxy's workspace check, clamp, slew limit, the latched safety stop).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

__all__ = ["CutForce", "BladeTool", "blade_centre", "quat_matrix", "is_blade_scene"]


def is_blade_scene(scene) -> bool:
    """Whether the haptic device moves the scene's blade (``[haptic] tool = "blade"``)."""
    haptic = getattr(scene, "haptic", None)
    return haptic is not None and haptic.tool == "blade"


def blade_centre(scene) -> tuple[float, float, float]:
    """[m] the centre of the scene's blade at t = 0 (the device's workspace centre in blade mode)."""
    a, b = np.asarray(scene.blade.a, float), np.asarray(scene.blade.b, float)
    return tuple(float(c) for c in (a + b) / 2)


def quat_matrix(q) -> np.ndarray:
    """The rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class CutForce:
    """``F = -(sum E / sum |d|) unit(sum d)`` over the last ``window`` solver steps (module docstring)."""

    def __init__(self, window: int):
        if window < 1:
            raise ValueError(f"the cutting force's window must be at least one step, got {window!r}")
        self.window = int(window)
        self._rows: deque = deque(maxlen=self.window)
        self.force = (0.0, 0.0, 0.0)

    def update(self, energy: float, d) -> tuple[float, float, float]:
        """Add one solver step: the energy it cut [J] and the blade's displacement in it [m]; the new force [N]."""
        d = np.asarray(d, dtype=np.float64)
        self._rows.append((float(energy), d, float(np.linalg.norm(d))))
        e = sum(r[0] for r in self._rows)
        path = sum(r[2] for r in self._rows)
        net = np.sum([r[1] for r in self._rows], axis=0)
        n = float(np.linalg.norm(net))
        if not (e > 0.0 and path > 0.0 and n > 0.0 and math.isfinite(e)):
            self.force = (0.0, 0.0, 0.0)
        else:
            f = -(e / path) * net / n
            self.force = (float(f[0]), float(f[1]), float(f[2]))
        return self.force


class BladeTool:
    """The device's blade: its pose from the coupling target (world) and orientation the bridge publishes, stepped
    one solver step at a time through ``set_blade``, and its cutting force.

    Args:
        scene: a Scene with ``[haptic] tool = "blade"``.
        workspace: the device-to-world map (its rotation turns a 6-DOF device's orientation into the world's).
    """

    def __init__(self, scene, workspace):
        a, b = np.asarray(scene.blade.a, float), np.asarray(scene.blade.b, float)
        self.half0 = (b - a) / 2  # the blade's half vector with the device at rest orientation
        self.centre = (a + b) / 2
        self.half = self.half0.copy()
        self.R = np.asarray(workspace.rotation, dtype=np.float64).reshape(3, 3)
        self.dt = float(scene.dt)
        self.filter = CutForce(max(1, int(round(scene.haptic.cut_window / scene.dt))))
        self.velocity = np.zeros(3)
        self.last_energy = 0.0
        self.energy_total = 0.0

    def place(self, sim) -> None:
        """Put the blade at its scene pose (no sweep)."""
        sim.set_blade(self.centre - self.half, self.centre + self.half)

    def half_vector(self, orientation, oriented: bool) -> np.ndarray:
        if not oriented:
            return self.half0
        Rq = quat_matrix(orientation)
        return self.R @ Rq @ self.R.T @ self.half0

    def drive(self, sim, target, orientation=(1.0, 0.0, 0.0, 0.0), oriented: bool = False, n: int = 1) -> float:
        """Advance ``n`` solver steps moving the blade to centre ``target`` [m, world] (linearly over the steps),
        each step's pose given by ``set_blade`` first; returns the energy cut [J]. The force follows each step."""
        goal_c = np.asarray(target, dtype=np.float64)
        goal_h = self.half_vector(orientation, oriented)
        c0, h0 = self.centre, self.half
        cut = 0.0
        for i in range(1, n + 1):
            s = i / n
            c = c0 + s * (goal_c - c0)
            h = h0 + s * (goal_h - h0)
            sim.set_blade(c - h, c + h)
            sim.step(1)
            e = float(sim.cut_energy()[0])
            d = c - self.centre
            self.filter.update(e, d)
            self.velocity = d / self.dt
            self.centre, self.half = c, h
            cut += e
        self.last_energy = cut
        self.energy_total += cut
        return cut

    @property
    def force(self) -> tuple[float, float, float]:
        """[N] the cutting force on the device (world frame)."""
        return self.filter.force

    def publish(self, rec, steps: int, t_ns: int, sim_time: float):
        """The proxy record in blade mode: the blade centre, its velocity, and the cutting force (world)."""
        x = [float(c) for c in self.centre]
        v = [float(c) for c in self.velocity]
        f = list(self.force)
        rec.write(int(steps), t_ns, float(sim_time), *x, *v, *f)
        return x, f
