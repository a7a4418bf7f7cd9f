"""midas-loss: MIDAS ground-truth distributions for stereo matching in PyTorch.

Build targets from an ensemble (:class:`MidasTarget`), train with :class:`MixtureLaplacianCE`,
estimate disparity with :class:`DME`.
"""

from ._version import __version__
from .clustering import cluster_modes
from .generate import GenerationSummary, generate_targets
from .io import StereoTargetDataset, load_target, paired_random_crop, save_target, scale_target
from .modes import count_modes, find_modes
from .presets import PRESETS, Preset, official_label_correction
from .target import DEFAULT_MAX_MODES, MidasTarget, midas_target

__all__ = [
    "DEFAULT_MAX_MODES",
    "PRESETS",
    "GenerationSummary",
    "MidasTarget",
    "Preset",
    "StereoTargetDataset",
    "__version__",
    "cluster_modes",
    "count_modes",
    "find_modes",
    "generate_targets",
    "load_target",
    "midas_target",
    "official_label_correction",
    "paired_random_crop",
    "save_target",
    "scale_target",
]
