"""Alternative integrators of the same model, for the work-precision benchmark (``tools/work_precision.py``).

MODEL.md section 6 fixes semi-implicit Euler as the reference integrator; everything here is a named option
compared against it, never a silent change. :class:`RungeKuttaSimulator` is a drop-in
:class:`~warp_rheo.sim.Simulator` whose step is an explicit Runge-Kutta step of the whole state
(points, velocities, Voigt fractions, spheres), built from the same force kernels::

    from warp_rheo.integrators import RungeKuttaSimulator
    sim = RungeKuttaSimulator(scene, method="rk4", device="cpu")
    result = sim.run(250)             # scene.dt = 4e-3: one second

Why RK4 for this model: the stiff parts are penalty springs (floor ``k/m = 2.2e5 1/s^2``, contact) and the
edge state; the penalty modes are oscillatory and lightly damped, where RK4's stability region reaches
``|h w| < 2.83`` along the imaginary axis (semi-implicit Euler: 2), and the state ``a`` is advanced
consistently with the velocities, so the edge-state lag of semi-implicit Euler (its tightest limit, see
``warp_rheo.stability``) does not exist. It costs four force evaluations per step and is fourth order where the
forces are smooth (the contact onset ``max(0, .)`` and the texture's bilinear lookups limit it to about second
order across contact events). An implicit penalty step would take larger steps but adds first-order numerical
damping at the contact, which is what the benchmark measures errors against; RK4 is the accurate choice.

Measured (``tools/work_precision.py``, paper experiment): every integrator is first order overall, because the
penalty contact force jumps by ``c v_n`` at first touch. At equal run time RK2 and RK4 reach a 10-20x smaller
error in the object's shape than semi-implicit Euler, but the sphere's path, which the contact events dominate,
is within about 2x for all of them. Stable step:
``warp_rheo.stability.estimate_dt(scene, integrator="rk4")`` (paper scene 3.7e-3 s; the stress suite finds
energy gain from 7.7e-3 s). RK2 (Heun) is unstable for an undamped oscillator at any step and has no estimate.
"""

from __future__ import annotations

from ._warp import wp
from .kernels.common import types
from .kernels.integrate import advance_world_step
from .kernels.integrators import rk_stage_kernel
from .scene import Scene
from .sim import Launch, Simulator

__all__ = ["RungeKuttaSimulator", "TABLEAUS"]

# low-storage explicit RK: stage i at y0 + h alpha_i k_{i-1}; y1 = y0 + h sum b_i k_i
TABLEAUS = {
    "rk4": ((0.0, 0.5, 0.5, 1.0), (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)),
    "rk2": ((0.0, 1.0), (0.5, 0.5)),  # Heun
    "midpoint": ((0.0, 0.5), (0.0, 1.0)),
    "euler": ((0.0,), (1.0,)),  # explicit (forward) Euler, for tests
}

class RungeKuttaSimulator(Simulator):
    """A Simulator whose step is an explicit Runge-Kutta step (``method``: rk4, rk2, midpoint, euler).

    ``simulation.substeps`` splits each step into that many RK steps; ``simulation.edge_state_update`` has no
    meaning here (the Voigt fraction is one of the integrated states).
    """

    def __init__(self, scenes, device=None, use_graph: bool = True, watchdog: bool = True, method: str = "rk4"):
        if method not in TABLEAUS:
            raise ValueError(f"method must be one of {', '.join(TABLEAUS)}, got {method!r}")
        self.method = method
        # the Voigt fraction is one of the integrated states: there is no start/end of step to choose
        scenes = [scenes] if isinstance(scenes, Scene) else list(scenes)
        scenes = [sc.with_overrides({"simulation.edge_state_update": "start_of_step"}) for sc in scenes]
        # its stages read the forces from the accumulator: the fused launches (the lattice path leaves them in slots)
        super().__init__(scenes, device=device, use_graph=use_graph, watchdog=watchdog, path="fused")
        s, dev = self.state, self.device
        _, vec3 = types(self.model.scalar)

        def like(a):
            return wp.zeros(a.shape, dtype=a.dtype, device=dev)

        self._rk = {
            "q0": like(s.particle_q), "qd0": like(s.particle_qd), "acc_q": like(s.particle_q),
            "acc_qd": like(s.particle_qd), "a0": like(s.edge_voigt_fraction), "acc_a": like(s.edge_voigt_fraction),
            "a_stage": wp.clone(s.edge_voigt_fraction), "sq0": like(s.sphere_q), "sqd0": like(s.sphere_qd),
            "acc_sq": like(s.sphere_q), "acc_sqd": like(s.sphere_qd),
        }

    def launches(self, history=None) -> list[Launch]:
        m, s, f = self.model, self.state, self.model.features
        sc = f.scalar
        W, N, S = m.worlds, m.lattice.point_count, f.spheres
        E = len(m.lattice.edges)
        serial = self.device.is_cpu
        h = sc(m.dt / f.substeps)
        plim = sc(self.position_limit)
        hq, hqd = history if history is not None else self._no_history
        fail = [s.fail_step, s.fail_kind]
        wd = self.watchdog
        rk = self._rk
        alphas, weights = TABLEAUS[self.method]
        base = super().launches(history)
        # the force launches of one (sub)step, exactly as the Euler step builds them (either of its paths):
        # everything before the first integration launch, with the edge state's dt set to 1 (a_i + da_i)
        force_launches = []
        for ln in base:
            if ln.name.startswith(("integrate", "update_step")):
                break
            force_launches.append(_with_dt(ln, sc(1.0)))
        out: list[Launch] = []
        nstages = len(weights)
        for sub in range(f.substeps):
            for i in range(nstages):
                first, last = i == 0, i == nstages - 1
                b_i = sc(weights[i])
                alpha_next = sc(alphas[i + 1] if not last else 0.0)
                out.extend(force_launches)
                record = last and sub == f.substeps - 1
                k = rk_stage_kernel(sc, f.floor, f.friction, wd, first, last, record, serial, f.edges, S > 0)
                out.append(Launch(f"rk_stage_{i}", k, (W,) if serial else (W, max(N, E, S)),
                                  [m.particle_inv_mass, m.world_params, m.sphere_params, s.sphere_target_q,
                                   s.sphere_target_qd, h, b_i, alpha_next, plim, s.world_step, self._record_origin,
                                   rk["q0"], rk["qd0"], rk["acc_q"], rk["acc_qd"], rk["a_stage"], rk["a0"],
                                   rk["acc_a"], rk["sq0"], rk["sqd0"], rk["acc_sq"], rk["acc_sqd"], s.particle_q,
                                   s.particle_qd, s.particle_f, s.edge_voigt_fraction, s.sphere_q, s.sphere_qd,
                                   s.sphere_f, hq, hqd, *fail]))
        out.append(Launch("advance_world_step", advance_world_step, (W,), [s.fail_step, s.world_step]))
        return out


def _with_dt(ln: Launch, dt) -> Launch:
    """The same launch with its ``dt`` argument (if any) replaced."""
    names = [a.label for a in ln.kernel.adj.args]
    if "dt" not in names:
        return ln
    inputs = list(ln.inputs)
    inputs[names.index("dt")] = dt
    return Launch(ln.name, ln.kernel, ln.dim, inputs)
