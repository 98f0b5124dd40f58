"""Model (static arrays and parameters) and State (time-varying arrays) on a Warp device.

Names follow Newton (``particle_q``, ``particle_qd``, ``particle_f``, ``edge_*``, ``tri_*``, ``tet_*``).
Batched worlds: state arrays are [W, ...]; parameter and rest-state arrays are [W, ...] when they differ
between worlds and [1, ...] (broadcast) when every world shares them. A single run is W = 1.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ._warp import wp
from .builder import Lattice, build_lattice, row_edge_a0, surface_adjacency, world_points
from .kernels.common import NEAREST_NONE_D2, NEAREST_NONE_TRI, NO_FAILURE, types
from .kernels.features import Features
from .kernels.roles import SPHERE_PARAM_NAMES, WORLD_PARAM_NAMES, fill, roles
from .scene import Scene, SceneError, object_images

__all__ = ["Model", "State", "Features", "build_model", "STRUCTURAL_KEYS"]

# keys that fix the kernels, the topology or the images: every world of one batch shares them
STRUCTURAL_KEYS = (
    "simulation.dt", "simulation.steps", "simulation.precision", "simulation.substeps",
    "simulation.edge_state_update", "simulation.integrator", "object.points_per_side", "object.mass_distribution",
    "material.voigt_damping", "material.paper_force_clamp", "material.shape_forces", "floor.enabled",
    "sphere.enabled", "pointer.enabled", "sphere.shape", "pointer.shape", "contact.feature_test",
    "contact.damping_model", "contact.textured_contact", "texture.faces", "object.mesh", "object.prim",
    "object.translate", "object.rotate", "object.scale", "object.cells", "object.snap_surface",
    "texture.height_map", "texture.normal_map", "blade.keys",
    "fracture.enabled", "fracture.max_strain", "fracture.max_plastic", "blade.enabled", "blade.a", "blade.b",
    "blade.velocity", "blade.start", "blade.stop", "fracture.cut_height_map", "fracture.cut_normal_map",
    "fracture.cut_height_scale", "fracture.self_contact",
)


@dataclass(eq=False)
class Model:
    """The static part of W worlds on one device: topology, rest state, constants and images.

    Shapes: W worlds, G geometry rows (W, or 1 broadcast to every world), N points, E edges, F surface
    triangles, T tets, S spheres a world, SE surface edges, SV surface points. Units are SI.
    """

    device: wp.context.Device
    features: Features
    worlds: int
    lattice: Lattice  # the host-side topology (builder.Lattice)
    scenes: list[Scene]  # one per world; read by observers for names and settings, never by the step
    dt: float  # [s] the step (each of ``features.substeps`` substeps takes dt / substeps)
    sphere_names: list[str]  # the S spheres of a world, in order ("sphere", "pointer")
    # topology, shared by every world
    edge_indices: wp.array  # [E, 2] int32
    tri_indices: wp.array  # [F, 3] int32, wound so (p1 - p0) x (p2 - p0) points out (docs/model.md §1)
    tet_indices: wp.array  # [T, 4] int32, the 5-tet split's vertex order
    # rest state of each geometry row (docs/model.md §2-§4)
    edge_rest_voigt_length: wp.array  # [G, E] L_e = a0 X0 [m]
    tri_rest_area: wp.array  # [G, F] A0 [m^2]
    tri_rest_grad: wp.array  # [G, F] mean rest |dA/dx_k| [m]
    tet_rest_volume: wp.array  # [G, T] signed V0 [m^3]
    tet_rest_grad: wp.array  # [G, T] mean rest |dV/dx_k| [m^2]
    particle_inv_mass: wp.array  # [G, N] [1/kg]
    # contact features and texture (docs/model.md §5)
    tri_uv: wp.array  # [F, 3] vec2 texture coordinates
    tri_textured: wp.array  # [F] int32, 1 where the face carries the texture
    tri_nbr_offsets: wp.array  # [F + 1] int32 CSR of the lower-index triangles sharing a vertex
    tri_nbr: wp.array
    sedge: wp.array  # [SE, 2] int32 surface edges
    sedge_tris: wp.array  # [SE, 2] int32 the two triangles of each
    svert: wp.array  # [SV] int32 surface points
    svert_offsets: wp.array  # [SV + 1] int32 CSR of the triangles around each
    svert_tris: wp.array
    tri_sedge: wp.array  # [F, 3] int32 the surface edge of each triangle side (v_k, v_k+1)
    point_svert: wp.array  # [N] int32 the surface-point index of each point (-1 inside)
    tri_object: wp.array  # [F] int32 the object of each surface triangle (several [[objects]]; else [1] zeros)
    svert_object: wp.array  # [SV] int32 the object of each surface point (else [1] zeros)
    edge_object: wp.array  # [E] int32 the object of each edge (several objects; else [1] zeros)
    tet_object: wp.array  # [T] int32 the object of each tet (else [1] zeros)
    material_params: wp.array  # [W or 1, O] MaterialParams: each object's own material (else [1, 1] unused)
    height_map: wp.array  # [H, W] raw 0..255 (1 x 1 white where there is none)
    normal_map: wp.array  # [H, W] vec3 raw RGB 0..255
    # constants by name (kernels/roles.py WorldParams, SphereParams)
    world_params: wp.array  # [W or 1] WorldParams
    sphere_params: wp.array  # [(W or 1) * S] SphereParams (one placeholder row where S = 0; [2 W S] with a box)
    world_params_np: np.ndarray  # the same on the host, a structured array [W or 1]
    sphere_params_np: np.ndarray  # [W or 1, S, 8] float64, columns SPHERE_PARAM_NAMES
    geometry_rows: list[tuple]  # [G] (spacing [m], centre [m], mass [kg], a0) of each rest-state row
    edge_limits: wp.array | None = None  # [G, E] vec4 fracture limits of each edge (Features.fracture; else None)
    # [W or 1, S, 8] the box frame rows (Features.boxes, docs/model.md §5.11b: sphere_params then holds [W * S]
    # rows and these after them); None without a box
    sphere_frames_np: np.ndarray | None = None
    # the lean box lattice (docs/performance.md, "Memory"): the per-element device arrays the lattice step does
    # not read (edge and tet indices, edge rest lengths, tet rest volumes and gradients) are [0, ...] placeholders;
    # :meth:`element_rest` and :meth:`edge_indices_array` give them on demand, :meth:`restore_elements` for good
    lean: bool = False
    lean_deviation: float | None = None  # the lean build's largest rest deviation from the class constants

    def __post_init__(self):
        R = roles(self.scalar)
        # the role structs the kernels take, built once (docs: kernels/roles.py)
        self.elements = fill(R.Elements, edge_object=self.edge_object, tri_object=self.tri_object,
                             tet_object=self.tet_object, edge_indices=self.edge_indices, tri_indices=self.tri_indices,
                             tet_indices=self.tet_indices)
        self.rest = fill(R.Rest, edge_rest_voigt_length=self.edge_rest_voigt_length,
                         tri_rest_area=self.tri_rest_area, tri_rest_grad=self.tri_rest_grad,
                         tet_rest_volume=self.tet_rest_volume, tet_rest_grad=self.tet_rest_grad,
                         particle_inv_mass=self.particle_inv_mass, material=self.material_params,
                         **({} if self.edge_limits is None else {"edge_limits": self.edge_limits}))
        self.surface = fill(R.Surface, tri_uv=self.tri_uv, tri_textured=self.tri_textured,
                            tri_nbr_offsets=self.tri_nbr_offsets, tri_nbr=self.tri_nbr, sedge=self.sedge,
                            sedge_tris=self.sedge_tris, svert=self.svert, svert_offsets=self.svert_offsets,
                            svert_tris=self.svert_tris, tri_sedge=self.tri_sedge, point_svert=self.point_svert,
                            tri_object=self.tri_object, svert_object=self.svert_object,
                            height_map=self.height_map, normal_map=self.normal_map)
        self.params = fill(R.Params, world=self.world_params, sphere=self.sphere_params)
        self._lattice_rest = None

    @property
    def scene(self) -> Scene:
        return self.scenes[0]

    # ---- the lean box lattice ----------------------------------------------------------------------------
    LEAN_ARRAYS = ("edge_indices", "tet_indices", "edge_rest_voigt_length", "tet_rest_volume", "tet_rest_grad")

    def element_rest(self, name: str) -> np.ndarray:
        """[G, E or T] the per-element rest array ``name`` (``edge_rest_voigt_length``, ``tet_rest_volume``,
        ``tet_rest_grad``) on the host, in the model's precision. A lean model recomputes it on the device chunk
        by chunk with the build's kernels (the same values, bit for bit, as the array it did not keep)."""
        if name not in self.LEAN_ARRAYS[2:]:
            raise ValueError(f"element_rest: no per-element rest array {name!r}")
        if not self.lean:
            return getattr(self, name).numpy()
        kind = "edges" if name.startswith("edge") else "tets"
        n = self.lattice.edge_count if kind == "edges" else self.lattice.tet_count
        np_scalar = np.float64 if self.scalar == wp.float64 else np.float32
        out = np.empty((len(self.geometry_rows), n), dtype=np_scalar)
        column = 1 if name == "tet_rest_grad" else 0
        for a, b, arrays in _rest_chunks(self.lattice, self.geometry_rows, self.scalar, self.device, kind):
            out[:, a:b] = arrays[column]
        return out

    def edge_indices_array(self) -> wp.array:
        """[E, 2] int32 the edge indices on the device: the model's, or (lean) a fresh upload the caller holds
        (made and uploaded a chunk at a time: the host never holds them all)."""
        if not self.lean:
            return self.edge_indices
        return _index_upload(self.lattice, "edges", self.device)

    def restore_elements(self) -> None:
        """Give a lean model back its per-element device arrays (a step path other than the box lattice's
        reads them); the same values as a full build's."""
        if not self.lean:
            return
        lat, dev = self.lattice, self.device
        full = {"edge_indices": _index_upload(lat, "edges", dev), "tet_indices": _index_upload(lat, "tets", dev)}
        for name in self.LEAN_ARRAYS[2:]:
            full[name] = wp.array(self.element_rest(name), dtype=self.scalar, device=dev)
        self._set_element_arrays(full)
        self.lean = False

    def release_elements(self) -> None:
        """Drop the per-element device arrays the box lattice's step does not read (:attr:`lean`). Only for a box
        lattice the lattice path applies to (its rest table is checked first, while the arrays are there)."""
        if self.lean:
            return
        _, why_not = self.lattice_rest_table()
        if why_not or self.lattice_masked:
            raise ValueError(f"the lean lattice does not apply: {why_not or 'a cell-masked lattice'}")
        self._set_element_arrays(_lean_placeholders(len(self.geometry_rows), self.scalar, self.device))
        self.lean = True

    def _set_element_arrays(self, arrays: dict) -> None:
        for name, value in arrays.items():
            setattr(self, name, value)
            setattr(self.elements if name.endswith("indices") else self.rest, name, value)

    def element_constants(self, world: int = 0) -> tuple:
        """(kv per edge, k_area per surface triangle, k_volume per tet) of world ``world``: float64 arrays where the
        objects have their own materials (``Features.materials``), else the world's scalars."""
        w = self.world_params_np[min(world, len(self.world_params_np) - 1)]
        if not self.features.materials:
            return float(w["kv"]), float(w["k_area"]), float(w["k_volume"])
        table = self.material_params.numpy()
        row = table[min(world, len(table) - 1)]
        lat = self.lattice
        return (row["kv"].astype(np.float64)[lat.edge_object], row["k_area"].astype(np.float64)[lat.tri_object],
                row["k_volume"].astype(np.float64)[lat.tet_object])

    def rest_points(self, world: int = 0) -> np.ndarray:
        """World ``world``'s rest positions [N, 3] float64 [m] (the lattice at its spacing and centre)."""
        return world_points(self.lattice, *_geometry_key(self.scenes[world], self.lattice)[:2])

    @property
    def counts(self) -> dict[str, int]:
        return self.lattice.counts

    @property
    def scalar(self):
        return self.features.scalar

    def contact_sizes(self) -> tuple[int, int, int]:
        """(faces, edges, points) the contacts run over: the surface triangles, edges and points; with fracture
        every declared tet face, lattice edge and point (the active surface, docs/cutting.md §4)."""
        if self.features.fracture:
            from .fracture import contact_sizes

            return contact_sizes(self)
        return len(self.lattice.tris), self.sedge.shape[0], self.svert.shape[0]

    def lattice_rest_table(self) -> tuple[wp.array | None, str | None]:
        """(``lattice_rest`` [G, REST_COUNT], None): the rest constant of each element class of the box lattice
        (axis and diagonal edges, the 5 tets of an even and an odd cell) for the lattice path, in closed form
        from each geometry row; or (None, the reason it does not apply). A cell-masked lattice
        (:attr:`lattice_masked`) passes with the nominal rows: its kernel reads the per-element rest arrays.

        The lattice path reads one constant per class instead of one per element, which is exact where every
        element's rest constant equals its class's: checked once here against the per-element arrays (float32
        rest values scatter with the rounding of the positions, 1e-5 at 129^3: the closed form is the better
        constant)."""
        if self._lattice_rest is not None:
            return self._lattice_rest, None
        from .kernels.lattice import REST_COUNT, cell_rest_constants

        if min(self.lattice.dims) < 2:
            return None, "the lattice has fewer than 2 points along an axis"
        if getattr(self.lattice, "point_object", None) is not None:
            return None, "the scene has several objects ([[objects]])"
        if self.features.fracture:
            return None, "the scene has fracture or a blade (docs/cutting.md)"
        rows = np.array([cell_rest_constants(spacing, a0) for spacing, _, _, a0 in self.geometry_rows])
        assert rows.shape[1] == REST_COUNT
        if self.lattice_masked:
            # the masked cell kernel reads every element's own rest data (a snapped surface is not a regular
            # lattice): the nominal rows are there for the Grid struct only
            self._lattice_rest = wp.array(rows, dtype=self.scalar, device=self.device)
            return self._lattice_rest, None
        dev = self.lean_deviation if self.lean else self._lattice_rest_deviation(rows)
        tol = 1e-12 if self.scalar == wp.float64 else 1e-4
        if dev > tol:
            return None, f"its rest state is not a uniform lattice (relative deviation {dev:.1e} > {tol:.0e})"
        self._lattice_rest = wp.array(rows, dtype=self.scalar, device=self.device)
        return self._lattice_rest, None

    @property
    def lattice_masked(self) -> bool:
        """Whether the lattice path takes the cell-masked kernel: one mesh object whose cells do not fill its
        bounding grid (docs/shapes.md; a box given as a mesh fills it and takes the box's kernel)."""
        mask = getattr(self.lattice, "cell_mask", None)
        return mask is not None and not mask.all() and getattr(self.lattice, "point_object", None) is None

    def _lattice_rest_deviation(self, rows: np.ndarray) -> float:
        """Largest relative difference of an element's rest constant from its class's (rows of lattice_rest)."""
        from .kernels.lattice import REST_AXIS, REST_DIAG, REST_TET_G0, REST_TET_V0

        nx, ny, nz = self.lattice.dims
        n_axis = (nx - 1) * ny * nz + nx * (ny - 1) * nz + nx * ny * (nz - 1)
        cells = np.arange((nx - 1) * (ny - 1) * (nz - 1))
        cx, cy, cz = cells % (nx - 1), (cells // (nx - 1)) % (ny - 1), cells // ((nx - 1) * (ny - 1))
        odd = ((cx + cy + cz) & 1).astype(np.int64)
        worst = 0.0

        def check(values, expected):
            nonlocal worst
            values = np.asarray(values, dtype=np.float64)
            expected = np.broadcast_to(expected, values.shape)
            rel = np.abs(values - expected) / np.maximum(np.abs(expected), 1e-300)
            worst = max(worst, float(rel.max()) if rel.size else 0.0)

        edge_rest = self.edge_rest_voigt_length.numpy()
        tet_v0 = self.tet_rest_volume.numpy().reshape(-1, len(cells), 5)
        tet_g0 = self.tet_rest_grad.numpy().reshape(-1, len(cells), 5)
        for g in range(max(len(edge_rest), len(tet_v0))):
            r = rows[min(g, len(rows) - 1)]
            check(edge_rest[min(g, len(edge_rest) - 1), :n_axis], r[REST_AXIS])
            check(edge_rest[min(g, len(edge_rest) - 1), n_axis:], r[REST_DIAG])
            v0 = r[REST_TET_V0:REST_TET_V0 + 10].reshape(2, 5)
            g0 = r[REST_TET_G0:REST_TET_G0 + 10].reshape(2, 5)
            check(tet_v0[min(g, len(tet_v0) - 1)], v0[odd])
            check(tet_g0[min(g, len(tet_g0) - 1)], g0[odd])
        return worst


@dataclass(eq=False)
class State:
    """Time-varying arrays of W worlds: points [W, N], edge Voigt fractions [W, E], spheres [W, S]."""

    particle_q: wp.array  # [W, N] vec3 [m]
    particle_qd: wp.array  # [W, N] vec3 [m/s]
    particle_f: wp.array  # [W, N] vec3 [N] force accumulator (an external force added here acts for one step)
    edge_voigt_fraction: wp.array  # [W, E] a
    sphere_q: wp.array  # [W, S] vec3 [m]
    sphere_qd: wp.array  # [W, S] vec3 [m/s]
    sphere_f: wp.array  # [W, S] vec3 [N] contact force accumulator
    sphere_target_q: wp.array  # [W, S] coupling target (haptic device pose) [m]
    sphere_target_qd: wp.array  # [W, S] [m/s]
    sphere_depth_max: wp.array  # [W, S] deepest contact penetration phi so far [m]
    sphere_nearest_d2: wp.array  # [W, S] the nearest-triangle pass (textured_contact = "nearest"): least |p - q|^2
    sphere_nearest_tri: wp.array  # [W, S] int32 its lowest triangle index
    sphere_inside: wp.array  # [W, S] int32 1 where the centre is inside the object
    svert_nearest_d2: wp.array  # [W, SV or 1] the object-object contact's nearest-triangle pass: least |x - q|^2
    svert_nearest_tri: wp.array  # [W, SV or 1] int32 its lowest triangle index
    world_step: wp.array  # [W] steps completed
    step_now: wp.array  # [W] the step count as the current step began (written by the fused force launch)
    fail_step: wp.array  # [W] index of the step in which the world failed (NO_FAILURE if fine)
    fail_kind: wp.array  # [W] FAIL_* code of the element kind that failed first
    # fracture and cutting (Features.fracture, docs/cutting.md; [1, 1] placeholders without it)
    edge_active: wp.array  # [W, E] int32 1 while the edge acts
    tri_active: wp.array  # [W, F] int32 1 while the surface triangle's area term acts
    tet_active: wp.array  # [W, T] int32 1 while the tet's volume term acts
    face_side: wp.array  # [W, FF] int32 each tet face on the active surface: 1 wound as declared, -1 reversed, 0 off
    last_break: wp.array  # [W] int32 the step in which an edge last broke (-1: none yet)
    blade_mode: wp.array  # [1] int32 0 no blade, 1 scripted, 2 set_blade, 3 keyed
    blade_set: wp.array  # [W, 2] vec3 the pose set_blade gave [m]
    blade_last: wp.array  # [W, 2] vec3 the blade's pose at the start of the step [m]
    blade_used: wp.array  # [W, 2] vec3 its pose at the end of the last step [m]
    cut_energy: wp.array  # [W, 2] the energy of the elements cut in step n, in slot n % 2 [J] (docs/cutting.md)
    # the pieces' labelling (Features.self_contact, kernels/components.py; [1, 1] placeholders without it)
    point_label: wp.array  # [W, N] int32 the published piece of each point (its least point index)
    label_work: wp.array  # [W, N] int32 the labelling in progress
    label_hooked: wp.array  # [W, N] int32 its hook launch's minima
    label_flags: wp.array  # [W, 5] int32 busy, pending, restart, published, relist
    label_rounds: wp.array  # [W, 3 LABEL_ROUNDS] int32 each round's dirty flag, least and greatest label
    pieces: wp.array  # [W] int32 1 where the published labelling has two pieces or more
    piece_faces: wp.array  # [W, FF] int32 a world of pieces' active faces, listed each step for their contact
    piece_face_count: wp.array  # [W] int32 how many
    piece_roots: wp.array  # [W, N] int32 the labels of the pieces with a surface, listed each substep
    piece_root_count: wp.array  # [W] int32 how many
    piece_listed: wp.array  # [W, N] int32 a label is listed
    piece_lo: wp.array  # [W, N] vec3 the box of each piece's surface points, at its label [m]
    piece_hi: wp.array  # [W, N] vec3
    label_busy_any: wp.array  # [1] int32 a world labels this step (a captured graph's condition, launch.py)
    pieces_any: wp.array  # [1] int32 a world is in pieces (the same, for the pieces' boxes and contact)

    def __post_init__(self):
        R = roles(self.particle_f.dtype._wp_scalar_type_)
        self.obj = fill(R.ObjectState, particle_q=self.particle_q, particle_qd=self.particle_qd,
                        particle_f=self.particle_f, edge_voigt_fraction=self.edge_voigt_fraction,
                        edge_active=self.edge_active, tri_active=self.tri_active, tet_active=self.tet_active,
                        last_break=self.last_break)
        self.proximity = fill(R.Proximity, svert_nearest_d2=self.svert_nearest_d2,
                              svert_nearest_tri=self.svert_nearest_tri, point_label=self.point_label,
                              pieces=self.pieces, piece_lo=self.piece_lo, piece_hi=self.piece_hi)
        self.bodies = fill(R.Bodies, sphere_q=self.sphere_q, sphere_qd=self.sphere_qd, sphere_f=self.sphere_f,
                           sphere_target_q=self.sphere_target_q, sphere_target_qd=self.sphere_target_qd,
                           sphere_depth_max=self.sphere_depth_max, sphere_nearest_d2=self.sphere_nearest_d2,
                           sphere_nearest_tri=self.sphere_nearest_tri, sphere_inside=self.sphere_inside)

    def numpy(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k).numpy() for k in self.__dataclass_fields__}


def _structure_check(scenes: list[Scene]) -> None:
    first = scenes[0]
    for s in scenes[1:]:
        if len(first.objects) > 1 and [o.as_dict() for o in s.objects] != [o.as_dict() for o in first.objects]:
            raise SceneError("objects: every world of one batch must share its [[objects]]")
        for key in STRUCTURAL_KEYS:
            if s.get(key) != first.get(key):
                raise SceneError(f"{key}: every world of one batch must share it "
                                 f"({first.get(key)!r} vs {s.get(key)!r})")


def _world_param_row(s: Scene) -> dict:
    fl, c, tex = s.floor, s.contact, s.texture
    m = scene_material(s)
    return {
        "kv": m["kv"], "cv": m["cv"], "cd": m["cd"], "k_area": m["k_area"], "k_volume": m["k_volume"],
        "floor_y": fl.y, "k_floor": fl.stiffness, "c_floor": fl.damping, "mu_floor": fl.friction,
        "floor_damping_depth": fl.damping_depth, "k_contact": c.stiffness, "c_contact": c.damping,
        "contact_damping_depth": c.damping_depth,
        "height_scale": tex.height_scale if (tex.enabled and tex.use_height) else 0.0,
        "normal_on": 1.0 if (tex.enabled and tex.use_normal) else 0.0,
        "gravity": tuple(s.simulation.gravity),
    }


def half_axis(body) -> np.ndarray:
    """A capsule's half axis [m] (``half_length`` along the unit ``axis``); zeros for a sphere (docs/model.md §5.11)."""
    if body.shape != "capsule":
        return np.zeros(3)
    axis = np.asarray(body.axis, dtype=np.float64)
    return body.half_length * axis / np.linalg.norm(axis)


def tool_row(body) -> np.ndarray:
    """The shape columns half_x, half_y, half_z of a sphere's SphereParams row: a capsule's half axis, a box's
    half extents along its own axes (docs/model.md §5.11, §5.11b); zeros for a sphere."""
    if body.shape == "box":
        return np.asarray(body.half_extents, dtype=np.float64)
    return half_axis(body)


def box_rotation(body) -> np.ndarray:
    """A box's rotation matrix (columns: its axes u, v, u x v in world space) from ``rotate`` = (rx, ry, rz)
    degrees about X, then Y, then Z (fixed axes; the convention of ``object.rotate``); the identity otherwise."""
    if body.shape != "box":
        return np.eye(3)
    from .shapes.mesh import rotation_matrix

    return rotation_matrix(*(math.radians(float(a)) for a in body.rotate))


def tool_reach(body) -> float:
    """[m] how far the core of a sphere, capsule or box reaches below its centre (its lowest point lies this
    plus the radius below the centre: docs/model.md §5.9)."""
    if body.shape == "box":
        return float(np.abs(box_rotation(body)[1]) @ np.asarray(body.half_extents, dtype=np.float64))
    return float(abs(half_axis(body)[1]))


def box_frame_row(body) -> np.ndarray:
    """A box's frame row (docs/model.md §5.11b): its axes u, v and its reach below the centre (:func:`tool_reach`)
    in the columns radius .. half_y of a SphereParams element; a sphere's: the identity axes, reach 0 (its core,
    of size 0, is its centre)."""
    rot = box_rotation(body)
    return np.array([*rot[:, 0], *rot[:, 1], tool_reach(body), 0.0])


def sphere_reach(model, world: int, k: int) -> float:
    """[m] :func:`tool_reach` of sphere k of a model's world (from its parameter rows)."""
    if model.sphere_frames_np is not None:
        return float(model.sphere_frames_np[world % model.sphere_frames_np.shape[0], k, 6])
    return float(abs(model.sphere_params_np[world % model.sphere_params_np.shape[0], k, 6]))


def _sphere_rows(s: Scene) -> tuple[list[np.ndarray], list[tuple], list[tuple], list[str], list[np.ndarray]]:
    rows, q, qd, names, frames = [], [], [], [], []
    if s.sphere.enabled:
        rows.append(np.array([s.sphere.radius, 1.0 / s.sphere.mass, 1.0, 0.0, 0.0, *tool_row(s.sphere)]))
        frames.append(box_frame_row(s.sphere))
        q.append(s.sphere.position)
        qd.append(s.sphere.velocity)
        names.append("sphere")
    if s.pointer.enabled:
        p = s.pointer
        rows.append(np.array([p.radius, 1.0 / p.mass, 0.0, p.coupling_stiffness, p.coupling_damping,
                              *tool_row(p)]))
        frames.append(box_frame_row(p))
        q.append(p.position)
        qd.append((0.0, 0.0, 0.0))
        names.append("pointer")
    assert all(len(r) == len(SPHERE_PARAM_NAMES) for r in rows)
    return rows, q, qd, names, frames


def _struct_rows(struct, names: tuple, rows: np.ndarray) -> np.ndarray:
    """A structured NumPy array of ``struct`` (fields ``names``) from rows [K, ...] of dicts or value arrays."""
    out = np.zeros(len(rows), dtype=struct.numpy_dtype())
    for i, row in enumerate(rows):
        for j, name in enumerate(names):
            out[name][i] = row[name] if isinstance(row, dict) else row[j]
    return out


def _stack(rows: list[np.ndarray]) -> np.ndarray:
    """[W, ...] if the worlds differ, [1, ...] if they all agree (broadcast)."""
    first = rows[0]
    if all(np.array_equal(first, r) for r in rows[1:]):
        return first[None]
    return np.stack(rows)


def _load_images(tex, scalar=None):
    from .textures import load_height_map, load_normal_map

    height = load_height_map(tex.height_map) if tex.use_height and tex.height_map else np.full((1, 1), 255, np.uint8)
    normal = (load_normal_map(tex.normal_map) if tex.use_normal and tex.normal_map
              else np.full((1, 1, 3), (128, 128, 255), np.uint8))
    return height.astype(np.float64), normal.astype(np.float64)


def image_bands(scene: Scene) -> list[tuple]:
    """The distinct (height map, normal map) pairs of the textured objects, in order: one band each in the
    atlas of :func:`texture_atlas` (one pair: no atlas)."""
    per_object = object_images(scene)
    textured = [o.as_dict().get("textured", True) for o in scene.objects]
    return list(dict.fromkeys(p for p, t in zip(per_object, textured) if t)) or [per_object[0]]


def texture_atlas(scene: Scene, lat: Lattice) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(height, normal, tri_uv) for the device: where the objects bring their own images, one atlas image of each
    kind holding every distinct image pair as a band of rows, and each face's uv moved into its object's band.

    The kernels then sample one image as before (docs/model.md §5.12). A band is its image with ``g`` rows above
    and below repeating its edge rows, ``g`` chosen so that a band is the same fraction of both atlases
    (``g_h / H_h = g_n / H_n``): one uv then addresses both, and a lookup anywhere in ``[0, 1]`` of the object's
    uv reads only its own image, clamped to its edge texels exactly as the image alone would be. Every height
    map must have one size and every normal map one size. Without images per object: the scene's images and uv,
    unchanged."""
    from .textures import TextureError, load_height_map, load_normal_map

    per_object = object_images(scene)
    textured = [o.as_dict().get("textured", True) for o in scene.objects]
    pairs = image_bands(scene)
    uv = lat.tri_uv.astype(np.float64)
    loaders = (load_height_map, load_normal_map)
    blank = (np.full((1, 1), 255.0), np.full((1, 1, 3), (128.0, 128.0, 255.0)))
    if len(pairs) == 1:
        return (*(loaders[k](pairs[0][k]).astype(np.float64) if pairs[0][k] is not None else blank[k]
                  for k in (0, 1)), uv)
    # a map kind is on for every textured object or for none (scene.py checks each has its images)
    images = [[loaders[k](p[k]) if p[k] is not None else None for k in (0, 1)] for p in pairs]
    sizes = []
    for k, what in ((0, "height"), (1, "normal")):
        shapes = {im[k].shape[:2] for im in images if im[k] is not None}
        if len(shapes) > 1:
            listed = ", ".join(f"{w}x{h}" for h, w in sorted(shapes))
            raise TextureError(f"the objects' {what} maps differ in size ({listed}): textures per object need one "
                               "size of each kind")
        sizes.append(shapes.pop()[0] if shapes else None)
    rows = [h for h in sizes if h is not None]
    d = math.gcd(*rows)
    bands = len(pairs)

    def atlas(k):
        if sizes[k] is None:
            return blank[k]
        g = sizes[k] // d
        out = []
        for im in images:
            out += [np.repeat(im[k][:1], g, 0), im[k], np.repeat(im[k][-1:], g, 0)]
        return np.concatenate(out).astype(np.float64)

    height, normal = atlas(0), atlas(1)
    # band b's image starts at row b (H + 2 g) + g of (H + 2 g) bands rows: as fractions of the atlas, with
    # g / H = 1 / d, the same in both
    ref = rows[0]
    g = ref // d
    tri_object = getattr(lat, "tri_object", None)
    tri_object = np.zeros(len(lat.tris), np.int64) if tri_object is None else np.asarray(tri_object)
    band_of_object = np.array([pairs.index(p) if t else 0 for p, t in zip(per_object, textured)])
    band = band_of_object[tri_object]
    v = uv[..., 1]
    outside = np.any((v < -1e-9) | (v > 1.0 + 1e-9), axis=1) & np.asarray(textured)[tri_object]
    if outside.any():
        bad = int(tri_object[np.flatnonzero(outside)[0]])
        raise TextureError(f"objects[{bad}]: texture coordinates outside [0, 1] (textures per object need each "
                           f"object's uv inside its image)")
    top = (band[:, None] * (ref + 2 * g) + g + (1.0 - v) * ref) / (bands * (ref + 2 * g))
    uv[..., 1] = 1.0 - top
    return height, normal, uv


def _rest_points(lat: Lattice, rows: list[tuple], scalar, device) -> wp.array:
    """[G, N] the rest positions of each geometry row on the device."""
    _, vec3 = types(scalar)
    np_scalar = np.float64 if scalar == wp.float64 else np.float32
    pts = np.empty((len(rows), lat.point_count, 3), dtype=np_scalar)
    for g, (spacing, center, _, _) in enumerate(rows):
        world_points(lat, spacing, center, out=pts[g])  # in slabs: no [N, 3] float64 temporary
    return wp.array(pts, dtype=vec3, device=device)


def _row_inputs(lat: Lattice, rows: list[tuple], scalar, device) -> tuple[wp.array, wp.array]:
    """(a0 [G, 1 or E], total masses [G]) of the rest kernels."""
    a0 = wp.array(np.stack([row_edge_a0(r[3], lat) for r in rows]), dtype=scalar, device=device)
    masses = wp.array(np.array([r[2] if np.isscalar(r[2]) else 1.0 for r in rows]), dtype=scalar, device=device)
    return a0, masses


def _lean_placeholders(G: int, scalar, device) -> dict:
    """The [0, ...] arrays a lean model holds in place of its per-element arrays (the Elements and Rest structs
    need an array in every field; the lattice step reads none of these)."""
    return {"edge_indices": wp.empty((0, 2), dtype=wp.int32, device=device),
            "tet_indices": wp.empty((0, 4), dtype=wp.int32, device=device),
            **{k: wp.empty((G, 0), dtype=scalar, device=device)
               for k in ("edge_rest_voigt_length", "tet_rest_volume", "tet_rest_grad")}}


def _index_upload(lat: Lattice, kind: str, device) -> wp.array:
    """[E, 2] or [T, 4] int32 the edge or tet indices on ``device``, made (a :class:`~.builder.BoxLattice`) and
    uploaded ``memory.REST_CHUNK`` elements at a time."""
    from .memory import REST_CHUNK

    n, width, part = ((lat.edge_count, 2, lat.edge_chunk) if kind == "edges" else (lat.tet_count, 4, lat.tet_chunk))
    out = wp.empty((n, width), dtype=wp.int32, device=device)
    for start in range(0, n, REST_CHUNK):
        stop = min(start + REST_CHUNK, n)
        out[start:stop].assign(np.ascontiguousarray(part(start, stop), dtype=np.int32))
    return out


def _rest_chunks(lat: Lattice, rows: list[tuple], scalar, device, kind: str, lumped: wp.array | None = None,
                 points: wp.array | None = None, chunk: int | None = None):
    """Yield ``(start, stop, arrays)``: the rest data of the edges (``kind="edges"``: ([G, n] rest Voigt lengths,))
    or the tets (``"tets"``: ([G, n] signed volumes, [G, n] mean |dV/dx|), their |V| / 4 added into ``lumped``
    [G, N]) ``start:stop`` as host arrays, computed on the device ``chunk`` elements at a time by the kernels of
    kernels/rest.py: element by element the values of one launch over all (the lean build, docs/performance.md)."""
    from .kernels.rest import rest_kernels
    from .memory import REST_CHUNK

    chunk = REST_CHUNK if chunk is None else int(chunk)
    G = len(rows)
    points = _rest_points(lat, rows, scalar, device) if points is None else points
    a0, masses = _row_inputs(lat, rows, scalar, device)
    k_edge, _, k_tet = rest_kernels(scalar)
    if kind == "edges":
        count, part = lat.edge_count, lat.edge_chunk
    elif kind == "tets":
        count, part = lat.tet_count, lat.tet_chunk
        if lumped is None:
            lumped = wp.zeros((G, lat.point_count), dtype=scalar, device=device)
    else:
        raise ValueError(f"kind must be 'edges' or 'tets', got {kind!r}")
    for start in range(0, count, chunk):  # a BoxLattice makes each chunk's indices here (no full host array)
        stop = min(start + chunk, count)
        idx = wp.array(np.ascontiguousarray(part(start, stop), dtype=np.int32), dtype=wp.int32, device=device)
        n = stop - start
        if kind == "edges":
            a0_part = a0 if a0.shape[1] == 1 else wp.array(a0.numpy()[:, start:stop], dtype=scalar, device=device)
            out = wp.empty((G, n), dtype=scalar, device=device)
            wp.launch(k_edge, (G, n), [idx, points, a0_part, out], device=device)
            yield start, stop, (out.numpy(),)
        else:
            vol, grad = wp.empty((G, n), dtype=scalar, device=device), wp.empty((G, n), dtype=scalar, device=device)
            wp.launch(k_tet, (G, n), [idx, points, masses, vol, grad, lumped], device=device)
            yield start, stop, (vol.numpy(), grad.numpy())


def _lean_deviation(lat: Lattice, rows: list[tuple], chunks) -> float:
    """Largest relative difference of an element's rest constant from its class's (``Model.lattice_rest_table``
    on the full arrays), from the edge and tet chunks of :func:`_rest_chunks` as they come."""
    from .kernels.lattice import REST_AXIS, REST_DIAG, REST_TET_G0, REST_TET_V0, cell_rest_constants

    table = np.array([cell_rest_constants(spacing, a0) for spacing, _, _, a0 in rows])
    nx, ny, nz = lat.dims
    n_axis = (nx - 1) * ny * nz + nx * (ny - 1) * nz + nx * ny * (nz - 1)
    worst = 0.0

    def check(values, expected):
        nonlocal worst
        values = np.asarray(values, dtype=np.float64)
        rel = np.abs(values - expected) / np.maximum(np.abs(expected), 1e-300)
        worst = max(worst, float(rel.max()) if rel.size else 0.0)

    for kind, start, stop, arrays in chunks:
        if kind == "edges":
            axis = np.arange(start, stop) < n_axis
            for g in range(len(table)):
                check(arrays[0][g], np.where(axis, table[g, REST_AXIS], table[g, REST_DIAG]))
        else:
            t = np.arange(start, stop)
            cells = t // 5
            cx, cy, cz = cells % (nx - 1), (cells // (nx - 1)) % (ny - 1), cells // ((nx - 1) * (ny - 1))
            col = 5 * ((cx + cy + cz) & 1) + t % 5
            for g in range(len(table)):
                check(arrays[0][g], table[g, REST_TET_V0 + col])
                check(arrays[1][g], table[g, REST_TET_G0 + col])
    return worst


def _rest_state(lat: Lattice, rows: list[tuple], mass_distribution: str, scalar, device, lean: bool = False) -> dict:
    """Topology uploads and the rest state of each geometry row (spacing, centre, mass, a0), computed on device.

    ``lean``: the edges' and tets' rest data are computed chunk by chunk (:func:`_rest_chunks`) and only checked
    against the class constants (``deviation``) and summed into the lumped volumes; their arrays are not kept."""
    from .kernels.rest import rest_kernels

    _, vec3 = types(scalar)
    np_scalar = np.float64 if scalar == wp.float64 else np.float32
    G, N = len(rows), lat.point_count
    E, F, T = lat.edge_count, len(lat.tris), lat.tet_count
    k_edge, k_tri, k_tet = rest_kernels(scalar)
    if lean:
        points = _rest_points(lat, rows, scalar, device)
        lumped = wp.zeros((G, N), dtype=scalar, device=device)
        out = {"tri_indices": wp.array(lat.tris, dtype=wp.int32, device=device),
               "tri_rest_area": wp.empty((G, F), dtype=scalar, device=device),
               "tri_rest_grad": wp.empty((G, F), dtype=scalar, device=device), **_lean_placeholders(G, scalar, device)}
        wp.launch(k_tri, (G, F), [out["tri_indices"], points, out["tri_rest_area"], out["tri_rest_grad"]],
                  device=device)
        # streamed: a chunk's host copy is checked and dropped before the next is computed
        chunks = ((kind, a, b, arrays) for kind in ("edges", "tets")
                  for a, b, arrays in _rest_chunks(lat, rows, scalar, device, kind, lumped=lumped, points=points))
        out["deviation"] = _lean_deviation(lat, rows, chunks)
        del points
    else:
        pts = np.empty((G, N, 3), dtype=np_scalar)
        for g, (spacing, center, _, _) in enumerate(rows):
            pts[g] = world_points(lat, spacing, center)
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
        # [G, 1] (one a0 for every edge) or [G, E] (several objects: each edge its object's); the worlds share the
        # form
        a0, masses = _row_inputs(lat, rows, scalar, device)
        lumped = wp.zeros((G, N), dtype=scalar, device=device)
        wp.launch(k_edge, (G, E), [out["edge_indices"], points, a0, out["edge_rest_voigt_length"]], device=device)
        wp.launch(k_tri, (G, F), [out["tri_indices"], points, out["tri_rest_area"], out["tri_rest_grad"]],
                  device=device)
        wp.launch(k_tet, (G, T), [out["tet_indices"], points, masses, out["tet_rest_volume"], out["tet_rest_grad"],
                                  lumped], device=device)
    ranges = getattr(lat, "object_points", None)
    if ranges is None:  # one object: (total mass, the scene's distribution)
        shares = [[(r[2], mass_distribution)] for r in rows]
        ranges = np.array([0, N])
    else:  # several: (mass, distribution) of each
        shares = [list(r[2]) for r in rows]
    lumped_used = any(d != "equal" for row in shares for _, d in row)
    vol = lumped.numpy().astype(np.float64) if lumped_used else None
    inv_mass = np.empty((G, N))
    for g in range(G):
        for o, (total, distribution) in enumerate(shares[g]):
            a, b = int(ranges[o]), int(ranges[o + 1])
            if distribution == "equal":
                inv_mass[g, a:b] = (b - a) / total
            else:
                inv_mass[g, a:b] = vol[g, a:b].sum() / (vol[g, a:b] * total)
    out["particle_inv_mass"] = wp.array(np.ascontiguousarray(inv_mass, dtype=np_scalar), dtype=scalar, device=device)
    return out


def _feature_maps(lat: Lattice, surf: dict) -> tuple[np.ndarray, np.ndarray]:
    """(tri_sedge [F, 3], point_svert [N]): the surface edge of each triangle side (v_k, v_k+1) and the
    surface-point index of each point (-1 inside), for the nearest-triangle pass (docs/model.md §5.7)."""
    n = lat.point_count
    tris = lat.tris.astype(np.int64)
    sedge = surf["sedge"].astype(np.int64)
    keys = sedge[:, 0] * n + sedge[:, 1]
    order = np.argsort(keys)
    tri_sedge = np.empty(tris.shape, np.int32)
    for k in range(3):
        a, b = tris[:, k], tris[:, (k + 1) % 3]
        side = np.minimum(a, b) * n + np.maximum(a, b)
        tri_sedge[:, k] = order[np.searchsorted(keys[order], side)]
    assert np.all(keys[tri_sedge] == np.sort(np.stack([tris, np.roll(tris, -1, 1)], -1), -1)[..., 0] * n
                  + np.sort(np.stack([tris, np.roll(tris, -1, 1)], -1), -1)[..., 1])
    point_svert = np.full(n, -1, np.int32)
    point_svert[surf["svert"]] = np.arange(len(surf["svert"]), dtype=np.int32)
    return tri_sedge, point_svert


def object_lattice(scene: Scene, device=None, obj=None) -> Lattice:
    """The lattice of a scene's object: the box of ``object.points_per_side``, or ``object.mesh`` voxelised
    (``warp_rheo.shapes``, docs/shapes.md) on ``device`` after its transform; with several ``[[objects]]`` their
    lattices side by side (:func:`combine_lattices`). ``obj``: one object's table (a ``scene.objects`` entry)."""
    if obj is None:
        objects = scene.objects
        if len(objects) > 1:
            return combine_lattices([object_lattice(scene, device, o) for o in objects],
                                    [bool(o.textured) for o in objects])
        obj = objects[0]
    o = obj
    if o.mesh is None:
        return build_lattice(o.points_per_side, o.spacing, o.center)
    dev = "cpu" if device is None else str(wp.get_device(device))
    stat = o.mesh.stat()
    return _mesh_lattice(str(o.mesh), stat.st_mtime_ns, stat.st_size, o.prim, tuple(o.scale), tuple(o.rotate),
                         tuple(o.translate), o.cells, o.spacing, o.snap_surface, dev)


@functools.lru_cache(maxsize=4)
def _mesh_lattice(path, mtime, size, prim, scale, rotate, translate, cells, spacing, snap, device) -> Lattice:
    """A mesh object's lattice, built once per file version and settings (the model, the stability estimate and
    the USD writer ask for the same one)."""
    from .shapes import build_mesh_lattice, load_mesh

    mesh = load_mesh(path, prim=prim or None).transformed(scale=scale, rotate=rotate, translate=translate)
    return build_mesh_lattice(mesh, spacing=None if cells else spacing, cells=cells or None, snap=snap,
                              device=device)


@dataclass
class Objects(Lattice):
    """Several objects' lattices side by side (``[[objects]]``): object o owns points ``object_points[o]:
    object_points[o + 1]`` and surface triangles ``object_tris[o]:object_tris[o + 1]``; edges and tets index the
    union. ``tri_object`` [F] and ``svert`` ownership tell the object-object contact which is whose."""

    object_points: np.ndarray | None = None  # [O + 1] int64
    object_tris: np.ndarray | None = None  # [O + 1] int64
    tri_object: np.ndarray | None = None  # [F] int32
    point_object: np.ndarray | None = None  # [N] int32
    tri_untextured: np.ndarray | None = None  # [F] bool: the object's entry says textured = false
    edge_object: np.ndarray | None = None  # [E] int32
    tet_object: np.ndarray | None = None  # [T] int32
    parts: list | None = None  # the objects' own lattices


def combine_lattices(parts: list[Lattice], textured: list[bool] | None = None) -> Objects:
    """The disjoint union of several lattices (their indices offset), each object's surface closed by itself."""
    offsets = np.cumsum([0] + [p.point_count for p in parts])
    tri_offsets = np.cumsum([0] + [len(p.tris) for p in parts])
    cat = lambda name, shift: np.concatenate([getattr(p, name) + (offsets[i] if shift else 0)  # noqa: E731
                                              for i, p in enumerate(parts)])
    textured = [True] * len(parts) if textured is None else textured
    return Objects(dims=parts[0].dims, spacing=min(p.spacing for p in parts), points=cat("points", False),
                   edges=cat("edges", True).astype(np.int32), tets=cat("tets", True).astype(np.int32),
                   tris=cat("tris", True).astype(np.int32), tri_face=cat("tri_face", False),
                   tri_uv=cat("tri_uv", False), object_points=offsets, object_tris=tri_offsets,
                   tri_object=np.repeat(np.arange(len(parts), dtype=np.int32), np.diff(tri_offsets)),
                   point_object=np.repeat(np.arange(len(parts), dtype=np.int32), np.diff(offsets)),
                   tri_untextured=np.repeat(~np.asarray(textured, dtype=bool), np.diff(tri_offsets)), parts=parts,
                   edge_object=np.repeat(np.arange(len(parts), dtype=np.int32), [len(p.edges) for p in parts]),
                   tet_object=np.repeat(np.arange(len(parts), dtype=np.int32), [len(p.tets) for p in parts]))


def scene_material(x: Scene) -> dict:
    """The world's material constants: ``[material]``, or a single ``[[objects]]`` entry's own over it."""
    m = x.material.as_dict()
    if x._objects is not None and len(x._objects) == 1:
        m.update(x._objects[0]["material"])
    return m


def own_materials(x: Scene) -> bool:
    """Several objects, not all of the world's material: the elements read theirs (``Features.materials``)."""
    objects = x.objects
    if len(objects) < 2:
        return False
    world = scene_material(x)
    return any(any(o.material[k] != world[k] for k in o.material) for o in objects)


def edge_a0(x: Scene, lat: Lattice) -> np.ndarray:
    """[E] the initial Voigt fraction a0 of every edge: its object's (the scene's geometry row's)."""
    return np.broadcast_to(row_edge_a0(_geometry_key(x, lat)[3], lat), (lat.edge_count,))


def _geometry_key(x: Scene, lat: Lattice) -> tuple:
    """(spacing [m], centre [m], mass [kg], a0) of a world's rest state: a box scales and moves with
    ``object.spacing`` and ``object.center``; a mesh object's lattice is where it was built (every world shares it)."""
    objects = x.objects
    if len(objects) > 1:
        return (lat.spacing, None, tuple((o.mass, o.mass_distribution) for o in objects),
                tuple(o.material["a0"] for o in objects))
    o = objects[0]
    a0 = scene_material(x)["a0"]
    if o.mesh is not None:
        return (lat.spacing, None, o.mass, a0)
    return (o.spacing, o.center, o.mass, a0)


def _materials(x: Scene) -> list[dict]:
    return [o.material for o in x.objects] if len(x.objects) > 1 else [scene_material(x)]


def features_of(scenes: list[Scene]) -> Features:
    s = scenes[0]
    precision = {"float32": wp.float32, "float64": wp.float64}[s.simulation.precision]
    any_ = lambda f: any(f(x) for x in scenes)  # noqa: E731
    spheres = int(s.sphere.enabled) + int(s.pointer.enabled)
    return Features(
        scalar=precision,
        edges=any_(lambda x: any(m["kv"] > 0 or m["cv"] > 0 for m in _materials(x))),
        area=any_(lambda x: any(m["k_area"] > 0 for m in _materials(x))),
        volume=any_(lambda x: any(m["k_volume"] > 0 for m in _materials(x))),
        materials=any_(own_materials),
        floor=s.floor.enabled,
        friction=s.floor.enabled and any_(lambda x: x.floor.friction > 0),
        spheres=spheres,
        objects=len(s.objects),
        capsules=any_(lambda x: (x.sphere.enabled and x.sphere.shape == "capsule")
                      or (x.pointer.enabled and x.pointer.shape == "capsule")),
        boxes=any_(lambda x: (x.sphere.enabled and x.sphere.shape == "box")
                   or (x.pointer.enabled and x.pointer.shape == "box")),
        textured=spheres > 0 and (any_(lambda x: x.texture.enabled and (x.texture.use_height or x.texture.use_normal))
                                  or _cut_textured(s)),
        axial=s.material.voigt_damping == "axial",
        force_clamp=s.material.paper_force_clamp,
        gradient=s.material.shape_forces == "gradient",
        end_of_step_edges=s.simulation.edge_state_update == "end_of_step",
        substeps=s.simulation.substeps,
        feature_test=s.contact.feature_test,
        damping_model=s.contact.damping_model,
        textured_contact=s.contact.textured_contact,
        fracture=_fracture_on(s),
        cut_textured=spheres > 0 and _cut_textured(s),
        self_contact=_self_contact(s),
    )


def _cut_textured(scene: Scene) -> bool:
    """The cut faces carry a texture of their own (fracture.cut_height_map or cut_normal_map, docs/cutting.md)."""
    fr = scene.fracture
    return _fracture_on(scene) and (fr.cut_height_map is not None or fr.cut_normal_map is not None)


def _object_textured(scene: Scene) -> bool:
    tex = scene.texture
    return bool(tex.enabled and (tex.use_height or tex.use_normal))


def _fracture_on(scene: Scene) -> bool:
    from .fracture import fracture_enabled

    return fracture_enabled(scene)


def _self_contact(scene: Scene) -> bool:
    from .fracture import self_contact_enabled

    return self_contact_enabled(scene)


def _fracture_initial(scenes: list[Scene], lat: Lattice) -> dict[str, np.ndarray]:
    from .fracture import initial_fracture_state

    return initial_fracture_state(scenes, lat, _fracture_on(scenes[0]))


def _initial_values(scenes: list[Scene], lat: Lattice):
    """The worlds' start: points [W, N, 3], Voigt fractions [W, E], sphere centres and velocities [W, S, 3]."""
    sph = [_sphere_rows(x) for x in scenes]
    W, S = len(scenes), len(sph[0][3])
    q0 = np.stack([world_points(lat, *_geometry_key(x, lat)[:2]) for x in scenes])
    a0 = np.stack([edge_a0(x, lat) for x in scenes])
    sq = np.array([r[1] for r in sph], dtype=np.float64).reshape(W, S, 3)
    sqd = np.array([r[2] for r in sph], dtype=np.float64).reshape(W, S, 3)
    return q0, a0, sq, sqd


def _lean_initial_values(scenes: list[Scene], lat: Lattice, scalar, device):
    """:func:`_initial_values` for the lean box, the points and fractions uploaded: (particle_q [W, N] vec3,
    edge_voigt_fraction [W, E] (each world's one a0), sphere centres, velocities [W, S, 3]) with the same values
    as ``wp.array(q0.astype(...))`` and ``wp.array(a0.astype(...))``, the host holding one world's points in the
    model's precision at a time."""
    _, vec3 = types(scalar)
    np_scalar = np.float64 if scalar == wp.float64 else np.float32
    sph = [_sphere_rows(x) for x in scenes]
    W, S, N, E = len(scenes), len(sph[0][3]), lat.point_count, lat.edge_count
    q0 = wp.empty((W, N), dtype=vec3, device=device)
    a0 = wp.empty((W, E), dtype=scalar, device=device)
    for w, x in enumerate(scenes):
        q0[w].assign(world_points(lat, *_geometry_key(x, lat)[:2], out=np.empty((N, 3), np_scalar)))
        value = row_edge_a0(_geometry_key(x, lat)[3], lat)
        assert value.shape == (1,), "the lean box has one a0 a world"
        a0[w].fill_(float(value.astype(np_scalar)[0]))  # exact: the float32 (or float64) value itself
    sq = np.array([r[1] for r in sph], dtype=np.float64).reshape(W, S, 3)
    sqd = np.array([r[2] for r in sph], dtype=np.float64).reshape(W, S, 3)
    return q0, a0, sq, sqd


def _proximity_count(lat: Lattice, fracture: bool = False, self_contact: bool = False) -> int:
    """Surface points the object-object contact tracks: all of them with several objects, else 1 (unused); with
    fracture every point (the active surface's points change, docs/cutting.md §4); every point with the pieces'
    contact (``self_contact``)."""
    if self_contact:
        return lat.point_count
    if getattr(lat, "point_object", None) is None:
        return 1
    return lat.point_count if fracture else len(surface_adjacency(lat)["svert"])


def initial_state(model: Model) -> dict[str, np.ndarray]:
    """The State every world of ``model`` starts from, on the host (what :func:`build_model` uploads), in the
    shapes of ``State.numpy()``."""
    q0, a0, sq, sqd = _initial_values(model.scenes, model.lattice)
    W, N, S = q0.shape[0], q0.shape[1], sq.shape[1]
    np_scalar = np.float64 if model.scalar == wp.float64 else np.float32
    proximity = _proximity_count(model.lattice, model.features.fracture, model.features.self_contact)
    zeros = lambda *shape: np.zeros(shape, dtype=np_scalar)  # noqa: E731
    return {"particle_q": q0.astype(np_scalar), "particle_qd": zeros(W, N, 3), "particle_f": zeros(W, N, 3),
            "edge_voigt_fraction": a0.astype(np_scalar), "sphere_q": sq.astype(np_scalar),
            "sphere_qd": sqd.astype(np_scalar), "sphere_f": zeros(W, S, 3), "sphere_target_q": sq.astype(np_scalar),
            "sphere_target_qd": zeros(W, S, 3), "sphere_depth_max": zeros(W, S),
            "sphere_nearest_d2": np.full((W, S), NEAREST_NONE_D2, np_scalar),
            "sphere_nearest_tri": np.full((W, S), NEAREST_NONE_TRI, np.int32),
            "sphere_inside": np.zeros((W, S), np.int32),
            "svert_nearest_d2": np.full((W, proximity), NEAREST_NONE_D2, np_scalar),
            "svert_nearest_tri": np.full((W, proximity), NEAREST_NONE_TRI, np.int32),
            "world_step": np.zeros(W, np.int32), "step_now": np.zeros(W, np.int32),
            "fail_step": np.full(W, NO_FAILURE, np.int32), "fail_kind": np.zeros(W, np.int32),
            **{k: (v.astype(np_scalar) if v.dtype.kind == "f" else v)
               for k, v in _fracture_initial(model.scenes, model.lattice).items()}}


def build_model(scenes: Scene | list[Scene], device=None, lean: bool = False) -> tuple[Model, State]:
    """Build the Model and the initial State of one or more worlds (one Scene per world, same structure).

    ``lean``: a box lattice (one object without a mesh, no fracture) keeps only the device arrays the lattice
    step reads (:attr:`Model.lean`; ignored where it does not apply)."""
    scenes = [scenes] if isinstance(scenes, Scene) else list(scenes)
    if not scenes:
        raise SceneError("no worlds to build")
    _structure_check(scenes)
    device = wp.get_device(device)
    from .memory import check_memory, lean_applies

    lean = bool(lean) and lean_applies(scenes[0]) is None

    # before anything is allocated: a lattice that cannot fit is one line with the bytes it needs (a mesh object's
    # voxeliser checks its own lattice, warp_rheo.shapes)
    geometry = {(x.object.spacing, x.object.center, x.object.mass, x.material.a0) for x in scenes}
    if scenes[0].object.mesh is None and len(scenes[0].objects) == 1:
        check_memory(scenes[0], len(scenes), device, worlds_differ=len(geometry) > 1,
                     path="lattice" if lean else None, lean=lean)
    elif len(scenes[0].objects) > 1:  # each box entry as if alone (a mesh entry is checked by its voxeliser)
        from .scene import scene_from_dict

        for o in scenes[0].objects:
            if o.mesh is None:
                check_memory(scene_from_dict({"simulation": {"precision": scenes[0].simulation.precision},
                                              "object": {"points_per_side": list(o.points_per_side)}}),
                             len(scenes), device)
    feat = features_of(scenes)
    scalar = feat.scalar
    vec2, vec3 = types(scalar)
    np_scalar = np.float64 if scalar == wp.float64 else np.float32
    W = len(scenes)
    s0 = scenes[0]
    # the lean box holds no edges or tets on the host (builder.BoxLattice: made a chunk at a time as read)
    lat = build_lattice(s0.objects[0].points_per_side, s0.objects[0].spacing, s0.objects[0].center, lean=True) if lean \
        else object_lattice(s0, device)
    surf = surface_adjacency(lat)

    # per-world geometry: a box lattice only scales and translates with spacing and centre; the rest state of
    # each distinct geometry is computed on the device (one row, broadcast, when every world shares it)
    geom_keys = [_geometry_key(x, lat) for x in scenes]
    rows = [geom_keys[0]] if len(set(geom_keys)) == 1 else geom_keys
    rest = _rest_state(lat, rows, s0.objects[0].mass_distribution, scalar, device, lean=lean)

    arr = {}

    def put(name, value, dtype):
        arr[name] = wp.array(value, dtype=dtype, device=device)

    arr.update({k: rest[k] for k in ("edge_indices", "edge_rest_voigt_length", "tri_indices", "tri_rest_area",
                                     "tri_rest_grad", "tet_indices", "tet_rest_volume", "tet_rest_grad",
                                     "particle_inv_mass")})
    # the object's own texture (a scene's textured kernel may serve only the cut faces' texture, docs/cutting.md §4)
    object_textured = feat.textured and any(_object_textured(x) for x in scenes)
    if object_textured:
        height, normal, tri_uv = texture_atlas(s0, lat)
    else:
        height, normal = np.full((1, 1), 255.0), np.full((1, 1, 3), (128.0, 128.0, 255.0))
        tri_uv = lat.tri_uv
    put("tri_uv", tri_uv.astype(np_scalar), vec2)
    R = roles(scalar)
    world_rows = [_world_param_row(x) for x in scenes]
    wparams = _struct_rows(R.WorldParams, WORLD_PARAM_NAMES,
                           world_rows[:1] if all(r == world_rows[0] for r in world_rows) else world_rows)
    put("world_params", wparams, R.WorldParams)
    for k in ("sedge", "sedge_tris", "svert", "svert_offsets", "svert_tris", "tri_nbr_offsets", "tri_nbr"):
        put(k, surf[k], wp.int32)
    tri_sedge, point_svert = _feature_maps(lat, surf)
    put("tri_sedge", tri_sedge, wp.int32)
    put("point_svert", point_svert, wp.int32)
    faces = set(s0.texture.faces) if object_textured else set()
    from .builder import FACE_NAMES

    textured_ids = [i for i, name in enumerate(FACE_NAMES) if name in faces]
    tri_textured = np.isin(lat.tri_face, textured_ids)
    if getattr(lat, "tri_untextured", None) is not None:
        tri_textured &= ~lat.tri_untextured
    put("tri_textured", tri_textured.astype(np.int32), wp.int32)
    # object-object contact (several [[objects]]): whose each surface triangle and point is
    objects = getattr(lat, "point_object", None)
    put("tri_object", lat.tri_object if objects is not None else np.zeros(1, np.int32), wp.int32)
    put("edge_object", lat.edge_object if objects is not None else np.zeros(1, np.int32), wp.int32)
    put("tet_object", lat.tet_object if objects is not None else np.zeros(1, np.int32), wp.int32)
    mat_rows = [[(o.material["kv"], o.material["cv"], o.material["cd"], o.material["k_area"], o.material["k_volume"])
                 for o in x.objects] if feat.materials else [(0.0,) * 5] for x in scenes]
    mat = _stack([np.array(r, dtype=np.float64) for r in mat_rows])  # [W or 1, O, 5]
    table = np.zeros(mat.shape[:2], dtype=R.MaterialParams.numpy_dtype())
    for j, name in enumerate(("kv", "cv", "cd", "k_area", "k_volume")):
        table[name] = mat[..., j]
    put("material_params", table, R.MaterialParams)
    put("svert_object", objects[surf["svert"]] if objects is not None else np.zeros(1, np.int32), wp.int32)
    put("height_map", height.astype(np_scalar), scalar)
    put("normal_map", normal.astype(np_scalar), vec3)

    sph = [_sphere_rows(x) for x in scenes]
    names = sph[0][3]
    S = len(names)
    K = len(SPHERE_PARAM_NAMES)
    frames_np = None
    if S:
        sparams = _stack([np.stack(r[0]) for r in sph])  # [W or 1, S, K]
        dev_rows = sparams.reshape(-1, K)
        if feat.boxes:  # one row per world and sphere, then each one's box frame row (docs/model.md §5.11b)
            frames_np = _stack([np.stack(r[4]) for r in sph])
            dev_rows = np.concatenate([np.broadcast_to(sparams, (W, S, K)).reshape(-1, K),
                                       np.broadcast_to(frames_np, (W, S, K)).reshape(-1, K)])
        put("sphere_params", _struct_rows(R.SphereParams, SPHERE_PARAM_NAMES, dev_rows), R.SphereParams)
    else:
        sparams = np.zeros((1, 0, K))
        put("sphere_params", _struct_rows(R.SphereParams, SPHERE_PARAM_NAMES, np.zeros((1, K))), R.SphereParams)

    model = Model(device=device, features=feat, worlds=W, lattice=lat, scenes=scenes, dt=s0.dt,
                  sphere_names=names, world_params_np=wparams, sphere_params_np=sparams, geometry_rows=rows,
                  sphere_frames_np=frames_np, lean=lean, lean_deviation=rest.get("deviation"), **arr)
    if feat.fracture:  # the edges' breaking limits, in the Rest struct the edge kernel reads (docs/cutting.md)
        from .fracture import edge_limits

        model.edge_limits = wp.array(edge_limits(model).astype(np_scalar), dtype=wp.types.vector(4, scalar),
                                     device=device)
        model.rest.edge_limits = model.edge_limits
        from .fracture import contact_arrays

        contact_arrays(model)  # the contacts' active surface, the cut faces' images loaded (a bad file: one line)

    N = lat.point_count
    if lean:  # the host holds no [W, N, 3] float64 points nor [W, E] fractions (docs/performance.md, "Memory")
        q0_dev, a0_dev, sq, sqd = _lean_initial_values(scenes, lat, scalar, device)
    else:
        q0, a0, sq, sqd = _initial_values(scenes, lat)
        q0_dev = wp.array(q0.astype(np_scalar), dtype=vec3, device=device)
        a0_dev = wp.array(a0.astype(np_scalar), dtype=scalar, device=device)
    state = State(
        particle_q=q0_dev,
        particle_qd=wp.zeros((W, N), dtype=vec3, device=device),
        particle_f=wp.zeros((W, N), dtype=vec3, device=device),
        edge_voigt_fraction=a0_dev,
        sphere_q=wp.array(sq.astype(np_scalar), dtype=vec3, device=device),
        sphere_qd=wp.array(sqd.astype(np_scalar), dtype=vec3, device=device),
        sphere_f=wp.zeros((W, S), dtype=vec3, device=device),
        sphere_target_q=wp.array(sq.astype(np_scalar), dtype=vec3, device=device),
        sphere_target_qd=wp.zeros((W, S), dtype=vec3, device=device),
        sphere_depth_max=wp.zeros((W, S), dtype=scalar, device=device),
        sphere_nearest_d2=wp.full((W, S), NEAREST_NONE_D2, dtype=scalar, device=device),
        sphere_nearest_tri=wp.full((W, S), NEAREST_NONE_TRI, dtype=wp.int32, device=device),
        sphere_inside=wp.zeros((W, S), dtype=wp.int32, device=device),
        svert_nearest_d2=wp.full((W, _proximity_count(lat, feat.fracture, feat.self_contact)), NEAREST_NONE_D2,
                                 dtype=scalar, device=device),
        svert_nearest_tri=wp.full((W, _proximity_count(lat, feat.fracture, feat.self_contact)), NEAREST_NONE_TRI,
                                  dtype=wp.int32, device=device),
        world_step=wp.zeros(W, dtype=wp.int32, device=device),
        step_now=wp.zeros(W, dtype=wp.int32, device=device),
        fail_step=wp.full(W, NO_FAILURE, dtype=wp.int32, device=device),
        fail_kind=wp.zeros(W, dtype=wp.int32, device=device),
        **{k: wp.array(v.astype(np_scalar) if v.dtype.kind == "f" else v, dtype=vec3 if v.ndim == 3 else
                       (scalar if v.dtype.kind == "f" else wp.int32), device=device)
           for k, v in _fracture_initial(scenes, lat).items()},
    )
    return model, state
