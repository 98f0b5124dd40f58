"""Fused step kernels: the same per-element functions as the one-kernel-per-element-type path, in three launches.

``step_forces`` runs edges, surface triangles, tets and the face, edge and vertex contacts of every sphere in
one launch (a thread per element or contact feature, its kind picked by the thread's index range, forces
scattered atomically); ``integrate_points`` updates the points; ``finish_step`` integrates the spheres of a
world and advances its step counter (one thread per world, so no other thread of the step reads the counter
while it changes).

``serial`` variants (for the CPU, where Warp runs a launch's threads one after another) give each world one
thread that loops over its elements: the same arithmetic in the same order, without the per-thread cost.
"""

import functools

import warp as wp

from .common import NO_FAILURE, types
from .contact import face_contact_kernel, feature_contact_kernels
from .edges import edge_kernel
from .faces import area_kernel
from .integrate import point_kernel, sphere_kernel
from .tets import volume_kernel


@functools.cache
def element_dispatch(scalar, axial, force_clamp, gradient, watchdog):
    """Element k of a world: edges first, then surface triangles, then tets."""
    _, vec3 = types(scalar)
    edge_el = edge_kernel(scalar, axial, force_clamp, True, True, watchdog).element
    area_el = area_kernel(scalar, gradient, watchdog).element
    vol_el = volume_kernel(scalar, gradient, watchdog).element

    @wp.func(inline=True)
    def one_element(
        w: int, k: int, edge_count: int, tri_count: int, edge_indices: wp.array2d(dtype=wp.int32),
        edge_rest_voigt_length: wp.array2d(dtype=scalar), tri_indices: wp.array2d(dtype=wp.int32),
        tri_rest_area: wp.array2d(dtype=scalar), tri_rest_grad: wp.array2d(dtype=scalar),
        tet_indices: wp.array2d(dtype=wp.int32), tet_rest_volume: wp.array2d(dtype=scalar),
        tet_rest_grad: wp.array2d(dtype=scalar), world_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3), particle_qd: wp.array2d(dtype=vec3), dt: scalar, force_limit: scalar,
        world_step: wp.array(dtype=wp.int32), edge_voigt_fraction: wp.array2d(dtype=scalar),
        particle_f: wp.array2d(dtype=vec3), fail_step: wp.array(dtype=wp.int32), fail_kind: wp.array(dtype=wp.int32),
    ):
        if k < edge_count:
            edge_el(w, k, edge_indices, edge_rest_voigt_length, world_params, particle_q, particle_qd, dt,
                    force_limit, world_step, edge_voigt_fraction, particle_f, fail_step, fail_kind)
        elif k < edge_count + tri_count:
            area_el(w, k - edge_count, tri_indices, tri_rest_area, tri_rest_grad, world_params, particle_q,
                    force_limit, world_step, particle_f, fail_step, fail_kind)
        else:
            vol_el(w, k - edge_count - tri_count, tet_indices, tet_rest_volume, tet_rest_grad, world_params,
                   particle_q, force_limit, world_step, particle_f, fail_step, fail_kind)

    return one_element


@functools.cache
def contact_dispatch(scalar, textured, bary_tol, coincide_tol, watchdog):
    """Contact feature k of sphere s: faces first, then surface edges, then surface vertices."""
    vec2, vec3 = types(scalar)
    face_el = face_contact_kernel(scalar, textured, bary_tol, coincide_tol, watchdog).element
    ek, vk = feature_contact_kernels(scalar, bary_tol, watchdog)
    edge_el, vert_el = ek.element, vk.element

    @wp.func(inline=True)
    def one_contact(
        w: int, s: int, k: int, tri_count: int, sedge_count: int,
        tri_indices: wp.array2d(dtype=wp.int32), tri_uv: wp.array2d(dtype=vec2),
        tri_textured: wp.array(dtype=wp.int32), tri_nbr_offsets: wp.array(dtype=wp.int32),
        tri_nbr: wp.array(dtype=wp.int32), height_map: wp.array2d(dtype=scalar),
        normal_map: wp.array2d(dtype=vec3), sedge: wp.array2d(dtype=wp.int32),
        sedge_tris: wp.array2d(dtype=wp.int32), svert: wp.array(dtype=wp.int32),
        svert_offsets: wp.array(dtype=wp.int32), svert_tris: wp.array(dtype=wp.int32),
        world_params: wp.array2d(dtype=scalar), sphere_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3), particle_qd: wp.array2d(dtype=vec3), sphere_q: wp.array2d(dtype=vec3),
        sphere_qd: wp.array2d(dtype=vec3), force_limit: scalar, world_step: wp.array(dtype=wp.int32),
        particle_f: wp.array2d(dtype=vec3), sphere_f: wp.array2d(dtype=vec3),
        sphere_depth_max: wp.array2d(dtype=scalar), fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        if k < tri_count:
            face_el(w, s, k, tri_indices, tri_uv, tri_textured, tri_nbr_offsets, tri_nbr, height_map, normal_map,
                    world_params, sphere_params, particle_q, particle_qd, sphere_q, sphere_qd, force_limit,
                    world_step, particle_f, sphere_f, sphere_depth_max, fail_step, fail_kind)
        elif k < tri_count + sedge_count:
            edge_el(w, s, k - tri_count, tri_indices, sedge, sedge_tris, world_params, sphere_params, particle_q,
                    particle_qd, sphere_q, sphere_qd, force_limit, world_step, particle_f, sphere_f,
                    sphere_depth_max, fail_step, fail_kind)
        else:
            vert_el(w, s, k - tri_count - sedge_count, tri_indices, svert, svert_offsets, svert_tris, world_params,
                    sphere_params, particle_q, particle_qd, sphere_q, sphere_qd, force_limit, world_step, particle_f,
                    sphere_f, sphere_depth_max, fail_step, fail_kind)

    return one_contact


@functools.cache
def forces_kernel(scalar, axial, force_clamp, gradient, textured, bary_tol, coincide_tol, watchdog, serial,
                  elements: bool, contacts: bool):
    """Every force of a step in one launch: thread k of a world takes element k (edges, triangles, tets),
    then the contact features of each sphere. Both read only the start-of-step state and scatter into the
    force accumulators, so one launch holds them; on the CPU one thread per world runs elements then contacts."""
    vec2, vec3 = types(scalar)
    one_element = element_dispatch(scalar, axial, force_clamp, gradient, watchdog)
    one_contact = contact_dispatch(scalar, textured, bary_tol, coincide_tol, watchdog)

    @wp.func(inline=True)
    def one_item(
        w: int, k: int, n_el: int, edge_count: int, tri_count: int, tet_count: int,
        edge_indices: wp.array2d(dtype=wp.int32), edge_rest_voigt_length: wp.array2d(dtype=scalar),
        tri_indices: wp.array2d(dtype=wp.int32), tri_rest_area: wp.array2d(dtype=scalar),
        tri_rest_grad: wp.array2d(dtype=scalar), tet_indices: wp.array2d(dtype=wp.int32),
        tet_rest_volume: wp.array2d(dtype=scalar), tet_rest_grad: wp.array2d(dtype=scalar), face_count: int,
        sedge_count: int, feature_count: int, tri_uv: wp.array2d(dtype=vec2), tri_textured: wp.array(dtype=wp.int32),
        tri_nbr_offsets: wp.array(dtype=wp.int32), tri_nbr: wp.array(dtype=wp.int32),
        height_map: wp.array2d(dtype=scalar), normal_map: wp.array2d(dtype=vec3), sedge: wp.array2d(dtype=wp.int32),
        sedge_tris: wp.array2d(dtype=wp.int32), svert: wp.array(dtype=wp.int32),
        svert_offsets: wp.array(dtype=wp.int32), svert_tris: wp.array(dtype=wp.int32),
        world_params: wp.array2d(dtype=scalar), sphere_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3), particle_qd: wp.array2d(dtype=vec3), sphere_q: wp.array2d(dtype=vec3),
        sphere_qd: wp.array2d(dtype=vec3), dt: scalar, force_limit: scalar, world_step: wp.array(dtype=wp.int32),
        edge_voigt_fraction: wp.array2d(dtype=scalar), particle_f: wp.array2d(dtype=vec3),
        sphere_f: wp.array2d(dtype=vec3), sphere_depth_max: wp.array2d(dtype=scalar),
        fail_step: wp.array(dtype=wp.int32), fail_kind: wp.array(dtype=wp.int32),
    ):
        # item k of a world: its elements (edges, triangles, tets), then each sphere's contact features
        if k < n_el:
            if wp.static(elements):
                one_element(w, k, edge_count, tri_count, edge_indices, edge_rest_voigt_length, tri_indices,
                            tri_rest_area, tri_rest_grad, tet_indices, tet_rest_volume, tet_rest_grad, world_params,
                            particle_q, particle_qd, dt, force_limit, world_step, edge_voigt_fraction, particle_f,
                            fail_step, fail_kind)
        elif wp.static(contacts):
            c = k - n_el
            s = int(0)  # noqa: UP018 (a Warp loop variable needs its type)
            while c >= feature_count:  # at most a few spheres: no integer division
                c -= feature_count
                s += 1
            one_contact(w, s, c, face_count, sedge_count, tri_indices, tri_uv, tri_textured, tri_nbr_offsets, tri_nbr,
                        height_map, normal_map, sedge, sedge_tris, svert, svert_offsets, svert_tris, world_params,
                        sphere_params, particle_q, particle_qd, sphere_q, sphere_qd, force_limit, world_step,
                        particle_f, sphere_f, sphere_depth_max, fail_step, fail_kind)

    @wp.kernel(module="unique", enable_backward=False)
    def step_forces(
        edge_count: int,
        tri_count: int,
        tet_count: int,
        edge_indices: wp.array2d(dtype=wp.int32),
        edge_rest_voigt_length: wp.array2d(dtype=scalar),
        tri_indices: wp.array2d(dtype=wp.int32),
        tri_rest_area: wp.array2d(dtype=scalar),
        tri_rest_grad: wp.array2d(dtype=scalar),
        tet_indices: wp.array2d(dtype=wp.int32),
        tet_rest_volume: wp.array2d(dtype=scalar),
        tet_rest_grad: wp.array2d(dtype=scalar),
        face_count: int,  # contact features: faces, then surface edges, then surface vertices
        sedge_count: int,
        feature_count: int,
        tri_uv: wp.array2d(dtype=vec2),
        tri_textured: wp.array(dtype=wp.int32),
        tri_nbr_offsets: wp.array(dtype=wp.int32),
        tri_nbr: wp.array(dtype=wp.int32),
        height_map: wp.array2d(dtype=scalar),
        normal_map: wp.array2d(dtype=vec3),
        sedge: wp.array2d(dtype=wp.int32),
        sedge_tris: wp.array2d(dtype=wp.int32),
        svert: wp.array(dtype=wp.int32),
        svert_offsets: wp.array(dtype=wp.int32),
        svert_tris: wp.array(dtype=wp.int32),
        world_params: wp.array2d(dtype=scalar),
        sphere_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3),
        particle_qd: wp.array2d(dtype=vec3),
        sphere_q: wp.array2d(dtype=vec3),
        sphere_qd: wp.array2d(dtype=vec3),
        dt: scalar,
        force_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        edge_voigt_fraction: wp.array2d(dtype=scalar),
        particle_f: wp.array2d(dtype=vec3),
        sphere_f: wp.array2d(dtype=vec3),
        sphere_depth_max: wp.array2d(dtype=scalar),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        n_el = edge_count + tri_count + tet_count
        if wp.static(serial):
            w = wp.tid()
            for k in range(n_el + sphere_q.shape[1] * feature_count):
                one_item(w, k, n_el, edge_count, tri_count, tet_count, edge_indices, edge_rest_voigt_length,
                         tri_indices, tri_rest_area, tri_rest_grad, tet_indices, tet_rest_volume, tet_rest_grad,
                         face_count, sedge_count, feature_count, tri_uv, tri_textured, tri_nbr_offsets, tri_nbr,
                         height_map, normal_map, sedge, sedge_tris, svert, svert_offsets, svert_tris, world_params,
                         sphere_params, particle_q, particle_qd, sphere_q, sphere_qd, dt, force_limit, world_step,
                         edge_voigt_fraction, particle_f, sphere_f, sphere_depth_max, fail_step, fail_kind)
        else:
            w, k = wp.tid()
            one_item(w, k, n_el, edge_count, tri_count, tet_count, edge_indices, edge_rest_voigt_length, tri_indices,
                     tri_rest_area, tri_rest_grad, tet_indices, tet_rest_volume, tet_rest_grad, face_count,
                     sedge_count, feature_count, tri_uv, tri_textured, tri_nbr_offsets, tri_nbr, height_map,
                     normal_map, sedge, sedge_tris, svert, svert_offsets, svert_tris, world_params, sphere_params,
                     particle_q, particle_qd, sphere_q, sphere_qd, dt, force_limit, world_step, edge_voigt_fraction,
                     particle_f, sphere_f, sphere_depth_max, fail_step, fail_kind)

    return step_forces


@functools.cache
def points_serial_kernel(scalar, floor, friction, watchdog):
    _, vec3 = types(scalar)
    point_el = point_kernel(scalar, floor, friction, watchdog, 0).element

    @wp.kernel(module="unique", enable_backward=False)
    def integrate_points_serial(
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
        w = wp.tid()
        for i in range(particle_q.shape[1]):
            point_el(w, i, particle_inv_mass, world_params, dt, position_limit, world_step, particle_q, particle_qd,
                     particle_f, fail_step, fail_kind)

    return integrate_points_serial


@functools.cache
def finish_step_kernel(scalar, floor, friction, watchdog, last_substep):
    """Spheres of a world, then (on a step's last substep) record them and advance the world's step counter."""
    _, vec3 = types(scalar)
    sphere_el = sphere_kernel(scalar, floor, friction, watchdog, last_substep).element

    @wp.kernel(module="unique", enable_backward=False)
    def finish_step(
        sphere_params: wp.array2d(dtype=scalar),
        world_params: wp.array2d(dtype=scalar),
        sphere_target_q: wp.array2d(dtype=vec3),
        sphere_target_qd: wp.array2d(dtype=vec3),
        dt: scalar,
        position_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        record_origin: wp.array(dtype=wp.int32),
        sphere_q: wp.array2d(dtype=vec3),
        sphere_qd: wp.array2d(dtype=vec3),
        sphere_f: wp.array2d(dtype=vec3),
        history_q: wp.array3d(dtype=vec3),
        history_qd: wp.array3d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        w = wp.tid()
        for s in range(sphere_q.shape[1]):
            sphere_el(w, s, sphere_params, world_params, sphere_target_q, sphere_target_qd, dt, position_limit,
                      world_step, record_origin, sphere_q, sphere_qd, sphere_f, history_q, history_qd, fail_step,
                      fail_kind)
        if wp.static(last_substep):
            if fail_step[w] == NO_FAILURE:
                world_step[w] = world_step[w] + 1

    return finish_step
