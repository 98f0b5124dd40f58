"""The tile step of the box lattice: a thread block per brick of columns, the point update fused in.

The lattice path (kernels/lattice.py) writes every column's forces on its cells' corners to memory (the cell
slots, 4 vec3 a point) and a second kernel gathers them and integrates each point: the slots make a round trip
to memory, and the positions and velocities are read twice. Here a thread block owns a brick of cells, ``TX x
TY`` columns (origins ``x0 .. x0 + TX - 1``, ``y0 .. y0 + TY - 1``) by ``segment`` layers (``z0 .. z1 - 1``); a
thread walks one column up its cells, like the lattice path's thread:

1. the block loads the next layer of its brick plus a one-point halo (``(TX + 1) (TY + 1)`` points, positions
   and velocities) into shared memory, each point once; barrier;
2. each thread takes its cell's top corners from shared memory (its bottom corners are the last cell's top, in
   registers), evaluates the cell's edges and tets with the lattice path's own ``cell_elements`` (the same
   ``@wp.func`` element math, its edges' Voigt fractions advanced in place: each is read and written by its
   owner cell only) and puts its 4 finished bottom-corner forces into the block's shared force slots; barrier;
3. each thread integrates its column's point of that layer with the point update's own functions
   (kernels/integrate.py ``advance_point`` / ``advance_accumulated``), its force the sum of the 4 columns'
   slots that hold it, in the lattice gather's order; positions and velocities are written once.

A brick-face point (a multiple of ``TX`` in x, of ``TY`` in y or of ``segment`` in z, not 0) takes forces from
cells of several blocks, and its position is read by several: no block may move it while another may still read
it, and no block has its whole force. Those points keep the lattice path's slot exchange: the columns that hold
a face point write its slots to ``grid.cell_forces`` / ``grid.segment_forces`` (the lattice layout, so that the
lattice gather reads them), and ``tile_faces`` integrates the face points after the tile launch. The interior
points are read and written by their own block only (a cell reads the points of its own origin's column and
the next, and the block's last columns' next points are the next brick's face), so they are updated in place
without a grid-wide barrier. A halo cell is never recomputed: every cell, and so every edge's Voigt fraction,
has one owner thread (recomputing the halo would read Voigt fractions that their owner may already have
advanced).

Shared memory on CUDA is a ``__shared__`` buffer of the kernel (``shared_buffer``); on the CPU, which runs a block
of several threads as Warp's cooperative fibers (``wp.config.enable_cpu_blocks``), a global scratch array with
one region per block stands in for it. Every thread of a block reaches every barrier (a padding column past the
lattice and a failed world's threads run the loop without touching memory).
"""

import functools

import warp as wp

from .common import NO_FAILURE, helpers, types
from .integrate import point_kernel
from .lattice import column_slot, lattice_forces_kernel, lattice_gather_func
from .persistent import _kernel_options, block_sync
from .roles import roles
from .step import world_end_func


def shared_bytes(scalar, tile_x: int, tile_y: int) -> int:
    """Bytes of shared memory a block of the tile kernel takes: a layer of positions and velocities with its halo
    and the 4 force slots of every column."""
    vec_bytes = 3 * (8 if scalar == wp.float64 else 4)
    return (2 * (tile_x + 1) * (tile_y + 1) + 4 * tile_x * tile_y) * vec_bytes


@functools.cache
def shared_buffer_func(nbytes: int):
    """``shared_buffer(fallback, block) -> uint64``: on CUDA the address of the block's ``__shared__`` buffer of
    ``nbytes``; on the CPU block ``block``'s region of the global scratch array at ``fallback``."""
    snippet = f"""
#if defined(__CUDA_ARCH__)
    __shared__ __align__(16) unsigned char buffer[{int(nbytes)}];
    return (uint64_t)(buffer);
#else
    return fallback + (uint64_t)block * (uint64_t){int(nbytes)};
#endif
"""

    @wp.func_native(snippet)
    def shared_buffer(fallback: wp.uint64, block: int) -> wp.uint64:
        ...

    return shared_buffer


def tile_kernel(features, *, watchdog: bool, tile_x: int, tile_y: int, snapshot: bool, scattered: bool,
                max_registers: int | None = None):
    """``tile_step(grid, rest, params, obj, watchdog, dt, tiles_x, tiles_y, scratch)``, launched over
    ``W tiles_x tiles_y segments`` blocks of ``tile_x tile_y`` threads (``tile_x`` even). ``snapshot``: it takes
    the step count as the step begins (no ``step_forces`` launch came before it); ``scattered``: the points add
    their force accumulator (``step_forces`` scattered the surface triangles or contacts into it)."""
    if tile_x < 2 or tile_x % 2 or tile_y < 1:
        raise ValueError(f"the tile must be an even tile_x >= 2 by tile_y >= 1 columns, got {tile_x} x {tile_y}")
    return _tile_kernel(features, watchdog, int(tile_x), int(tile_y), bool(snapshot), bool(scattered),
                        max_registers)


@functools.cache
def _tile_kernel(features, watchdog, TX, TY, snapshot, scattered, max_registers):
    f = features
    scalar = f.scalar
    guarded = watchdog
    edges_on = f.edges
    _, vec3 = types(scalar)
    mat83 = wp.types.matrix(shape=(8, 3), dtype=scalar)
    R = roles(scalar)
    h = helpers(scalar)
    param_row, world_of, snapshot_step = h.param_row, h.world_of, h.snapshot_step
    BD = TX * TY  # threads a block, a column each
    TXP = TX + 1
    P = TXP * (TY + 1)  # points of a layer of the brick with its halo
    vec_bytes = 3 * (8 if scalar == wp.float64 else 4)
    nbytes = shared_bytes(scalar, TX, TY)
    shared_buffer = shared_buffer_func(nbytes)
    # the lattice path's cell (its edges and tets, the element math of kernels/edges.py and tets.py): the same
    # @wp.func, so the two paths compute the same forces
    cell_elements = lattice_forces_kernel(f, watchdog=watchdog, serial=False).cell_elements
    # the point update's functions, failures recorded with world_step (no thread of this launch advances it)
    points = point_kernel(f, watchdog=watchdog)
    advance_point, advance_accumulated = points.advance, points.advance_accumulated
    half_block = BD // 2

    @wp.func(inline=True)
    def load_layer(Xs: wp.array(dtype=vec3), Vs: wp.array(dtype=vec3), lane: int, w: int, x0: int, y0: int,
                   z: int, nx: int, ny: int, obj: R.ObjectState):
        """Layer z of the brick and its halo into shared memory, a point a thread in turn; a halo point past the
        lattice's end reads its last point (no element of the cell it would be a corner of uses it)."""
        for i in range(lane, wp.static(P), wp.static(BD)):
            px = wp.min(x0 + i % wp.static(TXP), nx - 1)
            py = wp.min(y0 + i / wp.static(TXP), ny - 1)
            idx = (z * ny + py) * nx + px
            Xs[i] = obj.particle_q[w, idx]
            if wp.static(edges_on):
                Vs[i] = obj.particle_qd[w, idx]

    @wp.func(inline=True)
    def on_face(x: int, y: int, z: int, z0: int):
        """Point (x, y, z) is on a brick face (its forces come from several blocks) of the segment from z0."""
        return (x > 0 and x % wp.static(TX) == 0) or (y > 0 and y % wp.static(TY) == 0) or (z > 0 and z == z0)

    @wp.kernel(module="unique", enable_backward=False, **_kernel_options(BD, max_registers))
    def tile_step(grid: R.Grid, rest: R.Rest, params: R.Params, obj: R.ObjectState, watchdog: R.Watchdog,
                  dt: scalar, tiles_x: int, tiles_y: int, scratch: wp.uint64):
        tid = wp.tid()
        lane = tid % wp.static(BD)
        blk = tid / wp.static(BD)
        nx = grid.nx
        ny = grid.ny
        nz = grid.nz
        seg = grid.segment
        segments = (nz + seg - 1) / seg
        s = blk % segments
        t = blk / segments
        tx = t % tiles_x
        t = t / tiles_x
        ty = t % tiles_y
        w = t / tiles_y
        x0 = tx * wp.static(TX)
        y0 = ty * wp.static(TY)
        z0 = s * seg
        z1 = wp.min(z0 + seg, nz)
        # the lanes of a half block start on cells of one parity and flip together as they walk up: a warp runs
        # one tet split (the lattice path groups its threads by parity for the same reason)
        half = lane / wp.static(half_block)
        j = lane % wp.static(half_block)
        ly = j / wp.static(TX // 2)
        lx = 2 * (j % wp.static(TX // 2)) + ((half + x0 + y0 + ly + z0) & 1)
        x = x0 + lx
        y = y0 + ly
        cell = ly * wp.static(TX) + lx  # the column's force slots in the block
        base = shared_buffer(scratch, blk)
        Xs = wp.array(ptr=base, shape=(wp.static(P),), dtype=vec3)
        Vs = wp.array(ptr=base + wp.uint64(wp.static(P * vec_bytes)), shape=(wp.static(P),), dtype=vec3)
        Fs = wp.array(ptr=base + wp.uint64(wp.static(2 * P * vec_bytes)), shape=(4, wp.static(BD)), dtype=vec3)
        if wp.static(snapshot):
            if blk % (segments * tiles_x * tiles_y) == 0 and lane == 0:
                snapshot_step(w, watchdog)
        work = x < nx and y < ny
        if wp.static(guarded):
            if watchdog.fail_step[w] != NO_FAILURE:
                work = False  # a failed world is frozen where it failed (its threads still meet the barriers)
        world = world_of(params, w)
        at = param_row(grid.rest, w)
        kv = world.kv
        cv = world.cv
        cd = world.cd
        kvol = world.k_volume
        row_width = grid.row_width
        X = mat83()
        V = mat83()
        F = mat83()
        load_layer(Xs, Vs, lane, w, x0, y0, z0, nx, ny, obj)
        block_sync()
        for c in range(4):
            k = (ly + (c >> 1)) * wp.static(TXP) + lx + (c & 1)
            X[c] = Xs[k]
            if wp.static(edges_on):
                V[c] = Vs[k]
        block_sync()  # every thread has its bottom corners before the next layer overwrites them
        for z in range(z0, z1):
            if z < nz - 1:
                load_layer(Xs, Vs, lane, w, x0, y0, z + 1, nx, ny, obj)
            block_sync()
            if z < nz - 1:
                for c in range(4):
                    k = (ly + (c >> 1)) * wp.static(TXP) + lx + (c & 1)
                    X[4 + c] = Xs[k]
                    if wp.static(edges_on):
                        V[4 + c] = Vs[k]
            for c in range(4):
                F[4 + c] = vec3(scalar(0.0))
            if work:
                F = cell_elements(X, V, F, w, x, y, z, grid, at, kvol, kv, cv, cd, dt, obj, watchdog)
                for c in range(4):
                    Fs[c, cell] = F[c]
                    px = x + (c & 1)
                    py = y + ((c >> 1) & 1)
                    if px < nx and py < ny:
                        if on_face(px, py, z, z0):
                            # a face point's share from this column, for tile_faces' gather
                            grid.cell_forces[w, c, column_slot(z, y, x, ny, row_width)] = F[c]
            block_sync()
            if work:
                if not on_face(x, y, z, z0):
                    # an interior point: its 4 columns are this block's; the lattice gather's order
                    fp = vec3(scalar(0.0))
                    for c in range(4):
                        ox = lx - (c & 1)
                        oy = ly - ((c >> 1) & 1)
                        if ox >= 0 and oy >= 0:
                            fp = fp + Fs[c, oy * wp.static(TX) + ox]
                    p = (z * ny + y) * nx + x
                    if wp.static(scattered):
                        advance_accumulated(w, p, fp, rest, params, obj, watchdog, dt)
                    else:
                        advance_point(w, p, fp, rest, params, obj, watchdog, dt)
            for c in range(4):
                X[c] = X[4 + c]
                V[c] = V[4 + c]
                F[c] = F[4 + c]
        if work and z1 < nz:
            # the segment's top layer: the next segment's face, gathered with its own cells' slots
            for c in range(4):
                grid.segment_forces[w, c, column_slot(s, y, x, ny, row_width)] = F[c]

    return tile_step


def face_points(dims, tile_x: int, tile_y: int, segment: int):
    """The points of the box lattice ``dims`` on a brick face of the tile layout (numpy int32, ascending)."""
    import numpy as np

    nx, ny, nz = (int(d) for d in dims)
    z, y, x = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    face = ((x > 0) & (x % tile_x == 0)) | ((y > 0) & (y % tile_y == 0)) | ((z > 0) & (z % segment == 0))
    return np.flatnonzero(face.ravel()).astype(np.int32)


def faces_kernel(features, *, watchdog: bool, last_substep: bool, scattered: bool, part: str = "all"):
    """``tile_faces``: thread k < Nf of a world integrates face point ``faces[k]`` (the lattice gather of its
    slots), thread Nf the world's spheres and, on a step's last substep, the step counter (``update_step``'s
    thread N); ``part`` as for kernels/step.py ``update_kernel`` (``"points"``, ``"spheres"``: apart)."""
    if part not in ("all", "points", "spheres"):
        raise ValueError(f"part must be 'all', 'points' or 'spheres', got {part!r}")
    return _faces_kernel(features, watchdog, last_substep, scattered, part)


@functools.cache
def _faces_kernel(features, watchdog, last_substep, scattered, part):
    scalar = features.scalar
    R = roles(scalar)
    points = point_kernel(features, watchdog=watchdog, snapshot=True)
    advance_point, advance_accumulated = points.advance, points.advance_accumulated
    finish = world_end_func(features, watchdog=watchdog, last_substep=last_substep)
    gather_point = lattice_gather_func(scalar)

    @wp.kernel(module="unique", enable_backward=False)
    def tile_faces(grid: R.Grid, rest: R.Rest, params: R.Params, obj: R.ObjectState, bodies: R.Bodies,
                   record: R.Record, watchdog: R.Watchdog, dt: scalar, faces: wp.array(dtype=wp.int32)):
        w, k = wp.tid()
        nf = faces.shape[0]
        if wp.static(part == "spheres"):
            finish(w, params, bodies, record, watchdog, dt)
        elif k < nf:
            p = faces[k]
            fp = gather_point(w, p, grid)
            if wp.static(scattered):
                advance_accumulated(w, p, fp, rest, params, obj, watchdog, dt)
            else:
                advance_point(w, p, fp, rest, params, obj, watchdog, dt)
        elif wp.static(part == "all"):
            finish(w, params, bodies, record, watchdog, dt)

    return tile_faces
