"""Old name of :mod:`warp_rheo.sweeps` (the package since issue 14), kept so ``from warp_rheo.sweep import ...``
in scripts and tools goes on working. New code imports :mod:`warp_rheo.sweeps`.
"""

from .sweeps import *  # noqa: F403
from .sweeps import __all__  # noqa: F401
