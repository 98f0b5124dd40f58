"""Fracture and cutting (docs/cutting.md): the pass that runs at the start of a step, before any force.

An edge breaks (``obj.edge_active`` 0, for ever) in two places, both reading the start-of-step state:

- in the edge kernel (kernels/edges.py, ``Features.fracture``), before it acts, when its length reaches its strain
  limits or its series damper's permanent elongation reaches its limit (``rest.edge_limits``);
- here, in ``blade_edges`` (a thread per (world, edge)), when it crosses the quad the blade sweeps during the step.

Either records the step in ``obj.last_break``. At the start of the next step, ``break_tets`` (a thread per (world,
tet), then one per (world, tet face)) removes the tets with a broken edge (``obj.tet_active`` 0) and recomputes the
active surface:
a tet face is on it iff exactly one of its (at most two) tets is active, wound outward from that tet
(``cutting.face_side``); a boundary triangle keeps its area term while its tet is active (``obj.tri_active``).
Both only run in a world where an edge broke in the step before. So an edge that breaks in step n acts no more
from step n; its tets and the surface follow from step n + 1 (in the same step no launch could order the element
forces reading the flags after every edge set its own: the fused launch computes them all at once).

On a GPU two launches (``blade_edges`` only in a scene with a ``[blade]``); on the CPU one, a thread a world
(``serial``).
"""
import functools

import warp as wp

from .common import NO_FAILURE, helpers, types
from .roles import roles

BLADE_NONE = 0
BLADE_SCRIPTED = 1
BLADE_SET = 2
BLADE_KEYED = 3


@functools.cache
def segment_triangle_func(scalar):
    """Whether the segment p-q meets the triangle (a, b, c) (Moller-Trumbore, both sides; a degenerate or a
    coplanar triangle meets nothing)."""
    _, vec3 = types(scalar)

    @wp.func
    def segment_meets_triangle(p: vec3, q: vec3, a: vec3, b: vec3, c: vec3) -> bool:
        e1 = b - a
        e2 = c - a
        d = q - p
        h = wp.cross(d, e2)
        det = wp.dot(e1, h)
        scale = wp.length(e1) * wp.length(e2) * wp.length(d)
        if wp.abs(det) <= scalar(1.0e-12) * scale or scale == scalar(0.0):
            return False
        inv = scalar(1.0) / det
        s = p - a
        u = wp.dot(s, h) * inv
        if u < scalar(0.0) or u > scalar(1.0):
            return False
        qv = wp.cross(s, e1)
        v = wp.dot(d, qv) * inv
        if v < scalar(0.0) or u + v > scalar(1.0):
            return False
        t = wp.dot(e2, qv) * inv
        return t >= scalar(0.0) and t <= scalar(1.0)

    return segment_meets_triangle


@functools.cache
def blade_pose_func(scalar):
    """The blade's pose (a, b) at the end of world w's current step: the scripted motion at (step + 1) dt, or
    the last ``set_blade`` pose."""
    _, vec3 = types(scalar)
    R = roles(scalar)

    @wp.func
    def key_row(keys: wp.array2d(dtype=scalar), k: int, c: int):
        return vec3(keys[k, c], keys[k, c + 1], keys[k, c + 2])

    @wp.func
    def keyed_pose(keys: wp.array2d(dtype=scalar), t: scalar):
        """A keyed blade at time t: its first key before it, its last after it, linear in between."""
        last = keys.shape[0] - 1
        j = int(-1)  # noqa: UP018 (a Warp variable assigned in a loop needs its type)
        for k in range(keys.shape[0]):
            if keys[k, 0] <= t:
                j = k
        if j < 0:
            return key_row(keys, 0, 1), key_row(keys, 0, 4)
        if j == last:
            return key_row(keys, last, 1), key_row(keys, last, 4)
        s = (t - keys[j, 0]) / (keys[j + 1, 0] - keys[j, 0])
        a = key_row(keys, j, 1)
        b = key_row(keys, j, 4)
        return a + s * (key_row(keys, j + 1, 1) - a), b + s * (key_row(keys, j + 1, 4) - b)

    @wp.func
    def blade_pose(cutting: R.Cutting, watchdog: R.Watchdog, w: int):
        if cutting.blade_mode[0] == BLADE_SET:
            return cutting.blade_set[w, 0], cutting.blade_set[w, 1]
        if cutting.blade_mode[0] == BLADE_KEYED:
            return keyed_pose(cutting.blade_keys, scalar(watchdog.world_step[w] + 1) * cutting.step_dt)
        t = scalar(watchdog.world_step[w] + 1) * cutting.step_dt - cutting.blade_start
        t = wp.max(t, scalar(0.0))
        if cutting.blade_stop > cutting.blade_start:
            t = wp.min(t, cutting.blade_stop - cutting.blade_start)
        shift = cutting.blade_velocity * t
        return cutting.blade_a + shift, cutting.blade_b + shift

    return blade_pose


@functools.cache
def cut_energy_funcs(scalar, materials: bool = False):
    """The energy an element holds as it is cut (docs/cutting.md §7): an edge's Voigt spring
    ``kv (a X - L)^2 / 2``, a tet's volume term ``k_volume (V - V0)^2 / (2 |V0| g0)``, a surface triangle's area
    term ``k_area (A - A0)^2 / (2 |A0| g0)`` (the potentials of warp_rheo/energy.py), each added to the world's
    slot of the step, ``cutting.cut_energy[w, step % 2]`` (the other slot is cleared for the next step)."""
    _, vec3 = types(scalar)
    R = roles(scalar)
    h = helpers(scalar)
    param_row, world_of = h.param_row, h.world_of

    @wp.func
    def add_cut(cutting: R.Cutting, watchdog: R.Watchdog, w: int, e: scalar):
        wp.atomic_add(cutting.cut_energy, w, watchdog.world_step[w] % 2, e)

    @wp.func
    def edge_energy(w: int, e: int, elements: R.Elements, rest: R.Rest, params: R.Params, obj: R.ObjectState):
        kv = world_of(params, w).kv
        if wp.static(materials):
            kv = rest.material[param_row(rest.material, w), elements.edge_object[e]].kv
        x = wp.length(obj.particle_q[w, elements.edge_indices[e, 1]] - obj.particle_q[w, elements.edge_indices[e, 0]])
        rest_length = rest.edge_rest_voigt_length[param_row(rest.edge_rest_voigt_length, w), e]
        d = obj.edge_voigt_fraction[w, e] * x - rest_length
        return scalar(0.5) * kv * d * d

    @wp.func
    def tet_energy(w: int, t: int, elements: R.Elements, rest: R.Rest, params: R.Params, obj: R.ObjectState):
        k = world_of(params, w).k_volume
        if wp.static(materials):
            k = rest.material[param_row(rest.material, w), elements.tet_object[t]].k_volume
        xd = obj.particle_q[w, elements.tet_indices[t, 3]]
        v = wp.dot(obj.particle_q[w, elements.tet_indices[t, 0]] - xd,
                   wp.cross(obj.particle_q[w, elements.tet_indices[t, 1]] - xd,
                            obj.particle_q[w, elements.tet_indices[t, 2]] - xd)) / scalar(6.0)
        v0 = rest.tet_rest_volume[param_row(rest.tet_rest_volume, w), t]
        g0 = rest.tet_rest_grad[param_row(rest.tet_rest_grad, w), t]
        return scalar(0.5) * k * (v - v0) * (v - v0) / (wp.abs(v0) * g0)

    @wp.func
    def tri_energy(w: int, f: int, elements: R.Elements, rest: R.Rest, params: R.Params, obj: R.ObjectState):
        k = world_of(params, w).k_area
        if wp.static(materials):
            k = rest.material[param_row(rest.material, w), elements.tri_object[f]].k_area
        xa = obj.particle_q[w, elements.tri_indices[f, 0]]
        area = scalar(0.5) * wp.length(wp.cross(obj.particle_q[w, elements.tri_indices[f, 1]] - xa,
                                                obj.particle_q[w, elements.tri_indices[f, 2]] - xa))
        a0 = rest.tri_rest_area[param_row(rest.tri_rest_area, w), f]
        g0 = rest.tri_rest_grad[param_row(rest.tri_rest_grad, w), f]
        return scalar(0.5) * k * (area - a0) * (area - a0) / (wp.abs(a0) * g0)

    return add_cut, edge_energy, tet_energy, tri_energy


@functools.cache
def fracture_kernels(scalar, serial: bool = False, materials: bool = False):
    """(break_tets, blade_edges) of one scalar type (``break_tets`` also recomputes the surface); ``serial`` (the
    CPU): one kernel, a thread a world looping over its tets, faces and edges in that order (the same result
    without a thread an element). ``materials``: each object's own constants in the cut energy."""
    _, vec3 = types(scalar)
    R = roles(scalar)
    meets = segment_triangle_func(scalar)
    blade_pose = blade_pose_func(scalar)
    add_cut, edge_energy, tet_energy, tri_energy = cut_energy_funcs(scalar, materials)

    @wp.func
    def sweep_of(cutting: R.Cutting, watchdog: R.Watchdog, w: int):
        """The blade's quad this step (a0, b0, a1, b1), its bounding box, and whether it sweeps anything."""
        a0 = cutting.blade_last[w, 0]
        b0 = cutting.blade_last[w, 1]
        a1, b1 = blade_pose(cutting, watchdog, w)
        lo = wp.min(wp.min(a0, b0), wp.min(a1, b1))
        hi = wp.max(wp.max(a0, b0), wp.max(a1, b1))
        moving = cutting.blade_mode[0] != BLADE_NONE and (wp.length_sq(a1 - a0) + wp.length_sq(b1 - b0)) > scalar(0.0)
        return a0, b0, a1, b1, lo, hi, moving

    @wp.func
    def cut_edge(w: int, e: int, elements: R.Elements, rest: R.Rest, params: R.Params, cutting: R.Cutting,
                 obj: R.ObjectState, watchdog: R.Watchdog, a0: vec3, b0: vec3, a1: vec3, b1: vec3, lo: vec3, hi: vec3):
        """Edge e of world w breaks if it crosses the quad a0 b0 b1 a1 the blade sweeps during this step."""
        if obj.edge_active[w, e] == 0:
            return
        xi = obj.particle_q[w, elements.edge_indices[e, 0]]
        xj = obj.particle_q[w, elements.edge_indices[e, 1]]
        elo = wp.min(xi, xj)
        ehi = wp.max(xi, xj)
        if elo[0] > hi[0] or elo[1] > hi[1] or elo[2] > hi[2] or ehi[0] < lo[0] or ehi[1] < lo[1] or ehi[2] < lo[2]:
            return
        if meets(xi, xj, a0, b0, b1) or meets(xi, xj, a0, b1, a1):  # the quad as two triangles
            add_cut(cutting, watchdog, w, edge_energy(w, e, elements, rest, params, obj))
            obj.edge_active[w, e] = 0
            obj.last_break[w] = watchdog.world_step[w]  # every writer writes the same value

    @wp.func
    def check_tet(w: int, t: int, elements: R.Elements, rest: R.Rest, params: R.Params, cutting: R.Cutting,
                  obj: R.ObjectState, watchdog: R.Watchdog):
        if obj.tet_active[w, t] == 0:
            return
        for k in range(6):
            if obj.edge_active[w, cutting.tet_edges[t, k]] == 0:
                add_cut(cutting, watchdog, w, tet_energy(w, t, elements, rest, params, obj))
                obj.tet_active[w, t] = 0
                return

    @wp.func
    def tet_alive(w: int, t: int, cutting: R.Cutting, obj: R.ObjectState):
        """Whether tet t keeps all six edges: what ``tet_active`` becomes in this pass (a tet goes only with one)."""
        alive = True
        for k in range(6):
            if obj.edge_active[w, cutting.tet_edges[t, k]] == 0:
                alive = False
        return alive

    @wp.func
    def update_face(w: int, f: int, elements: R.Elements, rest: R.Rest, params: R.Params, cutting: R.Cutting,
                    obj: R.ObjectState, watchdog: R.Watchdog):
        t0 = cutting.face_tets[f, 0]
        t1 = cutting.face_tets[f, 1]
        # from the edges, not from tet_active: the tets' threads may be writing it in the same launch
        on0 = tet_alive(w, t0, cutting, obj)
        on1 = False
        if t1 >= 0:
            on1 = tet_alive(w, t1, cutting, obj)
        side = int(0)  # noqa: UP018 (a Warp variable assigned in branches needs its type)
        if on0 and not on1:
            side = 1
        elif on1 and not on0:
            side = -1
        cutting.face_side[w, f] = side
        tri = cutting.face_tri[f]
        if tri >= 0:
            if side != 0:
                obj.tri_active[w, tri] = 1
            else:
                if obj.tri_active[w, tri] != 0:  # its area term goes now (only this thread writes it)
                    add_cut(cutting, watchdog, w, tri_energy(w, tri, elements, rest, params, obj))
                obj.tri_active[w, tri] = 0

    @wp.func
    def broke_last_step(w: int, obj: R.ObjectState, watchdog: R.Watchdog):
        return obj.last_break[w] == watchdog.world_step[w] - 1 and watchdog.fail_step[w] == NO_FAILURE

    if serial:
        @wp.kernel(module="unique", enable_backward=False)
        def fracture_step(elements: R.Elements, rest: R.Rest, params: R.Params, cutting: R.Cutting,
                          obj: R.ObjectState, watchdog: R.Watchdog):
            w = wp.tid()
            if watchdog.fail_step[w] != NO_FAILURE:
                return
            cutting.cut_energy[w, (watchdog.world_step[w] + 1) % 2] = scalar(0.0)  # the next step's slot
            if broke_last_step(w, obj, watchdog):
                for t in range(cutting.tet_edges.shape[0]):
                    check_tet(w, t, elements, rest, params, cutting, obj, watchdog)
                for f in range(cutting.face_tets.shape[0]):
                    update_face(w, f, elements, rest, params, cutting, obj, watchdog)
            if cutting.blade_mode[0] != BLADE_NONE:
                cutting.blade_last[w, 0] = cutting.blade_used[w, 0]
                cutting.blade_last[w, 1] = cutting.blade_used[w, 1]
                a0, b0, a1, b1, lo, hi, moving = sweep_of(cutting, watchdog, w)
                if moving:
                    for e in range(elements.edge_indices.shape[0]):
                        cut_edge(w, e, elements, rest, params, cutting, obj, watchdog, a0, b0, a1, b1, lo, hi)
                cutting.blade_used[w, 0] = a1
                cutting.blade_used[w, 1] = b1

        return (fracture_step,)

    @wp.kernel(module="unique", enable_backward=False)
    def break_tets(elements: R.Elements, rest: R.Rest, params: R.Params, cutting: R.Cutting, obj: R.ObjectState,
                   watchdog: R.Watchdog):
        """Thread k < T: tet k; then tet face k - T (both from the edges' flags, which no thread here writes)."""
        w, k = wp.tid()
        if k == 0 and watchdog.fail_step[w] == NO_FAILURE:
            cutting.cut_energy[w, (watchdog.world_step[w] + 1) % 2] = scalar(0.0)  # the next step's slot
            if cutting.blade_mode[0] != BLADE_NONE:  # the last step's end pose starts this step's sweep
                cutting.blade_last[w, 0] = cutting.blade_used[w, 0]
                cutting.blade_last[w, 1] = cutting.blade_used[w, 1]
        if broke_last_step(w, obj, watchdog):
            tets = cutting.tet_edges.shape[0]
            if k < tets:
                check_tet(w, k, elements, rest, params, cutting, obj, watchdog)
            else:
                update_face(w, k - tets, elements, rest, params, cutting, obj, watchdog)

    @wp.kernel(module="unique", enable_backward=False)
    def blade_edges(elements: R.Elements, rest: R.Rest, params: R.Params, cutting: R.Cutting, obj: R.ObjectState,
                    watchdog: R.Watchdog):
        w, e = wp.tid()
        if cutting.blade_mode[0] == BLADE_NONE or watchdog.fail_step[w] != NO_FAILURE:
            return
        a0, b0, a1, b1, lo, hi, moving = sweep_of(cutting, watchdog, w)
        if moving:
            cut_edge(w, e, elements, rest, params, cutting, obj, watchdog, a0, b0, a1, b1, lo, hi)
        if e == 0:  # blade_last is what the others read: the end pose waits in blade_used
            cutting.blade_used[w, 0] = a1
            cutting.blade_used[w, 1] = b1

    return break_tets, blade_edges
