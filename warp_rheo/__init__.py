"""warp_rheo: haptic rheological soft-object simulation with NVIDIA Warp.

The model is MODEL.md's reading of Yamaoka & Ido, "Haptic Rheological Simulation using Pseudo-Roughness of
Texture": a 5-tets-per-cell lattice whose edges are three-element (Voigt + damper) models, with area and volume
preservation, and sub-mesh roughness from height and normal maps felt through contact.
"""

__version__ = "0.1.0"

from .scene import Scene, SceneError, load_scene, scene_from_dict  # noqa: E402


def __getattr__(name):
    # keep `import warp_rheo` light (no Warp initialisation) until the simulator is used
    if name in ("Simulator", "RunResult"):
        from . import sim

        return getattr(sim, name)
    if name in ("build_model", "Model", "State"):
        from . import model

        return getattr(model, name)
    raise AttributeError(f"module 'warp_rheo' has no attribute '{name}'")


__all__ = ["Scene", "SceneError", "load_scene", "scene_from_dict", "Simulator", "RunResult", "build_model",
           "__version__"]
