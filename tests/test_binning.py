"""The rasterizer's sort keys (kernels/binning.py): the depth code against a float64 reference,
its order, the split of the 31 key bits, and the tile sizes that keep the depth's bits."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from stamics_warp.camera import Intrinsics
from stamics_warp.kernels.binning import MIN_DEPTH_BITS, PAD_KEY, depth_code, key_bits
from stamics_warp.render import RenderSettings, render


@wp.kernel
def _depth_codes(depth: wp.array(dtype=wp.float32), bits: int, codes: wp.array(dtype=wp.int32)):
    i = wp.tid()
    codes[i] = depth_code(depth[i], bits)


def codes_of(depth: np.ndarray, bits: int) -> np.ndarray:
    out = wp.zeros(len(depth), dtype=wp.int32, device="cpu")
    wp.launch(_depth_codes, dim=len(depth), inputs=[wp.array(depth.astype(np.float32), device="cpu"), bits],
              outputs=[out], device="cpu")
    return out.numpy()


def reference_codes(depth: np.ndarray, bits: int) -> np.ndarray:
    """The code in float64: the octave's index (from 2^-8 m) above ``bits - 5`` bits of its
    equal split."""
    d = depth.astype(np.float64)
    mantissa_bits = bits - 5
    octave = np.clip(np.floor(np.log2(np.clip(d, 2.0**-8, 2.0**24 - 1))), -8, 23)
    fraction = d / 2.0**octave - 1.0
    code = ((octave + 8).astype(np.int64) << mantissa_bits) | np.floor(fraction * 2**mantissa_bits).astype(np.int64)
    code = np.where(d < 2.0**-8, 0, code)
    return np.where(d >= 2.0**24, (1 << bits) - 1, code)


@pytest.mark.parametrize("bits", [MIN_DEPTH_BITS, 19, 21])
def test_depth_code_matches_the_float64_reference(bits):
    g = np.random.default_rng(bits)
    depth = np.concatenate([
        np.exp(g.uniform(np.log(1e-3), np.log(1e8), 20000)),  # every octave and both clamps
        g.uniform(0.5, 5.0, 20000),  # a room
    ]).astype(np.float32)
    np.testing.assert_array_equal(codes_of(depth, bits), reference_codes(depth, bits))


@pytest.mark.parametrize("bits", [MIN_DEPTH_BITS, 19])
def test_depth_code_never_decreases_with_depth_across_octaves(bits):
    # each power of two and the floats beside it, where log2 may round across the octave
    powers = 2.0 ** np.arange(-9, 26, dtype=np.float64)
    near = np.concatenate([np.nextafter(powers.astype(np.float32), np.float32(0)), powers.astype(np.float32),
                           np.nextafter(powers.astype(np.float32), np.float32(np.inf))])
    depth = np.sort(np.concatenate([near, np.float32([0.0, 0.01, 3.0, 1e30, np.inf])]))
    codes = codes_of(depth, bits)
    assert (np.diff(codes) >= 0).all()
    assert codes[0] == 0 and codes[-1] == (1 << bits) - 1 and codes.max() < 1 << bits
    assert codes_of(np.float32([np.nan]), bits)[0] == 0  # a NaN depth stays inside the depth bits
    # 3 m against 3 m + a relative 2^-(bits - 5): a step apart
    step = 3.0 * 2.0 ** -(bits - 5) * 2 / 3 * 1.5  # 3 m is 1.5 x 2 m: the octave [2, 4) has steps of 2 x 2^-m
    a, b = codes_of(np.float32([3.0, 3.0 + step]), bits)
    assert b - a == 1


def test_key_bits_split_31_bits_and_keep_the_padding_tile_free():
    for tiles in (1, 2, 3, 4, 432, 3225, 4095, 4096, 2**15 - 1):
        tile_bits, depth_bits = key_bits(tiles)
        assert tile_bits + depth_bits == 31 and depth_bits >= MIN_DEPTH_BITS
        assert tiles - 1 < (1 << tile_bits) - 1  # the last tile id stays below the padding key's
        assert ((tiles - 1) << depth_bits | ((1 << depth_bits) - 1)) < PAD_KEY
    assert key_bits(3225) == (12, 19)  # 1200x680 in 16-pixel tiles
    with pytest.raises(ValueError, match="too large for the rasterizer's sort keys"):
        key_bits(2**15)


def test_the_cpu_tile_grows_with_the_image_and_the_render_stays_the_same():
    settings = RenderSettings()
    assert settings.tile_for("cpu", 300, 170) == 4 and settings.tile_for("cpu") == 4
    assert settings.tile_for("cpu", 600, 340) == 8 and settings.tile_for("cpu", 1200, 680) == 16
    assert settings.tile_for("cuda:0", 1200, 680) == 16 and RenderSettings(tile_size=2).tile_for("cpu", 1200, 680) == 2
    # the same scene in 4- and 8-pixel tiles: the tiles only cull, the pixels composite alike
    g = torch.Generator().manual_seed(0)
    n = 300
    means = torch.cat([torch.rand(n, 2, generator=g) * 2 - 1, 2 + 2 * torch.rand(n, 1, generator=g)], 1)
    log_radii = torch.log(0.02 + 0.05 * torch.rand(n, generator=g))
    opacity_logits = torch.randn(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    K = Intrinsics(fx=120, fy=120, cx=80, cy=60, width=160, height=120)
    small = render(means, log_radii, opacity_logits, colors, None, torch.eye(4), K, RenderSettings(tile_size=4))
    large = render(means, log_radii, opacity_logits, colors, None, torch.eye(4), K, RenderSettings(tile_size=8))
    torch.testing.assert_close(small.color, large.color, rtol=0, atol=1e-6)
    torch.testing.assert_close(small.depth, large.depth, rtol=0, atol=1e-6)
