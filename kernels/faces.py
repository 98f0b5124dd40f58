"""Area preservation on surface triangles (docs/model.md §3). One thread per (world, triangle)."""

import functools

import warp as wp

from .common import FAIL_TRIANGLE, helpers, types
from .roles import roles


@functools.cache
def tri_math_func(scalar, gradient: bool):
    """Area preservation of one surface triangle (docs/model.md §3) as a pure function: forces on (A, B, C)."""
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


def area_kernel(features, *, watchdog: bool):
    """The area-preservation kernel of a feature set: one thread per (world, surface triangle)."""
    return _area_kernel(features.scalar, features.gradient, watchdog, features.materials, features.fracture)


@functools.cache
def _area_kernel(scalar, gradient: bool, watchdog: bool, materials: bool = False, fracture: bool = False):
    """``gradient`` selects ``shape_forces = "gradient"`` (energy gradient, scaled by the rest mean |dA/dx|);
    ``materials``: each object its own k_area; ``fracture``: a triangle whose tet is gone (``obj.tri_active`` 0)
    has no area term (docs/cutting.md)."""
    guarded = watchdog  # the static flag: kernel arguments named watchdog are the Watchdog struct
    h = helpers(scalar)
    R = roles(scalar)
    param_row, world_of, bad_vec, record_failure = h.param_row, h.world_of, h.bad_vec, h.record_failure
    tri_math = tri_math_func(scalar, gradient)

    @wp.func(inline=True)
    def area_forces_element(w: int, t: int, elements: R.Elements, rest: R.Rest, params: R.Params,
                            obj: R.ObjectState, watchdog: R.Watchdog):
        if wp.static(fracture):
            if obj.tri_active[w, t] == 0:
                return
        ia = elements.tri_indices[t, 0]
        ib = elements.tri_indices[t, 1]
        ic = elements.tri_indices[t, 2]
        g = param_row(rest.tri_rest_area, w)
        k_area = world_of(params, w).k_area
        if wp.static(materials):  # each object its own material
            k_area = rest.material[param_row(rest.material, w), elements.tri_object[t]].k_area
        fa, fb, fc = tri_math(obj.particle_q[w, ia], obj.particle_q[w, ib], obj.particle_q[w, ic],
                              rest.tri_rest_area[g, t], k_area, rest.tri_rest_grad[g, t])
        if wp.static(guarded):
            if bad_vec(fa, watchdog.force_limit) or bad_vec(fb, watchdog.force_limit):
                record_failure(watchdog, w, FAIL_TRIANGLE)
        wp.atomic_add(obj.particle_f, w, ia, fa)
        wp.atomic_add(obj.particle_f, w, ib, fb)
        wp.atomic_add(obj.particle_f, w, ic, fc)

    @wp.kernel(module="unique", enable_backward=False)
    def area_forces(elements: R.Elements, rest: R.Rest, params: R.Params, obj: R.ObjectState,
                    watchdog: R.Watchdog):
        w, t = wp.tid()
        area_forces_element(w, t, elements, rest, params, obj, watchdog)

    area_forces.element = area_forces_element
    return area_forces
