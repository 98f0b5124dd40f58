"""Write the example meshes of docs/shapes.md to scenes/meshes/ (deterministic: the same bytes every run).

    python tools/make_meshes.py [--out scenes/meshes]

Three closed, outward-wound OBJ meshes with texture coordinates, centred on the origin, +Y up, in metres of the
paper's scale (its box is 3 m across at spacing 0.6 m):

- organ.obj: an organ-like lobe (a kidney/liver lobe): an ellipsoid with smooth low-frequency radial bumps,
  2.6 x 1.7 x 1.9 m, spherical uv.
- torus.obj: a torus (genus 1), major radius 1.0 m, minor 0.4 m (2.8 m across, 0.8 m thick), toroidal uv.
- pudding.obj: a truncated cone with rounded edges (a custard pudding), bottom radius 1.2 m, top 0.9 m, height
  1.3 m, edge fillets 0.25 m, cylindrical uv.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _icosphere(subdivisions: int):
    """Unit icosphere (vertices [V, 3], faces [F, 3] outward), by midpoint subdivision."""
    t = (1.0 + 5.0**0.5) / 2.0
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
         (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6),
         (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10),
         (8, 6, 7), (9, 8, 1)]
    verts = [np.array(p, dtype=np.float64) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a, b, cache=cache):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        nf = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = nf
    return np.array(verts), np.array(faces, dtype=np.int64)


def _spherical_uv(d: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-corner (u, v) = (longitude / 2 pi, colatitude / pi) about +Y, unwrapped across the seam."""
    u = (np.arctan2(d[:, 0], d[:, 2]) / (2 * math.pi)) % 1.0
    v = np.arccos(np.clip(d[:, 1], -1.0, 1.0)) / math.pi
    uv = np.stack([u[faces], 1.0 - v[faces]], -1)  # [F, 3, 2]
    cu = uv[..., 0]
    wrap = (cu.max(1) - cu.min(1)) > 0.5
    cu[wrap] = np.where(cu[wrap] < 0.5, cu[wrap] + 1.0, cu[wrap])
    pole = np.abs(d[faces][..., 1]) > 1 - 1e-12  # a pole corner takes the mean u of the other two corners
    for i, k in zip(*np.nonzero(pole)):
        others = [j for j in range(3) if j != k]
        cu[i, k] = cu[i, others].mean()
    return uv


def organ(subdivisions: int = 4):
    d, faces = _icosphere(subdivisions)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    # smooth low-frequency radial bumps (degree <= 3 polynomials of the direction: no sharp features)
    r = 1.0 + 0.10 * (x * y) + 0.12 * (x**3 - 0.6 * x) - 0.08 * (z * z - 0.3) + 0.06 * x * z * 2.0 + 0.05 * y
    p = d * r[:, None] * np.array([1.25, 0.8, 0.9])
    # a kidney's hilum: pull the middle of the -z side inwards (a smooth dent)
    dent = np.exp(-((x / 0.45) ** 2 + (y / 0.5) ** 2)) * np.clip(-z, 0, None)
    p[:, 2] += 0.35 * dent
    return p, faces, _spherical_uv(d, faces)


def _grid_faces(n_rings: int, n_seg: int, wrap_rings: bool):
    """Quads of a ring grid split into triangles: vertex (i, j) = i * n_seg + j (j wraps), uv (i, j) on an
    (n_rings [+1]) x (n_seg + 1) uv grid."""
    faces, uvf = [], []
    rows = n_rings if wrap_rings else n_rings - 1
    for i in range(rows):
        i1 = (i + 1) % n_rings
        for j in range(n_seg):
            j1 = (j + 1) % n_seg
            a, b, c, d = i * n_seg + j, i * n_seg + j1, i1 * n_seg + j1, i1 * n_seg + j
            ua, ub, uc, ud = (i, j), (i, j + 1), (i + 1, j + 1), (i + 1, j)
            faces += [(a, b, c), (a, c, d)]
            uvf += [(ua, ub, uc), (ua, uc, ud)]
    return np.array(faces, dtype=np.int64), np.array(uvf, dtype=np.int64)


def torus(major: float = 1.0, minor: float = 0.4, n_seg: int = 72, n_rings: int = 28):
    """Torus about +Y; vertex (i, j): tube angle 2 pi i / n_rings, around angle 2 pi j / n_seg."""
    th = 2 * math.pi * np.arange(n_rings) / n_rings
    ph = 2 * math.pi * np.arange(n_seg) / n_seg
    T, P = np.meshgrid(th, ph, indexing="ij")
    rr = major + minor * np.cos(T)
    p = np.stack([rr * np.cos(P), minor * np.sin(T), -rr * np.sin(P)], -1).reshape(-1, 3)
    faces, uvf = _grid_faces(n_rings, n_seg, wrap_rings=True)
    uv = np.stack([uvf[..., 1] / n_seg, uvf[..., 0] / n_rings], -1).astype(np.float64)
    return p, faces, uv


def _revolve(profile: np.ndarray, n_seg: int):
    """Closed surface of revolution about +Y of a profile (r, y) from the bottom pole (r = 0) to the top pole."""
    inner = profile[1:-1]
    k = len(inner)
    ph = 2 * math.pi * np.arange(n_seg) / n_seg
    ring = np.stack([inner[:, None, 0] * np.cos(ph)[None, :], np.repeat(inner[:, None, 1], n_seg, 1),
                     -inner[:, None, 0] * np.sin(ph)[None, :]], -1).reshape(-1, 3)
    bottom, top = len(ring), len(ring) + 1
    p = np.concatenate([ring, [[0.0, profile[0, 1], 0.0]], [[0.0, profile[-1, 1], 0.0]]])
    faces, uvf = _grid_faces(k, n_seg, wrap_rings=False)
    faces = faces[:, [0, 2, 1]]
    uvf = uvf[:, [0, 2, 1]]
    # arc-length v along the profile, u around
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(profile, axis=0), axis=1))])
    s = s / s[-1]
    uv = np.stack([uvf[..., 1] / n_seg, s[1 + uvf[..., 0]]], -1)
    j = np.arange(n_seg)
    j1 = (j + 1) % n_seg
    fb = np.stack([np.full(n_seg, bottom), j, j1], 1)  # bottom fan
    ft = np.stack([np.full(n_seg, top), (k - 1) * n_seg + j1, (k - 1) * n_seg + j], 1)
    uvb = np.stack([np.stack([(j + 0.5) / n_seg, np.zeros(n_seg)], -1), np.stack([j / n_seg, np.full(n_seg, s[1])], -1),
                    np.stack([(j + 1) / n_seg, np.full(n_seg, s[1])], -1)], 1)
    uvt = np.stack([np.stack([(j + 0.5) / n_seg, np.ones(n_seg)], -1),
                    np.stack([(j + 1) / n_seg, np.full(n_seg, s[k])], -1),
                    np.stack([j / n_seg, np.full(n_seg, s[k])], -1)], 1)
    return p, np.concatenate([faces, fb, ft]), np.concatenate([uv, uvb, uvt])


def pudding(r_bottom: float = 1.2, r_top: float = 0.9, height: float = 1.3, fillet: float = 0.25, n_seg: int = 64,
            n_arc: int = 8):
    """A truncated cone with both rim edges rounded by a circular fillet, axis +Y."""
    slope = math.atan2(r_bottom - r_top, height)  # the side leans in by this angle from vertical
    prof = [(0.0, 0.0)]
    # bottom rim: the fillet's centre is `fillet` above the bottom plane and `fillet` inside the side line
    # r = r_bottom - y tan(slope); the arc runs from straight down to the side's outward normal (cos, sin)(slope)
    cr_b = r_bottom - fillet * math.tan(slope) - fillet / math.cos(slope)
    cb = (cr_b, fillet)
    for a in np.linspace(-math.pi / 2, slope, n_arc):
        prof.append((cb[0] + fillet * math.cos(a), cb[1] + fillet * math.sin(a)))
    # top rim: centre fillet below the top plane and fillet inside the side
    yt = height - fillet
    cr_t = r_bottom - yt * math.tan(slope) - fillet / math.cos(slope)
    for a in np.linspace(slope, math.pi / 2, n_arc):
        prof.append((cr_t + fillet * math.cos(a), yt + fillet * math.sin(a)))
    prof.append((0.0, height))
    prof = np.array(prof)
    # subdivide the long straight runs (bottom, side, top) so no triangle is much longer than the others
    fine = [prof[0]]
    for a, b in zip(prof[:-1], prof[1:]):
        m = max(1, int(math.ceil(np.linalg.norm(b - a) / 0.12)))
        for t in np.linspace(0, 1, m + 1)[1:]:
            fine.append(a + t * (b - a))
    p, faces, uv = _revolve(np.array(fine), n_seg)
    p[:, 1] -= 0.5 * height
    return p, faces, uv


def write_obj(path: Path, name: str, p: np.ndarray, faces: np.ndarray, uv: np.ndarray, comment: str) -> None:
    """OBJ with positions, indexed texture coordinates (one per distinct corner uv) and v/vt faces."""
    vol = np.einsum("ij,ij->i", p[faces[:, 0]], np.cross(p[faces[:, 1]], p[faces[:, 2]])).sum() / 6.0
    if vol < 0:
        faces, uv = faces[:, [0, 2, 1]], uv[:, [0, 2, 1]]
    q = np.round(uv.reshape(-1, 2), 5)
    uniq, inv = np.unique(q, axis=0, return_inverse=True)
    inv = inv.reshape(-1, 3)
    lines = [f"# {comment}", "# written by tools/make_meshes.py (deterministic)", f"o {name}"]
    lines += [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in p]
    lines += [f"vt {u:.5f} {v:.5f}" for u, v in uniq]
    lines += [f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}"
              for (a, b, c), (ta, tb, tc) in zip(faces, inv)]
    path.write_text("\n".join(lines).replace("-0.00000", "0.00000") + "\n")


SHAPES = {
    "organ": (organ, "organ-like lobe: ellipsoid with smooth radial bumps and a hilum dent, spherical uv"),
    "torus": (torus, "torus, major radius 1.0 m, minor 0.4 m, toroidal uv"),
    "pudding": (pudding, "rounded truncated cone (pudding): r 1.2 -> 0.9 m, height 1.3 m, fillets 0.25 m, "
                         "cylindrical uv"),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "scenes" / "meshes")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, (make, comment) in SHAPES.items():
        p, faces, uv = make()
        path = args.out / f"{name}.obj"
        write_obj(path, name, p, faces, uv, comment)
        ext = p.max(0) - p.min(0)
        print(f"{path}: {len(p)} vertices, {len(faces)} triangles, {ext[0]:.2f} x {ext[1]:.2f} x {ext[2]:.2f} m, "
              f"{path.stat().st_size / 1000:.0f} kB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
