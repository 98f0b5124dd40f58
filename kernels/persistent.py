"""The persistent step: a chunk of steps in one launch, a thread block per world, block barriers between phases.

The fused path (kernels/step.py) launches two kernels a (sub)step: ``step_forces`` and ``update_step``; on a
small scene (the paper scene's 216 points, ~3,000 items a step) a step costs the latency of two dependent
launches, not their work. ``persistent_step`` runs ``steps`` steps in one launch instead: block ``b`` holds
worlds ``b P .. b P + P - 1``, ``L`` lanes each (``P L`` threads, the launch's ``block_dim``), and every lane
loops over the chunk's steps and substeps:

1. forces: lane 0 takes the world's step snapshot (``snapshot_step``), then lane ``l`` takes items
   ``l, l + L, l + 2 L, ...`` of the fused kernel's item order (the world's edges, surface triangles, tets, then
   each sphere's contact faces, surface edges and surface points), each by the element functions
   ``step_forces`` calls (``element_dispatch``, ``contact_dispatch``), scattering atomically into the world's
   force accumulators in global memory;
2. barrier;
3. update: lane ``l`` integrates points ``l, l + L, ...`` (the point function of ``update_step``, which clears
   each point's accumulator), the world's last lane then its spheres (which clear theirs, and on a step's last
   substep record them and advance the step counter, as ``update_step``'s thread N does);
4. barrier.

No phase zeroes an accumulator: the updates clear them, as on the fused path. The barrier is Warp's
``WP_TILE_SYNC`` (``__syncthreads()`` on CUDA): it waits for every thread of the block and makes each one's
global-memory writes (stores and atomics) before it visible to every other thread of the block after it; all
threads of a world are in one block, and no world reads another's state, so no grid-wide synchronisation is
needed. On the CPU, Warp runs a block of more than one thread as cooperative fibers
(``wp.config.enable_cpu_blocks``), ``WP_TILE_SYNC`` switching between them: the same kernel is tested there,
with ``L = 1`` (no barrier has anything to order) or several lanes (each barrier a real one).

Every thread of every block reaches every barrier: the padded worlds of the last block (``w >= W``) run the
loops without touching memory, and no lane returns early (a failed world keeps running its frozen step, as on
the fused path, where a failed world's launches run too and its element and point functions test the failure).
The counter thread's race with a failing point is the fused update's (kernels/step.py ``update_kernel``): the
next step's snapshot clamps the counter and the host reads ``min(world_step, fail_step)``.
"""

import functools
import inspect

import warp as wp

from .common import NO_FAILURE, helpers
from .integrate import point_kernel, sphere_kernel
from .roles import roles, types
from .step import contact_dispatch, element_dispatch


@wp.func_native("WP_TILE_SYNC();")
def block_sync():
    """A barrier of the thread block: ``__syncthreads()`` on CUDA (every thread of the block waits here, and its
    earlier global- and shared-memory writes are visible to the block after it); on the CPU the cooperative fibers'
    switch of a block of several threads, nothing for a block of one."""
    ...


_KERNEL_ARGS = set(inspect.signature(wp.kernel).parameters)


def _kernel_options(block_dim: int, max_registers: int | None) -> dict:
    """Warp 1.20 builds each kernel as a grid-stride loop unless told otherwise: here each thread takes one index
    of a grid that covers the launch exactly (every thread must reach the barriers). ``__launch_bounds__`` of
    the block, so that the compiler keeps the registers a block of that size can have (a launch of more would
    fail), unless a register cap is asked for (Warp takes one or the other)."""
    out = {"grid_stride": False} if "grid_stride" in _KERNEL_ARGS else {}
    if max_registers is not None and "cuda_max_registers" in _KERNEL_ARGS:
        out["cuda_max_registers"] = int(max_registers)
    elif "launch_bounds" in _KERNEL_ARGS:
        out["launch_bounds"] = int(block_dim)
    return out


# the most bytes of force accumulators a block keeps in shared memory (CUDA's static limit is 48 KiB a block)
SHARED_FORCE_BYTES = 32 * 1024


@functools.cache
def force_buffer_func(nbytes: int):
    """``force_buffer(fallback, first_world, row_bytes) -> uint64``: on CUDA the address of a ``__shared__`` buffer
    of ``nbytes`` (one per block), less ``first_world * row_bytes``, so that an array ``[W, N]`` built on it
    addresses the block's worlds ``first_world ...`` in it; on the CPU ``fallback`` (the address of a global
    ``[W, N]`` scratch array, which stands in for it there)."""
    snippet = f"""
#if defined(__CUDA_ARCH__)
    __shared__ __align__(16) unsigned char buffer[{int(nbytes)}];
    return (uint64_t)(buffer) - (uint64_t)first_world * (uint64_t)row_bytes;
#else
    return fallback;
#endif
"""

    @wp.func_native(snippet)
    def force_buffer(fallback: wp.uint64, first_world: int, row_bytes: int) -> wp.uint64:
        ...

    return force_buffer


@functools.cache
def persistent_kernel(features, *, watchdog: bool, block_dim: int = 256, max_registers: int | None = None,
                      shared_points: int = 0, worlds_per_block: int = 1):
    """``persistent_step(counts, elements, rest, surface, params, obj, bodies, record, watchdog, dt, steps,
    substeps, lanes, scratch)``: ``steps`` steps of ``substeps`` substeps of ``dt``, launched over
    ``(P * blocks, lanes)`` with ``block_dim = P * lanes`` (the CUDA build's launch bounds; ``max_registers``
    caps its registers instead). ``counts`` as for ``step_forces`` (contacts counted where the scene has spheres).

    ``shared_points`` N > 0: the points' force accumulator lives in the block's shared memory for the launch
    (``P = worlds_per_block`` worlds of N points; on the CPU a global scratch array ``[W, N]`` whose address is
    ``scratch``): copied in from ``obj.particle_f`` at the start, every element's and contact's atomics go there
    (shared-memory atomics instead of L2's), the point update reads and clears it there, and it is copied back at
    the end, so the state after a launch is the global-accumulator kernel's (a failed world's frozen sums
    included). The same functions take it through a copy of ``obj`` whose ``particle_f`` is an array on it."""
    scalar = features.scalar
    R = roles(scalar)
    _, vec3 = types(scalar)
    shared = shared_points > 0
    row_bytes = shared_points * 3 * (8 if scalar == wp.float64 else 4)
    force_buffer = force_buffer_func(max(1, worlds_per_block * row_bytes))
    snapshot_step = helpers(scalar).snapshot_step
    one_element = element_dispatch(features, watchdog)
    one_contact = contact_dispatch(features, watchdog)
    point_el = point_kernel(features, watchdog=watchdog, snapshot=True).element
    sphere_mid = sphere_kernel(features, watchdog=watchdog, records=False, snapshot=True).element
    sphere_last = sphere_kernel(features, watchdog=watchdog, records=True, snapshot=True).element
    with_contacts = features.spheres > 0

    @wp.func(inline=True)
    def world_forces(w: int, lane: int, lanes: int, counts: R.Counts, elements: R.Elements, rest: R.Rest,
                     surface: R.Surface, params: R.Params, obj: R.ObjectState, bodies: R.Bodies,
                     watchdog: R.Watchdog, dt: scalar):
        """Phase 1 of world w for one lane: the items lane, lane + lanes, ... of step_forces' order."""
        if lane == 0:
            snapshot_step(w, watchdog)
        n_el = counts.edges + counts.tris + counts.tets
        k = lane
        while k < n_el:
            one_element(w, k, counts, elements, rest, params, obj, watchdog, dt)
            k += lanes
        if wp.static(with_contacts):
            n_feat = counts.faces + counts.sedges + counts.sverts
            c = k - n_el  # the lane's first contact item (the same stride over the one item range)
            s = int(0)  # noqa: UP018 (a Warp loop variable needs its type)
            while s < bodies.sphere_q.shape[1]:
                while c < n_feat:
                    one_contact(w, s, c, counts, elements, surface, params, obj, bodies, watchdog)
                    c += lanes
                c -= n_feat
                s += 1

    @wp.func(inline=True)
    def world_update(w: int, lane: int, lanes: int, last_substep: bool, rest: R.Rest, params: R.Params,
                     obj: R.ObjectState, bodies: R.Bodies, record: R.Record, watchdog: R.Watchdog, dt: scalar):
        """Phase 2 of world w for one lane: its points, and on the last lane the spheres and the counter."""
        k = lane
        while k < obj.particle_q.shape[1]:
            point_el(w, k, rest, params, obj, watchdog, dt)
            k += lanes
        if lane == lanes - 1:
            if last_substep:
                for s in range(bodies.sphere_q.shape[1]):
                    sphere_last(w, s, params, bodies, record, watchdog, dt)
                if watchdog.fail_step[w] == NO_FAILURE:
                    watchdog.world_step[w] = watchdog.step_now[w] + 1
            else:
                for s in range(bodies.sphere_q.shape[1]):
                    sphere_mid(w, s, params, bodies, record, watchdog, dt)

    @wp.kernel(module="unique", enable_backward=False, **_kernel_options(block_dim, max_registers))
    def persistent_step(counts: R.Counts, elements: R.Elements, rest: R.Rest, surface: R.Surface,
                        params: R.Params, obj: R.ObjectState, bodies: R.Bodies, record: R.Record,
                        watchdog: R.Watchdog, dt: scalar, steps: int, substeps: int, lanes: int,
                        scratch: wp.uint64):
        w, lane = wp.tid()
        active = w < obj.particle_q.shape[0]  # the last block's padding worlds only meet the barriers
        n = obj.particle_q.shape[1]
        acc = obj  # the state the functions see: obj, or obj with its force accumulator in shared memory
        if wp.static(shared):
            base = force_buffer(scratch, w - w % wp.static(worlds_per_block), wp.static(row_bytes))
            acc.particle_f = wp.array(ptr=base, shape=(obj.particle_f.shape[0], n), dtype=vec3)
            if active:
                k = lane
                while k < n:
                    acc.particle_f[w, k] = obj.particle_f[w, k]
                    k += lanes
            block_sync()
        for _step in range(steps):
            for sub in range(substeps):
                if active:
                    world_forces(w, lane, lanes, counts, elements, rest, surface, params, acc, bodies, watchdog,
                                 dt)
                block_sync()
                if active:
                    world_update(w, lane, lanes, sub == substeps - 1, rest, params, acc, bodies, record,
                                 watchdog, dt)
                block_sync()
        if wp.static(shared):
            if active:  # each lane its own points, which no other lane touches after the last barrier
                k = lane
                while k < n:
                    obj.particle_f[w, k] = acc.particle_f[w, k]
                    k += lanes

    return persistent_step
