from .submodule import *  # noqa: F403  (torch, nn, F, disparity_regression, context_upsample)


class IGEVStereo(nn.Module):  # noqa: F405
    """Quarter-resolution initial softmax, learned upsampling, GRU-like refinement."""

    def __init__(self, args):
        super().__init__()
        self.args = args
        self.max_disp = args.MAX_DISP
        self.feature = nn.Sequential(nn.Conv2d(3, 4, 3, 2, 1), nn.ReLU(), nn.Conv2d(4, 4, 3, 2, 1))  # noqa: F405
        self.classifier = nn.Conv2d(args.MAX_DISP // 4, args.MAX_DISP // 4, 3, 1, 1, bias=False)  # noqa: F405
        self.spx = nn.Conv2d(3, 9, 3, 1, 1)  # noqa: F405  (training only: init_disp upsampling)
        self.spx_gru = nn.Conv2d(3, 9, 3, 1, 1)  # noqa: F405
        self.update = nn.Conv2d(5, 1, 3, 1, 1)  # noqa: F405

    def forward(self, data):
        image1 = (2 * (data["left"] / 255.0) - 1.0).contiguous()
        image2 = (2 * (data["right"] / 255.0) - 1.0).contiguous()
        fl, fr = self.feature(image1), self.feature(image2)
        w = fl.shape[3]
        d4 = self.args.MAX_DISP // 4
        vol = fl.new_zeros(fl.shape[0], 1, d4, fl.shape[2], w)
        for d in range(d4):
            vol[:, 0, d, :, d:] = (fl[:, :, :, d:] * fr[:, :, :, : w - d]).mean(1)
        prob = F.softmax(self.classifier(vol.squeeze(1)), dim=1)  # noqa: F405
        init_disp = disparity_regression(prob, d4)  # noqa: F405
        up_gru = F.softmax(self.spx_gru(image1), 1)  # noqa: F405
        disp, disp_preds = init_disp, []
        for _ in range(self.args.TRAIN_ITERS if self.training else self.args.VALID_ITERS):
            disp = disp.detach()
            disp = disp + self.update(torch.cat([fl, disp], 1))  # noqa: F405
            disp_preds.append(context_upsample(disp * 4.0, up_gru).unsqueeze(1))  # noqa: F405
        if not self.training:
            return {"disp_pred": disp_preds[-1]}
        spx_pred = F.softmax(self.spx(image1), 1)  # noqa: F405
        init_up = context_upsample(init_disp * 4.0, spx_pred.float()).unsqueeze(1)  # noqa: F405
        return {"init_disp": init_up, "disp_preds": disp_preds, "disp_pred": disp_preds[-1]}

    def get_loss(self, model_pred, input_data):
        disp_gt = input_data["disp"].unsqueeze(1)
        valid = (disp_gt < self.max_disp) & (disp_gt > 0)
        loss = 1.0 * F.smooth_l1_loss(model_pred["init_disp"][valid], disp_gt[valid], reduction="mean")  # noqa: F405
        preds = model_pred["disp_preds"]
        n = len(preds)
        for i in range(n):
            weight = (0.9 ** (15 / max(n - 1, 1))) ** (n - i - 1)
            loss += weight * (preds[i] - disp_gt).abs()[valid].mean()
        return loss, {"scalar/train/loss_disp": loss.item()}
