"""Shards of a sweep: one process per device of a host (multiprocessing, spawn), or Dask tasks on a cluster.

A shard is a list of worlds (grid indices). The worlds are ordered by batch, then by index, and cut into equal
contiguous pieces, so a shard holds few launch sets and the shards take about the same time. Every shard runs
:func:`warp_rheo.sweeps.batch.run_worlds`, the same function as a one-device sweep, and returns its rows with
their grid indices; the parent merges them in world order. A world's row does not depend on the other worlds of
its launch (see batch.py), so the merged table is the one-device table.

Errors cross the process boundary as the exception itself: a shard that raises sends the pickled exception
and its traceback, and the parent raises that same exception (same type, same message; the shard and its
traceback in a note). An exception that cannot be pickled, or a shard that dies without a word, is a
:class:`ShardError`.

Shard processes die with their parent: each asks Linux for SIGTERM when its parent goes (PR_SET_PDEATHSIG)
and also polls its parent's pid (any platform), and the parent terminates its shards on SIGTERM or SIGHUP
before it exits (issue 15: a killed ``warp-rheo sweep --shards 2`` used to leave both workers running).

GPU shards on one host: the child process starts with ``CUDA_VISIBLE_DEVICES`` set to its one card (the
entry of the parent's list when the parent has one), so it creates no context on the other cards and runs on
``cuda:0``. Dask workers on several machines: start one worker per GPU with its own ``CUDA_VISIBLE_DEVICES``
(``CUDA_VISIBLE_DEVICES=1 dask worker tcp://host:8786 --nworkers 1 --nthreads 1``); the scene file and its
textures must be readable at the same absolute path on every worker.

Nothing here imports Warp at module scope: a spawned child must choose its GPU before Warp starts CUDA.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import queue as queue_module
import signal
import sys
import threading
import time
import traceback
import uuid

import numpy as np

from ..scene import Scene, scene_from_dict
from .batch import run_worlds
from .grid import SweepError

__all__ = ["ShardError", "visible_gpu_count", "scene_payload", "scene_from_payload", "shard_specs", "run_shard",
           "run_in_processes", "run_on_dask"]

_ENV_LOCK = threading.Lock()
PARENT_POLL_SECONDS = 0.5  # how often a shard process looks for its parent
TERMINATE_WAIT_SECONDS = 5.0  # after SIGTERM, how long a shard gets before SIGKILL


class ShardError(RuntimeError):
    """A shard process that failed without an exception the parent can raise: it died, or its error is unpicklable."""


def scene_payload(scene: Scene) -> dict:
    """A picklable, path-independent description of a scene (every value, texture paths absolute)."""
    return {"tables": scene.to_dict(), "path": str(scene.path) if scene.path else None}


def scene_from_payload(payload: dict) -> Scene:
    return scene_from_dict(payload["tables"], payload["path"])


def visible_gpu_count() -> int:
    """CUDA devices this process may use (honours CUDA_VISIBLE_DEVICES), without creating a CUDA context."""
    import ctypes

    try:
        lib = ctypes.CDLL("libcuda.so.1")
    except OSError:
        return 0
    count = ctypes.c_int(0)
    if lib.cuInit(0) != 0 or lib.cuDeviceGetCount(ctypes.byref(count)) != 0:
        return 0
    return int(count.value)


def shard_specs(scene, grid, batches: list[int], devices: list[str], chunk: int = 50,
                max_batch: int | None = None) -> list[dict]:
    """One picklable job per shard: the base scene, the shard's worlds and their overrides, its device."""
    order = sorted(range(grid.worlds), key=lambda w: (batches[w], w))
    pieces = [p.tolist() for p in np.array_split(np.asarray(order, dtype=np.int64), len(devices))]
    payload = scene_payload(scene)
    specs = []
    for i, (ws, dev) in enumerate(zip(pieces, devices)):
        if not ws:
            continue
        specs.append({"shard": i, "scene": payload, "worlds": ws,
                      "overrides": {w: grid.overrides[w] for w in ws}, "batches": {w: batches[w] for w in ws},
                      "device": dev, "chunk": chunk, "max_batch": max_batch})
    return specs


def run_shard(spec: dict, on_progress=None) -> dict:
    """Run one shard in this process (a child process or a Dask worker); returns its rows and timings."""
    import socket

    for k, v in (spec.get("env") or {}).items():
        os.environ[k] = v
    device = spec.get("run_device", spec["device"])
    device = None if device in (None, "default") else device
    scene = scene_from_payload(spec["scene"])
    if spec.get("queue"):
        on_progress = _dask_progress(spec["queue"], spec["shard"])
    res = run_worlds(scene, spec["overrides"], spec["worlds"], spec["batches"], device, spec["chunk"],
                     on_progress, spec["max_batch"])
    if hasattr(on_progress, "flush"):
        on_progress.flush()
    label = spec["device"] if spec["device"] not in (None, "default") else None
    for b in res["batches"]:
        b["device_in_process"] = b["device"]
        b["device"] = label or b["device"]
        b["shard"] = spec["shard"]
    from ..io import machine_info

    res.update({"shard": spec["shard"], "host": socket.gethostname(), "pid": os.getpid(),
                "device": label or (res["batches"][0]["device"] if res["batches"] else str(device))})
    try:
        res["machine"] = machine_info(res["batches"][0]["device_in_process"] if res["batches"] else device)
        res["machine"]["device"] = res["device"]
        if res["device"].startswith("cuda"):
            res["machine"]["cuda_visible_devices"] = os.environ.get("CUDA_VISIBLE_DEVICES")
    except Exception:  # pragma: no cover - machine facts are a nicety
        res["machine"] = {}
    return res


def _dask_progress(name: str, shard: int):
    from distributed import Queue

    q = Queue(name)
    pending = [0, time.perf_counter()]

    def report(n: int) -> None:
        pending[0] += n
        now = time.perf_counter()
        if now - pending[1] > 0.5:  # at most two messages a second per shard
            q.put(pending[0])
            pending[0], pending[1] = 0, now

    def flush() -> None:
        if pending[0]:
            q.put(pending[0])
            pending[0] = 0

    report.flush = flush  # type: ignore[attr-defined]
    return report


# ---- shard processes ---------------------------------------------------------------------------------------

def _die_with_parent(parent_pid: int) -> None:
    """End this process when ``parent_pid`` goes, even by SIGKILL: PR_SET_PDEATHSIG on Linux and a pid poll."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no prctl: the poll below still works
            pass
    if os.getppid() != parent_pid:  # it went before the line above: nobody waits for this shard
        os._exit(1)

    def watch() -> None:  # another parent (init, a subreaper) means ours is gone
        while True:
            time.sleep(PARENT_POLL_SECONDS)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="warp-rheo-parent-watch", daemon=True).start()


def _pack_exception(e: BaseException) -> bytes | None:
    """The pickled exception, or None where it does not survive pickling (some exceptions do not unpickle)."""
    try:
        blob = pickle.dumps(e)
        pickle.loads(blob)
        return blob
    except Exception:
        return None


def _unpack_exception(shard: int, blob: bytes | None, type_name: str, message: str, tb: str) -> BaseException:
    """The shard's exception to raise here: itself where it came across, else a ShardError naming it."""
    exc = None
    if blob is not None:
        try:
            exc = pickle.loads(blob)
        except Exception:  # its class is not importable here
            exc = None
    if not isinstance(exc, BaseException):
        exc = ShardError(f"sweep shard {shard} failed: {type_name}: {message}")
    exc.add_note(f"(raised in sweep shard {shard}; the shard's traceback follows)\n{tb.rstrip()}")
    return exc


def _process_main(spec: dict, queue) -> None:
    """Entry point of a spawned shard process: progress and the result go back through ``queue``.

    Messages: ``("progress", shard, world_steps)``, ``("done", shard, pickled result)`` and
    ``("error", shard, pickled exception or None, type name, message, traceback)``.
    """
    _die_with_parent(spec["parent_pid"])
    try:
        res = run_shard(spec, on_progress=lambda n: queue.put(("progress", spec["shard"], n)))
        blob = pickle.dumps(res)  # here, not in the queue's feeder thread, which would drop it with a warning
        queue.put(("done", spec["shard"], blob))
    except BaseException as e:  # report anything, the parent decides
        queue.put(("error", spec["shard"], _pack_exception(e), type(e).__name__, str(e), traceback.format_exc()))


def _gpu_env(device: str) -> tuple[dict, str]:
    """(environment, device inside the child) for a shard on ``device``."""
    if not device.startswith("cuda"):
        return {}, device
    index = int(device.split(":")[1]) if ":" in device else 0
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    ids = [x.strip() for x in visible.split(",") if x.strip()] if visible else None
    physical = ids[index] if ids and index < len(ids) else str(index)
    return {"CUDA_VISIBLE_DEVICES": physical}, "cuda:0"


def run_in_processes(scene, grid, batches, devices: list[str], chunk: int = 50, max_batch: int | None = None,
                     on_progress=None) -> tuple[list[dict], dict]:
    """Run one shard per entry of ``devices`` in spawned processes; returns the shard results and run info.

    A shard's exception is raised here as itself. The shards end with this call in every case: on return, on
    an error, on Ctrl-C, on SIGTERM or SIGHUP to this process (when called from the main thread), and, through
    PR_SET_PDEATHSIG and their own parent poll, when this process is killed outright.
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    specs = shard_specs(scene, grid, batches, devices, chunk, max_batch)
    procs: dict[int, mp.process.BaseProcess] = {}
    results: dict[int, dict] = {}
    ok = False
    with _stop_children_on_signals(procs):
        try:
            # several shards of one GPU share it; a GPU is given to a child by CUDA_VISIBLE_DEVICES before it starts
            for spec in specs:
                env, run_device = _gpu_env(spec["device"])
                spec["env"], spec["run_device"], spec["parent_pid"] = env, run_device, os.getpid()
                p = ctx.Process(target=_process_main, args=(spec, queue), name=f"warp-rheo-shard-{spec['shard']}",
                                daemon=True)
                with _ENV_LOCK:
                    saved = {k: os.environ.get(k) for k in env}
                    os.environ.update(env)
                    try:
                        p.start()
                    finally:
                        for k, v in saved.items():
                            if v is None:
                                os.environ.pop(k, None)
                            else:
                                os.environ[k] = v
                procs[spec["shard"]] = p
            while len(results) < len(procs):
                try:
                    msg = queue.get(timeout=1.0)
                except queue_module.Empty:  # look for a child that died without a word
                    dead = [i for i, p in procs.items() if i not in results and p.exitcode is not None]
                    if dead:
                        try:  # its last message may be on the way still
                            msg = queue.get(timeout=1.0)
                        except queue_module.Empty:
                            code = procs[dead[0]].exitcode
                            raise ShardError(f"sweep shard {dead[0]} exited with code {code} without its rows"
                                             ) from None
                    else:
                        continue
                if msg[0] == "progress":
                    if on_progress is not None:
                        on_progress(msg[2])
                elif msg[0] == "done":
                    results[msg[1]] = pickle.loads(msg[2])
                else:
                    raise _unpack_exception(*msg[1:])
            ok = True
        finally:
            _stop_children(procs, wait=30.0 if ok else 0.0)
            queue.close()
    parts = [results[i] for i in sorted(results)]
    return parts, {"mode": "processes", "shards": _shard_info(parts)}


def _stop_children(procs: dict, wait: float = 0.0) -> None:
    """Join our own shard processes, ``wait`` seconds at most; then SIGTERM the rest, and SIGKILL what stays."""
    deadline = time.monotonic() + wait
    for p in list(procs.values()):
        if p.pid is not None:
            p.join(timeout=max(0.0, deadline - time.monotonic()))
    alive = [p for p in procs.values() if p.pid is not None and p.is_alive()]
    for p in alive:
        p.terminate()
    deadline = time.monotonic() + TERMINATE_WAIT_SECONDS
    for p in alive:
        p.join(timeout=max(0.0, deadline - time.monotonic()))
        if p.is_alive():  # pragma: no cover - a shard that ignores SIGTERM
            p.kill()
            p.join(timeout=TERMINATE_WAIT_SECONDS)


@contextlib.contextmanager
def _stop_children_on_signals(procs: dict):
    """While inside: SIGTERM or SIGHUP to this process stops the shards in ``procs``, then exits (128 + signal).

    Only in the main thread (Python runs signal handlers there); elsewhere the shards still go with this
    process through their parent-death signal.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signals = [signal.SIGTERM] + ([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])

    def handler(signum, frame):
        for s in signals:  # a second signal while stopping must not cut the cleanup short
            signal.signal(s, signal.SIG_IGN)
        _stop_children(procs)
        raise SystemExit(128 + signum)

    old = {s: signal.signal(s, handler) for s in signals}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _shard_info(parts: list[dict]) -> list[dict]:
    return [{"shard": p["shard"], "device": p["device"], "host": p["host"], "pid": p["pid"],
             "worlds": int(len(p["world"])), "stepping_seconds": sum(b["stepping_seconds"] for b in p["batches"]),
             "device_name": p.get("machine", {}).get("device_name")} for p in parts]


def run_on_dask(scene, grid, batches, address: str, device=None, shards: int | None = None, chunk: int = 50,
                max_batch: int | None = None, on_progress=None) -> tuple[list[dict], dict]:
    """Run the shards as Dask tasks on the scheduler at ``address``, or on a LocalCluster for ``local:N``."""
    try:
        from distributed import Client, LocalCluster, Queue
    except ImportError:  # pragma: no cover
        raise SweepError("--dask needs dask[distributed] (pip install 'warp-rheo[cluster]')") from None
    cluster = None
    if address.startswith("local"):
        _, _, n = address.partition(":")
        try:
            n_workers = int(n) if n else 2
        except ValueError:
            raise SweepError(f"--dask local:N needs a whole number of workers, got '{address}'") from None
        if n_workers < 1:
            raise SweepError(f"--dask local:N needs at least 1 worker, got '{address}'")
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(address, timeout=30)
        except OSError as e:
            raise SweepError(f"--dask: cannot reach the scheduler at {address}: {e}") from None
    try:
        n_workers = len(client.scheduler_info()["workers"])
        n = int(shards) if shards else max(1, n_workers)
        dev = str(device) if device is not None else "default"
        if dev == "cuda":
            if cluster is not None:  # every local worker sees every card: give them out in turn
                count = max(1, visible_gpu_count())
                devices = [f"cuda:{i % count}" for i in range(n)]
            else:  # remote workers: one card each, chosen by their CUDA_VISIBLE_DEVICES
                devices = ["cuda:0"] * n
        else:
            devices = [dev] * n
        specs = shard_specs(scene, grid, batches, devices, chunk, max_batch)
        qname = f"warp-rheo-progress-{uuid.uuid4().hex}"
        queue = Queue(qname, client=client) if on_progress is not None else None
        for spec in specs:
            spec["queue"] = qname if queue is not None else None
        futures = [client.submit(run_shard, spec, key=f"warp-rheo-shard-{spec['shard']}-{qname[-8:]}", pure=False)
                   for spec in specs]
        while True:
            if queue is not None:
                for n_ws in queue.get(batch=True):
                    on_progress(n_ws)
            errors = [f for f in futures if f.status == "error"]
            if errors:  # Dask carries the task's exception itself: raise it, as a shard process's is
                exc = errors[0].exception()
                exc.add_note(f"(raised in the Dask task {errors[0].key})")
                raise exc
            if all(f.done() for f in futures):
                break
            time.sleep(0.25)
        parts = sorted(client.gather(futures), key=lambda p: p["shard"])
        if queue is not None:
            for n_ws in queue.get(batch=True):
                on_progress(n_ws)
        info = {"mode": "dask", "scheduler": address if cluster is None else f"LocalCluster({n_workers} workers)",
                "workers": n_workers, "shards": _shard_info(parts),
                "machines": sorted({(p["host"], p.get("machine", {}).get("device_name", "")) for p in parts})}
        return parts, info
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
