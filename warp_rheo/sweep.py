"""Parameter sweeps: a grid of scene values run as batched worlds, one table row per world.

A sweep is the Cartesian product of ``--param`` values (the first parameter varies slowest). Every grid point
is one world: the base scene with that point's overrides. Worlds that share their structure (the keys of
``model.STRUCTURAL_KEYS``) *and* their kernel variant (``model.features_of``: textured or not, friction, ...)
form a batch, advanced by one set of kernel launches with a leading world dimension. Grouping by kernel variant
as well as by structure keeps every world on exactly the kernels it would use alone, so a world's row does not
depend on which other worlds shared its launch, on how the sweep was sharded, or on the batch size.

Outcomes are reduced on the device after every step (a few numbers per world), so a sweep never stores the
sphere history ([steps + 1, W, S] would be 400 MB for 16,384 worlds in float32) and the device never waits
for the host inside a chunk of steps. Their definitions are :data:`OUTCOME_DOCS`; the CSV and JSON repeat them.

Example::

    from warp_rheo.sweep import sweep
    table = sweep("scenes/paper_sphere_drop.toml", ["kv=500:2000:8", "cd=1e4,1e5,1e6", "texture=on,off"])
    table["sideways_max_m"]    # one value per world, in grid order
"""

import functools
import itertools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import UserError
from .scene import SCHEMA, Scene, SceneError, load_scene, parse_value, scene_from_dict

__all__ = ["sweep", "run_sweep", "SweepResult", "SweepError", "Grid", "make_grid", "resolve_key", "parse_param",
           "BatchRunner", "ALIASES", "OUTCOME_DOCS", "read_sweep_csv", "compare_tables", "register"]


class SweepError(UserError):
    """A sweep that cannot run (bad --param, unknown key, bad shard or device option): one line."""


# ---- parameter names ---------------------------------------------------------------------------------

# short names, besides any key name that occurs in exactly one section (kv -> material.kv, dt -> simulation.dt)
# and a section name alone for its `enabled` switch (texture -> texture.enabled)
ALIASES = {
    "k_contact": "contact.stiffness",
    "c_contact": "contact.damping",
    "k_floor": "floor.stiffness",
    "c_floor": "floor.damping",
    "mu_floor": "floor.friction",
    "h_max": "texture.height_scale",
    "sphere_mass": "sphere.mass",
    "sphere_radius": "sphere.radius",
    "sphere_position": "sphere.position",
    "sphere_velocity": "sphere.velocity",
}

_TRUE = ("on", "true", "yes", "1")
_FALSE = ("off", "false", "no", "0")


def resolve_key(name: str) -> str:
    """The dotted scene key of a --param name: a dotted key, an alias, a unique key name or a section name."""
    name = name.strip()
    if "." in name:
        section, _, key = name.partition(".")
        if section in SCHEMA and key in SCHEMA[section]:
            return name
        raise SweepError(f"--param: unknown scene key '{name}' (sections: {', '.join(SCHEMA)})")
    if name in ALIASES:
        return ALIASES[name]
    if name in SCHEMA and "enabled" in SCHEMA[name]:
        return f"{name}.enabled"
    hits = [f"{s}.{name}" for s, fields in SCHEMA.items() if name in fields]
    if len(hits) == 1:
        return hits[0]
    if hits:
        raise SweepError(f"--param: '{name}' is ambiguous ({', '.join(hits)}); give the dotted key")
    raise SweepError(f"--param: unknown parameter '{name}' (use section.key, e.g. material.kv, or an alias: "
                     f"{', '.join(sorted(ALIASES))})")


def _split_top(text: str) -> list[str]:
    """Split at commas outside brackets and quotes, so list values such as [-1.7,2.5,0] stay whole."""
    parts, depth, quote, cur = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def _coerce(key: str, value: Any, where: str) -> Any:
    """One sweep value as the scene schema wants it (bools from on/off, ints kept whole)."""
    section, name = key.split(".")
    kind = SCHEMA[section][name].kind
    if isinstance(value, np.generic):
        value = value.item()
    if kind == "bool":
        if isinstance(value, bool):
            return value
        text = str(value).strip().lower()
        if text in _TRUE:
            return True
        if text in _FALSE:
            return False
        raise SweepError(f"{where}: {key} is on/off (true/false), got {value!r}")
    if isinstance(value, str) and kind not in ("str", "path"):
        value = parse_value(value)
    if kind == "int" and isinstance(value, float) and value.is_integer():
        value = int(value)
    if kind == "float" and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind in ("float", "int") and (isinstance(value, bool) or not isinstance(value, int | float)):
        raise SweepError(f"{where}: {key} expects a number, got {value!r}")
    if kind in ("vec3", "int3") and isinstance(value, tuple | np.ndarray):
        value = list(np.asarray(value).tolist())
    return value


def parse_param(text: str) -> tuple[str, list]:
    """``KEY=start:stop:count`` (linear; ``start:stop:count:log`` geometric) or ``KEY=v1,v2,...``.

    Returns the dotted key and the list of values. Raises SweepError (one line) on bad input.
    """
    name, sep, spec = text.partition("=")
    where = f"--param {text}"
    if not sep or not name.strip() or not spec.strip():
        raise SweepError(f"--param expects KEY=start:stop:count or KEY=v1,v2,..., got '{text}'")
    key = resolve_key(name)
    spec = spec.strip()
    section, k = key.split(".")
    kind = SCHEMA[section][k].kind
    if ":" in spec and "[" not in spec and kind in ("float", "int"):
        parts = spec.split(":")
        log = len(parts) == 4 and parts[3].strip().lower() in ("log", "geom")
        if len(parts) != 3 and not log:
            raise SweepError(f"{where}: a range is start:stop:count (or start:stop:count:log)")
        try:
            start, stop = float(parts[0]), float(parts[1])
            count = float(parts[2])
        except ValueError:
            raise SweepError(f"{where}: a range is start:stop:count with numbers, got '{spec}'") from None
        if not (math.isfinite(start) and math.isfinite(stop)):
            raise SweepError(f"{where}: range ends must be finite")
        if not count.is_integer() or count < 1:
            raise SweepError(f"{where}: the count of a range must be a whole number >= 1, got '{parts[2]}'")
        count = int(count)
        if count == 1 and start != stop:
            raise SweepError(f"{where}: a range of 1 value needs start == stop")
        if log:
            if start <= 0 or stop <= 0:
                raise SweepError(f"{where}: a log range needs positive ends")
            values = np.geomspace(start, stop, count)
        else:
            values = np.linspace(start, stop, count)
        values = [float(v) for v in values]
        if kind == "int":
            if not all(float(v).is_integer() for v in np.round(values, 9)):
                raise SweepError(f"{where}: {key} is an integer and the range gives fractions")
            values = [int(round(v)) for v in values]
    else:
        items = _split_top(spec)
        if any(not i for i in items):
            raise SweepError(f"{where}: empty value in the list")
        values = [_coerce(key, parse_value(i) if kind not in ("str", "path", "bool") else i, where) for i in items]
    values = [_coerce(key, v, where) for v in values]
    if len({repr(v) for v in values}) != len(values):
        raise SweepError(f"{where}: a value is listed twice")
    return key, values


# ---- the grid ------------------------------------------------------------------------------------------

@dataclass
class Grid:
    """The swept keys, their values, and one override dict per world (first key slowest)."""

    keys: list[str]
    given: list[str]
    values: list[list]
    overrides: list[dict] = field(default_factory=list)

    @property
    def worlds(self) -> int:
        return len(self.overrides)

    def shape(self) -> tuple[int, ...]:
        return tuple(len(v) for v in self.values)

    def to_dict(self) -> list[dict]:
        return [{"key": k, "given": g, "values": v} for k, g, v in zip(self.keys, self.given, self.values)]


def make_grid(params) -> Grid:
    """A Grid from ``["kv=500:2000:8", ...]`` or ``{"kv": [500, 1000], "texture": "on,off"}``."""
    items: list[tuple[str, str, list]] = []
    if isinstance(params, dict):
        for name, spec in params.items():
            if isinstance(spec, str):
                key, values = parse_param(f"{name}={spec}")
            else:
                key = resolve_key(name)
                values = [_coerce(key, v, f"--param {name}") for v in list(spec)]
                if not values:
                    raise SweepError(f"--param {name}: no values")
            items.append((key, str(name), values))
    else:
        for text in params or []:
            key, values = parse_param(text)
            items.append((key, text.partition("=")[0].strip(), values))
    if not items:
        raise SweepError("a sweep needs at least one --param KEY=VALUES")
    keys = [k for k, _, _ in items]
    dup = {k for k in keys if keys.count(k) > 1}
    if dup:
        raise SweepError(f"--param: {', '.join(sorted(dup))} given more than once")
    values = [v for _, _, v in items]
    overrides = [dict(zip(keys, point)) for point in itertools.product(*values)]
    return Grid(keys, [g for _, g, _ in items], values, overrides)


def world_scenes(base: Scene, grid: Grid) -> list[Scene]:
    """One validated Scene per world; an invalid grid point is a one-line error naming it."""
    scenes = []
    for i, ov in enumerate(grid.overrides):
        try:
            scenes.append(base.with_overrides(ov))
        except SceneError as e:
            point = ", ".join(f"{k}={v}" for k, v in ov.items())
            raise SweepError(f"world {i} ({point}): {e}") from None
    return scenes


def batch_key(scene: Scene) -> tuple:
    """Worlds with equal keys run in one launch set: the structural keys and the kernel variant."""
    from .model import STRUCTURAL_KEYS, features_of

    return tuple(repr(scene.get(k)) for k in STRUCTURAL_KEYS) + (features_of([scene]),)


def plan_batches(scenes: list[Scene]) -> list[int]:
    """Batch id of every world: batches numbered in order of their first world."""
    ids: dict[tuple, int] = {}
    return [ids.setdefault(batch_key(s), len(ids)) for s in scenes]


# ---- outcomes ------------------------------------------------------------------------------------------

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
    from .kernels.observe import observer_kernel

    return observer_kernel(scalar)


def _residual_kernel(scalar):
    from .kernels.observe import residual_kernel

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
        from ._warp import wp
        from .kernels.common import NO_FAILURE, types
        from .sim import Launch, create_simulator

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
        from .sim import replay_function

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
        from ._warp import wp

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
        from ._warp import wp

        m, s = self.sim.model, self.sim.state
        lat = m.lattice
        if len(lat.edges) == 0:
            return np.zeros(self.worlds)
        unit = (lat.points - lat.points.mean(0)) / lat.spacing
        unit_len = np.linalg.norm(unit[lat.edges[:, 1]] - unit[lat.edges[:, 0]], axis=1)
        f64 = functools.partial(wp.array, dtype=wp.float64, device=self.device)
        out = wp.zeros(self.worlds, dtype=wp.float64, device=self.device)
        wp.launch(_residual_kernel(m.scalar), dim=self.worlds, device=self.device, inputs=[
            m.edge_indices, f64(unit_len), f64([sc.object.spacing for sc in m.scenes]),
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
        from .kernels.common import FAIL_NAMES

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


# ---- running a set of worlds (one shard) ---------------------------------------------------------------

def scene_payload(scene: Scene) -> dict:
    """A picklable, path-independent description of a scene (every value, texture paths absolute)."""
    return {"tables": scene.to_dict(), "path": str(scene.path) if scene.path else None}


def scene_from_payload(payload: dict) -> Scene:
    return scene_from_dict(payload["tables"], payload["path"])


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


# ---- the sweep -----------------------------------------------------------------------------------------

@dataclass
class SweepResult:
    """The table (one row per world, grid order) and what sweep.json records."""

    table: np.ndarray
    info: dict
    out_dir: Path | None = None


def _param_columns(grid: Grid, scenes: list[Scene]) -> list[tuple[str, str, Any]]:
    """(column name, dtype, values) of the swept keys; vectors become .x/.y/.z columns."""
    cols = []
    for key in grid.keys:
        section, k = key.split(".")
        kind = SCHEMA[section][k].kind
        vals = [s.get(key) for s in scenes]
        if kind in ("vec3", "int3"):
            arr = np.array(vals, dtype=np.float64 if kind == "vec3" else np.int64).reshape(len(vals), 3)
            for i, axis in enumerate("xyz"):
                cols.append((f"{key}.{axis}", "f8" if kind == "vec3" else "i8", arr[:, i]))
        elif kind == "float":
            cols.append((key, "f8", np.array(vals, dtype=np.float64)))
        elif kind == "int":
            cols.append((key, "i8", np.array(vals, dtype=np.int64)))
        elif kind == "bool":
            cols.append((key, "?", np.array(vals, dtype=bool)))
        else:
            text = [",".join(v) if isinstance(v, tuple) else str(v) for v in vals]
            cols.append((key, f"U{max(1, max(len(t) for t in text))}", np.array(text)))
    return cols


def _assemble(grid: Grid, scenes: list[Scene], batches: list[int], parts: list[dict]) -> np.ndarray:
    W = grid.worlds
    pcols = _param_columns(grid, scenes)
    world = np.concatenate([p["world"] for p in parts]) if parts else np.zeros(0, np.int64)
    if sorted(world.tolist()) != list(range(W)):
        raise RuntimeError(f"sweep shards returned {len(world)} rows for {W} worlds")
    order = np.argsort(world, kind="stable")
    dtype = [("world", "i8"), ("batch", "i8")] + [(n, d) for n, d, _ in pcols]
    kind_len = max([1] + [len(str(k)) for p in parts for k in p["fail_kind"]])
    dtype += [(n, d if n != "fail_kind" else f"U{kind_len}") for n, d in OUTCOMES]
    table = np.zeros(W, dtype=dtype)
    table["world"] = np.arange(W)
    table["batch"] = batches
    for n, _, v in pcols:
        table[n] = v
    for n, _ in OUTCOMES:
        table[n] = np.concatenate([np.asarray(p[n]) for p in parts])[order]
    return table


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
        from .shard import visible_gpu_count

        count = visible_gpu_count()
        if count > 1:
            return [f"cuda:{i}" for i in range(count)]
        return None
    if shards is not None:
        n = int(shards)
        if n < 1:
            raise SweepError(f"--shards must be >= 1, got {shards}")
        if dev == "cuda":
            from .shard import visible_gpu_count

            count = max(1, visible_gpu_count())
            return [f"cuda:{i % count}" for i in range(n)]
        return [dev or "default"] * n
    return None


def run_sweep(scene: Scene | str | Path, params, *, steps: int | None = None, overrides: dict | None = None,
              device=None, devices=None, shards: int | None = None, dask: str | None = None,
              out: str | Path | None = None, progress: bool = False, plot: bool = True, chunk: int = 50,
              max_batch: int | None = None) -> SweepResult:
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
    if out is not None:
        from .io import ensure_dir

        ensure_dir(out)  # an unwritable folder fails now, not after the run
    if chunk < 1:
        raise SweepError(f"--chunk must be >= 1, got {chunk}")
    total_ws = sum(s.simulation.steps for s in scenes)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total_ws, unit="world-step", unit_scale=True, desc=f"sweep {grid.worlds} worlds",
                   smoothing=0.1)
    on_progress = bar.update if bar is not None else None
    try:
        if dask:
            from .shard import run_on_dask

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
                from .shard import run_in_processes

                parts, run_info = run_in_processes(scene, grid, batches, shard_devices, chunk=chunk,
                                                   max_batch=max_batch, on_progress=on_progress)
        if bar is not None:
            bar.update(max(0, bar.total - bar.n))  # worlds that failed early skip their last chunks
    finally:
        if bar is not None:
            bar.close()
    table = _assemble(grid, scenes, batches, parts)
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
    info["machine"] = _machine(parts, launch_sets)
    res = SweepResult(table, info)
    if out is not None:
        res.out_dir = write_outputs(res, out, plot=plot)
    return res


def _machine(parts: list[dict], launch_sets: list[dict]) -> dict:
    """Machine and card of the run: from the shards (they ran elsewhere), else of this process's device."""
    from .io import machine_info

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
    from .model import STRUCTURAL_KEYS, features_of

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


# ---- files ---------------------------------------------------------------------------------------------

def _fmt(v) -> str:
    if isinstance(v, np.bool_ | bool):
        return "true" if v else "false"
    if isinstance(v, np.floating | float):
        text = f"{float(v):.9g}"
        return text if any(c in text for c in ".eEn") else text + ".0"  # a float column stays float when read
    return str(v)


def write_csv(path: str | Path, table: np.ndarray, info: dict | None = None) -> None:
    """sweep.csv: ``#`` comment lines defining the columns, a header row, one row per world."""
    import csv

    with open(path, "w", newline="", encoding="utf-8") as fh:
        fh.write("# warp-rheo sweep: one row per world; outcome definitions:\n")
        for name in table.dtype.names:
            if name in OUTCOME_DOCS:
                fh.write(f"#   {name}: {OUTCOME_DOCS[name]}\n")
        fh.write(f"#   {NOTE_FAILED}\n")
        if info is not None:
            fh.write(f"# scene: {info['scene']['path']}; grid: "
                     + "; ".join(f"{g['key']} = {g['values']}" for g in info["grid"]) + "\n")
        w = csv.writer(fh)
        w.writerow(table.dtype.names)
        for row in table:
            w.writerow([_fmt(v) for v in row])


def read_sweep_csv(path: str | Path) -> np.ndarray:
    """Read a sweep.csv back into a structured array (numbers as float, true/false as bool)."""
    import csv

    with open(path, encoding="utf-8") as fh:
        lines = [ln for ln in fh if not ln.startswith("#")]
    rows = list(csv.reader(lines))
    names, body = rows[0], rows[1:]
    cols = []
    for j, name in enumerate(names):
        raw = [r[j] for r in body]
        if all(x in ("true", "false") for x in raw):
            cols.append((name, np.array([x == "true" for x in raw])))
            continue
        try:
            arr = np.array([float(x) for x in raw])
            if np.isfinite(arr).all() and all("." not in x and "e" not in x.lower() for x in raw):
                arr = arr.astype(np.int64)
            cols.append((name, arr))
        except ValueError:
            cols.append((name, np.array(raw)))
    table = np.zeros(len(body), dtype=[(n, a.dtype) for n, a in cols])
    for n, a in cols:
        table[n] = a
    return table


def compare_tables(a: np.ndarray, b: np.ndarray) -> dict[str, float | int]:
    """Largest |a - b| of every numeric column, and the count of differing rows of the others (nan == nan)."""
    if a.dtype.names != b.dtype.names or len(a) != len(b):
        raise SweepError("the tables have different columns or row counts")
    out: dict[str, float | int] = {}
    for name in a.dtype.names:
        x, y = a[name], b[name]
        if x.dtype.kind == "f":
            both_nan = np.isnan(x) & np.isnan(y)
            d = np.where(both_nan, 0.0, np.abs(x - y))
            out[name] = float(np.nan_to_num(d, nan=np.inf).max()) if len(d) else 0.0
        else:
            out[name] = int((x != y).sum())
    return out


def write_outputs(res: SweepResult, out: str | Path, plot: bool = True) -> Path:
    from .io import ensure_dir, write_json

    out = ensure_dir(out)
    write_csv(out / "sweep.csv", res.table, res.info)
    png = None
    if plot:
        png = plot_sweep(out / "sweep.png", res.table, res.info)
    res.info["table"] = "sweep.csv"
    res.info["plot"] = png.name if png else None
    write_json(out / "sweep.json", res.info)
    return out


PLOT_OUTCOMES = (("sideways_max_m", "largest sideways displacement [m]"),
                 ("rebound_apex_y_m", "rebound apex y [m]"),
                 ("penetration_max_m", "deepest penetration [m]"),
                 ("residual_deformation_m", "residual deformation [m]"))


def plot_sweep(path: Path, table: np.ndarray, info: dict) -> Path | None:
    """A curve (one swept key) or heat maps (two keys) of the four outcomes; None for 3+ keys."""
    grid = info["grid"]
    if len(grid) not in (1, 2):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shape = [len(g["values"]) for g in grid]
    labels = [[_label(v) for v in g["values"]] for g in grid]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.5), dpi=110)
    finite = table["finite"]
    for ax, (name, title) in zip(axes.flat, PLOT_OUTCOMES):
        vals = table[name].astype(np.float64)
        if len(grid) == 1:
            g = grid[0]
            numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in g["values"])
            x = np.asarray(g["values"], dtype=np.float64) if numeric else np.arange(shape[0])
            ax.plot(x, vals, "o-", ms=3, lw=1.2)
            if (~finite).any():
                ax.plot(x[~finite], np.zeros((~finite).sum()) + np.nanmin(np.append(vals, 0.0)), "rx",
                        label="not finite")
                ax.legend(fontsize=7)
            if numeric and min(x) > 0 and max(x) / min(x) >= 100:
                ax.set_xscale("log")
            if not numeric:
                ax.set_xticks(x, labels[0])
            ax.set_xlabel(g["key"])
        else:
            img = vals.reshape(shape).T  # first key along x, second along y
            m = np.ma.masked_invalid(img)
            cmap = plt.get_cmap("viridis").copy()
            cmap.set_bad("lightgrey")
            im = ax.imshow(m, origin="lower", aspect="auto", cmap=cmap, interpolation="nearest")
            fig.colorbar(im, ax=ax, shrink=0.85)
            bad = ~finite.reshape(shape).T
            ys, xs = np.nonzero(bad)
            if len(xs):
                ax.plot(xs, ys, "rx", ms=4)
            for axis, k in ((0, 0), (1, 1)):
                ticks = np.arange(shape[k])
                step = max(1, len(ticks) // 8)
                setter = ax.set_xticks if axis == 0 else ax.set_yticks
                setter(ticks[::step], [labels[k][i] for i in ticks[::step]], fontsize=7)
            ax.set_xlabel(grid[0]["key"])
            ax.set_ylabel(grid[1]["key"])
        ax.set_title(title, fontsize=9)
        if len(grid) == 1:
            ax.grid(alpha=0.3)
    name = info["scene"]["path"] and Path(info["scene"]["path"]).stem
    fig.suptitle(f"sweep of {name or 'scene'}: {info['worlds']} worlds, {info['finite_worlds']} finite", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _label(v) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


# ---- command line --------------------------------------------------------------------------------------

def check_device_name(name: str, option: str) -> None:
    """A shard's device name is 'cpu' or 'cuda:N' with N among the visible GPUs (checked without CUDA contexts)."""
    import re

    if name == "cpu":
        return
    m = re.fullmatch(r"cuda(?::(\d+))?", name)
    if not m:
        raise SweepError(f"{option}: expected cpu or cuda:N, got '{name}'")
    from .shard import visible_gpu_count

    count = visible_gpu_count()
    if int(m.group(1) or 0) >= count:
        raise SweepError(f"{option}: no CUDA device '{name}' here ({count} visible)")


def register(subparsers) -> None:
    """Add ``warp-rheo sweep`` to the CLI."""
    p = subparsers.add_parser(
        "sweep", help="run a scene over a grid of parameter values as batched worlds; write sweep.csv/json/png",
        description="Run SCENE for every point of the grid of --param values (the first varies slowest), as "
                    "batched worlds in one launch per batch, and write DIR/sweep.csv (one row per world), "
                    "DIR/sweep.json (scene, grid, definitions, throughput) and DIR/sweep.png.")
    p.add_argument("scene", help="scene file (TOML)")
    p.add_argument("--param", action="append", metavar="KEY=VALUES", required=True,
                   help="swept key: start:stop:count (linear), start:stop:count:log, or v1,v2,... ; KEY is a "
                        "dotted key (material.kv) or a short name (kv, cd, texture=on,off, k_contact, h_max)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a base-scene key")
    p.add_argument("--steps", type=int, help="steps per world (default simulation.steps)")
    p.add_argument("--device", help="Warp device: cpu, cuda:0, ...; 'cuda' shards over every visible GPU")
    p.add_argument("--devices", help="comma-separated devices, one shard process each (cuda:0,cuda:1)")
    p.add_argument("--shards", type=int, help="number of shard processes (on --device, or cycling --devices)")
    p.add_argument("--dask", metavar="ADDRESS",
                   help="run shards as Dask tasks: a scheduler address (tcp://host:8786) or local:N")
    p.add_argument("--chunk", type=int, default=50, help="steps per captured graph and progress update")
    p.add_argument("--max-batch", type=int, help="most worlds in one launch (default: a whole batch)")
    p.add_argument("--out", default="out/sweep", help="output folder")
    p.add_argument("--no-plot", action="store_true", help="skip sweep.png")
    p.add_argument("--dry-run", action="store_true", help="print the grid and its batches, then exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args) -> int:
    import sys

    from .cli import _overrides

    overrides = _overrides(args.set)
    scene = load_scene(args.scene, overrides)
    if args.steps is not None:
        if args.steps < 1:
            raise SweepError(f"--steps must be >= 1, got {args.steps}")
        scene = scene.with_overrides({"simulation.steps": args.steps})
    if args.max_batch is not None and args.max_batch < 1:
        raise SweepError(f"--max-batch must be >= 1, got {args.max_batch}")
    if args.dry_run:
        grid = make_grid(args.param)
        scenes = world_scenes(scene, grid)
        batches = plan_batches(scenes)
        print(f"{grid.worlds} worlds ({' x '.join(map(str, grid.shape()))}), {len(set(batches))} batches")
        for g in grid.to_dict():
            print(f"  {g['key']} ({g['given']}): {', '.join(_label(v) for v in g['values'])}")
        return 0
    device = args.device
    sharded = bool(args.devices or args.shards or args.dask)
    if args.devices:
        for d in args.devices.split(","):
            check_device_name(d.strip(), "--devices")
    elif device is not None and not args.dask:
        if sharded or device == "cuda":
            check_device_name(device, "--device")  # without starting CUDA here: the shards do
        else:
            from .cli import _device

            _device(device)
    res = run_sweep(scene, args.param, device=device, devices=args.devices, shards=args.shards, dask=args.dask,
                    out=args.out, progress=not args.quiet, plot=not args.no_plot, chunk=args.chunk,
                    max_batch=args.max_batch)
    r, t = res.info["run"], res.table
    nshards = len(r.get("shards", [])) or 1
    rate = r["world_steps_per_second"]
    print(f"{res.info['worlds']} worlds in {len(res.info['batches'])} batches, {nshards} shard(s) on "
          f"{', '.join(r.get('devices', [])) or 'default'}: {r['world_steps']:,} world-steps, stepping "
          f"{r['stepping_seconds']:.2f} s ({rate:,.0f} world-steps/s), total {r['wall_seconds']:.1f} s "
          f"-> {Path(args.out) / 'sweep.csv'}")
    bad = int((~t["finite"]).sum())
    if bad:
        print(f"warning: {bad} of {len(t)} worlds went unstable (finite=false; fail_step and fail_kind in "
              f"sweep.csv)", file=sys.stderr)
    return 0
