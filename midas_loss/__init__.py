"""midas-loss: MIDAS ground-truth distributions for stereo matching in PyTorch.

Build targets from an ensemble (:class:`MidasTarget`), train with :class:`MixtureLaplacianCE`,
estimate disparity with :class:`DME`. The paper's baselines are members of the same target
family (:mod:`midas_loss.family`): :class:`ADLTarget`, :class:`DistillationTarget` (trained with
:class:`DistributionCE`).
"""

from ._version import __version__
from .adl import ADLTarget, adl_target
from .clustering import cluster_modes
from .distillation import DISTILLATION_METHODS, DistillationTarget, distillation_target
from .distribution_ce import DistributionCE, distribution_ce
from .estimators import (
    DME,
    ArgmaxDisparity,
    SoftArgmin,
    argmax_disparity,
    dme,
    soft_argmin,
)
from .family import (
    TARGET_NAMES,
    build_target,
    loss_for_target,
    target_kind,
    uses_members,
)
from .io import (
    StereoTargetDataset,
    load_target,
    paired_random_crop,
    save_target,
    scale_target,
)
from .losses import (
    GWCNET_WEIGHTS,
    PCWNET_WEIGHTS,
    PSMNET_WEIGHTS,
    LaplacianCE,
    MixtureLaplacianCE,
    laplacian_ce,
    mixture_laplacian_ce,
)
from .metrics import D1, EPE, BadPixelRate, StereoMetrics, bad_pixel_rate, d1, epe
from .mixture import (
    DownsampleTarget,
    RenderMixture,
    downsample_target,
    laplacian_log_normalizer,
    render_mixture,
)
from .modes import count_modes, find_modes
from .offline.generate import generate_targets
from .offline.summary import GenerationSummary
from .online import OnlineTarget
from .presets import PRESETS, Preset, official_label_correction
from .target import DEFAULT_MAX_MODES, MidasTarget, midas_target

__all__ = [
    "D1",
    "DEFAULT_MAX_MODES",
    "DISTILLATION_METHODS",
    "DME",
    "EPE",
    "GWCNET_WEIGHTS",
    "PCWNET_WEIGHTS",
    "PRESETS",
    "PSMNET_WEIGHTS",
    "TARGET_NAMES",
    "ADLTarget",
    "ArgmaxDisparity",
    "BadPixelRate",
    "DistillationTarget",
    "DistributionCE",
    "DownsampleTarget",
    "GenerationSummary",
    "LaplacianCE",
    "MidasTarget",
    "MixtureLaplacianCE",
    "OnlineTarget",
    "Preset",
    "RenderMixture",
    "SoftArgmin",
    "StereoMetrics",
    "StereoTargetDataset",
    "__version__",
    "adl_target",
    "argmax_disparity",
    "bad_pixel_rate",
    "build_target",
    "cluster_modes",
    "count_modes",
    "d1",
    "distillation_target",
    "distribution_ce",
    "dme",
    "downsample_target",
    "epe",
    "find_modes",
    "generate_targets",
    "laplacian_ce",
    "laplacian_log_normalizer",
    "load_target",
    "loss_for_target",
    "midas_target",
    "mixture_laplacian_ce",
    "official_label_correction",
    "paired_random_crop",
    "render_mixture",
    "save_target",
    "scale_target",
    "soft_argmin",
    "target_kind",
    "uses_members",
]
