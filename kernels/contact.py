"""Sphere vs. object contact (docs/model.md §5): textured face contacts, edge and vertex contacts.

Face contacts: one thread per (world, sphere, surface triangle); the height-map and normal-map lookups
happen inside this kernel. Edge contacts: one thread per (world, sphere, surface edge); vertex contacts:
one thread per (world, sphere, surface point), so every feature is counted once. Reactions are scattered
atomically into the points with the contact's weights; the sphere's share into ``sphere_f``.
"""

import functools
from types import SimpleNamespace

import warp as wp

from .common import FAIL_CONTACT, NEAREST_NONE_D2, NEAREST_NONE_TRI, helpers, penalty_func, side_is_edge, types
from .cut_surface import active_funcs
from .roles import roles


@functools.cache
def push_func(scalar, hunt_crossley: bool):
    """``push_sphere(w, s, phi, v_feature, n, world, bodies)``: the penalty force (docs/model.md §5.5, §5.8) of a
    contact of penetration ``phi`` along the unit normal ``n`` with a feature point moving at ``v_feature``, added to
    sphere s and recorded as its deepest penetration; returns the force (its reaction goes to the feature's points)."""
    _, vec3 = types(scalar)
    R = roles(scalar)
    penalty = penalty_func(scalar, hunt_crossley)

    @wp.func(inline=True)
    def push_sphere(w: int, s: int, phi: scalar, v_feature: vec3, n: vec3, world: R.WorldParams,
                    bodies: R.Bodies):
        vn = wp.dot(bodies.sphere_qd[w, s] - v_feature, n)
        force = penalty(world.k_contact, world.c_contact, phi, vn, world.contact_damping_depth) * n
        wp.atomic_add(bodies.sphere_f, w, s, force)
        wp.atomic_max(bodies.sphere_depth_max, w, s, phi)
        return force

    return push_sphere


@functools.cache
def capsule_funcs(scalar, nudge: float):
    """The deepest point of a capsule's axis segment ``[a, b]`` for each kind of contact feature (docs/model.md
    §5.11): a capsule is the union of spheres of its radius centred on the segment, and against one feature the
    sphere that counts is the one centred at the segment point these return. A segment of length 0 (a sphere)
    returns its centre, so the sphere's contact is the special case."""
    _, vec3 = types(scalar)
    zero = scalar(0.0)
    one = scalar(1.0)

    @wp.func(inline=True)
    def on_segment(a: vec3, b: vec3, s: scalar):
        return a + s * (b - a)

    @wp.func(inline=True)
    def closest_to_point(a: vec3, b: vec3, x: vec3):
        """The point of [a, b] closest to x (a vertex contact)."""
        d = b - a
        dd = wp.dot(d, d)
        s = zero
        if dd > zero:
            s = wp.clamp(wp.dot(x - a, d) / dd, zero, one)
        return on_segment(a, b, s)

    @wp.func(inline=True)
    def closest_to_segment(a: vec3, b: vec3, c: vec3, e: vec3):
        """The point of [a, b] closest to the segment [c, e] (an edge contact; on parallel segments the one
        nearest a)."""
        d1 = b - a
        d2 = e - c
        r = a - c
        aa = wp.dot(d1, d1)
        ee = wp.dot(d2, d2)
        f = wp.dot(d2, r)
        s = zero
        if aa > zero:
            cc = wp.dot(d1, r)
            if ee <= zero:
                s = wp.clamp(-cc / aa, zero, one)
            else:
                bb = wp.dot(d1, d2)
                denom = aa * ee - bb * bb
                if denom > zero:
                    s = wp.clamp((bb * f - cc * ee) / denom, zero, one)
                t = (bb * s + f) / ee
                if t < zero:
                    s = wp.clamp(-cc / aa, zero, one)
                elif t > one:
                    s = wp.clamp((bb - cc) / aa, zero, one)
        return on_segment(a, b, s)

    @wp.func(inline=True)
    def clip_over_face(a: vec3, b: vec3, x0: vec3, x1: vec3, x2: vec3):
        """(ok, p, q): the part [p, q] of segment [a, b] that projects into triangle (x0, x1, x2), clipped to its
        prism (the three half-spaces (x - x_i) . (n x (x_j - x_i)) >= 0); ok False where no point does."""
        n = wp.cross(x1 - x0, x2 - x0)
        lo = zero
        hi = one
        empty = False
        for k in range(3):
            xi = x0
            xj = x1
            if k == 1:
                xi = x1
                xj = x2
            if k == 2:
                xi = x2
                xj = x0
            m = wp.cross(n, xj - xi)  # points into the triangle (the winding is counter-clockwise about n)
            fa = wp.dot(a - xi, m)
            fb = wp.dot(b - xi, m)
            if fa < zero and fb < zero:
                empty = True
            elif fa < zero:
                lo = wp.max(lo, fa / (fa - fb))
            elif fb < zero:
                hi = wp.min(hi, fa / (fa - fb))
        return not empty and lo <= hi, on_segment(a, b, lo), on_segment(a, b, hi)

    @wp.func(inline=True)
    def deepest_over_face(a: vec3, b: vec3, x0: vec3, x1: vec3, x2: vec3):
        """The point of [a, b] over triangle (x0, x1, x2) (projecting inside it) nearest its plane on the outer
        side (an untextured face contact): of the clipped segment the end nearer the plane; where it crosses the
        plane, the crossing point moved ``nudge`` out. Where no point projects inside the triangle, a (whose face
        test then fails)."""
        ok, p, q = clip_over_face(a, b, x0, x1, x2)
        if not ok:
            return a
        n = wp.cross(x1 - x0, x2 - x0)
        dp = wp.dot(p - x0, n)
        dq = wp.dot(q - x0, n)
        if dq < dp:
            t = p
            p = q
            q = t
            d = dp
            dp = dq
            dq = d
        if dp <= zero and dq > zero:  # the axis crosses the plane: the crossing, just outside
            p = p + (dp / (dp - dq)) * (q - p) + scalar(nudge) * wp.normalize(n)
        return p

    return SimpleNamespace(closest_to_point=closest_to_point, closest_to_segment=closest_to_segment,
                           clip_over_face=clip_over_face, deepest_over_face=deepest_over_face)


def capsule_ends_func(scalar):
    """``capsule_ends(sp, p)``: the ends of the axis of sphere-or-capsule ``sp`` (SphereParams) centred at p."""
    return _capsule_ends_func(scalar)


@functools.cache
def _capsule_ends_func(scalar):
    _, vec3 = types(scalar)
    R = roles(scalar)

    @wp.func(inline=True)
    def capsule_ends(sp: R.SphereParams, p: vec3):
        half = vec3(sp.half_x, sp.half_y, sp.half_z)
        return p - half, p + half

    return capsule_ends


# ---- box tools (docs/model.md §5.11b): a core box swept by the sphere radius -------------------------------------

BOX_FACE_CANDIDATES = 62  # the vertex candidates of box ∩ prism: 8 corners, 12 edges x 3 side planes, 3 x 6 face cuts


@functools.cache
def box_frame_func(scalar):
    """``box_frame(params, sphere_count, w, s)``: (u, v, reach) of sphere s of world w, from its frame row (a box
    scene's ``Params.sphere`` holds W * S rows, then one frame row each: u in (radius, inv_mass, gravity_on), v in
    (k_coupling, c_coupling, half_x), the reach below the centre in half_y; docs/model.md §5.11b)."""
    _, vec3 = types(scalar)
    R = roles(scalar)

    @wp.func(inline=True)
    def box_frame(params: R.Params, sphere_count: int, w: int, s: int):
        fr = params.sphere[params.sphere.shape[0] // 2 + w * sphere_count + s]
        return vec3(fr.radius, fr.inv_mass, fr.gravity_on), vec3(fr.k_coupling, fr.c_coupling, fr.half_x), fr.half_y

    return box_frame


def box_reach_func(scalar):
    """``box_reach(params, sphere_count, w, s)``: [m] how far a box's core reaches below its centre."""
    return _box_reach_func(scalar)


@functools.cache
def _box_reach_func(scalar):
    R = roles(scalar)
    box_frame = box_frame_func(scalar)

    @wp.func(inline=True)
    def box_reach(params: R.Params, sphere_count: int, w: int, s: int):
        u, v, reach = box_frame(params, sphere_count, w, s)
        return reach

    return box_reach


@functools.cache
def box_funcs(scalar, tol: float):
    """The point of a core box (centre c, unit axes u, v, w, half extents h >= 0) that counts for each kind of
    contact feature (docs/model.md §5.11b): a rounded box is the union of the spheres of its radius centred in the
    core box, and against one feature the sphere that counts is the one centred at the core point these return.
    ``tol`` [m]: the tolerance of the prism and box tests and of ties (the coincidence tolerance of §11). A core of
    size 0 returns c itself, so the sphere is the special case (bitwise)."""
    _, vec3 = types(scalar)
    zero = scalar(0.0)
    one = scalar(1.0)
    eps = scalar(tol)
    # golden-section and bisection steps: the interval shrinks to ~1e-12 (float64) or ~1e-6 (float32) of the edge
    golden_steps = 58 if scalar == wp.float64 else 30
    bisect_steps = 40 if scalar == wp.float64 else 20

    @wp.func(inline=True)
    def closest_to_point(c: vec3, u: vec3, v: vec3, w: vec3, h: vec3, x: vec3):
        """The point of the core box nearest x (a vertex contact)."""
        d = x - c
        return (c + wp.clamp(wp.dot(d, u), -h[0], h[0]) * u + wp.clamp(wp.dot(d, v), -h[1], h[1]) * v
                + wp.clamp(wp.dot(d, w), -h[2], h[2]) * w)

    @wp.func
    def seg_gap(c: vec3, u: vec3, v: vec3, w: vec3, h: vec3, a: vec3, d: vec3, t: scalar):
        """|q - box| for the point q = a + t d."""
        q = a + t * d
        return wp.length(q - closest_to_point(c, u, v, w, h, q))

    @wp.func
    def level_crossing(c: vec3, u: vec3, v: vec3, w: vec3, h: vec3, a: vec3, d: vec3, t_out: scalar, t_in: scalar,
                       level: scalar):
        """Bisection between t_out (gap above ``level``) and t_in (at or below): the t where the gap crosses it."""
        x_out = scalar(t_out)
        x_in = scalar(t_in)
        for _ in range(bisect_steps):
            mid = scalar(0.5) * (x_out + x_in)
            if seg_gap(c, u, v, w, h, a, d, mid) <= level:
                x_in = mid
            else:
                x_out = mid
        return x_in

    @wp.func
    def closest_to_segment(c: vec3, u: vec3, v: vec3, w: vec3, h: vec3, a: vec3, b: vec3):
        """The core box's point nearest the segment [a, b] (an edge contact): the box point nearest the middle of
        the segment's points within ``tol`` of the least distance g* (so that a box face or edge parallel to the
        segment presses at the middle of the overlap). The distance g(t) from a + t (b - a) to the box is convex:
        g* by golden-section search (and the two ends), the interval's ends by bisection."""
        d = b - a
        ratio = scalar(0.6180339887498949)
        lo = scalar(0.0)
        hi = scalar(1.0)
        t1 = hi - ratio * (hi - lo)
        t2 = lo + ratio * (hi - lo)
        g1 = seg_gap(c, u, v, w, h, a, d, t1)
        g2 = seg_gap(c, u, v, w, h, a, d, t2)
        for _ in range(golden_steps):
            if g1 <= g2:
                hi = t2
                t2 = t1
                g2 = g1
                t1 = hi - ratio * (hi - lo)
                g1 = seg_gap(c, u, v, w, h, a, d, t1)
            else:
                lo = t1
                t1 = t2
                g1 = g2
                t2 = lo + ratio * (hi - lo)
                g2 = seg_gap(c, u, v, w, h, a, d, t2)
        ts = scalar(0.5) * (lo + hi)
        gs = seg_gap(c, u, v, w, h, a, d, ts)
        g_a = seg_gap(c, u, v, w, h, a, d, zero)
        g_b = seg_gap(c, u, v, w, h, a, d, one)
        if g_a < gs:
            ts = zero
            gs = g_a
        if g_b < gs:
            ts = one
            gs = g_b
        level = gs + eps
        t_lo = zero
        if g_a > level:  # the first t in [0, ts] with g <= level
            t_lo = level_crossing(c, u, v, w, h, a, d, zero, ts, level)
        t_hi = one
        if g_b > level:  # the last t in [ts, 1] with g <= level
            t_hi = level_crossing(c, u, v, w, h, a, d, one, ts, level)
        return closest_to_point(c, u, v, w, h, a + (scalar(0.5) * (t_lo + t_hi)) * d)

    @wp.func(inline=True)
    def sign_of(bit: int):
        return scalar(float(2 * bit - 1))

    @wp.func(inline=True)
    def to_local(c: vec3, u: vec3, v: vec3, w: vec3, x: vec3):
        """x in the box's frame (origin c, axes u, v, w)."""
        d = x - c
        return vec3(wp.dot(d, u), wp.dot(d, v), wp.dot(d, w))

    @wp.func(inline=True)
    def to_world(c: vec3, u: vec3, v: vec3, w: vec3, q: vec3):
        """A point q of the box's frame in world space (c itself for q = 0, bitwise)."""
        return c + (q[0] * u + q[1] * v + q[2] * w)

    @wp.func(inline=True)
    def in_prism(p: vec3, y0: vec3, y1: vec3, y2: vec3, m0: vec3, m1: vec3, m2: vec3):
        return wp.dot(p - y0, m0) >= -eps and wp.dot(p - y1, m1) >= -eps and wp.dot(p - y2, m2) >= -eps

    @wp.func
    def face_candidate(k: int, h: vec3, y0: vec3, y1: vec3, y2: vec3, n: vec3, m0: vec3, m1: vec3, m2: vec3):
        """(ok, point): vertex candidate k of the polytope core box ∩ prism of triangle (y0, y1, y2), all in the
        box's frame (the box is [-h, h]; n the triangle's unit normal, m_i the unit inward normals of its sides
        (y_i, y_i+1)): k < 8 a box corner inside the prism; k < 44 a box edge cut by a side plane (inside the
        prism); else a vertical edge of the prism (y_i + lambda n) cut by a box face (inside the box)."""
        ok = False
        pt = vec3(zero)
        if k < 8:
            pt = vec3(sign_of(k % 2) * h[0], sign_of((k // 2) % 2) * h[1], sign_of(k // 4) * h[2])
            ok = in_prism(pt, y0, y1, y2, m0, m1, m2)
        elif k < 44:
            j = k - 8
            e = j // 3
            side = j % 3
            i = e // 4  # the edge runs along axis i; the other two axes' signs from e % 4
            sa = sign_of(e % 2)
            sb = sign_of((e // 2) % 2)
            end_a = vec3(-h[0], sa * h[1], sb * h[2])
            end_b = vec3(h[0], sa * h[1], sb * h[2])
            if i == 1:
                end_a = vec3(sa * h[0], -h[1], sb * h[2])
                end_b = vec3(sa * h[0], h[1], sb * h[2])
            if i == 2:
                end_a = vec3(sa * h[0], sb * h[1], -h[2])
                end_b = vec3(sa * h[0], sb * h[1], h[2])
            ys = y0
            ms = m0
            if side == 1:
                ys = y1
                ms = m1
            if side == 2:
                ys = y2
                ms = m2
            ga = wp.dot(end_a - ys, ms)
            gb = wp.dot(end_b - ys, ms)
            if (ga < zero) != (gb < zero):
                pt = end_a + (ga / (ga - gb)) * (end_b - end_a)
                ok = in_prism(pt, y0, y1, y2, m0, m1, m2)
        else:
            j = k - 44
            vert = j // 6
            f = j % 6
            i = f // 2
            yk = y0
            if vert == 1:
                yk = y1
            if vert == 2:
                yk = y2
            if n[i] != zero:
                pt = yk + ((sign_of(f % 2) * h[i] - yk[i]) / n[i]) * n
                ok = (wp.abs(pt[0]) <= h[0] + eps and wp.abs(pt[1]) <= h[1] + eps
                      and wp.abs(pt[2]) <= h[2] + eps)
        return ok, pt

    @wp.func(inline=True)
    def side_normals(x0: vec3, x1: vec3, x2: vec3, n: vec3):
        return (wp.normalize(wp.cross(n, x1 - x0)), wp.normalize(wp.cross(n, x2 - x1)),
                wp.normalize(wp.cross(n, x0 - x2)))

    @wp.func
    def deepest_over_face(c: vec3, u: vec3, v: vec3, w: vec3, h: vec3, x0: vec3, x1: vec3, x2: vec3):
        """The core point over triangle (x0, x1, x2) nearest its plane on the outer side (an untextured face
        contact): the least (p - x0) . n over the polytope core box ∩ prism, an exact LP by its vertex candidates
        (in the box's frame); of the candidates within ``tol`` of the least, their mean (a face of the box parallel
        to the triangle presses at the middle of its part over it). Where the polytope crosses the plane, that
        mean's plane point moved ``tol`` out. Where the prism misses the box, c (whose face test then fails)."""
        y0 = to_local(c, u, v, w, x0)
        y1 = to_local(c, u, v, w, x1)
        y2 = to_local(c, u, v, w, x2)
        n = wp.normalize(wp.cross(y1 - y0, y2 - y0))
        m0, m1, m2 = side_normals(y0, y1, y2, n)
        least = scalar(1.0e30)
        most = scalar(-1.0e30)
        for k in range(BOX_FACE_CANDIDATES):
            ok, pt = face_candidate(k, h, y0, y1, y2, n, m0, m1, m2)
            if ok:
                dist = wp.dot(pt - y0, n)
                least = wp.min(least, dist)
                most = wp.max(most, dist)
        q = vec3(zero)
        if least < scalar(1.0e30):
            offset = vec3(scalar(0.0))
            count = scalar(0.0)
            for k in range(BOX_FACE_CANDIDATES):
                ok, pt = face_candidate(k, h, y0, y1, y2, n, m0, m1, m2)
                if ok and wp.dot(pt - y0, n) <= least + eps:
                    offset = offset + pt
                    count = count + one
            q = offset / count
            if least <= zero and most > zero:  # the core crosses the plane: just outside it, over the deepest part
                q = q + (eps - wp.dot(q - y0, n)) * n
        return to_world(c, u, v, w, q)

    return SimpleNamespace(closest_to_point=closest_to_point, closest_to_segment=closest_to_segment,
                           face_candidate=face_candidate, side_normals=side_normals, to_local=to_local,
                           to_world=to_world, deepest_over_face=deepest_over_face)


@functools.cache
def contact_funcs(scalar, textured: bool, bary_tol: float):
    """Shared pieces of the face contact: the candidate test and the texture-lowered contact point."""
    vec2, vec3 = types(scalar)
    h = helpers(scalar)
    plane_barycentric, sample_bilinear = h.plane_barycentric, h.sample_bilinear

    @wp.func(inline=True)
    def face_candidate(
        p: vec3,
        x0: vec3,
        x1: vec3,
        x2: vec3,
        uv0: vec2,
        uv1: vec2,
        uv2: vec2,
        tex_on: bool,
        height_scale: scalar,
        height_map: wp.array2d(dtype=scalar),
    ):
        """Plane point c, weights b, outward unit normal n, uv, lowering delta; ok = a face contact."""
        n = wp.normalize(wp.cross(x1 - x0, x2 - x0))
        dist = wp.dot(p - x0, n)
        c = p - dist * n
        b = plane_barycentric(c, x0, x1, x2)
        tol = scalar(-bary_tol)
        uv = uv0 * b[0] + uv1 * b[1] + uv2 * b[2]
        delta = scalar(0.0)
        inside = b[0] >= tol and b[1] >= tol and b[2] >= tol
        if wp.static(textured):
            if inside and tex_on and height_scale > scalar(0.0):
                delta = height_scale * (scalar(255.0) - sample_bilinear(height_map, uv)) / scalar(255.0)
        # outer side of the lowered surface: (p - c') . n = dist + delta > 0
        ok = inside and dist + delta > scalar(0.0)
        return ok, c, b, n, uv, delta

    @wp.func(inline=True)
    def mapped_normal(normal_map: wp.array2d(dtype=vec3), uv: vec2, x0: vec3, x1: vec3, x2: vec3, uv0: vec2,
                      uv1: vec2, uv2: vec2, n: vec3):
        """The normal-mapped contact normal at uv in triangle (x0, x1, x2)'s tangent frame (MODEL.md §5 step 4),
        orthonormalised against the unit normal n (n where the map's texel is (128, 128, 128))."""
        nc = n
        rgb = sample_bilinear(normal_map, uv)
        nt = (rgb - vec3(scalar(128.0))) / scalar(127.0)
        if wp.length(nt) > scalar(0.0):
            nt = wp.normalize(nt)
            edge_p = x1 - x0
            edge_q = x2 - x0
            s1 = uv1[0] - uv0[0]
            t1 = uv1[1] - uv0[1]
            s2 = uv2[0] - uv0[0]
            t2 = uv2[1] - uv0[1]
            inv_det = scalar(1.0) / (s1 * t2 - s2 * t1)
            tangent = (t2 * edge_p - t1 * edge_q) * inv_det
            bitangent_raw = (-s2 * edge_p + s1 * edge_q) * inv_det
            tangent = wp.normalize(tangent - wp.dot(tangent, n) * n)
            nxt = wp.cross(n, tangent)
            bitangent = wp.sign(wp.dot(nxt, bitangent_raw)) * nxt
            nc = wp.normalize(nt[0] * tangent + nt[1] * bitangent + nt[2] * n)
        return nc

    return SimpleNamespace(face_candidate=face_candidate, mapped_normal=mapped_normal)


def contact_tolerances(scalar) -> tuple[float, float]:
    """(barycentric, coincident-contact) tolerances of docs/model.md §11: float64 1e-9 / 1e-9 m; float32 1e-6
    (a face's own rounding) / 1e-5 m (the rounding of two triangles' plane points)."""
    return (1e-9, 1e-9) if scalar == wp.float64 else (1e-6, 1e-5)


def face_contact_kernel(features, *, watchdog: bool):
    """The face-contact kernel of a feature set: one thread per (world, sphere, surface triangle)."""
    bary_tol, coincide_tol = contact_tolerances(features.scalar)
    return _face_contact_kernel(features.scalar, features.textured, bary_tol, coincide_tol, watchdog,
                                features.hunt_crossley, features.nearest, features.capsules, features.boxes,
                                features.fracture, features.fracture and features.cut_textured)


def feature_contact_kernels(features, *, watchdog: bool):
    """The edge- and vertex-contact kernels of a feature set: one thread per (world, sphere, feature)."""
    return _feature_contact_kernels(features.scalar, contact_tolerances(features.scalar)[0], watchdog,
                                    features.feature_test == "pseudo_normal", features.hunt_crossley,
                                    features.nearest, features.capsules, features.boxes, features.fracture)


@functools.cache
def _face_contact_kernel(scalar, textured: bool, bary_tol: float, coincide_tol: float, watchdog: bool,
                         hunt_crossley: bool = False, nearest: bool = False, capsules: bool = False,
                         boxes: bool = False, fracture: bool = False, cut_textured: bool = False):
    """Build the face-contact kernel; ``textured`` compiles the height/normal-map lookups in, ``hunt_crossley``
    the damping ramp of docs/model.md §5.8, ``nearest`` the inside gate of textured_contact = "nearest"
    (docs/model.md §5.7: a textured face contact from behind its plane needs the centre inside)."""
    guarded = watchdog  # the static flag: kernel arguments named watchdog are the Watchdog struct
    vec2, vec3 = types(scalar)
    h = helpers(scalar)
    R = roles(scalar)
    world_of, sphere_of = h.world_of, h.sphere_of
    bad_vec, record_failure = h.bad_vec, h.record_failure
    tex = contact_funcs(scalar, textured, bary_tol)
    face_candidate, mapped_normal = tex.face_candidate, tex.mapped_normal
    push_sphere = push_func(scalar, hunt_crossley)
    capsule = capsule_funcs(scalar, coincide_tol)
    deepest_over_face, clip_over_face = capsule.deepest_over_face, capsule.clip_over_face
    capsule_ends = capsule_ends_func(scalar)
    box = box_funcs(scalar, coincide_tol)
    box_frame = box_frame_func(scalar)
    # the active surface (docs/cutting.md §4); cut_textured: the cut faces' own maps (else never picked: no registers
    # spent on choosing between two images)
    cut = active_funcs(scalar, cut_textured) if fracture else None

    @wp.func(inline=True)
    def textured_phi(p: vec3, x0: vec3, x1: vec3, x2: vec3, uv0: vec2, uv1: vec2, uv2: vec2, radius: scalar,
                     world: R.WorldParams, surface: R.Surface):
        """The penetration of the textured face contact of a sphere centred at p (very negative: none)."""
        ok, c, b, n, uv, delta = face_candidate(p, x0, x1, x2, uv0, uv1, uv2, True, world.height_scale,
                                                surface.height_map)
        phi = scalar(-1.0e30)
        if ok:
            nc = n
            if world.normal_on > scalar(0.0):
                nc = mapped_normal(surface.normal_map, uv, x0, x1, x2, uv0, uv1, uv2, n)
            phi = radius - wp.dot(p - (c - delta * n), nc)
        return phi

    @wp.func(inline=True)
    def capsule_face_point(a: vec3, b: vec3, t: int, x0: vec3, x1: vec3, x2: vec3, tex_on: bool, radius: scalar,
                           world: R.WorldParams, surface: R.Surface):
        """The centre of the capsule's sphere that counts against face t (docs/model.md §5.11): untextured, the
        clipped segment's point nearest the plane; textured, the clipped end of the larger penetration."""
        p = a
        if wp.static(textured) and tex_on:
            ok, pa, pb = clip_over_face(a, b, x0, x1, x2)
            if ok:
                p = pa
                uv0 = surface.tri_uv[t, 0]
                uv1 = surface.tri_uv[t, 1]
                uv2 = surface.tri_uv[t, 2]
                if (textured_phi(pb, x0, x1, x2, uv0, uv1, uv2, radius, world, surface)
                        > textured_phi(pa, x0, x1, x2, uv0, uv1, uv2, radius, world, surface)):
                    p = pb
        else:
            p = deepest_over_face(a, b, x0, x1, x2)
        return p

    @wp.func
    def textured_phi_call(p: vec3, x0: vec3, x1: vec3, x2: vec3, uv0: vec2, uv1: vec2, uv2: vec2, radius: scalar,
                          world: R.WorldParams, surface: R.Surface):
        """textured_phi as a function of its own (an inline one's constants cannot change inside a loop)."""
        return textured_phi(p, x0, x1, x2, uv0, uv1, uv2, radius, world, surface)

    @wp.func
    def box_face_point(c: vec3, u: vec3, v: vec3, w: vec3, h: vec3, t: int, x0: vec3, x1: vec3, x2: vec3,
                       tex_on: bool, radius: scalar, world: R.WorldParams, surface: R.Surface):
        """The centre of the box's sphere that counts against face t (docs/model.md §5.11b): untextured, the core
        point of box ∩ prism nearest the plane; textured, of the polytope's vertex candidates the one of the
        largest textured penetration (the mean of those within the tolerance of it)."""
        p = c
        if wp.static(textured) and tex_on:  # in the box's frame (the textured penetration is rotation-invariant)
            y0 = box.to_local(c, u, v, w, x0)
            y1 = box.to_local(c, u, v, w, x1)
            y2 = box.to_local(c, u, v, w, x2)
            n = wp.normalize(wp.cross(y1 - y0, y2 - y0))
            m0, m1, m2 = box.side_normals(y0, y1, y2, n)
            uv0 = surface.tri_uv[t, 0]
            uv1 = surface.tri_uv[t, 1]
            uv2 = surface.tri_uv[t, 2]
            best = scalar(-1.0e30)
            q = vec3(scalar(0.0))
            found = bool(False)  # noqa: UP018 (a Warp loop variable needs its type)
            for k in range(BOX_FACE_CANDIDATES):
                ok, pt = box.face_candidate(k, h, y0, y1, y2, n, m0, m1, m2)
                if ok:
                    if not found:
                        q = pt
                        found = True
                    best = wp.max(best, textured_phi_call(pt, y0, y1, y2, uv0, uv1, uv2, radius, world, surface))
            if best > scalar(-1.0e30):
                offset = vec3(scalar(0.0))
                count = scalar(0.0)
                for k in range(BOX_FACE_CANDIDATES):
                    ok, pt = box.face_candidate(k, h, y0, y1, y2, n, m0, m1, m2)
                    if ok:
                        if (textured_phi_call(pt, y0, y1, y2, uv0, uv1, uv2, radius, world, surface)
                                >= best - scalar(coincide_tol)):
                            offset = offset + pt
                            count = count + scalar(1.0)
                q = offset / count
            p = box.to_world(c, u, v, w, q)
        else:
            p = box.deepest_over_face(c, u, v, w, h, x0, x1, x2)
        return p

    @wp.func(inline=True)
    def textured_phi_active(p: vec3, x0: vec3, x1: vec3, x2: vec3, uv0: vec2, uv1: vec2, uv2: vec2, radius: scalar,
                            height_scale: scalar, normal_on: scalar, cut_tex: bool, surface: R.Surface):
        """textured_phi on the active surface: a cut face's own maps and scale where it carries the cut texture."""
        ok, c, b, n, uv, delta = face_candidate(p, x0, x1, x2, uv0, uv1, uv2, True, height_scale,
                                                cut.maps_height(surface, cut_tex))
        phi = scalar(-1.0e30)
        if ok:
            nc = n
            if normal_on > scalar(0.0):
                nc = mapped_normal(cut.maps_normal(surface, cut_tex), uv, x0, x1, x2, uv0, uv1, uv2, n)
            phi = radius - wp.dot(p - (c - delta * n), nc)
        return phi

    @wp.func(inline=True)
    def capsule_face_point_active(a: vec3, b: vec3, w: int, t: int, x0: vec3, x1: vec3, x2: vec3, tex_on: bool,
                                  radius: scalar, height_scale: scalar, normal_on: scalar, surface: R.Surface):
        """capsule_face_point on the active surface (face t wound by its side in world w)."""
        p = a
        if wp.static(textured) and tex_on:
            ok, pa, pb = clip_over_face(a, b, x0, x1, x2)
            if ok:
                p = pa
                uv0, uv1, uv2 = cut.uvs(surface, w, t)
                cut_tex = surface.tri_textured[t] == 2
                if (textured_phi_active(pb, x0, x1, x2, uv0, uv1, uv2, radius, height_scale, normal_on, cut_tex,
                                        surface)
                        > textured_phi_active(pa, x0, x1, x2, uv0, uv1, uv2, radius, height_scale, normal_on,
                                              cut_tex, surface)):
                    p = pb
        else:
            p = deepest_over_face(a, b, x0, x1, x2)
        return p

    @wp.func(inline=True)
    def coincides_active(w: int, p: vec3, c: vec3, end_a: vec3, end_b: vec3, o: int, radius: scalar,
                         world: R.WorldParams, surface: R.Surface, obj: R.ObjectState):
        """Active face o has a face contact whose plane point is c (within the tolerance)."""
        y0, y1, y2 = cut.points(surface, obj, w, o)
        tex_o = surface.tri_textured[o] != 0
        hs = world.height_scale
        no = world.normal_on
        cut_o = False
        if wp.static(cut_textured):
            cut_o = surface.tri_textured[o] == 2
            if cut_o:
                hs = surface.cut_height_scale
                no = surface.cut_normal_on
        p_o = p
        if wp.static(capsules):
            p_o = capsule_face_point_active(end_a, end_b, w, o, y0, y1, y2, tex_o, radius, hs, no, surface)
        u0, u1, u2 = cut.uvs(surface, w, o)
        ok_o, c_o, b_o, n_o, uv_o, delta_o = face_candidate(p_o, y0, y1, y2, u0, u1, u2, tex_o, hs,
                                                            cut.maps_height(surface, cut_o))
        return ok_o and wp.length(c_o - c) <= scalar(coincide_tol)

    @wp.func(inline=True)
    def one_contact_active(w: int, p: vec3, c: vec3, end_a: vec3, end_b: vec3, t: int, i0: int, i1: int, i2: int,
                           radius: scalar, world: R.WorldParams, surface: R.Surface, obj: R.ObjectState):
        """The coincidence rule on the active surface: False where an active lower-index face sharing a point with
        face t (corners i0, i1, i2; the faces around each from the points' CSR, a face sharing an edge met twice) has
        a face contact whose plane point is c (within the tolerance): one contact, the lower index's."""
        unique = bool(True)  # noqa: UP018 (a Warp loop variable needs its type)
        for corner in range(3):
            v = i0
            if corner == 1:
                v = i1
            if corner == 2:
                v = i2
            for k in range(surface.svert_offsets[v], surface.svert_offsets[v + 1]):
                o = surface.svert_tris[k]
                if o < t and unique and surface.face_side[w, o] != 0:
                    unique = not coincides_active(w, p, c, end_a, end_b, o, radius, world, surface, obj)
        return unique

    @wp.func(inline=True)
    def face_contacts_element(w: int, s: int, t: int, elements: R.Elements, surface: R.Surface, params: R.Params,
                              obj: R.ObjectState, bodies: R.Bodies, watchdog: R.Watchdog):
        """Sphere s of world w against surface triangle t (docs/model.md §5): a face contact, textured where the
        face carries the texture; its force to the sphere, the reaction to the triangle's points by weight."""
        sphere_count = bodies.sphere_q.shape[1]
        sp = sphere_of(params, sphere_count, w, s)
        radius = sp.radius
        p = bodies.sphere_q[w, s]
        if wp.static(fracture):  # a declared tet face: on the active surface, wound by its side (docs/cutting.md)
            if surface.face_side[w, t] == 0:
                return
            i0, i1, i2 = cut.corners(surface, w, t)
        else:
            i0 = elements.tri_indices[t, 0]
            i1 = elements.tri_indices[t, 1]
            i2 = elements.tri_indices[t, 2]
        x0 = obj.particle_q[w, i0]
        x1 = obj.particle_q[w, i1]
        x2 = obj.particle_q[w, i2]
        world = world_of(params, w)
        height_scale = world.height_scale
        tex_on = surface.tri_textured[t] != 0
        if wp.static(fracture):
            normal_on = world.normal_on
            cut_tex = False
            if wp.static(cut_textured):  # a cut face with the cut texture: its own maps and scale
                cut_tex = surface.tri_textured[t] == 2
                if cut_tex:
                    height_scale = surface.cut_height_scale
                    normal_on = surface.cut_normal_on
        end_a = p
        end_b = p
        if wp.static(capsules):  # the capsule's sphere that counts against this face (docs/model.md §5.11)
            end_a, end_b = capsule_ends(sp, p)
            if wp.static(fracture):
                p = capsule_face_point_active(end_a, end_b, w, t, x0, x1, x2, tex_on, radius, height_scale,
                                              normal_on, surface)
            else:
                p = capsule_face_point(end_a, end_b, t, x0, x1, x2, tex_on, radius, world, surface)
        if wp.static(boxes):  # the box's sphere that counts against this face (docs/model.md §5.11b)
            box_u, box_v, box_reach = box_frame(params, sphere_count, w, s)
            box_w = wp.cross(box_u, box_v)
            box_h = vec3(sp.half_x, sp.half_y, sp.half_z)
            box_c = p
            # no core point within r (+ h_max, textured) of the triangle: |c - x0| <= |h| + r + h_max + max side
            bound = wp.length(box_h) + radius + wp.sqrt(wp.max(wp.length_sq(x1 - x0), wp.length_sq(x2 - x0)))
            if wp.static(textured):
                if tex_on:
                    bound = bound + height_scale
            if wp.length_sq(box_c - x0) > bound * bound:
                return
            p = box_face_point(box_c, box_u, box_v, box_w, box_h, t, x0, x1, x2, tex_on, radius, world, surface)
        reach = scalar(0.0)
        if wp.static(textured):
            if tex_on:
                reach = height_scale
        # cheapest rejection, no square root: an untextured contact needs |p - c| < r with c in the triangle,
        # so |p - x0| <= r + max |x_k - x0| and |p - x0|^2 <= 2 r^2 + 2 max |x_k - x0|^2
        if not (wp.static(textured) and tex_on):
            d0 = p - x0
            e1 = x1 - x0
            e2 = x2 - x0
            if wp.dot(d0, d0) > scalar(2.0) * (radius * radius + wp.max(wp.dot(e1, e1), wp.dot(e2, e2))):
                return
        # then: farther than r above the plane, or deeper than h_max below
        n_quick = wp.normalize(wp.cross(x1 - x0, x2 - x0))
        dist_quick = wp.dot(p - x0, n_quick)
        if dist_quick <= -reach:
            return
        if dist_quick >= radius and not (wp.static(textured) and tex_on):
            return
        if wp.static(fracture):
            uv0, uv1, uv2 = cut.uvs(surface, w, t)
            ok, c, b, n, uv, delta = face_candidate(p, x0, x1, x2, uv0, uv1, uv2, tex_on, height_scale,
                                                    cut.maps_height(surface, cut_tex))
            if not ok:
                return
            if not one_contact_active(w, p, c, end_a, end_b, t, i0, i1, i2, radius, world, surface, obj):
                return
        else:
            uv0 = surface.tri_uv[t, 0]
            uv1 = surface.tri_uv[t, 1]
            uv2 = surface.tri_uv[t, 2]
            ok, c, b, n, uv, delta = face_candidate(p, x0, x1, x2, uv0, uv1, uv2, tex_on, height_scale,
                                                    surface.height_map)
            if not ok:
                return
        # a contact point shared with a lower-index triangle (flat face, centre over a shared edge) is one contact
        for k in range(surface.tri_nbr_offsets[t], surface.tri_nbr_offsets[t + 1]):
            if wp.static(fracture):
                break  # one_contact_active above
            o = surface.tri_nbr[k]
            y0 = obj.particle_q[w, elements.tri_indices[o, 0]]
            y1 = obj.particle_q[w, elements.tri_indices[o, 1]]
            y2 = obj.particle_q[w, elements.tri_indices[o, 2]]
            p_o = p
            if wp.static(capsules):
                p_o = capsule_face_point(end_a, end_b, o, y0, y1, y2, surface.tri_textured[o] != 0, radius, world,
                                         surface)
            if wp.static(boxes):
                p_o = box_face_point(box_c, box_u, box_v, box_w, box_h, o, y0, y1, y2, surface.tri_textured[o] != 0,
                                     radius, world, surface)
            ok_o, c_o, b_o, n_o, uv_o, delta_o = face_candidate(
                p_o,
                y0,
                y1,
                y2,
                surface.tri_uv[o, 0],
                surface.tri_uv[o, 1],
                surface.tri_uv[o, 2],
                surface.tri_textured[o] != 0,
                height_scale,
                surface.height_map,
            )
            if ok_o and wp.length(c_o - c) <= scalar(coincide_tol):
                return
        if wp.static(nearest):
            # from behind a textured plane only where the centre is inside the object (docs/model.md §5.7)
            if tex_on and dist_quick < scalar(0.0) and bodies.sphere_inside[w, s] == 0:
                return
        c_low = c - delta * n
        nc = n
        if wp.static(textured):
            if wp.static(fracture):
                if tex_on and normal_on > scalar(0.0):
                    nc = mapped_normal(cut.maps_normal(surface, cut_tex), uv, x0, x1, x2, uv0, uv1, uv2, n)
            else:
                if tex_on and world.normal_on > scalar(0.0):
                    nc = mapped_normal(surface.normal_map, uv, x0, x1, x2, uv0, uv1, uv2, n)
        phi = radius - wp.dot(p - c_low, nc)
        if phi <= scalar(0.0):
            return
        vc = obj.particle_qd[w, i0] * b[0] + obj.particle_qd[w, i1] * b[1] + obj.particle_qd[w, i2] * b[2]
        force = push_sphere(w, s, phi, vc, nc, world, bodies)
        if wp.static(guarded):
            if bad_vec(force, watchdog.force_limit):
                record_failure(watchdog, w, FAIL_CONTACT)
        wp.atomic_sub(obj.particle_f, w, i0, force * b[0])
        wp.atomic_sub(obj.particle_f, w, i1, force * b[1])
        wp.atomic_sub(obj.particle_f, w, i2, force * b[2])

    @wp.kernel(module="unique", enable_backward=False)
    def face_contacts(elements: R.Elements, surface: R.Surface, params: R.Params, obj: R.ObjectState,
                      bodies: R.Bodies, watchdog: R.Watchdog):
        w, s, t = wp.tid()
        face_contacts_element(w, s, t, elements, surface, params, obj, bodies, watchdog)

    face_contacts.element = face_contacts_element
    return face_contacts


@functools.cache
def _feature_contact_kernels(scalar, bary_tol: float, watchdog: bool, pseudo_normal: bool,
                             hunt_crossley: bool = False, nearest: bool = False, capsules: bool = False,
                             boxes: bool = False, fracture: bool = False):
    """Edge and vertex contacts, each computed once per feature. ``pseudo_normal``: the outer-side test by the
    feature's angle-weighted pseudo-normal (docs/model.md §5.6, the default), else the ``every_face`` rule (the
    centre on the outer side of every triangle around the feature). ``nearest``: a textured feature (every
    triangle around it textured) gives the textured feature contact of docs/model.md §5.7 instead, on either
    side of the surface (docs/contact.md §2 rule 4)."""
    guarded = watchdog  # the static flag: kernel arguments named watchdog are the Watchdog struct
    vec2, vec3 = types(scalar)
    h = helpers(scalar)
    R = roles(scalar)
    world_of, sphere_of = h.world_of, h.sphere_of
    plane_barycentric, closest_point_region = h.plane_barycentric, h.closest_point_region
    bad_vec, record_failure, unit, triangle = h.bad_vec, h.record_failure, h.unit, h.triangle
    sample_bilinear = h.sample_bilinear
    push_sphere = push_func(scalar, hunt_crossley)
    mapped_normal = contact_funcs(scalar, True, bary_tol).mapped_normal
    pseudo_always = pseudo_normal or nearest  # a textured feature needs its pseudo-normal under either test
    capsule = capsule_funcs(scalar, 0.0)
    closest_to_point, closest_to_segment = capsule.closest_to_point, capsule.closest_to_segment
    capsule_ends = capsule_ends_func(scalar)
    box = box_funcs(scalar, contact_tolerances(scalar)[1])
    box_frame = box_frame_func(scalar)
    # the active surface (docs/cutting.md §4): every lattice edge and point, over the active declared faces
    cut = active_funcs(scalar) if fracture else None

    @wp.func(inline=True)
    def counts_as_face(p: vec3, x0: vec3, x1: vec3, x2: vec3):
        b = plane_barycentric(p, x0, x1, x2)
        tol = scalar(-bary_tol)
        return b[0] >= tol and b[1] >= tol and b[2] >= tol

    @wp.func(inline=True)
    def edge_region_of(tri: int, tri_indices: wp.array2d(dtype=wp.int32), i: int, j: int, region: int):
        # region 4 = edge (v0, v1), 5 = (v1, v2), 6 = (v2, v0) -> is it the surface edge {i, j}?
        return side_is_edge(tri_indices[tri, 0], tri_indices[tri, 1], tri_indices[tri, 2], i, j, region)

    @wp.func(inline=True)
    def corner_uv(tri: int, v: int, elements: R.Elements, surface: R.Surface):
        """The texture coordinates of point v in triangle tri."""
        uv = surface.tri_uv[tri, 0]
        if elements.tri_indices[tri, 1] == v:
            uv = surface.tri_uv[tri, 1]
        if elements.tri_indices[tri, 2] == v:
            uv = surface.tri_uv[tri, 2]
        return uv

    @wp.func(inline=True)
    def apply_contact(w: int, s: int, p: vec3, q: vec3, vq: vec3, radius: scalar, world: R.WorldParams,
                      bodies: R.Bodies):
        """The untextured contact of sphere s with the feature point q (velocity vq): its force on the sphere."""
        gap = p - q
        dist = wp.length(gap)
        phi = radius - dist
        force = vec3(scalar(0.0))
        if phi > scalar(0.0) and dist > scalar(0.0):
            force = push_sphere(w, s, phi, vq, gap / dist, world, bodies)
        return force

    @wp.func(inline=True)
    def apply_textured(w: int, s: int, p: vec3, q: vec3, vq: vec3, pseudo: vec3, tri_f: int, uv: vec2,
                       radius: scalar, world: R.WorldParams, elements: R.Elements, surface: R.Surface,
                       obj: R.ObjectState, bodies: R.Bodies):
        """The textured feature contact (docs/model.md §5.7, docs/contact.md §2 rule 4) of sphere s with the
        feature point q (velocity vq, pseudo-normal ``pseudo``, texture coordinates uv in its lowest-index
        triangle tri_f), in front of the surface or behind it: its force on the sphere."""
        gap = p - q
        d = wp.length(gap)
        base = wp.normalize(pseudo)  # the outward normal of the surface at q as seen from p
        signed = scalar(0.0)
        if d > scalar(0.0):
            sign = scalar(1.0)
            if wp.dot(gap, pseudo) < scalar(0.0):
                sign = scalar(-1.0)
            base = (sign / d) * gap
            signed = sign * d
        delta = scalar(0.0)
        if world.height_scale > scalar(0.0):
            delta = world.height_scale * (scalar(255.0) - sample_bilinear(surface.height_map, uv)) / scalar(255.0)
        force = vec3(scalar(0.0))
        # in front of the lowered surface; behind the un-lowered one only where the centre is inside the object
        if signed + delta > scalar(0.0) and (signed >= scalar(0.0) or bodies.sphere_inside[w, s] != 0):
            nc = base
            if world.normal_on > scalar(0.0):
                x0, x1, x2 = triangle(elements, obj, w, tri_f)
                nc = mapped_normal(surface.normal_map, uv, x0, x1, x2, surface.tri_uv[tri_f, 0],
                                   surface.tri_uv[tri_f, 1], surface.tri_uv[tri_f, 2], base)
            phi = radius - wp.dot(p - (q - delta * base), nc)
            if phi > scalar(0.0):
                force = push_sphere(w, s, phi, vq, nc, world, bodies)
        return force

    @wp.func(inline=True)
    def edge_contacts_element(w: int, s: int, e: int, elements: R.Elements, surface: R.Surface, params: R.Params,
                              obj: R.ObjectState, bodies: R.Bodies, watchdog: R.Watchdog):
        """Sphere s against surface edge e: a contact where both triangles' closest points lie inside the edge."""
        sphere_count = bodies.sphere_q.shape[1]
        sp = sphere_of(params, sphere_count, w, s)
        radius = sp.radius
        p = bodies.sphere_q[w, s]
        i = surface.sedge[e, 0]
        j = surface.sedge[e, 1]
        xi = obj.particle_q[w, i]
        xj = obj.particle_q[w, j]
        if wp.static(capsules):  # the capsule's sphere nearest this edge (docs/model.md §5.11)
            end_a, end_b = capsule_ends(sp, p)
            p = closest_to_segment(end_a, end_b, xi, xj)
        if wp.static(boxes):  # the box's sphere nearest this edge (docs/model.md §5.11b)
            box_u, box_v, box_reach = box_frame(params, sphere_count, w, s)
            box_h = vec3(sp.half_x, sp.half_y, sp.half_z)
            bound = wp.length(box_h) + radius + wp.length(xj - xi)  # no core point within r of the edge
            if wp.length_sq(p - xi) > bound * bound:
                return
            p = box.closest_to_segment(p, box_u, box_v, wp.cross(box_u, box_v), box_h, xi, xj)
        tex_feature = False
        reach = radius  # how far from the edge a contact can be: r, or 2 r + h_max for a textured edge
        if wp.static(nearest):
            tex_feature = (surface.tri_textured[surface.sedge_tris[e, 0]] != 0
                           and surface.tri_textured[surface.sedge_tris[e, 1]] != 0)
            if tex_feature:
                reach = scalar(2.0) * radius + world_of(params, w).height_scale
        seg = xj - xi
        seg_sq = wp.dot(seg, seg)
        di = p - xi
        if wp.dot(di, di) > scalar(2.0) * (reach * reach + seg_sq):
            return  # |p - q| < reach with q on the segment needs |p - xi| < reach + |seg|
        t_seg = wp.dot(di, seg) / seg_sq
        if t_seg <= scalar(0.0) or t_seg >= scalar(1.0):
            return
        q = xi + t_seg * seg
        if wp.length(p - q) >= reach:
            return
        if wp.static(fracture):  # an edge of the active surface: in exactly two active faces (else none)
            count, tri_a, tri_b = cut.edge_pair(surface, w, e)
            if count != 2:
                return
        pseudo = vec3(scalar(0.0))  # n_A + n_B, the edge's angle-weighted pseudo-normal (up to a factor pi)
        for side in range(2):
            if wp.static(fracture):
                tri = tri_a
                if side == 1:
                    tri = tri_b
                x0, x1, x2 = cut.points(surface, obj, w, tri)
            else:
                tri = surface.sedge_tris[e, side]
                x0, x1, x2 = triangle(elements, obj, w, tri)
            n = wp.cross(x1 - x0, x2 - x0)
            if wp.static(pseudo_always):
                pseudo = pseudo + unit(n)
            if wp.static(not pseudo_normal):  # every_face: (p - q) . n >= 0 for every triangle
                if not tex_feature and wp.dot(p - q, n) < scalar(0.0):
                    return
            if counts_as_face(p, x0, x1, x2):
                return
            b, region = closest_point_region(p, x0, x1, x2)
            if wp.static(fracture):
                if not cut.edge_region(surface, w, tri, i, j, region):
                    return
            else:
                if not edge_region_of(tri, elements.tri_indices, i, j, region):
                    return
        vq = obj.particle_qd[w, i] * (scalar(1.0) - t_seg) + obj.particle_qd[w, j] * t_seg
        force = vec3(scalar(0.0))
        if tex_feature:
            tri_f = surface.sedge_tris[e, 0]  # the lower index
            uv = (scalar(1.0) - t_seg) * corner_uv(tri_f, i, elements, surface) + t_seg * corner_uv(
                tri_f, j, elements, surface)
            force = apply_textured(w, s, p, q, vq, pseudo, tri_f, uv, radius, world_of(params, w), elements,
                                   surface, obj, bodies)
        else:
            if wp.static(pseudo_normal):
                if wp.dot(p - q, pseudo) <= scalar(0.0):
                    return  # inside by the pseudo-normal: a concave edge never pushes the sphere in
            force = apply_contact(w, s, p, q, vq, radius, world_of(params, w), bodies)
        if wp.static(guarded):
            if bad_vec(force, watchdog.force_limit):
                record_failure(watchdog, w, FAIL_CONTACT)
        wp.atomic_sub(obj.particle_f, w, i, force * (scalar(1.0) - t_seg))
        wp.atomic_sub(obj.particle_f, w, j, force * t_seg)

    @wp.kernel(module="unique", enable_backward=False)
    def edge_contacts(elements: R.Elements, surface: R.Surface, params: R.Params, obj: R.ObjectState,
                      bodies: R.Bodies, watchdog: R.Watchdog):
        w, s, e = wp.tid()
        edge_contacts_element(w, s, e, elements, surface, params, obj, bodies, watchdog)

    @wp.func(inline=True)
    def vertex_contacts_element(w: int, s: int, k: int, elements: R.Elements, surface: R.Surface,
                                params: R.Params, obj: R.ObjectState, bodies: R.Bodies, watchdog: R.Watchdog):
        """Sphere s against surface point k: a contact where every triangle around it has it as closest point."""
        sphere_count = bodies.sphere_q.shape[1]
        sp = sphere_of(params, sphere_count, w, s)
        radius = sp.radius
        p = bodies.sphere_q[w, s]
        v = surface.svert[k]
        xv = obj.particle_q[w, v]
        if wp.static(capsules):  # the capsule's sphere nearest this point (docs/model.md §5.11)
            end_a, end_b = capsule_ends(sp, p)
            p = closest_to_point(end_a, end_b, xv)
        if wp.static(boxes):  # the box's sphere nearest this point (docs/model.md §5.11b)
            box_u, box_v, box_reach = box_frame(params, sphere_count, w, s)
            p = box.closest_to_point(p, box_u, box_v, wp.cross(box_u, box_v), vec3(sp.half_x, sp.half_y, sp.half_z),
                                     xv)
        dv = p - xv
        tex_feature = False
        reach = radius
        if wp.static(nearest):
            untextured = int(0)  # noqa: UP018 (a Warp loop variable needs its type)
            for m in range(surface.svert_offsets[k], surface.svert_offsets[k + 1]):
                if surface.tri_textured[surface.svert_tris[m]] == 0:
                    untextured += 1
            tex_feature = untextured == 0
            if tex_feature:
                reach = scalar(2.0) * radius + world_of(params, w).height_scale
        if wp.dot(dv, dv) >= reach * reach:
            return
        pseudo = vec3(scalar(0.0))  # sum of alpha_k n_k, the vertex's angle-weighted pseudo-normal
        if wp.static(fracture):
            active = int(0)  # noqa: UP018 (a Warp loop variable needs its type)
        for m in range(surface.svert_offsets[k], surface.svert_offsets[k + 1]):
            tri = surface.svert_tris[m]
            if wp.static(fracture):  # the point's active faces only, wound by their side
                if surface.face_side[w, tri] == 0:
                    continue
                active += 1
                a_, b, c = cut.corners(surface, w, tri)
                x0, x1, x2 = cut.points(surface, obj, w, tri)
            else:
                b = elements.tri_indices[tri, 1]
                c = elements.tri_indices[tri, 2]
                x0, x1, x2 = triangle(elements, obj, w, tri)
            n = wp.cross(x1 - x0, x2 - x0)
            expected = 1
            e_a = x1 - x0  # the triangle's two edges leaving v
            e_b = x2 - x0
            if v == b:
                expected = 2
                e_a = x2 - x1
                e_b = x0 - x1
            if v == c:
                expected = 3
                e_a = x0 - x2
                e_b = x1 - x2
            if wp.static(pseudo_always):
                cos_angle = wp.dot(unit(e_a), unit(e_b))
                pseudo = pseudo + wp.acos(wp.clamp(cos_angle, scalar(-1.0), scalar(1.0))) * unit(n)
            if wp.static(not pseudo_normal):  # every_face: (p - q) . n >= 0 for every triangle
                if not tex_feature and wp.dot(p - xv, n) < scalar(0.0):
                    return
            if counts_as_face(p, x0, x1, x2):
                return
            bary, region = closest_point_region(p, x0, x1, x2)
            if region != expected:
                return
        if wp.static(fracture):
            if active == 0:
                return  # no point of the active surface
        force = vec3(scalar(0.0))
        if tex_feature:
            tri_f = surface.svert_tris[surface.svert_offsets[k]]  # the lowest index (each ring is sorted)
            force = apply_textured(w, s, p, xv, obj.particle_qd[w, v], pseudo, tri_f,
                                   corner_uv(tri_f, v, elements, surface), radius, world_of(params, w), elements,
                                   surface, obj, bodies)
        else:
            if wp.static(pseudo_normal):
                if wp.dot(p - xv, pseudo) <= scalar(0.0):
                    return  # inside by the pseudo-normal
            force = apply_contact(w, s, p, xv, obj.particle_qd[w, v], radius, world_of(params, w), bodies)
        if wp.static(guarded):
            if bad_vec(force, watchdog.force_limit):
                record_failure(watchdog, w, FAIL_CONTACT)
        wp.atomic_sub(obj.particle_f, w, v, force)

    @wp.kernel(module="unique", enable_backward=False)
    def vertex_contacts(elements: R.Elements, surface: R.Surface, params: R.Params, obj: R.ObjectState,
                        bodies: R.Bodies, watchdog: R.Watchdog):
        w, s, k = wp.tid()
        vertex_contacts_element(w, s, k, elements, surface, params, obj, bodies, watchdog)

    edge_contacts.element = edge_contacts_element
    vertex_contacts.element = vertex_contacts_element
    return edge_contacts, vertex_contacts


def nearest_kernels(features):
    """The nearest-triangle pass of ``textured_contact = "nearest"`` (docs/model.md §5.7, docs/contact.md §2
    rule 1), launched before the contacts: ``nearest_distance`` and ``nearest_triangle`` (a thread per (world,
    sphere, surface triangle): the least squared distance from the centre to a triangle, then the lowest
    triangle index that has it, by atomic minima), ``nearest_inside`` (a thread per (world, sphere): inside by
    that triangle's closest feature's pseudo-normal, and the minima reset for the next pass)."""
    return _nearest_kernels(features.scalar, contact_tolerances(features.scalar)[0])


@functools.cache
def closest_feature_func(scalar, bary_tol: float):
    """``closest_feature(p, t, w, elements, surface, obj)``: (q, b, axis) of surface triangle t in world w: its
    closest point q to p, q's weights b, and the outward axis of q's feature, by which p is inside where
    (p - q) . axis < 0: the face's normal where its face region contains p's plane point, else the edge's n_A + n_B
    or the point's angle-weighted pseudo-normal (docs/model.md §5.6, §5.7)."""
    _, vec3 = types(scalar)
    h = helpers(scalar)
    R = roles(scalar)
    plane_barycentric, closest_point_region = h.plane_barycentric, h.closest_point_region
    unit, triangle = h.unit, h.triangle

    @wp.func(inline=True)
    def closest_feature(p: vec3, t: int, w: int, elements: R.Elements, surface: R.Surface, obj: R.ObjectState):
        x0, x1, x2 = triangle(elements, obj, w, t)
        b, region = closest_point_region(p, x0, x1, x2)
        q = b[0] * x0 + b[1] * x1 + b[2] * x2
        axis = wp.cross(x1 - x0, x2 - x0)  # the face's normal where its face region contains the plane point
        bp = plane_barycentric(p, x0, x1, x2)
        tol = scalar(-bary_tol)
        if not (bp[0] >= tol and bp[1] >= tol and bp[2] >= tol):
            if region >= 4:  # an edge: n_A + n_B
                e = surface.tri_sedge[t, region - 4]
                a0, a1, a2 = triangle(elements, obj, w, surface.sedge_tris[e, 0])
                c0, c1, c2 = triangle(elements, obj, w, surface.sedge_tris[e, 1])
                axis = unit(wp.cross(a1 - a0, a2 - a0)) + unit(wp.cross(c1 - c0, c2 - c0))
            elif region >= 1:  # a vertex: sum of alpha_k n_k
                v = elements.tri_indices[t, region - 1]
                sv = surface.point_svert[v]
                axis = vec3(scalar(0.0))
                for m in range(surface.svert_offsets[sv], surface.svert_offsets[sv + 1]):
                    tri = surface.svert_tris[m]
                    y0, y1, y2 = triangle(elements, obj, w, tri)
                    e_a = y1 - y0
                    e_b = y2 - y0
                    if elements.tri_indices[tri, 1] == v:
                        e_a = y2 - y1
                        e_b = y0 - y1
                    if elements.tri_indices[tri, 2] == v:
                        e_a = y0 - y2
                        e_b = y1 - y2
                    cos_angle = wp.dot(unit(e_a), unit(e_b))
                    angle = wp.acos(wp.clamp(cos_angle, scalar(-1.0), scalar(1.0)))
                    axis = axis + angle * unit(wp.cross(y1 - y0, y2 - y0))
        return q, b, axis

    return closest_feature


@functools.cache
def _nearest_kernels(scalar, bary_tol: float):
    vec2, vec3 = types(scalar)
    h = helpers(scalar)
    R = roles(scalar)
    closest_point_region = h.closest_point_region
    triangle = h.triangle
    closest_feature = closest_feature_func(scalar, bary_tol)
    # squared distances within this relative tolerance of the least count as ties (the lowest index wins): the
    # two passes compute the same value, the tolerance only guards against a compiler contracting them apart
    tie = 1e-6 if scalar == wp.float32 else 1e-12

    @wp.func(inline=True)
    def closest(w: int, s: int, t: int, elements: R.Elements, obj: R.ObjectState, bodies: R.Bodies):
        x0, x1, x2 = triangle(elements, obj, w, t)
        b, region = closest_point_region(bodies.sphere_q[w, s], x0, x1, x2)
        return b[0] * x0 + b[1] * x1 + b[2] * x2

    @wp.kernel(module="unique", enable_backward=False)
    def nearest_distance(elements: R.Elements, obj: R.ObjectState, bodies: R.Bodies):
        w, s, t = wp.tid()
        g = bodies.sphere_q[w, s] - closest(w, s, t, elements, obj, bodies)
        wp.atomic_min(bodies.sphere_nearest_d2, w, s, wp.dot(g, g))

    @wp.kernel(module="unique", enable_backward=False)
    def nearest_triangle(elements: R.Elements, obj: R.ObjectState, bodies: R.Bodies):
        w, s, t = wp.tid()
        g = bodies.sphere_q[w, s] - closest(w, s, t, elements, obj, bodies)
        least = bodies.sphere_nearest_d2[w, s]
        if wp.dot(g, g) <= least + scalar(tie) * least:
            wp.atomic_min(bodies.sphere_nearest_tri, w, s, t)

    @wp.kernel(module="unique", enable_backward=False)
    def nearest_inside(elements: R.Elements, surface: R.Surface, obj: R.ObjectState, bodies: R.Bodies):
        w, s = wp.tid()
        t = bodies.sphere_nearest_tri[w, s]
        bodies.sphere_nearest_d2[w, s] = scalar(NEAREST_NONE_D2)
        bodies.sphere_nearest_tri[w, s] = NEAREST_NONE_TRI
        inside = 0
        if t != NEAREST_NONE_TRI:
            p = bodies.sphere_q[w, s]
            q, b, axis = closest_feature(p, t, w, elements, surface, obj)
            if wp.dot(p - q, axis) < scalar(0.0):
                inside = 1
        bodies.sphere_inside[w, s] = inside

    return nearest_distance, nearest_triangle, nearest_inside


def contact_probe_kernel(features):
    """A test and diagnostic kernel: thread k runs the element function of contact feature k (faces, then
    surface edges, then surface points) of world 0 against sphere k (give it one copy of the sphere per
    feature, ``counts.faces + counts.sedges + counts.sverts`` of them), so ``sphere_f[0, k]`` is that feature's
    contact force alone: the contacts of one sphere one by one, from the step's own functions."""
    return _contact_probe_kernel(features)


@functools.cache
def _contact_probe_kernel(features):
    R = roles(features.scalar)
    face_el = face_contact_kernel(features, watchdog=False).element
    ek, vk = feature_contact_kernels(features, watchdog=False)
    edge_el, vert_el = ek.element, vk.element

    @wp.kernel(module="unique", enable_backward=False)
    def contact_probe(counts: R.Counts, elements: R.Elements, surface: R.Surface, params: R.Params,
                      obj: R.ObjectState, bodies: R.Bodies, watchdog: R.Watchdog):
        k = wp.tid()
        if k < counts.faces:
            face_el(0, k, k, elements, surface, params, obj, bodies, watchdog)
        elif k < counts.faces + counts.sedges:
            edge_el(0, k, k - counts.faces, elements, surface, params, obj, bodies, watchdog)
        else:
            vert_el(0, k, k - counts.faces - counts.sedges, elements, surface, params, obj, bodies, watchdog)

    return contact_probe
