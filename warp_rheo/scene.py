"""Scene files: TOML load, overrides by dotted name, and validation against one schema.

Every entry point (CLI, Python API, sweeps, haptics, benchmarks) starts from a :class:`Scene`; nothing
re-parses TOML or re-derives defaults. Defaults are the readings of ``MODEL.md``.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import UserError

__all__ = ["Scene", "SceneError", "load_scene", "scene_from_dict", "SCHEMA", "parse_value", "builtin_scenes",
           "builtin_scene_path"]


class SceneError(UserError):
    """A scene that cannot be run; the message is one line naming the key and the problem."""


@dataclass(frozen=True)
class Field:
    kind: str  # float | int | bool | str | text | vec3 | int3 | scale | path | faces
    default: Any
    check: str = ""  # "" | "positive" | "nonneg" | "fraction"
    choices: tuple = ()
    doc: str = ""


_FACES = ("+x", "-x", "+y", "-y", "+z", "-z")

SCHEMA: dict[str, dict[str, Field]] = {
    "simulation": {
        "dt": Field("float", 1e-3, "positive", doc="time step [s]"),
        "steps": Field("int", 1000, "positive", doc="steps of `warp-rheo run`"),
        "precision": Field("str", "float32", choices=("float32", "float64")),
        "gravity": Field("vec3", (0.0, -9.8, 0.0), doc="[m/s^2]"),
        "substeps": Field("int", 1, "positive", doc="solver substeps per step"),
        "edge_state_update": Field("str", "start_of_step", choices=("start_of_step", "end_of_step")),
        "integrator": Field("str", "euler", choices=("euler", "rk2", "rk4"),
                            doc="euler: docs/model.md §6 (default); rk2, rk4: explicit Runge-Kutta options"),
    },
    "object": {
        "points_per_side": Field("int3", (6, 6, 6), doc="nx, ny, nz (each >= 2)"),
        "spacing": Field("float", 0.6, "positive", doc="[m]"),
        "center": Field("vec3", (-1.0, 0.0, 0.0), doc="[m] bounding-box centre"),
        "mass": Field("float", 100.0, "positive", doc="[kg] total"),
        "mass_distribution": Field("str", "equal", choices=("equal", "volume")),
        "mesh": Field("path", None, doc="a closed triangle mesh (OBJ, STL, PLY, GLB, USD) voxelised into the lattice "
                      "(docs/shapes.md); none: the box of points_per_side"),
        "prim": Field("text", "", doc="the UsdGeom.Mesh prim of a USD object.mesh (empty: its first Mesh)"),
        "translate": Field("vec3", (0.0, 0.0, 0.0), doc="[m] a mesh's translation (after scale and rotate)"),
        "rotate": Field("vec3", (0.0, 0.0, 0.0), doc="[deg] a mesh's rotation about X, then Y, then Z"),
        "scale": Field("scale", (1.0, 1.0, 1.0), doc="a mesh's scale: a number or one per axis (> 0)"),
        "cells": Field("int", 0, "nonneg", doc="a mesh's cells along its longest axis (0: from object.spacing)"),
        "snap_surface": Field("bool", True, doc="move a mesh object's surface points onto the mesh before the rest "
                              "state (docs/shapes.md)"),
    },
    "material": {
        "kv": Field("float", 1000.0, "nonneg", doc="Voigt spring K_v [N/m]"),
        "cv": Field("float", 0.8, "nonneg", doc="Voigt damper D_v [N s/m]"),
        "cd": Field("float", 100000.0, "positive", doc="series damper D_d [N s/m]"),
        "a0": Field("float", 0.5, "fraction", doc="initial Voigt fraction"),
        "k_area": Field("float", 100.0, "nonneg", doc="[N]"),
        "k_volume": Field("float", 100.0, "nonneg", doc="[N]"),
        "voigt_damping": Field("str", "paper", choices=("paper", "axial")),
        "paper_force_clamp": Field("bool", False),
        "shape_forces": Field("str", "unit", choices=("unit", "gradient")),
    },
    "floor": {
        "enabled": Field("bool", True),
        "y": Field("float", -2.0, doc="[m]"),
        "stiffness": Field("float", 1.0e5, "nonneg", doc="k_floor [N/m]"),
        "damping": Field("float", 1.0e2, "nonneg", doc="c_floor [N s/m]"),
        "friction": Field("float", 0.0, "nonneg", doc="Coulomb mu_floor"),
        "damping_depth": Field("float", 1.0e-3, "positive",
                               doc="[m] phi_ref of contact.damping_model = \"hunt_crossley\" (docs/model.md §5.8)"),
    },
    "contact": {
        "stiffness": Field("float", 1.0e4, "nonneg", doc="k_contact [N/m]"),
        "damping": Field("float", 10.0, "nonneg", doc="c_contact [N s/m]"),
        "feature_test": Field("str", "pseudo_normal", choices=("pseudo_normal", "every_face"),
                              doc="outer-side test of edge and vertex contacts (docs/model.md §5.6)"),
        "textured_contact": Field("str", "face_region", choices=("face_region", "nearest"),
                                  doc="textured contact rule (docs/model.md §5.7, docs/contact.md §2)"),
        "damping_model": Field("str", "linear", choices=("linear", "hunt_crossley"),
                               doc="penalty damping of the sphere, pointer and floor contacts (docs/model.md §5.8)"),
        "damping_depth": Field("float", 0.01, "positive",
                               doc="[m] phi_ref of the sphere/pointer contact under hunt_crossley"),
    },
    "sphere": {
        "enabled": Field("bool", True),
        "radius": Field("float", 0.5, "positive", doc="[m]"),
        "mass": Field("float", 1.0, "positive", doc="[kg]"),
        "position": Field("vec3", (-1.7, 2.5, 0.0), doc="[m]"),
        "velocity": Field("vec3", (0.0, 0.0, 0.0), doc="[m/s]"),
        "shape": Field("str", "sphere", choices=("sphere", "capsule", "box"),
                       doc="the dropped body: a sphere, a capsule (docs/model.md §5.11) or a box (§5.11b)"),
        "half_length": Field("float", 0.0, "nonneg", doc="[m] a capsule's half axis length (radius excluded)"),
        "axis": Field("vec3", (1.0, 0.0, 0.0), doc="a capsule's axis direction (fixed: the body translates)"),
        "half_extents": Field("vec3", (0.0, 0.0, 0.0), doc="[m] a box's core half extents (each > 0; the radius "
                              "rounds its edges)"),
        "rotate": Field("vec3", (0.0, 0.0, 0.0), doc="[deg] a box's orientation: about X, then Y, then Z (fixed: "
                        "the body translates)"),
    },
    "pointer": {
        "enabled": Field("bool", False),
        "radius": Field("float", 0.1, "positive", doc="[m] proxy sphere"),
        "mass": Field("float", 0.05, "positive", doc="[kg] proxy sphere"),
        "position": Field("vec3", (-1.0, 1.2, 0.0), doc="[m] initial proxy centre"),
        "coupling_stiffness": Field("float", 2000.0, "nonneg", doc="k_vc [N/m]"),
        "coupling_damping": Field("float", 5.0, "nonneg", doc="c_vc [N s/m]"),
        "max_force": Field("float", 9.0, "positive", doc="[N] device limit"),
        "shape": Field("str", "sphere", choices=("sphere", "capsule", "box"),
                       doc="the proxy: a sphere, a capsule (a probe or a finger, docs/model.md §5.11) or a box "
                       "(§5.11b)"),
        "half_length": Field("float", 0.0, "nonneg", doc="[m] a capsule proxy's half axis length"),
        "axis": Field("vec3", (0.0, 1.0, 0.0), doc="a capsule proxy's axis direction (fixed)"),
        "half_extents": Field("vec3", (0.0, 0.0, 0.0), doc="[m] a box proxy's core half extents (each > 0)"),
        "rotate": Field("vec3", (0.0, 0.0, 0.0), doc="[deg] a box proxy's orientation, about X, then Y, then Z"),
    },
    "texture": {
        "enabled": Field("bool", False),
        "faces": Field("faces", ("+y",)),
        "height_map": Field("path", None),
        "normal_map": Field("path", None),
        "height_scale": Field("float", 0.3, "nonneg", doc="h_max [m]"),
        "use_height": Field("bool", True),
        "use_normal": Field("bool", True),
    },
    # fracture and cutting (issue 21, docs/cutting.md)
    "fracture": {
        "enabled": Field("bool", False, doc="edges break at a strain or plastic limit (their tets go with them)"),
        "max_strain": Field("float", 0.0, "nonneg", doc="|X - X0| / X0 at which an edge breaks (0: off)"),
        "max_plastic": Field("float", 0.0, "nonneg",
                             doc="|(1 - a) X - (1 - a0) X0| / X0, the series damper's permanent elongation at "
                             "which an edge breaks (0: off)"),
        # the cut faces' own texture (docs/cutting.md §4): a cross-section image in their box-projected uv
        "cut_height_map": Field("path", None, doc="8-bit grey height map of the cut faces (none: untextured)"),
        "cut_normal_map": Field("path", None, doc="8-bit RGB tangent-space normal map of the cut faces"),
        "cut_height_scale": Field("float", 0.05, "nonneg", doc="h_max [m] of the cut faces' height map"),
        # the pieces of one object contact each other (docs/cutting.md §9): with [fracture] or [blade] only
        "self_contact": Field("bool", True, doc="the pieces a cut or a break makes of one object contact each "
                              "other (with [fracture] or [blade]; false: they pass through each other)"),
    },
    "blade": {
        "enabled": Field("bool", False, doc="a cutting blade: the segment a-b severs the edges it sweeps across"),
        "a": Field("vec3", (0.0, 3.0, -3.0), doc="[m] one end at t = 0"),
        "b": Field("vec3", (0.0, 3.0, 3.0), doc="[m] the other end at t = 0"),
        "velocity": Field("vec3", (0.0, 0.0, 0.0), doc="[m/s] (0 0 0: a blade moved by Simulator.set_blade)"),
        "start": Field("float", 0.0, "nonneg", doc="[s] the blade moves from this time ..."),
        "stop": Field("float", 0.0, "nonneg", doc="[s] ... to this one (0: never stops)"),
        "keys": Field("keys", (), doc="[[t, ax, ay, az, bx, by, bz], ...] [s, m]: the blade's pose at increasing "
                      "times, linear in between, held outside (instead of a, b, velocity, start, stop)"),
    },
    # a haptic device moving the blade (docs/haptics.md, "Cutting")
    "haptic": {
        "tool": Field("str", "pointer", choices=("pointer", "blade"),
                      doc="what the device moves: the [pointer] proxy, or the [blade] (with a cutting force)"),
        "cut_window": Field("float", 0.01, "positive",
                            doc="[s] the cutting force is the energy cut over the blade's travel in this window"),
    },
}


class Section:
    """Attribute access to one validated table of a scene."""

    def __init__(self, name: str, values: dict[str, Any]):
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_values", values)

    def __getattr__(self, key):
        if key.startswith("__") or key in ("_name", "_values"):  # copy/pickle probe an instance not yet set up
            raise AttributeError(key)
        try:
            return self._values[key]
        except KeyError:
            raise AttributeError(f"scene section [{self._name}] has no key '{key}'") from None

    def __setattr__(self, key, value):
        raise AttributeError("a Scene is immutable; use Scene.with_overrides()")

    def __getstate__(self):
        return {"_name": self._name, "_values": self._values}

    def __setstate__(self, state):  # copy.deepcopy and pickle (multiprocessing sweeps) rebuild through here
        object.__setattr__(self, "_name", state["_name"])
        object.__setattr__(self, "_values", state["_values"])

    def as_dict(self) -> dict[str, Any]:
        return dict(self._values)


class Scene:
    """A validated scene. Sections are attributes: ``scene.material.kv``, ``scene.sphere.radius``.

    ``path`` is the scene file (or None); relative texture paths were resolved against its folder.
    """

    def __init__(self, values: dict[str, dict[str, Any]], path: Path | None, raw: dict,
                 objects: list[dict[str, Any]] | None = None):
        self._values = values
        self.path = path
        self._raw = raw  # the user's tables before defaults, kept for with_overrides()
        self._objects = objects  # the [[objects]] entries, each a full [object] table (None: the one [object])
        for name, table in values.items():
            setattr(self, name, Section(name, table))

    @property
    def objects(self) -> list[Section]:
        """The scene's objects (issue 18): the ``[[objects]]`` entries, each a full ``[object]`` table (its keys
        over ``[object]``'s, plus ``textured``), or the one ``[object]``."""
        if self._objects is None:
            return [self.object]
        return [Section(f"objects[{i}]", t) for i, t in enumerate(self._objects)]

    @property
    def dt(self) -> float:
        return self.simulation.dt

    @property
    def name(self) -> str:
        return self.path.stem if self.path else "scene"

    def get(self, dotted: str) -> Any:
        section, key = _split(dotted)
        return self._values[section][key]

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Every value, defaults filled in, paths as strings: what USD stages and summaries record."""
        out = {name: _plain_table(table) for name, table in self._values.items()}
        if self._objects is not None:
            out["objects"] = [_plain_table(t) for t in self._objects]
        return out

    def flat(self) -> dict[str, Any]:
        out = {f"{s}.{k}": v for s, t in self.to_dict().items() if s != "objects" for k, v in t.items()}
        for i, t in enumerate(self._objects or []):
            out.update({f"objects.{i}.{k}": v for k, v in plain_items(t)})
        return out

    def with_overrides(self, overrides: dict[str, Any]) -> Scene:
        raw = copy.deepcopy(self._raw)
        _apply_overrides(raw, overrides)
        return _validate(raw, self.path)


def _plain(v):
    """A value as TOML/JSON writes it: paths as strings, tuples as lists, tables (an object's own material or
    images) value by value."""
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, tuple):
        return list(v)
    if isinstance(v, dict):
        return _plain_table(v)
    return v


def _plain_table(table: dict) -> dict:
    return {k: _plain(v) for k, v in table.items()}


def plain_items(table: dict):
    return list(_plain_table(table).items())


OBJECT_ENTRY_KEYS = ("textured", "material", "texture")  # keys an [[objects]] entry has beyond [object]'s
# the [texture] keys an [[objects]] entry may set for itself (its own images; the rest of [texture] is shared)
OBJECT_TEXTURE_KEYS = ("height_map", "normal_map")
# the [material] keys an [[objects]] entry may set for itself (the others fix the kernels: one for all objects)
OBJECT_MATERIAL_KEYS = ("kv", "cv", "cd", "a0", "k_area", "k_volume")


def _validate_objects(raw: dict, values: dict, base: Path | None) -> list[dict] | None:
    """The ``[[objects]]`` entries, each checked and laid over the ``[object]`` table; None without any."""
    if "objects" not in raw:
        return None
    entries = raw["objects"]
    if not isinstance(entries, list) or not entries or not all(isinstance(e, dict) for e in entries):
        raise SceneError("objects: expected an array of tables ([[objects]] ...), at least one")
    out = []
    for i, entry in enumerate(entries):
        table = dict(values["object"])
        table["textured"] = True
        table["material"] = {k: values["material"][k] for k in OBJECT_MATERIAL_KEYS}
        table["texture"] = {k: None for k in OBJECT_TEXTURE_KEYS}  # None: the scene's [texture] image
        for key, value in entry.items():
            where = f"objects[{i}].{key}"
            if key == "textured":
                if not isinstance(value, bool):
                    raise SceneError(f"{where}: expected true or false, got {value!r}")
                table[key] = value
                continue
            if key == "material":
                if not isinstance(value, dict):
                    raise SceneError(f"{where}: expected a table of {', '.join(OBJECT_MATERIAL_KEYS)}")
                for mk, mv in value.items():
                    if mk not in OBJECT_MATERIAL_KEYS:
                        raise SceneError(f"unknown scene key '{where}.{mk}' (an object's own material: "
                                         f"{', '.join(OBJECT_MATERIAL_KEYS)}; the rest of [material] is shared)")
                    table["material"][mk] = _check_field(f"{where}.{mk}", SCHEMA["material"][mk], mv, base)
                if table["material"]["kv"] == 0 and table["material"]["cv"] == 0:
                    raise SceneError(f"{where}.kv, {where}.cv: an edge needs kv > 0 or cv > 0")
                continue
            if key == "texture":
                if not isinstance(value, dict):
                    raise SceneError(f"{where}: expected a table of {', '.join(OBJECT_TEXTURE_KEYS)}")
                for tk, tv in value.items():
                    if tk not in OBJECT_TEXTURE_KEYS:
                        raise SceneError(f"unknown scene key '{where}.{tk}' (an object's own images: "
                                         f"{', '.join(OBJECT_TEXTURE_KEYS)}; the rest of [texture] is shared)")
                    if tv is not None:  # (a stage's record of an entry writes the scene's as null)
                        table["texture"][tk] = _check_field(f"{where}.{tk}", SCHEMA["texture"][tk], tv, base)
                continue
            if key not in SCHEMA["object"]:
                raise SceneError(f"unknown scene key '{where}' (keys of an [[objects]] entry: "
                                 f"{', '.join((*SCHEMA['object'], *OBJECT_ENTRY_KEYS))})")
            table[key] = _check_field(where, SCHEMA["object"][key], value, base)
        _check_object(f"objects[{i}]", table, set(entry))
        out.append(table)
    return out


def _check_object(name: str, o: dict, given: set) -> None:
    """A box's keys with a mesh, or a mesh's without one (set away from their defaults or given explicitly)."""
    changed = {k for k in o if k in SCHEMA["object"] and o[k] != SCHEMA["object"][k].default}
    if o["mesh"] is not None:
        if not Path(o["mesh"]).is_file():
            raise SceneError(f"{name}.mesh: file not found: {o['mesh']}")
        box_only = [k for k in ("points_per_side", "center") if k in changed]
        if box_only:
            raise SceneError(f"{name}.{box_only[0]}: a box key, not used with a mesh (place a mesh with "
                             f"{name}.translate, size it with {name}.scale, resolve it with {name}.spacing or "
                             f"{name}.cells)")
    else:
        mesh_only = [k for k in ("prim", "translate", "rotate", "scale", "cells", "snap_surface") if k in changed]
        if mesh_only:
            raise SceneError(f"{name}.{mesh_only[0]}: a mesh key, used only with {name}.mesh")


def _split(dotted: str) -> tuple[str, str]:
    parts = dotted.split(".")
    if len(parts) != 2 or parts[0] not in SCHEMA:
        raise SceneError(f"unknown scene key '{dotted}' (expected section.key, sections: {', '.join(SCHEMA)})")
    if parts[1] not in SCHEMA[parts[0]]:
        raise SceneError(f"unknown scene key '{dotted}' (keys of [{parts[0]}]: {', '.join(SCHEMA[parts[0]])})")
    return parts[0], parts[1]


def parse_value(text: str) -> Any:
    """A ``--set`` value: TOML syntax (``1e3``, ``true``, ``[1, 2, 3]``, ``"paper"``), else a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _apply_overrides(raw: dict, overrides: dict[str, Any] | None) -> None:
    for dotted, value in (overrides or {}).items():
        section, key = _split(dotted)
        if isinstance(value, str) and SCHEMA[section][key].kind not in ("str", "path"):
            value = parse_value(value)
        raw.setdefault(section, {})[key] = value


def _number(where: str, value: Any, integer: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SceneError(f"{where}: expected {'an integer' if integer else 'a number'}, got {value!r}")
    if integer and not isinstance(value, int):
        raise SceneError(f"{where}: expected an integer, got {value!r}")
    if not math.isfinite(value):
        raise SceneError(f"{where}: must be finite, got {value!r}")
    return int(value) if integer else float(value)


def _check_field(where: str, f: Field, value: Any, base: Path | None) -> Any:
    if f.kind in ("float", "int"):
        v = _number(where, value, f.kind == "int")
        if f.check == "positive" and not v > 0:
            raise SceneError(f"{where}: must be positive, got {value!r}")
        if f.check == "nonneg" and v < 0:
            raise SceneError(f"{where}: must not be negative, got {value!r}")
        if f.check == "fraction" and not 0.0 < v < 1.0:
            raise SceneError(f"{where}: must lie strictly between 0 and 1, got {value!r}")
        return v
    if f.kind == "bool":
        if not isinstance(value, bool):
            raise SceneError(f"{where}: expected true or false, got {value!r}")
        return value
    if f.kind == "str":
        if not isinstance(value, str) or value not in f.choices:
            raise SceneError(f"{where}: expected one of {', '.join(map(repr, f.choices))}, got {value!r}")
        return value
    if f.kind in ("vec3", "int3"):
        if not isinstance(value, list | tuple) or len(value) != 3:
            raise SceneError(f"{where}: expected a list of 3 numbers, got {value!r}")
        v = tuple(_number(f"{where}[{i}]", x, f.kind == "int3") for i, x in enumerate(value))
        if f.kind == "int3" and min(v) < 2:
            raise SceneError(f"{where}: a lattice needs at least 2 points per side, got {list(v)}")
        return v
    if f.kind == "text":
        if not isinstance(value, str):
            raise SceneError(f"{where}: expected a string, got {value!r}")
        return value
    if f.kind == "scale":
        if isinstance(value, int | float) and not isinstance(value, bool):
            value = [value] * 3
        if not isinstance(value, list | tuple) or len(value) != 3:
            raise SceneError(f"{where}: expected a number or a list of 3 numbers, got {value!r}")
        v = tuple(_number(f"{where}[{i}]", x, False) for i, x in enumerate(value))
        if min(v) <= 0:
            raise SceneError(f"{where}: must be positive, got {list(v)}")
        return v
    if f.kind == "keys":
        return _blade_keys(where, value)
    if f.kind == "faces":
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list | tuple) or not all(isinstance(x, str) and x in _FACES for x in value):
            raise SceneError(f"{where}: expected a list of faces among {', '.join(_FACES)}, got {value!r}")
        return tuple(dict.fromkeys(value))
    if f.kind == "path":
        if value is None:
            return None
        if not isinstance(value, str | Path) or str(value) == "":
            raise SceneError(f"{where}: expected a file path, got {value!r}")
        p = Path(value)
        if not p.is_absolute() and base is not None:
            p = base / p
        return p.resolve()
    raise AssertionError(f.kind)


def _blade_keys(where: str, value: Any) -> tuple:
    """A keyed blade's rows (t, ax, ay, az, bx, by, bz): at least two, times strictly increasing, ends apart (an
    empty list: no keys, the default)."""
    if isinstance(value, list | tuple) and len(value) == 0:
        return ()
    if not isinstance(value, list | tuple) or len(value) < 2:
        raise SceneError(f"{where}: expected a list of at least two [t, ax, ay, az, bx, by, bz], got {value!r}")
    rows = []
    for i, row in enumerate(value):
        if not isinstance(row, list | tuple) or len(row) != 7:
            raise SceneError(f"{where}[{i}]: expected [t, ax, ay, az, bx, by, bz] (7 numbers), got {row!r}")
        r = tuple(_number(f"{where}[{i}][{k}]", x, False) for k, x in enumerate(row))
        if r[1:4] == r[4:7]:
            raise SceneError(f"{where}[{i}]: the blade's two ends must differ, got {list(r[1:4])} twice")
        if rows and not r[0] > rows[-1][0]:
            raise SceneError(f"{where}[{i}]: times must be strictly increasing, got {r[0]!r} after {rows[-1][0]!r}")
        rows.append(r)
    return tuple(rows)


def _validate(raw: dict, path: Path | None) -> Scene:
    base = path.parent if path is not None else Path.cwd()
    values: dict[str, dict[str, Any]] = {}
    for section in raw:
        if section == "objects":
            continue
        if section not in SCHEMA:
            raise SceneError(f"unknown scene section [{section}] (sections: {', '.join(SCHEMA)})")
        if not isinstance(raw[section], dict):
            raise SceneError(f"[{section}] must be a table, got {raw[section]!r}")
        for key in raw[section]:
            if key not in SCHEMA[section]:
                raise SceneError(f"unknown scene key '{section}.{key}' (keys of [{section}]: "
                                 f"{', '.join(SCHEMA[section])})")
    for section, fields in SCHEMA.items():
        given = raw.get(section, {})
        table = {}
        for key, f in fields.items():
            table[key] = _check_field(f"{section}.{key}", f, given[key], base) if key in given else f.default
        values[section] = table
    # textures given in a scene file default to enabled, as a user would expect (an object's own images too)
    own_images = _objects_with_images(raw)
    if "enabled" not in raw.get("texture", {}) and ("texture" in raw or own_images):
        values["texture"]["enabled"] = bool(values["texture"]["height_map"] or values["texture"]["normal_map"]
                                            or own_images)
    _cross_checks(values, images_per_object=bool(own_images))
    objects = _validate_objects(raw, values, base)
    if own_images:
        _check_object_images(values["texture"], objects)
    if objects is None:  # (with [[objects]], [object] is only the entries' defaults)
        _check_object("object", values["object"], set())
    return Scene(values, path, raw, objects)


def object_images(scene: Scene) -> list[tuple]:
    """Each object's (height map, normal map) paths as its textured faces use them: its own
    (``[[objects]] texture``) over the scene's ``[texture]`` ones, None for a map that is off."""
    tex = scene.texture
    out = []
    for o in scene.objects:
        own = o.as_dict().get("texture") or {}
        out.append(tuple((own.get(k) or getattr(tex, k)) if getattr(tex, "use_" + k.split("_")[0]) else None
                         for k in ("height_map", "normal_map")))
    return out


def _objects_with_images(raw: dict) -> list[int]:
    """The [[objects]] entries that give their own texture images."""
    entries = raw.get("objects")
    if not isinstance(entries, list):
        return []
    return [i for i, e in enumerate(entries) if isinstance(e, dict) and isinstance(e.get("texture"), dict)
            and any(e["texture"].get(k) is not None for k in OBJECT_TEXTURE_KEYS)]


def _check_object_images(tex: dict, objects: list[dict]) -> None:
    """Every textured object has the images the scene uses, its own or [texture]'s (docs/model.md §5.12)."""
    if not tex["enabled"]:
        return
    for i, o in enumerate(objects):
        if not o["textured"]:
            continue
        for key in OBJECT_TEXTURE_KEYS:
            if not tex["use_" + key.split("_")[0]]:
                continue
            p = o["texture"][key] or tex[key]
            if p is None:
                raise SceneError(f"objects[{i}].texture.{key}: required (the object is textured and [texture] has "
                                 f"no {key}); or set objects[{i}].textured = false")
            if not p.is_file():
                where = f"objects[{i}].texture.{key}" if o["texture"][key] else f"texture.{key}"
                raise SceneError(f"{where}: file not found: {p}")


def _cross_checks(v: dict[str, dict[str, Any]], images_per_object: bool = False) -> None:
    tex = v["texture"]
    if tex["enabled"]:
        if tex["use_height"] and tex["height_map"] is None and not images_per_object:
            raise SceneError("texture.height_map: required when texture.enabled and texture.use_height are true")
        if tex["use_normal"] and tex["normal_map"] is None and not images_per_object:
            raise SceneError("texture.normal_map: required when texture.enabled and texture.use_normal are true")
        for key in ("height_map", "normal_map"):
            p = tex[key]
            if p is not None and tex["use_" + key.split("_")[0]] and not p.is_file():
                raise SceneError(f"texture.{key}: file not found: {p}")
        if not tex["faces"]:
            raise SceneError("texture.faces: an enabled texture needs at least one face")
    for body in ("sphere", "pointer"):
        b = v[body]
        if b["shape"] == "capsule":
            if not b["half_length"] > 0:
                raise SceneError(f"{body}.half_length: a capsule needs a half length > 0, got {b['half_length']!r}")
            if math.hypot(*b["axis"]) == 0:
                raise SceneError(f"{body}.axis: a capsule's axis must not be the zero vector")
            if b["enabled"] and v["contact"]["textured_contact"] == "nearest":
                raise SceneError(f"{body}.shape: contact.textured_contact = \"nearest\" supports spheres only "
                                 "(its inside test needs one centre); use \"face_region\" with a capsule")
        elif b["half_length"] != 0:
            raise SceneError(f"{body}.half_length: only a capsule has one (set {body}.shape = \"capsule\")")
        if b["shape"] == "box":
            if not min(b["half_extents"]) > 0:
                raise SceneError(f"{body}.half_extents: a box needs three half extents > 0, got "
                                 f"{list(b['half_extents'])}")
            if b["enabled"] and v["contact"]["textured_contact"] == "nearest":
                raise SceneError(f"{body}.shape: contact.textured_contact = \"nearest\" supports spheres only "
                                 "(its inside test needs one centre); use \"face_region\" with a box")
        else:
            for key in ("half_extents", "rotate"):
                if any(b[key]):
                    raise SceneError(f"{body}.{key}: only a box has one (set {body}.shape = \"box\")")
    shapes = {v[body]["shape"] for body in ("sphere", "pointer") if v[body]["enabled"]}
    if {"capsule", "box"} <= shapes:
        raise SceneError("sphere.shape, pointer.shape: a capsule and a box in one scene are not supported (the tool "
                         "kind is compiled per scene); make one of them a sphere")
    fr, bl = v["fracture"], v["blade"]
    if fr["enabled"] and fr["max_strain"] == 0 and fr["max_plastic"] == 0:
        raise SceneError("fracture.enabled: set fracture.max_strain or fracture.max_plastic above 0 (0 is off)")
    cutting_on = fr["enabled"] or bl["enabled"]
    for key in ("cut_height_map", "cut_normal_map"):
        if fr[key] is not None and not cutting_on:
            raise SceneError(f"fracture.{key}: cut faces need [fracture] or [blade] enabled")
    if cutting_on and v["contact"]["textured_contact"] == "nearest" and (v["sphere"]["enabled"]
                                                                        or v["pointer"]["enabled"]):
        raise SceneError("contact.textured_contact: \"nearest\" is not implemented on a cut surface ([fracture] or "
                         "[blade], docs/cutting.md §4); use \"face_region\"")
    if cutting_on and "box" in shapes:
        raise SceneError("sphere.shape, pointer.shape: a box tool on a cut surface ([fracture] or [blade]) is not "
                         "built (its face contact reads the original surface's faces); use a sphere or a capsule")
    if bl["enabled"]:
        if bl["a"] == bl["b"]:
            raise SceneError("blade.a, blade.b: the blade's two ends must differ")
        if bl["stop"] and bl["stop"] <= bl["start"]:
            raise SceneError(f"blade.stop: must come after blade.start ({bl['start']!r}), got {bl['stop']!r}")
    # a keyed blade's pose is its keys: the scripted motion's keys keep their defaults (so a USD stage, which writes
    # every key, reads back the same)
    both = [k for k in ("a", "b", "velocity", "start", "stop") if bl[k] != SCHEMA["blade"][k].default]
    if bl["keys"] and both:
        raise SceneError(f"blade.keys: give either keys or {', '.join(f'blade.{k}' for k in both)}, not both "
                         "(a keyed blade's pose is its keys)")
    if v["haptic"]["tool"] == "blade":
        if not bl["enabled"]:
            raise SceneError("haptic.tool = \"blade\": the device moves the [blade]; set blade.enabled = true")
        if bl["keys"] or any(bl["velocity"]):
            raise SceneError("haptic.tool = \"blade\": the device moves the blade; drop blade.velocity and blade.keys")
        if v["pointer"]["enabled"]:
            raise SceneError("haptic.tool = \"blade\": the blade has no contact body; set pointer.enabled = false "
                             "([pointer] max_force stays the device's force limit)")
    if v["material"]["kv"] == 0 and v["material"]["cv"] == 0:
        raise SceneError("material.kv, material.cv: an edge needs kv > 0 or cv > 0")


def scene_from_dict(tables: dict, path: str | Path | None = None, overrides: dict | None = None) -> Scene:
    """Build a Scene from TOML-like tables (missing keys take MODEL.md defaults)."""
    raw = copy.deepcopy(tables)
    _apply_overrides(raw, overrides)
    return _validate(raw, Path(path).resolve() if path is not None else None)


def _builtin_dirs() -> list[Path]:
    """Where the built-in scenes are: the installed package's ``warp_rheo/data/scenes`` (package data, read
    through importlib.resources), else the source checkout's top-level ``scenes/`` (an editable install, or a
    script run from the checkout). In both, ``textures/`` sits beside ``scenes/``: the scenes' relative texture
    paths (``../textures/...``) resolve there."""
    from importlib.resources import files

    dirs = []
    try:
        installed = files("warp_rheo") / "data" / "scenes"
    except (ImportError, TypeError):  # pragma: no cover - warp_rheo imported in an unusual way
        installed = None
    # a wheel installs into a folder; from a zip archive the scenes and textures would need extracting together,
    # which no supported install does, so only a real folder counts
    if isinstance(installed, Path) and installed.is_dir():
        dirs.append(installed)
    checkout = Path(__file__).resolve().parent.parent / "scenes"
    if checkout.is_dir():
        dirs.append(checkout)
    return dirs


def builtin_scenes() -> list[str]:
    """The names of the scenes shipped with warp_rheo (``load_scene(name)`` runs one), sorted."""
    return sorted({p.stem for d in _builtin_dirs() for p in d.glob("*.toml")})


def builtin_scene_path(name: str) -> Path:
    """The file of the built-in scene ``name`` (``"paper_sphere_drop"``, with or without ``.toml``)."""
    stem = name[:-5] if name.endswith(".toml") else name
    for d in _builtin_dirs():
        p = d / f"{stem}.toml"
        if p.is_file():
            return p
    names = ", ".join(builtin_scenes()) or "none: this installation has no warp_rheo/data/scenes"
    raise SceneError(f"no built-in scene '{name}' (built-in scenes: {names})")


def _is_bare_name(path: Path) -> bool:
    return len(path.parts) == 1 and path.suffix in ("", ".toml")


def load_scene(path: str | Path, overrides: dict[str, Any] | None = None) -> Scene:
    """Load and validate a scene TOML file; ``overrides`` maps dotted keys to values.

    ``path`` may also name a built-in scene (:func:`builtin_scenes`), e.g. ``load_scene("paper_sphere_drop")``:
    a file of that name in the current folder comes first.
    """
    path = Path(path)
    if not path.is_file() and _is_bare_name(path):
        stem = path.stem
        if stem in builtin_scenes():
            path = builtin_scene_path(stem)
            from .log import get_logger

            get_logger(__name__).info("scene '%s': the built-in %s", stem, path)
    if not path.is_file():
        hint = ""
        if _is_bare_name(path):
            hint = f" (nor a built-in scene: {', '.join(builtin_scenes()) or 'none installed'})"
        raise SceneError(f"scene file not found: {path}{hint}")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: not valid TOML: {e}") from None
    except UnicodeDecodeError:
        raise SceneError(f"{path}: not a text (UTF-8) file") from None
    return scene_from_dict(raw, path, overrides)
