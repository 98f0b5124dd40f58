"""Independent float64 NumPy reference of MODEL.md, the oracle for the Warp kernels.

Everything here is written from /work/shared/MODEL.md alone and must stay independent of the
project's code: it imports neither ``warp`` nor ``warp_rheo``. It favours clarity over speed, but
vectorises the per-element terms so that the paper's 1000-step run takes about a second.

Conventions: SI units, +Y up, arrays of points are ``(N, 3)`` float64. Section numbers refer to
MODEL.md.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from pathlib import Path

import numpy as np

FACE_AXES = {"+x": (0, 1.0), "-x": (0, -1.0), "+y": (1, 1.0), "-y": (1, -1.0), "+z": (2, 1.0), "-z": (2, -1.0)}
# Texture coordinates per face: (axis giving u, axis giving v) -- the lower, then the higher remaining axis.
FACE_UV_AXES = {"x": (1, 2), "y": (0, 2), "z": (0, 1)}
BARY_TOL = 1e-9  # section 5 step 1: c inside the triangle when every b_k >= -1e-9
CLAMP_FLOOR = 1e-6  # [N] section 2: the paper clamp fires only when |f2| exceeds this


# --------------------------------------------------------------------------------------------
# small vector helpers
# --------------------------------------------------------------------------------------------


def _norm(a):
    return np.sqrt(np.einsum("...i,...i->...", a, a))


def _unit(a):
    return a / _norm(a)[..., None]


def _dot(a, b):
    return np.einsum("...i,...i->...", a, b)


def _scatter(index, values, n):
    """Sum rows of ``values`` (K, 3) into an (n, 3) array at rows ``index`` (K,)."""
    out = np.empty((n, 3))
    for k in range(3):
        out[:, k] = np.bincount(index, weights=values[:, k], minlength=n)
    return out


# --------------------------------------------------------------------------------------------
# section 1: lattice
# --------------------------------------------------------------------------------------------

_ODD_TETS = ((0, 1, 4, 3), (2, 3, 6, 1), (5, 4, 1, 6), (7, 6, 3, 4), (4, 1, 6, 3))
_EVEN_TETS = ((1, 2, 5, 0), (3, 0, 7, 2), (4, 7, 0, 5), (6, 5, 2, 7), (5, 2, 7, 0))
# Faces of a tet (a, b, c, d), each listed with the vertex opposite to it.
_TET_FACES = (((1, 2, 3), 0), ((0, 2, 3), 1), ((0, 1, 3), 2), ((0, 1, 2), 3))


def build_lattice(nx, ny, nz, spacing, center):
    """Tetrahedral lattice of MODEL.md section 1, built by brute force from the tets.

    Args:
        nx, ny, nz: points per side.
        spacing: point spacing h [m].
        center: bounding-box centre [m], shape [3].

    Returns:
        dict with ``points`` [m] (N, 3); ``tets`` (T, 4) int64 in MODEL.md's order; ``edges`` (E, 2)
        int64 unique tet edges, rows sorted and lexicographically ordered; ``tris`` (F, 3) int64
        surface triangles wound outward (listed in tet order, then face order within the tet);
        ``tri_face`` (F,) box face labels; ``tri_uv`` (F, 3, 2) texture coordinates; ``grid`` (N, 3)
        integer grid indices; ``topology`` (see :func:`surface_topology`).
    """
    n = nx * ny * nz
    idx = np.arange(n)
    grid = np.stack([idx % nx, (idx // nx) % ny, idx // (nx * ny)], axis=1).astype(np.int64)
    points = grid * float(spacing)
    points = points - 0.5 * (points.min(axis=0) + points.max(axis=0)) + np.asarray(center, dtype=np.float64)

    def p(x, y, z):
        return (z * ny + y) * nx + x

    tets = []
    for z in range(nz - 1):
        for y in range(ny - 1):
            for x in range(nx - 1):
                v = (p(x, y, z), p(x + 1, y, z), p(x + 1, y, z + 1), p(x, y, z + 1),
                     p(x, y + 1, z), p(x + 1, y + 1, z), p(x + 1, y + 1, z + 1), p(x, y + 1, z + 1))
                pattern = _ODD_TETS if (x ^ y ^ z) & 1 else _EVEN_TETS
                tets.extend(tuple(v[k] for k in t) for t in pattern)
    tets = np.array(tets, dtype=np.int64).reshape(-1, 4)

    edge_set = set()
    for t in tets:
        for i in range(4):
            for j in range(i + 1, 4):
                edge_set.add((min(t[i], t[j]), max(t[i], t[j])))
    edges = np.array(sorted(edge_set), dtype=np.int64).reshape(-1, 2)

    face_count = {}
    for t in tets:
        for face, _ in _TET_FACES:
            key = tuple(sorted(int(t[k]) for k in face))
            face_count[key] = face_count.get(key, 0) + 1

    tris, tri_face = [], []
    lo, hi = grid.min(axis=0), grid.max(axis=0)
    for t in tets:
        for face, opposite in _TET_FACES:
            tri = [int(t[k]) for k in face]
            if face_count[tuple(sorted(tri))] != 1:
                continue
            a, b, c = points[tri]
            if np.dot(np.cross(b - a, c - a), points[t[opposite]] - a) > 0.0:
                tri = [tri[0], tri[2], tri[1]]  # the normal must point away from the tet's 4th vertex
            g = grid[tri]
            labels = [f"{s}{'xyz'[ax]}" for ax in range(3) for s, bound in (("-", lo), ("+", hi))
                      if np.all(g[:, ax] == bound[ax])]
            assert len(labels) == 1, (tri, labels)
            tris.append(tri)
            tri_face.append(labels[0])
    tris = np.array(tris, dtype=np.int64).reshape(-1, 3)
    tri_face = np.array(tri_face)

    pmin, pmax = points.min(axis=0), points.max(axis=0)
    tri_uv = np.empty((len(tris), 3, 2))
    for f, (tri, label) in enumerate(zip(tris, tri_face)):
        ua, va = FACE_UV_AXES[label[1]]
        for k in range(3):
            q = points[tri[k]]
            tri_uv[f, k, 0] = (q[ua] - pmin[ua]) / (pmax[ua] - pmin[ua])
            tri_uv[f, k, 1] = (q[va] - pmin[va]) / (pmax[va] - pmin[va])

    return {"points": points, "tets": tets, "edges": edges, "tris": tris, "tri_face": tri_face,
            "tri_uv": tri_uv, "grid": grid, "topology": surface_topology(tris)}


def surface_topology(tris):
    """Adjacency of a closed surface: ``edge_tris`` {(i, j): [tri, ...]}, ``vertex_tris`` {i: [tri, ...]}.

    Keys of ``edge_tris`` are sorted point pairs; the triangle lists are in increasing index.
    """
    edge_tris, vertex_tris = {}, {}
    for f, tri in enumerate(np.asarray(tris)):
        for k in range(3):
            i, j = int(tri[k]), int(tri[(k + 1) % 3])
            edge_tris.setdefault((min(i, j), max(i, j)), []).append(f)
            vertex_tris.setdefault(int(tri[k]), []).append(f)
    return {"edge_tris": edge_tris, "vertex_tris": vertex_tris}


def tet_volumes(x, tets):
    """Signed volumes V = (A - D) . ((B - D) x (C - D)) / 6 [m^3], shape (T,)."""
    a, b, c, d = (x[tets[:, k]] for k in range(4))
    return _dot(a - d, np.cross(b - d, c - d)) / 6.0


def tri_areas(x, tris):
    """Triangle areas [m^2], shape (F,)."""
    a, b, c = (x[tris[:, k]] for k in range(3))
    return 0.5 * _norm(np.cross(b - a, c - a))


def point_masses(points, tets, total_mass, distribution="equal"):
    """Point masses [kg], shape (N,).

    ``"equal"`` (default): M / N each. ``"volume"``: each tet gives a quarter of its |V| to each of its
    four points, normalised so the masses sum to M.
    """
    n = len(points)
    if distribution == "equal":
        return np.full(n, float(total_mass) / n)
    if distribution == "volume":
        vol = np.abs(tet_volumes(points, tets))
        m = np.bincount(tets.ravel(), weights=np.repeat(vol / 4.0, 4), minlength=n)
        return m * (float(total_mass) / m.sum())
    raise ValueError(f"unknown mass distribution {distribution!r}")


# --------------------------------------------------------------------------------------------
# section 2: three-element edges
# --------------------------------------------------------------------------------------------


def _edge_kinematics(x, v, edges):
    d = x[edges[:, 1]] - x[edges[:, 0]]
    length = _norm(d)
    e1 = d / length[:, None]
    w = v[edges[:, 1]] - v[edges[:, 0]]
    return length, e1, w, _dot(w, e1)


def voigt_fraction_rate(x, v, a, edges, rest_voigt_length, kv, cv, cd):
    """da/dt of every edge [1/s], shape (E,), section 2."""
    length, _, _, xdot = _edge_kinematics(x, v, edges)
    return (-kv * (a * length - rest_voigt_length) - xdot * (cv * a - cd * (1.0 - a))) / (length * (cv + cd))


def edge_forces(x, v, a, edges, rest_voigt_length, kv, cv, cd, voigt_damping="paper", paper_force_clamp=False):
    """Three-element edge forces, MODEL.md section 2.

    Args:
        x, v: point positions [m] and velocities [m/s], (N, 3).
        a: Voigt fractions, (E,). rest_voigt_length: L [m], (E,).
        kv [N/m], cv [N s/m], cd [N s/m]: the paper's K_v, D_v, D_d.
        voigt_damping: ``"paper"`` (f2 = cv (da X e1 + a w)) or ``"axial"`` (f2 = cv (da X + a Xdot) e1).
        paper_force_clamp: F = 0 where |f1| < |f2| and |f2| > 1e-6 N.

    Returns:
        (f, da): per-point forces [N] (N, 3), F on i and -F on j; da/dt [1/s] (E,).
    """
    length, e1, w, xdot = _edge_kinematics(x, v, edges)
    da = (-kv * (a * length - rest_voigt_length) - xdot * (cv * a - cd * (1.0 - a))) / (length * (cv + cd))
    f1 = (kv * (a * length - rest_voigt_length))[:, None] * e1
    if voigt_damping == "paper":
        f2 = cv * ((da * length)[:, None] * e1 + a[:, None] * w)
    elif voigt_damping == "axial":
        f2 = (cv * (da * length + a * xdot))[:, None] * e1
    else:
        raise ValueError(f"unknown voigt_damping {voigt_damping!r}")
    force = f1 + f2
    if paper_force_clamp:
        n1, n2 = _norm(f1), _norm(f2)
        force[(n1 < n2) & (n2 > CLAMP_FLOOR)] = 0.0
    n = len(x)
    f = _scatter(edges[:, 0], force, n) - _scatter(edges[:, 1], force, n)
    return f, da


# --------------------------------------------------------------------------------------------
# sections 3 and 4: area and volume preservation
# --------------------------------------------------------------------------------------------


def _area_gradients(x, tris):
    """dArea/dx_k, shape (F, 3, 3): half the opposite edge times the in-plane unit normal to it."""
    a, b, c = (x[tris[:, k]] for k in range(3))
    n = _unit(np.cross(b - a, c - a))
    return 0.5 * np.stack([np.cross(n, c - b), np.cross(n, a - c), np.cross(n, b - a)], axis=1)


def _volume_gradients(x, tets):
    """dV/dx_k for V = (A - D) . ((B - D) x (C - D)) / 6, shape (T, 4, 3)."""
    a, b, c, d = (x[tets[:, k]] for k in range(4))
    ga = np.cross(b - d, c - d) / 6.0
    gb = np.cross(c - d, a - d) / 6.0
    gc = np.cross(a - d, b - d) / 6.0
    return np.stack([ga, gb, gc, -(ga + gb + gc)], axis=1)


def rest_gradient_scale_area(x_rest, tris):
    """g0 of the ``gradient`` area form: mean rest |dArea/dx_k| per triangle [m], shape (F,)."""
    return _norm(_area_gradients(x_rest, tris)).mean(axis=1)


def rest_gradient_scale_volume(x_rest, tets):
    """g0 of the ``gradient`` volume form: mean rest |dV/dx_k| per tet [m^2], shape (T,)."""
    return _norm(_volume_gradients(x_rest, tets)).mean(axis=1)


def area_forces(x, tris, rest_area, k_area, shape_forces="unit", *, rest_g0=None):
    """Area preservation of surface triangles, MODEL.md section 3.

    Args:
        x: positions [m] (N, 3). tris: (F, 3). rest_area: A0 [m^2] (F,). k_area: [N].
        shape_forces: ``"unit"`` (the paper's unit vectors) or ``"gradient"``.
        rest_g0: (F,) mean rest |dArea/dx_k| (:func:`rest_gradient_scale_area`); required for ``"gradient"``.

    Returns:
        per-point forces [N], (N, 3).
    """
    area = tri_areas(x, tris)
    s = k_area * (area - rest_area) / np.abs(rest_area)
    grad = _area_gradients(x, tris)
    if shape_forces == "unit":
        f = _unit(grad)  # fA, fB, fC: in-plane, perpendicular to the opposite edge, away from it
        fsum = f.sum(axis=1, keepdims=True)
        forces = -s[:, None, None] * (f - 0.5 * (fsum - f))
    elif shape_forces == "gradient":
        if rest_g0 is None:
            raise ValueError("shape_forces='gradient' needs rest_g0 (rest_gradient_scale_area of the rest positions)")
        forces = -(s / rest_g0)[:, None, None] * grad
    else:
        raise ValueError(f"unknown shape_forces {shape_forces!r}")
    return _scatter(tris.ravel(), forces.reshape(-1, 3), len(x))


def volume_forces(x, tets, rest_volume, k_volume, shape_forces="unit", *, rest_g0=None):
    """Volume preservation of every tet, MODEL.md section 4 (signed rest volume, either sign).

    Args:
        x: positions [m] (N, 3). tets: (T, 4). rest_volume: signed V0 [m^3] (T,). k_volume: [N].
        shape_forces: ``"unit"`` or ``"gradient"``.
        rest_g0: (T,) mean rest |dV/dx_k| (:func:`rest_gradient_scale_volume`); required for ``"gradient"``.

    Returns:
        per-point forces [N], (N, 3).
    """
    vol = tet_volumes(x, tets)
    s = k_volume * (vol - rest_volume) / np.abs(rest_volume)
    grad = _volume_gradients(x, tets)
    if shape_forces == "unit":
        g = _unit(grad)
        gsum = g.sum(axis=1, keepdims=True)
        forces = -s[:, None, None] * (g - (gsum - g) / 3.0)
    elif shape_forces == "gradient":
        if rest_g0 is None:
            raise ValueError("shape_forces='gradient' needs rest_g0 (rest_gradient_scale_volume of the rest positions)")
        forces = -(s / rest_g0)[:, None, None] * grad
    else:
        raise ValueError(f"unknown shape_forces {shape_forces!r}")
    return _scatter(tets.ravel(), forces.reshape(-1, 3), len(x))


# --------------------------------------------------------------------------------------------
# section 5: floor
# --------------------------------------------------------------------------------------------


CONTACT_DAMPING = ("linear", "hunt_crossley")
DAMPING_DEPTH_CONTACT = 0.01  # [m] phi_ref of the sphere / pointer contact: hunt_crossley damps like c there
DAMPING_DEPTH_FLOOR = 1e-3  # [m] phi_ref of the floor


def penalty_magnitude(k, c, phi, vn, contact_damping="linear", damping_depth=DAMPING_DEPTH_CONTACT):
    """Normal force magnitude [N] of a penalty contact with penetration phi > 0 [m] (section 5).

    vn [m/s] is the separating normal velocity (negative while approaching).
    ``"linear"`` (default, MODEL.md): max(0, k phi - c vn), which jumps to c |vn| as phi crosses 0.
    ``"hunt_crossley"``: max(0, k phi - c (phi / phi_ref) vn) = max(0, k phi (1 + 1.5 alpha (-vn))) with
    1.5 alpha = c / (k phi_ref): the damping grows from 0 at phi = 0 and equals the linear c at the
    reference depth phi_ref = ``damping_depth``; the force is continuous in phi.
    """
    phi = np.asarray(phi, dtype=np.float64)
    vn = np.asarray(vn, dtype=np.float64)
    if contact_damping == "linear":
        return np.maximum(0.0, k * phi - c * vn)
    if contact_damping == "hunt_crossley":
        if not damping_depth > 0.0:
            raise ValueError(f"damping_depth must be > 0 m, got {damping_depth!r}")
        return np.maximum(0.0, k * phi - c * (phi / damping_depth) * vn)
    raise ValueError(f"unknown contact_damping {contact_damping!r}")


def floor_force(y, vy, floor_y, k_floor, c_floor, contact_damping="linear", damping_depth=DAMPING_DEPTH_FLOOR):
    """+Y floor force [N] where depth = floor_y - y > 0: max(0, k depth - c vy) (``"linear"``); 0 elsewhere.

    ``contact_damping="hunt_crossley"``: max(0, k depth - c (depth / damping_depth) vy), see
    :func:`penalty_magnitude`.
    """
    y, vy = np.asarray(y, dtype=np.float64), np.asarray(vy, dtype=np.float64)
    depth = floor_y - y
    mag = penalty_magnitude(k_floor, c_floor, np.maximum(depth, 0.0), vy, contact_damping, damping_depth)
    return np.where(depth > 0.0, mag, 0.0)


def floor_friction(v, normal_force, mu, mass, dt):
    """Tangential (X, Z) floor friction [N], shape (..., 3); an option, not in the paper.

    Regularised Coulomb: F_t = -min(mu Fn, m |v_t| / dt) v_t / |v_t|, with v_t the start-of-step
    tangential velocity. Sliding fast it is Coulomb's mu Fn against the slip; slower than
    mu Fn dt / m it becomes the damper m / dt, which removes the slip in one step without reversing
    it (a plain mu Fn would chatter, and a smooth v / v_eps regularisation stiff enough to hold is
    unstable with the explicit integrator).
    """
    v = np.atleast_2d(np.asarray(v, dtype=np.float64))
    vt = v.copy()
    vt[:, 1] = 0.0
    speed = _norm(vt)
    mag = np.minimum(mu * np.atleast_1d(normal_force), np.atleast_1d(mass) * speed / dt)
    out = np.zeros_like(vt)
    moving = speed > 0.0
    out[moving] = -(mag[moving] / speed[moving])[:, None] * vt[moving]
    return out


# --------------------------------------------------------------------------------------------
# section 5: textures
# --------------------------------------------------------------------------------------------


def sample_bilinear(img, u, v):
    """Bilinear lookup of raw 8-bit values, MODEL.md section 5 step 3.

    uv = (0, 0) is the bottom-left of the stored image; texel (i, j) (row 0 = top) has its centre at
    u = (j + 0.5) / W, v = 1 - (i + 0.5) / H. Coordinates are clamped to the edge texel centres.

    Args:
        img: uint8 (H, W) or (H, W, C). u, v: scalars or arrays of one shape S.

    Returns:
        float64 raw values in 0..255: shape S (grey) or S + (C,).
    """
    img = np.asarray(img)
    h, w = img.shape[:2]
    u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
    col = np.clip(u * w - 0.5, 0.0, w - 1.0)
    row = np.clip((1.0 - v) * h - 0.5, 0.0, h - 1.0)
    j0 = np.floor(col).astype(np.int64)
    i0 = np.floor(row).astype(np.int64)
    j1 = np.minimum(j0 + 1, w - 1)
    i1 = np.minimum(i0 + 1, h - 1)
    fj, fi = col - j0, row - i0
    data = img.astype(np.float64)
    if data.ndim == 3:
        fj, fi = fj[..., None], fi[..., None]
    top = data[i0, j0] * (1.0 - fj) + data[i0, j1] * fj
    bottom = data[i1, j0] * (1.0 - fj) + data[i1, j1] * fj
    return top * (1.0 - fi) + bottom * fi



class FaceImages:
    """One image per face: ``images[tri_image[f]]`` for face f (objects with their own texture images)."""

    def __init__(self, images, tri_image):
        self.images = list(images)
        self.tri_image = np.asarray(tri_image, dtype=np.int64)


def sample_face(img, f, u, v):
    """:func:`sample_bilinear` of face f's image (f an index, or an index array matching u and v)."""
    if not isinstance(img, FaceImages):
        return sample_bilinear(img, u, v)
    f = np.asarray(f)
    if f.ndim == 0:
        return sample_bilinear(img.images[img.tri_image[f]], u, v)
    u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
    which = img.tri_image[f]
    out = None
    for k in np.unique(which):
        sel = which == k
        val = sample_bilinear(img.images[k], u[sel], v[sel])
        if out is None:
            out = np.empty(u.shape + val.shape[1:])
        out[sel] = val
    return out

def decode_normal(rgb):
    """Tangent-space normal from (bilinearly filtered) raw RGB: normalize((rgb - 128) / 127)."""
    return _unit((np.asarray(rgb, dtype=np.float64) - 128.0) / 127.0)


def paper_slope_images(size=256, h_max=0.3, face_size=3.0):
    """The ``paper_slope`` test texture of MODEL.md section 8.

    Returns:
        (height uint8 (size, size), normal uint8 (size, size, 3) RGB), row 0 at the top (v = 1).
    """
    centres = (np.arange(size) + 0.5) / size
    u = centres[None, :]
    v = (1.0 - centres)[:, None]
    sigma2 = 0.15 ** 2
    du, dv = u - 0.35, v - 0.45
    bump = np.exp(-(du ** 2 + dv ** 2) / (2.0 * sigma2))  # g = 1 - bump
    g = 1.0 - bump
    height = np.floor(255.0 * g + 0.5).astype(np.uint8)
    # z(u', v') = -h_max (1 - g) with u' = face_size u: dz/du' = h_max (dg/du) / face_size.
    dz_du = h_max * bump * du / sigma2 / face_size
    dz_dv = h_max * bump * dv / sigma2 / face_size
    nt = _unit(np.stack(np.broadcast_arrays(-dz_du, -dz_dv, np.ones_like(g)), axis=-1))
    normal = np.clip(np.floor(128.0 + 127.0 * nt + 0.5), 1, 255).astype(np.uint8)
    return height, normal


# --------------------------------------------------------------------------------------------
# section 5: sphere vs. object
# --------------------------------------------------------------------------------------------


def closest_point_triangle(p, a, b, c):
    """Ericson, Real-Time Collision Detection 5.1.5: closest point q of triangle abc to p.

    Returns (q, w) with q = w0 a + w1 b + w2 c; weights are exactly 0 off the region's feature.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0.0 and d2 <= 0.0:
        return a.copy(), np.array([1.0, 0.0, 0.0])
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0.0 and d4 <= d3:
        return b.copy(), np.array([0.0, 1.0, 0.0])
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        return a + t * ab, np.array([1.0 - t, t, 0.0])
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0.0 and d5 <= d6:
        return c.copy(), np.array([0.0, 0.0, 1.0])
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        return a + t * ac, np.array([1.0 - t, 0.0, t])
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return b + t * (c - b), np.array([0.0, 1.0 - t, t])
    denom = 1.0 / (va + vb + vc)
    s, t = vb * denom, vc * denom
    return a + s * ab + t * ac, np.array([1.0 - s - t, s, t])


def _plane_barycentric(p, p0, p1, p2):
    """Barycentric weights (F, 3) of the projection of p onto each triangle's plane."""
    e0, e1, ep = p1 - p0, p2 - p0, p - p0
    d00, d01, d11 = _dot(e0, e0), _dot(e0, e1), _dot(e1, e1)
    d20, d21 = _dot(ep, e0), _dot(ep, e1)
    denom = d00 * d11 - d01 * d01
    b1 = (d11 * d20 - d01 * d21) / denom
    b2 = (d00 * d21 - d01 * d20) / denom
    return np.stack([1.0 - b1 - b2, b1, b2], axis=1)


def tangent_frame(p0, p1, p2, uv, n):
    """Paper section 4 tangent frame, orthonormalised as in MODEL.md section 5 step 4: (T, B) unit."""
    pv, qv = p1 - p0, p2 - p0
    s1, t1 = uv[1, 0] - uv[0, 0], uv[1, 1] - uv[0, 1]
    s2, t2 = uv[2, 0] - uv[0, 0], uv[2, 1] - uv[0, 1]
    det = s1 * t2 - s2 * t1
    tangent = (t2 * pv - t1 * qv) / det
    b_raw = (-s2 * pv + s1 * qv) / det
    tangent = tangent - (tangent @ n) * n
    tangent = tangent / np.linalg.norm(tangent)
    nxt = np.cross(n, tangent)
    return tangent, math.copysign(1.0, nxt @ b_raw) * nxt


FEATURE_TESTS = ("pseudo_normal", "every_face")
TEXTURED_CONTACTS = ("face_region", "nearest")
# closest-point regions of closest_points_triangles: 0 face, 1 + k vertex k, 4 edge (0, 1), 5 edge (1, 2), 6 edge (2, 0)
_REGION_EDGES = {4: (0, 1), 5: (1, 2), 6: (2, 0)}


def closest_points_triangles(p, p0, p1, p2):
    """Ericson 5.1.5 for many triangles at once: closest points q (F, 3) of triangles (p0, p1, p2) to p.

    Returns (q, w, region): q = w0 p0 + w1 p1 + w2 p2 with weights exactly 0 off the region's feature;
    region 0 = face, 1/2/3 = vertex 0/1/2, 4 = edge (0, 1), 5 = edge (1, 2), 6 = edge (2, 0). The tests
    are taken in Ericson's order, so a point on a region boundary gets the region tested first.
    """
    ab, ac = p1 - p0, p2 - p0
    ap, bp, cp = p - p0, p - p1, p - p2
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    vc, vb, va = d1 * d4 - d3 * d2, d5 * d2 - d1 * d6, d3 * d6 - d5 * d4
    nf = len(p0)
    w = np.zeros((nf, 3))
    region = np.full(nf, -1, dtype=np.int64)
    one = np.ones(nf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        denom = 1.0 / (va + vb + vc)
    tests = [
        ((d1 <= 0.0) & (d2 <= 0.0), 1, (one, 0 * one, 0 * one)),
        ((d3 >= 0.0) & (d4 <= d3), 2, (0 * one, one, 0 * one)),
        ((vc <= 0.0) & (d1 >= 0.0) & (d3 <= 0.0), 4, (1.0 - t_ab, t_ab, 0 * one)),
        ((d6 >= 0.0) & (d5 <= d6), 3, (0 * one, 0 * one, one)),
        ((vb <= 0.0) & (d2 >= 0.0) & (d6 <= 0.0), 6, (1.0 - t_ac, 0 * one, t_ac)),
        ((va <= 0.0) & (d4 - d3 >= 0.0) & (d5 - d6 >= 0.0), 5, (0 * one, 1.0 - t_bc, t_bc)),
        (np.ones(nf, dtype=bool), 0, (1.0 - (vb + vc) * denom, vb * denom, vc * denom)),
    ]
    for mask, code, weights in tests:
        take = mask & (region < 0)
        region[take] = code
        w[take] = np.stack(weights, axis=1)[take]
    # q as Ericson forms it: the vertex itself, a + t (b - a) on an edge, a + v ab + w ac on the face
    q = p0 + w[:, 1:2] * ab + w[:, 2:] * ac
    q[region == 1], q[region == 2], q[region == 3] = p0[region == 1], p1[region == 2], p2[region == 3]
    bc = region == 5
    q[bc] = p1[bc] + w[bc, 2:] * (p2[bc] - p1[bc])
    return q, w, region


def pseudo_normal(x, tris, around, feature):
    """Angle-weighted pseudo-normal (Baerentzen & Aanaes 2005) of a surface edge or vertex, not normalised.

    Edge (i, j): n_A + n_B of its two triangles. Vertex i: sum of alpha_k n_k over the triangles around
    it, alpha_k the triangle's angle at i. ``feature`` is ("edge", (i, j)) or ("vertex", i).
    """
    kind, ident = feature
    total = np.zeros(3)
    for f in around:
        a, b, c = x[tris[f]]
        nrm = np.cross(b - a, c - a)
        nrm = nrm / np.linalg.norm(nrm)
        if kind == "edge":
            total += nrm
            continue
        k = int(np.flatnonzero(tris[f] == ident)[0])
        e1 = x[tris[f, (k + 1) % 3]] - x[ident]
        e2 = x[tris[f, (k + 2) % 3]] - x[ident]
        cosang = np.clip(e1 @ e2 / (np.linalg.norm(e1) * np.linalg.norm(e2)), -1.0, 1.0)
        total += math.acos(cosang) * nrm
    return total


def sphere_contact(x, v, lattice, p, u, radius, k_contact, c_contact, tri_textured, height_img=None,
                   normal_img=None, h_max=0.0, use_height=True, use_normal=True, coincide_tol=1e-9,
                   feature_test="pseudo_normal", textured_contact="face_region", contact_damping="linear",
                   damping_depth=DAMPING_DEPTH_CONTACT, manifold_edges=False, cut=None):
    """Sphere (or haptic pointer) vs. object contact, MODEL.md section 5 (face, edge and vertex contacts).

    Args:
        x, v: point positions [m] and velocities [m/s], (N, 3).
        lattice: dict with ``tris`` (F, 3), ``tri_uv`` (F, 3, 2) and optionally ``topology``.
        p, u: sphere centre [m] and velocity [m/s], (3,). radius: [m].
        k_contact [N/m], c_contact [N s/m]: penalty constants.
        tri_textured: (F,) bool, triangles whose face contacts use the texture.
        height_img: uint8 (H, W) grey height map; normal_img: uint8 (H, W, 3) RGB normal map.
        h_max: [m] height scale. use_height, use_normal: switch each map.
        coincide_tol: [m] face contacts whose plane points c coincide within this are one contact.
        feature_test: outer-side test of edge and vertex contacts. ``"pseudo_normal"`` (default,
            MODEL.md 2026-12-17): (p - q) . N > 0 with N the angle-weighted pseudo-normal;
            ``"every_face"`` (the earlier rule): (p - q) . n >= 0 for every triangle around the feature.
        textured_contact: ``"face_region"`` (MODEL.md default): only face contacts are textured; edges and
            vertices are untextured contacts on the outer side only. ``"nearest"`` (docs/contact.md): an edge
            or vertex all of whose triangles are textured is a textured contact on either side of the
            surface, from its closest point q with normal +-(p - q) / |p - q| (sign by the pseudo-normal),
            lowered by the texture at q and normal-mapped in the frame of its lowest-index triangle, so that
            a centre behind a convex crease (the wedge) keeps one continuous contact.
        contact_damping, damping_depth: ``"linear"`` (default) or ``"hunt_crossley"`` with its reference
            depth [m], see :func:`penalty_magnitude`.
        manifold_edges: an edge contact only at an edge of exactly two triangles (a cut surface, where two
            pieces meeting along an edge put it in four: docs/cutting.md §4).
        cut: the cut faces' own texture (docs/cutting.md §4), a dict of ``mask`` (F,) bool (the cut faces, which
            take these instead of the object's), ``height_img``, ``normal_img``, ``h_max``; None: no cut texture.

    Returns:
        (f_points (N, 3) reactions [N], f_sphere (3,) [N], contacts): one dict per contact with
        phi > 0: ``kind`` ('face' | 'edge' | 'vertex'), ``textured`` (bool), ``tri`` (lowest triangle
        index involved), ``normal`` (3,), ``phi`` [m], ``points``, ``weights``, ``force`` (on the sphere, (3,)).
    """
    if feature_test not in FEATURE_TESTS:
        raise ValueError(f"unknown feature_test {feature_test!r} (expected one of {FEATURE_TESTS})")
    if textured_contact not in TEXTURED_CONTACTS:
        raise ValueError(f"unknown textured_contact {textured_contact!r} (expected one of {TEXTURED_CONTACTS})")
    if contact_damping not in CONTACT_DAMPING:
        raise ValueError(f"unknown contact_damping {contact_damping!r} (expected one of {CONTACT_DAMPING})")
    x = np.asarray(x, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    p = np.asarray(p, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    tris = np.asarray(lattice["tris"])
    tri_uv = np.asarray(lattice["tri_uv"])
    topo = lattice.get("topology") or surface_topology(tris)
    tri_textured = np.asarray(tri_textured, dtype=bool)
    use_h = use_height and height_img is not None
    use_n = use_normal and normal_img is not None
    tex_features = textured_contact == "nearest" and (use_h or use_n)
    cut_mask = np.zeros(len(tris), dtype=bool) if cut is None else np.asarray(cut["mask"], dtype=bool)
    if cut is not None and tex_features:
        raise ValueError("a cut texture with textured_contact = 'nearest' is not implemented")

    def images(f):
        """(height image or None, normal image or None, h_max) of triangle f: the cut texture's on a cut face."""
        if cut_mask[f]:
            return cut["height_img"], cut["normal_img"], float(cut["h_max"])
        return height_img if use_h else None, normal_img if use_n else None, h_max

    p0, p1, p2 = (x[tris[:, k]] for k in range(3))
    n = _unit(np.cross(p1 - p0, p2 - p0))
    dist = _dot(p - p0, n)
    c = p - dist[:, None] * n
    bary = _plane_barycentric(p, p0, p1, p2)
    inside = np.all(bary >= -BARY_TOL, axis=1)

    delta = np.zeros(len(tris))
    uv_c = np.einsum("fk,fkd->fd", bary, tri_uv)
    if use_h:
        sel = inside & tri_textured & ~cut_mask
        if sel.any():
            delta[sel] = h_max * (255.0 - sample_face(height_img, np.flatnonzero(sel), uv_c[sel, 0],
                                                         uv_c[sel, 1])) / 255.0
    for f in np.flatnonzero(inside & tri_textured & cut_mask):
        img, _, hm = images(f)
        if img is not None and hm > 0.0:
            delta[f] = hm * (255.0 - float(sample_bilinear(img, uv_c[f, 0], uv_c[f, 1]))) / 255.0
    c_low = c - delta[:, None] * n
    candidates = np.flatnonzero(inside & (dist + delta > 0.0))  # (p - c') . n > 0

    # Every triangle's exact closest point and its feature; a triangle whose face region contains c counts
    # as a face, never an edge.
    q_all, w_all, region = closest_points_triangles(p, p0, p1, p2)
    region = np.where(inside, 0, region)
    d_all = _norm(p - q_all)

    def feature_of(f):
        reg = int(region[f])
        if reg == 0:
            return None
        if reg <= 3:
            return ("vertex", int(tris[f, reg - 1]))
        i, j = (int(tris[f, k]) for k in _REGION_EDGES[reg])
        return ("edge", (min(i, j), max(i, j)))

    def around_of(feature):
        kind, ident = feature
        return topo["edge_tris"][ident] if kind == "edge" else topo["vertex_tris"][ident]

    centre_inside = False
    if tex_features:
        # "nearest": contacts from behind the un-lowered surface need the centre inside the object, by the
        # nearest surface point (lowest triangle index on ties) and its pseudo-normal (the face normal there).
        nearest = int(np.argmin(d_all))
        feat = feature_of(nearest)
        axis = n[nearest] if feat is None else pseudo_normal(x, tris, around_of(feat), feat)
        centre_inside = float((p - q_all[nearest]) @ axis) < 0.0

    f_points = np.zeros_like(x)
    f_sphere = np.zeros(3)
    contacts = []

    def apply(kind, tri, normal, phi, pts, weights, v_feature, textured):
        vn = float((u - v_feature) @ normal)
        mag = float(penalty_magnitude(k_contact, c_contact, phi, vn, contact_damping, damping_depth))
        fs = mag * normal
        np.add.at(f_points, pts, -np.outer(weights, fs))
        f_sphere[:] += fs
        contacts.append({"kind": kind, "textured": bool(textured), "tri": int(tri), "normal": normal,
                         "phi": float(phi), "points": np.asarray(pts), "weights": np.asarray(weights),
                         "force": fs})

    def mapped_normal(f, uv, base):
        """Normal-mapped contact normal at uv in triangle f's tangent frame, orthonormalised against base."""
        nt = decode_normal(sample_face(images(f)[1], f, uv[0], uv[1]))  # a cut face's image: one plain image
        tangent, bitangent = tangent_frame(p0[f], p1[f], p2[f], tri_uv[f], base)
        nc = nt[0] * tangent + nt[1] * bitangent + nt[2] * base
        return nc / np.linalg.norm(nc)

    # Face contacts; among coinciding plane points c the lowest triangle index wins.
    for rank, f in enumerate(candidates):
        earlier = candidates[:rank]
        if len(earlier) and np.any(_norm(c[earlier] - c[f]) <= coincide_tol):
            continue
        if tex_features and dist[f] < 0.0 and not centre_inside:
            continue  # from behind a textured plane, but outside the object (an acute textured edge)
        nc = n[f]
        if tri_textured[f] and images(f)[1] is not None:
            nc = mapped_normal(f, uv_c[f], n[f])
        phi = radius - float((p - c_low[f]) @ nc)
        if phi > 0.0:
            apply("face", f, nc, phi, tris[f], bary[f], bary[f] @ v[tris[f]],
                  tri_textured[f] and (images(f)[0] is not None or images(f)[1] is not None))

    # Edge and vertex contacts: a feature counts when every triangle around it reports it.
    # Pruning only: an untextured feature contact needs |p - q| < r; a textured one (nearest) |p - q| < h_max
    # behind the surface, or in front (s + delta) (n~ . nc) < r, taken as |p - q| < 2 r + h_max (normal-map
    # tilts beyond 60 degrees are not looked for).
    limit = 2.0 * radius + h_max if tex_features else radius
    keys = {f: feature_of(f) for f in np.flatnonzero((region != 0) & (d_all < limit))}
    for feature in sorted({k for k in keys.values()}):
        kind, ident = feature
        around = around_of(feature)
        if manifold_edges and kind == "edge" and len(around) != 2:
            continue
        if any(feature_of(f) != feature for f in around):
            continue
        first = min(around)
        q = q_all[first]
        on = np.flatnonzero(w_all[first] != 0.0)
        pts = tris[first, on]
        order = np.argsort(pts)
        pts, weights = pts[order], w_all[first, on][order]
        v_feature = weights @ v[pts]
        gap = p - q
        dist_q = float(np.linalg.norm(gap))
        pnormal = pseudo_normal(x, tris, around, feature)
        side = float(gap @ pnormal)
        if tex_features and all(tri_textured[f] for f in around):
            # Textured feature contact (textured_contact = "nearest"), on either side of the surface.
            if dist_q > 0.0:
                sign = 1.0 if side >= 0.0 else -1.0
                base = sign * gap / dist_q
                s = sign * dist_q
            else:
                base, s = pnormal / np.linalg.norm(pnormal), 0.0
            uv = w_all[first] @ tri_uv[first]
            d_low = h_max * (255.0 - float(sample_face(height_img, first, uv[0], uv[1]))) / 255.0 if use_h else 0.0
            if s + d_low <= 0.0 or (s < 0.0 and not centre_inside):
                continue  # behind the lowered surface, or behind the surface but outside the object
            nc = mapped_normal(first, uv, base) if use_n else base
            phi = radius - float((p - (q - d_low * base)) @ nc)
            if phi > 0.0:
                apply(kind, first, nc, phi, pts, weights, v_feature, True)
            continue
        phi = radius - dist_q
        if phi <= 0.0 or dist_q == 0.0:
            continue
        if feature_test == "pseudo_normal":
            if side <= 0.0:
                continue  # inside by the pseudo-normal: a concave feature never pushes the sphere inwards
        elif any(float(gap @ n[f]) < 0.0 for f in around):
            continue
        apply(kind, first, gap / dist_q, phi, pts, weights, v_feature, False)

    return f_points, f_sphere, contacts


def segment_closest_to_point(a, b, x):
    """The point of segment [a, b] nearest x."""
    d = b - a
    dd = float(d @ d)
    s = min(max(float((x - a) @ d) / dd, 0.0), 1.0) if dd > 0.0 else 0.0
    return a + s * d


def segment_closest_to_segment(a, b, c, e):
    """The point of segment [a, b] nearest segment [c, e] (Ericson 5.1.9; parallel segments: from the end a)."""
    d1, d2, r = b - a, e - c, a - c
    aa, ee, f = float(d1 @ d1), float(d2 @ d2), float(d2 @ r)
    if aa <= 0.0:
        return a.copy()
    cc = float(d1 @ r)
    if ee <= 0.0:
        return a + min(max(-cc / aa, 0.0), 1.0) * d1
    bb = float(d1 @ d2)
    denom = aa * ee - bb * bb
    s = min(max((bb * f - cc * ee) / denom, 0.0), 1.0) if denom > 0.0 else 0.0
    t = (bb * s + f) / ee
    if t < 0.0:
        s = min(max(-cc / aa, 0.0), 1.0)
    elif t > 1.0:
        s = min(max((bb - cc) / aa, 0.0), 1.0)
    return a + s * d1


def segment_clip_over_face(a, b, p0, p1, p2):
    """The part [p, q] of segment [a, b] that projects into triangle (p0, p1, p2), or None."""
    n = np.cross(p1 - p0, p2 - p0)
    lo, hi = 0.0, 1.0
    for xi, xj in ((p0, p1), (p1, p2), (p2, p0)):
        m = np.cross(n, xj - xi)
        fa, fb = float((a - xi) @ m), float((b - xi) @ m)
        if fa < 0.0 and fb < 0.0:
            return None
        if fa < 0.0:
            lo = max(lo, fa / (fa - fb))
        elif fb < 0.0:
            hi = min(hi, fa / (fa - fb))
    return None if lo > hi else (a + lo * (b - a), a + hi * (b - a))


def segment_deepest_over_face(a, b, p0, p1, p2, nudge):
    """The point of [a, b] that projects into triangle (p0, p1, p2) nearest its plane on the outer side: of the
    clipped segment the end nearer the plane, or where it crosses the plane the crossing moved ``nudge`` out along
    the normal; a where no point projects inside."""
    clipped = segment_clip_over_face(a, b, p0, p1, p2)
    if clipped is None:
        return a.copy()
    n = np.cross(p1 - p0, p2 - p0)
    depth = [float((q - p0) @ n) for q in clipped]
    k = 1 if depth[1] < depth[0] else 0
    p, dp, q, dq = clipped[k], depth[k], clipped[1 - k], depth[1 - k]
    if dp <= 0.0 < dq:
        p = p + (dp / (dp - dq)) * (q - p) + nudge * n / np.linalg.norm(n)
    return p


def _reports(x, tris, p, f, feature):
    """Triangle f's closest point to p lies on ``feature`` (and p's plane point is not inside f)."""
    p0, p1, p2 = x[tris[f]]
    if np.all(_plane_barycentric(p, p0[None], p1[None], p2[None])[0] >= -BARY_TOL):
        return False
    _, _, region = closest_points_triangles(p, p0[None], p1[None], p2[None])
    reg = int(region[0])
    if feature[0] == "vertex":
        return 1 <= reg <= 3 and int(tris[f, reg - 1]) == feature[1]
    if reg < 4:
        return False
    i, j = (int(tris[f, k]) for k in _REGION_EDGES[reg])
    return (min(i, j), max(i, j)) == feature[1]


def _feature_contact(x, tris, around, feature, p, q, radius, feature_test):
    """A tool's core point p against an edge or vertex feature's point q (the capsule's and the box's rule):
    ``(normal, depth)`` where |p - q| < radius, every triangle around the feature reports it, and the gap passes
    the feature test (the pseudo-normal, or every face normal with ``feature_test = "every_face"``); else None."""
    gap = p - q
    dist_q = float(np.linalg.norm(gap))
    if dist_q >= radius or dist_q == 0.0:
        return None
    if not all(_reports(x, tris, p, f, feature) for f in around):
        return None
    if feature_test == "pseudo_normal":
        if float(gap @ pseudo_normal(x, tris, around, feature)) <= 0.0:
            return None
    elif any(float(gap @ np.cross(*(x[tris[f, 1:]] - x[tris[f, 0]]))) < 0.0 for f in around):
        return None
    return gap / dist_q, radius - dist_q


class _ToolContacts:
    """The forces and contact records of a rigid tool (capsule, box) translating at velocity u: each contact's
    penalty along its normal on the tool, and its reaction on the feature's points by their weights."""

    def __init__(self, x, u, k_contact, c_contact, contact_damping, damping_depth):
        self.u, self.k, self.c = u, k_contact, c_contact
        self.damping, self.depth = contact_damping, damping_depth
        self.f_points, self.f_tool, self.contacts = np.zeros_like(x), np.zeros(3), []

    def apply(self, kind, tri, normal, phi, pts, weights, v_feature, textured, centre):
        vn = float((self.u - v_feature) @ normal)
        fs = float(penalty_magnitude(self.k, self.c, phi, vn, self.damping, self.depth)) * normal
        np.add.at(self.f_points, pts, -np.outer(weights, fs))
        self.f_tool[:] += fs
        self.contacts.append({"kind": kind, "textured": bool(textured), "tri": int(tri), "normal": normal,
                              "phi": float(phi), "points": np.asarray(pts), "weights": np.asarray(weights),
                              "force": fs, "centre": centre})


def capsule_contact(x, v, lattice, a, b, u, radius, k_contact, c_contact, tri_textured, height_img=None,
                    normal_img=None, h_max=0.0, use_height=True, use_normal=True, coincide_tol=1e-9,
                    feature_test="pseudo_normal", contact_damping="linear", damping_depth=DAMPING_DEPTH_CONTACT,
                    manifold_edges=False, cut=None):
    """A capsule (the segment [a, b] swept by ``radius``, translating at velocity u) vs. the object: docs/model.md
    §5.11, written from its text. Against each feature (a face, a surface edge, a surface point) the capsule acts
    as the sphere of its radius centred at the segment's point that counts for that feature (the deepest over a
    face, the nearest to an edge or a point), with that sphere's face, edge and vertex rules of MODEL.md §5
    (``textured_contact = "face_region"``). A segment of length 0 is :func:`sphere_contact`.

    Returns (f_points (N, 3), f_capsule (3,), contacts) as :func:`sphere_contact`; each contact also has
    ``centre``, the sphere centre used. ``manifold_edges`` and ``cut`` as :func:`sphere_contact`.
    """
    if feature_test not in FEATURE_TESTS:
        raise ValueError(f"unknown feature_test {feature_test!r} (expected one of {FEATURE_TESTS})")
    x, v = np.asarray(x, dtype=np.float64), np.asarray(v, dtype=np.float64)
    a, b, u = (np.asarray(z, dtype=np.float64) for z in (a, b, u))
    tris = np.asarray(lattice["tris"])
    tri_uv = np.asarray(lattice["tri_uv"])
    topo = lattice.get("topology") or surface_topology(tris)
    tri_textured = np.asarray(tri_textured, dtype=bool)
    use_h = use_height and height_img is not None
    use_n = use_normal and normal_img is not None
    tool = _ToolContacts(x, u, k_contact, c_contact, contact_damping, damping_depth)
    f_points, f_caps, contacts, apply = tool.f_points, tool.f_tool, tool.contacts, tool.apply
    cut_mask = np.zeros(len(tris), dtype=bool) if cut is None else np.asarray(cut["mask"], dtype=bool)

    def images(f):
        if cut_mask[f]:
            return cut["height_img"], cut["normal_img"], float(cut["h_max"])
        return height_img if use_h else None, normal_img if use_n else None, h_max

    def textured_face(f):
        return bool(tri_textured[f]) and (images(f)[0] is not None or images(f)[1] is not None)

    def contact_normal(f, n, uv):
        if not (tri_textured[f] and images(f)[1] is not None):
            return n
        nt = decode_normal(sample_face(images(f)[1], f, uv[0], uv[1]))  # a cut face's image: one plain image
        tangent, bitangent = tangent_frame(*x[tris[f]], tri_uv[f], n)
        nc = nt[0] * tangent + nt[1] * bitangent + nt[2] * n
        return nc / np.linalg.norm(nc)

    def face_phi(f, geometry):
        p, n, _, c, _, ok, uv, delta = geometry
        return radius - float((p - (c - delta * n)) @ contact_normal(f, n, uv)) if ok else -1e30

    def face_geometry(f, p=None):
        p0, p1, p2 = x[tris[f]]
        if p is None and textured_face(f):
            # textured: of the clipped segment's two ends, the one of the larger penetration
            clipped = segment_clip_over_face(a, b, p0, p1, p2)
            if clipped is None:
                p = a
            else:
                phis = [face_phi(f, face_geometry(f, q)) for q in clipped]
                p = clipped[1] if phis[1] > phis[0] else clipped[0]
        elif p is None:
            p = segment_deepest_over_face(a, b, p0, p1, p2, coincide_tol)
        n = np.cross(p1 - p0, p2 - p0)
        n = n / np.linalg.norm(n)
        dist = float((p - p0) @ n)
        c = p - dist * n
        bary = _plane_barycentric(p, p0[None], p1[None], p2[None])[0]
        inside = bool(np.all(bary >= -BARY_TOL))
        uv = bary @ tri_uv[f]
        delta = 0.0
        img, _, hm = images(f)
        if img is not None and inside and tri_textured[f]:
            delta = hm * (255.0 - float(sample_face(img, f, uv[0], uv[1]))) / 255.0
        return p, n, dist, c, bary, inside and dist + delta > 0.0, uv, delta

    # pruning only: a feature within the radius of the segment has a corner within the radius plus the longest
    # triangle side of it
    d_seg = b - a
    s_pt = np.clip(((x - a) @ d_seg) / max(float(d_seg @ d_seg), 1e-300), 0.0, 1.0)
    d_pt = np.linalg.norm(x - (a + s_pt[:, None] * d_seg), axis=1)
    sides = np.linalg.norm(x[tris] - x[np.roll(tris, 1, axis=1)], axis=2)
    reach = radius + float(sides.max())
    near = d_pt < reach
    faces = {f: face_geometry(f) for f in np.flatnonzero(near[tris].any(axis=1))}
    candidates = [f for f in sorted(faces) if faces[f][5]]
    for rank, f in enumerate(candidates):
        p, n, dist, c, bary, _, uv, delta = faces[f]
        if any(np.linalg.norm(faces[g][3] - c) <= coincide_tol for g in candidates[:rank]):
            continue
        nc = contact_normal(f, n, uv)
        phi = radius - float((p - (c - delta * n)) @ nc)
        if phi > 0.0:
            apply("face", f, nc, phi, tris[f], bary, bary @ v[tris[f]], textured_face(f), p)

    features = [("edge", e) for e in sorted(topo["edge_tris"])] + [("vertex", i) for i in sorted(topo["vertex_tris"])]
    for feature in features:
        kind, ident = feature
        if not near[list(ident) if kind == "edge" else ident].any():
            continue
        around = topo["edge_tris"][ident] if kind == "edge" else topo["vertex_tris"][ident]
        if manifold_edges and kind == "edge" and len(around) != 2:
            continue
        if kind == "edge":
            i, j = ident
            p = segment_closest_to_segment(a, b, x[i], x[j])
            seg = x[j] - x[i]
            t = float((p - x[i]) @ seg) / float(seg @ seg)
            if not 0.0 < t < 1.0:
                continue
            q, pts, weights = x[i] + t * seg, np.array([i, j]), np.array([1.0 - t, t])
        else:
            p = segment_closest_to_point(a, b, x[ident])
            q, pts, weights = x[ident], np.array([ident]), np.array([1.0])
        hit = _feature_contact(x, tris, around, feature, p, q, radius, feature_test)
        if hit is not None:
            apply(kind, min(around), hit[0], hit[1], pts, weights, weights @ v[pts], False, p)

    return f_points, f_caps, contacts


def box_frame(half_extents, rotate_deg):
    """(R, h): a box's rotation matrix (columns: its axes in world space) from ``rotate`` = (rx, ry, rz) degrees
    about X, then Y, then Z (fixed axes: R = Rz Ry Rx), and its half extents."""
    rx, ry, rz = np.radians(np.asarray(rotate_deg, dtype=np.float64))
    mx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(rx), -np.sin(rx)], [0.0, np.sin(rx), np.cos(rx)]])
    my = np.array([[np.cos(ry), 0.0, np.sin(ry)], [0.0, 1.0, 0.0], [-np.sin(ry), 0.0, np.cos(ry)]])
    mz = np.array([[np.cos(rz), -np.sin(rz), 0.0], [np.sin(rz), np.cos(rz), 0.0], [0.0, 0.0, 1.0]])
    return mz @ my @ mx, np.asarray(half_extents, dtype=np.float64)


def box_closest_to_point(c, rot, h, x):
    """The point of the box (centre c, axes the columns of rot, half extents h) nearest x: clamped in its frame."""
    return c + rot @ np.clip(rot.T @ (np.asarray(x, dtype=np.float64) - c), -h, h)


def box_distance(c, rot, h, x):
    """|x - box|, per axis in the box's frame: sqrt(sum max(0, |x_i| - h_i)^2)."""
    return float(np.linalg.norm(np.maximum(np.abs(rot.T @ (np.asarray(x, dtype=np.float64) - c)) - h, 0.0)))


def box_closest_to_segment(c, rot, h, a, b, tol):
    """The box's point nearest the segment [a, b] by docs/model.md §5.11b's rule: of the segment's points within
    ``tol`` of the least distance g* to the box, the middle one's nearest box point. In the box's frame
    g(t)^2 = sum_i max(0, |A_i + t D_i| - h_i)^2 is a convex piecewise quadratic with breakpoints where
    |A_i + t D_i| = h_i: g* and the interval {g <= g* + tol} in closed form piece by piece."""
    A = rot.T @ (np.asarray(a, dtype=np.float64) - c)
    D = rot.T @ (np.asarray(b, dtype=np.float64) - np.asarray(a, dtype=np.float64))
    cuts = {0.0, 1.0}
    for i in range(3):
        if D[i] != 0.0:
            cuts |= {t for t in ((h[i] - A[i]) / D[i], (-h[i] - A[i]) / D[i]) if 0.0 < t < 1.0}
    knots = sorted(cuts)
    pieces = []  # (t0, t1, alpha, beta, gamma): g^2 = alpha t^2 + beta t + gamma on [t0, t1]
    for t0, t1 in zip(knots[:-1], knots[1:], strict=True):
        mid = 0.5 * (t0 + t1)
        alpha = beta = gamma = 0.0
        for i in range(3):
            y = A[i] + mid * D[i]
            if abs(y) > h[i]:
                off = A[i] - np.sign(y) * h[i]
                alpha, beta, gamma = alpha + D[i] ** 2, beta + 2.0 * D[i] * off, gamma + off ** 2
        pieces.append((t0, t1, alpha, beta, gamma))

    def value(pc, t):
        return pc[2] * t * t + pc[3] * t + pc[4]

    least = np.inf
    for pc in pieces:
        ts = [pc[0], pc[1]]
        if pc[2] > 0.0:
            ts.append(min(max(-pc[3] / (2.0 * pc[2]), pc[0]), pc[1]))
        least = min(least, *(value(pc, t) for t in ts))
    level = (np.sqrt(max(least, 0.0)) + tol) ** 2

    def below(pc):
        """The part [lo, hi] of piece pc where g^2 <= level, or None."""
        t0, t1, al, be, ga = pc
        if al > 0.0:
            disc = be * be - 4.0 * al * (ga - level)
            if disc < 0.0:
                return None
            q = -0.5 * (be + np.copysign(np.sqrt(disc), be))
            r = sorted((q / al, (ga - level) / q if q != 0.0 else q / al))
            lo, hi = max(t0, r[0]), min(t1, r[1])
        elif be != 0.0:
            root = (level - ga) / be
            lo, hi = (max(t0, root), t1) if be < 0.0 else (t0, min(t1, root))
        else:
            lo, hi = (t0, t1) if ga <= level else (1.0, 0.0)
        return (lo, hi) if lo <= hi else None

    parts = [z for z in (below(pc) for pc in pieces) if z is not None]
    t_mid = 0.5 * (min(z[0] for z in parts) + max(z[1] for z in parts))
    return box_closest_to_point(c, rot, h, np.asarray(a, dtype=np.float64) + t_mid * D @ rot.T)


def box_prism_vertices(c, rot, h, p0, p1, p2, tol):
    """The vertices of the polytope box ∩ prism of triangle (p0, p1, p2) (the three half-spaces
    (x - p_i) . (n x (p_j - p_i)) >= 0): every point where three of its nine bounding planes meet (the six box
    faces, the three side planes) and that satisfies all nine within ``tol``, duplicates (within tol) once."""
    n = np.cross(p1 - p0, p2 - p0)
    n = n / np.linalg.norm(n)
    planes = []  # (normal, offset): inside where normal . x >= offset
    for i in range(3):
        axis = rot[:, i]
        planes.append((axis, float(axis @ c) - h[i]))
        planes.append((-axis, -float(axis @ c) - h[i]))
    for xi, xj in ((p0, p1), (p1, p2), (p2, p0)):
        m = np.cross(n, xj - xi)
        m = m / np.linalg.norm(m)
        planes.append((m, float(m @ xi)))
    out = []
    for trio in itertools.combinations(range(9), 3):
        mat = np.array([planes[k][0] for k in trio])
        if abs(np.linalg.det(mat)) < 1e-12:
            continue
        pt = np.linalg.solve(mat, np.array([planes[k][1] for k in trio]))
        if all(float(nrm @ pt) >= off - tol for nrm, off in planes):
            if not any(np.linalg.norm(pt - q) <= tol for q in out):
                out.append(pt)
    return out


def box_contact(x, v, lattice, c, rot, h, u, radius, k_contact, c_contact, tri_textured, height_img=None,
                normal_img=None, h_max=0.0, use_height=True, use_normal=True, coincide_tol=1e-9,
                feature_test="pseudo_normal", contact_damping="linear", damping_depth=DAMPING_DEPTH_CONTACT):
    """A rounded box (the box of centre c, axes the columns of ``rot``, half extents h, swept by ``radius``,
    translating at velocity u) vs. the object: docs/model.md §5.11b, written from its text. Against each feature (a
    face, a surface edge, a surface point) the box acts as the sphere of its radius centred at the core point that
    counts for that feature, with that sphere's face, edge and vertex rules of MODEL.md §5
    (``textured_contact = "face_region"``):

    - a face: the vertices of box ∩ prism (:func:`box_prism_vertices`); untextured, the mean of those within
      ``coincide_tol`` of the least (p - p0) . n, moved onto the plane plus ``coincide_tol`` where the polytope
      crosses the plane (least <= 0 < most); textured, the mean of those within ``coincide_tol`` of the largest
      textured penetration; the box's centre where there is none;
    - a surface edge: :func:`box_closest_to_segment`; a surface point: :func:`box_closest_to_point`.

    Returns (f_points (N, 3), f_box (3,), contacts) as :func:`sphere_contact`; each contact also has ``centre``,
    the sphere centre used.
    """
    if feature_test not in FEATURE_TESTS:
        raise ValueError(f"unknown feature_test {feature_test!r} (expected one of {FEATURE_TESTS})")
    x, v = np.asarray(x, dtype=np.float64), np.asarray(v, dtype=np.float64)
    c, u, h = (np.asarray(z, dtype=np.float64) for z in (c, u, h))
    rot = np.asarray(rot, dtype=np.float64)
    tris = np.asarray(lattice["tris"])
    tri_uv = np.asarray(lattice["tri_uv"])
    topo = lattice.get("topology") or surface_topology(tris)
    tri_textured = np.asarray(tri_textured, dtype=bool)
    use_h = use_height and height_img is not None
    use_n = use_normal and normal_img is not None
    tool = _ToolContacts(x, u, k_contact, c_contact, contact_damping, damping_depth)
    f_points, f_box, contacts, apply = tool.f_points, tool.f_tool, tool.contacts, tool.apply

    def contact_normal(f, n, uv):
        if not (use_n and tri_textured[f]):
            return n
        nt = decode_normal(sample_bilinear(normal_img, uv[0], uv[1]))
        tangent, bitangent = tangent_frame(*x[tris[f]], tri_uv[f], n)
        nc = nt[0] * tangent + nt[1] * bitangent + nt[2] * n
        return nc / np.linalg.norm(nc)

    def geometry(f, p):
        p0, p1, p2 = x[tris[f]]
        n = np.cross(p1 - p0, p2 - p0)
        n = n / np.linalg.norm(n)
        dist = float((p - p0) @ n)
        cp = p - dist * n
        bary = _plane_barycentric(p, p0[None], p1[None], p2[None])[0]
        inside = bool(np.all(bary >= -BARY_TOL))
        uv = bary @ tri_uv[f]
        delta = 0.0
        if use_h and inside and tri_textured[f]:
            delta = h_max * (255.0 - float(sample_bilinear(height_img, uv[0], uv[1]))) / 255.0
        ok = inside and dist + delta > 0.0
        phi = radius - float((p - (cp - delta * n)) @ contact_normal(f, n, uv)) if ok else -1e30
        return {"p": p, "n": n, "c": cp, "bary": bary, "ok": ok, "uv": uv, "delta": delta, "phi": phi}

    def face_point(f):
        p0, p1, p2 = x[tris[f]]
        verts = box_prism_vertices(c, rot, h, p0, p1, p2, coincide_tol)
        if not verts:
            return c.copy()
        if tri_textured[f] and (use_h or use_n):
            phis = [geometry(f, q)["phi"] for q in verts]
            best = max(phis)
            if best <= -1e30:
                return verts[0]
            return np.mean([q for q, ph in zip(verts, phis, strict=True) if ph >= best - coincide_tol], axis=0)
        n = np.cross(p1 - p0, p2 - p0)
        n = n / np.linalg.norm(n)
        dists = [float((q - p0) @ n) for q in verts]
        least, most = min(dists), max(dists)
        p = np.mean([q for q, d in zip(verts, dists, strict=True) if d <= least + coincide_tol], axis=0)
        if least <= 0.0 < most:
            p = p + (coincide_tol - float((p - p0) @ n)) * n
        return p

    # pruning only: a feature within the radius (+ h_max) of the box has a corner within that plus the longest
    # triangle side of it
    d_pt = np.array([box_distance(c, rot, h, q) for q in x])
    sides = np.linalg.norm(x[tris] - x[np.roll(tris, 1, axis=1)], axis=2)
    near = d_pt < radius + h_max + float(sides.max())
    faces = {f: geometry(f, face_point(f)) for f in np.flatnonzero(near[tris].any(axis=1))}
    candidates = [f for f in sorted(faces) if faces[f]["ok"]]
    for rank, f in enumerate(candidates):
        g = faces[f]
        if any(np.linalg.norm(faces[o]["c"] - g["c"]) <= coincide_tol for o in candidates[:rank]):
            continue
        if g["phi"] > 0.0:
            apply("face", f, contact_normal(f, g["n"], g["uv"]), g["phi"], tris[f], g["bary"],
                  g["bary"] @ v[tris[f]], tri_textured[f] and (use_h or use_n), g["p"])

    features = [("edge", e) for e in sorted(topo["edge_tris"])] + [("vertex", i) for i in sorted(topo["vertex_tris"])]
    for feature in features:
        kind, ident = feature
        if kind == "edge":
            i, j = ident
            if min(d_pt[i], d_pt[j]) >= radius + float(np.linalg.norm(x[j] - x[i])):
                continue
            p = box_closest_to_segment(c, rot, h, x[i], x[j], coincide_tol)
            seg = x[j] - x[i]
            t = float((p - x[i]) @ seg) / float(seg @ seg)
            if not 0.0 < t < 1.0:
                continue
            q, pts, weights = x[i] + t * seg, np.array([i, j]), np.array([1.0 - t, t])
        else:
            if d_pt[ident] >= radius:
                continue
            p = box_closest_to_point(c, rot, h, x[ident])
            q, pts, weights = x[ident], np.array([ident]), np.array([1.0])
        around = topo["edge_tris"][ident] if kind == "edge" else topo["vertex_tris"][ident]
        hit = _feature_contact(x, tris, around, feature, p, q, radius, feature_test)
        if hit is not None:
            apply(kind, min(around), hit[0], hit[1], pts, weights, weights @ v[pts], False, p)

    return f_points, f_box, contacts


def object_contact(x, v, lattice, k_contact, c_contact, contact_damping="linear",
                   damping_depth=DAMPING_DEPTH_CONTACT, manifold_edges=False):
    """Object-object contact of several objects (docs/model.md §5.12), written from its text: every surface point
    of one object, against the surface triangles of the others not farther from it than sqrt(8) times their
    longest side from their first corner: the nearest (lowest index within a relative 1e-12 of the least squared
    distance); inside where (p - q) . N < 0 with N the face normal (p's plane point inside the face) or the
    closest feature's pseudo-normal; then the penalty of depth |q - p| along (q - p) / |q - p| on the point and its
    reaction on the triangle's points by q's weights.

    ``lattice`` needs ``tris`` and ``tri_object`` (F,), ``point_object`` (N,). ``manifold_edges`` (a cut surface,
    docs/cutting.md §4): an edge in other than two triangles takes the triangle's own normal as its axis.
    Returns the forces (N, 3)."""
    tris = np.asarray(lattice["tris"])
    tri_object, point_object = np.asarray(lattice["tri_object"]), np.asarray(lattice["point_object"])
    topo = lattice.get("topology") or surface_topology(tris)
    f = np.zeros_like(x)
    p0, p1, p2 = (x[tris[:, k]] for k in range(3))
    reach2 = 8.0 * np.maximum(_dot(p1 - p0, p1 - p0), _dot(p2 - p0, p2 - p0))
    for i in sorted(topo["vertex_tris"]):
        p = x[i]
        cand = np.flatnonzero((tri_object != point_object[i]) & (_dot(p - p0, p - p0) <= reach2))
        if not len(cand):
            continue
        q_all, w_all, region = closest_points_triangles(p, p0[cand], p1[cand], p2[cand])
        d2 = _dot(p - q_all, p - q_all)
        j = int(np.flatnonzero(d2 <= d2.min() * (1.0 + 1e-12))[0])
        t, q, w, reg = int(cand[j]), q_all[j], w_all[j], int(region[j])
        if np.all(_plane_barycentric(p, p0[t:t + 1], p1[t:t + 1], p2[t:t + 1])[0] >= -BARY_TOL):
            axis = np.cross(p1[t] - p0[t], p2[t] - p0[t])
        elif reg >= 4:
            a, b = (int(tris[t, k]) for k in _REGION_EDGES[reg])
            edge = (min(a, b), max(a, b))
            axis = pseudo_normal(x, tris, topo["edge_tris"][edge], ("edge", edge))
            if manifold_edges and len(topo["edge_tris"][edge]) != 2:
                axis = np.cross(p1[t] - p0[t], p2[t] - p0[t])
        else:
            vert = int(tris[t, reg - 1])
            axis = pseudo_normal(x, tris, topo["vertex_tris"][vert], ("vertex", vert))
        if float((p - q) @ axis) >= 0.0:
            continue
        depth = float(np.linalg.norm(q - p))
        if depth == 0.0:
            continue
        n = (q - p) / depth
        vn = float((v[i] - w @ v[tris[t]]) @ n)
        fs = float(penalty_magnitude(k_contact, c_contact, depth, vn, contact_damping, damping_depth)) * n
        f[i] += fs
        np.add.at(f, tris[t], -np.outer(w, fs))
    return f


# --------------------------------------------------------------------------------------------
# section 6: scenes and integration
# --------------------------------------------------------------------------------------------

SCENE_DEFAULTS = {
    "simulation": {"dt": 1e-3, "steps": 1000, "precision": "float32", "gravity": [0.0, -9.8, 0.0],
                   "substeps": 1, "edge_state_update": "start_of_step"},
    "object": {"points_per_side": [6, 6, 6], "spacing": 0.6, "center": [-1.0, 0.0, 0.0], "mass": 100.0,
               "mass_distribution": "equal",
               # a mesh object (issue 18): the reference takes its lattice from simulate(lattice=...)
               "mesh": None, "prim": "", "translate": [0.0, 0.0, 0.0], "rotate": [0.0, 0.0, 0.0],
               "scale": [1.0, 1.0, 1.0], "cells": 0, "snap_surface": True},
    "material": {"kv": 1000.0, "cv": 0.8, "cd": 100000.0, "a0": 0.5, "k_area": 100.0, "k_volume": 100.0,
                 "voigt_damping": "paper", "paper_force_clamp": False, "shape_forces": "unit"},
    "floor": {"enabled": True, "y": -2.0, "stiffness": 1.0e5, "damping": 1.0e2, "friction": 0.0,
              "damping_depth": DAMPING_DEPTH_FLOOR},
    # feature_test, textured_contact, damping_model (sphere, pointer and floor) and damping_depth: options
    # of docs/contact.md; the simulator's scene schema has the same keys (warp_rheo/scene.py).
    "contact": {"stiffness": 1.0e4, "damping": 10.0, "feature_test": "pseudo_normal",
                "textured_contact": "face_region", "damping_model": "linear",
                "damping_depth": DAMPING_DEPTH_CONTACT},
    "sphere": {"enabled": True, "radius": 0.5, "mass": 1.0, "position": [-1.7, 2.5, 0.0],
               "velocity": [0.0, 0.0, 0.0], "shape": "sphere", "half_length": 0.0, "axis": [1.0, 0.0, 0.0],
               "half_extents": [0.0, 0.0, 0.0], "rotate": [0.0, 0.0, 0.0]},
    "texture": {"enabled": True, "faces": ["+y"], "height_map": "../textures/paper_slope_height.png",
                "normal_map": "../textures/paper_slope_normal.png", "height_scale": 0.3, "use_height": True,
                "use_normal": True},
    # fracture and cutting (issue 21; docs/cutting.md)
    "fracture": {"enabled": False, "max_strain": 0.0, "max_plastic": 0.0, "cut_height_map": None,
                 "cut_normal_map": None, "cut_height_scale": 0.05, "self_contact": True},
    "blade": {"enabled": False, "a": [0.0, 3.0, -3.0], "b": [0.0, 3.0, 3.0], "velocity": [0.0, 0.0, 0.0],
              "start": 0.0, "stop": 0.0},
}
SCENE_DEFAULTS["blade"]["keys"] = []  # a keyed blade (docs/cutting.md §1)
SCENE_DEFAULTS["haptic"] = {"tool": "pointer", "cut_window": 0.01}  # haptic cutting (docs/haptics.md)


def segment_crosses_triangle(p, q, a, b, c):
    """Whether the segment p-q meets the triangle (a, b, c), by signed volumes (orientation tests): p and q on
    opposite sides of the triangle's plane (or on it) and the segment's line inside the three edges' wedges.
    A degenerate triangle or a segment in its plane meets nothing."""
    def orient(u, v, w, z):
        return float(np.dot(np.cross(v - u, w - u), z - u))

    if np.linalg.norm(np.cross(b - a, c - a)) == 0.0:
        return False
    sp, sq = orient(a, b, c, p), orient(a, b, c, q)
    if sp * sq > 0.0 or (sp == 0.0 and sq == 0.0):
        return False
    s1, s2, s3 = orient(p, q, a, b), orient(p, q, b, c), orient(p, q, c, a)
    return (s1 >= 0.0 and s2 >= 0.0 and s3 >= 0.0) or (s1 <= 0.0 and s2 <= 0.0 and s3 <= 0.0)


def blade_at(blade, t):
    """The scripted blade's ends (a, b) at time t: a + v clamp(t - start, 0, stop - start) (no stop: unclamped).
    A keyed blade (``keys``: rows t, ax, ay, az, bx, by, bz): the first key's pose before it, the last's after it,
    linear in between."""
    keys = blade.get("keys") or []
    if len(keys):
        k = np.asarray(keys, dtype=np.float64)
        if t <= k[0, 0]:
            row = k[0, 1:]
        elif t >= k[-1, 0]:
            row = k[-1, 1:]
        else:
            j = int(np.nonzero(k[:, 0] <= t)[0][-1])
            s = (t - k[j, 0]) / (k[j + 1, 0] - k[j, 0])
            row = k[j, 1:] + s * (k[j + 1, 1:] - k[j, 1:])
        return row[:3].copy(), row[3:].copy()
    tau = max(t - float(blade["start"]), 0.0)
    if float(blade["stop"]) > float(blade["start"]):
        tau = min(tau, float(blade["stop"]) - float(blade["start"]))
    v = np.asarray(blade["velocity"], dtype=np.float64)
    return np.asarray(blade["a"], dtype=np.float64) + v * tau, np.asarray(blade["b"], dtype=np.float64) + v * tau


def cut_energy_context(x, tets, tris, rest_len, rest_vol, rest_area, material):
    """What :func:`cut_energy` needs of an object at rest ``x`` (one material): its rest lengths, volumes, areas and
    their mean rest gradients, the tet of each surface triangle, and ``log``, the energy of each step's cut."""
    face_tet = {tuple(sorted(int(t[k]) for k in face)): n for n, t in enumerate(tets) for face, _ in _TET_FACES}
    return {"rest_len": rest_len, "rest_vol": rest_vol, "rest_area": rest_area, "tets": tets, "tris": tris,
            "g0_vol": rest_gradient_scale_volume(x, tets), "g0_area": rest_gradient_scale_area(x, tris),
            "tri_tet": np.array([face_tet[tuple(sorted(int(v) for v in tri))] for tri in tris], dtype=np.int64),
            "kv": float(material["kv"]), "k_area": float(material["k_area"]),
            "k_volume": float(material["k_volume"]), "log": []}


def cut_energy(x, a, edges, cut, tets_gone, ctx):
    """The energy of what a step cut (docs/cutting.md §7), in the state ``x``, ``a`` it was removed from: the Voigt
    springs kv (a X - L)^2 / 2 of the edges the blade severed (``cut``), the volume terms
    k_volume (V - V0)^2 / (2 |V0| g0) of the tets that went and the area terms k_area (A - A0)^2 / (2 |A0| g0) of
    the surface triangles that went with them (``ctx``: :func:`cut_energy_context`)."""
    length = _norm(x[edges[cut, 1]] - x[edges[cut, 0]])
    e = 0.5 * ctx["kv"] * np.sum((a[cut] * length - ctx["rest_len"][cut]) ** 2)
    v0, g0 = ctx["rest_vol"][tets_gone], ctx["g0_vol"][tets_gone]
    e += 0.5 * ctx["k_volume"] * np.sum((tet_volumes(x, ctx["tets"][tets_gone]) - v0) ** 2 / (np.abs(v0) * g0))
    tris_gone = tets_gone[ctx["tri_tet"]]
    a0, g0 = ctx["rest_area"][tris_gone], ctx["g0_area"][tris_gone]
    e += 0.5 * ctx["k_area"] * np.sum((tri_areas(x, ctx["tris"][tris_gone]) - a0) ** 2 / (np.abs(a0) * g0))
    return float(e)


def fracture_pass(x, a, edges, rest_x0, rest_d0, edge_on, tet_on, tet_edge_ids, fracture, blade_poses=None,
                  energy=None):
    """One step's start of docs/cutting.md, in place: first a tet with an edge broken in an earlier step goes; then
    the edges reaching the strain or plastic limit, or crossing the blade's swept quad (``blade_poses``: (a0, b0,
    a1, b1)), break (they act no more from this step; their tets go at the next step's start). ``energy``
    (:func:`cut_energy_context`): the energy of what this step cut is appended to its ``log``."""
    tets_before = tet_on.copy()
    tet_on &= edge_on[tet_edge_ids].all(axis=1)
    length = _norm(x[edges[:, 1]] - x[edges[:, 0]])
    broken = np.zeros(len(edges), dtype=bool)
    if fracture["enabled"] and float(fracture["max_strain"]) > 0.0:
        broken |= np.abs(length - rest_x0) >= float(fracture["max_strain"]) * rest_x0
    if fracture["enabled"] and float(fracture["max_plastic"]) > 0.0:
        broken |= np.abs((1.0 - a) * length - rest_d0) >= float(fracture["max_plastic"]) * rest_x0
    cut = np.zeros(len(edges), dtype=bool)  # the blade's (an edge at its limit too counts: the kernels cut first)
    if blade_poses is not None:
        a0, b0, a1, b1 = blade_poses
        # a blade that did not move cuts nothing; an edge whose box misses the swept quad's box (by more than a
        # rounding margin) cannot cross it
        corners = np.stack(blade_poses)
        moved = not (np.array_equal(a0, a1) and np.array_equal(b0, b1))
        ends = x[edges]
        margin = 1e-9 * (1.0 + np.abs(corners).max())
        near = edge_on & np.all(ends.min(1) <= corners.max(0) + margin, axis=1) & np.all(
            ends.max(1) >= corners.min(0) - margin, axis=1)
        for e in np.nonzero(near & moved)[0]:
            p, q = x[edges[e, 0]], x[edges[e, 1]]
            if segment_crosses_triangle(p, q, a0, b0, b1) or segment_crosses_triangle(p, q, a0, b1, a1):
                broken[e] = cut[e] = True
    if energy is not None:
        energy["log"].append(cut_energy(x, a, edges, cut, tets_before & ~tet_on, energy))
    edge_on &= ~broken


def declared_faces(points, tets, tris):
    """Every tet face once, as docs/cutting.md §3 declares them: (faces (FF, 3) wound outward of their first tet,
    the lowest-index tet that has them (its corners in MODEL.md's face order, then reversed where they wind inward),
    face_tets (FF, 2) (-1: none), face_tri (FF,) the boundary triangle of each (-1: interior)), in increasing order
    of their sorted corner triples."""
    found = {}
    for n, t in enumerate(np.asarray(tets)):
        for face, opp in _TET_FACES:
            corners = [int(t[k]) for k in face]
            key = tuple(sorted(corners))
            if key in found:
                found[key][2] = n
                continue
            a, b, c = (points[k] for k in corners)
            if float(np.cross(b - a, c - a) @ (points[int(t[opp])] - a)) > 0.0:
                corners = [corners[0], corners[2], corners[1]]
            found[key] = [corners, n, -1]
    keys = sorted(found)
    tri_of = {tuple(sorted(int(v) for v in tri)): k for k, tri in enumerate(np.asarray(tris))}
    faces = np.array([found[k][0] for k in keys], dtype=np.int64)
    face_tets = np.array([found[k][1:] for k in keys], dtype=np.int64)
    face_tri = np.array([tri_of.get(k, -1) for k in keys], dtype=np.int64)
    return faces, face_tets, face_tri


def box_projection_uv(points, faces):
    """(FF, 3, 2) a cut face's uv (docs/cutting.md §4): the rest corners' two coordinates across the dominant axis
    of the face's rest normal (x: (z, y), y: (x, z), z: (x, y); the first of equal ones), over the rest bounding box."""
    lo, hi = points.min(0), points.max(0)
    size = np.where(hi - lo > 0.0, hi - lo, 1.0)
    axes = {0: (2, 1), 1: (0, 2), 2: (0, 1)}
    out = np.empty((len(faces), 3, 2))
    for f, corners in enumerate(faces):
        a, b, c = (points[k] for k in corners)
        n = np.abs(np.cross(b - a, c - a))
        k = int(np.flatnonzero(n >= n.max() * (1.0 - 1e-9))[0])
        ua, va = axes[k]
        for j, v in enumerate(corners):
            out[f, j] = ((points[v, ua] - lo[ua]) / size[ua], (points[v, va] - lo[va]) / size[va])
    return out


def active_surface(faces, face_tets, tet_on):
    """(tris (K, 3) wound outward, ids (K,) their declared face, in increasing order): the faces with exactly one
    active tet, wound outward from it (docs/cutting.md §3)."""
    on0 = tet_on[face_tets[:, 0]]
    on1 = np.where(face_tets[:, 1] >= 0, tet_on[np.maximum(face_tets[:, 1], 0)], False)
    ids = np.flatnonzero(on0 != on1)
    tris = faces[ids].copy()
    flip = on1[ids]
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return tris, ids, flip


def piece_labels(tets, tet_on, n):
    """(n,) the piece of each point (docs/cutting.md §9): two points are in one piece when a chain of active tets
    joins them (a tet joins its four corners); a piece is named by its least point index, a point in no active tet
    by its own. Union-find over the active tets."""
    parent = list(range(n))

    def root(i):
        while parent[i] != i:
            i = parent[i]
        return i

    for t in np.asarray(tets)[np.asarray(tet_on, bool)]:
        for v in t[1:]:
            a, b = root(int(t[0])), root(int(v))
            if a != b:
                parent[max(a, b)] = min(a, b)  # the lesser index stays the root: the root is the piece's least
    return np.array([root(i) for i in range(n)], dtype=np.int64)


def fragment_contact(x, v, faces, face_tets, tets, tet_on, k_contact, c_contact, contact_damping="linear",
                     damping_depth=DAMPING_DEPTH_CONTACT, point_object=None):
    """The pieces' contact (docs/cutting.md §9): :func:`object_contact` on the active surface with "another object"
    read as "another piece" (:func:`piece_labels`): every point of the active surface against the active faces of
    the other pieces (an edge in other than two active faces takes the face's own normal). ``point_object``
    (several objects) changes nothing: objects share no tet, so they are pieces apart. Returns the forces (N, 3)."""
    labels = piece_labels(tets, tet_on, len(x))
    if point_object is not None:
        assert all(len(set(np.asarray(point_object)[labels == p])) == 1 for p in np.unique(labels))
    tris, _, _ = active_surface(faces, face_tets, tet_on)
    lat = {"tris": tris, "tri_object": labels[tris[:, 0]], "point_object": labels, "topology": surface_topology(tris)}
    return object_contact(x, v, lat, k_contact, c_contact, contact_damping, damping_depth, manifold_edges=True)


def load_scene(scene_path, overrides=None):
    """Scene TOML merged over MODEL.md's defaults, then ``overrides`` {"section.key": value}.

    Unknown sections or keys, in the file or the overrides, raise KeyError.
    """
    with open(scene_path, "rb") as fh:
        data = tomllib.load(fh)
    scene = {sec: dict(vals) for sec, vals in SCENE_DEFAULTS.items()}
    # several objects ([[objects]]): their lattice and masses come from simulate(lattice=...)
    items = [(f"{sec}.{key}", val) for sec, vals in data.items() if sec != "objects" for key, val in vals.items()]
    items += list((overrides or {}).items())
    for dotted, val in items:
        sec, key = dotted.split(".", 1)
        if sec not in scene or key not in scene[sec]:
            raise KeyError(f"unknown scene key {dotted!r}")
        scene[sec][key] = val
    return scene


def _load_textures(scene, scene_path):
    import cv2  # kept out of module scope: only scenes with textures from files need it

    base = Path(scene_path).resolve().parent
    tex = scene["texture"]
    height = cv2.imread(str(base / tex["height_map"]), cv2.IMREAD_GRAYSCALE)
    normal = cv2.imread(str(base / tex["normal_map"]), cv2.IMREAD_COLOR)
    if height is None or normal is None:
        raise FileNotFoundError(f"texture images of {scene_path} not found")
    return height, cv2.cvtColor(normal, cv2.COLOR_BGR2RGB)


def _object_entries(scene_path) -> list[dict]:
    with open(scene_path, "rb") as fh:
        return list(tomllib.load(fh).get("objects", []))


def _object_textures(scene, scene_path, entries, lat):
    """FaceImages of each kind: a face reads its object's own image (the entry's ``texture`` table) or the
    scene's."""
    import cv2

    base = Path(scene_path).resolve().parent
    tex = scene["texture"]
    tri_object = np.asarray(lat["tri_object"])
    out = []
    for key, flag in (("height_map", cv2.IMREAD_GRAYSCALE), ("normal_map", cv2.IMREAD_COLOR)):
        images, cache = [], {}
        for e in entries:
            path = (e.get("texture") or {}).get(key) or tex[key]
            if path is None:
                images.append(None)
                continue
            path = str(base / path)
            if path not in cache:
                img = cv2.imread(path, flag)
                if img is None:
                    raise FileNotFoundError(path)
                cache[path] = img if flag == cv2.IMREAD_GRAYSCALE else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            images.append(cache[path])
        out.append(FaceImages(images, tri_object) if any(im is not None for im in images) else None)
    return tuple(out)


def simulate(scene_path, overrides=None, steps=None, dt=None, textures=None, on_step=None, lattice=None):
    """Run a scene in float64 with the semi-implicit Euler of MODEL.md section 6.

    Every force is evaluated from the start-of-step state; then v += dt (f / m + g), x += dt v for
    points and sphere, and a += dt da for edges. With ``edge_state_update = "end_of_step"`` the Xdot
    in da comes from the updated velocities (with the start-of-step X, e1 and a). With substeps > 1
    each step is that many steps of dt / substeps. ``simulation.precision`` is ignored (always float64).

    Args:
        scene_path: scene TOML; texture paths are relative to it.
        overrides: {"section.key": value}.
        steps, dt: override simulation.steps / simulation.dt.
        textures: optional (height uint8 (H, W), normal uint8 (H, W, 3) RGB) used instead of the files.
        on_step: optional observer called after every step as on_step(step, state) with state a dict of
            ``points``, ``velocities``, ``voigt_fraction``, ``sphere`` (6,), ``masses`` and ``tet_active`` (the tets
            acting in that step); it must not modify them.
        lattice: the object's lattice instead of the box of ``object.points_per_side`` (a mesh object, issue 18):
            a dict of ``points`` (N, 3) rest positions, ``edges``, ``tets`` (MODEL.md's vertex order), ``tris``
            (outward), ``tri_face`` (F,) labels "+y" ..., ``tri_uv`` (F, 3, 2); required with ``object.mesh``.
            Several objects (``[[objects]]``) add ``object_points`` (O + 1,) point offsets, ``object_masses``
            [(mass, distribution)] per object, ``tri_object`` (F,) and ``point_object`` (N,): the object-object
            contact of :func:`object_contact` then acts.

    Returns:
        dict: ``sphere`` (steps + 1, 6) [x y z vx vy vz] (NaN when the sphere is disabled),
        ``points`` (N, 3) and ``velocities`` (N, 3) final, ``voigt_fraction`` (E,) final,
        ``lattice`` (the :func:`build_lattice` dict), ``masses`` (N,), ``scene`` (merged settings).
    """
    scene = load_scene(scene_path, overrides)
    sim, obj, mat = scene["simulation"], scene["object"], scene["material"]
    flo, con, sph, tex = scene["floor"], scene["contact"], scene["sphere"], scene["texture"]
    steps = int(sim["steps"] if steps is None else steps)
    dt = float(sim["dt"] if dt is None else dt)
    substeps = int(sim["substeps"])
    h = dt / substeps
    gravity = np.asarray(sim["gravity"], dtype=np.float64)
    if sim["edge_state_update"] not in ("start_of_step", "end_of_step"):
        raise ValueError(f"unknown edge_state_update {sim['edge_state_update']!r}")
    end_of_step = sim["edge_state_update"] == "end_of_step"

    if lattice is None and obj["mesh"]:
        raise ValueError("a mesh object: pass its lattice (simulate(..., lattice=...))")
    lat = build_lattice(*obj["points_per_side"], obj["spacing"], obj["center"]) if lattice is None else lattice
    edges, tets, tris = lat["edges"], lat["tets"], lat["tris"]
    x = lat["points"].copy()
    vel = np.zeros_like(x)
    if "object_points" in lat:  # several objects: each its own mass and distribution
        m = np.concatenate([point_masses(x[a:b], tets[np.all((tets >= a) & (tets < b), axis=1)] - a, mass, dist)
                            for (a, b), (mass, dist) in zip(zip(lat["object_points"][:-1], lat["object_points"][1:]),
                                                            lat["object_masses"])])
    else:
        m = point_masses(x, tets, obj["mass"], obj["mass_distribution"])
    # each object its own material (several objects, lattice["object_materials"]): the elements of object o take
    # object o's kv, cv, cd, a0, k_area, k_volume; one object: [material]
    materials = lattice.get("object_materials") if lattice is not None else None
    if materials:
        groups = [(np.flatnonzero(lattice["edge_object"] == o), np.flatnonzero(lattice["tri_object"] == o),
                   np.flatnonzero(lattice["tet_object"] == o), {**mat, **materials[o]}) for o in range(len(materials))]
    else:
        groups = [(np.arange(len(edges)), np.arange(len(tris)), np.arange(len(tets)), mat)]
    a = np.empty(len(edges))
    for e_sel, _, _, mo in groups:
        a[e_sel] = float(mo["a0"])
    rest_len = a * _norm(x[edges[:, 1]] - x[edges[:, 0]])
    rest_area = tri_areas(x, tris)
    rest_vol = tet_volumes(x, tets)
    mode = mat["shape_forces"]
    g0_area = rest_gradient_scale_area(x, tris) if mode == "gradient" else None
    g0_vol = rest_gradient_scale_volume(x, tets) if mode == "gradient" else None

    textured = np.zeros(len(tris), dtype=bool)
    height_img = normal_img = None
    if tex["enabled"]:
        unknown = set(tex["faces"]) - set(FACE_AXES)
        if unknown:
            raise ValueError(f"unknown texture faces {sorted(unknown)}")
        textured = np.isin(lat["tri_face"], list(tex["faces"]))
        entries = _object_entries(scene_path)
        if entries and "tri_object" in lat:  # [[objects]]: each its own texture switch and, maybe, images
            on = np.array([bool(e.get("textured", True)) for e in entries])
            textured &= on[np.asarray(lat["tri_object"])]
        if entries and any(e.get("texture") for e in entries):
            height_img, normal_img = _object_textures(scene, scene_path, entries, lat)
        else:
            height_img, normal_img = textures if textures is not None else _load_textures(scene, scene_path)

    sphere_on = bool(sph["enabled"])
    ps = np.asarray(sph["position"], dtype=np.float64).copy()
    us = np.asarray(sph["velocity"], dtype=np.float64).copy()
    ms, radius = float(sph["mass"]), float(sph["radius"])
    capsule = sph["shape"] == "capsule"
    half = (float(sph["half_length"]) * np.asarray(sph["axis"], dtype=np.float64)
            / np.linalg.norm(sph["axis"])) if capsule else np.zeros(3)
    box = sph["shape"] == "box"
    box_rot, box_h = box_frame(sph["half_extents"], sph["rotate"])
    reach = float(np.abs(box_rot[1]) @ box_h) if box else abs(float(half[1]))  # the core below the centre
    mu = float(flo["friction"])
    damping_model = con["damping_model"]
    history = np.full((steps + 1, 6), np.nan)
    if sphere_on:
        history[0] = np.concatenate([ps, us])

    # fracture and cutting (docs/cutting.md): every element's on/off flag, its tet's edges, a triangle's tet
    fra, bla = scene["fracture"], scene["blade"]
    fracturing = bool(fra["enabled"] or bla["enabled"])
    cut_ctx = cut_energy_context(x, tets, tris, rest_len, rest_vol, rest_area, mat) if fracturing else {"log": []}
    edge_on, tet_on = np.ones(len(edges), dtype=bool), np.ones(len(tets), dtype=bool)
    edge_id = {(int(min(i, j)), int(max(i, j))): k for k, (i, j) in enumerate(edges)}
    tet_edge_ids = np.array([[edge_id[(int(min(t[i], t[j])), int(max(t[i], t[j])))]
                              for i in range(4) for j in range(i + 1, 4)] for t in tets]).reshape(-1, 6)
    face_tet = {tuple(sorted(int(t[k]) for k in face)): n for n, t in enumerate(tets) for face, _ in _TET_FACES}
    tri_tet = np.array([face_tet[tuple(sorted(int(v) for v in tri))] for tri in tris], dtype=np.int64)
    rest_x0 = _norm(x[edges[:, 1]] - x[edges[:, 0]])
    rest_d0 = (1.0 - a) * rest_x0
    # the contacts on the active surface (docs/cutting.md §4): the declared tet faces, a boundary face with its
    # triangle's uv and texture flag, a cut face with its box-projected uv and the cut texture
    cut_tex = None
    pieces = fracturing and bool(fra["self_contact"])  # the pieces' contact (docs/cutting.md §9)
    active_contacts = fracturing and (sphere_on or "tri_object" in lat or pieces)
    if active_contacts:
        d_faces, d_face_tets, d_face_tri = declared_faces(x, tets, tris)
        d_uv = box_projection_uv(x, d_faces)
        d_textured = np.zeros(len(d_faces), dtype=bool)
        for f in np.flatnonzero(d_face_tri >= 0):
            tri = tris[d_face_tri[f]]
            d_uv[f] = lat["tri_uv"][d_face_tri[f]][[int(np.flatnonzero(tri == v)[0]) for v in d_faces[f]]]
            d_textured[f] = textured[d_face_tri[f]]
        if fra["cut_height_map"] or fra["cut_normal_map"]:
            import cv2

            base = Path(scene_path).resolve().parent
            hm = cv2.imread(str(base / fra["cut_height_map"]), cv2.IMREAD_GRAYSCALE) if fra["cut_height_map"] else None
            nm = (cv2.cvtColor(cv2.imread(str(base / fra["cut_normal_map"]), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                  if fra["cut_normal_map"] else None)
            cut_tex = {"height_img": hm, "normal_img": nm,
                       "h_max": float(fra["cut_height_scale"]) if hm is not None else 0.0}
            d_textured[d_face_tri < 0] = True

    for step in range(steps):
        if fracturing:
            poses = (*blade_at(bla, step * dt), *blade_at(bla, (step + 1) * dt)) if bla["enabled"] else None
            fracture_pass(x, a, edges, rest_x0, rest_d0, edge_on, tet_on, tet_edge_ids, fra, poses, cut_ctx)
        tri_on = tet_on[tri_tet]
        contact_lat, contact_textured, contact_cut, manifold = lat, textured, None, False
        contact_images = (height_img, normal_img)
        if active_contacts:
            act, ids, flip = active_surface(d_faces, d_face_tets, tet_on)
            uv_act = d_uv[ids].copy()
            uv_act[flip] = uv_act[flip][:, [0, 2, 1]]
            contact_lat = {"tris": act, "tri_uv": uv_act, "topology": surface_topology(act)}
            if "tri_object" in lat:
                contact_lat.update(tri_object=np.asarray(lat["tet_object"])[d_face_tets[ids, 0]],
                                   point_object=lat["point_object"])
            contact_textured, manifold = d_textured[ids], True
            if cut_tex is not None:
                contact_cut = {**cut_tex, "mask": d_face_tri[ids] < 0}
            # objects with their own images: each active face reads its object's (FaceImages by face)
            contact_images = tuple(FaceImages(im.images, np.asarray(lat["tet_object"])[d_face_tets[ids, 0]])
                                   if isinstance(im, FaceImages) else im for im in (height_img, normal_img))
        for _ in range(substeps):
            f = np.zeros_like(x)
            da = np.zeros(len(edges))
            for e_sel, t_sel, v_sel, mo in groups:  # each object's material, its elements still acting
                es, ts, vs = e_sel[edge_on[e_sel]], t_sel[tri_on[t_sel]], v_sel[tet_on[v_sel]]
                fe, da[es] = edge_forces(x, vel, a[es], edges[es], rest_len[es], float(mo["kv"]), float(mo["cv"]),
                                         float(mo["cd"]), mat["voigt_damping"], mat["paper_force_clamp"])
                f += fe
                f += area_forces(x, tris[ts], rest_area[ts], mo["k_area"], mode,
                                 rest_g0=None if g0_area is None else g0_area[ts])
                f += volume_forces(x, tets[vs], rest_vol[vs], mo["k_volume"], mode,
                                   rest_g0=None if g0_vol is None else g0_vol[vs])
            if pieces:  # another piece, of this object or another (objects share no tet)
                f += fragment_contact(x, vel, d_faces, d_face_tets, tets, tet_on, con["stiffness"], con["damping"],
                                      damping_model, con["damping_depth"], lat.get("point_object"))
            elif "tri_object" in lat:
                f += object_contact(x, vel, contact_lat, con["stiffness"], con["damping"], damping_model,
                                    con["damping_depth"], manifold_edges=manifold)
            fs = np.zeros(3)
            if flo["enabled"]:
                fn = floor_force(x[:, 1], vel[:, 1], flo["y"], flo["stiffness"], flo["damping"], damping_model,
                                 flo["damping_depth"])
                f[:, 1] += fn
                if mu > 0.0:
                    f += floor_friction(vel, fn, mu, m, h)
            if sphere_on and capsule:
                fp, fsph, _ = capsule_contact(x, vel, contact_lat, ps - half, ps + half, us, radius, con["stiffness"],
                                              con["damping"], contact_textured, *contact_images,
                                              float(tex["height_scale"]), bool(tex["use_height"]),
                                              bool(tex["use_normal"]), feature_test=con["feature_test"],
                                              contact_damping=damping_model, damping_depth=con["damping_depth"],
                                              manifold_edges=manifold, cut=contact_cut)
            elif sphere_on and box:
                fp, fsph, _ = box_contact(x, vel, lat, ps, box_rot, box_h, us, radius, con["stiffness"],
                                          con["damping"], textured, height_img, normal_img,
                                          float(tex["height_scale"]), bool(tex["use_height"]),
                                          bool(tex["use_normal"]), feature_test=con["feature_test"],
                                          contact_damping=damping_model, damping_depth=con["damping_depth"])
            elif sphere_on:
                fp, fsph, _ = sphere_contact(x, vel, contact_lat, ps, us, radius, con["stiffness"], con["damping"],
                                             contact_textured, *contact_images, float(tex["height_scale"]),
                                             bool(tex["use_height"]), bool(tex["use_normal"]),
                                             feature_test=con["feature_test"],
                                             textured_contact=con["textured_contact"],
                                             contact_damping=damping_model, damping_depth=con["damping_depth"],
                                             manifold_edges=manifold, cut=contact_cut)
            if sphere_on:
                f += fp
                fs += fsph
                if flo["enabled"]:
                    fn_s = floor_force(ps[1] - radius - reach, us[1], flo["y"], flo["stiffness"], flo["damping"],
                                       damping_model, flo["damping_depth"])
                    fs[1] += fn_s
                    if mu > 0.0:
                        fs += floor_friction(us, fn_s, mu, ms, h)[0]
            vel_new = vel + h * (f / m[:, None] + gravity)
            x_new = x + h * vel_new
            if end_of_step:
                da = np.zeros(len(edges))
                for e_sel, _, _, mo in groups:
                    es = e_sel[edge_on[e_sel]]
                    da[es] = voigt_fraction_rate(x, vel_new, a[es], edges[es], rest_len[es], float(mo["kv"]),
                                                 float(mo["cv"]), float(mo["cd"]))
            a = a + h * da
            x, vel = x_new, vel_new
            if sphere_on:
                us = us + h * (fs / ms + gravity)
                ps = ps + h * us
        if sphere_on:
            history[step + 1] = np.concatenate([ps, us])
        if on_step is not None:
            on_step(step + 1, {"points": x, "velocities": vel, "voigt_fraction": a, "sphere": history[step + 1],
                               "masses": m, "tet_active": tet_on})

    return {"sphere": history, "points": x, "velocities": vel, "voigt_fraction": a, "lattice": lat,
            "masses": m, "scene": scene, "edge_active": edge_on, "tet_active": tet_on,
            "cut_energy": np.array(cut_ctx["log"])}
