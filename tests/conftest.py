"""Shared test fixtures: the devices to test on (CPU always, CUDA where a GPU exists) and paths."""

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))  # the float64 reference: `import reference`

PAPER_SCENE = ROOT / "scenes" / "paper_sphere_drop.toml"

# path="auto" on the CPU measures the paths (warp_rheo.autotune): the suite keeps the rule, deterministic and
# leaving the user's cache alone; tests/test_autotune.py turns it on
os.environ.setdefault("WARP_RHEO_AUTOTUNE", "0")


def _devices():
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # the test run's choice: no greeting, no per-module compile lines
    from warp_rheo._warp import init  # wp.init() without the CUDA-driver warning on a CPU-only machine

    init()
    devs = ["cpu"]
    if wp.is_cuda_available():
        devs.append("cuda:0")
    only = os.environ.get("WARP_RHEO_TEST_DEVICES")
    return only.split(",") if only else devs


DEVICES = _devices()


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long-running test, run only with WARP_RHEO_SLOW=1")


def pytest_collection_modifyitems(config, items):
    if os.environ.get("WARP_RHEO_SLOW"):
        return
    skip = pytest.mark.skip(reason="slow: set WARP_RHEO_SLOW=1 to run")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


@pytest.fixture
def paper_scene_path():
    return PAPER_SCENE
