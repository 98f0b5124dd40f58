"""The energy watchdog: a run whose mechanical energy grows past what it started with is an instability.

A bounded explosion (``--force --set floor.stiffness=1e9``: the object thrown to y = 42 m) stays finite and
within ``Simulator.position_limit``, so the per-step watchdog of the kernels does not see it. Energy does: with
damping and penalties the mechanical energy of a run can only fall, except for the work the tools (the haptic
pointer's moving target) put in. :class:`EnergyMonitor` samples it on the host at chunk boundaries (a few NumPy
reductions over the state; the static arrays are read once) and reports the first sample where

    E(t) > (1 + margin) (E(0) + W_tools) + E_floor

with ``E_floor = 1e-3 M |g| h`` (M the total mass, h the lattice spacing; ``|g|`` at least 1 m/s^2) so that
a scene at rest with no gravity does not trip on round-off. Steady motion, however far it goes, keeps its
energy and is never reported.

The energy is kinetic (points, spheres) + gravity (relative to the floor plane, or to the lowest initial
point without a floor) + the Voigt springs ``kv (a X - L)^2 / 2`` + the floor penalty + the area and volume
terms (the potential of the gradient form; the paper's unit-vector form has no potential and this part is
then approximate) + the pointer's coupling spring. The sphere-object contact penalty is left out: it is
positive, so leaving it out can only make a growth look smaller, never invent one.
"""

from __future__ import annotations

import time

import numpy as np

from .kernels.roles import SPHERE_PARAM_NAMES

__all__ = ["EnergyMonitor", "ENERGY_MARGIN"]

ENERGY_MARGIN = 0.5  # the energy may exceed its initial value by this fraction before a run is stopped


class EnergyMonitor:
    """Mechanical energy of one world of a Simulator, checked against its initial value.

    Args:
        sim: the Simulator, before its run (the initial energy is taken here).
        world: which world.
        margin: allowed relative growth (default :data:`ENERGY_MARGIN`).
        max_overhead: at most this fraction of the wall time goes into checks (:meth:`due`).
    """

    def __init__(self, sim, world: int = 0, margin: float = ENERGY_MARGIN, max_overhead: float = 0.05):
        from .builder import tet_signed_volumes  # noqa: F401  (import cost paid here, not in the loop)

        self.sim, self.world, self.margin = sim, int(world), float(margin)
        self._views: dict = {}  # the CPU's NumPy views of the state arrays (_row)
        m = sim.model
        self.scene = scene = m.scenes[self.world]

        def row(a):
            a = m.element_rest(a) if isinstance(a, str) else a.numpy()  # a lean model's per-element rest: on demand
            return a[self.world % a.shape[0]].astype(np.float64)

        lat = m.lattice
        self.edges, self.tris, self.tets = (lat.edges.astype(np.int64), lat.tris.astype(np.int64),
                                            lat.tets.astype(np.int64))
        self.mass = 1.0 / row(m.particle_inv_mass)
        self.rest_length = row("edge_rest_voigt_length")
        self.a0, self.ga0 = row(m.tri_rest_area), row(m.tri_rest_grad)
        self.v0, self.gv0 = row("tet_rest_volume"), row("tet_rest_grad")
        # the elements' constants: the world's, or each object's own (several objects with their own materials)
        self.kv, self.k_area, self.k_volume = m.element_constants(self.world)
        self.g = np.asarray(scene.simulation.gravity, dtype=np.float64)
        self.sphere_names = list(m.sphere_names)
        self.sphere_params = (m.sphere_params_np[self.world % m.sphere_params_np.shape[0]]
                              if self.sphere_names else np.zeros((0, len(SPHERE_PARAM_NAMES))))
        from .model import sphere_reach

        # how far each body's core reaches below its centre (a capsule's |h_y|, a box's support; 0: a sphere)
        self.sphere_reach = [sphere_reach(m, self.world, k) for k in range(len(self.sphere_names))]
        x = sim.points(self.world)
        heights = [-(x @ self.g)]
        if self.sphere_names:
            heights.append(-(self.sphere_q() @ self.g))
        ref = min(float(h.min()) for h in heights)
        if scene.floor.enabled and self.g[1] != 0.0:
            ref = min(ref, -self.g[1] * scene.floor.y)
        self.gravity_ref = ref  # potential per unit mass at the lowest place the run can reach [J/kg]
        total_mass = float(self.mass.sum() + sum(1.0 / p[1] for p in self.sphere_params if p[1] > 0))
        self.floor = 1e-3 * total_mass * max(float(np.linalg.norm(self.g)), 1.0) * lat.spacing
        self.tools_work = 0.0
        self.max_overhead = float(max_overhead)
        self._cost = 0.0
        self._last = 0.0
        t = time.perf_counter()
        self.initial = self.parts()
        self._cost = time.perf_counter() - t
        self.peak = self.initial["total"]
        self.peak_step = 0
        self.checks = 0

    # ---- energy ----------------------------------------------------------------------------------------
    def _row(self, arr) -> np.ndarray:
        """This world's row of a state array on the host, as float64. On the CPU the NumPy view of the array is
        kept (Warp builds a new one each ``numpy()``, a tenth of a millisecond), renewed if the array moves."""
        if not arr.device.is_cpu:
            return arr.numpy()[self.world].astype(np.float64)
        got = self._views.get(id(arr))
        if got is None or got[0] is not arr or got[1] != arr.ptr:
            got = self._views[id(arr)] = (arr, arr.ptr, arr.numpy())
        return got[2][self.world].astype(np.float64)

    def sphere_q(self) -> np.ndarray:
        return self._row(self.sim.state.sphere_q)

    def parts(self) -> dict:
        """The energy by part [J] and ``total``."""
        sim, sc = self.sim, self.scene
        x, v = self._row(sim.state.particle_q), self._row(sim.state.particle_qd)
        out = {"kinetic": 0.5 * float(np.sum(self.mass[:, None] * v * v)),
               "gravity": float(np.sum(self.mass * (-(x @ self.g) - self.gravity_ref)))}
        a = self._row(sim.state.edge_voigt_fraction)
        e = self.edges
        length = np.linalg.norm(x[e[:, 1]] - x[e[:, 0]], axis=1)
        # fracture and cutting: only the elements still acting hold energy (docs/cutting.md)
        on_e = on_t = on_f = 1.0
        if sim.model.features.fracture:
            st = sim.state
            on_e, on_f, on_t = (self._row(st.edge_active), self._row(st.tri_active), self._row(st.tet_active))
        out["edges"] = 0.5 * float(np.sum(self.kv * on_e * (a * length - self.rest_length) ** 2))
        fl = sc.floor
        out["floor"] = 0.5 * fl.stiffness * float(np.sum(np.maximum(fl.y - x[:, 1], 0.0) ** 2)) if fl.enabled else 0.0
        out["area"] = out["volume"] = 0.0
        if np.any(self.k_area > 0):
            t = x[self.tris]
            area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
            out["area"] = 0.5 * float(np.sum(self.k_area * on_f * (area - self.a0) ** 2 / (np.abs(self.a0) * self.ga0)))
        if np.any(self.k_volume > 0):
            from .builder import tet_signed_volumes

            vol = tet_signed_volumes(x, self.tets)
            out["volume"] = 0.5 * float(np.sum(self.k_volume * on_t * (vol - self.v0) ** 2
                                               / (np.abs(self.v0) * self.gv0)))
        out["coupling"] = 0.0
        if self.sphere_names:
            st = sim.state
            sq = self.sphere_q()
            sqd = self._row(st.sphere_qd)
            target = self._row(st.sphere_target_q)
            for k, p in enumerate(self.sphere_params):
                r, inv_m, grav_on, k_couple = p[0], p[1], p[2], p[3]
                ms = 1.0 / inv_m
                out["kinetic"] += 0.5 * ms * float(sqd[k] @ sqd[k])
                out["gravity"] += grav_on * ms * (-float(sq[k] @ self.g) - self.gravity_ref)
                if fl.enabled:
                    out["floor"] += 0.5 * fl.stiffness * max(fl.y - (sq[k, 1] - r - self.sphere_reach[k]), 0.0) ** 2
                if k_couple > 0:
                    d = sq[k] - target[k]
                    out["coupling"] += 0.5 * k_couple * float(d @ d)
        out["total"] = float(sum(out.values()))
        return out

    def add_work(self, joules: float) -> None:
        """Work a tool did on the system [J] (a haptic target moved against its coupling force)."""
        self.tools_work += float(joules)

    @property
    def limit(self) -> float:
        """The largest energy a healthy run may reach [J]."""
        return (1.0 + self.margin) * (self.initial["total"] + self.tools_work) + self.floor

    # ---- checks ------------------------------------------------------------------------------------------
    def due(self) -> bool:
        """Whether a check now keeps the checks under ``max_overhead`` of the wall time."""
        return time.perf_counter() - self._last >= self._cost / self.max_overhead

    def check(self, step: int) -> str | None:
        """Sample the energy at ``step``; the one-line reason if it grew past :attr:`limit`, else None."""
        t = time.perf_counter()
        e = self.parts()["total"]
        self._last = time.perf_counter()
        self._cost = 0.5 * self._cost + 0.5 * (self._last - t)
        self.checks += 1
        if e > self.peak or not np.isfinite(e):
            self.peak, self.peak_step = e, int(step)
        if not np.isfinite(e) or e > self.limit:
            work = f" plus {self.tools_work:.4g} J of tool work" if self.tools_work else ""
            return (f"the mechanical energy grew from {self.initial['total']:.4g} J to {e:.4g} J by step {step} "
                    f"(more than {1 + self.margin:g} x the initial energy{work}): the run is unstable")
        return None

    def record(self) -> dict:
        """For summary.json: initial energy, peak, limit, checks."""
        return {"initial_J": self.initial["total"], "peak_J": self.peak, "peak_step": self.peak_step,
                "limit_J": self.limit, "margin": self.margin, "tools_work_J": self.tools_work,
                "checks": self.checks}
