"""Step paths: the strategies that turn a Model's features into the kernel launches of one step.

Every path computes the same model (docs/model.md §6) from the same element ``@wp.func`` and differs only in
how the work is laid out:

- :class:`ScatterPath`: one launch per element type, forces scattered with atomics (the reference path; the
  only one with ``edge_state_update = "end_of_step"``);
- :class:`FusedPath`: two launches a step, every force in one, every point and sphere update in the other;
- :class:`LatticePath`: the box lattice by index arithmetic, a thread per column segment of cells;
- :class:`RungeKuttaPath`: an explicit Runge-Kutta step around the force launches of the scatter or fused path;
- :class:`~warp_rheo.persistent.PersistentPath`: a chunk of steps in one launch, a thread block per world.

A path gives its force launches and its update launches separately (``force_launches``, ``update_launches``),
so an integrator can reuse the force stage of another path. Launch inputs are bound by name from the step's
environment (``warp_rheo.launch``).
"""

from __future__ import annotations

from ._warp import wp
from .kernels.roles import fill, roles
from .launch import UPDATE, Launch, launch

__all__ = ["StepPath", "ScatterPath", "FusedPath", "LatticePath", "RungeKuttaPath", "TABLEAUS", "auto_path",
           "PATHS", "AUTO_PERSISTENT_MAX_POINTS", "why_not_persistent"]

# low-storage explicit RK: stage i at y0 + h alpha_i k_{i-1}; y1 = y0 + h sum b_i k_i
TABLEAUS = {
    "rk4": ((0.0, 0.5, 0.5, 1.0), (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)),
    "rk2": ((0.0, 1.0), (0.5, 0.5)),  # Heun
    "midpoint": ((0.0, 0.5), (0.0, 1.0)),
    "forward_euler": ((0.0,), (1.0,)),  # explicit (forward) Euler, for tests
}

# GPU crossover, fused vs lattice path, in points of all worlds together: between 17^3 (4,913) and 33^3 (35,937)
# points for one world, below 256 paper worlds (55,296) for a batch (H100)
AUTO_LATTICE_MIN_POINTS = 20_000
# GPU, points a world at most where auto takes the persistent path (warp_rheo/persistent.py, a scene it applies to):
# 0, never, until it is measured on a GPU (tools/bench_persistent.py)
AUTO_PERSISTENT_MAX_POINTS = 0


def auto_path(fused_ok: bool, cuda: bool, points: int, sim=None) -> str:
    """The step path ``path="auto"`` takes. The caller falls back to ``fused`` where the lattice path does not
    apply (not a uniform box lattice).

    - ``scatter`` where the fused paths do not apply (``edge_state_update = "end_of_step"``);
    - on the CPU, given the Simulator being built (``sim``): the fastest of the paths that apply (scatter, fused,
      lattice, persistent), measured on this machine for this scene shape and cached
      (:func:`warp_rheo.autotune.choose`; ``WARP_RHEO_AUTOTUNE=0`` turns it off). The rule below where nothing is
      measured (turned off, no ``sim``, a lattice above ``autotune.MAX_POINTS`` points);
    - the CPU's rule, ``lattice``: measured on one 2-core machine, the paper scene 20.0k-20.7k vs 19.4k-20.1k
      steps/s (six paired runs), sweeps 20.0k vs 18.9k world-steps/s, 33^3 9.9 vs 14.4 ms a step, 41^3 within noise
      (21.2 vs 20.8 ms); on another (an AMD EPYC, 2 cores) the paper scene's fused path is 30 % ahead, hence the
      measurement;
    - on a GPU ``persistent`` (warp_rheo/persistent.py) where a world has at most ``AUTO_PERSISTENT_MAX_POINTS``
      points and the path applies (0 until measured: never yet);
    - on a GPU (always the rule: the crossovers below hold across cards) ``lattice`` from
      ``AUTO_LATTICE_MIN_POINTS`` points of all worlds together, ``fused`` below. On one H100: 129^3 0.610 vs
      2.234 ms a step, 65^3 0.122 vs 0.297, 33^3 0.033 vs 0.050, 17^3 0.023 vs 0.016, 6^3 0.021 vs 0.011;
      paper-scene sweeps 4.09 M vs 3.47 M world-steps/s at 256 worlds, 6.84 M vs 4.61 M at 16,384.

    Measurements are from tools/bench_lattice.py, tools/bench_paper.py, tools/bench_sweep.py and tools/bench_cli.py
    (JSON under tools/results/).
    """
    if not fused_ok:
        return "scatter"
    if cuda and sim is not None and sim.model.lattice.point_count <= AUTO_PERSISTENT_MAX_POINTS:
        if why_not_persistent(sim) is None:
            return "persistent"
    if not cuda and sim is not None:
        from . import autotune

        candidates = ["scatter", "fused"] + (["lattice"] if sim.model.lattice_rest_table()[1] is None else [])
        if why_not_persistent(sim) is None:
            candidates.append("persistent")  # one launch a chunk (one lane a world): no update launch a step
        chosen = autotune.choose(sim, candidates)
        if chosen is not None:
            return chosen
    return "lattice" if not cuda or points >= AUTO_LATTICE_MIN_POINTS else "fused"


def why_not_persistent(sim) -> str | None:
    """Why the persistent path (warp_rheo/persistent.py) does not apply to the Simulator being built (None: it does)."""
    f = sim.model.features
    if f.end_of_step_edges:
        return "it does not implement edge_state_update = 'end_of_step' (use path='scatter')"
    if getattr(sim, "integrator", "euler") != "euler":
        return "it runs the semi-implicit Euler step only (simulation.integrator = 'euler')"
    if f.fracture:
        return "it does not implement fracture or a blade (docs/cutting.md)"
    if f.nearest:
        return "it does not implement contact.textured_contact = 'nearest'"
    if f.objects > 1:
        return "it does not implement the contact of several objects ([[objects]])"
    return None


class StepPath:
    """One way to lay out a step. ``sim`` is the Simulator (model, state, device, watchdog, settings)."""

    name = ""

    def __init__(self, sim):
        self.sim = sim
        self.model = sim.model
        self.features = sim.model.features
        self.serial = sim.device.is_cpu  # the CPU runs a launch's threads one after another: a thread a world

    def force_launches(self, env: dict) -> list[Launch]:
        """The launches that accumulate one (sub)step's forces from its start-of-step state."""
        raise NotImplementedError

    def update_launches(self, env: dict, last: bool) -> list[Launch]:
        """The launches that advance the state by one (sub)step; ``last``: the step's last substep (records)."""
        raise NotImplementedError

    def buffers(self) -> list:
        """The device arrays this path allocated for itself (for memory figures)."""
        return []

    def end_launches(self, env: dict) -> list[Launch]:
        """Launches after a step's last substep (the step counter, where no update launch advances it)."""
        return []

    def launches(self, env: dict) -> list[Launch]:
        """Every launch of one step, all substeps."""
        out: list[Launch] = self.fracture_launches(env)
        n = self.features.substeps
        for sub in range(n):
            out += self.force_launches(env)
            out += self.update_launches(env, sub == n - 1)
        return out + self.end_launches(env)

    # ---- shared pieces -----------------------------------------------------------------------------------
    def fracture_launches(self, env) -> list[Launch]:
        """Fracture and cutting at the start of a step, once before its substeps (kernels/fracture.py,
        docs/cutting.md): nothing where the scene has neither."""
        from .fracture import fracture_launches

        return fracture_launches(self.sim, env, self.serial)

    def nearest_launches(self, env) -> list[Launch]:
        """The nearest-triangle pass of ``textured_contact = "nearest"`` (docs/model.md §5.7), before the
        contacts: nothing where the scene does not take that rule."""
        f, m = self.features, self.model
        if not (f.spheres and f.nearest):
            return []
        from .kernels.contact import nearest_kernels

        kd, kt, ki = nearest_kernels(f)
        W, S, F = m.worlds, f.spheres, len(m.lattice.tris)
        return [launch("nearest_distance", kd, (W, S, F), env), launch("nearest_triangle", kt, (W, S, F), env),
                launch("nearest_inside", ki, (W, S), env)]

    def object_launches(self, env) -> list[Launch]:
        """The object-object contact of several ``[[objects]]`` (kernels/objects.py, docs/model.md §5.12), and of
        the pieces of a cut object (``Features.self_contact``, docs/cutting.md §9), before the element forces: its
        forces go into the points' accumulator like theirs."""
        f, m = self.features, self.model
        if f.objects < 2 and not f.self_contact:
            return []
        from .kernels.objects import object_contact_kernels

        F, _, SV = m.contact_sizes()
        W = m.worlds
        if f.self_contact:  # the pieces' contact: a thread a (world, point) (kernels/objects.py)
            from .fracture import components_of
            from .kernels.objects import object_contact_pieces_kernel

            kc, kr, kb = object_contact_pieces_kernel(f, watchdog=self.sim.watchdog)
            comp = components_of(m, self.sim.state)
            N = m.lattice.point_count
            out = [launch("piece_boxes_reset", kr, (W, N), env, components=comp),
                   launch("piece_boxes", kb, (W, N), env, components=comp),
                   launch("object_contacts_pieces", kc, (W, SV), env, components=comp)]
            if not self.serial:  # they act only in a world of pieces: a captured graph skips them while none is
                for ln in out:
                    ln.when = comp.pieces_any
            return out
        kd, kt, kc = object_contact_kernels(f, watchdog=self.sim.watchdog)
        return [launch("object_nearest_distance", kd, (W, SV, F), env),
                launch("object_nearest_triangle", kt, (W, SV, F), env), launch("object_contacts", kc, (W, SV), env)]

    def advance_counter(self, env) -> Launch:
        from .kernels.integrate import advance_world_step

        s = self.sim.state
        return Launch("advance_world_step", advance_world_step, (self.model.worlds,), [s.fail_step, s.world_step],
                      stage=UPDATE)


class ScatterPath(StepPath):
    """One launch per element type (the reference layout)."""

    name = "scatter"

    def force_launches(self, env):
        from .kernels.contact import face_contact_kernel, feature_contact_kernels
        from .kernels.edges import edge_kernel
        from .kernels.faces import area_kernel
        from .kernels.tets import volume_kernel

        m, f, wd = self.model, self.features, self.sim.watchdog
        W, S = m.worlds, f.spheres
        out = self.object_launches(env)
        if f.edges:
            k = edge_kernel(f, watchdog=wd, update_state=not f.end_of_step_edges)
            out.append(launch("edge_forces", k, (W, len(m.lattice.edges)), env))
        if f.area:
            out.append(launch("area_forces", area_kernel(f, watchdog=wd), (W, len(m.lattice.tris)), env))
        if f.volume:
            out.append(launch("volume_forces", volume_kernel(f, watchdog=wd), (W, len(m.lattice.tets)), env))
        if S:
            out += self.nearest_launches(env)
            name = "face_contacts_textured" if f.textured else "face_contacts"
            CF, CE, CV = m.contact_sizes()
            out.append(launch(name, face_contact_kernel(f, watchdog=wd), (W, S, CF), env))
            ek, vk = feature_contact_kernels(f, watchdog=wd)
            out.append(launch("edge_contacts", ek, (W, S, CE), env))
            out.append(launch("vertex_contacts", vk, (W, S, CV), env))
        return out

    def update_launches(self, env, last):
        from .kernels.edges import edge_kernel
        from .kernels.features import PointUpdate
        from .kernels.integrate import point_kernel, sphere_kernel

        m, f, wd = self.model, self.features, self.sim.watchdog
        W, N, S = m.worlds, m.lattice.point_count, f.spheres
        out = []
        if f.end_of_step_edges:
            k = point_kernel(f, watchdog=wd, update=PointUpdate.VELOCITY)
            out.append(launch("integrate_velocities", k, (W, N), env, UPDATE))
            if f.edges:
                k = edge_kernel(f, watchdog=wd, apply_force=False)
                out.append(launch("edge_state_end_of_step", k, (W, len(m.lattice.edges)), env, UPDATE))
            k = point_kernel(f, watchdog=wd, update=PointUpdate.POSITION)
            out.append(launch("integrate_positions", k, (W, N), env, UPDATE))
        else:
            out.append(launch("integrate_points", point_kernel(f, watchdog=wd), (W, N), env, UPDATE))
        if S:
            k = sphere_kernel(f, watchdog=wd, records=last)
            out.append(launch("integrate_spheres", k, (W, S), env, UPDATE))
        return out

    def end_launches(self, env):
        return [self.advance_counter(env)]


class FusedPath(StepPath):
    """Two launches a (sub)step: ``step_forces`` (every element and contact feature) and ``update_step``."""

    name = "fused"
    lattice = False

    def __init__(self, sim):
        super().__init__(sim)
        if self.features.end_of_step_edges:
            raise ValueError(f"the {self.name} step does not implement edge_state_update = 'end_of_step'; "
                             "use path='scatter'")
        R = roles(self.model.scalar)
        vec3 = wp.types.vector(3, self.model.scalar)
        no_cells = wp.empty((1, 4, 1), dtype=vec3, device=sim.device)
        self.grid = fill(R.Grid, nx=0, ny=0, nz=0, row_width=1, segment=1,
                         rest=wp.empty((1, 1), dtype=self.model.scalar, device=sim.device), cell_forces=no_cells,
                         segment_forces=no_cells)

    def buffers(self):
        return [self.grid.rest, self.grid.cell_forces, self.grid.segment_forces]

    def _counts(self, edges=0, tris=0, tets=0, contacts=False):
        m = self.model
        R = roles(m.scalar)
        CF, CE, CV = m.contact_sizes()
        return fill(R.Counts, edges=edges, tris=tris, tets=tets, faces=CF if contacts else 0,
                    sedges=CE if contacts else 0, sverts=CV if contacts else 0)

    def element_counts(self) -> tuple[int, int, int]:
        """(edges, triangles, tets) that ``step_forces`` takes (the lattice path leaves it the triangles)."""
        lat, f = self.model.lattice, self.features
        return (len(lat.edges) if f.edges else 0, len(lat.tris) if f.area else 0, len(lat.tets) if f.volume else 0)

    def force_launches(self, env):
        m, f, sim = self.model, self.features, self.sim
        W, N, S = m.worlds, m.lattice.point_count, f.spheres
        counts = self.element_counts()
        n_el = sum(counts)
        out = []
        if not (n_el or S or not self.lattice):
            return out  # the lattice path's cell kernel takes the step snapshot
        # a large scene on a GPU: the elements apart from the contacts, whose textured branch would set the
        # registers (and halve the resident warps) of every element thread
        split = not self.serial and n_el and S and W * N >= sim.SPLIT_MIN_POINTS
        out += self.object_launches(env)
        out += self.nearest_launches(env)
        for el, ct in ((True, False), (False, True)) if split else ((n_el > 0, S > 0),):
            out.append(self.forces_launch(env, counts if el else (0, 0, 0), el, ct))
        return out

    def forces_launch(self, env, counts: tuple[int, int, int], elements: bool, contacts: bool) -> Launch:
        """One ``step_forces`` launch: ``counts`` (edges, triangles, tets) of the elements where ``elements``, and
        each sphere's contact features where ``contacts``."""
        from .kernels.step import forces_kernel

        m, f = self.model, self.features
        S = f.spheres
        CF, CE, CV = m.contact_sizes()
        k = forces_kernel(f, watchdog=self.sim.watchdog, serial=self.serial, elements=elements, contacts=contacts)
        parts = ["edges={},triangles={},tets={}".format(*counts)] if elements else []
        if contacts:
            parts.append(f"contacts{'_textured' if f.textured else ''}={S}x(faces={CF},edges={CE},vertices={CV})")
        threads = sum(counts) + (S * (CF + CE + CV) if contacts else 0)
        return launch(f"step_forces[{';'.join(parts)}]", k, (m.worlds,) if self.serial else
                      (m.worlds, max(1, threads)), env, counts=self._counts(*counts, contacts=contacts))

    def update_launches(self, env, last):
        from .kernels.step import update_kernel

        m, f, sim = self.model, self.features, self.sim
        W, N = m.worlds, m.lattice.point_count
        # a lattice point reads the force accumulator only where step_forces scattered into it
        scattered = bool(self.element_counts()[1] or f.spheres)
        name = "update_step" + ("[lattice]" if self.lattice else "")
        opts = dict(watchdog=sim.watchdog, last_substep=last, serial=self.serial, lattice=self.lattice,
                    scattered=scattered)
        if self.serial or W * N < sim.SPLIT_MIN_POINTS:
            uk = update_kernel(f, **opts)
            return [launch(name, uk, (W,) if self.serial else (W, N + 1), env, UPDATE, grid=self.grid)]
        out = []
        for part, dim in (("points", (W, N)), ("spheres", (W, 1))):
            uk = update_kernel(f, **opts, part=part)
            out.append(launch(f"{name}[{part}]", uk, dim, env, UPDATE, grid=self.grid))
        return out


class LatticePath(FusedPath):
    """The box lattice by index arithmetic: a thread per column segment of cells takes the edges and tets into
    cell slots (no atomics); ``step_forces`` keeps the surface triangles and contacts.

    A mesh object (``model.lattice_masked``) takes the masked kernel: a thread per active column segment of its
    bounding grid, its elements and points by the tables of ``kernels.lattice.mask_tables`` (docs/shapes.md)."""

    name = "lattice"
    lattice = True
    # Warp keeps array strides in 32 bits: force slots [W, 4, M] whose corner stride M x 12 (float32; 24 float64)
    # bytes reaches this (M ~ points: from 564^3 in float32, 447^3 in float64) are allocated [W, M, 4] and viewed
    # [W, 4, M] (corner stride 12 bytes): the kernels index them as before, the same values
    SLOT_STRIDE_LIMIT = 2**31

    def _slots(self, alloc, worlds: int, count: int, vec3):
        """The force slots [worlds, 4, count] (``cell_forces``, ``segment_forces``)."""
        itemsize = wp.types.type_size_in_bytes(vec3)
        if count * itemsize < self.SLOT_STRIDE_LIMIT:
            return alloc((worlds, 4, count), dtype=vec3, device=self.sim.device)
        if worlds > 1 and 4 * count * itemsize >= 2**31:
            raise ValueError(f"the lattice step's force slots of {worlds} worlds of {count:,} columns need a stride "
                             f"of {4 * count * itemsize:,} bytes, more than Warp's 32-bit strides reach: use fewer "
                             "worlds or fewer points per side")
        return alloc((worlds, count, 4), dtype=vec3, device=self.sim.device).transpose((0, 2, 1))

    def __init__(self, sim, lattice_segment: int):
        super().__init__(sim)
        m = self.model
        table, why_not = m.lattice_rest_table()
        if why_not:
            raise ValueError(f"the lattice step does not apply: {why_not}; use path='fused'")
        nx, ny, nz = m.lattice.dims
        self.segment = min(lattice_segment, nz)
        self.masked = m.lattice_masked
        row = 2 * ((nx + 1) // 2) * ny  # a row's columns grouped by the parity of x, each half padded
        segments = -(-nz // self.segment)
        vec3 = wp.types.vector(3, m.scalar)
        extra = {}
        # every slot a point reads is written by its column earlier in the same step: no clearing needed; a masked
        # lattice's segments without elements are never launched, their slots stay 0
        alloc = wp.empty
        if self.masked:
            from .kernels.lattice import mask_tables

            self.lattice = "masked"  # the point update's variant (FusedPath.update_launches)
            # cells whose elements all have their class's rest constants read those (docs/shapes.md)
            rest = {"rows": table.numpy(), "edge_rest": m.edge_rest_voigt_length.numpy(),
                    "tet_rest_volume": m.tet_rest_volume.numpy(), "tet_rest_grad": m.tet_rest_grad.numpy()}
            tol = 1e-12 if m.scalar == wp.float64 else 1e-4
            t = mask_tables(m.lattice, self.segment, rest, tol)
            self.mask_info = {k: t[k] for k in ("cells", "grid_cells", "slots", "regular_slots")}
            self.active_segments = len(t["segments"])
            ints = {k: wp.array(t[k], dtype=wp.int32, device=sim.device)
                    for k in ("grid_point", "point_grid", "segments", "columns", "cell_table")}
            extra = dict(ints, edge_rest=m.edge_rest_voigt_length, tet_rest_volume=m.tet_rest_volume,
                         tet_rest_grad=m.tet_rest_grad)
            alloc = wp.zeros
        self.grid = fill(roles(m.scalar).Grid, nx=nx, ny=ny, nz=nz, row_width=(nx + 1) // 2, segment=self.segment,
                         rest=table,
                         cell_forces=self._slots(alloc, m.worlds, row * nz, vec3),
                         segment_forces=self._slots(alloc, m.worlds, row * segments, vec3),
                         **extra)

    def buffers(self):
        own = [self.grid.grid_point, self.grid.point_grid, self.grid.segments, self.grid.columns, self.grid.cell_table]
        return super().buffers() + (own if self.masked else [])

    def element_counts(self):
        return 0, (len(self.model.lattice.tris) if self.features.area else 0), 0

    def force_launches(self, env):
        from .kernels.lattice import lattice_forces_kernel

        m, f, sim = self.model, self.features, self.sim
        nx, ny, nz = m.lattice.dims
        row_width = (nx + 1) // 2
        segments = -(-nz // self.segment)
        snapshot = not (self.element_counts()[1] or f.spheres)  # no step_forces launch follows
        k = lattice_forces_kernel(f, watchdog=sim.watchdog, serial=self.serial, snapshot=snapshot,
                                  max_registers=sim.LATTICE_MAX_REGISTERS, fast_math=sim.LATTICE_FAST_MATH,
                                  masked=self.masked)
        if self.masked:
            info = self.mask_info
            cells = launch(f"lattice_forces[masked,cells={info['cells']},grid_cells={info['grid_cells']},"
                           f"segments={self.active_segments},segment={self.segment}]", k,
                           (m.worlds,) if self.serial else (m.worlds, max(1, self.active_segments)), env,
                           grid=self.grid)
            return [cells] + super().force_launches(env)
        cells = launch(f"lattice_forces[cells={m.lattice.point_count},segment={self.segment}]", k,
                       (m.worlds,) if self.serial else (m.worlds, 2, row_width * ny * segments), env, grid=self.grid)
        return [cells] + super().force_launches(env)


class RungeKuttaPath(StepPath):
    """An explicit Runge-Kutta step of the whole state (points, velocities, Voigt fractions, spheres) around the
    force launches of ``force_path`` (scatter or fused; the lattice path leaves its forces in cell slots)."""

    def __init__(self, sim, method: str, force_path: StepPath):
        super().__init__(sim)
        if method not in TABLEAUS:
            raise ValueError(f"Runge-Kutta method must be one of {', '.join(TABLEAUS)}, got {method!r}")
        if force_path.name == "lattice":
            raise ValueError("a Runge-Kutta integrator reads its stages' forces from the force accumulator, which "
                             "the lattice path does not fill: use path='fused' or 'scatter'")
        if self.features.fracture:
            raise ValueError("fracture and cutting ([fracture], [blade]) run with simulation.integrator = 'euler' "
                             "only (docs/cutting.md)")
        if self.features.end_of_step_edges:
            raise ValueError("simulation.edge_state_update = 'end_of_step' has no meaning for a Runge-Kutta "
                             "integrator (the Voigt fraction is one of its integrated states): use 'start_of_step'")
        self.method = method
        self.force_path = force_path
        self.name = force_path.name
        s, dev = sim.state, sim.device

        def like(a):
            return wp.zeros(a.shape, dtype=a.dtype, device=dev)

        self.rk = fill(roles(self.model.scalar).RkState, particle_q0=like(s.particle_q),
                       particle_qd0=like(s.particle_qd), acc_q=like(s.particle_q), acc_qd=like(s.particle_qd),
                       edge_stage_fraction=wp.clone(s.edge_voigt_fraction), edge_fraction0=like(s.edge_voigt_fraction),
                       acc_a=like(s.edge_voigt_fraction), sphere_q0=like(s.sphere_q), sphere_qd0=like(s.sphere_qd),
                       acc_sq=like(s.sphere_q), acc_sqd=like(s.sphere_qd))

    def buffers(self):
        return [getattr(self.rk, k) for k in type(self.rk).vars] + self.force_path.buffers()

    def launches(self, env):
        from .kernels.integrators import rk_stage_kernel

        m, f, sim = self.model, self.features, self.sim
        W, N, E, S = m.worlds, m.lattice.point_count, len(m.lattice.edges), f.spheres
        sc = f.scalar
        alphas, weights = TABLEAUS[self.method]
        # the edge kernels run with dt = 1: they leave a_i + da_i, from which the stage recovers da_i
        forces = self.force_path.force_launches({**env, "dt": sc(1.0)})
        out: list[Launch] = []
        nstages = len(weights)
        for sub in range(f.substeps):
            for i in range(nstages):
                first, last = i == 0, i == nstages - 1
                out.extend(forces)
                records = last and sub == f.substeps - 1
                k = rk_stage_kernel(f, watchdog=sim.watchdog, first=first, last=last, records=records,
                                    serial=self.serial)
                out.append(launch(f"rk_stage_{i}", k, (W,) if self.serial else (W, max(N, E, S)), env, UPDATE,
                                  rk=self.rk, b_i=sc(weights[i]), alpha_next=sc(alphas[i + 1] if not last else 0.0)))
        return out + [self.advance_counter(env)]


PATHS = {"scatter": ScatterPath, "fused": FusedPath, "lattice": LatticePath}
