import torch.nn as nn
import torch.nn.functional as F

from .gwcnet_disp_processor import GwcDispProcessor


class GwcNet(nn.Module):
    def __init__(self, cfgs):
        super().__init__()
        self.maxdisp = cfgs.MAX_DISP
        self.num_groups = cfgs.NUM_GROUPS
        self.Backbone = nn.Sequential(
            nn.Conv2d(3, 8, 3, 2, 1), nn.BatchNorm2d(8), nn.ReLU(), nn.Conv2d(8, 8, 3, 2, 1))
        self.DispProcessor = GwcDispProcessor(maxdisp=self.maxdisp, num_groups=self.num_groups)

    def forward(self, inputs):
        fl, fr = self.Backbone(inputs["left"]), self.Backbone(inputs["right"])
        b, c, h, w = fl.shape
        d4, g = self.maxdisp // 4, self.num_groups
        vol = fl.new_zeros(b, g, d4, h, w)
        for d in range(d4):
            prod = (fl[:, :, :, d:] * fr[:, :, :, : w - d]).view(b, g, c // g, h, w - d)
            vol[:, :, d, :, d:] = prod.mean(2)
        inputs["cost_volume"] = vol
        disp_out = self.DispProcessor(inputs)
        if self.training:
            preds = disp_out["training_disp"]["disp"]["disp_ests"]
            return {"disp_preds": preds, "disp_pred": preds[-1]}
        return {"disp_pred": disp_out["inference_disp"]["disp_est"]}

    def get_loss(self, model_preds, input_data):
        disp_gt = input_data["disp"]
        mask = (disp_gt < self.maxdisp) & (disp_gt > 0)
        loss = 0.0
        for disp_est, weight in zip(model_preds["disp_preds"], [0.5, 0.5, 0.7, 1.0], strict=True):
            loss += weight * F.smooth_l1_loss(disp_est[mask], disp_gt[mask], reduction="mean")
        return loss, {"scalar/train/loss_disp": loss.item()}
