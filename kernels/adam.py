"""Adam's update of one float32 tensor, element-wise (torch.optim.Adam's definition, no weight
decay, no AMSGrad), the step count read on the device so that a captured graph replays it:
    m = b1 m + (1 - b1) g,  v = b2 v + (1 - b2) g^2
    p = p - lr / (1 - b1^t) m / (sqrt(v) / sqrt(1 - b2^t) + eps)
with t the step count after this step's increment (stamics_warp.optim.WarpAdam adds it).
"""
import warp as wp


@wp.kernel
def adam_step(
    param: wp.array(dtype=float),  # [n] flattened
    grad: wp.array(dtype=float),  # [n]
    exp_avg: wp.array(dtype=float),  # [n] m
    exp_avg_sq: wp.array(dtype=float),  # [n] v
    step: wp.array(dtype=float),  # [1] t
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
):
    i = wp.tid()
    g = grad[i]
    m = beta1 * exp_avg[i] + (1.0 - beta1) * g
    v = beta2 * exp_avg_sq[i] + (1.0 - beta2) * g * g
    exp_avg[i] = m
    exp_avg_sq[i] = v
    t = step[0]
    step_size = lr / (1.0 - wp.pow(beta1, t))
    denom = wp.sqrt(v) / wp.sqrt(1.0 - wp.pow(beta2, t)) + eps
    param[i] = param[i] - step_size * m / denom
