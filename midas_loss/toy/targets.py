"""The target stage of the mini-pipeline (internal API of the toy pipeline).

Every method of :data:`~midas_loss.toy.config.TARGETS` trains on a target of the family
(:func:`midas_loss.build_target`), made in one of three ways:

* **MIDAS** (``target="midas"``): the real command line, ``midas-loss generate``, writes a
  parameter cache per method, from the members its spec names (the whole ensemble, the
  2-member ablation or a cell of the paper's Table 5 grid): :func:`write_ensemble_module`
  writes the ``--ensemble`` functions, :func:`~midas_loss.toy.runner.generate_targets` runs the
  command.
* **Distillation** (``kd``, ``average``, ``entropy``, ``confidence``) and **ADL** (``adl``):
  cached one ``.npy`` (float32) per training image and method (:func:`write_npy_targets`,
  read back by :func:`~midas_loss.toy.training.read_npy_targets`): dense distributions (D, H, W) from the members, ADL's
  mode parameters (K, 3, H, W) from the label alone. The members run on each whole image as
  generation runs them (:func:`midas_loss.offline.stages.run_members`: the same input
  scaling, padding and precision), and a stored target is exactly ``build_target(name)`` of
  those volumes and that label on those pixels. The toy trains on whole images without
  augmentation, so the image is the training crop and the cached target is the one the step
  would build (ADL's release builds it on the crop; here the crop is the image). Building them
  in the step instead would cost, per step of 8 images at 64x128 on one core, the members'
  forward passes (about 0.3 s, more than the student's step of about 0.2 s) plus the target
  (up to 0.4 s for ``confidence``) or, for ADL, about 1 s; reading 8 cached ones costs a few
  milliseconds (docs/mini_pipeline.md gives the measurement).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..distillation import DISTILLATION_METHODS
from .config import TARGETS, DemoConfig, spec_members
from .runner import report
from .training import load_images, load_members, npy_path

__all__ = [
    "DISTILLATION",
    "NPY_TARGETS",
    "PAD_TO",
    "ensemble_function",
    "write_ensemble_module",
    "write_npy_targets",
]

#: The target names whose targets are dense member distributions.
DISTILLATION: tuple[str, ...] = DISTILLATION_METHODS

#: The target names cached one ``.npy`` per image (:func:`write_npy_targets`).
NPY_TARGETS: tuple[str, ...] = ("adl", *DISTILLATION)

#: Padding multiple of the members' input: ``midas-loss generate``'s default ``--pad-to``, so
#: that the distillation targets see the volumes the MIDAS targets are built from.
PAD_TO = 32


def ensemble_function(method: str) -> str:
    """The name of the function in ``ensemble.py`` that returns the members of ``method``'s
    target (``members``: the whole ensemble; ``two_members``; ``members_<a>x<s>``)."""
    members = TARGETS[method].members
    if members == "all":
        return "members"
    if members == "two":
        return "two_members"
    return f"members_{members[0]}x{members[1]}"


def write_ensemble_module(cfg: DemoConfig, out: Path, checkpoints: dict[tuple[str, int], str]) -> Path:
    """Write ``out/ensemble.py``: ``members()`` (the whole ensemble, ``CHECKPOINTS``) and one
    function per sub-ensemble the methods of ``cfg`` use (``TWO`` / ``two_members()`` for the
    2-member ablation, ``MEMBERS_<a>X<s>`` / ``members_<a>x<s>()`` for the grid).

    Args:
        cfg: The settings.
        out: The output folder.
        checkpoints: (architecture, seed) -> the member's checkpoint, in ensemble order.

    Returns:
        The module's path.
    """
    text = (
        '"""The toy ensemble of the mini-pipeline (written by midas_loss.toy.pipeline)."""\n\n'
        "from midas_loss.toy.training import load_members\n\n"
        f"CHECKPOINTS = {list(checkpoints.values())!r}\n\n\n"
        "def members():\n    return load_members(CHECKPOINTS)\n"
    )
    written = {"members"}
    for m in cfg.methods:
        if m not in TARGETS or TARGETS[m].target != "midas":
            continue
        fn = ensemble_function(m)
        if fn in written:
            continue
        written.add(fn)
        used = spec_members(TARGETS[m].members, cfg.member_archs, cfg.member_seeds)
        paths = [checkpoints[k] for k in used]
        var = "TWO" if fn == "two_members" else fn.upper()
        what = "the 2-member ensemble of the ablation" if fn == "two_members" else (
            f"the {fn.split('_')[1]} ensemble of the grid"
        )
        text += (
            f"\n\n{var} = {paths!r}  # {what}\n\n\n"
            f"def {fn}():\n    return load_members({var})\n"
        )
    path = out / "ensemble.py"
    path.write_text(text)
    return path


def write_npy_targets(
    root: str,
    filelist: str,
    checkpoints: list[str],
    caches: dict[str, str],
    indices: list[int],
    num_bins: int,
) -> int:
    """Build and save the ``.npy`` targets of some training images (a worker's share).

    For each image the members run once when a distillation target is asked for (as
    generation runs them: inputs scaled to [0, 1], padded to :data:`PAD_TO`, float32, on the
    CPU), and each target is ``build_target(name)`` of their volumes and the image's label
    (ADL: ``build_target("adl", num_bins=num_bins)`` of the label alone), written as float32
    ``.npy`` (:func:`~midas_loss.toy.training.npy_path`; to a temporary name, then
    renamed).

    Args:
        root: The data root.
        filelist: The training file list.
        checkpoints: The members' checkpoints, in ensemble order (``kd`` distils the first).
        caches: Target name (:data:`NPY_TARGETS`) -> cache folder (made if missing).
        indices: The images to do.
        num_bins: D.

    Returns:
        The number of images done.

    Shape:
        - each file: (D, H, W) (distillation) or (K, 3, H, W) (ADL)
    """
    from ..family import build_target
    from ..offline.stages import run_members

    targets = {
        name: build_target(name, **({"num_bins": num_bins} if name == "adl" else {}))
        for name in caches
    }
    members = load_members(checkpoints) if set(caches) & set(DISTILLATION) else []
    for folder in caches.values():
        Path(folder).mkdir(parents=True, exist_ok=True)
    lefts, rights, disps = load_images(root, filelist)
    cpu = torch.device("cpu")
    for i in indices:
        vols = None
        if members:
            left = lefts[i].float().div_(255.0)
            right = rights[i].float().div_(255.0)
            vols, _d = run_members(members, left, right, cpu, PAD_TO, None)
        disp = disps[i][None]
        for name, target in targets.items():
            with torch.inference_mode():
                made = target(None if name == "adl" else vols, disp)[0].float().numpy()
            path = npy_path(caches[name], i)
            tmp = path.with_suffix(".tmp.npy")
            np.save(tmp, made)
            os.replace(tmp, path)
        report("targets", 1)
    return len(indices)
