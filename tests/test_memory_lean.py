"""The lean box lattice (docs/performance.md, "Memory"): the lattice path without the per-element device arrays
its step does not read computes the same trajectory, its readers the same values, and holds the bytes its counts
say (the arrays it dropped, exactly)."""

import numpy as np
import pytest
from warp_rheo.kernels.lattice import cell_rest_constants

import warp_rheo as wr
from warp_rheo import memory
from warp_rheo.paper import PAPER_SCENE
from warp_rheo.sim import Simulator

LEAN_ARRAYS = ("edge_indices", "tet_indices", "edge_rest_voigt_length", "tet_rest_volume", "tet_rest_grad")


def _pair(scenes, **options):
    full = Simulator(scenes, device="cpu", lean=False, **options)
    lean = Simulator(scenes, device="cpu", lean=True, **options)
    return full, lean


def _trajectory(sim, steps):
    res = sim.run(steps)
    return res.sphere_q, res.sphere_qd, sim.points(), sim.velocities(), sim.voigt_fraction()


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("over", [{}, {"object.points_per_side": [5, 6, 7], "pointer.enabled": True,
                                       "material.shape_forces": "gradient", "floor.friction": 0.3}])
def test_lean_lattice_trajectory_is_the_full_lattices_bit_for_bit(precision, over):
    # the paper scene: the textured sphere lands on the box; the second adds the pointer, friction, gradient forms
    scene = wr.load_scene(PAPER_SCENE, {"simulation.precision": precision, **over})
    full, lean = _pair(scene, path="lattice")
    assert (full.path, lean.path, full.lean, lean.lean) == ("lattice", "lattice", False, True)
    for name in LEAN_ARRAYS:
        assert getattr(lean.model, name).size == 0 and getattr(full.model, name).size > 0
    # what the step reads is the same, bit for bit: the inverse masses (lumped from the chunked tet kernel), the
    # class rest table, the surface triangles' rest data
    for name in ("particle_inv_mass", "tri_rest_area", "tri_rest_grad"):
        np.testing.assert_array_equal(getattr(lean.model, name).numpy(), getattr(full.model, name).numpy())
    np.testing.assert_array_equal(lean.model.lattice_rest_table()[0].numpy(),
                                  full.model.lattice_rest_table()[0].numpy())
    for a, b in zip(_trajectory(full, 150), _trajectory(lean, 150)):
        assert np.isfinite(a).all()
        np.testing.assert_array_equal(a, b)


def test_lean_batched_worlds_of_different_geometry():
    # two geometry rows (spacing and a0 differ): the chunked rest kernels take each row
    base = wr.load_scene(PAPER_SCENE, {"simulation.precision": "float64"})
    other = wr.load_scene(PAPER_SCENE, {"simulation.precision": "float64", "object.spacing": 0.55,
                                        "material.a0": 0.9})
    full, lean = _pair([base, other], path="lattice")
    assert lean.lean and len(lean.model.geometry_rows) == 2
    for name in LEAN_ARRAYS[2:]:
        np.testing.assert_array_equal(lean.model.element_rest(name), getattr(full.model, name).numpy())
    for a, b in zip(_trajectory(full, 80), _trajectory(lean, 80)):
        np.testing.assert_array_equal(a, b)


def test_readers_give_the_values_they_gave_before():
    from warp_rheo.energy import EnergyMonitor
    from warp_rheo.stability import mechanical_energy
    from warp_rheo.sweeps.batch import BatchRunner
    from warp_rheo.usd_io import _RecordSource

    scene = wr.load_scene(PAPER_SCENE, {"simulation.precision": "float64"})
    full, lean = _pair(scene, path="lattice")
    monitors = EnergyMonitor(full), EnergyMonitor(lean)
    assert monitors[0].initial == monitors[1].initial
    for sim in (full, lean):
        sim.run(120)
    a, b = (m.parts() for m in monitors)
    assert a == b and a["edges"] > 0 and a["volume"] > 0  # deformed: the per-element rest data count
    assert mechanical_energy(full) == mechanical_energy(lean)
    # the USD recorder's per-point deformation (its own upload of the edge indices on a lean model)
    sources = [_RecordSource(sim, 0) for sim in (full, lean)]
    for s in sources:
        s.update()
    np.testing.assert_array_equal(sources[0].point_deformation.numpy(), sources[1].point_deformation.numpy())
    assert sources[1]._edges.shape == (len(lean.model.lattice.edges), 2)
    # the sweep observer's residual deformation
    runs = [BatchRunner([scene, scene], device="cpu", path="lattice", lean=lean) for lean in (False, True)]
    assert runs[1].sim.lean and not runs[0].sim.lean
    for r in runs:
        r.sim.run(60)
    np.testing.assert_array_equal(runs[0].residual_deformation(), runs[1].residual_deformation())


def test_restore_gives_back_the_full_builds_arrays():
    scene = wr.load_scene(PAPER_SCENE, {"object.points_per_side": [4, 5, 6]})
    full, lean = _pair(scene, path="lattice")
    lean.model.restore_elements()
    assert not lean.model.lean
    for name in LEAN_ARRAYS:
        np.testing.assert_array_equal(getattr(lean.model, name).numpy(), getattr(full.model, name).numpy())
        assert getattr(lean.model.elements if name.endswith("indices") else lean.model.rest, name).shape == \
            getattr(full.model, name).shape
    lean.model.release_elements()
    assert lean.model.lean and lean.model.edge_indices.size == 0


def test_lean_bytes_are_the_counts_without_the_per_element_arrays():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
    from bench_memory import reachable_arrays

    n = 33
    scene = wr.load_scene(PAPER_SCENE, {"object.points_per_side": [n, n, n]})  # float32
    full, lean = _pair(scene, path="lattice")
    c = memory.lattice_counts([n, n, n])
    N, E, T, F, SE, SV = (c[k] for k in ("points", "edges", "tets", "triangles", "surface_edges",
                                         "surface_points"))
    real, vec = 4, 12

    def held(sim):
        walked = sum(cap for cap, _ in reachable_arrays(sim)[0].values())
        listed = sum(a.capacity for a in sim.device_arrays())
        assert walked == listed  # device_arrays() is every array the Simulator holds
        return walked

    full_bytes, lean_bytes = held(full), held(lean)
    # what the lean lattice dropped: int32 edge and tet indices, the edges' rest lengths, the tets' rest volumes
    # and gradients; nothing else
    assert full_bytes - lean_bytes == 4 * (2 * E + 4 * T) + real * (E + 2 * T)
    m = lean.model
    images = m.height_map.capacity + m.normal_map.capacity
    row = 2 * ((n + 1) // 2) * n
    bound = (images + real * N  # inverse masses
             + 3 * N * vec + E * real  # points, velocities, forces, Voigt fractions
             + 4 * row * (n + 1) * vec  # the CPU's cell slots (one segment a column)
             + F * (3 * 4 + 2 * real + 6 * real + 4 + 4)  # triangles: indices, rest area and gradient, uv, flags
             + 4 * (4 * SE + 2 * SV + N + 12 * F + 4)  # surface edges, points, maps, CSR
             + 64_000)  # spheres, parameters, rest table, placeholders, counters
    assert lean_bytes <= bound
    assert (lean_bytes - images) / N < 170  # 163 B a point at 33^3, images apart (tools/bench_memory.py)


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_lean_estimate_within_30_percent_of_what_is_allocated(precision):
    import tracemalloc

    n = 30
    scene = wr.load_scene(PAPER_SCENE, {"object.points_per_side": [n, n, n], "texture.enabled": False,
                                        "simulation.precision": precision, "simulation.steps": 10})
    tracemalloc.start()
    sim = Simulator(scene, device="cpu", path="lattice", lean=True)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    device = sum(a.capacity for a in sim.device_arrays())
    est = memory.estimate_bytes(scene, device="cpu", path="lattice", lean=True)
    assert est["lean"] and est["path"] == "lattice"
    assert 0.9 * device <= est["device"] <= 1.3 * device
    assert 0.6 * peak <= est["host"] <= 1.6 * peak
    full = memory.estimate_bytes(scene, device="cpu", path="lattice", lean=False)
    assert not full["lean"] and full["device"] > 1.5 * est["device"]


def test_the_gpu_estimate_of_a_large_lean_lattice_is_under_200_bytes_a_point():
    for n in (129, 257):
        scene = wr.load_scene(PAPER_SCENE, {"object.points_per_side": [n, n, n]})
        est = memory.estimate_bytes(scene, device="cuda:0")  # auto: the lattice path, lean by default
        assert est["path"] == "lattice" and est["lean"]
        assert est["device"] / est["counts"]["points"] < 200
        fused = memory.estimate_bytes(scene, device="cuda:0", path="fused")
        assert not fused["lean"] and fused["parts"]["cells"] == 0
    small = wr.load_scene(PAPER_SCENE)
    assert not memory.estimate_bytes(small, device="cuda:0")["lean"]  # the fused path below 20k points


def test_who_is_lean():
    scene = wr.load_scene(PAPER_SCENE)
    assert not Simulator(scene, device="cpu", path="lattice").lean  # below LEAN_MIN_POINTS: as it always was
    with pytest.raises(ValueError, match="lean=True"):
        Simulator(scene, device="cpu", path="fused", lean=True)
    with pytest.raises(ValueError, match="lean must be"):
        Simulator(scene, device="cpu", path="lattice", lean="yes")
    cut = wr.load_scene(PAPER_SCENE, {"fracture.enabled": True, "fracture.max_strain": 0.5})
    assert memory.lean_applies(cut) is not None
    assert memory.lean_applies(scene) is None


def test_the_default_follows_lean_min_points(monkeypatch):
    monkeypatch.setattr(memory, "LEAN_MIN_POINTS", 100)
    scene = wr.load_scene(PAPER_SCENE)
    assert Simulator(scene, device="cpu", path="lattice").lean
    assert not Simulator(scene, device="cpu", path="fused").lean
    assert not Simulator(scene, device="cpu", path="lattice", lean=False).lean


def test_auto_releases_after_the_rule_and_restores_for_a_fallback(monkeypatch):
    monkeypatch.setenv("WARP_RHEO_AUTOTUNE", "0")  # the CPU's rule: the lattice path
    scene = wr.load_scene(PAPER_SCENE, {"simulation.precision": "float64"})
    auto = Simulator(scene, device="cpu", lean=True)
    assert auto.path == "lattice" and auto.lean  # built full (only the build could tell the path), then released
    ref = Simulator(scene, device="cpu", path="lattice", lean=False)
    for a, b in zip(_trajectory(ref, 60), _trajectory(auto, 60)):
        np.testing.assert_array_equal(a, b)
    # a float32 lattice far from the origin is not uniform: auto falls back to fused, which reads every array
    far = wr.load_scene(PAPER_SCENE, {"object.points_per_side": [30, 30, 30], "object.center": [2.0e4, 0.0, 0.0],
                                      "sphere.enabled": False, "floor.enabled": False})
    assert memory.lean_planned(far, 1, "cpu", "auto", lean=True)  # above autotune.MAX_POINTS: the rule's lattice
    sim = Simulator(far, device="cpu", lean=True)
    assert sim.path == "fused" and not sim.lean
    ref = Simulator(far, device="cpu", path="fused")
    for name in LEAN_ARRAYS:
        np.testing.assert_array_equal(getattr(sim.model, name).numpy(), getattr(ref.model, name).numpy())


@pytest.mark.parametrize("segment", [None, 2])
def test_interleaved_force_slots_give_the_same_trajectory(monkeypatch, segment):
    # a lattice whose corner stride would pass Warp's 32-bit strides (from 564^3 in float32) takes its force slots
    # [W, M, 4] viewed [W, 4, M]: forced here at a small size, the same trajectory bit for bit
    from warp_rheo.paths import LatticePath

    scene = wr.load_scene(PAPER_SCENE, {"simulation.precision": "float64", "object.points_per_side": [5, 6, 7]})
    ref = Simulator(scene, device="cpu", path="lattice", lattice_segment=segment)
    monkeypatch.setattr(LatticePath, "SLOT_STRIDE_LIMIT", 1)
    sim = Simulator(scene, device="cpu", path="lattice", lattice_segment=segment, lean=True)
    g = sim.step_path.grid
    assert not g.cell_forces.is_contiguous and g.cell_forces.strides[1] == 24
    assert g.cell_forces.shape == ref.step_path.grid.cell_forces.shape
    for a, b in zip(_trajectory(ref, 100), _trajectory(sim, 100)):
        np.testing.assert_array_equal(a, b)
    # batched worlds: the world stride of interleaved slots must pass too (never allocated: refused first)
    with pytest.raises(ValueError, match="32-bit strides"):
        sim.step_path._slots(None, 2, 2**28, g.cell_forces.dtype)


def test_chunk_boundaries_change_nothing(monkeypatch):
    # the tests' lattices fit one chunk of 2^20 elements: cut them into many (an odd size, chunks ending
    # mid-cell) and the lean build's masses, rest values and trajectory stay the full build's
    monkeypatch.setattr(memory, "REST_CHUNK", 97)
    scene = wr.load_scene(PAPER_SCENE, {"object.points_per_side": [5, 6, 7]})  # float32: 5 x 4 x 5 x 6 tets
    full, lean = _pair(scene, path="lattice")
    assert len(lean.model.lattice.tets) > 5 * 97
    np.testing.assert_array_equal(lean.model.particle_inv_mass.numpy(), full.model.particle_inv_mass.numpy())
    for name in LEAN_ARRAYS[2:]:
        np.testing.assert_array_equal(lean.model.element_rest(name), getattr(full.model, name).numpy())
    rows = np.array([cell_rest_constants(h, a0) for h, _, _, a0 in full.model.geometry_rows])
    assert lean.model.lean_deviation == full.model._lattice_rest_deviation(rows)  # the streamed check's figure
    for a, b in zip(_trajectory(full, 60), _trajectory(lean, 60)):
        np.testing.assert_array_equal(a, b)


def test_the_estimates_segment_rule_is_the_simulators():
    assert (memory.GPU_SEGMENT, memory.GPU_SEGMENT_MIN_POINTS) == (Simulator.GPU_SEGMENT,
                                                                    Simulator.GPU_SEGMENT_MIN_POINTS)
    assert memory.lattice_segment_of((129, 129, 129), "cuda:0") == 8
    assert memory.lattice_segment_of((65, 65, 65), "cuda:0") == 1
    assert memory.lattice_segment_of((65, 65, 65), "cpu") == 65


def test_a_mesh_object_keeps_every_array():
    # the masked kernel reads the per-element rest data: lean=True leaves a mesh object as it was
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    scene = wr.load_scene(root / "scenes" / "pudding_drop.toml", {"object.spacing": 0.4})
    assert memory.lean_applies(scene) is not None
    sim = Simulator(scene, device="cpu", path="lattice", lean=True)
    assert sim.model.lattice_masked and not sim.lean and sim.model.edge_indices.size > 0


# ---- the host side of the lean box: no edges or tets held (builder.BoxLattice) ---------------------------------

def _reference_topology(nx, ny, nz):
    """The box lattice's edges and tets as the vectorised builder made them before (the whole grid at once, int64
    then cast): the reference the chunked index arithmetic must equal."""
    from warp_rheo.builder import _CORNERS, _EVEN_SPLIT, _ODD_SPLIT, _cell_bases, _face_squares

    base, odd = _cell_bases(nx, ny, nz, (nx - 1, ny - 1, nz - 1))
    offset = np.array([dx + nx * (dy + ny * dz) for dx, dy, dz in _CORNERS], dtype=np.int64)
    tets = (base[:, None, None] + np.where(odd[:, None, None], offset[np.array(_ODD_SPLIT)],
                                           offset[np.array(_EVEN_SPLIT)])).reshape(-1, 4)
    parts, n, stride = [], (nx, ny, nz), (1, nx, nx * ny)
    for axis in range(3):
        b, _ = _cell_bases(nx, ny, nz, tuple(n[a] - (a == axis) for a in range(3)))
        parts.append(np.stack([b, b + stride[axis]], 1))
    for axis in range(3):
        _, d0, d1, _, _ = _face_squares(nx, ny, nz, axis)
        parts.append(np.stack([d0, d1], 1))
    return np.concatenate(parts).astype(np.int32), tets.astype(np.int32)


@pytest.mark.parametrize("dims", [(2, 2, 2), (3, 4, 5), (7, 6, 5), (9, 2, 4)])
def test_chunked_edges_and_tets_are_the_full_arrays_exactly(dims, monkeypatch):
    from warp_rheo import builder

    edges, tets = _reference_topology(*dims)
    # independent of the reference: the edges are exactly the union of the tets' edges, each (lower, higher)
    pairs = np.sort(tets[:, [0, 0, 0, 1, 1, 2, 1, 2, 3, 2, 3, 3]].reshape(-1, 2, 6).transpose(0, 2, 1)
                    .reshape(-1, 2), axis=1)
    assert {tuple(p) for p in pairs} == {tuple(e) for e in edges} and np.all(edges[:, 0] < edges[:, 1])
    nx, ny, nz = dims
    lean = builder.build_lattice(dims, 0.01, lean=True)
    assert isinstance(lean, builder.BoxLattice) and lean._edges is None and lean._tets is None
    assert (lean.edge_count, lean.tet_count) == (len(edges), len(tets)) == builder.box_element_counts(dims)
    assert lean.counts == builder.build_lattice(dims, 0.01).counts
    slab = 5 * (nx - 1) * (ny - 1)  # the tets of one z-slab of cells
    for chunk in (1, 7, slab, slab + 3, 1 << 16):  # one element, a non-divisor, one slab, a slab and a bit, all
        monkeypatch.setattr(builder, "GEN_CHUNK", chunk)
        full = builder.build_lattice(dims, 0.01)
        for got, want in ((full.edges, edges), (full.tets, tets), (lean.edges, edges), (lean.tets, tets)):
            assert got.dtype == np.int32 and got.flags.c_contiguous
            np.testing.assert_array_equal(got, want)
        for step in (1, 5, slab, 11):  # chunk reads as the build makes them: ranges across block and cell ends
            for a in range(0, len(edges), step):
                np.testing.assert_array_equal(lean.edge_chunk(a, min(a + step, len(edges))), edges[a:a + step])
            for a in range(0, len(tets), step):
                np.testing.assert_array_equal(lean.tet_chunk(a, min(a + step, len(tets))), tets[a:a + step])
    with pytest.raises(ValueError, match="outside"):
        builder.box_edges(dims, 0, len(edges) + 1)


def test_world_points_in_slabs_are_the_full_arrays_bit_for_bit(monkeypatch):
    from warp_rheo import builder

    lat = builder.build_lattice((7, 5, 9), 0.013, (0.1, -0.2, 0.3))
    monkeypatch.setattr(builder, "POINT_CHUNK", 17)  # a non-divisor of 315 points
    for spacing, center in ((0.01, (0.5, 0.25, -1 / 3)), (0.0217, (0.0, 0.0, 0.1)), (0.01, None)):
        want = builder.world_points(lat, spacing, center)
        for dtype in (np.float32, np.float64):
            got = builder.world_points(lat, spacing, center, out=np.empty(want.shape, dtype))
            assert got.tobytes() == want.astype(dtype).tobytes()


def test_the_lean_build_never_makes_the_full_edges_or_tets(monkeypatch):
    # every edge and tet the lean build reads comes a chunk at a time; a reader that asks for the whole array
    # (restore_elements, the energy monitor) makes it then, the same as a full build's
    from warp_rheo import builder

    monkeypatch.setattr(memory, "REST_CHUNK", 101)
    made = []
    for name in ("box_edges", "box_tets"):
        real = getattr(builder, name)

        def spy(dims, start=None, stop=None, _real=real, _name=name):
            out = _real(dims, start, stop)
            made.append((_name, len(out)))
            return out

        monkeypatch.setattr(builder, name, spy)
    scene = wr.load_scene(PAPER_SCENE, {"object.points_per_side": [6, 7, 8]})
    lean = Simulator(scene, device="cpu", path="lattice", lean=True)
    lat = lean.model.lattice
    assert isinstance(lat, builder.BoxLattice) and lat._edges is None and lat._tets is None
    assert {k for k, _ in made} == {"box_edges", "box_tets"} and max(n for _, n in made) <= 101  # chunks only
    full = Simulator(scene, device="cpu", path="lattice", lean=False)  # (makes them whole, once)
    assert lean.model.counts == full.model.counts
    made.clear()
    np.testing.assert_array_equal(lean.model.edge_indices_array().numpy(), full.model.edge_indices.numpy())
    lean.model.restore_elements()
    for name in LEAN_ARRAYS:
        np.testing.assert_array_equal(getattr(lean.model, name).numpy(), getattr(full.model, name).numpy())
    assert max(n for _, n in made) <= 101  # uploaded chunk by chunk too
    np.testing.assert_array_equal(lat.edges, full.model.lattice.edges)  # a reader of the whole: made on demand
    np.testing.assert_array_equal(lat.tets, full.model.lattice.tets)
    for a, b in zip(_trajectory(full, 40), _trajectory(lean, 40)):
        np.testing.assert_array_equal(a, b)


def test_the_lean_65_cubed_builds_host_peak_is_bounded_by_its_counts(monkeypatch):
    import tracemalloc

    from warp_rheo import builder

    # the chunk sizes small, so that what is left is what scales with the lattice
    monkeypatch.setattr(memory, "REST_CHUNK", 4096)
    monkeypatch.setattr(builder, "POINT_CHUNK", 4096)
    monkeypatch.setattr(builder, "GEN_CHUNK", 4096)
    n = 65
    scene = wr.load_scene(PAPER_SCENE, {"object.points_per_side": [n, n, n], "texture.enabled": False})
    Simulator(wr.load_scene(PAPER_SCENE, {"object.points_per_side": [5, 5, 5], "texture.enabled": False}),
              device="cpu", path="lattice", lean=True)  # kernels loaded first
    tracemalloc.start()
    sim = Simulator(scene, device="cpu", path="lattice", lean=True)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert sim.lean
    c = memory.lattice_counts([n, n, n])
    N, E, T, F = c["points"], c["edges"], c["tets"], c["triangles"]
    # held: float64 points, the surface triangles (indices, face ids, float64 uv) and their adjacency; the largest
    # transient: the adjacency's sort (under 1000 B a triangle) or the float32 rest-state points; 2 MB of Python
    bound = 24 * N + 4 * N + 145 * F + max(1000 * F, 12 * N + 200 * 4096) + 2_000_000
    assert peak <= bound, (peak / N, bound / N)
    print(f"lean {n}^3 host peak {peak / N:.1f} B a point, bound {bound / N:.1f}")
    # the full lattice's int32 edges and tets (130 B a point here) would not fit in what is left under the bound
    assert peak + 8 * E + 16 * T > bound, (peak / N, bound / N)
