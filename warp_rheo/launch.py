"""Kernel launches bound by name, and their replay as a captured graph.

A step is a list of :class:`Launch`. Each one's inputs are resolved from the kernel's own argument names
against an environment of role structs and scalars (``elements``, ``rest``, ``params``, ``obj``, ``watchdog``,
``dt`` ...; see kernels/roles.py), so no launch lists arrays by position and two arrays of one type can never
be swapped unnoticed: a missing name is an error that names the kernel and the argument.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from ._warp import wp

__all__ = ["Launch", "bind", "launch", "replay_function"]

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
