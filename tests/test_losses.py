"""The fused SSIM loss against the PyTorch SSIM of eval/image.py and finite differences."""
from __future__ import annotations

import pytest
import torch
import warp as wp

from stamics_warp.eval.image import ssim
from stamics_warp.losses import fused_ssim

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available() or not wp.is_cuda_available(), reason="no CUDA device"))]


def image_pair(seed: int, h: int = 23, w: int = 31, c: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    ref = torch.rand(h, w, c, generator=g)
    img = (ref + 0.2 * torch.randn(h, w, c, generator=g)).clamp(0, 1)  # related, as a render is to its frame
    return img, ref


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed", [0, 1])
def test_value_and_gradient_match_reference(device, seed):
    img, ref = (t.to(device) for t in image_pair(seed))
    a = img.clone().requires_grad_(True)
    value = fused_ssim(a, ref)
    (2.0 * value).backward()
    b = img.double().clone().requires_grad_(True)
    expected = ssim(b, ref.double())
    (2.0 * expected).backward()
    assert abs(value.item() - expected.item()) < 1e-5
    assert torch.allclose(a.grad.double(), b.grad, atol=1e-6 * b.grad.abs().max().item() + 1e-9, rtol=1e-3)


def test_gradient_matches_finite_differences():
    img, ref = image_pair(2, h=15, w=17, c=2)
    x = img.clone().requires_grad_(True)
    fused_ssim(x, ref, window=5).backward()
    g = torch.Generator().manual_seed(0)
    for _ in range(12):
        idx = tuple(int(torch.randint(0, n, (1,), generator=g)) for n in img.shape)
        eps = 1e-3
        up, down = img.clone(), img.clone()
        up[idx] += eps
        down[idx] -= eps
        fd = (fused_ssim(up, ref, window=5) - fused_ssim(down, ref, window=5)).item() / (2 * eps)
        assert abs(fd - x.grad[idx].item()) < 2e-3 * x.grad.abs().max().item() + 1e-5, idx


def test_identical_images_score_one():
    _, ref = image_pair(3)
    assert abs(fused_ssim(ref, ref).item() - 1.0) < 1e-6


@pytest.mark.parametrize("img, ref, message", [
    (torch.rand(20, 20, 3), torch.rand(20, 21, 3), "one shape"),
    (torch.rand(20, 20), torch.rand(20, 20), "one shape"),
    (torch.rand(8, 20, 3), torch.rand(8, 20, 3), "at least 11x11"),
    (torch.rand(20, 20, 3).double(), torch.rand(20, 20, 3).double(), "float32"),
])
def test_bad_input_raises_value_error(img, ref, message):
    with pytest.raises(ValueError, match=message):
        fused_ssim(img, ref)


# ------------------------------------------------------------------------------ per-pixel L1 losses
def pixel_loss_inputs(seed: int, device: str, h: int = 13, w: int = 17):
    """(generator, float32 leaves [colour, depth, silhouette] on ``device``, their float64 CPU
    copies, observed rgb, observed depth) for the per-pixel L1 losses. A few silhouettes sit below
    the 1e-3 floor, where the depth term gives the silhouette no gradient."""
    g = torch.Generator().manual_seed(seed)
    color, depth = torch.rand(h, w, 3, generator=g), torch.rand(h, w, generator=g) * 2
    sil = torch.rand(h, w, generator=g)
    sil[0, :4] = 1e-4
    rgb, depth_obs = torch.rand(h, w, 3, generator=g), torch.rand(h, w, generator=g) * 2
    leaves = [t.to(device).requires_grad_(True) for t in (color, depth, sil)]
    refs = [t.detach().clone().double().requires_grad_(True) for t in (color, depth, sil)]
    return g, leaves, refs, rgb, depth_obs


def assert_grads_match(leaves, refs, atol_fraction: float) -> None:
    for got, want in zip(leaves, refs):
        assert torch.allclose(got.grad.double().cpu(), want.grad, rtol=1e-4,
                              atol=atol_fraction * want.grad.abs().max().item())


# ------------------------------------------------------------------------------ tracking loss
@pytest.mark.parametrize("device", DEVICES)
def test_fused_tracking_loss_matches_definition(device):
    from stamics_warp.losses import fused_tracking_loss

    g, leaves, refs, rgb, depth_obs = pixel_loss_inputs(0, device)
    mask = (torch.rand(*depth_obs.shape, generator=g) > 0.3).double()
    # per-pixel depth weights that vary (as with depth_noise_exponent), colour weights constant
    weights = torch.stack([mask * (0.5 + torch.rand(*depth_obs.shape, generator=g).double()), mask * 0.7], dim=-1)
    fused = fused_tracking_loss(*leaves, rgb.to(device), depth_obs.to(device), weights.float().to(device))
    s = refs[2].clamp_min(1e-3)  # the definition, in float64 autograd
    expected = (weights[..., 0] * (refs[1] / s - depth_obs).abs()
                + weights[..., 1] * (refs[0] / s[..., None] - rgb).abs().sum(-1)).sum()
    (3.0 * fused).backward()
    (3.0 * expected).backward()
    assert abs(fused.item() - expected.item()) < 1e-4 * abs(expected.item())
    assert_grads_match(leaves, refs, atol_fraction=1e-5)


def test_fused_tracking_loss_rejects_bad_shapes():
    from stamics_warp.losses import fused_tracking_loss

    z = torch.zeros(4, 5)
    w = torch.zeros(4, 5, 2)
    with pytest.raises(ValueError, match="color"):
        fused_tracking_loss(torch.zeros(4, 5, 4), z, z, torch.zeros(4, 5, 3), z, w)
    with pytest.raises(ValueError, match="weights"):
        fused_tracking_loss(torch.zeros(4, 5, 3), z, z, torch.zeros(4, 5, 3), z, z)
    with pytest.raises(ValueError, match="float32"):
        fused_tracking_loss(torch.zeros(4, 5, 3).double(), z, z, torch.zeros(4, 5, 3), z, w)


# ------------------------------------------------------------------------------ mapping loss
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("no_depth", [False, True])
def test_fused_mapping_l1_matches_definition(device, no_depth):
    from stamics_warp.losses import fused_mapping_l1

    _, leaves, refs, rgb, depth_obs = pixel_loss_inputs(1, device)
    depth_obs[3:6] = 0.0  # no depth: only the colour term sees these pixels
    if no_depth:
        depth_obs.zero_()
    wd, wc, ws = 1.0, 0.4, 0.8
    fused = fused_mapping_l1(*leaves, rgb.to(device), depth_obs.to(device), wd, wc, ws)
    valid = depth_obs > 0  # the definition, in float64 autograd
    n = max(int(valid.sum()), 1)
    s = refs[2].clamp_min(1e-3)
    expected = (wd * ((refs[1] / s - depth_obs).abs() * valid).sum() / n + wc * (refs[0] - rgb).abs().mean()
                + ws * ((1 - refs[2]) * valid).sum() / n)
    (2.0 * fused).backward()
    (2.0 * expected).backward()
    assert abs(fused.item() - expected.item()) < 1e-5 * abs(expected.item())
    assert_grads_match(leaves, refs, atol_fraction=1e-6)


def test_fused_mapping_l1_rejects_bad_input():
    from stamics_warp.losses import fused_mapping_l1

    z = torch.zeros(4, 5)
    with pytest.raises(ValueError, match="rgb"):
        fused_mapping_l1(torch.zeros(4, 5, 3), z, z, torch.zeros(4, 6, 3), z, 1.0, 0.5, 1.0)
    with pytest.raises(ValueError, match="float32"):
        fused_mapping_l1(torch.zeros(4, 5, 3), z.double(), z, torch.zeros(4, 5, 3), z, 1.0, 0.5, 1.0)


# ------------------------------------------------------------------------- semantic L1
def semantic_inputs(device: str, h: int = 9, w: int = 11, c: int = 16):
    """A render's channels and silhouette, target ids (some without a target, one past the
    table), an id -> row table and the codes."""
    g = torch.Generator().manual_seed(3)
    features = torch.randn(h, w, c, generator=g)
    silhouette = torch.rand(h, w, generator=g)
    ids = torch.randint(0, 5, (h, w), generator=g)
    ids[0, 0] = 300  # beyond the table: no target
    lut = torch.tensor([0, 3, 1, 2, 4, 0, 0, 0])
    table = torch.randn(6, c, generator=g)
    return [t.to(device) for t in (features, silhouette, ids, lut, table)]


@pytest.mark.parametrize("device", DEVICES)
def test_fused_semantic_l1_matches_semantic_l1(device):
    from stamics_warp.losses import fused_semantic_l1, semantic_l1

    features, silhouette, ids, lut, table = semantic_inputs(device)
    leaf = features.clone().requires_grad_(True)
    ref_leaf = features.clone().requires_grad_(True)
    total, count = fused_semantic_l1(leaf, silhouette, ids, lut, table, 0.3)
    known = torch.where(ids < lut.numel(), ids, torch.zeros_like(ids))
    ref_total, ref_count = semantic_l1(ref_leaf, silhouette, table[lut[known]], known > 0, 0.3)
    (2.5 * total).backward()
    (2.5 * ref_total).backward()
    torch.testing.assert_close(total, ref_total, rtol=1e-6, atol=1e-5)
    assert float(count) == float(ref_count) > 0
    torch.testing.assert_close(leaf.grad, ref_leaf.grad, rtol=0, atol=1e-7)
    assert leaf.grad[0, 0].abs().sum() == 0  # the pixel past the table has no target


def test_fused_semantic_l1_gradient_matches_finite_differences():
    from stamics_warp.losses import fused_semantic_l1

    features, silhouette, ids, lut, table = semantic_inputs("cpu", 4, 5, 3)
    x = features.double().requires_grad_(True)

    def f(v):  # the kernels run in float32: central differences with a step that L1's kinks stay clear of
        return fused_semantic_l1(v.float(), silhouette, ids, lut, table, 0.3)[0].double()

    f(x).backward()
    step = 1e-3
    numeric = torch.zeros_like(x)
    for i in range(x.numel()):
        e = torch.zeros_like(x).view(-1)
        e[i] = step
        numeric.view(-1)[i] = (f(x.detach() + e.view_as(x)) - f(x.detach() - e.view_as(x))) / (2 * step)
    torch.testing.assert_close(x.grad, numeric, rtol=1e-3, atol=1e-3)


def test_fused_semantic_l1_rejects_bad_input():
    from stamics_warp.losses import fused_semantic_l1

    features, silhouette, ids, lut, table = semantic_inputs("cpu")
    with pytest.raises(ValueError, match="ids"):
        fused_semantic_l1(features, silhouette, ids.int(), lut, table, 0.3)
    with pytest.raises(ValueError, match="silhouette"):
        fused_semantic_l1(features, silhouette[1:], ids, lut, table, 0.3)
    with pytest.raises(ValueError, match="table"):
        fused_semantic_l1(features, silhouette, ids, lut, table[:, :4], 0.3)
    with pytest.raises(ValueError, match="features"):
        fused_semantic_l1(features.double(), silhouette, ids, lut, table, 0.3)


@pytest.mark.parametrize("device", DEVICES)
def test_clamp_inside_the_kernels_equals_torchs_clamp_bit_for_bit(device):
    """fused_ssim(img, ref, clamp=True) is fused_ssim(img.clamp(0, 1), ref), value and gradient,
    with pixels below 0, above 1 and exactly on both bounds (whose gradient torch's clamp keeps)."""
    img, ref = (t.to(device) for t in image_pair(4))
    img = img * 1.4 - 0.2  # about a quarter of the pixels outside [0, 1]
    img.view(-1)[:40:4] = 0.0
    img.view(-1)[1:40:4] = 1.0
    assert (img < 0).any() and (img > 1).any()
    a = img.clone().requires_grad_(True)
    value = fused_ssim(a, ref, clamp=True)
    (-0.7 * value).backward()  # a weight, as mapping_loss's, reaches the kernel on the device
    b = img.clone().requires_grad_(True)
    expected = fused_ssim(b.clamp(0, 1), ref)
    (-0.7 * expected).backward()
    assert torch.equal(value, expected)
    assert torch.equal(a.grad, b.grad)
    assert (a.grad[(img < 0) | (img > 1)] == 0).all() and (a.grad[img == 0.0] != 0).any()
