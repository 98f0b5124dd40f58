"""The --param grammar and the grid: scene keys and their values, one override dict per world, batch planning.

A sweep is the Cartesian product of ``--param`` values (the first parameter varies slowest). Every grid point
is one world: the base scene with that point's overrides. Worlds that share their structure (the keys of
``model.STRUCTURAL_KEYS``) *and* their kernel variant (``model.features_of``) form a batch (:func:`batch_key`).
"""

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import UserError
from ..scene import SCHEMA, Scene, SceneError, parse_value

__all__ = ["SweepError", "ALIASES", "resolve_key", "parse_param", "Grid", "make_grid", "world_scenes", "batch_key",
           "plan_batches"]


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
    if kind in ("vec3", "int3", "scale") and isinstance(value, tuple | np.ndarray):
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
    from ..model import STRUCTURAL_KEYS, features_of

    return tuple(repr(scene.get(k)) for k in STRUCTURAL_KEYS) + (features_of([scene]),)


def plan_batches(scenes: list[Scene]) -> list[int]:
    """Batch id of every world: batches numbered in order of their first world."""
    ids: dict[tuple, int] = {}
    return [ids.setdefault(batch_key(s), len(ids)) for s in scenes]
