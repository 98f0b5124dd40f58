"""Fracture and cutting on the host (issue 21, docs/cutting.md): the tet-face topology, the initial flags, the
``Cutting`` role struct, the step's fracture launches and the active surface.

The device side is kernels/fracture.py. Nothing here runs inside a step: the flags are state arrays allocated
once (``State.edge_active`` ...), flipped by the kernels, never reallocated.
"""

from __future__ import annotations

import numpy as np

from ._warp import wp
from .kernels.roles import fill, roles, types
from .launch import launch

__all__ = ["tet_faces", "tet_edges", "fracture_enabled", "blade_mode", "blade_pose", "initial_fracture_state",
           "cutting_struct", "fracture_launches", "active_surface", "components", "contact_surface",
           "self_contact_enabled", "least_index_labels", "initial_labels", "components_of", "label_launches",
           "contact_sizes", "cut_face_uv", "declared_face_uv", "surface_topology_arrays"]

# the faces of a tet (a, b, c, d), each with its opposite vertex (MODEL.md's order)
_TET_FACES = (((1, 2, 3), 0), ((0, 2, 3), 1), ((0, 1, 3), 2), ((0, 1, 2), 3))
_TET_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def fracture_enabled(scene) -> bool:
    return bool(scene.fracture.enabled or scene.blade.enabled)


def blade_mode(scene) -> int:
    from .kernels.fracture import BLADE_KEYED, BLADE_NONE, BLADE_SCRIPTED

    if not scene.blade.enabled:
        return BLADE_NONE
    return BLADE_KEYED if scene.blade.keys else BLADE_SCRIPTED


def blade_key_rows(scene) -> np.ndarray:
    """[K, 7] a keyed blade's rows (t, ax, ay, az, bx, by, bz); one row of zeros for another blade."""
    keys = scene.blade.keys
    return np.array(keys, dtype=np.float64) if keys else np.zeros((1, 7))


def keyed_pose(keys: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """A keyed blade's ends at time t: the first key's before it, the last's after it, linear in between (the
    kernels' rule: kernels/fracture.py ``blade_pose``)."""
    if t <= keys[0, 0]:
        row = keys[0, 1:]
    elif t >= keys[-1, 0]:
        row = keys[-1, 1:]
    else:
        k = int(np.searchsorted(keys[:, 0], t, side="right")) - 1
        s = (t - keys[k, 0]) / (keys[k + 1, 0] - keys[k, 0])
        row = keys[k, 1:] + s * (keys[k + 1, 1:] - keys[k, 1:])
    return row[:3].copy(), row[3:].copy()


def blade_pose(scene, t: float) -> tuple[np.ndarray, np.ndarray]:
    """The scripted or keyed blade's ends (a, b) [m] at time t [s] (the kernels' rule: kernels/fracture.py)."""
    bl = scene.blade
    if bl.keys:
        return keyed_pose(blade_key_rows(scene), t)
    tau = max(t - bl.start, 0.0)
    if bl.stop > bl.start:
        tau = min(tau, bl.stop - bl.start)
    shift = np.asarray(bl.velocity, dtype=np.float64) * tau
    return np.asarray(bl.a, dtype=np.float64) + shift, np.asarray(bl.b, dtype=np.float64) + shift


def tet_edges(tets: np.ndarray, edges: np.ndarray, n: int) -> np.ndarray:
    """[T, 6] the edge index of each vertex pair of each tet."""
    keys = np.minimum(edges[:, 0], edges[:, 1]).astype(np.int64) * n + np.maximum(edges[:, 0], edges[:, 1])
    order = np.argsort(keys)
    t = tets.astype(np.int64)
    out = np.empty((len(tets), 6), np.int32)
    for k, (i, j) in enumerate(_TET_PAIRS):
        key = np.minimum(t[:, i], t[:, j]) * n + np.maximum(t[:, i], t[:, j])
        pos = order[np.searchsorted(keys[order], key)]
        assert np.all(keys[pos] == key), "a tet edge missing from the edge list"
        out[:, k] = pos
    return out


def tet_faces(points: np.ndarray, tets: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every tet face once: (faces [FF, 3] wound outward of their first tet, face_tets [FF, 2] (-1: a boundary
    face's missing second tet), face_tri [FF] the boundary triangle of each face in ``tris`` (-1: interior))."""
    n = len(points)
    t = tets.astype(np.int64)
    tri = np.concatenate([t[:, list(f)] for f, _ in _TET_FACES])  # [4T, 3], face k of every tet, then k + 1 ...
    opp = np.concatenate([t[:, o] for _, o in _TET_FACES])
    owner = np.tile(np.arange(len(t)), 4)
    # a face's first tet: the lower tet index (then the lower face slot)
    order = np.lexsort((np.repeat(np.arange(4), len(t)), owner))
    tri, opp, owner = tri[order], opp[order], owner[order]
    s = np.sort(tri, axis=1)
    key = (s[:, 0] * n + s[:, 1]) * n + s[:, 2]
    uniq, first, inverse, count = np.unique(key, return_index=True, return_inverse=True, return_counts=True)
    assert count.max() <= 2, "a tet face shared by more than two tets"
    faces = tri[first].copy()
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), points[opp[first]] - a) > 0.0
    faces[inward] = faces[inward][:, [0, 2, 1]]  # the normal points away from the first tet's opposite vertex
    face_tets = np.full((len(uniq), 2), -1, np.int64)
    face_tets[:, 0] = owner[first]
    second = np.ones(len(key), bool)
    second[first] = False
    face_tets[inverse[second], 1] = owner[second]
    ts = np.sort(tris.astype(np.int64), axis=1)
    tkey = (ts[:, 0] * n + ts[:, 1]) * n + ts[:, 2]
    pos = np.searchsorted(uniq, tkey)
    assert np.all(uniq[pos] == tkey), "a surface triangle is no tet face"
    face_tri = np.full(len(uniq), -1, np.int64)
    face_tri[pos] = np.arange(len(tris))
    return faces.astype(np.int32), face_tets.astype(np.int32), face_tri.astype(np.int32)


def topology(lat) -> dict:
    """The fracture topology of a lattice, cached on it."""
    cached = getattr(lat, "_fracture_topology", None)
    if cached is None:
        faces, face_tets, face_tri = tet_faces(lat.points, lat.tets, lat.tris)
        cached = {"tet_edges": tet_edges(lat.tets, lat.edges, lat.point_count), "faces": faces,
                  "face_tets": face_tets, "face_tri": face_tri}
        lat._fracture_topology = cached
    return cached


def self_contact_enabled(scene) -> bool:
    """The pieces of one object contact each other (``fracture.self_contact``, with fracture or a blade)."""
    return fracture_enabled(scene) and bool(scene.fracture.self_contact)


def initial_fracture_state(scenes, lat, on: bool) -> dict[str, np.ndarray]:
    """The fracture arrays of State at the start (every element active; [1, 1] placeholders without fracture),
    and the pieces' labelling (``fracture.self_contact``: :func:`initial_labels`; placeholders without)."""
    W = len(scenes)
    labels = initial_labels(lat, W, on and self_contact_enabled(scenes[0]))
    if not on:
        one = np.ones((1, 1), np.int32)
        return {"edge_active": one, "tri_active": one.copy(), "tet_active": one.copy(),
                "face_side": np.zeros((1, 1), np.int32), "last_break": np.full(1, -1, np.int32),
                "blade_mode": np.zeros(1, np.int32), "blade_set": np.zeros((1, 2, 3)),
                "blade_last": np.zeros((1, 2, 3)), "blade_used": np.zeros((1, 2, 3)), "cut_energy": np.zeros((1, 2)),
                **labels}
    top = topology(lat)
    side = (top["face_tets"][:, 1] < 0).astype(np.int32)  # every tet active: the boundary faces, as declared
    pose = np.stack([np.stack(blade_pose(s, 0.0)) for s in scenes])
    return {"edge_active": np.ones((W, len(lat.edges)), np.int32), "tri_active": np.ones((W, len(lat.tris)), np.int32),
            "tet_active": np.ones((W, len(lat.tets)), np.int32), "face_side": np.repeat(side[None], W, 0),
            "last_break": np.full(W, -1, np.int32), "blade_mode": np.array([blade_mode(scenes[0])], np.int32),
            "blade_set": pose.copy(), "blade_last": pose.copy(), "blade_used": pose, "cut_energy": np.zeros((W, 2)),
            **labels}


def least_index_labels(tets: np.ndarray, active: np.ndarray, n: int) -> np.ndarray:
    """[N] each point's piece (the points a chain of active tets joins) by its least point index; a point in no
    active tet is its own (the labels a complete device labelling publishes, kernels/components.py)."""
    label = np.arange(n)
    t = np.asarray(tets, np.int64)[np.asarray(active, bool)]
    while len(t):
        m = label[t].min(axis=1)
        new = label.copy()
        np.minimum.at(new, t, m[:, None])
        np.minimum.at(new, label[t], m[:, None])
        new = new[new]
        while not np.array_equal(new, new[new]):
            new = new[new]
        if np.array_equal(new, label):
            break
        label = new
    return label.astype(np.int32)


def initial_labels(lat, worlds: int, on: bool) -> dict[str, np.ndarray]:
    """The State arrays of the pieces' labelling (kernels/components.py) at the start: the published labels those of
    the lattice's tets (every one active), nothing in progress; [1, 1] placeholders without ``self_contact``."""
    from .kernels.components import FLAG_COUNT, LABEL_ROUNDS, ROUND_COLUMNS

    W, N = (worlds, lat.point_count) if on else (1, 1)
    label = least_index_labels(lat.tets, np.ones(len(lat.tets), bool), N) if on else np.zeros(1, np.int32)
    used = np.zeros(N, bool)
    if on:
        used[np.asarray(lat.tets).ravel()] = True
    pieces = int(len(np.unique(label[used])) > 1) if on else 0
    FF = len(topology(lat)["faces"]) if on else 1
    return {"point_label": np.repeat(label[None], W, 0).astype(np.int32),
            "label_work": np.repeat(np.arange(N, dtype=np.int32)[None], W, 0),
            "label_hooked": np.repeat(np.arange(N, dtype=np.int32)[None], W, 0),
            "label_flags": np.zeros((W, FLAG_COUNT), np.int32),
            "label_rounds": np.zeros((W, ROUND_COLUMNS * LABEL_ROUNDS), np.int32),
            "pieces": np.full(W, pieces, np.int32), "piece_faces": np.zeros((W, FF), np.int32),
            "piece_face_count": np.zeros(W, np.int32), "piece_roots": np.zeros((W, N), np.int32),
            "piece_root_count": np.zeros(W, np.int32), "piece_listed": np.zeros((W, N), np.int32),
            "piece_lo": np.zeros((W, N, 3)), "piece_hi": np.zeros((W, N, 3)),
            "label_busy_any": np.zeros(1, np.int32), "pieces_any": np.full(1, pieces, np.int32)}


def edge_limits(model) -> np.ndarray:
    """[G, E, 4] (long, short, (1 - a0) X0, tol) of each geometry row's edges: an edge breaks once its length X
    reaches long = (1 + max_strain) X0 or short = (1 - max_strain) X0, or |(1 - a) X - (1 - a0) X0| reaches
    tol = max_plastic X0 (a limit 0: never, docs/cutting.md §2)."""
    from .builder import row_edge_a0, world_points

    lat, fr = model.lattice, model.scene.fracture
    strain = fr.max_strain if fr.enabled else 0.0
    plastic = fr.max_plastic if fr.enabled else 0.0
    rows = []
    for spacing, center, _, a0 in model.geometry_rows:
        p = world_points(lat, spacing, center)
        x0 = np.linalg.norm(p[lat.edges[:, 1]] - p[lat.edges[:, 0]], axis=1)
        never = np.full_like(x0, 1.0e30)
        rows.append(np.stack([(1.0 + strain) * x0 if strain > 0 else never,
                              (1.0 - strain) * x0 if strain > 0 else -never,
                              (1.0 - row_edge_a0(a0, lat)) * x0, plastic * x0 if plastic > 0 else never], axis=1))
    return np.array(rows)


def cutting_struct(model, state):
    """The ``Cutting`` role struct of a Model and State with fracture (None without)."""
    if not model.features.fracture:
        return None
    R = roles(model.scalar)
    _, vec3 = types(model.scalar)
    sc = model.scalar
    lat, dev = model.lattice, model.device
    cache = getattr(model, "_cutting_arrays", None)
    if cache is None:
        top = topology(lat)
        cache = {"tet_edges": wp.array(top["tet_edges"], dtype=wp.int32, device=dev),
                 "face_tets": wp.array(top["face_tets"], dtype=wp.int32, device=dev),
                 "face_tri": wp.array(top["face_tri"], dtype=wp.int32, device=dev),
                 "blade_keys": wp.array(blade_key_rows(model.scene), dtype=sc, device=dev)}
        model._cutting_arrays = cache
    s = model.scene
    return fill(R.Cutting, **cache, face_side=state.face_side, blade_mode=state.blade_mode,
                blade_set=state.blade_set, blade_last=state.blade_last, blade_used=state.blade_used,
                cut_energy=state.cut_energy,
                blade_a=vec3(*s.blade.a), blade_b=vec3(*s.blade.b), blade_velocity=vec3(*s.blade.velocity),
                blade_start=sc(s.blade.start), blade_stop=sc(s.blade.stop), step_dt=sc(model.dt))


def components_of(model, state):
    """The ``Components`` role struct (kernels/components.py) of a State; None without ``Features.self_contact``."""
    if not model.features.self_contact:
        return None
    from .kernels.components import components_struct

    return fill(components_struct(), label=state.point_label, work=state.label_work, hooked=state.label_hooked,
                flags=state.label_flags, rounds=state.label_rounds, pieces=state.pieces, faces=state.piece_faces,
                face_count=state.piece_face_count, roots=state.piece_roots, root_count=state.piece_root_count,
                listed=state.piece_listed, busy_any=state.label_busy_any, pieces_any=state.pieces_any)


def label_launches(sim, env, serial: bool) -> list:
    """The pieces' labelling after the fracture pass (kernels/components.py): nothing without
    ``Features.self_contact``; ``serial`` (the CPU): one launch, a thread a world."""
    m = sim.model
    if not m.features.self_contact:
        return []
    from .kernels.components import LABEL_ROUNDS, label_kernels

    env = {**env, "components": components_of(m, sim.state)}
    W, N, T = m.worlds, m.lattice.point_count, len(m.lattice.tets)
    if serial:
        (k,) = label_kernels(m.scalar, serial=True)
        return [launch("label_step", k, (W,), env)]
    kc, kr, kh, kj, kf = label_kernels(m.scalar)
    out = [launch("label_control", kc, (W,), env), launch("label_reset", kr, (W, N), env)]
    for r in range(LABEL_ROUNDS):
        out += [launch(f"label_hook[{r}]", kh, (W, T), env, label_round=r),
                launch(f"label_jump[{r}]", kj, (W, N), env, label_round=r)]
    for ln in out[1:]:  # the reset and the rounds act only where a world labels this step (a captured graph skips
        ln.when = env["components"].busy_any  # them while none does: warp_rheo/launch.py)
    return out + [launch("label_faces", kf, (W, len(topology(m.lattice)["faces"])), env)]


def fracture_launches(sim, env, serial: bool) -> list:
    """The fracture pass at the start of a step (kernels/fracture.py), then the pieces' labelling
    (:func:`label_launches`): nothing without ``Features.fracture``; ``serial`` (the CPU): one launch (each), a
    thread a world."""
    m = sim.model
    if not m.features.fracture:
        return []
    from .kernels.fracture import fracture_kernels

    env = {**env, "cutting": cutting_struct(m, sim.state)}
    W = m.worlds
    materials = bool(m.features.materials)
    if serial:
        (k,) = fracture_kernels(m.scalar, serial=True, materials=materials)
        return [launch("fracture_step", k, (W,), env)] + label_launches(sim, env, serial)
    kt, kb = fracture_kernels(m.scalar, materials=materials)
    FF = len(topology(m.lattice)["faces"])
    out = [launch("break_tets", kt, (W, len(m.lattice.tets) + FF), env)]
    if m.scene.blade.enabled:
        out.append(launch("blade_edges", kb, (W, len(m.lattice.edges)), env))
    return out + label_launches(sim, env, serial)


def active_surface(sim, world: int = 0) -> np.ndarray:
    """[K, 3] the active surface's triangles of one world, wound outward (the boundary without fracture)."""
    lat = sim.model.lattice
    if not sim.model.features.fracture:
        return np.asarray(lat.tris, np.int64)
    faces = topology(lat)["faces"].astype(np.int64)
    side = sim.state.face_side.numpy()[world]
    out = faces[side != 0].copy()
    flip = side[side != 0] < 0
    out[flip] = out[flip][:, [0, 2, 1]]
    return out


def components(tets: np.ndarray, active: np.ndarray, n: int) -> np.ndarray:
    """[N] the connected component of each point through the active tets (-1: in no active tet)."""
    parent = np.arange(n)

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for t in tets[active.astype(bool)]:
        r = find(int(t[0]))
        for v in t[1:]:
            rv = find(int(v))
            if rv != r:
                parent[rv] = r
    used = np.zeros(n, bool)
    used[tets[active.astype(bool)].ravel()] = True
    roots = np.array([find(i) for i in range(n)])
    labels = np.full(n, -1)
    _, inv = np.unique(roots[used], return_inverse=True)
    labels[used] = inv
    return labels


# ---- the active surface for the contacts (docs/cutting.md §4) -------------------------------------------------
_CUT_UV_AXES = {0: (2, 1), 1: (0, 2), 2: (0, 1)}  # a cut face's (u, v) rest axes by its normal's dominant axis


def _csr(keys: np.ndarray, values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(offsets [n + 1], values sorted by key then value) of a key -> values relation."""
    order = np.lexsort((values, keys))
    offsets = np.zeros(n + 1, np.int64)
    np.add.at(offsets, keys + 1, 1)
    return np.cumsum(offsets).astype(np.int32), values[order].astype(np.int32)


def cut_face_uv(points: np.ndarray, faces: np.ndarray, point_object: np.ndarray | None = None) -> np.ndarray:
    """[FF, 3, 2] the box (triplanar) projection of each face's rest corners: the two rest coordinates across the
    dominant axis of its rest normal (x: (z, y), y: (x, z), z: (x, y); the first of equal ones), each scaled to
    0..1 over its object's rest bounding box (docs/cutting.md §4)."""
    p = np.asarray(points, np.float64)
    a, b, c = p[faces[:, 0]], p[faces[:, 1]], p[faces[:, 2]]
    n = np.abs(np.cross(b - a, c - a))
    axis = np.argmax(n >= n.max(axis=1, keepdims=True) * (1.0 - 1e-9), axis=1)
    obj = np.zeros(len(p), np.int64) if point_object is None else np.asarray(point_object, np.int64)
    lo = np.stack([p[obj == o].min(0) for o in range(obj.max() + 1)])
    hi = np.stack([p[obj == o].max(0) for o in range(obj.max() + 1)])
    size = np.where(hi - lo > 0.0, hi - lo, 1.0)
    uv = np.empty((len(faces), 3, 2))
    for k, (ua, va) in _CUT_UV_AXES.items():
        sel = axis == k
        for j in range(3):
            q = p[faces[sel, j]]
            o = obj[faces[sel, j]]
            uv[sel, j, 0] = (q[:, ua] - lo[o, ua]) / size[o, ua]
            uv[sel, j, 1] = (q[:, va] - lo[o, va]) / size[o, va]
    return uv


def declared_face_uv(lat, tri_uv: np.ndarray | None = None) -> np.ndarray:
    """[FF, 3, 2] the uv of every declared face at its corners: a boundary face its triangle's (permuted to the
    face's corner order), a cut face the box projection of its rest corners (:func:`cut_face_uv`)."""
    top = topology(lat)
    faces, face_tri = top["faces"].astype(np.int64), top["face_tri"]
    tri_uv = np.asarray(lat.tri_uv if tri_uv is None else tri_uv)
    uv = cut_face_uv(lat.points, faces, getattr(lat, "point_object", None))
    tris = np.asarray(lat.tris, np.int64)
    b = np.flatnonzero(face_tri >= 0)
    corner = np.argmax(tris[face_tri[b]][:, None, :] == faces[b][:, :, None], axis=2)  # [B, 3]: the tri's corner
    uv[b] = np.take_along_axis(tri_uv[face_tri[b]], corner[:, :, None], axis=1)
    return uv


def surface_topology_arrays(lat, tri_uv: np.ndarray, tri_textured: np.ndarray, cut_textured: bool) -> dict:
    """The host arrays of the contacts' active surface (cached on the lattice per texture flags): the declared faces,
    their uv (a boundary face its triangle's, permuted to the face's corner order; a cut face the box projection),
    tri_textured (a boundary face its triangle's; a cut face 2 with the cut texture, else 0), the lattice edge of
    each face side (tri_sedge), and the faces of each lattice edge and of each point (CSR, increasing: the face
    contact's coincidence rule walks its corners' faces, no list of neighbours per face)."""
    top = topology(lat)
    faces, face_tri = top["faces"].astype(np.int64), top["face_tri"]
    FF, N, E = len(faces), lat.point_count, len(lat.edges)
    boundary = face_tri >= 0
    uv = declared_face_uv(lat, tri_uv)
    textured = np.where(boundary, np.asarray(tri_textured)[np.maximum(face_tri, 0)], 2 if cut_textured else 0)
    # the faces of each point and each edge
    pf_keys = faces.ravel()
    pf_vals = np.repeat(np.arange(FF), 3)
    svert_offsets, svert_tris = _csr(pf_keys, pf_vals, N)
    e = np.asarray(lat.edges, np.int64)
    ekey = np.minimum(e[:, 0], e[:, 1]) * N + np.maximum(e[:, 0], e[:, 1])
    order = np.argsort(ekey)
    tri_sedge = np.empty((FF, 3), np.int64)
    for k in range(3):
        i, j = faces[:, k], faces[:, (k + 1) % 3]
        key = np.minimum(i, j) * N + np.maximum(i, j)
        pos = order[np.searchsorted(ekey[order], key)]
        assert np.all(ekey[pos] == key), "a tet face side missing from the edge list"
        tri_sedge[:, k] = pos
    edge_face_offsets, edge_faces = _csr(tri_sedge.ravel(), np.repeat(np.arange(FF), 3), E)
    return {"faces": faces.astype(np.int32), "tri_uv": uv, "tri_textured": textured.astype(np.int32),
            "svert_offsets": svert_offsets, "svert_tris": svert_tris, "tri_sedge": tri_sedge.astype(np.int32),
            "edge_face_offsets": edge_face_offsets, "edge_faces": edge_faces}


def contact_sizes(model) -> tuple[int, int, int]:
    """(declared faces, lattice edges, points): what the contacts run over with fracture."""
    lat = model.lattice
    return len(topology(lat)["faces"]), len(lat.edges), lat.point_count


def _cut_images(scene, scalar_np):
    """The cut faces' height and normal maps (placeholders where not given) and (height scale, normal on)."""
    from .textures import load_height_map, load_normal_map

    fr = scene.fracture
    height = load_height_map(fr.cut_height_map) if fr.cut_height_map is not None else np.full((1, 1), 255, np.uint8)
    normal = (load_normal_map(fr.cut_normal_map) if fr.cut_normal_map is not None
              else np.full((1, 1, 3), (128, 128, 255), np.uint8))
    scale = float(fr.cut_height_scale) if fr.cut_height_map is not None else 0.0
    return height.astype(scalar_np), normal.astype(scalar_np), scale, 1.0 if fr.cut_normal_map is not None else 0.0


def cut_textured(scene) -> bool:
    fr = scene.fracture
    return fracture_enabled(scene) and (fr.cut_height_map is not None or fr.cut_normal_map is not None)


def contact_arrays(model) -> dict:
    """The device arrays of the contacts' active surface, built once per Model (cut images loaded here: a bad
    file is one line, TextureError)."""
    cache = getattr(model, "_contact_surface_arrays", None)
    if cache is not None:
        return cache
    lat, dev, sc = model.lattice, model.device, model.scalar
    vec2, vec3 = types(sc)
    np_sc = np.float64 if sc == wp.float64 else np.float32
    # the boundary faces' uv as the kernels have them (objects with their own images: the atlas uv)
    host = surface_topology_arrays(lat, model.tri_uv.numpy().astype(np.float64), model.tri_textured.numpy(),
                                   model.features.cut_textured)
    top = topology(lat)
    po = getattr(lat, "point_object", None)
    tet_object = getattr(lat, "tet_object", None)
    height, normal, scale, normal_on = _cut_images(model.scene, np_sc)

    def arr(v, dtype):
        return wp.array(v, dtype=dtype, device=dev)

    N = lat.point_count
    cache = {
        "face_indices": arr(host["faces"], wp.int32), "tri_uv": arr(host["tri_uv"].astype(np_sc), vec2),
        "tri_textured": arr(host["tri_textured"], wp.int32),
        "tri_nbr_offsets": arr(np.zeros(len(host["faces"]) + 1, np.int32), wp.int32),  # unused (the points' CSR)
        "tri_nbr": arr(np.zeros(1, np.int32), wp.int32),
        "sedge": arr(np.asarray(lat.edges, np.int32), wp.int32),
        "sedge_tris": arr(np.zeros((1, 2), np.int32), wp.int32),
        "tri_sedge": arr(host["tri_sedge"], wp.int32), "svert": arr(np.arange(N, dtype=np.int32), wp.int32),
        "svert_offsets": arr(host["svert_offsets"], wp.int32), "svert_tris": arr(host["svert_tris"], wp.int32),
        "point_svert": arr(np.arange(N, dtype=np.int32), wp.int32),
        "edge_face_offsets": arr(host["edge_face_offsets"], wp.int32), "edge_faces": arr(host["edge_faces"], wp.int32),
        "tri_object": arr(np.asarray(tet_object)[top["face_tets"][:, 0]].astype(np.int32) if po is not None
                          else np.zeros(1, np.int32), wp.int32),
        "svert_object": arr(np.asarray(po, np.int32) if po is not None else np.zeros(1, np.int32), wp.int32),
        "cut_height_map": arr(height, sc), "cut_normal_map": arr(normal, vec3),
        "cut_height_scale": sc(scale), "cut_normal_on": sc(normal_on),
    }
    model._contact_surface_arrays = cache
    return cache


def contact_surface(model, state):
    """The ``Surface`` role struct the contacts take: the Model's (the original boundary) without fracture; with it
    the active surface over every declared tet face, lattice edge and point, reading ``state.face_side``."""
    if not model.features.fracture:
        return model.surface
    R = roles(model.scalar)
    return fill(R.Surface, **contact_arrays(model), face_side=state.face_side, height_map=model.height_map,
                normal_map=model.normal_map)
