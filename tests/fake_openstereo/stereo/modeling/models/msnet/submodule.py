import torch
import torch.nn as nn


def feature_extraction(channels):
    return nn.Sequential(
        nn.Conv2d(3, channels, 3, 2, 1), nn.BatchNorm2d(channels), nn.ReLU(),
        nn.Conv2d(channels, channels, 3, 2, 1))


def disparity_regression(x, maxdisp):
    disp_values = torch.arange(0, maxdisp, dtype=x.dtype, device=x.device).view(1, maxdisp, 1, 1)
    return torch.sum(x * disp_values, 1, keepdim=False)


def smooth_l1_heads(preds, disp_gt, maxdisp, weights):
    import torch.nn.functional as F

    mask = (disp_gt < maxdisp) & (disp_gt > 0)
    loss = 0.0
    for disp_est, weight in zip(preds, weights, strict=True):
        loss += weight * F.smooth_l1_loss(disp_est[mask], disp_gt[mask], reduction="mean")
    return loss
