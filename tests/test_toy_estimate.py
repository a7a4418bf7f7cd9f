"""The mini-pipeline's default and --full configurations, its calibration, time estimate and
summary (no timing asserts: the measured numbers are only checked for presence and sign)."""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from midas_loss.cli import demo as demo_cli
from midas_loss.modes import count_modes
from midas_loss.toy import config as C
from midas_loss.toy import estimate as E
from midas_loss.toy import report as Rep

CALIB = {
    "step_gwc": 0.4,
    "step_concat": 0.5,
    "forward_gwc": 0.05,
    "forward_concat": 0.06,
    "eval": 1.0,
    "pair": 0.05,
    "target": 0.3,
    "write": 0.01,
    "read": 0.002,
    "step_mixture": 0.45,
    "workers": 2.0,
}


# ------------------------------------------------------------------------------ configurations
def test_default_is_every_stage_with_paired_seeds_and_full_is_the_old_default() -> None:
    d, full = C.PRESETS["default"], C.PRESETS["full"]
    assert full == C.DemoConfig()
    assert {"laplacian_ce", "midas"} <= set(d.methods) and len(d.seeds) >= 3
    assert d.full_resolution and len(d.member_archs) * len(d.member_seeds) >= 2
    assert d.workers == full.workers and d.eval_scale == "half"
    # the presets of the study runs are the old default's sizes (DemoConfig's own)
    for name in ("study", "baselines"):
        p = C.PRESETS[name]
        assert (p.train_pairs, p.member_steps, p.net_width) == (
            full.train_pairs,
            full.member_steps,
            full.net_width,
        )


def test_full_flag_selects_the_full_preset() -> None:
    parser = demo_cli.add_arguments(argparse.ArgumentParser())
    assert demo_cli.config_from_args(parser.parse_args([])).methods == C.PRESETS["default"].methods
    cfg = demo_cli.config_from_args(parser.parse_args(["--full", "--seeds", "3", "4"]))
    assert cfg.train_pairs == C.PRESETS["full"].train_pairs and cfg.seeds == (3, 4)
    assert cfg.methods == C.PRESETS["full"].methods
    for other in ("--quick", "--smoke", "--study"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--full", other])


# ------------------------------------------------------------------------------ the estimate
def test_estimate_counts_every_stage_from_the_calibration() -> None:
    cfg = C.PRESETS["default"]
    est = E.estimate_seconds(cfg, CALIB)
    assert set(est) == {"data", "ensemble", "targets", "students", "total"}
    assert est["total"] == pytest.approx(sum(v for k, v in est.items() if k != "total"))
    n = cfg.workers
    assert est["data"] == pytest.approx(cfg.train_pairs * CALIB["pair"] / n)
    # the full-resolution evaluation costs pixels x bins more than the half-resolution one
    ratio = 500 * 741 * cfg.full_bins / (250 * 370 * cfg.num_bins)
    one = dataclasses.replace(cfg, workers=1)  # no scheduling: the jobs' sum
    half = E.estimate_seconds(dataclasses.replace(one, full_resolution=False), CALIB)
    nets = len(cfg.methods) * len(cfg.seeds)
    added = E.estimate_seconds(one, CALIB)["students"] - half["students"]
    assert added == pytest.approx(nets * ratio * CALIB["eval"])
    # one MIDAS cache: its images split over the workers, plus one start-up
    per_image = CALIB["forward_gwc"] * 2 + CALIB["forward_concat"] * 2
    per_image += CALIB["target"] + CALIB["write"] + CALIB["read"]
    startup = E.STARTUP_PAIRS * CALIB["pair"]
    assert est["targets"] == pytest.approx(cfg.train_pairs * per_image / n + startup)
    # a MIDAS student steps with the mixture loss and reads a target per sample
    lce = dataclasses.replace(one, methods=("laplacian_ce",))
    both = dataclasses.replace(one, methods=("laplacian_ce", "midas"))
    added = E.estimate_seconds(both, CALIB)["students"] - E.estimate_seconds(lce, CALIB)["students"]
    step = CALIB["step_mixture"] + cfg.batch_size * CALIB["read"]
    eval_one = CALIB["eval"] * (1 + ratio)
    assert added == pytest.approx(len(cfg.seeds) * (cfg.steps * step * 1.05 + eval_one))
    lce_job = cfg.steps * CALIB["step_gwc"] * 1.05 + eval_one
    assert E.estimate_seconds(lce, CALIB)["students"] == pytest.approx(len(cfg.seeds) * lce_job)
    # a slower machine (every measured time x 2) gets twice the estimate
    slow = E.estimate_seconds(cfg, {k: 2 * v for k, v in CALIB.items()})
    assert slow["total"] == pytest.approx(2 * est["total"])
    alone = E.estimate_seconds(dataclasses.replace(cfg, workers=1), CALIB)["students"]
    assert 1.8 * est["students"] < alone <= 2 * est["students"]  # 15 jobs on 2 workers


def test_full_is_several_times_the_default() -> None:
    d = E.estimate_seconds(C.PRESETS["default"], CALIB)["total"]
    wide = {k: 2 * CALIB[k] for k in ("step_gwc", "step_concat", "step_mixture")}  # width 32
    f = E.estimate_seconds(C.PRESETS["full"], {**CALIB, **wide})["total"]
    assert f > 2 * d


# ------------------------------------------------------------------------------ the calibration
def test_synthetic_volumes_have_the_tails_of_trained_members() -> None:
    vols, label = E.synthetic_volumes(3, 48, 8, 20, seed=1)
    assert len(vols) == 3 and label.shape == (1, 8, 20)
    for v in vols:
        assert v.shape == (1, 48, 8, 20) and (v > 0).all()
        torch.testing.assert_close(v.sum(1), torch.ones(1, 8, 20))
        # the label's bin holds the peak of most pixels
        peak = v.argmax(1).float()
        assert ((peak - label).abs() <= 2).float().mean() > 0.6
    # many one-bin tail modes per pixel, as Algorithm 1 finds in trained toy members (median
    # 18 there, docs/mini_pipeline.md)
    counts = torch.stack([count_modes(v) for v in vols]).float()
    assert 10 <= float(counts.median()) <= 30


def test_calibrate_worker_measures_every_key(tmp_path: Path) -> None:
    pytest.importorskip("skimage")
    pytest.importorskip("PIL")
    cfg = dataclasses.replace(C.PRESETS["smoke"], out=str(tmp_path / "run"))
    res = E.calibrate_worker(cfg, 0, str(tmp_path))
    keys = {"step_gwc", "step_concat", "forward_gwc", "forward_concat", "eval", "pair"}
    assert keys | {"target", "write", "read", "step_mixture"} == set(res)
    assert all(math.isfinite(v) and v > 0 for v in res.values())
    est = E.estimate_seconds(cfg, {**res, "workers": 1.0})
    assert math.isfinite(est["total"]) and est["total"] > 0


def test_calibrate_runs_all_workers_at_once_and_averages(tmp_path: Path) -> None:
    cfg = dataclasses.replace(C.PRESETS["default"], out=str(tmp_path / "a" / "run"), workers=2)
    seen: list[tuple[Any, ...]] = []

    def run_on(fn: Any, args: list[tuple[Any, ...]]) -> list[dict[str, float]]:
        assert fn is E.calibrate_worker
        seen.extend(args)
        # the folder the workers meet in is on the run's disk (the nearest existing folder)
        assert Path(args[0][2]).parent == tmp_path
        return [{"step_gwc": 1.0, "eval": 2.0}, {"step_gwc": 3.0, "eval": 2.0}]

    res = E.calibrate(cfg, run_on)
    assert [a[1] for a in seen] == [0, 1] and {a[3] for a in seen} == {2}
    assert len({a[2] for a in seen}) == 1 and not Path(seen[0][2]).exists()  # cleaned up
    assert res["step_gwc"] == 2.0 and res["eval"] == 2.0 and res["workers"] == 2.0
    assert res["seconds"] >= 0


# ------------------------------------------------------------------------------ the summary
def _students(values: dict[str, list[float]], full_shift: float = 0.0) -> list[dict[str, Any]]:
    def scores(v: float) -> dict[str, Any]:
        s = {"epe": v, "bad_1": 3 * v, "bad_2": 2 * v, "bad_3": v}
        f = {k: x + full_shift for k, x in s.items()}
        return {
            "half": {"soft_argmin": s, "dme": s},
            "full": {"soft_argmin": f, "dme": f},
        }

    return [
        {"method": m, "seed": i, "scores": scores(v)} for m, vs in values.items() for i, v in enumerate(vs)
    ]


def test_summary_says_yes_only_when_an_interval_excludes_zero() -> None:
    from scipy import stats

    base = [2.0, 2.5, 1.8, 2.2, 2.1]
    better = [b - 0.3 + 0.01 * i for i, b in enumerate(base)]  # consistently lower
    noisy = [b + (0.3 if i % 2 else -0.3) for i, b in enumerate(base)]
    runs = _students({"smooth_l1": noisy, "laplacian_ce": base, "midas": better})
    summary = Rep.summarize(runs, ["half", "full"])
    assert summary is not None and list(summary["arms"]) == ["midas", "smooth_l1"]  # MIDAS first
    midas, smooth = summary["arms"]["midas"], summary["arms"]["smooth_l1"]
    assert midas["larger_than_noise"] and len(midas["rows"]) == 4 and len(midas["decided"]) == 4
    assert not smooth["larger_than_noise"] and smooth["decided"] == []
    d = np.subtract(better, base)
    half = stats.t.ppf(0.975, 4) * d.std(ddof=1) / math.sqrt(5)
    row = midas["rows"][0]
    assert row["mean"] == pytest.approx(d.mean()) and row["low"] == pytest.approx(d.mean() - half)
    assert row["high"] == pytest.approx(d.mean() + half) and row["better"] == 5
    text = Rep.format_summary(summary)
    assert "- MIDAS: yes, in 4 of 4 intervals" in text and "larger than the noise: MIDAS better" in text
    assert "- smooth-L1 on soft-argmin: no, all 4 intervals include 0" in text
    assert summary["expected_by_chance"] == pytest.approx(0.2)


def test_summary_needs_the_baseline_and_another_method_on_two_seeds() -> None:
    assert Rep.summarize(_students({"laplacian_ce": [1.0], "midas": [2.0]}), ["half"]) is None
    assert Rep.summarize(_students({"smooth_l1": [1.0, 2.0], "midas": [2.0, 1.0]}), ["half"]) is None
    assert Rep.summarize(_students({"laplacian_ce": [1.0, 2.0]}), ["half"]) is None


def test_write_text_is_atomic(tmp_path: Path) -> None:
    path = tmp_path / "table.md"
    Rep.write_text(path, "a\n")
    Rep.write_text(path, "b\n")
    assert path.read_text() == "b\n" and [p.name for p in tmp_path.iterdir()] == ["table.md"]
