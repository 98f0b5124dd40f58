"""A live 3-D view of a simulation in the browser, and a replay of a recorded USD stage (``warp-rheo view``).

:mod:`.process` (no viser in the solver's process): the viewer's process and the solver's side of it, the frames in
shared memory (:mod:`.shm`, a seqlock); :mod:`.sampler` (no viser): the in-process state sampler, the live run loop
and the frames;
:mod:`.replay` (no viser): frames of a recorded stage; :mod:`.server`: the viser page (the optional extra
``pip install 'warp-rheo[view]'``); :mod:`.cli`: ``register(subparsers)`` for the ``view`` subcommand.
See docs/view.md.
"""

__all__ = ["sampler", "replay", "server", "cli", "process", "shm"]
