"""The pieces of one object contact each other (``fracture.self_contact``, docs/cutting.md §9): the device's piece
labels equal a NumPy connected components of the active tets after random cuts (on the CPU's serial layout and the
GPU's, the same labels the same step); a cut column's upper piece lands on its lower one (with the key off it falls
through) and agrees with the float64 reference (tests/reference.py ``fragment_contact``) to 1e-9 m; the pieces'
forces sum to zero and keep the momentum; an object in one piece feels nothing (bitwise the run with the key off);
the key off launches today's kernels; bad values are one line."""

import numpy as np
import pytest
import reference as ref
from conftest import DEVICES, ROOT

import warp_rheo as wr
from warp_rheo.scene import SceneError, scene_from_dict

# a column of 5 x 6 x 4 points (0.4 m cells, y -1.9 .. 0.1, on the floor at -2) that a blade cuts across the cell
# layer y -1.1 .. -0.7 in its first 80 steps (a segment along z sweeping +x at 50 m/s, a little slanted; its step
# ends never on a lattice plane): the upper piece (three layers) falls a cell onto the lower one. Not square: no two
# of its side faces tie as the nearest of a corner (a tie broken by rounding, differently in the reference)
COLUMN = """
[simulation]
precision = "float64"
[object]
points_per_side = [5, 6, 4]
spacing = 0.4
center = [0.0, -0.9, 0.0]
mass = 20.0
[sphere]
enabled = false
[texture]
enabled = false
[blade]
enabled = true
a = [-2.01, -0.88, -2.0]
b = [-2.01, -0.92, 2.0]
velocity = [50.0, 0.0, 0.0]
start = 0.0
stop = 0.08
"""
H = 0.4  # the column's cell [m]

# a free box (no gravity, no floor, no sphere) cut in two along x = 0 (the blade of tests/test_cutting.py)
FREE = {"object": {"points_per_side": [4, 4, 4], "spacing": 0.5, "center": [0.0, 0.0, 0.0], "mass": 10.0},
        "simulation": {"precision": "float64", "gravity": [0.0, 0.0, 0.0]}, "floor": {"enabled": False},
        "sphere": {"enabled": False}}
BLADE = {"enabled": True, "a": [0.05, 1.5, -2.0], "b": [-0.05, 1.5, 2.0], "velocity": [0.0, -20.0, 0.0],
         "start": 0.01, "stop": 0.16}


def free_scene(**sections):
    tables = {k: dict(v) for k, v in FREE.items()}
    for name, table in sections.items():
        tables.setdefault(name, {}).update(table)
    return scene_from_dict(tables)


def labels_now(sim):
    lat = sim.model.lattice
    return ref.piece_labels(lat.tets, sim.state.tet_active.numpy()[0].astype(bool), lat.point_count)


def layers(sim):
    """(bottom layer of the upper piece, top layer of the lower piece): the column's rest layers y -0.7 and -1.1."""
    y = sim.model.lattice.points[:, 1]
    levels = np.unique(np.round(y, 9))
    return np.isclose(y, levels[3]), np.isclose(y, levels[2])


# ---- the labels -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_labels_are_the_connected_components_after_random_cuts(seed):
    """Four random planes swept through a 5^3 box by set_blade, two steps after each: after every step the published
    labels are the pieces of the active tets (NumPy union-find, each named by its least point index), on the CPU's
    serial layout and on the GPU's layout run on the CPU, which publish the same labels in the same step."""
    rng = np.random.default_rng(seed)
    tables = {"object": {"points_per_side": [5, 5, 5], "spacing": 0.4, "center": [0.0, 0.0, 0.0]},
              "blade": {"enabled": True}}
    sims = [wr.Simulator(free_scene(**tables), device="cpu", path="fused") for _ in range(2)]
    sims[1].serial = False
    assert any(ln.name == "label_step" for ln in sims[0].launches())
    assert any(ln.name.startswith("label_hook") for ln in sims[1].launches())
    count = 0
    for _ in range(4):
        u = rng.standard_normal(3)
        u /= np.linalg.norm(u)
        w = np.cross(u, rng.standard_normal(3))
        w /= np.linalg.norm(w)
        c = 0.3 * rng.standard_normal(3)
        for sim in sims:
            sim.set_blade(c - 2 * w - 2 * u, c - 2 * w + 2 * u, sweep=False)
            sim.set_blade(c + 2 * w - 2 * u, c + 2 * w + 2 * u)
        for _ in range(2):
            for sim in sims:
                sim.step(1)
            exact = labels_now(sims[0])
            for sim in sims:
                np.testing.assert_array_equal(sim.state.point_label.numpy()[0], exact)
            np.testing.assert_array_equal(sims[0].state.label_flags.numpy(), sims[1].state.label_flags.numpy())
        count = len(np.unique(exact[np.isin(np.arange(len(exact)), sims[0].model.lattice.tets[
            sims[0].state.tet_active.numpy()[0].astype(bool)])]))
        assert sims[0].state.pieces.numpy()[0] == int(count > 1)
    assert count >= 2


@pytest.mark.parametrize("name", ["cut_box", "column_collapse"])
def test_shipped_scenes_publish_the_labels_in_the_step_that_cut_them(name):
    """The shipped scenes: after every step of their run the published labels are the active tets' pieces (the
    labelling completes within LABEL_ROUNDS rounds of the step whose fracture pass removed the tets)."""
    sc = wr.load_scene(ROOT / "scenes" / f"{name}.toml")
    sim = wr.Simulator(sc, device="cpu")
    tets_before, exact, changes = None, None, 0
    for _ in range(sc.simulation.steps):
        sim.step(1)
        tets = sim.state.tet_active.numpy()[0].copy()
        if tets_before is None or not np.array_equal(tets, tets_before):
            exact, tets_before, changes = labels_now(sim), tets, changes + 1
        np.testing.assert_array_equal(sim.state.point_label.numpy()[0], exact)
    assert changes > 5 and len(np.unique(exact[sim.model.lattice.tets[tets.astype(bool)]])) >= 1


@pytest.mark.parametrize("serial", [True, False])
def test_the_face_list_is_rebuilt_only_while_labelling_and_is_always_the_active_faces(tmp_path, serial):
    """The pieces' list of active faces is rebuilt in a step where it may change (a labelling in progress) and kept
    otherwise: after every step of the cut column (the cut, the fall, the landing) it holds exactly the active
    faces, on the CPU's serial layout and the GPU's run on the CPU; once the column lies in two pieces most steps
    keep it."""
    from warp_rheo.kernels.components import RELIST

    path = tmp_path / "column.toml"
    path.write_text(COLUMN)
    sim = wr.Simulator(wr.load_scene(path), device="cpu", path="fused")
    sim.serial = serial
    kept = 0
    for _ in range(300):
        sim.step(1)
        if sim.state.pieces.numpy()[0]:
            count = int(sim.state.piece_face_count.numpy()[0])
            listed = np.sort(sim.state.piece_faces.numpy()[0, :count])
            np.testing.assert_array_equal(listed, np.flatnonzero(sim.state.face_side.numpy()[0]))
            kept += int(sim.state.label_flags.numpy()[0, RELIST] == 0)
    assert sim.state.pieces.numpy()[0] == 1 and kept > 200


# ---- the contact ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
def test_the_upper_piece_of_a_cut_column_lands_on_the_lower_one(tmp_path, device):
    """The cut column: with the key on, the upper piece falls its cell onto the lower one and the contact stops it
    (its bottom layer's mean stays within 0.5 h of the lower's top, then rests above it); with the key off it falls
    through (more than 1.5 h past it)."""
    path = tmp_path / "column.toml"
    path.write_text(COLUMN)
    worst = {}
    for on in (True, False):
        sim = wr.Simulator(wr.load_scene(path, {"fracture.self_contact": on}), device=device)
        bottom, top = layers(sim)
        gaps = []
        for _ in range(70):
            sim.step(10)
            x = sim.points()
            gaps.append(x[bottom, 1].mean() - x[top, 1].mean())
        assert len(np.unique(labels_now(sim)[sim.model.lattice.tets[sim.state.tet_active.numpy()[0] == 1]])) == 2
        worst[on] = min(gaps)
        if on:
            assert gaps[-1] > 0.0
    assert worst[True] > -0.5 * H, worst
    assert worst[False] < -1.5 * H, worst


@pytest.mark.parametrize("device", DEVICES)
def test_the_cut_column_matches_the_float64_reference(tmp_path, device):
    """The cut column in float64, 420 steps (cut, fall, landing): Warp on the scatter and the fused path, serial and
    the GPU layout on the CPU = the float64 reference (the pieces' contact by its rule), points and velocities to
    1e-9; the reference's upper piece was held (its key off falls further)."""
    path = tmp_path / "column.toml"
    path.write_text(COLUMN)
    steps = 420
    r = ref.simulate(path, steps=steps)
    sim0 = wr.Simulator(wr.load_scene(path), device=device)
    bottom, top = layers(sim0)
    held = r["points"][bottom, 1].mean() - r["points"][top, 1].mean()
    assert held > -0.5 * H
    for p, serial in (("scatter", True), ("fused", True), ("fused", False)):
        if not serial and device != "cpu":
            continue
        sim = wr.Simulator(wr.load_scene(path), device=device, path=p)
        sim.serial = serial if device == "cpu" else sim.serial
        sim.step(steps)
        np.testing.assert_array_equal(sim.state.tet_active.numpy()[0].astype(bool), r["tet_active"])
        np.testing.assert_allclose(sim.points(), r["points"], atol=1e-9, rtol=0)
        np.testing.assert_allclose(sim.velocities(), r["velocities"], atol=1e-9, rtol=0)
    off = wr.Simulator(wr.load_scene(path, {"fracture.self_contact": False}), device=device)
    off.step(steps)
    assert off.points()[bottom, 1].mean() - off.points()[top, 1].mean() < held - 0.2


def _pushed_halves(on: bool, device="cpu"):
    """The free box cut in two along x = 0; at step 200 its right half is sent at 3 m/s toward the left one."""
    sim = wr.Simulator(free_scene(blade=BLADE, fracture={"self_contact": on}), device=device)
    sim.step(200)
    labels = labels_now(sim)
    p = sim.points()
    pieces = [lab for lab in np.unique(labels) if (labels == lab).sum() > 1]
    assert len(pieces) == 2
    left_label = min(pieces, key=lambda lab: p[labels == lab, 0].mean())
    left = labels == left_label
    right = np.isin(labels, pieces) & ~left
    v = sim.velocities()
    v[right, 0] -= 3.0
    sim.state.particle_qd.assign(v[None])
    return sim, left, right


def test_the_pieces_forces_sum_to_zero_and_keep_the_momentum():
    """No gravity, no floor: the pushed right half meets the left one. The pieces' contact forces alone (the
    object-contact launch on a cleared accumulator) sum to zero while they press on each other (and are not
    zero); the momentum stays what it was over the whole collision; the halves' facing layers do not pass (their
    mean gap stays above -0.3 h), where with the key off they pass through each other."""
    m = None
    gaps = {}
    for on in (True, False):
        sim, left, right = _pushed_halves(on)
        m = 1.0 / sim.model.particle_inv_mass.numpy()[0]
        p0 = (m[:, None] * sim.velocities()).sum(0)
        x0 = sim.points()
        face_l = left & np.isclose(x0[:, 0], x0[left, 0].max(), atol=0.05)
        face_r = right & np.isclose(x0[:, 0], x0[right, 0].min(), atol=0.05)
        contact = [ln for ln in sim.launches() if ln.name.startswith("object_contacts")]
        assert bool(contact) == on
        worst, pressed = np.inf, 0
        for _ in range(80):
            sim.step(5)
            x = sim.points()
            worst = min(worst, x[face_r, 0].mean() - x[face_l, 0].mean())
            if on:
                sim.state.particle_f.zero_()  # (the point update cleared it: the next step adds to zeros)
                for ln in contact:
                    ln(sim.device)
                f = sim.state.particle_f.numpy()[0].copy()  # (a CPU array's numpy() is a view)
                sim.state.particle_f.zero_()
                if np.abs(f).max() > 1.0:
                    pressed += 1
                    np.testing.assert_allclose(f.sum(0), 0.0, atol=1e-9 * np.abs(f).sum())
                    assert np.abs(f[left]).sum() > 0 and np.abs(f[right]).sum() > 0
        np.testing.assert_allclose((m[:, None] * sim.velocities()).sum(0), p0, atol=1e-9 * np.abs(m).sum() * 1.5)
        gaps[on] = worst
        if on:
            assert pressed >= 3
    assert gaps[True] > -0.3 * 0.5, gaps
    assert gaps[False] < -0.5, gaps


# ---- nothing where there is one piece, nothing with the key off -----------------------------------------------
@pytest.mark.parametrize("path", ["scatter", "fused"])
def test_an_object_in_one_piece_runs_bitwise_as_with_the_key_off(path):
    """A box under a sphere with a strain limit no edge reaches, and the shipped cut box (its halves never meet):
    the run with the pieces' contact is bitwise the run without (one piece: no force at all)."""
    scenes = [(ROOT / "scenes" / "paper_sphere_drop.toml", {"fracture.enabled": True, "fracture.max_strain": 10.0,
                                                            "texture.enabled": False}, 600),
              (ROOT / "scenes" / "cut_box.toml", {}, 3000)]
    for file, over, steps in scenes:
        out = []
        for on in (True, False):
            sim = wr.Simulator(wr.load_scene(file, {**over, "fracture.self_contact": on}), device="cpu", path=path)
            sim.step(steps)
            out.append((sim.points(), sim.velocities(), sim.sphere_state() if sim.model.features.spheres else None))
        np.testing.assert_array_equal(out[0][0], out[1][0])
        np.testing.assert_array_equal(out[0][1], out[1][1])
        if out[0][2] is not None:
            np.testing.assert_array_equal(out[0][2][0], out[1][2][0])


def test_the_key_off_launches_todays_kernels(tmp_path):
    """fracture.self_contact = false: no labelling launch and no object contact in a one-object scene, and a
    several-object scene's object contact is the kernel of a scene without the key (Features.self_contact off)."""
    from warp_rheo.kernels.contact import contact_tolerances
    from warp_rheo.kernels.objects import _object_contact_kernels

    sim = wr.Simulator(wr.load_scene(ROOT / "scenes" / "cut_box.toml", {"fracture.self_contact": False}),
                       device="cpu")
    names = [ln.name for ln in sim.launches()]
    assert not sim.model.features.self_contact
    assert not any(n.startswith(("label_", "object_")) for n in names)
    on = wr.Simulator(wr.load_scene(ROOT / "scenes" / "cut_box.toml"), device="cpu")
    assert on.model.features.self_contact and {"label_step", "object_contacts_pieces"} <= {
        ln.name for ln in on.launches()}
    from test_cut_surface import TWO_OBJECTS

    path = tmp_path / "two.toml"
    path.write_text(TWO_OBJECTS)
    two = wr.Simulator(wr.load_scene(path, {"fracture.self_contact": False}), device="cpu")
    f = two.model.features
    assert f.fracture and f.objects == 2 and not f.self_contact
    assert not any(ln.name.startswith("label_") for ln in two.launches())
    kernels = [ln.kernel for ln in two.launches() if ln.name.startswith("object_")]
    assert kernels == list(_object_contact_kernels(f.scalar, contact_tolerances(f.scalar)[0], True, False, True, False))


def test_bad_self_contact_values_are_one_line():
    for bad in ("yes", 1, [True]):
        with pytest.raises(SceneError, match="fracture.self_contact") as e:
            scene_from_dict({"fracture": {"self_contact": bad}})
        assert "\n" not in str(e.value)


def test_the_gpu_layout_skips_idle_labelling_and_pieces_in_its_graph_and_changes_nothing(tmp_path, monkeypatch):
    """The GPU layout's captured steps hold the labelling rounds under "a world labels this step" and the pieces'
    boxes and contact under "a world is in pieces" (conditional nodes, warp_rheo/launch.py): the cut column run on
    the CPU's graphs with them is bitwise the run without them (``WARP_RHEO_CONDITIONAL=0``: every launch every
    step), and the conditions are what they sum up: no piece before the cut, two pieces and no labelling once it
    lies still."""
    from warp_rheo.kernels.components import BUSY

    path = tmp_path / "column.toml"
    path.write_text(COLUMN)
    runs = {}
    for on in (True, False):
        monkeypatch.setenv("WARP_RHEO_CONDITIONAL", "1" if on else "0")
        sim = wr.Simulator(wr.load_scene(path), device="cpu", path="fused")
        sim.serial = False
        flags = []
        for _ in range(320):
            sim.step(2)
            pieces_any = int(sim.state.pieces_any.numpy()[0])
            assert pieces_any == sim.state.pieces.numpy().max()  # raised from the published pieces each step
            assert sim.state.label_busy_any.numpy()[0] == 0  # lowered at each step's end, after the rounds
            flags.append((int(sim.state.label_flags.numpy()[0, BUSY]), pieces_any))
        assert sim.use_graph and sim._graphs[1].conditional is on
        runs[on] = (sim.points(), sim.velocities(), flags)
    np.testing.assert_array_equal(runs[True][0], runs[False][0])
    np.testing.assert_array_equal(runs[True][1], runs[False][1])
    flags = runs[True][2]
    assert flags[0][1] == 0 and flags[-1] == (0, 1)  # one piece, then two lying still with nothing to label
    assert any(busy for busy, _ in flags) and sum(not busy for busy, _ in flags) > 250  # most steps skip the rounds
