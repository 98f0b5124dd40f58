"""Gather step for the regular box lattice: one thread per point, no atomics in the element forces.

On a GPU the scatter path spends its time in atomics (a 129^3 lattice scatters 200 M float atomics a step).
Here each point finds its incident edges, tets and surface triangles by index arithmetic on the lattice
(MODEL.md section 1: the 5-tet split alternates with the cell's parity), evaluates each with the same
``@wp.func`` as the scatter path and keeps its own share, so every element is evaluated once per incident
point (edges twice, tets four times): more arithmetic, far less memory traffic. The Voigt fraction of an
edge is advanced by a separate per-edge launch from the rate its lower point wrote, so no thread reads an
``a`` another thread has already changed.

Points of even x + y + z are the central-tet vertices (18 edges, 32 tets), odd points the corner-tet apexes
(6 edges, 8 tets); threads are grouped by parity so that a warp never mixes the two.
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
REST_TET_V0 = 2  # [2 parities x 5] signed rest volume of each tet of a cell
REST_TET_G0 = 12  # [2 x 5] mean rest |dV/dx| (gradient shape forces)
REST_COUNT = 22

# v0..v7 of MODEL.md section 1 as (dx, dy, dz), and the local vertex at offset code dx + 2 dy + 4 dz
CORNERS = ((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1), (0, 1, 0), (1, 1, 0), (1, 1, 1), (0, 1, 1))
CORNER_AT_CODE = tuple(CORNERS.index((c & 1, (c >> 1) & 1, (c >> 2) & 1)) for c in range(8))
EVEN_SPLIT = ((1, 2, 5, 0), (3, 0, 7, 2), (4, 7, 0, 5), (6, 5, 2, 7), (5, 2, 7, 0))
ODD_SPLIT = ((0, 1, 4, 3), (2, 3, 6, 1), (5, 4, 1, 6), (7, 6, 3, 4), (4, 1, 6, 3))


def lattice_tables():
    """Small int tables for the kernel: split [2, 5, 4], membership [2, 8, 4, 2] (tet, slot; -1 = none)."""
    split = [EVEN_SPLIT, ODD_SPLIT]
    member = [[[[-1, -1]] * 4 for _ in range(8)] for _ in range(2)]
    for par in range(2):
        for v in range(8):
            found = [[t, tet.index(v)] for t, tet in enumerate(split[par]) if v in tet]
            member[par][v] = found + [[-1, -1]] * (4 - len(found))
    return split, member, CORNER_AT_CODE


@functools.cache
def gather_kernel(scalar, axial, force_clamp, gradient, edges_on, area_on, volume_on, watchdog):
    _, vec3 = types(scalar)
    h = helpers(scalar)
    param_row, bad_vec, record_failure = h.param_row, h.bad_vec, h.record_failure
    edge_math = edge_math_func(scalar, axial, force_clamp)
    tri_math = tri_math_func(scalar, gradient)
    tet_math = tet_math_func(scalar, gradient)

    @wp.func
    def lin(x: int, y: int, z: int, cx: int, cy: int):
        return (z * cy + y) * cx + x

    @wp.func
    def inside(x: int, y: int, z: int, nx: int, ny: int, nz: int):
        return x >= 0 and y >= 0 and z >= 0 and x < nx and y < ny and z < nz

    @wp.func
    def edge_share(
        w: int, p: int, q: int, e: int, rest: scalar, row: int, world_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3), particle_qd: wp.array2d(dtype=vec3),
        edge_voigt_fraction: wp.array2d(dtype=scalar), edge_voigt_rate: wp.array2d(dtype=scalar),
        force_limit: scalar, world_step: wp.array(dtype=wp.int32), fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        i = wp.min(p, q)
        j = wp.max(p, q)
        force, da = edge_math(particle_q[w, i], particle_q[w, j], particle_qd[w, i], particle_qd[w, j],
                              edge_voigt_fraction[w, e], rest, world_params[row, P_KV], world_params[row, P_CV],
                              world_params[row, P_CD])
        if wp.static(watchdog):
            if bad_vec(force, force_limit):
                record_failure(fail_step, fail_kind, world_step, w, FAIL_EDGE)
        if p == i:
            edge_voigt_rate[w, e] = da  # the lower point owns the edge's state update
            return force
        return -force

    @wp.kernel(module="unique")
    def gather_forces(
        nx: int,
        ny: int,
        nz: int,
        row_width: int,  # threads per (y, z) row of one parity: ceil(nx / 2)
        split: wp.array3d(dtype=wp.int32),  # [2, 5, 4] local vertices of the 5 tets of an even / odd cell
        member: wp.array4d(dtype=wp.int32),  # [2, 8, 4, 2] (tet, slot) of the tets holding each local vertex
        corner_at_code: wp.array(dtype=wp.int32),  # [8] local vertex at offset dx + 2 dy + 4 dz
        lattice_rest: wp.array2d(dtype=scalar),  # [W or 1, REST_COUNT]
        point_surface: wp.array(dtype=wp.int32),  # [N] surface-vertex index, -1 inside
        svert_offsets: wp.array(dtype=wp.int32),
        svert_tris: wp.array(dtype=wp.int32),
        tri_indices: wp.array2d(dtype=wp.int32),
        tri_rest_area: wp.array2d(dtype=scalar),
        tri_rest_grad: wp.array2d(dtype=scalar),
        world_params: wp.array2d(dtype=scalar),
        particle_q: wp.array2d(dtype=vec3),
        particle_qd: wp.array2d(dtype=vec3),
        edge_voigt_fraction: wp.array2d(dtype=scalar),  # [W, E] read only here
        force_limit: scalar,
        world_step: wp.array(dtype=wp.int32),
        edge_voigt_rate: wp.array2d(dtype=scalar),  # [W, E] out: da/dt, written by each edge's lower point
        particle_f: wp.array2d(dtype=vec3),  # [W, N] in: contact reactions (surface points); out: total force
        fail_step: wp.array(dtype=wp.int32),
        fail_kind: wp.array(dtype=wp.int32),
    ):
        w, par, k = wp.tid()
        j_row = k % row_width
        yz = k / row_width
        y = yz % ny
        z = yz / ny
        x = 2 * j_row + ((par + y + z) & 1)
        if z >= nz or x >= nx:
            return
        p = lin(x, y, z, nx, ny)
        row = param_row(world_params, w)
        rrow = param_row(lattice_rest, w)
        f = vec3(scalar(0.0))
        surface = point_surface[p]
        if surface >= 0:
            f = particle_f[w, p]
        stride_y = nx
        stride_z = nx * ny
        if wp.static(edges_on):
            rest_axis = lattice_rest[rrow, REST_AXIS]
            # cell edges: the 6 axis neighbours; id = axis block + index of the lower end in that block's grid
            n_x_edges = (nx - 1) * ny * nz
            n_y_edges = nx * (ny - 1) * nz
            for side in range(2):
                s = 2 * side - 1
                if inside(x + s, y, z, nx, ny, nz):
                    lx = wp.min(x, x + s)
                    f += edge_share(w, p, p + s, lin(lx, y, z, nx - 1, ny), rest_axis, row, world_params,
                                    particle_q, particle_qd, edge_voigt_fraction, edge_voigt_rate, force_limit,
                                    world_step, fail_step, fail_kind)
                if inside(x, y + s, z, nx, ny, nz):
                    ly = wp.min(y, y + s)
                    f += edge_share(w, p, p + s * stride_y, n_x_edges + lin(x, ly, z, nx, ny - 1), rest_axis, row,
                                    world_params, particle_q, particle_qd, edge_voigt_fraction, edge_voigt_rate,
                                    force_limit, world_step, fail_step, fail_kind)
                if inside(x, y, z + s, nx, ny, nz):
                    lz = wp.min(z, z + s)
                    f += edge_share(w, p, p + s * stride_z, n_x_edges + n_y_edges + lin(x, y, lz, nx, ny), rest_axis,
                                    row, world_params, particle_q, particle_qd, edge_voigt_fraction, edge_voigt_rate,
                                    force_limit, world_step, fail_step, fail_kind)
            if par == 0:
                # every face square around an even point has its diagonal through it (odd points: none)
                rest_diag = lattice_rest[rrow, REST_DIAG]
                base = n_x_edges + n_y_edges + nx * ny * (nz - 1)
                n_xn = nx * (ny - 1) * (nz - 1)
                n_yn = (nx - 1) * ny * (nz - 1)
                for sa in range(2):
                    for sb in range(2):
                        da_ = 2 * sa - 1
                        db_ = 2 * sb - 1
                        # normal x: in-plane (y, z)
                        if inside(x, y + da_, z + db_, nx, ny, nz):
                            e = base + lin(x, wp.min(y, y + da_), wp.min(z, z + db_), nx, ny - 1)
                            f += edge_share(w, p, p + da_ * stride_y + db_ * stride_z, e, rest_diag, row,
                                            world_params, particle_q, particle_qd, edge_voigt_fraction,
                                            edge_voigt_rate, force_limit, world_step, fail_step, fail_kind)
                        # normal y: in-plane (x, z)
                        if inside(x + da_, y, z + db_, nx, ny, nz):
                            e = base + n_xn + lin(wp.min(x, x + da_), y, wp.min(z, z + db_), nx - 1, ny)
                            f += edge_share(w, p, p + da_ + db_ * stride_z, e, rest_diag, row, world_params,
                                            particle_q, particle_qd, edge_voigt_fraction, edge_voigt_rate,
                                            force_limit, world_step, fail_step, fail_kind)
                        # normal z: in-plane (x, y)
                        if inside(x + da_, y + db_, z, nx, ny, nz):
                            e = base + n_xn + n_yn + lin(wp.min(x, x + da_), wp.min(y, y + db_), z, nx - 1, ny - 1)
                            f += edge_share(w, p, p + da_ + db_ * stride_y, e, rest_diag, row, world_params,
                                            particle_q, particle_qd, edge_voigt_fraction, edge_voigt_rate,
                                            force_limit, world_step, fail_step, fail_kind)
        if wp.static(volume_on):
            k_volume = world_params[row, P_K_VOLUME]
            for code in range(8):
                ox = code & 1
                oy = (code >> 1) & 1
                oz = (code >> 2) & 1
                cx = x - ox
                cy = y - oy
                cz = z - oz
                if inside(cx, cy, cz, nx - 1, ny - 1, nz - 1):
                    cpar = (cx + cy + cz) & 1
                    v = corner_at_code[code]
                    cell = lin(cx, cy, cz, nx, ny)  # the cell's v0 point
                    for m in range(4):
                        t = member[cpar, v, m, 0]
                        if t >= 0:
                            slot = member[cpar, v, m, 1]
                            ids = wp.vec4i(0)
                            for c in range(4):
                                lv = split[cpar, t, c]
                                dx = 0
                                dy = 0
                                dz = 0
                                if lv == 1 or lv == 2 or lv == 5 or lv == 6:
                                    dx = 1
                                if lv >= 4:
                                    dy = 1
                                if lv == 2 or lv == 3 or lv == 6 or lv == 7:
                                    dz = 1
                                ids[c] = cell + dx + dy * stride_y + dz * stride_z
                            col = cpar * 5 + t
                            fa, fb, fc, fd = tet_math(particle_q[w, ids[0]], particle_q[w, ids[1]],
                                                      particle_q[w, ids[2]], particle_q[w, ids[3]],
                                                      lattice_rest[rrow, REST_TET_V0 + col], k_volume,
                                                      lattice_rest[rrow, REST_TET_G0 + col])
                            mine = fa
                            if slot == 1:
                                mine = fb
                            if slot == 2:
                                mine = fc
                            if slot == 3:
                                mine = fd
                            if wp.static(watchdog):
                                if bad_vec(mine, force_limit):
                                    record_failure(fail_step, fail_kind, world_step, w, FAIL_TET)
                            f += mine
        if wp.static(area_on):
            if surface >= 0:
                k_area = world_params[row, P_K_AREA]
                for m in range(svert_offsets[surface], svert_offsets[surface + 1]):
                    t = svert_tris[m]
                    ia = tri_indices[t, 0]
                    ib = tri_indices[t, 1]
                    ic = tri_indices[t, 2]
                    fa, fb, fc = tri_math(particle_q[w, ia], particle_q[w, ib], particle_q[w, ic],
                                          tri_rest_area[param_row(tri_rest_area, w), t], k_area,
                                          tri_rest_grad[param_row(tri_rest_grad, w), t])
                    mine = fa
                    if ib == p:
                        mine = fb
                    if ic == p:
                        mine = fc
                    if wp.static(watchdog):
                        if bad_vec(mine, force_limit):
                            record_failure(fail_step, fail_kind, world_step, w, FAIL_TRIANGLE)
                    f += mine
        particle_f[w, p] = f

    return gather_forces


@functools.cache
def edge_state_kernel(scalar):
    """a <- a + dt da for every edge, from the rates the gather kernel wrote (start-of-step reading)."""

    @wp.kernel(module="unique")
    def advance_voigt_fraction(
        dt: scalar,
        fail_step: wp.array(dtype=wp.int32),
        edge_voigt_rate: wp.array2d(dtype=scalar),
        edge_voigt_fraction: wp.array2d(dtype=scalar),
    ):
        w, e = wp.tid()
        if fail_step[w] == NO_FAILURE:
            edge_voigt_fraction[w, e] = edge_voigt_fraction[w, e] + dt * edge_voigt_rate[w, e]

    return advance_voigt_fraction
