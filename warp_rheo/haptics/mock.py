"""A NumPy-free stand-in for the solver's pointer API, to test the bridge without Warp.

:class:`MockSolver` has the interface of :class:`warp_rheo.Simulator` that the haptic session uses
(``set_pointer_target``, ``step``, ``pointer_state``, ``completed_steps``, ``failures``, ``time``, ``scene``),
and simulates only the proxy
sphere against a **rigid** box top face (the object at rest, no deformation), textured as MODEL.md
section 5 says (height map lowers the contact point, normal map tilts the contact normal, bilinear
lookups with ``uv = (0, 0)`` at the image's bottom-left). It is a test double, not physics to report:
the real object deforms and flows.
"""

from __future__ import annotations

import math

__all__ = ["MockSolver"]


class _Bilinear:
    """Bilinear, edge-clamped lookup of an image stored top row first (docs/model.md §5.3)."""

    def __init__(self, img):
        self.img = img
        self.h, self.w = img.shape[:2]

    def __call__(self, u: float, v: float):
        x = u * self.w - 0.5
        y = (1.0 - v) * self.h - 0.5  # row 0 is v = 1
        x = min(max(x, 0.0), self.w - 1.0)
        y = min(max(y, 0.0), self.h - 1.0)
        j0, i0 = int(x), int(y)
        j1, i1 = min(j0 + 1, self.w - 1), min(i0 + 1, self.h - 1)
        fx, fy = x - j0, y - i0
        im = self.img
        return ((1 - fy) * ((1 - fx) * im[i0, j0].astype(float) + fx * im[i0, j1])
                + fy * ((1 - fx) * im[i1, j0].astype(float) + fx * im[i1, j1]))


class MockSolver:
    """Proxy sphere on a rigid, optionally textured top face (+Y) of the scene's object box.

    Args:
        scene: a :class:`warp_rheo.scene.Scene` with ``[pointer]`` (and optionally ``[texture]``).
        gravity: whether the proxy feels the scene's gravity.
        step_cost: [s] busy time added to each step, to mimic a slower solver in tests.
        fail_at_step: the world fails at this step (tests): like the Simulator's watchdog, it is frozen from
            then on (``completed_steps`` stops, ``failures()`` names it, the proxy keeps its last state).
    """

    def __init__(self, scene, gravity: bool = True, step_cost: float = 0.0, fail_at_step: int | None = None):
        self.scene = scene
        p = scene.pointer
        self.r = p.radius
        self.m = p.mass
        self.k_vc = p.coupling_stiffness
        self.c_vc = p.coupling_damping
        self.k = scene.contact.stiffness
        self.c = scene.contact.damping
        self.g = tuple(scene.simulation.gravity) if gravity else (0.0, 0.0, 0.0)
        self.dt = scene.dt
        nx, ny, nz = scene.object.points_per_side
        h = scene.object.spacing
        cx, cy, cz = scene.object.center
        self.xmin, self.xmax = cx - (nx - 1) * h / 2, cx + (nx - 1) * h / 2
        self.zmin, self.zmax = cz - (nz - 1) * h / 2, cz + (nz - 1) * h / 2
        self.top = cy + (ny - 1) * h / 2
        self.x = list(p.position)
        self.v = [0.0, 0.0, 0.0]
        self.target = list(p.position)
        self.target_v = [0.0, 0.0, 0.0]
        self.time = 0.0
        self.steps = 0
        self.step_cost = step_cost
        self.fail_at_step = fail_at_step
        self.failed_at = None
        tex = scene.texture
        self.height = self.normal = None
        self.h_max = tex.height_scale
        if tex.enabled and "+y" in tex.faces:
            from warp_rheo.textures import decode_normal, load_height_map, load_normal_map

            if tex.use_height and tex.height_map is not None:
                self.height = _Bilinear(load_height_map(tex.height_map))
            if tex.use_normal and tex.normal_map is not None:
                self.normal = _Bilinear(load_normal_map(tex.normal_map))
                self._decode = decode_normal

    def set_pointer_target(self, position, velocity) -> None:
        self.target = [float(c) for c in position]
        self.target_v = [float(c) for c in velocity]

    def pointer_state(self):
        import numpy as np

        return np.array(self.x), np.array(self.v)

    def contact_force(self, x, v):
        """Force of the top face on a proxy at ``x`` moving with ``v`` [N] (MODEL.md 5, rigid face)."""
        if not (self.xmin <= x[0] <= self.xmax and self.zmin <= x[2] <= self.zmax):
            return 0.0, 0.0, 0.0
        u = (x[0] - self.xmin) / (self.xmax - self.xmin)
        w = (x[2] - self.zmin) / (self.zmax - self.zmin)
        delta = self.h_max * (255.0 - float(self.height(u, w))) / 255.0 if self.height is not None else 0.0
        cy = self.top - delta
        if x[1] - cy <= 0.0:  # centre below the lowered surface: no face contact (MODEL.md 5, step 1)
            return 0.0, 0.0, 0.0
        if self.normal is not None:
            nt = self._decode(self.normal(u, w).round().clip(0, 255).astype("uint8"))
            # +Y face: T = +x (u), B = +z (v), N = +y
            nx, ny, nz = float(nt[0]), float(nt[2]), float(nt[1])
            n = math.sqrt(nx * nx + ny * ny + nz * nz)
            nx, ny, nz = nx / n, ny / n, nz / n
        else:
            nx, ny, nz = 0.0, 1.0, 0.0
        phi = self.r - ((x[0] - x[0]) * nx + (x[1] - cy) * ny + (x[2] - x[2]) * nz)
        if phi <= 0.0:
            return 0.0, 0.0, 0.0
        f = max(0.0, self.k * phi - self.c * (v[0] * nx + v[1] * ny + v[2] * nz))
        return f * nx, f * ny, f * nz

    def completed_steps(self):
        import numpy as np

        return np.array([self.steps], dtype=np.int64)

    def failures(self) -> list[dict]:
        return [] if self.failed_at is None else [{"world": 0, "step": self.failed_at + 1, "kind": "mock"}]

    def step(self, n: int = 1) -> None:
        dt, m = self.dt, self.m
        for _ in range(int(n)):
            if self.failed_at is not None or (self.fail_at_step is not None and self.steps >= self.fail_at_step):
                self.failed_at = self.steps
                return
            x, v, t, tv = self.x, self.v, self.target, self.target_v
            fc = self.contact_force(x, v)
            f = [self.k_vc * (t[i] - x[i]) - self.c_vc * (v[i] - tv[i]) + fc[i] + m * self.g[i] for i in range(3)]
            self.v = [v[i] + dt * f[i] / m for i in range(3)]
            self.x = [x[i] + dt * self.v[i] for i in range(3)]
            self.steps += 1
            self.time = self.steps * dt
            if self.step_cost:
                end = _now() + self.step_cost
                while _now() < end:
                    pass


def _now() -> float:
    import time

    return time.perf_counter()


def fake_solver_process(block_name: str, position, velocity=(0.0, 0.0, 0.0), period: float = 1e-3,
                        max_time: float = 30.0) -> None:
    """Entry point of a stand-in solver *process* (tests): publish a fixed proxy state every ``period``
    into the bridge's shared block until killed, told to stop, or ``max_time`` [s] has passed."""
    import time

    from .bridge import LAYOUT
    from .shm import SharedBlock

    block = SharedBlock(LAYOUT, name=block_name)
    rec = block["proxy"]
    end = time.perf_counter() + max_time
    step = 0
    try:
        while time.perf_counter() < end and not block.cell("stop"):
            step += 1
            rec.write(step, time.perf_counter_ns(), step * period, *position, *velocity, 0.0, 0.0, 0.0)
            time.sleep(period)
    finally:
        block.close()
