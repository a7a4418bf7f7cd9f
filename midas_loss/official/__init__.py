"""The authors' release (``preset="official"``): its mode split, chain clustering, label
correction, valid-pixel rule, loss target and whole target (:func:`official_target`). The only place ``preset="official"`` dispatches to.

Internal API (used by :mod:`midas_loss.target`, :mod:`midas_loss.losses` and
:mod:`midas_loss.presets`); the user-facing name is :func:`midas_loss.official_label_correction`.
"""

from .clustering import RELEASE_LABEL_REPEATS, official_cluster_modes
from .correction import official_label_correction
from .loss import OFFICIAL_SUM_ATOL, official_loss_target
from .masks import official_valid_disparity
from .modes import RELEASE_ROUNDS, official_find_modes
from .target import official_target

__all__ = [
    "OFFICIAL_SUM_ATOL",
    "RELEASE_LABEL_REPEATS",
    "RELEASE_ROUNDS",
    "official_cluster_modes",
    "official_find_modes",
    "official_label_correction",
    "official_loss_target",
    "official_target",
    "official_valid_disparity",
]
