"""What the loss and the DME would launch on an accelerator: ATen operations and host syncs.

Under ``MIDAS_SCHEDULE=device`` CPU tensors take the accelerator's schedule
(:mod:`midas_loss.core.schedule`); meta tensors take it by their device and run no arithmetic,
so they count the large sizes for free (their counts are checked equal to the CPU's, op by op).
:class:`midas_loss.kernels.launches.OpCounter` counts on one thread. The budgets
(docs/performance.md, "Launches on the device schedule"):

* ``MixtureLaplacianCE`` forward + backward, 3 heads: at most 300 operations up to 540x960 at
  B = 2 (D = 192, K = 4), whatever H, W, D and K beyond the chunks the memory budget forces;
* ``DME``: at most 150 (one chunk up to B = 2 at 540x960);
* no host synchronisation in either.
"""

from __future__ import annotations

import itertools

import pytest
import torch

from midas_loss import DME, MixtureLaplacianCE
from midas_loss.kernels import chunks
from midas_loss.kernels.launches import OpCounter

LOSS_BUDGET = 300
DME_BUDGET = 150
WEIGHTS = (0.5, 0.7, 1.0)  # PSMNet's three heads


pytestmark = pytest.mark.usefixtures("device_schedule")  # tests/conftest.py


def _tensor(device: str, *shape: int, scale: float = 1.0) -> torch.Tensor:
    if device == "meta":
        return torch.empty(shape, device="meta")
    return torch.rand(shape) * scale


def _loss_inputs(device: str, b: int, d: int, h: int, w: int, k: int, from_logits: bool):
    preds = [_tensor(device, b, d, h, w) for _ in WEIGHTS]
    if not from_logits and device != "meta":
        preds = [torch.softmax(p * 4, 1) for p in preds]
    params = torch.stack(
        [_tensor(device, b, k, h, w), _tensor(device, b, k, h, w, scale=d), _tensor(device, b, k, h, w)], 2
    )
    disp = _tensor(device, b, h, w, scale=d)
    return [p.requires_grad_() for p in preds], params, disp


def loss_ops(
    device: str, b: int, d: int, h: int, w: int, *, k: int = 4, from_logits: bool = True,
    preset: str = "paper",
) -> OpCounter:
    """Operations of one forward + backward of the 3-head loss (inputs made outside)."""
    preds, params, disp = _loss_inputs(device, b, d, h, w, k, from_logits)
    loss_fn = MixtureLaplacianCE(d, weights=WEIGHTS, from_logits=from_logits, preset=preset)
    with OpCounter() as ops:
        loss_fn(preds, params, disp).backward()
    assert all(p.grad is not None and p.grad.shape == p.shape for p in preds)
    return ops


def dme_ops(device: str, b: int, d: int, h: int, w: int, **kwargs) -> OpCounter:
    prob = _tensor(device, b, d, h, w)
    with OpCounter() as ops:
        out = DME(**kwargs)(prob)
    assert out.shape == (b, h, w)
    return ops


VARIANTS = [(True, "paper"), (False, "paper"), (True, "official"), (False, "official")]


@pytest.mark.parametrize(("from_logits", "preset"), VARIANTS)
@pytest.mark.parametrize(
    ("device", "b", "h", "w"),
    [("cpu", 2, 32, 64), ("meta", 1, 256, 512), ("meta", 2, 256, 512), ("meta", 2, 540, 960)],
)
def test_loss_launch_budget_and_no_sync(device, b, h, w, from_logits, preset) -> None:
    ops = loss_ops(device, b, 192, h, w, from_logits=from_logits, preset=preset)
    assert ops.total <= LOSS_BUDGET, ops.top(15)
    assert ops.syncs == 0, ops.sync_ops


@pytest.mark.parametrize(
    ("device", "b", "h", "w"), [("cpu", 2, 32, 64), ("meta", 2, 256, 512), ("meta", 2, 540, 960)]
)
def test_dme_launch_budget_and_no_sync(device, b, h, w) -> None:
    ops = dme_ops(device, b, 192, h, w)
    assert ops.total <= DME_BUDGET, ops.top(15)
    assert ops.syncs == 0, ops.sync_ops
    assert ops.by_name["_assert_async.msg"] == 1  # the values are still checked, on the device
    assert dme_ops(device, b, 192, h, w, check_values=False).total < ops.total


def test_meta_counts_equal_the_cpu_counts(monkeypatch: pytest.MonkeyPatch) -> None:
    """Meta tensors are a faithful stand-in: the same operations, one by one, with several
    chunks too."""
    monkeypatch.setattr(chunks, "RENDER_DEVICE_ELEMENTS", 2 * 6 * 24 * 16 * 3)  # 3 rows a chunk
    monkeypatch.setattr(chunks, "DME_DEVICE_ELEMENTS", 2 * 24 * 16 * 4)
    for from_logits, preset in VARIANTS:
        cpu = loss_ops("cpu", 2, 24, 8, 16, from_logits=from_logits, preset=preset)
        assert cpu.by_name == loss_ops("meta", 2, 24, 8, 16, from_logits=from_logits, preset=preset).by_name
    assert dme_ops("cpu", 2, 24, 8, 16).by_name == dme_ops("meta", 2, 24, 8, 16).by_name


def test_counts_do_not_grow_with_the_sizes() -> None:
    """With one chunk, H, W, D, K and B change no count."""
    base = loss_ops("cpu", 2, 24, 8, 16).total
    for b, d, h, w, k in [(2, 24, 16, 32, 4), (2, 96, 8, 16, 4), (2, 24, 8, 16, 1), (2, 24, 8, 16, 9), (1, 24, 8, 16, 4)]:
        assert loss_ops("cpu", b, d, h, w, k=k).total == base, (b, d, h, w, k)
    base = dme_ops("cpu", 2, 24, 8, 16).total
    for b, d, h, w in [(2, 24, 16, 32), (2, 96, 8, 16), (1, 5, 8, 16), (3, 24, 5, 7)]:
        assert dme_ops("cpu", b, d, h, w).total == base, (b, d, h, w)


def test_each_chunk_costs_a_fixed_number_of_operations(monkeypatch: pytest.MonkeyPatch) -> None:
    """Beyond the first chunk (which also pays for splitting the operands), every chunk adds the
    same operations: 6 to render the target and 3 per head in forward, 6 + 1 and 4 per head in
    backward (logits)."""
    per_row = 2 * (4 + 2) * 24 * 16  # the work space of one row, B (K + 2) D W
    counts = []
    for rows in (12, 6, 4, 3):  # 1, 2, 3, 4 chunks of H = 12
        monkeypatch.setattr(chunks, "RENDER_DEVICE_ELEMENTS", per_row * rows)
        counts.append(loss_ops("cpu", 2, 24, 12, 16).total)
    steps = [b - a for a, b in itertools.pairwise(counts[1:])]  # the first chunk is apart
    assert steps == [6 + 3 * 3 + 6 + 1 + 4 * 3] * 2, counts


def test_the_schedules_agree_to_the_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    """The accelerator's schedule and the CPU's do the same arithmetic: with the same rows per
    chunk (here 3 of 8), the same values to the bit. (Other chunkings move the last bits only:
    the CPU's vectorized kernels round a row's tail elements their own way.)"""
    b, d, h, w, k = 2, 24, 8, 16, 3
    monkeypatch.setattr(chunks, "RENDER_CPU_ELEMENTS", b * k * d * w * 3)  # the scratch
    monkeypatch.setattr(chunks, "RENDER_DEVICE_ELEMENTS", b * (k + 2) * d * w * 3)  # work space
    monkeypatch.setattr(chunks, "DME_CPU_ELEMENTS", b * d * w * 3)
    monkeypatch.setattr(chunks, "DME_DEVICE_ELEMENTS", b * d * w * 3)
    results = {}
    for schedule in ("auto", "device"):
        monkeypatch.setenv("MIDAS_SCHEDULE", schedule)
        torch.manual_seed(0)
        out = []
        for from_logits, preset in VARIANTS:
            preds, params, disp = _loss_inputs("cpu", b, d, h, w, k, from_logits)
            loss = MixtureLaplacianCE(d, weights=WEIGHTS, from_logits=from_logits, preset=preset)(
                preds, params, disp
            )
            loss.backward()
            out += [loss.detach(), *(p.grad for p in preds)]
        out.append(DME()(torch.softmax(torch.randn(b, d, h, w) * 3, 1)))
        results[schedule] = out
    for x, y in zip(results["auto"], results["device"], strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


def test_bad_volume_still_raises_without_a_sync() -> None:
    """Under the device schedule the DME checks values with ``torch._assert_async``; on a CPU
    tensor a failure is the CPU schedule's detailed ValueError."""
    with pytest.raises(ValueError, match=r"prob: expected non-negative probabilities, got minimum -1"):
        DME()(-torch.ones(1, 4, 2, 2))
    with pytest.raises(ValueError, match=r"prob: expected finite values, got 1 NaN/inf"):
        DME()(torch.tensor([1.0, float("nan")]).view(1, 2, 1, 1))
    DME(check_values=False)(-torch.ones(1, 4, 2, 2))
