"""Warp kernels of warp_rheo (installed as ``warp_rheo.kernels``): one module per element type.

Each kernel is built by a cached factory for one scalar type and one feature set (``wp.static`` flags).
"""

import warp as _wp

_wp.config.log_level = _wp.LOG_WARNING  # no greeting or per-module compile messages in the CLI output
