"""Input/output: PFM and PNG readers, file lists, the target cache, crops and a dataset."""

from __future__ import annotations

from .cache import (
    CACHE_SUFFIX,
    FORMAT_VERSION,
    CacheFileError,
    load_target,
    read_metadata,
    read_target_shape,
    save_target,
    verify_target,
)
from .crops import paired_random_crop, random_crop_offset, scale_target
from .dataset import StereoTargetDataset, color_jitter, occlude_rectangle
from .filelist import StereoSample, cache_path_for, read_filelist, write_filelist
from .images import (
    image_to_tensor,
    read_disparity,
    read_image,
    read_kitti_disparity,
    write_kitti_disparity,
)
from .pfm import PFMHeader, read_pfm, read_pfm_header, write_pfm

__all__ = [
    "CACHE_SUFFIX",
    "FORMAT_VERSION",
    "CacheFileError",
    "PFMHeader",
    "StereoSample",
    "StereoTargetDataset",
    "cache_path_for",
    "color_jitter",
    "image_to_tensor",
    "load_target",
    "occlude_rectangle",
    "paired_random_crop",
    "random_crop_offset",
    "read_disparity",
    "read_filelist",
    "read_image",
    "read_kitti_disparity",
    "read_metadata",
    "read_pfm",
    "read_pfm_header",
    "read_target_shape",
    "save_target",
    "scale_target",
    "verify_target",
    "write_filelist",
    "write_kitti_disparity",
    "write_pfm",
]
