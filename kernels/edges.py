"""Three-element edges (docs/model.md §2): a Voigt element (kv || cv) in series with a damper cd.

One thread per (world, edge); the edge force is scattered atomically into both end points.
"""

import functools

import warp as wp

from .common import FAIL_EDGE, NO_FAILURE, helpers, types
from .roles import roles


@functools.cache
def edge_math_func(scalar, axial: bool, force_clamp: bool):
    """The three-element edge of docs/model.md §2 as a pure function: (force on i, da/dt)."""
    _, vec3 = types(scalar)

    @wp.func(inline=True)
    def edge_math(xi: vec3, xj: vec3, vi: vec3, vj: vec3, a: scalar, rest: scalar, kv: scalar, cv: scalar,
                  cd: scalar):
        d = xj - xi
        length = wp.length(d)
        e1 = d * (scalar(1.0) / length)
        rel_v = vj - vi
        length_rate = wp.dot(rel_v, e1)  # signed Xdot
        stretch = a * length - rest
        da = (-kv * stretch - length_rate * (cv * a - cd * (scalar(1.0) - a))) / (length * (cv + cd))
        f1 = kv * stretch * e1
        if wp.static(axial):
            f2 = cv * (da * length + a * length_rate) * e1
        else:
            f2 = cv * (da * length * e1 + a * rel_v)
        force = f1 + f2
        if wp.static(force_clamp):
            f2_norm = wp.length(f2)
            if wp.length(f1) < f2_norm and f2_norm > scalar(1.0e-6):
                force = vec3(scalar(0.0))
        return force, da

    return edge_math


def edge_kernel(features, *, watchdog: bool, update_state: bool = True, apply_force: bool = True):
    """The edge kernel of a feature set (``kernels.features.Features``): one thread per (world, edge).

    Args:
        watchdog: check every force and record a failure (docs/model.md §9).
        update_state: integrate the Voigt fraction a += dt da in the same thread (start-of-step reading).
        apply_force: scatter the force (False for the end-of-step state update, which only integrates a).
    """
    return _edge_kernel(features.scalar, features.axial, features.force_clamp, update_state, apply_force, watchdog,
                        features.materials, features.fracture)


@functools.cache
def _edge_kernel(scalar, axial: bool, force_clamp: bool, update_state: bool, apply_force: bool, watchdog: bool,
                 materials: bool = False, fracture: bool = False):
    """Build the edge kernel.

    Args:
        axial: ``voigt_damping = "axial"`` (f2 along the edge only) instead of the paper's full relative velocity.
        force_clamp: ``paper_force_clamp``: F = 0 when |f1| < |f2| and |f2| > 1e-6 N.
        update_state: integrate the Voigt fraction a += dt da in the same thread (start-of-step reading).
        apply_force: scatter the force (False for the end-of-step state update, which only integrates a).
        materials: each object its own material (``Rest.material`` by ``Elements.edge_object``).
        fracture: a broken edge (``obj.edge_active`` 0) acts no more, its Voigt fraction frozen; an edge whose
            start-of-step length reaches its limits (``rest.edge_limits``) breaks here, before it acts
            (docs/cutting.md §2). Only where the force is applied (the end-of-step state update tests nothing).
    """
    guarded = watchdog  # the static flag: kernel arguments named watchdog are the Watchdog struct
    h = helpers(scalar)
    R = roles(scalar)
    param_row, world_of, bad_vec, record_failure = h.param_row, h.world_of, h.bad_vec, h.record_failure
    edge_math = edge_math_func(scalar, axial, force_clamp)

    @wp.func(inline=True)
    def edge_forces_element(w: int, e: int, elements: R.Elements, rest: R.Rest, params: R.Params,
                            obj: R.ObjectState, watchdog: R.Watchdog, dt: scalar):
        """Edge e of world w: its force scattered into both end points, its Voigt fraction advanced in place."""
        if wp.static(fracture):
            if obj.edge_active[w, e] == 0:
                return
        i = elements.edge_indices[e, 0]
        j = elements.edge_indices[e, 1]
        if wp.static(fracture and apply_force):
            lim = rest.edge_limits[param_row(rest.edge_limits, w), e]  # (long, short, (1 - a0) X0, tol)
            x = wp.length(obj.particle_q[w, j] - obj.particle_q[w, i])
            damper = (scalar(1.0) - obj.edge_voigt_fraction[w, e]) * x
            if x >= lim[0] or x <= lim[1] or wp.abs(damper - lim[2]) >= lim[3]:
                frozen = False
                if wp.static(guarded):
                    frozen = watchdog.fail_step[w] != NO_FAILURE
                if not frozen:
                    obj.edge_active[w, e] = 0
                    obj.last_break[w] = watchdog.world_step[w]  # every breaking edge writes the same value
                    return
        world = world_of(params, w)
        kv = world.kv
        cv = world.cv
        cd = world.cd
        if wp.static(materials):
            mat = rest.material[param_row(rest.material, w), elements.edge_object[e]]
            kv = mat.kv
            cv = mat.cv
            cd = mat.cd
        rest_length = rest.edge_rest_voigt_length[param_row(rest.edge_rest_voigt_length, w), e]
        a = obj.edge_voigt_fraction[w, e]
        force, da = edge_math(obj.particle_q[w, i], obj.particle_q[w, j], obj.particle_qd[w, i],
                              obj.particle_qd[w, j], a, rest_length, kv, cv, cd)
        if wp.static(apply_force):
            if wp.static(guarded):
                if bad_vec(force, watchdog.force_limit):
                    record_failure(watchdog, w, FAIL_EDGE)
            wp.atomic_add(obj.particle_f, w, i, force)
            wp.atomic_sub(obj.particle_f, w, j, force)
        if wp.static(update_state):
            if wp.static(guarded):
                if watchdog.fail_step[w] != NO_FAILURE:
                    return  # a failed world is frozen where it failed: its Voigt fractions too
            obj.edge_voigt_fraction[w, e] = a + dt * da

    @wp.kernel(module="unique", enable_backward=False)
    def edge_forces(elements: R.Elements, rest: R.Rest, params: R.Params, obj: R.ObjectState,
                    watchdog: R.Watchdog, dt: scalar):
        w, e = wp.tid()
        edge_forces_element(w, e, elements, rest, params, obj, watchdog, dt)

    edge_forces.element = edge_forces_element
    return edge_forces
