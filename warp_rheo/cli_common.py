"""What every subcommand shares: exit codes, ``--set KEY=VALUE`` parsing, scene loading, device lookup.

A low module: it imports only :mod:`warp_rheo.errors` and :mod:`warp_rheo.scene` (Warp only inside
:func:`get_device`), and nothing in the package that it imports may import it back. ``warp_rheo.cli`` and the
modules that register subcommands (``stability``, ``sweeps.cli``) take these from here, never from
``warp_rheo.cli``, which is the top of the import graph (tests/test_imports.py).
"""

from __future__ import annotations

from .errors import UserError
from .scene import load_scene, parse_value

__all__ = ["EXIT_OK", "EXIT_BAD_INPUT", "EXIT_FAILED_RUN", "CliError", "parse_overrides", "load_scene_args",
           "get_device"]

EXIT_OK = 0
EXIT_BAD_INPUT = 2  # bad input: one line on stderr
EXIT_FAILED_RUN = 3  # the run finished but went unstable


class CliError(Exception):
    """A user error of the command line: printed as one line, exit code 2.

    Not a ValueError on purpose: the CLI turns ValueErrors of ``create_simulator`` into ``--path`` errors, and a
    bad ``--device`` inside that call must keep its own message.
    """


USER_ERRORS = (CliError, UserError)  # what `warp-rheo` prints as one line with exit code 2


def parse_overrides(pairs: list[str] | None) -> dict:
    """``["material.kv=500", ...]`` (``--set``) as ``{"material.kv": 500.0}``; CliError on a pair without '='."""
    out = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise CliError(f"--set expects key=value, got '{pair}'")
        out[key.strip()] = parse_value(value.strip())
    return out


USD_SUFFIXES = (".usd", ".usda", ".usdc")


def load_scene_args(args):
    """The scene of ``args.scene`` with ``args.set``, and ``args.dt`` / ``args.steps`` where the parser has them.
    ``args.scene`` is a scene file, a built-in scene's name, or a USD stage a run wrote (its scene is read back)."""
    overrides = parse_overrides(getattr(args, "set", None))
    if getattr(args, "dt", None) is not None:
        overrides["simulation.dt"] = args.dt
    if getattr(args, "steps", None) is not None:
        overrides["simulation.steps"] = args.steps
    if str(args.scene).lower().endswith(USD_SUFFIXES):
        from .usd_io import scene_from_stage

        return scene_from_stage(args.scene, overrides)
    return load_scene(args.scene, overrides)


def get_device(name):
    """The Warp device called ``name`` (None: Warp's default); CliError naming the devices there are."""
    if name is None:
        return None
    from ._warp import wp

    try:
        return wp.get_device(name)
    except Exception:
        available = ", ".join(str(d) for d in wp.get_devices())
        raise CliError(f"--device: no Warp device '{name}' here (available: {available})") from None
