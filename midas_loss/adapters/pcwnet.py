"""PCWNet (gallenszl/PCWNet) glue: the ``"pcwnet"`` entry of
:data:`~midas_loss.adapters.repositories.REPOSITORIES`.

In training the forward regresses pred0, pred1, pred2, pred3, combine but returns
``[pred0, combine, pred1, pred2, pred3, disp_finetune]`` (weights 0.5/0.5/0.5/0.7/1.0/1.3);
:data:`LAYOUT` pairs the volumes with the returned outputs. ``disp_finetune`` is a residual
refinement without a volume and keeps its smooth-L1 term unless dropped. Mask
``0 < disp < maxdisp``.

* ``warp`` (``models/submodule.py``) builds its grid with ``x.get_device()``, -1 on the CPU;
  :func:`cpu_compat` rebinds it in ``models.pwcnet`` to :func:`warp` and makes ``.cuda()`` a
  no-op.
* ``warp`` normalises by ``W - 1`` but calls ``grid_sample`` without ``align_corners``: written
  for PyTorch < 1.3 (default ``True``); :func:`member` takes ``align_corners=True`` (default) to
  restore what the released checkpoints were trained with.
* The dataset sets ``flags.writeable`` on ``np.asarray`` of a PIL image, which numpy 2 refuses;
  the patch copies the array when it is read-only (same values).
"""

from __future__ import annotations

from .compat import warp
from .repositories import REPOSITORIES

__all__ = [
    "LAYOUT", "MODULE", "PINNED_COMMIT", "REGRESSION", "capture", "check_args", "check_cache", "cpu_compat", "member", "setup", "warp",
]

REPOSITORY = REPOSITORIES["pcwnet"]
(PINNED_COMMIT, LAYOUT, MODULE, REGRESSION, capture, cpu_compat, setup, member, check_args,
 check_cache) = REPOSITORY.exports()
