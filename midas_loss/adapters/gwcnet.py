"""GwcNet (xy-guo/GwcNet) glue: the ``"gwcnet"`` entry of
:data:`~midas_loss.adapters.repositories.REPOSITORIES`.

Heads (training): pred0..pred3, weights 0.5 / 0.5 / 0.7 / 1.0, mask ``0 < disp < maxdisp``.
The model files are device-agnostic; ``main.py`` calls ``.cuda()`` unconditionally (the
patch's ``--cpu`` flag calls :func:`cpu_compat`).
"""

from __future__ import annotations

from .repositories import REPOSITORIES

__all__ = ["LAYOUT", "MODULE", "PINNED_COMMIT", "REGRESSION", "capture", "check_args", "check_cache", "cpu_compat", "member", "setup"]

REPOSITORY = REPOSITORIES["gwcnet"]
(PINNED_COMMIT, LAYOUT, MODULE, REGRESSION, capture, cpu_compat, setup, member, check_args,
 check_cache) = REPOSITORY.exports()
