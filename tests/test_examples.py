"""Smoke tests that run every example with a tiny setting, and unit tests of the mini-pipeline."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import itertools
import json
import math
import os
import re
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from midas_loss import MidasTarget, midas_target
from midas_loss.cli import demo as demo_cli
from midas_loss.core.progress import Progress
from midas_loss.toy import config as C
from midas_loss.toy import report as Rep
from midas_loss.toy import runner as R
from midas_loss.toy import training as T

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"


def run_example(args: list[str], cwd: Path) -> str:
    """Run an example script as ``python SCRIPT ARGS`` would (``__name__ == "__main__"``,
    ``sys.argv``, working folder ``cwd``), in this process on one thread (imports are paid
    once per test process); returns what it printed."""
    old_argv, old_cwd, threads = sys.argv, os.getcwd(), torch.get_num_threads()
    out = io.StringIO()
    sys.argv = [str(a) for a in args]
    os.chdir(cwd)
    torch.set_num_threads(1)
    try:
        with contextlib.redirect_stdout(out):
            try:
                runpy.run_path(args[0], run_name="__main__")
            except SystemExit as exc:
                assert exc.code in (None, 0), f"{args} exited with {exc.code}:\n{out.getvalue()[-3000:]}"
    finally:
        sys.argv = old_argv
        os.chdir(old_cwd)
        torch.set_num_threads(threads)
    return out.getvalue()


# ------------------------------------------------------------------------------ examples
def test_quickstart_runs(tmp_path: Path) -> None:
    out = run_example(
        [str(EXAMPLES / "quickstart.py"), "--size", "8", "12", "--steps", "3"], tmp_path
    )
    label = float(re.search(r"^label disparity at pixel \(4, 6\): ([\d.]+)$", out, re.M)[1])
    # the fused target's label cluster sits on the label
    mu0 = float(re.search(r"cluster 0 \(label\): w=[\d.]+ mu=([\d.]+)", out)[1])
    assert abs(mu0 - label) < 0.5
    # the stand-in student's loss falls, and its DME estimate recovers the label
    losses = [float(v) for v in re.findall(r"MixtureLaplacianCE = ([\d.]+)", out)]
    assert len(losses) == 2 and losses[1] < 0.9 * losses[0]
    est, label2 = (
        float(v)
        for v in re.search(r"DME at pixel \(4, 6\): ([\d.]+) \(label ([\d.]+)\)", out).groups()
    )
    assert label2 == label and abs(est - label) < 0.5
    err_dme, err_soft = (
        float(v) for v in re.search(r"DME ([\d.]+) px, soft-argmin ([\d.]+) px", out).groups()
    )
    assert err_dme < 0.5 and err_dme < 0.25 * err_soft


def test_online_training_runs(tmp_path: Path) -> None:
    out = run_example([str(EXAMPLES / "online_training.py"), "--members", "2", "--member-steps", "1",
                       "--steps", "2", "--batch", "2", "--eval", "1"], tmp_path)
    lines = out.splitlines()
    assert lines[0].startswith("2 members pre-trained with LaplacianCE")
    for line, what in zip(lines[1:3], ("online MIDAS targets", "LaplacianCE on the label"), strict=True):
        assert line.startswith(f"student with {what}: 2 steps in ")
        assert 0.0 <= float(line.split("held-out EPE (DME) ")[1].split()[0]) < 32.0


def test_plot_target_runs(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    pytest.importorskip("skimage")
    pytest.importorskip("sklearn")
    from PIL import Image

    out = run_example(
        [
            str(EXAMPLES / "plot_target.py"),
            "--train-steps",
            "1",
            "--width",
            "8",
            "--seeds",
            "1",
            "--batch",
            "1",
            "--crop",
            "100",
            "150",
            "24",
            "40",
            "--out",
            str(tmp_path / "plots"),
        ],
        tmp_path,
    )
    assert "non-label clusters agree with scikit-learn's DBSCAN: True" in out
    for name in ("target_fig2.png", "target_fig3.png"):
        with Image.open(tmp_path / "plots" / name) as im:
            assert im.size[0] > 500 and im.size[1] > 200


def test_mini_pipeline_smoke(tmp_path: Path) -> None:
    pytest.importorskip("skimage")
    pytest.importorskip("PIL")
    out_dir = tmp_path / "demo"
    out = run_example(
        [
            str(EXAMPLES / "mini_pipeline.py"),
            "--smoke",
            "--seeds",
            "0",
            "--out",
            str(out_dir),
            "--no-progress",
        ],
        tmp_path,
    )
    assert "estimated time" in out
    r = json.loads((out_dir / "results.json").read_text())
    assert [s["method"] for s in r["students"]] == list(C.METHODS)
    assert [m["name"] for m in r["members"]] == ["gwc-s0", "concat-s0"]
    assert set(r["seconds"]) >= {"data", "ensemble", "targets", "students", "total"}
    rows = [*r["members"], *r["students"], *({"scores": v} for v in r["constants"].values())]
    for row in rows:
        for est in ("soft_argmin", "dme"):
            s = row["scores"]["quarter"][est]  # the smoke preset evaluates at quarter resolution
            assert set(s) == {"epe", "bad_1", "bad_2", "bad_3"}
            assert s["epe"] is not None and s["epe"] >= 0
            assert 0 <= s["bad_3"] <= s["bad_2"] <= s["bad_1"] <= 100
    # the training set and both target caches exist, one file per pair, with the settings used
    lines = (out_dir / "data" / "train.txt").read_text().splitlines()
    assert len(lines) == C.PRESETS["smoke"].train_pairs
    from midas_loss.io import read_metadata

    for cache, min_pts in (("cache_midas", 2), ("cache_no_filter", 1)):
        files = sorted((out_dir / cache).rglob("*.npz"))
        assert len(files) == len(lines)
        meta = read_metadata(files[0])
        assert meta is not None and meta["num_bins"] == C.PRESETS["smoke"].num_bins
        assert json.dumps(min_pts) in json.dumps(meta["settings"])
    table = (out_dir / "table.md").read_text()
    for label in [*C.METHODS.values(), "constant (train median)", "member gwc-s0"]:
        assert label in table
    if r["figures"]:
        assert all(Path(f).is_file() for f in r["figures"])
    assert sorted(p.name for p in (out_dir / "checkpoints").glob("*.pt")) == sorted(
        [f"member_{n}.pt" for n in ("gwc-s0", "concat-s0")]
        + [f"student_{m}-s0.pt" for m in C.METHODS]
    )
    _check_cached_targets(out_dir)
    _check_student_beats_constant(out_dir, r["num_slots"]["midas"])


def _pairs(out_dir: Path) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, str]]:
    from midas_loss.io import image_to_tensor, read_disparity, read_filelist, read_image

    data = out_dir / "data"
    return [
        (
            image_to_tensor(read_image(s.resolve("left")), "unit")[None],
            image_to_tensor(read_image(s.resolve("right")), "unit")[None],
            torch.from_numpy(read_disparity(s.resolve("disparity")))[None],
            Path(s.disparity).stem,
        )
        for s in read_filelist(data / "train.txt", data, require_disparity=True)
    ]


def _check_cached_targets(out_dir: Path) -> None:
    """Every cached target equals MidasTarget (the run's settings) of the members' volumes."""
    from midas_loss.core.slots import pad_slots
    from midas_loss.io import load_target, read_metadata

    checkpoints = runpy.run_path(str(out_dir / "ensemble.py"))["CHECKPOINTS"]
    assert [Path(c).name for c in checkpoints] == ["member_gwc-s0.pt", "member_concat-s0.pt"]
    members = T.load_members(checkpoints)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the generate command (cfg.threads)
    try:
        with torch.no_grad():
            pairs = [
                ([m(left, right) for m in members], disp, stem)
                for left, right, disp, stem in _pairs(out_dir)
            ]
    finally:
        torch.set_num_threads(threads)
    for cache, target in (
        ("cache_midas", MidasTarget()),
        ("cache_no_filter", MidasTarget(min_pts=1)),
    ):
        files = {p.stem: p for p in (out_dir / cache).rglob("*.npz")}
        assert len(files) == len(pairs)
        for vols, disp, stem in pairs:
            meta = read_metadata(files[stem])
            assert meta is not None
            assert meta["settings"]["hparams"] == json.loads(
                json.dumps(dict(target.hparams), sort_keys=True)
            )
            stored = load_target(files[stem])
            fresh = target(vols, disp)[0]
            assert fresh.shape[0] <= stored.shape[0]
            fresh = pad_slots(fresh, stored.shape[0]).to(torch.float16).float()
            torch.testing.assert_close(stored, fresh, rtol=1e-3, atol=1e-3)


def _check_student_beats_constant(out_dir: Path, num_slots: int) -> None:
    """A MIDAS student trained on the run's data and targets fits them better than the best
    constant (the training median); a broken loss or target does not."""
    from midas_loss.estimators import soft_argmin
    from midas_loss.metrics import epe

    data = out_dir / "data"
    smoke = C.PRESETS["smoke"]
    job = {
        "name": "check",
        "arch": "gwc",
        "width": smoke.net_width,
        "num_bins": smoke.num_bins,
        "method": "midas",
        "init_seed": 0,
        "data_seed": 0,
        "steps": 30,
        "batch_size": 2,
        "lr": 2e-2,
        "root": str(data),
        "filelist": str(data / "train.txt"),
        "cache": str(out_dir / "cache_midas"),
        "num_slots": num_slots,
        "checkpoint": str(out_dir / "check.pt"),
    }
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        net = T.train(job)
        lefts, rights, disp = T.load_images(job["root"], job["filelist"])
        with torch.no_grad():
            pred = soft_argmin(net(lefts.float() / 255, rights.float() / 255))
    finally:
        torch.set_num_threads(threads)
    const = torch.full_like(disp, float(disp[torch.isfinite(disp)].median()))
    d = smoke.num_bins
    assert float(epe(pred, disp, max_disp=d)) < 0.9 * float(epe(const, disp, max_disp=d))


def test_demo_subcommand() -> None:
    from midas_loss.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert "demo" in sub.choices
    args = build_parser().parse_args(["demo", "--quick", "--seeds", "3", "--out", "x"])
    cfg = demo_cli.config_from_args(args)
    assert cfg.seeds == (3,) and cfg.out == "x" and cfg.steps == C.PRESETS["quick"].steps


# ------------------------------------------------------------------------------ pieces
def _volumes(seed: int, m: int = 3, d: int = 40, h: int = 5, w: int = 6) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.softmax(3 * torch.randn(1, d, h, w, generator=g), 1) for _ in range(m)]


@pytest.mark.parametrize("seed", range(4))
def test_min_pts_one_is_no_filtering(seed: int) -> None:
    """The pipeline makes the 'without filtering' targets with --min-pts 1; at min_pts = 2 this
    is exactly drop_noise=False (noise = points without a neighbour, each kept alone)."""
    vols = _volumes(seed)
    disp = torch.rand(1, 5, 6, generator=torch.Generator().manual_seed(100 + seed)) * 39
    # A cap of 8 modes per member leaves isolated points (noise) in these volumes.
    a = midas_target(vols, disp, min_pts=2, drop_noise=False, max_modes=8)
    b = midas_target(vols, disp, min_pts=1, max_modes=8)
    filtered = midas_target(vols, disp, max_modes=8)
    assert a.shape == b.shape
    torch.testing.assert_close(a, b)
    assert (a[:, :, 0] > 0).sum() > (filtered[:, :, 0] > 0).sum()  # there was noise to keep


def test_runner_spawns_workers_and_writes_shards(tmp_path: Path) -> None:
    pytest.importorskip("PIL")
    pytest.importorskip("skimage")
    runner = R.Runner(2, 1)
    try:
        bar = Progress(3, "t", unit="pair", enabled=False)
        cfg = {"height": 16, "width": 24, "disp_range": (1.0, 6.0)}
        res = runner.map(
            R.write_shard,
            [(str(tmp_path), [0, 1], cfg, "a.txt"), (str(tmp_path), [2], cfg, "b.txt")],
            bar,
            count=lambda n: n,
        )
    finally:
        runner.close()
    assert res == [2, 1] and bar.n == 3
    assert len((tmp_path / "a.txt").read_text().splitlines()) == 2
    assert sorted(p.name for p in (tmp_path / "left").iterdir()) == [
        "000000.png",
        "000001.png",
        "000002.png",
    ]


def _fake_results(values: dict[str, list[float]]) -> dict:
    def score(v: float) -> dict:
        s = {"epe": v, "bad_1": 3 * v, "bad_2": 2 * v, "bad_3": v}
        return {"half": {"soft_argmin": s, "dme": {k: x / 2 for k, x in s.items()}}}

    students = [
        {"name": f"{m}-s{i}", "method": m, "seed": i, "scores": score(v)}
        for m, vs in values.items()
        for i, v in enumerate(vs)
    ]
    return {
        "students": students,
        "members": [{"name": "gwc-s0", "scores": score(9.0)}],
        "constants": {
            "constant (train median)": score(20.0)["half"] and {"half": score(20.0)["half"]}
        },
        "resolutions": {"half": 48},
        "evaluation_sizes": {"half": [250, 370]},
    }


def test_format_tables_mean_and_half_range() -> None:
    table = Rep.format_tables(_fake_results({"midas": [1.0, 2.0, 4.0], "smooth_l1": [3.0]}))
    midas = next(s for s in table.splitlines() if s.startswith("| MIDAS (n=3)"))
    cells = [c.strip() for c in midas.strip("|").split("|")][1:]
    # soft-argmin EPE: mean 7/3, half-range (4 - 1) / 2; >1px = 3x; DME halves
    assert cells[0] == f"{7 / 3:.2f} ± 1.50"
    assert cells[1] == f"{7:.2f} ± 4.50"
    assert cells[4] == f"{7 / 6:.2f} ± 0.75"
    single = next(s for s in table.splitlines() if s.startswith("| smooth-L1"))
    assert "±" not in single and "3.00" in single
    assert "| member gwc-s0 (LaplacianCE) | 9.00 |" in table
    assert "Motorcycle, half resolution (250x370, D = 48)" in table


def test_scores_match_a_numpy_reference() -> None:
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(7, 9, generator=g) * 30
    gt[0, :3] = math.inf
    gt[1, 1] = 50.0  # >= D: not evaluated
    pred = gt.nan_to_num(posinf=0.0) + torch.randn(7, 9, generator=g) * 2
    s = T.scores(pred, gt, 48)
    p, t = pred.numpy().ravel(), gt.numpy().ravel()
    ok = np.isfinite(t) & (t > 0) & (t < 48)
    err = np.abs(p[ok] - t[ok])
    assert s["epe"] == pytest.approx(err.mean(), rel=1e-5)
    for k in (1, 2, 3):
        assert s[f"bad_{k}"] == pytest.approx(100 * (err > k).mean(), rel=1e-5)


def test_lr_schedule_warms_up_and_decays() -> None:
    f = [T.lr_factor(s, 100) for s in range(100)]
    assert f[0] == pytest.approx(0.2) and f[4] == pytest.approx(1.0)
    assert all(a >= b for a, b in itertools.pairwise(f[4:])) and f[-1] >= 0.05


def test_schedule_and_estimate() -> None:
    assert R.schedule([3.0, 2.0, 2.0, 1.0], 2) == 4.0
    assert R.schedule([5.0], 2) == 5.0
    calib = {"step_gwc": 0.5, "step_concat": 0.5, "forward_gwc": 0.05, "forward_concat": 0.05}
    calib.update(eval=1.0, pair=0.05, target=0.3, write=0.01, read=0.002, step_mixture=0.6)
    one = R.estimate_seconds(C.PRESETS["default"], calib)
    more = R.estimate_seconds(dataclasses.replace(C.PRESETS["default"], steps=1000), calib)
    assert one["total"] == pytest.approx(sum(v for k, v in one.items() if k != "total"))
    assert more["students"] > 1.9 * one["students"] - 60 and more["ensemble"] == one["ensemble"]


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"steps": 0}, "steps: expected"),
        ({"disp_range": (2.0, 60.0)}, "disp_range: expected 0 <= low < high < num_bins=48"),
        ({"methods": ("midas", "l2")}, "methods\\[1\\]"),
        ({"seeds": (0, 0)}, "seeds: expected distinct"),
        ({"member_archs": ("psm",)}, "member_archs\\[0\\]"),
        ({"net_width": 12}, "net_width: expected a multiple of 8"),
        ({"height": 8}, "height, width: expected at least 16"),
    ],
)
def test_config_validation(kw: dict, match: str) -> None:
    with pytest.raises((TypeError, ValueError), match=match):
        C.DemoConfig(**kw)


def test_config_from_args() -> None:
    parser = demo_cli.add_arguments(argparse.ArgumentParser())
    cfg = demo_cli.config_from_args(
        parser.parse_args(["--smoke", "--methods", "midas", "--no-figures"])
    )
    assert cfg.methods == ("midas",) and not cfg.figures and cfg.workers == 1
    cfg = demo_cli.config_from_args(parser.parse_args(["--steps", "7", "--seeds", "4", "5"]))
    assert (
        cfg.steps == 7
        and cfg.seeds == (4, 5)
        and cfg.member_steps == C.PRESETS["default"].member_steps
    )
    assert cfg.workers <= (os.cpu_count() or 1)
    with pytest.raises(SystemExit):
        parser.parse_args(["--quick", "--smoke"])


def test_load_members_round_trip(tmp_path: Path) -> None:
    net = T.build_net("concat", 8, 24, seed=3).eval()
    path = tmp_path / "member_x.pt"
    torch.save({"arch": "concat", "width": 8, "num_bins": 24, "state_dict": net.state_dict()}, path)
    (m,) = T.load_members([path])
    x = torch.rand(1, 3, 16, 24)
    with torch.no_grad():
        torch.testing.assert_close(m(x, x), net(x, x))
        wide = T.load_net(str(path), 40)(x, x)  # the same weights with more bins
    assert wide.shape == (1, 40, 16, 24)
