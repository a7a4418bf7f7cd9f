import torch
import torch.nn as nn
import torch.nn.functional as F

from .submodule import disparity_regression, feature_extraction, smooth_l1_heads


class MSNet2D(nn.Module):
    """2-D aggregation: the disparity axis is a channel axis."""

    def __init__(self, cfgs):
        super().__init__()
        self.maxdisp = cfgs.MAX_DISP
        d4 = self.maxdisp // 4
        self.feature_extraction = feature_extraction(4)
        self.dres = nn.ModuleList([nn.Conv2d(d4, d4, 3, 1, 1) for _ in range(4)])
        self.classif = nn.ModuleList([nn.Conv2d(d4, d4, 3, 1, 1) for _ in range(4)])

    def forward(self, data):
        L, R = data["left"], data["right"]
        fl, fr = self.feature_extraction(L), self.feature_extraction(R)
        w = fl.shape[3]
        vol = fl.new_zeros(fl.shape[0], self.maxdisp // 4, fl.shape[2], w)
        for d in range(self.maxdisp // 4):
            vol[:, d, :, d:] = (fl[:, :, :, d:] * fr[:, :, :, : w - d]).mean(1)
        x, outs = vol, []
        for i in range(4):
            x = F.relu(self.dres[i](x))
            outs.append(x)
        heads = range(4) if self.training else [3]
        preds = []
        for i in heads:
            cost = torch.unsqueeze(self.classif[i](outs[i]), 1)
            cost = F.interpolate(cost, [self.maxdisp, L.size()[2], L.size()[3]], mode="trilinear")
            cost = torch.squeeze(cost, 1)
            pred = F.softmax(cost, dim=1)
            preds.append(disparity_regression(pred, self.maxdisp))
        if self.training:
            return {"disp_preds": preds, "disp_pred": preds[-1]}
        return {"disp_pred": preds[-1]}

    def get_loss(self, model_preds, input_data):
        loss = smooth_l1_heads(model_preds["disp_preds"], input_data["disp"], self.maxdisp, [0.5, 0.5, 0.7, 1.0])
        return loss, {"scalar/train/loss_disp": loss.item()}
