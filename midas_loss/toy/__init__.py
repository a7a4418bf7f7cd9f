"""A toy stereo world for examples, tests and the CPU mini-pipeline.

* procedural stereo pairs: :mod:`~midas_loss.toy.geometry` (the scene description: slanted
  planes, occluding objects), :mod:`~midas_loss.toy.rendering` (exact disparity and occlusion
  by ray casting), :mod:`~midas_loss.toy.sampling` (random scenes from a seed) and
  :mod:`~midas_loss.toy.scenes` (a ``Dataset`` over seeds and a writer of PNG + PFM datasets
  with a file list).
* :mod:`~midas_loss.toy.pipeline`: the CPU mini-reproduction of MIDAS (settings in
  :mod:`~midas_loss.toy.config`).
* :mod:`~midas_loss.toy.textures`: texture crops of scikit-image's bundled images (optional
  extra ``demo``) and two procedural textures.
* :mod:`~midas_loss.toy.net`: :class:`TinyStereoNet`, a ~150k-parameter cost-volume network
  returning probability volumes (B, D, H, W).
* :mod:`~midas_loss.toy.motorcycle`: the real Middlebury 2014 Motorcycle pair shipped with
  scikit-image, at full and half resolution.

The core library never imports this package; scikit-image is imported only when a texture or
the Motorcycle pair is first needed.
"""

from .geometry import (
    Photometric,
    Plane,
    Scene,
    SceneConfig,
    Shape,
    Surface,
    SurfaceTexture,
    ToyPair,
)
from .motorcycle import StereoPair, halve_stereo_pair, load_motorcycle
from .net import TinyStereoNet
from .rendering import render_scene
from .sampling import make_pair, sample_scene
from .scenes import ToyStereoDataset, write_toy_dataset
from .textures import (
    DEFAULT_TEXTURES,
    PROCEDURAL_TEXTURES,
    SKIMAGE_TEXTURES,
    available_textures,
    load_texture,
    sample_texture,
)

__all__ = [
    "DEFAULT_TEXTURES",
    "PROCEDURAL_TEXTURES",
    "SKIMAGE_TEXTURES",
    "Photometric",
    "Plane",
    "Scene",
    "SceneConfig",
    "Shape",
    "StereoPair",
    "Surface",
    "SurfaceTexture",
    "TinyStereoNet",
    "ToyPair",
    "ToyStereoDataset",
    "available_textures",
    "halve_stereo_pair",
    "load_motorcycle",
    "load_texture",
    "make_pair",
    "render_scene",
    "sample_scene",
    "sample_texture",
    "write_toy_dataset",
]
