"""path="auto" on the CPU: the measured choice (warp_rheo.autotune), its cache, and that it changes no result.

No test asserts a timing: the measurement's clock is replaced by fixed figures where a choice is checked, and the
one real measurement only has to pick one of the candidates and cache it.
"""

import json
import logging
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import PAPER_SCENE

from warp_rheo import autotune, load_scene
from warp_rheo.sim import Simulator

CANDIDATES = ["scatter", "fused", "lattice", "persistent"]  # the paper scene's
SLOW = 9e-4  # a path a fake timing does not name


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """Measurement on (the suite's conftest turns it off), the cache in a fresh folder."""
    monkeypatch.setenv(autotune.ENV_AUTOTUNE, "1")
    monkeypatch.setenv(autotune.ENV_CACHE_DIR, str(tmp_path / "cache"))
    return tmp_path / "cache" / autotune.CACHE_FILE


def fake_timing(monkeypatch, seconds: dict):
    """Every trial's time a step from ``seconds`` by its path (``SLOW`` for one it does not name); the calls are
    counted."""
    calls = []

    def step_seconds(trial, slot):
        calls.append(trial.path)
        return seconds.get(trial.path, SLOW)

    monkeypatch.setattr(autotune, "step_seconds", step_seconds)
    return calls


def no_timing(monkeypatch):
    def step_seconds(trial, slot):
        raise AssertionError("nothing should be measured here")

    monkeypatch.setattr(autotune, "step_seconds", step_seconds)


def scene(**overrides):
    return load_scene(PAPER_SCENE, overrides)


def test_cache_dir_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv(autotune.ENV_CACHE_DIR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert autotune.cache_path() == tmp_path / "xdg" / "warp_rheo" / "auto_paths.json"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert autotune.cache_path() == tmp_path / "home" / ".cache" / "warp_rheo" / "auto_paths.json"
    monkeypatch.setenv(autotune.ENV_CACHE_DIR, str(tmp_path / "mine"))
    assert autotune.cache_path() == tmp_path / "mine" / "auto_paths.json"


def test_cache_round_trip(cache):
    assert autotune.load_cache() == {}
    assert autotune.save_decision("k1", {"path": "fused", "seconds_per_step": {"fused": 1e-4}})
    assert autotune.save_decision("k2", {"path": "lattice"})
    got = autotune.load_cache()
    assert got["k1"]["path"] == "fused" and got["k1"]["seconds_per_step"] == {"fused": 1e-4}
    assert got["k2"]["path"] == "lattice"
    assert json.loads(cache.read_text())["version"] == autotune.CACHE_VERSION
    assert [p.name for p in cache.parent.iterdir()] == [cache.name]  # no temporary file left


def test_the_measured_choice_is_cached_and_reused(cache, monkeypatch):
    calls = fake_timing(monkeypatch, {"scatter": 3e-4, "fused": 2e-4, "lattice": 1e-4})
    sim = Simulator(scene(), device="cpu")
    assert sim.path == "lattice"
    assert sorted(set(calls)) == sorted(CANDIDATES) and len(calls) == autotune.ROUNDS * len(CANDIDATES)
    entry = autotune.load_cache()[autotune.cache_key(sim)]
    assert entry["path"] == "lattice" and entry["seconds_per_step"]["fused"] == 2e-4
    assert entry["fields"]["points"] == 216
    no_timing(monkeypatch)  # the second simulator of this shape reads the cache
    assert Simulator(scene(**{"material.kv": 500.0}), device="cpu").path == "lattice"


@pytest.mark.parametrize("fastest", CANDIDATES)
def test_forced_timing_picks_the_fastest(cache, monkeypatch, fastest):
    times = {p: 2e-4 for p in CANDIDATES}
    times[fastest] = 1e-4
    fake_timing(monkeypatch, times)
    assert Simulator(scene(), device="cpu").path == fastest


def test_refresh_measures_again(cache, monkeypatch):
    fake_timing(monkeypatch, {"scatter": 3e-4, "fused": 1e-4, "lattice": 2e-4})
    assert Simulator(scene(), device="cpu").path == "fused"
    fake_timing(monkeypatch, {"scatter": 1e-4, "fused": 3e-4, "lattice": 2e-4})
    assert Simulator(scene(), device="cpu").path == "fused"  # cached
    monkeypatch.setenv(autotune.ENV_AUTOTUNE, "refresh")
    assert Simulator(scene(), device="cpu").path == "scatter"
    monkeypatch.setenv(autotune.ENV_AUTOTUNE, "1")
    no_timing(monkeypatch)
    assert Simulator(scene(), device="cpu").path == "scatter"


def test_the_lattice_is_no_candidate_where_it_does_not_apply(cache, monkeypatch):
    from warp_rheo.model import Model

    monkeypatch.setattr(Model, "lattice_rest_table", lambda self: (None, "not a uniform lattice (test)"))
    calls = fake_timing(monkeypatch, {"scatter": 2e-4, "fused": 1e-4, "lattice": 0.0})
    assert Simulator(scene(), device="cpu").path == "fused"
    assert "lattice" not in calls and set(calls) == {"scatter", "fused", "persistent"}


def test_the_persistent_step_is_no_candidate_where_it_does_not_apply(cache, monkeypatch):
    calls = fake_timing(monkeypatch, {"scatter": 2e-4, "fused": 1e-4, "lattice": 3e-4, "persistent": 0.0})
    sim = Simulator(scene(**{"contact.textured_contact": "nearest"}), device="cpu")
    assert sim.path == "fused" and "persistent" not in calls and set(calls) == {"scatter", "fused", "lattice"}


def test_autotune_off_keeps_the_rule(cache, monkeypatch):
    monkeypatch.setenv(autotune.ENV_AUTOTUNE, "0")
    no_timing(monkeypatch)
    assert Simulator(scene(), device="cpu").path == "lattice"  # the CPU's rule (paths.auto_path)
    assert not cache.exists()


def test_end_of_step_edges_and_runge_kutta_measure_nothing(cache, monkeypatch):
    no_timing(monkeypatch)
    assert Simulator(scene(**{"simulation.edge_state_update": "end_of_step"}), device="cpu").path == "scatter"
    assert Simulator(scene(**{"simulation.integrator": "rk2"}), device="cpu").path == "fused"
    assert not cache.exists()


def test_a_gpu_keeps_the_rule(cache):
    gpu = SimpleNamespace(device=SimpleNamespace(is_cpu=False))
    assert autotune.choose(gpu, CANDIDATES) is None


def test_a_large_lattice_keeps_the_rule(cache, monkeypatch):
    no_timing(monkeypatch)
    monkeypatch.setattr(autotune, "MAX_POINTS", 100)
    assert Simulator(scene(), device="cpu").path == "lattice"


def test_a_corrupt_cache_is_ignored_and_rewritten(cache, monkeypatch, caplog):
    cache.parent.mkdir(parents=True)
    cache.write_text('{"version": 1, "entries": {"x": ')  # cut short
    with caplog.at_level(logging.WARNING, logger="warp_rheo"):
        assert autotune.load_cache() == {}
    assert "unreadable" in caplog.text
    fake_timing(monkeypatch, {"scatter": 3e-4, "fused": 1e-4, "lattice": 2e-4})
    sim = Simulator(scene(), device="cpu")
    assert sim.path == "fused"
    assert json.loads(cache.read_text())["entries"][autotune.cache_key(sim)]["path"] == "fused"
    for bad in ("[1, 2]", '{"version": 99, "entries": {}}', '{"version": 1, "entries": {"k": {"path": 3}}}'):
        cache.write_text(bad)
        assert autotune.load_cache() == {}


def test_an_unwritable_cache_is_a_warning(tmp_path, monkeypatch, caplog):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(autotune.ENV_AUTOTUNE, "1")
    monkeypatch.setenv(autotune.ENV_CACHE_DIR, str(blocker / "cache"))  # a folder under a file: mkdir fails
    calls = fake_timing(monkeypatch, {"scatter": 3e-4, "fused": 1e-4, "lattice": 2e-4})
    with caplog.at_level(logging.WARNING, logger="warp_rheo"):
        assert Simulator(scene(), device="cpu").path == "fused"
    assert "could not be cached" in caplog.text
    assert calls  # measured; the next one measures again
    n = len(calls)
    assert Simulator(scene(), device="cpu").path == "fused" and len(calls) == 2 * n


def test_a_failed_measurement_falls_back_to_the_rule(cache, monkeypatch, caplog):
    def broken(trial, slot):
        raise RuntimeError("no clock")

    monkeypatch.setattr(autotune, "step_seconds", broken)
    with caplog.at_level(logging.WARNING, logger="warp_rheo"):
        assert Simulator(scene(), device="cpu").path == "lattice"
    assert "the rule decides" in caplog.text and not cache.exists()


def test_the_key_changes_with_the_scene_shape_only(cache):
    def key(**o):
        return autotune.cache_key(Simulator(scene(**o), device="cpu", path="fused"))

    base = key()
    assert key(**{"material.kv": 500.0, "sphere.position": [0.0, 3.0, 0.0]}) == base  # values: same kernels
    shapes = [{"object.points_per_side": [5, 6, 6]}, {"simulation.precision": "float64"},
              {"texture.enabled": False}, {"simulation.integrator": "rk2"}, {"sphere.enabled": False},
              {"simulation.substeps": 2}, {"floor.friction": 0.3}]
    keys = [key(**o) for o in shapes]
    assert base not in keys and len(set(keys)) == len(keys)
    sim = Simulator(scene(), device="cpu", path="fused")
    fields = autotune.key_fields(sim)
    assert fields["cores"] >= 1 and fields["cpu"] and fields["warp"] and fields["features"]["scalar"] == "float32"
    assert autotune.cache_key(Simulator(scene(), device="cpu", path="fused", watchdog=False)) != base


@pytest.mark.parametrize("fastest,twin", [("scatter", "scatter"), ("persistent", "fused")])
def test_the_choice_changes_no_result(cache, monkeypatch, fastest, twin):
    """The auto simulator is the named path's, bit for bit (the Simulator being built is never stepped); on the CPU
    the persistent step runs one lane a world, the fused step's serial order: bit for bit the fused run."""
    times = {p: 3e-4 for p in CANDIDATES}
    times[fastest] = 1e-4
    fake_timing(monkeypatch, times)
    sc = scene(**{"simulation.precision": "float64"})
    auto = Simulator(sc, device="cpu")
    assert auto.path == fastest
    named = Simulator(sc, device="cpu", path=twin)
    a, b = auto.run(150), named.run(150)
    np.testing.assert_array_equal(a.sphere_q, b.sphere_q)
    np.testing.assert_array_equal(auto.points(), named.points())


def test_a_real_measurement_picks_a_candidate(cache):
    """The clock as it is (no figure asserted): one of the candidates, each timed, cached."""
    sim = Simulator(scene(), device="cpu")
    entry = autotune.load_cache()[autotune.cache_key(sim)]
    assert sim.path == entry["path"] in CANDIDATES
    assert sorted(entry["seconds_per_step"]) == sorted(CANDIDATES)
    assert all(0 < t < 1 for t in entry["seconds_per_step"].values())
    assert np.isfinite(sim.run(20).sphere_q).all()
