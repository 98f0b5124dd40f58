"""Haptics for warp_rheo: a 1 kHz device loop in its own process, bridged to the solver by lock-free
shared memory (MODEL.md 5 "Haptic pointer", 7 "Rates").

Modules (imported lazily; none imports Warp or matplotlib at module scope):

- :mod:`~warp_rheo.haptics.shm`: seqlock records and a trace ring in ``multiprocessing.shared_memory``.
- :mod:`~warp_rheo.haptics.bridge`: the device-loop process (virtual coupling recomputed every tick).
- :mod:`~warp_rheo.haptics.safety`: force clamp, slew-rate limit, watchdog.
- :mod:`~warp_rheo.haptics.devices`: ``sim``, ``replay``, ``udp``, ``falcon`` behind one interface.
- :mod:`~warp_rheo.haptics.scripts`: scripted virtual hands (``press_slide``, ...).
- :mod:`~warp_rheo.haptics.udp`: the UDP packet format for external drivers, and a reference driver.
- :mod:`~warp_rheo.haptics.session`: the solver and the bridge together (realtime or lockstep).
- :mod:`~warp_rheo.haptics.cli`: ``warp-rheo haptic``.
- :mod:`~warp_rheo.haptics.mock`: a rigid-face stand-in for the solver (tests).
"""

_EXPORTS = {
    "Bridge": "bridge", "BridgeConfig": "bridge", "BridgeCore": "bridge", "Workspace": "bridge",
    "TRACE_COLUMNS": "bridge", "SafetyConfig": "safety", "ForceSafety": "safety", "Seqlock": "shm",
    "SharedBlock": "shm", "TraceRing": "shm", "Script": "scripts", "builtin_script": "scripts",
    "load_script": "scripts", "make_device": "devices", "run_session": "session", "device_spec": "session",
    "make_workspace": "session", "SessionResult": "session", "UdpDriver": "udp", "MockSolver": "mock",
}


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = list(_EXPORTS)
