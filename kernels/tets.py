"""Volume preservation on every tet (MODEL.md section 4), either sign of V0. One thread per (world, tet)."""

import functools

import warp as wp

from .common import FAIL_TET, P_K_VOLUME, helpers, types


@functools.cache
def tet_math_func(scalar, gradient: bool):
    """Volume preservation of one tet (MODEL.md section 4) as a pure function: the forces on (A, B, C, D)."""
    _, vec3 = types(scalar)
    unit = helpers(scalar).unit

    @wp.func(inline=True)
    def tet_math(xa: vec3, xb: vec3, xc: vec3, xd: vec3, rest: scalar, k_volume: scalar, rest_grad: scalar):
        ra = xa - xd
        rb = xb - xd
        rc = xc - xd
        sixth = scalar(1.0) / scalar(6.0)
        da = wp.cross(rb, rc) * sixth  # dV/dA
        db = wp.cross(rc, ra) * sixth
        dc = wp.cross(ra, rb) * sixth
        dd = -(da + db + dc)
        volume = wp.dot(ra, da)
        s = k_volume * (volume - rest) / wp.abs(rest)
        if wp.static(gradient):
            scale = -s / rest_grad
            return scale * da, scale * db, scale * dc, scale * dd
        ga = unit(da)
        gb = unit(db)
        gc = unit(dc)
        gd = unit(dd)
        third = scalar(1.0) / scalar(3.0)
        return (-s * (ga - (gb + gc + gd) * third), -s * (gb - (gc + gd + ga) * third),
                -s * (gc - (gd + ga + gb) * third), -s * (gd - (ga + gb + gc) * third))

    return tet_math


@functools.cache
def volume_kernel(scalar, gradient: bool, watchdog: bool):
    """``gradient`` selects ``shape_forces = "gradient"`` (energy gradient, scaled by the rest mean |dV/dx|)."""
    _, vec3 = types(scalar)
    h = helpers(scalar)
    param_row, bad_vec, record_failure = h.param_row, h.bad_vec, h.record_failure
    tet_math = tet_math_func(scalar, gradient)

    @wp.func(inline=True)
    def volume_forces_element(
        w: int,
        t: int,
        tet_indices: wp.array2d(dtype=wp.int32),  # [T, 4]
        tet_rest_volume: wp.array2d(dtype=scalar),  # [W or 1, T] signed V0 [m^3]
        tet_rest_grad: wp.array2d(dtype=scalar),  # [W or 1, T] mean rest |dV/dx_k| [m^2] (gradient mode)
        world_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3),
        force_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        particle_f: wp.array2d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        ia = tet_indices[t, 0]
        ib = tet_indices[t, 1]
        ic = tet_indices[t, 2]
        id = tet_indices[t, 3]
        rest = tet_rest_volume[param_row(tet_rest_volume, w), t]
        fa, fb, fc, fd = tet_math(particle_q[w, ia], particle_q[w, ib], particle_q[w, ic], particle_q[w, id], rest,
                                  world_params[param_row(world_params, w), P_K_VOLUME],
                                  tet_rest_grad[param_row(tet_rest_grad, w), t])
        if wp.static(watchdog):
            # every vertex force carries the same s = k (V - V0) / |V0|: a NaN, inf or runaway s shows in fa
            if bad_vec(fa, force_limit):
                record_failure(fail_step, fail_kind, world_step, w, FAIL_TET)
        wp.atomic_add(particle_f, w, ia, fa)
        wp.atomic_add(particle_f, w, ib, fb)
        wp.atomic_add(particle_f, w, ic, fc)
        wp.atomic_add(particle_f, w, id, fd)

    @wp.kernel(module="unique", enable_backward=False)
    def volume_forces(
        tet_indices: wp.array2d(dtype=wp.int32),  # [T, 4]
        tet_rest_volume: wp.array2d(dtype=scalar),  # [W or 1, T] signed V0 [m^3]
        tet_rest_grad: wp.array2d(dtype=scalar),  # [W or 1, T] mean rest |dV/dx_k| [m^2] (gradient mode)
        world_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3),
        force_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        particle_f: wp.array2d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        w, t = wp.tid()
        volume_forces_element(
            w,
            t,
            tet_indices,
            tet_rest_volume,
            tet_rest_grad,
            world_params,
            particle_q,
            force_limit,
            world_step,
            particle_f,
            fail_step,
            fail_kind,
        )

    volume_forces.element = volume_forces_element
    return volume_forces
