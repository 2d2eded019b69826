"""stamics-warp: semantic Gaussian-splatting RGB-D SLAM with Warp kernels."""
import os

import warp as _wp

# Kernel-compile and module-load messages would break up the progress bars; set
# STAMICS_WARP_VERBOSE=1 to see them.
if not os.environ.get("STAMICS_WARP_VERBOSE"):
    _wp.config.log_level = _wp.LOG_WARNING

__version__ = "0.1.0"
