"""Model (static arrays and parameters) and State (time-varying arrays) on a Warp device.

Names follow Newton (``particle_q``, ``particle_qd``, ``particle_f``, ``edge_*``, ``tri_*``, ``tet_*``).
Batched worlds: state arrays are [W, ...]; parameter and rest-state arrays are [W, ...] when they differ
between worlds and [1, ...] (broadcast) when every world shares them. A single run is W = 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._warp import wp
from .builder import Lattice, build_lattice, surface_adjacency
from .kernels.common import NO_FAILURE, PARAM_COUNT, SPHERE_PARAM_COUNT, P, types
from .scene import Scene, SceneError

__all__ = ["Model", "State", "Features", "build_model", "STRUCTURAL_KEYS"]

# keys that fix the kernels, the topology or the images: every world of one batch shares them
STRUCTURAL_KEYS = (
    "simulation.dt", "simulation.steps", "simulation.precision", "simulation.substeps",
    "simulation.edge_state_update", "simulation.integrator", "object.points_per_side", "object.mass_distribution",
    "material.voigt_damping", "material.paper_force_clamp", "material.shape_forces", "floor.enabled",
    "sphere.enabled", "pointer.enabled", "texture.faces", "texture.height_map", "texture.normal_map",
)


@dataclass(frozen=True)
class Features:
    """What a scene needs; the step launches only these kernels (and compiles only these variants)."""

    scalar: type
    edges: bool
    area: bool
    volume: bool
    floor: bool
    friction: bool
    spheres: int
    textured: bool
    axial: bool
    force_clamp: bool
    gradient: bool
    end_of_step_edges: bool
    substeps: int


@dataclass
class Model:
    device: wp.context.Device
    features: Features
    worlds: int
    lattice: Lattice
    scenes: list[Scene]
    dt: float
    sphere_names: list[str]
    arrays: dict[str, wp.array] = field(default_factory=dict)
    world_params_np: np.ndarray | None = None
    sphere_params_np: np.ndarray | None = None

    def __getattr__(self, name):
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        raise AttributeError(name)

    @property
    def scene(self) -> Scene:
        return self.scenes[0]

    @property
    def counts(self) -> dict[str, int]:
        return self.lattice.counts

    @property
    def scalar(self):
        return self.features.scalar


@dataclass
class State:
    """Time-varying arrays of W worlds: points [W, N], edge Voigt fractions [W, E], spheres [W, S]."""

    particle_q: wp.array
    particle_qd: wp.array
    particle_f: wp.array
    edge_voigt_fraction: wp.array
    sphere_q: wp.array
    sphere_qd: wp.array
    sphere_f: wp.array
    sphere_target_q: wp.array
    sphere_target_qd: wp.array
    sphere_depth_max: wp.array  # [W, S] deepest contact penetration phi so far [m]
    world_step: wp.array  # [W] steps completed
    fail_step: wp.array  # [W] index of the step in which the world failed (NO_FAILURE if fine)
    fail_kind: wp.array  # [W] FAIL_* code of the element kind that failed first

    def numpy(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k).numpy() for k in self.__dataclass_fields__}


def _structure_check(scenes: list[Scene]) -> None:
    first = scenes[0]
    for s in scenes[1:]:
        for key in STRUCTURAL_KEYS:
            if s.get(key) != first.get(key):
                raise SceneError(f"{key}: every world of one batch must share it "
                                 f"({first.get(key)!r} vs {s.get(key)!r})")


def _world_param_row(s: Scene) -> np.ndarray:
    row = np.zeros(PARAM_COUNT)
    m, fl, c, tex = s.material, s.floor, s.contact, s.texture
    row[P["kv"]], row[P["cv"]], row[P["cd"]] = m.kv, m.cv, m.cd
    row[P["k_area"]], row[P["k_volume"]] = m.k_area, m.k_volume
    row[P["floor_y"]], row[P["k_floor"]] = fl.y, fl.stiffness
    row[P["c_floor"]], row[P["mu_floor"]] = fl.damping, fl.friction
    row[P["k_contact"]], row[P["c_contact"]] = c.stiffness, c.damping
    row[P["height_scale"]] = tex.height_scale if (tex.enabled and tex.use_height) else 0.0
    row[P["normal_on"]] = 1.0 if (tex.enabled and tex.use_normal) else 0.0
    row[P["gravity_x"]:P["gravity_z"] + 1] = s.simulation.gravity
    return row


def _sphere_rows(s: Scene) -> tuple[list[np.ndarray], list[tuple], list[tuple], list[str]]:
    rows, q, qd, names = [], [], [], []
    if s.sphere.enabled:
        rows.append(np.array([s.sphere.radius, 1.0 / s.sphere.mass, 1.0, 0.0, 0.0]))
        q.append(s.sphere.position)
        qd.append(s.sphere.velocity)
        names.append("sphere")
    if s.pointer.enabled:
        p = s.pointer
        rows.append(np.array([p.radius, 1.0 / p.mass, 0.0, p.coupling_stiffness, p.coupling_damping]))
        q.append(p.position)
        qd.append((0.0, 0.0, 0.0))
        names.append("pointer")
    assert all(len(r) == SPHERE_PARAM_COUNT for r in rows)
    return rows, q, qd, names


def _stack(rows: list[np.ndarray]) -> np.ndarray:
    """[W, ...] if the worlds differ, [1, ...] if they all agree (broadcast)."""
    first = rows[0]
    if all(np.array_equal(first, r) for r in rows[1:]):
        return first[None]
    return np.stack(rows)


def _load_images(tex, scalar):
    from .textures import load_height_map, load_normal_map

    height = load_height_map(tex.height_map) if tex.use_height and tex.height_map else np.full((1, 1), 255, np.uint8)
    normal = (load_normal_map(tex.normal_map) if tex.use_normal and tex.normal_map
              else np.full((1, 1, 3), (128, 128, 255), np.uint8))
    return height.astype(np.float64), normal.astype(np.float64)


def _rest_state(lat: Lattice, rows: list[tuple], unit: np.ndarray, mass_distribution: str, scalar, device) -> dict:
    """Topology uploads and the rest state of each geometry row (spacing, centre, mass, a0), computed on device."""
    from .kernels.rest import rest_kernels

    _, vec3 = types(scalar)
    np_scalar = np.float64 if scalar == wp.float64 else np.float32
    G, N = len(rows), lat.point_count
    E, F, T = len(lat.edges), len(lat.tris), len(lat.tets)
    pts = np.empty((G, N, 3), dtype=np_scalar)
    for g, (spacing, center, _, _) in enumerate(rows):
        pts[g] = unit * spacing + np.asarray(center)
    out = {
        "edge_indices": wp.array(lat.edges, dtype=wp.int32, device=device),
        "tri_indices": wp.array(lat.tris, dtype=wp.int32, device=device),
        "tet_indices": wp.array(lat.tets, dtype=wp.int32, device=device),
        "edge_rest_voigt_length": wp.empty((G, E), dtype=scalar, device=device),
        "tri_rest_area": wp.empty((G, F), dtype=scalar, device=device),
        "tri_rest_grad": wp.empty((G, F), dtype=scalar, device=device),
        "tet_rest_volume": wp.empty((G, T), dtype=scalar, device=device),
        "tet_rest_grad": wp.empty((G, T), dtype=scalar, device=device),
    }
    points = wp.array(pts, dtype=vec3, device=device)
    a0 = wp.array(np.array([r[3] for r in rows]), dtype=scalar, device=device)
    masses = wp.array(np.array([r[2] for r in rows]), dtype=scalar, device=device)
    lumped = wp.zeros((G, N), dtype=scalar, device=device)
    k_edge, k_tri, k_tet = rest_kernels(scalar)
    wp.launch(k_edge, (G, E), [out["edge_indices"], points, a0, out["edge_rest_voigt_length"]], device=device)
    wp.launch(k_tri, (G, F), [out["tri_indices"], points, out["tri_rest_area"], out["tri_rest_grad"]], device=device)
    wp.launch(k_tet, (G, T), [out["tet_indices"], points, masses, out["tet_rest_volume"], out["tet_rest_grad"],
                              lumped], device=device)
    total = np.array([r[2] for r in rows])[:, None]
    if mass_distribution == "equal":
        inv_mass = np.broadcast_to(N / total, (G, N))
    else:
        vol = lumped.numpy().astype(np.float64)
        inv_mass = vol.sum(1, keepdims=True) / (vol * total)
    out["particle_inv_mass"] = wp.array(np.ascontiguousarray(inv_mass, dtype=np_scalar), dtype=scalar, device=device)
    return out


def features_of(scenes: list[Scene]) -> Features:
    s = scenes[0]
    precision = {"float32": wp.float32, "float64": wp.float64}[s.simulation.precision]
    any_ = lambda f: any(f(x) for x in scenes)  # noqa: E731
    spheres = int(s.sphere.enabled) + int(s.pointer.enabled)
    return Features(
        scalar=precision,
        edges=any_(lambda x: x.material.kv > 0 or x.material.cv > 0),
        area=any_(lambda x: x.material.k_area > 0),
        volume=any_(lambda x: x.material.k_volume > 0),
        floor=s.floor.enabled,
        friction=s.floor.enabled and any_(lambda x: x.floor.friction > 0),
        spheres=spheres,
        textured=spheres > 0 and any_(lambda x: x.texture.enabled and (x.texture.use_height or x.texture.use_normal)),
        axial=s.material.voigt_damping == "axial",
        force_clamp=s.material.paper_force_clamp,
        gradient=s.material.shape_forces == "gradient",
        end_of_step_edges=s.simulation.edge_state_update == "end_of_step",
        substeps=s.simulation.substeps,
    )


def build_model(scenes: Scene | list[Scene], device=None) -> tuple[Model, State]:
    """Build the Model and the initial State of one or more worlds (one Scene per world, same structure)."""
    scenes = [scenes] if isinstance(scenes, Scene) else list(scenes)
    if not scenes:
        raise SceneError("no worlds to build")
    _structure_check(scenes)
    device = wp.get_device(device)
    feat = features_of(scenes)
    scalar = feat.scalar
    vec2, vec3 = types(scalar)
    np_scalar = np.float64 if scalar == wp.float64 else np.float32
    W = len(scenes)
    s0 = scenes[0]
    lat = build_lattice(s0.object.points_per_side, s0.object.spacing, s0.object.center)
    surf = surface_adjacency(lat)

    # per-world geometry: the lattice only scales and translates with spacing and centre; the rest state of
    # each distinct geometry is computed on the device (one row, broadcast, when every world shares it)
    unit = (lat.points - lat.points.mean(0)) / lat.spacing
    geom_keys = [(x.object.spacing, x.object.center, x.object.mass, x.material.a0) for x in scenes]
    rows = [geom_keys[0]] if len(set(geom_keys)) == 1 else geom_keys
    rest = _rest_state(lat, rows, unit, s0.object.mass_distribution, scalar, device)

    arr = {}

    def put(name, value, dtype):
        arr[name] = wp.array(value, dtype=dtype, device=device)

    arr.update({k: rest[k] for k in ("edge_indices", "edge_rest_voigt_length", "tri_indices", "tri_rest_area",
                                     "tri_rest_grad", "tet_indices", "tet_rest_volume", "tet_rest_grad",
                                     "particle_inv_mass")})
    put("tri_uv", lat.tri_uv.astype(np_scalar), vec2)
    wparams = _stack([_world_param_row(x) for x in scenes])
    put("world_params", wparams, scalar)
    for k in ("sedge", "sedge_tris", "svert", "svert_offsets", "svert_tris", "tri_nbr_offsets", "tri_nbr"):
        put(k, surf[k], wp.int32)
    faces = set(s0.texture.faces) if feat.textured else set()
    from .builder import FACE_NAMES

    textured_ids = [i for i, name in enumerate(FACE_NAMES) if name in faces]
    put("tri_textured", np.isin(lat.tri_face, textured_ids).astype(np.int32), wp.int32)
    if feat.textured:
        height, normal = _load_images(s0.texture, scalar)
    else:
        height, normal = np.full((1, 1), 255.0), np.full((1, 1, 3), (128.0, 128.0, 255.0))
    put("height_map", height.astype(np_scalar), scalar)
    put("normal_map", normal.astype(np_scalar), vec3)

    sph = [_sphere_rows(x) for x in scenes]
    names = sph[0][3]
    S = len(names)
    if S:
        sparams = _stack([np.stack(r[0]) for r in sph])  # [W or 1, S, K]
        put("sphere_params", sparams.reshape(-1, SPHERE_PARAM_COUNT), scalar)
    else:
        sparams = np.zeros((1, 0, SPHERE_PARAM_COUNT))
        put("sphere_params", np.zeros((1, SPHERE_PARAM_COUNT)), scalar)

    model = Model(device=device, features=feat, worlds=W, lattice=lat, scenes=scenes, dt=s0.dt,
                  sphere_names=names, arrays=arr, world_params_np=wparams, sphere_params_np=sparams)

    N, E = lat.point_count, len(lat.edges)
    q0 = np.stack([unit * x.object.spacing + np.asarray(x.object.center) for x in scenes])
    a0 = np.repeat(np.array([x.material.a0 for x in scenes])[:, None], E, axis=1)
    sq = np.array([r[1] for r in sph], dtype=np.float64).reshape(W, S, 3)
    sqd = np.array([r[2] for r in sph], dtype=np.float64).reshape(W, S, 3)
    state = State(
        particle_q=wp.array(q0.astype(np_scalar), dtype=vec3, device=device),
        particle_qd=wp.zeros((W, N), dtype=vec3, device=device),
        particle_f=wp.zeros((W, N), dtype=vec3, device=device),
        edge_voigt_fraction=wp.array(a0.astype(np_scalar), dtype=scalar, device=device),
        sphere_q=wp.array(sq.astype(np_scalar), dtype=vec3, device=device),
        sphere_qd=wp.array(sqd.astype(np_scalar), dtype=vec3, device=device),
        sphere_f=wp.zeros((W, S), dtype=vec3, device=device),
        sphere_target_q=wp.array(sq.astype(np_scalar), dtype=vec3, device=device),
        sphere_target_qd=wp.zeros((W, S), dtype=vec3, device=device),
        sphere_depth_max=wp.zeros((W, S), dtype=scalar, device=device),
        world_step=wp.zeros(W, dtype=wp.int32, device=device),
        fail_step=wp.full(W, NO_FAILURE, dtype=wp.int32, device=device),
        fail_kind=wp.zeros(W, dtype=wp.int32, device=device),
    )
    return model, state
