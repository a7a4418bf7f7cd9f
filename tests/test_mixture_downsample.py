"""downsample_target: bins summed in groups, pixel blocks averaged over valid pixels."""

from __future__ import annotations

import pytest
import torch

import midas_loss.mixture as mixture
from midas_loss import DownsampleTarget, downsample_target, render_mixture


def _params(b: int = 2, k: int = 3, h: int = 8, w: int = 12, d: int = 16, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    w_ = torch.rand(b, k, h, w, generator=g)
    w_[:, -1] = 0  # an empty slot
    mu = torch.rand(b, k, h, w, generator=g) * (d - 1)
    s = 0.2 + torch.rand(b, k, h, w, generator=g) * 3
    return torch.stack((w_, mu, s), 2)


def _reference(dense: torch.Tensor, valid: torch.Tensor, g: int, p: int) -> torch.Tensor:
    """Block by block: the mean over the valid pixels of each pixel's bin-group sums."""
    b, d, h, w = dense.shape
    grouped = dense.double().reshape(b, d // g, g, h, w).sum(2)
    out = torch.zeros(b, d // g, h // p, w // p, dtype=torch.float64)
    for i in range(h // p):
        for j in range(w // p):
            block = grouped[:, :, i * p : i * p + p, j * p : j * p + p].reshape(b, d // g, -1)
            keep = valid[:, i * p : i * p + p, j * p : j * p + p].reshape(b, 1, -1).double()
            out[:, :, i, j] = (block * keep).sum(2) / keep.sum(2).clamp_min(1)
    return out


def test_matches_the_definition_on_rendered_modes() -> None:
    params = _params()
    valid = torch.rand(2, 8, 12, generator=torch.Generator().manual_seed(1)) > 0.3
    valid[0, :4, :4] = False  # one block without a valid pixel
    out = downsample_target(params, 16, valid_mask=valid)
    ref = _reference(render_mixture(params, 16), valid, 4, 4)
    assert out.shape == (2, 4, 2, 3) and out.dtype == torch.float32
    torch.testing.assert_close(out.double(), ref, atol=1e-6, rtol=1e-5)
    sums = out.sum(1)
    assert float(sums[0, 0, 0]) == 0.0
    torch.testing.assert_close(sums[sums > 0], torch.ones_like(sums[sums > 0]), atol=1e-5, rtol=0)


def test_dense_input_bands_and_module_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    params = _params(h=12, w=8, seed=2).double()
    dense = render_mixture(params, 16)
    whole = downsample_target(params, 16, bin_group=2, pool=2)
    assert whole.dtype == torch.float64
    torch.testing.assert_close(downsample_target(dense, bin_group=2, pool=2), whole)
    monkeypatch.setattr(mixture, "default_chunk_elements", lambda device: 1)  # one band per block row
    torch.testing.assert_close(downsample_target(params, 16, bin_group=2, pool=2), whole)
    torch.testing.assert_close(DownsampleTarget(16, bin_group=2, pool=2)(params), whole)
    # without a mask, the pixels that take part are those whose target has weight
    ref = _reference(dense, dense.sum(1) > 0, 2, 2)
    torch.testing.assert_close(whole, ref)


def test_a_narrow_mode_lands_in_its_group() -> None:
    params = torch.zeros(1, 1, 3, 4, 4)
    params[:, 0, 0], params[:, 0, 1], params[:, 0, 2] = 1.0, 9.0, 0.01  # bin 9 -> group 2
    out = downsample_target(params, 16)
    assert out.shape == (1, 4, 1, 1)
    torch.testing.assert_close(out[0, :, 0, 0], torch.tensor([0.0, 0.0, 1.0, 0.0]), atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_bins": 18}, "bin_group: expected a divisor of the number of bins D = 18"),
        ({"num_bins": 16, "pool": 3}, "pool: expected a divisor of the image size"),
        ({"num_bins": None}, "num_bins: expected D"),
        ({"num_bins": 16, "valid_mask": torch.ones(2, 4, 4, dtype=torch.bool)}, "valid_mask: expected shape"),
    ],
)
def test_errors_name_the_argument(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        downsample_target(_params(), **kwargs)


def test_dense_bins_must_agree() -> None:
    with pytest.raises(ValueError, match="num_bins: expected the dense target's D = 16"):
        downsample_target(torch.rand(1, 16, 4, 4), 12)
    with pytest.raises(ValueError, match="bin_group: expected a divisor of num_bins = 10"):
        DownsampleTarget(10)
