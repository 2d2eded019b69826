"""Warp-lane collectives (CUDA warp = 32 threads) as native functions, identity on the CPU.

The backward rasterizer sums each Gaussian's per-pixel gradients over the 32 pixels of a CUDA
warp before one thread adds them to global memory: 32 threads doing ``atomic_add`` on the same
address serialise, which made the backward 3x gsplat's. On the CPU Warp runs a launch on one
thread, each thread is its own "warp", and these functions return their argument, so the same
kernel is exact on both devices.

Every lane of a warp must call a collective together (same loop trip, no early return before it).
"""
import warp as wp

_FULL = "0xffffffffu"


def _lane_sum_snippet(ctype: str) -> str:
    """The butterfly sum over a warp's 32 lanes for C type ``ctype`` (float or double)."""
    return f"""
#if defined(__CUDA_ARCH__)
    {ctype} v = x;
    v += __shfl_xor_sync({_FULL}, v, 16);
    v += __shfl_xor_sync({_FULL}, v, 8);
    v += __shfl_xor_sync({_FULL}, v, 4);
    v += __shfl_xor_sync({_FULL}, v, 2);
    v += __shfl_xor_sync({_FULL}, v, 1);
    return v;
#else
    return x;
#endif
"""


@wp.func_native(_lane_sum_snippet("float"))
def lane_sum(x: float) -> float:
    """Sum of ``x`` over the lanes of the warp (every lane gets it)."""
    ...


@wp.func_native(_lane_sum_snippet("double"))
def lane_sum_float64(x: wp.float64) -> wp.float64:
    """``lane_sum`` in float64 (the kernels' float64 build, kernels/precision.py)."""
    ...


# lane_sum of each precision, for the kernel factories
LANE_SUM = {wp.float32: lane_sum, wp.float64: lane_sum_float64}


@wp.func_native(f"""
#if defined(__CUDA_ARCH__)
    int v = x;
    v = max(v, __shfl_xor_sync({_FULL}, v, 16));
    v = max(v, __shfl_xor_sync({_FULL}, v, 8));
    v = max(v, __shfl_xor_sync({_FULL}, v, 4));
    v = max(v, __shfl_xor_sync({_FULL}, v, 2));
    v = max(v, __shfl_xor_sync({_FULL}, v, 1));
    return v;
#else
    return x;
#endif
""")
def lane_max(x: int) -> int:
    """Maximum of ``x`` over the lanes of the warp (every lane gets it)."""
    ...


@wp.func_native(f"""
#if defined(__CUDA_ARCH__)
    return __ballot_sync({_FULL}, x) != 0u ? 1 : 0;
#else
    return x;
#endif
""")
def lane_any(x: int) -> int:
    """1 when ``x`` is non-zero on any lane of the warp."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return (threadIdx.x & 31) == 0 ? 1 : 0;
#else
    return 1;
#endif
""")
def lane_leader() -> int:
    """1 on the lane that writes a warp's sums (lane 0 on CUDA; every thread on the CPU)."""
    ...
