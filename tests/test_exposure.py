"""Per-frame affine exposure (stamics_warp.exposure): the model, its inverse, its errors."""
from __future__ import annotations

import math

import pytest
import torch

from stamics_warp.exposure import expose, identity_exposure, to_map_exposure


def test_identity_changes_nothing():
    color, sil = torch.rand(5, 7, 3), torch.rand(5, 7)
    assert torch.equal(expose(color, sil, identity_exposure()), color)
    assert torch.equal(to_map_exposure(color, identity_exposure()), color)


def test_expose_is_gain_and_coverage_scaled_bias():
    color, sil = torch.rand(5, 7, 3), torch.rand(5, 7)
    e = torch.tensor([math.log(1.5), -0.1])
    torch.testing.assert_close(expose(color, sil, e), 1.5 * color - 0.1 * sil.unsqueeze(-1))
    # uncovered pixels stay black, as in the render
    assert torch.all(expose(torch.zeros(5, 7, 3), torch.zeros(5, 7), e) == 0)


def test_to_map_exposure_inverts_expose_where_covered():
    color = torch.rand(5, 7, 3)
    e = torch.tensor([-0.3, 0.05])
    seen = expose(color, torch.ones(5, 7), e)
    torch.testing.assert_close(to_map_exposure(seen, e), color)


def test_expose_gradcheck():
    color = torch.rand(3, 4, 3, dtype=torch.float64, requires_grad=True)
    sil = torch.rand(3, 4, dtype=torch.float64, requires_grad=True)
    e = torch.tensor([0.2, -0.05], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(expose, (color, sil, e))


@pytest.mark.parametrize("shape", [(3,), (1, 2), ()])
def test_bad_exposure_shape(shape):
    with pytest.raises(ValueError, match="exposure must have shape"):
        expose(torch.rand(2, 2, 3), torch.rand(2, 2), torch.zeros(shape))
    with pytest.raises(ValueError, match="exposure must have shape"):
        to_map_exposure(torch.rand(2, 2, 3), torch.zeros(shape))


def test_mismatched_render_shapes():
    with pytest.raises(ValueError, match="must match"):
        expose(torch.rand(2, 2, 3), torch.rand(2, 3), identity_exposure())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    color, sil, e = torch.rand(5, 7, 3), torch.rand(5, 7), torch.tensor([0.1, 0.02])
    torch.testing.assert_close(expose(color.cuda(), sil.cuda(), e.cuda()).cpu(), expose(color, sil, e))
