"""Object-object contact (several ``[[objects]]`` a world, issue 18; docs/model.md §5.12).

A surface point of one object inside another is pushed out: its nearest triangle among the *other* objects'
surface triangles (two passes of atomic minima over (world, surface point, triangle), lowest index on ties, as the
sphere's nearest-triangle pass), then, one thread per (world, surface point), inside by that triangle's closest
feature's pseudo-normal (the sphere contacts' rule, docs/model.md §5.6) -> the penalty of the sphere contacts
(``contact.stiffness``, ``contact.damping``, ``contact.damping_model``) along the way out, the point's force, and
its reaction on the triangle's three points by the closest point's weights (momentum conserved). Every object's
points meet every other's triangles, so food rests on food either way round.

With ``Features.self_contact`` (docs/cutting.md §9) "another object" is another *piece*: a triangle whose first
corner's published label (``Proximity.point_label``, kernels/components.py) differs from the point's (pieces of
one object, and the objects, whose tets never join, are pieces apart). It is one launch, ``object_contacts_pieces``,
a thread a (world, point) over its world's list of active faces (``Components.faces``, made once a step by the
labelling pass): a world in one piece (``Proximity.pieces`` 0) returns at once, where the three launches of a thread
a (world, point, declared face) would still start ``W N FF`` threads every step.
"""

import functools

import warp as wp

from .common import FAIL_CONTACT, NEAREST_NONE_D2, NEAREST_NONE_TRI, helpers, penalty_func, types
from .components import components_struct
from .contact import closest_feature_func, contact_tolerances
from .cut_surface import active_funcs, closest_feature_active_func
from .roles import roles


def object_contact_kernels(features, *, watchdog: bool):
    """``object_nearest_distance``, ``object_nearest_triangle`` (a thread per (world, surface point, triangle))
    and ``object_contacts`` (a thread per (world, surface point)) of a feature set (without self_contact)."""
    return _object_contact_kernels(features.scalar, contact_tolerances(features.scalar)[0], watchdog,
                                   features.hunt_crossley, features.fracture)


def object_contact_pieces_kernel(features, *, watchdog: bool):
    """``object_contacts_pieces`` (``Features.self_contact``, a thread per (world, point), every device)."""
    return _object_contact_kernels(features.scalar, contact_tolerances(features.scalar)[0], watchdog,
                                   features.hunt_crossley, True, True)


@functools.cache
def _object_contact_kernels(scalar, bary_tol: float, watchdog: bool, hunt_crossley: bool, fracture: bool = False,
                            pieces: bool = False):
    # fracture (docs/cutting.md §4): every point against every active declared face of the other objects;
    # pieces (self_contact, docs/cutting.md §9): of the other pieces, by the published labels
    guarded = watchdog  # the static flag: kernel arguments named watchdog are the Watchdog struct
    _, vec3 = types(scalar)
    h = helpers(scalar)
    R = roles(scalar)
    world_of, triangle, closest_point_region = h.world_of, h.triangle, h.closest_point_region
    bad_vec, record_failure = h.bad_vec, h.record_failure
    closest_feature = closest_feature_func(scalar, bary_tol)
    penalty = penalty_func(scalar, hunt_crossley)
    tie = 1e-6 if scalar == wp.float32 else 1e-12  # as the sphere's nearest-triangle pass
    cut = active_funcs(scalar) if fracture else None
    closest_feature_active = closest_feature_active_func(scalar, bary_tol) if fracture else None

    @wp.func(inline=True)
    def candidate(w: int, k: int, t: int, elements: R.Elements, surface: R.Surface, obj: R.ObjectState):
        """|x - q|^2 of surface point k to triangle t of another object; -1 where t is its own object's or too
        far to matter (more than about three triangle sizes: a point that deep inside is a failed run anyway)."""
        d2 = scalar(-1.0)
        if wp.static(pieces):
            other = True  # the caller compared the labels
        else:
            other = surface.tri_object[t] != surface.svert_object[k]
        if wp.static(fracture):
            other = other and surface.face_side[w, t] != 0
        if other:
            p = obj.particle_q[w, surface.svert[k]]
            if wp.static(fracture):
                x0, x1, x2 = cut.points(surface, obj, w, t)
            else:
                x0, x1, x2 = triangle(elements, obj, w, t)
            d0 = p - x0
            e1 = x1 - x0
            e2 = x2 - x0
            if wp.dot(d0, d0) <= scalar(8.0) * wp.max(wp.dot(e1, e1), wp.dot(e2, e2)):
                b, region = closest_point_region(p, x0, x1, x2)
                g = p - (b[0] * x0 + b[1] * x1 + b[2] * x2)
                d2 = wp.dot(g, g)
        return d2

    @wp.func(inline=True)
    def another_piece(w: int, k: int, t: int, surface: R.Surface, proximity: R.Proximity):
        """Face t is of another piece than surface point k (self_contact; declared faces, every point)."""
        return (proximity.point_label[w, surface.svert[k]] != proximity.point_label[w, surface.face_indices[t, 0]]
                and surface.face_side[w, t] != 0)

    @wp.func(inline=True)
    def push_out(w: int, k: int, t: int, elements: R.Elements, surface: R.Surface, params: R.Params,
                 obj: R.ObjectState, watchdog: R.Watchdog):
        """Surface point k against its nearest triangle t of the others: the penalty where it is inside."""
        i = surface.svert[k]
        p = obj.particle_q[w, i]
        if wp.static(fracture):
            if not cut.on_surface(surface, w, i):
                return  # a point of the active surface only
            q, b, axis = closest_feature_active(p, t, w, surface, obj)
        else:
            q, b, axis = closest_feature(p, t, w, elements, surface, obj)
        if wp.dot(p - q, axis) >= scalar(0.0):
            return  # outside the other object
        way_out = q - p
        depth = wp.length(way_out)
        if depth <= scalar(0.0):
            return
        n = way_out / depth
        if wp.static(fracture):
            i0, i1, i2 = cut.corners(surface, w, t)
        else:
            i0 = elements.tri_indices[t, 0]
            i1 = elements.tri_indices[t, 1]
            i2 = elements.tri_indices[t, 2]
        vq = obj.particle_qd[w, i0] * b[0] + obj.particle_qd[w, i1] * b[1] + obj.particle_qd[w, i2] * b[2]
        world = world_of(params, w)
        vn = wp.dot(obj.particle_qd[w, i] - vq, n)  # separating (along the way out) > 0
        force = penalty(world.k_contact, world.c_contact, depth, vn, world.contact_damping_depth) * n
        if wp.static(guarded):
            if bad_vec(force, watchdog.force_limit):
                record_failure(watchdog, w, FAIL_CONTACT)
        wp.atomic_add(obj.particle_f, w, i, force)
        wp.atomic_sub(obj.particle_f, w, i0, force * b[0])
        wp.atomic_sub(obj.particle_f, w, i1, force * b[1])
        wp.atomic_sub(obj.particle_f, w, i2, force * b[2])

    @wp.kernel(module="unique", enable_backward=False)
    def object_nearest_distance(elements: R.Elements, surface: R.Surface, obj: R.ObjectState,
                                proximity: R.Proximity):
        w, k, t = wp.tid()
        d2 = candidate(w, k, t, elements, surface, obj)
        if d2 >= scalar(0.0):
            wp.atomic_min(proximity.svert_nearest_d2, w, k, d2)

    @wp.kernel(module="unique", enable_backward=False)
    def object_nearest_triangle(elements: R.Elements, surface: R.Surface, obj: R.ObjectState,
                                proximity: R.Proximity):
        w, k, t = wp.tid()
        d2 = candidate(w, k, t, elements, surface, obj)
        least = proximity.svert_nearest_d2[w, k]
        if d2 >= scalar(0.0) and d2 <= least + scalar(tie) * least:
            wp.atomic_min(proximity.svert_nearest_tri, w, k, t)

    @wp.kernel(module="unique", enable_backward=False)
    def object_contacts(elements: R.Elements, surface: R.Surface, params: R.Params, obj: R.ObjectState,
                        proximity: R.Proximity, watchdog: R.Watchdog):
        w, k = wp.tid()
        t = proximity.svert_nearest_tri[w, k]
        proximity.svert_nearest_d2[w, k] = scalar(NEAREST_NONE_D2)
        proximity.svert_nearest_tri[w, k] = NEAREST_NONE_TRI
        if t == NEAREST_NONE_TRI:
            return
        push_out(w, k, t, elements, surface, params, obj, watchdog)

    if pieces:
        C = components_struct()
        big = 1.0e30

        @wp.kernel(module="unique", enable_backward=False)
        def piece_boxes_reset(proximity: R.Proximity, components: C):
            w, i = wp.tid()
            if proximity.pieces[w] == 0:
                return
            proximity.piece_lo[w, i] = vec3(scalar(big))
            proximity.piece_hi[w, i] = vec3(scalar(-big))
            components.listed[w, i] = 0
            if i == 0:
                components.root_count[w] = 0

        @wp.kernel(module="unique", enable_backward=False)
        def piece_boxes(surface: R.Surface, obj: R.ObjectState, proximity: R.Proximity, components: C):
            """Each piece's box of its active surface points, at its label; the labels listed once."""
            w, i = wp.tid()
            if proximity.pieces[w] == 0 or not cut.on_surface(surface, w, i):
                return
            label = proximity.point_label[w, i]
            p = obj.particle_q[w, i]
            wp.atomic_min(proximity.piece_lo, w, label, p)
            wp.atomic_max(proximity.piece_hi, w, label, p)
            if wp.atomic_add(components.listed, w, label, 1) == 0:
                slot = wp.atomic_add(components.root_count, w, 1)
                components.roots[w, slot] = label

        @wp.func
        def in_another_box(w: int, p: vec3, own: int, proximity: R.Proximity, components: C):
            """A point outside every other piece's box is inside none of them (its contact would find nothing)."""
            found = bool(False)  # noqa: UP018 (a Warp loop variable needs its type)
            for j in range(components.root_count[w]):
                label = components.roots[w, j]
                if label != own:
                    lo = proximity.piece_lo[w, label]
                    hi = proximity.piece_hi[w, label]
                    if (p[0] >= lo[0] and p[1] >= lo[1] and p[2] >= lo[2] and p[0] <= hi[0] and p[1] <= hi[1]
                            and p[2] <= hi[2]):
                        found = True
            return found

        @wp.kernel(module="unique", enable_backward=False)
        def object_contacts_pieces(elements: R.Elements, surface: R.Surface, params: R.Params, obj: R.ObjectState,
                                   proximity: R.Proximity, watchdog: R.Watchdog, components: C):
            """A thread a (world, point): the nearest active face of another piece (the least distance, then the
            lowest face index within the tie, over the world's list of active faces: any order gives the same),
            then the contact of ``object_contacts``."""
            w, k = wp.tid()
            if proximity.pieces[w] == 0:
                return
            i = surface.svert[k]
            if not cut.on_surface(surface, w, i):
                return
            if not in_another_box(w, obj.particle_q[w, i], proximity.point_label[w, i], proximity, components):
                return
            count = components.face_count[w]
            least = scalar(NEAREST_NONE_D2)
            for j in range(count):
                t = components.faces[w, j]
                if another_piece(w, k, t, surface, proximity):
                    d2 = candidate(w, k, t, elements, surface, obj)
                    if d2 >= scalar(0.0) and d2 < least:
                        least = d2
            if least == scalar(NEAREST_NONE_D2):
                return
            nearest = int(NEAREST_NONE_TRI)  # noqa: UP018 (a Warp loop variable needs its type)
            for j in range(count):
                t = components.faces[w, j]
                if t < nearest and another_piece(w, k, t, surface, proximity):
                    d2 = candidate(w, k, t, elements, surface, obj)
                    if d2 >= scalar(0.0) and d2 <= least + scalar(tie) * least:
                        nearest = t
            push_out(w, k, nearest, elements, surface, params, obj, watchdog)

        return object_contacts_pieces, piece_boxes_reset, piece_boxes

    return object_nearest_distance, object_nearest_triangle, object_contacts
