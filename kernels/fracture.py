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

from .common import NO_FAILURE, types
from .roles import roles

BLADE_NONE = 0
BLADE_SCRIPTED = 1
BLADE_SET = 2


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
    def blade_pose(cutting: R.Cutting, watchdog: R.Watchdog, w: int):
        if cutting.blade_mode[0] == BLADE_SET:
            return cutting.blade_set[w, 0], cutting.blade_set[w, 1]
        t = scalar(watchdog.world_step[w] + 1) * cutting.step_dt - cutting.blade_start
        t = wp.max(t, scalar(0.0))
        if cutting.blade_stop > cutting.blade_start:
            t = wp.min(t, cutting.blade_stop - cutting.blade_start)
        shift = cutting.blade_velocity * t
        return cutting.blade_a + shift, cutting.blade_b + shift

    return blade_pose


@functools.cache
def fracture_kernels(scalar, serial: bool = False):
    """(break_tets, blade_edges) of one scalar type (``break_tets`` also recomputes the surface); ``serial`` (the
    CPU): one kernel, a thread a world looping over its tets, faces and edges in that order (the same result
    without a thread an element)."""
    _, vec3 = types(scalar)
    R = roles(scalar)
    meets = segment_triangle_func(scalar)
    blade_pose = blade_pose_func(scalar)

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
    def cut_edge(w: int, e: int, elements: R.Elements, obj: R.ObjectState, watchdog: R.Watchdog, a0: vec3,
                 b0: vec3, a1: vec3, b1: vec3, lo: vec3, hi: vec3):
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
            obj.edge_active[w, e] = 0
            obj.last_break[w] = watchdog.world_step[w]  # every writer writes the same value

    @wp.func
    def check_tet(w: int, t: int, cutting: R.Cutting, obj: R.ObjectState):
        if obj.tet_active[w, t] == 0:
            return
        for k in range(6):
            if obj.edge_active[w, cutting.tet_edges[t, k]] == 0:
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
    def update_face(w: int, f: int, cutting: R.Cutting, obj: R.ObjectState):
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
                obj.tri_active[w, tri] = 0

    @wp.func
    def broke_last_step(w: int, obj: R.ObjectState, watchdog: R.Watchdog):
        return obj.last_break[w] == watchdog.world_step[w] - 1 and watchdog.fail_step[w] == NO_FAILURE

    if serial:
        @wp.kernel(module="unique", enable_backward=False)
        def fracture_step(elements: R.Elements, cutting: R.Cutting, obj: R.ObjectState, watchdog: R.Watchdog):
            w = wp.tid()
            if watchdog.fail_step[w] != NO_FAILURE:
                return
            if broke_last_step(w, obj, watchdog):
                for t in range(cutting.tet_edges.shape[0]):
                    check_tet(w, t, cutting, obj)
                for f in range(cutting.face_tets.shape[0]):
                    update_face(w, f, cutting, obj)
            if cutting.blade_mode[0] != BLADE_NONE:
                cutting.blade_last[w, 0] = cutting.blade_used[w, 0]
                cutting.blade_last[w, 1] = cutting.blade_used[w, 1]
                a0, b0, a1, b1, lo, hi, moving = sweep_of(cutting, watchdog, w)
                if moving:
                    for e in range(elements.edge_indices.shape[0]):
                        cut_edge(w, e, elements, obj, watchdog, a0, b0, a1, b1, lo, hi)
                cutting.blade_used[w, 0] = a1
                cutting.blade_used[w, 1] = b1

        return (fracture_step,)

    @wp.kernel(module="unique", enable_backward=False)
    def break_tets(cutting: R.Cutting, obj: R.ObjectState, watchdog: R.Watchdog):
        """Thread k < T: tet k; then tet face k - T (both from the edges' flags, which no thread here writes)."""
        w, k = wp.tid()
        if k == 0 and cutting.blade_mode[0] != BLADE_NONE and watchdog.fail_step[w] == NO_FAILURE:
            # the last step's end pose starts this step's sweep
            cutting.blade_last[w, 0] = cutting.blade_used[w, 0]
            cutting.blade_last[w, 1] = cutting.blade_used[w, 1]
        if broke_last_step(w, obj, watchdog):
            tets = cutting.tet_edges.shape[0]
            if k < tets:
                check_tet(w, k, cutting, obj)
            else:
                update_face(w, k - tets, cutting, obj)

    @wp.kernel(module="unique", enable_backward=False)
    def blade_edges(elements: R.Elements, cutting: R.Cutting, obj: R.ObjectState, watchdog: R.Watchdog):
        w, e = wp.tid()
        if cutting.blade_mode[0] == BLADE_NONE or watchdog.fail_step[w] != NO_FAILURE:
            return
        a0, b0, a1, b1, lo, hi, moving = sweep_of(cutting, watchdog, w)
        if moving:
            cut_edge(w, e, elements, obj, watchdog, a0, b0, a1, b1, lo, hi)
        if e == 0:  # blade_last is what the others read: the end pose waits in blade_used
            cutting.blade_used[w, 0] = a1
            cutting.blade_used[w, 1] = b1

    return break_tets, blade_edges
