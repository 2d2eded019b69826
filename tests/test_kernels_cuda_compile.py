"""Every Warp kernel module compiles for the GPU, also on machines without one.

CI and most development machines have no GPU, so code that only the CUDA build sees (the
warp-lane snippets of kernels/lanes.py, the rasterizer's thread-block layout) would otherwise be
compiled for the first time on a user's card. Warp ships NVRTC, which compiles without a driver:
each module is compiled ahead of time to PTX for sm_90 (H100/H200) here.
"""
from __future__ import annotations

import pytest
import warp as wp

from stamics_warp.kernels import binning, elementwise, losses, projection, rasterize, ssim

CUDA_ARCH = 90  # sm_90: the H100/H200 cards the benchmarks run on


@wp.kernel
def _probe(x: wp.array(dtype=float)):
    x[wp.tid()] = 1.0


def _compile_to_ptx(module, out_dir) -> list:
    """Compile ``module`` for CUDA_ARCH into ``out_dir``; the PTX files written."""
    wp.compile_aot_module(module, arch=CUDA_ARCH, module_dir=str(out_dir), use_ptx=True)
    return [p for p in out_dir.iterdir() if p.name.endswith(f".sm{CUDA_ARCH}.ptx") and p.stat().st_size > 0]


@pytest.fixture(scope="module")
def nvrtc(tmp_path_factory) -> None:
    """Skip where this Warp build has no CUDA compiler (a trivial kernel does not compile)."""
    try:
        _compile_to_ptx(_probe.module, tmp_path_factory.mktemp("probe"))
    except Exception as exc:
        pytest.skip(f"this Warp build cannot compile CUDA code: {exc}")


@pytest.mark.parametrize("module", [binning, projection, losses, elementwise], ids=lambda m: m.__name__)
def test_kernel_module_compiles_for_cuda(module, nvrtc, tmp_path):
    assert len(_compile_to_ptx(module, tmp_path)) == 1


@pytest.mark.parametrize("window", [5, 11])
def test_ssim_kernels_compile_for_cuda(window, nvrtc, tmp_path):
    """The four SSIM passes of one window size: one module, the tap loops unrolled."""
    kernels = ssim.make_ssim_kernels(window)
    assert len({k.module.name for k in kernels}) == 1
    assert len(_compile_to_ptx(kernels.rows.module, tmp_path)) == 1


@pytest.mark.parametrize("staged", [True, False], ids=["staged", "per-pixel"])
@pytest.mark.parametrize("num_channels,feature_geometry", [(3, True), (4, True), (4, False), (19, True), (19, False),
                                                           (40, False)])  # colour alone: one build
def test_rasterizer_compiles_for_cuda(num_channels, staged, feature_geometry, nvrtc, tmp_path):
    """Forward and backward (with the warp-lane sums and, staged, the shared-memory batches)
    for colour, colour + one feature, colour + the 16 semantic channels of the SLAM map, and
    more values than a warp has lanes (one sum per value); the backward with and without the
    features' gradients reaching the geometry."""
    _, forward, backward = rasterize.make_rasterize_kernels(num_channels, 16, staged, feature_geometry=feature_geometry)
    for kernel in (forward, backward):
        assert len(_compile_to_ptx(kernel.module, tmp_path / kernel.key)) == 1


@pytest.mark.parametrize("staged", [True, False], ids=["staged", "per-pixel"])
@pytest.mark.parametrize("scalar", [wp.float32, wp.float64], ids=["float32", "float64"])
def test_pose_backward_compiles_for_cuda(staged, scalar, nvrtc, tmp_path):
    """The pose-only backward (tracking's), with its per-thread sums and their lane sums."""
    kernel = rasterize.make_pose_backward_kernel(3, 16, staged, scalar)
    assert len(_compile_to_ptx(kernel.module, tmp_path)) == 1


@pytest.mark.parametrize("staged", [True, False], ids=["staged", "per-pixel"])
def test_float64_kernels_compile_for_cuda(staged, nvrtc, tmp_path):
    """The float64 build (kernels/precision.py) that gradcheck runs: double warp-lane sums,
    double atomics and shared-memory batches. Its projection, binning and element-wise kernels
    share one module; a rasterizer build's forward and backward share another."""
    from stamics_warp.render import precision_kernels

    shared = precision_kernels(wp.float64).project_gaussians.module
    assert len(_compile_to_ptx(shared, tmp_path / "shared")) == 1
    _, forward, backward = rasterize.make_rasterize_kernels(5, 16, staged, wp.float64)
    assert forward.module is backward.module
    assert len(_compile_to_ptx(forward.module, tmp_path / "rasterize")) == 1


# ------------------------------------------------------------------ registers (scripts/kernel_registers.py)
def test_blocks_per_sm_follows_the_register_file():
    from scripts_kernel_registers import blocks_per_sm

    # 64K registers an SM, 256-thread blocks, per-thread counts allocated in multiples of 8
    assert [blocks_per_sm(r) for r in (32, 64, 80, 81, 126, 128, 129, 155)] == [8, 4, 3, 2, 2, 2, 1, 1]


def test_cubin_reader_rejects_other_files():
    from scripts_kernel_registers import cubin_resources

    with pytest.raises(ValueError, match="ELF"):
        cubin_resources(b"not a cubin at all, just some bytes")


def test_colour_geometry_backward_keeps_two_blocks_per_sm(nvrtc, capsys):
    """The backward at the SLAM map's 16 channels with the features kept off the geometry
    (the default) needs fewer registers than with them, few enough for two blocks per SM."""
    from scripts_kernel_registers import main, rows

    table = {(r["kernel"], r["values"], r["features move geometry"]): r for r in rows([3, 19], ["staged"], CUDA_ARCH)}
    assert table["backward", 19, "no"]["registers"] < table["backward", 19, "yes"]["registers"]
    assert table["backward", 19, "no"]["blocks of 256 / SM"] >= 2
    assert all(0 < r["registers"] <= 255 for r in table.values())
    assert main(["--channels", "3", "--arch", str(CUDA_ARCH)]) == 0
    assert "| backward | 3 | staged |" in capsys.readouterr().out


def test_launch_bounds_hold_the_colour_only_kernels(nvrtc):
    """Each colour-only staged kernel with a launch bound (kernels/rasterize.py's *_BLOCKS_PER_SM)
    compiles to few enough registers for that many resident blocks per SM (the spills it may cost
    are in the table's frame bytes, reported, not bounded)."""
    from scripts_kernel_registers import rows

    bounds = {"forward": rasterize.FORWARD_BLOCKS_PER_SM, "backward": rasterize.BACKWARD_BLOCKS_PER_SM,
              "pose backward": rasterize.POSE_BACKWARD_BLOCKS_PER_SM}
    table = rows([3], ["staged"], CUDA_ARCH)
    assert {r["kernel"] for r in table} == set(bounds)
    for r in table:
        if bounds[r["kernel"]] > 0:
            assert r["blocks of 256 / SM"] >= bounds[r["kernel"]], r


_VEC64 = wp.types.vector(length=64, dtype=float)


@wp.kernel(module="unique", enable_backward=False)
def _dynamic_index(index: wp.array(dtype=int), out: wp.array(dtype=float)):
    tid = wp.tid()
    v = _VEC64()
    for i in range(64):
        v[i] = float(i) * out[i]
    out[tid] = v[index[tid]]  # a runtime index: the 64 floats live in the thread's stack frame


@wp.kernel(module="unique", enable_backward=False)
def _scale(out: wp.array(dtype=float)):
    tid = wp.tid()
    out[tid] = 2.0 * out[tid]


def test_frame_bytes_count_a_thread_local_array(nvrtc):
    """The reader's frame bytes: 64 floats indexed at run time need a 256-byte stack frame; a
    kernel of a few registers needs none."""
    from scripts_kernel_registers import kernel_resources

    assert kernel_resources(_dynamic_index, CUDA_ARCH)["frame bytes"] == 256
    plain = kernel_resources(_scale, CUDA_ARCH)
    assert plain["frame bytes"] == 0 and 0 < plain["registers"] <= 32
