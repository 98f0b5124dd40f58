"""warp_rheo's log: the standard :mod:`logging` module, under the logger ``"warp_rheo"``.

As a library warp_rheo only emits records (``get_logger(__name__)``); it adds no handler but a
:class:`logging.NullHandler` and changes no global setting, Warp's included, so an application decides what is
shown. The ``warp-rheo`` command calls :func:`set_verbosity` with its ``-v``/``-q`` counts:

=========  ====================  ==================================================================
verbosity  warp_rheo's records   Warp's own output (``wp.config.log_level``)
=========  ====================  ==================================================================
-1 (-q)    errors only           errors only
0          warnings and above    warnings (no greeting, no per-module compile lines)
1 (-v)     info and above        warnings
2 (-vv)    everything (debug)    everything Warp logs: its greeting and each module's compile time
=========  ====================  ==================================================================

A Python user sees the same records through ``logging.basicConfig(level=logging.INFO)`` or any handler of theirs.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["LOGGER_NAME", "get_logger", "set_verbosity", "apply_warp_log_level"]

LOGGER_NAME = "warp_rheo"
logging.getLogger(LOGGER_NAME).addHandler(logging.NullHandler())

_LEVELS = {-1: logging.ERROR, 0: logging.WARNING, 1: logging.INFO, 2: logging.DEBUG}
_WARP_LEVELS = {-1: 40, 0: 30, 1: 30, 2: 10}  # wp.LOG_ERROR, LOG_WARNING, LOG_WARNING, LOG_DEBUG
_warp_level: int | None = None  # set by set_verbosity(); None: leave Warp's log level alone
_handler: logging.Handler | None = None


def get_logger(name: str = LOGGER_NAME) -> logging.Logger:
    """The logger of a warp_rheo module (``get_logger(__name__)``), a child of ``"warp_rheo"``."""
    if name != LOGGER_NAME and not name.startswith(LOGGER_NAME + "."):
        name = f"{LOGGER_NAME}.{name}"
    return logging.getLogger(name)


def set_verbosity(verbose: int = 0, quiet: int = 0, stream=None) -> int:
    """Show warp_rheo's records on stderr at the level of ``verbose - quiet`` (see the table above); return it.

    For applications (the CLI): one stderr handler on the ``warp_rheo`` logger (replaced by a later call), and
    Warp's log level, set now if Warp is imported and otherwise when warp_rheo imports it.
    """
    global _warp_level, _handler
    level = max(-1, min(2, int(verbose) - int(quiet)))
    root = logging.getLogger(LOGGER_NAME)
    if _handler is not None:
        root.removeHandler(_handler)
    _handler = logging.StreamHandler(stream if stream is not None else sys.stderr)
    _handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s" if level < 2
                                            else "%(levelname)s %(name)s: %(message)s"))
    root.addHandler(_handler)
    root.setLevel(_LEVELS[level])
    _warp_level = _WARP_LEVELS[level]
    if "warp" in sys.modules:
        apply_warp_log_level()
    return level


def apply_warp_log_level() -> None:
    """Give Warp the log level :func:`set_verbosity` chose (nothing if it was not called)."""
    if _warp_level is None:
        return
    import warp as wp

    wp.config.log_level = _warp_level
