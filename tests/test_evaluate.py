"""Cross-domain evaluation: metrics against per-pixel numpy references, padding, ranks, CLI."""

from __future__ import annotations

import argparse
import json
import math
import os
import textwrap

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from test_datasets import PAIRS, H, W, expected, fake_left, make_all, make_kitti

from midas_loss.cli.evaluate import add_evaluate_parser, run_evaluate
from midas_loss.datasets import DATASETS, KITTI2015, get_dataset
from midas_loss.estimators import argmax_disparity, dme, soft_argmin
from midas_loss.offline.ensemble import load_models
from midas_loss.offline.evaluate import PROTOCOL, evaluate
from midas_loss.offline.inference import predict_disparity
from midas_loss.offline.report import (
    EvaluationReport,
    format_table,
    mean_rank,
    rank_with_ties,
)

# --------------------------------------------------------------------------- tiny models


class ConstantModel(torch.nn.Module):
    """A one-hot volume at bin ``c`` everywhere: every estimator gives ``c``."""

    def __init__(self, c: int, d: int = 16) -> None:
        super().__init__()
        self.c, self.d = c, d

    def forward(self, left, right):
        v = torch.zeros(left.shape[0], self.d, *left.shape[-2:], dtype=left.dtype)
        v[:, self.c] = 1
        return v


class EncodedModel(torch.nn.Module):
    """Reads the disparity off the left image (``unit`` input): bin = round(255 * red / 8).

    Padded pixels are 0 and give bin 0, so a wrong crop changes the prediction.
    """

    def __init__(self, d: int = 16) -> None:
        super().__init__()
        self.d = d

    def forward(self, left, right):
        k = torch.round(left[:, 0] * 255 / 8).long().clamp(0, self.d - 1)
        return [None, torch.nn.functional.one_hot(k, self.d).permute(0, 3, 1, 2).float()]


def encoded_pred(i: int) -> np.ndarray:
    return (fake_left(i, grey=True) // 8).astype(np.float64)


# --------------------------------------------------------------------------- reference


def ref_metrics(preds, gts, valids, threshold, average="images"):
    """Per-pixel loops, as the protocol describes (average of per-image means, or pixels)."""
    per_image, all_err = [], []
    for pred, gt, valid in zip(preds, gts, valids, strict=True):
        errs, gts_ = [], []
        for r in range(gt.shape[0]):
            for c in range(gt.shape[1]):
                if valid[r, c] and np.isfinite(gt[r, c]) and gt[r, c] > 0:
                    errs.append(abs(float(pred[r, c]) - float(gt[r, c])))
                    gts_.append(float(gt[r, c]))
        if errs:
            e = np.array(errs)
            g = np.array(gts_)
            per_image.append(
                (e.mean(), 100 * (e > threshold).mean(), 100 * ((e > 3) & (e > 0.05 * g)).mean())
            )
            all_err.append((e, g))
    if average == "images":
        if not per_image:
            return math.nan, math.nan, math.nan, 0
        a = np.array(per_image).mean(0)
        return a[0], a[1], a[2], sum(len(e) for e, _ in all_err)
    e = np.concatenate([x for x, _ in all_err])
    g = np.concatenate([y for _, y in all_err])
    return e.mean(), 100 * (e > threshold).mean(), 100 * ((e > 3) & (e > 0.05 * g)).mean(), len(e)


def ref_for(name, region, pred_fn, bound=math.inf, average="images", pairs=PAIRS):
    preds, gts, valids = [], [], []
    for i in range(pairs):
        disp, valid = expected(i, region)
        preds.append(pred_fn(i))
        gts.append(disp)
        valids.append(valid & (np.nan_to_num(disp, nan=0) < bound))
    return ref_metrics(preds, gts, valids, DATASETS[name].threshold, average)


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    return make_all(tmp_path_factory.mktemp("bench"))


# --------------------------------------------------------------------------- metrics


@pytest.mark.parametrize("average", ["images", "pixels"])
def test_constant_models_match_reference(roots, average):
    models = {"c5": ConstantModel(5), "c9": ConstantModel(9)}
    rep = evaluate(models, list(DATASETS), roots=roots, average=average, progress=False)
    assert rep.models == ["c5", "c9"] and rep.datasets == list(DATASETS)
    for m, c in (("c5", 5), ("c9", 9)):
        for d in DATASETS:
            r = rep.result(m, d)
            region = DATASETS[d].default_region
            e, bad, d1, n = ref_for(d, region, lambda i, c=c: np.full((H, W), c), 16, average)
            assert r.images == PAIRS and r.pixels == n and r.region == region
            assert r.threshold == PROTOCOL[d][0]
            assert r.epe == pytest.approx(e, abs=1e-5)
            assert r.bad == pytest.approx(bad, abs=1e-4)
            if d.startswith("kitti"):
                assert r.d1 == pytest.approx(d1, abs=1e-4)
            else:
                assert r.d1 is None


@pytest.mark.parametrize("region", ["occ", "noc"])
def test_region_flag(roots, region):
    rep = evaluate([ConstantModel(7)], list(DATASETS), roots=roots, region=region, progress=False)
    for d in DATASETS:
        r = rep.result("model0", d)
        e, bad, _, n = ref_for(d, region, lambda i: np.full((H, W), 7.0), 16)
        assert r.region == region and r.pixels == n
        assert r.epe == pytest.approx(e, abs=1e-5) and r.bad == pytest.approx(bad, abs=1e-4)


@pytest.mark.parametrize("pad_to", [1, 32, 48])
def test_padding_is_cropped_back(roots, pad_to):
    """EncodedModel's prediction follows the image content; with top/right padding a wrong
    crop would shift it (48 pads 16 rows on top and 32 columns on the right)."""
    rep = evaluate(
        {"enc": EncodedModel()},
        ["kitti2015", "eth3d"],
        roots=roots,
        normalize="unit",
        pad_to=pad_to,
        progress=False,
    )
    for d in ("kitti2015", "eth3d"):
        e, bad, _, n = ref_for(d, DATASETS[d].default_region, encoded_pred, 16)
        r = rep.result("enc", d)
        assert r.pixels == n
        assert r.epe == pytest.approx(e, abs=1e-5) and r.bad == pytest.approx(bad, abs=1e-4)


def test_max_disp_default_is_volume_depth(roots):
    # D = 8: ground truth >= 8 cannot be predicted and is left out
    rep = evaluate([ConstantModel(3, d=8)], ["middlebury"], roots=roots, progress=False)
    e, bad, _, n = ref_for("middlebury", "noc", lambda i: np.full((H, W), 3.0), 8)
    r = rep.result("model0", "middlebury")
    assert r.pixels == n and r.epe == pytest.approx(e, abs=1e-5)
    assert r.bad == pytest.approx(bad, abs=1e-4)
    rep = evaluate(
        [ConstantModel(3, d=8)], ["middlebury"], roots=roots, max_disp=6.5, progress=False
    )
    e, bad, _, n = ref_for("middlebury", "noc", lambda i: np.full((H, W), 3.0), 6.5)
    r = rep.result("model0", "middlebury")
    assert r.pixels == n and r.bad == pytest.approx(bad, abs=1e-4)


def test_limit_and_reader_instances(roots):
    ds = KITTI2015(roots["kitti2015"], region="noc")
    rep = evaluate([ConstantModel(4)], [ds], limit=2, progress=False)
    r = rep.result("model0", "kitti2015")
    e, bad, d1, n = ref_for("kitti2015", "noc", lambda i: np.full((H, W), 4.0), 16, pairs=2)
    assert r.images == 2 and r.pixels == n and r.d1 == pytest.approx(d1, abs=1e-4)
    assert r.epe == pytest.approx(e, abs=1e-5) and r.bad == pytest.approx(bad, abs=1e-4)


def test_empty_valid_sets(tmp_path):
    root = make_kitti(str(tmp_path), 2015, pairs=2)
    from midas_loss.io.images import write_kitti_disparity

    empty = np.zeros((H, W), np.float32)
    write_kitti_disparity(os.path.join(root, "training", "disp_occ_0", "000001_10.png"), empty)
    rep = evaluate([ConstantModel(5)], ["kitti2015"], roots={"kitti2015": root}, progress=False)
    r = rep.result("model0", "kitti2015")
    e, bad, _, n = ref_for("kitti2015", "occ", lambda i: np.full((H, W), 5.0), 16, pairs=1)
    assert r.images == 2 and r.pixels == n  # the empty image is skipped in the mean
    assert r.epe == pytest.approx(e, abs=1e-5) and r.bad == pytest.approx(bad, abs=1e-4)
    write_kitti_disparity(os.path.join(root, "training", "disp_occ_0", "000000_10.png"), empty)
    rep = evaluate([ConstantModel(5)], ["kitti2015"], roots={"kitti2015": root}, progress=False)
    r = rep.result("model0", "kitti2015")
    assert r.pixels == 0 and math.isnan(r.epe) and math.isnan(r.bad) and math.isnan(r.d1)
    js = json.loads(json.dumps(rep.to_json()))
    assert js["results"][0]["epe"] is None and js["mean_rank"] is None


# --------------------------------------------------------------------------- inference


def _bimodal(b=1, d=24, h=5, w=6):
    g = torch.Generator().manual_seed(0)
    x = 0.1 * torch.rand(b, d, h, w, generator=g)
    x[:, 3] += 2
    x[:, 15] += 1.5
    return x / x.sum(1, keepdim=True)


@pytest.mark.parametrize("estimator", ["dme", "soft_argmin", "argmax"])
def test_predict_disparity_estimators_and_crop(estimator):
    vol = _bimodal(h=16, w=24)  # the padded size for a 10x20 input padded to 8

    def model(left, right):
        assert left.shape[-2:] == (16, 24) and right.shape == left.shape
        return vol

    left = torch.zeros(1, 3, 10, 20)
    pred, d = predict_disparity(model, left, left, estimator=estimator, pad_to=8)
    assert d == 24 and pred.shape == (1, 10, 20) and pred.dtype == torch.float32
    fn = {"dme": dme, "soft_argmin": soft_argmin, "argmax": argmax_disparity}[estimator]
    torch.testing.assert_close(pred, fn(vol[..., 6:, :20]))


def test_estimators_differ_on_bimodal_volume():
    vol = _bimodal()
    out = {
        e: predict_disparity(
            lambda a, b: vol,
            torch.zeros(1, 3, 5, 6),
            torch.zeros(1, 3, 5, 6),
            estimator=e,
            pad_to=1,
        )[0]
        for e in ("dme", "soft_argmin", "argmax")
    }
    assert torch.all(out["argmax"] == 3)
    assert torch.all((out["dme"] - 3).abs() < 1)  # the dominant mode only
    assert torch.all(out["soft_argmin"] > 5)  # pulled towards the second mode


def test_predict_disparity_outputs_and_errors():
    left = torch.zeros(1, 3, 10, 20)
    disp = torch.arange(16 * 24, dtype=torch.float32).view(1, 16, 24)
    pred, d = predict_disparity(lambda a, b: disp, left, left, pad_to=8)
    assert d is None
    torch.testing.assert_close(pred, disp[:, 6:, :20])
    half = _bimodal(h=10, w=20).half()
    pred, _ = predict_disparity(lambda a, b: (half,), left, left, pad_to=1, estimator="argmax")
    assert pred.dtype == torch.float32
    torch.testing.assert_close(pred, argmax_disparity(half.float()))
    with pytest.raises(
        ValueError,
        match=r"model 'net': expected an output of batch 1 and spatial size \(16, 24\).*multiple of 8.*\(1, 4, 10, 20\)",
    ):
        predict_disparity(lambda a, b: torch.ones(1, 4, 10, 20), left, left, pad_to=8, name="net")
    with pytest.raises(ValueError, match=r"model 'model': expected a probability volume"):
        predict_disparity(lambda a, b: torch.ones(16, 24), left, left, pad_to=8)
    with pytest.raises(ValueError, match=r"returned an empty sequence"):
        predict_disparity(lambda a, b: [], left, left)
    with pytest.raises(ValueError, match=r"estimator: expected one of 'dme'"):
        predict_disparity(lambda a, b: disp, left, left, estimator="median")


def test_bf16_autocast_runs(roots):
    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 16, 3, padding=1)

        def forward(self, left, right):
            return torch.softmax(self.conv(left), 1)

    torch.manual_seed(0)
    net = Net()
    a = evaluate([net], ["eth3d"], roots=roots, progress=False, limit=1).result("model0", "eth3d")
    b = evaluate([net], ["eth3d"], roots=roots, progress=False, limit=1, precision="bf16")
    b = b.result("model0", "eth3d")
    assert math.isfinite(b.epe) and abs(a.epe - b.epe) < 0.5


def test_evaluate_validation(roots):
    with pytest.raises(ValueError, match=r"models: expected at least one model"):
        evaluate({}, ["eth3d"], roots=roots)
    with pytest.raises(TypeError, match=r"models\['x'\]: expected a callable model, got int"):
        evaluate({"x": 3}, ["eth3d"], roots=roots)
    with pytest.raises(ValueError, match=r"datasets: expected one of 'kitti2015'.*got 'sceneflow'"):
        evaluate([ConstantModel(1)], ["sceneflow"], roots=roots)
    with pytest.raises(ValueError, match=r"pad_to: expected a value >= 1, got 0"):
        evaluate([ConstantModel(1)], ["eth3d"], roots=roots, pad_to=0)
    with pytest.raises(ValueError, match=r"average: expected one of 'images', 'pixels'"):
        evaluate([ConstantModel(1)], ["eth3d"], roots=roots, average="mean")
    with pytest.raises(ValueError, match=r"datasets: expected each data set once"):
        evaluate([ConstantModel(1)], ["eth3d", "eth3d"], roots=roots)
    with pytest.raises(ValueError, match=r"max_disp: expected a value > 0"):
        evaluate([ConstantModel(1)], ["eth3d"], roots=roots, max_disp=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(roots):
    cpu = evaluate([ConstantModel(5)], ["kitti2015"], roots=roots, progress=False, device="cpu")
    gpu = evaluate([ConstantModel(5)], ["kitti2015"], roots=roots, progress=False, device="cuda")
    assert cpu.results[0].epe == pytest.approx(gpu.results[0].epe, abs=1e-5)


# --------------------------------------------------------------------------- ranks


def test_rank_with_ties_by_hand():
    assert rank_with_ties([0.1, 0.3, 0.3, 0.9]) == [1.0, 2.5, 2.5, 4.0]
    assert rank_with_ties([5.0, 1.0, 3.0]) == [3.0, 1.0, 2.0]
    assert rank_with_ties([2.0, 2.0, 2.0]) == [2.0, 2.0, 2.0]
    assert rank_with_ties([math.nan, 1.0, math.nan]) == [2.5, 1.0, 2.5]  # NaN last, tied
    # compared at the reported precision: 4.004 and 3.996 both print 4.00
    assert rank_with_ties([4.004, 3.996, 3.0]) == [2.5, 2.5, 1.0]
    assert rank_with_ties([4.004, 3.996, 3.0], decimals=None) == [3.0, 2.0, 1.0]
    assert rank_with_ties([]) == []
    assert rank_with_ties([np.float32(2.0), np.float64(1.0), 3]) == [2.0, 1.0, 3.0]
    with pytest.raises(TypeError, match=r"values\[1\]: expected a real number, got str"):
        rank_with_ties([1.0, "2"])
    with pytest.raises(ValueError, match=r"values\[0\]: expected a finite number or NaN"):
        rank_with_ties([math.inf])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 6).map(lambda x: x / 4), min_size=1, max_size=9))
def test_rank_with_ties_matches_average_ranking(values):
    from scipy.stats import rankdata  # the reference (imported here: it takes seconds)

    ranks = rank_with_ties(values)
    np.testing.assert_allclose(ranks, rankdata(values, method="average"))
    n = len(values)
    assert sum(ranks) == pytest.approx(n * (n + 1) / 2)


def test_mean_rank_by_hand():
    scores = {
        # kitti2015 kitti2012 middlebury eth3d (bad-pixel rates)
        "A": {"kitti2015": 5.0, "kitti2012": 4.0, "middlebury": 10.0, "eth3d": 3.0},
        "B": {"kitti2015": 5.0, "kitti2012": 6.0, "middlebury": 8.0, "eth3d": 3.0},
        "C": {"kitti2015": 7.0, "kitti2012": 2.0, "middlebury": 12.0, "eth3d": 1.0},
    }
    # A: 1.5, 2, 2, 2.5 -> 8/4; B: 1.5, 3, 1, 2.5 -> 8/4; C: 3, 1, 3, 1 -> 8/4
    assert mean_rank(scores) == {"A": 2.0, "B": 2.0, "C": 2.0}
    scores["C"]["middlebury"] = 9.0  # ranks B 1, C 2, A 3
    assert mean_rank(scores) == {"A": 9 / 4, "B": 8 / 4, "C": 7 / 4}
    with pytest.raises(ValueError, match=r"model 'B' has \['eth3d'\]"):
        mean_rank({"A": {"kitti2015": 1.0, "eth3d": 1.0}, "B": {"eth3d": 2.0}})
    with pytest.raises(ValueError, match=r"at least one model"):
        mean_rank({})


def test_report_mean_rank_table_and_json(roots):
    models = {"c5": ConstantModel(5), "c9": ConstantModel(9), "c6": ConstantModel(6)}
    rep = evaluate(models, ["kitti2015", "eth3d"], roots=roots, progress=False)
    scores = {m: {d: rep.result(m, d).bad for d in rep.datasets} for m in rep.models}
    by_hand = {}
    for m in models:
        ranks = []
        for d in rep.datasets:
            mine = round(scores[m][d], 2)
            others = [round(scores[o][d], 2) for o in models]
            ranks.append(sum(x < mine for x in others) + (sum(x == mine for x in others) + 1) / 2)
        by_hand[m] = sum(ranks) / len(ranks)
    assert rep.mean_ranks() == pytest.approx(by_hand)
    table = format_table(rep)
    lines = table.splitlines()
    assert lines[0].split("|")[1:-1] == [
        " model ",
        " KITTI 2015 EPE ",
        " KITTI 2015 >3px ",
        " KITTI 2015 D1 ",
        " ETH3D EPE ",
        " ETH3D >1px ",
        " mean rank ",
    ]
    assert len(lines) == 2 + 3
    row = [c.strip() for c in lines[2].split("|")[1:-1]]
    r = rep.result("c5", "kitti2015")
    assert row[:4] == ["c5", f"{r.epe:.2f}", f"{r.bad:.2f}", f"{r.d1:.2f}"]
    assert row[-1] == f"{by_hand['c5']:.2f}"
    js = json.loads(json.dumps(rep.to_json()))
    assert js["mean_rank"] == pytest.approx(by_hand)
    assert js["settings"]["datasets"]["eth3d"]["region"] == "noc"
    assert {(x["model"], x["dataset"]) for x in js["results"]} == {
        (m, d) for m in models for d in ("kitti2015", "eth3d")
    }
    single = EvaluationReport([rep.result("c5", "eth3d")], {})
    assert single.mean_ranks() is None and "mean rank" not in single.format()


# --------------------------------------------------------------------------- CLI


SPEC = textwrap.dedent(
    """
    import torch

    class Constant(torch.nn.Module):
        def __init__(self, c):
            super().__init__()
            self.c = c

        def forward(self, left, right):
            v = torch.zeros(left.shape[0], 16, *left.shape[-2:])
            v[:, self.c] = 1
            return v

    def one():
        return [Constant(5)]

    def checkpoints():
        return [Constant(9), Constant(6)]
    """
)


def _parser():
    parser = argparse.ArgumentParser(prog="midas-loss")
    sub = parser.add_subparsers(dest="command", required=True)
    add_evaluate_parser(sub)
    return parser


def test_load_models(tmp_path):
    spec = tmp_path / "models.py"
    spec.write_text(SPEC)
    assert [n for n, _ in load_models(f"{spec}:one")] == [f"{spec}:one"]
    assert [n for n, _ in load_models(f"ck={spec}:checkpoints")] == ["ck[0]", "ck[1]"]
    with pytest.raises(ValueError, match=r"non-empty NAME"):
        load_models(f"={spec}:one")
    with pytest.raises(ValueError, match=r"has no attribute 'nope'"):
        load_models(f"{spec}:nope")


def test_cli_run(roots, tmp_path, capsys, monkeypatch):
    spec = tmp_path / "models.py"
    spec.write_text(SPEC)
    for name, root in roots.items():
        monkeypatch.setenv(DATASETS[name].env_var, root)
    out = tmp_path / "res.json"
    args = _parser().parse_args(
        [
            "evaluate",
            "--model",
            f"base={spec}:one",
            "--model",
            f"ck={spec}:checkpoints",
            "--json",
            str(out),
            "--no-progress",
        ]
    )
    assert run_evaluate(args) == 0
    text = capsys.readouterr().out
    assert "mean rank" in text and "| base " in text and "| ck[1] " in text
    js = json.loads(out.read_text())
    assert [r["dataset"] for r in js["results"][:4]] == list(DATASETS)
    api = evaluate(
        {"base": ConstantModel(5), "ck[0]": ConstantModel(9), "ck[1]": ConstantModel(6)},
        list(DATASETS),
        roots=roots,
        progress=False,
    )
    assert js == json.loads(json.dumps(api.to_json()))
    # one data set, JSON on stdout, explicit root, options
    args = _parser().parse_args(
        [
            "evaluate",
            "--model",
            f"{spec}:one",
            "--dataset",
            "kitti2012",
            "--kitti2012-root",
            roots["kitti2012"],
            "--region",
            "noc",
            "--estimator",
            "argmax",
            "--json",
            "-",
            "--no-progress",
            "--pad-to",
            "48",
            "--average",
            "pixels",
        ]
    )
    assert run_evaluate(args) == 0
    js = json.loads(capsys.readouterr().out)
    r = js["results"][0]
    e, bad, d1, n = ref_for("kitti2012", "noc", lambda i: np.full((H, W), 5.0), 16, "pixels")
    assert r["dataset"] == "kitti2012" and r["region"] == "noc" and r["pixels"] == n
    assert r["epe"] == pytest.approx(e, abs=1e-5) and r["d1"] == pytest.approx(d1, abs=1e-4)
    assert r["bad"] == pytest.approx(bad, abs=1e-4)
    assert js["mean_rank"] is None and js["settings"]["estimator"] == "argmax"


def test_cli_errors(roots, tmp_path, capsys, monkeypatch):
    spec = tmp_path / "models.py"
    spec.write_text(SPEC)
    monkeypatch.delenv("MIDAS_ETH3D", raising=False)
    args = _parser().parse_args(
        ["evaluate", "--model", f"{spec}:one", "--dataset", "eth3d", "--no-progress"]
    )
    assert run_evaluate(args) == 2
    err = capsys.readouterr().err
    assert "midas-loss evaluate: error: eth3d: no root folder" in err and "MIDAS_ETH3D" in err
    args = _parser().parse_args(_eth3d_argv(roots, f"{spec}:one", f"{spec}:one"))
    assert run_evaluate(args) == 2
    assert "given twice; use NAME=SPEC" in capsys.readouterr().err


def _eth3d_argv(roots, *models: str) -> list[str]:
    """``midas-loss evaluate`` arguments: ``models`` on the ETH3D fixture, no progress bar."""
    argv = ["evaluate"]
    for m in models:
        argv += ["--model", m]
    return [*argv, "--dataset", "eth3d", "--eth3d-root", roots["eth3d"], "--no-progress"]


def test_cli_main_registers_evaluate(roots, tmp_path, capsys):
    from midas_loss import cli

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert "evaluate" in sub.choices, "midas_loss.cli does not register 'evaluate'"
    spec = tmp_path / "models.py"
    spec.write_text(SPEC)
    rc = cli.main(_eth3d_argv(roots, f"{spec}:one"))
    assert rc == 0 and "ETH3D >1px" in capsys.readouterr().out


def test_readers_of_fixture(roots):
    assert all(len(get_dataset(n, roots[n])) == PAIRS for n in DATASETS)
