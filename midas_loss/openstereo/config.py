"""The ``MIDAS:`` section of an OpenStereo config (internal API).

Example (keys are upper case like the rest of an OpenStereo config; lower case is accepted)::

    MIDAS:
        CACHE_DIR: /data/SceneFlow/midas_cache   # midas-loss generate --root DATA_PATH --out DIR
        PRESET: paper                            # paper | official (valid-pixel rule)
        HEAD_WEIGHTS: [0.5, 0.7, 1.0]            # one per captured head; default upstream's
        ESTIMATOR: dme                           # dme | soft_argmin, at evaluation
        NUM_SLOTS: 5                             # pad every target to K slots (optional)
        SELF_TEST_SIZE: [256, 512]               # start-up self-test input (optional)

or, instead of ``CACHE_DIR``, targets built in the training step (docs/online.md)::

    MIDAS:
        ONLINE_ENSEMBLE: ensemble.py:members     # an ensemble spec, as generate --ensemble
        ONLINE_PRECISION: fp32                   # fp32 | bf16 | fp16: the members' autocast
        ONLINE_NORMALIZE: imagenet               # imagenet | unit: the members' input
        ONLINE_WINDOWS: true                     # members on a window around the crop
        ONLINE_MARGIN: 16                        # the window's margin, pixels
        ONLINE_TARGET_BATCH: 2                   # samples per target call (default: the batch)

The paper's baselines (``TARGET``, default ``midas``)::

    MIDAS:
        TARGET: adl                              # ADL's target from each crop's label: no cache, no ensemble

    MIDAS:
        TARGET: kd                               # kd | average | entropy | confidence: dense
        ONLINE_ENSEMBLE: ensemble.py:members     # required: distillation is built in the training step
        DISTILL_MEMBER: 0                        # kd only: the teacher's index in the ensemble
        # DISTILL_TEMPERATURE: 1.0 (entropy only), DISTILL_LABEL_SCALE: 0.8 (confidence only)

Without the section, training is upstream's.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import Any, Literal

from ..core.checks import check_choice, check_number
from ..distillation import DISTILLATION_METHODS
from ..family import TARGET_NAMES
from ..offline.inference import PRECISIONS
from ..presets import PRESETS

__all__ = ["ESTIMATORS", "NORMALIZATIONS", "MidasConfig", "TargetSource", "attr_dict", "midas_config"]

Estimator = Literal["dme", "soft_argmin"]
#: Where a training batch's target comes from: the cache, the members in the training step, or
#: the label alone (ADL).
TargetSource = Literal["cache", "online", "label"]
#: The ``ESTIMATOR`` choices.
ESTIMATORS: tuple[str, ...] = ("dme", "soft_argmin")
#: The ``ONLINE_NORMALIZE`` choices (what ``midas-loss generate --normalize`` feeds members).
NORMALIZATIONS: tuple[str, ...] = ("imagenet", "unit")
_KEYS = (
    "CACHE_DIR", "ONLINE_ENSEMBLE", "ONLINE_PRECISION", "ONLINE_NORMALIZE", "ONLINE_WINDOWS", "ONLINE_MARGIN",
    "ONLINE_TARGET_BATCH", "PRESET", "HEAD_WEIGHTS",
    "ESTIMATOR", "NUM_SLOTS", "SELF_TEST_SIZE", "TARGET", "DISTILL_MEMBER", "DISTILL_TEMPERATURE",
    "DISTILL_LABEL_SCALE",
)
#: The options of one distillation method each: key -> (the method, what the key is).
_DISTILL_KEYS: dict[str, tuple[str, str]] = {
    "DISTILL_MEMBER": ("kd", "the index of the one member it distils"),
    "DISTILL_TEMPERATURE": ("entropy", "the temperature of its softmax over the members' negative entropies"),
    "DISTILL_LABEL_SCALE": ("confidence", "the Laplace scale of the label distribution it scores the members on"),
}


@dataclasses.dataclass(frozen=True)
class MidasConfig:
    """The parsed ``MIDAS:`` section.

    Attributes:
        cache_dir: Folder of the target cache (``midas-loss generate --out``), mirroring the
            data set's disparity paths relative to its ``DATA_PATH``; None with online targets
            and with ``target="adl"``.
        online_ensemble: Ensemble spec (``path/file.py:fn`` or ``module:fn``, as
            :func:`midas_loss.offline.ensemble.load_ensemble` resolves) whose members build the
            targets in the training step; None with a cache and with ``target="adl"``. For
            ``midas`` exactly one of the two is set; distillation targets need this one; ADL
            neither.
        target: The target (:data:`midas_loss.TARGET_NAMES`): ``midas`` (the paper's),
            ``adl`` (ADL's multi-modal ground truth, built from each crop's label in the loss)
            or one of :data:`midas_loss.DISTILLATION_METHODS` (dense, from the members).
        distill_member: ``kd``'s teacher, an index into the ensemble's members.
        distill_temperature: ``entropy``'s temperature (:class:`midas_loss.DistillationTarget`).
        distill_label_scale: ``confidence``'s Laplace scale of the label distribution.
        online_precision: The members' autocast with online targets (``fp32``: none).
        online_normalize: The members' input with online targets: ``imagenet`` (the default of
            ``midas-loss generate``) or ``unit`` (RGB in [0, 1]).
        online_windows: With online targets, run the members on a window around the crop
            (wider to the left by D, ``online_margin`` on every side, clipped to the image;
            :class:`midas_loss.OnlineTarget`'s rule) rather than on the crop itself.
        online_margin: The window's margin in pixels.
        online_target_batch: Samples whose member volumes are held at once before their target
            is built (None: the whole batch; :class:`midas_loss.OnlineTarget`'s
            ``target_batch_size``).
        preset: Valid-pixel rule of the loss, ``"paper"`` or ``"official"``.
        head_weights: Weight of each captured head (None: the upstream deep-supervision weights).
        estimator: Disparity at evaluation: ``"dme"`` (from the final volume) or
            ``"soft_argmin"`` (upstream's output).
        num_slots: Pad each target to this many slots (None: as stored; the collate function
            pads a batch to its largest K anyway).
        self_test_size: (H, W) of the start-up self-test input (None: the training crop).
    """

    cache_dir: str | None
    preset: str = "paper"
    head_weights: tuple[float, ...] | None = None
    estimator: Estimator = "soft_argmin"
    num_slots: int | None = None
    self_test_size: tuple[int, int] | None = None
    online_ensemble: str | None = None
    online_precision: str = "fp32"
    online_normalize: str = "imagenet"
    online_windows: bool = True
    online_margin: int = 16
    online_target_batch: int | None = None
    target: str = "midas"
    distill_member: int = 0
    distill_temperature: float = 1.0
    distill_label_scale: float = 0.8

    @property
    def online(self) -> bool:
        """Targets built in the training step (``ONLINE_ENSEMBLE``) rather than read."""
        return self.online_ensemble is not None

    @property
    def source(self) -> TargetSource:
        """Where the training targets come from: ``"cache"``, ``"online"`` (the members in the
        training step) or ``"label"`` (ADL: the crop's label alone)."""
        if self.online_ensemble is not None:
            return "online"
        return "cache" if self.cache_dir is not None else "label"

    @property
    def distillation(self) -> bool:
        """A dense distillation target (``kd``, ``average``, ``entropy``, ``confidence``)."""
        return self.target in DISTILLATION_METHODS


def _pair(name: str, value: Any) -> tuple[int, int] | None:
    if value is None:
        return None
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ValueError(f"{name}: expected [height, width], got {value!r}")
    h = int(check_number(f"{name}[0]", value[0], minimum=1, integer=True))
    w = int(check_number(f"{name}[1]", value[1], minimum=1, integer=True))
    return h, w


def _sources(target: str, cache: Any, online: Any) -> None:
    """Refuse target sources that cannot give ``target`` (the messages name the keys)."""
    if cache is not None and online is not None:
        raise ValueError(
            "MIDAS: expected one of CACHE_DIR (targets read from the cache) and ONLINE_ENSEMBLE "
            f"(targets built in the training step), got both: {cache!r} and {online!r}"
        )
    if target == "adl":
        for key, value in (("CACHE_DIR", cache), ("ONLINE_ENSEMBLE", online)):
            if value is not None:
                raise ValueError(
                    f"MIDAS.{key}: expected none with MIDAS.TARGET adl (ADL's target is built from each "
                    f"crop's label in the loss, like the ADL release: no cache, no ensemble), got {value!r}"
                )
        return
    if target in DISTILLATION_METHODS:
        if cache is not None:
            raise ValueError(
                f"MIDAS.CACHE_DIR: expected none with MIDAS.TARGET {target} (a dense distillation target, "
                "about 0.4 GB per SceneFlow image in float32, has no cache); give MIDAS.ONLINE_ENSEMBLE, "
                f"whose members build it in the training step, got CACHE_DIR {cache!r}"
            )
        if online is None:
            raise ValueError(
                f"MIDAS.ONLINE_ENSEMBLE: expected the ensemble spec of the members MIDAS.TARGET {target} "
                "distils (its dense target is built in the training step), got none"
            )
    if online is not None:
        if not isinstance(online, str) or ":" not in online:
            raise ValueError(
                "MIDAS.ONLINE_ENSEMBLE: expected an ensemble spec 'path/to/file.py:fn' or "
                f"'package.module:fn', got {online!r}"
            )
    elif not isinstance(cache, (str, os.PathLike)) or not os.fspath(cache):
        raise ValueError(
            f"MIDAS.CACHE_DIR: expected the target cache folder (or MIDAS.ONLINE_ENSEMBLE), got {cache!r}"
        )


def _baseline_keys(values: Mapping[str, Any], target: str, preset: str) -> tuple[int, float, float]:
    """The keys that depend on ``MIDAS.TARGET``: ``(distill_member, distill_temperature,
    distill_label_scale)``."""
    if target != "midas" and preset != "paper":
        raise ValueError(
            f"MIDAS.PRESET: expected 'paper' with MIDAS.TARGET {target} (the 'official' preset is MIDAS's "
            f"release: its label correction and valid-pixel rule apply to MIDAS targets only), got {preset!r}"
        )
    if target != "midas" and values.get("NUM_SLOTS") is not None:
        what = "a fixed number of slots (its window)" if target == "adl" else "no slots (a dense distribution)"
        raise ValueError(
            f"MIDAS.NUM_SLOTS: expected only with MIDAS.TARGET midas (MIDAS targets differ in K), got "
            f"{values['NUM_SLOTS']!r} with MIDAS.TARGET {target}, whose target has {what}"
        )
    for key, (method, what) in _DISTILL_KEYS.items():
        if key in values and target != method:
            raise ValueError(
                f"MIDAS.{key}: expected only with MIDAS.TARGET {method} ({what}), got {values[key]!r} "
                f"with MIDAS.TARGET {target}"
            )
    member = int(check_number("MIDAS.DISTILL_MEMBER", values.get("DISTILL_MEMBER", 0), minimum=0, integer=True))
    temperature = float(check_number("MIDAS.DISTILL_TEMPERATURE", values.get("DISTILL_TEMPERATURE", 1.0),
                                     minimum=0.0, strict_min=True))
    label_scale = float(check_number("MIDAS.DISTILL_LABEL_SCALE", values.get("DISTILL_LABEL_SCALE", 0.8),
                                     minimum=0.0, strict_min=True))
    return member, temperature, label_scale


def midas_config(section: Mapping[str, Any] | None) -> MidasConfig | None:
    """Parse a config's ``MIDAS:`` section (None or absent: None, upstream training).

    Raises:
        TypeError: The section is not a mapping, or a value has the wrong type.
        ValueError: Unknown keys; for ``TARGET: midas`` neither or both of ``CACHE_DIR`` and
            ``ONLINE_ENSEMBLE``; for ``adl`` either of them; for a distillation target
            ``CACHE_DIR`` or no ``ONLINE_ENSEMBLE``; ``PRESET: official`` or ``NUM_SLOTS``
            with a baseline; a key of another target (``DISTILL_*``, ``ONLINE_*``); or a value
            out of its range. The message names the key (``MIDAS.KEY``), what was expected and
            what was given.
    """
    if section is None:
        return None
    if not isinstance(section, Mapping):
        raise TypeError(f"MIDAS: expected a mapping of settings, got {type(section).__name__}")
    values = {str(k).upper(): v for k, v in section.items()}
    unknown = sorted(set(values) - set(_KEYS))
    if unknown:
        raise ValueError(f"MIDAS: expected keys among {', '.join(_KEYS)}, got unknown {unknown}")
    target = str(check_choice("MIDAS.TARGET", values.get("TARGET", "midas"), TARGET_NAMES))
    cache, online = values.get("CACHE_DIR"), values.get("ONLINE_ENSEMBLE")
    _sources(target, cache, online)
    for key in ("ONLINE_PRECISION", "ONLINE_NORMALIZE", "ONLINE_WINDOWS", "ONLINE_MARGIN", "ONLINE_TARGET_BATCH"):
        if online is None and key in values:
            with_what = "CACHE_DIR" if cache is not None else f"MIDAS.TARGET {target}, which runs no member"
            raise ValueError(f"MIDAS.{key}: expected only with MIDAS.ONLINE_ENSEMBLE, got it with {with_what}")
    precision = str(check_choice("MIDAS.ONLINE_PRECISION", values.get("ONLINE_PRECISION", "fp32"), PRECISIONS))
    normalize = str(check_choice("MIDAS.ONLINE_NORMALIZE", values.get("ONLINE_NORMALIZE", "imagenet"), NORMALIZATIONS))
    windows = values.get("ONLINE_WINDOWS", True)
    if not isinstance(windows, bool):
        raise TypeError(f"MIDAS.ONLINE_WINDOWS: expected true or false, got {windows!r}")
    margin = int(check_number("MIDAS.ONLINE_MARGIN", values.get("ONLINE_MARGIN", 16), minimum=0, integer=True))
    target_batch = values.get("ONLINE_TARGET_BATCH")
    if target_batch is not None:
        target_batch = int(check_number("MIDAS.ONLINE_TARGET_BATCH", target_batch, minimum=1, integer=True))
    preset = str(check_choice("MIDAS.PRESET", values.get("PRESET", "paper"), PRESETS))
    member, temperature, label_scale = _baseline_keys(values, target, preset)
    estimator = str(check_choice("MIDAS.ESTIMATOR", values.get("ESTIMATOR", "soft_argmin"), ESTIMATORS))
    weights = values.get("HEAD_WEIGHTS")
    if weights is not None:
        if isinstance(weights, (str, bytes)) or not hasattr(weights, "__iter__"):
            raise TypeError(f"MIDAS.HEAD_WEIGHTS: expected a list of numbers, got {weights!r}")
        weights = tuple(
            float(check_number(f"MIDAS.HEAD_WEIGHTS[{i}]", w, minimum=0.0))
            for i, w in enumerate(weights)
        )
        if not weights:
            raise ValueError("MIDAS.HEAD_WEIGHTS: expected at least one weight, got []")
    slots = values.get("NUM_SLOTS")
    if slots is not None:
        slots = int(check_number("MIDAS.NUM_SLOTS", slots, minimum=1, integer=True))
    return MidasConfig(
        cache_dir=None if cache is None else os.fspath(cache),
        preset=preset,
        head_weights=weights,
        estimator=estimator,  # type: ignore[arg-type]
        num_slots=slots,
        self_test_size=_pair("MIDAS.SELF_TEST_SIZE", values.get("SELF_TEST_SIZE")),
        online_ensemble=online,
        online_precision=precision,
        online_normalize=normalize,
        online_windows=windows,
        online_margin=margin,
        online_target_batch=target_batch,
        target=target,
        distill_member=member,
        distill_temperature=temperature,
        distill_label_scale=label_scale,
    )


class _AttrDict(dict):  # type: ignore[type-arg]
    """A dict whose keys are also attributes (what OpenStereo's models expect of a config)."""

    def __getattr__(self, name: str) -> Any:
        try:
            return self[name]
        except KeyError as e:
            raise AttributeError(name) from e

    def __setattr__(self, name: str, value: Any) -> None:
        self[name] = value


def attr_dict(value: Any) -> Any:
    """A config tree with attribute access: ``easydict.EasyDict`` (what OpenStereo uses) when
    installed, else an equivalent dict subclass; lists are converted element-wise."""
    try:
        from easydict import EasyDict
    except ImportError:
        return _attr(value)
    return EasyDict(value)


def _attr(value: Any) -> Any:
    if isinstance(value, Mapping):
        return _AttrDict({k: _attr(v) for k, v in value.items()})
    if isinstance(value, list):
        return [_attr(v) for v in value]
    return value
