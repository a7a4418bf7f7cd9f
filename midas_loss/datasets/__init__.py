"""Readers of the cross-domain benchmarks (no downloads): KITTI 2015/2012, Middlebury, ETH3D.

Each reader is a map-style dataset of :class:`EvalSample` (8-bit RGB images, disparity with NaN
where there is no ground truth, and the mask of the pixels to evaluate) built from the standard
directory layout the benchmark distributes (see each module). Roots come from the ``root``
argument or an environment variable (:data:`ENV_VARS`); a missing or malformed folder raises a
``ValueError`` naming the file or folder expected and where.

:data:`DATASETS` maps the registry names to the readers, in the order of the paper's Table 1;
:func:`get_dataset` builds one by name.
"""

from __future__ import annotations

import os
from typing import Any

from ..core.checks import check_choice
from ._base import REGIONS, EvalSample, Region, StereoBenchmark
from .eth3d import ETH3D
from .halving import halve_block_mean, halve_disparity
from .kitti import KITTI2012, KITTI2015
from .middlebury import Middlebury, Resolution

__all__ = [
    "DATASETS",
    "ENV_VARS",
    "ETH3D",
    "KITTI2012",
    "KITTI2015",
    "REGIONS",
    "EvalSample",
    "Middlebury",
    "Region",
    "Resolution",
    "StereoBenchmark",
    "dataset_names",
    "get_dataset",
    "halve_block_mean",
    "halve_disparity",
]

#: Registry name -> reader class, in the paper's column order.
DATASETS: dict[str, type[StereoBenchmark]] = {
    cls.name: cls for cls in (KITTI2015, KITTI2012, Middlebury, ETH3D)
}

#: Registry name -> environment variable of its default root.
ENV_VARS: dict[str, str] = {name: cls.env_var for name, cls in DATASETS.items()}


def dataset_names() -> list[str]:
    """The registry names, in the paper's column order."""
    return list(DATASETS)


def get_dataset(
    name: str,
    root: str | os.PathLike[str] | None = None,
    *,
    region: Region | None = None,
    **kwargs: Any,
) -> StereoBenchmark:
    """Build a benchmark reader by registry name.

    Args:
        name: ``"kitti2015"``, ``"kitti2012"``, ``"middlebury"`` or ``"eth3d"``.
        root: Its folder; default the environment variable ``ENV_VARS[name]``.
        region: ``"occ"``, ``"noc"`` or ``None`` for the reader's default.
        **kwargs: Reader-specific options (``resolution``/``half_from_full`` for Middlebury,
            ``gt_root`` for ETH3D).

    Returns:
        The reader.
    """
    check_choice("name", name, tuple(DATASETS))
    return DATASETS[name](root, region=region, **kwargs)
