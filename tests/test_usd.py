"""USD stages of a run (`warp-rheo run SCENE --usd FILE`): what they hold, that they validate, and the round trip."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom  # noqa: E402

try:  # usd-core's validation framework (what usdchecker runs) as these tests use it: 26.3 and newer
    from pxr import UsdValidation
except ImportError:
    UsdValidation = None
USD_VERSION = Usd.GetVersion()[1:]
HAS_VALIDATORS = UsdValidation is not None and USD_VERSION >= (26, 3)
needs_validators = pytest.mark.skipif(
    not HAS_VALIDATORS, reason=f"usd-core {'.'.join(map(str, USD_VERSION))}: the stage validators "
    "(pxr.UsdValidation's registry, as usdchecker runs them) need usd-core 26.3 or newer")

from warp_rheo import __version__, load_scene  # noqa: E402
from warp_rheo.analysis import plastic_deformation  # noqa: E402
from warp_rheo.cli import main  # noqa: E402
from warp_rheo.io import read_sphere_csv  # noqa: E402
from warp_rheo.runner import run_scene  # noqa: E402
from warp_rheo.usd_io import (  # noqa: E402
    COLOR_SCALE_FLOOR,
    UsdError,
    UsdRecorder,
    flatten_stage,
    read_stage_tables,
    samples_layer_path,
    scene_from_stage,
)

PAPER = Path(__file__).resolve().parent.parent / "scenes" / "paper_sphere_drop.toml"
STEPS, EVERY = 600, 10  # the sphere reaches the object (a dent) well before step 600


def validation_errors(path) -> list[str]:
    """Every registered validator of usd-core's validation framework (what usdchecker runs), errors only.

    Before usd-core 26.3 (no validators here): that the stage opens, the rest of a test still runs."""
    stage = Usd.Stage.Open(str(path))
    if not HAS_VALIDATORS:
        return [] if stage else [f"{path}: does not open"]
    context = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators())
    return [e.GetErrorAsString() for e in context.Validate(stage)
            if e.GetType() == UsdValidation.ValidationErrorType.Error]


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    """The paper scene, 600 steps, recorded every 10 steps as .usda (text + samples layer) and .usdc."""
    out = tmp_path_factory.mktemp("paper")
    scene = load_scene(PAPER, {"simulation.steps": STEPS})
    runs = {}
    for ext in ("usda", "usdc"):
        stage = out / ext / f"drop.{ext}"  # run_scene makes the folder, the CSV goes there too
        runs[ext] = (stage, run_scene(scene, out / ext, device="cpu", usd_path=stage, usd_every=EVERY))
    return scene, runs


@needs_validators
def test_stage_opens_and_every_validator_passes(paper_run):
    _, runs = paper_run
    for ext, (stage, _) in runs.items():
        assert validation_errors(stage) == [], ext
    # the text stage keeps its samples in a binary layer next to it; the binary stage is one file
    assert samples_layer_path(runs["usda"][0]).is_file() and not samples_layer_path(runs["usdc"][0]).exists()
    assert Sdf.Layer.FindOrOpen(str(runs["usda"][0])).GetFileFormat().formatId == "usda"
    assert Sdf.Layer.FindOrOpen(str(runs["usdc"][0])).GetFileFormat().formatId == "usdc"


def test_stage_metadata_and_time_codes(paper_run):
    scene, runs = paper_run
    for stage_path, _ in runs.values():
        stage = Usd.Stage.Open(str(stage_path))
        rate = 1.0 / (EVERY * scene.dt)
        assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
        assert stage.GetTimeCodesPerSecond() == pytest.approx(rate) == stage.GetFramesPerSecond()
        assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, STEPS / EVERY)
        assert stage.GetDefaultPrim().GetPath() == "/World"
        world = stage.GetDefaultPrim()
        assert world.GetAttribute("warp_rheo:run:version").Get() == __version__
        assert world.GetAttribute("warp_rheo:scene:material:kv").Get() == scene.material.kv
        assert world.GetAttribute("warp_rheo:scene:sphere:position").Get() == scene.sphere.position


def test_samples_equal_the_csv_and_the_final_state(paper_run):
    _, runs = paper_run
    for stage_path, out in runs.values():
        stage = Usd.Stage.Open(str(stage_path))
        csv = read_sphere_csv(stage_path.parent / "sphere.csv")
        rows = csv[::EVERY]
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Object/Surface"))
        times = mesh.GetPointsAttr().GetTimeSamples()
        assert times == [float(t) for t in range(len(rows))] and len(rows) == STEPS // EVERY + 1
        sphere = UsdGeom.Sphere(stage.GetPrimAtPath("/World/Sphere"))
        op = sphere.GetOrderedXformOps()[0]
        assert op.GetOpType() == UsdGeom.XformOp.TypeTranslate and op.GetTimeSamples() == times
        sampled = np.array([op.Get(t) for t in times], dtype=np.float32)
        np.testing.assert_array_equal(sampled, rows[:, 2:5].astype(np.float32))  # the CSV's x, y, z
        assert sphere.GetRadiusAttr().Get() == 0.5
        last = times[-1]
        final = out.simulator.points().astype(np.float32)
        np.testing.assert_array_equal(np.asarray(mesh.GetPointsAttr().Get(last)), final)
        vol = UsdGeom.TetMesh(stage.GetPrimAtPath("/World/Object/Volume"))
        np.testing.assert_array_equal(np.asarray(vol.GetPointsAttr().Get(last)), final)
        ext_ = np.asarray(mesh.GetExtentAttr().Get(last))
        np.testing.assert_array_equal(ext_, [final.min(0), final.max(0)])
        assert mesh.GetExtentAttr().GetTimeSamples() == times


def test_topology_uv_and_tets_are_the_lattice(paper_run):
    _, runs = paper_run
    stage_path, out = runs["usdc"]
    lat = out.simulator.model.lattice
    stage = Usd.Stage.Open(str(stage_path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Object/Surface"))
    np.testing.assert_array_equal(np.asarray(mesh.GetFaceVertexIndicesAttr().Get()), lat.tris.ravel())
    assert set(mesh.GetFaceVertexCountsAttr().Get()) == {3} and mesh.GetFaceVertexIndicesAttr().GetNumTimeSamples() == 0
    st = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
    assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying
    np.testing.assert_allclose(np.asarray(st.Get()), lat.tri_uv.reshape(-1, 2), atol=1e-7)
    vol = UsdGeom.TetMesh(stage.GetPrimAtPath("/World/Object/Volume"))
    np.testing.assert_array_equal(np.asarray(vol.GetTetVertexIndicesAttr().Get()), lat.tets)
    q = np.asarray(vol.GetPointsAttr().Get(0.0), dtype=np.float64)[lat.tets]
    signed = np.einsum("ij,ij->i", np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]), q[:, 3] - q[:, 0])
    assert np.all(signed > 0) or np.all(signed < 0)  # one orientation for every tet
    if hasattr(UsdGeom.TetMesh, "FindInvertedElements"):  # newer usd-core: USD's own reading of it
        assert len(UsdGeom.TetMesh.FindInvertedElements(vol, Usd.TimeCode(0))) == 0
    floor = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Floor"))
    assert {p[1] for p in floor.GetPointsAttr().Get()} == {-2.0}


def test_plastic_deformation_primvar_shows_the_dent(paper_run):
    _, runs = paper_run
    stage_path, out = runs["usda"]
    stage = Usd.Stage.Open(str(stage_path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Object/Surface"))
    pv = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("plasticDeformation")
    assert pv.GetInterpolation() == UsdGeom.Tokens.vertex
    last = pv.GetAttr().GetTimeSamples()[-1]
    expected = plastic_deformation(out.simulator)["point"]
    np.testing.assert_allclose(np.asarray(pv.Get(last)), expected, atol=2e-6)
    assert expected.max() > 1e-4  # the sphere dented the object
    np.testing.assert_allclose(np.asarray(pv.Get(0.0)), 0.0, atol=1e-7)  # the initial state: float32 rounding
    colors = np.asarray(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("displayColor").Get(last))
    assert colors.shape == (len(expected), 3)
    dented = int(np.argmax(expected))
    assert colors[dented, 0] > colors[dented, 1]  # red where it stays dented
    scale = stage.GetDefaultPrim().GetAttribute("warp_rheo:run:colorScale").Get()
    largest = max(float(np.max(pv.Get(t))) for t in pv.GetAttr().GetTimeSamples())
    assert scale == pytest.approx(largest, rel=1e-6) and scale >= expected.max() - 2e-6


def test_every_layer_carries_the_clock(paper_run):
    # players read framesPerSecond (Blender, USD's default 24) or timeCodesPerSecond from the layer they open:
    # the root layer and the samples layer of the .usda form, the one file of the .usdc form, author both
    scene, runs = paper_run
    rate = 1.0 / (EVERY * scene.dt)
    layers = [runs["usda"][0], samples_layer_path(runs["usda"][0]), runs["usdc"][0]]
    for path in layers:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
        assert layer.HasTimeCodesPerSecond() and layer.HasFramesPerSecond(), path
        assert layer.timeCodesPerSecond == pytest.approx(rate) == layer.framesPerSecond, path


def test_flattened_text_stage_is_one_layer_with_the_samples(paper_run, tmp_path):
    scene, runs = paper_run
    src = runs["usda"][0]
    dst = flatten_stage(src, src.with_name("flat.usdc"))
    layer = Sdf.Layer.OpenAsAnonymous(str(dst))
    assert list(layer.subLayerPaths) == []
    assert layer.framesPerSecond == pytest.approx(1.0 / (EVERY * scene.dt))
    flat, composed = Usd.Stage.Open(str(dst)), Usd.Stage.Open(str(runs["usdc"][0]))
    points = [UsdGeom.Mesh(s.GetPrimAtPath("/World/Object/Surface")).GetPointsAttr() for s in (flat, composed)]
    assert points[0].GetTimeSamples() == points[1].GetTimeSamples()
    np.testing.assert_array_equal(np.asarray(points[0].Get(30.0)), np.asarray(points[1].Get(30.0)))
    assert scene_from_stage(dst).to_dict() == scene_from_stage(src).to_dict()
    with pytest.raises(UsdError, match="not found"):
        flatten_stage(tmp_path / "missing.usda", tmp_path / "x.usdc")


def test_untouched_object_has_no_red(tmp_path):
    # falling freely (no floor, no sphere), nothing deforms the object: its plasticDeformation is float32 rounding
    # (~1e-8 m), which a colour scale of the run's largest value alone would show in full red
    scene = load_scene(PAPER, {"sphere.enabled": False, "floor.enabled": False, "simulation.steps": 100})
    stage_path = tmp_path / "still.usdc"
    run_scene(scene, tmp_path, device="cpu", usd_path=stage_path, usd_every=10)
    stage = Usd.Stage.Open(str(stage_path))
    mesh = UsdGeom.PrimvarsAPI(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Object/Surface")))
    times = mesh.GetPrimvar("plasticDeformation").GetAttr().GetTimeSamples()
    noise = max(float(np.max(mesh.GetPrimvar("plasticDeformation").Get(t))) for t in times)
    assert 0 < noise < 1e-6  # rounding, not a dent
    for t in times:
        colors = np.asarray(mesh.GetPrimvar("displayColor").Get(t))
        np.testing.assert_allclose(colors, 0.8, atol=0.01)  # light grey: red and green channels alike
    scale = stage.GetDefaultPrim().GetAttribute("warp_rheo:run:colorScale").Get()
    assert scale == pytest.approx(COLOR_SCALE_FLOOR * scene.object.spacing)


def test_stage_reads_in_a_fresh_process(paper_run):
    # re-running a stage reads its root layer through pxr.Sdf; usd-core before 25.8 knows no file format until
    # pxr.Usd is imported, which a fresh `warp-rheo run STAGE` process had not done
    _, runs = paper_run
    code = ("import sys; from warp_rheo.usd_io import read_stage_tables; "
            "t, r = read_stage_tables(sys.argv[1]); print(t['material']['kv'], r['usdEvery'])")
    for stage_path, _ in runs.values():
        out = subprocess.run([sys.executable, "-c", code, str(stage_path)], capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0, out.stderr[-2000:]
        assert out.stdout.split() == ["1000.0", str(EVERY)]


def test_textured_faces_carry_the_maps_relative_to_the_stage(paper_run):
    _, runs = paper_run
    stage_path, _ = runs["usda"]
    stage = Usd.Stage.Open(str(stage_path))
    subsets = {s.GetPrim().GetName(): s for s in
               UsdGeom.Subset.GetAllGeomSubsets(UsdGeom.Imageable(stage.GetPrimAtPath("/World/Object/Surface")))}
    assert set(subsets) == {"textured", "plain"}
    textured = np.asarray(subsets["textured"].GetIndicesAttr().Get())
    assert len(textured) == 50  # the +y face of a 6 x 6 x 6 lattice: 25 squares
    shader = {p.GetName(): p for p in stage.GetPrimAtPath("/World/Looks/ObjectTextured").GetChildren()}
    surface = shader["PreviewSurface"]
    normal_src = surface.GetAttribute("inputs:normal").GetConnections()[0].GetPrimPath()
    height_src = surface.GetAttribute("inputs:displacement").GetConnections()[0].GetPrimPath()
    for src, name in ((normal_src, "drop_normal.png"), (height_src, "drop_height.png")):
        asset = stage.GetPrimAtPath(src).GetAttribute("inputs:file").Get()
        assert asset.path == f"./{name}" and Path(asset.resolvedPath) == stage_path.parent / name
        assert (stage_path.parent / name).read_bytes() == (PAPER.parent.parent / "textures" /
                                                           name.replace("drop", "paper_slope")).read_bytes()
    tables, _ = read_stage_tables(stage_path)
    assert tables["texture"]["height_map"] == str(stage_path.parent / "drop_height.png")


def test_round_trip_reproduces_the_csv(paper_run, tmp_path):
    scene, runs = paper_run
    stage_path, _ = runs["usda"]
    # the stage and the files beside it travel: re-run it from another folder
    moved = tmp_path / "moved"
    moved.mkdir()
    for f in stage_path.parent.glob("drop*"):
        shutil.copy(f, moved / f.name)
    again = scene_from_stage(moved / "drop.usda")
    a, b = scene.to_dict(), again.to_dict()
    for key in ("height_map", "normal_map"):
        assert Path(b["texture"][key]).parent == moved and Path(b["texture"][key]).is_file()
        a["texture"].pop(key), b["texture"].pop(key)
    assert a == b  # every parameter, simulation.steps included
    assert main(["run", str(moved / "drop.usda"), "--out", str(tmp_path / "rerun"), "--quiet"]) == 0
    first = read_sphere_csv(stage_path.parent / "sphere.csv")
    second = read_sphere_csv(tmp_path / "rerun" / "sphere.csv")
    assert first.shape == second.shape == (STEPS + 1, 8)
    np.testing.assert_allclose(second, first, rtol=1e-6, atol=1e-6)  # float32 rounding; in fact identical


def test_background_writer_writes_the_same_stage(tmp_path):
    from warp_rheo.sim import Simulator

    scene = load_scene(PAPER, {"simulation.steps": 95})
    sim = Simulator(scene, device="cpu")
    for d in "abc":
        (tmp_path / d).mkdir()
    recorders = [UsdRecorder(sim, tmp_path / "a" / "s.usda", every=10, background="process"),
                 UsdRecorder(sim, tmp_path / "b" / "s.usda", every=10, background=False),
                 UsdRecorder(sim, tmp_path / "c" / "s.usda", every=10, background="thread")]
    assert recorders[0].background and not recorders[1].background and recorders[2].background
    result = sim.run(95, on_chunk=lambda done: [r.on_chunk(done) for r in recorders], chunk=5)
    for r in recorders:
        r.finish(result)
    for name in ("s.usda", "s_samples.usdc"):
        a, b, c = (Sdf.Layer.OpenAsAnonymous(str(tmp_path / d / name)).ExportToString() for d in "abc")
        assert a == b == c, name
    stage = Usd.Stage.Open(str(tmp_path / "a" / "s.usda"))
    # chunks of 5 steps, a sample every 10, and the final state at the fractional time code 9.5
    assert UsdGeom.Mesh(stage.GetPrimAtPath("/World/Object/Surface")).GetPointsAttr().GetTimeSamples() == \
        [float(k) for k in range(10)] + [9.5]
    assert stage.GetEndTimeCode() == 9.5


def test_broken_writer_process_falls_back_to_writing_here(tmp_path):
    from warp_rheo.sim import Simulator

    sim = Simulator(load_scene(PAPER), device="cpu")
    recorder = UsdRecorder(sim, tmp_path / "s.usdc", every=10, background=True)
    recorder._writer.proc.kill()
    result = sim.run(100, on_chunk=recorder.on_chunk, chunk=10)
    with pytest.warns(UserWarning, match="writer process failed"):
        recorder.finish(result)
    assert validation_errors(tmp_path / "s.usdc") == []


def test_device_blocks_equal_host_copies():
    # the GPU path (device blocks, wp.copy) runs on the CPU too: it must record what the host path records
    from warp_rheo.sim import Simulator
    from warp_rheo.usd_io import _RecordSource, _Samples

    sim = Simulator(load_scene(PAPER), device="cpu")
    source = _RecordSource(sim, 0)
    host, dev = _Samples(source, 0), _Samples(source, 0, on_host=False)
    dev.slots = 3  # several flushes
    assert host.on_host and not dev.on_host
    for _ in range(8):
        sim.step(7)
        step = host.current_step()
        assert dev.current_step() == step
        source.update()
        host.record(step)
        dev.record(step)
    a, b = host.arrays(), dev.arrays()
    assert a.keys() == b.keys() and len(a["steps"]) == 8
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    np.testing.assert_array_equal(a["particle_q"][-1], sim.points().astype(np.float32))


def test_pointer_is_a_sphere_too(tmp_path):
    scene = load_scene(PAPER, {"pointer.enabled": True, "simulation.steps": 30})
    stage_path = tmp_path / "p.usdc"
    run_scene(scene, tmp_path, device="cpu", usd_path=stage_path, usd_every=10)
    stage = Usd.Stage.Open(str(stage_path))
    pointer = UsdGeom.Sphere(stage.GetPrimAtPath("/World/Pointer"))
    assert pointer and pointer.GetRadiusAttr().Get() == scene.pointer.radius
    assert pointer.GetOrderedXformOps()[0].GetTimeSamples() == [0.0, 1.0, 2.0, 3.0]
    assert validation_errors(stage_path) == []


@pytest.mark.parametrize("name,needle", [("out.txt", "extension"), ("missing/out.usda", "does not exist")])
def test_bad_usd_path_is_one_line(tmp_path, name, needle, capsys):
    path = tmp_path / name
    code = main(["run", str(PAPER), "--steps", "10", "--usd", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and needle in err and str(path) in err and "\n" not in err


def test_unwritable_folder_is_one_line(tmp_path, capsys):
    if os.geteuid() == 0:
        folder = Path("/proc")  # not writable, even by root
    else:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o500)
    path = folder / "out.usda"
    code = main(["run", str(PAPER), "--steps", "10", "--usd", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "not writable" in err and str(path) in err and "\n" not in err
    with pytest.raises(UsdError, match="positive"):
        from warp_rheo.sim import Simulator

        UsdRecorder(Simulator(load_scene(PAPER), device="cpu"), tmp_path / "s.usda", every=0)


def test_stage_without_warp_rheo_data_is_a_clear_error(tmp_path, capsys):
    plain = tmp_path / "plain.usda"
    stage = Usd.Stage.CreateNew(str(plain))
    UsdGeom.Xform.Define(stage, "/World")
    stage.Save()
    with pytest.raises(UsdError, match="no warp_rheo scene"):
        scene_from_stage(plain)
    assert main(["run", str(plain), "--out", str(tmp_path / "o")]) == 2
    assert main(["run", str(tmp_path / "missing.usdc"), "--out", str(tmp_path / "o")]) == 2
    (tmp_path / "junk.usda").write_text("not usd at all")
    assert main(["run", str(tmp_path / "junk.usda"), "--out", str(tmp_path / "o")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 3 and all(line.startswith("error: ") for line in errors)


def test_check_reads_a_stage_like_run_does(tmp_path, capsys):
    """`warp-rheo check` takes a USD stage a run wrote, as `run` does (its scene is read back from the stage)."""
    stage = tmp_path / "drop.usdc"
    assert main(["run", str(PAPER), "--steps", "10", "--usd", str(stage), "--out", str(tmp_path / "o"),
                 "--quiet"]) == 0
    capsys.readouterr()
    assert main(["check", str(stage)]) == 0
    out = capsys.readouterr().out
    assert "6x6x6 points" in out and "dt" in out
