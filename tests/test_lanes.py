"""Warp-lane collectives: warp-wide sums/max/any and the reduce-scatter on CUDA, identity on the CPU."""

import numpy as np
import pytest
import warp as wp

from stamics_warp.kernels.lanes import (SCATTER_WIDTHS, bit_count, clear_bit, highest_bit, lane_any, lane_count,
                                        lane_index, lane_max, lane_scatter_sum, lane_sum, lowest_bit)


@wp.kernel
def _collectives(x: wp.array(dtype=float), sums: wp.array(dtype=float), maxes: wp.array(dtype=int),
                 anys: wp.array(dtype=int), lanes: wp.array(dtype=int), counts: wp.array(dtype=int)):
    i = wp.tid()
    sums[i] = lane_sum(x[i])
    maxes[i] = lane_max(int(x[i] * 10.0))
    anys[i] = lane_any(int(x[i] > 0.95))
    lanes[i] = lane_index()
    counts[i] = lane_count()


def _run(device: str, n: int = 128):
    x_np = np.random.default_rng(0).random(n).astype(np.float32)
    x = wp.array(x_np, dtype=float, device=device)
    outs = [wp.zeros(n, dtype=t, device=device) for t in (float, int, int, int, int)]
    wp.launch(_collectives, dim=n, inputs=[x], outputs=outs, device=device, block_dim=64)
    return x_np, [o.numpy() for o in outs]


def test_cpu_collectives_are_identity():
    x, (sums, maxes, anys, lanes, counts) = _run("cpu")
    np.testing.assert_allclose(sums, x)
    np.testing.assert_array_equal(maxes, (x * 10).astype(int))
    np.testing.assert_array_equal(anys, (x > 0.95).astype(int))
    assert (lanes == 0).all() and (counts == 1).all()


@pytest.mark.skipif(not wp.is_cuda_available(), reason="no CUDA device")
def test_cuda_collectives_reduce_over_32_lanes():
    x, (sums, maxes, anys, lanes, counts) = _run("cuda:0")
    groups = x.reshape(-1, 32)
    np.testing.assert_allclose(sums.reshape(-1, 32), np.repeat(groups.sum(1, keepdims=True), 32, 1), rtol=1e-5)
    np.testing.assert_array_equal(maxes.reshape(-1, 32), np.repeat((groups * 10).astype(int).max(1, keepdims=True), 32, 1))
    np.testing.assert_array_equal(anys.reshape(-1, 32), np.repeat((groups > 0.95).any(1, keepdims=True), 32, 1).astype(int))
    np.testing.assert_array_equal(lanes, np.arange(len(x)) % 32)
    assert (counts == 32).all()


def _scatter_kernel(width: int, scalar):
    vec = wp.types.vector(width, scalar)
    scatter = lane_scatter_sum(width, scalar)

    def scatter_rows(x: wp.array(dtype=vec), out: wp.array(dtype=scalar)):
        i = wp.tid()
        out[i] = scatter(x[i])

    return wp.kernel(scatter_rows, module="unique")


def _scatter(width: int, scalar, device: str, n: int = 96):
    """Each of n threads holds a vector of width values; returns (values [n, width], results [n])."""
    np_type = np.float32 if scalar == wp.float32 else np.float64
    x_np = np.random.default_rng(width).standard_normal((n, width)).astype(np_type)
    x = wp.array(x_np, dtype=wp.types.vector(width, scalar), device=device)
    out = wp.zeros(n, dtype=scalar, device=device)
    wp.launch(_scatter_kernel(width, scalar), dim=n, inputs=[x], outputs=[out], device=device, block_dim=32)
    return x_np, out.numpy()


@pytest.mark.parametrize("scalar", [wp.float32, wp.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("width", SCATTER_WIDTHS)
def test_cpu_scatter_sum_is_the_first_value(width, scalar):
    x, out = _scatter(width, scalar, "cpu")
    np.testing.assert_array_equal(out, x[:, 0])


@pytest.mark.skipif(not wp.is_cuda_available(), reason="no CUDA device")
@pytest.mark.parametrize("scalar", [wp.float32, wp.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("width", SCATTER_WIDTHS)
def test_cuda_scatter_sum_gives_lane_l_the_sum_of_value_l(width, scalar):
    x, out = _scatter(width, scalar, "cuda:0")
    warps = x.reshape(-1, 32, width)  # [warps, lanes, width]
    totals = warps.sum(axis=1)  # [warps, width]: each value summed over the warp's lanes
    expected = totals[:, np.arange(32) % width]  # lane l gets value l mod width
    rtol = 1e-5 if scalar == wp.float32 else 1e-12
    np.testing.assert_allclose(out.reshape(-1, 32), expected, rtol=rtol, atol=rtol * 10)


def test_scatter_sum_rejects_other_widths():
    with pytest.raises(ValueError, match="width"):
        lane_scatter_sum(4)


@wp.kernel
def _bits(m: wp.array(dtype=int), counts: wp.array(dtype=int), lows: wp.array(dtype=int), highs: wp.array(dtype=int),
          cleared: wp.array(dtype=int)):
    i = wp.tid()
    counts[i] = bit_count(m[i])
    if m[i] != 0:
        lows[i] = lowest_bit(m[i])
        highs[i] = highest_bit(m[i])
        cleared[i] = clear_bit(m[i], highest_bit(m[i]))


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda:0", marks=pytest.mark.skipif(
    not wp.is_cuda_available(), reason="no CUDA device"))])
def test_bit_functions_against_python(device):
    words = np.array([0, 1, 2, 3, -(2**31), -1, 0x55555555, 0x00F0F000, 12345678, -987654], dtype=np.int32)
    m = wp.array(words, dtype=int, device=device)
    outs = [wp.zeros(len(words), dtype=int, device=device) for _ in range(4)]
    wp.launch(_bits, dim=len(words), inputs=[m], outputs=outs, device=device)
    counts, lows, highs, cleared = (o.numpy() for o in outs)
    unsigned = [int(w) & 0xFFFFFFFF for w in words]
    assert counts.tolist() == [bin(u).count("1") for u in unsigned]
    for u, low, high, rest in zip(unsigned, lows, highs, cleared):
        if u:
            assert low == (u & -u).bit_length() - 1 and high == u.bit_length() - 1
            assert int(rest) & 0xFFFFFFFF == u & ~(1 << int(high))
