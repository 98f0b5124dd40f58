"""Rest state of the lattice, computed on the device (a 129^3 lattice has 23 M elements: NumPy takes tens
of seconds, a kernel milliseconds). One thread per (geometry, element)."""

import functools

import warp as wp

from .common import types


@functools.cache
def rest_kernels(scalar):
    _, vec3 = types(scalar)

    @wp.kernel(module="unique", enable_backward=False)
    def edge_rest(
        edge_indices: wp.array2d(dtype=wp.int32),
        points: wp.array2d(dtype=vec3),  # [G, N] rest positions
        a0: wp.array2d(dtype=scalar),  # [G, E or 1] initial Voigt fraction of each edge (one column: all edges)
        rest_voigt_length: wp.array2d(dtype=scalar),  # [G, E] out: a0 * X0
    ):
        g, e = wp.tid()
        d = points[g, edge_indices[e, 1]] - points[g, edge_indices[e, 0]]
        rest_voigt_length[g, e] = a0[g, wp.min(e, a0.shape[1] - 1)] * wp.length(d)

    @wp.kernel(module="unique", enable_backward=False)
    def tri_rest(
        tri_indices: wp.array2d(dtype=wp.int32),
        points: wp.array2d(dtype=vec3),
        rest_area: wp.array2d(dtype=scalar),  # [G, F] out
        rest_grad: wp.array2d(dtype=scalar),  # [G, F] out: mean |dArea/dx_k| = mean edge length / 2
    ):
        g, t = wp.tid()
        a = points[g, tri_indices[t, 0]]
        b = points[g, tri_indices[t, 1]]
        c = points[g, tri_indices[t, 2]]
        rest_area[g, t] = scalar(0.5) * wp.length(wp.cross(b - a, c - a))
        rest_grad[g, t] = (wp.length(c - b) + wp.length(a - c) + wp.length(b - a)) / scalar(6.0)

    @wp.kernel(module="unique", enable_backward=False)
    def tet_rest(
        tet_indices: wp.array2d(dtype=wp.int32),
        points: wp.array2d(dtype=vec3),
        total_mass: wp.array(dtype=scalar),  # [G] (volume-lumped masses are normalised on the host)
        rest_volume: wp.array2d(dtype=scalar),  # [G, T] out: signed V0
        rest_grad: wp.array2d(dtype=scalar),  # [G, T] out: mean |dV/dx_k|
        lumped_volume: wp.array2d(dtype=scalar),  # [G, N] out: sum of |V| / 4 of the tets at each point
    ):
        g, t = wp.tid()
        ia = tet_indices[t, 0]
        ib = tet_indices[t, 1]
        ic = tet_indices[t, 2]
        id = tet_indices[t, 3]
        xd = points[g, id]
        ra = points[g, ia] - xd
        rb = points[g, ib] - xd
        rc = points[g, ic] - xd
        sixth = scalar(1.0) / scalar(6.0)
        da = wp.cross(rb, rc) * sixth
        db = wp.cross(rc, ra) * sixth
        dc = wp.cross(ra, rb) * sixth
        v = wp.dot(ra, da)
        rest_volume[g, t] = v
        rest_grad[g, t] = (wp.length(da) + wp.length(db) + wp.length(dc) + wp.length(da + db + dc)) * scalar(0.25)
        share = wp.abs(v) * scalar(0.25)
        wp.atomic_add(lumped_volume, g, ia, share)
        wp.atomic_add(lumped_volume, g, ib, share)
        wp.atomic_add(lumped_volume, g, ic, share)
        wp.atomic_add(lumped_volume, g, id, share)

    return edge_rest, tri_rest, tet_rest
