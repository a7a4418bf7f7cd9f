"""The generation loop of one rank for a target built from the label alone (ADL's).

Internal to :mod:`midas_loss.offline` (``generate.py`` drives it). A target whose
``uses_members`` is False (:class:`~midas_loss.adl.ADLTarget`) needs no ensemble and no image:
per sample the disparity is read (by the ``DataLoader``'s workers), the target is built on the
run's device (:func:`.stages.build_label_target`), put in its stored form
(:func:`.stages.finish_target`) and written by a background thread
(:class:`._writer.BackgroundWriter`), the same stages, writer and file format as the
ensemble's targets.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from ..io.filelist import StereoSample
from ._writer import BackgroundWriter, Interval
from .claims import ClaimedSamples
from .samples import LabelReader
from .stages import WriteSettings, build_label_target, finish_target
from .summary import GenerationSummary

__all__ = ["MEMBER_ARGUMENTS", "check_label_only", "run_label_targets"]

#: The arguments of ``generate_targets`` that only concern the members, with their defaults: a
#: label-only target must leave them alone (they would be ignored).
MEMBER_ARGUMENTS: dict[str, object] = {
    "pad_to": 32,
    "precision": "fp32",
    "normalize": "imagenet",
    "target_device": "auto",
    "target_workers": None,
    "max_in_flight": None,
}

#: Where dense targets are trained instead (the refusal's remedy).
_ONLINE = (
    "train it online instead: OnlineTarget(members, num_bins=D, target=...) builds it in the "
    "training step (the adapters: --midas-online; docs/online.md)"
)


def check_label_only(target: nn.Module, ensemble: object, **member_args: object) -> int | None:
    """D of a target built from the label alone (``None``: the target uses the members), after
    refusing what cannot be cached or would be ignored.

    Args:
        target: The run's target.
        ensemble: The run's ensemble argument (must be ``None`` for a label-only target).
        member_args: The run's :data:`MEMBER_ARGUMENTS`, by name.

    Raises:
        ValueError: A dense target (``output_kind == "dense"``: too large to cache, D values
            per pixel); a label-only target without ``num_bins``, with an ensemble, or with a
            member argument away from its default (the message names it).
    """
    name = type(target).__name__
    if getattr(target, "output_kind", "params") == "dense":
        raise ValueError(
            f"target: expected a parameter target (K, 3, H, W) to cache, got the dense {name} "
            f"(D values per pixel: 0.4 GB per 540x960 SceneFlow image at D = 192 in float32); "
            + _ONLINE
        )
    if getattr(target, "uses_members", True):
        return None
    num_bins = getattr(target, "num_bins", None)
    if num_bins is None:
        raise ValueError(
            f"target: expected {name}(num_bins=D): it is built from the label alone, so no "
            "ensemble gives D, got num_bins=None"
        )
    if ensemble is not None:
        raise ValueError(
            f"ensemble: expected None, since {name} is built from the label alone (no member "
            f"runs), got {ensemble!r}"
        )
    for arg, default in MEMBER_ARGUMENTS.items():
        value = member_args.get(arg, default)
        if value != default:
            raise ValueError(
                f"{arg}: expected its default {default!r}, since it only concerns the ensemble's "
                f"members and {name} is built from the label alone (it would be ignored), got {value!r}"
            )
    return int(num_bins)


def run_label_targets(
    target: nn.Module,
    dev: torch.device,
    settings: dict[str, Any],
    todo: list[StereoSample],
    paths: list[str],
    bar: Any,
    *,
    dtype: str,
    compresslevel: int,
    workers: int,
    summary: GenerationSummary,
    fail: Callable[[str, str], None],
    claimed: ClaimedSamples,
) -> None:
    """Build and write the label-only targets of ``todo`` (this rank's share), in order.

    Args:
        target: The target (``uses_members`` False, its ``num_bins`` set).
        dev: Where the targets are built.
        settings: The run's settings stored in every file (their ``num_bins`` is D).
        todo: The samples.
        paths: Their cache files.
        bar: The progress bar (``update(1)`` per sample).
        dtype: Stored dtype.
        compresslevel: DEFLATE level.
        workers: ``DataLoader`` worker processes reading the disparities.
        summary: Where the outcome and the stage times are counted.
        fail: Called with ``(path, error)`` for each failed sample (after counting it).
        claimed: The positions in ``todo`` this process claims (read in that order); each
            claim is released once its sample's outcome is counted.
    """
    num_bins = int(settings["num_bins"])
    ws = WriteSettings(
        settings=settings,
        dtype=dtype,
        compresslevel=compresslevel,
        pad_to=None,
        members=[],
        slots=None,
        label_weight=None,
        label_scale=None,
    )
    loader = torch.utils.data.DataLoader(
        LabelReader(todo), batch_size=None, sampler=claimed, num_workers=workers
    )
    target = target.to(dev)
    building: list[Interval] = []
    with BackgroundWriter(ws, summary, claimed.book, fail) as out:
        for j, disp, err in loader:
            path, sample = paths[j], todo[j]
            if err is not None:
                out.failed(path, f"RuntimeError: {err}")
            else:
                try:
                    t0 = time.monotonic()
                    params = build_label_target(target, disp, dev)
                    stored, stats = finish_target(params, ws)
                    building.append((t0, time.monotonic()))
                    source = {"left": sample.left, "right": sample.right, "disparity": sample.disparity}
                    out.submit(path, stored, num_bins, source, stats)
                except Exception as e:
                    out.failed(path, f"{type(e).__name__}: {e}")
            out.drain(block=False)
            bar.update(1)
        out.drain(block=True)
    summary.target_seconds += sum(b - a for a, b in building)
    summary.write_seconds += sum(b - a for a, b in out.writing)
    summary.target_device = "device"
