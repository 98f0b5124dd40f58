"""Fracture and cutting (issue 21, docs/cutting.md): breaking limits in closed form, a cut box in two pieces that
separate, conservation through a cut, a closed outward surface after random cuts, the float64 reference on a
scripted cut and on a fracture scene, every device."""

from collections import Counter

import numpy as np
import pytest
import reference as ref
from conftest import DEVICES, ROOT
from cut_scenes import CUT_SCENE

import warp_rheo as wr
from warp_rheo.fracture import components
from warp_rheo.scene import SceneError, scene_from_dict

# a small free box (no gravity, no floor, no sphere), float64
FREE = {"object": {"points_per_side": [4, 4, 4], "spacing": 0.5, "center": [0.0, 0.0, 0.0], "mass": 10.0},
        "simulation": {"precision": "float64", "gravity": [0.0, 0.0, 0.0]}, "floor": {"enabled": False},
        "sphere": {"enabled": False}}


def scene(**sections):
    tables = {k: dict(v) for k, v in FREE.items()}
    for name, table in sections.items():
        tables.setdefault(name, {}).update(table)
    return scene_from_dict(tables)


def stretched(sim, factors):
    """Put every point at its rest position scaled about the centre by ``factors`` (x, y, z), at rest."""
    p = sim.model.rest_points(0)
    c = p.mean(0)
    q = c + (p - c) * np.asarray(factors)
    sim.state.particle_q.assign(q[None].astype(sim.state.particle_q.numpy().dtype))


# ---- breaking limits ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("side", [1.0 - 1e-9, 1.0 + 1e-9])
def test_an_edge_at_its_strain_limit_breaks_and_one_below_does_not(device, side):
    """The lattice stretched by 1 + s along x: the x edges have strain s exactly, a face diagonal in xy or xz
    sqrt(((1 + s)^2 + 1) / 2) - 1 < s, the others less. With max_strain = s (1 -+ 1e-9) exactly the x edges break
    (1 - 1e-9: they are past it) or none (1 + 1e-9: just below); a tet goes with its x edge: the 4 corner tets of
    each cell, the central one (only face diagonals) stays."""
    s = 0.2
    sim = wr.Simulator(scene(fracture={"enabled": True, "max_strain": s * side}), device=device)
    stretched(sim, (1.0 + s, 1.0, 1.0))
    sim.step(1)  # the edges break in this step's edge kernel ...
    tets_after_one = sim.state.tet_active.numpy().sum()
    nx, ny, nz = sim.model.lattice.dims
    cells = (nx - 1) * (ny - 1) * (nz - 1)
    edges = sim.model.lattice.edges
    pts = sim.model.rest_points(0)
    along_x = np.isclose(np.abs(pts[edges[:, 1], 0] - pts[edges[:, 0], 0]), 0.5) & np.isclose(
        np.linalg.norm(pts[edges[:, 1]] - pts[edges[:, 0]], axis=1), 0.5)
    active = sim.state.edge_active.numpy()[0].astype(bool)
    if side < 1.0:
        assert along_x.sum() == (nx - 1) * ny * nz
        np.testing.assert_array_equal(active, ~along_x)
        assert sim.edges_broken()[0] == along_x.sum()
        sim.step(1)  # ... their tets at the next step's start
        assert sim.state.tet_active.numpy().sum() == cells and tets_after_one == 5 * cells
    else:
        assert active.all() and sim.edges_broken()[0] == 0
        assert sim.state.tet_active.numpy().sum() == 5 * cells


@pytest.mark.parametrize("side", [1.0 - 1e-9, 1.0 + 1e-9])
def test_an_edge_at_its_plastic_limit_breaks_and_one_below_does_not(side):
    """Every edge at strain e (uniform scaling) with Voigt fraction a: its series damper's permanent elongation is
    |(1 - a)(1 + e) - (1 - a0)| in rest lengths; a limit just under it breaks every edge, just over it none."""
    e, a, a0 = 0.1, 0.3, 0.5
    plastic = abs((1.0 - a) * (1.0 + e) - (1.0 - a0))
    sim = wr.Simulator(scene(fracture={"enabled": True, "max_plastic": plastic * side}), device="cpu")
    stretched(sim, (1.0 + e,) * 3)
    sim.state.edge_voigt_fraction.fill_(a)
    sim.step(1)
    broken = sim.edges_broken()[0]
    assert broken == (len(sim.model.lattice.edges) if side < 1.0 else 0)
    if side < 1.0:
        sim.step(1)  # their tets go at the next step's start
    assert sim.state.tet_active.numpy().sum() == (0 if side < 1.0 else len(sim.model.lattice.tets))


def test_no_fracture_no_new_kernels():
    """A scene without [fracture] or [blade] launches exactly what it did: no fracture pass, the element kernels
    of Features.fracture = False."""
    from warp_rheo.kernels.edges import _edge_kernel

    sim = wr.Simulator(wr.load_scene(ROOT / "scenes" / "paper_sphere_drop.toml"), device="cpu", path="scatter")
    assert not sim.model.features.fracture
    names = [ln.name for ln in sim.launches()]
    assert not any(n in names for n in ("blade_edges", "break_tets", "fracture_step"))
    f = sim.model.features
    edge = next(ln for ln in sim.launches() if ln.name == "edge_forces")
    assert edge.kernel is _edge_kernel(f.scalar, f.axial, f.force_clamp, True, True, True)
    assert sim.edges_broken().tolist() == [0]
    assert len(sim.surface_triangles()) == len(sim.model.lattice.tris)


# ---- a cut in two ---------------------------------------------------------------------------------------------
BLADE = {"enabled": True, "a": [0.05, 1.5, -2.0], "b": [-0.05, 1.5, 2.0], "velocity": [0.0, -20.0, 0.0],
         "start": 0.01, "stop": 0.16}  # through the box (y -0.75 .. 0.75) between the planes x = -0.25 and 0.25


def pieces(sim):
    lat = sim.model.lattice
    return components(lat.tets, sim.state.tet_active.numpy()[0], lat.point_count)


@pytest.mark.parametrize("device", DEVICES)
def test_a_cut_through_the_box_makes_two_pieces_that_separate(device):
    sim = wr.Simulator(scene(blade=BLADE), device=device)
    sim.step(200)
    labels = pieces(sim)
    assert labels.max() + 1 == 2
    # no active edge joins the pieces: nothing holds them together
    edges = sim.model.lattice.edges
    on = sim.state.edge_active.numpy()[0].astype(bool)
    ends = labels[edges[on]]
    assert not np.any((ends[:, 0] >= 0) & (ends[:, 1] >= 0) & (ends[:, 0] != ends[:, 1]))
    # the two halves pushed apart (0.5 m/s each way along x) drift apart freely: their gap grows by 2 v t
    p = sim.points()
    left = labels == (0 if p[labels == 0, 0].mean() < 0 else 1)
    right = (labels >= 0) & ~left
    v = sim.velocities()
    v[left, 0] -= 0.5
    v[right, 0] += 0.5
    sim.state.particle_qd.assign(v[None])

    def gap():
        q = sim.points()
        return q[right, 0].min() - q[left, 0].max()

    g0 = gap()
    sim.step(200)
    assert gap() - g0 == pytest.approx(2 * 0.5 * 0.2, abs=0.05)
    # the same push on the uncut box stretches it and it pulls back: no such drift
    whole = wr.Simulator(scene(), device=device)
    v = whole.velocities()
    v[left, 0] -= 0.5
    v[right, 0] += 0.5
    whole.state.particle_qd.assign(v[None])
    q0 = whole.points()
    whole.step(200)
    q1 = whole.points()
    assert (q1[right, 0].min() - q1[left, 0].max()) - (q0[right, 0].min() - q0[left, 0].max()) < 0.1


@pytest.mark.parametrize("device", DEVICES)
def test_a_cut_conserves_mass_and_momentum(device):
    """No gravity, no floor: a moving, deforming box cut in two keeps its mass and its momentum (every force left
    is internal and pairwise; no point is removed)."""
    sim = wr.Simulator(scene(blade=BLADE), device=device)
    rng = np.random.default_rng(3)
    v = 0.3 * rng.standard_normal((sim.model.lattice.point_count, 3)) + [0.2, -0.1, 0.05]
    sim.state.particle_qd.assign(v[None])
    inv_mass = sim.model.particle_inv_mass.numpy()[0].copy()
    m = 1.0 / inv_mass

    def momentum():
        return (m[:, None] * sim.velocities()).sum(0)

    p0 = momentum()
    sim.step(200)
    assert sim.edges_broken()[0] > 0 and pieces(sim).max() + 1 == 2
    np.testing.assert_allclose(momentum(), p0, atol=1e-9 * np.abs(m[:, None] * v).sum())
    np.testing.assert_array_equal(sim.model.particle_inv_mass.numpy()[0], inv_mass)
    assert sim.points().shape[0] == len(m)


def closed_and_outward(sim):
    tris = sim.surface_triangles()
    sides = Counter(tuple(sorted((int(t[k]), int(t[(k + 1) % 3])))) for t in tris for k in range(3))
    assert set(sides.values()) == {2}, Counter(sides.values())
    # every directed side once: the two triangles of a side run it in opposite directions (consistent winding)
    directed = Counter((int(t[k]), int(t[(k + 1) % 3])) for t in tris for k in range(3))
    assert set(directed.values()) == {1}
    labels = pieces(sim)
    p = sim.points()
    vol = np.einsum("ij,ij->i", p[tris[:, 0]], np.cross(p[tris[:, 1]], p[tris[:, 2]])) / 6.0
    comp = labels[tris[:, 0]]
    assert (comp >= 0).all()
    for c in range(labels.max() + 1):
        assert vol[comp == c].sum() > 0.0
    return labels.max() + 1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_cuts_leave_a_closed_outward_surface(seed):
    """Three cuts by set_blade, each a random plane swept in one step through the box: the active surface (faces of
    active tets no other active tet shares) is closed (every side in exactly two triangles, run both ways) and
    outward (positive enclosed volume of each piece)."""
    rng = np.random.default_rng(seed)
    sim = wr.Simulator(scene(blade={"enabled": True}), device="cpu")  # a blade moved only by set_blade
    assert closed_and_outward(sim) == 1
    for _ in range(3):
        u = rng.standard_normal(3)
        u /= np.linalg.norm(u)
        w = np.cross(u, rng.standard_normal(3))
        w /= np.linalg.norm(w)
        c = 0.3 * rng.standard_normal(3)
        sim.set_blade(c - 2 * w - 2 * u, c - 2 * w + 2 * u, sweep=False)
        sim.set_blade(c + 2 * w - 2 * u, c + 2 * w + 2 * u)
        sim.step(2)
        closed_and_outward(sim)
    assert sim.edges_broken()[0] > 0


def test_set_blade_places_then_sweeps():
    """The first set_blade only places the blade; the next sweeps from there and severs what it crosses."""
    sim = wr.Simulator(scene(blade={"enabled": True}, fracture={"enabled": True, "max_strain": 10.0}), device="cpu")
    sim.set_blade([0.1, 2.0, -2.0], [0.1, 2.0, 2.0])
    sim.step(3)
    assert sim.edges_broken()[0] == 0
    sim.set_blade([0.1, -2.0, -2.0], [0.1, -2.0, 2.0])
    sim.step(2)  # the edges break in the first, their tets go at the second's start
    assert pieces(sim).max() + 1 == 2
    saved = sim.save_state()
    sim.reset()  # the state's flags go back with it: whole again
    assert sim.edges_broken()[0] == 0 and pieces(sim).max() + 1 == 1 and sim.state.blade_mode.numpy()[0] == 1
    sim.load_state(saved)
    assert pieces(sim).max() + 1 == 2


# ---- the float64 reference ------------------------------------------------------------------------------------

COLUMN_SCENE = """
[simulation]
precision = "float64"
[object]
points_per_side = [3, 7, 3]
spacing = 0.25
center = [0.0, -1.2, 0.0]
mass = 10.0
[material]
kv = 100.0
cd = 500.0
k_area = 20.0
k_volume = 20.0
[sphere]
enabled = false
[texture]
enabled = false
[fracture]
enabled = true
max_strain = 0.1
max_plastic = 0.05
"""


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("which", ["cut", "column"])
def test_matches_the_float64_reference(tmp_path, device, which):
    """A scripted cut and a fracture scene (a column falling and tearing on the floor): Warp float64 on the
    scatter and the fused path = the float64 reference, every point to 1e-9 m, the same edges and tets gone."""
    path = tmp_path / f"{which}.toml"
    path.write_text(CUT_SCENE if which == "cut" else COLUMN_SCENE)
    steps = 300
    r = ref.simulate(path, steps=steps)
    assert (~r["edge_active"]).sum() > 0 and (~r["tet_active"]).sum() > 0
    for p in ("scatter", "fused"):
        sim = wr.Simulator(wr.load_scene(path), device=device, path=p)
        sim.step(steps)
        lat = sim.model.lattice
        # the two lattices list their edges in different orders: match them by their end points
        n = lat.point_count
        key = lambda e, n=n: np.minimum(e[:, 0], e[:, 1]).astype(np.int64) * n + np.maximum(e[:, 0], e[:, 1])  # noqa: E731
        ref_key = key(r["lattice"]["edges"])
        order = np.argsort(ref_key)
        to_ref = order[np.searchsorted(ref_key[order], key(lat.edges))]
        np.testing.assert_array_equal(np.sort(lat.edges, 1),
                                      np.sort(r["lattice"]["edges"][to_ref], 1))
        np.testing.assert_array_equal(lat.tets, r["lattice"]["tets"])
        np.testing.assert_array_equal(sim.state.edge_active.numpy()[0].astype(bool), r["edge_active"][to_ref])
        np.testing.assert_array_equal(sim.state.tet_active.numpy()[0].astype(bool), r["tet_active"])
        np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9, rtol=0)
        np.testing.assert_allclose(sim.voigt_fraction(), r["voigt_fraction"][to_ref], atol=1e-9, rtol=0)


@pytest.mark.parametrize("which", ["cut", "column"])
def test_gpu_layout_on_the_cpu_matches_the_serial_one(tmp_path, which):
    """The fracture pass's parallel layout (a thread an element: the GPU's) run on the CPU = its serial one (a
    thread a world), on the fused path: the same edges break, the same points."""
    path = tmp_path / f"{which}.toml"
    path.write_text(CUT_SCENE if which == "cut" else COLUMN_SCENE)
    out = []
    for serial in (True, False):
        sim = wr.Simulator(wr.load_scene(path), device="cpu", path="fused")
        sim.serial = serial
        assert any(ln.name == ("fracture_step" if serial else "break_tets") for ln in sim.launches())
        sim.step(300)
        out.append((sim.state.edge_active.numpy().copy(), sim.state.face_side.numpy().copy(), sim.points()))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])
    np.testing.assert_allclose(out[0][2], out[1][2], atol=1e-12, rtol=0)


def test_float32_cut_on_every_device():
    """The cut box in float32: the same two pieces on every device (CPU and CUDA agree on what the blade cut)."""
    got = []
    for device in DEVICES:
        sim = wr.Simulator(scene(blade=BLADE, simulation={"precision": "float32"}), device=device)
        sim.step(200)
        got.append((sim.state.edge_active.numpy()[0].copy(), sim.points()))
        assert pieces(sim).max() + 1 == 2
    for edges, pts in got[1:]:
        np.testing.assert_array_equal(edges, got[0][0])
        np.testing.assert_allclose(pts, got[0][1], atol=1e-4)


# ---- bad input ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("tables,match", [
    ({"fracture": {"enabled": True}}, "fracture.enabled"),
    ({"fracture": {"max_strain": -1.0}}, "fracture.max_strain"),
    ({"blade": {"enabled": True, "a": [0, 1, 0], "b": [0, 1, 0]}}, "blade.a"),
    ({"blade": {"enabled": True, "start": 1.0, "stop": 0.5}}, "blade.stop"),
])
def test_bad_tables_are_one_line(tables, match):
    with pytest.raises(SceneError, match=match):
        scene(**tables)


def test_refused_combinations():
    with pytest.raises(ValueError, match="euler"):
        wr.Simulator(scene(blade=BLADE, simulation={"integrator": "rk4"}), device="cpu")
    with pytest.raises(ValueError, match="fracture"):
        wr.Simulator(scene(blade=BLADE), device="cpu", path="lattice")
    sim = wr.Simulator(scene(fracture={"enabled": True, "max_strain": 1.0}), device="cpu", path="fused")
    with pytest.raises(ValueError, match="set_blade"):
        sim.set_blade([0, 0, 0], [1, 0, 0])
    cut = wr.Simulator(scene(blade=BLADE), device="cpu")
    with pytest.raises(ValueError, match="differ"):
        cut.set_blade([0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="finite"):
        cut.set_blade([0, np.nan, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="world"):
        cut.set_blade([0, 0, 0], [1, 0, 0], world=3)


# ---- USD ------------------------------------------------------------------------------------------------------
def canonical(tris):
    """Triangles as sorted rows, each rotated to start at its lowest vertex (its winding kept)."""
    tris = np.asarray(tris)
    k = tris.argmin(1)
    rolled = np.stack([tris[np.arange(len(tris)), (k + j) % 3] for j in range(3)], 1)
    return rolled[np.lexsort(rolled.T[::-1])]


@pytest.mark.parametrize("background", [False, "process"])
def test_usd_time_samples_the_changing_surface(tmp_path, background):
    """A cut recorded to USD: the surface's face indices (and the volume's tets) are time-sampled where the topology
    changed, the last sample is the simulator's active surface; the points keep one sample a frame."""
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    from warp_rheo.usd_io import UsdRecorder

    sim = wr.Simulator(scene(blade=BLADE), device="cpu")
    rec = UsdRecorder(sim, tmp_path / "cut.usda", every=10, background=background)
    sim.run(200, on_chunk=rec.on_chunk, chunk=10)
    path = rec.finish()
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Object/Surface"))
    indices = mesh.GetFaceVertexIndicesAttr()
    samples = indices.GetTimeSamples()
    assert 2 < len(samples) < 21 and samples[0] == 0.0
    np.testing.assert_array_equal(canonical(np.array(indices.Get(samples[0])).reshape(-1, 3)),
                                  canonical(sim.model.lattice.tris))
    last = np.array(indices.Get(samples[-1])).reshape(-1, 3)
    np.testing.assert_array_equal(last, sim.surface_triangles())
    assert len(mesh.GetFaceVertexCountsAttr().Get(samples[-1])) == len(last)
    tets = UsdGeom.TetMesh(stage.GetPrimAtPath("/World/Object/Volume")).GetTetVertexIndicesAttr().Get(20.0)
    assert len(tets) == sim.state.tet_active.numpy().sum()
    assert len(mesh.GetPointsAttr().GetTimeSamples()) == 21


# ---- the built-in scenes and the energy check -----------------------------------------------------------------
def test_broken_elements_hold_no_energy():
    """The run's energy check counts only the elements still acting: every edge broken, no edge, area or volume
    energy is left however stretched the box is."""
    from warp_rheo.energy import EnergyMonitor

    sim = wr.Simulator(scene(fracture={"enabled": True, "max_strain": 0.05}), device="cpu")
    stretched(sim, (1.3, 1.3, 1.3))
    before = EnergyMonitor(sim).parts()
    assert before["edges"] > 0 and before["volume"] > 0
    sim.step(2)
    after = EnergyMonitor(sim).parts()
    assert sim.edges_broken()[0] == len(sim.model.lattice.edges)
    assert after["edges"] == after["area"] == after["volume"] == 0.0


@pytest.mark.parametrize("name,pieces_at_least", [("cut_box", 2), ("column_collapse", 2)])
def test_builtin_scenes_run_and_fall_apart(tmp_path, name, pieces_at_least):
    """`warp-rheo run` of each scene with its USD: no error (the energy check included), and the object ends in
    pieces."""
    pytest.importorskip("pxr")
    from warp_rheo.cli import main

    path = ROOT / "scenes" / f"{name}.toml"
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet", "--usd", str(tmp_path / "s.usda")]) == 0
    assert (tmp_path / "s.usda").is_file()
    sc = wr.load_scene(path)
    sim = wr.Simulator(sc, device="cpu")
    sim.step(sc.simulation.steps)
    assert not sim.failures() and pieces(sim).max() + 1 >= pieces_at_least


def test_each_world_breaks_its_own_edges(tmp_path):
    """Two worlds of a batch (the tearing column, two stiffnesses) break their own edges: each world's flags and
    points equal its run alone."""
    path = tmp_path / "column.toml"
    path.write_text(COLUMN_SCENE)
    worlds = [wr.load_scene(path, {"material.kv": kv}) for kv in (100.0, 300.0)]
    batch = wr.Simulator(worlds, device="cpu", path="fused")
    batch.step(250)
    flags = batch.state.edge_active.numpy()
    assert (flags[0] != flags[1]).any()
    for w, sc in enumerate(worlds):
        alone = wr.Simulator(sc, device="cpu", path="fused")
        alone.step(250)
        np.testing.assert_array_equal(flags[w], alone.state.edge_active.numpy()[0])
        np.testing.assert_array_equal(batch.state.face_side.numpy()[w], alone.state.face_side.numpy()[0])
        np.testing.assert_allclose(batch.points(w), alone.points(), atol=1e-12, rtol=0)
