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

from .common import FAIL_POINT, FAIL_SPHERE, NO_FAILURE, helpers, types
from .integrate import floor_func, record_func, sphere_motion_func
from .roles import roles


@functools.cache
def stage_funcs(scalar, floor: bool, friction: bool, watchdog: bool, first: bool, last: bool, records: bool,
                hunt_crossley: bool = False, capsules: bool = False, boxes: bool = False):
    """The per-element stage updates of points, edges and spheres, as ``@wp.func``."""
    guarded = watchdog  # the static flag: kernel arguments named watchdog are the Watchdog struct
    _, vec3 = types(scalar)
    h = helpers(scalar)
    R = roles(scalar)
    param_row, world_of, bad_vec, record_failure = h.param_row, h.world_of, h.bad_vec, h.record_failure
    floor_force = floor_func(scalar, friction, hunt_crossley)
    # the spheres' floor without friction here (the semi-implicit step gives them the scene's friction)
    sphere_motion = sphere_motion_func(scalar, floor, False, hunt_crossley, capsules, boxes)
    record_state = record_func(scalar)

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
    def point_stage(w: int, i: int, rest: R.Rest, params: R.Params, obj: R.ObjectState, watchdog: R.Watchdog,
                    rk: R.RkState, dt: scalar, b_i: scalar, alpha_next: scalar):
        x = obj.particle_q[w, i]
        v = obj.particle_qd[w, i]
        world = world_of(params, w)
        inv_m = rest.particle_inv_mass[param_row(rest.particle_inv_mass, w), i]
        f = obj.particle_f[w, i]
        if wp.static(floor):
            f = f + floor_force(world.floor_y - x[1], v, world.k_floor, world.c_floor,
                                    world.floor_damping_depth, world.mu_floor, dt, inv_m)
        obj.particle_f[w, i] = vec3(scalar(0.0))
        xn, vn = combine(x, v, v, f * inv_m + world.gravity, b_i, alpha_next, dt, rk.particle_q0, rk.particle_qd0,
                         rk.acc_q, rk.acc_qd, w, i)
        obj.particle_q[w, i] = xn
        obj.particle_qd[w, i] = vn
        if wp.static(guarded):
            if bad_vec(xn, watchdog.position_limit) or bad_vec(vn, watchdog.velocity_limit):
                record_failure(watchdog, w, FAIL_POINT)

    @wp.func
    def edge_stage(w: int, e: int, obj: R.ObjectState, rk: R.RkState, dt: scalar, b_i: scalar,
                   alpha_next: scalar):
        a_i = rk.edge_stage_fraction[w, e]
        da = obj.edge_voigt_fraction[w, e] - a_i  # the edge kernel left a_i + 1 * da_i
        a0 = a_i
        acc = b_i * da
        if wp.static(first):
            rk.edge_fraction0[w, e] = a_i
        else:
            a0 = rk.edge_fraction0[w, e]
            acc = rk.acc_a[w, e] + acc
        a_next = a0 + (dt * alpha_next) * da
        if wp.static(last):
            a_next = a0 + dt * acc
        else:
            rk.acc_a[w, e] = acc
        rk.edge_stage_fraction[w, e] = a_next
        obj.edge_voigt_fraction[w, e] = a_next

    @wp.func
    def sphere_stage(w: int, s: int, params: R.Params, bodies: R.Bodies, record: R.Record, watchdog: R.Watchdog,
                     rk: R.RkState, dt: scalar, b_i: scalar, alpha_next: scalar):
        x, v, acc = sphere_motion(w, s, params, bodies, dt)
        xn, vn = combine(x, v, v, acc, b_i, alpha_next, dt, rk.sphere_q0, rk.sphere_qd0, rk.acc_sq, rk.acc_sqd, w, s)
        bodies.sphere_q[w, s] = xn
        bodies.sphere_qd[w, s] = vn
        if wp.static(records):
            record_state(record, watchdog.world_step[w], w, s, xn, vn)
        if wp.static(guarded):
            if bad_vec(xn, watchdog.position_limit) or bad_vec(vn, watchdog.velocity_limit):
                record_failure(watchdog, w, FAIL_SPHERE)

    return point_stage, edge_stage, sphere_stage


def rk_stage_kernel(features, *, watchdog: bool, first: bool, last: bool, records: bool, serial: bool):
    """The Runge-Kutta stage update of a feature set (see :func:`_rk_stage_kernel`)."""
    f = features
    return _rk_stage_kernel(f.scalar, f.floor, f.friction, watchdog, first, last, records, serial, f.edges,
                            f.spheres > 0, f.hunt_crossley, f.capsules, f.boxes)


@functools.cache
def _rk_stage_kernel(scalar, floor: bool, friction: bool, watchdog: bool, first: bool, last: bool, records: bool,
                     serial: bool, edges: bool, spheres: bool, hunt_crossley: bool = False, capsules: bool = False,
                     boxes: bool = False):
    """One stage update of every point, edge and sphere.

    ``serial``: one thread per world, launch dim (W,). Otherwise one thread per (world, item) over
    ``max(N, E, S)`` items, launch dim (W, max(N, E, S)); each thread updates the point, edge and sphere of its
    index where those exist (they are independent within a stage).
    """
    guarded = watchdog  # the static flag: kernel arguments named watchdog are the Watchdog struct
    R = roles(scalar)
    point_stage, edge_stage, sphere_stage = stage_funcs(scalar, floor, friction, watchdog, first, last, records,
                                                        hunt_crossley, capsules, boxes)

    @wp.kernel(module="unique", enable_backward=False)
    def rk_stage(rest: R.Rest, params: R.Params, obj: R.ObjectState, bodies: R.Bodies, record: R.Record,
                 watchdog: R.Watchdog, rk: R.RkState, dt: scalar, b_i: scalar, alpha_next: scalar):
        """``dt`` the RK step h [s]; ``b_i`` this stage's weight; the next stage is at y0 + h alpha_next k_i.
        The state holds this stage's state on entry and the next stage's (or the step's end) on exit."""
        if wp.static(serial):
            w = wp.tid()
            lo = 0
            hi = wp.max(wp.max(obj.particle_q.shape[1], obj.edge_voigt_fraction.shape[1]), bodies.sphere_q.shape[1])
        else:
            w, k = wp.tid()
            lo = k
            hi = k + 1
        if wp.static(guarded):
            if watchdog.fail_step[w] != NO_FAILURE:
                return  # a failed world is frozen where it failed
        for i in range(lo, hi):
            if i < obj.particle_q.shape[1]:
                point_stage(w, i, rest, params, obj, watchdog, rk, dt, b_i, alpha_next)
            if wp.static(edges):
                if i < obj.edge_voigt_fraction.shape[1]:
                    edge_stage(w, i, obj, rk, dt, b_i, alpha_next)
            if wp.static(spheres):
                if i < bodies.sphere_q.shape[1]:
                    sphere_stage(w, i, params, bodies, record, watchdog, rk, dt, b_i, alpha_next)

    return rk_stage
