import torch
import torch.nn as nn
import torch.nn.functional as F


class FasterSoftArgmin(nn.Module):
    """Soft-argmin over the cost of one head; the softmax runs inside."""

    def __init__(self, max_disp, alpha=1.0):
        super().__init__()
        self.alpha = alpha
        ramp = torch.arange(max_disp, dtype=torch.float32).view(1, max_disp, 1, 1)
        self.register_buffer("disp_sample", ramp, persistent=False)

    def forward(self, cost_volume):
        prob = F.softmax(cost_volume * self.alpha, dim=1)
        return (prob * self.disp_sample.to(prob.dtype)).sum(1)


class PSMDispProcessor(nn.Module):
    def __init__(self, max_disp=192):
        super().__init__()
        self.disp_processor = FasterSoftArgmin(max_disp)

    def forward(self, inputs):
        return [self.disp_processor(inputs[k]) for k in ("cost1", "cost2", "cost3")]
