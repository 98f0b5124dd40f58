"""Import Warp once with warp_rheo's settings (no per-module compile messages in the CLI's output)."""

import warp as wp

wp.config.log_level = wp.LOG_WARNING

__all__ = ["wp"]
