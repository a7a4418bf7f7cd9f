"""PSMNet (JiaRenChang/PSMNet) glue: the ``"psmnet"`` entry of
:data:`~midas_loss.adapters.repositories.REPOSITORIES`.

Heads (training): pred1, pred2, pred3, weights 0.5 / 0.7 / 1.0, mask ``disp < maxdisp``; the
MIDAS / Laplacian losses also require ``0 < disp < D``. The SPP module pools the 1/4-resolution
features with a 64x64 window followed by BatchNorm, so training inputs must be at least 256x512
at batch 1. The upstream ``--no-cuda`` path cannot run as released; the patch's ``--cpu`` flag
calls :func:`cpu_compat`.
"""

from __future__ import annotations

from .repositories import REPOSITORIES

__all__ = ["LAYOUT", "MODULE", "PINNED_COMMIT", "REGRESSION", "capture", "check_args", "check_cache", "cpu_compat", "member", "setup"]

REPOSITORY = REPOSITORIES["psmnet"]
(PINNED_COMMIT, LAYOUT, MODULE, REGRESSION, capture, cpu_compat, setup, member, check_args,
 check_cache) = REPOSITORY.exports()
