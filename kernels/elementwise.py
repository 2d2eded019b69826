"""Small element-wise kernels used by the Tape front of the renderer."""
import functools

import warp as wp


@wp.kernel
def one_minus(x: wp.array(dtype=float), y: wp.array(dtype=float)):
    i = wp.tid()
    y[i] = 1.0 - x[i]


@functools.lru_cache(maxsize=None)
def make_accumulate_kernel(dtype):
    """A kernel computing dst += src for arrays of ``dtype`` (built once per dtype)."""

    @wp.kernel(module="unique")
    def accumulate(src: wp.array(dtype=dtype), dst: wp.array(dtype=dtype)):
        i = wp.tid()
        dst[i] = dst[i] + src[i]

    return accumulate
