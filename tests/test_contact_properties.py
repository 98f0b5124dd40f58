"""Contact that never loses a force and never invents one (issue 16, MODEL.md section 5, docs/contact.md).

Property checks of the sphere contact over random deformed lattices (2x2x2 to 3x3x3 points, flattened,
sheared and mirrored so that box edges turn acute and tet volumes take either sign, plus per-point noise
that makes convex and concave creases), against oracles that do not use the contact code: the
generalised winding number of the surface triangles says inside or outside, and a brute-force
point-triangle distance gives the nearest surface point q*.

- Every centre OUTSIDE the object that overlaps it (|p - q*| < r) gets a force with a positive outward
  component F . (p - q*) > 0.
- No centre is pushed further in: F . (p - q*) >= 0 outside, F . (q* - p) >= 0 inside (inside centres
  within h_max behind a textured face are the textured contact's business and are left out).
- On a flat face exactly one contact.
- Continuity: along paths over edges, corners, diagonals and creases (with and without texture) the
  force changes by at most a constant times the path step, except where the texture itself jumps.

Every check that takes the ``impl`` fixture runs on the float64 reference and on the Warp kernels (float64,
:func:`warp_contact`) on each test device (tests/conftest.py DEVICES: the CPU, and cuda:0 where present);
``CONTACT_IMPL=reference`` (or ``warp``, ``warp:cpu``) keeps one. A rule the kernels do not have skips its
Warp run, naming the rule.
``tools/contact_rules.py`` runs the random checks over many more states and counts the failures of each rule.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

try:
    from . import reference as ref
    from .conftest import DEVICES
except ImportError:  # tests/ is not a package: pytest puts it on sys.path
    import reference as ref
    from conftest import DEVICES

ROOT = Path(__file__).resolve().parent.parent
PAPER_SCENE = ROOT / "scenes" / "paper_sphere_drop.toml"
K_CONTACT, C_CONTACT = 1e4, 10.0
SPACING = 1.0


# --------------------------------------------------------------------------------------------
# adapter: the contact force on a sphere for a given deformed lattice state
# --------------------------------------------------------------------------------------------


def reference_contact(x, lattice, p, radius, *, textured=None, textures=None, h_max=0.0, **options):
    """Contact of a sphere at rest with centre p [m] on the object at rest in the deformed state x (N, 3).

    Args:
        lattice: a :func:`random_state` lattice dict (``tris`` wound outward in x, ``tri_uv``, ``topology``).
        textured: (F,) bool, or None (no texture). textures: (height (H, W), normal (H, W, 3)) uint8 or None.
        h_max: [m] height scale. options: ``feature_test``, ``textured_contact``, ``use_height``,
            ``use_normal``, ``contact_damping`` as :func:`reference.sphere_contact` takes them.

    Returns:
        (f_sphere (3,) [N], contacts): contacts a list of dicts with at least ``kind`` and ``textured``.
    """
    nf = len(lattice["tris"])
    tex = np.zeros(nf, bool) if textured is None else np.asarray(textured, bool)
    height, normal = textures if textures is not None else (None, None)
    _, f_s, cs = ref.sphere_contact(x, np.zeros_like(x), lattice, np.asarray(p, float), np.zeros(3), radius,
                                    K_CONTACT, C_CONTACT, tex, height, normal, h_max, **options)
    return f_s, cs


class UnsupportedOption(NotImplementedError):
    """An option the implementation under test does not have (its tests skip, naming it)."""


WARP_OPTIONS = {"feature_test", "use_height", "use_normal", "contact_damping", "textured_contact"}


def _texture_files(textures):
    """PNG files of (height, normal) (either None) in a folder of this test session, by content."""
    import hashlib
    import tempfile

    from warp_rheo.textures import save_png

    folder = Path(_texture_files.__dict__.setdefault("folder", tempfile.mkdtemp(prefix="contact_props_")))
    out = []
    for img in textures:
        if img is None:
            out.append(None)
            continue
        img = np.ascontiguousarray(img, dtype=np.uint8)
        path = folder / f"{hashlib.sha1(img.tobytes() + str(img.shape).encode()).hexdigest()}.png"
        if not path.exists():
            save_png(path, img)
        out.append(str(path))
    return out


_WARP_SIMS: dict = {}


def _warp_simulator(dims, device, height_file, normal_file, use_height, use_normal, feature_test, damping_model,
                    textured_contact):
    """A one-world float64 simulator of ``dims`` points a side (spacing 1), one sphere, no floor, no gravity,
    and the per-feature probe kernel of its contact kernels; cached by what fixes the kernels and images."""
    key = (tuple(dims), device, height_file, normal_file, use_height, use_normal, feature_test, damping_model,
           textured_contact)
    if key in _WARP_SIMS:
        return _WARP_SIMS[key]
    import warp_rheo as wr
    from warp_rheo.scene import scene_from_dict

    use_height = use_height and height_file is not None
    use_normal = use_normal and normal_file is not None
    textured = use_height or use_normal
    tables = {
        "simulation": {"precision": "float64", "gravity": [0.0, 0.0, 0.0]},
        "object": {"points_per_side": list(dims), "spacing": SPACING, "center": [0.0, 0.0, 0.0]},
        "floor": {"enabled": False},
        "sphere": {"enabled": True, "radius": 0.3, "position": [0.0, 10.0, 0.0]},
        "contact": {"stiffness": K_CONTACT, "damping": C_CONTACT, "feature_test": feature_test,
                    "damping_model": damping_model, "textured_contact": textured_contact},
        "texture": {"enabled": textured, "faces": ["+x", "-x", "+y", "-y", "+z", "-z"],
                    "height_map": height_file, "normal_map": normal_file, "height_scale": 0.1,
                    "use_height": use_height, "use_normal": use_normal},
    }
    sim = wr.Simulator(scene_from_dict(tables), device=device, path="scatter", use_graph=False, watchdog=False)
    from warp_rheo.kernels.contact import contact_probe_kernel

    sim.probe = contact_probe_kernel(sim.model.features)
    sim.tri_keys = {tuple(sorted(t)): i for i, t in enumerate(sim.model.lattice.tris.tolist())}
    _WARP_SIMS[key] = sim
    return sim


def warp_contact(x, lattice, p, radius, *, textured=None, textures=None, h_max=0.0, device="cpu", **options):
    """What :func:`reference_contact` returns, from the Warp contact kernels (float64, ``device``).

    A one-world simulator with ``lattice["dims"]`` points a side takes the points ``x`` and one sphere of
    ``radius`` at ``p``, everything at rest; its scatter path's contact launches give the sphere force. The
    contact list comes from a probe launch that runs each contact feature's element function against its own
    copy of the sphere (so a force per feature: kind, normal, phi = |F| / k at rest), and its forces must sum
    to the launches'. The simulator's triangles are matched to the reference's by their point sets (the
    orders differ); a mirrored state is reflected (x -> -x) so the simulator's winding is outward, and the
    force reflected back. Options the kernels do not have raise :class:`UnsupportedOption`.
    """
    import warp as wp
    from warp_rheo.kernels.roles import fill, roles

    unknown = set(options) - WARP_OPTIONS
    if unknown:
        raise TypeError(f"warp_contact: unknown options {sorted(unknown)}")
    height, normal = textures if textures is not None else (None, None)
    has_tex = textured is not None and np.any(textured)
    height_file, normal_file = _texture_files((height, normal)) if has_tex else (None, None)
    use_height, use_normal = options.get("use_height", True), options.get("use_normal", True)
    sim = _warp_simulator(lattice["dims"], device, height_file, normal_file, use_height, use_normal,
                          options.get("feature_test", "pseudo_normal"), options.get("contact_damping", "linear"),
                          options.get("textured_contact", "face_region"))
    m, st = sim.model, sim.state
    flip = np.array([-1.0, 1.0, 1.0]) if lattice["mirrored"] else np.ones(3)
    xs = np.asarray(x, float) * flip
    ps = np.asarray(p, float) * flip
    # the textured triangles, in the simulator's order
    F = len(m.lattice.tris)
    tex_sim = np.zeros(F, np.int32)
    if has_tex:
        for t, on in zip(lattice["tris"].tolist(), np.asarray(textured, bool)):
            tex_sim[sim.tri_keys[tuple(sorted(t))]] = int(on)
    m.tri_textured.assign(tex_sim)
    R = roles(m.scalar)
    world = m.world_params_np.copy()
    world["height_scale"] = h_max if (m.features.textured and use_height and height is not None) else 0.0
    world_arr = wp.array(world, dtype=R.WorldParams, device=m.device)
    sphere_row = m.sphere_params_np.reshape(-1, m.sphere_params_np.shape[-1])[:1].copy()
    sphere_row[0, 0] = radius

    def sphere_params(count):
        rows = np.zeros(count, dtype=R.SphereParams.numpy_dtype())
        for j, name in enumerate(("radius", "inv_mass", "gravity_on", "k_coupling", "c_coupling")):
            rows[name] = sphere_row[0, j]
        return wp.array(rows, dtype=R.SphereParams, device=m.device)

    # the scatter path's contact launches
    m.params = fill(R.Params, world=world_arr, sphere=sphere_params(1))
    st.particle_q.assign(xs[None])
    st.particle_qd.zero_()
    st.particle_f.zero_()
    st.sphere_q.assign(ps[None, None])
    st.sphere_qd.zero_()
    st.sphere_f.zero_()
    names = {"nearest_distance", "nearest_triangle", "nearest_inside", "face_contacts", "face_contacts_textured",
             "edge_contacts", "vertex_contacts"}
    for ln in sim.launches():
        if ln.name in names:
            ln(sim.device)
    f_sphere = st.sphere_f.numpy()[0, 0].astype(np.float64)
    # the probe: one sphere copy per contact feature
    SE, SV = m.sedge.shape[0], m.svert.shape[0]
    K = F + SE + SV
    vec3 = wp.types.vector(3, wp.float64)

    def zeros(n):
        return wp.zeros((1, n), dtype=vec3, device=m.device)

    bodies = fill(R.Bodies, sphere_q=wp.array(np.broadcast_to(ps, (1, K, 3)).copy(), dtype=vec3, device=m.device),
                  sphere_qd=zeros(K), sphere_f=zeros(K), sphere_target_q=zeros(K), sphere_target_qd=zeros(K),
                  sphere_depth_max=wp.zeros((1, K), dtype=wp.float64, device=m.device),
                  sphere_nearest_d2=wp.zeros((1, K), dtype=wp.float64, device=m.device),
                  sphere_nearest_tri=wp.zeros((1, K), dtype=wp.int32, device=m.device),
                  sphere_inside=wp.full((1, K), int(st.sphere_inside.numpy()[0, 0]), dtype=wp.int32, device=m.device))
    st.particle_f.zero_()
    env = sim.environment()
    counts = fill(R.Counts, edges=0, tris=0, tets=0, faces=F, sedges=SE, sverts=SV)
    params = fill(R.Params, world=world_arr, sphere=sphere_params(K))
    wp.launch(sim.probe, dim=K, inputs=[counts, m.elements, m.surface, params, st.obj, bodies, env["watchdog"]],
              device=m.device)
    per = bodies.sphere_f.numpy()[0].astype(np.float64)
    np.testing.assert_allclose(per.sum(0), f_sphere, atol=1e-9 * max(1.0, np.abs(f_sphere).max()))
    # textured features (every triangle around textured) under nearest
    tex_edge = tex_sim[m.sedge_tris.numpy()].all(1)
    offsets, ring = m.svert_offsets.numpy(), m.svert_tris.numpy()
    tex_vert = np.array([tex_sim[ring[offsets[k]:offsets[k + 1]]].all() for k in range(SV)], bool)
    tex_feat = np.concatenate([tex_sim.astype(bool), tex_edge & m.features.nearest, tex_vert & m.features.nearest])
    contacts = []
    for k in np.flatnonzero(np.linalg.norm(per, axis=1) > 0.0):
        mag = float(np.linalg.norm(per[k]))
        kind = "face" if k < F else ("edge" if k < F + SE else "vertex")
        contacts.append({"kind": kind, "textured": bool(tex_feat[k] and m.features.textured),
                         "normal": per[k] / mag * flip, "phi": mag / K_CONTACT, "force": per[k] * flip})
    return f_sphere * flip, contacts


ADAPTERS = {"reference": reference_contact, "warp": warp_contact}
# the implementations the property tests run on: the reference and the Warp kernels on every test device
# (tests/conftest.py DEVICES); CONTACT_IMPL=reference, warp or warp:<device> keeps only those
IMPLS = ["reference"] + [f"warp:{d}" for d in DEVICES]
if os.environ.get("CONTACT_IMPL"):
    IMPLS = [i for i in IMPLS if i == os.environ["CONTACT_IMPL"] or i.split(":")[0] == os.environ["CONTACT_IMPL"]]
_IMPL = {"name": "reference"}


@pytest.fixture(params=IMPLS)
def impl(request):
    """The contact implementation a test runs on (``contact_force`` calls it)."""
    _IMPL["name"] = request.param
    yield request.param
    _IMPL["name"] = "reference"


def contact_force(*args, **kwargs):
    """The contact of the implementation under test (the ``impl`` fixture; default the reference). An option it
    does not have skips the test, naming the option."""
    name, _, device = _IMPL["name"].partition(":")
    if name == "reference":
        return reference_contact(*args, **kwargs)
    try:
        return ADAPTERS[name](*args, device=device or "cpu", **kwargs)
    except UnsupportedOption as e:
        pytest.skip(str(e))


# --------------------------------------------------------------------------------------------
# random deformed states and geometric oracles (independent of the contact code)
# --------------------------------------------------------------------------------------------


def _rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_state(rng, dims=None, noise=None, max_tries=50):
    """A random deformed lattice: affine (flatten, shear, rotate, maybe mirror) plus per-point noise.

    Returns (x (N, 3), lattice dict): the lattice's ``tris`` are wound outward in x (mirrored states have
    every triangle flipped), ``topology`` matches, ``dims``, ``mirrored`` and ``affine`` are recorded. No tet is
    inverted or flatter than 5% of its rest volume (the surface stays embedded).
    """
    if dims is None:
        dims = tuple(int(d) for d in rng.integers(2, 4, size=3))
    base = ref.build_lattice(*dims, SPACING, (0.0, 0.0, 0.0))
    rest_vol = ref.tet_volumes(base["points"], base["tets"])
    for _ in range(max_tries):
        a = np.eye(3)
        a[rng.integers(3)] *= rng.uniform(0.3, 1.0)  # flatten one axis
        for _ in range(rng.integers(0, 3)):  # shear: box edges turn acute on one side, obtuse on the other
            i, j = rng.choice(3, size=2, replace=False)
            a[i, j] += rng.uniform(-0.8, 0.8)
        a = _rotation(rng) @ a
        mirrored = bool(rng.random() < 0.5)
        if mirrored:
            a = a @ np.diag([-1.0, 1.0, 1.0])
        sigma = rng.uniform(0.0, 0.15) if noise is None else noise
        x = base["points"] @ a.T + sigma * SPACING * rng.normal(size=base["points"].shape)
        vol = ref.tet_volumes(x, base["tets"])
        ratio = vol / rest_vol * (-1.0 if mirrored else 1.0)
        if np.all(ratio > 0.05 * abs(np.linalg.det(a))):
            break
    else:
        raise RuntimeError("no valid random state")
    tris, tri_uv = base["tris"], base["tri_uv"]
    if mirrored:
        tris, tri_uv = tris[:, [0, 2, 1]], tri_uv[:, [0, 2, 1]]
    lattice = dict(base, tris=tris, tri_uv=tri_uv, topology=ref.surface_topology(tris), dims=dims,
                   mirrored=mirrored, affine=a)
    return x, lattice


def winding_numbers(q, x, tris):
    """Generalised winding number (Jacobson et al. 2013) of the surface at points q (Q, 3): ~1 inside, ~0 outside."""
    a, b, c = (x[tris[:, k]][None, :, :] - q[:, None, :] for k in range(3))
    la, lb, lc = (np.linalg.norm(t, axis=-1) for t in (a, b, c))
    det = np.einsum("qfi,qfi->qf", a, np.cross(b, c))
    den = (la * lb * lc + np.einsum("qfi,qfi->qf", a, b) * lc + np.einsum("qfi,qfi->qf", b, c) * la
           + np.einsum("qfi,qfi->qf", c, a) * lb)
    return (2.0 * np.arctan2(det, den)).sum(axis=1) / (4.0 * np.pi)


def nearest_surface_points(q, x, tris):
    """Brute force nearest point of the surface to each q (Q, 3): min over plane projections that fall
    inside a triangle and over the closest points of all triangle sides. Returns (points (Q, 3), distances)."""
    a, b, c = (x[tris[:, k]][None, :, :] for k in range(3))
    qq = q[:, None, :]
    nrm = np.cross(b - a, c - a)
    nrm = nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)
    h = np.einsum("qfi,qfi->qf", qq - a, nrm)
    proj = qq - h[..., None] * nrm
    inside = np.ones(h.shape, bool)
    for s, t in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("qfi,qfi->qf", np.cross(t - s, proj - s), nrm) >= 0.0
    cands = [np.where(inside[..., None], proj, np.inf)]
    for s, t in ((a, b), (b, c), (c, a)):
        e = t - s
        tt = np.clip(np.einsum("qfi,qfi->qf", qq - s, e) / np.einsum("qfi,qfi->qf", e, e), 0.0, 1.0)
        cands.append(s + tt[..., None] * e)
    pts = np.concatenate([np.broadcast_to(cd, proj.shape) for cd in cands], axis=1)  # (Q, 4F, 3)
    with np.errstate(invalid="ignore"):
        d = np.linalg.norm(pts - qq, axis=-1)
    d = np.where(np.isfinite(d), d, np.inf)
    j = np.argmin(d, axis=1)
    idx = np.arange(len(q))
    return pts[idx, j], d[idx, j]


def sample_centres(rng, x, lattice, m, radius):
    """m sphere centres near random surface features: a third each near faces, edges and vertices
    (corners and creases), at up to 1.3 r from the feature point, in random directions biased outward
    and inward along the local normal."""
    tris = lattice["tris"]
    edges = sorted(lattice["topology"]["edge_tris"])
    verts = sorted(lattice["topology"]["vertex_tris"])
    p0, p1, p2 = (x[tris[:, k]] for k in range(3))
    n = np.cross(p1 - p0, p2 - p0)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    out = np.empty((m, 3))
    for s in range(m):
        kind = s % 3
        if kind == 0:
            f = rng.integers(len(tris))
            w = rng.dirichlet(np.ones(3))
            base, nrm = w @ x[tris[f]], n[f]
        elif kind == 1:
            e = edges[rng.integers(len(edges))]
            t = rng.random()
            base = (1.0 - t) * x[e[0]] + t * x[e[1]]
            nrm = n[lattice["topology"]["edge_tris"][e]].sum(0)
        else:
            i = verts[rng.integers(len(verts))]
            base = x[i]
            nrm = n[lattice["topology"]["vertex_tris"][i]].sum(0)
        nrm = nrm / np.linalg.norm(nrm)
        direction = rng.uniform(-1.0, 1.0) * nrm + 0.8 * rng.normal(size=3)
        out[s] = base + direction / np.linalg.norm(direction) * rng.uniform(0.0, 1.3) * radius
    return out


def classify(x, lattice, centres, radius):
    """Oracle per centre: ``outside`` (winding < 1/2), ``ambiguous`` (winding within 0.1 of 1/2 or the centre
    within 1e-7 m of the surface), the nearest surface point ``q`` and distance ``d``, ``out_dir`` (unit,
    away from the object: (p - q) outside, (q - p) inside) and ``overlap`` (d < r)."""
    wn = winding_numbers(centres, x, lattice["tris"])
    q, d = nearest_surface_points(centres, x, lattice["tris"])
    outside = wn < 0.5
    sign = np.where(outside, 1.0, -1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out_dir = sign[:, None] * (centres - q) / d[:, None]
    return {"outside": outside, "ambiguous": (np.abs(wn - 0.5) < 0.4) | (d < 1e-7), "q": q, "d": d,
            "out_dir": out_dir, "overlap": d < radius}


def check_placements(x, lattice, centres, radius, textured=None, textures=None, h_max=0.0, **options):
    """Evaluate the contact at every centre and judge it against the oracle.

    Returns a dict of (M,) arrays: ``lost`` (outside, overlapping by more than 1e-9 m, no positive outward
    force), ``pushed_in`` (an inward force component beyond 1e-9 k r, inside centres within h_max behind a
    textured face excepted), ``outward`` (F . out_dir [N]), ``n_contacts``, plus the oracle's fields.
    """
    info = classify(x, lattice, centres, radius)
    tol = 1e-9 * K_CONTACT * radius
    forces = np.empty((len(centres), 3))
    counts = np.empty(len(centres), dtype=np.int64)
    for s, p in enumerate(centres):
        forces[s], cs = contact_force(x, lattice, p, radius, textured=textured, textures=textures, h_max=h_max,
                                      **options)
        counts[s] = len(cs)
    outward = np.einsum("si,si->s", forces, info["out_dir"])
    valid = ~info["ambiguous"]
    near_textured = np.zeros(len(centres), bool)
    if textured is not None and np.any(textured):
        tex_lat = dict(lattice, tris=lattice["tris"][np.asarray(textured, bool)])
        _, d_tex = nearest_surface_points(centres, x, tex_lat["tris"])
        near_textured = d_tex <= h_max
    lost = valid & info["outside"] & (info["d"] < radius - 1e-9) & (outward <= tol)
    pushed_in = valid & (outward < -tol) & (info["outside"] | ~near_textured)
    return dict(info, lost=lost, pushed_in=pushed_in, outward=outward, forces=forces, n_contacts=counts,
                valid=valid)


# --------------------------------------------------------------------------------------------
# the oracles themselves
# --------------------------------------------------------------------------------------------


def test_oracles_on_the_box():
    x, lat = random_state(np.random.default_rng(0), dims=(3, 3, 3), noise=0.0)
    lat_box = ref.build_lattice(3, 3, 3, SPACING, (0.0, 0.0, 0.0))
    xb = lat_box["points"]
    q = np.array([[0.0, 0.0, 0.0], [0.9, 0.1, 0.2], [1.2, 0.0, 0.0], [1.3, 1.4, 0.0], [2.0, 2.0, 2.0]])
    np.testing.assert_allclose(winding_numbers(q, xb, lat_box["tris"]), [1, 1, 0, 0, 0], atol=1e-12)
    _, d = nearest_surface_points(q, xb, lat_box["tris"])
    np.testing.assert_allclose(d, [1.0, 0.1, 0.2, np.hypot(0.3, 0.4), np.sqrt(3.0)], atol=1e-12)
    # a random state is outward wound whether mirrored or not: the centroid is inside
    for seed in range(20):
        x, lat = random_state(np.random.default_rng(seed))
        assert winding_numbers(x.mean(0)[None], x, lat["tris"])[0] == pytest.approx(1.0, abs=1e-9)


# --------------------------------------------------------------------------------------------
# random deformed lattices: never lose a force, never push inwards
# --------------------------------------------------------------------------------------------


RANDOM_STATES = 80  # fixed seed; tools/contact_rules.py runs thousands


def run_random(seed, states, per_state, **options):
    """Totals of :func:`check_placements` over ``states`` random states (fixed seed)."""
    rng = np.random.default_rng(seed)
    tot = {"placements": 0, "outside_overlapping": 0, "inside": 0, "lost": 0, "pushed_in": 0,
           "pushed_in_outside": 0, "pushed_in_inside": 0, "lost_depth_max": 0.0}
    examples = []
    for _ in range(states):
        x, lat = random_state(rng)
        radius = rng.uniform(0.1, 0.5) * SPACING
        centres = sample_centres(rng, x, lat, per_state, radius)
        res = check_placements(x, lat, centres, radius, **options)
        v = res["valid"]
        tot["placements"] += int(v.sum())
        tot["outside_overlapping"] += int((v & res["outside"] & res["overlap"]).sum())
        tot["inside"] += int((v & ~res["outside"]).sum())
        tot["lost"] += int(res["lost"].sum())
        tot["pushed_in"] += int(res["pushed_in"].sum())
        tot["pushed_in_outside"] += int((res["pushed_in"] & res["outside"]).sum())
        tot["pushed_in_inside"] += int((res["pushed_in"] & ~res["outside"]).sum())
        if res["lost"].any():
            tot["lost_depth_max"] = max(tot["lost_depth_max"], float((radius - res["d"][res["lost"]]).max()))
        for s in np.flatnonzero(res["lost"] | res["pushed_in"])[:1]:
            if len(examples) < 8:
                _, cs = contact_force(x, lat, centres[s], radius, **options)
                examples.append({"radius": radius, "centre": centres[s].tolist(), "distance": float(res["d"][s]),
                                 "outside": bool(res["outside"][s]), "outward": float(res["outward"][s]),
                                 "lost": bool(res["lost"][s]), "contacts": [c["kind"] for c in cs],
                                 "contact_normal_dot_out": [float(c["normal"] @ res["out_dir"][s]) for c in cs]})
    tot["examples"] = examples
    return tot


def test_pseudo_normal_never_loses_a_force_nor_pushes_inwards(impl):
    """Outside: never lost, never pushed in. Inside, the only inward pushes left come from a face or a
    feature that is a local, not the global, closest point of a centre inside the object, seen through a
    concave fold sharper than 90 degrees (contact normal . (q* - p) < 0): tools/contact_rules.py, 5000
    states, seed 2026: 4 of 19683 inside placements (3 face contacts, MODEL.md's face rule, the same 3 under
    every_face; 1 edge contact); none with this seed."""
    tot = run_random(16, RANDOM_STATES, 12)
    assert tot["outside_overlapping"] > 300 and tot["inside"] > 100
    assert tot["lost"] == 0 and tot["pushed_in_outside"] == 0, tot
    assert tot["pushed_in_inside"] <= tot["inside"] // 1000, tot


def test_every_face_rule_loses_forces_on_acute_edges(impl):
    """The earlier rule drops real contacts on deformed objects (the test can fail: same placements)."""
    tot = run_random(16, RANDOM_STATES, 12, feature_test="every_face")
    assert tot["lost"] > 0, tot


@pytest.mark.parametrize("textured", [None, "face_region", "nearest"])
@pytest.mark.parametrize("feature_test", ["pseudo_normal", "every_face"])
def test_warp_kernels_match_the_reference_on_random_states(impl, feature_test, textured):
    """The adapter's own check: the Warp kernels (float64) give the reference's force and contacts, contact by
    contact, on random states (mirrored ones too), untextured or textured under either rule. face_region: a
    varying height and normal map on random triangles. nearest: a varying height map on one box face (a
    textured feature contact reads the texture of its lowest-index triangle, and the two implementations number
    the triangles differently: within one box face the texture coordinates of a point agree, and without a
    normal map no triangle's frame enters)."""
    if impl == "reference":
        pytest.skip("compares an implementation with the reference")
    rng = np.random.default_rng(5)
    height, normal = ref.paper_slope_images(32, 0.3, 1.0)
    checked = mirrored = tex_features = 0
    for _ in range(25):
        x, lat = random_state(rng)
        radius = rng.uniform(0.1, 0.5) * SPACING
        kw = {}
        if textured == "face_region":
            kw = dict(textured=rng.random(len(lat["tris"])) < 0.6, textures=(height, normal), h_max=0.5 * radius)
        elif textured == "nearest":
            face = lat["tri_face"][rng.integers(len(lat["tris"]))]
            kw = dict(textured=lat["tri_face"] == face, textures=(height, None), h_max=0.6 * radius,
                      textured_contact="nearest")
        for p in sample_centres(rng, x, lat, 8, radius):
            f_ref, cs_ref = reference_contact(x, lat, p, radius, feature_test=feature_test, **kw)
            f, cs = contact_force(x, lat, p, radius, feature_test=feature_test, **kw)
            np.testing.assert_allclose(f, f_ref, atol=1e-9 * K_CONTACT * radius)
            assert sorted(c["kind"] for c in cs) == sorted(c["kind"] for c in cs_ref)
            np.testing.assert_allclose(sorted(c["phi"] for c in cs), sorted(c["phi"] for c in cs_ref), atol=1e-12)
            assert sorted(c["textured"] for c in cs) == sorted(c["textured"] for c in cs_ref)
            checked += bool(cs_ref)
            mirrored += bool(cs_ref) and lat["mirrored"]
            tex_features += any(c["textured"] and c["kind"] != "face" for c in cs_ref)
    assert checked > 60 and mirrored > 20, (checked, mirrored)
    if textured == "nearest":
        assert tex_features > 0, tex_features  # textured feature contacts were compared


def uniform_height(value=0):
    """A height map of one grey value: the surface is lowered by h_max (255 - value) / 255 everywhere."""
    return np.full((8, 8), value, np.uint8)


def run_random_textured(seed, states, per_state, **options):
    """All faces textured with a uniform height map (delta = h_max = 0.6 r): the lowered surface is the
    surface offset inwards by h_max. Counts: outside centres overlapping the lowered surface without a
    positive outward force (``lost``), inward pushes (outside, or inside deeper than h_max: ``pushed_in``),
    inside centres within h_max without any textured contact (``no_textured``)."""
    rng = np.random.default_rng(seed)
    tot = {"outside_overlapping_lowered": 0, "behind": 0, "lost": 0, "pushed_in": 0, "no_textured": 0}
    for _ in range(states):
        x, lat = random_state(rng)
        radius = rng.uniform(0.1, 0.5) * SPACING
        h_max = 0.6 * radius
        tex = np.ones(len(lat["tris"]), bool)
        centres = sample_centres(rng, x, lat, per_state, radius)
        info = classify(x, lat, centres, radius)
        tol = 1e-9 * K_CONTACT * radius
        for s, p in enumerate(centres):
            if info["ambiguous"][s]:
                continue
            f, cs = contact_force(x, lat, p, radius, textured=tex, textures=(uniform_height(), None), h_max=h_max,
                                  **options)
            out = f @ info["out_dir"][s]
            if info["outside"][s] and info["d"][s] + h_max < radius - 1e-9:
                tot["outside_overlapping_lowered"] += 1
                tot["lost"] += int(out <= tol)
            if not info["outside"][s] and info["d"][s] < h_max:
                tot["behind"] += 1
                tot["no_textured"] += int(not any(c["textured"] for c in cs))
            elif out < -tol:
                tot["pushed_in"] += 1
    return tot


def test_nearest_textured_contact_on_random_states(impl):
    tot = run_random_textured(7, 60, 12, textured_contact="nearest")
    assert tot["outside_overlapping_lowered"] > 200 and tot["behind"] > 150, tot
    assert tot["lost"] == 0 and tot["pushed_in"] == 0 and tot["no_textured"] == 0, tot


def test_face_region_textured_contact_has_gaps_and_inward_pushes(impl):
    """The MODEL.md default on the same placements: centres behind a concave crease get no contact, and a
    face contact from behind an acute textured edge pushes an outside centre inwards."""
    tot = run_random_textured(7, 60, 12, textured_contact="face_region")
    assert tot["no_textured"] > 0 and tot["pushed_in"] > 0, tot


# --------------------------------------------------------------------------------------------
# flat faces: exactly one contact
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("textured_contact", ["face_region", "nearest"])
def test_flat_face_exactly_one_contact(impl, textured_contact):
    """Affine states keep every box face flat: a centre over a face whose surroundings within r are that
    face alone meets exactly one triangle, in front of it (textured or not) and, textured, behind it."""
    rng = np.random.default_rng(11)
    checked = behind = 0
    while checked < 300:
        x, lat = random_state(rng, dims=(3, 3, 3), noise=0.0)
        tris = lat["tris"]
        for _ in range(40):
            radius = rng.uniform(0.05, 0.3) * SPACING
            h_max = 0.6 * radius
            f = rng.integers(len(tris))
            a, b, c = x[tris[f]]
            n = np.cross(b - a, c - a)
            n /= np.linalg.norm(n)
            textured = rng.random() < 0.5
            lowered = h_max if textured else 0.0
            height = rng.uniform(-0.9 * lowered, 0.95 * (radius - lowered))
            p = rng.dirichlet(np.ones(3)) @ x[tris[f]] + height * n
            _, d = nearest_surface_points(p[None], x, tris[lat["tri_face"] != lat["tri_face"][f]])
            if d[0] <= radius + h_max:
                continue  # another box face is within reach
            tex = np.ones(len(tris), bool) if textured else None
            _, cs = contact_force(x, lat, p, radius, textured=tex, textures=(uniform_height(), None), h_max=h_max,
                                  textured_contact=textured_contact)
            assert len(cs) == 1 and cs[0]["kind"] == "face", (p, cs)
            assert cs[0]["phi"] == pytest.approx(radius - height - lowered, abs=1e-9)
            checked += 1
            behind += height < 0.0
    assert behind > 30


# --------------------------------------------------------------------------------------------
# continuity along paths
# --------------------------------------------------------------------------------------------

RADIUS = 0.3
H_MAX = 0.2
PATH_STEPS = 300  # centres per path; tools/contact_rules.py --many uses finer paths


def box_state(shear=0.0, bump=0.0):
    """The 3x3x3 box [-1, 1]^3, sheared by x += shear * y (shear 0.5 makes the +X/+Y edge acute, 63 deg),
    with the middle row of top points (grid x = 1, the line x = 0 on top) moved up by ``bump``: a convex
    crease along Z for bump > 0 (a ridge), a concave one for bump < 0 (a valley)."""
    lat = ref.build_lattice(3, 3, 3, SPACING, (0.0, 0.0, 0.0))
    x = lat["points"].copy()
    g = lat["grid"]
    x[(g[:, 1] == 2) & (g[:, 0] == 1), 1] += bump
    x[:, 0] += shear * x[:, 1]
    return x, dict(lat, dims=(3, 3, 3), mirrored=False)


def top_y(xx, bump):
    return 1.0 + bump * (1.0 - np.abs(xx))


def texture_slope(height, normal, h_max, extent):
    """Bounds of the texture's own rates along the surface: |d delta / ds| and |d nt / ds| [1/m] of the
    bilinear lookups (the largest neighbouring texel difference over a texel's width)."""
    w = height.shape[1] / extent
    hgt = height.astype(float)
    dh = max(np.abs(np.diff(hgt, axis=0)).max(), np.abs(np.diff(hgt, axis=1)).max())
    dn = 0.0
    if normal is not None:
        nt = ref.decode_normal(normal)
        dn = max(np.linalg.norm(np.diff(nt, axis=0), axis=-1).max(), np.linalg.norm(np.diff(nt, axis=1), axis=-1).max())
    return h_max * dh / 255.0 * w, dn * w


def path_rate(x, lat, path, radius=RADIUS, **kw):
    """Largest |F(p_{i+1}) - F(p_i)| / |p_{i+1} - p_i| along a polyline of centres, with where it happened."""
    forces = np.array([contact_force(x, lat, p, radius, **kw)[0] for p in path])
    rate = np.linalg.norm(np.diff(forces, axis=0), axis=1) / np.linalg.norm(np.diff(path, axis=0), axis=1)
    i = int(np.argmax(rate))
    return rate[i], path[i], forces


def lipschitz_bound(clearance, radius=RADIUS, h_max=0.0, slopes=(0.0, 0.0), contacts=3):
    """Rate bound of a static penalty contact F = k phi n~: |dphi| <= (1 + |grad delta|) |dp| and
    |dn~| <= (1 / clearance + r |grad nt|) |dp| with phi <= r + h_max, clearance the path's least distance
    to the surface's edges and vertices; summed over at most ``contacts`` contacts."""
    dd, dn = slopes
    return contacts * K_CONTACT * (1.0 + dd + (radius + h_max) * (1.0 / clearance + dn))


def arc_around(centre, n_from, n_to, rho, overshoot=0.35, steps=None):
    """Centres on a circle of radius rho about ``centre``, from n_from to n_to (unit, same plane), going
    ``overshoot`` radians past each end."""
    e1 = n_from
    e2 = n_to - (n_to @ e1) * e1
    e2 /= np.linalg.norm(e2)
    total = np.arccos(np.clip(n_from @ n_to, -1, 1))
    ang = np.linspace(-overshoot, total + overshoot, PATH_STEPS if steps is None else steps)
    return centre + rho * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)


ACUTE_TOP = np.array([0.0, 1.0, 0.0])
ACUTE_SIDE = np.array([1.0, -0.5, 0.0]) / np.hypot(1.0, 0.5)


@pytest.mark.parametrize("feature_test", ["pseudo_normal", "every_face"])
def test_continuous_around_an_acute_edge_and_corner(impl, feature_test):
    x, lat = box_state(shear=0.5)
    rho = 0.6 * RADIUS
    edge_path = arc_around(np.array([1.5, 1.0, 0.3]), ACUTE_TOP, ACUTE_SIDE, rho)
    rate, where, forces = path_rate(x, lat, edge_path, feature_test=feature_test)
    bound = lipschitz_bound(rho)
    lost = np.linalg.norm(forces, axis=1) == 0.0
    if feature_test == "every_face":
        assert rate > bound and lost.any()  # the old rule drops the contact on part of the arc
        return
    assert rate <= bound, (rate, bound, where)
    assert not lost.any()
    # around the acute corner (1.5, 1, 1): top -> side -> front
    corner = np.array([1.5, 1.0, 1.0])
    front = np.array([0.0, 0.0, 1.0])
    path = np.concatenate([arc_around(corner, ACUTE_TOP, ACUTE_SIDE, rho, 0.3, PATH_STEPS // 3),
                           arc_around(corner, ACUTE_SIDE, front, rho, 0.0, PATH_STEPS // 3)[1:],
                           arc_around(corner, front, ACUTE_TOP, rho, 0.3, PATH_STEPS // 3)[1:]])
    rate, where, forces = path_rate(x, lat, path)
    assert rate <= bound and np.all(np.linalg.norm(forces, axis=1) > 0), (rate, bound, where)


@pytest.mark.parametrize("textured", [False, True])
def test_continuous_across_the_top_face_diagonals_and_vertices(impl, textured):
    """Over the flat top face through its shared diagonals and the vertex where six triangles meet, with
    and without the paper_slope texture (height and normal map, both continuous bilinear lookups)."""
    x, lat = box_state()
    height, normal = ref.paper_slope_images(64, H_MAX, 2.0)
    t = np.linspace(0.0, 1.0, PATH_STEPS)[:, None]
    path = np.array([-0.9, 1.0 + 0.02, -0.7]) * (1 - t) + np.array([0.8, 1.0 + 0.02, 0.9]) * t
    kw = {}
    slopes = (0.0, 0.0)
    if textured:
        kw = dict(textured=lat["tri_face"] == "+y", textures=(height, normal), h_max=H_MAX)
        slopes = texture_slope(height, normal, H_MAX, 2.0)
    for tc in ("face_region", "nearest"):
        rate, where, forces = path_rate(x, lat, path, textured_contact=tc, **kw)
        assert rate <= lipschitz_bound(0.5 * RADIUS, h_max=H_MAX, slopes=slopes, contacts=1), (tc, rate, where)
        assert np.all(np.linalg.norm(forces, axis=1) > 0)


CONCAVE_OPEN = ("docs/contact.md, open: in front of a concave crease both faces count, and a face contact ends "
                "with phi > 0 where the centre's projection leaves its triangle (MODEL.md's rule, both feature tests)")


@pytest.mark.parametrize("bump,textured", [(0.3, False), (0.3, True)]
                         + [pytest.param(-0.3, tex, marks=pytest.mark.xfail(strict=True, reason=CONCAVE_OPEN))
                            for tex in (False, True)],
                         ids=["ridge", "ridge-textured", "valley", "valley-textured"])
def test_continuous_over_creases_in_front(impl, bump, textured):
    """Across a convex (ridge) and a concave (valley) crease of the top face, centres 0.6 r in front of the
    (lowered) surface.
    Textured (uniform height: the texture itself is continuous), the face_region rule steps by k delta where
    its untextured edge contact takes over from the lowered face contacts at the ridge; nearest does not."""
    x, lat = box_state(bump=bump)
    xs = np.linspace(-0.6, 0.6, PATH_STEPS)
    delta = H_MAX * 127 / 255 if textured else 0.0  # uniform grey 128
    path = np.stack([xs, top_y(xs, bump) + 0.6 * RADIUS - delta, np.full_like(xs, 0.3)], axis=1)
    kw = dict(textured=lat["tri_face"] == "+y", textures=(uniform_height(128), None), h_max=H_MAX) if textured else {}
    bound = lipschitz_bound(0.5 * RADIUS, h_max=H_MAX)
    rate, where, forces = path_rate(x, lat, path, textured_contact="nearest", **kw)
    assert rate <= bound, (rate, bound, where)
    assert np.all(np.linalg.norm(forces, axis=1) > 0)
    if textured and bump > 0:
        _, _, forces_old = path_rate(x, lat, path, textured_contact="face_region", **kw)
        step = np.linalg.norm(np.diff(forces_old, axis=0), axis=1).max()
        assert step > 0.5 * K_CONTACT * delta  # the step k delta between lowered faces and the unlowered edge


def test_continuous_behind_a_concave_crease_the_wedge(impl):
    """MODEL.md section 5 item 6: a centre behind two textured faces that meet in a valley projects outside
    both. face_region: no contact there, the force drops to zero and back; nearest: one continuous contact."""
    bump = -0.3
    x, lat = box_state(bump=bump)
    xs = np.linspace(-0.6, 0.6, PATH_STEPS)
    path = np.stack([xs, top_y(xs, bump) - 0.08, np.full_like(xs, 0.3)], axis=1)
    kw = dict(textured=lat["tri_face"] == "+y", textures=(uniform_height(64), None), h_max=H_MAX)  # delta 0.15
    bound = lipschitz_bound(0.07, h_max=H_MAX)
    rate, where, forces = path_rate(x, lat, path, textured_contact="nearest", **kw)
    assert rate <= bound, (rate, bound, where)
    counts = [len(contact_force(x, lat, p, RADIUS, textured_contact="nearest", **kw)[1]) for p in path]
    assert set(counts) == {1}
    _, _, forces_old = path_rate(x, lat, path, textured_contact="face_region", **kw)
    assert np.any(np.linalg.norm(forces_old, axis=1) == 0.0)


@pytest.mark.parametrize("textured_contact", ["face_region", "nearest"])
def test_continuous_from_in_front_to_behind_a_textured_face(impl, textured_contact):
    x, lat = box_state()
    height, _ = ref.paper_slope_images(64, H_MAX, 2.0)
    ys = np.linspace(1.0 + 0.1, 1.0 - 0.1, PATH_STEPS)  # delta is about 0.17 there
    path = np.stack([np.full_like(ys, -0.45), ys, np.full_like(ys, 0.2)], axis=1)
    kw = dict(textured=lat["tri_face"] == "+y", textures=(height, None), h_max=H_MAX)
    rate, where, forces = path_rate(x, lat, path, textured_contact=textured_contact, **kw)
    assert rate <= lipschitz_bound(0.2, h_max=H_MAX, slopes=texture_slope(height, None, H_MAX, 2.0), contacts=1)
    assert np.all(np.linalg.norm(forces, axis=1) > 0)


@pytest.mark.xfail(strict=True, reason="docs/contact.md, open: behind a ridge both lowered planes count (the same "
                   "under face_region and nearest), and the second switches on with phi > 0 where the centre's "
                   "projection enters its triangle")
def test_continuous_behind_a_convex_crease(impl):
    bump = 0.3
    x, lat = box_state(bump=bump)
    xs = np.linspace(-0.6, 0.6, PATH_STEPS)
    path = np.stack([xs, top_y(xs, bump) - 0.08, np.full_like(xs, 0.3)], axis=1)
    kw = dict(textured=lat["tri_face"] == "+y", textures=(uniform_height(64), None), h_max=H_MAX)
    rate, where, _ = path_rate(x, lat, path, textured_contact="nearest", **kw)
    assert rate <= lipschitz_bound(0.07, h_max=H_MAX), (rate, where)


# --------------------------------------------------------------------------------------------
# Hunt-Crossley damping
# --------------------------------------------------------------------------------------------


def test_hunt_crossley_ramps_in_and_matches_linear_at_the_reference_depth():
    k, c, ref_depth = 1e4, 10.0, ref.DAMPING_DEPTH_CONTACT
    vn = -5.0  # approaching
    tiny = 1e-9
    lin = ref.penalty_magnitude(k, c, tiny, vn)
    hc = ref.penalty_magnitude(k, c, tiny, vn, "hunt_crossley", ref_depth)
    assert lin == pytest.approx(c * 5.0, rel=1e-6)  # the linear law jumps to c |vn| at first touch
    assert hc == pytest.approx(k * tiny * (1.0 + c * 5.0 / (k * ref_depth)), rel=1e-12)  # Hunt-Crossley: -> 0
    phi = np.array([0.5, 1.0, 2.0]) * ref_depth
    np.testing.assert_allclose(ref.penalty_magnitude(k, c, phi, vn, "hunt_crossley", ref_depth),
                               k * phi - c * (phi / ref_depth) * vn)
    assert ref.penalty_magnitude(k, c, ref_depth, vn, "hunt_crossley", ref_depth) == ref.penalty_magnitude(
        k, c, ref_depth, vn)
    assert ref.penalty_magnitude(k, c, 1e-3, 1e3, "hunt_crossley", ref_depth) == 0.0  # never pulls
    with pytest.raises(ValueError, match="contact_damping"):
        ref.penalty_magnitude(k, c, 1e-3, 0.0, "quadratic")
    # the floor: the same law, its own reference depth
    y = np.array([-2.0 - 1e-9, -2.0 - 1e-3])
    depth = -2.0 - y
    fl = ref.floor_force(y, np.array([-3.0, -3.0]), -2.0, 1e5, 1e2, "hunt_crossley", 1e-3)
    np.testing.assert_allclose(fl, 1e5 * depth + 1e2 * depth / 1e-3 * 3.0, rtol=1e-12)
    np.testing.assert_allclose(ref.floor_force(y, np.array([-3.0, -3.0]), -2.0, 1e5, 1e2), 1e5 * depth + 3e2)
    # the sphere contact uses it on every contact kind
    x, lat = box_state()
    for p in ([0.1, 1.0 + 0.25, 0.2], [1.2, 1.2, 0.1], [1.15, 1.15, 1.15]):
        _, f_s, cs = ref.sphere_contact(x, np.zeros_like(x), lat, np.array(p), np.array([0.0, -2.0, 0.0]), 0.3,
                                        k, c, np.zeros(len(lat["tris"]), bool), contact_damping="hunt_crossley")
        (con,) = cs
        vn = -2.0 * con["normal"][1]
        assert np.linalg.norm(f_s) == pytest.approx(k * con["phi"] - c * con["phi"] / ref_depth * vn, rel=1e-12)


def test_hunt_crossley_paper_run_lands_and_bounces():
    """The paper scene (no texture) with Hunt-Crossley on the sphere and the floor: stable, and the sphere
    lands on the object and is thrown back up as with the linear law."""
    hist = ref.simulate(PAPER_SCENE, {"texture.enabled": False, "simulation.steps": 700,
                                      "contact.damping_model": "hunt_crossley"})["sphere"]
    assert np.all(np.isfinite(hist)) and hist[:, 4].min() < -4.0 and hist[-1, 4] > 0.5


# --------------------------------------------------------------------------------------------
# the paper experiment: face contacts only, so unchanged by the new rules
# --------------------------------------------------------------------------------------------


def test_paper_run_unchanged_by_the_feature_and_textured_rules(monkeypatch):
    kinds = []
    original = ref.sphere_contact

    def recording(*args, **kwargs):
        out = original(*args, **kwargs)
        kinds.extend(c["kind"] for c in out[2])
        return out

    monkeypatch.setattr(ref, "sphere_contact", recording)
    steps = 650  # the sphere lands at about 0.5 s; 1000 steps: tools/contact_rules.py --paper
    new = ref.simulate(PAPER_SCENE, {"simulation.steps": steps, "contact.feature_test": "pseudo_normal",
                                     "contact.textured_contact": "nearest"})["sphere"]
    assert len(kinds) > 20 and set(kinds) == {"face"}
    old = ref.simulate(PAPER_SCENE, {"simulation.steps": steps, "contact.feature_test": "every_face",
                                     "contact.textured_contact": "face_region"})["sphere"]
    np.testing.assert_array_equal(new, old)


# --------------------------------------------------------------------------------------------
# building blocks of the rules
# --------------------------------------------------------------------------------------------


def test_vectorised_closest_points_match_ericson_and_brute_force():
    rng = np.random.default_rng(4)
    tri = rng.normal(size=(200, 3, 3))
    for _ in range(20):
        p = rng.normal(size=3) * 2.0
        q, w, region = ref.closest_points_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
        for f in range(len(tri)):
            q1, w1 = ref.closest_point_triangle(p, *tri[f])
            np.testing.assert_allclose(q[f], q1, atol=1e-12)
            np.testing.assert_array_equal(w[f] != 0.0, w1 != 0.0)
            assert (np.count_nonzero(w[f]), region[f] == 0) in ((1, False), (2, False), (3, True))
        _, d = nearest_surface_points(p[None], tri.reshape(-1, 3), np.arange(600).reshape(-1, 3))
        assert d[0] == pytest.approx(np.linalg.norm(p - q, axis=1).min(), abs=1e-12)


def test_pseudo_normals_of_a_box_edge_and_corner():
    x, lat = box_state()
    topo, tris = lat["topology"], lat["tris"]
    corner = int(np.flatnonzero(np.all(x == 1.0, axis=1))[0])  # (+1, +1, +1), 2 or 1 triangles per face
    n = ref.pseudo_normal(x, tris, topo["vertex_tris"][corner], ("vertex", corner))
    np.testing.assert_allclose(n, np.full(3, np.pi / 2), atol=1e-12)  # 90 degrees per box face
    edge_point = int(np.flatnonzero(np.all(x == [1.0, 1.0, 0.0], axis=1))[0])
    ident = min(corner, edge_point), max(corner, edge_point)
    np.testing.assert_allclose(ref.pseudo_normal(x, tris, topo["edge_tris"][ident], ("edge", ident)), [1, 1, 0],
                               atol=1e-12)
    with pytest.raises(ValueError, match="feature_test"):
        ref.sphere_contact(x, np.zeros_like(x), lat, np.ones(3) * 1.1, np.zeros(3), 0.3, 1e4, 10.0,
                           np.zeros(len(tris), bool), feature_test="all_faces")
    with pytest.raises(ValueError, match="textured_contact"):
        ref.sphere_contact(x, np.zeros_like(x), lat, np.ones(3) * 1.1, np.zeros(3), 0.3, 1e4, 10.0,
                           np.zeros(len(tris), bool), textured_contact="closest")
