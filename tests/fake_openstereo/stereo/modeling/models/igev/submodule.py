import torch
import torch.nn as nn  # noqa: F401  (igev_stereo takes it through `import *`)
import torch.nn.functional as F


def disparity_regression(x, maxdisp):
    disp_values = torch.arange(0, maxdisp, dtype=x.dtype, device=x.device).view(1, maxdisp, 1, 1)
    return torch.sum(x * disp_values, 1, keepdim=True)


def context_upsample(disp_low, up_weights):
    b, _, h, w = disp_low.shape
    unfold = F.unfold(disp_low, 3, 1, 1).reshape(b, 9, h, w)
    unfold = F.interpolate(unfold, (h * 4, w * 4), mode="nearest")
    return (unfold * up_weights).sum(1)
