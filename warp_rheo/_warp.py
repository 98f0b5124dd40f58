"""Import Warp once with warp_rheo's settings (no per-module compile messages in the CLI's output)."""

import warp as wp

wp.config.quiet = True

__all__ = ["wp"]
