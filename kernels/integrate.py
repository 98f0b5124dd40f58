"""Semi-implicit Euler (docs/model.md §6) for points and spheres, with the floor folded in.

The point kernel adds the floor force (evaluated at the start of the step), integrates, clears the force
accumulator for the next step and runs the watchdog, so a step costs one pass over the points.
"""

import functools

import warp as wp

from .common import FAIL_POINT, FAIL_SPHERE, NO_FAILURE, helpers, penalty_func, types
from .contact import box_reach_func
from .features import PointUpdate
from .roles import roles

_MODES = {PointUpdate.FULL: 0, PointUpdate.VELOCITY: 1, PointUpdate.POSITION: 2}


@functools.cache
def floor_func(scalar, friction: bool, hunt_crossley: bool = False):
    """``floor_force(depth, vel, k_floor, c_floor, phi_ref, mu, dt, inv_mass)``; ``hunt_crossley``: the normal
    force's damping ramps in with the depth (docs/model.md §5.8; ``phi_ref`` is ``floor.damping_depth``)."""
    _, vec3 = types(scalar)
    penalty = penalty_func(scalar, hunt_crossley)

    @wp.func(inline=True)
    def floor_force(
        depth: scalar, vel: vec3, k_floor: scalar, c_floor: scalar, phi_ref: scalar, mu: scalar, dt: scalar,
        inv_mass: scalar
    ):
        """Penalty floor along +Y, never pulling; optional Coulomb friction that at most stops the slide."""
        f = vec3(scalar(0.0))
        if depth > scalar(0.0):
            normal = penalty(k_floor, c_floor, depth, vel[1], phi_ref)
            f = vec3(scalar(0.0), normal, scalar(0.0))
            if wp.static(friction):
                slide = vec3(vel[0], scalar(0.0), vel[2])
                speed = wp.length(slide)
                if speed > scalar(0.0) and inv_mass > scalar(0.0):
                    f = f - wp.min(mu * normal, speed / (dt * inv_mass)) * (slide / speed)
        return f

    return floor_force


def point_kernel(features, *, watchdog: bool, update: PointUpdate = PointUpdate.FULL, snapshot: bool = False):
    """The point update of a feature set (floor folded in): one thread per (world, point); ``update`` says what it
    integrates (``PointUpdate``), ``snapshot`` as in :func:`_point_kernel`."""
    return _point_kernel(features.scalar, features.floor, features.friction, watchdog, _MODES[PointUpdate(update)],
                         snapshot, features.hunt_crossley)


def sphere_kernel(features, *, watchdog: bool, records: bool, snapshot: bool = False):
    """The sphere update of a feature set: one thread per (world, sphere); ``records``: write the history."""
    return _sphere_kernel(features.scalar, features.floor, features.friction, watchdog, records, snapshot,
                          features.hunt_crossley, features.capsules, features.boxes)


@functools.cache
def _point_kernel(scalar, floor: bool, friction: bool, watchdog: bool, mode: int = 0, snapshot: bool = False,
                  hunt_crossley: bool = False):
    """Point update. mode 0: velocity and position; 1: velocity only; 2: position only (end-of-step edges).

    ``snapshot``: failures are recorded with the step count as the step began (``Watchdog.step_now``), for a
    launch whose counter thread may advance ``world_step`` meanwhile (the fused update)."""
    guarded = watchdog  # the static flag: kernel arguments named watchdog are the Watchdog struct
    _, vec3 = types(scalar)
    h = helpers(scalar)
    R = roles(scalar)
    param_row, world_of, bad_vec = h.param_row, h.world_of, h.bad_vec
    record_failure = h.record_failure_now if snapshot else h.record_failure
    floor_force = floor_func(scalar, friction, hunt_crossley)

    @wp.func(inline=True)
    def advance_point(w: int, i: int, f: vec3, rest: R.Rest, params: R.Params, obj: R.ObjectState,
                      watchdog: R.Watchdog, dt: scalar):
        """Integrate point i with the force f (the floor's excepted; unused in mode 2); False (and nothing
        written) where its world has failed.

        Every load comes before the failure test and the stores: the compiler may not move a load past a
        store that could alias it, nor issue it ahead of a branch, so this order is what lets a thread's loads
        travel to memory together (one round trip instead of three)."""
        x = obj.particle_q[w, i]
        v = obj.particle_qd[w, i]
        inv_m = scalar(0.0)
        floor_y = scalar(0.0)
        k_floor = scalar(0.0)
        c_floor = scalar(0.0)
        floor_depth = scalar(0.0)
        mu = scalar(0.0)
        g = vec3(scalar(0.0))
        if wp.static(mode != 2):
            world = world_of(params, w)
            inv_m = rest.particle_inv_mass[param_row(rest.particle_inv_mass, w), i]
            g = world.gravity
            if wp.static(floor):
                floor_y = world.floor_y
                k_floor = world.k_floor
                c_floor = world.c_floor
                if wp.static(hunt_crossley):
                    floor_depth = world.floor_damping_depth
                mu = world.mu_floor
        if wp.static(guarded):
            if watchdog.fail_step[w] != NO_FAILURE:
                return False  # a failed world is frozen where it failed; the others go on
        if wp.static(mode != 2):
            if wp.static(floor):
                f = f + floor_force(floor_y - x[1], v, k_floor, c_floor, floor_depth, mu, dt, inv_m)
            v = v + dt * (f * inv_m + g)
            obj.particle_qd[w, i] = v
        if wp.static(mode != 1):
            x = x + dt * v
            obj.particle_q[w, i] = x
        if wp.static(guarded):
            if bad_vec(x, watchdog.position_limit) or bad_vec(v, watchdog.velocity_limit):
                record_failure(watchdog, w, FAIL_POINT)
        return True

    @wp.func(inline=True)
    def advance_accumulated(w: int, i: int, f: vec3, rest: R.Rest, params: R.Params, obj: R.ObjectState,
                            watchdog: R.Watchdog, dt: scalar):
        """Integrate point i with f (its force not scattered into the accumulator) plus its force accumulator,
        which is cleared for the next step (not in a failed world, which stays frozen)."""
        if advance_point(w, i, f + obj.particle_f[w, i], rest, params, obj, watchdog, dt):
            obj.particle_f[w, i] = vec3(scalar(0.0))

    @wp.func(inline=True)
    def integrate_points_element(w: int, i: int, rest: R.Rest, params: R.Params, obj: R.ObjectState,
                                 watchdog: R.Watchdog, dt: scalar):
        if wp.static(mode != 2):
            advance_accumulated(w, i, vec3(scalar(0.0)), rest, params, obj, watchdog, dt)
        else:
            advance_point(w, i, vec3(scalar(0.0)), rest, params, obj, watchdog, dt)

    @wp.kernel(module="unique", enable_backward=False)
    def integrate_points(rest: R.Rest, params: R.Params, obj: R.ObjectState, watchdog: R.Watchdog, dt: scalar):
        w, i = wp.tid()
        integrate_points_element(w, i, rest, params, obj, watchdog, dt)

    integrate_points.element = integrate_points_element
    integrate_points.advance = advance_point  # for a caller that has the force already
    integrate_points.advance_accumulated = advance_accumulated  # ... and adds the accumulator
    return integrate_points


@functools.cache
def sphere_motion_func(scalar, floor: bool, friction: bool, hunt_crossley: bool = False, capsules: bool = False,
                       boxes: bool = False):
    """The motion of a rigid sphere without rotation (the dropped sphere, the haptic proxy): its contact force
    (``sphere_f``, cleared here for the next step), the floor, the virtual coupling to its target and gravity.
    ``capsules``: a sphere may be a capsule, whose lowest point lies |half_y| below its centre's sphere; ``boxes``:
    a rounded box, whose lowest point lies its frame row's reach below it (docs/model.md §5.11b)."""
    _, vec3 = types(scalar)
    h = helpers(scalar)
    R = roles(scalar)
    world_of, sphere_of = h.world_of, h.sphere_of
    floor_force = floor_func(scalar, friction, hunt_crossley)
    box_reach = box_reach_func(scalar)

    @wp.func(inline=True)
    def sphere_motion(w: int, s: int, params: R.Params, bodies: R.Bodies, dt: scalar):
        """(position, velocity, acceleration) of sphere s of world w at the start of the step."""
        sp = sphere_of(params, bodies.sphere_q.shape[1], w, s)
        world = world_of(params, w)
        x = bodies.sphere_q[w, s]
        v = bodies.sphere_qd[w, s]
        inv_m = sp.inv_mass
        f = bodies.sphere_f[w, s]
        if wp.static(floor):
            lowest = x[1] - sp.radius
            if wp.static(capsules):
                lowest = lowest - wp.abs(sp.half_y)
            if wp.static(boxes):
                lowest = lowest - box_reach(params, bodies.sphere_q.shape[1], w, s)
            f = f + floor_force(world.floor_y - lowest, v, world.k_floor, world.c_floor,
                                world.floor_damping_depth, world.mu_floor, dt, inv_m)
        f = (f + sp.k_coupling * (bodies.sphere_target_q[w, s] - x)
             - sp.c_coupling * (v - bodies.sphere_target_qd[w, s]))
        bodies.sphere_f[w, s] = vec3(scalar(0.0))
        return x, v, f * inv_m + world.gravity * sp.gravity_on

    return sphere_motion


@functools.cache
def record_func(scalar):
    _, vec3 = types(scalar)
    R = roles(scalar)

    @wp.func(inline=True)
    def record_state(record: R.Record, step: int, w: int, s: int, x: vec3, v: vec3):
        """Sphere s of world w after step ``step`` into the run's history (slot step + 1 - origin, if in range)."""
        slot = step + 1 - record.origin[w]
        if slot >= 0 and slot < record.history_q.shape[0]:
            record.history_q[slot, w, s] = x
            record.history_qd[slot, w, s] = v

    return record_state


@functools.cache
def _sphere_kernel(scalar, floor: bool, friction: bool, watchdog: bool, records: bool, snapshot: bool = False,
                   hunt_crossley: bool = False, capsules: bool = False, boxes: bool = False):
    """Rigid spheres without rotation (the dropped sphere and the haptic proxy): contact force from
    ``sphere_f``, gravity (per sphere), floor, and the virtual coupling to a target pose.

    ``records``: write the state into the run's history after the step. ``snapshot``: the step's count is
    ``Watchdog.step_now`` (the fused update), not ``world_step``."""
    guarded = watchdog  # the static flag: kernel arguments named watchdog are the Watchdog struct
    _, vec3 = types(scalar)
    h = helpers(scalar)
    R = roles(scalar)
    bad_vec = h.bad_vec
    record_failure = h.record_failure_now if snapshot else h.record_failure
    sphere_motion = sphere_motion_func(scalar, floor, friction, hunt_crossley, capsules, boxes)
    record_state = record_func(scalar)

    @wp.func(inline=True)
    def step_count(watchdog: R.Watchdog, w: int):
        if wp.static(snapshot):
            return watchdog.step_now[w]
        return watchdog.world_step[w]

    @wp.func(inline=True)
    def integrate_spheres_element(w: int, s: int, params: R.Params, bodies: R.Bodies, record: R.Record,
                                  watchdog: R.Watchdog, dt: scalar):
        if wp.static(guarded):
            if watchdog.fail_step[w] != NO_FAILURE:
                return
        x, v, acc = sphere_motion(w, s, params, bodies, dt)
        v = v + dt * acc
        x = x + dt * v
        bodies.sphere_q[w, s] = x
        bodies.sphere_qd[w, s] = v
        if wp.static(records):
            record_state(record, step_count(watchdog, w), w, s, x, v)
        if wp.static(guarded):
            if bad_vec(x, watchdog.position_limit) or bad_vec(v, watchdog.velocity_limit):
                record_failure(watchdog, w, FAIL_SPHERE)

    @wp.kernel(module="unique", enable_backward=False)
    def integrate_spheres(params: R.Params, bodies: R.Bodies, record: R.Record, watchdog: R.Watchdog,
                          dt: scalar):
        w, s = wp.tid()
        integrate_spheres_element(w, s, params, bodies, record, watchdog, dt)

    integrate_spheres.element = integrate_spheres_element
    return integrate_spheres


@wp.kernel(enable_backward=False)
def advance_world_step(fail_step: wp.array(dtype=wp.int32), world_step: wp.array(dtype=wp.int32)):
    """Count the steps each world has completed (a failed world stops counting)."""
    w = wp.tid()
    if fail_step[w] == NO_FAILURE:
        world_step[w] = world_step[w] + 1
