"""Area preservation on surface triangles (MODEL.md section 3). One thread per (world, triangle)."""

import functools

import warp as wp

from .common import FAIL_TRIANGLE, P_K_AREA, helpers, types


@functools.cache
def area_kernel(scalar, gradient: bool, watchdog: bool):
    """``gradient`` selects ``shape_forces = "gradient"`` (energy gradient, scaled by the rest mean |dA/dx|)."""
    _, vec3 = types(scalar)
    h = helpers(scalar)
    param_row, bad_vec, record_failure = h.param_row, h.bad_vec, h.record_failure

    @wp.func
    def away_from_edge(p: vec3, a: vec3, b: vec3):
        # in-plane direction from the line (a, b) towards p: moving p along it grows the area
        eu = wp.normalize(b - a)
        r = p - a
        return r - wp.dot(r, eu) * eu

    @wp.func
    def area_forces_element(
        w: int,
        t: int,
        tri_indices: wp.array2d(dtype=wp.int32),  # [F, 3]
        tri_rest_area: wp.array2d(dtype=scalar),  # [W or 1, F] A0 [m^2]
        tri_rest_grad: wp.array2d(dtype=scalar),  # [W or 1, F] mean rest |dA/dx_k| [m] (gradient mode)
        world_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3),
        force_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        particle_f: wp.array2d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        ia = tri_indices[t, 0]
        ib = tri_indices[t, 1]
        ic = tri_indices[t, 2]
        xa = particle_q[w, ia]
        xb = particle_q[w, ib]
        xc = particle_q[w, ic]
        rrow = param_row(tri_rest_area, w)
        rest = tri_rest_area[rrow, t]
        area = scalar(0.5) * wp.length(wp.cross(xb - xa, xc - xa))
        s = world_params[param_row(world_params, w), P_K_AREA] * (area - rest) / wp.abs(rest)
        ga = away_from_edge(xa, xb, xc)
        gb = away_from_edge(xb, xc, xa)
        gc = away_from_edge(xc, xa, xb)
        if wp.static(gradient):
            # dArea/dx_A = |BC| / 2 * unit(ga) = |ga| |BC| / (2 |ga|) ...; |ga| is the height, so use the base
            scale = -s / tri_rest_grad[param_row(tri_rest_grad, w), t]
            fa = scale * scalar(0.5) * wp.length(xc - xb) * wp.normalize(ga)
            fb = scale * scalar(0.5) * wp.length(xa - xc) * wp.normalize(gb)
            fc = scale * scalar(0.5) * wp.length(xb - xa) * wp.normalize(gc)
        else:
            ua = wp.normalize(ga)
            ub = wp.normalize(gb)
            uc = wp.normalize(gc)
            half = scalar(0.5)
            fa = -s * (ua - (ub + uc) * half)
            fb = -s * (ub - (uc + ua) * half)
            fc = -s * (uc - (ua + ub) * half)
        if wp.static(watchdog):
            if bad_vec(fa, force_limit) or bad_vec(fb, force_limit):
                record_failure(fail_step, fail_kind, world_step, w, FAIL_TRIANGLE)
        wp.atomic_add(particle_f, w, ia, fa)
        wp.atomic_add(particle_f, w, ib, fb)
        wp.atomic_add(particle_f, w, ic, fc)

    @wp.kernel(module="unique")
    def area_forces(
        tri_indices: wp.array2d(dtype=wp.int32),  # [F, 3]
        tri_rest_area: wp.array2d(dtype=scalar),  # [W or 1, F] A0 [m^2]
        tri_rest_grad: wp.array2d(dtype=scalar),  # [W or 1, F] mean rest |dA/dx_k| [m] (gradient mode)
        world_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3),
        force_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        particle_f: wp.array2d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        w, t = wp.tid()
        area_forces_element(
            w,
            t,
            tri_indices,
            tri_rest_area,
            tri_rest_grad,
            world_params,
            particle_q,
            force_limit,
            world_step,
            particle_f,
            fail_step,
            fail_kind,
        )

    area_forces.element = area_forces_element
    return area_forces
