"""A sweep from start to end: grid, batches, the worlds in process or in shards, the table, sweep.csv/json/png.
"""

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..scene import Scene, load_scene
from .batch import NOTE_FAILED, OUTCOME_DOCS, run_worlds
from .grid import ALIASES, Grid, SweepError, make_grid, plan_batches, world_scenes
from .shard import run_in_processes, run_on_dask, visible_gpu_count
from .table import assemble_table, write_outputs

__all__ = ["SweepResult", "run_sweep", "sweep"]


@dataclass
class SweepResult:
    """The table (one row per world, grid order) and what sweep.json records."""

    table: np.ndarray
    info: dict
    out_dir: Path | None = None


def _plan_devices(device, devices, shards, dask) -> list[str] | None:
    """The device of every shard, or None for one in-process run on ``device``."""
    if devices:
        devs = [d.strip() for d in (devices.split(",") if isinstance(devices, str) else devices) if d.strip()]
        if not devs:
            raise SweepError("--devices: no device named")
        n = int(shards) if shards else len(devs)
        return [devs[i % len(devs)] for i in range(n)]
    dev = str(device) if device is not None else None
    if dev == "cuda" and not shards and not dask:
        count = visible_gpu_count()
        if count > 1:
            return [f"cuda:{i}" for i in range(count)]
        return None
    if shards is not None:
        n = int(shards)
        if n < 1:
            raise SweepError(f"--shards must be >= 1, got {shards}")
        if dev == "cuda":
            count = max(1, visible_gpu_count())
            return [f"cuda:{i % count}" for i in range(n)]
        return [dev or "default"] * n
    return None


def run_sweep(scene: Scene | str | Path, params, *, steps: int | None = None, overrides: dict | None = None,
              device=None, devices=None, shards: int | None = None, dask: str | None = None,
              out: str | Path | None = None, progress: bool = False, plot: bool = True, chunk: int = 50,
              max_batch: int | None = None, force: bool = False, notify=None) -> SweepResult:
    """Run a sweep and (with ``out``) write sweep.csv, sweep.json and sweep.png.

    Args:
        scene: base Scene or scene file.
        params: ``["kv=500:2000:8", "texture=on,off"]`` or ``{"kv": [500.0, 1000.0], ...}`` (see parse_param).
        steps: steps per world (default the scene's simulation.steps).
        overrides: dotted overrides applied to the base scene first (``--set``).
        device: Warp device of an in-process run ("cpu", "cuda:0"); "cuda" shards over every visible GPU.
        devices: list (or comma string) of devices, one shard process each (``shards`` > len cycles them).
        shards: number of shard processes (on ``device``, or cycling over ``devices``).
        dask: a Dask scheduler address ("tcp://host:8786") or "local:N" (a LocalCluster of N workers);
            shards become Dask tasks (one per worker unless ``shards`` says otherwise).
        max_batch: most worlds in one launch set (default: a whole batch).
        force: run worlds whose time step exceeds their stable estimate (default: refuse the sweep, naming them);
            sweep.json records which worlds were over it.
        notify: ``notify(line)`` for one-line notes (the output folder's cleaning); default: none.
    Returns:
        SweepResult: ``table`` (structured array, one row per world in grid order) and ``info``.
    """
    t_start = time.perf_counter()
    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    if overrides:
        scene = scene.with_overrides(overrides)
    if steps is not None:
        scene = scene.with_overrides({"simulation.steps": int(steps)})
    grid = make_grid(params)
    scenes = world_scenes(scene, grid)
    batches = plan_batches(scenes)
    if chunk < 1:
        raise SweepError(f"--chunk must be >= 1, got {chunk}")
    # the checks a run makes, before anything is allocated or a folder touched
    checks = check_worlds(scenes, batches, device if device not in ("cuda", "default") else None, force, max_batch)
    if out is None:
        return _sweep(scene, grid, scenes, batches, None, device, devices, shards, dask, progress, plot, chunk,
                      max_batch, checks, t_start)
    from ..interrupts import Interrupts
    from ..outputs import OutputFolder

    # one writer; an earlier sweep's files go; SIGINT / SIGTERM end it with a note, never a half-written table
    with Interrupts(), OutputFolder(out, extra_patterns=SWEEP_OUTPUTS) as folder:
        removed = folder.clean()
        if removed and notify is not None:
            notify(f"note: removed {len(removed)} file(s) of an earlier run from {folder.path} "
                   f"({', '.join(p.name for p in removed[:6])})")
        try:
            return _sweep(scene, grid, scenes, batches, out, device, devices, shards, dask, progress, plot, chunk,
                          max_batch, checks, t_start)
        except KeyboardInterrupt as e:  # SIGINT / SIGTERM: say what was not computed, leave no table
            from ..io import write_json

            write_json(Path(out) / "sweep.json", {"interrupted": True, "worlds": grid.worlds, "grid": grid.to_dict(),
                                                  "note": "interrupted before the batches finished: no sweep.csv "
                                                          "(a batch's worlds finish together)", "checks": checks})
            if notify is not None:
                notify(f"interrupted: the sweep's {grid.worlds} worlds did not finish; nothing but "
                       f"{Path(out) / 'sweep.json'} (\"interrupted\": true) was written")
            raise e


SWEEP_OUTPUTS = ("sweep.csv", "sweep.json", "sweep.png")
DT_CHECK_MAX_WORLDS = 512  # the stable-step estimate is ~10 ms a world: larger grids check a spread sample


def check_worlds(scenes, batches, device, force: bool, max_batch: int | None) -> dict:
    """Memory for the largest launch set, and each world's time step against its stable estimate (all worlds up to
    ``DT_CHECK_MAX_WORLDS``, else an even spread including the first and last). A world over its estimate refuses
    the sweep (one line naming it) unless ``force``; the result goes into sweep.json."""
    from collections import Counter

    from ..memory import check_memory
    from ..stability import StabilityError, check_dt

    sizes = Counter(batches)
    largest = max(sizes.values()) if sizes else 1
    if max_batch:
        largest = min(largest, max_batch)
    check_memory(scenes[0], largest, device, worlds_differ=True)
    W = len(scenes)
    picks = range(W) if W <= DT_CHECK_MAX_WORLDS else sorted(
        {round(i * (W - 1) / (DT_CHECK_MAX_WORLDS - 1)) for i in range(DT_CHECK_MAX_WORLDS)})
    over, first_error = [], None
    for w in picks:
        try:
            check_dt(scenes[w])
        except StabilityError as e:
            over.append(w)
            first_error = first_error or f"world {w}: {e}"
    if over and not force:
        more = f" [{len(over)} of the {len(picks)} worlds checked are over their estimate]" if len(over) > 1 else ""
        raise SweepError(f"{first_error}{more}")
    return {"dt_checked_worlds": len(picks), "over_stable_estimate": over, "forced": bool(over and force)}


def _sweep(scene, grid, scenes, batches, out, device, devices, shards, dask, progress, plot, chunk, max_batch,
           checks, t_start) -> SweepResult:
    total_ws = sum(s.simulation.steps for s in scenes)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total_ws, unit="world-step", unit_scale=True, desc=f"sweep {grid.worlds} worlds",
                   smoothing=0.1)
    on_progress = bar.update if bar is not None else None
    try:
        if dask:
            parts, run_info = run_on_dask(scene, grid, batches, dask, device=device, shards=shards, chunk=chunk,
                                          max_batch=max_batch, on_progress=on_progress)
        else:
            shard_devices = _plan_devices(device, devices, shards, dask)
            if shard_devices is None:
                dev = None if device in (None, "default") else device
                parts = [run_worlds(scene, grid.overrides, list(range(grid.worlds)), batches, dev, chunk,
                                    on_progress, max_batch, scenes=scenes)]
                launches = parts[0]["batches"]
                run_info = {"mode": "in-process", "shards": [{
                    "device": launches[0]["device"] if launches else str(dev), "worlds": grid.worlds,
                    "stepping_seconds": sum(b["stepping_seconds"] for b in launches)}]}
            else:
                parts, run_info = run_in_processes(scene, grid, batches, shard_devices, chunk=chunk,
                                                   max_batch=max_batch, on_progress=on_progress)
        if bar is not None:
            bar.update(max(0, bar.total - bar.n))  # worlds that failed early skip their last chunks
    finally:
        if bar is not None:
            bar.close()
    table = assemble_table(grid, scenes, batches, parts)
    wall = time.perf_counter() - t_start
    launch_sets = [b for p in parts for b in p["batches"]]
    shard_stepping = [sum(b["stepping_seconds"] for b in p["batches"]) for p in parts]
    ws_done = int(table["steps"].sum())
    run_info.update({
        "wall_seconds": wall,
        "world_steps": ws_done,
        "world_steps_per_second_end_to_end": ws_done / wall if wall > 0 else None,
        # shards run at the same time: the slowest shard's stepping time is the sweep's
        "stepping_seconds": max(shard_stepping) if shard_stepping else 0.0,
        "world_steps_per_second": ws_done / max(shard_stepping) if shard_stepping and max(shard_stepping) > 0
        else None,
        "launch_sets": launch_sets,
    })
    run_info["devices"] = sorted({b["device"] for b in launch_sets})
    info = _info(scene, grid, scenes, batches, table, run_info)
    info["checks"] = checks
    info["machine"] = _machine(parts, launch_sets)
    res = SweepResult(table, info)
    if out is not None:
        res.out_dir = write_outputs(res, out, plot=plot)
    return res


def _machine(parts: list[dict], launch_sets: list[dict]) -> dict:
    """Machine and card of the run: from the shards (they ran elsewhere), else of this process's device."""
    from ..io import machine_info

    if parts and parts[0].get("machine"):
        m = dict(parts[0]["machine"])
        m["shards"] = [{"host": p.get("host"), "device": p.get("device"),
                        "device_name": p.get("machine", {}).get("device_name")} for p in parts]
        return m
    return machine_info(launch_sets[0]["device"] if launch_sets else "cpu")


def sweep(scene, params, **kwargs) -> np.ndarray:
    """Run a sweep (arguments of :func:`run_sweep`) and return its table as a NumPy structured array."""
    return run_sweep(scene, params, **kwargs).table


def _info(scene: Scene, grid: Grid, scenes, batches, table, run_info) -> dict:
    from ..model import STRUCTURAL_KEYS, features_of

    firsts = {}
    for w, b in enumerate(batches):
        firsts.setdefault(b, w)
    batch_info = []
    for b, w in firsts.items():
        f = features_of([scenes[w]])
        varying = {k: scenes[w].get(k) for k in grid.keys if k in STRUCTURAL_KEYS}
        batch_info.append({"batch": b, "worlds": int(batches.count(b)), "first_world": w, "structural": varying,
                           "textured": f.textured, "friction": f.friction, "area": f.area, "volume": f.volume})
    failed = table[~table["finite"]]
    return {
        "scene": {"path": str(scene.path) if scene.path else None, "values": scene.to_dict()},
        "grid": grid.to_dict(),
        "grid_shape": list(grid.shape()),
        "worlds": grid.worlds,
        "order": "row-major over the --param keys in the order given (the first varies slowest)",
        "aliases": {**ALIASES, "<key>": "a key name found in one section only, e.g. kv -> material.kv",
                    "<section>": "section.enabled, e.g. texture -> texture.enabled (on/off)"},
        "outcomes": OUTCOME_DOCS,
        "note_failed": NOTE_FAILED,
        "method": "worlds with equal structural keys and kernel variant run as one batch (one launch per kernel "
                  "per step, world dimension W); outcomes reduced on the device after every step, no sphere "
                  "history kept; graphs of `chunk` steps, one host check per chunk; on CPU a world's row is "
                  "bitwise that of the world run alone",
        "batches": batch_info,
        "failures": [{"world": int(r["world"]), "step": int(r["fail_step"]), "kind": str(r["fail_kind"])}
                     for r in failed],
        "finite_worlds": int(table["finite"].sum()),
        "run": run_info,
    }
