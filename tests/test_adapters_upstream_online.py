"""Opt-in: ``--midas-online`` in the real patched checkouts (``MIDAS_PSMNET``, ``MIDAS_GWCNET``,
``MIDAS_PCWNET``; skipped without them), with the data, stand-ins and driver of
tests/test_adapters_upstream.py.

The patched SceneFlow dataset yields the uncropped images and the crop's window; the repository's
own training step builds the target with two block-matching members and one randomly initialised
upstream member of the same repository (imported in isolation: its volumes never reach the
student's capture), then trains on it: finite losses that decrease on a fixed batch. The
``--midas-online-*`` options go through the patched argument parser (margin 8, one sample per
target call). ``--loss distill`` with each ``--distill-method`` trains on the dense target the same
members build in the step.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from test_adapters_upstream import (
    _ENSEMBLE,
    _SAMPLES,
    MAXDISP,
    _apply,
    _checkout,
    _flags,
    _gwc,
    _run,
    _write_data,
    _write_stubs,
)

from midas_loss.io import read_pfm
from midas_loss.io.images import image_to_tensor

pytestmark = pytest.mark.filterwarnings("ignore")
STEPS = 2


def _ensemble(tmp: Path, name: str, repo: Path) -> str:
    model = "" if name == "psmnet" else ", model='gwcnet-gc'"
    text = _ENSEMBLE + (
        f"\nfrom midas_loss.adapters import {name}\n\n"
        "def members():\n"
        "    torch.manual_seed(0)\n"
        f"    return ensemble() + [{name}.member(None, repo={str(repo)!r}, maxdisp={MAXDISP}{model})]\n"
    )
    (tmp / "online_ensemble.py").write_text(text)
    return f"{tmp / 'online_ensemble.py'}:members"


@pytest.mark.parametrize(
    ("name", "env"),
    [("psmnet", "MIDAS_PSMNET"), ("gwcnet", "MIDAS_GWCNET"), ("pcwnet", "MIDAS_PCWNET")],
)
def test_online_training_step(name: str, env: str, tmp_path: Path) -> None:
    src = _checkout(env)
    data = tmp_path / "data"
    _write_data(data)
    repo = tmp_path / name
    shutil.copytree(src, repo, symlinks=True)
    _write_stubs(tmp_path / "stubs")
    _apply(name, repo)
    flags = [*_flags(name, data, tmp_path), "--cpu", "--loss", "midas", "--midas-online",
             _ensemble(tmp_path, name, src), "--midas-online-margin", "8", "--midas-online-target-batch", "1"]
    _run(tmp_path, repo, "batch", flags, batch="online_batch.pt")
    batch = torch.load(tmp_path / "online_batch.pt", weights_only=False)
    if isinstance(batch, dict):
        left, disp, entries = batch["left"], batch["disparity"], batch["midas_target"]
    else:
        left, disp, entries = batch[0], batch[2], batch[3]
    assert sorted(entries) == ["crop", "left", "right"]
    assert entries["left"].dtype == torch.uint8 and entries["left"].shape[1:] == (540, 960, 3)
    y0, x0, h, w = entries["crop"][0].tolist()
    assert (h, w) == tuple(disp.shape[-2:]) == (256, 512)
    pfm = _SAMPLES[0][2] if name == "psmnet" else _gwc(_SAMPLES[0][2])
    np.testing.assert_array_equal(disp[0].numpy(), read_pfm(data / pfm)[y0 : y0 + h, x0 : x0 + w])
    crop = image_to_tensor(entries["left"][0, y0 : y0 + h, x0 : x0 + w].numpy())
    if name == "pcwnet":  # the student's images are colour-jittered, the members' are not
        assert not torch.equal(left[0], crop)
    else:
        torch.testing.assert_close(left[0], crop, rtol=0, atol=1e-6)
    out = _run(tmp_path, repo, "step", flags, steps=STEPS, batch="online_batch.pt")
    losses = out["losses"]
    print(name, losses)
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]


@pytest.mark.parametrize("method", ["kd", "average", "entropy", "confidence"])
@pytest.mark.parametrize(
    ("name", "env"),
    [("psmnet", "MIDAS_PSMNET"), ("gwcnet", "MIDAS_GWCNET"), ("pcwnet", "MIDAS_PCWNET")],
)
def test_distillation_training_step(name: str, env: str, method: str, tmp_path: Path) -> None:
    """``--loss distill --distill-method METHOD``: the members' dense target (B, D, h, w) built in
    the repository's own training step, then trained on: finite losses that decrease."""
    src = _checkout(env)
    data = tmp_path / "data"
    _write_data(data)
    repo = tmp_path / name
    shutil.copytree(src, repo, symlinks=True)
    _write_stubs(tmp_path / "stubs")
    _apply(name, repo)
    flags = [*_flags(name, data, tmp_path), "--cpu", "--loss", "distill", "--distill-method", method,
             "--midas-online", _ensemble(tmp_path, name, src), "--midas-online-margin", "8"]
    _run(tmp_path, repo, "batch", flags, batch="distill_batch.pt")
    batch = torch.load(tmp_path / "distill_batch.pt", weights_only=False)
    entries = batch["midas_target"] if isinstance(batch, dict) else batch[3]
    assert sorted(entries) == ["crop", "left", "right"]  # the same online entries as --loss midas
    out = _run(tmp_path, repo, "step", flags, steps=STEPS, batch="distill_batch.pt")
    losses = out["losses"]
    print(name, method, losses)
    assert all(np.isfinite(losses)) and losses[-1] < losses[0]
