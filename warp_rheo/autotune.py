"""``path="auto"`` on the CPU: the step path measured fastest on this machine for this scene shape, cached.

On a GPU the crossovers of :func:`warp_rheo.paths.auto_path` were measured once and hold across cards (the
lattice path from ``AUTO_LATTICE_MIN_POINTS`` points): a GPU keeps that rule. On the CPU the paths of a small
scene differ by a few tens of percent, and which one wins depends on the machine (the paper scene: the lattice
path 3 % ahead on one 2-core machine, the fused path 30 % ahead on another). There :func:`choose` times the
candidate paths (scatter, fused, and lattice and persistent where they apply) for a few steps each and takes the
fastest:

* every candidate is a Simulator of its own, built from the same scenes and options with that path; the
  Simulator being built is not stepped, so the decision changes no result beyond what choosing that path by
  name gives (the paths agree to the tolerances of tests/test_step_paths.py);
* compile and graph capture happen before the clock (a warm-up call); then interleaved rounds of 16-step graph
  replays, ``TIMING_SECONDS`` of timing in all (0.3 s), the best round of each path its time a step;
* the decision is cached per machine and scene shape in ``auto_paths.json`` under the user cache folder
  (:func:`cache_dir`): the key is the CPU model, the core count, the Warp and warp_rheo versions and the scene's
  shape (worlds, lattice, the kernels' features, precision, integrator, watchdog, graph, lattice segment);
* above ``MAX_POINTS`` points (all worlds together) nothing is timed: the rule's lattice path (a 33^3 step on the
  CPU: 9.9 ms lattice, 14.4 ms fused), and a step there is long enough that timing it would cost seconds.

Environment: ``WARP_RHEO_AUTOTUNE=0`` turns the measurement off (the rule of ``auto_path``),
``WARP_RHEO_AUTOTUNE=refresh`` measures again and overwrites the cached decision, ``WARP_RHEO_CACHE_DIR`` is the
cache folder. An unreadable or corrupt cache file is ignored (and rewritten whole); one that cannot be written is
a warning in the log, never an error.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
import time
from dataclasses import fields
from pathlib import Path

from ._warp import wp
from .log import get_logger

__all__ = ["choose", "enabled", "cache_dir", "cache_path", "cache_key", "load_cache", "save_decision",
           "measure", "step_seconds", "MAX_POINTS", "TIMING_SECONDS", "CACHE_FILE", "ENV_AUTOTUNE", "ENV_CACHE_DIR"]

_log = get_logger(__name__)

ENV_AUTOTUNE = "WARP_RHEO_AUTOTUNE"
ENV_CACHE_DIR = "WARP_RHEO_CACHE_DIR"
CACHE_FILE = "auto_paths.json"
CACHE_VERSION = 1
MAX_POINTS = 20_000  # points of all worlds together above which the CPU keeps the rule (nothing is timed)
TIMING_SECONDS = 0.3  # timing of all candidates together (compile and capture excluded)
ROUNDS = 3  # interleaved rounds: each path's best round is its figure (other work shares the machine)
BLOCK = 16  # steps a replay (Simulator.step replays graphs of 16 steps)

timer = time.perf_counter  # the clock of the measurement (tests replace it)


def enabled() -> bool:
    """Whether ``auto`` may measure (``WARP_RHEO_AUTOTUNE`` is not ``0``/``false``/``off``/``no``)."""
    return os.environ.get(ENV_AUTOTUNE, "1").strip().lower() not in ("0", "false", "off", "no")


def _refresh() -> bool:
    return os.environ.get(ENV_AUTOTUNE, "").strip().lower() == "refresh"


def cache_dir() -> Path:
    """``$WARP_RHEO_CACHE_DIR``, else ``$XDG_CACHE_HOME/warp_rheo``, else ``~/.cache/warp_rheo``."""
    if os.environ.get(ENV_CACHE_DIR):
        return Path(os.environ[ENV_CACHE_DIR]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME")
    if not base:
        try:
            base = str(Path.home() / ".cache")
        except RuntimeError:  # no home folder known
            import tempfile

            base = tempfile.gettempdir()
    return Path(base).expanduser() / "warp_rheo"


def cache_path() -> Path:
    return cache_dir() / CACHE_FILE


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def key_fields(sim) -> dict:
    """What the decision depends on: the machine, the versions, and the scene's shape (never its values, which
    change no kernel: a stiffness or a mass takes the same time a step)."""
    m = sim.model
    f = m.features
    feats = {fl.name: getattr(f, fl.name) for fl in fields(f)}
    feats["scalar"] = "float64" if f.scalar == wp.float64 else "float32"
    lat = m.lattice
    version = getattr(sys.modules.get("warp_rheo"), "__version__", "?")  # no import: __init__ imports sim
    return {"cpu": _cpu_model(), "cores": _cores(), "warp": wp.config.version, "warp_rheo": version,
            "worlds": int(m.worlds), "points": int(lat.point_count), "dims": [int(d) for d in lat.dims],
            "elements": [len(lat.edges), len(lat.tris), len(lat.tets)],
            "lattice_applies": m.lattice_rest_table()[1] is None, "features": feats,
            "integrator": sim.integrator, "watchdog": bool(sim.watchdog), "use_graph": bool(sim.use_graph),
            "lattice_segment": int(sim.lattice_segment)}


def cache_key(sim) -> str:
    """A short hash of :func:`key_fields` (the file keeps the fields next to it, for a reader)."""
    text = json.dumps(key_fields(sim), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def load_cache(path: Path | None = None) -> dict:
    """The cached decisions ``{key: entry}``; empty where the file is missing, unreadable or not ours."""
    path = cache_path() if path is None else Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as e:
        _log.warning("the auto-path cache %s is unreadable (%s): ignored, it will be rewritten", path, e)
        return {}
    if not isinstance(data, dict) or data.get("version") != CACHE_VERSION or not isinstance(data.get("entries"),
                                                                                           dict):
        _log.warning("the auto-path cache %s is not a version-%d cache: ignored, it will be rewritten", path,
                     CACHE_VERSION)
        return {}
    return {k: v for k, v in data["entries"].items() if isinstance(v, dict) and isinstance(v.get("path"), str)}


def save_decision(key: str, entry: dict, path: Path | None = None) -> bool:
    """Add one decision to the cache file, written whole through a temporary name (never half-written). Returns
    whether it was written; a folder or file that cannot be written is a warning, not an error."""
    path = cache_path() if path is None else Path(path)
    entries = load_cache(path)
    entries[key] = entry
    text = json.dumps({"version": CACHE_VERSION, "entries": entries}, indent=1, sort_keys=True, default=str) + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError as e:
        try:
            tmp.unlink()
        except OSError:
            pass
        _log.warning("the auto-path decision could not be cached in %s (%s): it will be measured again next time",
                     path, e)
        return False
    return True


def measure(sim, candidates: list[str], seconds: float = TIMING_SECONDS, rounds: int = ROUNDS) -> dict[str, float]:
    """Seconds a step of each candidate path: a Simulator of each (the scenes and options of ``sim``, which is not
    touched), warmed up (compile, capture), then ``rounds`` interleaved rounds of ``BLOCK``-step replays taking
    ``seconds`` in all; a path's figure is its best round."""
    trials = {}
    for name in candidates:
        trial = type(sim)(sim.model.scenes, device=sim.device, use_graph=sim.use_graph, watchdog=sim.watchdog,
                          path=name, lattice_segment=sim.lattice_segment, integrator=sim.integrator)
        trial.step(BLOCK)  # compile and capture: not timed
        wp.synchronize_device(trial.device)
        trials[name] = trial
    best = {name: float("inf") for name in candidates}
    slot = seconds / (rounds * len(candidates))
    for _ in range(rounds):
        for name, trial in trials.items():
            best[name] = min(best[name], step_seconds(trial, slot))
    return best


def step_seconds(trial, slot: float) -> float:
    """Seconds a step of ``trial`` (warmed up): ``BLOCK``-step replays for at least ``slot`` seconds of
    :data:`timer` (at most 4096 replays)."""
    reps, t0 = 0, timer()
    while True:
        trial.step(BLOCK)
        wp.synchronize_device(trial.device)
        reps += 1
        elapsed = timer() - t0
        if elapsed >= slot or reps >= 4096:
            return max(elapsed, 0.0) / (reps * BLOCK)


def choose(sim, candidates: list[str]) -> str | None:
    """The fastest of ``candidates`` for ``sim`` on this CPU: the cached decision, or a measurement (then cached).
    None where nothing is measured (turned off, a GPU, a single candidate, above ``MAX_POINTS``) or the
    measurement failed: the caller keeps its rule."""
    if not enabled() or not sim.device.is_cpu or len(candidates) < 2:
        return None
    if sim.model.worlds * sim.model.lattice.point_count > MAX_POINTS:
        return None
    try:
        key = cache_key(sim)
    except Exception as e:  # pragma: no cover - a scene shape this module does not know
        _log.warning("auto path: no cache key (%s): the rule decides", e)
        return None
    if not _refresh():
        entry = load_cache().get(key)
        if entry is not None and entry["path"] in candidates:
            _log.info("auto path: %s (measured on this machine for this scene shape, cached in %s)", entry["path"],
                      cache_path())
            return entry["path"]
    t0 = time.perf_counter()
    try:
        times = measure(sim, candidates)
    except Exception as e:  # a measurement must never stop a run: the rule decides
        _log.warning("auto path: timing the step paths failed (%s: %s): the rule decides", type(e).__name__, e)
        return None
    path = min(times, key=times.get)
    _log.info("auto path: %s, measured (%s; %.2f s)", path,
              ", ".join(f"{k} {v * 1e6:.1f} us/step" for k, v in times.items()), time.perf_counter() - t0)
    save_decision(key, {"path": path, "seconds_per_step": times, "fields": key_fields(sim),
                        "measured": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    return path
