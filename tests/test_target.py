"""MidasTarget: the whole paper-preset pipeline against the per-pixel references."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from _backends import BACKENDS
from _official_reference import ref_cluster, ref_split
from _reference import algorithm1, cluster_reference

from midas_loss import MidasTarget, midas_target

RNG = np.random.default_rng(3)


def ensemble(m: int, b: int, d: int, h: int, w: int) -> list[torch.Tensor]:
    base = torch.from_numpy(RNG.uniform(0, d, (b, 1, h, w)))
    bins = torch.arange(d, dtype=torch.float64).view(1, d, 1, 1)
    out = []
    for _ in range(m):
        shift = torch.from_numpy(RNG.normal(0, 2, (b, 1, h, w)))
        second = torch.from_numpy(RNG.uniform(0, d, (b, 1, h, w)))
        logits = -(bins - base - shift).abs() / 1.5 + 0.5 * torch.exp(-(bins - second).abs())
        logits = logits + torch.from_numpy(RNG.normal(0, 0.3, (b, d, h, w)))
        out.append(torch.softmax(logits, 1))
    return out


def reference_target(members, disp, max_modes, **kw):
    b_, d, h, w = members[0].shape
    result = {}
    for b in range(b_):
        for y in range(h):
            for x in range(w):
                pts = []
                for m in members:
                    pts += algorithm1(m[b, :, y, x].numpy())[:max_modes]
                result[b, y, x] = cluster_reference(pts, float(disp[b, y, x]), d, **kw)
    return result


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("max_modes", [None, 3, 8])
def test_paper_preset_matches_reference_pipeline(max_modes, backend: str) -> None:
    members = ensemble(3, 2, 48, 3, 4)
    disp = torch.from_numpy(RNG.uniform(1, 47, (2, 3, 4)))
    disp[1, 2, 3] = float("nan")
    target = MidasTarget(max_modes=max_modes, backend=backend)
    assert "backend" not in target.hparams  # the cache metadata does not depend on it
    out = target(members, disp)
    ref = reference_target(members, disp, max_modes)
    for (b, y, x), clusters in ref.items():  # every pixel (tests/test_exact_reference.py: at scale)
        got = out[b, :, :, y, x].numpy()
        if clusters:
            np.testing.assert_allclose(got[: len(clusters)], np.array(clusters), atol=1e-9)
        assert (got[len(clusters) :, 0] == 0).all()


def test_function_and_module_agree_and_stacked_input() -> None:
    members = ensemble(2, 1, 32, 4, 4)
    disp = torch.full((1, 4, 4), 10.0, dtype=torch.float64)
    module = MidasTarget(radius=2.0, label_scale=1.0)
    a = module(members, disp)
    b = midas_target(torch.stack(members), disp, radius=2.0, label_scale=1.0)
    torch.testing.assert_close(a, b)
    assert (a[:, 0, 1] == 10.0).all()  # label cluster centred on the label


def test_hparams_are_json_and_complete() -> None:
    t = MidasTarget(max_modes=4, preset="paper")
    blob = json.loads(json.dumps(t.hparams))
    assert blob["max_modes"] == 4 and blob["preset"] == "paper" and set(blob) >= {
        "eps", "sigma", "radius", "min_pts", "label_weight", "label_scale", "max_clusters", "drop_noise"
    }
    assert "max_modes=4" in repr(t)


def test_label_weight_dominates_alone_label() -> None:
    # Members all agree far from the label: the label forms its own cluster in slot 0.
    d = 64
    p = torch.zeros(1, d, 1, 1, dtype=torch.float64)
    p[0, 40] = 1.0
    out = midas_target([p, p.clone()], torch.tensor([[[10.0]]], dtype=torch.float64))
    np.testing.assert_allclose(out[0, :2, :, 0, 0].numpy(), [[1.0, 10.0, 0.8], [1.0, 40.0, 0.0]])


class TestErrors:
    def test_preset(self) -> None:
        with pytest.raises(ValueError, match="preset: expected one of 'paper', 'official', got 'papers'"):
            MidasTarget(preset="papers")

    def test_backend(self) -> None:
        with pytest.raises(ValueError, match="backend: expected one of 'auto', 'torch', 'numba', got 'gpu'"):
            MidasTarget(backend="gpu")
        with pytest.raises(ValueError, match="backend: expected one of"):
            midas_target([torch.rand(1, 8, 2, 2)], torch.ones(1, 2, 2), backend="cuda")

    def test_members(self) -> None:
        a, b = torch.rand(1, 8, 2, 2), torch.rand(1, 9, 2, 2)
        with pytest.raises(ValueError, match=r"member_probs\[1\]: expected the shape of member_probs\[0\]"):
            midas_target([a, b], torch.zeros(1, 2, 2))
        with pytest.raises(ValueError, match="member_probs: expected at least one ensemble member"):
            midas_target([], torch.zeros(1, 2, 2))
        with pytest.raises(ValueError, match="wrap it in a list"):
            midas_target(a, torch.zeros(1, 2, 2))

    def test_disp(self) -> None:
        a = torch.rand(2, 8, 2, 3)
        with pytest.raises(ValueError, match=r"disp: expected shape \(B, H, W\) = \(2, 2, 3\), got \(1, 2, 3\)"):
            midas_target([a], torch.zeros(1, 2, 3))

    def test_negative_volume(self) -> None:
        a = -torch.rand(1, 8, 2, 2)
        with pytest.raises(ValueError, match=r"member_probs\[0\]: expected non-negative"):
            midas_target([a], torch.zeros(1, 2, 2))


def test_official_preset_matches_independent_reference() -> None:
    members = ensemble(3, 1, 48, 3, 4)
    disp = torch.from_numpy(RNG.uniform(1, 47, (1, 3, 4)))
    disp[0, 2, 3] = float("nan")
    out = MidasTarget(preset="official")(members, disp)
    assert out.shape == (1, 5, 3, 3, 4)  # the release's five slots
    modes = np.concatenate([ref_split(m) for m in members], 1)
    ref = ref_cluster(torch.from_numpy(modes), disp)
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-9)
    assert (out[0, :, 0, 2, 3] == 0).all()  # NaN label: empty slots only


def test_official_knobs_reach_the_rules() -> None:
    members = ensemble(2, 1, 40, 2, 3)
    disp = torch.from_numpy(RNG.uniform(1, 39, (1, 2, 3)))
    target = MidasTarget(preset="official", split_rounds=3, cluster_rounds=4, label_repeats=1)
    out = target(members, disp)
    assert out.shape == (1, 4, 3, 2, 3)
    modes = np.concatenate([ref_split(m, rounds=3) for m in members], 1)
    ref = ref_cluster(torch.from_numpy(modes), disp, reps=1, rounds=4)
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-9)


def test_official_hparams_hold_only_its_knobs() -> None:
    t = MidasTarget(preset="official", eps=2e-3, label_repeats=2)
    blob = json.loads(json.dumps(t.hparams))
    assert blob == {
        "preset": "official",
        "eps": 2e-3,
        "radius": 3.0,
        "min_pts": 2,
        "label_weight": 1.0,
        "label_scale": 0.8,
        "split_rounds": 5,
        "cluster_rounds": 5,
        "label_repeats": 2,
    }
    paper = MidasTarget().hparams
    assert set(paper) == {
        "preset", "eps", "sigma", "radius", "min_pts", "label_weight", "label_scale",
        "max_modes", "max_clusters", "drop_noise",
    }
    members, disp = ensemble(2, 1, 16, 2, 2), torch.full((1, 2, 2), 5.0, dtype=torch.float64)
    torch.testing.assert_close(t(members, disp), midas_target(members, disp, **t.hparams))


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"max_modes": 8}, "max_modes=8"),
        ({"max_clusters": 4}, "max_clusters=4"),
        ({"sigma": 0.01}, "sigma=0.01"),
        ({"drop_noise": False}, "drop_noise=False"),
        ({"max_modes": 8, "sigma": 0.01}, "sigma=0.01, max_modes=8"),
    ],
)
def test_official_rejects_paper_arguments(kwargs, named) -> None:
    msg = rf"preset='official': expected the defaults .* got {re.escape(named)}$"
    with pytest.raises(ValueError, match=msg):
        MidasTarget(preset="official", **kwargs)
    with pytest.raises(ValueError, match=msg):
        midas_target([torch.rand(1, 8, 2, 2)], torch.ones(1, 2, 2), preset="official", **kwargs)


@pytest.mark.parametrize("backend", BACKENDS)
def test_official_backends_agree(backend: str) -> None:
    members, disp = ensemble(3, 2, 24, 3, 5), torch.rand(2, 3, 5, dtype=torch.float64) * 23
    ref = midas_target(members, disp, preset="official", backend="torch")
    out = MidasTarget(preset="official", backend=backend)(members, disp)
    assert torch.equal(out, ref)


@pytest.mark.parametrize("kwargs", [{"split_rounds": 4}, {"cluster_rounds": 6}, {"label_repeats": 2}])
def test_paper_rejects_official_arguments(kwargs) -> None:
    (name, value), = kwargs.items()
    with pytest.raises(ValueError, match=rf"preset='paper': expected the defaults .* got {name}={value}$"):
        MidasTarget(**kwargs)
    with pytest.raises(ValueError, match=rf"got {name}={value}$"):
        midas_target([torch.rand(1, 8, 2, 2)], torch.ones(1, 2, 2), **kwargs)
