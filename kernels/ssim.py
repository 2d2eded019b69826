"""SSIM of two channels-last images and its gradient, as four separable passes.

Definition (the one of stamics_warp.eval.image.ssim, Wang et al. 2004): Gaussian window g of
``window`` taps, no padding (outputs cover the (H - w + 1) x (W - w + 1) positions where the
window fits), per output q and channel c
    mu_x = g*x, mu_y = g*y, var_x = g*x^2 - mu_x^2, var_y = g*y^2 - mu_y^2, cov = g*xy - mu_x mu_y
    s = (2 mu_x mu_y + c1) (2 cov + c2) / ((mu_x^2 + mu_y^2 + c1) (var_x + var_y + c2))
and SSIM = mean of s. The forward stores, per output, the partial derivatives of s with respect
to the three window sums that involve x (mu_x, g*x^2, g*xy); the backward spreads them back over
the window (the transposed filtering) and applies the chain rule
    dSSIM/dx_p = sum_q g(q - p) (ds/dmu_x + 2 x_p ds/d(g*x^2) + y_p ds/d(g*xy)) / (number of outputs).
The reference image y gets no gradient. Images are [H, W, C] float32 in row-major order.
With ``clamp`` set, x is read as min(max(x, 0), hi) and its gradient is zero where that changed
it (x < 0 or x > hi), as ``x.clamp(0, hi)`` and its autograd would give, without the five
element-wise launches (the clamp, the comparisons, the select) those take over the image.

The kernels are built per window size (``make_ssim_kernels(window)``): the number of taps is a
compile-time constant there, so Warp unrolls the tap loops (up to ``wp.config.max_unroll``, 16
taps), which a loop bound read from the window array's shape kept as loops with a branch and an
index computation per tap. The sums, and so every result, are the same in either form.
"""
import functools
from typing import NamedTuple

import warp as wp


class SSIMKernels(NamedTuple):
    """The four passes for one window size (module docstring)."""

    rows: wp.Kernel
    map_and_partials: wp.Kernel
    backward_columns: wp.Kernel
    backward_rows: wp.Kernel


@functools.lru_cache(maxsize=None)
def make_ssim_kernels(window: int) -> SSIMKernels:
    """The SSIM passes for a Gaussian window of ``window`` taps (the ``g`` each takes).

    Each window size gets a Warp module of its own (one compilation for its four kernels).

    Raises:
        ValueError: unless ``window`` is a positive int.
    """
    if not isinstance(window, int) or window < 1:
        raise ValueError(f"window must be a positive int, got {window!r}")
    TAPS = window  # the tap loops' bound, a constant to the kernels: unrolled
    module = f"stamics_warp.kernels.ssim_{window}"

    @wp.kernel(module=module)
    def ssim_rows(
        x: wp.array3d(dtype=float),  # [H, W, C] image
        y: wp.array3d(dtype=float),  # [H, W, C] reference
        g: wp.array(dtype=float),  # [w] window
        clamp: int,  # read x clamped to [0, hi]
        hi: float,
        rows: wp.array4d(dtype=float),  # [5, H, Wo, C] horizontal window sums of x, y, x^2, y^2, xy
    ):
        r, q, c = wp.tid()
        sx = float(0.0)
        sy = float(0.0)
        sxx = float(0.0)
        syy = float(0.0)
        sxy = float(0.0)
        for j in range(TAPS):
            a = x[r, q + j, c]
            if clamp != 0:
                a = wp.min(wp.max(a, 0.0), hi)
            b = y[r, q + j, c]
            w = g[j]
            sx += w * a
            sy += w * b
            sxx += w * a * a
            syy += w * b * b
            sxy += w * a * b
        rows[0, r, q, c] = sx
        rows[1, r, q, c] = sy
        rows[2, r, q, c] = sxx
        rows[3, r, q, c] = syy
        rows[4, r, q, c] = sxy

    @wp.kernel(module=module)
    def ssim_map_and_partials(
        rows: wp.array4d(dtype=float),  # [5, H, Wo, C]
        g: wp.array(dtype=float),  # [w]
        c1: float,
        c2: float,
        ssim_map: wp.array3d(dtype=float),  # [Ho, Wo, C] s per output
        partials: wp.array4d(dtype=float),  # [3, Ho, Wo, C] ds/dmu_x, ds/d(g*x^2), ds/d(g*xy)
    ):
        r, q, c = wp.tid()
        mx = float(0.0)
        my = float(0.0)
        sxx = float(0.0)
        syy = float(0.0)
        sxy = float(0.0)
        for i in range(TAPS):
            w = g[i]
            mx += w * rows[0, r + i, q, c]
            my += w * rows[1, r + i, q, c]
            sxx += w * rows[2, r + i, q, c]
            syy += w * rows[3, r + i, q, c]
            sxy += w * rows[4, r + i, q, c]
        A = 2.0 * mx * my + c1
        B = mx * mx + my * my + c1
        C = 2.0 * (sxy - mx * my) + c2
        D = (sxx - mx * mx) + (syy - my * my) + c2
        BD = B * D
        s = A * C / BD
        ssim_map[r, q, c] = s
        # s = A C / (B D), with dA/dmx = 2 my, dC/dmx = -2 my, dB/dmx = 2 mx, dD/dmx = -2 mx
        partials[0, r, q, c] = (2.0 * my * C - 2.0 * my * A) / BD - s * (2.0 * mx * D - 2.0 * mx * B) / BD
        partials[1, r, q, c] = -s / D
        partials[2, r, q, c] = 2.0 * A / BD

    @wp.kernel(module=module)
    def ssim_backward_columns(
        partials: wp.array4d(dtype=float),  # [3, Ho, Wo, C]
        g: wp.array(dtype=float),  # [w]
        cols: wp.array4d(dtype=float),  # [3, H, Wo, C] partials filtered back along the columns
    ):
        r, q, c = wp.tid()
        num_out = partials.shape[1]
        a = float(0.0)
        b = float(0.0)
        d = float(0.0)
        for i in range(TAPS):
            ro = r - i  # the output whose window has this row at tap i
            if ro >= 0 and ro < num_out:
                w = g[i]
                a += w * partials[0, ro, q, c]
                b += w * partials[1, ro, q, c]
                d += w * partials[2, ro, q, c]
        cols[0, r, q, c] = a
        cols[1, r, q, c] = b
        cols[2, r, q, c] = d

    @wp.kernel(module=module)
    def ssim_backward_rows(
        cols: wp.array4d(dtype=float),  # [3, H, Wo, C]
        x: wp.array3d(dtype=float),  # [H, W, C]
        y: wp.array3d(dtype=float),  # [H, W, C]
        g: wp.array(dtype=float),  # [w]
        scale: float,  # d SSIM / d s: one over the number of outputs
        grad_out: wp.array(dtype=float),  # [1] d loss / d SSIM, read on the device
        clamp: int,  # x was read clamped to [0, hi] (ssim_rows)
        hi: float,
        grad_x: wp.array3d(dtype=float),  # [H, W, C]
    ):
        r, p, c = wp.tid()
        num_out = cols.shape[2]
        a = float(0.0)
        b = float(0.0)
        d = float(0.0)
        for j in range(TAPS):
            qo = p - j
            if qo >= 0 and qo < num_out:
                w = g[j]
                a += w * cols[0, r, qo, c]
                b += w * cols[1, r, qo, c]
                d += w * cols[2, r, qo, c]
        xv = x[r, p, c]
        if clamp != 0:
            if xv < 0.0 or xv > hi:
                grad_x[r, p, c] = 0.0
                return
        grad_x[r, p, c] = scale * (a + 2.0 * xv * b + y[r, p, c] * d) * grad_out[0]

    return SSIMKernels(ssim_rows, ssim_map_and_partials, ssim_backward_columns, ssim_backward_rows)
