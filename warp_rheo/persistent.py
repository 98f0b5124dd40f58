"""The persistent step path: a chunk of steps in one launch, a thread block per world (kernels/persistent.py).

``path="persistent"``: each launch runs a whole chunk of steps (a run's ``chunk``, a ``step(n)`` call's 16),
the world's lanes separated by block barriers between the force phase and the update phase of every substep,
with the element, contact, point and sphere functions of the fused path (the same model, the same item order,
the same recording and watchdog). For small scenes and sweeps of them on a GPU, where the fused path's step is
the latency of its two dependent launches; large lattices keep the lattice and fused paths' graph-captured
chunks. On the CPU the same kernel runs one lane a world (bitwise the fused path's serial order; Warp's
cooperative CPU blocks where it is given several lanes), which tests/test_persistent.py compares with the fused
path; there it is one of the candidates ``auto`` times (warp_rheo/autotune.py): one launch a chunk instead of two a
step (0-9 % ahead of the fused path on the paper scene, one 2-core AMD EPYC).

It does not implement what needs a pass of its own between the phases (refused, with the reason): fracture and
cutting, the ``nearest`` textured contact, the object-object contact of several objects, the end-of-step edge
state, a Runge-Kutta integrator.
"""

from __future__ import annotations

from ._warp import wp
from .kernels.roles import fill, roles
from .launch import UPDATE, Launch, bind
from .paths import StepPath, why_not_persistent

__all__ = ["PersistentPath", "BlockLaunch", "why_not_persistent"]


class BlockLaunch(Launch):
    """A launch whose block size is its layout (a block per world): the Simulator leaves its ``block_dim`` alone,
    and on the CPU a block of several threads runs as Warp's cooperative fibers (``wp.config.enable_cpu_blocks``,
    set for this launch only)."""

    fixed_block = True

    def __call__(self, device):
        if not (wp.get_device(device).is_cpu and self.block_dim > 1):
            return super().__call__(device)
        before = wp.config.enable_cpu_blocks
        wp.config.enable_cpu_blocks = True
        try:
            super().__call__(device)
        finally:
            wp.config.enable_cpu_blocks = before


class PersistentPath(StepPath):
    """One launch per chunk of steps: ``persistent_step`` over ``(P * blocks, lanes)`` threads in blocks of
    ``P * lanes`` (``P = worlds_per_block`` worlds a block, ``lanes`` threads a world).

    The layout: ``lanes`` and ``worlds_per_block`` (attributes, settable until the first step is built; None: the
    defaults below), ``max_registers`` (a CUDA register cap; None: the compiler's, within the block's launch
    bounds) and ``shared_forces`` (the points' force accumulators in shared memory: ``shared_points``; None:
    ``SHARED_FORCES``). On a GPU ``GPU_LANES`` lanes a world, one world a block, for up to ``SWEEP_MIN_WORLDS``
    worlds (one block per SM or two: a few worlds); from there ``SWEEP_LANES`` lanes and ``SWEEP_WORLDS_PER_BLOCK``
    worlds a block (more worlds resident on an SM). On the CPU one lane a world (the fused serial kernel's loop
    order). The defaults are guesses until measured on a GPU (tools/bench_persistent.py sweeps the layouts).
    """

    name = "persistent"
    chunked = True  # launches(env, steps) runs ``steps`` steps in one launch
    GPU_LANES = 256
    SWEEP_MIN_WORLDS = 264  # 2 blocks on each of an H100's 132 SMs
    SWEEP_LANES = 64
    SWEEP_WORLDS_PER_BLOCK = 2
    CPU_LANES = 1
    SHARED_FORCES = False  # off until measured and tested on a GPU (tools/bench_persistent.py: LANESxPs layouts)
    MAX_BLOCK = 1024  # CUDA's threads a block (and Warp's CPU blocks')

    def __init__(self, sim):
        super().__init__(sim)
        why = why_not_persistent(sim)
        if why:
            raise ValueError(f"the persistent step does not apply: {why}; use path='fused'")
        self.lanes: int | None = None
        self.worlds_per_block: int | None = None
        self.max_registers: int | None = None  # a CUDA register cap (None: the block's launch bounds)
        # the points' force accumulators in the block's shared memory (None: SHARED_FORCES; see shared_points)
        self.shared_forces: bool | None = None
        self._scratch = None

    def layout(self) -> tuple[int, int]:
        """(lanes a world, worlds a block) this path launches with."""
        cpu = self.sim.device.is_cpu
        few = self.model.worlds <= self.SWEEP_MIN_WORLDS
        lanes = self.lanes
        if lanes is None:
            lanes = self.CPU_LANES if cpu else self.GPU_LANES if few else self.SWEEP_LANES
        per_block = self.worlds_per_block
        if per_block is None:
            per_block = 1 if cpu or few else self.SWEEP_WORLDS_PER_BLOCK
        for name, v in (("lanes", lanes), ("worlds_per_block", per_block)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"persistent path: {name} must be a positive integer, got {v!r}")
        if lanes * per_block > self.MAX_BLOCK:
            raise ValueError(f"persistent path: lanes x worlds_per_block = {lanes * per_block} threads a block, "
                             f"above {self.MAX_BLOCK}")
        if cpu and lanes * per_block > 1 and not hasattr(wp.config, "enable_cpu_blocks"):
            raise ValueError("persistent path: several threads a block on the CPU need Warp's cooperative CPU blocks "
                             "(wp.config.enable_cpu_blocks, warp-lang 1.20); use lanes = worlds_per_block = 1")
        return lanes, per_block

    def shared_points(self) -> int:
        """Points a world whose force accumulators the kernel keeps in shared memory (0: in ``obj.particle_f``):
        where ``shared_forces`` asks for it and the block's worlds fit ``SHARED_FORCE_BYTES``."""
        from .kernels.persistent import SHARED_FORCE_BYTES

        on = self.SHARED_FORCES if self.shared_forces is None else bool(self.shared_forces)
        n = self.model.lattice.point_count
        size = 3 * (8 if self.model.scalar == wp.float64 else 4)
        return n if on and self.layout()[1] * n * size <= SHARED_FORCE_BYTES else 0

    def buffers(self):
        return [self._scratch] if self._scratch is not None else []

    def counts(self):
        m, f = self.model, self.features
        lat = m.lattice
        contacts = f.spheres > 0
        return fill(roles(m.scalar).Counts, edges=len(lat.edges) if f.edges else 0,
                    tris=len(lat.tris) if f.area else 0, tets=len(lat.tets) if f.volume else 0,
                    faces=len(lat.tris) if contacts else 0, sedges=m.sedge.shape[0] if contacts else 0,
                    sverts=m.svert.shape[0] if contacts else 0)

    def launches(self, env, steps: int = 1) -> list[Launch]:
        """The one launch of ``steps`` steps (all substeps)."""
        from .kernels.persistent import persistent_kernel

        m, f = self.model, self.features
        lanes, per_block = self.layout()
        blocks = -(-m.worlds // per_block)
        shared = self.shared_points()
        k = persistent_kernel(f, watchdog=self.sim.watchdog, block_dim=lanes * per_block,
                              max_registers=self.max_registers, shared_points=shared, worlds_per_block=per_block)
        scratch = 0
        if shared and self.sim.device.is_cpu:  # the CPU's stand-in for the shared buffer
            if self._scratch is None:
                self._scratch = wp.zeros_like(self.sim.state.particle_f)
            scratch = self._scratch.ptr
        inputs = bind(k, env, counts=self.counts(), steps=int(steps), substeps=f.substeps, lanes=lanes,
                      scratch=wp.uint64(scratch))
        name = f"persistent_step[steps={steps},lanes={lanes},worlds_per_block={per_block}"
        return [BlockLaunch(name + (",shared_forces]" if shared else "]"), k, (blocks * per_block, lanes), inputs,
                            block_dim=lanes * per_block, stage=UPDATE)]

    def force_launches(self, env):
        raise NotImplementedError("the persistent step has no launch of forces alone: its one launch takes the "
                                  "whole step")

    def update_launches(self, env, last):
        raise NotImplementedError("the persistent step has no launch of updates alone: its one launch takes the "
                                  "whole step")
