"""Approximate exp and reciprocal for the compositing loops on CUDA, exact ones on the CPU.

The raster kernels are bound by instruction issue (Nsight Compute on room0's first-frame map,
H100: 64% SM throughput, 2% of DRAM's), and every Gaussian-pixel pair of a tile evaluates one
exp; every used pair of the backward one reciprocal. CUDA's ``__expf`` and ``__fdividef`` are
two instructions each where the IEEE-exact forms are about ten, at a few ulps of error, far
below what rendering or its gradients notice. Both kernels of a render call the same function,
so the backward recovers exactly the alphas the forward composited. The CPU keeps ``expf`` and
the exact division (the CPU tests compare bit for bit); float64 (gradcheck) uses Warp's own.
"""
import warp as wp


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __expf(x);
#else
    return expf(x);
#endif
""")
def fast_exp(x: float) -> float:
    """exp(x): CUDA's ``__expf`` (2 + 1.5 |x| ulp), the exact one on the CPU."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __fdividef(1.0f, x);
#else
    return 1.0f / x;
#endif
""")
def fast_reciprocal(x: float) -> float:
    """1 / x: CUDA's ``__fdividef`` (2 ulp for |x| in [2^-126, 2^126]), exact on the CPU."""
    ...
