"""The lattice path of a cell-masked lattice (a mesh object voxelised into its bounding grid, issue 18): a thread
per active column segment, the cells' edges and tets by the tables of ``kernels.lattice.mask_tables``, each
element's own rest data (a snapped surface). In float64 it computes the fused path's step (summation order only);
a box given as a mesh keeps the box's kernel. CUDA runs take ``WARP_RHEO_TEST_DEVICES``."""

import numpy as np
import pytest
import trimesh
from conftest import ROOT
from warp_rheo.kernels.lattice import MASK_CELL, MASK_EDGE, MASK_REGULAR, MASK_ROWS, mask_tables

import warp_rheo as wr
from warp_rheo.paper import PAPER_SCENE
from warp_rheo.shapes import lattice_from_mask

SHAPES = {  # coarse (tens to a few hundred cells), so that a run takes a second
    "organ_drop": {"object.spacing": 0.45},
    "torus_drop": {"object.spacing": 0.3, "simulation.substeps": 1, "simulation.dt": 5e-4,
                   "sphere.position": [0.0, -0.8, 0.0], "sphere.half_length": 0.25},
    "pudding_drop": {"object.spacing": 0.4},
}
STEPS = 300


def _scene(name, over=None):
    return wr.load_scene(ROOT / "scenes" / f"{name}.toml",
                         {**SHAPES[name], "simulation.precision": "float64", **(over or {})})


def _run(scene, device, path, segment=None, serial=True, steps=STEPS):
    sim = wr.Simulator(scene, device=device, path=path, lattice_segment=segment)
    assert sim.path == path
    if not serial:
        sim.serial = False  # the GPU's thread layout, on the CPU
    q = sim.run(steps).sphere_q
    return sim, (q, sim.points(), sim.voigt_fraction())


def _assert_same(a, b, atol=1e-9):
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, atol=atol, rtol=0)  # [m] (and the Voigt fractions)


# ---- the tables ---------------------------------------------------------------------------------------------------

def _check_tables(lat, segment):
    t = mask_tables(lat, segment)
    nx, ny, nz = lat.dims
    table, codes, seg = t["cell_table"], t["segments"], t["segment"]
    A = len(codes)
    assert table.shape == (MASK_ROWS, seg * A)
    # every edge of the lattice is owned by exactly one cell slot, every active cell appears once
    ids = table[MASK_EDGE:MASK_EDGE + 6]
    assert np.array_equal(np.sort(ids[ids >= 0]), np.arange(len(lat.edges)))
    cells = table[MASK_CELL]
    assert np.array_equal(np.sort(cells[cells >= 0]), np.arange(lat.cell_count))
    # each slot's edges are its cell's by the box rule: from its origin (axis) / the diagonal of the split
    slot = np.arange(seg * A)
    i, dz = slot % A, slot // A
    x, y, s = codes[i] % nx, codes[i] // nx % ny, codes[i] // (nx * ny)
    start, end = t["columns"][0][y * nx + x], t["columns"][1][y * nx + x]
    z = start + s * seg + dz
    inside = z < end
    assert np.all(table[:, ~inside][:MASK_REGULAR] == -1) and np.all(table[MASK_REGULAR, ~inside] == 0)
    assert t["slots"] == inside.sum()
    g = (z * ny + y) * nx + x
    strides = (1, nx, nx * ny)
    gi = lat.grid_index
    for k in range(6):
        has = ids[k] >= 0
        e = lat.edges[ids[k][has]]
        a, b = np.minimum(gi[e[:, 0]], gi[e[:, 1]]), np.maximum(gi[e[:, 0]], gi[e[:, 1]])
        origin = g[has]
        if k < 3:
            assert np.array_equal(a, origin) and np.array_equal(b, origin + strides[k])
        else:
            u, v = [strides[j] for j in range(3) if j != k - 3]
            even = ((x + y + z)[has] & 1) == 0
            assert np.array_equal(np.where(even, origin, origin + u), a)
            assert np.array_equal(np.where(even, origin + u + v, origin + v), b)
    # the active cells of the table are the mask's, at their own slots
    mz, my, mx = np.nonzero(lat.cell_mask)
    c = cells >= 0
    assert np.array_equal(np.sort(g[c]), (mz * ny + my) * nx + mx)
    # segments left out own nothing: every element of the lattice is in a launched segment (checked above), and
    # a launched segment owns something; a launch per parity group (the threads of a warp run one split)
    assert ((ids >= 0).any(0) | c).reshape(seg, A).any(0).all()
    parity = (x + y + z)[:A] & 1
    assert np.all(np.diff(parity) >= 0)
    # a column's segments start at its lowest owner and end past its highest: every slot below / above is empty
    own_any = np.zeros(nx * ny * nz, dtype=bool)
    own_any[g[inside & ((ids >= 0).any(0) | c)]] = True
    own_any = own_any.reshape(nz, ny, nx)
    has_col = own_any.any(0).ravel()
    lo = np.argmax(own_any, 0).ravel()
    hi = nz - np.argmax(own_any[::-1], 0).ravel()
    assert np.array_equal(t["columns"][0][has_col], lo[has_col])
    assert np.array_equal(t["columns"][1][has_col], hi[has_col])
    # the grid <-> point maps
    assert np.array_equal(t["grid_point"][t["point_grid"]], np.arange(lat.point_count))
    return t


@pytest.mark.parametrize("segment", [1, 2, 3, 100])
def test_mask_tables_cover_each_element_once_random_masks(segment):
    rng = np.random.default_rng(segment)
    for shape in ((4, 5, 6), (1, 3, 2), (7, 2, 5)):
        mask = rng.random(shape) < 0.45
        mask[0, 0, 0] = True
        lat = lattice_from_mask(mask, 0.5, (0.0, 0.0, 0.0))
        t = _check_tables(lat, segment)
        assert t["cells"] == mask.sum()


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_mask_tables_of_the_example_shapes(name):
    sim = wr.Simulator(_scene(name), device="cpu", path="fused")
    lat = sim.model.lattice
    assert not lat.cell_mask.all() and sim.model.lattice_masked
    for segment in (1, 4, lat.dims[2]):
        t = _check_tables(lat, segment)
        if segment == 1:  # segments without an element are never launched
            assert len(t["segments"]) < lat.dims[0] * lat.dims[1] * lat.dims[2]


@pytest.mark.parametrize("snap", [True, False])
def test_regular_cells_are_those_off_the_snapped_surface(snap):
    """A cell reads the class constants only where each of its elements has them: the snapped surface's cells
    read their own (some, not all, cells); a staircase (snap = false) is regular throughout."""
    sim = wr.Simulator(_scene("organ_drop", {"object.snap_surface": snap, "object.spacing": 0.3}), device="cpu",
                       path="lattice", lattice_segment=2)
    info = sim.step_path.mask_info
    table = sim.step_path.grid.cell_table.numpy()
    owns = (table[MASK_EDGE:MASK_CELL + 1] >= 0).any(0)
    regular = table[MASK_REGULAR] != 0
    if snap:
        assert 0 < info["regular_slots"] < owns.sum()
        # every tet of a regular cell has the class's rest volume (the closed form of kernels/lattice.py)
        rows = sim.step_path.grid.rest.numpy()[0]
        x = table[MASK_CELL][regular & (table[MASK_CELL] >= 0)]
        v0 = sim.model.tet_rest_volume.numpy()[0].reshape(-1, 5)[x]
        assert np.all(np.isin(np.round(v0 / rows[2:12].min(), 9), np.round(rows[2:12] / rows[2:12].min(), 9)))
    else:
        assert regular[owns].all()


def test_mask_tables_refuse_a_lattice_that_is_not_the_masked_box():
    lat = lattice_from_mask(np.ones((2, 2, 3), dtype=bool) & (np.arange(3) < 2), 1.0, (0.0, 0.0, 0.0))
    bad = lat.edges.copy()
    bad[0] = bad[1]
    lat.edges = bad
    with pytest.raises(ValueError, match="same owner"):
        mask_tables(lat, 1)
    lat = lattice_from_mask(np.ones((2, 2, 3), dtype=bool) & (np.arange(3) < 2), 1.0, (0.0, 0.0, 0.0))
    lat.tets = lat.tets[:, [1, 0, 2, 3]]
    with pytest.raises(ValueError, match="5-tet split"):
        mask_tables(lat, 1)


# ---- the step: the fused path's, in float64 -----------------------------------------------------------------------

LAYOUTS = [(None, True), (1, False), (2, False), (3, True), (100, False)]  # (segment, serial)


@pytest.mark.parametrize("segment,serial", LAYOUTS)
@pytest.mark.parametrize("name", sorted(SHAPES))
def test_masked_lattice_step_matches_fused(name, segment, serial):
    """Organ, torus (a capsule on it), pudding, snapped surfaces: serial and the GPU layout on the CPU, column
    segments of 1, 2, 3 and the whole column (their seams), equal to the fused path to 1e-9 m."""
    scene = _scene(name)
    _, ref = _run(scene, "cpu", "fused")
    sim, got = _run(scene, "cpu", "lattice", segment=segment, serial=serial)
    assert sim.step_path.masked and sim.model.lattice.snap["moved"] > 0
    names = [ln.name for ln in sim.launches()]
    assert names[0].startswith("lattice_forces[masked")
    _assert_same(got, ref)
    assert np.abs(ref[1] - sim.model.rest_points()).max() > 1e-3  # it moved


FEATURES = [{"object.snap_surface": False},
            {"material.shape_forces": "gradient", "material.voigt_damping": "axial",
             "material.paper_force_clamp": True},
            {"simulation.substeps": 2, "floor.friction": 0.3, "pointer.enabled": True},
            {"sphere.enabled": False, "material.k_area": 0.0},  # the cell kernel takes the step snapshot
            {"texture.enabled": False, "object.mass_distribution": "volume"}]


@pytest.mark.parametrize("serial", [True, False])
@pytest.mark.parametrize("over", FEATURES)
def test_masked_lattice_step_matches_fused_feature_sets(over, serial):
    scene = _scene("pudding_drop", over)
    _, ref = _run(scene, "cpu", "fused")
    sim, got = _run(scene, "cpu", "lattice", segment=3, serial=serial)
    assert sim.step_path.masked
    if "sphere.enabled" in over:
        assert [ln.name.split("[")[0] for ln in sim.launches()] == ["lattice_forces", "update_step"]
    _assert_same(got, ref)


def test_masked_lattice_step_batched_worlds():
    """Several worlds of one mesh object (their own materials), on the GPU layout: each the fused path's."""
    base = _scene("organ_drop")
    worlds = [base.with_overrides({"material.kv": kv, "material.k_volume": kvol})
              for kv, kvol in ((800.0, 100.0), (1200.0, 60.0), (1000.0, 150.0))]
    _, ref = _run(worlds, "cpu", "fused", steps=200)
    sim, got = _run(worlds, "cpu", "lattice", segment=2, serial=False, steps=200)
    assert sim.model.worlds == 3
    _assert_same(got, ref)


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_masked_lattice_step_on_each_device(device, name):
    """CPU and CUDA (``WARP_RHEO_TEST_DEVICES``): the device's own layout, float64, equal to the fused path."""
    scene = _scene(name)
    _, ref = _run(scene, "cpu", "fused")
    for segment in (1, 4):
        sim, got = _run(scene, device, "lattice", segment=segment)
        assert sim.step_path.masked
        _assert_same(got, ref)


def test_box_given_as_mesh_keeps_the_box_kernel(tmp_path):
    """A box mesh fills its grid: the box's cell kernel, and the box's lattice-path result."""
    box = trimesh.creation.box(extents=(3.0, 3.0, 3.0))
    box.apply_translation((-1.0, 0.0, 0.0))
    box.export(tmp_path / "box.obj")
    over = {"simulation.precision": "float64", "texture.enabled": False}
    scene = wr.load_scene(PAPER_SCENE, over).to_dict()
    del scene["object"]["points_per_side"], scene["object"]["center"]
    scene["object"]["mesh"] = str(tmp_path / "box.obj")
    _, ref = _run(wr.load_scene(PAPER_SCENE, over), "cpu", "lattice", steps=200)
    sim, got = _run(wr.scene_from_dict(scene), "cpu", "lattice", steps=200)
    assert not sim.step_path.masked and not sim.model.lattice_masked
    assert not any("masked" in ln.name for ln in sim.launches())
    _assert_same(got, ref, atol=1e-12)


def test_auto_path_takes_the_masked_lattice_where_the_rule_says_lattice():
    """path="auto": the CPU's rule (the measurement off, as in the suite) and a GPU-sized point count take the
    lattice path for a mesh object now; several objects stay on the fused path, path="lattice" refuses them."""
    sim = wr.Simulator(_scene("organ_drop"), device="cpu")
    assert sim.path == "lattice" and sim.step_path.masked
    stack = wr.load_scene(ROOT / "scenes" / "stack_drop.toml", {"simulation.precision": "float64"})
    assert wr.Simulator(stack, device="cpu").path == "fused"
    with pytest.raises(ValueError, match="several objects"):
        wr.Simulator(stack, device="cpu", path="lattice")


@pytest.mark.parametrize("serial", [True, False])
def test_masked_lattice_watchdog_freezes_the_failed_world_like_the_fused_step(serial):
    """A world whose springs explode fails as on the fused path and is frozen (its Voigt fractions too); the
    healthy world beside it runs on, equal to the fused path's."""
    base = _scene("pudding_drop")
    worlds = [base, base.with_overrides({"material.kv": 1e8})]
    runs = {}
    for path in ("fused", "lattice"):
        sim = wr.Simulator(worlds, device="cpu", path=path, lattice_segment=2)
        sim.serial = serial
        res = sim.run(300)
        assert [f["world"] for f in res.failures] == [1]
        frozen = sim.save_state()
        sim.run(20)
        after = sim.save_state()
        for k in ("particle_q", "particle_qd", "edge_voigt_fraction", "sphere_q"):
            np.testing.assert_array_equal(after[k][1], frozen[k][1], err_msg=k)
        runs[path] = (res.failures[0], after["particle_q"][0])
    assert runs["lattice"][0]["kind"] == runs["fused"][0]["kind"]
    # kv = 1e8 grows a difference ~500x a step: the order of sums (1e-14 m after one step in float64) shows in
    # the step the runaway crosses the watchdog's limit
    assert abs(runs["lattice"][0]["step"] - runs["fused"][0]["step"]) <= 3
    np.testing.assert_allclose(runs["lattice"][1], runs["fused"][1], atol=1e-9)
