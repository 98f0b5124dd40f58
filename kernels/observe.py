"""Observer kernels of the sweeps: outcomes reduced on the device, so no per-step history is kept."""

import functools

import warp as wp

from .common import types


@functools.cache
def observer_kernel(scalar):
    """Per world, after every step: the sweep outcomes of the observed sphere, reduced on the device."""

    _, vec3 = types(scalar)

    @wp.kernel(module="unique", enable_backward=False)
    def observe_sphere(
        sphere: int,  # index of the observed sphere in the world's spheres
        no_failure: int,
        world_step: wp.array(dtype=wp.int32),  # [W] steps completed
        fail_step: wp.array(dtype=wp.int32),  # [W]
        sphere_q: wp.array2d(dtype=vec3),  # [W, S] [m]
        sphere_qd: wp.array2d(dtype=vec3),  # [W, S] [m/s]
        sphere_depth_max: wp.array2d(dtype=scalar),  # [W, S] [m]
        start_q: wp.array(dtype=vec3),  # [W] sphere centre before the first step [m]
        sideways_max: wp.array(dtype=scalar),  # [W] out [m]
        contact_step: wp.array(dtype=wp.int32),  # [W] out, -1 until the first contact
        rebound_step: wp.array(dtype=wp.int32),  # [W] out, -1 until it first moves up after contact
        apex_y: wp.array(dtype=scalar),  # [W] out [m]
    ):
        w = wp.tid()
        if fail_step[w] != no_failure:
            return  # frozen where it failed; its outcomes are reported as not finite
        x = sphere_q[w, sphere]
        d = x - start_q[w]
        sideways_max[w] = wp.max(sideways_max[w], wp.sqrt(d[0] * d[0] + d[2] * d[2]))
        if contact_step[w] < 0:
            if sphere_depth_max[w, sphere] > scalar(0.0):
                contact_step[w] = world_step[w]
        if contact_step[w] >= 0:
            if rebound_step[w] < 0:
                if sphere_qd[w, sphere][1] > scalar(0.0):
                    rebound_step[w] = world_step[w]
                    apex_y[w] = x[1]
            else:
                apex_y[w] = wp.max(apex_y[w], x[1])

    return observe_sphere


@functools.cache
def residual_kernel(scalar):
    """Per world: the largest series-damper change of length (the residual deformation), in float64."""

    _, vec3 = types(scalar)

    @wp.kernel(module="unique", enable_backward=False)
    def residual_max(
        edge_indices: wp.array2d(dtype=wp.int32),  # [E, 2]
        unit_length: wp.array(dtype=wp.float64),  # [E] rest length of the lattice with spacing 1
        spacing: wp.array(dtype=wp.float64),  # [W] [m]
        a0: wp.array(dtype=wp.float64),  # [W] initial Voigt fraction
        particle_q: wp.array2d(dtype=vec3),  # [W, N] [m]
        edge_voigt_fraction: wp.array2d(dtype=scalar),  # [W, E]
        residual: wp.array(dtype=wp.float64),  # [W] out: max |series-damper change of length| [m]
    ):
        # float64 from the float32 state, as analysis.plastic_deformation computes it; one thread loops a world
        w = wp.tid()
        worst = wp.float64(0.0)
        for k in range(edge_indices.shape[0]):
            pi = particle_q[w, edge_indices[k, 0]]
            pj = particle_q[w, edge_indices[k, 1]]
            dx = wp.float64(pj[0]) - wp.float64(pi[0])
            dy = wp.float64(pj[1]) - wp.float64(pi[1])
            dz = wp.float64(pj[2]) - wp.float64(pi[2])
            length = wp.sqrt(dx * dx + dy * dy + dz * dz)
            a = wp.float64(edge_voigt_fraction[w, k])
            elong = (wp.float64(1.0) - a) * length - (wp.float64(1.0) - a0[w]) * unit_length[k] * spacing[w]
            worst = wp.max(worst, wp.abs(elong))
        residual[w] = worst

    return residual_max


@functools.cache
def deformation_kernels(scalar, serial: bool):
    """Per point, for one world: mean |series-damper| (residual) and mean |Voigt| (recoverable) change of length
    of its edges [m], as ``analysis.point_plastic_deformation`` computes them: what a USD sample records.

    ``serial``: one thread loops the world's edges and points (CPU); else a thread per edge with atomics, then
    a thread per point.
    """
    _, vec3 = types(scalar)
    vec2 = wp.types.vector(2, scalar)

    @wp.func
    def edge_parts(e: int, w: int, edge_indices: wp.array2d(dtype=wp.int32), rest_length: wp.array(dtype=scalar),
                   a0: scalar, particle_q: wp.array2d(dtype=vec3), edge_voigt_fraction: wp.array2d(dtype=scalar)):
        i = edge_indices[e, 0]
        j = edge_indices[e, 1]
        length = wp.length(particle_q[w, j] - particle_q[w, i])
        voigt = edge_voigt_fraction[w, e] * length - a0 * rest_length[e]
        damper = (length - rest_length[e]) - voigt
        return i, j, vec2(wp.abs(damper), wp.abs(voigt))

    @wp.kernel(module="unique", enable_backward=False)
    def deformation_serial(
        w: int,
        edge_indices: wp.array2d(dtype=wp.int32),
        rest_length: wp.array(dtype=scalar),  # [E] rest edge lengths X0 of this world [m]
        inv_count: wp.array(dtype=scalar),  # [N] 1 / edges at each point
        a0: scalar,
        particle_q: wp.array2d(dtype=vec3),
        edge_voigt_fraction: wp.array2d(dtype=scalar),
        accumulator: wp.array2d(dtype=vec2),  # [1, N] scratch, zero on entry and on exit
        deformation: wp.array2d(dtype=vec2),  # [W, N] out: (residual, recoverable) in row w
    ):
        for e in range(edge_indices.shape[0]):
            i, j, v = edge_parts(e, w, edge_indices, rest_length, a0, particle_q, edge_voigt_fraction)
            accumulator[0, i] = accumulator[0, i] + v
            accumulator[0, j] = accumulator[0, j] + v
        for p in range(inv_count.shape[0]):
            deformation[w, p] = accumulator[0, p] * inv_count[p]
            accumulator[0, p] = vec2(scalar(0.0))

    @wp.kernel(module="unique", enable_backward=False)
    def deformation_edges(
        w: int,
        edge_indices: wp.array2d(dtype=wp.int32),
        rest_length: wp.array(dtype=scalar),
        inv_count: wp.array(dtype=scalar),
        a0: scalar,
        particle_q: wp.array2d(dtype=vec3),
        edge_voigt_fraction: wp.array2d(dtype=scalar),
        accumulator: wp.array2d(dtype=vec2),
        deformation: wp.array2d(dtype=vec2),
    ):
        e = wp.tid()
        i, j, v = edge_parts(e, w, edge_indices, rest_length, a0, particle_q, edge_voigt_fraction)
        wp.atomic_add(accumulator, 0, i, v)
        wp.atomic_add(accumulator, 0, j, v)

    @wp.kernel(module="unique", enable_backward=False)
    def deformation_points(
        w: int,
        inv_count: wp.array(dtype=scalar),
        accumulator: wp.array2d(dtype=vec2),
        deformation: wp.array2d(dtype=vec2),
    ):
        p = wp.tid()
        deformation[w, p] = accumulator[0, p] * inv_count[p]
        accumulator[0, p] = vec2(scalar(0.0))

    if serial:
        return (deformation_serial,)
    return deformation_edges, deformation_points
