"""A toy stereo world for examples, tests and the CPU mini-pipeline.

* :mod:`~midas_loss.toy.scenes`: procedural stereo pairs (slanted planes, occluding objects,
  exact disparity and occlusion by ray casting), a ``Dataset`` over seeds and a writer of
  PNG + PFM datasets with a file list.
* :mod:`~midas_loss.toy.textures`: texture crops of scikit-image's bundled images (optional
  extra ``demo``) and two procedural textures.
* :mod:`~midas_loss.toy.net`: :class:`TinyStereoNet`, a ~150k-parameter cost-volume network
  returning probability volumes (B, D, H, W).
* :mod:`~midas_loss.toy.motorcycle`: the real Middlebury 2014 Motorcycle pair shipped with
  scikit-image, at full and half resolution.

The core library never imports this package; scikit-image is imported only when a texture or
the Motorcycle pair is first needed.
"""

from .motorcycle import StereoPair, halve_stereo_pair, load_motorcycle
from .net import TinyStereoNet
from .scenes import (
    Photometric,
    Plane,
    Scene,
    SceneConfig,
    Shape,
    Surface,
    SurfaceTexture,
    ToyPair,
    ToyStereoDataset,
    make_pair,
    render_scene,
    sample_scene,
    write_toy_dataset,
)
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
