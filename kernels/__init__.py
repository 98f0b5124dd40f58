"""Warp kernels of warp_rheo (installed as ``warp_rheo.kernels``): one module per element type.

Each kernel is built by a cached factory for one feature set (``features.Features``) and keyword flags
(``wp.static`` specialisation); the kernels take role structs (``roles.py``). Warp's own settings (its log level,
its greeting) are left to the application: ``warp_rheo.log`` sets them for the command line's ``-v`` / ``-q``.
"""
