"""Stage updates of the explicit Runge-Kutta integrators (``warp_rheo.integrators``).

A low-storage explicit Runge-Kutta step of the whole state ``y = (x, v, a, sphere x, sphere v)``:
stage ``i`` evaluates the forces at ``y_i = y_0 + h alpha_i k_{i-1}`` (``alpha_0 = 0``), accumulates
``acc += b_i k_i`` and, after the last stage, sets ``y = y_0 + h acc``. Classic RK4 is
``alpha = (0, 1/2, 1/2, 1)``, ``b = (1/6, 1/3, 1/3, 1/6)``; Heun's RK2 ``alpha = (0, 1)``, ``b = (1/2, 1/2)``.

The force kernels are the ones of the semi-implicit Euler step. The edge kernel is launched with
``update_state`` and ``dt = 1``, so it leaves ``a_i + da_i`` in the Voigt fraction; the edge stage kernel
recovers ``da_i`` from the stage value ``a_i`` it stored before. The floor (folded into the Euler point
update) is evaluated here with the same ``floor_func``.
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
def rk_point_stage_kernel(scalar, floor: bool, friction: bool, watchdog: bool, first: bool, last: bool):
    """Point stage: derivative (v, f/m + g + floor/m) at the stage state, accumulate, next stage state."""
    _, vec3 = types(scalar)
    h = helpers(scalar)
    param_row, bad_vec, record_failure = h.param_row, h.bad_vec, h.record_failure
    floor_force = floor_func(scalar, friction)

    @wp.kernel(module="unique")
    def rk_point_stage(
        particle_inv_mass: wp.array2d(dtype=scalar),  # [W or 1, N] [1/kg]
        world_params: wp.array2d(dtype=scalar),
        dt: scalar,  # step h [s]
        b_i: scalar,  # weight of this stage
        alpha_next: scalar,  # the next stage is at y0 + h alpha_next k_i
        position_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        particle_q0: wp.array2d(dtype=vec3),  # [W, N] state at the start of the step (written at stage 0)
        particle_qd0: wp.array2d(dtype=vec3),
        acc_q: wp.array2d(dtype=vec3),  # [W, N] sum of b_i k_i
        acc_qd: wp.array2d(dtype=vec3),
        particle_q: wp.array2d(dtype=vec3),  # stage state in, next stage (or end of step) out
        particle_qd: wp.array2d(dtype=vec3),
        particle_f: wp.array2d(dtype=vec3),  # forces of this stage, cleared
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        w, i = wp.tid()
        if wp.static(watchdog):
            if fail_step[w] != NO_FAILURE:
                return
        x = particle_q[w, i]
        v = particle_qd[w, i]
        row = param_row(world_params, w)
        inv_m = particle_inv_mass[param_row(particle_inv_mass, w), i]
        f = particle_f[w, i]
        if wp.static(floor):
            f = f + floor_force(world_params[row, P_FLOOR_Y] - x[1], v, world_params[row, P_K_FLOOR],
                                world_params[row, P_C_FLOOR], world_params[row, P_MU_FLOOR], dt, inv_m)
        g = vec3(world_params[row, P_GX], world_params[row, P_GX + 1], world_params[row, P_GX + 2])
        kx = v
        kv = f * inv_m + g
        particle_f[w, i] = vec3(scalar(0.0))
        x0 = x
        v0 = v
        ax = b_i * kx
        av = b_i * kv
        if wp.static(first):
            particle_q0[w, i] = x
            particle_qd0[w, i] = v
        else:
            x0 = particle_q0[w, i]
            v0 = particle_qd0[w, i]
            ax = acc_q[w, i] + ax
            av = acc_qd[w, i] + av
        if wp.static(last):
            x = x0 + dt * ax
            v = v0 + dt * av
        else:
            acc_q[w, i] = ax
            acc_qd[w, i] = av
            x = x0 + (dt * alpha_next) * kx
            v = v0 + (dt * alpha_next) * kv
        particle_q[w, i] = x
        particle_qd[w, i] = v
        if wp.static(watchdog):
            if bad_vec(x, position_limit) or bad_vec(v, position_limit):
                record_failure(fail_step, fail_kind, world_step, w, FAIL_POINT)

    return rk_point_stage


@functools.cache
def rk_edge_stage_kernel(scalar, watchdog: bool, first: bool, last: bool):
    """Edge stage: da_i = (a_i + da_i) - a_i from the edge kernel's output, accumulate, next stage value."""

    @wp.kernel(module="unique")
    def rk_edge_stage(
        dt: scalar,
        b_i: scalar,
        alpha_next: scalar,
        fail_step: wp.array(dtype=wp.int32),
        edge_stage_fraction: wp.array2d(dtype=scalar),  # [W, E] a_i, the value the forces were computed with
        edge_fraction0: wp.array2d(dtype=scalar),  # [W, E] a at the start of the step
        acc_a: wp.array2d(dtype=scalar),
        edge_voigt_fraction: wp.array2d(dtype=scalar),  # in: a_i + da_i (edge kernel, dt = 1); out: next a
    ):
        w, e = wp.tid()
        if wp.static(watchdog):
            if fail_step[w] != NO_FAILURE:
                return
        a_i = edge_stage_fraction[w, e]
        da = edge_voigt_fraction[w, e] - a_i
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

    return rk_edge_stage


@functools.cache
def rk_sphere_stage_kernel(scalar, floor: bool, watchdog: bool, first: bool, last: bool, record: bool):
    """Sphere stage (contact force, gravity, floor, virtual coupling), as ``integrate.sphere_kernel``."""
    _, vec3 = types(scalar)
    h = helpers(scalar)
    param_row, bad_vec, record_failure = h.param_row, h.bad_vec, h.record_failure
    floor_force = floor_func(scalar, False)

    @wp.kernel(module="unique")
    def rk_sphere_stage(
        sphere_params: wp.array2d(dtype=scalar),
        world_params: wp.array2d(dtype=scalar),
        sphere_target_q: wp.array2d(dtype=vec3),
        sphere_target_qd: wp.array2d(dtype=vec3),
        dt: scalar,
        b_i: scalar,
        alpha_next: scalar,
        position_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        record_origin: wp.array(dtype=wp.int32),
        sphere_q0: wp.array2d(dtype=vec3),
        sphere_qd0: wp.array2d(dtype=vec3),
        acc_q: wp.array2d(dtype=vec3),
        acc_qd: wp.array2d(dtype=vec3),
        sphere_q: wp.array2d(dtype=vec3),
        sphere_qd: wp.array2d(dtype=vec3),
        sphere_f: wp.array2d(dtype=vec3),
        history_q: wp.array3d(dtype=vec3),
        history_qd: wp.array3d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        w, s = wp.tid()
        if wp.static(watchdog):
            if fail_step[w] != NO_FAILURE:
                return
        sphere_count = sphere_q.shape[1]
        srow = (w % (sphere_params.shape[0] // sphere_count)) * sphere_count + s
        row = param_row(world_params, w)
        x = sphere_q[w, s]
        v = sphere_qd[w, s]
        inv_m = sphere_params[srow, S_INV_MASS]
        f = sphere_f[w, s]
        if wp.static(floor):
            f = f + floor_force(world_params[row, P_FLOOR_Y] - (x[1] - sphere_params[srow, S_RADIUS]), v,
                                world_params[row, P_K_FLOOR], world_params[row, P_C_FLOOR], scalar(0.0), dt, inv_m)
        f = f + sphere_params[srow, S_K_COUPLING] * (sphere_target_q[w, s] - x) - sphere_params[
            srow, S_C_COUPLING] * (v - sphere_target_qd[w, s])
        g = vec3(world_params[row, P_GX], world_params[row, P_GX + 1], world_params[row, P_GX + 2])
        kx = v
        kv = f * inv_m + g * sphere_params[srow, S_GRAVITY_ON]
        sphere_f[w, s] = vec3(scalar(0.0))
        x0 = x
        v0 = v
        ax = b_i * kx
        av = b_i * kv
        if wp.static(first):
            sphere_q0[w, s] = x
            sphere_qd0[w, s] = v
        else:
            x0 = sphere_q0[w, s]
            v0 = sphere_qd0[w, s]
            ax = acc_q[w, s] + ax
            av = acc_qd[w, s] + av
        if wp.static(last):
            x = x0 + dt * ax
            v = v0 + dt * av
        else:
            acc_q[w, s] = ax
            acc_qd[w, s] = av
            x = x0 + (dt * alpha_next) * kx
            v = v0 + (dt * alpha_next) * kv
        sphere_q[w, s] = x
        sphere_qd[w, s] = v
        if wp.static(record):
            slot = world_step[w] + 1 - record_origin[w]
            if slot >= 0 and slot < history_q.shape[0]:
                history_q[slot, w, s] = x
                history_qd[slot, w, s] = v
        if wp.static(watchdog):
            if bad_vec(x, position_limit) or bad_vec(v, position_limit):
                record_failure(fail_step, fail_kind, world_step, w, FAIL_SPHERE)

    return rk_sphere_stage
