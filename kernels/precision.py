"""The floating-point precisions the kernels are built for.

Every kernel with floating-point data is written once, in a factory that takes its scalar type
(``make_projection_kernels(scalar)``, ``make_binning_kernels(scalar)``,
``make_rasterize_kernels(..., scalar)``): float32 is the renderer's, float64 exists so that
``torch.autograd.gradcheck`` can check the explicit backward kernels against finite
differences (float32's rounding is far above gradcheck's tolerances).

Warp types a float literal as float32 and refuses float32-float64 arithmetic, so the kernel
bodies spell their constants ``scalar(0.5)``: for float32 that is the literal itself (the
generated code, and so every result, is unchanged), for float64 a double literal.
"""
from __future__ import annotations

from dataclasses import dataclass

import warp as wp


@dataclass(frozen=True)
class FloatTypes:
    """The Warp scalar, vector and matrix types of one precision."""

    scalar: type
    vec2: type
    vec3: type
    vec4: type
    mat33: type
    mat44: type


FLOAT32 = FloatTypes(wp.float32, wp.vec2, wp.vec3, wp.vec4, wp.mat33, wp.mat44)
FLOAT64 = FloatTypes(wp.float64, wp.vec2d, wp.vec3d, wp.vec4d, wp.mat33d, wp.mat44d)
_BY_SCALAR = {wp.float32: FLOAT32, wp.float64: FLOAT64}

# The float64 kernels other than the rasterizer's (projection, binning, element-wise) share one
# Warp module: one compilation for all of them (CPU compilation takes seconds per module).
FLOAT64_MODULE = "stamics_warp.kernels.float64"


def float_types(scalar) -> FloatTypes:
    """The types of precision ``scalar`` (wp.float32 or wp.float64).

    Raises:
        ValueError: for any other scalar type.
    """
    types = _BY_SCALAR.get(scalar)
    if types is None:
        raise ValueError(f"the kernels are built for wp.float32 and wp.float64, got {scalar}")
    return types


def kernel_module(scalar, float64_module: str = FLOAT64_MODULE) -> str | None:
    """The ``module=`` argument of the kernels and functions a factory builds for ``scalar``.

    float32: None, the defining Python module's Warp module, where the kernels always were.
    float64: ``float64_module``, a separate Warp module, so that building the float64 kernels
    (on the first float64 render) leaves the float32 modules, compiled or loaded, untouched.
    Warp's automatic adjoints are off there: the renderer runs its explicit backward kernels and
    never Warp's, and they would double the compilation time.
    """
    float_types(scalar)
    if scalar is wp.float32:
        return None
    wp.set_module_options({"enable_backward": False}, wp.get_module(float64_module))
    return float64_module
