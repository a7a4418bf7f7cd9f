"""Settings of the toy mini-pipeline: :class:`DemoConfig`, its named :data:`PRESETS`, the student
methods (:data:`METHODS`, the study's :data:`ABLATIONS`, the paper's baselines and ensemble
grid :data:`BASELINES`, all of them in :data:`LABELS`), the targets the methods train on
(:data:`TARGETS`) and the evaluation thresholds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from ..core.checks import check_choice, check_number

__all__ = [
    "ABLATIONS",
    "BASELINES",
    "BASELINE_ARMS",
    "LABELS",
    "METHODS",
    "PRESETS",
    "STUDY_ARMS",
    "TARGETS",
    "THRESHOLDS",
    "DemoConfig",
    "Method",
    "TargetSpec",
    "grid_members",
    "spec_members",
    "two_members",
]

Method = Literal[
    "smooth_l1",
    "laplacian_ce",
    "midas",
    "midas_no_filter",
    "midas_official",
    "midas_two",
    "adl",
    "kd",
    "average",
    "entropy",
    "confidence",
    "midas_1x1",
    "midas_1x2",
    "midas_2x1",
]

#: A target of the family (:data:`midas_loss.TARGET_NAMES`).
TargetName = Literal["midas", "adl", "kd", "average", "entropy", "confidence"]

#: The members a target is built from: the whole ensemble, :func:`two_members`, or the grid
#: cell (number of architectures, number of seeds) of :func:`grid_members`.
Members = Literal["all", "two"] | tuple[int, int]

#: The student training methods of the mini-pipeline (its default) and their table labels.
METHODS: dict[str, str] = {
    "smooth_l1": "smooth-L1 on soft-argmin",
    "laplacian_ce": "LaplacianCE (uni-modal)",
    "midas": "MIDAS",
    "midas_no_filter": "MIDAS w/o filtering",
}

#: The study's further arms: the official preset and the ensemble-size ablation.
ABLATIONS: dict[str, str] = {
    "midas_official": "MIDAS (official preset)",
    "midas_two": "MIDAS (2-member ensemble)",
}

#: The paper's baselines (Tables 3 and 4: ADL's label-only target, ensemble distillation) and
#: the MIDAS ensembles of its Table 5 that the toy's 2 architectures x 2 seeds allow (the full
#: 2x2 ensemble is ``"midas"``).
BASELINES: dict[str, str] = {
    "adl": "ADL (label only)",
    "kd": "KD (first member)",
    "average": "Average (distillation)",
    "entropy": "Entropy (distillation)",
    "confidence": "Confidence (CA-MKD)",
    "midas_1x1": "MIDAS 1x1",
    "midas_1x2": "MIDAS 1x2",
    "midas_2x1": "MIDAS 2x1",
}

#: Every method a student can be trained with, and its label.
LABELS: dict[str, str] = {**METHODS, **ABLATIONS, **BASELINES}

#: The arms of the study (``--study``), in table order; LaplacianCE is the baseline.
STUDY_ARMS: tuple[str, ...] = (
    "smooth_l1",
    "laplacian_ce",
    "midas",
    "midas_official",
    "midas_no_filter",
    "midas_two",
)

#: The arms of ``--study baselines`` (the paper's Tables 3-5 at toy scale), in table order:
#: the uni-modal label (Table 3's first row, Table 5's 0x0), ADL, MIDAS (the full 2x2
#: ensemble), the four distillation targets, the smaller MIDAS ensembles.
BASELINE_ARMS: tuple[str, ...] = (
    "laplacian_ce",
    "adl",
    "midas",
    "kd",
    "average",
    "entropy",
    "confidence",
    "midas_1x1",
    "midas_1x2",
    "midas_2x1",
)


@dataclass(frozen=True)
class TargetSpec:
    """How the targets of a method are made and trained on.

    The loss follows the target's kind (:func:`midas_loss.loss_for_target`): mixture
    parameters (MIDAS, ADL) train through ``MixtureLaplacianCE``, dense distributions
    (distillation) through ``DistributionCE``.

    Attributes:
        cache: Folder of the targets under the output folder: ``midas-loss generate``'s
            parameter cache for ``target="midas"``, else one ``.npy`` per image
            (:mod:`midas_loss.toy.targets`): ADL's parameters, the dense distillation targets.
        args: Further ``midas-loss generate`` arguments (``target="midas"`` only).
        members: The ensemble members the target is built from (:func:`spec_members`).
        preset: The loss's preset (``MixtureLaplacianCE(preset=...)``).
        target: The target's name in the family (:func:`midas_loss.build_target`).
    """

    cache: str
    args: tuple[str, ...] = ()
    members: Members = "all"
    preset: Literal["paper", "official"] = "paper"
    target: TargetName = "midas"


def two_members(archs: Sequence[str], seeds: Sequence[int]) -> list[tuple[str, int]]:
    """The (architecture, seed) of the 2-member ensemble of the ensemble-size ablation.

    With several architectures: the first seed of the first two (one member of each, like the
    full ensemble's mix of architectures); with one: its first two seeds.

    Args:
        archs: The ensemble's architectures (``DemoConfig.member_archs``).
        seeds: Its seeds per architecture (``DemoConfig.member_seeds``).

    Returns:
        Two (architecture, seed) pairs.

    Raises:
        ValueError: The ensemble has fewer than 3 members (then nothing is left out).
    """
    if len(archs) * len(seeds) < 3:
        raise ValueError(
            "member_archs, member_seeds: a 2-member sub-ensemble expected an ensemble of at "
            f"least 3 members, got {len(archs)} x {len(seeds)}"
        )
    if len(archs) >= 2:
        return [(archs[0], seeds[0]), (archs[1], seeds[0])]
    return [(archs[0], seeds[0]), (archs[0], seeds[1])]


def grid_members(
    archs: Sequence[str], seeds: Sequence[int], num_archs: int, num_seeds: int
) -> list[tuple[str, int]]:
    """The (architecture, seed) of the ``num_archs x num_seeds`` ensemble of the paper's
    Table 5: the first ``num_seeds`` seeds of each of the first ``num_archs`` architectures.

    Args:
        archs: The ensemble's architectures (``DemoConfig.member_archs``).
        seeds: Its seeds per architecture (``DemoConfig.member_seeds``).
        num_archs: Architectures of the sub-ensemble, at least 1.
        num_seeds: Seeds per architecture, at least 1.

    Returns:
        ``num_archs * num_seeds`` pairs, architecture by architecture.

    Raises:
        ValueError: The ensemble has fewer architectures or seeds than asked for.
    """
    check_number("num_archs", num_archs, minimum=1, integer=True)
    check_number("num_seeds", num_seeds, minimum=1, integer=True)
    if num_archs > len(archs) or num_seeds > len(seeds):
        raise ValueError(
            f"member_archs, member_seeds: a {num_archs}x{num_seeds} sub-ensemble expected at "
            f"least {num_archs} architectures and {num_seeds} seeds, got {len(archs)} x {len(seeds)}"
        )
    return [(a, s) for a in archs[:num_archs] for s in seeds[:num_seeds]]


def spec_members(
    members: Members, archs: Sequence[str], seeds: Sequence[int]
) -> list[tuple[str, int]]:
    """The (architecture, seed) of the members a :class:`TargetSpec` names, in the
    ensemble's order (architecture by architecture).

    Args:
        members: ``"all"``, ``"two"`` (:func:`two_members`) or ``(num_archs, num_seeds)``
            (:func:`grid_members`).
        archs: The ensemble's architectures.
        seeds: Its seeds per architecture.

    Returns:
        The members.
    """
    if members == "all":
        return [(a, s) for a in archs for s in seeds]
    if members == "two":
        return two_members(archs, seeds)
    return grid_members(archs, seeds, *members)


#: The target caches of the MIDAS methods. ``--min-pts 1`` is exactly ``--keep-noise`` at the
#: default ``min_pts = 2`` (tests/test_examples.py::test_min_pts_one_is_no_filtering).
TARGETS: dict[str, TargetSpec] = {
    "midas": TargetSpec("cache_midas"),
    "midas_no_filter": TargetSpec("cache_no_filter", ("--min-pts", "1")),
    "midas_official": TargetSpec("cache_official", ("--preset", "official"), preset="official"),
    "midas_two": TargetSpec("cache_two", members="two"),
    "midas_1x1": TargetSpec("cache_1x1", members=(1, 1)),
    "midas_1x2": TargetSpec("cache_1x2", members=(1, 2)),
    "midas_2x1": TargetSpec("cache_2x1", members=(2, 1)),
    "adl": TargetSpec("cache_adl", target="adl"),
    "kd": TargetSpec("cache_kd", target="kd"),
    "average": TargetSpec("cache_average", target="average"),
    "entropy": TargetSpec("cache_entropy", target="entropy"),
    "confidence": TargetSpec("cache_confidence", target="confidence"),
}

#: Bad-pixel thresholds (px) of the evaluation.
THRESHOLDS = (1.0, 2.0, 3.0)


@dataclass(frozen=True)
class DemoConfig:
    """Settings of the mini-pipeline (see :mod:`midas_loss.toy.pipeline` for the stages).

    Attributes:
        out: Output folder.
        train_pairs: Number of synthetic training pairs.
        height: Rows of a training pair.
        width: Columns of a training pair.
        num_bins: Disparity bins D of training and of the half-resolution evaluation.
        disp_range: Disparity range of the synthetic scenes (keep ``high < num_bins``).
        member_archs: Architectures of the ensemble (``"gwc"``, ``"concat"``).
        member_seeds: Seeds per member architecture.
        member_steps: Training steps of each member.
        net_width: Feature width of every network (32: ~150k parameters).
        student_arch: Architecture of the students.
        methods: Student methods (keys of :data:`LABELS`).
        seeds: Student seeds (one student per method and seed; for a given seed every method
            starts from the same weights and sees the same batches in the same order).
        steps: Training steps of each student.
        batch_size: Training batch size.
        lr: Peak learning rate (Adam, linear warm-up over 5 % of the steps, cosine decay).
        workers: Processes that train side by side (one thread each); 1 = in this process.
        threads: Torch threads per worker.
        full_resolution: Also evaluate at full resolution.
        full_bins: D of the full-resolution evaluation (Motorcycle reaches ~60 px).
        eval_scale: The main evaluation's resolution, with D = ``num_bins``: ``"half"``
            (250x370) or ``"quarter"`` (125x185, for fast tests).
        study: Also write the paired statistics against the ``compare_to`` arms (``study.md``,
            the ``"study"`` and ``"comparisons"`` entries of ``results.json``,
            ``figures/study_*.png``); needs them and another method, and at least 2 seeds.
        compare_to: The arms every other arm is compared with, seed by seed (the first one
            in the figures and in ``results.json["study"]``; the others in
            ``results.json["comparisons"]``).
        figures: Write PNG figures (needs matplotlib).
        progress: Show progress bars (tqdm) or periodic lines.
    """

    out: str = "midas_demo"
    train_pairs: int = 600
    height: int = 64
    width: int = 128
    num_bins: int = 48
    disp_range: tuple[float, float] = (2.0, 44.0)
    member_archs: tuple[str, ...] = ("gwc", "concat")
    member_seeds: tuple[int, ...] = (0, 1)
    member_steps: int = 400
    net_width: int = 32
    student_arch: str = "gwc"
    methods: tuple[str, ...] = tuple(METHODS)
    seeds: tuple[int, ...] = (0, 1)
    steps: int = 400
    batch_size: int = 8
    lr: float = 1e-3
    workers: int = 2
    threads: int = 1
    full_resolution: bool = True
    full_bins: int = 64
    eval_scale: Literal["half", "quarter"] = "half"
    study: bool = False
    compare_to: tuple[str, ...] = ("laplacian_ce",)
    figures: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        for name in (
            "train_pairs",
            "height",
            "width",
            "num_bins",
            "member_steps",
            "net_width",
            "steps",
            "batch_size",
            "workers",
            "threads",
            "full_bins",
        ):
            check_number(name, getattr(self, name), minimum=1, integer=True)
        check_number("lr", self.lr, minimum=0.0, strict_min=True)
        if self.height < 16 or self.width < 16:
            raise ValueError(
                f"height, width: expected at least 16 each, got {self.height}x{self.width}"
            )
        lo, hi = self.disp_range
        if not 0 <= lo < hi < self.num_bins:
            raise ValueError(
                f"disp_range: expected 0 <= low < high < num_bins={self.num_bins}, got {self.disp_range}"
            )
        if not self.member_archs or not self.member_seeds:
            raise ValueError("member_archs, member_seeds: expected at least one each")
        for i, a in enumerate(self.member_archs):
            check_choice(f"member_archs[{i}]", a, ("gwc", "concat"))
        check_choice("student_arch", self.student_arch, ("gwc", "concat"))
        if not self.methods or not self.seeds:
            raise ValueError("methods, seeds: expected at least one each")
        for i, m in enumerate(self.methods):
            check_choice(f"methods[{i}]", m, tuple(LABELS))
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods: expected distinct methods, got {self.methods}")
        check_choice("eval_scale", self.eval_scale, ("half", "quarter"))
        for m in self.methods:
            if m in TARGETS:
                spec_members(TARGETS[m].members, self.member_archs, self.member_seeds)
        if not self.compare_to or len(set(self.compare_to)) != len(self.compare_to):
            raise ValueError(f"compare_to: expected distinct methods, got {self.compare_to}")
        for i, m in enumerate(self.compare_to):
            check_choice(f"compare_to[{i}]", m, tuple(LABELS))
        if self.study:
            missing = [m for m in self.compare_to if m not in self.methods]
            if missing or len(self.methods) < 2:
                raise ValueError(
                    f"methods: study=True expected the compare_to arms {list(self.compare_to)} "
                    f"(the baselines) and at least one other method, got {self.methods}"
                )
            if len(self.seeds) < 2:
                raise ValueError(
                    f"seeds: study=True expected at least 2 seeds (a t-interval), got {self.seeds}"
                )
        for name in ("member_seeds", "seeds"):
            vals = getattr(self, name)
            if len(set(vals)) != len(vals) or any(int(s) != s or s < 0 for s in vals):
                raise ValueError(f"{name}: expected distinct non-negative integers, got {vals}")
        if self.net_width % 8:
            raise ValueError(
                f"net_width: expected a multiple of 8 (8 correlation groups), got {self.net_width}"
            )


#: Named configurations: ``default`` (every stage in minutes: smooth-L1, LaplacianCE and MIDAS
#: x 4 paired seeds), ``full`` (:class:`DemoConfig`'s own values: 600 pairs, width 32, 4
#: methods x 2 seeds, 400 steps), ``quick``, ``smoke`` (the CI test, quarter resolution),
#: ``study`` (the full run's data, ensemble and training, :data:`STUDY_ARMS` x 5 seeds) and
#: ``baselines`` (the paper's Tables 3-5: :data:`BASELINE_ARMS` x 3 seeds x 200 steps, compared
#: with MIDAS and with LaplacianCE). Running times: docs/mini_pipeline.md.
PRESETS: dict[str, DemoConfig] = {
    "default": DemoConfig(
        train_pairs=240, member_steps=120, net_width=16, steps=100, seeds=(0, 1, 2, 3),
        methods=("smooth_l1", "laplacian_ce", "midas"),
    ),
    "full": DemoConfig(),
    "study": DemoConfig(out="midas_study", methods=STUDY_ARMS, seeds=(0, 1, 2, 3, 4), study=True),
    "baselines": DemoConfig(
        out="midas_baselines",
        methods=BASELINE_ARMS,
        seeds=(0, 1, 2),
        steps=200,
        study=True,
        compare_to=("midas", "laplacian_ce"),
    ),
    "quick": DemoConfig(
        train_pairs=48,
        member_seeds=(0,),
        member_steps=30,
        net_width=16,
        steps=30,
        batch_size=4,
        lr=2e-3,
        full_resolution=False,
    ),
    "smoke": DemoConfig(
        train_pairs=4,
        height=32,
        width=64,
        disp_range=(2.0, 20.0),
        member_seeds=(0,),
        member_steps=2,
        net_width=8,
        steps=2,
        batch_size=2,
        workers=1,
        full_resolution=False,
        eval_scale="quarter",
    ),
}
