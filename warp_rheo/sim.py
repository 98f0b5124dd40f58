"""The Simulator: the step built from what a scene needs, captured as a graph, and the run loop.

Example::

    import warp_rheo as wr
    scene = wr.load_scene("scenes/paper_sphere_drop.toml", overrides={"material.kv": 500.0})
    sim = wr.Simulator(scene, device="cpu")
    result = sim.run(1000)              # records the sphere after every step
    print(result.sphere_q[-1, 0, 0])    # final sphere centre of world 0 [m]
    points = sim.points()               # [N, 3] object points of world 0 [m]
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ._warp import wp
from .kernels.common import FAIL_NAMES, NO_FAILURE, types
from .kernels.roles import fill, roles
from .launch import Launch, replay_function
from .model import Model, State, build_model
from .paths import AUTO_LATTICE_MIN_POINTS, PATHS, TABLEAUS, LatticePath, RungeKuttaPath, StepPath, auto_path
from .persistent import PersistentPath
from .scene import Scene
from .tile_path import TilePath

__all__ = ["Simulator", "RunResult", "Launch", "replay_function", "create_simulator", "auto_path",
           "AUTO_LATTICE_MIN_POINTS"]


@dataclass
class RunResult:
    """What a run recorded. Arrays are [steps + 1, W, S, 3] with row 0 the state before the first step."""

    time: np.ndarray
    sphere_q: np.ndarray
    sphere_qd: np.ndarray
    steps_done: np.ndarray  # [W] steps each world completed in this run
    failures: list[dict]  # one entry per failed world: world, step, kind
    wall_seconds: float

    @property
    def finite(self) -> bool:
        return not self.failures and bool(np.isfinite(self.sphere_q).all() and np.isfinite(self.sphere_qd).all())


INTEGRATORS = ("euler", *TABLEAUS)  # semi-implicit Euler (docs/model.md §6) and the explicit Runge-Kutta options


class Simulator:
    """Advance one scene, or W worlds of scenes that share their structure, on one Warp device.

    The Simulator is the run loop: it builds the Model and State once, takes the step path (a
    :class:`~warp_rheo.paths.StepPath`) the scene and the arguments ask for, captures its launches as a graph,
    records the spheres and gives access to the state. Every scene key is honoured; a combination no path
    implements is a ``ValueError`` that says so, never silently ignored.

    Args:
        scenes: a Scene, or a list of Scenes (one per world; see ``model.STRUCTURAL_KEYS``).
        device: Warp device ("cpu", "cuda:0"); default the Warp default device.
        use_graph: capture the step as a graph and replay it (CPU too).
        watchdog: check every force and state for non-finite or runaway values and freeze a failed world.
        path: "scatter" (one launch per element type, the reference path), "fused" (two launches a step:
            element forces and contacts, then points and spheres; one thread per element, or one per world on the CPU),
            "lattice" (the box lattice by index arithmetic: a thread per column segment of cells, no atomics for
            the volume's elements), "persistent" (a chunk of steps in one launch, a thread block per world:
            :mod:`warp_rheo.persistent`), "tile" (the box lattice by thread blocks of bricks, the point update fused
            in: :mod:`warp_rheo.tile_path`), or "auto": see :func:`~warp_rheo.paths.auto_path` (the measured
            crossovers).
        lattice_segment: on the lattice path, the cells along z one thread walks (a layer's corners are loaded
            once and its forces summed in registers); default: the whole column on the CPU; on a GPU 8 where the
            lattice has a million points or more (enough threads remain to fill it), else 1.
        integrator: "euler" (semi-implicit, docs/model.md §6) or a Runge-Kutta method of ``paths.TABLEAUS``;
            default the scene's ``simulation.integrator``. A Runge-Kutta step runs around the force launches of the
            fused path (``path="scatter"``: the scatter path's); the lattice path and the end-of-step edge state
            are refused with it.
        lean: the lean box lattice (docs/performance.md, "Memory"): on the lattice path, a box lattice keeps none of
            the per-element device arrays its step does not read (edge and tet indices, edge rest lengths, tet rest
            volumes and gradients; ``model.lean``), the same trajectory bit for bit. None (default): from
            ``memory.LEAN_MIN_POINTS`` points a world; True: at any size (a ValueError with a path other than
            "lattice" or "auto"); False: never.
    """

    # beyond these a world is a runaway (docs/model.md §9). A distance is not an instability: the position limit only
    # guards against overflow (a sphere sliding on a frictionless floor may travel kilometres), the run's energy
    # check (warp_rheo.energy) catches a bounded explosion; a speed of 10 km/s is one
    position_limit = 1.0e6  # [m]
    velocity_limit = 1.0e4  # [m/s]
    force_limit = 1.0e12  # [N]
    GPU_SEGMENT = 8  # cells a lattice-path thread walks along z on a large lattice on a GPU
    GPU_SEGMENT_MIN_POINTS = 1_000_000  # below this a GPU thread takes one cell (latency, not traffic, bounds it)
    LATTICE_MAX_REGISTERS = None  # CUDA register cap of the cell kernel (None: the compiler's choice)
    # CUDA, this many points (all worlds together) or more: the point update apart from the spheres' and the
    # elements apart from the contacts (a kernel's registers are those of its largest branch; see update_kernel)
    SPLIT_MIN_POINTS = 100_000
    LATTICE_FAST_MATH = False  # CUDA approximate division and sqrt in the cell kernel (an experiment: off)

    def __init__(self, scenes: Scene | list[Scene], device=None, use_graph: bool = True, watchdog: bool = True,
                 path: str = "auto", lattice_segment: int | None = None, integrator: str | None = None,
                 lean: bool | None = None):
        if path not in ("auto", "fused", "scatter", "lattice", "persistent", "tile"):
            raise ValueError(f"path must be 'auto', 'fused', 'scatter', 'lattice', 'persistent' or 'tile', "
                             f"got {path!r}")
        if lattice_segment is not None and (isinstance(lattice_segment, bool) or not isinstance(lattice_segment, int)
                                            or lattice_segment < 1):
            raise ValueError(f"lattice_segment must be a positive integer, got {lattice_segment!r}")
        first = scenes if isinstance(scenes, Scene) else (scenes[0] if scenes else None)
        integrator = integrator or (first.simulation.integrator if first is not None else "euler")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {', '.join(INTEGRATORS)}, got {integrator!r}")
        if lean not in (None, True, False):
            raise ValueError(f"lean must be None, True or False, got {lean!r}")
        if lean is True and path not in ("auto", "lattice"):
            raise ValueError(f"lean=True keeps only what the lattice step reads: use path='lattice' (got {path!r})")
        self._lean = lean
        self.model: Model
        self.state: State
        from .memory import lean_planned

        planned = first is not None and lean_planned(first, 1 if isinstance(scenes, Scene) else len(scenes),
                                                     wp.get_device(device), path, integrator, lean)
        self.model, self.state = build_model(scenes, device, lean=planned)
        self.device = self.model.device
        self.use_graph = use_graph
        self.watchdog = watchdog
        self.integrator = integrator
        self._graphs: dict = {}
        _, self._vec3 = types(self.model.scalar)
        nz = self.model.lattice.dims[2]
        if lattice_segment is None:
            big = self.model.lattice.point_count >= self.GPU_SEGMENT_MIN_POINTS
            lattice_segment = nz if self.device.is_cpu else (self.GPU_SEGMENT if big else 1)
        self.lattice_segment = min(lattice_segment, nz)
        self.step_path: StepPath = self._make_path(path, integrator)
        self.path = self.step_path.name
        W, S = self.model.worlds, self.model.features.spheres
        self._record_origin = wp.zeros(W, dtype=wp.int32, device=self.device)
        self._no_history = (wp.zeros((1, W, S), dtype=self._vec3, device=self.device),
                            wp.zeros((1, W, S), dtype=self._vec3, device=self.device))
        self._history = None  # the sphere history of run(): (q, qd) [rows, W, S], reused by the next run
        self._run_graphs: dict = {}

    def _make_path(self, path: str, integrator: str) -> StepPath:
        f = self.model.features
        fused_ok = not f.end_of_step_edges
        rk = integrator != "euler"
        if path == "auto":
            path = "fused" if rk else auto_path(fused_ok, self.device.is_cuda,
                                                 self.model.worlds * self.model.lattice.point_count, sim=self)
            if path == "lattice" and self.model.lattice_rest_table()[1]:
                path = "fused"  # not a uniform box lattice
            if rk and not fused_ok:
                path = "scatter"  # refused below, with the reason
        if path != "lattice":
            self.model.restore_elements()  # a lean build whose path turned out another (auto's fallback)
        if path == "lattice":
            base = LatticePath(self, self.lattice_segment)
            if self._wants_lean():
                self.model.release_elements()
        elif path == "persistent":
            base = PersistentPath(self)
        elif path == "tile":
            base = TilePath(self)
        else:
            base = PATHS[path](self)
        return RungeKuttaPath(self, integrator, base) if rk else base

    def _wants_lean(self) -> bool:
        """On the lattice path: whether the model drops its per-element device arrays (``lean``, a box lattice)."""
        from .memory import LEAN_MIN_POINTS, lean_applies

        m = self.model
        if self._lean is False or m.lattice_masked or lean_applies(m.scene) is not None:
            return False
        return self._lean is True or m.lattice.point_count >= LEAN_MIN_POINTS

    @property
    def lean(self) -> bool:
        """Whether the model is the lean box lattice (``model.lean``)."""
        return bool(self.model.lean)

    @property
    def serial(self) -> bool:
        """Whether the step takes the serial kernel variants (a thread a world: the CPU's). Settable, so tests and
        tools can build the parallel (GPU) layout on the CPU."""
        return self.step_path.serial

    @serial.setter
    def serial(self, value: bool) -> None:
        self.step_path.serial = bool(value)
        if isinstance(self.step_path, RungeKuttaPath):
            self.step_path.force_path.serial = bool(value)

    # ---- the step -------------------------------------------------------------------------------------
    SMALL_LAUNCH = 16384  # threads: below this a GPU launch takes blocks of 64 or 128 (see launches)

    def environment(self, history=None) -> dict:
        """What a step's launches bind by name: the Model's and State's role structs, the watchdog, the
        recording, and the substep ``dt``."""
        m, s = self.model, self.state
        R = roles(m.scalar)
        sc = m.scalar
        hq, hqd = history if history is not None else self._no_history
        watchdog = fill(R.Watchdog, world_step=s.world_step, step_now=s.step_now, fail_step=s.fail_step,
                        fail_kind=s.fail_kind, force_limit=sc(self.force_limit),
                        position_limit=sc(self.position_limit), velocity_limit=sc(self.velocity_limit))
        record = fill(R.Record, origin=self._record_origin, history_q=hq, history_qd=hqd)
        from .fracture import contact_surface

        return {"elements": m.elements, "rest": m.rest, "surface": contact_surface(m, s), "params": m.params,
                "obj": s.obj, "bodies": s.bodies, "proximity": s.proximity, "watchdog": watchdog, "record": record,
                "dt": sc(m.dt / m.features.substeps)}

    def launches(self, history=None, steps: int = 1) -> list[Launch]:
        """The kernel launches of one step (all substeps), chosen from the scene's features by the step path; on a
        path that runs a chunk of steps in one launch (``step_path.chunked``: the persistent path) those of
        ``steps`` steps.

        On a GPU a launch of few threads (the paper scene's ~3,000) takes smaller blocks than 256, spread over
        more SMs: its step is bound by the latency of its threads, not by their number. 64 threads, or 128 where
        the sphere meets a texture (the heavier face-contact threads): the faster of the two on both the H100 and
        the H200 for each scene (tools/paper_block_dim.py: textured 99.0k vs 94.7k steps/s on the H100, 110k vs
        107k on the H200; untextured 106.8k vs 97.0k and 108.4k vs 99.8k the other way)."""
        env = self.environment(history)
        out = self.step_path.launches(env, steps) if getattr(self.step_path, "chunked", False) else \
            self.step_path.launches(env)
        if self.device.is_cuda:
            small = 128 if self.model.features.textured else 64
            for ln in out:
                if int(np.prod(ln.dim)) < self.SMALL_LAUNCH and not getattr(ln, "fixed_block", False):
                    ln.block_dim = small
        return out

    def explain(self) -> list[str]:
        """One line per kernel launch of a step: name and launch dimensions."""
        return [f"{ln.name} dim={list(ln.dim)}" for ln in self.launches()]

    def _step_fn(self, history, steps_per_call: int, cache: dict | None = None):
        """A callable advancing ``steps_per_call`` steps: a captured graph replay (or direct launches)."""
        cache = self._graphs if cache is None else cache
        if steps_per_call in cache:
            return cache[steps_per_call]
        if getattr(self.step_path, "chunked", False):  # the whole chunk in one launch
            fn, graphed = replay_function(self.launches(history, steps_per_call), self.device, 1, self.use_graph)
        else:
            fn, graphed = replay_function(self.launches(history), self.device, steps_per_call, self.use_graph)
        self.use_graph = graphed
        cache[steps_per_call] = fn
        return fn

    def _record_origin_update(self, history):
        """Sphere kernel writes history[world_step - origin + 1]: origin is the worlds' step counts now."""
        wp.copy(self._record_origin, self.state.world_step)
        if history is None:
            # nothing to record: push the origin far ahead so no slot is ever in range
            wp.copy(self._record_origin, wp.array(self.state.world_step.numpy() + 2, dtype=wp.int32,
                                                  device=self.device))

    def step(self, n: int = 1) -> None:
        """Advance every world by n steps without recording (interactive use, haptics)."""
        n = _count("n", n)
        if not getattr(self, "_plain_ready", False):
            self._record_origin_update(None)
            self._plain_ready = True
        block = 16  # replay a graph of 16 steps, then single steps for the rest
        if n >= block:
            fn = self._step_fn(None, block)
            for _ in range(n // block):
                fn()
        if n % block:
            fn = self._step_fn(None, 1)
            for _ in range(n % block):
                fn()

    def run(self, steps: int, progress: bool = False, chunk: int = 50, stop_on_failure: bool | None = None,
            on_chunk=None, callback=None) -> RunResult:
        """Advance ``steps`` steps, recording the spheres after every step.

        Stops early when a world fails and ``stop_on_failure`` (default: True for a single world); the
        result then holds every step up to the failure. After every ``chunk`` steps, ``on_chunk(done)`` is
        called with the steps done so far in this run, and ``callback(sim, done)`` with this simulator too (read
        its state there: ``sim.points()``, ``sim.sphere_state()``, or zero-copy ``wp.to_torch(sim.state.particle_q)``).
        """
        m = self.model
        W, S = m.worlds, m.features.spheres
        steps = _count("steps", steps)
        chunk = _count("chunk", chunk, minimum=1)
        if stop_on_failure is None:
            stop_on_failure = W == 1
        # the history buffers and the graphs that write them are kept for the next run of at most as many steps
        # (a run in segments, the CLI's, captures once, not once a segment)
        if self._history is None or self._history[0].shape[0] < steps + 1:
            self._history = (wp.zeros((steps + 1, W, S), dtype=self._vec3, device=self.device),
                             wp.zeros((steps + 1, W, S), dtype=self._vec3, device=self.device))
            self._run_graphs = {}
        hq, hqd = self._history
        if S:
            wp.copy(hq, self.state.sphere_q, count=W * S)
            wp.copy(hqd, self.state.sphere_qd, count=W * S)
        self._record_origin_update((hq, hqd))
        self._plain_ready = False
        start_steps = self.completed_steps()
        graphs = self._run_graphs  # graphs of the history arrays: chunk steps, and the remainder
        for n in {min(chunk, steps), steps % chunk} - {0}:
            self._step_fn((hq, hqd), n, graphs)  # compile and capture before the clock starts
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=steps, unit="step", leave=False)
        wp.synchronize_device(self.device)
        t0 = time.perf_counter()
        done = 0
        while done < steps:
            n = min(chunk, steps - done)
            self._step_fn((hq, hqd), n, graphs)()
            done += n
            if bar is not None:
                bar.update(n)
            if on_chunk is not None:
                on_chunk(done)
            if callback is not None:
                callback(self, done)
            if self.watchdog and stop_on_failure and (self.state.fail_step.numpy() != NO_FAILURE).any():
                break
        wp.synchronize_device(self.device)
        wall = time.perf_counter() - t0
        if bar is not None:
            bar.close()
        steps_done = self.completed_steps() - start_steps
        n_rows = int(steps_done.max()) + 1 if W else 1
        q = hq.numpy()[:n_rows].reshape(n_rows, W, S, 3).astype(np.float64)
        qd = hqd.numpy()[:n_rows].reshape(n_rows, W, S, 3).astype(np.float64)
        # a failed world's rows after its failure repeat its last good state as NaN markers
        for w in range(W):
            if steps_done[w] + 1 < n_rows:
                q[steps_done[w] + 1:, w] = np.nan
                qd[steps_done[w] + 1:, w] = np.nan
        t = (start_steps.min() + np.arange(n_rows)) * m.dt
        return RunResult(t, q, qd, steps_done, self.failures(), wall)

    # ---- state access -------------------------------------------------------------------------------
    def save_state(self) -> dict[str, np.ndarray]:
        """A copy of the whole state on the host (every ``State`` array), for :meth:`load_state`."""
        return {k: np.array(v, copy=True) for k, v in self.state.numpy().items()}  # a CPU array's numpy() is a view

    def load_state(self, saved: dict[str, np.ndarray]) -> None:
        """Put back a state from :meth:`save_state` (of this simulator, or one of the same scenes' structure)."""
        from dataclasses import fields

        if not isinstance(saved, dict):
            raise TypeError(f"load_state expects the dict of save_state(), got {type(saved).__name__}")
        for f in fields(self.state):
            if f.name not in saved:
                raise ValueError(f"load_state: the saved state has no {f.name!r}")
            arr = getattr(self.state, f.name)
            value = np.asarray(saved[f.name])
            if value.shape != arr.numpy().shape:
                raise ValueError(f"load_state: {f.name} has shape {value.shape}, this simulator's is "
                                 f"{arr.numpy().shape}")
            arr.assign(value)
        self._plain_ready = False

    def reset(self) -> None:
        """Back to the state the simulator was built with (the captured step graphs stay valid)."""
        from .model import initial_state

        self.load_state(initial_state(self.model))

    def device_arrays(self) -> list:
        """Every array this simulator holds on its device (Model, State, the step path's own buffers), each
        once: what its memory figure counts."""
        from dataclasses import fields

        arrays = [getattr(self.model, f.name) for f in fields(self.model)]
        arrays += [getattr(self.state, f.name) for f in fields(self.state)]
        arrays += [*self.step_path.buffers(), *self._no_history, self._record_origin]
        return list({id(a): a for a in arrays if isinstance(a, wp.array)}.values())

    def completed_steps(self) -> np.ndarray:
        """Steps each world has completed, [W]: a failed world ends at the step that failed (on a GPU its counter
        may have counted that step while the failure was being recorded)."""
        return np.minimum(self.state.world_step.numpy(), self.state.fail_step.numpy()).astype(np.int64)

    def failures(self) -> list[dict]:
        """Worlds the watchdog stopped: world index, step (1-based), and the element kind that failed."""
        fs, fk = self.state.fail_step.numpy(), self.state.fail_kind.numpy()
        return [{"world": int(w), "step": int(fs[w]) + 1, "kind": FAIL_NAMES.get(int(fk[w]), "unknown")}
                for w in np.nonzero(fs != NO_FAILURE)[0]]

    @property
    def time(self) -> float:
        return float(self.completed_steps()[0]) * self.model.dt

    def points(self, world: int = 0) -> np.ndarray:
        """Object points of one world [m], shape [N, 3]."""
        return self.state.particle_q.numpy()[world].astype(np.float64)

    def velocities(self, world: int = 0) -> np.ndarray:
        return self.state.particle_qd.numpy()[world].astype(np.float64)

    def voigt_fraction(self, world: int = 0) -> np.ndarray:
        return self.state.edge_voigt_fraction.numpy()[world].astype(np.float64)

    def sphere_state(self, name: str = "sphere", world: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Centre [m] and velocity [m/s] of the named sphere ("sphere" or "pointer")."""
        k = self._sphere_index(name)
        return (self.state.sphere_q.numpy()[world, k].astype(np.float64),
                self.state.sphere_qd.numpy()[world, k].astype(np.float64))

    def _sphere_index(self, name: str) -> int:
        if name not in self.model.sphere_names:
            raise ValueError(f"this scene has no {name} (enable [{name}] in the scene)")
        return self.model.sphere_names.index(name)

    # ---- haptic pointer -------------------------------------------------------------------------------
    def set_pointer_target(self, position, velocity=(0.0, 0.0, 0.0), world: int = 0) -> None:
        """Device pose for the virtual coupling of the proxy sphere: position [m], velocity [m/s]."""
        k = self._sphere_index("pointer")
        tq, tqd = self.state.sphere_target_q.numpy(), self.state.sphere_target_qd.numpy()
        tq[world, k] = position
        tqd[world, k] = velocity
        self.state.sphere_target_q.assign(tq)
        self.state.sphere_target_qd.assign(tqd)

    def pointer_state(self, world: int = 0) -> tuple[np.ndarray, np.ndarray]:
        return self.sphere_state("pointer", world)

    # ---- fracture and cutting (docs/cutting.md) --------------------------------------------------------
    def set_blade(self, a, b, world: int | None = None, sweep: bool = True) -> None:
        """Move the blade to the segment a-b [m] (one world, or every world): the next step severs the edges that
        cross the quad it sweeps from its last pose to this one. The first call (or ``sweep=False``) only places
        it. From then on the scene's scripted motion ([blade] velocity) no longer moves it. Needs ``[blade]``."""
        from .kernels.fracture import BLADE_SET

        if not self.model.scene.blade.enabled:
            raise ValueError("set_blade needs a scene with [blade] enabled (blade.velocity = [0, 0, 0]: a blade moved "
                             "only by set_blade)")
        pose = np.array([a, b], dtype=np.float64)
        if pose.shape != (2, 3) or not np.isfinite(pose).all():
            raise ValueError(f"set_blade: a and b must be two finite 3-vectors, got {a!r}, {b!r}")
        if np.array_equal(pose[0], pose[1]):
            raise ValueError("set_blade: the blade's two ends must differ")
        if world is not None and (isinstance(world, bool) or not isinstance(world, (int, np.integer))
                                  or not 0 <= world < self.model.worlds):
            raise ValueError(f"set_blade: world must be an integer in 0..{self.model.worlds - 1}, got {world!r}")
        worlds = range(self.model.worlds) if world is None else [int(world)]
        st = self.state
        placed = st.blade_mode.numpy()[0] == BLADE_SET
        bset, bused = st.blade_set.numpy().copy(), st.blade_used.numpy().copy()
        for w in worlds:
            bset[w] = pose
            if not (sweep and placed):
                bused[w] = pose  # the next step's sweep starts here
        st.blade_set.assign(bset)
        st.blade_used.assign(bused)
        st.blade_mode.assign(np.array([BLADE_SET], np.int32))

    def surface_triangles(self, world: int = 0) -> np.ndarray:
        """[K, 3] the object's surface triangles of one world, wound outward: with fracture, the faces of its
        active tets that no other active tet shares (docs/cutting.md); else the boundary."""
        from .fracture import active_surface

        return active_surface(self, world)

    def cut_energy(self) -> np.ndarray:
        """[W] the energy [J] of what the last step cut in each world (docs/cutting.md §7): the Voigt springs of the
        edges the blade severed in it (at the step's start state) and the volume and area terms of the tets and
        surface triangles that went at its start (those of an edge broken the step before). Edges broken at their
        strain or plastic limit are not counted. Zeros without fracture and before the first step."""
        W = self.model.worlds
        if not self.model.features.fracture:
            return np.zeros(W)
        steps = self.state.world_step.numpy().astype(np.int64)
        slots = self.state.cut_energy.numpy()
        last = np.minimum(steps, self.state.fail_step.numpy()) - 1  # a failed world's last completed step
        out = slots[np.arange(W), np.maximum(last, 0) % 2].astype(np.float64)
        return np.where(last >= 0, out, 0.0)

    def edges_broken(self) -> np.ndarray:
        """[W] edges broken so far in each world (fracture and cutting; zeros without)."""
        if not self.model.features.fracture:
            return np.zeros(self.model.worlds, np.int64)
        return (self.state.edge_active.numpy() == 0).sum(axis=1).astype(np.int64)


def _count(name: str, value, minimum: int = 0) -> int:
    """A step count given by a caller: an integer (not a bool, not a float, not a string) >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def create_simulator(scenes: Scene | list[Scene], device=None, **options) -> Simulator:
    """The Simulator of the scenes (kept for callers of the first rounds: ``Simulator`` itself honours the scene's
    ``simulation.integrator`` now)."""
    return Simulator(scenes, device=device, **options)
