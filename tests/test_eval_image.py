"""PSNR, SSIM, MS-SSIM and depth L1: analytic values and independent implementations."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stamics_warp.eval import MS_SSIM_WEIGHTS, MaskMode, depth_l1, ms_ssim, psnr, ssim
from stamics_warp.eval.image import SSIM_K1, SSIM_K2


def smooth_image(seed: int, h: int, w: int, c: int = 3) -> torch.Tensor:
    """A [H, W, C] float64 image in [0, 1] with structure at several scales."""
    g = torch.Generator().manual_seed(seed)
    img = torch.zeros(c, h, w, dtype=torch.float64)
    for size in (4, 16, 64):
        coarse = torch.rand(1, c, max(h // size, 2), max(w // size, 2), generator=g, dtype=torch.float64)
        img += torch.nn.functional.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)[0]
    img = (img - img.min()) / (img.max() - img.min())
    return img.permute(1, 2, 0).contiguous()


def noisy(img: torch.Tensor, sigma: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (img + sigma * torch.randn(img.shape, generator=g, dtype=img.dtype)).clamp(0, 1)


# ----------------------------------------------------------------------------------------------- PSNR


def test_psnr_known_values() -> None:
    ref = smooth_image(0, 32, 40) * 0.8
    assert psnr(ref, ref).item() == math.inf
    assert psnr(ref + 0.1, ref).item() == pytest.approx(20.0, abs=1e-9)  # MSE = 0.01
    signs = torch.where(torch.rand(ref.shape, generator=torch.Generator().manual_seed(1)) < 0.5, -1.0, 1.0).double()
    assert psnr(ref + 0.05 * signs, ref).item() == pytest.approx(-10 * math.log10(0.05**2), abs=1e-9)
    assert psnr(255 * (ref + 0.1), 255 * ref, max_val=255.0).item() == pytest.approx(20.0, abs=1e-9)


def test_psnr_masks_and_layouts() -> None:
    ref = smooth_image(2, 24, 30)
    img = noisy(ref, 0.05, 3)
    mask = torch.zeros(24, 30, dtype=torch.bool)
    mask[4:20, 5:17] = True
    # VALID_ONLY: the PSNR of the selected pixels alone
    sel_mse = ((img - ref)[mask] ** 2).mean().item()
    assert psnr(img, ref, mask=mask).item() == pytest.approx(10 * math.log10(1 / sel_mse), rel=1e-12)
    # ZERO_FILL (SplaTAM): images multiplied by the mask, MSE over all pixels
    m3 = mask[..., None].double()
    zero = psnr(img, ref, mask=mask, mask_mode=MaskMode.ZERO_FILL).item()
    assert zero == pytest.approx(psnr(img * m3, ref * m3).item(), rel=1e-12)
    assert zero - psnr(img, ref, mask=mask).item() == pytest.approx(10 * math.log10(mask.numel() / mask.sum().item()), rel=1e-9)
    # batched layout gives one value per image, equal to the unbatched ones
    other = noisy(ref, 0.2, 4)
    batch = torch.stack([img, other]).permute(0, 3, 1, 2)
    refs = torch.stack([ref, ref]).permute(0, 3, 1, 2)
    out = psnr(batch, refs, mask=torch.stack([mask, mask]))
    assert out.shape == (2,)
    assert out[0].item() == pytest.approx(psnr(img, ref, mask=mask).item(), rel=1e-12)
    assert out[1].item() == pytest.approx(psnr(other, ref, mask=mask).item(), rel=1e-12)


def test_psnr_errors() -> None:
    ref = smooth_image(0, 16, 16)
    with pytest.raises(ValueError, match="same shape"):
        psnr(ref[:8], ref)
    bad = ref.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="img contains 1 non-finite"):
        psnr(bad, ref)
    with pytest.raises(ValueError, match="ref contains 1 non-finite"):
        psnr(ref, bad)
    with pytest.raises(ValueError, match="floating-point"):
        psnr((ref * 255).to(torch.uint8), (ref * 255).to(torch.uint8))
    with pytest.raises(ValueError, match=r"\[H, W, C\]"):
        psnr(ref.permute(2, 0, 1), ref.permute(2, 0, 1))
    with pytest.raises(ValueError, match="no valid pixels"):
        psnr(ref, ref, mask=torch.zeros(16, 16, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask must have shape"):
        psnr(ref, ref, mask=torch.ones(8, 16, dtype=torch.bool))


# ----------------------------------------------------------------------------------------------- SSIM


def test_ssim_identical_and_constant_images() -> None:
    img = smooth_image(5, 40, 48)
    assert ssim(img, img).item() == pytest.approx(1.0, abs=1e-12)
    # constant images a, b: variances vanish, so SSIM = (2ab + C1) / (a^2 + b^2 + C1) exactly
    a, b = 0.3, 0.7
    c1 = (SSIM_K1 * 1.0) ** 2
    expected = (2 * a * b + c1) / (a * a + b * b + c1)
    full = lambda v: torch.full((20, 20, 3), v, dtype=torch.float64)  # noqa: E731
    assert ssim(full(a), full(b)).item() == pytest.approx(expected, rel=1e-12)
    # a brightness shift keeps structure (cs = 1) but lowers the luminance term
    assert 0.0 < ssim(img * 0.5, img * 0.5 + 0.2).item() < 1.0


@pytest.mark.parametrize("channels", [1, 3])
def test_ssim_matches_skimage(channels: int) -> None:
    metrics = pytest.importorskip("skimage.metrics")
    ref = smooth_image(7, 45, 61, channels)
    for sigma_noise, seed in ((0.02, 1), (0.1, 2), (0.3, 3)):
        img = noisy(ref, sigma_noise, seed)
        expected = metrics.structural_similarity(
            img.numpy(), ref.numpy(), channel_axis=-1, data_range=1.0,
            gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
        )
        assert ssim(img, ref).item() == pytest.approx(expected, abs=1e-10)
    # float32 inputs agree to float32 accuracy
    img = noisy(ref, 0.1, 2)
    expected = metrics.structural_similarity(
        img.numpy(), ref.numpy(), channel_axis=-1, data_range=1.0,
        gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
    )
    assert ssim(img.float(), ref.float()).item() == pytest.approx(expected, abs=1e-5)


def test_ssim_batched_and_ordering() -> None:
    ref = smooth_image(8, 32, 32)
    imgs = [noisy(ref, s, i) for i, s in enumerate((0.01, 0.05, 0.2))]
    values = [ssim(x, ref).item() for x in imgs]
    assert values[0] > values[1] > values[2]
    batch = ssim(torch.stack(imgs).permute(0, 3, 1, 2), ref.permute(2, 0, 1).expand(3, -1, -1, -1))
    np.testing.assert_allclose(batch.numpy(), values, rtol=1e-12)
    with pytest.raises(ValueError, match="at least 11x11"):
        ssim(ref[:8], ref[:8])
    with pytest.raises(ValueError, match="odd"):
        ssim(ref, ref, window=10)


# -------------------------------------------------------------------------------------------- MS-SSIM


def test_ms_ssim_identical_constant_and_ordering() -> None:
    img = smooth_image(9, 176, 192)
    assert ms_ssim(img, img).item() == pytest.approx(1.0, abs=1e-12)
    # constant images (sides divisible by 16, so every scale stays constant): cs = 1 at every
    # scale and MS-SSIM = l^w_M with l the luminance term
    a, b = 0.4, 0.6
    c1 = (SSIM_K1 * 1.0) ** 2
    lum = (2 * a * b + c1) / (a * a + b * b + c1)
    full = lambda v: torch.full((176, 192, 3), v, dtype=torch.float64)  # noqa: E731
    assert ms_ssim(full(a), full(b)).item() == pytest.approx(lum ** MS_SSIM_WEIGHTS[-1], rel=1e-12)
    values = [ms_ssim(noisy(img, s, 1), img).item() for s in (0.01, 0.05, 0.2)]
    assert values[0] > values[1] > values[2]
    # odd sizes work (zero-padded pooling) and stay below 1 for noisy input
    odd = smooth_image(10, 171, 185)
    assert 0.0 < ms_ssim(noisy(odd, 0.05, 2), odd).item() < 1.0
    with pytest.raises(ValueError, match="larger than 160"):
        ms_ssim(img[:160], img[:160])


def reference_ms_ssim(x: np.ndarray, y: np.ndarray) -> float:
    """MS-SSIM written independently with scipy: [H, W, C] float64 images in [0, 1]."""
    from scipy.ndimage import gaussian_filter

    c1, c2, r = (SSIM_K1) ** 2, (SSIM_K2) ** 2, 5  # 11-tap window = radius 5 at sigma 1.5

    def blur(a: np.ndarray) -> np.ndarray:
        return gaussian_filter(a, sigma=1.5, truncate=3.5, mode="reflect")[r:-r, r:-r]

    def halve(a: np.ndarray) -> np.ndarray:
        a = np.pad(a, ((a.shape[0] % 2, 0), (a.shape[1] % 2, 0)))  # one leading zero on odd sides
        return a.reshape(a.shape[0] // 2, 2, a.shape[1] // 2, 2).mean(axis=(1, 3))

    per_channel = []
    for ch in range(x.shape[2]):
        a, b, value = x[..., ch], y[..., ch], 1.0
        for level, weight in enumerate(MS_SSIM_WEIGHTS):
            ma, mb = blur(a), blur(b)
            va, vb, cov = blur(a * a) - ma**2, blur(b * b) - mb**2, blur(a * b) - ma * mb
            cs = (2 * cov + c2) / (va + vb + c2)
            if level < len(MS_SSIM_WEIGHTS) - 1:
                value *= max(cs.mean(), 0.0) ** weight
                a, b = halve(a), halve(b)
            else:
                lum = (2 * ma * mb + c1) / (ma**2 + mb**2 + c1)
                value *= max((lum * cs).mean(), 0.0) ** weight
        per_channel.append(value)
    return float(np.mean(per_channel))


@pytest.mark.parametrize("shape", [(176, 208), (171, 185)])
def test_ms_ssim_matches_independent_scipy_version(shape: tuple[int, int]) -> None:
    ref = smooth_image(13, *shape)
    for sigma_noise, seed in ((0.03, 1), (0.2, 2)):
        img = noisy(ref, sigma_noise, seed)
        assert ms_ssim(img, ref).item() == pytest.approx(reference_ms_ssim(img.numpy(), ref.numpy()), abs=1e-12)


def test_ms_ssim_scales_agree_with_torchmetrics() -> None:
    # torchmetrics averages channels before the product across scales and keeps reflect-padded
    # borders in the coarsest-scale SSIM, so its MS-SSIM differs from pytorch_msssim's (ours) by
    # ~1e-4. On one channel, our four contrast-structure terms times torchmetrics' own coarsest
    # SSIM must reproduce its MS-SSIM, which checks our per-scale terms and pooling.
    tm = pytest.importorskip("torchmetrics.functional.image")
    from stamics_warp.eval.image import _ssim_cs, gaussian_window

    ref = smooth_image(11, 176, 208, 1)
    g = gaussian_window(11, 1.5)
    for sigma_noise, seed in ((0.03, 1), (0.15, 2)):
        img = noisy(ref, sigma_noise, seed)
        x, y = img.permute(2, 0, 1)[None], ref.permute(2, 0, 1)[None]
        expected = tm.multiscale_structural_similarity_index_measure(x, y, data_range=1.0).item()
        value = 1.0
        for weight in MS_SSIM_WEIGHTS[:-1]:
            value *= max(_ssim_cs(x, y, g, 1.0)[1].item(), 0.0) ** weight
            x, y = torch.nn.functional.avg_pool2d(x, 2), torch.nn.functional.avg_pool2d(y, 2)
        value *= max(tm.structural_similarity_index_measure(x, y, data_range=1.0).item(), 0.0) ** MS_SSIM_WEIGHTS[-1]
        assert value == pytest.approx(expected, abs=1e-8)
        assert abs(ms_ssim(img, ref).item() - expected) < 1e-3


def test_ms_ssim_single_scale_is_ssim() -> None:
    ref = smooth_image(12, 40, 40)
    img = noisy(ref, 0.1, 3)
    assert ms_ssim(img, ref, weights=(1.0,)).item() == pytest.approx(ssim(img, ref).item(), rel=1e-12)


# -------------------------------------------------------------------------------------------- depth L1


def test_depth_l1_known_values() -> None:
    ref = torch.full((10, 12), 2.0, dtype=torch.float64)
    ref[:3] = 0.0  # missing depth
    ref[5, 5] = float("nan")  # missing depth marked NaN
    depth = torch.full((10, 12), 2.01, dtype=torch.float64)
    depth[:3] = 7.0  # ignored: no observed depth there
    assert depth_l1(depth, ref).item() == pytest.approx(0.01, rel=1e-9)
    mask = torch.zeros(10, 12, dtype=torch.bool)
    mask[6:] = True
    depth[6:] = 1.9
    assert depth_l1(depth, ref, mask=mask).item() == pytest.approx(0.1, rel=1e-9)
    # batched [B, 1, H, W]
    out = depth_l1(torch.stack([depth, depth + 0.05])[:, None], torch.stack([ref, ref])[:, None])
    valid = torch.isfinite(ref) & (ref > 0)
    expected0 = (depth - ref)[valid].abs().mean().item()
    np.testing.assert_allclose(out.numpy(), [expected0, (depth + 0.05 - ref)[valid].abs().mean().item()], rtol=1e-12)


def test_depth_l1_errors() -> None:
    ref = torch.ones(6, 6)
    with pytest.raises(ValueError, match="depth contains 1 non-finite"):
        bad = ref.clone()
        bad[0, 0] = float("inf")
        depth_l1(bad, ref)
    with pytest.raises(ValueError, match="ref must have shape"):
        depth_l1(ref, torch.ones(6, 5))
    with pytest.raises(ValueError, match="no valid"):
        depth_l1(ref, torch.zeros(6, 6))
    with pytest.raises(ValueError, match="inside mask"):
        nan_ref = ref.clone()
        nan_ref[1, 1] = float("nan")
        depth_l1(ref, nan_ref, mask=torch.ones(6, 6, dtype=torch.bool))
