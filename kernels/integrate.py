"""Semi-implicit Euler (MODEL.md section 6) for points and spheres, with the floor folded in.

The point kernel adds the floor force (evaluated at the start of the step), integrates, clears the force
accumulator for the next step and runs the watchdog, so a step costs one pass over the points.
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


@functools.cache
def floor_func(scalar, friction: bool):
    _, vec3 = types(scalar)

    @wp.func(inline=True)
    def floor_force(
        depth: scalar, vel: vec3, k_floor: scalar, c_floor: scalar, mu: scalar, dt: scalar, inv_mass: scalar
    ):
        """Penalty floor along +Y, never pulling; optional Coulomb friction that at most stops the slide."""
        f = vec3(scalar(0.0))
        if depth > scalar(0.0):
            normal = wp.max(k_floor * depth - c_floor * vel[1], scalar(0.0))
            f = vec3(scalar(0.0), normal, scalar(0.0))
            if wp.static(friction):
                slide = vec3(vel[0], scalar(0.0), vel[2])
                speed = wp.length(slide)
                if speed > scalar(0.0) and inv_mass > scalar(0.0):
                    f = f - wp.min(mu * normal, speed / (dt * inv_mass)) * (slide / speed)
        return f

    return floor_force


@functools.cache
def point_kernel(scalar, floor: bool, friction: bool, watchdog: bool, mode: int = 0):
    """Point update. mode 0: velocity and position; 1: velocity only; 2: position only (end-of-step edges)."""
    _, vec3 = types(scalar)
    h = helpers(scalar)
    param_row, bad_vec, record_failure = h.param_row, h.bad_vec, h.record_failure
    floor_force = floor_func(scalar, friction)

    @wp.func(inline=True)
    def advance_point(
        w: int,
        i: int,
        f: vec3,  # the point's force this step, the floor's excepted (unused in mode 2)
        particle_inv_mass: wp.array2d(dtype=scalar),  # [W or 1, N] [1/kg]
        world_params: wp.array2d(dtype=scalar),
        dt: scalar,
        position_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        particle_q: wp.array2d(dtype=vec3),
        particle_qd: wp.array2d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        """Integrate point i; False (and nothing written) where its world has failed.

        Every load comes before the failure test and the stores: the compiler may not move a load past a
        store that could alias it, nor issue it ahead of a branch, so this order is what lets a thread's loads
        travel to memory together (one round trip instead of three)."""
        x = particle_q[w, i]
        v = particle_qd[w, i]
        inv_m = scalar(0.0)
        floor_y = scalar(0.0)
        k_floor = scalar(0.0)
        c_floor = scalar(0.0)
        mu = scalar(0.0)
        g = vec3(scalar(0.0))
        if wp.static(mode != 2):
            row = param_row(world_params, w)
            inv_m = particle_inv_mass[param_row(particle_inv_mass, w), i]
            g = vec3(world_params[row, P_GX], world_params[row, P_GX + 1], world_params[row, P_GX + 2])
            if wp.static(floor):
                floor_y = world_params[row, P_FLOOR_Y]
                k_floor = world_params[row, P_K_FLOOR]
                c_floor = world_params[row, P_C_FLOOR]
                mu = world_params[row, P_MU_FLOOR]
        if wp.static(watchdog):
            if fail_step[w] != NO_FAILURE:
                return False  # a failed world is frozen where it failed; the others go on
        if wp.static(mode != 2):
            if wp.static(floor):
                f = f + floor_force(floor_y - x[1], v, k_floor, c_floor, mu, dt, inv_m)
            v = v + dt * (f * inv_m + g)
            particle_qd[w, i] = v
        if wp.static(mode != 1):
            x = x + dt * v
            particle_q[w, i] = x
        if wp.static(watchdog):
            if bad_vec(x, position_limit) or bad_vec(v, position_limit):
                record_failure(fail_step, fail_kind, world_step, w, FAIL_POINT)
        return True

    @wp.func(inline=True)
    def advance_accumulated(
        w: int,
        i: int,
        f: vec3,  # the point's force this step not scattered into the accumulator
        particle_inv_mass: wp.array2d(dtype=scalar),
        world_params: wp.array2d(dtype=scalar),
        dt: scalar,
        position_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        particle_q: wp.array2d(dtype=vec3),
        particle_qd: wp.array2d(dtype=vec3),
        particle_f: wp.array2d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        """Integrate point i with f plus its force accumulator, which is cleared for the next step (not in a
        failed world, which stays frozen)."""
        if advance_point(w, i, f + particle_f[w, i], particle_inv_mass, world_params, dt, position_limit,
                         world_step, particle_q, particle_qd, fail_step, fail_kind):
            particle_f[w, i] = vec3(scalar(0.0))

    @wp.func(inline=True)
    def integrate_points_element(
        w: int,
        i: int,
        particle_inv_mass: wp.array2d(dtype=scalar),  # [W or 1, N] [1/kg]
        world_params: wp.array2d(dtype=scalar),
        dt: scalar,
        position_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        particle_q: wp.array2d(dtype=vec3),
        particle_qd: wp.array2d(dtype=vec3),
        particle_f: wp.array2d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        if wp.static(mode != 2):
            advance_accumulated(w, i, vec3(scalar(0.0)), particle_inv_mass, world_params, dt, position_limit,
                                world_step, particle_q, particle_qd, particle_f, fail_step, fail_kind)
        else:
            advance_point(w, i, vec3(scalar(0.0)), particle_inv_mass, world_params, dt, position_limit, world_step,
                          particle_q, particle_qd, fail_step, fail_kind)

    @wp.kernel(module="unique", enable_backward=False)
    def integrate_points(
        particle_inv_mass: wp.array2d(dtype=scalar),  # [W or 1, N] [1/kg]
        world_params: wp.array2d(dtype=scalar),
        dt: scalar,
        position_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        particle_q: wp.array2d(dtype=vec3),
        particle_qd: wp.array2d(dtype=vec3),
        particle_f: wp.array2d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        w, i = wp.tid()
        integrate_points_element(
            w,
            i,
            particle_inv_mass,
            world_params,
            dt,
            position_limit,
            world_step,
            particle_q,
            particle_qd,
            particle_f,
            fail_step,
            fail_kind,
        )

    integrate_points.element = integrate_points_element
    integrate_points.advance = advance_point  # for a caller that has the force already
    integrate_points.advance_accumulated = advance_accumulated  # ... and adds the accumulator
    return integrate_points


@functools.cache
def sphere_kernel(scalar, floor: bool, friction: bool, watchdog: bool, record: bool):
    """Rigid spheres without rotation (the dropped sphere and the haptic proxy): contact force from
    ``sphere_f``, gravity (per sphere), floor, and the virtual coupling to a target pose."""
    _, vec3 = types(scalar)
    h = helpers(scalar)
    sphere_row = h.sphere_row
    param_row, bad_vec, record_failure = h.param_row, h.bad_vec, h.record_failure
    floor_force = floor_func(scalar, friction)

    @wp.func(inline=True)
    def integrate_spheres_element(
        w: int,
        s: int,
        sphere_params: wp.array2d(dtype=scalar),
        world_params: wp.array2d(dtype=scalar),
        sphere_target_q: wp.array2d(dtype=vec3),  # [W, S] coupling target (device pose) [m]
        sphere_target_qd: wp.array2d(dtype=vec3),  # [W, S] [m/s]
        dt: scalar,
        position_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        record_origin: wp.array(dtype=wp.int32),  # [W] world_step when recording started
        sphere_q: wp.array2d(dtype=vec3),
        sphere_qd: wp.array2d(dtype=vec3),
        sphere_f: wp.array2d(dtype=vec3),
        history_q: wp.array3d(dtype=vec3),  # [steps + 1, W, S] recorded after every step
        history_qd: wp.array3d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        if wp.static(watchdog):
            if fail_step[w] != NO_FAILURE:
                return
        sphere_count = sphere_q.shape[1]
        srow = sphere_row(sphere_params, sphere_count, w, s)
        row = param_row(world_params, w)
        x = sphere_q[w, s]
        v = sphere_qd[w, s]
        inv_m = sphere_params[srow, S_INV_MASS]
        f = sphere_f[w, s]
        if wp.static(floor):
            f = f + floor_force(
                world_params[row, P_FLOOR_Y] - (x[1] - sphere_params[srow, S_RADIUS]),
                v,
                world_params[row, P_K_FLOOR],
                world_params[row, P_C_FLOOR],
                world_params[row, P_MU_FLOOR],
                dt,
                inv_m,
            )
        f = (
            f
            + sphere_params[srow, S_K_COUPLING] * (sphere_target_q[w, s] - x)
            - sphere_params[srow, S_C_COUPLING] * (v - sphere_target_qd[w, s])
        )
        g = vec3(world_params[row, P_GX], world_params[row, P_GX + 1], world_params[row, P_GX + 2])
        v = v + dt * (f * inv_m + g * sphere_params[srow, S_GRAVITY_ON])
        x = x + dt * v
        sphere_q[w, s] = x
        sphere_qd[w, s] = v
        sphere_f[w, s] = vec3(scalar(0.0))
        if wp.static(record):
            slot = world_step[w] + 1 - record_origin[w]
            if slot >= 0 and slot < history_q.shape[0]:
                history_q[slot, w, s] = x
                history_qd[slot, w, s] = v
        if wp.static(watchdog):
            if bad_vec(x, position_limit) or bad_vec(v, position_limit):
                record_failure(fail_step, fail_kind, world_step, w, FAIL_SPHERE)

    @wp.kernel(module="unique", enable_backward=False)
    def integrate_spheres(
        sphere_params: wp.array2d(dtype=scalar),
        world_params: wp.array2d(dtype=scalar),
        sphere_target_q: wp.array2d(dtype=vec3),  # [W, S] coupling target (device pose) [m]
        sphere_target_qd: wp.array2d(dtype=vec3),  # [W, S] [m/s]
        dt: scalar,
        position_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        record_origin: wp.array(dtype=wp.int32),  # [W] world_step when recording started
        sphere_q: wp.array2d(dtype=vec3),
        sphere_qd: wp.array2d(dtype=vec3),
        sphere_f: wp.array2d(dtype=vec3),
        history_q: wp.array3d(dtype=vec3),  # [steps + 1, W, S] recorded after every step
        history_qd: wp.array3d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        w, s = wp.tid()
        integrate_spheres_element(
            w,
            s,
            sphere_params,
            world_params,
            sphere_target_q,
            sphere_target_qd,
            dt,
            position_limit,
            world_step,
            record_origin,
            sphere_q,
            sphere_qd,
            sphere_f,
            history_q,
            history_qd,
            fail_step,
            fail_kind,
        )

    integrate_spheres.element = integrate_spheres_element
    return integrate_spheres


@wp.kernel(enable_backward=False)
def advance_world_step(fail_step: wp.array(dtype=wp.int32), world_step: wp.array(dtype=wp.int32)):
    """Count the steps each world has completed (a failed world stops counting)."""
    w = wp.tid()
    if fail_step[w] == NO_FAILURE:
        world_step[w] = world_step[w] + 1
