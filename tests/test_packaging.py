"""The package where users install it: built-in scenes by name, the wheel in a fresh environment run from outside
the checkout, the sdist's contents, and what importing warp_rheo does to Warp and to stderr.

The wheel test builds the sdist and, from it, the wheel (``python -m build --no-isolation``: the test extra has
``build`` and ``setuptools>=77``), installs the wheel with its dependencies into a new virtual environment (no
system site-packages; pip's cache makes it about a minute) and runs the README's command there. It is skipped, with
the reason, where pip can reach neither an index nor its cache, or with ``WARP_RHEO_SKIP_PACKAGING=1``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
import venv
import zipfile
from pathlib import Path

import pytest

import warp_rheo as wr
from warp_rheo.cli import main

ROOT = Path(__file__).resolve().parent.parent
PIP_OFFLINE = ("Could not find a version", "No matching distribution", "Failed to establish a new connection",
               "Temporary failure in name resolution", "Network is unreachable", "ConnectTimeout", "ReadTimeout",
               "Max retries exceeded", "ProxyError", "SSLError")
CUDA_WARNING = "Could not find or load the NVIDIA CUDA driver"


def _clean_env() -> dict:
    """The environment of a user's shell: no PYTHONPATH (nothing of the checkout), no virtualenv of this run."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


# ---- built-in scenes ------------------------------------------------------------------------------------------

def test_builtin_scenes_run_by_name(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # no scenes/ folder here
    assert {"paper_sphere_drop", "haptic_poke"} <= set(wr.builtin_scenes())
    by_name = wr.load_scene("paper_sphere_drop", {"material.kv": 500.0})
    by_file = wr.load_scene(ROOT / "scenes" / "paper_sphere_drop.toml", {"material.kv": 500.0})
    assert by_name.to_dict() == by_file.to_dict() and by_name.material.kv == 500.0
    assert wr.load_scene("paper_sphere_drop.toml").to_dict() == wr.load_scene("paper_sphere_drop").to_dict()
    # the scene's relative texture paths resolve beside the built-in scenes (textures/ next to scenes/)
    height = by_name.texture.height_map
    assert height.is_file() and height.parent.name == "textures"
    assert height.parent.parent == wr.builtin_scene_path("paper_sphere_drop").parent.parent


def test_a_file_in_the_folder_comes_before_a_builtin(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper_sphere_drop.toml").write_text("[material]\nkv = 123.0\n")
    assert wr.load_scene("paper_sphere_drop.toml").material.kv == 123.0
    assert wr.load_scene("paper_sphere_drop").material.kv == 1000.0  # no file of that exact name: the built-in


def test_unknown_scene_names_the_builtins(monkeypatch, tmp_path, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(wr.SceneError, match="paper_sphere_drop"):
        wr.load_scene("paper_sphere_dorp")
    with pytest.raises(wr.SceneError, match="no built-in scene 'nope'"):
        wr.builtin_scene_path("nope")
    assert main(["run", "paper_sphere_dorp", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: scene file not found: paper_sphere_dorp") and "haptic_poke" in err
    assert "\n" not in err


# ---- Warp settings, stderr, logging ------------------------------------------------------------------------------

def _python(code: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=cwd)


def test_import_leaves_warp_log_level_alone(tmp_path):
    out = _python("import warp as wp; wp.config.log_level = wp.LOG_DEBUG; import warp_rheo; warp_rheo.Simulator; "
                  "import warp_rheo._warp; print(wp.config.log_level)", tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-1] == "10"


def test_warp_rheo_module_import_leaves_warp_log_level_alone(tmp_path):
    out = _python("import warp as wp; wp.config.log_level = wp.LOG_DEBUG; import warp_rheo._warp; "
                  "print(wp.config.log_level)", tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-1] == "10"


def test_no_cuda_driver_warning_on_a_cpu_only_machine(tmp_path):
    from warp_rheo._warp import cuda_driver_present

    if cuda_driver_present():
        pytest.skip("this machine has the CUDA driver: Warp prints no such warning")
    plain = _python("import warp; warp.init()", tmp_path)
    assert CUDA_WARNING in plain.stderr  # what a bare wp.init() prints here: the test can see it
    ours = _python("import sys; print('before', file=sys.stderr); import warp_rheo._warp as w; "
                   "print('after', file=sys.stderr); print(w.wp.get_device('cpu'))", tmp_path)
    assert ours.returncode == 0, ours.stderr[-2000:]
    assert CUDA_WARNING not in ours.stderr
    assert ours.stderr.split() == ["before", "after"] and ours.stdout.split()[-1] == "cpu"


def test_set_verbosity_sets_both_logs():
    import logging

    import warp as wp

    from warp_rheo import log

    logger = logging.getLogger("warp_rheo")
    saved = logger.level, list(logger.handlers), wp.config.log_level, log._warp_level, log._handler
    try:
        assert log.set_verbosity(0) == 0
        assert logger.level == logging.WARNING and wp.config.log_level == wp.LOG_WARNING
        assert log.set_verbosity(verbose=2) == 2
        assert logger.level == logging.DEBUG and wp.config.log_level == wp.LOG_DEBUG
        assert log.set_verbosity(quiet=3) == -1  # clamped
        assert logger.level == logging.ERROR and wp.config.log_level == wp.LOG_ERROR
        stream_handlers = [h for h in logger.handlers if isinstance(h, logging.StreamHandler)
                           and not isinstance(h, logging.NullHandler)]
        assert len(stream_handlers) == 1  # a later call replaces the handler of an earlier one
        assert log.get_logger("warp_rheo.usd_io").parent is logger and log.get_logger("x").name == "warp_rheo.x"
    finally:
        logger.setLevel(saved[0])
        logger.handlers[:] = saved[1]
        wp.config.log_level, log._warp_level, log._handler = saved[2], saved[3], saved[4]


# ---- the distributions -----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def dists(tmp_path_factory):
    """sdist and wheel of this checkout (the wheel built from the sdist, as pip builds one)."""
    if os.environ.get("WARP_RHEO_SKIP_PACKAGING"):
        pytest.skip("WARP_RHEO_SKIP_PACKAGING is set")
    pytest.importorskip("build", reason="python -m build needs the test extra (pip install -e '.[test]')")
    out = tmp_path_factory.mktemp("dist")
    r = subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(ROOT)],
                       capture_output=True, text=True, timeout=600, env=_clean_env())
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    sdist, wheel = sorted(out.glob("*.tar.gz")), sorted(out.glob("*.whl"))
    assert len(sdist) == 1 and len(wheel) == 1
    return sdist[0], wheel[0]


def test_sdist_has_tests_scenes_textures_and_license(dists):
    with tarfile.open(dists[0]) as tar:
        names = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
    for need in ("LICENSE", "README.md", "pyproject.toml", "MANIFEST.in", "tests/conftest.py", "tests/reference.py",
                 "tests/test_packaging.py", "scenes/paper_sphere_drop.toml", "scenes/haptic_poke.toml",
                 "textures/paper_slope_height.png", "textures/paper_slope_normal.png", "kernels/__init__.py",
                 ".ci/run", ".ci/oldest.txt"):
        assert need in names, need


def test_wheel_has_scenes_textures_and_license(dists):
    with zipfile.ZipFile(dists[1]) as whl:
        names = set(whl.namelist())
        meta = next(whl.read(n).decode() for n in names if n.endswith(".dist-info/METADATA"))
    for need in ("warp_rheo/data/scenes/paper_sphere_drop.toml", "warp_rheo/data/scenes/haptic_poke.toml",
                 "warp_rheo/data/textures/paper_slope_height.png", "warp_rheo/data/textures/paper_slope_normal.png",
                 "warp_rheo/kernels/__init__.py"):
        assert need in names, need
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert "License-Expression: Apache-2.0" in meta and "License-File: LICENSE" in meta
    assert "Requires-Dist: warp-lang>=1.18" in meta


@pytest.fixture(scope="module")
def installed(dists, tmp_path_factory):
    """A fresh virtual environment (no system site-packages) with the wheel and its dependencies."""
    env_dir = tmp_path_factory.mktemp("venv") / "env"
    venv.create(env_dir, with_pip=True, system_site_packages=False)
    bindir = env_dir / ("Scripts" if os.name == "nt" else "bin")
    r = subprocess.run([str(bindir / "python"), "-m", "pip", "install", "-q", "--retries", "1", "--timeout", "30",
                        str(dists[1])], capture_output=True, text=True, timeout=900, env=_clean_env())
    if r.returncode != 0:
        text = r.stdout + r.stderr
        if any(s in text for s in PIP_OFFLINE):
            pytest.skip("pip could fetch the dependencies from neither an index nor its cache: "
                        + text.strip().splitlines()[-1][:200])
        pytest.fail(f"pip install of the wheel failed:\n{text[-3000:]}")
    return bindir


def test_wheel_runs_the_readme_command_outside_the_checkout(installed, tmp_path):
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = _clean_env()
    where = subprocess.run([str(installed / "python"), "-c", "import warp_rheo as w; print(w.__file__); "
                            "print(w.load_scene('paper_sphere_drop').texture.height_map)"],
                           capture_output=True, text=True, timeout=300, cwd=work, env=env)
    assert where.returncode == 0, where.stderr[-2000:]
    module, height = (Path(line) for line in where.stdout.split())
    assert installed.parent in module.parents and ROOT not in module.parents  # the installed copy, not the checkout
    assert installed.parent in height.parents and height.is_file()  # the texture inside the installed package

    out = work / "paper"
    r = subprocess.run([str(installed / "warp-rheo"), "paper", "--out", str(out), "--set", "simulation.steps=50",
                        "--quiet"], capture_output=True, text=True, timeout=600, cwd=work, env=env)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert (out / "paper_xy.png").stat().st_size > 0
    assert (out / "sphere_texture.csv").is_file() and (out / "sphere_notexture.csv").is_file()
    run = subprocess.run([str(installed / "warp-rheo"), "run", "haptic_poke", "--steps", "20", "--out",
                          str(work / "poke"), "--quiet"], capture_output=True, text=True, timeout=600, cwd=work,
                         env=env)
    assert run.returncode == 0, (run.stdout + run.stderr)[-3000:]
    assert (work / "poke" / "sphere.csv").is_file()
