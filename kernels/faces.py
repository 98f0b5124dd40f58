"""Area preservation on surface triangles (MODEL.md section 3). One thread per (world, triangle)."""

import functools

import warp as wp

from .common import FAIL_TRIANGLE, P_K_AREA, helpers, types


@functools.cache
def tri_math_func(scalar, gradient: bool):
    """Area preservation of one surface triangle (MODEL.md section 3) as a pure function: forces on (A, B, C)."""
    _, vec3 = types(scalar)
    unit = helpers(scalar).unit

    @wp.func(inline=True)
    def tri_math(xa: vec3, xb: vec3, xc: vec3, rest: scalar, k_area: scalar, rest_grad: scalar):
        normal = wp.cross(xb - xa, xc - xa)
        twice_area = wp.length(normal)
        n_hat = normal * (scalar(1.0) / twice_area)
        s = k_area * (scalar(0.5) * twice_area - rest) / wp.abs(rest)
        # n x (opposite edge) lies in the plane, perpendicular to that edge, pointing at the vertex:
        # the direction in which moving the vertex grows the area; its length is the edge length
        pa = wp.cross(n_hat, xc - xb)
        pb = wp.cross(n_hat, xa - xc)
        pc = wp.cross(n_hat, xb - xa)
        if wp.static(gradient):
            # dArea/dx_k = (n x opposite edge) / 2
            scale = -s * scalar(0.5) / rest_grad
            return scale * pa, scale * pb, scale * pc
        ua = unit(pa)
        ub = unit(pb)
        uc = unit(pc)
        half = scalar(0.5)
        return -s * (ua - (ub + uc) * half), -s * (ub - (uc + ua) * half), -s * (uc - (ua + ub) * half)

    return tri_math


@functools.cache
def area_kernel(scalar, gradient: bool, watchdog: bool):
    """``gradient`` selects ``shape_forces = "gradient"`` (energy gradient, scaled by the rest mean |dA/dx|)."""
    _, vec3 = types(scalar)
    h = helpers(scalar)
    param_row, bad_vec, record_failure = h.param_row, h.bad_vec, h.record_failure
    tri_math = tri_math_func(scalar, gradient)

    @wp.func(inline=True)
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
        fa, fb, fc = tri_math(particle_q[w, ia], particle_q[w, ib], particle_q[w, ic],
                              tri_rest_area[param_row(tri_rest_area, w), t],
                              world_params[param_row(world_params, w), P_K_AREA],
                              tri_rest_grad[param_row(tri_rest_grad, w), t])
        if wp.static(watchdog):
            if bad_vec(fa, force_limit) or bad_vec(fb, force_limit):
                record_failure(fail_step, fail_kind, world_step, w, FAIL_TRIANGLE)
        wp.atomic_add(particle_f, w, ia, fa)
        wp.atomic_add(particle_f, w, ib, fb)
        wp.atomic_add(particle_f, w, ic, fc)

    @wp.kernel(module="unique", enable_backward=False)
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
