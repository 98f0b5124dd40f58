"""Fused step kernels: the same per-element functions as the one-kernel-per-element-type path, in two launches.

``step_forces`` runs edges, surface triangles, tets and the face, edge and vertex contacts of every sphere in
one launch (a thread per element or contact feature, its kind picked by the thread's index range, forces
scattered atomically; both read only the start-of-step state) and snapshots each world's step count;
``update_step`` integrates every point (thread k < N) and the world's spheres (thread N), which also records
them and advances the step counter. Only that thread reads or writes ``world_step`` in the update: the others
record failures with the snapshot.

``serial`` variants (for the CPU, where Warp runs a launch's threads one after another) give each world one
thread that loops over its elements: the same arithmetic in the same order, without the per-thread cost.
"""

import functools

import warp as wp

from .common import NO_FAILURE, snapshot_step, types
from .contact import face_contact_kernel, feature_contact_kernels
from .edges import edge_kernel
from .faces import area_kernel
from .integrate import point_kernel, sphere_kernel
from .lattice import lattice_gather_func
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
        w: int, k: int, n_el: int, edge_count: int, tri_count: int,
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
        step_now: wp.array(dtype=wp.int32),  # out: the step count as this step begins (read by update_step)
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        n_el = edge_count + tri_count + tet_count
        if wp.static(serial):
            w = wp.tid()
            snapshot_step(w, world_step, step_now, fail_step)
            for k in range(n_el + sphere_q.shape[1] * feature_count):
                one_item(w, k, n_el, edge_count, tri_count, edge_indices, edge_rest_voigt_length,
                         tri_indices, tri_rest_area, tri_rest_grad, tet_indices, tet_rest_volume, tet_rest_grad,
                         face_count, sedge_count, feature_count, tri_uv, tri_textured, tri_nbr_offsets, tri_nbr,
                         height_map, normal_map, sedge, sedge_tris, svert, svert_offsets, svert_tris, world_params,
                         sphere_params, particle_q, particle_qd, sphere_q, sphere_qd, dt, force_limit, world_step,
                         edge_voigt_fraction, particle_f, sphere_f, sphere_depth_max, fail_step, fail_kind)
        else:
            w, k = wp.tid()
            if k == 0:
                snapshot_step(w, world_step, step_now, fail_step)
            one_item(w, k, n_el, edge_count, tri_count, edge_indices, edge_rest_voigt_length, tri_indices,
                     tri_rest_area, tri_rest_grad, tet_indices, tet_rest_volume, tet_rest_grad, face_count,
                     sedge_count, feature_count, tri_uv, tri_textured, tri_nbr_offsets, tri_nbr, height_map,
                     normal_map, sedge, sedge_tris, svert, svert_offsets, svert_tris, world_params, sphere_params,
                     particle_q, particle_qd, sphere_q, sphere_qd, dt, force_limit, world_step, edge_voigt_fraction,
                     particle_f, sphere_f, sphere_depth_max, fail_step, fail_kind)

    return step_forces


@functools.cache
def update_kernel(scalar, floor, friction, watchdog, last_substep, serial, lattice, scattered=True, part="all"):
    """Points and spheres of a step in one launch: thread k < N of a world integrates point k (on the lattice
    path after gathering its cell slots, and reading the force accumulator only where ``step_forces`` scattered
    into it: surface triangles or contacts), thread N integrates the world's spheres and, on a step's last
    substep, records them and advances the world's step counter.

    ``part`` splits the launch in two (CUDA): ``"points"`` (threads k < N only) and ``"spheres"`` (one thread a
    world, launched after it). A kernel's register count is that of its largest branch: the sphere thread's
    (coupling, floor, history) would set the points' and halve the warps an SM keeps resident, which a
    streaming update on a large lattice needs; a small scene keeps the one launch.

    No thread of this launch reads ``world_step`` but the one that advances it: failures are recorded with
    ``step_now``, the counter as the step began (written by ``step_forces``). A point failing while the counter
    advances may leave it one ahead of ``fail_step``; ``step_forces`` clamps it at the next step and the host
    reads ``min(world_step, fail_step)``.
    """
    _, vec3 = types(scalar)
    points = point_kernel(scalar, floor, friction, watchdog, 0)
    point_el, advance_point, advance_accumulated = points.element, points.advance, points.advance_accumulated
    sphere_el = sphere_kernel(scalar, floor, friction, watchdog, last_substep).element
    gather_point = lattice_gather_func(scalar)

    @wp.func(inline=True)
    def finish(
        w: int, sphere_params: wp.array2d(dtype=scalar), world_params: wp.array2d(dtype=scalar),
        sphere_target_q: wp.array2d(dtype=vec3), sphere_target_qd: wp.array2d(dtype=vec3), dt: scalar,
        position_limit: scalar, step_now: wp.array(dtype=wp.int32), world_step: wp.array(dtype=wp.int32),
        record_origin: wp.array(dtype=wp.int32), sphere_q: wp.array2d(dtype=vec3), sphere_qd: wp.array2d(dtype=vec3),
        sphere_f: wp.array2d(dtype=vec3), history_q: wp.array3d(dtype=vec3), history_qd: wp.array3d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32), fail_kind: wp.array(dtype=wp.int32),
    ):
        for s in range(sphere_q.shape[1]):
            sphere_el(w, s, sphere_params, world_params, sphere_target_q, sphere_target_qd, dt, position_limit,
                      step_now, record_origin, sphere_q, sphere_qd, sphere_f, history_q, history_qd, fail_step,
                      fail_kind)
        if wp.static(last_substep):
            if fail_step[w] == NO_FAILURE:
                world_step[w] = step_now[w] + 1

    @wp.func(inline=True)
    def lattice_point(
        w: int, k: int, nx: int, ny: int, row_width: int, segment: int, cell_forces: wp.array3d(dtype=vec3),
        segment_forces: wp.array3d(dtype=vec3), particle_inv_mass: wp.array2d(dtype=scalar),
        world_params: wp.array2d(dtype=scalar), dt: scalar, position_limit: scalar, step_now: wp.array(dtype=wp.int32),
        particle_q: wp.array2d(dtype=vec3), particle_qd: wp.array2d(dtype=vec3), particle_f: wp.array2d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32), fail_kind: wp.array(dtype=wp.int32),
    ):
        f = gather_point(w, k, nx, ny, row_width, segment, cell_forces, segment_forces)
        if wp.static(scattered):
            advance_accumulated(w, k, f, particle_inv_mass, world_params, dt, position_limit, step_now, particle_q,
                                particle_qd, particle_f, fail_step, fail_kind)
        else:
            advance_point(w, k, f, particle_inv_mass, world_params, dt, position_limit, step_now, particle_q,
                          particle_qd, fail_step, fail_kind)

    @wp.func(inline=True)
    def one_point(
        w: int, k: int, nx: int, ny: int, row_width: int, segment: int, cell_forces: wp.array3d(dtype=vec3),
        segment_forces: wp.array3d(dtype=vec3), particle_inv_mass: wp.array2d(dtype=scalar),
        world_params: wp.array2d(dtype=scalar), dt: scalar, position_limit: scalar, step_now: wp.array(dtype=wp.int32),
        particle_q: wp.array2d(dtype=vec3), particle_qd: wp.array2d(dtype=vec3), particle_f: wp.array2d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32), fail_kind: wp.array(dtype=wp.int32),
    ):
        if wp.static(lattice):
            # a failed world's stale cell slots are gathered, never stored (advance_point tests first)
            lattice_point(w, k, nx, ny, row_width, segment, cell_forces, segment_forces, particle_inv_mass,
                          world_params, dt, position_limit, step_now, particle_q, particle_qd, particle_f, fail_step,
                          fail_kind)
        else:
            point_el(w, k, particle_inv_mass, world_params, dt, position_limit, step_now, particle_q, particle_qd,
                     particle_f, fail_step, fail_kind)

    @wp.kernel(module="unique", enable_backward=False)
    def update_step(
        nx: int,
        ny: int,
        row_width: int,
        segment: int,
        cell_forces: wp.array3d(dtype=vec3),  # lattice path: the slots of kernels/lattice.py
        segment_forces: wp.array3d(dtype=vec3),
        particle_inv_mass: wp.array2d(dtype=scalar),
        world_params: wp.array2d(dtype=scalar),
        sphere_params: wp.array2d(dtype=scalar),
        sphere_target_q: wp.array2d(dtype=vec3),
        sphere_target_qd: wp.array2d(dtype=vec3),
        dt: scalar,
        position_limit: scalar,
        step_now: wp.array(dtype=wp.int32),
        world_step: wp.array(dtype=wp.int32),
        record_origin: wp.array(dtype=wp.int32),
        particle_q: wp.array2d(dtype=vec3),
        particle_qd: wp.array2d(dtype=vec3),
        particle_f: wp.array2d(dtype=vec3),
        sphere_q: wp.array2d(dtype=vec3),
        sphere_qd: wp.array2d(dtype=vec3),
        sphere_f: wp.array2d(dtype=vec3),
        history_q: wp.array3d(dtype=vec3),
        history_qd: wp.array3d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        n = particle_q.shape[1]
        if wp.static(serial):
            w = wp.tid()
            for k in range(n):
                one_point(w, k, nx, ny, row_width, segment, cell_forces, segment_forces, particle_inv_mass,
                          world_params, dt, position_limit, step_now, particle_q, particle_qd, particle_f, fail_step,
                          fail_kind)
            finish(w, sphere_params, world_params, sphere_target_q, sphere_target_qd, dt, position_limit, step_now,
                   world_step, record_origin, sphere_q, sphere_qd, sphere_f, history_q, history_qd, fail_step,
                   fail_kind)
        else:
            w, k = wp.tid()
            if wp.static(part == "spheres"):
                finish(w, sphere_params, world_params, sphere_target_q, sphere_target_qd, dt, position_limit,
                       step_now, world_step, record_origin, sphere_q, sphere_qd, sphere_f, history_q, history_qd,
                       fail_step, fail_kind)
            elif k < n:
                one_point(w, k, nx, ny, row_width, segment, cell_forces, segment_forces, particle_inv_mass,
                          world_params, dt, position_limit, step_now, particle_q, particle_qd, particle_f, fail_step,
                          fail_kind)
            elif wp.static(part == "all"):
                finish(w, sphere_params, world_params, sphere_target_q, sphere_target_qd, dt, position_limit,
                       step_now, world_step, record_origin, sphere_q, sphere_qd, sphere_f, history_q, history_qd,
                       fail_step, fail_kind)

    return update_step
