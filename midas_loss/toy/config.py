"""Settings of the toy mini-pipeline: :class:`DemoConfig`, its named :data:`PRESETS`, the student
:data:`METHODS` and the evaluation thresholds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..core.checks import check_choice, check_number

__all__ = ["METHODS", "PRESETS", "THRESHOLDS", "DemoConfig", "Method"]

Method = Literal["smooth_l1", "laplacian_ce", "midas", "midas_no_filter"]

#: The student training methods and their table labels.
METHODS: dict[str, str] = {
    "smooth_l1": "smooth-L1 on soft-argmin",
    "laplacian_ce": "LaplacianCE (uni-modal)",
    "midas": "MIDAS",
    "midas_no_filter": "MIDAS w/o filtering",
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
        methods: Student methods (keys of :data:`METHODS`).
        seeds: Student seeds (one student per method and seed).
        steps: Training steps of each student.
        batch_size: Training batch size.
        lr: Peak learning rate (Adam, linear warm-up over 5 % of the steps, cosine decay).
        workers: Processes that train side by side (one thread each); 1 = in this process.
        threads: Torch threads per worker.
        full_resolution: Also evaluate at full resolution.
        full_bins: D of the full-resolution evaluation (Motorcycle reaches ~60 px).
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
            check_choice(f"methods[{i}]", m, tuple(METHODS))
        for name in ("member_seeds", "seeds"):
            vals = getattr(self, name)
            if len(set(vals)) != len(vals) or any(int(s) != s or s < 0 for s in vals):
                raise ValueError(f"{name}: expected distinct non-negative integers, got {vals}")
        if self.net_width % 8:
            raise ValueError(
                f"net_width: expected a multiple of 8 (8 correlation groups), got {self.net_width}"
            )


#: Named configurations: ``default`` (the full run), ``quick`` (fewer pairs, steps and seeds,
#: half resolution only) and ``smoke`` (the CI test). Running times: docs/mini_pipeline.md.
PRESETS: dict[str, DemoConfig] = {
    "default": DemoConfig(),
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
    ),
}
