"""Adam for the SLAM loops' parameters: one Warp kernel launch per tensor on CUDA.

torch's fused CUDA Adam (``fused=True``, ``capturable=True``: what a CUDA graph needs) launches
one multi-tensor kernel per parameter group, one 512-thread block per 65,536-element chunk: on
room0's mapping (about 1M Gaussians in five groups, each with its own learning rate) that is 16 to
60 blocks a launch on an H200's 132 SMs, and the four launches of a mapping iteration took
0.36 ms of its 3.6 (docs/benchmarks.md, 2026-12-25). ``WarpAdam`` runs the same update
(kernels/adam.py) as one launch per tensor over all of its elements, the step count on the
device (capturable). On the CPU torch's Adam stays: its loops use every core, Warp's CPU
launches one (``adam``).
"""
from __future__ import annotations

import torch
import warp as wp

from stamics_warp.kernels.adam import adam_step
from stamics_warp.render import warp_device


class WarpAdam(torch.optim.Optimizer):
    """Adam (torch.optim.Adam's update, no weight decay or AMSGrad) over float32 tensors.

    Capturable: the step counts are tensors on the parameters' device and no step reads the
    host, so a CUDA graph may capture ``step()``. A parameter without a gradient is left as it is,
    its step count too (as torch's Adam does). The state per parameter is torch's: ``step`` [1],
    ``exp_avg`` and ``exp_avg_sq`` shaped like the parameter (``graphs.clear_optimiser_state``
    zeroes them in place).

    Args:
        params: tensors, or groups ({"params": [...], "lr": ...}) as for torch.optim.Adam.
        lr: the default learning rate. betas: (b1, b2) in [0, 1). eps: added to the denominator.
    Raises:
        ValueError: on a parameter that is not a contiguous float32 leaf, or bad hyperparameters.
    """

    def __init__(self, params, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        if not lr >= 0.0:
            raise ValueError(f"WarpAdam lr must be >= 0, got {lr}")
        if not (0.0 <= betas[0] < 1.0 and 0.0 <= betas[1] < 1.0):
            raise ValueError(f"WarpAdam betas must be in [0, 1), got {betas}")
        if not eps >= 0.0:
            raise ValueError(f"WarpAdam eps must be >= 0, got {eps}")
        super().__init__(params, {"lr": lr, "betas": tuple(betas), "eps": eps})
        for group in self.param_groups:
            for p in group["params"]:
                if p.dtype != torch.float32 or not p.is_contiguous():
                    raise ValueError(f"WarpAdam needs contiguous float32 parameters, got {p.dtype} "
                                     f"{'contiguous' if p.is_contiguous() else 'non-contiguous'} {list(p.shape)}")

    @torch.no_grad()
    def step(self, closure=None):
        """One update of every parameter that has a gradient."""
        if closure is not None:
            raise ValueError("WarpAdam.step takes no closure")
        stepped, launches = [], []
        for group in self.param_groups:
            b1, b2 = group["betas"]
            for p in group["params"]:
                if p.grad is None or p.numel() == 0:
                    continue
                state = self.state[p]
                if not state:
                    state["step"] = torch.zeros(1, dtype=torch.float32, device=p.device)
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.contiguous_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.contiguous_format)
                stepped.append(state["step"])
                grad = p.grad if p.grad.is_contiguous() else p.grad.contiguous()
                launches.append((p, grad, state, float(group["lr"]), float(b1), float(b2), float(group["eps"])))
        if not launches:
            return None
        torch._foreach_add_(stepped, 1.0)  # one launch for every count
        with wp.ScopedDevice(warp_device(launches[0][0].device)):
            for p, grad, state, lr, b1, b2, eps in launches:
                wp.launch(adam_step, dim=p.numel(),
                          inputs=[wp.from_torch(p.view(-1), requires_grad=False), wp.from_torch(grad.view(-1), requires_grad=False),
                                  wp.from_torch(state["exp_avg"].view(-1), requires_grad=False),
                                  wp.from_torch(state["exp_avg_sq"].view(-1), requires_grad=False),
                                  wp.from_torch(state["step"]), lr, b1, b2, eps])
        return None


def adam(groups: list[dict], eps: float, device: torch.device) -> torch.optim.Optimizer:
    """The loops' Adam over ``groups`` ({"params": [tensor], "lr": float}): WarpAdam on CUDA,
    torch.optim.Adam on the CPU (the same update; see the module docstring)."""
    if torch.device(device).type == "cuda":
        return WarpAdam(groups, eps=eps)
    return torch.optim.Adam(groups, eps=eps)
