import torch
import torch.nn as nn
import torch.nn.functional as F

from .submodule import disparity_regression, feature_extraction, smooth_l1_heads


class MSNet3D(nn.Module):
    """3-D aggregation of a correlation volume."""

    def __init__(self, cfgs):
        super().__init__()
        self.maxdisp = cfgs.MAX_DISP
        self.feature_extraction = feature_extraction(4)
        d4 = self.maxdisp // 4  # (C, D/4) folded into channels: 2-D convs stand for 3-D ones
        self.dres = nn.ModuleList([nn.Conv2d((1 if i == 0 else 2) * d4, 2 * d4, 3, 1, 1) for i in range(4)])
        self.classif = nn.ModuleList([nn.Conv2d(2 * d4, d4, 3, 1, 1) for _ in range(4)])

    def forward(self, data):
        L, R = data["left"], data["right"]
        fl, fr = self.feature_extraction(L), self.feature_extraction(R)
        w = fl.shape[3]
        vol = fl.new_zeros(fl.shape[0], 1, self.maxdisp // 4, fl.shape[2], w)
        for d in range(self.maxdisp // 4):
            vol[:, 0, d, :, d:] = (fl[:, :, :, d:] * fr[:, :, :, : w - d]).mean(1)
        x, outs = vol.flatten(1, 2), []
        for i in range(4):
            x = F.relu(self.dres[i](x))
            outs.append(x)
        heads = range(4) if self.training else [3]
        preds = []
        for i in heads:
            cost = F.interpolate(self.classif[i](outs[i]).unsqueeze(1), [self.maxdisp, L.size()[2], L.size()[3]], mode="trilinear")
            cost = torch.squeeze(cost, 1)
            pred = F.softmax(cost, dim=1)
            preds.append(disparity_regression(pred, self.maxdisp))
        if self.training:
            return {"disp_preds": preds, "disp_pred": preds[-1]}
        return {"disp_pred": preds[-1]}

    def get_loss(self, model_preds, input_data):
        loss = smooth_l1_heads(model_preds["disp_preds"], input_data["disp"], self.maxdisp, [0.5, 0.5, 0.7, 1.0])
        return loss, {"scalar/train/loss_disp": loss.item()}
