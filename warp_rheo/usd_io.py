"""USD stages of a run (:class:`UsdRecorder`) and runs from a stage (:func:`scene_from_stage`).

A stage written by ``warp-rheo run SCENE --usd FILE --usd-every K`` holds::

    /World                         Xform, the default prim; every scene parameter as
                                   ``warp_rheo:scene:<section>:<key>``, the run as ``warp_rheo:run:*``
    /World/Object/Surface          Mesh: the surface triangles (topology once), points and extent every K steps,
                                   ``st`` (faceVarying), and per-point primvars (see below)
    /World/Object/Volume           TetMesh on the same points (invisible by default: it hides the surface)
    /World/Sphere, /World/Pointer  Sphere (or Capsule, or a scaled Cube for a box) with a time-sampled
                                   ``xformOp:translate``
    /World/Floor                   Mesh quad at ``floor.y``
    /World/Looks/*                 UsdPreviewSurface materials: the textured faces read the normal map (``normal``)
                                   and the height map (``displacement``), copied next to the stage

A ``.usdc`` or ``.usd`` stage is one binary file. A ``.usda`` stage is a readable text layer (all of the above but
the time samples) over a binary sublayer ``<stem>_samples.usdc`` next to it that holds the time samples: USD's
text writer would take longer than the simulation itself (``usdcat --flatten`` makes one text file).

Time: the time code of step ``n`` is ``n / K``, and ``timeCodesPerSecond = framesPerSecond = 1 / (K dt)``, so a
viewer's frame k is step k K and its clock is the simulation's. Time code 0 is the initial state. When the run's
length is not a multiple of K, the final state is one more sample at the fractional time code ``steps / K``.

Per-point primvars of the surface (vertex interpolation, one value per lattice point, sampled with the points):
``plasticDeformation`` [m], the residual deformation of :func:`warp_rheo.analysis.plastic_deformation` (the
series dampers' change of length, where the object stays dented); ``recoverableDeformation`` [m], the same mean
over the point's edges of the Voigt elements' change of length ``|a X - a0 X0|`` (what springs back); and
``displayColor``, a grey-to-red ramp of ``plasticDeformation`` up to ``warp_rheo:run:colorScale``, which the
materials read, so that any viewer shows the dents. The scale is the run's largest ``plasticDeformation``, but at
least ``COLOR_SCALE_FLOOR`` (1e-4) times the lattice spacing: an object nothing touched (a float32 lattice at
coordinates of order 1 m carries ~1e-7 m of rounding in its dampers' lengths) stays grey instead of showing its
rounding noise in full red, while the paper's dent (1 mm, ~2e-3 of the spacing) is red.

Which file to hand to another program: the single ``.usdc`` (or ``.usd``) file is the portable stage, since every
reader opens one binary layer. The ``.usda`` form is a text root layer whose time samples live in a sublayer; only a
reader that composes sublayers (usdview, ``pxr.Usd``, Omniverse) sees the animation in it. :func:`flatten_stage`
makes one file of it (as ``usdcat --flatten`` does where USD's tools are installed; the usd-core wheel has none).
Both forms author ``timeCodesPerSecond`` and ``framesPerSecond`` on every layer, so a player's frame rate is the
recording's (100 fps for K = 10 at 1 ms) rather than USD's default of 24.

Recording stays off the hot loop. :meth:`UsdRecorder.on_chunk` copies the state into a block of samples (a NumPy
copy on the CPU; on a GPU a device-to-device copy queued behind the step, the state reaching the host 64 samples
at a time; only the 4-byte step counter is read each chunk). Where this process may use 4 or more cores, full
blocks go, without blocking, through a pipe to a writer process (``python -m warp_rheo.usd_io --writer``) that
authors them on another core while the simulation runs, and :meth:`UsdRecorder.finish` sends the rest and waits
for the file. Otherwise (or if that process fails) the same writer runs in this process at ``finish``.

Python API::

    from warp_rheo.usd_io import UsdRecorder, scene_from_stage
    sim = Simulator(scene)
    recorder = UsdRecorder(sim, "drop.usda", every=10)
    result = sim.run(1000, on_chunk=recorder.on_chunk, chunk=10)
    recorder.finish(result)
    again = scene_from_stage("drop.usda")      # the same Scene, ready to re-run
"""

from __future__ import annotations

import collections
import json
import os
import pickle
import select
import shutil
import subprocess
import sys
import traceback
import warnings
from pathlib import Path

import numpy as np

from .errors import UserError
from .scene import SCHEMA, Scene, SceneError, scene_from_dict

__all__ = ["UsdError", "UsdRecorder", "scene_from_stage", "read_stage_tables", "check_usd_path",
           "samples_layer_path", "flatten_stage", "USD_SUFFIXES", "SCENE_PREFIX", "RUN_PREFIX", "COLOR_SCALE_FLOOR"]

USD_SUFFIXES = (".usd", ".usda", ".usdc")
SCENE_PREFIX = "warp_rheo:scene:"
RUN_PREFIX = "warp_rheo:run:"
WORLD = "/World"
_BLOCK_BYTES = 64 << 20  # memory of one block of samples at most
_MAX_BLOCK = 64  # samples per block: on a GPU, at most one host synchronisation every 64 samples
_AUTHOR_ROWS = 256  # samples per batch of the writer's NumPy work
_BACKGROUND_CORES = 4  # a writer process by default only where it need not share a core with the simulation
COLOR_SCALE_FLOOR = 1e-4  # displayColor's full red is at least this fraction of the lattice spacing (see above)


class UsdError(UserError):
    """A USD path that cannot be written, or a stage that cannot be re-run; the message names the file."""


def check_usd_path(path: str | Path) -> Path:
    """The stage path, checked before a run starts: a USD extension and an existing, writable folder."""
    p = Path(path)
    if p.suffix.lower() not in USD_SUFFIXES:
        raise UsdError(f"--usd {path}: a USD stage needs the extension .usda (text), .usdc (binary) or .usd")
    folder = p.parent
    if not folder.is_dir():
        raise UsdError(f"--usd {path}: folder {folder} does not exist")
    if p.is_dir():
        raise UsdError(f"--usd {path}: is a folder, not a file")
    probe = folder / f".{p.name}.{os.getpid()}.write_test"
    try:
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UsdError(f"--usd {path}: folder {folder} is not writable ({e.strerror})") from None
    if p.exists() and not os.access(p, os.W_OK):
        raise UsdError(f"--usd {path}: the file exists and is not writable")
    return p


def samples_layer_path(path: str | Path) -> Path:
    """Where a ``.usda`` stage keeps its time samples: a binary layer next to it."""
    path = Path(path)
    return path.with_name(f"{path.stem}_samples.usdc")


# ---- recording (the simulation's process) --------------------------------------------------------------------

class _Samples:
    """Copies of one world's state at chosen steps, in blocks of ``slots`` samples.

    On the CPU a sample is a NumPy copy from live views of the state (microseconds). On a GPU it is a
    device-to-device copy into a device block, queued behind the step; a full block moves to the host in one
    transfer. ``on_block(steps, fields)`` sees each block once it is on the host.
    """

    FIELDS = ("particle_q", "point_deformation", "sphere_q")
    FRACTURE_FIELDS = ("face_side", "tet_active")  # the surface's topology, where it changes (docs/cutting.md)

    def __init__(self, state, world: int, on_block=None, on_host: bool | None = None, fracture: bool = False):
        from ._warp import wp

        self._wp = wp
        self.state = state
        self.world = world
        self.on_block = on_block
        names = self.FIELDS + (self.FRACTURE_FIELDS if fracture else ())
        self.src = {k: getattr(state, k) for k in names if getattr(state, k).shape[1]}
        cpu = all(a.device.is_cpu for a in self.src.values()) and state.world_step.device.is_cpu
        self.on_host = cpu if on_host is None else bool(on_host and cpu)
        per_sample = sum(a.shape[1] * wp.types.type_size_in_bytes(a.dtype) for a in self.src.values())
        self.slots = int(np.clip(_BLOCK_BYTES // max(per_sample, 1), 1, _MAX_BLOCK))
        self.views = {k: a.numpy() for k, a in self.src.items()} if self.on_host else {}
        self._step_src = state.world_step
        self._step_view = state.world_step.numpy() if self.on_host else None
        self.blocks = self._new_blocks()
        self.host: dict[str, list[np.ndarray]] = {k: [] for k in self.src}
        self.steps: list[int] = []
        self.used = 0

    def _new_blocks(self) -> dict:
        if self.on_host:
            return {k: np.empty((self.slots, *v.shape[1:]), v.dtype) for k, v in self.views.items()}
        return {k: self._wp.empty((self.slots, a.shape[1]), dtype=a.dtype, device=a.device)
                for k, a in self.src.items()}

    def current_step(self) -> int:
        """Steps the recorded world has completed (a synchronising read on a GPU)."""
        ws = self.state.world_step
        if not self.on_host:
            return int(ws.numpy()[self.world])
        if ws is not self._step_src:
            self._step_src, self._step_view = ws, ws.numpy()
        return int(self._step_view[self.world])

    def record(self, step: int) -> None:
        if self.used == self.slots:
            self._flush()
        s, w = self.used, self.world
        for k, block in self.blocks.items():
            a = getattr(self.state, k)
            if self.on_host:
                if a is not self.src[k]:  # the state array was replaced: view the new one
                    self.src[k], self.views[k] = a, a.numpy()
                block[s] = self.views[k][w]
            else:
                n = a.shape[1]
                self._wp.copy(block, a, dest_offset=s * n, src_offset=w * n, count=n)
        self.used += 1
        self.steps.append(step)

    def _flush(self) -> None:
        if self.used == 0:
            return
        full = self.used == self.slots
        fields = {}
        for k, block in self.blocks.items():
            if self.on_host:
                fields[k] = block if full else block[:self.used].copy()
            else:
                fields[k] = block.numpy()[:self.used].copy()
            self.host[k].append(fields[k])
        if full and self.on_host:
            self.blocks = self._new_blocks()
        steps = np.asarray(self.steps[len(self.steps) - self.used:], dtype=np.int64)
        self.used = 0
        if self.on_block is not None:
            self.on_block(steps, fields)

    def arrays(self) -> dict[str, np.ndarray]:
        """[samples, count(, 3)] arrays of every field (the state's precision), and ``steps`` [samples]."""
        self._flush()
        out = {k: np.concatenate(v) for k, v in self.host.items()}
        self.host = {k: [a] for k, a in out.items()}
        out["steps"] = np.asarray(self.steps, dtype=np.int64)
        return out


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _rest_points(sim, world: int) -> np.ndarray:
    # the lattice at the world's spacing and centre, as analysis.plastic_deformation takes it
    return sim.model.rest_points(world)


def _stage_spec(sim, path: Path, every: int, world: int, split: bool) -> dict:
    """Everything the writer needs besides the samples, as plain picklable data."""
    from . import __version__

    scene = sim.model.scenes[world]
    lat = sim.model.lattice
    spec = {"path": str(path.resolve()), "split": split, "every": every, "world": world, "version": __version__,
            "device": str(sim.device), "tables": scene.to_dict(), "scene_file": str(scene.path) if scene.path else None,
            "sphere_names": list(sim.model.sphere_names), "rest": _rest_points(sim, world),
            "lattice": {"edges": lat.edges, "tris": lat.tris, "tets": lat.tets, "tri_uv": lat.tri_uv,
                        "tri_face": lat.tri_face}}
    from .model import image_bands, texture_atlas

    if sim.model.features.textured and len(image_bands(scene)) > 1:
        # objects with their own images: the material shows the kernels' atlas of them, at the atlas uv
        height, normal, uv = texture_atlas(scene, lat)
        spec["atlas"] = {"height": height.astype(np.uint8), "normal": normal.astype(np.uint8)}
        spec["lattice"]["tri_uv"] = uv
    if sim.model.features.fracture:  # every tet face, for the surface of the active tets (docs/cutting.md)
        from .fracture import declared_face_uv, topology

        spec["lattice"]["faces"] = topology(lat)["faces"]
        # the uv of each (a boundary face its triangle's, the atlas uv where there is one), time-sampled with the
        # topology
        spec["lattice"]["face_uv"] = declared_face_uv(lat, spec["lattice"]["tri_uv"])
    return spec


def _run_record(result, world: int) -> dict:
    if result is None:
        return {}
    fails = [f for f in result.failures if f["world"] == world]
    return {"wall_seconds": float(result.wall_seconds),
            "failure": f"step {fails[0]['step']}: {fails[0]['kind']}" if fails else None}


class _RecordSource:
    """What a sample copies: the state's points and spheres, and per-point deformation computed on the device
    (two floats a point instead of the edge state, and no NumPy work per sample on the host)."""

    def __init__(self, sim, world: int):
        from ._warp import wp
        from .kernels.observe import deformation_kernels

        self._wp, self.sim, self.world = wp, sim, world
        m = sim.model
        lat = m.lattice
        sc = m.scalar
        np_scalar = np.float64 if sc == wp.float64 else np.float32
        vec2 = wp.types.vector(2, sc)
        rest = _rest_points(sim, world)
        dev = sim.device
        self._edges = m.edge_indices_array()  # a lean model's: this recorder's own upload
        self._rest = wp.array(np.linalg.norm(rest[lat.edges[:, 1]] - rest[lat.edges[:, 0]], axis=1).astype(np_scalar),
                              dtype=sc, device=dev)
        count = np.maximum(np.bincount(lat.edges.ravel(), minlength=lat.point_count), 1)
        self._inv_count = wp.array((1.0 / count).astype(np_scalar), dtype=sc, device=dev)
        self._a0 = sc(m.scenes[world].material.a0)
        self._acc = wp.zeros((1, lat.point_count), dtype=vec2, device=dev)
        self.point_deformation = wp.zeros((m.worlds, lat.point_count), dtype=vec2, device=dev)
        self._kernels = deformation_kernels(sc, dev.is_cpu)

    def __getattr__(self, name):  # particle_q, sphere_q, world_step: the live state arrays
        return getattr(self.sim.state, name)

    def update(self) -> None:
        """Compute the per-point deformation of the current state (launches recorded once, replayed cheaply)."""
        wp, st = self._wp, self.sim.state
        key = (st.particle_q.ptr, st.edge_voigt_fraction.ptr)
        if getattr(self, "_cmds_key", None) != key:
            args = [self.world, self._edges, self._rest, self._inv_count, self._a0, st.particle_q,
                    st.edge_voigt_fraction, self._acc, self.point_deformation]
            dev = self.sim.device
            if len(self._kernels) == 1:
                self._cmds = [wp.launch(self._kernels[0], 1, args, device=dev, record_cmd=True)]
            else:
                self._cmds = [wp.launch(self._kernels[0], len(self._rest), args, device=dev, record_cmd=True),
                              wp.launch(self._kernels[1], len(self._inv_count), [self.world, self._inv_count,
                                        self._acc, self.point_deformation], device=dev, record_cmd=True)]
            self._cmds_key = key
        for cmd in self._cmds:
            cmd.launch()


class UsdRecorder:
    """Record a Simulator's run as a USD stage: a sample every ``every`` steps, authored off the hot loop.

    Args:
        sim: the Simulator (any precision, any device); one world of it is recorded.
        path: the stage file, ``.usda`` (text), ``.usdc`` or ``.usd`` (binary). Checked here, before the run.
        every: K, steps between samples (the stage's frame).
        world: which world of a batched Simulator.
        samples_layer: where the time samples go: "auto" (a ``.usda`` keeps them in a binary sublayer
            ``<stem>_samples.usdc`` next to it; ``.usdc`` and ``.usd`` hold everything), True (always a sublayer)
            or False (always one file, also a slow-to-write text one).
        background: author the stage while the simulation runs: "auto" (a writer process where this process may
            use at least 4 cores, so that the writer has one to itself; else everything at ``finish``), "process",
            "thread" (a writer thread: measured slower than writing at the end on 2 cores, the GIL is shared),
            True (= "process"), or False (all at ``finish``, in this process). The stage is the same.

    The initial state is sampled here. Pass :meth:`on_chunk` to ``Simulator.run(..., on_chunk=...,
    chunk=every)`` (any chunk that divides ``every`` works), then call :meth:`finish`.
    """

    def __init__(self, sim, path: str | Path, every: int = 10, world: int = 0, samples_layer: bool | str = "auto",
                 background: bool | str = "auto"):
        if isinstance(every, bool) or not isinstance(every, int | np.integer) or every < 1:
            raise UsdError(f"--usd-every: expected a positive number of steps, got {every!r}")
        if not 0 <= world < sim.model.worlds:
            raise UsdError(f"world {world}: the simulator has {sim.model.worlds} world(s)")
        self.path = check_usd_path(path)
        self.sim = sim
        self.every = int(every)
        self.world = int(world)
        split = self.path.suffix.lower() == ".usda" if samples_layer == "auto" else bool(samples_layer)
        self._spec = _stage_spec(sim, self.path, self.every, self.world, split)
        if background == "auto":
            cores = _usable_cores()
            background = "process" if cores >= _BACKGROUND_CORES else False
        if background is True:
            background = "process"
        self._writer = _WriterProcess.start(self._spec) if background == "process" else None
        self._thread = _WriterThread(self._spec) if background == "thread" else None
        self._source = _RecordSource(sim, self.world)
        self._samples = _Samples(self._source, self.world, on_block=self._on_block,
                                 fracture=sim.model.features.fracture)
        self._warned = False
        self.first_step = self._samples.current_step()
        self._source.update()
        self._samples.record(self.first_step)

    @property
    def sample_count(self) -> int:
        return len(self._samples.steps)

    @property
    def background(self) -> bool:
        """Whether a writer process or thread is authoring the stage."""
        return (self._writer is not None and self._writer.alive) or self._thread is not None

    def _on_block(self, steps, fields) -> None:
        if self._writer is not None:
            self._writer.send(("samples", steps, fields))
        elif self._thread is not None:
            self._thread.queue.put((steps, fields))

    def on_chunk(self, done: int | None = None) -> None:
        """Sample the state if it lies on the K-step grid.

        ``done`` (the steps this run has completed, as ``Simulator.run`` passes it) saves reading the step
        counter back from the device, which on a GPU would wait for the queued steps every chunk.
        """
        step = self.first_step + int(done) if done is not None else self._samples.current_step()
        last = self._samples.steps[-1]
        if step != last and (step - self.first_step) % self.every == 0:
            self._source.update()
            self._samples.record(step)
        elif (step - self.first_step) // self.every > (last - self.first_step) // self.every and not self._warned:
            self._warned = True
            warnings.warn(f"{self.path}: on_chunk was not called at step {step - (step - self.first_step) % self.every}"
                          f"; pass chunk={self.every} (or a divisor) to Simulator.run", stacklevel=2)
        if self._writer is not None:
            self._writer.pump()

    def finish(self, result=None) -> Path:
        """Sample the final state if it is off the grid, then complete and write the stage; returns its path.

        ``result`` (the RunResult) adds the loop's wall time and any failure to the stage's run record.
        """
        step = self._samples.current_step()
        if step != self._samples.steps[-1]:
            self._source.update()
            self._samples.record(step)
        data = self._samples.arrays()  # the last block also goes to the writer process
        run = _run_record(result, self.world)
        thread, self._thread = self._thread, None
        if thread is not None:
            return thread.finish(run, self.path)
        writer, self._writer = self._writer, None
        if writer is not None:
            reply = writer.finish(run)
            if reply is not None and reply[0] == "ok":
                return self.path
            if reply is not None and reply[0] == "error":
                raise UsdError(reply[1])
            # the writer process broke: write here, where an error has our traceback
            why = reply[1].strip().splitlines()[-1] if reply else "it stopped"
            warnings.warn(f"{self.path}: the USD writer process failed ({why}); writing the stage here",
                          stacklevel=2)
        stage = _StageWriter(self._spec)
        steps = data.pop("steps")
        for b in range(0, len(steps), _AUTHOR_ROWS):
            stage.add(steps[b:b + _AUTHOR_ROWS], {k: v[b:b + _AUTHOR_ROWS] for k, v in data.items()})
        stage.finish(run)
        return self.path

    def close(self) -> None:
        """Abandon the recording: stop the writer process or thread, write nothing."""
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.abort()
        thread, self._thread = getattr(self, "_thread", None), None
        if thread is not None:
            thread.queue.put(None)


class _WriterThread:
    """The stage writer on a thread of this process: blocks of samples arrive on a queue as they reach the host."""

    def __init__(self, spec: dict):
        import queue
        import threading

        self.queue: queue.Queue = queue.Queue()
        self.error: BaseException | None = None
        self.stage = _StageWriter(spec)
        self.thread = threading.Thread(target=self._loop, name="warp_rheo-usd-writer", daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while True:
            item = self.queue.get()
            if item is None:
                return
            if self.error is None:
                try:
                    self.stage.add(*item)
                except BaseException as e:  # reported by finish()
                    self.error = e

    def finish(self, run: dict, path: Path) -> Path:
        self.queue.put(None)
        self.thread.join()
        if self.error is not None:
            raise UsdError(f"{path}: writing the stage failed: {self.error}") from self.error
        self.stage.finish(run)
        return path

    def __del__(self):
        try:
            self.close()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass


class _WriterProcess:
    """The stage writer in a child Python (``python -m warp_rheo.usd_io --writer``), fed through a pipe.

    Messages are pickles: ("stage", spec), then ("samples", steps, fields) per block, then ("finish", run), which
    the child answers with one pickle: ("ok", "") | ("error", message) | ("crash", traceback). The parent writes the
    pipe without blocking (a still-starting or busy writer never stalls the simulation); what the pipe does not take
    waits here and goes out on the next ``pump``.
    """

    _CHUNK = 1 << 20  # bytes per write call

    def __init__(self, spec: dict):
        root = str(Path(__file__).resolve().parent.parent)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        self.proc = subprocess.Popen([sys.executable, "-m", "warp_rheo.usd_io", "--writer"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=env)
        self._fd = self.proc.stdin.fileno()
        try:
            os.set_blocking(self._fd, False)
        except OSError:  # pragma: no cover - a platform without non-blocking pipes: writes block
            pass
        self._pending: collections.deque = collections.deque()
        self.alive = True
        self.send(("stage", spec))

    @classmethod
    def start(cls, spec: dict) -> _WriterProcess | None:
        try:
            return cls(spec)
        except OSError:
            return None

    def send(self, message) -> None:
        if self.alive:
            self._pending.append(memoryview(pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)))
            self.pump()

    def pump(self, wait: bool = False) -> None:
        """Write what the pipe takes now (``wait``: all of it)."""
        while self.alive and self._pending:
            buf = self._pending[0]
            try:
                n = os.write(self._fd, buf[:self._CHUNK])
            except BlockingIOError:
                if not wait:
                    return
                if self.proc.poll() is not None:  # it ended without reading all: broken
                    self.alive = False
                    return
                select.select([], [self._fd], [], 1.0)
                continue
            except OSError:  # the writer process is gone
                self.alive = False
                self._pending.clear()
                return
            self._pending[0] = buf[n:]
            if n == len(buf):
                self._pending.popleft()

    def finish(self, run: dict):
        """Send the end of the run and wait for the stage; the child's reply, or None if it broke."""
        self.send(("finish", run))
        self.pump(wait=True)
        reply = None
        try:
            self.proc.stdin.close()
            if self.alive:
                reply = pickle.load(self.proc.stdout)
        except Exception:
            reply = None
        self.abort()
        return reply

    def abort(self) -> None:
        self.alive = False
        for stream in (self.proc.stdin, self.proc.stdout):
            try:
                stream.close()
            except OSError:
                pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:  # pragma: no cover
            self.proc.kill()
            self.proc.wait()


def _writer_main() -> int:
    """The writer process: read messages from stdin, author, write the stage, answer on stdout."""
    inp = sys.stdin.buffer
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # anything printed here goes to stderr: the pipe carries the reply alone
    writer, failure = None, None
    while True:
        try:
            message = pickle.load(inp)
        except (EOFError, pickle.UnpicklingError):
            return 0  # the run was abandoned: nothing to write
        kind = message[0]
        if failure is None:
            try:
                if kind == "stage":
                    writer = _StageWriter(message[1])
                elif kind == "samples":
                    writer.add(message[1], message[2])
                elif kind == "finish":
                    writer.finish(message[1])
            except UserError as e:
                failure = ("error", str(e))
            except Exception:
                failure = ("crash", traceback.format_exc())
        if kind == "finish":
            pickle.dump(failure or ("ok", ""), out)
            out.flush()
            return 0


# ---- derived per-point fields ------------------------------------------------------------------------------

_GREY = np.array([0.8, 0.8, 0.8], np.float32)
_RED = np.array([0.85, 0.05, 0.05], np.float32)


def _heat(values: np.ndarray, scale: float) -> np.ndarray:
    """displayColor ramp: light grey (no residual deformation) to red (``scale`` and above), [..., 3] float32."""
    s = np.clip(values * np.float32(1.0 / scale if scale > 0 else 0.0), 0.0, 1.0, dtype=np.float32)
    return _GREY + s[..., None] * (_RED - _GREY)


# ---- stage authoring (the writer) ------------------------------------------------------------------------------

class _StageWriter:
    """Authors one stage from a spec (:func:`_stage_spec`): structure at once, samples block by block, the rest and
    the files at :meth:`finish`. Runs in the writer process, or in the simulation's process as a fallback."""

    def __init__(self, spec: dict):
        from pxr import Sdf, Usd, UsdGeom, UsdPhysics

        self.spec = spec
        self.path = path = Path(spec["path"])
        self.every = spec["every"]
        self.scene = scene = scene_from_dict(spec["tables"])
        self.rest = spec["rest"]
        self.edges = spec["lattice"]["edges"]
        # samples per batch of NumPy work: about 64 B per edge and sample of temporaries, within _BLOCK_BYTES
        self.rows = int(np.clip(_BLOCK_BYTES // max(64 * len(self.edges), 1), 1, _AUTHOR_ROWS))
        self.rate = 1.0 / (self.every * scene.dt)
        self.tex = _copy_textures(scene, path)
        shown = dict(self.tex)
        if spec.get("atlas"):  # textures per object: the images the material shows (the scene keeps its own)
            from .textures import save_png

            for key, role in (("height_map", "height"), ("normal_map", "normal")):
                if getattr(scene.texture, f"use_{role}"):
                    dst = path.parent / f"{path.stem}_atlas_{role}.png"
                    save_png(dst, spec["atlas"][role])
                    shown[key] = f"./{dst.name}"

        self.root = Sdf.Layer.CreateAnonymous(path.suffix)  # held here: it outlives the stages opened on it
        stage = Usd.Stage.Open(self.root)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
        stage.SetTimeCodesPerSecond(self.rate)
        stage.SetFramesPerSecond(self.rate)
        root = UsdGeom.Xform.Define(stage, WORLD)
        stage.SetDefaultPrim(root.GetPrim())
        _author_scene(root.GetPrim(), scene, self.tex)
        looks = _author_materials(stage, scene, shown, spec["sphere_names"])
        sampled = _author_object(stage, spec["lattice"], scene, looks)
        for k, op in enumerate(_author_spheres(stage, spec["sphere_names"], scene, looks)):
            sampled[f"sphere{k}"] = op
        _author_floor(stage, scene, self.rest, looks)

        self.layer = self.root
        if spec["split"]:
            self.layer = Sdf.Layer.CreateAnonymous(".usdc")
            # the root's clock, or USD would rescale this sublayer's time codes
            self.layer.timeCodesPerSecond = self.layer.framesPerSecond = self.rate
            for attr in sampled.values():
                prim_spec = Sdf.CreatePrimInLayer(self.layer, attr.GetPrim().GetPath())
                Sdf.AttributeSpec(prim_spec, attr.GetName(), attr.GetTypeName())
        self.paths = {k: a.GetPath() for k, a in sampled.items()}
        self.faces = spec["lattice"].get("faces")  # fracture: the topology is time-sampled where it changes
        self._topology_key = None
        self.steps: list[np.ndarray] = []
        self.plastic: list[np.ndarray] = []

    def add(self, steps: np.ndarray, fields: dict) -> None:
        """Author a block of samples: ``steps`` [B] and the state fields of :class:`_Samples`."""
        steps = np.asarray(steps, dtype=np.int64)
        for b in range(0, len(steps), self.rows):
            self._add(steps[b:b + self.rows], {k: v[b:b + self.rows] for k, v in fields.items()})

    def _add(self, steps: np.ndarray, fields: dict) -> None:
        from pxr import Gf, Sdf, Vt

        q = fields["particle_q"]
        deformation = fields["point_deformation"].astype(np.float32)  # [B, N, 2], computed on the device
        plastic, recoverable = deformation[..., 0], deformation[..., 1]
        self.steps.append(steps)
        self.plastic.append(plastic)
        q = q.astype(np.float32)
        extent = np.stack([q.min(axis=1), q.max(axis=1)], axis=1)
        spheres = fields.get("sphere_q")
        layer, paths = self.layer, self.paths
        with Sdf.ChangeBlock():  # plain Sdf edits: one change notification for the block
            for k, step in enumerate(steps):
                t = float(step) / self.every
                pts = Vt.Vec3fArray.FromNumpy(q[k])
                ext = Vt.Vec3fArray.FromNumpy(extent[k])
                for name, value in (("points", pts), ("extent", ext), ("volume_points", pts),
                                    ("volume_extent", ext), ("plasticDeformation", Vt.FloatArray.FromNumpy(plastic[k])),
                                    ("recoverableDeformation", Vt.FloatArray.FromNumpy(recoverable[k]))):
                    layer.SetTimeSample(paths[name], t, value)
                if spheres is not None:
                    for j in range(spheres.shape[1]):
                        layer.SetTimeSample(paths[f"sphere{j}"], t, Gf.Vec3d(*spheres[k, j].tolist()))
                if self.faces is not None and "face_side" in fields:
                    self._add_topology(t, fields["face_side"][k], fields["tet_active"][k])

    def _add_topology(self, t: float, side: np.ndarray, tet_active: np.ndarray) -> None:
        """Fracture and cutting: the surface of the active tets (outward) and the active tets, a new time sample of
        the face indices wherever they changed since the last one (held in between)."""
        from pxr import Vt

        key = (side.tobytes(), tet_active.tobytes())
        if key == self._topology_key:
            return
        self._topology_key = key
        on = side != 0
        tris = self.faces[on].astype(np.int32)
        flip = side[on] < 0
        tris[flip] = tris[flip][:, [0, 2, 1]]
        tris = np.ascontiguousarray(tris)
        tets = np.ascontiguousarray(self.spec["lattice"]["tets"][tet_active != 0], np.int32)
        layer, paths = self.layer, self.paths
        layer.SetTimeSample(paths["faceVertexCounts"], t, Vt.IntArray.FromNumpy(np.full(len(tris), 3, np.int32)))
        layer.SetTimeSample(paths["faceVertexIndices"], t, Vt.IntArray.FromNumpy(tris.ravel()))
        layer.SetTimeSample(paths["tetVertexIndices"], t, Vt.Vec4iArray.FromNumpy(tets.reshape(-1, 4)))
        layer.SetTimeSample(paths["surfaceFaceVertexIndices"], t, Vt.Vec3iArray.FromNumpy(tris.reshape(-1, 3)))
        if "st" in paths:  # the faces' uv, face-varying in the order of faceVertexIndices (docs/cutting.md §5)
            uv = self.spec["lattice"]["face_uv"][on].astype(np.float32)
            uv[flip] = uv[flip][:, [0, 2, 1]]
            layer.SetTimeSample(paths["st"], t, Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(uv.reshape(-1, 2))))

    def finish(self, run: dict) -> None:
        """displayColor (it needs the run's largest deformation), the run record, the time range; write the files."""
        from pxr import Sdf, Usd, Vt

        steps = np.concatenate(self.steps)
        plastic = self.plastic
        largest = max((float(p.max()) for p in plastic if p.size), default=0.0)
        scale = max(largest, COLOR_SCALE_FLOOR * float(self.scene.object.spacing))
        with Sdf.ChangeBlock():
            for s, p in zip(self.steps, plastic):
                colors = _heat(p, scale)
                for k, step in enumerate(s):
                    self.layer.SetTimeSample(self.paths["displayColor"], float(step) / self.every,
                                             Vt.Vec3fArray.FromNumpy(colors[k]))
        start, end = float(steps[0]) / self.every, float(steps[-1]) / self.every
        stage = Usd.Stage.Open(self.root)
        prim = stage.GetPrimAtPath(WORLD)
        ran = int(steps[-1] - steps[0])
        if ran > 0:  # a re-run of the stage runs what was recorded
            prim.GetAttribute(f"{SCENE_PREFIX}simulation:steps").Set(ran)
        _author_run(prim, self.spec, steps, scale, run)
        del stage
        for layer in {id(x): x for x in (self.root, self.layer)}.values():
            layer.startTimeCode, layer.endTimeCode = start, end
        name = Path(self.spec["scene_file"]).name if self.spec["scene_file"] else "a scene"
        sub = samples_layer_path(self.path)
        where = f"; its time samples are in {sub.name}" if self.spec["split"] else ""
        self.root.documentation = (
            f"warp_rheo {self.spec['version']}, {name}: {ran} steps of {self.scene.dt:g} s, a sample every "
            f"{self.every} steps (time code = step / {self.every}){where}. Re-run it with "
            f"`warp-rheo run {self.path.name}`.")
        if self.spec["split"]:
            self.layer.documentation = f"time samples of {self.path.name} (warp_rheo {self.spec['version']})"
            _export(self.layer, sub, self.path)
            self.root.subLayerPaths.append(f"./{sub.name}")
        _export(self.root, self.path, self.path)


def _export(layer, dst: Path, stage_path: Path) -> None:
    """Write a layer to ``dst`` through a temporary file, so that no reader ever sees half a stage."""
    from pxr import Tf

    tmp = dst.with_name(f".{dst.stem}.{os.getpid()}.tmp{dst.suffix}")
    try:
        if not layer.Export(str(tmp)):
            raise UsdError(f"--usd {stage_path}: USD could not write {dst}")
        os.replace(tmp, dst)
    except (OSError, Tf.ErrorException) as e:
        raise UsdError(f"--usd {stage_path}: cannot write {dst} ({str(e).strip().splitlines()[-1]})") from None
    finally:
        if tmp.exists():
            tmp.unlink()


def _copy_textures(scene: Scene, path: Path) -> dict[str, str | None]:
    """Copy the scene's texture files next to the stage as ``<stem>_height.png`` / ``<stem>_normal.png``.

    Returns the stage-relative asset path of each map (None where the scene has none).
    """
    out: dict[str, str | None] = {}
    for key, role in (("height_map", "height"), ("normal_map", "normal")):
        src = scene.texture.as_dict()[key]
        if src is None or not Path(src).is_file():
            out[key] = None
            continue
        dst = path.parent / f"{path.stem}_{role}{Path(src).suffix.lower()}"
        try:
            if not (dst.exists() and os.path.samefile(src, dst)):
                shutil.copyfile(src, dst)
        except OSError as e:
            raise UsdError(f"--usd {path}: cannot copy the texture {src} to {dst} ({e.strerror})") from None
        out[key] = f"./{dst.name}"
    return out


def _author_scene(prim, scene: Scene, tex: dict[str, str | None]) -> None:
    """Every scene value (defaults filled in) as ``warp_rheo:scene:<section>:<key>``, typed by the schema.

    Texture paths point to the copies next to the stage; :meth:`_StageWriter.finish` sets ``simulation.steps`` to
    the recorded run's length.
    """
    from pxr import Gf, Sdf, Vt

    kinds = {"float": (Sdf.ValueTypeNames.Double, float), "int": (Sdf.ValueTypeNames.Int, int),
             "bool": (Sdf.ValueTypeNames.Bool, bool), "str": (Sdf.ValueTypeNames.Token, str),
             "vec3": (Sdf.ValueTypeNames.Double3, lambda v: Gf.Vec3d(*v)),
             "int3": (Sdf.ValueTypeNames.Int3, lambda v: Gf.Vec3i(*v)),
             "scale": (Sdf.ValueTypeNames.Double3, lambda v: Gf.Vec3d(*v)),
             "text": (Sdf.ValueTypeNames.String, str),
             "faces": (Sdf.ValueTypeNames.TokenArray, lambda v: Vt.TokenArray(list(v))),
             "path": (Sdf.ValueTypeNames.Asset, Sdf.AssetPath),
             "keys": (Sdf.ValueTypeNames.String, lambda v: json.dumps([list(r) for r in v]))}  # blade.keys, JSON
    tables = scene.to_dict()
    tables["texture"].update(tex)
    objects = tables.pop("objects", None)
    if objects is not None:  # several objects ([[objects]]): their tables as one JSON string
        attr = prim.CreateAttribute(f"{SCENE_PREFIX}objects", Sdf.ValueTypeNames.String, custom=True)
        attr.Set(json.dumps(objects))
        attr.SetDocumentation("the scene's [[objects]] entries (docs/model.md §5.12), JSON")
    for section, table in tables.items():
        for key, value in table.items():
            f = SCHEMA[section][key]
            if value is None:
                continue  # an unset path: the schema default
            type_name, convert = kinds[f.kind]
            attr = prim.CreateAttribute(f"{SCENE_PREFIX}{section}:{key}", type_name, custom=True)
            attr.Set(convert(value))
            if f.choices:
                attr.SetMetadata("allowedTokens", Vt.TokenArray(list(f.choices)))
            if f.doc:
                attr.SetDocumentation(f.doc)


def _author_run(prim, spec: dict, steps: np.ndarray, scale: float, run: dict) -> None:
    from pxr import Sdf

    S, I, D = Sdf.ValueTypeNames.String, Sdf.ValueTypeNames.Int, Sdf.ValueTypeNames.Double  # noqa: N806
    values = [
        ("version", S, spec["version"], "warp_rheo that wrote this stage"),
        ("usdEvery", I, spec["every"], "K: steps between samples; time code = step / K"),
        ("firstStep", I, int(steps[0]), "step of startTimeCode"),
        ("lastStep", I, int(steps[-1]), "step of endTimeCode"),
        ("samples", I, len(steps), "time samples of the points"),
        ("world", I, spec["world"], "world of a batched run that was recorded"),
        ("device", S, spec["device"], "Warp device of the run"),
        ("colorScale", D, scale, "[m] plasticDeformation shown fully red in displayColor: the run's largest, "
         f"at least {COLOR_SCALE_FLOOR:g} of object.spacing"),
    ]
    if spec["scene_file"]:
        values.append(("sourceScene", S, spec["scene_file"], "scene file of the run"))
    if "wall_seconds" in run:
        values.append(("wallSeconds", D, run["wall_seconds"], "[s] wall time of the simulation loop"))
    if run.get("failure"):
        values.append(("failure", S, run["failure"], "the watchdog stopped this world here"))
    for name, type_name, value, doc in values:
        attr = prim.CreateAttribute(RUN_PREFIX + name, type_name, custom=True)
        attr.Set(value)
        attr.SetDocumentation(doc)


def _textured_faces(scene: Scene, tri_face: np.ndarray) -> np.ndarray:
    from .builder import FACE_NAMES

    t = scene.texture
    if not t.enabled:
        return np.zeros(len(tri_face), dtype=bool)
    return np.isin(tri_face, [i for i, name in enumerate(FACE_NAMES) if name in t.faces])


def _author_object(stage, lattice: dict, scene: Scene, looks: dict) -> dict:
    """/World/Object: the surface Mesh and the volume TetMesh; returns their time-sampled attributes by name."""
    from pxr import Sdf, UsdGeom, UsdShade, Vt

    UsdGeom.Xform.Define(stage, f"{WORLD}/Object")
    tris = np.ascontiguousarray(lattice["tris"], np.int32)
    fracture = "faces" in lattice  # the surface's topology changes: time-sampled (docs/cutting.md)
    mesh = UsdGeom.Mesh.Define(stage, f"{WORLD}/Object/Surface")
    # (with fracture only time samples, every one in the samples' layer: a default here would hide them there)
    counts = mesh.CreateFaceVertexCountsAttr(None if fracture else Vt.IntArray.FromNumpy(np.full(len(tris), 3,
                                                                                                  np.int32)))
    indices = mesh.CreateFaceVertexIndicesAttr(None if fracture else Vt.IntArray.FromNumpy(tris.ravel()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # flat triangles, as simulated
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)  # MODEL.md winds the surface outwards
    mesh.CreateDoubleSidedAttr(False)
    api = UsdGeom.PrimvarsAPI(mesh)
    st = api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    if not fracture:
        st.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(lattice["tri_uv"].reshape(-1, 2), np.float32)))
    textured = _textured_faces(scene, lattice["tri_face"])
    binding = UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
    if fracture:
        binding.Bind(looks["plain"])
    elif "textured" in looks and textured.any() and not textured.all():
        for name, mask in (("textured", textured), ("plain", ~textured)):
            subset = binding.CreateMaterialBindSubset(name, Vt.IntArray.FromNumpy(
                np.flatnonzero(mask).astype(np.int32)), UsdGeom.Tokens.face)
            UsdShade.MaterialBindingAPI.Apply(subset.GetPrim()).Bind(looks[name])
        binding.SetMaterialBindSubsetsFamilyType(UsdGeom.Tokens.partition)
        binding.Bind(looks["plain"])  # what a renderer without subsets shows
    else:
        binding.Bind(looks["textured" if "textured" in looks and textured.all() else "plain"])
    sampled = {"points": mesh.CreatePointsAttr(), "extent": mesh.CreateExtentAttr()}
    for name, doc in (("plasticDeformation", "[m] residual (plastic) deformation at each point: where it stays "
                       "dented (warp_rheo.analysis.plastic_deformation)"),
                      ("recoverableDeformation", "[m] Voigt (recoverable) deformation at each point: mean |a X - "
                       "a0 X0| over its edges, what springs back")):
        pv = api.CreatePrimvar(name, Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
        pv.GetAttr().SetDocumentation(doc)
        sampled[name] = pv.GetAttr()
    pv = mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
    pv.GetAttr().SetDocumentation("plasticDeformation as a grey-to-red ramp up to warp_rheo:run:colorScale")
    sampled["displayColor"] = pv.GetAttr()

    vol = UsdGeom.TetMesh.Define(stage, f"{WORLD}/Object/Volume")
    tet_indices = vol.CreateTetVertexIndicesAttr(None if fracture else Vt.Vec4iArray.FromNumpy(
        np.ascontiguousarray(lattice["tets"], np.int32)))
    surface_indices = vol.CreateSurfaceFaceVertexIndicesAttr(None if fracture else Vt.Vec3iArray.FromNumpy(tris))
    vol.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)  # MODEL.md's tet vertex order is right-handed to USD
    vol.CreateVisibilityAttr(UsdGeom.Tokens.invisible)
    vol.GetPrim().SetDocumentation("the lattice's tetrahedra on the surface's points; make it visible to see them")
    sampled.update(volume_points=vol.CreatePointsAttr(), volume_extent=vol.CreateExtentAttr())
    if fracture:
        sampled.update(faceVertexCounts=counts, faceVertexIndices=indices, tetVertexIndices=tet_indices,
                       surfaceFaceVertexIndices=surface_indices, st=st.GetAttr())
    return sampled


def _author_materials(stage, scene: Scene, tex: dict[str, str | None], sphere_names: list[str]) -> dict:
    """Materials: ``plain`` and ``textured`` (the object, displayColor as base colour), ``floor``, the spheres."""
    from pxr import Gf, Sdf, UsdGeom, UsdShade

    UsdGeom.Scope.Define(stage, f"{WORLD}/Looks")
    f3, c3, tok = Sdf.ValueTypeNames.Float3, Sdf.ValueTypeNames.Color3f, Sdf.ValueTypeNames.Token

    def surface(name, roughness=0.6):
        mat = UsdShade.Material.Define(stage, f"{WORLD}/Looks/{name}")
        ps = UsdShade.Shader.Define(stage, f"{mat.GetPath()}/PreviewSurface")
        ps.CreateIdAttr("UsdPreviewSurface")
        ps.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(roughness)
        mat.CreateSurfaceOutput().ConnectToSource(ps.ConnectableAPI(), "surface")
        return mat, ps

    def color_from_primvar(mat, ps):
        rd = UsdShade.Shader.Define(stage, f"{mat.GetPath()}/DisplayColor")
        rd.CreateIdAttr("UsdPrimvarReader_float3")
        rd.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayColor")
        rd.CreateInput("fallback", f3).Set(Gf.Vec3f(0.8, 0.8, 0.8))
        ps.CreateInput("diffuseColor", c3).ConnectToSource(rd.CreateOutput("result", f3))

    looks = {}
    mat, ps = surface("ObjectPlain")
    color_from_primvar(mat, ps)
    looks["plain"] = mat

    t = scene.texture
    height = tex["height_map"] if t.enabled and t.use_height else None
    normal = tex["normal_map"] if t.enabled and t.use_normal else None
    if height or normal:
        mat, ps = surface("ObjectTextured")
        color_from_primvar(mat, ps)
        st = UsdShade.Shader.Define(stage, f"{mat.GetPath()}/TexCoords")
        st.CreateIdAttr("UsdPrimvarReader_float2")
        st.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        st_out = st.CreateOutput("result", Sdf.ValueTypeNames.Float2)

        def texture(name, asset, scale, bias):
            tx = UsdShade.Shader.Define(stage, f"{mat.GetPath()}/{name}")
            tx.CreateIdAttr("UsdUVTexture")
            tx.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(asset))
            tx.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st_out)
            tx.CreateInput("sourceColorSpace", tok).Set("raw")
            # docs/model.md §5.3 samples clamped to the edge texels
            tx.CreateInput("wrapS", tok).Set("clamp")
            tx.CreateInput("wrapT", tok).Set("clamp")
            tx.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*scale))
            tx.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*bias))
            return tx

        if normal:
            # UsdPreviewSurface's 8-bit convention 2 x - 1; MODEL.md decodes (255 x - 128) / 127, within 1 %
            tx = texture("NormalMap", normal, (2.0, 2.0, 2.0, 1.0), (-1.0, -1.0, -1.0, 0.0))
            ps.CreateInput("normal", Sdf.ValueTypeNames.Normal3f).ConnectToSource(tx.CreateOutput("rgb", f3))
        if height:
            # docs/model.md §5.3: lowered by h_max (255 - x) / 255, i.e. displaced by h_max x - h_max along the normal
            h = float(t.height_scale)
            tx = texture("HeightMap", height, (h, h, h, 1.0), (-h, -h, -h, 0.0))
            ps.CreateInput("displacement", Sdf.ValueTypeNames.Float).ConnectToSource(
                tx.CreateOutput("r", Sdf.ValueTypeNames.Float))
            mat.CreateDisplacementOutput().ConnectToSource(ps.ConnectableAPI(), "displacement")
        looks["textured"] = mat

    for name, key, rgb in (("Floor", "floor", (0.35, 0.37, 0.4)), ("Sphere", "sphere", (0.2, 0.4, 0.85)),
                           ("Pointer", "pointer", (0.95, 0.6, 0.1))):
        if not (scene.floor.enabled if key == "floor" else key in sphere_names):
            continue
        mat, ps = surface(name, 0.4)
        ps.CreateInput("diffuseColor", c3).Set(Gf.Vec3f(*rgb))
        looks[key] = mat
    return looks


def _author_spheres(stage, names: list[str], scene: Scene, looks: dict) -> list:
    """The sphere and the pointer, each a Sphere (or a Capsule along its axis: a Y capsule and a fixed
    ``xformOp:orient``; or a box: a Cube with a fixed orient and scale) with a time-sampled ``xformOp:translate``;
    returns those attributes."""
    from pxr import Gf, UsdGeom, UsdShade, Vt

    out = []
    for name in names:
        body = getattr(scene, name)
        r = float(body.radius)
        path = f"{WORLD}/{name.capitalize()}"
        if body.shape == "capsule":
            half = float(body.half_length)
            prim = UsdGeom.Capsule.Define(stage, path)
            prim.CreateAxisAttr(UsdGeom.Tokens.y)
            prim.CreateHeightAttr(2.0 * half)
            prim.CreateRadiusAttr(r)
            prim.CreateExtentAttr(Vt.Vec3fArray([(-r, -r - half, -r), (r, r + half, r)]))
            translate = prim.AddTranslateOp().GetAttr()
            axis = Gf.Vec3d(*body.axis).GetNormalized()
            prim.AddOrientOp().Set(Gf.Quatf(Gf.Rotation(Gf.Vec3d(0, 1, 0), axis).GetQuat()))
        elif body.shape == "box":  # a Cube (size 2) scaled to the rounded box's outside; its rounding not drawn
            from .model import box_rotation

            size = np.asarray(body.half_extents, dtype=np.float64) + r
            prim = UsdGeom.Cube.Define(stage, path)
            prim.CreateSizeAttr(2.0)
            prim.CreateExtentAttr(Vt.Vec3fArray([(-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)]))
            translate = prim.AddTranslateOp().GetAttr()
            rot = box_rotation(body)  # columns: the box's axes; USD's row vectors take its transpose
            quat = Gf.Matrix3d(*rot.T.flatten().tolist()).ExtractRotation().GetQuat()
            prim.AddOrientOp().Set(Gf.Quatf(quat))
            prim.AddScaleOp().Set(Gf.Vec3f(*size.tolist()))
        else:
            prim = UsdGeom.Sphere.Define(stage, path)
            prim.CreateRadiusAttr(r)
            prim.CreateExtentAttr(Vt.Vec3fArray([(-r, -r, -r), (r, r, r)]))
            translate = prim.AddTranslateOp().GetAttr()
        UsdShade.MaterialBindingAPI.Apply(prim.GetPrim()).Bind(looks[name])
        out.append(translate)
    return out


def _author_floor(stage, scene: Scene, rest: np.ndarray, looks) -> None:
    from pxr import UsdGeom, UsdShade, Vt

    if not scene.floor.enabled:
        return
    c = rest.mean(0)
    half = max(5.0, 3.0 * float(np.ptp(rest, axis=0).max()))
    y = float(scene.floor.y)
    floor = UsdGeom.Mesh.Define(stage, f"{WORLD}/Floor")
    corners = [(c[0] - half, y, c[2] - half), (c[0] - half, y, c[2] + half), (c[0] + half, y, c[2] + half),
               (c[0] + half, y, c[2] - half)]  # counter-clockwise seen from +Y: the normal is up
    floor.CreatePointsAttr(Vt.Vec3fArray(corners))
    floor.CreateFaceVertexCountsAttr(Vt.IntArray([4]))
    floor.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2, 3]))
    floor.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    floor.CreateExtentAttr(Vt.Vec3fArray([(c[0] - half, y, c[2] - half), (c[0] + half, y, c[2] + half)]))
    UsdShade.MaterialBindingAPI.Apply(floor.GetPrim()).Bind(looks["floor"])


# ---- re-running a stage --------------------------------------------------------------------------------------

def _plain(value, stage_dir: Path):
    """A USD attribute value as the TOML-like value scene_from_dict expects."""
    from pxr import Sdf

    if isinstance(value, Sdf.AssetPath):
        p = Path(value.path)
        return str(p if p.is_absolute() else stage_dir / p)
    if isinstance(value, bool | int | float | str):
        return value
    try:
        return [x if isinstance(x, bool | int | float) else str(x) for x in value]
    except TypeError:
        return str(value)


def read_stage_tables(path: str | Path) -> tuple[dict[str, dict], dict]:
    """The scene tables and the run record (``warp_rheo:run:*``) on the default prim of a stage's root layer.

    Read from the root layer alone, a fresh copy of the file (not another stage's cached layer), uncomposed: the
    recorder authors them there, and the samples layer need not be opened.
    """
    from pxr import Sdf, Tf, Usd  # noqa: F401  (usd-core before 25.8 registers the usda/usdc formats with pxr.Usd)

    path = Path(path)
    if not path.is_file():
        raise UsdError(f"USD stage not found: {path}")
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))  # a fresh read, even if this file is open elsewhere
    except Tf.ErrorException as e:
        raise UsdError(f"{path}: not a readable USD stage ({str(e).strip().splitlines()[-1]})") from None
    if layer is None:
        raise UsdError(f"{path}: not a readable USD stage")
    prim = layer.GetPrimAtPath(f"/{layer.defaultPrim}") if layer.defaultPrim else None
    tables: dict[str, dict] = {}
    run: dict = {}
    for attr in prim.attributes if prim else []:
        name, value = attr.name, attr.default
        if value is None:
            continue
        if name == f"{SCENE_PREFIX}objects":
            tables["objects"] = json.loads(value)
        elif name.startswith(SCENE_PREFIX):
            section, _, key = name[len(SCENE_PREFIX):].partition(":")
            f = SCHEMA.get(section, {}).get(key)
            plain = json.loads(value) if f is not None and f.kind == "keys" else _plain(value, path.resolve().parent)
            tables.setdefault(section, {})[key] = plain
        elif name.startswith(RUN_PREFIX):
            run[name[len(RUN_PREFIX):]] = value
    if not tables:
        raise UsdError(f"{path}: no warp_rheo scene on its default prim (write one with `warp-rheo run SCENE "
                       f"--usd {path.name}`)")
    return tables, run


def flatten_stage(src: str | Path, dst: str | Path) -> Path:
    """One file of a stage and its sublayers (the ``.usda`` form's samples layer), for readers that do not compose
    sublayers; ``dst`` ``.usdc`` (binary, fast) or ``.usda`` (text, slow for long runs), in the stage's folder (the
    texture copies are referenced relative to it). Same as ``usdcat --flatten``."""
    from pxr import Tf, Usd

    src, dst = Path(src), check_usd_path(dst)
    if not src.is_file():
        raise UsdError(f"USD stage not found: {src}")
    try:
        stage = Usd.Stage.Open(str(src))
    except Tf.ErrorException as e:
        raise UsdError(f"{src}: not a readable USD stage ({str(e).strip().splitlines()[-1]})") from None
    layer = stage.Flatten()
    # Flatten keeps the root layer's metadata; the clock must survive it for players (see the module docstring)
    layer.timeCodesPerSecond = stage.GetTimeCodesPerSecond()
    layer.framesPerSecond = stage.GetFramesPerSecond()
    _export(layer, dst, dst)
    return dst


def scene_from_stage(path: str | Path, overrides: dict | None = None) -> Scene:
    """The Scene a stage was recorded from (texture paths relative to the stage), with ``overrides`` applied.

    Re-running it reproduces the stage's trajectory: the initial state follows from the parameters.
    """
    from . import __version__

    tables, run = read_stage_tables(path)
    try:
        scene = scene_from_dict(tables, path, overrides)
    except SceneError as e:
        raise SceneError(f"{path}: {e}") from None
    if run.get("version") not in (None, __version__):
        warnings.warn(f"{path} was written by warp_rheo {run['version']}, this is {__version__}: the re-run may "
                      "differ", stacklevel=2)
    if run.get("firstStep", 0) != 0:
        warnings.warn(f"{path} starts at step {run['firstStep']}; a re-run starts from the initial state",
                      stacklevel=2)
    return scene


if __name__ == "__main__" and sys.argv[1:] == ["--writer"]:
    sys.exit(_writer_main())
