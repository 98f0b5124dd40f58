"""Alternative integrators of the same model, for the work-precision benchmark (``tools/work_precision.py``).

docs/model.md §6 fixes semi-implicit Euler as the reference integrator; everything here is a named option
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

from .paths import TABLEAUS
from .sim import Simulator

__all__ = ["RungeKuttaSimulator", "TABLEAUS"]


class RungeKuttaSimulator(Simulator):
    """A Simulator whose step is an explicit Runge-Kutta step (``method``: rk4, rk2, midpoint, or "euler" for
    forward Euler), whatever the scene's ``simulation.integrator`` says: ``Simulator(scene)`` takes the scene's.

    ``simulation.substeps`` splits each step into that many RK steps; ``simulation.edge_state_update =
    "end_of_step"`` is refused (the Voigt fraction is one of the integrated states).
    """

    def __init__(self, scenes, device=None, use_graph: bool = True, watchdog: bool = True, method: str = "rk4",
                 path: str = "auto"):
        method = "forward_euler" if method == "euler" else method
        if method not in TABLEAUS:
            raise ValueError(f"method must be one of {', '.join(TABLEAUS)}, got {method!r}")
        self.method = method
        super().__init__(scenes, device=device, use_graph=use_graph, watchdog=watchdog, path=path, integrator=method)
