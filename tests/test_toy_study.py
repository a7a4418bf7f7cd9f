"""The study mode of the mini-pipeline (``midas-loss demo --study``): its statistics against a
direct computation, its run at smoke size, and the paired design (same initialisation and
batches for every arm of a seed)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import runpy
from pathlib import Path
from typing import Any

import pytest
import torch

from midas_loss.cli import demo as demo_cli
from midas_loss.toy import config as C
from midas_loss.toy import pipeline as P
from midas_loss.toy import runner as R
from midas_loss.toy import stats as S
from midas_loss.toy import study as St
from midas_loss.toy import training as T

#: Two-sided 95 % Student-t quantiles t(0.975, df), from a printed table (not from scipy).
T975 = {1: 12.706204736174707, 4: 2.7764451051977987}

#: The arms of the smoke-size study run: the baseline and the two arms whose targets only the
#: study makes (the official preset, the 2-member ensemble); the other arms go through the
#: same code (target loop, jobs, training) and run in
#: tests/test_examples.py::test_mini_pipeline_smoke. Kept small for CI (2 cores).
ARMS = ("laplacian_ce", "midas_official", "midas_two")


# ------------------------------------------------------------------------------ statistics
def test_paired_t_interval_of_known_numbers() -> None:
    arm = [1.0, 1.5, 0.8, 1.2, 0.9]
    base = [1.2, 1.6, 1.1, 1.1, 1.3]
    # d = -0.2, -0.1, -0.3, +0.1, -0.4: mean -0.18, squared deviations sum to 0.148
    sd = math.sqrt(0.148 / 4)
    half = T975[4] * sd / math.sqrt(5)
    got = S.paired_difference(arm, base)
    assert got.mean == pytest.approx(-0.18)
    assert got.std == pytest.approx(sd)
    assert (got.low, got.high) == (pytest.approx(-0.18 - half), pytest.approx(-0.18 + half))
    assert got.low == pytest.approx(-0.41884, abs=1e-5) and got.high == pytest.approx(0.05884, abs=1e-5)
    assert (got.n, got.better, got.worse, got.ties, got.confidence) == (5, 4, 1, 0, 0.95)
    assert not got.excludes_zero
    # a shift that is the same in every seed: a zero-width interval that excludes 0
    shifted = S.paired_difference([2.0, 3.0, 4.0], [1.0, 2.0, 3.0])
    assert (shifted.low, shifted.high, shifted.better, shifted.worse) == (1.0, 1.0, 0, 3)
    assert shifted.excludes_zero
    # ties count as neither better nor worse; a wider level gives a wider interval
    tied = S.paired_difference([1.0, 2.0, 5.0], [1.0, 3.0, 4.0])
    assert (tied.better, tied.worse, tied.ties) == (1, 1, 1)
    wide = S.paired_difference(arm, base, confidence=0.99)
    assert wide.low < got.low and wide.high > got.high
    assert S.mean_std([1.0, 2.0, 4.0]) == (pytest.approx(7 / 3), pytest.approx(math.sqrt(7 / 3)))
    assert S.mean_std([3.0]) == (3.0, 0.0)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (([1.0], [2.0]), "arm: expected at least 2 seeds"),
        (([1.0, 2.0], [2.0, 3.0, 4.0]), "arm, baseline: expected two sequences of one length"),
        (([1.0, math.nan], [2.0, 3.0]), "arm, baseline: expected finite values"),
        (([1.0, 2.0], [2.0, 3.0], 1.0), "confidence: expected a level in \\(0, 1\\), got 1.0"),
    ],
)
def test_paired_difference_rejects_bad_input(args: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        S.paired_difference(*args)


def _records(values: dict[str, list[float]]) -> list[dict[str, Any]]:
    def scores(v: float) -> dict[str, Any]:
        s = {"epe": v, "bad_1": 3 * v, "bad_2": 2 * v, "bad_3": v}
        return {"half": {"soft_argmin": s, "dme": {k: x / 2 for k, x in s.items()}}}

    return [
        {"method": m, "seed": seed, "scores": scores(v)}
        for m, vs in values.items()
        for seed, v in zip((3, 1, 2), vs, strict=False)
    ]


def test_compare_arms_pairs_by_seed_and_checks_the_seeds() -> None:
    # seeds 3, 1, 2 in this order: sorted to 1, 2, 3 in both arms before pairing
    st = S.compare_arms(_records({"laplacian_ce": [1.0, 2.0, 3.0], "midas": [0.5, 2.5, 2.0]}), ["half"])
    assert st["seeds"] == [1, 2, 3] and st["baseline"] == "laplacian_ce"
    assert "scipy.stats.t" in st["interval"]
    cell = st["cells"]["half"]["dme"]["bad_1"]
    assert cell["midas"]["values"] == [3.75, 3.0, 0.75] and cell["laplacian_ce"]["difference"] is None
    want = S.paired_difference([3.75, 3.0, 0.75], [3.0, 4.5, 1.5])
    assert cell["midas"]["difference"] == dataclasses.asdict(want)
    with pytest.raises(ValueError, match="arm 'midas' expected the baseline's seeds"):
        S.compare_arms(_records({"laplacian_ce": [1.0, 2.0, 3.0], "midas": [1.0, 2.0]}), ["half"])
    with pytest.raises(ValueError, match="baseline: expected one of the trained methods"):
        S.compare_arms(_records({"midas": [1.0, 2.0]}), ["half"])


# ------------------------------------------------------------------------------ configuration
def test_study_configuration_and_command_line() -> None:
    study = C.PRESETS["study"]
    assert study.study and study.methods == C.STUDY_ARMS and len(study.seeds) >= 5
    assert set(C.STUDY_ARMS) | set(C.BASELINE_ARMS) == set(C.LABELS) and set(C.TARGETS) <= set(C.LABELS)
    parser = demo_cli.add_arguments(argparse.ArgumentParser())
    cfg = demo_cli.config_from_args(parser.parse_args(["--study", "--seeds", "0", "1", "2", "--workers", "1"]))
    assert cfg.study and cfg.seeds == (0, 1, 2) and cfg.workers == 1 and cfg.methods == C.STUDY_ARMS
    assert demo_cli.run_from_args(parser.parse_args(["--study", "--seeds", "0"]), []) == 2
    with pytest.raises(SystemExit):
        parser.parse_args(["--study", "--quick"])
    with pytest.raises(ValueError, match="seeds: study=True expected at least 2 seeds"):
        dataclasses.replace(study, seeds=(0,))
    with pytest.raises(ValueError, match=r"methods: study=True expected the compare_to arms \['laplacian_ce'\]"):
        dataclasses.replace(study, methods=("midas", "smooth_l1"))
    with pytest.raises(ValueError, match="member_archs, member_seeds: a 2-member sub-ensemble"):
        dataclasses.replace(study, member_seeds=(0,))
    assert C.two_members(("gwc", "concat"), (0, 1)) == [("gwc", 0), ("concat", 0)]
    assert C.two_members(("gwc",), (4, 5, 6)) == [("gwc", 4), ("gwc", 5)]


def test_study_estimate_scales_with_seeds_and_workers() -> None:
    calib = {"step_gwc": 0.4, "step_concat": 0.5, "forward_gwc": 0.05, "forward_concat": 0.06}
    calib.update(eval=1.0, pair=0.05, target=0.3, write=0.01, read=0.002, step_mixture=0.45, workers=2.0)
    study = C.PRESETS["study"]
    est = R.estimate_seconds(study, calib)
    more = R.estimate_seconds(dataclasses.replace(study, seeds=tuple(range(10))), calib)
    one = R.estimate_seconds(dataclasses.replace(study, workers=1), calib)
    full = R.estimate_seconds(C.PRESETS["full"], calib)
    assert more["students"] == pytest.approx(2 * est["students"], rel=0.05)
    assert one["students"] > 1.7 * est["students"] and one["ensemble"] > 1.7 * est["ensemble"]
    # four target caches, one of them from 2 of the 4 members: between 3 and 4 of --full's 2
    per_cache = full["targets"] / 2
    assert 3 * per_cache < est["targets"] < 4 * per_cache


# ------------------------------------------------------------------------------ the study run
@pytest.fixture(scope="module")
def smoke_study(tmp_path_factory: pytest.TempPathFactory) -> tuple[C.DemoConfig, dict[str, Any]]:
    pytest.importorskip("skimage")
    pytest.importorskip("PIL")
    out = tmp_path_factory.mktemp("study")
    cfg = dataclasses.replace(
        C.PRESETS["smoke"],
        out=str(out),
        num_bins=24,
        member_archs=("gwc",),
        member_seeds=(0, 1, 2),
        methods=ARMS,
        seeds=(0, 1),
        study=True,
        eval_scale="quarter",
        figures=False,
        progress=False,
    )
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        results = P.run_pipeline(cfg, log=lambda _m: None, command="midas-loss demo --study")
    finally:
        torch.set_num_threads(threads)
    return cfg, results


def test_study_statistics_match_a_direct_computation(smoke_study: tuple) -> None:
    cfg, results = smoke_study
    out = Path(cfg.out)
    saved = json.loads((out / "results.json").read_text())
    st = saved["study"]
    assert st["arms"] == list(ARMS) and st["seeds"] == [0, 1]
    assert list(st["cells"]) == ["quarter"] and saved["evaluation_sizes"]["quarter"] == [125, 185]
    runs = {(s["method"], s["seed"]): s["scores"]["quarter"] for s in saved["students"]}
    for est in ("dme", "soft_argmin"):
        for metric in S.METRICS:
            row = st["cells"]["quarter"][est][metric]
            base = [runs[("laplacian_ce", i)][est][metric] for i in (0, 1)]
            for arm in ARMS:
                vals = [runs[(arm, i)][est][metric] for i in (0, 1)]
                assert row[arm]["values"] == vals
                assert row[arm]["mean"] == pytest.approx((vals[0] + vals[1]) / 2)
                assert row[arm]["std"] == pytest.approx(abs(vals[0] - vals[1]) / math.sqrt(2))
                if arm == "laplacian_ce":
                    continue
                d = [v - b for v, b in zip(vals, base, strict=True)]
                half = T975[1] * abs(d[0] - d[1]) / 2  # sd(d) / sqrt(2) = |d0 - d1| / 2
                diff = row[arm]["difference"]
                assert diff["mean"] == pytest.approx(sum(d) / 2, abs=1e-9)
                assert diff["low"] == pytest.approx(sum(d) / 2 - half, abs=1e-9)
                assert diff["high"] == pytest.approx(sum(d) / 2 + half, abs=1e-9)
                assert diff["better"] == sum(x < 0 for x in d) and diff["n"] == 2
    md = (out / "study.md").read_text()
    assert md == St.format_study(results)
    assert "Command: `midas-loss demo --study`" in md and "paired t-interval" in md
    for arm in ARMS:
        assert f"| {C.LABELS[arm]} (n=2) |" in md
    # every difference is written with its interval
    d = st["cells"]["quarter"]["dme"]["epe"]["midas_two"]["difference"]
    assert f"{d['mean']:+.2f} [{d['low']:+.2f}, {d['high']:+.2f}] ({d['better']}/2 better)" in md


def test_study_runs_every_arm_on_its_own_targets(smoke_study: tuple) -> None:
    from midas_loss.io import read_metadata

    cfg, results = smoke_study
    out = Path(cfg.out)
    ens = runpy.run_path(str(out / "ensemble.py"))
    assert [Path(c).name for c in ens["TWO"]] == ["member_gwc-s0.pt", "member_gwc-s1.pt"]
    assert len(ens["CHECKPOINTS"]) == 3
    for m in ("midas_official", "midas_two"):
        spec = C.TARGETS[m]
        files = sorted((out / spec.cache).rglob("*.npz"))
        assert len(files) == cfg.train_pairs and results["num_slots"][m] >= 1
        meta = read_metadata(files[0])
        assert meta is not None
        assert meta["settings"]["preset"] == ("official" if m == "midas_official" else "paper")
        assert len(meta["members"]) == (2 if m == "midas_two" else 3)
    assert not (out / C.TARGETS["midas"].cache).exists()  # only the arms' caches
    assert [s["method"] for s in results["students"]] == list(ARMS) * 2


def test_arms_of_a_seed_share_initialisation_and_batches(smoke_study: tuple, tmp_path: Path) -> None:
    """The study's jobs: for a given seed every arm starts from the same weights and sees the
    same batches in the same order (and another seed does not)."""
    cfg, results = smoke_study
    out = Path(cfg.out)
    base = P.base_job(cfg, out / "data" / "train.txt", results["resolutions"])
    jobs = P.student_jobs(cfg, out, base, results["num_slots"])
    seen: dict[tuple[str, int], tuple[dict[str, torch.Tensor], list[list[int]], dict[str, torch.Tensor]]] = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for job in jobs:
            job = dict(job, steps=3, checkpoint=str(tmp_path / f"{job['name']}.pt"))
            init: dict[str, torch.Tensor] = {}
            batches: list[list[int]] = []

            def watch(step: int, idx: torch.Tensor, net: torch.nn.Module, init=init, batches=batches) -> None:
                if step == 0:
                    init.update({k: v.clone() for k, v in net.state_dict().items()})
                batches.append(idx.tolist())

            net = T.train(job, on_batch=watch)
            seen[(job["method"], job["init_seed"])] = (init, batches, net.state_dict())
    finally:
        torch.set_num_threads(threads)
    for seed in (0, 1):
        ref_init, ref_batches, ref_final = seen[("laplacian_ce", seed)]
        assert len(ref_batches) == 3
        for arm in ("midas_official", "midas_two"):
            init, batches, final = seen[(arm, seed)]
            assert batches == ref_batches
            assert all(torch.equal(init[k], ref_init[k]) for k in ref_init)
            assert any(not torch.equal(final[k], ref_final[k]) for k in ref_final)  # other loss
    init0, batches0, _ = seen[("laplacian_ce", 0)]
    init1, batches1, _ = seen[("laplacian_ce", 1)]
    assert batches0 != batches1 and any(not torch.equal(init0[k], init1[k]) for k in init0)
    assert [b.tolist() for b in T.batch_order(4, cfg.batch_size, 3, seed=0)] == batches0


def test_study_figures(smoke_study: tuple, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    _cfg, results = smoke_study
    paths = St.write_study_figures(results, tmp_path, lambda _m: None)
    assert [Path(p).name for p in paths] == ["study_quarter.png"]
    assert Path(paths[0]).stat().st_size > 10_000
