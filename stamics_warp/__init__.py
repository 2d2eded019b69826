"""stamics-warp: semantic Gaussian-splatting RGB-D SLAM with Warp kernels."""
import importlib.util
import os
import sys
from pathlib import Path

import warp as _wp

# Kernel-compile and module-load messages would break up the progress bars; set
# STAMICS_WARP_VERBOSE=1 to see them.
if not os.environ.get("STAMICS_WARP_VERBOSE"):
    _wp.config.log_level = _wp.LOG_WARNING


def _bind_checkout_kernels() -> None:
    """Import ``stamics_warp.kernels`` from this checkout's ``kernels/`` folder.

    In a source checkout the kernels live beside the package (pyproject's package-dir maps
    ``stamics_warp.kernels`` to ``kernels/``). An editable install records the path of the
    checkout it was made from, so a second checkout (a git worktree) that imports its own
    ``stamics_warp`` would otherwise run another checkout's kernels: the Python and the kernels
    out of step, silently. An installed wheel has ``stamics_warp/kernels/`` and is left alone.
    """
    here = Path(__file__).resolve().parent
    kernels = here.parent / "kernels"
    if (here / "kernels").is_dir() or not (kernels / "rasterize.py").is_file() or "stamics_warp.kernels" in sys.modules:
        return
    spec = importlib.util.spec_from_file_location("stamics_warp.kernels", kernels / "__init__.py",
                                                  submodule_search_locations=[str(kernels)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["stamics_warp.kernels"] = module
    spec.loader.exec_module(module)
    globals()["kernels"] = module  # ``stamics_warp.kernels`` as an attribute, as an import would bind it


_bind_checkout_kernels()

__version__ = "0.1.0"
