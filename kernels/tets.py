"""Volume preservation on every tet (docs/model.md §4), either sign of V0. One thread per (world, tet)."""

import functools

import warp as wp

from .common import FAIL_TET, helpers, types
from .roles import roles


@functools.cache
def tet_math_func(scalar, gradient: bool):
    """Volume preservation of one tet (docs/model.md §4) as a pure function: the forces on (A, B, C, D)."""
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


def volume_kernel(features, *, watchdog: bool):
    """The volume-preservation kernel of a feature set: one thread per (world, tet)."""
    return _volume_kernel(features.scalar, features.gradient, watchdog, features.materials, features.fracture)


@functools.cache
def _volume_kernel(scalar, gradient: bool, watchdog: bool, materials: bool = False, fracture: bool = False):
    """``gradient`` selects ``shape_forces = "gradient"`` (energy gradient, scaled by the rest mean |dV/dx|);
    ``materials``: each object its own k_volume; ``fracture``: a gone tet (``obj.tet_active`` 0) has no volume
    term (docs/cutting.md)."""
    guarded = watchdog  # the static flag: kernel arguments named watchdog are the Watchdog struct
    h = helpers(scalar)
    R = roles(scalar)
    param_row, world_of, bad_vec, record_failure = h.param_row, h.world_of, h.bad_vec, h.record_failure
    tet_math = tet_math_func(scalar, gradient)

    @wp.func(inline=True)
    def volume_forces_element(w: int, t: int, elements: R.Elements, rest: R.Rest, params: R.Params,
                              obj: R.ObjectState, watchdog: R.Watchdog):
        if wp.static(fracture):
            if obj.tet_active[w, t] == 0:
                return
        ia = elements.tet_indices[t, 0]
        ib = elements.tet_indices[t, 1]
        ic = elements.tet_indices[t, 2]
        id = elements.tet_indices[t, 3]
        g = param_row(rest.tet_rest_volume, w)
        k_volume = world_of(params, w).k_volume
        if wp.static(materials):  # each object its own material
            k_volume = rest.material[param_row(rest.material, w), elements.tet_object[t]].k_volume
        fa, fb, fc, fd = tet_math(obj.particle_q[w, ia], obj.particle_q[w, ib], obj.particle_q[w, ic],
                                  obj.particle_q[w, id], rest.tet_rest_volume[g, t], k_volume,
                                  rest.tet_rest_grad[g, t])
        if wp.static(guarded):
            # every vertex force carries the same s = k (V - V0) / |V0|: a NaN, inf or runaway s shows in fa
            if bad_vec(fa, watchdog.force_limit):
                record_failure(watchdog, w, FAIL_TET)
        wp.atomic_add(obj.particle_f, w, ia, fa)
        wp.atomic_add(obj.particle_f, w, ib, fb)
        wp.atomic_add(obj.particle_f, w, ic, fc)
        wp.atomic_add(obj.particle_f, w, id, fd)

    @wp.kernel(module="unique", enable_backward=False)
    def volume_forces(elements: R.Elements, rest: R.Rest, params: R.Params, obj: R.ObjectState,
                      watchdog: R.Watchdog):
        w, t = wp.tid()
        volume_forces_element(w, t, elements, rest, params, obj, watchdog)

    volume_forces.element = volume_forces_element
    return volume_forces
