import torch.nn as nn
import torch.nn.functional as F

from .psmnet_disp_processor import PSMDispProcessor


class PSMNet(nn.Module):
    def __init__(self, cfgs):
        super().__init__()
        self.maxdisp = cfgs.MAX_DISP
        self.Backbone = nn.Sequential(
            nn.Conv2d(3, 4, 3, 2, 1), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, 4, 3, 2, 1))
        d4 = self.maxdisp // 4  # (C, D/4) folded into channels: 2-D convs stand for 3-D ones
        self.agg = nn.ModuleList([nn.Conv2d((8 if i == 0 else 4) * d4, 4 * d4, 3, 1, 1) for i in range(3)])
        self.classif = nn.ModuleList([nn.Conv2d(4 * d4, d4, 3, 1, 1) for _ in range(3)])
        self.DispProcessor = PSMDispProcessor(max_disp=self.maxdisp)

    def forward(self, inputs):
        h, w = inputs["left"].shape[-2:]
        fl, fr = self.Backbone(inputs["left"]), self.Backbone(inputs["right"])
        d4 = self.maxdisp // 4
        vol = fl.new_zeros(fl.shape[0], 8, d4, fl.shape[2], fl.shape[3])
        for d in range(d4):
            vol[:, :4, d, :, d:] = fl[:, :, :, d:]
            vol[:, 4:, d, :, d:] = fr[:, :, :, : fr.shape[3] - d]
        x = vol.flatten(1, 2)
        for i in range(3):
            x = F.relu(self.agg[i](x))
            cost = F.interpolate(self.classif[i](x).unsqueeze(1), [self.maxdisp, h, w], mode="trilinear")
            inputs[f"cost{i + 1}"] = cost.squeeze(1)
        disp_out = self.DispProcessor(inputs)
        return {"disp_pred": disp_out[-1], "train_preds": disp_out}

    def get_loss(self, model_preds, input_data):
        disp_gt = input_data["disp"]
        mask = (disp_gt < self.maxdisp) & (disp_gt > 0)
        loss = 0.0
        for pred, weight in zip(model_preds["train_preds"], [0.5, 0.7, 1.0], strict=True):
            loss += weight * F.smooth_l1_loss(pred[mask], disp_gt[mask], reduction="mean")
        return loss, {"scalar/train/loss_disp": loss.item()}
