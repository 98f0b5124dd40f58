"""Import and initialise Warp for warp_rheo, leaving Warp's global settings as the user has them.

Importing this module (the simulator does) initialises Warp once through :func:`init`, which differs from a bare
``wp.init()`` in one thing: on a machine without the NVIDIA driver, Warp's native library prints "Warp CUDA warning:
Could not find or load the NVIDIA CUDA driver" to stderr on every start, which no Warp setting turns off; there
:func:`init` captures stderr for the call and passes on everything but that line (the fact goes to the
``warp_rheo`` log at debug level instead). Warp's log level (its greeting, its per-module compile messages) is the
application's to set: the ``warp-rheo`` command sets it through :func:`warp_rheo.log.set_verbosity`, and importing
warp_rheo changes nothing.
"""

from __future__ import annotations

import ctypes
import os
import sys
import tempfile

import warp as wp

from .log import apply_warp_log_level, get_logger

__all__ = ["wp", "init", "cuda_driver_present"]

_log = get_logger(__name__)
_CUDA_WARNING = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"


def cuda_driver_present() -> bool:
    """Whether the CUDA driver library loads, as Warp's native ``init_cuda_driver`` looks for it."""
    names = {"win32": ("nvcuda.dll",), "linux": ("libcuda.so", "libcuda.so.1")}.get(sys.platform)
    if names is None:  # macOS: Warp is built without CUDA and prints nothing
        return True
    for name in names:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def _initialized() -> bool:
    from warp._src import context  # Warp's runtime object: None until wp.init()

    return getattr(context, "runtime", None) is not None


def init() -> None:
    """``wp.init()``, without Warp's CUDA-driver warning on a machine that has no driver."""
    apply_warp_log_level()
    try:
        done = _initialized()
    except ImportError:  # a Warp whose internals moved: plain init
        done = False
    if done:
        return
    if cuda_driver_present():
        wp.init()
        return
    _log.debug("no CUDA driver on this machine: Warp runs on the CPU only")
    try:
        saved = os.dup(2)
    except OSError:  # no file descriptor 2 to capture
        wp.init()
        return
    with tempfile.TemporaryFile(mode="w+b") as captured:
        sys.stderr.flush()
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            rest = [line for line in captured.read().decode("utf-8", "replace").splitlines(keepends=True)
                    if not line.startswith(_CUDA_WARNING)]
            if rest:
                sys.stderr.write("".join(rest))
                sys.stderr.flush()


init()
