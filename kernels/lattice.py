"""Regular-lattice step: one thread per cell, no atomics, no index arrays.

The general path scatters every element's force into its points with float atomics (a 129^3 lattice:
about 200 M atomics a step, which is what bounds it on a GPU). On the box lattice of MODEL.md section 1 every
point is the origin of one (possibly virtual) cell, and every element has one owner cell:

- the cell's 5 tets (real cells only: the 5-tet split alternates with the parity of x + y + z);
- the 3 axis edges leaving its origin (+x, +y, +z) and the diagonals of the 3 faces through its origin
  (a face's diagonal joins its two even points), so the cells of the last layer own the boundary edges;
- the surface triangles of its boundary faces (low faces at 0, high faces at n - 2).

A thread loads its 8 corners once (registers, a ``mat83``), evaluates its elements with the same ``@wp.func``
as the scatter path, advances its edges' Voigt fractions in place (each is read by its owner only) and writes
the force on each of its 8 corners into slot ``dx + 2 dy + 4 dz`` of ``cell_forces[w, slot, cell]``. The point
update then gathers the 8 slots that hold each point (fixed order: deterministic on every device) before it
integrates. Cells are grouped by parity, threads and slots alike, so that the threads of a warp run the same
tet split and write whole cache lines.
"""

import functools

import warp as wp

from .common import (
    FAIL_EDGE,
    FAIL_TET,
    FAIL_TRIANGLE,
    NO_FAILURE,
    P_CD,
    P_CV,
    P_K_AREA,
    P_K_VOLUME,
    P_KV,
    helpers,
    types,
)
from .edges import edge_math_func
from .faces import tri_math_func
from .tets import tet_math_func

# columns of the per-geometry rest table ``lattice_rest`` [W or 1, REST_COUNT]
REST_AXIS = 0  # a0 h: rest Voigt length of a cell edge
REST_DIAG = 1  # a0 h sqrt(2): of a face diagonal
REST_TRI_A0 = 2  # rest area of a surface triangle
REST_TRI_G0 = 3  # its mean rest |dA/dx| (gradient shape forces)
REST_TET_V0 = 4  # [2 parities x 5] signed rest volume of each tet of a cell
REST_TET_G0 = 14  # [2 x 5] mean rest |dV/dx| (gradient shape forces)
REST_COUNT = 24

# v0..v7 of MODEL.md section 1 as (dx, dy, dz); a cell corner's slot is dx + 2 dy + 4 dz
CORNERS = ((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1), (0, 1, 0), (1, 1, 0), (1, 1, 1), (0, 1, 1))
EVEN_SPLIT = ((1, 2, 5, 0), (3, 0, 7, 2), (4, 7, 0, 5), (6, 5, 2, 7), (5, 2, 7, 0))
ODD_SPLIT = ((0, 1, 4, 3), (2, 3, 6, 1), (5, 4, 1, 6), (7, 6, 3, 4), (4, 1, 6, 3))
# boundary faces of a cell as (flag, slots c00, c10, c01, c11): c11 is opposite c00
FACES = (("x_lo", 0, 2, 4, 6), ("x_hi", 1, 3, 5, 7), ("y_lo", 0, 1, 4, 5), ("y_hi", 2, 3, 6, 7),
         ("z_lo", 0, 1, 2, 3), ("z_hi", 4, 5, 6, 7))


def slot(v: int) -> int:
    dx, dy, dz = CORNERS[v]
    return dx + 2 * dy + 4 * dz


def cell_tets(even: bool) -> tuple:
    """The 5 tets of an even / odd cell as slots, in MODEL.md's vertex order (signed volumes unchanged)."""
    return tuple(tuple(slot(v) for v in tet) for tet in (EVEN_SPLIT if even else ODD_SPLIT))


def face_triangles(even: bool) -> tuple:
    """Per boundary face: its 2 triangles as slots, split by the diagonal through the face's even points."""
    out = []
    for _, c00, c10, c01, c11 in FACES:
        c00_even = (bin(c00).count("1") % 2 == 0) == even  # parity of the lattice point at slot c00
        if c00_even:
            out.append(((c00, c11, c10), (c00, c11, c01)))
        else:
            out.append(((c10, c01, c00), (c10, c01, c11)))
    return tuple(out)


def rest_row(edge_rest_axis, edge_rest_diag, tri_a0, tri_g0, tet_v0_even, tet_v0_odd, tet_g0_even, tet_g0_odd):
    """One row of ``lattice_rest`` from the constants of the element classes."""
    row = [0.0] * REST_COUNT
    row[REST_AXIS], row[REST_DIAG], row[REST_TRI_A0], row[REST_TRI_G0] = edge_rest_axis, edge_rest_diag, tri_a0, tri_g0
    row[REST_TET_V0:REST_TET_V0 + 10] = list(tet_v0_even) + list(tet_v0_odd)
    row[REST_TET_G0:REST_TET_G0 + 10] = list(tet_g0_even) + list(tet_g0_odd)
    return row


@functools.cache
def lattice_forces_kernel(scalar, axial, force_clamp, gradient, edges_on, area_on, volume_on, watchdog, serial):
    _, vec3 = types(scalar)
    mat83 = wp.types.matrix(shape=(8, 3), dtype=scalar)
    vec6i = wp.types.vector(length=6, dtype=wp.int32)
    h = helpers(scalar)
    bad_vec, record_failure = h.bad_vec, h.record_failure
    param_row = h.param_row
    edge_math = edge_math_func(scalar, axial, force_clamp)
    tri_math = tri_math_func(scalar, gradient)
    tet_math = tet_math_func(scalar, gradient)

    @wp.func(inline=True)
    def watch(f: vec3, kind: int, w: int, force_limit: scalar, world_step: wp.array(dtype=wp.int32),
              fail_step: wp.array(dtype=wp.int32), fail_kind: wp.array(dtype=wp.int32)):
        if wp.static(watchdog):
            if bad_vec(f, force_limit):
                record_failure(fail_step, fail_kind, world_step, w, kind)

    @wp.func(inline=True)
    def add_edge(X: mat83, V: mat83, F: mat83, i: int, j: int, w: int, e: int, rest: scalar, kv: scalar,
                 cv: scalar, cd: scalar, dt: scalar, edge_voigt_fraction: wp.array2d(dtype=scalar),
                 force_limit: scalar, world_step: wp.array(dtype=wp.int32), fail_step: wp.array(dtype=wp.int32),
                 fail_kind: wp.array(dtype=wp.int32)):
        a = edge_voigt_fraction[w, e]
        force, da = edge_math(X[i], X[j], V[i], V[j], a, rest, kv, cv, cd)
        edge_voigt_fraction[w, e] = a + dt * da  # start-of-step reading: this cell is the edge's only reader
        watch(force, FAIL_EDGE, w, force_limit, world_step, fail_step, fail_kind)
        F[i] = F[i] + force
        F[j] = F[j] - force
        return F

    @wp.func(inline=True)
    def add_tet(X: mat83, F: mat83, a: int, b: int, c: int, d: int, w: int, rest: scalar, k_volume: scalar,
                rest_grad: scalar, force_limit: scalar, world_step: wp.array(dtype=wp.int32),
                fail_step: wp.array(dtype=wp.int32), fail_kind: wp.array(dtype=wp.int32)):
        fa, fb, fc, fd = tet_math(X[a], X[b], X[c], X[d], rest, k_volume, rest_grad)
        # every vertex force carries the same s = k (V - V0) / |V0|: a NaN, inf or runaway s shows in fa
        watch(fa, FAIL_TET, w, force_limit, world_step, fail_step, fail_kind)
        F[a] = F[a] + fa
        F[b] = F[b] + fb
        F[c] = F[c] + fc
        F[d] = F[d] + fd
        return F

    @wp.func(inline=True)
    def add_tri(X: mat83, F: mat83, a: int, b: int, c: int, w: int, rest: scalar, k_area: scalar,
                rest_grad: scalar, force_limit: scalar, world_step: wp.array(dtype=wp.int32),
                fail_step: wp.array(dtype=wp.int32), fail_kind: wp.array(dtype=wp.int32)):
        fa, fb, fc = tri_math(X[a], X[b], X[c], rest, k_area, rest_grad)
        watch(fa, FAIL_TRIANGLE, w, force_limit, world_step, fail_step, fail_kind)
        F[a] = F[a] + fa
        F[b] = F[b] + fb
        F[c] = F[c] + fc
        return F

    def parity_elements(even: bool):
        """The elements whose slots depend on the cell's parity, unrolled with constant slots."""
        t = cell_tets(even)
        tri = face_triangles(even)
        col = REST_TET_V0 + (0 if even else 5)
        gcol = REST_TET_G0 + (0 if even else 5)
        # face diagonals through the origin's faces (normal x, y, z), as (slot, slot)
        dx_a, dx_b = (0, 6) if even else (2, 4)
        dy_a, dy_b = (0, 5) if even else (1, 4)
        dz_a, dz_b = (0, 3) if even else (1, 2)
        tri_slots = wp.types.matrix(shape=(6, 6), dtype=wp.int32)(*[s for face in tri for tr in face for s in tr])
        tet_slots = wp.types.matrix(shape=(5, 4), dtype=wp.int32)(*[s for tet in t for s in tet])

        @wp.func(module="unique", inline=True)
        def elements(
            X: mat83, V: mat83, F: mat83, w: int, real: bool, diag_x: bool, diag_y: bool, diag_z: bool,
            faces: vec6i, e_x: int, e_y: int, e_z: int,
            lattice_rest: wp.array2d(dtype=scalar), rrow: int, world_params: wp.array2d(dtype=scalar), row: int,
            kv: scalar, cv: scalar, cd: scalar, dt: scalar, edge_voigt_fraction: wp.array2d(dtype=scalar),
            force_limit: scalar, world_step: wp.array(dtype=wp.int32), fail_step: wp.array(dtype=wp.int32),
            fail_kind: wp.array(dtype=wp.int32),
        ):
            if wp.static(volume_on):
                if real:
                    kvol = world_params[row, P_K_VOLUME]
                    for k in range(5):
                        # k is unrolled; the slots of tet k are constants
                        F = add_tet(X, F, wp.static(tet_slots)[k, 0], wp.static(tet_slots)[k, 1],
                                    wp.static(tet_slots)[k, 2], wp.static(tet_slots)[k, 3], w,
                                    lattice_rest[rrow, col + k], kvol, lattice_rest[rrow, gcol + k], force_limit,
                                    world_step, fail_step, fail_kind)
            if wp.static(edges_on):
                rd = lattice_rest[rrow, REST_DIAG]
                if diag_x:
                    F = add_edge(X, V, F, wp.static(dx_a), wp.static(dx_b), w, e_x, rd, kv, cv, cd, dt,
                                 edge_voigt_fraction, force_limit, world_step, fail_step, fail_kind)
                if diag_y:
                    F = add_edge(X, V, F, wp.static(dy_a), wp.static(dy_b), w, e_y, rd, kv, cv, cd, dt,
                                 edge_voigt_fraction, force_limit, world_step, fail_step, fail_kind)
                if diag_z:
                    F = add_edge(X, V, F, wp.static(dz_a), wp.static(dz_b), w, e_z, rd, kv, cv, cd, dt,
                                 edge_voigt_fraction, force_limit, world_step, fail_step, fail_kind)
            if wp.static(area_on):
                if real:
                    ka = world_params[row, P_K_AREA]
                    a0 = lattice_rest[rrow, REST_TRI_A0]
                    g0 = lattice_rest[rrow, REST_TRI_G0]
                    for k in range(6):
                        if faces[k] != 0:
                            # k is unrolled; the slots of face k's two triangles are constants
                            F = add_tri(X, F, wp.static(tri_slots)[k, 0], wp.static(tri_slots)[k, 1],
                                        wp.static(tri_slots)[k, 2], w, a0, ka, g0, force_limit, world_step,
                                        fail_step, fail_kind)
                            F = add_tri(X, F, wp.static(tri_slots)[k, 3], wp.static(tri_slots)[k, 4],
                                        wp.static(tri_slots)[k, 5], w, a0, ka, g0, force_limit, world_step,
                                        fail_step, fail_kind)
            return F

        return elements

    even_elements = parity_elements(True)
    odd_elements = parity_elements(False)

    @wp.func(inline=True)
    def one_cell(
        w: int, x: int, y: int, z: int, nx: int, ny: int, nz: int, row_width: int,
        lattice_rest: wp.array2d(dtype=scalar), world_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3),
        particle_qd: wp.array2d(dtype=vec3), dt: scalar, force_limit: scalar, world_step: wp.array(dtype=wp.int32),
        edge_voigt_fraction: wp.array2d(dtype=scalar), cell_forces: wp.array3d(dtype=vec3),
        fail_step: wp.array(dtype=wp.int32), fail_kind: wp.array(dtype=wp.int32),
    ):
        sy = nx
        sz = nx * ny
        p = (z * ny + y) * nx + x
        hx = x < nx - 1
        hy = y < ny - 1
        hz = z < nz - 1
        X = mat83()
        V = mat83()
        F = mat83()
        for c in range(8):
            # corner c of this (possibly virtual) cell; a corner past the lattice's end is never used
            idx = p
            if (c & 1 == 0 or hx) and (c & 2 == 0 or hy) and (c & 4 == 0 or hz):
                idx = p + (c & 1) + ((c >> 1) & 1) * sy + ((c >> 2) & 1) * sz
            X[c] = particle_q[w, idx]
            if wp.static(edges_on):
                V[c] = particle_qd[w, idx]
        row = param_row(world_params, w)
        rrow = param_row(lattice_rest, w)
        n_x = (nx - 1) * ny * nz
        n_y = nx * (ny - 1) * nz
        kv = world_params[row, P_KV]
        cv = world_params[row, P_CV]
        cd = world_params[row, P_CD]
        if wp.static(edges_on):
            ra = lattice_rest[rrow, REST_AXIS]
            if hx:
                F = add_edge(X, V, F, 0, 1, w, (z * ny + y) * (nx - 1) + x, ra, kv, cv, cd, dt, edge_voigt_fraction,
                             force_limit, world_step, fail_step, fail_kind)
            if hy:
                F = add_edge(X, V, F, 0, 2, w, n_x + (z * (ny - 1) + y) * nx + x, ra, kv, cv, cd, dt,
                             edge_voigt_fraction, force_limit, world_step, fail_step, fail_kind)
            if hz:
                F = add_edge(X, V, F, 0, 4, w, n_x + n_y + p, ra, kv, cv, cd, dt, edge_voigt_fraction, force_limit,
                             world_step, fail_step, fail_kind)
        # diagonal edge ids of the faces through the origin (normal x, y, z), after the axis edges
        base = n_x + n_y + nx * ny * (nz - 1)
        n_xn = nx * (ny - 1) * (nz - 1)
        n_yn = (nx - 1) * ny * (nz - 1)
        e_x = base + (z * (ny - 1) + y) * nx + x
        e_y = base + n_xn + (z * ny + y) * (nx - 1) + x
        e_z = base + n_xn + n_yn + (z * (ny - 1) + y) * (nx - 1) + x
        faces = vec6i(
            wp.where(x == 0, 1, 0), wp.where(x == nx - 2, 1, 0), wp.where(y == 0, 1, 0), wp.where(y == ny - 2, 1, 0),
            wp.where(z == 0, 1, 0), wp.where(z == nz - 2, 1, 0))
        real = hx and hy and hz
        if ((x + y + z) & 1) == 0:
            F = even_elements(X, V, F, w, real, hy and hz, hx and hz, hx and hy, faces, e_x, e_y, e_z, lattice_rest,
                              rrow, world_params, row, kv, cv, cd, dt, edge_voigt_fraction, force_limit, world_step,
                              fail_step, fail_kind)
        else:
            F = odd_elements(X, V, F, w, real, hy and hz, hx and hz, hx and hy, faces, e_x, e_y, e_z, lattice_rest,
                             rrow, world_params, row, kv, cv, cd, dt, edge_voigt_fraction, force_limit, world_step,
                             fail_step, fail_kind)
        slot_index = ((x + y + z) & 1) * (row_width * ny * nz) + (z * ny + y) * row_width + x / 2
        for c in range(8):
            cell_forces[w, c, slot_index] = F[c]

    @wp.kernel(module="unique", enable_backward=False)
    def lattice_forces(
        nx: int,
        ny: int,
        nz: int,
        row_width: int,  # threads per (y, z) row of one parity: ceil(nx / 2)
        lattice_rest: wp.array2d(dtype=scalar),  # [W or 1, REST_COUNT]
        world_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3),
        particle_qd: wp.array2d(dtype=vec3),
        dt: scalar,
        force_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        edge_voigt_fraction: wp.array2d(dtype=scalar),  # [W, E] a, advanced in place by each edge's owner cell
        cell_forces: wp.array3d(dtype=vec3),  # [W, 8, 2 row_width ny nz] out: a cell's force on its corners
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        if wp.static(serial):
            w = wp.tid()
            if wp.static(watchdog):
                if fail_step[w] != NO_FAILURE:
                    return  # a failed world is frozen where it failed
            for z in range(nz):
                for y in range(ny):
                    for x in range(nx):
                        one_cell(w, x, y, z, nx, ny, nz, row_width, lattice_rest, world_params, particle_q,
                                 particle_qd, dt, force_limit, world_step, edge_voigt_fraction, cell_forces, fail_step,
                                 fail_kind)
        else:
            w, par, k = wp.tid()
            if wp.static(watchdog):
                if fail_step[w] != NO_FAILURE:
                    return
            j = k % row_width
            yz = k / row_width
            y = yz % ny
            z = yz / ny
            x = 2 * j + ((par + y + z) & 1)
            if z < nz and x < nx:
                one_cell(w, x, y, z, nx, ny, nz, row_width, lattice_rest, world_params, particle_q, particle_qd, dt,
                         force_limit, world_step, edge_voigt_fraction, cell_forces, fail_step, fail_kind)

    return lattice_forces


@functools.cache
def lattice_gather_func(scalar):
    """Add to point p's force the 8 cell slots that hold it (contacts are already there), in a fixed order."""
    _, vec3 = types(scalar)

    @wp.func(inline=True)
    def gather_point(w: int, p: int, nx: int, ny: int, nz: int, row_width: int,
                     cell_forces: wp.array3d(dtype=vec3), particle_f: wp.array2d(dtype=vec3)):
        x = p % nx
        y = (p / nx) % ny
        z = p / (nx * ny)
        half = row_width * ny * nz
        f = particle_f[w, p]
        for c in range(8):
            ox = x - (c & 1)
            oy = y - ((c >> 1) & 1)
            oz = z - ((c >> 2) & 1)
            if ox >= 0 and oy >= 0 and oz >= 0:
                # the cell with origin o holds this point in slot c; cells are stored grouped by parity
                f = f + cell_forces[w, c, ((ox + oy + oz) & 1) * half + (oz * ny + oy) * row_width + ox / 2]
        particle_f[w, p] = f

    return gather_point
