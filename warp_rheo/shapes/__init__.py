"""Objects of any closed shape (issue 18): a triangle mesh voxelised into the paper's lattice (docs/shapes.md).

Pipeline: :func:`load_mesh` (read + validate) -> :func:`voxelize` (winding-number cell mask, manifold repair,
largest component) -> :func:`lattice_from_mask` (the box lattice's 5-tet split restricted to the active cells)
-> :func:`build_mesh_lattice` (all three, then surface points snapped onto the source surface, uv from it).
"""

from .lattice import MeshLattice, build_mesh_lattice, closest_points, lattice_from_mask  # noqa: E402
from .mesh import MeshError, SourceMesh, load_mesh, mesh_from_arrays
from .voxel import Voxels, voxelize

__all__ = ["MeshError", "SourceMesh", "load_mesh", "mesh_from_arrays", "Voxels", "voxelize", "MeshLattice",
           "lattice_from_mask", "build_mesh_lattice", "closest_points"]
