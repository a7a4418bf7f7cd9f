"""Registration in OpenStereo's registries: trainers, the data set, the collate function
(internal API).

OpenStereo looks models up in the dict ``stereo.modeling.__all__`` (name -> trainer class) and
data sets in ``stereo.datasets.__all__``; ``stereo.datasets.build_dataloader`` calls the module
global ``custom_collate``. :func:`register` replaces entries there for this process only; no
OpenStereo file changes.

* With a ``MIDAS:`` section, the trainer of ``MODEL.NAME`` becomes a subclass whose
  ``build_model`` attaches the head capture (:func:`midas_loss.openstereo.capture.attach`),
  replaces the model's ``get_loss`` (:class:`midas_loss.openstereo.loss.MidasLoss`) and runs the
  start-up self-test, before upstream's own ``build_model`` (device, SyncBN, DDP, weights).
  With ``MIDAS.ONLINE_ENSEMBLE`` it also loads the members on this rank's device (frozen,
  held by the loss, not by the model: no DDP gradients, checkpoints stay upstream's).
* The data sets: with a cache, OpenStereo's SceneFlow data set becomes one that reads the
  targets; with ``MIDAS.ONLINE_ENSEMBLE`` every data set of ``DATA_INFOS`` keeps the members'
  images; with ``MIDAS.TARGET: adl`` (built from the label in the loss) they stay upstream's.
* ``cpu=True`` (tests, machines without CUDA) makes every trainer run on the CPU: the device
  is ``cpu`` instead of ``cuda:LOCAL_RANK`` and DDP is built without ``device_ids``.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator, Mapping
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from .capture import attach, self_test
from .config import MidasConfig
from .data import (
    CACHE_DATASET,
    check_datasets,
    online_dataset,
    pad_collate,
    target_dataset,
)
from .loss import MidasLoss
from .models import ModelSpec, model_spec
from .online import OnlineTargets, check_online_transforms, load_members

__all__ = ["cpu_process", "midas_trainer", "register", "training_size"]

_DDP = nn.parallel.DistributedDataParallel


class _CpuDDP(_DDP):
    """DDP of a CPU module: ``device_ids`` / ``output_device`` dropped (they are for GPUs)."""

    def __init__(self, module: nn.Module, *args: Any, **kwargs: Any) -> None:
        kwargs.pop("device_ids", None)
        kwargs.pop("output_device", None)
        super().__init__(module, *args, **kwargs)


@contextlib.contextmanager
def _cpu_ddp() -> Iterator[None]:
    saved = nn.parallel.DistributedDataParallel
    nn.parallel.DistributedDataParallel = _CpuDDP  # type: ignore[misc]
    try:
        yield
    finally:
        nn.parallel.DistributedDataParallel = saved  # type: ignore[misc]


@contextlib.contextmanager
def cpu_process() -> Iterator[None]:
    """While active: ``torch.distributed.init_process_group`` uses gloo and
    ``torch.cuda.set_device`` does nothing, so OpenStereo's ``tools/train.py`` (which asks for
    NCCL and a CUDA device) runs on CPUs."""
    init, set_device = dist.init_process_group, torch.cuda.set_device

    def gloo_init(*args: Any, **kwargs: Any) -> Any:
        kwargs["backend"] = "gloo"
        return init(*args[1:] if args else (), **kwargs)

    dist.init_process_group = gloo_init  # type: ignore[assignment]
    torch.cuda.set_device = lambda device: None  # type: ignore[assignment]
    try:
        yield
    finally:
        dist.init_process_group = init  # type: ignore[assignment]
        torch.cuda.set_device = set_device  # type: ignore[assignment]


def training_size(cfgs: Mapping[str, Any]) -> tuple[int, int] | None:
    """The training crop (H, W) of a config's first crop transform, or None."""
    transforms = cfgs["DATA_CONFIG"]["DATA_TRANSFORM"].get("TRAINING") or []
    for t in transforms:
        if t.get("NAME") in ("RandomCrop", "RightBottomCrop") and t.get("SIZE") is not None:
            h, w = t["SIZE"]
            return int(h), int(w)
    return None


def _prepare(model: nn.Module, spec: ModelSpec, midas: MidasConfig, cfgs: Any, device: Any) -> None:
    max_disp = int(cfgs["MODEL"]["MAX_DISP"])
    size = midas.self_test_size or training_size(cfgs) or (256, 512)
    online = None
    if midas.online:  # every rank holds the members (frozen, outside the model and its state dict)
        members = load_members(midas, max_disp, device, size)
        transforms = cfgs["DATA_CONFIG"]["DATA_TRANSFORM"].get("TRAINING") or []
        online = OnlineTargets(members, midas, max_disp, transforms)
    loss = MidasLoss(spec, midas, max_disp, model.get_loss, online)  # type: ignore[arg-type]
    attach(model, spec, estimator=midas.estimator)
    model.get_loss = loss  # type: ignore[method-assign]
    model.to(device)
    self_test(model, spec, max_disp, size, device)


def midas_trainer(base: type, spec: ModelSpec | None, midas: MidasConfig | None, cpu: bool) -> type:
    """A subclass of an OpenStereo trainer with MIDAS (``spec`` and ``midas`` given) and/or on
    the CPU. Without either it is ``base`` itself."""
    if (spec is None or midas is None) and not cpu:
        return base

    class MidasTrainer(base):  # type: ignore[misc, valid-type]
        def __init__(self, args: Any, cfgs: Any, local_rank: Any, *rest: Any) -> None:
            if cpu:
                for key in ("PRETRAINED_MODEL", "CKPT"):
                    value = cfgs["MODEL"].get(key)
                    if value not in (None, "", -1):
                        raise ValueError(
                            f"MODEL.{key}: loading weights is not supported on the CPU "
                            f"(OpenStereo maps them to cuda:LOCAL_RANK), got {value!r}"
                        )
                local_rank = torch.device("cpu")
            super().__init__(args, cfgs, local_rank, *rest)

        def build_model(self, model: nn.Module) -> nn.Module:
            if spec is not None and midas is not None:
                device = self.local_rank if cpu else torch.device("cuda", int(self.local_rank))
                _prepare(model, spec, midas, self.cfgs, device)
            if cpu:
                with _cpu_ddp():
                    return super().build_model(model)
            return super().build_model(model)

    MidasTrainer.__name__ = MidasTrainer.__qualname__ = "Midas" + base.__name__
    return MidasTrainer


def register(cfgs: Mapping[str, Any], midas: MidasConfig | None, *, cpu: bool = False) -> list[str]:
    """Register what a config needs in the imported OpenStereo registries.

    Args:
        cfgs: The whole config (its ``MODEL``, ``DATA_CONFIG``).
        midas: The parsed ``MIDAS:`` section, or None (upstream training).
        cpu: Run every trainer on the CPU.

    Returns:
        What was replaced, as ``"registry:name"`` strings.

    Raises:
        ValueError: ``MIDAS:`` with an unsupported model, DME for a model whose final
            disparity has no volume, weights of the wrong length, (online targets) a
            transform the plug-in does not know, or (a cache) a data set other than
            SceneFlow's. (``MIDAS.DISTILL_MEMBER`` beyond the ensemble is refused when the
            members load, in ``build_model``.)
    """
    modeling = sys.modules["stereo.modeling"]
    datasets = sys.modules["stereo.datasets"]
    name = str(cfgs["MODEL"]["NAME"])
    spec = model_spec(name) if midas is not None else None
    infos = cfgs["DATA_CONFIG"].get("DATA_INFOS") or []
    dataset_names = list(dict.fromkeys(str(info["DATASET"]) for info in infos))
    if midas is not None:
        check_datasets(dataset_names, midas)
    if spec is not None and midas is not None:
        if midas.estimator == "dme" and not spec.member:
            raise ValueError(
                f"MIDAS.ESTIMATOR: {name}'s final disparity does not come from a volume, "
                "so DME cannot replace it; use soft_argmin"
            )
        if midas.online:  # before any member is loaded
            transforms = cfgs["DATA_CONFIG"]["DATA_TRANSFORM"].get("TRAINING") or []
            check_online_transforms([str(t.get("NAME")) for t in transforms], midas.online_windows)
        weights = midas.head_weights or spec.weights
        if len(weights) != spec.heads:
            raise ValueError(
                f"MIDAS.HEAD_WEIGHTS: expected {spec.heads} weights for {name}, got {len(weights)}"
            )
    done = []
    registry = modeling.__all__
    for key in list(registry) if cpu else [name]:
        base = registry.get(key)
        if not isinstance(base, type) or getattr(base, "midas_base", None) is not None:
            continue
        if base.__module__.startswith("midas_loss."):  # a stand-in of an optional model
            continue
        sub = midas_trainer(base, spec if key == name else None, midas, cpu)
        if sub is not base:
            sub.midas_base = base  # type: ignore[attr-defined]
            registry[key] = sub
            done.append(f"stereo.modeling:{key}")
    if midas is not None and midas.source != "label":  # a target from the label needs upstream's data only
        max_disp = int(cfgs["MODEL"]["MAX_DISP"])
        for key in dataset_names if midas.online else [CACHE_DATASET]:
            if key not in datasets.__all__:
                raise ValueError(
                    f"DATA_CONFIG.DATA_INFOS: expected data sets among {sorted(datasets.__all__)}, got {key!r}"
                )
            base = datasets.__all__[key]
            if getattr(base, "midas", None) is None:
                wrap = online_dataset if midas.online else target_dataset
                datasets.__all__[key] = wrap(base, midas, max_disp)
                done.append(f"stereo.datasets:{key}")
        if getattr(datasets.custom_collate, "__wrapped__", None) is None:
            datasets.custom_collate = pad_collate(datasets.custom_collate)
            done.append("stereo.datasets:custom_collate")
    return done
