"""warp_rheo: haptic rheological soft-object simulation with NVIDIA Warp.

The model is MODEL.md's reading of Yamaoka & Ido, "Haptic Rheological Simulation using Pseudo-Roughness of
Texture": a 5-tets-per-cell lattice whose edges are three-element (Voigt + damper) models, with area and volume
preservation, and sub-mesh roughness from height and normal maps felt through contact.
"""

__version__ = "0.1.0"


def _source_checkout_kernels() -> None:
    """Make ``warp_rheo.kernels`` importable straight from a source checkout (top-level ``kernels/``).

    An install maps ``kernels/`` into the package (pyproject's ``package-dir``); a script run from a checkout
    without installing (the tools on a bare GPU machine) finds it here instead.
    """
    import importlib.util
    import sys
    from pathlib import Path

    here = Path(__file__).resolve().parent
    if (here / "kernels").is_dir() or "warp_rheo.kernels" in sys.modules:
        return
    src = here.parent / "kernels"
    if importlib.util.find_spec("warp_rheo.kernels") is None and (src / "__init__.py").is_file():
        spec = importlib.util.spec_from_file_location("warp_rheo.kernels", src / "__init__.py",
                                                      submodule_search_locations=[str(src)])
        module = importlib.util.module_from_spec(spec)
        sys.modules["warp_rheo.kernels"] = module
        spec.loader.exec_module(module)
        globals()["kernels"] = module


_source_checkout_kernels()

from . import log  # noqa: E402, F401  (the "warp_rheo" logger, with its NullHandler)
from .scene import Scene, SceneError, builtin_scene_path, builtin_scenes, load_scene, scene_from_dict  # noqa: E402


def __getattr__(name):
    # keep `import warp_rheo` light (no Warp initialisation) until the simulator is used
    if name in ("Simulator", "RunResult"):
        from . import sim

        return getattr(sim, name)
    if name in ("build_model", "Model", "State"):
        from . import model

        return getattr(model, name)
    raise AttributeError(f"module 'warp_rheo' has no attribute '{name}'")


__all__ = ["Scene", "SceneError", "load_scene", "scene_from_dict", "builtin_scenes", "builtin_scene_path",
           "Simulator", "RunResult", "build_model", "__version__"]
