"""The pieces of a cut or broken object (Features.self_contact, docs/cutting.md §9): a component label per point,
computed on the device from the active tets, that the object-object contact (kernels/objects.py) takes as "the other
object".

Two points are in one piece when a chain of active tets joins them (a tet joins its four corners). The labelling
the contacts read (``Proximity.point_label``, *published*) is only ever replaced by a complete one: a labelling
with no active tet whose corners' labels differ. Such a labelling is constant on every piece, so it never puts one
piece in contact with itself; and since tets are only ever removed, pieces only split, so a published labelling
stays constant on every piece after later breaks too (it may then join two new pieces under one label: they do not
contact each other until the next labelling is published, never a false contact).

The working labelling (``work``) restarts from ``label = point index`` when the tets changed (``State.last_break``
of this or the last step: ``break_tets`` ran this step, or an edge broke and its tets go in the next) and nothing is
being computed, else at the end of the labelling in progress (a ``pending`` change). Each step runs
``LABEL_ROUNDS`` rounds of

- **hook** (a thread per (world, tet)): an active tet's least corner label ``m`` lowers (atomic minimum) each
  corner's entry of ``hooked`` and the entry of each corner's label (its root); a tet whose corner labels differ
  marks the round *dirty*; the least and greatest ``m`` of the round are kept (two pieces or more: they differ);
- **jump** (a thread per (world, point)): a point's label becomes the root of its ``hooked`` chain
  (``v = hooked[v]`` until it stays: ``hooked[v] <= v``, so it ends). A round that is not dirty publishes instead:
  its labels were complete at its start.

Both read only what the launch does not write (hook reads ``work``, jump reads ``hooked``) and combine by minima,
so the result is that of any thread order: the CPU (one thread a world running the same rounds) and a GPU publish
the same labelling in the same step. Labels only decrease and each round that is dirty lowers at least one, so a
labelling completes; with a fixed tet set its labels are each piece's least point index (tested against a NumPy
connected components after random cuts). The shipped scenes publish within the step that cut them
(tests/test_fragment_contact.py).

Last, a world of pieces lists its active faces (``faces``, ``face_count``: an atomic append, any order) for the
pieces' contact of the step's substeps (kernels/objects.py ``object_contacts_pieces``), in a step where the list
may have changed (``RELIST``): the faces change only in a step whose fracture pass removed tets, and the pieces
only when a labelling is published, both only while one is in progress (a break makes the step's control start or
flag one), so the list is rebuilt while ``BUSY`` (and where a world of pieces has none yet: several objects at
the start) and kept as it is otherwise: the same faces, and the contact's result does not depend on their order.

Nothing is allocated in a step: the arrays are State's (``point_label``, ``label_work``, ``label_hooked``,
``label_flags``, ``label_rounds``, ``pieces``, ``piece_faces``, ``piece_face_count``, and the contact's
``piece_roots``, ``piece_root_count``, ``piece_listed``, ``piece_lo``, ``piece_hi``), the launches are fixed and
captured; a world with nothing to label returns after a flag read.
"""

import functools

import warp as wp

from .common import NO_FAILURE
from .roles import roles

LABEL_ROUNDS = 3  # hook and jump rounds a step
# label_flags columns
BUSY = 0  # a working labelling is in progress
PENDING = 1  # the tets changed since it started: restart once it is published
RESTART = 2  # this step restarted it (the reset launch reads it)
PUBLISHED = 3  # a round of this step published it (the next step's control ends it)
RELIST = 4  # this step rebuilds the list of active faces (the list may have changed)
FLAG_COUNT = 5
ROUND_COLUMNS = 3  # label_rounds: dirty, least label, greatest label of each round
LABEL_NONE = 2147483647


@functools.cache
def components_struct():
    """The ``Components`` role struct (integers only: one for either scalar)."""

    @wp.struct
    class Components:
        """The pieces' labelling of each world (docs/cutting.md §9)."""

        label: wp.array2d(dtype=wp.int32)  # [W, N] the published labelling (Proximity.point_label)
        work: wp.array2d(dtype=wp.int32)  # [W, N] the labelling in progress
        hooked: wp.array2d(dtype=wp.int32)  # [W, N] the hook launch's minima (hooked[v] <= v)
        flags: wp.array2d(dtype=wp.int32)  # [W, FLAG_COUNT] BUSY, PENDING, RESTART, PUBLISHED, RELIST
        rounds: wp.array2d(dtype=wp.int32)  # [W, ROUND_COLUMNS * LABEL_ROUNDS] dirty, least, greatest
        pieces: wp.array(dtype=wp.int32)  # [W] 1 where the published labelling has two labels or more
        faces: wp.array2d(dtype=wp.int32)  # [W, FF] the active declared faces (a world of pieces; any order)
        face_count: wp.array(dtype=wp.int32)  # [W] how many
        roots: wp.array2d(dtype=wp.int32)  # [W, N] the labels of the pieces with a surface (any order)
        root_count: wp.array(dtype=wp.int32)  # [W] how many
        listed: wp.array2d(dtype=wp.int32)  # [W, N] a label is in roots (its box's first point lists it)
        # the GPU layout's conditions (warp_rheo/launch.py ``when``): [1] a world is labelling this step (its
        # rounds can act), [1] a world is in pieces (the pieces' boxes and contact can act)
        busy_any: wp.array(dtype=wp.int32)
        pieces_any: wp.array(dtype=wp.int32)

    return Components


@functools.cache
def label_kernels(scalar, serial: bool = False):
    """(label_control, label_reset, label_hook, label_jump, label_faces) of one scalar type (the ObjectState's);
    ``serial`` (the CPU): ``(label_step,)``, a thread a world running the same rounds, then listing the faces."""
    R = roles(scalar)
    C = components_struct()

    @wp.func
    def control(comp: C, obj: R.ObjectState, watchdog: R.Watchdog, w: int):
        """The flags at the step's start; whether the working labelling restarts now."""
        pending = comp.flags[w, PENDING]
        broke = obj.last_break[w]
        if broke >= 0 and broke >= watchdog.world_step[w] - 1:
            pending = 1  # break_tets ran this step, or an edge broke whose tets go next step
        busy = comp.flags[w, BUSY]
        if comp.flags[w, PUBLISHED] != 0:
            busy = 0
        restart = 0
        if busy == 0 and pending != 0:
            restart = 1
            busy = 1
            pending = 0
        comp.flags[w, BUSY] = busy
        comp.flags[w, PENDING] = pending
        comp.flags[w, RESTART] = restart
        comp.flags[w, PUBLISHED] = 0
        # the faces change (a break) and the pieces change (a publish) only while busy
        relist = 0
        if busy != 0 or (comp.pieces[w] != 0 and comp.face_count[w] == 0):
            relist = 1
            comp.face_count[w] = 0
        comp.flags[w, RELIST] = relist
        for r in range(LABEL_ROUNDS):
            comp.rounds[w, ROUND_COLUMNS * r] = 0
            comp.rounds[w, ROUND_COLUMNS * r + 1] = LABEL_NONE
            comp.rounds[w, ROUND_COLUMNS * r + 2] = -1
        return restart

    @wp.func
    def hook(comp: C, elements: R.Elements, obj: R.ObjectState, w: int, t: int, r: int):
        if obj.tet_active[w, t] == 0:
            return
        c0 = elements.tet_indices[t, 0]
        c1 = elements.tet_indices[t, 1]
        c2 = elements.tet_indices[t, 2]
        c3 = elements.tet_indices[t, 3]
        l0 = comp.work[w, c0]
        l1 = comp.work[w, c1]
        l2 = comp.work[w, c2]
        l3 = comp.work[w, c3]
        m = wp.min(wp.min(l0, l1), wp.min(l2, l3))
        if wp.max(wp.max(l0, l1), wp.max(l2, l3)) != m:
            comp.rounds[w, ROUND_COLUMNS * r] = 1  # every writer writes 1
        # the least and greatest tet label (a read first: the value only moves toward m's side, so a stale read
        # at worst issues an atomic that changes nothing)
        if m < comp.rounds[w, ROUND_COLUMNS * r + 1]:
            wp.atomic_min(comp.rounds, w, ROUND_COLUMNS * r + 1, m)
        if m > comp.rounds[w, ROUND_COLUMNS * r + 2]:
            wp.atomic_max(comp.rounds, w, ROUND_COLUMNS * r + 2, m)
        # every corner (its own tet's m <= its label: hooked[c] ends at most its label) and each corner's root
        wp.atomic_min(comp.hooked, w, c0, m)
        wp.atomic_min(comp.hooked, w, c1, m)
        wp.atomic_min(comp.hooked, w, c2, m)
        wp.atomic_min(comp.hooked, w, c3, m)
        if l0 != m:
            wp.atomic_min(comp.hooked, w, l0, m)
        if l1 != m:
            wp.atomic_min(comp.hooked, w, l1, m)
        if l2 != m:
            wp.atomic_min(comp.hooked, w, l2, m)
        if l3 != m:
            wp.atomic_min(comp.hooked, w, l3, m)

    @wp.func
    def jump(comp: C, w: int, i: int, r: int):
        if comp.rounds[w, ROUND_COLUMNS * r] == 0:  # complete at the round's start: publish it
            comp.label[w, i] = comp.work[w, i]
            if i == 0:
                comp.flags[w, PUBLISHED] = 1
                pieces = int(0)  # noqa: UP018 (a Warp variable assigned in a branch needs its type)
                if comp.rounds[w, ROUND_COLUMNS * r + 2] > comp.rounds[w, ROUND_COLUMNS * r + 1]:
                    pieces = 1
                comp.pieces[w] = pieces
            return
        v = comp.hooked[w, i]
        while comp.hooked[w, v] != v:
            v = comp.hooked[w, v]
        comp.work[w, i] = v

    @wp.func
    def list_face(comp: C, surface: R.Surface, w: int, f: int):
        """A world of pieces lists its active faces for the pieces' contact (kernels/objects.py)."""
        if comp.flags[w, RELIST] != 0 and comp.pieces[w] != 0 and surface.face_side[w, f] != 0:
            slot = wp.atomic_add(comp.face_count, w, 1)
            comp.faces[w, slot] = f

    @wp.func
    def live(comp: C, watchdog: R.Watchdog, w: int):
        return watchdog.fail_step[w] == NO_FAILURE and comp.flags[w, BUSY] != 0

    if serial:
        @wp.kernel(module="unique", enable_backward=False)
        def label_step(elements: R.Elements, surface: R.Surface, obj: R.ObjectState, watchdog: R.Watchdog,
                       components: C):
            w = wp.tid()
            if watchdog.fail_step[w] != NO_FAILURE:
                return
            n = components.work.shape[1]
            if control(components, obj, watchdog, w) != 0:
                for i in range(n):
                    components.work[w, i] = i
                    components.hooked[w, i] = i
            if components.flags[w, BUSY] != 0:
                for r in range(LABEL_ROUNDS):
                    for t in range(elements.tet_indices.shape[0]):
                        hook(components, elements, obj, w, t, r)
                    for i in range(n):
                        jump(components, w, i, r)
            if components.flags[w, RELIST] != 0:
                for f in range(surface.face_indices.shape[0]):
                    list_face(components, surface, w, f)

        return (label_step,)

    @wp.kernel(module="unique", enable_backward=False)
    def label_control(obj: R.ObjectState, watchdog: R.Watchdog, components: C):
        """Also raises ``busy_any`` where the world labels this step (label_faces lowers it after the rounds) and
        lowers ``pieces_any`` (label_faces raises it again from the step's published pieces)."""
        w = wp.tid()
        if watchdog.fail_step[w] == NO_FAILURE:
            control(components, obj, watchdog, w)
            if components.flags[w, BUSY] != 0:
                wp.atomic_max(components.busy_any, 0, 1)
        if w == 0:
            components.pieces_any[0] = 0

    @wp.kernel(module="unique", enable_backward=False)
    def label_reset(watchdog: R.Watchdog, components: C):
        w, i = wp.tid()
        if watchdog.fail_step[w] == NO_FAILURE and components.flags[w, RESTART] != 0:
            components.work[w, i] = i
            components.hooked[w, i] = i

    @wp.kernel(module="unique", enable_backward=False)
    def label_hook(elements: R.Elements, obj: R.ObjectState, watchdog: R.Watchdog, components: C, label_round: int):
        w, t = wp.tid()
        if live(components, watchdog, w):
            hook(components, elements, obj, w, t, label_round)

    @wp.kernel(module="unique", enable_backward=False)
    def label_jump(watchdog: R.Watchdog, components: C, label_round: int):
        w, i = wp.tid()
        if live(components, watchdog, w):
            jump(components, w, i, label_round)

    @wp.kernel(module="unique", enable_backward=False)
    def label_faces(surface: R.Surface, watchdog: R.Watchdog, components: C):
        """Also the conditions after the rounds: ``pieces_any`` raised where a world is in pieces (failed or not:
        the boxes and the contact test only ``pieces``), ``busy_any`` lowered (the rounds have run)."""
        w, f = wp.tid()
        if watchdog.fail_step[w] == NO_FAILURE:
            list_face(components, surface, w, f)
        if f == 0:
            if components.pieces[w] != 0:
                wp.atomic_max(components.pieces_any, 0, 1)
            if w == 0:
                components.busy_any[0] = 0

    return label_control, label_reset, label_hook, label_jump, label_faces
