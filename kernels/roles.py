"""Role structs: the arguments of every step kernel, grouped by what they are.

A kernel takes a handful of these (``elements``, ``rest``, ``params``, ``obj``, ``watchdog`` ...) instead of
dozens of arrays by position, and a launch binds them by name (``warp_rheo.launch.bind``). Each struct is small
and holds one role, never the whole model: a kernel's parameter block and its registers stay what its arrays
need (MuJoCo Warp removed its whole-Model struct for exactly that reason).

Shapes: ``W`` worlds, ``G`` geometry rows (``W`` or 1: one row broadcasts to every world), ``N`` points, ``E``
edges, ``F`` surface triangles, ``T`` tets, ``S`` spheres a world. Units are SI. Sections cite docs/model.md.
"""

import functools
from types import SimpleNamespace

import warp as wp

# the fields of WorldParams and SphereParams, in order (host code fills them by name)
WORLD_PARAM_NAMES = ("kv", "cv", "cd", "k_area", "k_volume", "floor_y", "k_floor", "c_floor", "mu_floor",
                     "floor_damping_depth", "k_contact", "c_contact", "contact_damping_depth", "height_scale",
                     "normal_on", "gravity")
SPHERE_PARAM_NAMES = ("radius", "inv_mass", "gravity_on", "k_coupling", "c_coupling", "half_x", "half_y", "half_z")


@functools.cache
def types(scalar):
    """(vec2, vec3) Warp vector types of ``scalar``."""
    return wp.types.vector(2, scalar), wp.types.vector(3, scalar)


@functools.cache
def roles(scalar) -> SimpleNamespace:
    """The role structs of one scalar type (``wp.float32`` or ``wp.float64``)."""
    vec2, vec3 = types(scalar)
    vec4 = wp.types.vector(4, scalar)

    @wp.struct
    class WorldParams:
        """One world's constants (docs/model.md §2-§5): an element of ``Params.world``."""

        kv: scalar  # Voigt spring [N/m]
        cv: scalar  # Voigt damper [N s/m]
        cd: scalar  # series damper [N s/m]
        k_area: scalar  # area preservation [N]
        k_volume: scalar  # volume preservation [N]
        floor_y: scalar  # floor height [m]
        k_floor: scalar  # [N/m]
        c_floor: scalar  # [N s/m]
        mu_floor: scalar  # Coulomb friction of the floor [-]
        floor_damping_depth: scalar  # phi_ref of the floor's Hunt-Crossley damping [m] (docs/model.md §5.8)
        k_contact: scalar  # sphere-object penalty [N/m]
        c_contact: scalar  # [N s/m]
        contact_damping_depth: scalar  # phi_ref of the sphere/pointer contact's Hunt-Crossley damping [m]
        height_scale: scalar  # h_max of the height map [m] (0: no height map)
        normal_on: scalar  # 1 where the normal map tilts the contact normal
        gravity: vec3  # [m/s^2]

    @wp.struct
    class SphereParams:
        """One rigid sphere's constants (the dropped sphere, the haptic proxy): an element of ``Params.sphere``."""

        radius: scalar  # [m]
        inv_mass: scalar  # [1/kg]
        gravity_on: scalar  # 1: gravity acts on it (the proxy hangs on its coupling instead)
        k_coupling: scalar  # virtual coupling to its target [N/m]
        c_coupling: scalar  # [N s/m]
        # a capsule's half axis [m]: its segment runs from centre - half to centre + half (0 0 0: a sphere); a
        # box's half extents along its axes (a box scene's Params.sphere has W * S rows, then a frame row per
        # sphere: u, v and its reach below the centre, kernels/contact.py box_frame_func; the struct stays these
        # eight numbers, which a sphere scene's contact registers depend on); three scalars, not a vec3, so that
        # host code fills the struct from one row of numbers
        half_x: scalar
        half_y: scalar
        half_z: scalar

    @wp.struct
    class MaterialParams:
        """One object's own material (several objects with their own, ``Features.materials``): an element of
        ``Rest.material`` (not of ``Params``, which every contact takes: its registers stay those of a sphere
        scene)."""

        kv: scalar  # [N/m]
        cv: scalar  # [N s/m]
        cd: scalar  # [N s/m]
        k_area: scalar  # [N]
        k_volume: scalar  # [N]

    @wp.struct
    class Params:
        """Per-world constants, [W or 1] (broadcast), and per-sphere ones, [(W or 1) * S]."""

        world: wp.array(dtype=WorldParams)
        sphere: wp.array(dtype=SphereParams)

    @wp.struct
    class Elements:
        """Connectivity shared by every world."""

        edge_indices: wp.array2d(dtype=wp.int32)  # [E, 2]
        tri_indices: wp.array2d(dtype=wp.int32)  # [F, 3] surface triangles, wound outwards
        tet_indices: wp.array2d(dtype=wp.int32)  # [T, 4]
        # the object of each element (several objects with their own materials; else [1] zeros)
        edge_object: wp.array(dtype=wp.int32)  # [E]
        tri_object: wp.array(dtype=wp.int32)  # [F]
        tet_object: wp.array(dtype=wp.int32)  # [T]

    @wp.struct
    class Rest:
        """Rest state of each geometry row, [G, ...]."""

        edge_rest_voigt_length: wp.array2d(dtype=scalar)  # [G, E] L_e = a0 X0 [m]
        tri_rest_area: wp.array2d(dtype=scalar)  # [G, F] A0 [m^2]
        tri_rest_grad: wp.array2d(dtype=scalar)  # [G, F] mean rest |dA/dx_k| [m] (gradient shape forces)
        tet_rest_volume: wp.array2d(dtype=scalar)  # [G, T] signed V0 [m^3]
        tet_rest_grad: wp.array2d(dtype=scalar)  # [G, T] mean rest |dV/dx_k| [m^2]
        particle_inv_mass: wp.array2d(dtype=scalar)  # [G, N] [1/kg]
        # fracture (Features.fracture, docs/cutting.md; unset without): an edge breaks when its length X reaches
        # (long, short) or its series damper's |(1 - a) X - (1 - a0) X0| reaches tol: (long, short, (1 - a0) X0, tol)
        edge_limits: wp.array2d(dtype=vec4)  # [G, E] [m]
        # several objects with their own materials (Features.materials; unset without): each object's, [W or 1, O]
        material: wp.array2d(dtype=MaterialParams)

    @wp.struct
    class Surface:
        """Contact features of the surface and its texture (docs/model.md §5)."""

        tri_uv: wp.array2d(dtype=vec2)  # [F, 3] texture coordinates
        tri_textured: wp.array(dtype=wp.int32)  # [F] 1 where the face carries the texture
        tri_nbr_offsets: wp.array(dtype=wp.int32)  # [F + 1] CSR of lower-index triangles sharing a vertex
        tri_nbr: wp.array(dtype=wp.int32)
        sedge: wp.array2d(dtype=wp.int32)  # [SE, 2] surface edges
        sedge_tris: wp.array2d(dtype=wp.int32)  # [SE, 2] the two triangles sharing each (lower index first)
        tri_sedge: wp.array2d(dtype=wp.int32)  # [F, 3] surface edge of each triangle side (v_k, v_k+1)
        svert: wp.array(dtype=wp.int32)  # [SV] surface points
        svert_offsets: wp.array(dtype=wp.int32)  # [SV + 1] CSR of the triangles around each
        svert_tris: wp.array(dtype=wp.int32)  # (increasing triangle index within each point)
        point_svert: wp.array(dtype=wp.int32)  # [N] surface-point index of each point, -1 inside
        tri_object: wp.array(dtype=wp.int32)  # [F] the object of each triangle (several objects; else [1])
        svert_object: wp.array(dtype=wp.int32)  # [SV] the object of each surface point (else [1])
        height_map: wp.array2d(dtype=scalar)  # [H, W] raw 0..255
        normal_map: wp.array2d(dtype=vec3)  # [H, W] raw RGB 0..255
        # the active surface (Features.fracture, docs/cutting.md §4; unset without): the contacts take every
        # declared tet face (tri_uv, tri_textured, tri_sedge over them, tri_textured 2 on a cut face with the cut
        # texture; tri_nbr unused), every lattice edge (sedge) and every point (svert, its CSR of declared faces)
        face_indices: wp.array2d(dtype=wp.int32)  # [FF, 3] the declared tet faces, wound outward of their first tet
        face_side: wp.array2d(dtype=wp.int32)  # [W, FF] State.face_side: 1 as declared, -1 reversed, 0 off
        edge_face_offsets: wp.array(dtype=wp.int32)  # [E + 1] CSR of the declared faces of each lattice edge
        edge_faces: wp.array(dtype=wp.int32)
        cut_height_map: wp.array2d(dtype=scalar)  # [H, W] fracture.cut_height_map (raw 0..255)
        cut_normal_map: wp.array2d(dtype=vec3)  # [H, W] fracture.cut_normal_map (raw RGB 0..255)
        cut_height_scale: scalar  # h_max of the cut faces' height map [m] (0: none)
        cut_normal_on: scalar  # 1 where the cut normal map tilts a cut face's contact normal

    @wp.struct
    class ObjectState:
        """The object's time-varying state, [W, ...]."""

        particle_q: wp.array2d(dtype=vec3)  # [W, N] [m]
        particle_qd: wp.array2d(dtype=vec3)  # [W, N] [m/s]
        particle_f: wp.array2d(dtype=vec3)  # [W, N] [N] force accumulator, cleared by the point update
        edge_voigt_fraction: wp.array2d(dtype=scalar)  # [W, E] a, the Voigt part's share of the edge
        # fracture and cutting (Features.fracture, docs/cutting.md): 1 while the element acts, 0 once gone; left
        # unset (null) without the feature, whose kernels never read them
        edge_active: wp.array2d(dtype=wp.int32)  # [W, E]
        tri_active: wp.array2d(dtype=wp.int32)  # [W, F] the area term of each surface triangle
        tet_active: wp.array2d(dtype=wp.int32)  # [W, T]
        last_break: wp.array(dtype=wp.int32)  # [W] the step in which an edge last broke (-1: none yet)

    @wp.struct
    class Cutting:
        """Fracture and the blade (Features.fracture, docs/cutting.md): the limits, the tet-face topology of the
        active surface, and the blade's pose."""

        tet_edges: wp.array2d(dtype=wp.int32)  # [T, 6] the edges of each tet
        face_tets: wp.array2d(dtype=wp.int32)  # [FF, 2] the one or two tets of each tet face (-1: none)
        face_tri: wp.array(dtype=wp.int32)  # [FF] the boundary surface triangle of each tet face (-1: interior)
        face_side: wp.array2d(dtype=wp.int32)  # [W, FF] 1: on the active surface, wound as declared; -1: reversed
        blade_mode: wp.array(dtype=wp.int32)  # [1] 0: no blade, 1: scripted ([blade]), 2: set_blade poses, 3: keyed
        blade_set: wp.array2d(dtype=vec3)  # [W, 2] the pose set_blade gave (a, b) [m]
        blade_last: wp.array2d(dtype=vec3)  # [W, 2] the pose at the start of the current step [m]
        blade_used: wp.array2d(dtype=vec3)  # [W, 2] the pose at its end (the next step's blade_last) [m]
        blade_a: vec3  # scripted: end a at t = 0 [m]
        blade_b: vec3  # end b at t = 0 [m]
        blade_velocity: vec3  # [m/s]
        blade_start: scalar  # [s] the blade moves from here ...
        blade_stop: scalar  # [s] ... to here (stop <= start: for ever)
        step_dt: scalar  # [s] one step (all substeps)
        blade_keys: wp.array2d(dtype=scalar)  # [K, 7] a keyed blade's (t, a, b) rows [s, m] (blade_mode 3; else [1, 7])
        cut_energy: wp.array2d(dtype=scalar)  # [W, 2] energy of the elements cut in step n, in slot n % 2 [J]

    @wp.struct
    class Bodies:
        """The rigid spheres' state, [W, S]."""

        sphere_q: wp.array2d(dtype=vec3)  # [m]
        sphere_qd: wp.array2d(dtype=vec3)  # [m/s]
        sphere_f: wp.array2d(dtype=vec3)  # [N] contact force accumulator
        sphere_target_q: wp.array2d(dtype=vec3)  # coupling target (the device pose) [m]
        sphere_target_qd: wp.array2d(dtype=vec3)  # [m/s]
        sphere_depth_max: wp.array2d(dtype=scalar)  # deepest contact penetration so far [m]
        # the nearest-triangle pass of textured_contact = "nearest" (docs/model.md §5.7), reset after each use
        sphere_nearest_d2: wp.array2d(dtype=scalar)  # least |p - q_t|^2 over the surface triangles [m^2]
        sphere_nearest_tri: wp.array2d(dtype=wp.int32)  # the lowest triangle index that has it
        sphere_inside: wp.array2d(dtype=wp.int32)  # 1: the centre is inside the object (by that triangle)

    @wp.struct
    class Proximity:
        """The object-object contact's nearest-triangle pass (several objects; else [W, 1]), reset after each use."""

        svert_nearest_d2: wp.array2d(dtype=scalar)  # [W, SV] least |x - q_t|^2 over the other objects' triangles
        svert_nearest_tri: wp.array2d(dtype=wp.int32)  # [W, SV] the lowest triangle index that has it
        # the pieces' contact (Features.self_contact, kernels/components.py; unset without): the published
        # component label of each point, and whether a world's labelling has two pieces or more
        point_label: wp.array2d(dtype=wp.int32)  # [W, N]
        pieces: wp.array(dtype=wp.int32)  # [W]
        piece_lo: wp.array2d(dtype=vec3)  # [W, N] the box of each piece's surface points, at its label [m]
        piece_hi: wp.array2d(dtype=vec3)  # [W, N]

    @wp.struct
    class Watchdog:
        """Step counters and the failure record (docs/model.md §9)."""

        world_step: wp.array(dtype=wp.int32)  # [W] steps completed
        step_now: wp.array(dtype=wp.int32)  # [W] the count as this step began (fused paths)
        fail_step: wp.array(dtype=wp.int32)  # [W] step that failed, NO_FAILURE if none
        fail_kind: wp.array(dtype=wp.int32)  # [W] FAIL_* of the first element kind that failed
        force_limit: scalar  # [N]
        position_limit: scalar  # [m] a runaway (an overflow guard: the energy check catches bounded explosions)
        velocity_limit: scalar  # [m/s] a runaway

    @wp.struct
    class Record:
        """The sphere history a run records after every step."""

        origin: wp.array(dtype=wp.int32)  # [W] world_step when the recording began
        history_q: wp.array3d(dtype=vec3)  # [steps + 1, W, S] [m]
        history_qd: wp.array3d(dtype=vec3)  # [m/s]

    @wp.struct
    class Counts:
        """The items one launch takes per world (0 where a launch leaves a kind to another)."""

        edges: int
        tris: int
        tets: int
        faces: int  # contact features of each sphere: faces, surface edges, surface points
        sedges: int
        sverts: int

    @wp.struct
    class Grid:
        """The box lattice of the lattice path (kernels/lattice.py)."""

        nx: int
        ny: int
        nz: int
        row_width: int  # columns of one parity in a row, ceil(nx / 2)
        segment: int  # cells along z one thread walks
        rest: wp.array2d(dtype=scalar)  # [G, REST_COUNT] rest constant of each element class
        cell_forces: wp.array3d(dtype=vec3)  # [W, 4, nz ny 2 row_width] a column's forces on its layer-z corners
        segment_forces: wp.array3d(dtype=vec3)  # [W, 4, segments ny 2 row_width] on a segment's top layer
        # a cell-masked lattice (a mesh object; unset for the box): kernels/lattice.py mask_tables
        grid_point: wp.array(dtype=wp.int32)  # [nx ny nz] compact point of each grid point, -1 absent
        point_grid: wp.array(dtype=wp.int32)  # [N] grid point of each point
        segments: wp.array(dtype=wp.int32)  # [A] the active column segments, (k ny + y) nx + x
        columns: wp.array2d(dtype=wp.int32)  # [2, nx ny] each column's first owner cell and one past its last
        cell_table: wp.array2d(dtype=wp.int32)  # [8, segment A] each cell slot: edge ids, active cell, regular
        edge_rest: wp.array2d(dtype=scalar)  # [G, E] Rest.edge_rest_voigt_length
        tet_rest_volume: wp.array2d(dtype=scalar)  # [G, T] Rest.tet_rest_volume
        tet_rest_grad: wp.array2d(dtype=scalar)  # [G, T] Rest.tet_rest_grad

    @wp.struct
    class RkState:
        """Start-of-step state and running sums of the explicit Runge-Kutta step, shaped like the state."""

        particle_q0: wp.array2d(dtype=vec3)
        particle_qd0: wp.array2d(dtype=vec3)
        acc_q: wp.array2d(dtype=vec3)
        acc_qd: wp.array2d(dtype=vec3)
        edge_stage_fraction: wp.array2d(dtype=scalar)  # a_i, the value this stage's forces were computed with
        edge_fraction0: wp.array2d(dtype=scalar)
        acc_a: wp.array2d(dtype=scalar)
        sphere_q0: wp.array2d(dtype=vec3)
        sphere_qd0: wp.array2d(dtype=vec3)
        acc_sq: wp.array2d(dtype=vec3)
        acc_sqd: wp.array2d(dtype=vec3)

    return SimpleNamespace(WorldParams=WorldParams, SphereParams=SphereParams, MaterialParams=MaterialParams,
                           Params=Params, Elements=Elements, Rest=Rest, Surface=Surface, ObjectState=ObjectState,
                           Cutting=Cutting, Bodies=Bodies, Proximity=Proximity, Watchdog=Watchdog,
                           Record=Record, Counts=Counts, Grid=Grid, RkState=RkState)


# fields a role struct may leave unset (null): those only a feature's kernels read (Features.fracture: the active
# flags and limits; Features.materials: the per-object materials and the elements' objects; the Grid of the box
# lattice: the cell-masked lattice's tables)
OPTIONAL_FIELDS = {"ObjectState": ("edge_active", "tri_active", "tet_active", "last_break"),
                   "Proximity": ("point_label", "pieces", "piece_lo", "piece_hi"),
                   "Rest": ("edge_limits", "material"), "Elements": ("edge_object", "tri_object", "tet_object"),
                   "Surface": ("face_indices", "face_side", "edge_face_offsets", "edge_faces", "cut_height_map",
                               "cut_normal_map", "cut_height_scale", "cut_normal_on"),
                   "Grid": ("grid_point", "point_grid", "segments", "columns", "cell_table", "edge_rest",
                            "tet_rest_volume", "tet_rest_grad")}


def fill(struct, **fields):
    """A role struct instance with its fields set by name (every field must be given but ``OPTIONAL_FIELDS``)."""
    inst = struct()
    optional = {f for name, names in OPTIONAL_FIELDS.items() if struct.key.endswith(name) for f in names}
    missing = set(struct.vars) - set(fields) - optional
    if missing:
        raise TypeError(f"{struct.key}: fields not given: {', '.join(sorted(missing))}")
    for k, v in fields.items():
        if k not in struct.vars:
            raise TypeError(f"{struct.key} has no field {k!r}")
        setattr(inst, k, v)
    return inst
