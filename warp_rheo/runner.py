"""Run a scene end to end and write its results (shared by the CLI and the Python API).

What a run guarantees about its output folder (``docs/stability.md``, "Runs that stop early"):

* **One writer.** The folder is locked for the run (:class:`~warp_rheo.outputs.OutputFolder`); a second run
  into it is refused in one line. The result files of an earlier run there are removed first, with one line
  saying which, so no old ``sphere.csv`` passes for this run's.
* **Nothing truncated under a final name.** The sphere rows are streamed, a chunk of steps at a time, to a
  hidden ``.sphere.<pid>.partial.csv`` that is renamed to ``sphere.csv`` when the run ends; ``summary.json``
  is written to a temporary name and renamed. A full disk is one line (exit code 2).
* **Interrupts keep what was computed.** SIGINT or SIGTERM waits for the chunk in flight, then the rows so far
  and a ``summary.json`` with ``"interrupted": true`` and the step reached are written, one line says so, and
  :class:`~warp_rheo.interrupts.RunInterrupted` is raised (exit code 130 or 143 from the CLI).
* **Checked before, watched during.** The memory the lattice needs is checked before anything is allocated
  (:mod:`warp_rheo.memory`); the time step against the stable estimate (:func:`warp_rheo.stability.check_dt`,
  unless ``force``, which ``summary.json`` records with the estimate it overrode); the mechanical energy at
  chunk boundaries (:mod:`warp_rheo.energy`): a bounded explosion is a failure like a non-finite value.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import UserError
from .io import CSV_HEADER, csv_format, machine_info, write_json
from .scene import Scene

__all__ = ["RunOutput", "run_scene", "StepPathError", "failure_line", "run_exit_code", "validate_scene",
           "EXIT_OK", "EXIT_FAILED_RUN", "SEGMENT_SECONDS", "SEGMENT_MAX_SECONDS"]

EXIT_OK = 0
EXIT_FAILED_RUN = 3
SEGMENT_SECONDS = 1.0  # shortest wall time of one Simulator.run call (segment) once the run is under way
SEGMENT_MAX_SECONDS = 5.0  # longest: an interrupt waits at most about this long
FIRST_CHUNK = 10  # steps a graph of the first segment (a CPU graph's capture costs ~0.8 ms a launch it holds)
ENERGY_OVERHEAD = 0.02  # at most this fraction of the stepping's wall time goes into energy checks
PROGRESS_SECONDS = 0.25  # the progress bar is updated at most this often within a segment
PROGRESS_DELAY = 0.5  # the progress bar is shown for a run expected to take this long (a shorter one never imports
# tqdm: 0.1 s); it appears at the end of a segment (the first is 50 steps), outside the stepping's clock


class StepPathError(UserError):
    """A step path (``--path``) that does not apply to the scene."""


@dataclass
class RunOutput:
    result: object  # sim.RunResult of the whole run (rows of every segment)
    summary: dict
    simulator: object


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def validate_scene(scene: Scene, device=None, worlds: int = 1, force: bool | None = False,
                   steps: int | None = None, path: str | None = None) -> dict:
    """The checks a run makes before it allocates anything; raises a UserError with one line if one fails.

    * memory (:func:`warp_rheo.memory.check_memory`), always;
    * the time step (:func:`warp_rheo.stability.check_dt`) unless ``force`` is None (not checked) or True (the
      estimate is computed and returned, and the run goes on).

    Returns ``{"memory": estimate, "stability": estimate dict or None, "forced": bool, or None where the step
    was not checked here}`` for summary.json.
    """
    from .memory import check_memory
    from .stability import StabilityError, check_dt, estimate_dt

    mem = check_memory(scene, worlds, device, steps=steps, path=path)  # path: the Simulator's (lean lattice)
    out = {"memory": {"device_bytes": mem["device"], "host_bytes": mem["host"]}, "stability": None,
           "forced": None}  # None: the caller checked the time step (or did not)
    if force is None:
        return out
    out["forced"] = False
    try:
        est = check_dt(scene)
    except StabilityError:
        if not force:
            raise
        est = estimate_dt(scene, method="auto")
        out["forced"] = True
    out["stability"] = est.to_dict() if est is not None else None
    return out


def failure_line(summary: dict, out_dir=None) -> str | None:
    """The one line (without "error: ") that names why a run failed, or None if it did not."""
    f = summary.get("failure")
    if not f:
        return None
    where = f"; results up to that step are in {out_dir}" if out_dir is not None else ""
    if f.get("kind") == "energy":
        return f"{f['message']}{where}"
    return (f"the run went unstable at step {f['step']} ({f['kind']} produced a non-finite or runaway value)"
            f"{where}")


def run_exit_code(summary: dict) -> int:
    """0, or 3 for a run that failed (the watchdog, the energy check, a non-finite result)."""
    return EXIT_FAILED_RUN if summary.get("failure") or not summary.get("finite", True) else EXIT_OK


class _Rows:
    """The sphere rows of the whole run, kept for the RunResult and streamed to the CSV."""

    def __init__(self, stream):
        self.stream = stream
        self.t, self.q, self.qd = [], [], []
        self.count = 0

    def add(self, t, q, qd, first_row: bool):
        s = 0 if first_row else 1  # each segment's row 0 is the previous segment's last row
        t, q, qd = t[s:], q[s:], qd[s:]
        self.t.append(t)
        self.q.append(q)
        self.qd.append(qd)
        if self.stream is not None:
            self.stream.write(_csv_rows(t, q, qd, self.count))
        self.count += len(t)

    def truncate(self, rows: int):
        """Keep the first ``rows`` rows (of the lists; the stream is truncated by the caller)."""
        t, q, qd = self.arrays()
        self.t, self.q, self.qd = [t[:rows]], [q[:rows]], [qd[:rows]]
        self.count = rows

    def arrays(self):
        return np.concatenate(self.t), np.concatenate(self.q), np.concatenate(self.qd)


def run_scene(scene: Scene, out_dir: str | Path | None = None, device=None, steps: int | None = None,
              progress: bool = False, csv_name: str = "sphere.csv", summary_name: str = "summary.json",
              usd_path: str | Path | None = None, usd_every: int = 10, path: str = "auto",
              force: bool | None = None, energy_check: bool = True, clean: bool = True,
              notify=_stderr, inputs=(), callback=None) -> RunOutput:
    """Run ``steps`` (default ``simulation.steps``) of one scene; write the sphere CSV and summary JSON.

    Args:
        force: None: the time step is not checked here (the caller did); False: a step above the stable
            estimate is refused (:class:`~warp_rheo.stability.StabilityError`); True: it runs anyway and
            summary.json records ``"forced": true`` with the estimate.
        energy_check: stop the run when its mechanical energy grows (:class:`~warp_rheo.energy.EnergyMonitor`).
        clean: remove an earlier run's result files from ``out_dir`` first (``paper`` cleans once for both runs).
        notify: called with each one-line notice (stale files removed, interrupted); default: stderr.
        inputs: files the run reads (its scene), never removed by the cleaning.
        callback: ``callback(sim, done)`` after every chunk (``Simulator.run``'s; the live view's ``--view``).

    Returns the RunResult of the whole run, the summary dict and the Simulator (for its final state). Raises
    :class:`~warp_rheo.interrupts.RunInterrupted` after writing the results so far if SIGINT or SIGTERM came.
    """
    from .interrupts import Interrupts
    from .outputs import OutputFolder

    steps = scene.simulation.steps if steps is None else int(steps)
    notify = notify or (lambda line: None)
    # refused before the folder is touched: an earlier run's results stay where a run never started
    checks = validate_scene(scene, device, 1, force, steps=min(steps, 1_000_000), path=path)
    folder = OutputFolder(out_dir) if out_dir is not None else None
    with Interrupts() as irq:
        if folder is None:
            return _run(scene, None, None, device, steps, progress, csv_name, summary_name, usd_path, usd_every,
                        path, checks, energy_check, notify, irq, callback)
        with folder:
            if clean:
                keep = [scene.path] if getattr(scene, "path", None) else []
                removed = folder.clean(keep=[*keep, *inputs])
                if removed:
                    names = ", ".join(p.name for p in removed[:6]) + (", ..." if len(removed) > 6 else "")
                    notify(f"note: removed {len(removed)} file(s) of an earlier run from {folder.path} ({names})")
            return _run(scene, folder.path, folder, device, steps, progress, csv_name, summary_name, usd_path,
                        usd_every, path, checks, energy_check, notify, irq, callback)


def _run(scene, out, folder, device, steps, progress, csv_name, summary_name, usd_path, usd_every, path, checks,
         energy_check, notify, irq, callback=None) -> RunOutput:
    from .interrupts import RunInterrupted
    from .outputs import CsvStream
    from .sim import RunResult, create_simulator

    try:
        sim = create_simulator(scene, device=device, path=path)
    except UserError:
        raise
    except ValueError as e:  # a step path that does not apply to this scene
        raise StepPathError(f"--path {path}: {e}") from None
    recorder = None
    if usd_path is not None:
        from .usd_io import UsdRecorder

        recorder = UsdRecorder(sim, usd_path, every=usd_every)
    s_names = sim.model.sphere_names
    stream = None
    try:
        fmt = csv_format(scene.simulation.precision)
        stream = CsvStream(out / csv_name, CSV_HEADER, fmt) if (out is not None and s_names) else None
        monitor = None
        if energy_check:
            from .energy import EnergyMonitor

            monitor = EnergyMonitor(sim, max_overhead=ENERGY_OVERHEAD)
    except BaseException:
        _abort(stream, recorder)
        raise
    rows = _Rows(stream)
    chunk = usd_every if recorder else 50
    # row 0: the state before the first step; each segment's own row 0 repeats the row before it
    rows.add(np.array([float(sim.completed_steps()[0]) * scene.dt]), sim.state.sphere_q.numpy()[None].astype(float),
             sim.state.sphere_qd.numpy()[None].astype(float), first_row=True)
    bar = None
    done, wall, failures, energy_fail, interrupted = 0, 0.0, [], None, None
    seg = min(steps, chunk)
    # the first segment (it measures the rate) in graphs of few steps: its graph is captured again by the next,
    # longer segment (new history arrays), and a graph's capture costs in proportion to the launches it holds
    seg_chunk = chunk if recorder is not None else min(chunk, FIRST_CHUNK)
    shown = [0, time.perf_counter()]  # steps on the progress bar, when it was last updated
    started = shown[1]

    def show(step: int, rate: float | None = None) -> None:
        """The progress bar at ``step``, at most every PROGRESS_SECONDS. ``rate``: a segment ended (steps per
        second): the bar is created there if the whole run is expected to take PROGRESS_DELAY or more."""
        nonlocal bar
        now = time.perf_counter()
        if bar is None:
            if rate is None or step >= steps or now - started + (steps - step) / rate < PROGRESS_DELAY:
                return
            from tqdm import tqdm

            bar = tqdm(total=steps, unit="step", leave=False)
        elif now - shown[1] < PROGRESS_SECONDS and step < steps:
            return
        bar.update(step - shown[0])
        shown[:] = step, now

    try:
        while done < steps and not failures and energy_fail is None:
            n = min(seg, steps - done)
            offset = done

            def on_chunk(d, offset=offset):
                nonlocal energy_fail
                if recorder is not None:
                    recorder.on_chunk(offset + d)
                if monitor is not None and energy_fail is None and (monitor.due() or offset + d >= steps):
                    msg = monitor.check(offset + d)
                    if msg:
                        energy_fail = (offset + d, msg)
                if bar is not None:
                    show(offset + d)

            t0 = time.perf_counter()
            res = sim.run(n, chunk=seg_chunk, on_chunk=on_chunk, callback=callback)
            seconds = time.perf_counter() - t0
            seg_chunk = chunk
            rows.add(res.time, res.sphere_q, res.sphere_qd, first_row=False)
            done += int(res.steps_done[0])
            wall += res.wall_seconds
            failures = res.failures
            irq.defer()  # from the first completed segment on, a signal waits for the segment in flight
            if progress:
                show(done, max(int(res.steps_done[0]), 1) / max(res.wall_seconds, 1e-9))
            if irq.pending:
                break
            # the next segment: a whole number of chunks, at most 64x longer, of a wall time that keeps the cost
            # of a Simulator.run call (it captures its graph again: ~0.1 s on the CPU) under 5 %, within 1 - 5 s
            overhead = max(seconds - res.wall_seconds, 0.0)
            target = min(max(SEGMENT_SECONDS, 20.0 * overhead), SEGMENT_MAX_SECONDS)
            rate = n / max(res.wall_seconds, 1e-9)  # the steps alone (the first segment's time holds the compile)
            seg = int(min(64 * n, max(chunk, rate * target)) // chunk * chunk) or chunk
    except RunInterrupted as e:  # a signal during the first segment, or a second signal: keep what is complete
        interrupted = e.signum
    except BaseException:
        _abort(stream, recorder)
        raise
    finally:
        if bar is not None:
            bar.close()
    if irq.pending and interrupted is None:
        interrupted = irq.signum
    if energy_fail is not None:
        # the run went on to the end of its segment; its results end at the chunk whose energy failed
        done = min(done, energy_fail[0])
    if rows.count > done + 1:
        rows.truncate(done + 1)
        if stream is not None:
            stream.rewrite(_csv_rows(*rows.arrays()))
    t, q, qd = rows.arrays()
    result = RunResult(t, q, qd, np.array([done]), failures, wall)
    if recorder is not None:
        recorder.finish(result)
    final = {}
    for k, name in enumerate(s_names):
        final[name] = {"position": q[-1, 0, k], "velocity": qd[-1, 0, k]}
    pts = sim.points()
    failure = failures[0] if failures else None
    if energy_fail is not None and failure is None:
        failure = {"world": 0, "step": energy_fail[0], "kind": "energy", "message": energy_fail[1]}
    outputs = []
    if stream is not None:
        outputs.append(csv_name)
    if usd_path is not None and out is not None:
        from .usd_io import samples_layer_path

        up = Path(usd_path)
        for p in (up, samples_layer_path(up), up.with_name(f"{up.stem}_height.png"),
                  up.with_name(f"{up.stem}_normal.png")):
            if p.exists() and p.resolve().parent == Path(out).resolve():
                outputs.append(p.name)
    summary = {
        "scene": str(scene.path) if scene.path else scene.name,
        "device": str(sim.device),
        "steps": done,
        "steps_requested": steps,
        "complete": done == steps and failure is None and interrupted is None,
        "interrupted": interrupted is not None,
        "interrupt_signal": _signame(interrupted),
        "dt": scene.dt,
        "wall_seconds": wall,
        "steps_per_second": done / wall if wall > 0 else None,
        **sim.model.counts,
        "final": final,
        "finite": bool(result.finite and np.isfinite(pts).all()),
        "failure": failure,
        "forced": checks["forced"],
        "stability_estimate": checks["stability"],
        "energy": monitor.record() if monitor is not None else None,
        "memory_estimate": checks["memory"],
        "kernels": sim.explain(),
        "machine": machine_info(sim.device),
        "parameters": scene.to_dict(),
        "outputs": outputs + ([summary_name] if out is not None else []),
    }
    if out is not None:
        if stream is not None:
            stream.close()
        write_json(out / summary_name, summary)
    output = RunOutput(result, summary, sim)
    if interrupted is None and irq.pending:  # a signal while the complete results were being written
        interrupted = irq.signum
    if interrupted is not None:
        where = f"; the {done} steps computed are in {out} ({summary_name}: \"interrupted\": true)" if out else ""
        line = f"interrupted by {_signame(interrupted)} at step {done} of {steps}{where}"
        notify(line)
        raise RunInterrupted(interrupted, line, summary)
    return output


def _abort(stream, recorder) -> None:
    """A run that ends by an error: no partial CSV under a final name, the USD writer closed."""
    if stream is not None:
        stream.abort()
    if recorder is not None:
        recorder.close()


def _signame(signum) -> str | None:
    if signum is None:
        return None
    import signal

    return signal.Signals(signum).name


def _csv_rows(t, q, qd, first: int = 0) -> np.ndarray:
    """``step,t,x,y,z,vx,vy,vz`` rows of the first sphere of world 0."""
    return np.column_stack([first + np.arange(len(t)), t, q[:, 0, 0], qd[:, 0, 0]])
