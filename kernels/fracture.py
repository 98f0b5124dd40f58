"""Fracture and cutting (docs/cutting.md): the pass that runs at the start of a step, before any force.

Three launches, only in a scene with ``Features.fracture``:

- ``break_edges`` (a thread per (world, edge)): an active edge breaks (``obj.edge_active`` 0, for ever) when,
  in the start-of-step state, its strain |X - X0| / X0 reaches ``max_strain``, its series damper's permanent
  elongation |(1 - a) X - (1 - a0) X0| / X0 reaches ``max_plastic`` (either limit 0: off), or it crosses the
  quad the blade sweeps during the step;
- ``break_tets`` (world, tet): a tet with a broken edge goes (``obj.tet_active`` 0); thread 0 of a world moves the
  blade's start-of-step pose on to its end-of-step pose (the next step's sweep starts there);
- ``surface_faces`` (world, tet face): a tet face is on the active surface iff exactly one of its (at most two)
  tets is active, wound outward from that tet (``cutting.face_side``); a boundary triangle keeps its area term
  while its tet is active (``obj.tri_active``).

Apart launches, not a branch of the edge kernel: the tet and face tests read every edge's final flag, which a
fused force launch (edges, triangles and tets in one) could not order.
"""

import functools

import warp as wp

from .common import NO_FAILURE, helpers, types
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
def fracture_kernels(scalar):
    """(break_edges, break_tets, surface_faces) of one scalar type."""
    _, vec3 = types(scalar)
    R = roles(scalar)
    param_row = helpers(scalar).param_row
    meets = segment_triangle_func(scalar)
    blade_pose = blade_pose_func(scalar)

    @wp.kernel(module="unique", enable_backward=False)
    def break_edges(elements: R.Elements, cutting: R.Cutting, obj: R.ObjectState, watchdog: R.Watchdog):
        w, e = wp.tid()
        if obj.edge_active[w, e] == 0 or watchdog.fail_step[w] != NO_FAILURE:
            return
        xi = obj.particle_q[w, elements.edge_indices[e, 0]]
        xj = obj.particle_q[w, elements.edge_indices[e, 1]]
        g = param_row(cutting.edge_rest_length, w)
        x0 = cutting.edge_rest_length[g, e]
        length = wp.length(xj - xi)
        broken = False
        if cutting.max_strain > scalar(0.0):
            if wp.abs(length - x0) >= cutting.max_strain * x0:
                broken = True
        if cutting.max_plastic > scalar(0.0):
            a = obj.edge_voigt_fraction[w, e]
            if wp.abs((scalar(1.0) - a) * length - cutting.edge_rest_damper[g, e]) >= cutting.max_plastic * x0:
                broken = True
        if cutting.blade_mode[0] != BLADE_NONE and not broken:
            a0 = cutting.blade_last[w, 0]
            b0 = cutting.blade_last[w, 1]
            a1, b1 = blade_pose(cutting, watchdog, w)
            # the quad a0 b0 b1 a1 the blade sweeps during this step, as two triangles
            if meets(xi, xj, a0, b0, b1) or meets(xi, xj, a0, b1, a1):
                broken = True
        if broken:
            obj.edge_active[w, e] = 0
            wp.atomic_add(cutting.edges_broken, w, 1)

    @wp.kernel(module="unique", enable_backward=False)
    def break_tets(cutting: R.Cutting, obj: R.ObjectState, watchdog: R.Watchdog):
        w, t = wp.tid()
        if t == 0 and cutting.blade_mode[0] != BLADE_NONE and watchdog.fail_step[w] == NO_FAILURE:
            a1, b1 = blade_pose(cutting, watchdog, w)
            cutting.blade_last[w, 0] = a1
            cutting.blade_last[w, 1] = b1
        if obj.tet_active[w, t] == 0:
            return
        for k in range(6):
            if obj.edge_active[w, cutting.tet_edges[t, k]] == 0:
                obj.tet_active[w, t] = 0
                return

    @wp.kernel(module="unique", enable_backward=False)
    def surface_faces(cutting: R.Cutting, obj: R.ObjectState):
        w, f = wp.tid()
        t0 = cutting.face_tets[f, 0]
        t1 = cutting.face_tets[f, 1]
        on0 = obj.tet_active[w, t0] != 0
        on1 = False
        if t1 >= 0:
            on1 = obj.tet_active[w, t1] != 0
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

    return break_edges, break_tets, surface_faces
