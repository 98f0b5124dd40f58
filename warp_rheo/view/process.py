"""The viewer in a process of its own: the solver's process only copies the state into shared memory.

:class:`ViewProcess` (the solver's side) starts the viewer's process (multiprocessing ``spawn``: a fresh
interpreter, no Warp in it) and waits until its page is served. The solver calls :meth:`ViewProcess.on_chunk`
between chunks (``sim.run(..., callback=view.on_chunk)``, or after each ``sim.step`` through :meth:`watch`). That
call is a clock read and a comparison except at the view's rate (``rate``, 30 Hz), and then only while a browser
is connected (the viewer's process writes its client count into the block's header): it copies the few state
arrays the page needs (points, Voigt fractions, spheres, step counters) into the shared block (a seqlock:
:mod:`.shm`); on a GPU the copy goes first into pinned host buffers behind an event and into the block at the
next chunk, so the solver never waits on the device for the view. At the same rate it reads the page's commands
(play, pause, step, reset, speed, parameter values) from a queue and hands them to ``on_command``.

The viewer's process (:func:`viewer_main`) runs at ``nice 10``, serves the viser page, polls the block at the
page's rate and draws a frame only when a new one came (the residual deformation and the contact force are
computed there, not in the solver's process). It exits when the parent asks (:meth:`ViewProcess.stop`), when the
parent dies (it watches the parent's pid; the process is also a daemon of the parent), and ignores SIGINT:
Ctrl-C is the parent's, which stops the viewer on its way out.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import sys
import threading
import time

import numpy as np

from . import shm as S

__all__ = ["ViewProcess", "ViewerError", "viewer_main", "surface_payload", "geometry_payload"]


class ViewerError(RuntimeError):
    """The viewer's process could not start or serve the page (one line)."""


def surface_payload(scene, lattice=None) -> dict:
    """What the viewer's page needs of a scene to draw it (picklable): the scene's tables, the surface."""
    if lattice is None and scene.object.mesh is None and len(scene.objects) == 1:
        from ..builder import build_lattice  # (no Warp in this process for a box)

        o = scene.object
        lattice = build_lattice(o.points_per_side, o.spacing, o.center)
    elif lattice is None:
        from ..model import object_lattice

        lattice = object_lattice(scene)
    return {"scene": scene.to_dict(), "scene_path": str(scene.path) if scene.path else None,
            "tris": np.asarray(lattice.tris), "tri_uv": np.asarray(lattice.tri_uv),
            "tri_face": np.asarray(lattice.tri_face), "points": np.asarray(lattice.points)}


def geometry_payload(sim, world: int = 0) -> dict:
    """What turns the block's arrays into frames (:class:`~.sampler.FrameGeometry`), picklable."""
    from .sampler import FrameGeometry

    g = FrameGeometry.of_simulator(sim, world)
    return {"edges": g.edges, "rest": g.rest, "a0": g.a0, "names": g.names, "dt": g.dt, "world": g.world,
            "fail_names": g.fail_names, "no_failure": g.no_failure,
            "surface": surface_payload(g.scene, sim.model.lattice)}


def _scene_of(payload: dict):
    from ..scene import scene_from_dict

    return scene_from_dict(payload["scene"], path=payload.get("scene_path"))


class ViewProcess:
    """The viewer's process and the solver's side of the shared frame block (see the module).

    ``scene``: what the page shows before the first frame (floor, spheres, camera). ``interactive``: the page has
    the live run's controls (play, step, reset, sliders), whose commands go to ``on_command(name, *args)``; without
    it (``--view`` on ``run``, ``paper``, ``haptic``) the page only watches. ``always``: copy and draw even without
    a browser (the benchmark's worst case). ``status``: a callable returning ``(playing, steps_per_second,
    messages)`` for the page's status line. Raises :class:`ViewerError` (one line) if the page cannot be served.
    """

    def __init__(self, scene, host: str = "127.0.0.1", port: int = 8080, rate: float = 30.0,
                 interactive: bool = False, on_command=None, status=None, always: bool = False,
                 title: str | None = None, ready_timeout: float = 120.0):
        if not rate > 0:
            raise ValueError(f"rate must be > 0 Hz, got {rate!r}")
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.on_command = on_command
        self.status = status
        self.sim = None
        self.generation = 0
        self.block: S.FrameBlock | None = None
        self.copies = 0
        self.commands = 0
        self._next = 0.0
        self._pending = None  # a GPU copy in flight: (event, host buffers)
        self._messages_sent = 0
        self._old_blocks: list = []
        self.gone = False  # the viewer's process ended by itself: the run goes on without it
        ctx = mp.get_context("spawn")
        self._commands = ctx.Queue()  # viewer -> solver
        self._info = ctx.Queue()  # solver -> viewer: bindings, messages
        self._events = ctx.Queue()  # viewer -> solver: ready / error
        # a small control block, there before the first binding: clients, stop, always
        self.control = S.FrameBlock({})
        self.control.ints[S.ALWAYS] = int(bool(always))
        cfg = {"host": host, "port": int(port), "rate": self.rate, "interactive": bool(interactive),
               "surface": surface_payload(scene), "control": self.control.spec(), "parent": os.getpid(),
               "title": title}
        self.proc = ctx.Process(target=viewer_main, args=(cfg, self._commands, self._info, self._events),
                                name="warp-rheo-view", daemon=True)
        self.proc.start()
        self.port = None
        end = time.monotonic() + ready_timeout
        while True:
            try:
                kind, value = self._events.get(timeout=0.2)
            except queue.Empty:
                kind = value = None
            if kind is None:
                if not self.proc.is_alive():
                    self._cleanup()
                    raise ViewerError(f"the viewer's process exited ({self.proc.exitcode}) before serving the page")
                if time.monotonic() > end:
                    self.stop()
                    raise ViewerError(f"the viewer's process did not serve the page within {ready_timeout:g} s")
                continue
            if kind == "ready":
                self.port, self.url = value
                break
            self.stop()
            raise ViewerError(value)

    # ---- the solver's side ------------------------------------------------------------------------------
    @property
    def always(self) -> bool:
        return bool(self.control.ints[S.ALWAYS])

    @always.setter
    def always(self, value: bool) -> None:
        self.control.ints[S.ALWAYS] = int(bool(value))

    def watching(self) -> bool:
        """A browser is connected (or ``always``)."""
        c = self.control.ints
        if c is None:  # stopped
            return False
        return bool(c[S.CLIENTS] or c[S.ALWAYS])

    def bind(self, sim) -> None:
        """Show ``sim`` from now on (a new or rebuilt simulator): a new generation, a new block if the shapes
        differ."""
        from .sampler import FIELDS

        self.generation += 1
        arrays = {k: getattr(sim.state, k).numpy() for k in FIELDS}  # the CPU: views; a GPU: one copy a binding
        fields = {k: (a.shape, a.dtype) for k, a in arrays.items()}
        if self.block is None or self.block.fields != {k: (tuple(s), d.str) for k, (s, d) in fields.items()}:
            if self.block is not None:
                self._old_blocks.append(self.block)  # the viewer may still hold it: removed at stop
            self.block = S.FrameBlock(fields)
        self.sim = sim
        self._pending = None
        self._host = None
        if sim.device.is_cuda:
            from .._warp import wp

            self._host = {k: wp.empty(getattr(sim.state, k).shape, dtype=getattr(sim.state, k).dtype, device="cpu",
                                      pinned=True) for k in FIELDS}
        self._info.put(("bind", self.generation, self.block.spec(), geometry_payload(sim)))
        self._next = 0.0

    def watch(self, sim):
        """``sim`` with :meth:`on_chunk` after each of its ``step`` calls (a haptic session steps by itself)."""
        step = sim.step

        def stepped(n: int = 1) -> None:
            step(n)
            self.on_chunk(sim)

        sim.step = stepped
        return sim

    def on_chunk(self, sim, done=None) -> None:
        """The solver's callback between chunks: at the view's rate, a copy if watched, and the page's commands."""
        if self._pending is not None:
            self._finish_copy()
        now = time.perf_counter()
        if now < self._next or self.gone:
            return
        self._next = now + self.period
        if not self.proc.is_alive():
            self.gone = True
            print(f"warning: the viewer's process ended ({self.proc.exitcode}); the run goes on without the page",
                  file=sys.stderr, flush=True)
            return
        self._poll()
        if sim is not self.sim:
            self.bind(sim)
        if not self.watching():
            return
        from .._warp import wp
        from .sampler import FIELDS

        if self._host is None:  # the CPU: the state arrays are host memory; one copy into the block
            self.block.write({k: getattr(sim.state, k).numpy() for k in FIELDS}, self.generation)
        else:  # a GPU: an asynchronous copy now, into the block at the next chunk
            for k in FIELDS:
                wp.copy(self._host[k], getattr(sim.state, k))
            self._pending = (sim.device.stream.record_event(), self.generation)
        self.copies += 1

    def _finish_copy(self) -> None:
        from .._warp import wp

        event, gen = self._pending
        self._pending = None
        if gen != self.generation:
            return
        wp.synchronize_event(event)  # recorded a chunk ago: long done
        self.block.write({k: v.numpy() for k, v in self._host.items()}, gen)

    def _poll(self) -> None:
        """The page's commands, and the status for it."""
        while True:
            try:
                cmd = self._commands.get_nowait()
            except (queue.Empty, OSError, ValueError):
                break
            self.commands += 1
            if self.on_command is not None:
                self.on_command(*cmd)
        if self.status is not None:
            playing, sps, messages = self.status()
            self.control.ints[S.PLAYING] = int(bool(playing))
            self.control.floats[S.STEPS_PER_SECOND] = float(sps or 0.0)
            if len(messages) > self._messages_sent:
                self._info.put(("messages", list(messages[self._messages_sent:])))
                self._messages_sent = len(messages)

    def set_control(self, name: str, value, key: str | None = None) -> None:
        """Set one of the page's controls in the viewer's process as a browser does (its callbacks run there):
        ``set_control("sliders", 500.0, key="material.kv")``, ``set_control("play", True)`` (tests)."""
        self._info.put(("gui", name, key, value))

    # for LiveRun, which also calls these of its sampler
    def start(self):
        return self

    def alive(self) -> bool:
        return self.proc.is_alive()

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the viewer's process to end, wait for it (kill it after ``timeout`` s), remove the blocks. Call it
        from the solver's thread, or once the solver no longer calls :meth:`on_chunk`."""
        self.gone = True  # on_chunk does nothing from now on
        self._pending = None
        if self.proc.is_alive():
            self.control.ints[S.STOP] = 1
            self.proc.join(timeout)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(5.0)
        self._cleanup()

    def _cleanup(self) -> None:
        for q in (self._commands, self._info, self._events):
            q.close()
            q.cancel_join_thread()
        for b in [*self._old_blocks, self.block, self.control]:
            if b is not None and b.ints is not None:
                b.close()
        self._old_blocks = []

    def __enter__(self) -> ViewProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


# ---- the viewer's process --------------------------------------------------------------------------------------

class RemoteRun:
    """The viewer's stand-in for the live run (what :class:`~.server.ViewServer` asks of ``live``): commands go to
    the solver's process through a queue, frames come from the shared block."""

    def __init__(self, surface: dict, commands, control: S.FrameBlock, interactive: bool):
        from .sampler import SurfaceInfo

        self.interactive = interactive
        self.scene = _scene_of(surface)
        self._surface = SurfaceInfo(self.scene, surface["tris"], surface["tri_uv"], surface["tri_face"],
                                    surface.get("points"))
        self._commands = commands
        self._control = control
        self.messages: list[str] = []
        self.sampler = _Frames()  # latest, color_scale
        self._speed = 1.0

    def surface_info(self):
        return self._surface

    # the live run's state as the solver reports it
    @property
    def playing(self) -> bool:
        return bool(self._control.ints[S.PLAYING])

    @property
    def steps_per_second(self) -> float:
        return float(self._control.floats[S.STEPS_PER_SECOND])

    def _send(self, *cmd) -> None:
        self._commands.put(cmd)

    def play(self) -> None:
        self._send("play")
        self._control.ints[S.PLAYING] = 1  # until the solver says otherwise

    def pause(self) -> None:
        self._send("pause")
        self._control.ints[S.PLAYING] = 0

    def step(self, n: int = 1) -> None:
        self._send("step", int(n))

    def reset(self) -> None:
        self._send("reset")

    def set_speed(self, speed: float) -> None:
        self._send("speed", float(speed))

    def set_overrides(self, overrides: dict) -> None:
        self._send("set", dict(overrides))


class _Frames:
    """Frames of the block's arrays (the residual deformation, the contact force) and the colour scale."""

    def __init__(self):
        self.latest = None
        self.frames = 0
        self._scale_max = 0.0
        self._floor = 0.0
        self.active = self.on_frame = None  # ViewServer sets them (the in-process sampler's hooks); unused here

    def make(self, raw, geometry, generation):
        from .sampler import make_frame

        fr = make_frame(raw, geometry, generation, self.latest)
        self._floor = geometry.scale_floor
        self._scale_max = max(self._scale_max, float(fr.plastic.max()) if fr.plastic.size else 0.0)
        self.latest = fr
        self.frames += 1
        return fr

    @property
    def color_scale(self) -> float:
        return max(self._scale_max, self._floor)


def _parent_watch(parent: int, stop: threading.Event) -> None:
    """End this process when its parent is gone (reparented: a new parent pid)."""
    while not stop.wait(0.5):
        if os.getppid() != parent:
            os._exit(0)


def viewer_main(cfg: dict, commands, info, events) -> None:
    """The viewer's process: serve the page, draw the frames the solver writes, until told to stop."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops us on its way out
    sys.stdout = sys.stderr  # viser's banner and notes: the run's stdout stays the run's
    try:
        os.nice(10)  # the solver first
    except OSError:
        pass
    done = threading.Event()
    threading.Thread(target=_parent_watch, args=(cfg["parent"], done), daemon=True).start()
    control = S.FrameBlock(**cfg["control"])
    try:
        from .sampler import FrameGeometry
        from .server import ViewServer

        live = RemoteRun(cfg["surface"], commands, control, cfg["interactive"])
        try:
            view = ViewServer(live=live, host=cfg["host"], port=cfg["port"])
        except OSError as e:
            events.put(("error", f"cannot serve the page: {e.strerror or e} (try another --port)"))
            return
        events.put(("ready", (view.port, view.url())))
    except Exception as e:  # one line for the parent
        events.put(("error", f"the viewer failed to start: {type(e).__name__}: {e}"))
        return
    block = None
    geometry = {}  # generation -> FrameGeometry
    period = 1.0 / cfg["rate"]
    try:
        while not control.ints[S.STOP]:
            t0 = time.perf_counter()
            while True:  # bindings and messages from the solver
                try:
                    msg = info.get_nowait()
                except queue.Empty:
                    break
                if msg[0] == "bind":
                    _, gen, spec, geo = msg
                    if block is None or block.name != spec["name"]:
                        if block is not None:
                            block.close()
                        block = S.FrameBlock(**spec)
                    surface = geo["surface"]
                    scene = _scene_of(surface)
                    geometry = {gen: FrameGeometry(scene, geo["edges"], geo["rest"], geo["a0"], geo["names"],
                                                   geo["dt"], geo["world"], geo["fail_names"], geo["no_failure"])}
                    from .sampler import SurfaceInfo

                    live._surface = SurfaceInfo(scene, surface["tris"], surface["tri_uv"], surface["tri_face"],
                                                 surface.get("points"))
                    live.scene = scene
                elif msg[0] == "messages":
                    live.messages.extend(msg[1])
                elif msg[0] == "gui":  # a test's stand-in for a browser: set a control as the page does
                    _, control_name, key, value = msg
                    handle = getattr(view, control_name)
                    (handle[key] if key is not None else handle).value = value
            clients = len(view.server.get_clients())
            control.ints[S.CLIENTS] = clients
            if block is not None and (clients or control.ints[S.ALWAYS]):
                got = block.read()
                if got is not None and got[1] in geometry:
                    seq, gen, raw = got
                    fr = live.sampler.make(raw, geometry[gen], gen)
                    view.on_frame(fr)
            done.wait(max(0.0, period - (time.perf_counter() - t0)))
    finally:
        done.set()
        try:
            view.stop()
        finally:
            if block is not None:
                block.close()
            control.close()
        sys.stdout.flush()
