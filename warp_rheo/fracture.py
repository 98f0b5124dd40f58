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
           "cutting_struct", "fracture_launches", "active_surface", "components"]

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


def initial_fracture_state(scenes, lat, on: bool) -> dict[str, np.ndarray]:
    """The fracture arrays of State at the start (every element active; [1, 1] placeholders without fracture)."""
    W = len(scenes)
    if not on:
        one = np.ones((1, 1), np.int32)
        return {"edge_active": one, "tri_active": one.copy(), "tet_active": one.copy(),
                "face_side": np.zeros((1, 1), np.int32), "last_break": np.full(1, -1, np.int32),
                "blade_mode": np.zeros(1, np.int32), "blade_set": np.zeros((1, 2, 3)),
                "blade_last": np.zeros((1, 2, 3)), "blade_used": np.zeros((1, 2, 3)), "cut_energy": np.zeros((1, 2))}
    top = topology(lat)
    side = (top["face_tets"][:, 1] < 0).astype(np.int32)  # every tet active: the boundary faces, as declared
    pose = np.stack([np.stack(blade_pose(s, 0.0)) for s in scenes])
    return {"edge_active": np.ones((W, len(lat.edges)), np.int32), "tri_active": np.ones((W, len(lat.tris)), np.int32),
            "tet_active": np.ones((W, len(lat.tets)), np.int32), "face_side": np.repeat(side[None], W, 0),
            "last_break": np.full(W, -1, np.int32), "blade_mode": np.array([blade_mode(scenes[0])], np.int32),
            "blade_set": pose.copy(), "blade_last": pose.copy(), "blade_used": pose, "cut_energy": np.zeros((W, 2))}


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


def fracture_launches(sim, env, serial: bool) -> list:
    """The fracture pass at the start of a step (kernels/fracture.py): nothing without ``Features.fracture``;
    ``serial`` (the CPU): one launch, a thread a world."""
    m = sim.model
    if not m.features.fracture:
        return []
    from .kernels.fracture import fracture_kernels

    env = {**env, "cutting": cutting_struct(m, sim.state)}
    W = m.worlds
    materials = bool(m.features.materials)
    if serial:
        (k,) = fracture_kernels(m.scalar, serial=True, materials=materials)
        return [launch("fracture_step", k, (W,), env)]
    kt, kb = fracture_kernels(m.scalar, materials=materials)
    FF = len(topology(m.lattice)["faces"])
    out = [launch("break_tets", kt, (W, len(m.lattice.tets) + FF), env)]
    if m.scene.blade.enabled:
        out.append(launch("blade_edges", kb, (W, len(m.lattice.edges)), env))
    return out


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
