"""midas_loss.openstereo pieces that need no OpenStereo tree: config, transforms, the grid
window, collation, the loss under autocast, the commit check and the stand-ins."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from midas_loss import mixture_laplacian_ce
from midas_loss.openstereo import (
    LOGITS_KEY,
    MODELS,
    PINNED_COMMIT,
    TARGET_KEY,
    CheckoutError,
    MidasLoss,
    check_checkout,
    check_transforms,
    midas_config,
    model_spec,
    stub_optional_models,
)
from midas_loss.openstereo.data import pad_collate
from midas_loss.openstereo.grid import GRID_KEY, grid_window
from midas_loss.openstereo.upstream import OPTIONAL_TRAINERS


def test_config_defaults_lower_case_and_errors() -> None:
    cfg = midas_config({"cache_dir": "/c", "Estimator": "dme", "HEAD_WEIGHTS": [1, 2, 3]})
    assert cfg is not None and (cfg.cache_dir, cfg.preset, cfg.estimator) == ("/c", "paper", "dme")
    assert cfg.head_weights == (1.0, 2.0, 3.0) and cfg.num_slots is None
    assert midas_config(None) is None
    with pytest.raises(ValueError, match=r"MIDAS: expected keys among .* got unknown \['CACHE'\]"):
        midas_config({"CACHE": "/c"})
    with pytest.raises(ValueError, match=r"MIDAS.CACHE_DIR: expected the target cache folder \(or MIDAS.ONLINE_ENSEMBLE\), got None"):
        midas_config({"PRESET": "paper"})
    with pytest.raises(ValueError, match=r"MIDAS.PRESET: expected one of 'paper', 'official', got 'x'"):
        midas_config({"CACHE_DIR": "/c", "PRESET": "x"})
    with pytest.raises(ValueError, match=r"MIDAS.SELF_TEST_SIZE: expected \[height, width\]"):
        midas_config({"CACHE_DIR": "/c", "SELF_TEST_SIZE": 64})
    with pytest.raises(ValueError, match=r"MODEL.NAME: MIDAS supports PSMNet, GwcNet, MSNet2D, MSNet3D, IGEV"):
        model_spec("STTR")


def test_online_config_keys() -> None:
    cfg = midas_config({"ONLINE_ENSEMBLE": "ens.py:members", "online_precision": "bf16"})
    assert cfg is not None and cfg.online and cfg.cache_dir is None
    assert (cfg.online_precision, cfg.online_normalize) == ("bf16", "imagenet")
    assert not midas_config({"CACHE_DIR": "/c"}).online  # type: ignore[union-attr]
    with pytest.raises(ValueError, match=r"MIDAS: expected one of CACHE_DIR .* got both: '/c' and 'e.py:m'"):
        midas_config({"CACHE_DIR": "/c", "ONLINE_ENSEMBLE": "e.py:m"})
    with pytest.raises(ValueError, match=r"MIDAS.ONLINE_ENSEMBLE: expected an ensemble spec .* got 'ens.py'"):
        midas_config({"ONLINE_ENSEMBLE": "ens.py"})
    with pytest.raises(ValueError, match=r"MIDAS.ONLINE_NORMALIZE: expected only with MIDAS.ONLINE_ENSEMBLE"):
        midas_config({"CACHE_DIR": "/c", "ONLINE_NORMALIZE": "unit"})
    with pytest.raises(ValueError, match=r"MIDAS.ONLINE_PRECISION: expected one of 'fp32', 'bf16', 'fp16', got 'x'"):
        midas_config({"ONLINE_ENSEMBLE": "e.py:m", "ONLINE_PRECISION": "x"})


def test_target_config_keys() -> None:
    """MIDAS.TARGET and where each target comes from; the distillation keys."""
    cfg = midas_config({"CACHE_DIR": "/c"})
    assert cfg is not None and (cfg.target, cfg.source, cfg.distillation) == ("midas", "cache", False)
    adl = midas_config({"target": "adl", "HEAD_WEIGHTS": [1, 1, 1], "ESTIMATOR": "dme"})
    assert adl is not None and (adl.target, adl.source, adl.cache_dir, adl.online_ensemble) == ("adl", "label", None, None)
    for method in ("kd", "average", "entropy", "confidence"):
        c = midas_config({"TARGET": method, "ONLINE_ENSEMBLE": "e.py:m", "ONLINE_TARGET_BATCH": 1})
        assert c is not None and (c.target, c.source, c.distillation) == (method, "online", True)
        assert (c.distill_member, c.distill_temperature, c.distill_label_scale, c.online_target_batch) == (0, 1.0, 0.8, 1)
    kd = midas_config({"TARGET": "kd", "ONLINE_ENSEMBLE": "e.py:m", "DISTILL_MEMBER": 2})
    entropy = midas_config({"TARGET": "entropy", "ONLINE_ENSEMBLE": "e.py:m", "DISTILL_TEMPERATURE": 2})
    confidence = midas_config({"TARGET": "confidence", "ONLINE_ENSEMBLE": "e.py:m", "distill_label_scale": 1.5})
    assert kd is not None and entropy is not None and confidence is not None
    assert (kd.distill_member, entropy.distill_temperature, confidence.distill_label_scale) == (2, 2.0, 1.5)
    from midas_loss.openstereo.targets import target_module

    assert target_module(kd, 8).hparams == {"target": "kd", "member": 2}
    assert target_module(entropy, 8).hparams == {"target": "entropy", "temperature": 2.0}
    assert target_module(confidence, 8).hparams == {"target": "confidence", "label_scale": 1.5}
    assert target_module(midas_config({"TARGET": "adl"}), 8).num_bins == 8  # type: ignore[arg-type]
    online_midas = midas_config({"TARGET": "midas", "ONLINE_ENSEMBLE": "e.py:m", "PRESET": "official"})
    assert online_midas is not None and online_midas.source == "online"


@pytest.mark.parametrize(("section", "message"), [
    ({"TARGET": "mixture", "CACHE_DIR": "/c"},
     r"MIDAS.TARGET: expected one of 'midas', 'adl', 'kd', 'average', 'entropy', 'confidence', got 'mixture'"),
    ({"TARGET": "adl", "CACHE_DIR": "/c"},
     r"MIDAS.CACHE_DIR: expected none with MIDAS.TARGET adl \(ADL's target is built from each crop's label in "
     r"the loss, like the ADL release: no cache, no ensemble\), got '/c'"),
    ({"TARGET": "adl", "ONLINE_ENSEMBLE": "e.py:m"},
     r"MIDAS.ONLINE_ENSEMBLE: expected none with MIDAS.TARGET adl .* got 'e.py:m'"),
    ({"TARGET": "adl", "PRESET": "official"},
     r"MIDAS.PRESET: expected 'paper' with MIDAS.TARGET adl .* got 'official'"),
    ({"TARGET": "adl", "ONLINE_MARGIN": 4},
     r"MIDAS.ONLINE_MARGIN: expected only with MIDAS.ONLINE_ENSEMBLE, got it with MIDAS.TARGET adl, which runs no member"),
    ({"TARGET": "adl", "NUM_SLOTS": 9},
     r"MIDAS.NUM_SLOTS: expected only with MIDAS.TARGET midas .* got 9 with MIDAS.TARGET adl, whose target has a "
     r"fixed number of slots"),
    ({"TARGET": "kd", "CACHE_DIR": "/c"},
     r"MIDAS.CACHE_DIR: expected none with MIDAS.TARGET kd \(a dense distillation target, about 0.4 GB per "
     r"SceneFlow image in float32, has no cache\); give MIDAS.ONLINE_ENSEMBLE, .* got CACHE_DIR '/c'"),
    ({"TARGET": "average"},
     r"MIDAS.ONLINE_ENSEMBLE: expected the ensemble spec of the members MIDAS.TARGET average distils .* got none"),
    ({"TARGET": "entropy", "CACHE_DIR": "/c", "ONLINE_ENSEMBLE": "e.py:m"},
     r"MIDAS: expected one of CACHE_DIR .* got both"),
    ({"TARGET": "confidence", "ONLINE_ENSEMBLE": "e.py"}, r"MIDAS.ONLINE_ENSEMBLE: expected an ensemble spec"),
    ({"TARGET": "confidence", "ONLINE_ENSEMBLE": "e.py:m", "PRESET": "official"},
     r"MIDAS.PRESET: expected 'paper' with MIDAS.TARGET confidence .* got 'official'"),
    ({"TARGET": "average", "ONLINE_ENSEMBLE": "e.py:m", "NUM_SLOTS": 4},
     r"MIDAS.NUM_SLOTS: expected only with MIDAS.TARGET midas .* got 4 with MIDAS.TARGET average, whose target has "
     r"no slots"),
    ({"TARGET": "average", "ONLINE_ENSEMBLE": "e.py:m", "DISTILL_MEMBER": 1},
     r"MIDAS.DISTILL_MEMBER: expected only with MIDAS.TARGET kd \(the index of the one member it distils\), "
     r"got 1 with MIDAS.TARGET average"),
    ({"CACHE_DIR": "/c", "DISTILL_MEMBER": 0},
     r"MIDAS.DISTILL_MEMBER: expected only with MIDAS.TARGET kd .* got 0 with MIDAS.TARGET midas"),
    ({"TARGET": "adl", "DISTILL_TEMPERATURE": 2.0},
     r"MIDAS.DISTILL_TEMPERATURE: expected only with MIDAS.TARGET entropy \(the temperature of its softmax over "
     r"the members' negative entropies\), got 2.0 with MIDAS.TARGET adl"),
    ({"TARGET": "kd", "ONLINE_ENSEMBLE": "e.py:m", "DISTILL_TEMPERATURE": 2.0},
     r"MIDAS.DISTILL_TEMPERATURE: expected only with MIDAS.TARGET entropy .* with MIDAS.TARGET kd"),
    ({"TARGET": "average", "ONLINE_ENSEMBLE": "e.py:m", "DISTILL_LABEL_SCALE": 1.0},
     r"MIDAS.DISTILL_LABEL_SCALE: expected only with MIDAS.TARGET confidence \(the Laplace scale of the label "
     r"distribution .*\), got 1.0 with MIDAS.TARGET average"),
    ({"TARGET": "confidence", "ONLINE_ENSEMBLE": "e.py:m", "DISTILL_LABEL_SCALE": -1.0},
     r"MIDAS.DISTILL_LABEL_SCALE: expected a value > 0.0, got -1.0"),
    ({"TARGET": "kd", "ONLINE_ENSEMBLE": "e.py:m", "DISTILL_MEMBER": -1}, r"MIDAS.DISTILL_MEMBER: expected .*-1"),
    ({"TARGET": "kd", "ONLINE_ENSEMBLE": "e.py:m", "DISTILL_MEMBER": 0.5}, r"MIDAS.DISTILL_MEMBER: expected .*0.5"),
    ({"TARGET": "entropy", "ONLINE_ENSEMBLE": "e.py:m", "DISTILL_TEMPERATURE": 0},
     r"MIDAS.DISTILL_TEMPERATURE: expected .*, got 0"),
])
def test_target_config_refusals(section: dict, message: str) -> None:
    with pytest.raises((ValueError, TypeError), match=message):  # TypeError: a number of the wrong type
        midas_config(section)


def test_input_map_undoes_the_configs_normalisation() -> None:
    from midas_loss.io.images import image_to_tensor
    from midas_loss.openstereo.online import input_map

    raw = np.random.default_rng(0).integers(0, 256, (4, 5, 3), dtype=np.uint8)
    x = torch.from_numpy(raw).permute(2, 0, 1).float()[None]
    norm = {"NAME": "NormalizeImage", "MEAN": [0.4, 0.5, 0.6], "STD": [0.2, 0.3, 0.25]}
    cases = {
        "none": ([], x),
        "NormalizeImage": ([norm], (x / 255 - torch.tensor(norm["MEAN"]).view(3, 1, 1)) / torch.tensor(norm["STD"]).view(3, 1, 1)),
        "NormalizeToMinusOneOne": ([{"NAME": "NormalizeToMinusOneOne"}], 2 * x / 255 - 1),
    }
    for what, (transforms, student) in cases.items():
        for normalize in ("imagenet", "unit"):
            scale, shift = input_map([{"NAME": "ToTensor"}, *transforms], normalize)
            torch.testing.assert_close(student * scale + shift, image_to_tensor(raw, normalize)[None],  # type: ignore[arg-type]
                                       atol=1e-5, rtol=0, msg=f"{what}, {normalize}")


def test_transforms_that_move_pixels_without_the_target_are_refused() -> None:
    check_transforms(["RandomCrop", "TransposeImage", "ToTensor", "NormalizeImage", "StereoColorJitter"])
    with pytest.raises(ValueError, match=r"RandomFlip \(flips the images and the disparity only\)"):
        check_transforms(["RandomCrop", "RandomFlip"])
    with pytest.raises(ValueError, match=r"MyWarp \(is not known to keep"):
        check_transforms(["MyWarp"])


def test_crop_window_reads_the_grid_and_catches_moves() -> None:
    rows, cols = np.meshgrid(np.arange(10), np.arange(20), indexing="ij")
    grid = np.stack((rows, cols), -1)[3:7, 5:13]
    assert grid_window(torch.from_numpy(grid).float(), (4, 8)) == (3, 5, 4, 8)
    with pytest.raises(RuntimeError, match=r"flipped, scaled or padded"):
        grid_window(grid[:, ::-1], (4, 8))
    with pytest.raises(RuntimeError, match=rf"{GRID_KEY}: expected the disparity's window \(5, 8, 2\)"):
        grid_window(grid, (5, 8))


def test_collate_pads_targets_to_one_k() -> None:
    seen = []

    def upstream(batch: list[dict], concat_dataset: object = None) -> list[dict]:
        seen.append(concat_dataset)
        return torch.utils.data.default_collate(batch)

    a, b = torch.rand(1, 3, 2, 2), torch.rand(3, 3, 2, 2)
    out = pad_collate(upstream)([{TARGET_KEY: a}, {TARGET_KEY: b}], concat_dataset="ds")
    assert out[TARGET_KEY].shape == (2, 3, 3, 2, 2) and seen == ["ds"]
    torch.testing.assert_close(out[TARGET_KEY][0, 1:], torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand(2, 3, 2, 2))


def _batch(b: int = 2, d: int = 16, h: int = 8, w: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    disp = 1 + torch.rand(b, h, w, generator=g) * (d - 3)
    target = torch.zeros(b, 2, 3, h, w)
    target[:, :, 2] = 1.0
    target[:, 0, 0], target[:, 0, 1] = 1.0, disp
    return disp, target


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_loss_is_float32_and_finite_under_autocast(dtype: torch.dtype) -> None:
    spec = MODELS["GwcNet"]
    cfg = midas_config({"CACHE_DIR": "/c"})
    disp, target = _batch()
    # logits far outside what a float16 softmax survives
    logits = [(torch.randn(2, 16, 8, 8) * 3e3).requires_grad_() for _ in range(4)]
    preds = {LOGITS_KEY: [lg.to(dtype) for lg in logits], "disp_preds": [disp.clone().requires_grad_() for _ in range(4)]}
    loss_fn = MidasLoss(spec, cfg, 16, upstream=lambda p, d: pytest.fail("no kept terms for GwcNet"))
    with torch.autocast("cpu", dtype=dtype):
        loss, info = loss_fn(preds, {"disp": disp, TARGET_KEY: target})
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(lg.grad).all() and lg.grad.abs().sum() > 0 for lg in logits)
    ref = mixture_laplacian_ce([lg.detach().to(dtype).double() for lg in logits], target.double(), disp.double(),
                               (disp < 16) & (disp > 0), weights=spec.weights, from_logits=True)
    assert abs(float(loss.detach()) - float(ref)) < 1e-3 * max(1.0, abs(float(ref)))
    assert info["scalar/train/loss_midas"] == pytest.approx(float(loss.detach()), rel=1e-6)


def test_igev_loss_keeps_the_gru_terms_and_pools_the_target() -> None:
    spec = MODELS["IGEV"]
    disp, target = _batch(h=16, w=16)
    calls = []

    def upstream(preds: dict, data: dict) -> tuple[torch.Tensor, dict]:
        calls.append(preds)
        init_term = (preds["init_disp"][:, 0] - data["disp"]).abs().sum()  # 0 when replaced
        return init_term + preds["disp_preds"][0].sum() * 0 + 2.5, {"scalar/train/loss_disp": 0.0}

    init = torch.rand(2, 1, 16, 16, requires_grad=True)
    logits = torch.randn(2, 4, 4, 4, requires_grad=True)
    loss_fn = MidasLoss(spec, midas_config({"CACHE_DIR": "/c"}), 16, upstream)
    loss, _ = loss_fn({LOGITS_KEY: [logits], "init_disp": init, "disp_preds": [init * 2]}, {"disp": disp, TARGET_KEY: target})
    assert LOGITS_KEY not in calls[0] and calls[0]["init_disp"].shape == (2, 1, 16, 16)
    from midas_loss import downsample_target

    coarse = downsample_target(target, 16, valid_mask=(disp > 0) & (disp < 16))
    ce = mixture_laplacian_ce(logits.detach(), coarse, from_logits=True)
    assert float(loss.detach()) == pytest.approx(float(ce) + 2.5, rel=1e-5)
    loss.backward()
    assert init.grad is not None and float(init.grad.abs().sum()) == 0.0  # in the graph, weight 0
    with pytest.raises(ValueError, match=r"MIDAS.PRESET: IGEV is supervised at 1/4 resolution"):
        MidasLoss(spec, midas_config({"CACHE_DIR": "/c", "PRESET": "official"}), 16, upstream)
    with pytest.raises(ValueError, match=r"MIDAS.HEAD_WEIGHTS: expected 1 weights for IGEV"):
        MidasLoss(spec, midas_config({"CACHE_DIR": "/c", "HEAD_WEIGHTS": [1, 1]}), 16, upstream)


def test_adl_loss_is_built_from_the_label() -> None:
    """MIDAS.TARGET adl: the loss builds ADL's target from the batch's label and trains it with
    MixtureLaplacianCE(normalize=False); IGEV's coarse head gets it rendered that way, pooled."""
    from midas_loss import (
        ADLTarget,
        DistributionCE,
        MixtureLaplacianCE,
        adl_target,
        downsample_target,
        render_mixture,
    )

    spec = MODELS["GwcNet"]
    disp, _ = _batch()
    disp[0, :, 1:7] = 0.0  # sparse: columns 0 and 7 have no other valid label in their (reflect-padded) window
    loss_fn = MidasLoss(spec, midas_config({"TARGET": "adl"}), 16, upstream=lambda p, d: pytest.fail("no kept terms"))
    assert isinstance(loss_fn.target, ADLTarget) and loss_fn.online is None
    logits = [torch.randn(2, 16, 8, 8, requires_grad=True) for _ in range(4)]
    loss, _ = loss_fn({LOGITS_KEY: logits, "disp_preds": [disp] * 4}, {"disp": disp})
    mask = (disp > 0) & (disp < 16)
    want = adl_target(disp, 16)
    torch.testing.assert_close(want[0, :, 0][:, :, [0, 7]].sum(0), torch.full((8, 2), 0.8))  # the release's 0.8
    ref = MixtureLaplacianCE(16, weights=spec.weights, from_logits=True, normalize=False)(logits, want, disp, mask)
    assert float(loss.detach()) == pytest.approx(float(ref.detach()), rel=1e-6)
    normalized = MixtureLaplacianCE(16, weights=spec.weights, from_logits=True)(logits, want, disp, mask)
    assert abs(float(normalized.detach()) - float(ref.detach())) > 1e-3  # the release's weights: not divided by their sum
    loss.backward()
    assert all(lg.grad is not None and lg.grad.abs().sum() > 0 for lg in logits)

    igev = MidasLoss(MODELS["IGEV"], midas_config({"TARGET": "adl"}), 16,
                     upstream=lambda p, d: (p["init_disp"].sum() * 0, {}))
    disp16, _ = _batch(h=16, w=16)
    coarse_logits = torch.randn(2, 4, 4, 4)
    init = torch.rand(2, 1, 16, 16)
    loss, _ = igev({LOGITS_KEY: [coarse_logits], "init_disp": init, "disp_preds": [init]}, {"disp": disp16})
    mask16 = (disp16 > 0) & (disp16 < 16)
    dense = render_mixture(adl_target(disp16, 16), 16, normalize=False)
    coarse = downsample_target(dense, 16, valid_mask=mask16)
    ref = DistributionCE(4, from_logits=True)(coarse_logits, coarse)
    assert float(loss) == pytest.approx(float(ref), rel=1e-5)


class _DenseTargets:
    """What OnlineTargets gives the loss with a distillation target: its construction and the
    batch's dense target (here from fixed member volumes)."""

    def __init__(self, method: str, volumes: list[torch.Tensor]) -> None:
        from midas_loss import DistillationTarget

        self.target = DistillationTarget(method)
        self.volumes = volumes

    def __call__(self, input_data: dict) -> torch.Tensor:
        return self.target(self.volumes, input_data["disp"])


@pytest.mark.parametrize("method", ["kd", "average", "entropy", "confidence"])
def test_distillation_loss_is_distribution_ce(method: str) -> None:
    from midas_loss import DistributionCE

    spec = MODELS["GwcNet"]
    disp, _ = _batch()
    g = torch.Generator().manual_seed(1)
    volumes = [torch.softmax(torch.randn(2, 16, 8, 8, generator=g) * 2, 1) for _ in range(3)]
    cfg = midas_config({"TARGET": method, "ONLINE_ENSEMBLE": "e.py:m"})
    with pytest.raises(ValueError, match=r"online: expected the builder of MIDAS.ONLINE_ENSEMBLE's targets, got None"):
        MidasLoss(spec, cfg, 16, upstream=None)  # type: ignore[arg-type]
    built = _DenseTargets(method, volumes)
    loss_fn = MidasLoss(spec, cfg, 16, upstream=None, online=built)  # type: ignore[arg-type]
    assert loss_fn.target is built.target and isinstance(loss_fn.criterion, DistributionCE)
    logits = [torch.randn(2, 16, 8, 8, requires_grad=True) for _ in range(4)]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, info = loss_fn({LOGITS_KEY: [lg.bfloat16() for lg in logits], "disp_preds": [disp] * 4}, {"disp": disp})
    assert loss.dtype == torch.float32
    dense = built({"disp": disp})
    assert dense.shape == (2, 16, 8, 8)
    ref = DistributionCE(16, weights=spec.weights, from_logits=True)(
        [lg.detach().bfloat16().float() for lg in logits], dense, disp, (disp > 0) & (disp < 16))
    assert float(loss.detach()) == pytest.approx(float(ref), rel=1e-5)
    assert info["scalar/train/loss_midas"] == pytest.approx(float(loss.detach()), rel=1e-6)
    loss.backward()
    assert all(torch.isfinite(lg.grad).all() and lg.grad.abs().sum() > 0 for lg in logits)


def test_loss_refuses_a_forward_without_heads() -> None:
    loss_fn = MidasLoss(MODELS["PSMNet"], midas_config({"CACHE_DIR": "/c"}), 16, upstream=None)  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match=r"expected 3 captured heads in the output under 'midas_logits', got none"):
        loss_fn({"train_preds": []}, {"disp": torch.zeros(1, 2, 2)})


def _git_tree(path: Path) -> str:
    for m in ("stereo/modeling/__init__.py", "stereo/datasets/__init__.py", "tools/train.py"):
        (path / m).parent.mkdir(parents=True, exist_ok=True)
        (path / m).write_text("")
    git = ["git", "-C", str(path), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-qm", "x"], check=True)
    return subprocess.run([*git, "rev-parse", "HEAD"], check=True, capture_output=True, text=True).stdout.strip()


def test_commit_check(tmp_path: Path) -> None:
    sha = _git_tree(tmp_path / "os")
    with pytest.raises(CheckoutError, match=rf"expected OpenStereo at {PINNED_COMMIT}, .* is at {sha}"):
        check_checkout(tmp_path / "os")
    assert check_checkout(tmp_path / "os", force=True) == sha
    (tmp_path / "bare" / "stereo").mkdir(parents=True)
    with pytest.raises(CheckoutError, match=r"lacks stereo/modeling/__init__.py"):
        check_checkout(tmp_path / "bare", force=True)


def test_stand_ins_raise_when_used(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in OPTIONAL_TRAINERS:
        monkeypatch.delitem(sys.modules, name, raising=False)
    assert stub_optional_models() == list(OPTIONAL_TRAINERS)
    assert stub_optional_models() == []
    with pytest.raises(RuntimeError, match=r"--midas_no_stubs"):
        sys.modules[OPTIONAL_TRAINERS[0]].Trainer()
    for name in OPTIONAL_TRAINERS:
        monkeypatch.delitem(sys.modules, name)


def test_specs_are_consistent() -> None:
    for name, spec in MODELS.items():
        assert spec.name == name and spec.heads == len(spec.weights)
    assert [n for n, s in MODELS.items() if not s.member] == ["IGEV"]
    assert dataclasses.replace(MODELS["IGEV"]).num_bins(192) == 48


def test_old_timm_gets_a_layers_alias(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from midas_loss.openstereo.upstream import alias_timm_layers

    (tmp_path / "timm" / "models").mkdir(parents=True)
    (tmp_path / "timm" / "__init__.py").write_text("")
    (tmp_path / "timm" / "models" / "__init__.py").write_text("")
    (tmp_path / "timm" / "models" / "layers.py").write_text("class DropPath:\n    pass\n")
    for name in [n for n in sys.modules if n.split(".")[0] == "timm"]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        assert alias_timm_layers() is True
        from timm.layers import DropPath  # what stereo/modeling/__init__.py imports

        assert DropPath.__module__ == "timm.models.layers"
        assert alias_timm_layers() is False  # once
    finally:
        for name in [n for n in sys.modules if n.split(".")[0] == "timm"]:
            del sys.modules[name]
