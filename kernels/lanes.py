"""Warp-lane collectives (CUDA warp = 32 threads) as native functions, identity on the CPU.

The backward rasterizer sums each Gaussian's per-pixel gradients over the 32 pixels of a CUDA
warp before adding them to global memory: 32 threads doing ``atomic_add`` on the same address
serialise, which made the backward 3x gsplat's. ``lane_scatter_sum`` sums up to 32 values at once,
lane l ending with value l, so that the lanes then add different components side by side. On the
CPU Warp runs a launch on one thread, each thread is its own "warp", and these functions return
their argument, so the same kernel is exact on both devices.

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
    return threadIdx.x & 31;
#else
    return 0;
#endif
""")
def lane_index() -> int:
    """This thread's lane in its warp (0 to 31 on CUDA; 0 on the CPU)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return 32;
#else
    return 1;
#endif
""")
def lane_count() -> int:
    """Threads per warp: 32 on CUDA, 1 on the CPU (a thread is its own warp there)."""
    ...


def _scatter_sum_snippet(width: int, ctype: str) -> str:
    """Recursive halving over the lanes: at the step of offset o a lane keeps the half of its
    values whose channel bit o matches its own lane bit and adds its partner's copy of that half;
    after log2(width) steps lane l holds channel l mod width over width lanes, and the remaining
    xors finish the sum over all 32. Written out step by step (constant indices: registers, where
    a loop left to the compiler put the values in local memory)."""
    steps = [f"    {ctype} v{i} = x.c[{i}];" for i in range(width)]
    o = width // 2
    while o >= 1:
        steps.append(f"    upper = (lane & {o}) != 0;")
        for i in range(o):
            steps.append(f"    v{i} = (upper ? v{i + o} : v{i}) + __shfl_xor_sync({_FULL}, upper ? v{i} : v{i + o}, {o});")
        o //= 2
    o = width
    while o < 32:
        steps.append(f"    v0 += __shfl_xor_sync({_FULL}, v0, {o});")
        o *= 2
    body = "\n".join(steps)
    return f"""
#if defined(__CUDA_ARCH__)
    const int lane = threadIdx.x & 31;
    bool upper;
{body}
    return v0;
#else
    return x.c[0];
#endif
"""


# The reduce-scatter at each width and precision, spelled out: Warp reads a native function's
# return type from its source (one decorator, a literal annotation).
@wp.func_native(_scatter_sum_snippet(8, "float"))
def lane_scatter_sum_8(x: wp.types.vector(8, wp.float32)) -> wp.float32:
    ...


@wp.func_native(_scatter_sum_snippet(16, "float"))
def lane_scatter_sum_16(x: wp.types.vector(16, wp.float32)) -> wp.float32:
    ...


@wp.func_native(_scatter_sum_snippet(32, "float"))
def lane_scatter_sum_32(x: wp.types.vector(32, wp.float32)) -> wp.float32:
    ...


@wp.func_native(_scatter_sum_snippet(8, "double"))
def lane_scatter_sum_8_float64(x: wp.types.vector(8, wp.float64)) -> wp.float64:
    ...


@wp.func_native(_scatter_sum_snippet(16, "double"))
def lane_scatter_sum_16_float64(x: wp.types.vector(16, wp.float64)) -> wp.float64:
    ...


@wp.func_native(_scatter_sum_snippet(32, "double"))
def lane_scatter_sum_32_float64(x: wp.types.vector(32, wp.float64)) -> wp.float64:
    ...


_SCATTER_SUMS = {
    (8, wp.float32): lane_scatter_sum_8, (8, wp.float64): lane_scatter_sum_8_float64,
    (16, wp.float32): lane_scatter_sum_16, (32, wp.float32): lane_scatter_sum_32,
    (16, wp.float64): lane_scatter_sum_16_float64, (32, wp.float64): lane_scatter_sum_32_float64,
}
# the widths lane_scatter_sum takes: mapping's backward packs 3 + C + 6 >= 9 values (colour
# alone: 8 of them scattered, the ninth summed on its own; kernels/rasterize.py)
SCATTER_WIDTHS = (8, 16, 32)


def lane_scatter_sum(width: int, scalar=wp.float32):
    """The native function ``f(x: vector(width, scalar)) -> scalar``: on lane l, the sum over the
    warp's 32 lanes of ``x[l % width]``.

    One call sums ``width`` values, each lane receiving one of the totals (a reduce-scatter), with
    ``width + 4 - log2(width)`` shuffles: 31 for 32 values where ``lane_sum`` on each needs 160,
    and ``width - 1`` exchanges of two selects and an add each.
    On the CPU it returns ``x[0]`` (one thread, one lane)."""
    if (width, scalar) not in _SCATTER_SUMS:
        raise ValueError(f"lane_scatter_sum: width must be one of {SCATTER_WIDTHS} and scalar wp.float32 or "
                         f"wp.float64, got {width}, {scalar}")
    return _SCATTER_SUMS[width, scalar]


@wp.func_native(f"""
#if defined(__CUDA_ARCH__)
    return (int)__ballot_sync({_FULL}, x);
#else
    return x != 0 ? 1 : 0;
#endif
""")
def lane_ballot(x: int) -> int:
    """Bit l set where lane l's ``x`` is non-zero (the CPU's one thread: bit 0)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __ffs(m) - 1;
#else
    return __builtin_ctz((unsigned)m);
#endif
""")
def lowest_bit(m: int) -> int:
    """Index of the lowest set bit of a non-zero ``m``."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return 31 - __clz(m);
#else
    return 31 - __builtin_clz((unsigned)m);
#endif
""")
def highest_bit(m: int) -> int:
    """Index of the highest set bit of a non-zero ``m``."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __popc((unsigned)m);
#else
    return __builtin_popcount((unsigned)m);
#endif
""")
def bit_count(m: int) -> int:
    """Number of set bits of ``m`` (as unsigned)."""
    ...


@wp.func_native("""
    return (int)((unsigned)m & ~(1u << b));
""")
def clear_bit(m: int, b: int) -> int:
    """``m`` with bit ``b`` cleared (unsigned arithmetic: bit 31 too)."""
    ...
