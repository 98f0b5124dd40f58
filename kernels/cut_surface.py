"""The active surface for the contacts (Features.fracture, docs/cutting.md §4): device functions that read a
declared tet face by its current side.

With fracture the contacts run over every declared tet face ``t`` (``surface.face_indices``), skipping those off the
surface (``surface.face_side[w, t] == 0``) and winding the others by their side (-1: corners 1 and 2 swapped, and
their texture coordinates with them); over every lattice edge, whose faces are a CSR list
(``surface.edge_face_offsets``, ``edge_faces``); and over every point, whose faces are the CSR ``svert_offsets``,
``svert_tris`` (``svert`` is then every point). The contact kernels of kernels/contact.py and kernels/objects.py call
these under ``wp.static(fracture)``: a scene without fracture compiles none of it.
"""

import functools

import warp as wp

from .common import helpers, side_is_edge, types
from .roles import roles


@functools.cache
def active_funcs(scalar, cut_textured: bool = False):
    """The device functions of the active surface of one scalar type (a namespace); ``cut_textured``: the cut
    faces carry their own maps (``maps_height``, ``maps_normal`` pick them; else they give the object's)."""
    from types import SimpleNamespace

    vec2, vec3 = types(scalar)
    R = roles(scalar)
    h = helpers(scalar)
    unit = h.unit

    @wp.func(inline=True)
    def corners(surface: R.Surface, w: int, t: int):
        """The point indices of declared face t in world w, wound by its side (outward of its active tet)."""
        i0 = surface.face_indices[t, 0]
        i1 = surface.face_indices[t, 1]
        i2 = surface.face_indices[t, 2]
        if surface.face_side[w, t] < 0:
            return i0, i2, i1
        return i0, i1, i2

    @wp.func(inline=True)
    def uvs(surface: R.Surface, w: int, t: int):
        """Face t's texture coordinates at its corners, in the order of ``corners``."""
        uv0 = surface.tri_uv[t, 0]
        uv1 = surface.tri_uv[t, 1]
        uv2 = surface.tri_uv[t, 2]
        if surface.face_side[w, t] < 0:
            return uv0, uv2, uv1
        return uv0, uv1, uv2

    @wp.func(inline=True)
    def points(surface: R.Surface, obj: R.ObjectState, w: int, t: int):
        """The corners' positions of face t in world w, wound by its side."""
        i0, i1, i2 = corners(surface, w, t)
        return obj.particle_q[w, i0], obj.particle_q[w, i1], obj.particle_q[w, i2]

    @wp.func(inline=True)
    def edge_pair(surface: R.Surface, w: int, e: int):
        """(count, a, b): how many active faces lattice edge e is in, and the first two of them (declared order)."""
        count = int(0)  # noqa: UP018 (a Warp loop variable needs its type)
        a = int(-1)  # noqa: UP018
        b = int(-1)  # noqa: UP018
        for m in range(surface.edge_face_offsets[e], surface.edge_face_offsets[e + 1]):
            f = surface.edge_faces[m]
            if surface.face_side[w, f] != 0:
                if count == 0:
                    a = f
                elif count == 1:
                    b = f
                count += 1
        return count, a, b

    @wp.func(inline=True)
    def edge_region(surface: R.Surface, w: int, tri: int, i: int, j: int, region: int):
        """Region 4, 5, 6 of face tri (its sides (c0, c1), (c1, c2), (c2, c0) wound by its side) is the edge {i, j}."""
        a, b, c = corners(surface, w, tri)
        return side_is_edge(a, b, c, i, j, region)

    @wp.func(inline=True)
    def on_surface(surface: R.Surface, w: int, v: int):
        """Point v is a corner of an active face (the first one found ends the walk over its declared faces)."""
        on = bool(False)  # noqa: UP018 (a Warp loop variable needs its type)
        for m in range(surface.svert_offsets[v], surface.svert_offsets[v + 1]):
            if surface.face_side[w, surface.svert_tris[m]] != 0:
                on = True
                break
        return on

    @wp.func(inline=True)
    def face_normal(surface: R.Surface, obj: R.ObjectState, w: int, t: int):
        x0, x1, x2 = points(surface, obj, w, t)
        return unit(wp.cross(x1 - x0, x2 - x0))

    @wp.func(inline=True)
    def vertex_pseudo(surface: R.Surface, obj: R.ObjectState, w: int, v: int):
        """The angle-weighted pseudo-normal of point v over its active faces (zero where it has none)."""
        axis = vec3(scalar(0.0))
        for m in range(surface.svert_offsets[v], surface.svert_offsets[v + 1]):
            tri = surface.svert_tris[m]
            if surface.face_side[w, tri] != 0:
                c0, c1, c2 = corners(surface, w, tri)
                y0 = obj.particle_q[w, c0]
                y1 = obj.particle_q[w, c1]
                y2 = obj.particle_q[w, c2]
                e_a = y1 - y0
                e_b = y2 - y0
                if c1 == v:
                    e_a = y2 - y1
                    e_b = y0 - y1
                if c2 == v:
                    e_a = y0 - y2
                    e_b = y1 - y2
                cos_angle = wp.dot(unit(e_a), unit(e_b))
                angle = wp.acos(wp.clamp(cos_angle, scalar(-1.0), scalar(1.0)))
                axis = axis + angle * unit(wp.cross(y1 - y0, y2 - y0))
        return axis

    @wp.func(inline=True)
    def maps_height(surface: R.Surface, cut: bool):
        """The height map of a face: the cut faces' (tri_textured 2) or the object's."""
        m = surface.height_map
        if wp.static(cut_textured):
            if cut:
                m = surface.cut_height_map
        return m

    @wp.func(inline=True)
    def maps_normal(surface: R.Surface, cut: bool):
        m = surface.normal_map
        if wp.static(cut_textured):
            if cut:
                m = surface.cut_normal_map
        return m

    return SimpleNamespace(corners=corners, uvs=uvs, points=points, edge_pair=edge_pair, edge_region=edge_region,
                           on_surface=on_surface, face_normal=face_normal, vertex_pseudo=vertex_pseudo,
                           maps_height=maps_height, maps_normal=maps_normal)


@functools.cache
def closest_feature_active_func(scalar, bary_tol: float):
    """``closest_feature`` of kernels/contact.py on the active surface: (q, b, axis) of declared face t in world w,
    the axis of an edge n_A + n_B where the edge is in exactly two active faces (else the face's own normal: a
    non-manifold edge, two pieces meeting along it), of a point the angle-weighted sum over its active faces."""
    _, vec3 = types(scalar)
    h = helpers(scalar)
    R = roles(scalar)
    plane_barycentric, closest_point_region = h.plane_barycentric, h.closest_point_region
    A = active_funcs(scalar)

    @wp.func(inline=True)
    def closest_feature_active(p: vec3, t: int, w: int, surface: R.Surface, obj: R.ObjectState):
        c0, c1, c2 = A.corners(surface, w, t)
        x0 = obj.particle_q[w, c0]
        x1 = obj.particle_q[w, c1]
        x2 = obj.particle_q[w, c2]
        b, region = closest_point_region(p, x0, x1, x2)
        q = b[0] * x0 + b[1] * x1 + b[2] * x2
        axis = wp.cross(x1 - x0, x2 - x0)
        bp = plane_barycentric(p, x0, x1, x2)
        tol = scalar(-bary_tol)
        if not (bp[0] >= tol and bp[1] >= tol and bp[2] >= tol):
            if region >= 4:  # the declared side of the wound side region - 4 (reversed: sides 2, 1, 0)
                k = region - 4
                if surface.face_side[w, t] < 0:
                    k = 2 - k
                count, fa, fb = A.edge_pair(surface, w, surface.tri_sedge[t, k])
                if count == 2:
                    axis = A.face_normal(surface, obj, w, fa) + A.face_normal(surface, obj, w, fb)
            elif region >= 1:
                v = c0
                if region == 2:
                    v = c1
                if region == 3:
                    v = c2
                axis = A.vertex_pseudo(surface, obj, w, v)
        return q, b, axis

    return closest_feature_active
