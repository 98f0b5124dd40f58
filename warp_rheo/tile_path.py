"""The tile step path: the box lattice's cells by thread blocks of bricks, the point update fused in
(kernels/tile_lattice.py, docs/performance.md "The tile step").

``path="tile"``: a (sub)step is ``step_forces`` (the surface triangles and the contacts, scattered into the force
accumulator, where the scene has them), then ``tile_step`` (every cell's edges and tets, and the update of every
point inside a brick), then ``tile_faces`` (the points on the bricks' faces, from their slots, and the spheres and
the step counter). The same model as the lattice path, from the same element and point functions; it applies
where the lattice path's box kernel does (a uniform box lattice, semi-implicit Euler), not to a cell-masked
lattice (a mesh object: ``path="lattice"``).

The layout: ``tile = (tile_x, tile_y, segment)`` columns by layers a block (an attribute, settable until the first
step is built; None: ``GPU_TILE`` on a GPU, ``CPU_TILE`` on the CPU, where Warp runs the blocks as cooperative
fibers). The GPU default is a guess until measured (tools/bench_lattice.py --path tile).
"""

from __future__ import annotations

from ._warp import wp
from .kernels.roles import fill, roles
from .launch import UPDATE, bind, launch
from .paths import FusedPath
from .persistent import BlockLaunch

__all__ = ["TilePath", "tile_bytes"]


class TilePath(FusedPath):
    """``step_forces`` (triangles, contacts), ``tile_step`` (cells, interior points), ``tile_faces``."""

    name = "tile"
    lattice = True
    GPU_TILE = (16, 8, 16)  # 128 threads a block, 16 layers: 23 % of the points on a brick face
    CPU_TILE = (4, 4, 4)
    MAX_BLOCK = 1024  # CUDA's threads a block (and Warp's CPU blocks')
    # CUDA register cap of tile_step (None: Simulator.LATTICE_MAX_REGISTERS, the cell kernel's; None there too: the
    # block's launch bounds)
    MAX_REGISTERS = None

    def __init__(self, sim):
        super().__init__(sim)
        m = self.model
        if m.lattice_masked:
            raise ValueError("the tile step does not apply to a cell-masked lattice (a mesh object); "
                             "use path='lattice'")
        table, why_not = m.lattice_rest_table()
        if why_not:
            raise ValueError(f"the tile step does not apply: {why_not}; use path='fused'")
        if getattr(sim, "integrator", "euler") != "euler":
            raise ValueError("the tile step runs the semi-implicit Euler step only (simulation.integrator = "
                             "'euler'): use path='fused' or 'scatter'")
        self.table = table
        self.tile: tuple[int, int, int] | None = None
        self._built = None
        self._scratch = None
        self._faces = None

    def layout(self) -> tuple[int, int, int]:
        """(tile_x, tile_y, segment), checked: tile_x even, tile_x tile_y threads at most ``MAX_BLOCK``."""
        t = self.tile if self.tile is not None else (self.CPU_TILE if self.sim.device.is_cpu else self.GPU_TILE)
        if (not isinstance(t, tuple | list) or len(t) != 3
                or any(isinstance(v, bool) or not isinstance(v, int) for v in t)):
            raise ValueError(f"tile must be three integers (tile_x, tile_y, segment), got {t!r}")
        tx, ty, seg = t
        if tx < 2 or tx % 2 or ty < 1 or seg < 1 or tx * ty > self.MAX_BLOCK:
            raise ValueError(f"tile must be an even tile_x >= 2, tile_y >= 1 and segment >= 1 with tile_x tile_y "
                             f"<= {self.MAX_BLOCK} threads, got {tuple(t)}")
        return tx, ty, seg

    def _build(self):
        """The grid (the lattice layout's slots, written for the face points only), the face list and the CPU's
        scratch, for the current layout."""
        tx, ty, seg = layout = self.layout()
        if self._built == layout:
            return
        from .kernels.tile_lattice import face_points, shared_bytes

        m, dev = self.model, self.sim.device
        nx, ny, nz = m.lattice.dims
        seg = min(seg, nz)
        row = 2 * ((nx + 1) // 2) * ny
        segments = -(-nz // seg)
        vec3 = wp.types.vector(3, m.scalar)
        self.segment = seg
        self.grid = fill(roles(m.scalar).Grid, nx=nx, ny=ny, nz=nz, row_width=(nx + 1) // 2, segment=seg,
                         rest=self.table,
                         cell_forces=wp.empty((m.worlds, 4, row * nz), dtype=vec3, device=dev),
                         segment_forces=wp.empty((m.worlds, 4, row * segments), dtype=vec3, device=dev))
        self._faces = wp.array(face_points((nx, ny, nz), tx, ty, seg), dtype=wp.int32, device=dev)
        self.tiles = (-(-nx // tx), -(-ny // ty), segments)
        self.blocks = m.worlds * self.tiles[0] * self.tiles[1] * segments
        self._scratch = None
        if dev.is_cpu:  # a region a block stands in for its shared memory
            nbytes = shared_bytes(m.scalar, tx, ty)
            self._scratch = wp.zeros(self.blocks * nbytes, dtype=wp.uint8, device=dev)
        self._built = layout

    def buffers(self):
        self._build()
        own = [self._faces] + ([self._scratch] if self._scratch is not None else [])
        return super().buffers() + own

    def element_counts(self):
        return 0, (len(self.model.lattice.tris) if self.features.area else 0), 0

    def force_launches(self, env):
        from .kernels.tile_lattice import tile_kernel

        self._build()
        f, sim = self.features, self.sim
        tx, ty, seg = self.layout()
        scattered = bool(self.element_counts()[1] or f.spheres)
        out = super().force_launches(env)  # step_forces first: the tile launch moves the points
        cap = self.MAX_REGISTERS if self.MAX_REGISTERS is not None else sim.LATTICE_MAX_REGISTERS
        k = tile_kernel(f, watchdog=sim.watchdog, tile_x=tx, tile_y=ty, snapshot=not scattered,
                        scattered=scattered, max_registers=cap)
        scratch = wp.uint64(self._scratch.ptr if self._scratch is not None else 0)
        inputs = bind(k, env, grid=self.grid, tiles_x=self.tiles[0], tiles_y=self.tiles[1], scratch=scratch)
        name = (f"tile_step[tile={tx}x{ty}x{self.segment},blocks={self.blocks},faces={self._faces.shape[0]}]")
        out.append(BlockLaunch(name, k, (self.blocks * tx * ty,), inputs, block_dim=tx * ty, stage=UPDATE))
        return out

    def update_launches(self, env, last):
        from .kernels.tile_lattice import faces_kernel

        self._build()
        m, f, sim = self.model, self.features, self.sim
        W, NF = m.worlds, self._faces.shape[0]
        scattered = bool(self.element_counts()[1] or f.spheres)
        opts = dict(watchdog=sim.watchdog, last_substep=last, scattered=scattered)
        extra = dict(grid=self.grid, faces=self._faces)
        if self.serial or W * m.lattice.point_count < sim.SPLIT_MIN_POINTS:
            return [launch(f"tile_faces[faces={NF}]", faces_kernel(f, **opts), (W, NF + 1), env, UPDATE, **extra)]
        return [launch(f"tile_faces[{part}]", faces_kernel(f, **opts, part=part), dim, env, UPDATE, **extra)
                for part, dim in (("points", (W, max(1, NF))), ("spheres", (W, 1)))]


def tile_bytes(counts: dict, dims, tile, scalar_bytes: int = 4, scattered: bool = True,
               lattice_segment: int = 8) -> dict:
    """Bytes one (sub)step of the tile path moves to and from memory, per kernel, counted from its loads and
    stores (each array element once: the halo's and the update's re-reads of positions are taken to hit the
    caches), next to the lattice path's (kernels/lattice.py: ``lattice_forces`` then ``update_step``).

    ``scattered``: the points read and clear the force accumulator (the scene has surface triangles or contacts);
    ``lattice_segment``: the lattice path's cells a thread (its seams' slots); ``step_forces`` (the triangles and
    contacts, the same launch on both paths) is not counted."""
    from .kernels.tile_lattice import face_points

    n, e = counts["points"], counts["edges"]
    tx, ty, seg = tile
    nf = len(face_points(dims, tx, ty, min(seg, dims[2])))
    vec = 3 * scalar_bytes
    s = scalar_bytes
    acc = 2 * vec if scattered else 0  # particle_f read, then cleared
    voigt = 2 * s * e  # each edge's fraction read and written by its owner cell
    nx, ny, nz = dims
    seams = -(-nz // min(seg, nz)) - 1
    face_slots = 4 * vec * nf  # the 4 columns' shares of each face point
    seam_slots = 4 * vec * nx * ny * seams
    tile = {"tile_step": 2 * vec * n + voigt + (s + acc + 2 * vec) * (n - nf) + face_slots + seam_slots,
            "tile_faces": (2 * vec + s + acc + 2 * vec + 4) * nf + face_slots + seam_slots}
    lat_slots = 4 * vec * n + 4 * vec * nx * ny * (-(-nz // min(lattice_segment, nz)) - 1)
    lattice = {"lattice_forces": 2 * vec * n + voigt + lat_slots,
               "update_step": lat_slots + (2 * vec + s + acc + 2 * vec) * n}
    return {"tile": tile, "tile_total": sum(tile.values()), "lattice": lattice,
            "lattice_total": sum(lattice.values()), "face_points": nf, "face_fraction": nf / n}
