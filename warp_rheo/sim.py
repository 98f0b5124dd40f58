"""The Simulator: the step built from what a scene needs, captured as a graph, and the run loop.

Example::

    import warp_rheo as wr
    scene = wr.load_scene("scenes/paper_sphere_drop.toml", overrides={"material.kv": 500.0})
    sim = wr.Simulator(scene, device="cpu")
    result = sim.run(1000)              # records the sphere after every step
    print(result.sphere_q[-1, 0, 0])    # final sphere centre of world 0 [m]
    points = sim.points()               # [N, 3] object points of world 0 [m]
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ._warp import wp
from .kernels.common import FAIL_NAMES, NO_FAILURE, types
from .kernels.contact import face_contact_kernel, feature_contact_kernels
from .kernels.edges import edge_kernel
from .kernels.faces import area_kernel
from .kernels.integrate import advance_world_step, point_kernel, sphere_kernel
from .kernels.tets import volume_kernel
from .model import Model, State, build_model
from .scene import Scene

__all__ = ["Simulator", "RunResult", "Launch", "replay_function"]

@dataclass
class Launch:
    name: str
    kernel: object
    dim: tuple
    inputs: list
    block_dim: int = 256

    def __call__(self, device):
        wp.launch(self.kernel, dim=self.dim, inputs=self.inputs, device=device, block_dim=self.block_dim)


def replay_function(launches: list[Launch], device, steps: int, use_graph: bool):
    """(fn, graphed): ``fn()`` runs ``steps`` times the launches, a captured graph replay where the device
    captures (False and direct launches where it does not).

    Only the launches' own modules are loaded before the capture, each with its block size: the capture's
    ``force_module_load`` would load (and compile) every Warp module imported so far, a peer library's
    included."""

    def direct():
        for _ in range(steps):
            for ln in launches:
                ln(device)

    if not use_graph:
        return direct, False
    try:
        for bd in sorted({ln.block_dim for ln in launches}):
            wp.force_load(device=device, modules=list({id(ln.kernel.module): ln.kernel.module for ln in launches
                                                      if ln.block_dim == bd}.values()), block_dim=bd)
        with wp.ScopedCapture(device=device, force_module_load=False) as cap:
            direct()
    except Exception:  # pragma: no cover - graph capture unsupported here: launch directly
        return direct, False
    graph = cap.graph
    return (lambda: wp.capture_launch(graph)), True


@dataclass
class RunResult:
    """What a run recorded. Arrays are [steps + 1, W, S, 3] with row 0 the state before the first step."""

    time: np.ndarray
    sphere_q: np.ndarray
    sphere_qd: np.ndarray
    steps_done: np.ndarray  # [W] steps each world completed in this run
    failures: list[dict]  # one entry per failed world: world, step, kind
    wall_seconds: float

    @property
    def finite(self) -> bool:
        return not self.failures and bool(np.isfinite(self.sphere_q).all() and np.isfinite(self.sphere_qd).all())


# GPU crossover, fused vs lattice path, in points of all worlds together: between 17^3 (4,913) and 33^3 (35,937)
# points for one world, below 256 paper worlds (55,296) for a batch (H100)
AUTO_LATTICE_MIN_POINTS = 20_000


def auto_path(fused_ok: bool, cuda: bool, points: int) -> str:
    """The step path ``path="auto"`` takes, from measurements (tools/bench_lattice.py, tools/bench_paper.py,
    tools/bench_sweep.py; JSON under tools/results/). The caller falls back to ``fused`` where the lattice path
    does not apply (not a uniform box lattice).

    - ``scatter`` where the fused paths do not apply (``edge_state_update = "end_of_step"``);
    - on the CPU ``lattice``: the paper scene 20.0k-20.7k vs 19.4k-20.1k steps/s (six paired runs), sweeps
      20.0k vs 18.9k world-steps/s, 33^3 9.9 vs 14.4 ms a step, 41^3 within noise (21.2 vs 20.8 ms);
    - on a GPU ``lattice`` from ``AUTO_LATTICE_MIN_POINTS`` points of all worlds together, ``fused`` below. On
      one H100: 129^3 0.610 vs 2.234 ms a step, 65^3 0.122 vs 0.297, 33^3 0.033 vs 0.050, 17^3 0.023 vs 0.016,
      6^3 0.021 vs 0.011; paper-scene sweeps 4.09 M vs 3.47 M world-steps/s at 256 worlds, 6.84 M vs 4.61 M at
      16,384.
    """
    if not fused_ok:
        return "scatter"
    return "lattice" if not cuda or points >= AUTO_LATTICE_MIN_POINTS else "fused"


class Simulator:
    """Advance one scene, or W worlds of scenes that share their structure, on one Warp device.

    Args:
        scenes: a Scene, or a list of Scenes (one per world; see ``model.STRUCTURAL_KEYS``).
        device: Warp device ("cpu", "cuda:0"); default the Warp default device.
        use_graph: capture the step as a graph and replay it (CPU too).
        watchdog: check every force and state for non-finite or runaway values and freeze a failed world.
        path: "scatter" (one launch per element type, the reference path), "fused" (two launches a step:
            element forces and contacts, then points and spheres; one thread per element, or one per world on the CPU),
            "lattice" (the box lattice by index arithmetic: a thread per column segment of cells, no atomics for
            the volume's elements), or "auto": see :func:`auto_path` (the measured crossovers).
        lattice_segment: on the lattice path, the cells along z one thread walks (a layer's corners are loaded
            once and its forces summed in registers); default: the whole column on the CPU; on a GPU 8 where the
            lattice has a million points or more (enough threads remain to fill it), else 1.
    """

    position_limit = 1.0e4  # [m] and [m/s]: beyond this a world is a runaway
    force_limit = 1.0e12  # [N]
    GPU_SEGMENT = 8  # cells a lattice-path thread walks along z on a large lattice on a GPU
    GPU_SEGMENT_MIN_POINTS = 1_000_000  # below this a GPU thread takes one cell (latency, not traffic, bounds it)
    LATTICE_MAX_REGISTERS = None  # CUDA register cap of the cell kernel (None: the compiler's choice)
    # CUDA, this many points (all worlds together) or more: the point update apart from the spheres' and the
    # elements apart from the contacts (a kernel's registers are those of its largest branch; see update_kernel)
    SPLIT_MIN_POINTS = 100_000
    LATTICE_FAST_MATH = False  # CUDA approximate division and sqrt in the cell kernel (an experiment: off)

    def __init__(self, scenes: Scene | list[Scene], device=None, use_graph: bool = True, watchdog: bool = True,
                 path: str = "auto", lattice_segment: int | None = None):
        self.model: Model
        self.state: State
        self.model, self.state = build_model(scenes, device)
        self.device = self.model.device
        self.use_graph = use_graph
        self.watchdog = watchdog
        if path not in ("auto", "fused", "scatter", "lattice"):
            raise ValueError(f"path must be 'auto', 'fused', 'scatter' or 'lattice', got {path!r}")
        fused_ok = not self.model.features.end_of_step_edges
        if path in ("fused", "lattice") and not fused_ok:
            raise ValueError(f"the {path} step does not implement edge_state_update = 'end_of_step'; "
                             "use path='scatter'")
        self.serial = self.device.is_cpu
        self._graphs: dict = {}
        _, self._vec3 = types(self.model.scalar)
        if lattice_segment is not None and (isinstance(lattice_segment, bool) or not isinstance(lattice_segment, int)
                                            or lattice_segment < 1):
            raise ValueError(f"lattice_segment must be a positive integer, got {lattice_segment!r}")
        nz = self.model.lattice.dims[2]
        if lattice_segment is None:
            big = self.model.lattice.point_count >= self.GPU_SEGMENT_MIN_POINTS
            lattice_segment = nz if self.device.is_cpu else (self.GPU_SEGMENT if big else 1)
        self.lattice_segment = min(lattice_segment, nz)
        if path == "lattice":
            why_not = self._lattice_tables()
            if why_not:
                raise ValueError(f"the lattice step does not apply: {why_not}; use path='fused'")
        if path == "auto":
            path = auto_path(fused_ok, self.device.is_cuda, self.model.worlds * self.model.lattice.point_count)
            if path == "lattice" and self._lattice_tables():
                path = "fused"  # not a uniform box lattice
        self.path = path
        W, S = self.model.worlds, self.model.features.spheres
        self._record_origin = wp.zeros(W, dtype=wp.int32, device=self.device)
        self._step_now = wp.zeros(W, dtype=wp.int32, device=self.device)  # the step count as a step begins
        self._no_cells = (wp.empty((1, 4, 1), dtype=self._vec3, device=self.device),) * 2
        self._no_history = (wp.zeros((1, W, S), dtype=self._vec3, device=self.device),
                            wp.zeros((1, W, S), dtype=self._vec3, device=self.device))

    # ---- the step -------------------------------------------------------------------------------------
    SMALL_LAUNCH = 16384  # threads: below this a GPU launch takes blocks of 64 or 128 (see launches)

    def launches(self, history=None) -> list[Launch]:
        """The kernel launches of one step (all substeps), chosen from the scene's features.

        On a GPU a launch of few threads (the paper scene's ~3,000) takes smaller blocks than 256, spread over
        more SMs: its step is bound by the latency of its threads, not by their number. 64 threads, or 128 where
        the sphere meets a texture (the heavier face-contact threads): the faster of the two on both the H100 and
        the H200 for each scene (tools/paper_block_dim.py: textured 99.0k vs 94.7k steps/s on the H100, 110k vs
        107k on the H200; untextured 106.8k vs 97.0k and 108.4k vs 99.8k the other way)."""
        out = self._fused_launches(history) if self.path in ("fused", "lattice") else self._scatter_launches(history)
        if self.device.is_cuda:
            small = 128 if self.model.features.textured else 64
            for ln in out:
                if int(np.prod(ln.dim)) < self.SMALL_LAUNCH:
                    ln.block_dim = small
        return out

    def _step_setup(self, history):
        """What both launch builders start from: model, state, features, scalar type, counts, the substep dt,
        the watchdog limits, the history buffers, the failure arrays and the contact tolerances."""
        m, s, f = self.model, self.state, self.model.features
        sc = f.scalar
        hq, hqd = history if history is not None else self._no_history
        tols = (1e-9, 1e-9) if sc == wp.float64 else (1e-6, 1e-5)  # barycentric, coincident features
        return (m, s, f, sc, m.worlds, m.lattice.point_count, f.spheres, sc(m.dt / f.substeps), sc(self.force_limit),
                sc(self.position_limit), hq, hqd, [s.fail_step, s.fail_kind], *tols)

    def _scatter_launches(self, history=None) -> list[Launch]:
        m, s, f, sc, W, N, S, dt, flim, plim, hq, hqd, fail, bary_tol, coincide_tol = self._step_setup(history)
        wd = self.watchdog
        out: list[Launch] = []
        for sub in range(f.substeps):
            if f.edges:
                k = edge_kernel(sc, f.axial, f.force_clamp, not f.end_of_step_edges, True, wd)
                out.append(Launch("edge_forces", k, (W, len(m.lattice.edges)),
                                  [m.edge_indices, m.edge_rest_voigt_length, m.world_params, s.particle_q,
                                   s.particle_qd, dt, flim, s.world_step, s.edge_voigt_fraction, s.particle_f, *fail]))
            if f.area:
                out.append(Launch("area_forces", area_kernel(sc, f.gradient, wd), (W, len(m.lattice.tris)),
                                  [m.tri_indices, m.tri_rest_area, m.tri_rest_grad, m.world_params, s.particle_q,
                                   flim, s.world_step, s.particle_f, *fail]))
            if f.volume:
                out.append(Launch("volume_forces", volume_kernel(sc, f.gradient, wd), (W, len(m.lattice.tets)),
                                  [m.tet_indices, m.tet_rest_volume, m.tet_rest_grad, m.world_params, s.particle_q,
                                   flim, s.world_step, s.particle_f, *fail]))
            if S:
                name = "face_contacts_textured" if f.textured else "face_contacts"
                out.append(Launch(name, face_contact_kernel(sc, f.textured, bary_tol, coincide_tol, wd),
                                  (W, S, len(m.lattice.tris)),
                                  [m.tri_indices, m.tri_uv, m.tri_textured, m.tri_nbr_offsets, m.tri_nbr,
                                   m.height_map, m.normal_map, m.world_params, m.sphere_params, s.particle_q,
                                   s.particle_qd, s.sphere_q, s.sphere_qd, flim, s.world_step, s.particle_f,
                                   s.sphere_f, s.sphere_depth_max, *fail]))
                ek, vk = feature_contact_kernels(sc, bary_tol, wd)
                common = [m.world_params, m.sphere_params, s.particle_q, s.particle_qd, s.sphere_q, s.sphere_qd, flim,
                          s.world_step, s.particle_f, s.sphere_f, s.sphere_depth_max, *fail]
                out.append(Launch("edge_contacts", ek, (W, S, len(m.sedge)),
                                  [m.tri_indices, m.sedge, m.sedge_tris, *common]))
                out.append(Launch("vertex_contacts", vk, (W, S, len(m.svert)),
                                  [m.tri_indices, m.svert, m.svert_offsets, m.svert_tris, *common]))
            point_args = [m.particle_inv_mass, m.world_params, dt, plim, s.world_step, s.particle_q, s.particle_qd,
                          s.particle_f, *fail]
            if f.end_of_step_edges:
                out.append(Launch("integrate_velocities", point_kernel(sc, f.floor, f.friction, wd, 1), (W, N),
                                  point_args))
                if f.edges:
                    k = edge_kernel(sc, f.axial, f.force_clamp, True, False, wd)
                    out.append(Launch("edge_state_end_of_step", k, (W, len(m.lattice.edges)),
                                      [m.edge_indices, m.edge_rest_voigt_length, m.world_params, s.particle_q,
                                       s.particle_qd, dt, flim, s.world_step, s.edge_voigt_fraction, s.particle_f,
                                       *fail]))
                out.append(Launch("integrate_positions", point_kernel(sc, f.floor, f.friction, wd, 2), (W, N),
                                  point_args))
            else:
                out.append(Launch("integrate_points", point_kernel(sc, f.floor, f.friction, wd, 0), (W, N),
                                  point_args))
            if S:
                last = sub == f.substeps - 1
                out.append(Launch("integrate_spheres", sphere_kernel(sc, f.floor, f.friction, wd, last), (W, S),
                                  [m.sphere_params, m.world_params, s.sphere_target_q, s.sphere_target_qd, dt, plim,
                                   s.world_step, self._record_origin, s.sphere_q, s.sphere_qd, s.sphere_f, hq, hqd,
                                   *fail]))
        out.append(Launch("advance_world_step", advance_world_step, (W,), [s.fail_step, s.world_step]))
        return out

    def _fused_launches(self, history=None) -> list[Launch]:
        from .kernels.step import forces_kernel, update_kernel

        m, s, f, sc, W, N, S, dt, flim, plim, hq, hqd, fail, bary_tol, coincide_tol = self._step_setup(history)
        wd, serial = self.watchdog, self.serial
        lat = m.lattice
        ne = len(lat.edges) if f.edges else 0
        nf = len(lat.tris) if f.area else 0
        nt = len(lat.tets) if f.volume else 0
        out: list[Launch] = []
        lattice = self.path == "lattice"
        cells = self._cell_forces if lattice else self._no_cells
        nx, ny, nz = lat.dims
        row_width = (nx + 1) // 2
        n_el = nf if lattice else ne + nf + nt  # the lattice path's cell kernel leaves the surface triangles here
        nfc, nse, nsv = len(lat.tris), len(m.sedge), len(m.svert)
        n_feat = nfc + nse + nsv
        for sub in range(f.substeps):
            if lattice:
                out.append(self._lattice_launch(dt, flim, snapshot=not (nf or S)))
            if n_el or S or not lattice:  # else the cell kernel takes the step snapshot
                counts = ((0, nf, 0) if lattice else (ne, nf, nt)) if n_el else (0, 0, 0)
                # a large scene on a GPU: the elements apart from the contacts, whose textured branch would set
                # the registers (and halve the resident warps) of every element thread
                split = not serial and n_el and S and W * N >= self.SPLIT_MIN_POINTS
                for el, ct in ((True, False), (False, True)) if split else ((n_el > 0, S > 0),):
                    k = forces_kernel(sc, f.axial, f.force_clamp, f.gradient, f.textured, bary_tol, coincide_tol,
                                      wd, serial, el, ct)
                    cn = counts if el else (0, 0, 0)
                    parts = ["edges={},triangles={},tets={}".format(*cn)] if el else []
                    if ct:
                        parts.append(f"contacts{'_textured' if f.textured else ''}={S}x(faces={nfc},edges={nse},"
                                     f"vertices={nsv})")
                    threads = sum(cn) + (S * n_feat if ct else 0)
                    out.append(Launch(f"step_forces[{';'.join(parts)}]", k, (W,) if serial else (W, max(1, threads)),
                                      [*cn, m.edge_indices, m.edge_rest_voigt_length, m.tri_indices,
                                       m.tri_rest_area, m.tri_rest_grad, m.tet_indices, m.tet_rest_volume,
                                       m.tet_rest_grad, nfc, nse, n_feat, m.tri_uv, m.tri_textured,
                                       m.tri_nbr_offsets, m.tri_nbr, m.height_map, m.normal_map, m.sedge,
                                       m.sedge_tris, m.svert, m.svert_offsets, m.svert_tris, m.world_params,
                                       m.sphere_params, s.particle_q, s.particle_qd, s.sphere_q, s.sphere_qd, dt,
                                       flim, s.world_step, s.edge_voigt_fraction, s.particle_f, s.sphere_f,
                                       s.sphere_depth_max, self._step_now, *fail]))
            last = sub == f.substeps - 1
            args = [nx, ny, row_width, self.lattice_segment, *cells, m.particle_inv_mass, m.world_params,
                    m.sphere_params, s.sphere_target_q, s.sphere_target_qd, dt, plim, self._step_now, s.world_step,
                    self._record_origin, s.particle_q, s.particle_qd, s.particle_f, s.sphere_q, s.sphere_qd,
                    s.sphere_f, hq, hqd, *fail]
            name = "update_step" + ("[lattice]" if lattice else "")
            if serial or W * N < self.SPLIT_MIN_POINTS:
                uk = update_kernel(sc, f.floor, f.friction, wd, last, serial, lattice, bool(nf or S))
                out.append(Launch(name, uk, (W,) if serial else (W, N + 1), args))
            else:
                for part, dim in (("points", (W, N)), ("spheres", (W, 1))):
                    uk = update_kernel(sc, f.floor, f.friction, wd, last, serial, lattice, bool(nf or S), part)
                    out.append(Launch(f"{name}[{part}]", uk, dim, args))
        return out

    def _lattice_launch(self, dt, flim, snapshot) -> Launch:
        """The lattice path's edges and tets: a thread per column segment of cells (grouped by parity) into the
        cell slots; with ``snapshot`` (no ``step_forces`` launch follows: no triangles, no contacts) it also takes
        the step snapshot."""
        from .kernels.lattice import lattice_forces_kernel

        m, s, f = self.model, self.state, self.model.features
        nx, ny, nz = m.lattice.dims
        row_width = (nx + 1) // 2
        L = self.lattice_segment
        segments = -(-nz // L)
        k = lattice_forces_kernel(f.scalar, f.axial, f.force_clamp, f.gradient, f.edges, f.volume, self.watchdog,
                                  self.serial, snapshot, self.LATTICE_MAX_REGISTERS, self.LATTICE_FAST_MATH)
        return Launch(f"lattice_forces[cells={m.lattice.point_count},segment={L}]", k,
                      (m.worlds,) if self.serial else (m.worlds, 2, row_width * ny * segments),
                      [nx, ny, nz, row_width, L, m.lattice_rest, m.world_params, s.particle_q, s.particle_qd, dt,
                       flim, s.world_step, s.edge_voigt_fraction, *self._cell_forces, self._step_now, s.fail_step,
                       s.fail_kind])

    def _lattice_tables(self) -> str | None:
        """Upload the per-class rest constants of the lattice path; the reason it does not apply, or None.

        Applies where every element's rest constant equals its class's (axis / diagonal edges, the 5 tets of
        an even or odd cell) to rounding: the uniform box lattice of MODEL.md. (Its surface triangles
        go through ``step_forces`` with their own rest constants.)
        """
        from .kernels.lattice import rest_row

        m = self.model
        lat = m.lattice
        nx, ny, nz = lat.dims
        if min(nx, ny, nz) < 2:
            return "the lattice has fewer than 2 points along an axis"
        # float32 rest values scatter with the rounding of the positions, which grows with the lattice extent
        # (1e-5 at 129^3): the class mean is the better constant
        tol = 1e-12 if m.scalar == wp.float64 else 1e-4
        n_axis = (nx - 1) * ny * nz + nx * (ny - 1) * nz + nx * ny * (nz - 1)
        cells = np.arange((nx - 1) * (ny - 1) * (nz - 1))
        cx, cy, cz = cells % (nx - 1), (cells // (nx - 1)) % (ny - 1), cells // ((nx - 1) * (ny - 1))
        odd_cell = ((cx + cy + cz) & 1).astype(bool)
        edge_rest = m.edge_rest_voigt_length.numpy()
        tet_v0 = m.tet_rest_volume.numpy().reshape(-1, len(cells), 5)
        tet_g0 = m.tet_rest_grad.numpy().reshape(-1, len(cells), 5)
        rows = max(len(edge_rest), len(tet_v0))
        worst = []

        def fill(values):
            """The class mean of each row, or None where an element differs from it."""
            values = np.broadcast_to(values, (rows, values.shape[1]) + values.shape[2:])
            mean = values.mean(axis=1, dtype=np.float64)
            spread = np.maximum(values.max(axis=1) - mean, mean - values.min(axis=1))
            dev = float(np.max(spread / np.maximum(np.abs(mean), 1e-300)))
            worst.append(dev)
            return None if dev > tol else mean

        def fill_odd(values):  # a single cell has no odd cell: its constants are never read
            return fill(values[:, odd_cell]) if odd_cell.any() else np.zeros((rows, 5))

        parts = [fill(edge_rest[:, :n_axis]), fill(edge_rest[:, n_axis:]), fill(tet_v0[:, ~odd_cell]), fill_odd(tet_v0),
                 fill(tet_g0[:, ~odd_cell]), fill_odd(tet_g0)]
        if any(p is None for p in parts):
            return f"its rest state is not a uniform lattice (relative deviation {max(worst):.1e} > {tol:.0e})"
        rest = np.array([rest_row(*(p[r] for p in parts)) for r in range(rows)])
        self.model.arrays["lattice_rest"] = wp.array(rest, dtype=m.scalar, device=self.device)
        row = 2 * ((nx + 1) // 2) * ny  # a row's columns grouped by the parity of x, each half padded to ceil(nx / 2)
        segments = -(-nz // self.lattice_segment)
        # every slot a point reads is written by its column earlier in the same step: no clearing needed
        self._cell_forces = (wp.empty((m.worlds, 4, row * nz), dtype=self._vec3, device=self.device),
                             wp.empty((m.worlds, 4, row * segments), dtype=self._vec3, device=self.device))
        return None

    def explain(self) -> list[str]:
        """One line per kernel launch of a step: name and launch dimensions."""
        return [f"{ln.name} dim={list(ln.dim)}" for ln in self.launches()]

    def _step_fn(self, history, steps_per_call: int, cache: dict | None = None):
        """A callable advancing ``steps_per_call`` steps: a captured graph replay (or direct launches)."""
        cache = self._graphs if cache is None else cache
        if steps_per_call in cache:
            return cache[steps_per_call]
        fn, graphed = replay_function(self.launches(history), self.device, steps_per_call, self.use_graph)
        self.use_graph = graphed
        cache[steps_per_call] = fn
        return fn

    def _record_origin_update(self, history):
        """Sphere kernel writes history[world_step - origin + 1]: origin is the worlds' step counts now."""
        wp.copy(self._record_origin, self.state.world_step)
        if history is None:
            # nothing to record: push the origin far ahead so no slot is ever in range
            wp.copy(self._record_origin, wp.array(self.state.world_step.numpy() + 2, dtype=wp.int32,
                                                  device=self.device))

    def step(self, n: int = 1) -> None:
        """Advance every world by n steps without recording (interactive use, haptics)."""
        if not getattr(self, "_plain_ready", False):
            self._record_origin_update(None)
            self._plain_ready = True
        n = int(n)
        block = 16  # replay a graph of 16 steps, then single steps for the rest
        if n >= block:
            fn = self._step_fn(None, block)
            for _ in range(n // block):
                fn()
        if n % block:
            fn = self._step_fn(None, 1)
            for _ in range(n % block):
                fn()

    def run(self, steps: int, progress: bool = False, chunk: int = 50, stop_on_failure: bool | None = None,
            on_chunk=None) -> RunResult:
        """Advance ``steps`` steps, recording the spheres after every step.

        Stops early when a world fails and ``stop_on_failure`` (default: True for a single world); the
        result then holds every step up to the failure.
        """
        m = self.model
        W, S = m.worlds, m.features.spheres
        steps = int(steps)
        if stop_on_failure is None:
            stop_on_failure = W == 1
        hq = wp.zeros((steps + 1, W, S), dtype=self._vec3, device=self.device)
        hqd = wp.zeros((steps + 1, W, S), dtype=self._vec3, device=self.device)
        if S:
            wp.copy(hq, self.state.sphere_q, count=W * S)
            wp.copy(hqd, self.state.sphere_qd, count=W * S)
        self._record_origin_update((hq, hqd))
        self._plain_ready = False
        start_steps = self.completed_steps()
        graphs: dict = {}  # graphs of this run's history arrays: chunk steps, and the remainder
        for n in {min(chunk, steps), steps % chunk} - {0}:
            self._step_fn((hq, hqd), n, graphs)  # compile and capture before the clock starts
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=steps, unit="step", leave=False)
        wp.synchronize_device(self.device)
        t0 = time.perf_counter()
        done = 0
        while done < steps:
            n = min(chunk, steps - done)
            self._step_fn((hq, hqd), n, graphs)()
            done += n
            if bar is not None:
                bar.update(n)
            if on_chunk is not None:
                on_chunk(done)
            if self.watchdog and stop_on_failure and (self.state.fail_step.numpy() != NO_FAILURE).any():
                break
        wp.synchronize_device(self.device)
        wall = time.perf_counter() - t0
        if bar is not None:
            bar.close()
        steps_done = self.completed_steps() - start_steps
        n_rows = int(steps_done.max()) + 1 if W else 1
        q = hq.numpy()[:n_rows].reshape(n_rows, W, S, 3).astype(np.float64)
        qd = hqd.numpy()[:n_rows].reshape(n_rows, W, S, 3).astype(np.float64)
        # a failed world's rows after its failure repeat its last good state as NaN markers
        for w in range(W):
            if steps_done[w] + 1 < n_rows:
                q[steps_done[w] + 1:, w] = np.nan
                qd[steps_done[w] + 1:, w] = np.nan
        t = (start_steps.min() + np.arange(n_rows)) * m.dt
        return RunResult(t, q, qd, steps_done, self.failures(), wall)

    # ---- state access -------------------------------------------------------------------------------
    def completed_steps(self) -> np.ndarray:
        """Steps each world has completed, [W]: a failed world ends at the step that failed (on a GPU its counter
        may have counted that step while the failure was being recorded)."""
        return np.minimum(self.state.world_step.numpy(), self.state.fail_step.numpy()).astype(np.int64)

    def failures(self) -> list[dict]:
        """Worlds the watchdog stopped: world index, step (1-based), and the element kind that failed."""
        fs, fk = self.state.fail_step.numpy(), self.state.fail_kind.numpy()
        return [{"world": int(w), "step": int(fs[w]) + 1, "kind": FAIL_NAMES.get(int(fk[w]), "unknown")}
                for w in np.nonzero(fs != NO_FAILURE)[0]]

    @property
    def time(self) -> float:
        return float(self.completed_steps()[0]) * self.model.dt

    def points(self, world: int = 0) -> np.ndarray:
        """Object points of one world [m], shape [N, 3]."""
        return self.state.particle_q.numpy()[world].astype(np.float64)

    def velocities(self, world: int = 0) -> np.ndarray:
        return self.state.particle_qd.numpy()[world].astype(np.float64)

    def voigt_fraction(self, world: int = 0) -> np.ndarray:
        return self.state.edge_voigt_fraction.numpy()[world].astype(np.float64)

    def sphere_state(self, name: str = "sphere", world: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Centre [m] and velocity [m/s] of the named sphere ("sphere" or "pointer")."""
        k = self._sphere_index(name)
        return (self.state.sphere_q.numpy()[world, k].astype(np.float64),
                self.state.sphere_qd.numpy()[world, k].astype(np.float64))

    def _sphere_index(self, name: str) -> int:
        if name not in self.model.sphere_names:
            raise ValueError(f"this scene has no {name} (enable [{name}] in the scene)")
        return self.model.sphere_names.index(name)

    # ---- haptic pointer -------------------------------------------------------------------------------
    def set_pointer_target(self, position, velocity=(0.0, 0.0, 0.0), world: int = 0) -> None:
        """Device pose for the virtual coupling of the proxy sphere: position [m], velocity [m/s]."""
        k = self._sphere_index("pointer")
        tq, tqd = self.state.sphere_target_q.numpy(), self.state.sphere_target_qd.numpy()
        tq[world, k] = position
        tqd[world, k] = velocity
        self.state.sphere_target_q.assign(tq)
        self.state.sphere_target_qd.assign(tqd)

    def pointer_state(self, world: int = 0) -> tuple[np.ndarray, np.ndarray]:
        return self.sphere_state("pointer", world)


def create_simulator(scenes: Scene | list[Scene], device=None, **options) -> Simulator:
    """The Simulator of the scene's ``simulation.integrator``: semi-implicit Euler (MODEL.md section 6), or the
    explicit Runge-Kutta options of ``warp_rheo.integrators``."""
    first = scenes if isinstance(scenes, Scene) else scenes[0]
    method = first.simulation.integrator
    if method == "euler":
        return Simulator(scenes, device=device, **options)
    from .integrators import RungeKuttaSimulator

    options.pop("path", None)
    return RungeKuttaSimulator(scenes, device=device, method=method, **options)
