"""Which OpenStereo models MIDAS supports, and where their distributions are (internal API).

One :class:`ModelSpec` per supported ``MODEL.NAME`` of the pinned commit:

* ``PSMNet``: three heads. ``PSMDispProcessor`` holds one ``FasterSoftArgmin`` module that
  takes each head's cost (the logits: its softmax runs inside) and returns the disparity; the
  capture records that module's input, in call order (cost1, cost2, cost3).
* ``GwcNet`` (``-gc`` with ``USE_CONCAT_VOLUME: true``, ``-g`` without): four heads, the
  probabilities of ``F.softmax`` go to the module-level ``disparity_regression`` of
  ``gwcnet_disp_processor``.
* ``MSNet2D`` / ``MSNet3D``: four heads, ``disparity_regression`` imported from ``.submodule``
  into each model's module.
* ``IGEV`` (experimental): one quarter-resolution softmax over ``MAX_DISP // 4`` bins whose
  soft-argmin is the initial disparity; upsampled and refined by GRU iterations that have no
  volume. The MIDAS term replaces the initial disparity's smooth-L1 term only.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

__all__ = ["LOGITS_KEY", "MODELS", "ModelSpec", "model_spec"]

#: Key of the captured logits (a list, one (B, D, H, W) tensor per head) in a model's output.
LOGITS_KEY = "midas_logits"


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Where one OpenStereo model regresses its disparities from distributions.

    Attributes:
        name: ``MODEL.NAME`` in the config and key of ``stereo.modeling.__all__``.
        trainer_module: Module holding the model class in its ``__all__`` dict.
        source: ``"function"``: a regression function looked up in ``module`` is called on
            each probability volume; ``"submodule"``: the submodule at attribute path
            ``regression`` receives each head's logits.
        module: The Python module the regression function is looked up in.
        regression: The function's name (``"function"``) or the submodule's attribute path.
        outputs: Key of the training output holding the disparities the heads regress (a list,
            or one tensor).
        weights: Upstream weight of each head's term, in capture order.
        scale: Spatial downsampling of the volumes (1: full resolution, 4: quarter).
        kept_terms: The upstream loss has terms without a volume (kept, see the loss).
        member: Usable as an ensemble member (full-resolution final volume).
        experimental: Not the paper's setting.
    """

    name: str
    trainer_module: str
    source: Literal["function", "submodule"]
    module: str
    regression: str
    outputs: str
    weights: tuple[float, ...]
    scale: int = 1
    kept_terms: bool = False
    member: bool = True
    experimental: bool = False

    @property
    def heads(self) -> int:
        """Number of captured heads in a training forward."""
        return len(self.weights)

    def num_bins(self, max_disp: int) -> int:
        """Bins of the captured volumes for ``MODEL.MAX_DISP = max_disp``."""
        return max_disp // self.scale


_M = "stereo.modeling.models."
MODELS: dict[str, ModelSpec] = {
    "PSMNet": ModelSpec(
        "PSMNet", _M + "psmnet.trainer", "submodule", _M + "psmnet.psmnet_disp_processor",
        "DispProcessor.disp_processor", "train_preds", (0.5, 0.7, 1.0),
    ),
    "GwcNet": ModelSpec(
        "GwcNet", _M + "gwcnet.trainer", "function", _M + "gwcnet.gwcnet_disp_processor",
        "disparity_regression", "disp_preds", (0.5, 0.5, 0.7, 1.0),
    ),
    "MSNet2D": ModelSpec(
        "MSNet2D", _M + "msnet.trainer", "function", _M + "msnet.MSNet2D",
        "disparity_regression", "disp_preds", (0.5, 0.5, 0.7, 1.0),
    ),
    "MSNet3D": ModelSpec(
        "MSNet3D", _M + "msnet.trainer", "function", _M + "msnet.MSNet3D",
        "disparity_regression", "disp_preds", (0.5, 0.5, 0.7, 1.0),
    ),
    "IGEV": ModelSpec(
        "IGEV", _M + "igev.trainer", "function", _M + "igev.igev_stereo",
        "disparity_regression", "init_disp", (1.0,), scale=4, kept_terms=True, member=False,
        experimental=True,
    ),
}


def model_spec(name: str) -> ModelSpec:
    """The spec of ``MODEL.NAME = name``.

    Raises:
        ValueError: An unsupported model, naming the supported ones.
    """
    if name not in MODELS:
        raise ValueError(
            f"MODEL.NAME: MIDAS supports {', '.join(MODELS)} in OpenStereo, got {name!r}; "
            "remove the MIDAS section to train it with its own loss"
        )
    return MODELS[name]
