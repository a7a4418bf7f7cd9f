"""MIDAS in OpenStereo (XiandaGuo/OpenStereo, branch v2, commit
``23d71c92e33ad1f80dfc42bf29f5c6a914d38769``), as a plug-in that edits no OpenStereo file.

From the top folder of an OpenStereo checkout, with a ``MIDAS:`` section in the config::

    torchrun --nproc_per_node N -m midas_loss.openstereo.train --dist_mode --cfg_file CFG

Supported: PSMNet (3 heads), GwcNet (4), MSNet2D and MSNet3D (4); IGEV experimentally (its
quarter-resolution initial distribution against the target brought to that grid). See
``docs/openstereo.md``.

* :mod:`~midas_loss.openstereo.train`: the launcher (checks the commit, stubs the optional
  heavy models, registers, runs OpenStereo's ``tools/train.py``).
* :mod:`~midas_loss.openstereo.config`: the ``MIDAS:`` section.
* :mod:`~midas_loss.openstereo.models`: the supported models and where their heads are.
* :mod:`~midas_loss.openstereo.capture`: head capture returned in the output, DME, self-test.
* :mod:`~midas_loss.openstereo.loss`: the loss that replaces ``get_loss``.
* :mod:`~midas_loss.openstereo.targets`: ``MIDAS.TARGET``, the target (MIDAS or one of the
  paper's baselines: ADL from the label, the distillation targets from the members).
* :mod:`~midas_loss.openstereo.data`: the SceneFlow data set with cached targets.
* :mod:`~midas_loss.openstereo.online`: targets built in the training step
  (``MIDAS: ONLINE_ENSEMBLE``), the un-jittered copy the members see.
* :mod:`~midas_loss.openstereo.trainers`: registration, CPU/gloo runs.
* :mod:`~midas_loss.openstereo.member`: OpenStereo checkpoints as ``midas-loss generate``
  ensemble members.

The library never imports this package.
"""

from __future__ import annotations

from .capture import HeadRecorder, SelfTestError, attach, self_test
from .config import MidasConfig, midas_config
from .data import check_transforms, target_dataset
from .loss import TARGET_KEY, MidasLoss
from .member import OpenStereoMember, member
from .models import LOGITS_KEY, MODELS, ModelSpec, model_spec
from .trainers import register
from .upstream import PINNED_COMMIT, CheckoutError, check_checkout, stub_optional_models

__all__ = [
    "LOGITS_KEY",
    "MODELS",
    "PINNED_COMMIT",
    "TARGET_KEY",
    "CheckoutError",
    "HeadRecorder",
    "MidasConfig",
    "MidasLoss",
    "ModelSpec",
    "OpenStereoMember",
    "SelfTestError",
    "attach",
    "check_checkout",
    "check_transforms",
    "member",
    "midas_config",
    "model_spec",
    "register",
    "self_test",
    "stub_optional_models",
    "target_dataset",
]
