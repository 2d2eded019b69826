"""WarpAdam (stamics_warp/optim.py, kernels/adam.py) against torch.optim.Adam, its reference."""
from __future__ import annotations

import pytest
import torch
import warp as wp

from stamics_warp.graphs import StepGraph, clear_optimiser_state
from stamics_warp.optim import WarpAdam, adam

CUDA = not torch.cuda.is_available() or not wp.is_cuda_available()
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(CUDA, reason="no CUDA device"))]


def tensors(device: str, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shapes = [(50, 3), (50,), (7, 16)]
    return [torch.randn(s, generator=g).to(device).requires_grad_(True) for s in shapes]


def groups(params: list[torch.Tensor]) -> list[dict]:
    return [{"params": [params[0]], "lr": 0.01}, {"params": [params[1]], "lr": 0.003},
            {"params": [params[2]], "lr": 0.05}]


def run(opt: torch.optim.Optimizer, params: list[torch.Tensor], steps: int, seed: int = 1, skip_last: bool = False):
    """``steps`` updates with gradients drawn from ``seed`` (the last tensor's left out at odd steps
    when ``skip_last``: a parameter without a gradient must keep its value and step count)."""
    g = torch.Generator().manual_seed(seed)
    for k in range(steps):
        opt.zero_grad(set_to_none=True)
        for i, p in enumerate(params):
            grad = torch.randn(p.shape, generator=g).to(p.device, p.dtype)
            if not (skip_last and i == len(params) - 1 and k % 2 == 1):
                p.grad = grad
        opt.step()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("skip_last", [False, True])
def test_updates_match_torch_adam(device, skip_last):
    ours, ref = tensors(device), [t.detach().cpu().double().requires_grad_(True) for t in tensors(device)]
    run(WarpAdam(groups(ours), eps=1e-15), ours, 6, skip_last=skip_last)
    run(torch.optim.Adam(groups(ref), eps=1e-15), ref, 6, skip_last=skip_last)
    for a, b in zip(ours, ref):
        # float32 against float64: a few float32 roundings per step of a value near 1
        torch.testing.assert_close(a.detach().cpu().double(), b.detach(), rtol=1e-5, atol=1e-6)
    assert not torch.equal(ours[0].detach().cpu(), tensors("cpu")[0].detach())  # it moved


@pytest.mark.parametrize("device", DEVICES)
def test_step_counts_and_cleared_state(device):
    params = tensors(device)
    opt = WarpAdam(groups(params), eps=1e-15)
    run(opt, params, 3, skip_last=True)
    counts = [opt.state[p]["step"].item() for p in params]
    assert counts == [3.0, 3.0, 2.0]  # the last one had no gradient at the second step
    # cleared in place, the next steps are a fresh optimiser's
    clear_optimiser_state(opt)
    start = [p.detach().clone() for p in params]
    run(opt, params, 2, seed=5)
    fresh = [s.clone().requires_grad_(True) for s in start]
    run(WarpAdam(groups(fresh), eps=1e-15), fresh, 2, seed=5)
    for a, b in zip(params, fresh):
        assert torch.equal(a.detach(), b.detach())


@pytest.mark.skipif(CUDA, reason="no CUDA device")
def test_captured_steps_replay_the_eager_updates():
    params, eager = tensors("cuda"), tensors("cuda")
    opts = [WarpAdam(groups(params), eps=1e-15), WarpAdam(groups(eager), eps=1e-15)]
    grads = [torch.randn(p.shape, device="cuda") for p in params]

    def step(first: bool) -> None:
        opts[0].zero_grad(set_to_none=False)
        for p, g in zip(params, grads):
            p.grad.copy_(g) if p.grad is not None else setattr(p, "grad", g.clone())
        opts[0].step()

    graph = StepGraph(step, torch.device("cuda"))
    for _ in range(5):
        graph()
        for p, g in zip(eager, grads):
            p.grad = g.clone()
        opts[1].step()
    graph.close()
    assert graph.replays == 4  # the first call eager, the second captures and replays
    for a, b in zip(params, eager):
        assert torch.equal(a.detach(), b.detach())


def test_bad_parameters_raise_clear_errors():
    with pytest.raises(ValueError, match="float32"):
        WarpAdam([torch.zeros(3, dtype=torch.float64, requires_grad=True)])
    with pytest.raises(ValueError, match="contiguous"):
        WarpAdam([torch.zeros(4, 3).t().requires_grad_(True)])
    with pytest.raises(ValueError, match="betas"):
        WarpAdam([torch.zeros(3, requires_grad=True)], betas=(1.0, 0.999))
    with pytest.raises(ValueError, match="lr"):
        WarpAdam([torch.zeros(3, requires_grad=True)], lr=-1.0)
    with pytest.raises(ValueError, match="closure"):
        WarpAdam([torch.zeros(3, requires_grad=True)]).step(lambda: 0.0)


def test_the_loops_adam_is_torchs_on_the_cpu():
    p = torch.zeros(3, requires_grad=True)
    opt = adam([{"params": [p], "lr": 0.1}], 1e-15, torch.device("cpu"))
    assert type(opt) is torch.optim.Adam
    assert opt.param_groups[0]["eps"] == 1e-15
