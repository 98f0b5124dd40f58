"""One batch of worlds on one device: the Simulator's launches plus an observer kernel, outcomes reduced there.

Outcomes are reduced on the device after every step (a few numbers per world), so a sweep never stores the
sphere history ([steps + 1, W, S] would be 400 MB for 16,384 worlds in float32) and the device never waits
for the host inside a chunk of steps. Their definitions are :data:`OUTCOME_DOCS`; the CSV and JSON repeat them.

Grouping worlds by kernel variant as well as by structure (``grid.batch_key``) keeps every world on exactly the
kernels it would use alone, so a world's row does not depend on which other worlds shared its launch, on how
the sweep was sharded, or on the batch size.

Nothing here imports Warp at module scope (a shard process must choose its GPU before Warp starts CUDA).
"""

import functools
import time
from typing import Any

import numpy as np

from ..scene import Scene

__all__ = ["OUTCOMES", "OUTCOME_DOCS", "NOTE_FAILED", "BatchRunner", "run_worlds"]


OUTCOMES = [  # name, dtype
    ("finite", "?"), ("fail_step", "i8"), ("fail_kind", "U16"), ("steps", "i8"),
    ("sideways_max_m", "f8"), ("contact_step", "i8"), ("rebound_step", "i8"), ("rebound_apex_y_m", "f8"),
    ("penetration_max_m", "f8"), ("residual_deformation_m", "f8"), ("sphere_left", "?"),
    ("final_x_m", "f8"), ("final_y_m", "f8"), ("final_z_m", "f8"),
]

OUTCOME_DOCS = {
    "world": "row index in grid order (the first --param varies slowest)",
    "batch": "launch set: worlds that share structural keys and kernel variant",
    "finite": "true if the watchdog never stopped the world and every state value is finite at the end",
    "fail_step": "1-based step in which the watchdog stopped the world (-1: never)",
    "fail_kind": "element kind that produced the first non-finite or runaway value ('' if none)",
    "steps": "steps the world completed",
    "sideways_max_m": "max over all steps of the sphere's horizontal distance |(x, z) - (x0, z0)| from its start [m]",
    "contact_step": "first step k (state after k steps) at which the sphere has touched the object, i.e. "
                    "sphere_depth_max > 0 (-1: never touched)",
    "rebound_step": "first step after contact_step at which the sphere's vertical velocity is > 0 (-1: never)",
    "rebound_apex_y_m": "max sphere centre y over the steps from rebound_step to the end [m] (nan: no rebound)",
    "penetration_max_m": "deepest sphere-object contact penetration over the run, state.sphere_depth_max [m]",
    "residual_deformation_m": "largest |series-damper change of length| over the edges at the end of the run, "
                              "analysis.plastic_deformation(...)['max'] [m]; the Voigt parts recover, this stays. "
                              "Measured at the last step whether or not the sphere has left (see sphere_left): "
                              "if it has not, it is the permanent set so far, still growing under the load",
    "sphere_left": "true if at the end the sphere is clear of the object's bounding box (so surely not in contact)",
    "final_x_m": "sphere centre at the end [m]", "final_y_m": "sphere centre at the end [m]",
    "final_z_m": "sphere centre at the end [m]",
}
NOTE_FAILED = "a world that is not finite has nan (or -1) in every outcome column after steps"


def _observer_kernel(scalar):
    from ..kernels.observe import observer_kernel

    return observer_kernel(scalar)


def _residual_kernel(scalar):
    from ..kernels.observe import residual_kernel

    return residual_kernel(scalar)


class BatchRunner:
    """Advance one batch of worlds (one launch set) and reduce the sweep outcomes on the device.

    The step is the Simulator's own launches (``Simulator.launches``) plus one observer launch, captured as a
    graph of ``chunk`` steps; between chunks the host only updates the progress bar and checks whether any
    world is still running.

    Args:
        scenes: one Scene per world, all with the same :func:`batch_key`.
        device: Warp device.
        chunk: steps per captured graph (and per progress update).
        sim_options: passed to :class:`~warp_rheo.sim.Simulator` (e.g. ``use_graph``).
    """

    def __init__(self, scenes: list[Scene], device=None, chunk: int = 50, **sim_options):
        from .._warp import wp
        from ..kernels.common import NO_FAILURE, types
        from ..sim import Launch, create_simulator

        self.sim = create_simulator(scenes, device=device, **sim_options)
        self.device = self.sim.device
        self.chunk = max(1, int(chunk))
        m, s = self.sim.model, self.sim.state
        W = m.worlds
        self.worlds = W
        self.sphere = m.sphere_names.index("sphere") if "sphere" in m.sphere_names else None
        self._no_failure = NO_FAILURE
        sc = m.scalar
        _, vec3 = types(sc)
        self.sideways = wp.zeros(W, dtype=sc, device=self.device)
        self.contact_step = wp.full(W, -1, dtype=wp.int32, device=self.device)
        self.rebound_step = wp.full(W, -1, dtype=wp.int32, device=self.device)
        self.apex = wp.zeros(W, dtype=sc, device=self.device)
        self._launches = self.sim.launches(None)
        if self.sphere is not None:
            start = s.sphere_q.numpy()[:, self.sphere]
            self.start_q = wp.array(start, dtype=vec3, device=self.device)
            self._launches.append(Launch("observe_sphere", _observer_kernel(sc), (W,), [
                self.sphere, NO_FAILURE, s.world_step, s.fail_step, s.sphere_q, s.sphere_qd, s.sphere_depth_max,
                self.start_q, self.sideways, self.contact_step, self.rebound_step, self.apex]))
        self._graphs: dict[int, Any] = {}
        self.stepping_seconds = 0.0
        self.steps_done = 0

    def _fn(self, n: int):
        if n in self._graphs:
            return self._graphs[n]
        from ..sim import replay_function

        fn, _ = replay_function(self._launches, self.device, n, self.sim.use_graph)
        self._graphs[n] = fn
        return fn

    def prepare(self, steps: int) -> None:
        """Compile every kernel and capture the graphs that ``advance(steps)`` uses (the state is unchanged)."""
        # sets the recording origin of the Simulator so the sphere kernel records no history
        self.sim.step(0)
        self._fn(min(self.chunk, steps) if steps else 1)
        if steps % self.chunk and steps > self.chunk:
            self._fn(steps % self.chunk)

    def advance(self, steps: int, on_progress=None) -> None:
        """Advance every world ``steps`` steps; ``on_progress(world_steps)`` after each chunk."""
        from .._warp import wp

        self.prepare(steps)
        wp.synchronize_device(self.device)
        t0 = time.perf_counter()
        done = 0
        while done < steps:
            n = min(self.chunk, steps - done)
            self._fn(n)()
            done += n
            running = int((self.sim.state.fail_step.numpy() == self._no_failure).sum())  # synchronises
            if on_progress is not None:
                on_progress(n * self.worlds)
            if running == 0:
                if on_progress is not None and steps > done:
                    on_progress((steps - done) * self.worlds)
                break
        wp.synchronize_device(self.device)
        self.stepping_seconds += time.perf_counter() - t0
        self.steps_done += done

    def residual_deformation(self) -> np.ndarray:
        """``analysis.plastic_deformation(sim, w)['max']`` of every world, computed on the device [m], shape [W]."""
        from .._warp import wp

        m, s = self.sim.model, self.sim.state
        lat = m.lattice
        if len(lat.edges) == 0:
            return np.zeros(self.worlds)
        unit = (lat.points - lat.points.mean(0)) / lat.spacing
        unit_len = np.linalg.norm(unit[lat.edges[:, 1]] - unit[lat.edges[:, 0]], axis=1)
        f64 = functools.partial(wp.array, dtype=wp.float64, device=self.device)
        out = wp.zeros(self.worlds, dtype=wp.float64, device=self.device)
        wp.launch(_residual_kernel(m.scalar), dim=self.worlds, device=self.device, inputs=[
            m.edge_indices_array(), f64(unit_len), f64([sc.object.spacing for sc in m.scenes]),
            f64([sc.material.a0 for sc in m.scenes]), s.particle_q, s.edge_voigt_fraction, out])
        return out.numpy()

    def outcomes(self) -> dict[str, np.ndarray]:
        """The OUTCOMES columns of this batch's worlds, in world order."""
        s, m = self.sim.state, self.sim.model
        W = self.worlds
        fail_step = s.fail_step.numpy()
        fail_kind = s.fail_kind.numpy()
        q = s.particle_q.numpy().astype(np.float64)
        qd = s.particle_qd.numpy().astype(np.float64)
        a = s.edge_voigt_fraction.numpy().astype(np.float64)
        sq = s.sphere_q.numpy().astype(np.float64).reshape(W, -1, 3)
        sqd = s.sphere_qd.numpy().astype(np.float64).reshape(W, -1, 3)
        failed = fail_step != self._no_failure
        finite = ~failed & np.isfinite(q).all((1, 2)) & np.isfinite(qd).all((1, 2)) & np.isfinite(a).all(1)
        finite &= np.isfinite(sq).all((1, 2)) & np.isfinite(sqd).all((1, 2))
        from ..kernels.common import FAIL_NAMES

        out = {
            "finite": finite,
            "fail_step": np.where(failed, fail_step.astype(np.int64) + 1, -1),
            "fail_kind": np.array([FAIL_NAMES.get(int(k), "unknown") if f else "" for k, f in zip(fail_kind, failed)]),
            "steps": self.sim.completed_steps(),
            "residual_deformation_m": self.residual_deformation(),
        }
        nan = np.full(W, np.nan)
        if self.sphere is not None:
            k = self.sphere
            radius = np.array([sc.sphere.radius for sc in m.scenes])
            lo, hi = q.min(1), q.max(1)
            centre = sq[:, k]
            gap = np.linalg.norm(centre - np.clip(centre, lo, hi), axis=1) - radius
            rebound = self.rebound_step.numpy().astype(np.int64)
            out.update({
                "sideways_max_m": self.sideways.numpy().astype(np.float64),
                "contact_step": self.contact_step.numpy().astype(np.int64),
                "rebound_step": rebound,
                "rebound_apex_y_m": np.where(rebound >= 0, self.apex.numpy().astype(np.float64), np.nan),
                "penetration_max_m": s.sphere_depth_max.numpy().astype(np.float64).reshape(W, -1)[:, k],
                "sphere_left": gap > 0,
                "final_x_m": centre[:, 0], "final_y_m": centre[:, 1], "final_z_m": centre[:, 2],
            })
        else:
            out.update({"sideways_max_m": nan, "contact_step": np.full(W, -1), "rebound_step": np.full(W, -1),
                        "rebound_apex_y_m": nan, "penetration_max_m": nan, "sphere_left": np.zeros(W, bool),
                        "final_x_m": nan, "final_y_m": nan, "final_z_m": nan})
        for name, dt in OUTCOMES:
            if name in ("finite", "fail_step", "fail_kind", "steps"):
                continue
            col = out[name]
            if dt == "f8":
                out[name] = np.where(finite, col, np.nan)
            elif dt == "i8":
                out[name] = np.where(finite, col, -1)
            elif dt == "?":
                out[name] = np.where(finite, col, False)
        return out



def run_worlds(base: Scene, overrides, worlds: list[int], batches, device=None, chunk: int = 50,
               on_progress=None, max_batch: int | None = None, scenes=None) -> dict:
    """Run the given worlds (grid indices) of a sweep on one device, batch by batch.

    ``overrides[w]`` and ``batches[w]`` (lists or dicts by world) give each world; ``scenes[w]``, if given,
    are the worlds' Scenes already validated.

    Returns ``{"world": [n], <outcome>: [n], "batches": [per launch set: batch, worlds, seconds]}``.
    """
    order = {}
    for w in worlds:
        order.setdefault(batches[w], []).append(w)
    cols: dict[str, list] = {name: [] for name, _ in OUTCOMES}
    done_worlds: list[int] = []
    info = []
    for b, ws in order.items():
        step = max_batch or len(ws)
        for i in range(0, len(ws), step):
            part = ws[i:i + step]
            t0 = time.perf_counter()
            part_scenes = [scenes[w] if scenes is not None else base.with_overrides(overrides[w]) for w in part]
            runner = BatchRunner(part_scenes, device=device, chunk=chunk)
            steps = part_scenes[0].simulation.steps
            runner.advance(steps, on_progress)
            res = runner.outcomes()
            for name, _ in OUTCOMES:
                cols[name].append(res[name])
            done_worlds.extend(part)
            info.append({"batch": b, "worlds": len(part), "steps": steps, "device": str(runner.device),
                         "stepping_seconds": runner.stepping_seconds, "seconds": time.perf_counter() - t0,
                         "kernels": [ln.name for ln in runner._launches]})
            del runner
    out = {name: (np.concatenate(v) if v else np.zeros(0)) for name, v in cols.items()}
    out["world"] = np.asarray(done_worlds, dtype=np.int64)
    out["batches"] = info
    return out
