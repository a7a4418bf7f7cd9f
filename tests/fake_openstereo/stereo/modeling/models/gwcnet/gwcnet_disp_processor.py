import torch
import torch.nn as nn
import torch.nn.functional as F


def disparity_regression(x, maxdisp):
    disp_values = torch.arange(0, maxdisp, dtype=x.dtype, device=x.device).view(1, maxdisp, 1, 1)
    return torch.sum(x * disp_values, 1, keepdim=False)


class GwcDispProcessor(nn.Module):
    def __init__(self, maxdisp=192, num_groups=4):
        super().__init__()
        self.maxdisp = maxdisp
        d4 = maxdisp // 4  # (C, D/4) folded into channels: 2-D convs stand for 3-D ones
        self.dres = nn.ModuleList([nn.Conv2d((num_groups if i == 0 else 4) * d4, 4 * d4, 3, 1, 1) for i in range(4)])
        self.classif = nn.ModuleList([nn.Conv2d(4 * d4, d4, 3, 1, 1) for _ in range(4)])

    def forward(self, inputs):
        h, w = inputs["left"].shape[2:]
        x, outs = inputs["cost_volume"].flatten(1, 2), []
        for i in range(4):
            x = F.relu(self.dres[i](x))
            outs.append(x)
        heads = range(4) if self.training else [3]
        preds = []
        for i in heads:
            cost = F.interpolate(self.classif[i](outs[i]).unsqueeze(1), [self.maxdisp, h, w], mode="trilinear")
            cost = torch.squeeze(cost, 1)
            pred = F.softmax(cost, dim=1)
            preds.append(disparity_regression(pred, self.maxdisp))
        if self.training:
            return {"training_disp": {"disp": {"disp_ests": preds}}}
        return {"inference_disp": {"disp_est": preds[-1]}}
