"""Shards of a sweep: one process per device of a host (multiprocessing, spawn), or Dask tasks on a cluster.

A shard is a list of worlds (grid indices). The worlds are ordered by batch, then by index, and cut into equal
contiguous pieces, so a shard holds few launch sets and the shards take about the same time. Every shard runs
:func:`warp_rheo.sweep.run_worlds`, the same function as a one-device sweep, and returns its rows with their
grid indices; the parent merges them in world order. A world's row does not depend on the other worlds of its
launch (see sweep.py), so the merged table is the one-device table.

GPU shards on one host: the child process starts with ``CUDA_VISIBLE_DEVICES`` set to its one card (the
entry of the parent's list when the parent has one), so it creates no context on the other cards and runs on
``cuda:0``. Dask workers on several machines: start one worker per GPU with its own ``CUDA_VISIBLE_DEVICES``
(``CUDA_VISIBLE_DEVICES=1 dask worker tcp://host:8786 --nworkers 1 --nthreads 1``); the scene file and its
textures must be readable at the same absolute path on every worker.

Nothing here imports Warp at module scope: a spawned child must choose its GPU before Warp starts CUDA.
"""

from __future__ import annotations

import os
import threading
import time
import traceback
import uuid

import numpy as np

__all__ = ["visible_gpu_count", "shard_specs", "run_shard", "run_in_processes", "run_on_dask"]

_ENV_LOCK = threading.Lock()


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
    from .sweep import scene_payload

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

    from .sweep import run_worlds, scene_from_payload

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
    from .io import machine_info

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


def _process_main(spec: dict, queue) -> None:
    """Entry point of a spawned shard process: progress and the result go back through ``queue``."""
    try:
        res = run_shard(spec, on_progress=lambda n: queue.put(("progress", spec["shard"], n)))
        queue.put(("done", spec["shard"], res))
    except BaseException as e:  # report anything, the parent decides
        queue.put(("error", spec["shard"], f"{type(e).__name__}: {e}", traceback.format_exc()))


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
    """Run one shard per entry of ``devices`` in spawned processes; returns the shard results and run info."""
    import multiprocessing as mp

    from .sweep import SweepError

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    specs = shard_specs(scene, grid, batches, devices, chunk, max_batch)
    # several shards of one GPU share it; a GPU is given to a child by CUDA_VISIBLE_DEVICES before it starts
    procs = {}
    for spec in specs:
        env, run_device = _gpu_env(spec["device"])
        spec["env"], spec["run_device"] = env, run_device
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
    results: dict[int, dict] = {}
    ok = False
    try:
        while len(results) < len(procs):
            try:
                msg = queue.get(timeout=1.0)
            except Exception:  # queue.Empty: look for a child that died without a word
                dead = [i for i, p in procs.items() if i not in results and p.exitcode not in (None, 0)]
                if dead:
                    raise RuntimeError(f"sweep shard {dead[0]} exited with code {procs[dead[0]].exitcode}") from None
                continue
            if msg[0] == "progress":
                if on_progress is not None:
                    on_progress(msg[2])
            elif msg[0] == "done":
                results[msg[1]] = msg[2]
            else:
                _, shard, text, tb = msg
                if text.startswith(("SweepError", "SceneError", "UserError", "OutputError")):
                    raise SweepError(f"shard {shard}: {text.split(': ', 1)[1]}")
                raise RuntimeError(f"sweep shard {shard} failed: {text}\n{tb}")
        ok = True
    finally:
        for p in procs.values():  # our own children only: they exit once their result is sent
            p.join(timeout=30 if ok else 0.1)
            if p.is_alive():
                p.terminate()
                p.join(timeout=10)
    parts = [results[i] for i in sorted(results)]
    return parts, {"mode": "processes", "shards": _shard_info(parts)}


def _shard_info(parts: list[dict]) -> list[dict]:
    return [{"shard": p["shard"], "device": p["device"], "host": p["host"], "pid": p["pid"],
             "worlds": int(len(p["world"])), "stepping_seconds": sum(b["stepping_seconds"] for b in p["batches"]),
             "device_name": p.get("machine", {}).get("device_name")} for p in parts]


def run_on_dask(scene, grid, batches, address: str, device=None, shards: int | None = None, chunk: int = 50,
                max_batch: int | None = None, on_progress=None) -> tuple[list[dict], dict]:
    """Run the shards as Dask tasks on the scheduler at ``address``, or on a LocalCluster for ``local:N``."""
    from .errors import UserError
    from .sweep import SweepError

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
            if errors:
                exc = errors[0].exception()
                if isinstance(exc, UserError):
                    raise SweepError(f"dask shard: {exc}")
                raise RuntimeError(f"dask shard failed: {type(exc).__name__}: {exc}")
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
