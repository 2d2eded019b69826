"""Small element-wise kernels used by the Tape front of the renderer."""
import functools

import warp as wp

from stamics_warp.kernels.precision import kernel_module


@functools.lru_cache(maxsize=None)
def make_one_minus(scalar=wp.float32):
    """The kernel y = 1 - x in precision ``scalar`` (kernels/precision.py)."""

    @wp.kernel(module=kernel_module(scalar))
    def one_minus(x: wp.array(dtype=scalar), y: wp.array(dtype=scalar)):
        i = wp.tid()
        y[i] = scalar(1.0) - x[i]

    return one_minus


one_minus = make_one_minus(wp.float32)  # the float32 build, made at import


@functools.lru_cache(maxsize=None)
def make_accumulate_kernel(dtype):
    """A kernel computing dst += src for arrays of ``dtype`` (built once per dtype)."""

    @wp.kernel(module="unique")
    def accumulate(src: wp.array(dtype=dtype), dst: wp.array(dtype=dtype)):
        i = wp.tid()
        dst[i] = dst[i] + src[i]

    return accumulate
