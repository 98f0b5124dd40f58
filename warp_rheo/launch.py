"""Kernel launches bound by name, and their replay as a captured graph.

A step is a list of :class:`Launch`. Each one's inputs are resolved from the kernel's own argument names
against an environment of role structs and scalars (``elements``, ``rest``, ``params``, ``obj``, ``watchdog``,
``dt`` ...; see kernels/roles.py), so no launch lists arrays by position and two arrays of one type can never
be swapped unnoticed: a missing name is an error that names the kernel and the argument.

A launch may carry a condition (``when``: a device int32[1]): where nothing in it can act unless that flag is set
(its kernels test the same state the flag sums up), a captured graph holds the launches that share one condition
as one conditional node (``wp.capture_if``) and skips them when it is 0. Run directly, every launch runs: the
flag only saves work, it changes no result. ``WARP_RHEO_CONDITIONAL=0`` turns the conditional nodes off.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

from ._warp import wp

__all__ = ["Launch", "bind", "launch", "replay_function", "conditional_nodes"]

FORCES = "forces"  # a launch that accumulates forces from the start-of-step state
UPDATE = "update"  # a launch that advances the state (points, spheres, counters)


@dataclass
class Launch:
    name: str
    kernel: object
    dim: tuple
    inputs: list
    block_dim: int = 256
    stage: str = FORCES
    when: object = None  # a device int32[1]: a captured graph skips this launch while it is 0 (see the module)

    def __call__(self, device):
        wp.launch(self.kernel, dim=self.dim, inputs=self.inputs, device=device, block_dim=self.block_dim)


def bind(kernel, env: Mapping, **extra) -> list:
    """The inputs of ``kernel`` resolved by argument name from ``extra``, then ``env``."""
    out = []
    for arg in kernel.adj.args:
        if arg.label in extra:
            out.append(extra[arg.label])
        elif arg.label in env:
            out.append(env[arg.label])
        else:
            raise KeyError(f"kernel {kernel.key}: no value for its argument {arg.label!r} "
                           f"(the step provides {', '.join(sorted({*env, *extra}))})")
    return out


def launch(name: str, kernel, dim: tuple, env: Mapping, stage: str = FORCES, **extra) -> Launch:
    """A :class:`Launch` of ``kernel`` over ``dim`` with its arguments bound by name."""
    return Launch(name, kernel, tuple(dim), bind(kernel, env, **extra), stage=stage)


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

    # runs of launches that share one condition (None: unconditional)
    segments: list[tuple[object, list[Launch]]] = []
    for ln in launches:
        if segments and ln.when is not None and segments[-1][0] is ln.when:
            segments[-1][1].append(ln)
        else:
            segments.append((ln.when, [ln]))

    def conditional():  # each run of launches sharing a condition one conditional node of the graph
        for _ in range(steps):
            for when, group in segments:
                if when is None:
                    group[0](device)
                else:
                    wp.capture_if(when, on_true=lambda group=group: [g(device) for g in group])

    if not use_graph:
        return direct, False
    bodies = [direct]
    if any(ln.when is not None for ln in launches) and conditional_nodes(device):
        bodies.insert(0, conditional)  # and where its capture fails, the plain one
    try:
        for bd in sorted({ln.block_dim for ln in launches}):
            wp.force_load(device=device, modules=list({id(ln.kernel.module): ln.kernel.module for ln in launches
                                                      if ln.block_dim == bd}.values()), block_dim=bd)
    except Exception:  # pragma: no cover - graph capture unsupported here: launch directly
        return direct, False
    cap = None
    for body in bodies:
        try:
            with wp.ScopedCapture(device=device, force_module_load=False) as cap:
                body()
            break
        except Exception:  # pragma: no cover - this capture unsupported here: the next, or launch directly
            cap = None
    if cap is None:
        return direct, False
    graph = cap.graph

    def replay():
        wp.capture_launch(graph)

    replay.conditional = body is conditional  # the graph holds conditional nodes
    return replay, True


def conditional_nodes(device) -> bool:
    """Whether a captured graph on ``device`` takes conditional nodes: the CPU's graphs do, a CUDA device where
    the driver and Warp's toolkit are 12.4 or newer; never with ``WARP_RHEO_CONDITIONAL=0``."""
    if os.environ.get("WARP_RHEO_CONDITIONAL", "1").strip().lower() in ("0", "false", "off", "no"):
        return False
    device = wp.get_device(device)
    return bool(device.is_cpu or wp.is_conditional_graph_supported())
