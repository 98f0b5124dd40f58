"""Scene validation and the command line: clear one-line errors, exit code 2, the files a run writes."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warp_rheo.cli import main
from warp_rheo.scene import SceneError, load_scene, scene_from_dict

PAPER = str(Path(__file__).resolve().parent.parent / "scenes" / "paper_sphere_drop.toml")


def test_paper_scene_holds_table_1_and_section_8(paper_scene_path):
    s = load_scene(paper_scene_path)
    assert s.object.points_per_side == (6, 6, 6) and s.object.spacing == 0.6 and s.object.mass == 100.0
    assert s.object.center == (-1.0, 0.0, 0.0)
    assert (s.material.kv, s.material.cv, s.material.cd) == (1000.0, 0.8, 100000.0)
    assert s.material.k_area == s.material.k_volume == 100.0 and s.material.a0 == 0.5
    assert (s.sphere.radius, s.sphere.mass, s.sphere.position) == (0.5, 1.0, (-1.7, 2.5, 0.0))
    assert (s.dt, s.simulation.steps, s.floor.y, s.texture.height_scale) == (1e-3, 1000, -2.0, 0.3)
    assert (s.floor.stiffness, s.floor.damping, s.contact.stiffness, s.contact.damping) == (1e5, 1e2, 1e4, 10.0)
    assert s.texture.faces == ("+y",) and s.texture.height_map.is_file() and s.texture.normal_map.is_file()


BAD = [
    ({"material": {"kvv": 1.0}}, "material.kvv"),
    ({"materials": {}}, "[materials]"),
    ({"material": {"kv": "soft"}}, "material.kv"),
    ({"material": {"cd": float("nan")}}, "finite"),
    ({"material": {"cd": float("inf")}}, "finite"),
    ({"object": {"mass": -100.0}}, "object.mass"),
    ({"object": {"spacing": 0.0}}, "object.spacing"),
    ({"sphere": {"radius": -0.5}}, "sphere.radius"),
    ({"simulation": {"dt": 0.0}}, "simulation.dt"),
    ({"simulation": {"steps": 1.5}}, "simulation.steps"),
    ({"object": {"points_per_side": [6, 1, 6]}}, "at least 2"),
    ({"object": {"points_per_side": [6, 6]}}, "object.points_per_side"),
    ({"material": {"voigt_damping": "radial"}}, "material.voigt_damping"),
    ({"texture": {"enabled": True, "height_map": "missing.png", "normal_map": "missing.png"}}, "not found"),
    ({"texture": {"enabled": True, "use_normal": False}}, "texture.height_map"),
    ({"texture": {"faces": ["top"]}}, "texture.faces"),
    ({"material": {"a0": 1.0}}, "material.a0"),
    ({"floor": {"enabled": "yes"}}, "floor.enabled"),
]


@pytest.mark.parametrize("tables,needle", BAD)
def test_bad_scene_is_one_line_naming_the_key(tables, needle, tmp_path):
    with pytest.raises(SceneError) as e:
        scene_from_dict(tables, tmp_path / "s.toml")
    msg = str(e.value)
    assert needle in msg and "\n" not in msg


def test_overrides_parse_and_validate(paper_scene_path):
    s = load_scene(paper_scene_path, {"material.kv": "500", "texture.enabled": "false"})
    assert s.material.kv == 500.0 and s.texture.enabled is False
    with pytest.raises(SceneError, match="unknown scene key 'material.stiffness'"):
        load_scene(paper_scene_path, {"material.stiffness": 1.0})


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "warp_rheo", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("args,needle", [
    (["run", "nope.toml", "--out", "x"], "scene file not found"),
    (["run", PAPER, "--set", "object.mass=-1"], "object.mass"),
    (["run", PAPER, "--set", "material"], "--set expects key=value"),
    (["run", PAPER, "--set", "texture.normal_map=missing.png"], "not found"),
    (["run", PAPER, "--device", "tpu:7"], "--device"),
])
def test_cli_bad_input_exits_2_without_traceback(args, needle):
    r = run_cli(*args)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and "Traceback" not in r.stderr


def test_cli_bad_toml_and_unwritable_output(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[material\nkv = 1")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["run", PAPER, "--out", str(blocker / "sub"), "--quiet"]) == 2


def test_cli_run_writes_csv_and_summary(tmp_path):
    out = tmp_path / "run"
    assert main(["run", PAPER, "--steps", "50", "--out", str(out), "--quiet", "--set", "material.kv=900"]) == 0
    lines = (out / "sphere.csv").read_text().splitlines()
    assert lines[0] == "step,t,x,y,z,vx,vy,vz"
    rows = np.loadtxt(out / "sphere.csv", delimiter=",", skiprows=1)
    assert rows.shape == (51, 8) and rows[0, 0] == 0 and rows[-1, 0] == 50
    np.testing.assert_allclose(rows[0, 2:5], [-1.7, 2.5, 0.0], atol=1e-6)
    assert rows[1, 6] == pytest.approx(-9.8e-3, rel=1e-5)  # first step: free fall
    s = json.loads((out / "summary.json").read_text())
    for key in ("scene", "device", "steps", "dt", "wall_seconds", "steps_per_second", "points", "edges", "tets",
                "triangles", "final", "finite"):
        assert key in s
    assert (s["points"], s["edges"], s["tets"], s["triangles"]) == (216, 990, 625, 300)
    assert s["steps"] == 50 and s["finite"] is True and s["parameters"]["material"]["kv"] == 900.0
    np.testing.assert_allclose(s["final"]["sphere"]["position"], rows[-1, 2:5], atol=1e-6)


def test_cli_explain_lists_only_what_the_scene_needs(capsys):
    fused = ["--path", "fused"]
    assert main(["run", PAPER, "--explain", *fused]) == 0
    out = capsys.readouterr().out
    assert "contacts_textured=1x(faces=300" in out and "edges=990,triangles=300,tets=625" in out
    assert main(["run", PAPER, "--explain", *fused, "--set", "texture.enabled=false"]) == 0
    out = capsys.readouterr().out
    assert "contacts=1x(faces=300" in out and "textured" not in out
    assert main(["run", PAPER, "--explain", *fused, "--set", "texture.enabled=false", "--set", "material.k_area=0",
                 "--set", "sphere.enabled=false"]) == 0
    out = capsys.readouterr().out
    assert "contacts" not in out and "triangles=0," in out and "tets=625" in out
    # the default on the CPU: the lattice path; nothing to scatter, no step_forces at all
    assert main(["run", PAPER, "--explain"]) == 0
    out = capsys.readouterr().out
    assert "(path lattice)" in out and "edges=0,triangles=300,tets=0;contacts_textured" in out
    assert main(["run", PAPER, "--explain", "--set", "material.k_area=0", "--set", "sphere.enabled=false"]) == 0
    out = capsys.readouterr().out
    assert "lattice_forces" in out and "step_forces" not in out


def test_cli_paper_writes_both_trajectories_and_the_figure(tmp_path):
    out = tmp_path / "paper"
    assert main(["paper", "--out", str(out), "--quiet"]) == 0
    tex = np.loadtxt(out / "sphere_texture.csv", delimiter=",", skiprows=1)
    flat = np.loadtxt(out / "sphere_notexture.csv", delimiter=",", skiprows=1)
    assert tex.shape == flat.shape == (1001, 8)
    assert np.abs(flat[:, 2] + 1.7).max() < 0.15 and np.abs(tex[:, 2] + 1.7).max() > 0.5
    png = (out / "paper_xy.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10000


def test_cli_paper_with_usd_writes_a_stage_per_run(tmp_path):
    from pxr import Usd

    out = tmp_path / "paper"
    assert main(["paper", "--out", str(out), "--quiet", "--usd", "usdc", "--usd-every", "50"]) == 0
    for label in ("texture", "notexture"):
        stage = Usd.Stage.Open(str(out / f"paper_{label}.usdc"))
        assert stage.GetEndTimeCode() == 20 and stage.GetPrimAtPath("/World/Sphere")


def test_integrator_key_picks_the_runge_kutta_step(tmp_path):
    import warp_rheo as wr
    from warp_rheo.paths import RungeKuttaPath
    from warp_rheo.runner import run_scene

    scene = load_scene(PAPER, {"simulation.integrator": "rk4", "simulation.steps": 20})
    out = run_scene(scene, tmp_path)
    assert isinstance(out.simulator.step_path, RungeKuttaPath) and out.summary["finite"]
    # the Python API's constructor is the same one: it honours the key too (it used to run Euler)
    sim = wr.Simulator(scene, device="cpu")
    assert sim.integrator == "rk4" and isinstance(sim.step_path, RungeKuttaPath)
    assert any(ln.name.startswith("rk_stage") for ln in sim.launches())
    with pytest.raises(SceneError, match="simulation.integrator"):
        load_scene(PAPER, {"simulation.integrator": "verlet"})


def test_cli_path_option_selects_the_step_and_refuses_what_does_not_apply(capsys, tmp_path):
    assert main(["run", PAPER, "--explain", "--path", "lattice"]) == 0
    out = capsys.readouterr().out
    assert "(path lattice)" in out and "lattice_forces[cells=216," in out
    code = main(["run", PAPER, "--path", "lattice", "--set", "simulation.edge_state_update=end_of_step",
                 "--quiet", "--out", str(tmp_path / "o")])
    assert code == 2 and "--path lattice" in capsys.readouterr().err


# ---- subcommand registration -------------------------------------------------------------------------------


def test_every_subcommand_is_registered():
    from warp_rheo import cli

    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    assert {"run", "paper", "check", "sweep", "haptic"} <= set(sub.choices)


def _raising(exc):
    def importer():
        raise exc

    return importer


def test_a_missing_optional_package_leaves_a_command_that_says_what_to_install(monkeypatch, capsys):
    from warp_rheo import cli

    missing = ModuleNotFoundError("No module named 'distributed'", name="distributed")
    monkeypatch.setattr(cli, "SUBCOMMANDS", (*cli.SUBCOMMANDS, ("fake", _raising(missing))))
    assert main(["fake", "scene.toml", "--anything"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'distributed'" in err[0] and "pip install 'warp-rheo[cluster]'" in err[0]
    assert main(["run", PAPER, "--explain"]) == 0  # the other commands are there


@pytest.mark.parametrize("exc", [
    ModuleNotFoundError("No module named 'warp_rheo.nope'", name="warp_rheo.nope"),  # a bug in the package
    ModuleNotFoundError("No module named 'numpyy'", name="numpyy"),  # a misspelt dependency
    ImportError("cannot import name 'x' from 'warp_rheo.scene'", name="warp_rheo.scene"),
])
def test_a_broken_subcommand_module_stops_the_cli(monkeypatch, exc):
    from warp_rheo import cli

    monkeypatch.setattr(cli, "SUBCOMMANDS", (*cli.SUBCOMMANDS, ("fake", _raising(exc))))
    with pytest.raises(ImportError, match=str(exc)):
        cli.build_parser()


def test_scene_deepcopy_and_pickle_round_trip():
    """A sweep script copies scenes (copy.deepcopy) and sends them to worker processes (pickle): both give an
    equal, still immutable scene instead of recursing in Section.__getattr__."""
    import copy
    import pickle

    s = load_scene(PAPER)
    for c in (copy.deepcopy(s), pickle.loads(pickle.dumps(s))):
        assert c.material.as_dict() == s.material.as_dict()
        assert [o.as_dict() for o in c.objects] == [o.as_dict() for o in s.objects]
        with pytest.raises(AttributeError, match="immutable"):
            c.material.kv = 1.0
        with pytest.raises(AttributeError, match="no key 'nope'"):
            _ = c.material.nope
