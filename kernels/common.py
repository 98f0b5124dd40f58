"""Shared layout constants and ``@wp.func`` helpers for the warp_rheo kernels.

Every kernel is built by a small factory for one scalar type (``wp.float32`` or ``wp.float64``) and one set
of scene features (``wp.static`` flags), so a scene without a texture never pays for texture lookups.

World batching: state arrays have a leading world dimension ``W``; parameter and rest-state arrays have a
leading dimension of either ``W`` or 1 (broadcast to every world).
"""

import functools
from types import SimpleNamespace
from typing import Any

import warp as wp

from .roles import roles, types

__all__ = ["helpers", "types", "roles", "NO_FAILURE", "FAIL_NAMES"]

# Watchdog codes in ``fail_kind`` (the first element kind that produced a non-finite or runaway value).
FAIL_NONE = 0
FAIL_EDGE = 1
FAIL_TRIANGLE = 2
FAIL_TET = 3
FAIL_CONTACT = 4
FAIL_POINT = 5
FAIL_SPHERE = 6
FAIL_NAMES = {
    FAIL_NONE: "none",
    FAIL_EDGE: "edge",
    FAIL_TRIANGLE: "surface triangle",
    FAIL_TET: "tet",
    FAIL_CONTACT: "contact",
    FAIL_POINT: "mass point",
    FAIL_SPHERE: "sphere",
}
NO_FAILURE = 2**31 - 1  # fail_step value of a world that is fine
# the nearest-triangle pass's reset values (textured_contact = "nearest"): no triangle yet
NEAREST_NONE_D2 = 1.0e30  # [m^2], above any squared distance a float32 holds near the object
NEAREST_NONE_TRI = 2**31 - 1


@wp.func(inline=True)
def side_is_edge(a: int, b: int, c: int, i: int, j: int, region: int):
    """Closest-point region 4, 5, 6 of the triangle with corners (a, b, c) (its sides (a, b), (b, c), (c, a)) is
    the edge {i, j} (either direction)."""
    ea = a
    eb = b
    if region == 5:
        ea = b
        eb = c
    if region == 6:
        ea = c
        eb = a
    return region >= 4 and ((ea == i and eb == j) or (ea == j and eb == i))


@functools.cache
def helpers(scalar):
    """``@wp.func`` helpers specialised to one scalar type, returned as a namespace."""
    vec2, vec3 = types(scalar)
    R = roles(scalar)

    @wp.func(inline=True)
    def param_row(table: Any, w: int):
        # tables have 1 row (broadcast) or one per world: a min, not a modulo (an integer division per element)
        return wp.min(w, table.shape[0] - 1)

    @wp.func(inline=True)
    def world_of(params: R.Params, w: int):
        """World w's constants (one row broadcasts to every world)."""
        return params.world[wp.min(w, params.world.shape[0] - 1)]

    @wp.func(inline=True)
    def sphere_of(params: R.Params, sphere_count: int, w: int, s: int):
        """Sphere s of world w's constants (one row per sphere broadcasts to every world)."""
        if params.sphere.shape[0] == sphere_count:
            return params.sphere[s]
        return params.sphere[w * sphere_count + s]

    @wp.func(inline=True)
    def triangle(elements: R.Elements, obj: R.ObjectState, w: int, t: int):
        """The corners of surface triangle t in world w."""
        return (obj.particle_q[w, elements.tri_indices[t, 0]], obj.particle_q[w, elements.tri_indices[t, 1]],
                obj.particle_q[w, elements.tri_indices[t, 2]])

    @wp.func(inline=True)
    def record_failure_at(wd: R.Watchdog, counter: wp.array(dtype=wp.int32), w: int, kind: int):
        old = wp.atomic_min(wd.fail_step, w, counter[w])
        if old > counter[w]:
            wd.fail_kind[w] = kind

    @wp.func(inline=True)
    def record_failure(wd: R.Watchdog, w: int, kind: int):
        """World w failed in this step in an element of ``kind``: the first failure of a step is kept."""
        record_failure_at(wd, wd.world_step, w, kind)

    @wp.func(inline=True)
    def record_failure_now(wd: R.Watchdog, w: int, kind: int):
        """The same, from a launch that may run while the world's counter advances: the count as the step began
        (``step_now``, taken by :func:`snapshot_step`)."""
        record_failure_at(wd, wd.step_now, w, kind)

    @wp.func(inline=True)
    def snapshot_step(w: int, wd: R.Watchdog):
        """Take world w's step count as its step begins. A world that failed in the last update may have counted
        that step (the update's counter thread does not wait for its points): it ends where it failed."""
        ws = wd.world_step[w]
        if wd.fail_step[w] < ws:
            ws = wd.fail_step[w]
            wd.world_step[w] = ws
        wd.step_now[w] = ws

    @wp.func(inline=True)
    def unit(v: vec3):
        # v / |v| with one division (a vector divide is three); the zero vector stays zero like wp.normalize
        length = wp.length(v)
        if length > scalar(0.0):
            return v * (scalar(1.0) / length)
        return vec3(scalar(0.0))

    @wp.func(inline=True)
    def bad_vec(v: vec3, limit: scalar):
        # NaN fails every comparison, so "not (|v|^2 <= limit^2)" catches NaN, inf and runaway values at once,
        # with one comparison and no branch (|v|^2 overflows to inf, which fails it too)
        return not (wp.dot(v, v) <= limit * limit)

    @wp.func(inline=True)
    def texel_coords(n: int, t: scalar):
        # clamp to the edge texels, then split into a lower index and a weight
        x = wp.clamp(t, scalar(0.0), scalar(n - 1))
        i0 = wp.min(int(wp.floor(x)), n - 1)
        return i0, wp.min(i0 + 1, n - 1), x - scalar(i0)

    @wp.func(inline=True)
    def sample_bilinear(img: wp.array2d(dtype=Any), uv: vec2):
        """Bilinear lookup of raw 8-bit values (grey or RGB texels); uv (0, 0) is the image's bottom-left corner."""
        h = img.shape[0]
        w = img.shape[1]
        x0, x1, fx = texel_coords(w, uv[0] * scalar(w) - scalar(0.5))
        y0, y1, fy = texel_coords(h, (scalar(1.0) - uv[1]) * scalar(h) - scalar(0.5))
        top = img[y0, x0] * (scalar(1.0) - fx) + img[y0, x1] * fx
        bottom = img[y1, x0] * (scalar(1.0) - fx) + img[y1, x1] * fx
        return top * (scalar(1.0) - fy) + bottom * fy

    @wp.func(inline=True)
    def plane_barycentric(p: vec3, a: vec3, b: vec3, c: vec3):
        """Barycentric weights of the projection of p on the plane of (a, b, c)."""
        v0 = b - a
        v1 = c - a
        v2 = p - a
        d00 = wp.dot(v0, v0)
        d01 = wp.dot(v0, v1)
        d11 = wp.dot(v1, v1)
        d20 = wp.dot(v2, v0)
        d21 = wp.dot(v2, v1)
        denom = d00 * d11 - d01 * d01
        b1 = (d11 * d20 - d01 * d21) / denom
        b2 = (d00 * d21 - d01 * d20) / denom
        return vec3(scalar(1.0) - b1 - b2, b1, b2)

    @wp.func(inline=True)
    def closest_point_region(p: vec3, a: vec3, b: vec3, c: vec3):
        """Ericson, Real-Time Collision Detection 5.1.5: the closest point of triangle (a, b, c) to p.

        Returns (barycentric weights, region): region 0 = face, 1/2/3 = vertex a/b/c,
        4 = edge ab, 5 = edge bc, 6 = edge ca.
        """
        zero = scalar(0.0)
        one = scalar(1.0)
        ab = b - a
        ac = c - a
        ap = p - a
        d1 = wp.dot(ab, ap)
        d2 = wp.dot(ac, ap)
        if d1 <= zero and d2 <= zero:
            return vec3(one, zero, zero), 1
        bp = p - b
        d3 = wp.dot(ab, bp)
        d4 = wp.dot(ac, bp)
        if d3 >= zero and d4 <= d3:
            return vec3(zero, one, zero), 2
        vc = d1 * d4 - d3 * d2
        if vc <= zero and d1 >= zero and d3 <= zero:
            t = d1 / (d1 - d3)
            return vec3(one - t, t, zero), 4
        cp = p - c
        d5 = wp.dot(ab, cp)
        d6 = wp.dot(ac, cp)
        if d6 >= zero and d5 <= d6:
            return vec3(zero, zero, one), 3
        vb = d5 * d2 - d1 * d6
        if vb <= zero and d2 >= zero and d6 <= zero:
            t = d2 / (d2 - d6)
            return vec3(one - t, zero, t), 6
        va = d3 * d6 - d5 * d4
        if va <= zero and (d4 - d3) >= zero and (d5 - d6) >= zero:
            t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            return vec3(zero, one - t, t), 5
        denom = one / (va + vb + vc)
        v = vb * denom
        w = vc * denom
        return vec3(one - v - w, v, w), 0

    return SimpleNamespace(
        param_row=param_row,
        world_of=world_of,
        sphere_of=sphere_of,
        record_failure=record_failure,
        triangle=triangle,
        record_failure_now=record_failure_now,
        snapshot_step=snapshot_step,
        bad_vec=bad_vec,
        unit=unit,
        sample_bilinear=sample_bilinear,
        plane_barycentric=plane_barycentric,
        closest_point_region=closest_point_region,
    )


@functools.cache
def penalty_func(scalar, hunt_crossley: bool):
    """The normal force magnitude of a penalty contact (docs/model.md §5.8, docs/contact.md §3), as a ``@wp.func``
    ``penalty(k, c, phi, vn, phi_ref)``: ``phi > 0`` the penetration [m], ``vn`` the separating normal velocity
    [m/s] (negative while approaching).

    ``hunt_crossley`` False (``contact.damping_model = "linear"``): ``max(0, k phi - c vn)``, which jumps to
    ``c |vn|`` as ``phi`` crosses 0; True: ``max(0, k phi - c (phi / phi_ref) vn)``, damping that ramps in from 0
    at first touch and equals ``c`` at the reference depth ``phi_ref`` (``phi_ref`` unused by the linear law)."""

    @wp.func(inline=True)
    def penalty(k: scalar, c: scalar, phi: scalar, vn: scalar, phi_ref: scalar):
        damping = c
        if wp.static(hunt_crossley):
            damping = c * (phi / phi_ref)
        return wp.max(k * phi - damping * vn, scalar(0.0))

    return penalty
