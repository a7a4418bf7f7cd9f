"""The paper's baselines in the toy study (``midas-loss demo --study baselines``): their arms
and targets (ADL, the four distillation targets, the MIDAS ensemble grid), the preset and its
estimate, a run at smoke size whose cached targets are checked against an independent
computation, and the paper's orderings."""

from __future__ import annotations

import argparse
import dataclasses
import json
import runpy
from pathlib import Path
from typing import Any

import pytest
import torch

from midas_loss import (
    TARGET_NAMES,
    ADLTarget,
    DistillationTarget,
    DistributionCE,
    MixtureLaplacianCE,
    OnlineTarget,
)
from midas_loss.cli import demo as demo_cli
from midas_loss.cli.generate import main as generate_main
from midas_loss.toy import config as C
from midas_loss.toy import estimate as E
from midas_loss.toy import paper as Pa
from midas_loss.toy import pipeline as P
from midas_loss.toy import stats as S
from midas_loss.toy import targets as Tg
from midas_loss.toy import training as T

CALIB = {
    "step_gwc": 0.4,
    "step_concat": 0.5,
    "forward_gwc": 0.05,
    "forward_concat": 0.06,
    "adl_target": 0.8,
    "dense_target": 0.02,
    "eval": 1.0,
    "pair": 0.05,
    "target": 0.3,
    "write": 0.01,
    "read": 0.002,
    "step_mixture": 0.45,
    "workers": 2.0,
}


# ------------------------------------------------------------------------------ configuration
def test_baseline_arms_and_their_targets() -> None:
    assert set(C.STUDY_ARMS) | set(C.BASELINE_ARMS) == set(C.LABELS)
    for arm in C.BASELINE_ARMS:
        if arm != "laplacian_ce":
            spec = C.TARGETS[arm]
            assert spec.target in TARGET_NAMES and spec.cache.startswith("cache_")
    assert {C.TARGETS[m].target for m in ("adl", "kd", "average", "entropy", "confidence")} == {
        "adl", "kd", "average", "entropy", "confidence"
    }
    caches = [s.cache for s in C.TARGETS.values()]
    assert len(set(caches)) == len(caches)
    archs, seeds = ("gwc", "concat"), (0, 1)
    assert C.spec_members("all", archs, seeds) == [("gwc", 0), ("gwc", 1), ("concat", 0), ("concat", 1)]
    assert C.spec_members(C.TARGETS["midas_1x1"].members, archs, seeds) == [("gwc", 0)]
    assert C.spec_members(C.TARGETS["midas_1x2"].members, archs, seeds) == [("gwc", 0), ("gwc", 1)]
    # 2x1 is the study's 2-member ablation (one member of each architecture)
    assert C.spec_members(C.TARGETS["midas_2x1"].members, archs, seeds) == C.two_members(archs, seeds)
    with pytest.raises(ValueError, match="a 1x2 sub-ensemble expected at least 1 architectures and 2 seeds, got 2 x 1"):
        C.grid_members(archs, (0,), 1, 2)
    with pytest.raises(ValueError, match="num_archs"):
        C.grid_members(archs, seeds, 0, 1)


def test_baselines_preset_and_command_line() -> None:
    b = C.PRESETS["baselines"]
    assert b.study and b.methods == C.BASELINE_ARMS and b.compare_to == ("midas", "laplacian_ce")
    assert len(b.seeds) == 3 and b.steps == 200 and b.member_steps == C.PRESETS["study"].member_steps
    parser = demo_cli.add_arguments(argparse.ArgumentParser())
    cfg = demo_cli.config_from_args(parser.parse_args(["--study", "baselines", "--workers", "1"]))
    assert cfg.methods == C.BASELINE_ARMS and cfg.compare_to == ("midas", "laplacian_ce")
    # plain --study is unchanged
    cfg = demo_cli.config_from_args(parser.parse_args(["--study", "--seeds", "0", "1"]))
    assert cfg.methods == C.STUDY_ARMS and cfg.compare_to == ("laplacian_ce",) and cfg.seeds == (0, 1)
    with pytest.raises(SystemExit):
        parser.parse_args(["--study", "tables"])
    assert demo_cli.run_from_args(parser.parse_args(["--study", "baselines", "--methods", "adl", "kd"]), []) == 2
    with pytest.raises(ValueError, match=r"expected the compare_to arms \['midas', 'laplacian_ce'\]"):
        dataclasses.replace(b, methods=("laplacian_ce", "adl"))
    with pytest.raises(ValueError, match=r"compare_to\[0\]"):
        dataclasses.replace(b, compare_to=("l2",))
    with pytest.raises(ValueError, match="a 2x1 sub-ensemble"):
        dataclasses.replace(b, member_archs=("gwc",))


def test_baselines_estimate() -> None:
    b = C.PRESETS["baselines"]
    est = E.estimate_seconds(b, CALIB)
    assert est["total"] == pytest.approx(sum(v for k, v in est.items() if k != "total"))
    more = E.estimate_seconds(dataclasses.replace(b, seeds=(0, 1, 2, 3, 4, 5)), CALIB)
    assert more["students"] == pytest.approx(2 * est["students"], rel=0.05)
    # the distillation targets share one pass of the members: one more method adds its own
    # target's time, not the members' forward passes
    few = dataclasses.replace(b, methods=("laplacian_ce", "midas", "kd"))
    two = dataclasses.replace(b, methods=("laplacian_ce", "midas", "kd", "average"))
    per_image = (CALIB["dense_target"] + CALIB["write"]) / b.workers
    added = E.estimate_seconds(two, CALIB)["targets"] - E.estimate_seconds(few, CALIB)["targets"]
    assert added == pytest.approx(b.train_pairs * per_image)
    # ADL's .npy pass counts its per-batch time once per image
    adl = dataclasses.replace(b, methods=("laplacian_ce", "midas", "adl"))
    alone = dataclasses.replace(b, methods=("laplacian_ce", "midas"))
    added = E.estimate_seconds(adl, CALIB)["targets"] - E.estimate_seconds(alone, CALIB)["targets"]
    per_image = (CALIB["adl_target"] / b.batch_size + CALIB["write"]) / b.workers
    assert added == pytest.approx(b.train_pairs * per_image)
    # the grid's caches cost by their members: 1x1 < 1x2 = 2x1 < the full ensemble (roughly)
    cost = {
        m: E.estimate_seconds(dataclasses.replace(b, methods=("laplacian_ce", "midas", m)), CALIB)["targets"]
        for m in ("midas_1x1", "midas_1x2", "midas_2x1")
    }
    assert cost["midas_1x1"] < cost["midas_1x2"] < cost["midas_2x1"]


# ------------------------------------------------------------------------------ the smoke run
@pytest.fixture(scope="module")
def baselines_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[C.DemoConfig, dict[str, Any], list[str]]:
    pytest.importorskip("skimage")
    pytest.importorskip("PIL")
    out = tmp_path_factory.mktemp("baselines")
    cfg = dataclasses.replace(
        C.PRESETS["smoke"],
        out=str(out),
        num_bins=24,
        member_archs=("gwc", "concat"),
        member_seeds=(0, 1),
        methods=C.BASELINE_ARMS,
        seeds=(0, 1),
        study=True,
        compare_to=("midas", "laplacian_ce"),
        figures=False,
        progress=False,
    )
    log: list[str] = []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        results = P.run_pipeline(cfg, log=log.append, command="midas-loss demo --study baselines", generate=generate_main)
    finally:
        torch.set_num_threads(threads)
    return cfg, results, log


def test_estimate_is_printed_before_the_run(baselines_run: tuple) -> None:
    _cfg, results, log = baselines_run
    first = next(i for i, m in enumerate(log) if "estimated time" in m)
    assert first < next(i for i, m in enumerate(log) if m.startswith("1/4 data"))
    assert {"adl_target", "dense_target"} <= set(results["calibration"])
    # every network's scores were appended as it finished
    lines = [json.loads(x) for x in (Path(_cfg.out) / "finished.jsonl").read_text().splitlines()]
    assert len(lines) == len(results["members"]) + len(results["students"])
    got = {(x["method"], x["seed"]): x["scores"] for x in lines[len(results["members"]) :]}
    assert got == {(s["method"], s["seed"]): s["scores"] for s in results["students"]}


def test_cached_targets_are_the_targets_of_the_members_volumes(baselines_run: tuple) -> None:
    """Each cached .npy target equals the target built independently, bit for bit:
    OnlineTarget (the members run as in a training step, image by image as generation runs
    them, on one thread like the run) for the distillation targets, ADLTarget on the batch's
    labels for ADL."""
    cfg, _results, _log = baselines_run
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the convolutions' sums depend on the number of threads
    try:
        _check_cached_targets(cfg)
    finally:
        torch.set_num_threads(threads)


def _check_cached_targets(cfg: C.DemoConfig) -> None:
    out = Path(cfg.out)
    lefts, rights, disps = T.load_images(str(out / "data"), str(out / "data" / "train.txt"))
    checkpoints = runpy.run_path(str(out / "ensemble.py"))["CHECKPOINTS"]
    assert [Path(c).stem for c in checkpoints] == [f"member_{a}-s{s}" for a in cfg.member_archs for s in cfg.member_seeds]
    members = T.load_members(checkpoints)
    idx = torch.tensor([2, 0, 3])
    left, right, disp = lefts[idx].float() / 255, rights[idx].float() / 255, disps[idx]
    for name in Tg.DISTILLATION:
        cached = T.read_npy_targets(out / C.TARGETS[name].cache, idx)
        online = OnlineTarget(members, num_bins=cfg.num_bins, target=DistillationTarget(name), pad_to=Tg.PAD_TO)
        want = torch.cat([online(left[i : i + 1], right[i : i + 1], disp[i : i + 1]) for i in range(3)])
        assert cached.shape == (3, cfg.num_bins, cfg.height, cfg.width) and cached.dtype == torch.float32
        assert torch.equal(cached, want), name
        assert torch.allclose(cached.sum(1), torch.ones(()), atol=1e-5)
    # kd is the first member's distribution, average the members' mean
    with torch.no_grad():
        first = members[0](left[:1], right[:1])
    assert torch.allclose(T.read_npy_targets(out / "cache_kd", [2])[0], first[0], atol=1e-6)
    cached = T.read_npy_targets(out / C.TARGETS["adl"].cache, idx)
    assert torch.equal(cached, ADLTarget(num_bins=cfg.num_bins)(None, disp))
    for name in Tg.NPY_TARGETS:
        assert len(list((out / C.TARGETS[name].cache).glob("*.npy"))) == cfg.train_pairs


def test_each_arm_trains_on_its_target_with_its_kinds_loss(baselines_run: tuple) -> None:
    cfg, results, _log = baselines_run
    out = Path(cfg.out)
    base = P.base_job(cfg, out / "data" / "train.txt", results["resolutions"])
    jobs = {j["name"]: j for j in P.student_jobs(cfg, out, base, results["num_slots"])}
    for arm in C.BASELINE_ARMS:
        for seed in cfg.seeds:  # the pairing: every arm of a seed shares weights and batches
            assert (jobs[f"{arm}-s{seed}"]["init_seed"], jobs[f"{arm}-s{seed}"]["data_seed"]) == (seed, seed)
        if arm == "laplacian_ce":
            continue
        target_of, loss = T.batch_targets(jobs[f"{arm}-s0"], cfg.num_bins, cfg.train_pairs)
        target = target_of(torch.tensor([1, 3]))
        if C.TARGETS[arm].target in Tg.DISTILLATION:
            assert isinstance(loss, DistributionCE) and target.shape == (2, cfg.num_bins, cfg.height, cfg.width)
        else:
            assert isinstance(loss, MixtureLaplacianCE) and target.shape[2:] == (3, cfg.height, cfg.width)
            assert loss.normalize == (arm != "adl")  # ADL's release: weights / max(sum, 1)
    # the 1x1 cache is built from one member, the full one from four
    from midas_loss.io import read_metadata

    for arm, n in (("midas_1x1", 1), ("midas_1x2", 2), ("midas_2x1", 2), ("midas", 4)):
        meta = read_metadata(sorted((out / C.TARGETS[arm].cache).rglob("*.npz"))[0])
        assert meta is not None and len(meta["members"]) == n


def test_baselines_study_against_midas_and_laplacian_ce(baselines_run: tuple) -> None:
    cfg, results, _log = baselines_run
    st, other = results["study"], results["comparisons"]["laplacian_ce"]
    assert st["baseline"] == "midas" and other["baseline"] == "laplacian_ce"
    assert st["arms"] == list(C.BASELINE_ARMS) == other["arms"]
    res = cfg.eval_scale
    for est in ("dme", "soft_argmin"):
        row = st["cells"][res][est]["bad_3"]
        want = S.paired_difference(row["adl"]["values"], row["midas"]["values"])
        assert row["adl"]["difference"] == dataclasses.asdict(want)
        assert other["cells"][res][est]["bad_3"]["adl"]["difference"] == dataclasses.asdict(
            S.paired_difference(row["adl"]["values"], row["laplacian_ce"]["values"])
        )
    md = (Path(cfg.out) / "study.md").read_text()
    assert "| arm - MIDAS |" in md and "## Against LaplacianCE (uni-modal)" in md
    assert "| arm - LaplacianCE (uni-modal) |" in md
    for table in Pa.PAPER_TABLES:
        assert f"### {table}" in md
    # an ordering's row: its interval is the paired difference of the two arms
    rows = Pa.orderings(st)
    r = next(x for x in rows if (x["better"], x["worse"]) == ("average", "kd"))
    cell = st["cells"][res]["dme"]["epe"]
    d = r["toy"][res]["dme"]["epe"]["difference"]
    assert d == dataclasses.asdict(S.paired_difference(cell["average"]["values"], cell["kd"]["values"]))
    assert f"| Average (distillation) - KD (first member) | {d['mean']:+.2f} [{d['low']:+.2f}, {d['high']:+.2f}]" in md


# ------------------------------------------------------------------------------ the paper's orderings
def _study(values: dict[str, list[float]]) -> dict[str, Any]:
    def scores(v: float) -> dict[str, Any]:
        s = {"epe": v, "bad_1": 3 * v, "bad_2": 2 * v, "bad_3": v}
        return {"half": {"soft_argmin": s, "dme": s}}

    recs = [{"method": m, "seed": i, "scores": scores(v)} for m, vs in values.items() for i, v in enumerate(vs)]
    return S.compare_arms(recs, ["half"], baseline="midas")


def test_orderings_follow_the_paper_and_judge_by_the_interval() -> None:
    assert Pa.verdict(-2.0, -0.1) == "agrees" and Pa.verdict(0.1, 2.0) == "contradicts"
    assert Pa.verdict(-0.1, 0.1) == "undecided"
    st = _study(
        {
            "midas": [1.0, 1.1, 0.9],
            "laplacian_ce": [2.0, 2.2, 1.9],  # worse than MIDAS in every seed: agrees
            "adl": [0.5, 0.6, 0.4],  # better than MIDAS in every seed: contradicts the paper
            "midas_1x2": [1.0, 1.2, 0.8],  # the paper's 2-2 split, ordered by the mean: 2x2 first
        }
    )
    found = Pa.orderings(st)
    t3, _t4, t5 = Pa.PAPER_TABLES
    assert [(r["better"], r["worse"]) for r in found if r["table"] == t3] == [
        ("adl", "laplacian_ce"), ("midas", "laplacian_ce"), ("midas", "adl")
    ]
    assert [(r["better"], r["worse"]) for r in found if r["table"] == t5] == [
        ("midas_1x2", "laplacian_ce"), ("midas", "laplacian_ce"), ("midas", "midas_1x2")
    ]
    rows = {(r["better"], r["worse"]): r for r in found if r["table"] != t5}
    rows[("midas", "midas_1x2")] = found[-1]
    assert rows[("adl", "laplacian_ce")]["paper_wins"] == 3  # ADL loses on KITTI 2015
    verdicts = lambda k: {v["verdict"] for e in rows[k]["toy"]["half"].values() for v in e.values()}  # noqa: E731
    assert verdicts(("midas", "laplacian_ce")) == {"agrees"}
    assert verdicts(("midas", "adl")) == {"contradicts"}
    # Table 5's 2x2 against 1x2: 2 of 4 data sets each, 2x2 has the lower mean in the paper
    assert rows[("midas", "midas_1x2")]["paper_wins"] == 2
    assert verdicts(("midas", "midas_1x2")) == {"undecided"}
    md = "\n".join(Pa.format_orderings(st))
    assert "| MIDAS < LaplacianCE (uni-modal) (4/4) | ✓✓✓✓ | ✓✓✓✓ | 8 | 0 |" in md
    assert "| MIDAS < ADL (label only) (4/4) | ✗✗✗✗ | ✗✗✗✗ | 0 | 8 |" in md
    assert Pa.format_orderings(_study({"midas": [1.0, 2.0], "kd": [1.5, 2.5]}))[0].startswith("## ")
    assert Pa.format_orderings(_study({"midas": [1.0, 2.0], "smooth_l1": [1.5, 2.5]})) == []
