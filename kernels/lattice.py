"""Regular-lattice step: a thread per column segment of cells, no atomics and no index arrays for the volume.

The general path scatters every element's force into its points with float atomics (a 129^3 lattice:
about 200 M atomics a step, which is what bounds it on a GPU). On the box lattice of docs/model.md §1 every
point is the origin of one (possibly virtual) cell, and every element has one owner cell:

- the cell's 5 tets (real cells only: the 5-tet split alternates with the parity of x + y + z);
- the 3 axis edges leaving its origin (+x, +y, +z) and the diagonals of the 3 faces through its origin
  (a face's diagonal joins its two even points), so the cells of the last layer own the boundary edges.

The surface triangles (a few per cent of the cells, on the boundary) are not the cell's: their code in the cell
kernel would set its register count for every cell. ``step_forces`` scatters them with the contacts.

A thread walks ``segment`` cells up its column (x, y). It loads each lattice layer's 4 corners once (registers,
a ``mat83`` holding the cell's bottom and top layers), evaluates the cell's elements with the same ``@wp.func``
as the scatter path, advances its edges' Voigt fractions in place (each is read by its owner only) and sums the
forces on each layer in registers. A cell's bottom layer is complete once the cell is done: its 4 forces go to
``cell_forces[w, corner, slot]`` (corner ``dx + 2 dy``); the segment's top layer goes to ``segment_forces``.
The point update gathers the slots of the 4 columns that hold it (and the seam slots where a segment begins)
in a fixed order: deterministic on every device. A row's columns are grouped by the parity of x, threads and
slots alike, so that the threads of a warp run the same tet split and write whole cache lines.

A cell-masked lattice (one mesh object in its bounding grid, docs/shapes.md) takes the ``masked`` variant of the
same source (its differences under ``wp.static(masked)``, which the box's kernel does not compile): a thread per
active column segment (one whose cells own an element), each cell's edges and tets by their compact ids in a table
built on the host (:func:`mask_tables`; -1 absent), points through a grid -> point map, and per-element rest data
where the snapped surface moved a cell's points.
"""

import functools

import warp as wp

from .common import FAIL_EDGE, FAIL_TET, NO_FAILURE, helpers, types
from .edges import edge_math_func
from .roles import roles
from .tets import tet_math_func

# columns of the per-geometry rest table ``lattice_rest`` [W or 1, REST_COUNT]
REST_AXIS = 0  # a0 h: rest Voigt length of a cell edge
REST_DIAG = 1  # a0 h sqrt(2): of a face diagonal
REST_TET_V0 = 2  # [2 parities x 5] signed rest volume of each tet of a cell
REST_TET_G0 = 12  # [2 x 5] mean rest |dV/dx| (gradient shape forces)
REST_COUNT = 22

# v0..v7 of docs/model.md §1 as (dx, dy, dz); a cell corner's slot is dx + 2 dy + 4 dz
CORNERS = ((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1), (0, 1, 0), (1, 1, 0), (1, 1, 1), (0, 1, 1))
EVEN_SPLIT = ((1, 2, 5, 0), (3, 0, 7, 2), (4, 7, 0, 5), (6, 5, 2, 7), (5, 2, 7, 0))
ODD_SPLIT = ((0, 1, 4, 3), (2, 3, 6, 1), (5, 4, 1, 6), (7, 6, 3, 4), (4, 1, 6, 3))


@wp.func(inline=True)
def column_slot(layer: int, y: int, x: int, ny: int, row_width: int):
    """Slot of column (x, y) at ``layer`` (a lattice layer in ``cell_forces``, a segment in ``segment_forces``):
    rows of 2 row_width columns, the even x first, then the odd."""
    return (layer * ny + y) * 2 * row_width + (x & 1) * row_width + x / 2


def slot(v: int) -> int:
    dx, dy, dz = CORNERS[v]
    return dx + 2 * dy + 4 * dz


def cell_tets(even: bool) -> tuple:
    """The 5 tets of an even / odd cell as slots, in MODEL.md's vertex order (signed volumes unchanged)."""
    return tuple(tuple(slot(v) for v in tet) for tet in (EVEN_SPLIT if even else ODD_SPLIT))


def rest_row(edge_rest_axis, edge_rest_diag, tet_v0_even, tet_v0_odd, tet_g0_even, tet_g0_odd):
    """One row of ``lattice_rest`` from the constants of the element classes."""
    row = [0.0] * REST_COUNT
    row[REST_AXIS], row[REST_DIAG] = edge_rest_axis, edge_rest_diag
    row[REST_TET_V0:REST_TET_V0 + 10] = list(tet_v0_even) + list(tet_v0_odd)
    row[REST_TET_G0:REST_TET_G0 + 10] = list(tet_g0_even) + list(tet_g0_odd)
    return row


def cell_rest_constants(spacing: float, a0: float) -> list[float]:
    """One row of ``lattice_rest`` in closed form (float64) for a lattice of spacing h and initial fraction a0:
    a0 h, a0 h sqrt(2), and the signed rest volume and mean rest |dV/dx| of each tet of an even and an odd cell
    (the same formulas as kernels/rest.py, on the unit cell scaled by h)."""
    import numpy as np

    # corner v of MODEL.md at its slot dx + 2 dy + 4 dz
    by_slot = np.empty((8, 3))
    for v, corner in enumerate(CORNERS):
        by_slot[slot(v)] = np.asarray(corner, dtype=np.float64) * spacing
    v0, g0 = [], []
    for even in (True, False):
        for a, b, c, d in cell_tets(even):
            ra, rb, rc = by_slot[a] - by_slot[d], by_slot[b] - by_slot[d], by_slot[c] - by_slot[d]
            da, db, dc = np.cross(rb, rc) / 6.0, np.cross(rc, ra) / 6.0, np.cross(ra, rb) / 6.0
            v0.append(float(ra @ da))
            g0.append(float((np.linalg.norm(da) + np.linalg.norm(db) + np.linalg.norm(dc)
                             + np.linalg.norm(da + db + dc)) / 4.0))
    return rest_row(a0 * spacing, a0 * spacing * np.sqrt(2.0), v0[:5], v0[5:], g0[:5], g0[5:])


# rows of the masked lattice's cell table ``Grid.cell_table`` [MASK_ROWS, segment x active segments]
MASK_EDGE = 0  # 6 rows: the compact edge id of each edge the cell owns (axis +x +y +z, diagonals x y z), -1 absent
MASK_CELL = 6  # the cell's index among the active cells (its tets are 5 c .. 5 c + 4), -1 inactive
MASK_REGULAR = 7  # 1: every element the cell owns has its class's rest constant (the row of ``Grid.rest``)
MASK_ROWS = 8


def regular_cells(lattice, own, cell_index, rest: dict, tol: float):
    """[nx ny nz] bool: the (possibly virtual) cells every element of which (the edges they own, their tets) has
    its class's rest constant in every geometry row to relative ``tol``, so that the kernel reads the row of
    ``Grid.rest`` instead of the per-element arrays (a snapped surface's cells read their own)."""
    import numpy as np

    nx, ny, nz = (int(d) for d in lattice.dims)
    rows = np.asarray(rest["rows"], dtype=np.float64)
    er, tv, tg = (np.asarray(rest[k], dtype=np.float64) for k in ("edge_rest", "tet_rest_volume", "tet_rest_grad"))
    ok = np.ones(own.shape[1], dtype=bool)

    def close(values, expected):
        return np.abs(values - expected) <= tol * np.maximum(np.abs(expected), 1e-300)

    cells = np.flatnonzero(cell_index >= 0)
    c = cell_index[cells]
    x, y, z = cells % nx, cells // nx % ny, cells // (nx * ny)
    odd = (x + y + z) & 1
    for g in range(max(len(rows), len(er), len(tv), len(tg))):
        r = rows[min(g, len(rows) - 1)]
        for k in range(6):
            has = own[k] >= 0
            expected = r[REST_AXIS] if k < 3 else r[REST_DIAG]
            ok[has] &= close(er[min(g, len(er) - 1), own[k][has]], expected)
        tet = 5 * c[:, None] + np.arange(5)[None, :]
        v0 = r[REST_TET_V0:REST_TET_V0 + 10].reshape(2, 5)[odd]
        g0 = r[REST_TET_G0:REST_TET_G0 + 10].reshape(2, 5)[odd]
        good = close(tv[min(g, len(tv) - 1), tet], v0).all(1) & close(tg[min(g, len(tg) - 1), tet], g0).all(1)
        ok[cells] &= good
    return ok


def mask_tables(lattice, segment: int, rest: dict | None = None, tol: float = 1e-12) -> dict:
    """The host tables of the masked lattice path (a :class:`warp_rheo.shapes.MeshLattice`, ``segment`` cells a
    thread), numpy int32, checked against the lattice's own elements:

    - ``grid_point`` [nx ny nz]: the compact point of each grid point, -1 where absent;
    - ``point_grid`` [N]: the grid point of each compact point (``lattice.grid_index``);
    - ``columns`` [2, nx ny]: each column's first cell that owns an element and one past its last (0, 0: none):
      the column's segments are ``start + k segment ..``, the last ending at ``end`` (not at a multiple of the
      segment: nothing above the object is launched);
    - ``segments`` [A]: the active column segments, each ``(k ny + y) nx + x``, grouped by the parity of their
      first cell (then by k, y, x): a segment is active when a (possibly virtual) cell of it owns an element, an
      active cell's tets or an edge of any active cell (an edge's owner, by the box's rule, may be inactive);
    - ``cell_table`` [MASK_ROWS, segment A]: per cell slot ``dz A + i`` (cell z0 + dz of active segment i) the
      compact ids of the 6 edges it owns and its active-cell index (-1: absent, and past the segment's end; the
      bit test of the kernel), and
      whether its elements are regular (:func:`regular_cells`, given ``rest``: ``rows`` the class constants of
      ``Grid.rest``, ``edge_rest``, ``tet_rest_volume``, ``tet_rest_grad`` the model's arrays; without, none is).

    Raises ValueError where the lattice's elements are not the box lattice's restricted to the mask (an edge
    other than the split's diagonal, a tet not in the cell order and split of ``lattice_from_mask``)."""
    import numpy as np

    nx, ny, nz = (int(d) for d in lattice.dims)
    ng = nx * ny * nz
    it = np.int32 if ng < 2**31 else np.int64  # grid indices (int32 halves the host's memory traffic)
    gi = np.asarray(lattice.grid_index).astype(it)
    npts = len(gi)
    grid_point = np.full(ng, -1, dtype=np.int32)
    grid_point[gi] = np.arange(npts, dtype=np.int32)

    # ---- the owner cell and kind of every edge (the box's rule: axis edges from the origin, face diagonals of
    # the faces through it); 1-D arrays per axis (a 2 M-cell lattice has 13 M edges)
    edges = np.asarray(lattice.edges)
    ga, gb = gi[edges[:, 0]], gi[edges[:, 1]]
    xa, xb = ga % nx, gb % nx
    ya, yb = ga // nx % ny, gb // nx % ny
    za, zb = ga // (nx * ny), gb // (nx * ny)
    dx, dy, dz = np.abs(xb - xa), np.abs(yb - ya), np.abs(zb - za)
    if max(dx.max(initial=0), dy.max(initial=0), dz.max(initial=0)) > 1:
        raise ValueError("an edge joins points that are not neighbours in the grid")
    n_diff = dx + dy + dz
    if np.any((n_diff < 1) | (n_diff > 2)):
        raise ValueError("an edge is neither an axis edge nor a face diagonal of a cell")
    # axis edges: the axis along which they run; face diagonals: 3 + the face's normal
    kind = np.where(n_diff == 1, dy + 2 * dz, 3 + np.where(dx == 0, 0, np.where(dy == 0, 1, 2)))
    ox, oy, oz = np.minimum(xa, xb), np.minimum(ya, yb), np.minimum(za, zb)
    owner = (oz * ny + oy) * nx + ox
    # a face's diagonal joins its two even points: through the owner where the owner is even
    bad = (n_diff == 2) & ((((ox + oy + oz) & 1) == 0) != (np.minimum(ga, gb) == owner))
    if np.any(bad):
        raise ValueError("a face diagonal is not the one the 5-tet split puts on that face")
    del xa, xb, ya, yb, za, zb, dx, dy, dz, ox, oy, oz
    own = np.full((6, ng), -1, dtype=np.int32)
    own[kind, owner] = np.arange(len(edges), dtype=np.int32)
    if np.count_nonzero(own >= 0) != len(edges):
        raise ValueError("two edges of the lattice have the same owner and kind")
    # ---- active cells: index in the mask's order (x fastest), tets 5 c .. 5 c + 4 in the split's order
    mask = np.asarray(lattice.cell_mask, dtype=bool)
    cz, cy, cx = (a.astype(it) for a in np.nonzero(mask))
    cells = (cz * ny + cy) * nx + cx
    cell_index = np.full(ng, -1, dtype=np.int32)
    cell_index[cells] = np.arange(len(cells), dtype=np.int32)
    odd = ((cx + cy + cz) & 1).astype(bool)
    corner_off = np.array([dx + nx * (dy + ny * dz) for dx, dy, dz in CORNERS], dtype=it)
    expect = np.where(odd[:, None, None], corner_off[np.array(ODD_SPLIT)], corner_off[np.array(EVEN_SPLIT)])
    expect = grid_point[expect + cells[:, None, None]].reshape(-1, 4)
    if np.asarray(lattice.tets).shape != expect.shape or not np.array_equal(np.asarray(lattice.tets), expect):
        raise ValueError("the tets are not the active cells' 5-tet split in cell order")
    # ---- the active column segments: a column's segments start at its lowest owner cell and the last ends
    # after its highest (``columns``), so that a segment is never launched above or below the object
    segment = max(1, min(int(segment), nz))
    nseg = -(-nz // segment)
    owns = ((own >= 0).any(0) | (cell_index >= 0)).reshape(nz, ny, nx)
    any_col = owns.any(0)  # [y, x]
    start = np.where(any_col, np.argmax(owns, 0), 0).astype(it)
    end = np.where(any_col, nz - np.argmax(owns[::-1], 0), 0).astype(it)  # one past the highest owner
    # owner cells below each layer, per column: segment k holds [a, b) = [start + k seg, min(a + seg, end))
    below = np.zeros((nz + 1, ny, nx), dtype=it)
    np.cumsum(owns, axis=0, dtype=it, out=below[1:])
    a = np.minimum(start[None] + (np.arange(nseg, dtype=it) * segment)[:, None, None], end[None])  # [k, y, x]
    b = np.minimum(a + segment, end[None])
    seg_active = np.take_along_axis(below, b, 0) > np.take_along_axis(below, a, 0)
    del below, a, b
    k, y, x = (a.astype(it) for a in np.nonzero(seg_active))  # in (k, y, x) order; then by parity, stable
    z0 = start[y, x] + k * segment
    parity = (x + y + z0) & 1
    order = np.concatenate([np.flatnonzero(parity == 0), np.flatnonzero(parity == 1)])
    k, y, x, z0 = k[order], y[order], x[order], z0[order]
    codes = ((k * ny + y) * nx + x).astype(np.int32)
    # ---- the cell table, slot dz A + i
    n_active = len(codes)
    z = z0[None, :] + np.arange(segment, dtype=it)[:, None]  # [segment, A]
    inside = z < end[y, x][None, :]
    g = np.where(inside, (z * ny + y[None, :]) * nx + x[None, :], 0)
    table = np.full((MASK_ROWS, segment, n_active), -1, dtype=np.int32)
    for e in range(6):
        table[MASK_EDGE + e] = np.where(inside, own[e][g], -1)
    table[MASK_CELL] = np.where(inside, cell_index[g], -1)
    regular = regular_cells(lattice, own, cell_index, rest, tol) if rest is not None else np.zeros(ng, dtype=bool)
    table[MASK_REGULAR] = np.where(inside, regular[g], 0)
    columns = np.stack([start.ravel(), end.ravel()]).astype(np.int32)
    return {"grid_point": grid_point, "point_grid": gi.astype(np.int32), "segments": codes, "columns": columns,
            "cell_table": table.reshape(MASK_ROWS, segment * n_active), "segment": segment,
            "cells": int(len(cells)), "grid_cells": int((nx - 1) * (ny - 1) * (nz - 1)),
            "slots": int(inside.sum()), "regular_slots": int(table[MASK_REGULAR].sum())}


def lattice_forces_kernel(features, *, watchdog: bool, serial: bool, snapshot: bool = False,
                          max_registers: int | None = None, fast_math: bool = False, masked: bool = False):
    """The cell kernel of a feature set (see :func:`_lattice_forces_kernel`)."""
    f = features
    args = (f.scalar, f.axial, f.force_clamp, f.gradient, f.edges, f.volume, watchdog, serial, snapshot,
            max_registers, fast_math)
    # the box's kernel is compiled from exactly the arguments it always had
    return _lattice_forces_kernel(*args, masked=True) if masked else _lattice_forces_kernel(*args)


@functools.cache
def _lattice_forces_kernel(scalar, axial, force_clamp, gradient, edges_on, volume_on, watchdog, serial,
                           snapshot=False, max_registers=None, fast_math=False, masked=False):
    """The cell kernel; with ``snapshot`` it also takes the step count as the step begins (``step_now``), which
    ``step_forces`` does where the scene has surface triangles or contacts. ``max_registers`` caps its CUDA
    registers per thread (more threads resident per SM, spilling past the cap); ``fast_math`` compiles it with
    CUDA's approximate division and square root (a few ulp; denormals flushed to zero).

    ``masked``: the kernel of a cell-masked lattice (a mesh object, docs/shapes.md): a thread per *active* column
    segment (``Grid.segments``), points through ``Grid.grid_point``, each cell's edges and tets by the ids of
    ``Grid.cell_table`` (-1: absent, a bit test at run time); a cell flagged regular there reads the class
    constants of ``Grid.rest`` like the box, the others their elements' own rest data (``Grid.edge_rest``,
    ``Grid.tet_rest_volume``, ``Grid.tet_rest_grad``: the model's per-element arrays, so a snapped surface's
    irregular rest shape is exact). The two share one source: what differs is under ``wp.static(masked)``, a
    branch the box's kernel does not compile (its code is the one it had before the masked path)."""
    guarded = watchdog  # the static flag: kernel arguments named watchdog are the Watchdog struct
    _, vec3 = types(scalar)
    mat83 = wp.types.matrix(shape=(8, 3), dtype=scalar)
    vec6 = wp.types.vector(length=6, dtype=scalar)
    vec6i = wp.types.vector(length=6, dtype=wp.int32)
    vec6b = wp.types.vector(length=6, dtype=wp.bool)
    # a cell's rest data R: the box's [axis, diagonal, 5 tet volumes, 5 tet gradients] (the class constants),
    # a masked cell's [its 6 edges' rests, 5 volumes, 5 gradients]; the entry of each element in R:
    if masked:
        vec_rest = wp.types.vector(length=16, dtype=scalar)
        r_edge, r_v0, r_g0 = (0, 1, 2, 3, 4, 5), 6, 11
    else:
        vec_rest = wp.types.vector(length=12, dtype=scalar)
        r_edge, r_v0, r_g0 = (0, 0, 0, 1, 1, 1), 2, 7
    h = helpers(scalar)
    ro = roles(scalar)
    bad_vec, record_failure, snapshot_step = h.bad_vec, h.record_failure, h.snapshot_step
    param_row, world_of = h.param_row, h.world_of
    edge_math = edge_math_func(scalar, axial, force_clamp)
    tet_math = tet_math_func(scalar, gradient)

    @wp.func(inline=True)
    def watch(f: vec3, kind: int, w: int, wd: ro.Watchdog):
        if wp.static(guarded):
            if bad_vec(f, wd.force_limit):
                record_failure(wd, w, kind)

    @wp.func(inline=True)
    def add_edge(X: mat83, V: mat83, F: mat83, i: int, j: int, w: int, a: scalar, rest: scalar, kv: scalar,
                 cv: scalar, cd: scalar, dt: scalar, wd: ro.Watchdog):
        """Edge (i, j) of the cell's corners, at Voigt fraction a: F with its forces, and a at the step's end."""
        force, da = edge_math(X[i], X[j], V[i], V[j], a, rest, kv, cv, cd)
        watch(force, FAIL_EDGE, w, wd)
        F[i] = F[i] + force
        F[j] = F[j] - force
        return F, a + dt * da

    @wp.func(inline=True)
    def add_tet(X: mat83, F: mat83, a: int, b: int, c: int, d: int, w: int, rest: scalar, k_volume: scalar,
                rest_grad: scalar, wd: ro.Watchdog):
        fa, fb, fc, fd = tet_math(X[a], X[b], X[c], X[d], rest, k_volume, rest_grad)
        # every vertex force carries the same s = k (V - V0) / |V0|: a NaN, inf or runaway s shows in fa
        watch(fa, FAIL_TET, w, wd)
        F[a] = F[a] + fa
        F[b] = F[b] + fb
        F[c] = F[c] + fc
        F[d] = F[d] + fd
        return F

    def parity_elements(even: bool):
        """The elements whose slots depend on the cell's parity, unrolled with constant slots."""
        t = cell_tets(even)
        # face diagonals through the origin's faces (normal x, y, z), as (slot, slot)
        dx_a, dx_b = (0, 6) if even else (2, 4)
        dy_a, dy_b = (0, 5) if even else (1, 4)
        dz_a, dz_b = (0, 3) if even else (1, 2)
        tet_slots = wp.types.matrix(shape=(5, 4), dtype=wp.int32)(*[s for tet in t for s in tet])

        @wp.func(module="unique", inline=True)
        def elements(
            X: mat83, V: mat83, F: mat83, A: vec6, R: vec_rest, has: vec6b, real: bool, w: int, kvol: scalar,
            kv: scalar, cv: scalar, cd: scalar, dt: scalar, wd: ro.Watchdog,
        ):
            if wp.static(volume_on):
                if real:
                    for k in range(5):
                        # k is unrolled; the slots of tet k are constants
                        F = add_tet(X, F, wp.static(tet_slots)[k, 0], wp.static(tet_slots)[k, 1],
                                    wp.static(tet_slots)[k, 2], wp.static(tet_slots)[k, 3], w,
                                    R[wp.static(r_v0) + k], kvol, R[wp.static(r_g0) + k], wd)
            if wp.static(edges_on):
                if has[3]:
                    F, a_new = add_edge(X, V, F, wp.static(dx_a), wp.static(dx_b), w, A[3],
                                        R[wp.static(r_edge[3])], kv, cv, cd, dt, wd)
                    A[3] = a_new
                if has[4]:
                    F, a_new = add_edge(X, V, F, wp.static(dy_a), wp.static(dy_b), w, A[4],
                                        R[wp.static(r_edge[4])], kv, cv, cd, dt, wd)
                    A[4] = a_new
                if has[5]:
                    F, a_new = add_edge(X, V, F, wp.static(dz_a), wp.static(dz_b), w, A[5],
                                        R[wp.static(r_edge[5])], kv, cv, cd, dt, wd)
                    A[5] = a_new
            return F, A

        return elements

    even_elements = parity_elements(True)
    odd_elements = parity_elements(False)

    @wp.func(inline=True)
    def cell_elements(
        X: mat83, V: mat83, F: mat83, w: int, x: int, y: int, z: int, grid: ro.Grid, at: int, kvol: scalar,
        kv: scalar, cv: scalar, cd: scalar, dt: scalar, obj: ro.ObjectState, wd: ro.Watchdog,
    ):
        """The elements the (possibly virtual) cell with origin (x, y, z) owns, added into F. ``at``: the box's
        row of ``grid.rest``; a masked lattice's cell slot (the column of ``grid.cell_table`` with the ids of its
        elements, -1 absent; its rest rows are looked up here).

        Every load of the cell (its edges' Voigt fractions, the rest constants) is issued before any of its
        stores: a store may alias a later load for the compiler, which would chain one round trip to memory
        per edge."""
        if wp.static(masked):
            E = vec6i()
            has = vec6b()
            for k in range(6):
                E[k] = grid.cell_table[MASK_EDGE + k, at]
                has[k] = E[k] >= 0
            c = grid.cell_table[MASK_CELL, at]
            regular = grid.cell_table[MASK_REGULAR, at] != 0
            real = c >= 0
            hx = has[0]
            hy = has[1]
            hz = has[2]
        else:
            nx = grid.nx
            ny = grid.ny
            nz = grid.nz
            p = (z * ny + y) * nx + x
            hx = x < nx - 1
            hy = y < ny - 1
            hz = z < nz - 1
            n_x = (nx - 1) * ny * nz
            n_y = nx * (ny - 1) * nz
            # edge ids: the axis edges from the origin, then the diagonals of the faces through it (normal x, y, z)
            base = n_x + n_y + nx * ny * (nz - 1)
            n_xn = nx * (ny - 1) * (nz - 1)
            n_yn = (nx - 1) * ny * (nz - 1)
            E = vec6i((z * ny + y) * (nx - 1) + x, n_x + (z * (ny - 1) + y) * nx + x, n_x + n_y + p,
                      base + (z * (ny - 1) + y) * nx + x, base + n_xn + (z * ny + y) * (nx - 1) + x,
                      base + n_xn + n_yn + (z * (ny - 1) + y) * (nx - 1) + x)
            has = vec6b(hx, hy, hz, hy and hz, hx and hz, hx and hy)
        odd = (x + y + z) & 1
        A = vec6()
        R = vec_rest()
        if wp.static(masked):
            rrow = param_row(grid.rest, w)
            if wp.static(edges_on):
                if regular:
                    # the class constants (a cell away from the snapped surface): no per-element rest traffic
                    ra = grid.rest[rrow, REST_AXIS]
                    rd = grid.rest[rrow, REST_DIAG]
                    for k in range(3):
                        R[k] = ra
                        R[3 + k] = rd
                er = param_row(grid.edge_rest, w)
                for k in range(6):
                    if has[k]:
                        A[k] = obj.edge_voigt_fraction[w, E[k]]
                        if not regular:
                            R[k] = grid.edge_rest[er, E[k]]
            if wp.static(volume_on):
                if real:
                    if regular:
                        for k in range(5):
                            R[wp.static(r_v0) + k] = grid.rest[rrow, REST_TET_V0 + 5 * odd + k]
                            R[wp.static(r_g0) + k] = grid.rest[rrow, REST_TET_G0 + 5 * odd + k]
                    else:
                        tr = param_row(grid.tet_rest_volume, w)
                        gr = param_row(grid.tet_rest_grad, w)
                        for k in range(5):
                            R[wp.static(r_v0) + k] = grid.tet_rest_volume[tr, 5 * c + k]
                            R[wp.static(r_g0) + k] = grid.tet_rest_grad[gr, 5 * c + k]
        else:
            if wp.static(edges_on):
                for k in range(6):
                    if has[k]:
                        A[k] = obj.edge_voigt_fraction[w, E[k]]
                R[0] = grid.rest[at, REST_AXIS]
                R[1] = grid.rest[at, REST_DIAG]
            if wp.static(volume_on):
                for k in range(5):
                    R[wp.static(r_v0) + k] = grid.rest[at, REST_TET_V0 + 5 * odd + k]
                    R[wp.static(r_g0) + k] = grid.rest[at, REST_TET_G0 + 5 * odd + k]
        if wp.static(edges_on):
            if hx:
                F, a_new = add_edge(X, V, F, 0, 1, w, A[0], R[wp.static(r_edge[0])], kv, cv, cd, dt, wd)
                A[0] = a_new
            if hy:
                F, a_new = add_edge(X, V, F, 0, 2, w, A[1], R[wp.static(r_edge[1])], kv, cv, cd, dt, wd)
                A[1] = a_new
            if hz:
                F, a_new = add_edge(X, V, F, 0, 4, w, A[2], R[wp.static(r_edge[2])], kv, cv, cd, dt, wd)
                A[2] = a_new
        if wp.static(not masked):
            real = hx and hy and hz
        if odd == 0:
            F, A = even_elements(X, V, F, A, R, has, real, w, kvol, kv, cv, cd, dt, wd)
        else:
            F, A = odd_elements(X, V, F, A, R, has, real, w, kvol, kv, cv, cd, dt, wd)
        if wp.static(edges_on):
            for k in range(6):
                if has[k]:
                    # start-of-step reading above: this cell is the edge's only reader and writer
                    obj.edge_voigt_fraction[w, E[k]] = A[k]
        return F

    if masked:
        @wp.func(inline=True)
        def load_layer(X: mat83, V: mat83, top: int, w: int, x: int, y: int, z: int, grid: ro.Grid,
                       obj: ro.ObjectState):
            """Corners top .. top + 3 from lattice layer z through ``grid.grid_point``; an absent point reads as 0
            (no element of the cell uses it)."""
            nx = grid.nx
            p = (z * grid.ny + y) * nx + x
            hx = x < nx - 1
            hy = y < grid.ny - 1
            for c in range(4):
                g = p
                if (c & 1 == 0 or hx) and (c & 2 == 0 or hy):
                    g = p + (c & 1) + ((c >> 1) & 1) * nx
                idx = grid.grid_point[g]
                if idx >= 0:
                    X[top + c] = obj.particle_q[w, idx]
                    if wp.static(edges_on):
                        V[top + c] = obj.particle_qd[w, idx]
                else:
                    X[top + c] = vec3(scalar(0.0))
                    if wp.static(edges_on):
                        V[top + c] = vec3(scalar(0.0))
            return X, V
    else:
        @wp.func(inline=True)
        def load_layer(X: mat83, V: mat83, top: int, w: int, x: int, y: int, z: int, nx: int, ny: int,
                       obj: ro.ObjectState):
            """Corners top .. top + 3 of a cell (0: its bottom layer, 4: its top) from lattice layer z; a corner
            past the lattice's end is never used."""
            p = (z * ny + y) * nx + x
            hx = x < nx - 1
            hy = y < ny - 1
            for c in range(4):
                idx = p
                if (c & 1 == 0 or hx) and (c & 2 == 0 or hy):
                    idx = p + (c & 1) + ((c >> 1) & 1) * nx
                X[top + c] = obj.particle_q[w, idx]
                if wp.static(edges_on):
                    V[top + c] = obj.particle_qd[w, idx]
            return X, V

    @wp.func(inline=True)
    def one_column(w: int, x: int, y: int, s: int, grid: ro.Grid, params: ro.Params, obj: ro.ObjectState,
                   watchdog: ro.Watchdog, dt: scalar):
        """Segment s of column (x, y): the cells with origins z0 <= z < z1, walked upwards. A layer's 4 corners are
        loaded once and the forces on them summed in registers: the bottom layer of each cell is complete once the
        cell is done and goes to ``cell_forces``; the segment's top layer goes to ``segment_forces``.

        Masked: s is the thread's active segment (``grid.segments[s]``, the k-th of its column), whose cells
        start at the column's first owner cell (``grid.columns``) and whose cell slots are dz A + s."""
        world = world_of(params, w)
        if wp.static(not masked):
            at = param_row(grid.rest, w)  # the cell's key: the row of grid.rest
        kv = world.kv
        cv = world.cv
        cd = world.cd
        kvol = world.k_volume
        nx = grid.nx
        ny = grid.ny
        nz = grid.nz
        if wp.static(masked):
            n_active = grid.segments.shape[0]
            k = grid.segments[s] / (nx * ny)
            col = y * nx + x
            z0 = grid.columns[0, col] + k * grid.segment
            end = grid.columns[1, col]  # one past the column's last cell that owns an element
            z1 = wp.min(z0 + grid.segment, end)
        else:
            z0 = s * grid.segment
            z1 = wp.min(z0 + grid.segment, nz)
        X = mat83()
        V = mat83()
        F = mat83()
        if wp.static(masked):
            X, V = load_layer(X, V, 0, w, x, y, z0, grid, obj)
        else:
            X, V = load_layer(X, V, 0, w, x, y, z0, nx, ny, obj)
        for z in range(z0, z1):
            if z < nz - 1:
                if wp.static(masked):
                    X, V = load_layer(X, V, 4, w, x, y, z + 1, grid, obj)
                else:
                    X, V = load_layer(X, V, 4, w, x, y, z + 1, nx, ny, obj)
            for c in range(4):
                F[4 + c] = vec3(scalar(0.0))
            if wp.static(masked):
                at = (z - z0) * n_active + s  # the cell's key: its slot in grid.cell_table
            F = cell_elements(X, V, F, w, x, y, z, grid, at, kvol, kv, cv, cd, dt, obj, watchdog)
            for c in range(4):
                grid.cell_forces[w, c, column_slot(z, y, x, ny, grid.row_width)] = F[c]
                X[c] = X[4 + c]
                V[c] = V[4 + c]
                F[c] = F[4 + c]
        if z1 < nz:
            if wp.static(masked):
                if z1 == end:
                    # the column's top: no cell of it starts at layer z1, whose slot takes the forces on it instead
                    for c in range(4):
                        grid.cell_forces[w, c, column_slot(z1, y, x, ny, grid.row_width)] = F[c]
                else:
                    for c in range(4):
                        grid.segment_forces[w, c, column_slot(k, y, x, ny, grid.row_width)] = F[c]
            else:
                for c in range(4):
                    grid.segment_forces[w, c, column_slot(s, y, x, ny, grid.row_width)] = F[c]

    @wp.kernel(module="unique", enable_backward=False, cuda_max_registers=max_registers,
               module_options={"fast_math": fast_math})
    def lattice_forces(grid: ro.Grid, params: ro.Params, obj: ro.ObjectState, watchdog: ro.Watchdog, dt: scalar):
        """The edges and tets of every cell into the cell slots; the edges' Voigt fractions advanced in place.
        Masked: of the active column segments (``grid.segments``; the others' slots stay 0)."""
        if wp.static(not masked):
            segments = (grid.nz + grid.segment - 1) / grid.segment
        if wp.static(serial):
            w = wp.tid()
            if wp.static(snapshot):
                snapshot_step(w, watchdog)
            if wp.static(guarded):
                if watchdog.fail_step[w] != NO_FAILURE:
                    return  # a failed world is frozen where it failed
            if wp.static(masked):
                for i in range(grid.segments.shape[0]):
                    code = grid.segments[i]
                    one_column(w, code % grid.nx, (code / grid.nx) % grid.ny, i, grid, params, obj, watchdog, dt)
            else:
                for s in range(segments):
                    for y in range(grid.ny):
                        for x in range(grid.nx):
                            one_column(w, x, y, s, grid, params, obj, watchdog, dt)
        else:
            if wp.static(masked):
                w, i = wp.tid()
                if wp.static(snapshot):
                    if i == 0:
                        snapshot_step(w, watchdog)
            else:
                w, par, k = wp.tid()
                if wp.static(snapshot):
                    if par == 0 and k == 0:
                        snapshot_step(w, watchdog)
            if wp.static(guarded):
                if watchdog.fail_step[w] != NO_FAILURE:
                    return
            if wp.static(masked):
                code = grid.segments[i]
                one_column(w, code % grid.nx, (code / grid.nx) % grid.ny, i, grid, params, obj, watchdog, dt)
            else:
                j = k % grid.row_width
                ys = k / grid.row_width
                y = ys % grid.ny
                s = ys / grid.ny
                # the threads of group par start on cells of parity par and flip together as they walk
                x = 2 * j + ((par + y + s * grid.segment) & 1)
                if s < segments and x < grid.nx:
                    one_column(w, x, y, s, grid, params, obj, watchdog, dt)

    lattice_forces.cell_elements = cell_elements  # the tile path's cells (kernels/tile_lattice.py) call it too
    return lattice_forces


def lattice_gather_func(scalar, masked: bool = False):
    """The force of the cells on point p: the slots of the 4 columns that hold it, in a fixed order. ``masked``:
    p is a point of a cell-masked lattice, at grid point ``grid.point_grid[p]`` (slots of the segments that were
    not launched hold 0)."""
    return _lattice_gather_func(scalar, masked=True) if masked else _lattice_gather_func(scalar)


@functools.cache
def _lattice_gather_func(scalar, masked=False):
    _, vec3 = types(scalar)
    ro = roles(scalar)

    @wp.func(inline=True)
    def gather_point(w: int, p: int, grid: ro.Grid):
        """Masked: the box's gather at point p's grid point, each column's seams where its own segments begin."""
        if wp.static(masked):
            p = grid.point_grid[p]
        nx = grid.nx
        ny = grid.ny
        row_width = grid.row_width
        segment = grid.segment
        x = p % nx
        y = (p / nx) % ny
        z = p / (nx * ny)
        f = vec3(scalar(0.0))
        if wp.static(not masked):
            # a segment's first layer above the lattice's bottom also holds the top forces of the segment below it
            seam = z > 0 and z % segment == 0
        for c in range(4):
            ox = x - (c & 1)
            oy = y - ((c >> 1) & 1)
            if ox >= 0 and oy >= 0:
                # column (ox, oy) holds this point as its corner c
                f = f + grid.cell_forces[w, c, column_slot(z, oy, ox, ny, row_width)]
                if wp.static(masked):
                    dz = z - grid.columns[0, oy * nx + ox]
                    if dz > 0 and dz % segment == 0:
                        f = f + grid.segment_forces[w, c, column_slot(dz / segment - 1, oy, ox, ny, row_width)]
                else:
                    if seam:
                        f = f + grid.segment_forces[w, c, column_slot(z / segment - 1, oy, ox, ny, row_width)]
        return f

    return gather_point
