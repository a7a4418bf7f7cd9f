"""OpenStereo checkpoints as ensemble members of ``midas-loss generate --ensemble``.

::

    # ensemble.py
    from midas_loss.openstereo import member

    def members():
        return [
            member("cfgs/psmnet/psmnet_sceneflow.yaml", "output/.../checkpoint_epoch_14.pth"),
            member("cfgs/gwcnet/gwcnet_sceneflow.yaml", "gwcnet.pth", repo="/src/OpenStereo"),
        ]

A member builds the config's model from the checkout (``repo``, default ``$MIDAS_OPENSTEREO``),
loads the checkpoint safely (``weights_only=True``; OpenStereo's ``model_state`` or ``model``
entry, or a bare state dict; ``module.`` prefixes dropped), runs in eval mode and returns the
softmax of the final head, (B, MAX_DISP, H, W). Inputs come ImageNet-normalised (what
``midas-loss generate`` gives by default) and are converted to what the config's evaluation
transforms give the model (``NormalizeImage`` with its MEAN/STD, or 0..255 without it). The
pair is padded at the top and right to a multiple of 32 (like ``DivisiblePad``) and the
volume cropped back.
"""

from __future__ import annotations

import importlib
import os
from typing import Any

import torch
from torch import Tensor, nn

from ..core.checks import check_number
from ..offline.inference import pad_to_multiple
from .capture import HeadRecorder
from .config import attr_dict
from .models import model_spec
from .upstream import add_to_path, check_checkout, stub_optional_models

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "OpenStereoMember", "load_weights", "member"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def load_weights(net: nn.Module, checkpoint: str | os.PathLike[str]) -> None:
    """Load an OpenStereo checkpoint into ``net`` (strict).

    Raises:
        ValueError: Weights that do not fit the network, naming missing and unexpected keys.
    """
    state = torch.load(os.fspath(checkpoint), map_location="cpu", weights_only=True)
    if isinstance(state, dict):
        for key in ("model_state", "model", "state_dict"):
            if isinstance(state.get(key), dict):
                state = state[key]
                break
    state = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state.items()}
    missing, unexpected = net.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"checkpoint: {checkpoint} does not fit {type(net).__name__} (missing "
            f"{sorted(missing)[:8]}, unexpected {sorted(unexpected)[:8]}); wrong config?"
        )


def _input_map(eval_transforms: list[Any]) -> tuple[Tensor, Tensor]:
    """(scale, shift) per channel taking ImageNet-normalised input to the model's input."""
    mean, std = torch.tensor(IMAGENET_MEAN), torch.tensor(IMAGENET_STD)
    norm = next((t for t in eval_transforms if t.get("NAME") == "NormalizeImage"), None)
    if norm is None:  # the model gets 0..255 images
        return std * 255.0, mean * 255.0
    m, s = torch.tensor([float(x) for x in norm["MEAN"]]), torch.tensor([float(x) for x in norm["STD"]])
    return std / s, (mean - m) / s


class OpenStereoMember(nn.Module):
    """An OpenStereo network as an ensemble member: (left, right) -> final probability volume.

    Args:
        net: The OpenStereo model (built from its config, weights loaded).
        spec_name: Its ``MODEL.NAME``.
        eval_transforms: The config's ``DATA_TRANSFORM.EVALUATING`` list (for the input scale).
        multiple: Padding multiple.

    Shape:
        - left, right: (B, 3, H, W), ImageNet-normalised
        - output: (B, MAX_DISP, H, W), float32
    """

    def __init__(self, net: nn.Module, spec_name: str, eval_transforms: list[Any], *, multiple: int = 32) -> None:
        super().__init__()
        spec = model_spec(spec_name)
        if not spec.member:
            raise ValueError(
                f"model: {spec_name}'s volume is not at full resolution; members must be one of "
                "PSMNet, GwcNet, MSNet2D, MSNet3D"
            )
        self.net = net.eval()
        self.multiple = int(check_number("multiple", multiple, minimum=1, integer=True))
        scale, shift = _input_map(eval_transforms)
        self.register_buffer("scale", scale.view(1, 3, 1, 1), persistent=False)
        self.register_buffer("shift", shift.view(1, 3, 1, 1), persistent=False)
        self._recorder = HeadRecorder(self.net, spec, when="always")

    def train(self, mode: bool = True) -> OpenStereoMember:
        super().train(False)  # a member always runs in eval mode
        return self

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        h, w = left.shape[-2:]
        left = left * self.scale.to(left.dtype) + self.shift.to(left.dtype)
        right = right * self.scale.to(right.dtype) + self.shift.to(right.dtype)
        left, top, _ = pad_to_multiple(left, self.multiple)
        right, _, _ = pad_to_multiple(right, self.multiple)
        self.net({"left": left, "right": right})
        logits = self._recorder.logits()
        self._recorder.clear()
        if not logits:
            raise RuntimeError(f"{type(self.net).__name__}: no head was recorded in the forward")
        return torch.softmax(logits[-1].float(), dim=1)[:, :, top : top + h, :w]

    def extra_repr(self) -> str:
        return f"multiple={self.multiple}"


def member(
    cfg_file: str | os.PathLike[str],
    checkpoint: str | os.PathLike[str] | None,
    *,
    repo: str | os.PathLike[str] | None = None,
    force: bool = False,
    multiple: int = 32,
) -> OpenStereoMember:
    """An ensemble member from an OpenStereo config and checkpoint.

    Args:
        cfg_file: The model's OpenStereo config (relative paths: to ``repo``).
        checkpoint: Weights (see :func:`load_weights`); None keeps the initial weights (tests).
        repo: The OpenStereo checkout (default ``$MIDAS_OPENSTEREO``).
        force: Accept a checkout at another commit.
        multiple: Padding multiple of the input.

    Raises:
        ValueError: No checkout given, or a model that cannot be a member.
        CheckoutError: Not a checkout at the pinned commit (without ``force``).
    """
    root = repo if repo is not None else os.environ.get("MIDAS_OPENSTEREO")
    if not root:
        raise ValueError("repo: expected the OpenStereo checkout (or $MIDAS_OPENSTEREO), got None")
    root = os.path.abspath(os.fspath(root))
    check_checkout(root, force=force)
    add_to_path(root)
    stub_optional_models()
    common = importlib.import_module("stereo.utils.common_utils")
    path = os.fspath(cfg_file)
    cfgs = attr_dict(common.config_loader(path if os.path.isabs(path) else os.path.join(root, path)))
    name = str(cfgs.MODEL.NAME)
    spec = model_spec(name)
    net = importlib.import_module(spec.trainer_module).__all__[name](cfgs.MODEL)
    if checkpoint is not None:
        load_weights(net, checkpoint)
    evaluating = list(cfgs.DATA_CONFIG.DATA_TRANSFORM.get("EVALUATING") or [])
    return OpenStereoMember(net, name, evaluating, multiple=multiple)
