"""Derived quantities of a state: residual (plastic) deformation of the three-element edges.

In the three-element model the series damper ``cd`` holds the permanent part of an edge's deformation: once
the Voigt part has recovered (a X -> L), what stays is the damper's change of length
``(1 - a) X - (1 - a0) X0``. Per point it is averaged (by magnitude) over the incident edges.
"""

from __future__ import annotations

import numpy as np


def edge_plastic_elongation(points: np.ndarray, voigt_fraction: np.ndarray, edges: np.ndarray,
                            rest_points: np.ndarray, a0: float) -> np.ndarray:
    """Series-damper change of length per edge [m], shape [E] (positive: permanently stretched)."""
    length = np.linalg.norm(points[edges[:, 1]] - points[edges[:, 0]], axis=1)
    rest = np.linalg.norm(rest_points[edges[:, 1]] - rest_points[edges[:, 0]], axis=1)
    return (1.0 - voigt_fraction) * length - (1.0 - a0) * rest


def point_plastic_deformation(edge_values: np.ndarray, edges: np.ndarray, point_count: int) -> np.ndarray:
    """Mean |plastic elongation| of the edges at each point [m], shape [N]."""
    acc = np.zeros(point_count)
    cnt = np.zeros(point_count)
    mag = np.abs(edge_values)
    for k in range(2):
        np.add.at(acc, edges[:, k], mag)
        np.add.at(cnt, edges[:, k], 1.0)
    return acc / np.maximum(cnt, 1.0)


def plastic_deformation(sim, world: int = 0) -> dict[str, np.ndarray | float]:
    """Residual deformation of one world of a Simulator: per edge, per point, and the largest value [m]."""
    m = sim.model
    scene = m.scenes[world]
    lat = m.lattice
    rest = m.rest_points(world)
    e = edge_plastic_elongation(sim.points(world), sim.voigt_fraction(world), lat.edges, rest, scene.material.a0)
    p = point_plastic_deformation(e, lat.edges, lat.point_count)
    return {"edge": e, "point": p, "max": float(np.abs(e).max()) if len(e) else 0.0}
