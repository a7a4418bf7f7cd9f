"""Presets of MIDAS target construction and the release's training-time label correction.

Two presets exist:

* ``"paper"`` (default): the method as the paper describes it (Algorithm 1, DBSCAN with the
  label point, cluster means, label cluster centred on the label).
* ``"official"``: what the authors' released code (xxxupeng/MIDAS at 98b5a0f, ``generation.py``
  and ``train.py``) computes, for users who want to reproduce its numbers. Its stored parameters
  keep the fused mu of the label cluster; at training time the release corrects slot 0 with
  :func:`official_label_correction` (:mod:`midas_loss.official.correction`) before rendering.
"""

from __future__ import annotations

from typing import Literal, get_args

from .official.correction import official_label_correction

__all__ = ["PRESETS", "Preset", "official_label_correction"]

Preset = Literal["paper", "official"]
PRESETS: tuple[str, ...] = get_args(Preset)
