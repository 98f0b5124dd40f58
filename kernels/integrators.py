"""Stage updates of the explicit Runge-Kutta integrators (``warp_rheo.integrators``).

A low-storage explicit Runge-Kutta step of the whole state ``y = (x, v, a, sphere x, sphere v)``:
stage ``i`` evaluates the forces at ``y_i = y_0 + h alpha_i k_{i-1}`` (``alpha_0 = 0``), accumulates
``acc += b_i k_i`` and, after the last stage, sets ``y = y_0 + h acc``. Classic RK4 is
``alpha = (0, 1/2, 1/2, 1)``, ``b = (1/6, 1/3, 1/3, 1/6)``; Heun's RK2 ``alpha = (0, 1)``, ``b = (1/2, 1/2)``.

The force kernels are the ones of the semi-implicit Euler step. The edge kernel is launched with ``dt = 1``,
so it leaves ``a_i + da_i`` in the Voigt fraction; the edge stage recovers ``da_i`` from the stage value
``a_i`` it stored before. The floor (folded into the Euler point update) is evaluated here with the same
``floor_func``. Each stage is one ``@wp.func`` per element kind, launched one thread per element (GPU) or one
thread per world looping over its elements (``serial``, for the CPU, where threads run one after another).
"""

import functools

import warp as wp

from .common import (
    FAIL_POINT,
    FAIL_SPHERE,
    NO_FAILURE,
    P_C_FLOOR,
    P_FLOOR_Y,
    P_GX,
    P_K_FLOOR,
    P_MU_FLOOR,
    S_C_COUPLING,
    S_GRAVITY_ON,
    S_INV_MASS,
    S_K_COUPLING,
    S_RADIUS,
    helpers,
    types,
)
from .integrate import floor_func


@functools.cache
def stage_funcs(scalar, floor: bool, friction: bool, watchdog: bool, first: bool, last: bool, record: bool):
    """The per-element stage updates of points, edges and spheres, as ``@wp.func``."""
    _, vec3 = types(scalar)
    h = helpers(scalar)
    param_row, bad_vec, record_failure, sphere_row = h.param_row, h.bad_vec, h.record_failure, h.sphere_row
    floor_force = floor_func(scalar, friction)
    sphere_floor = floor_func(scalar, False)

    @wp.func
    def combine(x: vec3, v: vec3, kx: vec3, kv: vec3, b_i: scalar, alpha_next: scalar, dt: scalar,
                y0_q: wp.array2d(dtype=vec3), y0_qd: wp.array2d(dtype=vec3), acc_q: wp.array2d(dtype=vec3),
                acc_qd: wp.array2d(dtype=vec3), w: int, i: int):
        """Accumulate b_i k_i; return the next stage state (or the end of the step after the last stage)."""
        x0 = x
        v0 = v
        ax = b_i * kx
        av = b_i * kv
        if wp.static(first):
            y0_q[w, i] = x
            y0_qd[w, i] = v
        else:
            x0 = y0_q[w, i]
            v0 = y0_qd[w, i]
            ax = acc_q[w, i] + ax
            av = acc_qd[w, i] + av
        xn = x0 + (dt * alpha_next) * kx
        vn = v0 + (dt * alpha_next) * kv
        if wp.static(last):
            xn = x0 + dt * ax
            vn = v0 + dt * av
        else:
            acc_q[w, i] = ax
            acc_qd[w, i] = av
        return xn, vn

    @wp.func
    def point_stage(
        w: int, i: int, particle_inv_mass: wp.array2d(dtype=scalar), world_params: wp.array2d(dtype=scalar),
        dt: scalar, b_i: scalar, alpha_next: scalar, position_limit: scalar, world_step: wp.array(dtype=wp.int32),
        particle_q0: wp.array2d(dtype=vec3), particle_qd0: wp.array2d(dtype=vec3), acc_q: wp.array2d(dtype=vec3),
        acc_qd: wp.array2d(dtype=vec3), particle_q: wp.array2d(dtype=vec3), particle_qd: wp.array2d(dtype=vec3),
        particle_f: wp.array2d(dtype=vec3), fail_step: wp.array(dtype=wp.int32), fail_kind: wp.array(dtype=wp.int32),
    ):
        x = particle_q[w, i]
        v = particle_qd[w, i]
        row = param_row(world_params, w)
        inv_m = particle_inv_mass[param_row(particle_inv_mass, w), i]
        f = particle_f[w, i]
        if wp.static(floor):
            f = f + floor_force(world_params[row, P_FLOOR_Y] - x[1], v, world_params[row, P_K_FLOOR],
                                world_params[row, P_C_FLOOR], world_params[row, P_MU_FLOOR], dt, inv_m)
        g = vec3(world_params[row, P_GX], world_params[row, P_GX + 1], world_params[row, P_GX + 2])
        particle_f[w, i] = vec3(scalar(0.0))
        xn, vn = combine(x, v, v, f * inv_m + g, b_i, alpha_next, dt, particle_q0, particle_qd0, acc_q, acc_qd, w, i)
        particle_q[w, i] = xn
        particle_qd[w, i] = vn
        if wp.static(watchdog):
            if bad_vec(xn, position_limit) or bad_vec(vn, position_limit):
                record_failure(fail_step, fail_kind, world_step, w, FAIL_POINT)

    @wp.func
    def edge_stage(
        w: int, e: int, dt: scalar, b_i: scalar, alpha_next: scalar, edge_stage_fraction: wp.array2d(dtype=scalar),
        edge_fraction0: wp.array2d(dtype=scalar), acc_a: wp.array2d(dtype=scalar),
        edge_voigt_fraction: wp.array2d(dtype=scalar),
    ):
        a_i = edge_stage_fraction[w, e]
        da = edge_voigt_fraction[w, e] - a_i  # the edge kernel left a_i + 1 * da_i
        a0 = a_i
        acc = b_i * da
        if wp.static(first):
            edge_fraction0[w, e] = a_i
        else:
            a0 = edge_fraction0[w, e]
            acc = acc_a[w, e] + acc
        a_next = a0 + (dt * alpha_next) * da
        if wp.static(last):
            a_next = a0 + dt * acc
        else:
            acc_a[w, e] = acc
        edge_stage_fraction[w, e] = a_next
        edge_voigt_fraction[w, e] = a_next

    @wp.func
    def sphere_stage(
        w: int, s: int, sphere_params: wp.array2d(dtype=scalar), world_params: wp.array2d(dtype=scalar),
        sphere_target_q: wp.array2d(dtype=vec3), sphere_target_qd: wp.array2d(dtype=vec3), dt: scalar,
        b_i: scalar, alpha_next: scalar, position_limit: scalar, world_step: wp.array(dtype=wp.int32),
        record_origin: wp.array(dtype=wp.int32), sphere_q0: wp.array2d(dtype=vec3),
        sphere_qd0: wp.array2d(dtype=vec3), acc_q: wp.array2d(dtype=vec3), acc_qd: wp.array2d(dtype=vec3),
        sphere_q: wp.array2d(dtype=vec3), sphere_qd: wp.array2d(dtype=vec3), sphere_f: wp.array2d(dtype=vec3),
        history_q: wp.array3d(dtype=vec3), history_qd: wp.array3d(dtype=vec3), fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        sphere_count = sphere_q.shape[1]
        srow = sphere_row(sphere_params, sphere_count, w, s)
        row = param_row(world_params, w)
        x = sphere_q[w, s]
        v = sphere_qd[w, s]
        inv_m = sphere_params[srow, S_INV_MASS]
        f = sphere_f[w, s]
        if wp.static(floor):
            f = f + sphere_floor(world_params[row, P_FLOOR_Y] - (x[1] - sphere_params[srow, S_RADIUS]), v,
                                 world_params[row, P_K_FLOOR], world_params[row, P_C_FLOOR], scalar(0.0), dt, inv_m)
        f = f + sphere_params[srow, S_K_COUPLING] * (sphere_target_q[w, s] - x) - sphere_params[
            srow, S_C_COUPLING] * (v - sphere_target_qd[w, s])
        g = vec3(world_params[row, P_GX], world_params[row, P_GX + 1], world_params[row, P_GX + 2])
        sphere_f[w, s] = vec3(scalar(0.0))
        kv = f * inv_m + g * sphere_params[srow, S_GRAVITY_ON]
        xn, vn = combine(x, v, v, kv, b_i, alpha_next, dt, sphere_q0, sphere_qd0, acc_q, acc_qd, w, s)
        sphere_q[w, s] = xn
        sphere_qd[w, s] = vn
        if wp.static(record):
            slot = world_step[w] + 1 - record_origin[w]
            if slot >= 0 and slot < history_q.shape[0]:
                history_q[slot, w, s] = xn
                history_qd[slot, w, s] = vn
        if wp.static(watchdog):
            if bad_vec(xn, position_limit) or bad_vec(vn, position_limit):
                record_failure(fail_step, fail_kind, world_step, w, FAIL_SPHERE)

    return point_stage, edge_stage, sphere_stage


@functools.cache
def rk_stage_kernel(scalar, floor: bool, friction: bool, watchdog: bool, first: bool, last: bool, record: bool,
                    serial: bool, edges: bool, spheres: bool):
    """One stage update of every point, edge and sphere.

    ``serial``: one thread per world, launch dim (W,). Otherwise one thread per (world, item) over
    ``max(N, E, S)`` items, launch dim (W, max(N, E, S)); each thread updates the point, edge and sphere of its
    index where those exist (they are independent within a stage).
    """
    _, vec3 = types(scalar)
    point_stage, edge_stage, sphere_stage = stage_funcs(scalar, floor, friction, watchdog, first, last, record)

    @wp.kernel(module="unique", enable_backward=False)
    def rk_stage(
        particle_inv_mass: wp.array2d(dtype=scalar),
        world_params: wp.array2d(dtype=scalar),
        sphere_params: wp.array2d(dtype=scalar),
        sphere_target_q: wp.array2d(dtype=vec3),
        sphere_target_qd: wp.array2d(dtype=vec3),
        dt: scalar,  # the RK step h [s]
        b_i: scalar,  # weight of this stage
        alpha_next: scalar,  # the next stage is at y0 + h alpha_next k_i
        position_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        record_origin: wp.array(dtype=wp.int32),
        particle_q0: wp.array2d(dtype=vec3),  # [W, N] state at the start of the step (written at stage 0)
        particle_qd0: wp.array2d(dtype=vec3),
        acc_q: wp.array2d(dtype=vec3),  # [W, N] running sum of b_i k_i
        acc_qd: wp.array2d(dtype=vec3),
        edge_stage_fraction: wp.array2d(dtype=scalar),  # [W, E] a_i, the value the forces were computed with
        edge_fraction0: wp.array2d(dtype=scalar),
        acc_a: wp.array2d(dtype=scalar),
        sphere_q0: wp.array2d(dtype=vec3),
        sphere_qd0: wp.array2d(dtype=vec3),
        acc_sq: wp.array2d(dtype=vec3),
        acc_sqd: wp.array2d(dtype=vec3),
        particle_q: wp.array2d(dtype=vec3),  # stage state in, next stage state (or end of step) out
        particle_qd: wp.array2d(dtype=vec3),
        particle_f: wp.array2d(dtype=vec3),  # forces of this stage, cleared
        edge_voigt_fraction: wp.array2d(dtype=scalar),  # in: a_i + da_i; out: next a
        sphere_q: wp.array2d(dtype=vec3),
        sphere_qd: wp.array2d(dtype=vec3),
        sphere_f: wp.array2d(dtype=vec3),
        history_q: wp.array3d(dtype=vec3),
        history_qd: wp.array3d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        if wp.static(serial):
            w = wp.tid()
            lo = 0
            hi = wp.max(wp.max(particle_q.shape[1], edge_voigt_fraction.shape[1]), sphere_q.shape[1])
        else:
            w, k = wp.tid()
            lo = k
            hi = k + 1
        if wp.static(watchdog):
            if fail_step[w] != NO_FAILURE:
                return  # a failed world is frozen where it failed
        for i in range(lo, hi):
            if i < particle_q.shape[1]:
                point_stage(w, i, particle_inv_mass, world_params, dt, b_i, alpha_next, position_limit, world_step,
                            particle_q0, particle_qd0, acc_q, acc_qd, particle_q, particle_qd, particle_f, fail_step,
                            fail_kind)
            if wp.static(edges):
                if i < edge_voigt_fraction.shape[1]:
                    edge_stage(w, i, dt, b_i, alpha_next, edge_stage_fraction, edge_fraction0, acc_a,
                               edge_voigt_fraction)
            if wp.static(spheres):
                if i < sphere_q.shape[1]:
                    sphere_stage(w, i, sphere_params, world_params, sphere_target_q, sphere_target_qd, dt, b_i,
                                 alpha_next, position_limit, world_step, record_origin, sphere_q0, sphere_qd0, acc_sq,
                                 acc_sqd, sphere_q, sphere_qd, sphere_f, history_q, history_qd, fail_step, fail_kind)

    return rk_stage
