"""Frames of a running simulation for the viewer, taken so that the solver never waits for the view.

:class:`StateSampler` is the handshake between the solver's thread and the view's: the view's thread asks for a
frame (at its own rate, 30-60 Hz, and only while someone is watching); the solver's thread, at its next chunk
boundary (``sim.run(..., callback=sampler.on_chunk)``, or :class:`LiveRun`'s loop), sees the request (one flag
test) and copies the few state arrays into the sampler's own host buffers (on a GPU an asynchronous copy into
pinned memory followed by an event); the view's thread then waits for that copy, not for the solver, and turns it
into a :class:`Frame` (residual deformation, contact force) while the solver runs on. Nobody asking: nothing is
copied.

:class:`LiveRun` runs a scene in a thread of its own for ``warp-rheo view SCENE``: play, pause, step, reset, the
pace (a multiple of real time, or as fast as it goes), and parameter changes, applied between chunks by building a
new :class:`~warp_rheo.sim.Simulator` of ``scene.with_overrides(...)`` that takes over the old one's state where
the structure allows (``save_state`` / ``load_state``).

The contact force shown is not a state field (the kernels clear ``sphere_f`` every step): it is the sphere's
change of momentum between two frames divided by the time between them, less its weight and, for the pointer, the
virtual coupling's force (the mean of its values at the two frames): the mean force the object (and the floor,
where the sphere touches it) exerted on the sphere over that interval [N].
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..analysis import edge_plastic_elongation
from ..usd_io import COLOR_SCALE_FLOOR

__all__ = ["Frame", "FrameGeometry", "StateSampler", "LiveRun", "SurfaceInfo", "contact_force", "coupling_force",
           "make_frame", "heat_colors", "TUNABLE", "FIELDS"]

# the parameters the page has sliders for; none is structural (model.STRUCTURAL_KEYS), so a rebuild keeps the state
TUNABLE = ("material.kv", "material.cv", "material.cd", "material.k_area", "material.k_volume")
FIELDS = _FIELDS = ("particle_q", "edge_voigt_fraction", "sphere_q", "sphere_qd", "sphere_target_q", "sphere_target_qd",
           "world_step", "fail_step", "fail_kind")

# the ramp of the USD stages' displayColor (usd_io: light grey, no residual deformation, to red at the scale)
GREY = np.array([0.8, 0.8, 0.8], np.float32)
RED = np.array([0.85, 0.05, 0.05], np.float32)


def heat_colors(values: np.ndarray, scale: float) -> np.ndarray:
    """Grey-to-red colours [..., 3] (0..1) of ``values`` with full red at ``scale``: the stages' displayColor."""
    s = np.clip(np.asarray(values, np.float32) * np.float32(1.0 / scale if scale > 0 else 0.0), 0.0, 1.0)
    return GREY + s[..., None] * (RED - GREY)


@dataclass
class Frame:
    """One sampled state of world ``world``: what the page draws."""

    step: int
    time: float  # [s]
    points: np.ndarray  # [N, 3] float32 object points [m]
    plastic: np.ndarray  # [N] residual (plastic) deformation at each point [m] (analysis.plastic_deformation)
    spheres: dict[str, np.ndarray] = field(default_factory=dict)  # name -> centre [3] [m]
    velocities: dict[str, np.ndarray] = field(default_factory=dict)  # name -> velocity [3] [m/s]
    force: dict[str, np.ndarray] = field(default_factory=dict)  # name -> contact force on it [3] [N] (see module)
    targets: dict[str, np.ndarray] = field(default_factory=dict)  # name -> coupling target [3] [m]
    target_velocities: dict[str, np.ndarray] = field(default_factory=dict)  # name -> [3] [m/s]
    coupling: dict[str, np.ndarray] = field(default_factory=dict)  # pointer: the virtual coupling's force [3] [N]
    generation: int = 0  # which simulator (a rebuild starts a new one)
    failed: str | None = None  # the watchdog's failure, if the world failed


def contact_force(prev: Frame, cur: Frame, name: str, scene) -> np.ndarray | None:
    """Mean force [N] the object and the floor exerted on sphere ``name`` between two frames of one simulator.

    ``m (v1 - v0) / (t1 - t0) - m g``, and for the pointer less the coupling ``k_vc (x_t - x) + c_vc (v_t - v)``
    averaged over the two frames. None where the frames are of different simulators or of one step.
    """
    if prev is None or prev.generation != cur.generation or cur.step <= prev.step or name not in cur.velocities:
        return None
    dt = cur.time - prev.time
    body = getattr(scene, name)
    m = float(body.mass)
    g = np.asarray(scene.simulation.gravity, np.float64)
    f = m * (cur.velocities[name] - prev.velocities[name]) / dt - m * g
    if name == "pointer":
        k, c = float(body.coupling_stiffness), float(body.coupling_damping)
        coupling = [k * (fr.targets[name] - fr.spheres[name]) + c * (fr.target_velocities[name] - fr.velocities[name])
                    for fr in (prev, cur)]
        f = f - np.mean(coupling, axis=0)
    return f


def coupling_force(fr: Frame, name: str, scene) -> np.ndarray:
    """The virtual coupling's force on the pointer [N]: ``k_vc (x_t - x) + c_vc (v_t - v)``; the device feels its
    opposite (docs/haptics.md)."""
    body = getattr(scene, name)
    k, c = float(body.coupling_stiffness), float(body.coupling_damping)
    return k * (fr.targets[name] - fr.spheres[name]) + c * (fr.target_velocities[name] - fr.velocities[name])


def tool_mesh(body) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices [V, 3] about the body's centre, faces [F, 3]) of a capsule or box body as it is simulated (its
    axis, its rotation, its outer size: the core grown by the radius); None for a sphere (drawn as one)."""
    import trimesh

    shape = getattr(body, "shape", "sphere")
    r = float(body.radius)
    if shape == "capsule":
        axis = np.asarray(body.axis, np.float64)
        axis = axis / np.linalg.norm(axis)
        m = trimesh.creation.capsule(height=2.0 * float(body.half_length), radius=r, count=[16, 16])
        z = np.array([0.0, 0.0, 1.0])
        c, v = float(z @ axis), np.cross(z, axis)
        if np.linalg.norm(v) < 1e-12:
            rot = np.diag([1.0, 1.0, 1.0 if c > 0 else -1.0])
        else:  # Rodrigues: z onto the axis
            k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
            rot = np.eye(3) + k + k @ k / (1.0 + c)
        return np.asarray(m.vertices) @ rot.T, np.asarray(m.faces)
    if shape == "box":
        from ..model import box_rotation

        m = trimesh.creation.box(extents=2.0 * (np.asarray(body.half_extents, np.float64) + r))
        return np.asarray(m.vertices) @ box_rotation(body).T, np.asarray(m.faces)
    return None


class SurfaceInfo:
    """What the page needs of a scene besides the frames: triangles, per-triangle texture values, floor, spheres."""

    def __init__(self, scene, tris: np.ndarray, tri_uv: np.ndarray | None, tri_face: np.ndarray | None,
                 points: np.ndarray | None = None):
        self.scene = scene
        # where the object is and how large (the floor's and the arrows' scale): from its rest points where given
        # (a mesh object, several objects), else the box's keys
        o = scene.object
        if points is not None and len(points):
            pts = np.asarray(points, np.float64)
            self.center = 0.5 * (pts.min(0) + pts.max(0))
            self.size = float(np.ptp(pts, axis=0).max())
        else:
            self.center = np.asarray(o.center, np.float64)
            self.size = float(o.spacing) * max(o.points_per_side)
        self.tris = np.asarray(tris, np.int64)
        self.texture = None  # [F] 0..1 height-map grey at each textured triangle's centre, NaN elsewhere
        t = scene.texture
        if t.enabled and t.height_map and tri_uv is not None and tri_face is not None:
            from ..builder import FACE_NAMES
            from ..textures import load_height_map

            img = load_height_map(t.height_map)
            uv = np.asarray(tri_uv, np.float64).reshape(len(self.tris), 3, 2).mean(axis=1)
            h, w = img.shape
            col = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
            row = np.clip(((1.0 - uv[:, 1]) * h).astype(int), 0, h - 1)
            on = np.isin(np.asarray(tri_face), [i for i, n in enumerate(FACE_NAMES) if n in t.faces])
            self.texture = np.where(on, img[row, col] / 255.0, np.nan)
        self.floor_y = float(scene.floor.y) if scene.floor.enabled else None
        self.spheres = {n: float(getattr(scene, n).radius) for n in ("sphere", "pointer")
                        if getattr(scene, n).enabled}
        self.tools = {n: tool_mesh(getattr(scene, n)) for n in self.spheres}  # None: drawn as a sphere
        self.spacing = float(scene.object.spacing)

    @classmethod
    def of_simulator(cls, sim) -> SurfaceInfo:
        lat = sim.model.lattice
        return cls(sim.model.scene, lat.tris, lat.tri_uv, lat.tri_face, sim.model.rest_points(0))


class FrameGeometry:
    """What turns a raw copy of the state arrays into a :class:`Frame` (no Warp: it travels to the viewer's
    process): the lattice's edges and rest points, the spheres' names, ``dt``, the scene (masses, coupling)."""

    def __init__(self, scene, edges, rest, a0: float, names, dt: float, world: int = 0, fail_names=None,
                 no_failure: int = 2**31 - 1):
        self.scene = scene
        self.world = int(world)
        self.edges = np.asarray(edges, np.int64)
        self.rest = np.asarray(rest, np.float64)
        n = len(self.rest)
        count = np.bincount(self.edges[:, 0], minlength=n) + np.bincount(self.edges[:, 1], minlength=n)
        self.inv_count = 1.0 / np.maximum(count, 1.0)
        self.a0 = float(a0)
        self.names = list(names)
        self.dt = float(dt)
        self.fail_names = dict(fail_names or {})
        self.no_failure = int(no_failure)
        self.scale_floor = COLOR_SCALE_FLOOR * float(scene.object.spacing)

    @classmethod
    def of_simulator(cls, sim, world: int = 0) -> FrameGeometry:
        from ..kernels.common import FAIL_NAMES, NO_FAILURE

        m = sim.model
        scene = m.scenes[world]
        lat = m.lattice
        return cls(scene, lat.edges, m.rest_points(world), scene.material.a0, m.sphere_names, m.dt, world, FAIL_NAMES,
                   NO_FAILURE)


def make_frame(raw: dict, g: FrameGeometry, generation: int, prev: Frame | None) -> Frame:
    """A :class:`Frame` of world ``g.world`` of the raw state arrays ``raw`` (``_FIELDS``); ``prev``: the frame
    before it (the contact force is the change of momentum between the two)."""
    w = g.world
    q = raw["particle_q"][w].astype(np.float64)
    e = edge_plastic_elongation(q, raw["edge_voigt_fraction"][w].astype(np.float64), g.edges, g.rest, g.a0)
    mag = np.abs(e)
    plastic = (np.bincount(g.edges[:, 0], mag, len(q)) + np.bincount(g.edges[:, 1], mag, len(q))) \
        * g.inv_count  # analysis.point_plastic_deformation, by bincount
    step = int(min(raw["world_step"][w], raw["fail_step"][w]))
    fr = Frame(step=step, time=step * g.dt, points=q.astype(np.float32), plastic=plastic, generation=generation)
    for k, name in enumerate(g.names):
        fr.spheres[name] = raw["sphere_q"][w, k].astype(np.float64)
        fr.velocities[name] = raw["sphere_qd"][w, k].astype(np.float64)
        fr.targets[name] = raw["sphere_target_q"][w, k].astype(np.float64)
        fr.target_velocities[name] = raw["sphere_target_qd"][w, k].astype(np.float64)
    if int(raw["fail_step"][w]) != g.no_failure:
        kind = g.fail_names.get(int(raw["fail_kind"][w]), "unknown")
        fr.failed = f"the watchdog stopped the world at step {step + 1} ({kind})"
    scene = g.scene
    for name in g.names:
        f = contact_force(prev, fr, name, scene)
        if f is not None:
            fr.force[name] = f
        elif prev is not None and name in prev.force and prev.generation == generation:
            fr.force[name] = prev.force[name]  # no step between the two frames: the last value stands
        if name == "pointer":
            fr.coupling[name] = coupling_force(fr, name, scene)
    return fr


class StateSampler:
    """Copies of a simulator's state, made by the solver's thread when the view's thread asks (see the module).

    The solver calls :meth:`on_chunk` (``sim.run(steps, callback=sampler.on_chunk)``); the view calls
    :meth:`sample` (blocking its own thread until the solver's next chunk, at most ``timeout`` s) or runs
    :meth:`start` to sample at ``rate`` Hz in a thread of its own, each frame going to ``on_frame``. With
    ``cpu_budget`` (a fraction of a core) the thread lowers its rate so that its CPU time, drawing included, stays
    within it.
    ``active()`` (default: always) says whether anyone is watching; while it is false nothing is asked or copied.
    """

    def __init__(self, sim, world: int = 0, rate: float = 30.0, on_frame=None, active=None,
                 cpu_budget: float | None = None):
        if not rate > 0:
            raise ValueError(f"rate must be > 0 Hz, got {rate!r}")
        if cpu_budget is not None and not 0 < cpu_budget <= 1:
            raise ValueError(f"cpu_budget must be a fraction of a core in (0, 1], got {cpu_budget!r}")
        self.cpu_budget = cpu_budget  # the share of a core the thread may take: it lowers its rate to stay within
        self.world = world
        self.rate = float(rate)
        self.on_frame = on_frame
        self.active = active or (lambda: True)
        self.generation = 0
        self.frames = 0  # frames made
        self.copies = 0  # copies the solver made
        self.cpu_seconds = 0.0  # CPU time of the sampling thread (frames and, through on_frame, the drawing)
        self.latest: Frame | None = None
        self._want = threading.Event()
        self._taken = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = None
        self._scale_max = 0.0
        self.bind(sim)

    # ---- the solver's side -----------------------------------------------------------------------------
    def on_chunk(self, sim, done=None) -> None:
        """Hand a copy to a waiting view (the solver's callback; one flag test when nobody waits)."""
        if not self._want.is_set():
            return
        from .._warp import wp

        with self._lock:
            if sim is not self.sim:
                return
            self._want.clear()
            for name in _FIELDS:
                wp.copy(self._host[name], getattr(sim.state, name))
            self._event = sim.device.stream.record_event() if sim.device.is_cuda else None
            self.copies += 1
        self._taken.set()

    # ---- the view's side -------------------------------------------------------------------------------
    def bind(self, sim) -> None:
        """Sample ``sim`` from now on (a rebuilt simulator): new buffers, a new generation."""
        from .._warp import wp

        with self._lock:
            self.sim = sim
            self.generation += 1
            pinned = sim.device.is_cuda
            self._host = {name: wp.empty(getattr(sim.state, name).shape, dtype=getattr(sim.state, name).dtype,
                                         device="cpu", pinned=pinned) for name in _FIELDS}
            self._event = None
            self._geometry = FrameGeometry.of_simulator(sim, self.world)
            self._scene = self._geometry.scene

    def sample(self, timeout: float = 1.0) -> Frame | None:
        """Ask the solver for a copy and make a frame of it; None if no chunk ended within ``timeout`` s."""
        self._taken.clear()
        self._want.set()
        if not self._taken.wait(timeout):
            self._want.clear()
            return None
        with self._lock:
            if self._event is not None:
                from .._warp import wp

                wp.synchronize_event(self._event)
            raw = {k: np.array(v.numpy(), copy=True) for k, v in self._host.items()}
            generation, scene = self.generation, self._scene
        return self._frame(raw, generation, scene)

    def take(self, sim) -> Frame:
        """A frame of ``sim`` now, in the calling thread (the solver's own, e.g. while paused)."""
        raw = {name: np.array(getattr(sim.state, name).numpy(), copy=True) for name in _FIELDS}
        return self._frame(raw, self.generation, self._scene)

    def _frame(self, raw: dict, generation: int, scene) -> Frame:
        fr = make_frame(raw, self._geometry, generation, self.latest)
        self._scale_max = max(self._scale_max, float(fr.plastic.max()) if fr.plastic.size else 0.0)
        self.latest = fr
        self.frames += 1
        return fr

    @property
    def _scale_floor(self) -> float:
        return self._geometry.scale_floor

    @property
    def color_scale(self) -> float:
        """[m] the residual deformation drawn fully red: the largest seen, at least the stages' floor."""
        return max(self._scale_max, self._scale_floor)

    def start(self) -> StateSampler:
        """Sample at ``rate`` Hz in a daemon thread while ``active()``; each frame to ``on_frame(frame)``."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="warp-rheo-view-sampler", daemon=True)
        self._thread.start()
        return self

    def period(self, cost: float = 0.0) -> float:
        """Seconds between two frames: ``1 / rate``, or longer where a frame's CPU time ``cost`` [s] would take more
        than ``cpu_budget`` of a core at that rate."""
        period = 1.0 / self.rate
        if self.cpu_budget is not None and cost > 0:
            period = max(period, cost / self.cpu_budget)
        return period

    def _loop(self) -> None:
        last = None
        cost = 0.0  # CPU seconds a frame, smoothed
        while not self._stop.is_set():
            period = self.period(cost)
            t0 = time.perf_counter()
            if self.active():
                c0 = time.thread_time()
                fr = self.sample(timeout=period)
                # a paused run: the same state again is not drawn again
                if fr is not None and self.on_frame is not None and (fr.step, fr.generation) != last:
                    last = (fr.step, fr.generation)
                    self.on_frame(fr)
                spent = time.thread_time() - c0
                self.cpu_seconds += spent
                if fr is not None:
                    cost = spent if cost == 0 else 0.8 * cost + 0.2 * spent
            self._stop.wait(max(0.0, period - (time.perf_counter() - t0)))

    def stop(self) -> None:
        self._stop.set()
        self._want.clear()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None


class LiveRun:
    """A scene run in its own thread, driven by the page: play/pause, step, reset, pace, parameter changes.

    ``speed``: simulated seconds per wall-clock second (1: real time); 0 or less: as fast as it goes. Parameter
    changes (:meth:`set_overrides`) are applied by the run's thread between chunks; a value that leaves the scene
    as it is rebuilds nothing. Messages for the page (a rebuild, a refused value, a failure) go to ``messages``.
    """

    def __init__(self, scene, device=None, path: str = "auto", chunk: int = 10, rate: float = 30.0,
                 active=None, on_frame=None, cpu_budget: float | None = None):
        from ..sim import Simulator

        self.device = device
        self.path = path
        self.chunk = max(1, int(chunk))
        self.scene = scene
        self.sim = Simulator(scene, device=device, path=path)
        self.sampler = StateSampler(self.sim, rate=rate, on_frame=on_frame, active=active, cpu_budget=cpu_budget)
        self.playing = False
        self.speed = 1.0
        self.messages: list[str] = []
        self.rebuilds = 0
        self._pending: dict = {}
        self._steps_asked = 0
        self._reset_asked = False
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = None
        self._clock = None  # (wall, sim time) where the pace was last set
        self.steps_per_second = 0.0

    interactive = True  # the page has the run's controls

    def surface_info(self) -> SurfaceInfo:
        return SurfaceInfo.of_simulator(self.sim)

    def attach(self, view) -> None:
        """Show the run in a viewer's process (:class:`~.process.ViewProcess`) instead of the in-process sampler:
        the run's thread hands it the state between chunks and runs the page's commands."""
        self.sampler.stop()
        view.on_command = self.command
        view.status = lambda: (self.playing, self.steps_per_second, self.messages)
        view.bind(self.sim)
        self.sampler = view

    def command(self, name: str, *args) -> None:
        """A command of the page: play, pause, step N, reset, speed X, set {key: value}."""
        if name == "play":
            self.play()
        elif name == "pause":
            self.pause()
        elif name == "step":
            self.step(*args)
        elif name == "reset":
            self.reset()
        elif name == "speed":
            self.set_speed(*args)
        elif name == "set":
            self.set_overrides(*args)
        else:
            self.messages.append(f"unknown command {name!r}")

    # ---- the page's side -------------------------------------------------------------------------------
    def play(self) -> None:
        self.playing = True
        self._clock = None
        self._wake.set()

    def pause(self) -> None:
        self.playing = False

    def step(self, n: int = 1) -> None:
        with self._lock:
            self._steps_asked += max(1, int(n))
        self._wake.set()

    def reset(self) -> None:
        with self._lock:
            self._reset_asked = True
        self._wake.set()

    def set_speed(self, speed: float) -> None:
        self.speed = float(speed)
        self._clock = None

    def set_overrides(self, overrides: dict) -> None:
        """Scene values (``{"material.kv": 500.0, "simulation.dt": 5e-4, "texture.enabled": False}``) for the
        next rebuild; applied between chunks."""
        with self._lock:
            self._pending.update(overrides)
        self._wake.set()

    # ---- the run's side --------------------------------------------------------------------------------
    def apply_pending(self) -> bool:
        """Rebuild the simulator if the pending values change the scene; True if it was rebuilt."""
        from ..errors import UserError
        from ..sim import Simulator

        with self._lock:
            pending, self._pending = self._pending, {}
        if not pending:
            return False
        changed = {k: v for k, v in pending.items() if self.scene.get(k) != v}
        if not changed:
            return False
        try:
            scene = self.scene.with_overrides(changed)
            sim = Simulator(scene, device=self.device, path=self.path)
        except (UserError, ValueError) as e:
            self.messages.append(f"not applied: {e}")
            return False
        saved = self.sim.save_state()
        try:
            sim.load_state(saved)
            kept = "state kept"
        except ValueError as e:
            kept = f"state not kept ({e})"
        self.scene, self.sim = scene, sim
        self.sampler.bind(sim)
        self.rebuilds += 1
        self._clock = None
        self.messages.append(f"rebuilt with {', '.join(f'{k}={v}' for k, v in changed.items())}: {kept}")
        return True

    def advance(self) -> int:
        """One pass of the run's loop: pending changes, reset, asked steps, and a chunk if playing; steps done."""
        self.apply_pending()
        with self._lock:
            reset, self._reset_asked = self._reset_asked, False
            asked, self._steps_asked = self._steps_asked, 0
        if reset:
            self.sim.reset()
            self._clock = None
        n = asked + (self.chunk if self.playing else 0)
        if n:
            t0 = time.perf_counter()
            self.sim.step(n)
            self.sampler.on_chunk(self.sim)
            self._rate(n, time.perf_counter() - t0)
            if self.sim.failures():
                self.playing = False
                f = self.sim.failures()[0]
                self.messages.append(f"failed at step {f['step']} ({f['kind']}): paused; reset or change a value")
        else:
            self.sampler.on_chunk(self.sim)  # paused: a waiting view still gets its frame
        return n

    def _rate(self, n: int, wall: float) -> None:
        if wall > 0:
            r = n / wall
            self.steps_per_second = r if not self.steps_per_second else 0.8 * self.steps_per_second + 0.2 * r

    def _pace(self) -> None:
        """Sleep so that simulated time runs at ``speed`` times the wall clock (not at all for speed <= 0)."""
        if not self.playing or self.speed <= 0:
            return
        now, t_sim = time.perf_counter(), self.sim.time
        if self._clock is None:
            self._clock = (now, t_sim)
            return
        ahead = (t_sim - self._clock[1]) / self.speed - (now - self._clock[0])
        if ahead > 0:
            self._stop.wait(min(ahead, 0.5))

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                n = self.advance()
            except Exception as e:  # the page shows it; the loop stays up for reset and other values
                self.playing = False
                self.messages.append(f"error: {type(e).__name__}: {e}")
                n = 0
            if n:
                self._pace()
            else:
                self._wake.wait(0.02)
                self._wake.clear()

    def start(self) -> LiveRun:
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="warp-rheo-view-solver", daemon=True)
        self._thread.start()
        self.sampler.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        self.sampler.stop()  # after the run's thread: it may be handing the sampler a frame
