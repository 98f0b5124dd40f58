"""Warp kernels of the shapes package: which cell centres lie inside a mesh, and float64 closest points.

They live here rather than in the top-level ``kernels/`` because they run once at build time, not in the step.
"""

from __future__ import annotations

from .._warp import wp

__all__ = ["cells_inside", "closest_points"]


@wp.kernel
def cells_inside(
    mesh: wp.uint64,
    origin: wp.vec3,
    spacing: float,
    cx: int,
    cy: int,
    max_dist: float,
    accuracy: float,
    inside_out: wp.array(dtype=wp.uint8),
):
    """inside_out[c] = 1 where the centre of cell c (x fastest, then y, then z) has winding number >= 0.5."""
    tid = wp.tid()
    x = tid % cx
    y = (tid // cx) % cy
    z = tid // (cx * cy)
    p = origin + wp.vec3((float(x) + 0.5) * spacing, (float(y) + 0.5) * spacing, (float(z) + 0.5) * spacing)
    q = wp.mesh_query_point_sign_winding_number(mesh, p, max_dist, accuracy, 0.5)
    if q.sign < 0.0:
        inside_out[tid] = wp.uint8(1)
    else:
        inside_out[tid] = wp.uint8(0)


@wp.func
def closest_on_triangle(p: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d) -> wp.vec3d:
    """Barycentric weights (of a, b, c) of the point of triangle abc closest to p (Ericson, RTCD 5.1.5)."""
    zero = wp.float64(0.0)
    one = wp.float64(1.0)
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= zero and d2 <= zero:
        return wp.vec3d(one, zero, zero)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= zero and d4 <= d3:
        return wp.vec3d(zero, one, zero)
    vc = d1 * d4 - d3 * d2
    if vc <= zero and d1 >= zero and d3 <= zero:
        t = d1 / (d1 - d3)
        return wp.vec3d(one - t, t, zero)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= zero and d5 <= d6:
        return wp.vec3d(zero, zero, one)
    vb = d5 * d2 - d1 * d6
    if vb <= zero and d2 >= zero and d6 <= zero:
        t = d2 / (d2 - d6)
        return wp.vec3d(one - t, zero, t)
    va = d3 * d6 - d5 * d4
    if va <= zero and (d4 - d3) >= zero and (d5 - d6) >= zero:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return wp.vec3d(zero, one - t, t)
    s = va + vb + vc
    if s <= zero:  # a degenerate triangle: its first corner
        return wp.vec3d(one, zero, zero)
    v = vb / s
    w = vc / s
    return wp.vec3d(one - v - w, v, w)


@wp.kernel
def closest_points(
    mesh: wp.uint64,
    verts: wp.array(dtype=wp.vec3d),
    faces: wp.array(dtype=wp.int32),
    points: wp.array(dtype=wp.vec3d),
    max_dist: float,
    pad: float,
    face_out: wp.array(dtype=wp.int32),
    bary_out: wp.array(dtype=wp.vec3d),
    closest_out: wp.array(dtype=wp.vec3d),
):
    """The closest point of the mesh to each point, in float64.

    The float32 BVH query gives the distance d; every face whose box overlaps the cube of half-side d + pad
    around the point is then measured in float64 (``verts``, ``faces``: the same mesh, flat indices), so a
    point already on the surface gets itself back to float64 round-off.
    """
    tid = wp.tid()
    p = points[tid]
    pf = wp.vec3(float(p[0]), float(p[1]), float(p[2]))
    q = wp.mesh_query_point_no_sign(mesh, pf, max_dist)
    best_face = wp.int32(-1)
    best_bary = wp.vec3d(wp.float64(1.0), wp.float64(0.0), wp.float64(0.0))
    best_d2 = wp.float64(1.0e300)
    r = max_dist
    if q.result:
        r = wp.length(pf - wp.mesh_eval_position(mesh, q.face, q.u, q.v)) + pad
        best_face = q.face
    box = wp.mesh_query_aabb(mesh, pf - wp.vec3(r, r, r), pf + wp.vec3(r, r, r))
    f = wp.int32(0)  # a variable: mesh_query_aabb_next writes the face index into it
    while wp.mesh_query_aabb_next(box, f):
        a = verts[faces[3 * f + 0]]
        b = verts[faces[3 * f + 1]]
        c = verts[faces[3 * f + 2]]
        w = closest_on_triangle(p, a, b, c)
        x = w[0] * a + w[1] * b + w[2] * c
        d2 = wp.dot(x - p, x - p)
        if d2 < best_d2:
            best_d2 = d2
            best_face = f
            best_bary = w
    if best_d2 == wp.float64(1.0e300) and best_face >= 0:  # no box hit (float32 round-off): the BVH's face
        a = verts[faces[3 * best_face + 0]]
        b = verts[faces[3 * best_face + 1]]
        c = verts[faces[3 * best_face + 2]]
        best_bary = closest_on_triangle(p, a, b, c)
    face_out[tid] = best_face
    bary_out[tid] = best_bary
    if best_face >= 0:
        a = verts[faces[3 * best_face + 0]]
        b = verts[faces[3 * best_face + 1]]
        c = verts[faces[3 * best_face + 2]]
        closest_out[tid] = best_bary[0] * a + best_bary[1] * b + best_bary[2] * c
    else:
        closest_out[tid] = p
