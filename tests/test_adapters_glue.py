"""Per-repository glue: members, checkpoints, CPU helpers, warp, crops and collation."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from test_adapters_capture import D, load, make_repo, pair

from midas_loss.adapters import collate, gwcnet, load_crop, pcwnet, psmnet, target_file
from midas_loss.adapters.compat import no_cuda
from midas_loss.adapters.upstream import load_state_dict
from midas_loss.io import save_target


def test_no_cuda_is_opt_in_and_undone() -> None:
    t = torch.zeros(2)
    with no_cuda():
        assert t.cuda() is t
        m = torch.nn.Linear(1, 1)
        assert m.cuda() is m
    assert torch.Tensor.cuda is not None and "_tensor_stays" not in repr(torch.Tensor.cuda)
    if not torch.cuda.is_available():
        with pytest.raises((AssertionError, RuntimeError)):
            t.cuda()


def test_load_state_dict_strips_dataparallel_prefixes(tmp_path: Path) -> None:
    net = torch.nn.Sequential(torch.nn.Conv2d(1, 2, 3))
    sd = {"module." + k: v for k, v in net.state_dict().items()}
    torch.save({"state_dict": sd, "epoch": 3}, tmp_path / "a.tar")
    torch.save(net.state_dict(), tmp_path / "b.tar")
    for f, key in (("a.tar", "state_dict"), ("b.tar", "model")):
        got = load_state_dict(tmp_path / f, key)
        assert got.keys() == net.state_dict().keys()
    torch.save([1, 2], tmp_path / "c.tar")
    with pytest.raises(ValueError, match="holds no state dict under 'model'"):
        load_state_dict(tmp_path / "c.tar", "model")


def _numpy_warp(x: np.ndarray, disp: np.ndarray, align: bool) -> np.ndarray:
    """Per-pixel bilinear sampling of x at (r, c - disp) with zero padding; pixels whose
    footprint leaves the image (sampled all-ones < 0.999) are zeroed."""
    b, c, h, w = x.shape
    out = np.zeros_like(x)
    for i in range(b):
        for r in range(h):
            for col in range(w):
                gx = 2.0 * (col - disp[i, 0, r, col]) / max(w - 1, 1) - 1.0
                gy = 2.0 * r / max(h - 1, 1) - 1.0
                if align:
                    px, py = (gx + 1) / 2 * (w - 1), (gy + 1) / 2 * (h - 1)
                else:
                    px, py = ((gx + 1) * w - 1) / 2, ((gy + 1) * h - 1) / 2
                x0, y0 = int(np.floor(px)), int(np.floor(py))
                acc = np.zeros(c)
                ones = 0.0
                for yy, wy in ((y0, 1 - (py - y0)), (y0 + 1, py - y0)):
                    for xx, wx in ((x0, 1 - (px - x0)), (x0 + 1, px - x0)):
                        if 0 <= yy < h and 0 <= xx < w:
                            acc += wy * wx * x[i, :, yy, xx]
                            ones += wy * wx
                out[i, :, r, col] = acc if ones >= 0.999 else 0
    return out


@pytest.mark.parametrize("align", [False, True])
def test_warp_matches_per_pixel_reference(align: bool) -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 5, 7, generator=g, dtype=torch.float64)
    disp = torch.rand(2, 1, 5, 7, generator=g, dtype=torch.float64) * 3
    got = pcwnet.warp(x, disp, align_corners=align)
    np.testing.assert_allclose(got.numpy(), _numpy_warp(x.numpy(), disp.numpy(), align), atol=1e-12)
    d = disp.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: pcwnet.warp(x, t + 0.25, align_corners=align), (d,))


def test_pcwnet_cpu_compat_rebinds_warp_and_undoes(tmp_path: Path) -> None:
    net, module = load(tmp_path, "pcwnet")
    old = module.warp
    with pytest.raises(RuntimeError, match="negative"):
        net(*pair())
    with pcwnet.cpu_compat(module=module):
        outs = net(*pair())
        assert len(outs) == 6
    assert module.warp is old


@pytest.mark.parametrize("name", ["psmnet", "gwcnet", "pcwnet"])
def test_member_gives_the_final_volume(name: str, tmp_path: Path) -> None:
    repo = make_repo(tmp_path, name)
    glue = {"psmnet": psmnet, "gwcnet": gwcnet, "pcwnet": pcwnet}[name]
    kw = {} if name == "psmnet" else {"model": "gwcnet-g"}
    torch.manual_seed(0)
    m0 = glue.member(None, repo=repo, maxdisp=D, **kw)
    key = "state_dict" if name == "psmnet" else "model"
    torch.save({key: {"module." + k: v for k, v in m0.net.state_dict().items()}}, tmp_path / "ck.tar")
    torch.manual_seed(1)
    m = glue.member(tmp_path / "ck.tar", repo=repo, maxdisp=D, **kw)
    for a, b in zip(m0.net.state_dict().values(), m.net.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    m.train()
    assert not m.net.training  # a member stays in eval mode
    left, right = pair(b=1, h=13, w=21)
    with torch.inference_mode():
        vol = m(left, right)
    assert vol.shape == (1, D, 13, 21)
    torch.testing.assert_close(vol.sum(1), torch.ones(1, 13, 21))
    # the upstream eval disparity on the padded input, cropped the same way
    mult = 32 if name == "pcwnet" else 16
    top, rgt = -13 % mult, -21 % mult
    lp = torch.nn.functional.pad(left, (0, rgt, top, 0))
    rp = torch.nn.functional.pad(right, (0, rgt, top, 0))
    with no_cuda(), torch.no_grad():
        if name == "pcwnet":
            with pcwnet.cpu_compat(module=m.module, align_corners=True):
                out = m.net(lp, rp)[1][0]
        else:
            out = m.net(lp, rp)
            out = out[-1] if isinstance(out, list) else out
    out = out.reshape(1, 13 + top, 21 + rgt)[:, top:, :21]
    est = (vol * torch.arange(D).view(1, D, 1, 1)).sum(1)
    torch.testing.assert_close(est, out)


def test_member_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MIDAS_GWCNET", raising=False)
    with pytest.raises(ValueError, match="or set MIDAS_GWCNET"):
        gwcnet.member(None)
    with pytest.raises(ValueError, match="has no 'models' folder"):
        gwcnet.member(None, repo=tmp_path)
    with pytest.raises(ValueError, match="model: expected one of"):
        gwcnet.member(None, repo=make_repo(tmp_path, "gwcnet"), model="psmnet")


def test_setup_from_parsed_arguments(tmp_path: Path) -> None:
    net, module = load(tmp_path, "pcwnet")
    args = argparse.Namespace(loss="midas", estimator="dme", preset="paper", midas_logits=False,
                              midas_no_finetune=True)
    ad = pcwnet.setup(net, args, module=module)
    assert ad.head is not None and ad.head.residual is False and ad.capture.when == "always"
    ad.remove()
    with pytest.raises(ValueError, match="is not imported"):
        psmnet.setup(net, args)


def test_estimate_with_dme(tmp_path: Path) -> None:
    from midas_loss.estimators import dme

    net, module = load(tmp_path, "gwcnet")
    args = argparse.Namespace(loss="smoothl1", estimator="dme")
    ad = gwcnet.setup(net.eval(), args, module=module)
    with torch.no_grad():
        (out,) = net(*pair())
        vol = ad.capture.volumes()[-1]
        got = ad.estimate(out)
    torch.testing.assert_close(got, dme(vol))
    assert got.shape == out.shape
    with pytest.raises(RuntimeError, match="loss='smoothl1'"):
        ad.loss([out], out, None)
    ad.remove()


# --------------------------------------------------------------------------- data


def _write_case(tmp_path: Path) -> tuple[Path, Path, np.ndarray, str]:
    h, w = 20, 30
    disp = (np.arange(h * w, dtype=np.float32).reshape(h, w) % 50) / 7 + 1
    root = tmp_path / "data"
    rel = "disparity/TRAIN/A/0000/left/0006.pfm"
    params = np.zeros((2, 3, h, w), np.float32)
    params[0, 0], params[0, 1], params[0, 2] = 1.0, disp, 0.8
    params[1, 2] = 1.0
    cache = tmp_path / "cache"
    save_target(target_file(cache, rel), params, dtype="float32")
    return root, cache, disp, rel


def test_target_file_mirrors_generate(tmp_path: Path) -> None:
    root, cache, _, rel = _write_case(tmp_path)
    expect = cache / "disparity/TRAIN/A/0000/left/0006.npz"
    assert Path(target_file(cache, rel)) == expect
    # PSMNet passes datapath + relative path; the root is taken off
    assert Path(target_file(cache, str(root) + "/" + rel, str(root) + "/")) == expect


def test_crop_alignment_with_upstream_conventions(tmp_path: Path) -> None:
    """PIL's crop((x1, y1, x1 + tw, y1 + th)) and numpy's [y1:y1+th, x1:x1+tw] (PSMNet,
    GwcNet) and PCWNet's RandomCrop window (top, left, height, width) select the target's
    window: the label slot's mu equals the cropped disparity."""
    root, cache, disp, rel = _write_case(tmp_path)
    img = Image.fromarray((disp * 10).astype(np.uint8))
    y1, x1, th, tw = 3, 7, 11, 16
    crop_img = np.asarray(img.crop((x1, y1, x1 + tw, y1 + th)))
    crop_disp = disp[y1:y1 + th, x1:x1 + tw]
    np.testing.assert_array_equal(crop_img, (crop_disp * 10).astype(np.uint8))
    t = load_crop(cache, rel, top=y1, left=x1, height=th, width=tw)
    assert t.shape == (2, 3, th, tw)
    np.testing.assert_array_equal(t[0, 1].numpy(), crop_disp)
    t2 = load_crop(cache, str(root) + "/" + rel, root=str(root) + "/", top=y1, left=x1, height=th, width=tw)
    assert torch.equal(t, t2)


def test_collate_pads_slots_for_dicts_and_tuples() -> None:
    a = torch.rand(2, 3, 4, 5)
    b = torch.rand(4, 3, 4, 5)
    d = collate([{"left": torch.zeros(3), "midas_target": a}, {"left": torch.ones(3), "midas_target": b}])
    t = d["midas_target"]
    assert t.shape == (2, 4, 3, 4, 5)
    assert torch.equal(t[0, :2], a) and torch.equal(t[1], b)
    assert torch.equal(t[0, 2:, 0], torch.zeros(2, 4, 5)) and torch.equal(t[0, 2:, 2], torch.ones(2, 4, 5))
    tup = collate([(torch.zeros(1), torch.zeros(1), torch.zeros(1), a), (torch.ones(1), torch.ones(1), torch.ones(1), b)])
    assert tup[3].shape == (2, 4, 3, 4, 5)
    plain = collate([(torch.zeros(1), torch.zeros(1), torch.zeros(1))] * 2)
    assert plain[0].shape == (2, 1)
