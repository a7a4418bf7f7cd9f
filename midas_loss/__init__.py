"""midas-loss: MIDAS ground-truth distributions for stereo matching in PyTorch.

Build targets from an ensemble (:class:`MidasTarget`), train with :class:`MixtureLaplacianCE`,
estimate disparity with :class:`DME`.
"""

from ._version import __version__
from .clustering import cluster_modes
from .estimators import DME, ArgmaxDisparity, SoftArgmin, argmax_disparity, dme, soft_argmin
from .generate import GenerationSummary, generate_targets
from .io import StereoTargetDataset, load_target, paired_random_crop, save_target, scale_target
from .metrics import D1, EPE, BadPixelRate, StereoMetrics, bad_pixel_rate, d1, epe
from .modes import count_modes, find_modes
from .presets import PRESETS, Preset, official_label_correction
from .target import DEFAULT_MAX_MODES, MidasTarget, midas_target

__all__ = [
    "ArgmaxDisparity",
    "BadPixelRate",
    "D1",
    "DEFAULT_MAX_MODES",
    "DME",
    "EPE",
    "GenerationSummary",
    "MidasTarget",
    "PRESETS",
    "Preset",
    "SoftArgmin",
    "StereoMetrics",
    "StereoTargetDataset",
    "__version__",
    "argmax_disparity",
    "bad_pixel_rate",
    "cluster_modes",
    "count_modes",
    "d1",
    "dme",
    "epe",
    "find_modes",
    "generate_targets",
    "load_target",
    "midas_target",
    "official_label_correction",
    "paired_random_crop",
    "save_target",
    "scale_target",
    "soft_argmin",
]
