"""The feature set of a scene: what its step needs, fixed when the Model is built (``warp_rheo.model``).

Kernel factories take it plus keyword flags of their own (the watchdog, the CPU's serial variants, a point
update's part ...) and specialise with ``wp.static``: a scene without texture compiles no texture lookup, a scene
without a sphere launches no contact kernel.
"""

from dataclasses import dataclass, replace
from enum import Enum

import warp as wp

__all__ = ["Features", "PointUpdate", "FEATURE_TESTS", "DAMPING_MODELS", "TEXTURED_CONTACTS"]

FEATURE_TESTS = ("pseudo_normal", "every_face")  # contact.feature_test (docs/model.md §5.6); the first is the default
TEXTURED_CONTACTS = ("face_region", "nearest")  # contact.textured_contact (docs/model.md §5.7)
DAMPING_MODELS = ("linear", "hunt_crossley")  # contact.damping_model (docs/model.md §5.8); the first is the default


class PointUpdate(Enum):
    """What a point-update launch integrates (docs/model.md §6.2)."""

    FULL = "full"  # velocity and position (the semi-implicit step)
    VELOCITY = "velocity"  # velocity only (end-of-step edge state: before the edges' update)
    POSITION = "position"  # position only (after it)


@dataclass(frozen=True)
class Features:
    """What a scene needs; the step launches only these kernels (and compiles only these variants)."""

    scalar: type  # wp.float32 or wp.float64
    edges: bool = True  # three-element edges (kv or cv > 0)
    area: bool = True  # area preservation (k_area > 0)
    volume: bool = True  # volume preservation (k_volume > 0)
    floor: bool = True
    friction: bool = False  # Coulomb friction on the floor
    spheres: int = 0  # rigid spheres a world (the dropped sphere, the haptic proxy)
    objects: int = 1  # objects a world ([[objects]]): more than one launches the object-object contact
    materials: bool = False  # the objects have materials of their own: elements read Rest.material by object
    capsules: bool = False  # a sphere is a capsule (a segment swept by its radius): the contacts find its
    #                         deepest point per feature (docs/model.md §5.11); off, a sphere scene compiles none of it
    boxes: bool = False  # a sphere is a rounded box (a box swept by its radius, docs/model.md §5.11b): likewise
    textured: bool = False  # a sphere meets a height or normal map
    axial: bool = False  # voigt_damping = "axial"
    force_clamp: bool = False  # paper_force_clamp
    gradient: bool = False  # shape_forces = "gradient"
    end_of_step_edges: bool = False  # edge_state_update = "end_of_step"
    substeps: int = 1
    fracture: bool = False  # edges break ([fracture] limits or a [blade] cut): the edge, area and volume
    #                         kernels skip gone elements, a fracture pass runs at each step's start (docs/cutting.md)
    cut_textured: bool = False  # with fracture, the cut faces carry a texture of their own (fracture.cut_height_map
    #                             or cut_normal_map): the face contact picks their maps (docs/cutting.md §4)
    self_contact: bool = False  # with fracture, the pieces of one object contact each other (fracture.self_contact):
    #                             component labels on the device, the object-object contact between labels
    #                             (kernels/components.py, docs/cutting.md §9)
    feature_test: str = FEATURE_TESTS[0]  # the outer-side test of edge and vertex contacts
    damping_model: str = DAMPING_MODELS[0]  # penalty damping of the sphere, pointer and floor contacts
    textured_contact: str = TEXTURED_CONTACTS[0]  # the textured contact rule (docs/model.md §5.7)

    def __post_init__(self):
        if self.scalar not in (wp.float32, wp.float64):
            raise ValueError(f"Features.scalar must be wp.float32 or wp.float64, got {self.scalar!r}")
        if self.feature_test not in FEATURE_TESTS:
            raise ValueError(f"feature_test must be one of {', '.join(FEATURE_TESTS)}, got {self.feature_test!r}")
        if self.textured_contact not in TEXTURED_CONTACTS:
            raise ValueError(f"textured_contact must be one of {', '.join(TEXTURED_CONTACTS)}, "
                             f"got {self.textured_contact!r}")
        if self.damping_model not in DAMPING_MODELS:
            raise ValueError(f"damping_model must be one of {', '.join(DAMPING_MODELS)}, got {self.damping_model!r}")
        if self.capsules and self.boxes:
            raise ValueError("Features: a capsule and a box in one scene are not supported (one tool kind per scene)")

    @property
    def nearest(self) -> bool:
        """The ``nearest`` textured contact is in force: a sphere meets a texture and the scene asks for it (the
        step then launches the nearest-triangle pass before the contacts)."""
        return self.textured and self.textured_contact == "nearest"

    @property
    def hunt_crossley(self) -> bool:
        """Hunt-Crossley damping (``contact.damping_model = "hunt_crossley"``), a static switch of the kernels."""
        return self.damping_model == "hunt_crossley"

    def but(self, **changes) -> "Features":
        """The same features with some changed (for tests and tools that build one kernel)."""
        return replace(self, **changes)
