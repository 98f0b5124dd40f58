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

from .common import NO_FAILURE, helpers
from .contact import face_contact_kernel, feature_contact_kernels
from .edges import edge_kernel
from .faces import area_kernel
from .integrate import point_kernel, sphere_kernel
from .lattice import lattice_gather_func
from .roles import roles
from .tets import volume_kernel


@functools.cache
def element_dispatch(features, watchdog: bool):
    """Element k of a world: edges first, then surface triangles, then tets."""
    scalar = features.scalar
    R = roles(scalar)
    edge_el = edge_kernel(features, watchdog=watchdog).element
    area_el = area_kernel(features, watchdog=watchdog).element
    vol_el = volume_kernel(features, watchdog=watchdog).element

    @wp.func(inline=True)
    def one_element(w: int, k: int, counts: R.Counts, elements: R.Elements, rest: R.Rest, params: R.Params,
                    obj: R.ObjectState, watchdog: R.Watchdog, dt: scalar):
        if k < counts.edges:
            edge_el(w, k, elements, rest, params, obj, watchdog, dt)
        elif k < counts.edges + counts.tris:
            area_el(w, k - counts.edges, elements, rest, params, obj, watchdog)
        else:
            vol_el(w, k - counts.edges - counts.tris, elements, rest, params, obj, watchdog)

    return one_element


@functools.cache
def contact_dispatch(features, watchdog: bool):
    """Contact feature k of sphere s: faces first, then surface edges, then surface vertices."""
    R = roles(features.scalar)
    face_el = face_contact_kernel(features, watchdog=watchdog).element
    ek, vk = feature_contact_kernels(features, watchdog=watchdog)
    edge_el, vert_el = ek.element, vk.element

    @wp.func(inline=True)
    def one_contact(w: int, s: int, k: int, counts: R.Counts, elements: R.Elements, surface: R.Surface,
                    params: R.Params, obj: R.ObjectState, bodies: R.Bodies, watchdog: R.Watchdog):
        if k < counts.faces:
            face_el(w, s, k, elements, surface, params, obj, bodies, watchdog)
        elif k < counts.faces + counts.sedges:
            edge_el(w, s, k - counts.faces, elements, surface, params, obj, bodies, watchdog)
        else:
            vert_el(w, s, k - counts.faces - counts.sedges, elements, surface, params, obj, bodies, watchdog)

    return one_contact


@functools.cache
def forces_kernel(features, *, watchdog: bool, serial: bool, elements: bool = True, contacts: bool = True):
    """Every force of a step in one launch: thread k of a world takes element k (edges, triangles, tets),
    then the contact features of each sphere. Both read only the start-of-step state and scatter into the
    force accumulators, so one launch holds them; on the CPU one thread per world runs elements then contacts.
    ``elements`` / ``contacts`` compile either part in (a large scene on a GPU launches them apart)."""
    scalar = features.scalar
    R = roles(scalar)
    snapshot_step = helpers(scalar).snapshot_step
    one_element = element_dispatch(features, watchdog)
    one_contact = contact_dispatch(features, watchdog)
    edge_el = edge_kernel(features, watchdog=watchdog).element
    area_el = area_kernel(features, watchdog=watchdog).element
    vol_el = volume_kernel(features, watchdog=watchdog).element
    face_el = face_contact_kernel(features, watchdog=watchdog).element
    sedge_kernel, svert_kernel = feature_contact_kernels(features, watchdog=watchdog)
    sedge_el, svert_el = sedge_kernel.element, svert_kernel.element
    with_elements, with_contacts = elements, contacts

    @wp.func(inline=True)
    def one_item(w: int, k: int, counts: R.Counts, elements: R.Elements, rest: R.Rest, surface: R.Surface,
                 params: R.Params, obj: R.ObjectState, bodies: R.Bodies, watchdog: R.Watchdog, dt: scalar):
        # item k of a world: its elements (edges, triangles, tets), then each sphere's contact features
        n_el = counts.edges + counts.tris + counts.tets
        if k < n_el:
            if wp.static(with_elements):
                one_element(w, k, counts, elements, rest, params, obj, watchdog, dt)
        elif wp.static(with_contacts):
            feature_count = counts.faces + counts.sedges + counts.sverts
            c = k - n_el
            s = int(0)  # noqa: UP018 (a Warp loop variable needs its type)
            while c >= feature_count:  # at most a few spheres: no integer division
                c -= feature_count
                s += 1
            one_contact(w, s, c, counts, elements, surface, params, obj, bodies, watchdog)

    @wp.kernel(module="unique", enable_backward=False)
    def step_forces(counts: R.Counts, elements: R.Elements, rest: R.Rest, surface: R.Surface, params: R.Params,
                    obj: R.ObjectState, bodies: R.Bodies, watchdog: R.Watchdog, dt: scalar):
        """Also takes the step snapshot (``watchdog.step_now``), which ``update_step`` reads."""
        if wp.static(serial):
            # one thread a world (the CPU): a loop per kind, in the parallel layout's item order (the same sums)
            w = wp.tid()
            snapshot_step(w, watchdog)
            if wp.static(with_elements):
                for e in range(counts.edges):
                    edge_el(w, e, elements, rest, params, obj, watchdog, dt)
                for t in range(counts.tris):
                    area_el(w, t, elements, rest, params, obj, watchdog)
                for t in range(counts.tets):
                    vol_el(w, t, elements, rest, params, obj, watchdog)
            if wp.static(with_contacts):
                for s in range(bodies.sphere_q.shape[1]):
                    for t in range(counts.faces):
                        face_el(w, s, t, elements, surface, params, obj, bodies, watchdog)
                    for e in range(counts.sedges):
                        sedge_el(w, s, e, elements, surface, params, obj, bodies, watchdog)
                    for v in range(counts.sverts):
                        svert_el(w, s, v, elements, surface, params, obj, bodies, watchdog)
        else:
            w, k = wp.tid()
            if k == 0:
                snapshot_step(w, watchdog)
            one_item(w, k, counts, elements, rest, surface, params, obj, bodies, watchdog, dt)

    return step_forces


@functools.cache
def world_end_func(features, *, watchdog: bool, last_substep: bool):
    """``finish(w, params, bodies, record, watchdog, dt)``: a world's spheres integrated (and recorded on a step's
    last substep), then, on that substep, its step counter advanced unless it failed: the end of every point
    update (``update_step``, the tile path's ``tile_faces``)."""
    scalar = features.scalar
    R = roles(scalar)
    sphere_el = sphere_kernel(features, watchdog=watchdog, records=last_substep, snapshot=True).element

    @wp.func(inline=True)
    def finish(w: int, params: R.Params, bodies: R.Bodies, record: R.Record, watchdog: R.Watchdog, dt: scalar):
        for s in range(bodies.sphere_q.shape[1]):
            sphere_el(w, s, params, bodies, record, watchdog, dt)
        if wp.static(last_substep):
            if watchdog.fail_step[w] == NO_FAILURE:
                watchdog.world_step[w] = watchdog.step_now[w] + 1

    return finish


@functools.cache
def update_kernel(features, *, watchdog: bool, last_substep: bool, serial: bool, lattice: bool | str,
                  scattered: bool = True, part: str = "all"):
    """Points and spheres of a step in one launch: thread k < N of a world integrates point k (on the lattice
    path after gathering its cell slots, and reading the force accumulator only where ``step_forces`` scattered
    into it: surface triangles or contacts), thread N integrates the world's spheres and, on a step's last
    substep, records them and advances the step counter. ``lattice = "masked"``: the lattice path of a cell-masked
    lattice (kernels/lattice.py), whose points gather the slots of their grid points.

    ``part`` splits the launch in two (CUDA): ``"points"`` (threads k < N only) and ``"spheres"`` (one thread a
    world, launched after it). A kernel's register count is that of its largest branch: the sphere thread's
    (coupling, floor, history) would set the points' and halve the warps an SM keeps resident, which a
    streaming update on a large lattice needs; a small scene keeps the one launch.

    No thread of this launch reads ``world_step`` but the one that advances it: failures are recorded with
    ``step_now``, the counter as the step began (written by ``step_forces``). A point failing while the counter
    advances may leave it one ahead of ``fail_step``; ``step_forces`` clamps it at the next step and the host
    reads ``min(world_step, fail_step)``.
    """
    if part not in ("all", "points", "spheres"):
        raise ValueError(f"part must be 'all', 'points' or 'spheres', got {part!r}")
    scalar = features.scalar
    R = roles(scalar)
    points = point_kernel(features, watchdog=watchdog, snapshot=True)
    point_el, advance_point, advance_accumulated = points.element, points.advance, points.advance_accumulated
    finish = world_end_func(features, watchdog=watchdog, last_substep=last_substep)
    # lattice="masked": a cell-masked lattice's points (their grid points through grid.point_grid)
    gather_point = lattice_gather_func(scalar, masked=lattice == "masked")
    lattice = bool(lattice)

    @wp.func(inline=True)
    def one_point(w: int, k: int, grid: R.Grid, rest: R.Rest, params: R.Params, obj: R.ObjectState,
                  watchdog: R.Watchdog, dt: scalar):
        if wp.static(lattice):
            # a failed world's stale cell slots are gathered, never stored (advance_point tests first)
            f = gather_point(w, k, grid)
            if wp.static(scattered):
                advance_accumulated(w, k, f, rest, params, obj, watchdog, dt)
            else:
                advance_point(w, k, f, rest, params, obj, watchdog, dt)
        else:
            point_el(w, k, rest, params, obj, watchdog, dt)

    @wp.kernel(module="unique", enable_backward=False)
    def update_step(grid: R.Grid, rest: R.Rest, params: R.Params, obj: R.ObjectState, bodies: R.Bodies,
                    record: R.Record, watchdog: R.Watchdog, dt: scalar):
        n = obj.particle_q.shape[1]
        if wp.static(serial):
            w = wp.tid()
            for k in range(n):
                one_point(w, k, grid, rest, params, obj, watchdog, dt)
            finish(w, params, bodies, record, watchdog, dt)
        else:
            w, k = wp.tid()
            if wp.static(part == "spheres"):
                finish(w, params, bodies, record, watchdog, dt)
            elif k < n:
                one_point(w, k, grid, rest, params, obj, watchdog, dt)
            elif wp.static(part == "all"):
                finish(w, params, bodies, record, watchdog, dt)

    return update_step
