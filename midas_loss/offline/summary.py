"""The outcome of a generation run: :class:`GenerationSummary` and its per-image statistics.

Statistics, over the pixels with a valid label (slot 0 has weight):

* modes-per-pixel histogram: the number of slots with weight > 0;
* *label-only* pixels: only slot 0 (the label's cluster) has weight, i.e. the target is
  uni-modal around the label;
* *isolated-label* pixels: slot 0 is the bare label point (w0 = label_weight and
  b0 = label_scale within 1e-3): no member mode fell into the label's cluster, so the label
  stood alone against the ensemble (MIDAS only).

For ADL's target slot 0 is the centre label's cluster, so its label-only pixels are those whose
window holds no other cluster; it has no isolated-label count.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["GenerationSummary", "ImageStats", "disk_estimate", "format_bytes", "image_stats"]

#: Conservative raw/compressed size ratio of float16 targets: 5.6 on noisy parameter maps, 9.9 on
#: MidasTarget output for synthetic volumes (benchmarks/cache_table.py); the estimate uses the lower.
_COMPRESSION_RATIO = 5.6


class ImageStats(NamedTuple):
    """The statistics of one cache file (see the module docstring)."""

    mode_histogram: list[int]
    valid_pixels: int
    label_only_pixels: int
    isolated_label_pixels: int


def _add_histograms(a: list[int], b: list[int]) -> list[int]:
    n = max(len(a), len(b))
    return [(a[i] if i < len(a) else 0) + (b[i] if i < len(b) else 0) for i in range(n)]


@dataclasses.dataclass
class GenerationSummary:
    """Outcome of a generation run (combined over ranks).

    Attributes:
        total: Samples considered (after ``limit``).
        done: Files written.
        skipped: Valid files kept.
        failed: ``(path, error)`` per sample that could not be generated.
        regenerated: Corrupt/truncated files found and rewritten (their names).
        seconds: Wall time (the slowest rank).
        mode_histogram: ``mode_histogram[k]`` = valid pixels with ``k`` weighted slots.
        valid_pixels: Pixels whose slot 0 has weight, over the written files.
        label_only_pixels: Valid pixels where only slot 0 has weight.
        isolated_label_pixels: Valid pixels whose slot 0 is the bare label point.
        bytes_written: Total size of the written files.
        dry_run: Nothing was generated.
        world_size: Number of processes.
        inference_seconds: Time the members ran (summed over images and ranks).
        target_seconds: Time spent building targets (``MidasTarget``, slot padding, casting
            and statistics), summed over images, workers and ranks.
        write_seconds: Time spent writing cache files, summed likewise.
        overlap_seconds: Time during which the members ran while a target was being built or
            written (summed over ranks): between 0 and the smaller of ``inference_seconds``
            and ``target_seconds + write_seconds``.
        target_device: Where the targets were built: ``"device"`` (after the members, in
            order) or ``"cpu"`` (worker processes, overlapped); ranks that differ are joined
            with ``"/"``.
        target_workers: Target worker processes (per rank; 0 without workers).
        peak_in_flight: Most images handed to the workers and not yet written at one time.
        target: The target of the run (``"midas"``, ``"adl"``): how the statistics are worded.
        claimed_elsewhere: Images left to other ``generate`` processes on the same folder:
            claimed by a live one, or written by one since this run's scan (see
            :mod:`.claims`); ``total = done + skipped + len(failed) + claimed_elsewhere``.
        left_to: Those images by whom (a process's pid, host and start, or ``"written
            meanwhile by another process"``).
        wait_hints: How to wait for each process named in ``left_to``.
    """

    total: int = 0
    done: int = 0
    skipped: int = 0
    failed: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    regenerated: list[str] = dataclasses.field(default_factory=list)
    seconds: float = 0.0
    mode_histogram: list[int] = dataclasses.field(default_factory=list)
    valid_pixels: int = 0
    label_only_pixels: int = 0
    isolated_label_pixels: int = 0
    bytes_written: int = 0
    dry_run: bool = False
    world_size: int = 1
    inference_seconds: float = 0.0
    target_seconds: float = 0.0
    write_seconds: float = 0.0
    overlap_seconds: float = 0.0
    target_device: str = ""
    target_workers: int = 0
    peak_in_flight: int = 0
    target: str = "midas"
    claimed_elsewhere: int = 0
    left_to: dict[str, int] = dataclasses.field(default_factory=dict)
    wait_hints: dict[str, str] = dataclasses.field(default_factory=dict)

    def add_written(self, nbytes: int, stats: ImageStats) -> None:
        """Count one written file of ``nbytes`` bytes with its statistics."""
        self.bytes_written += nbytes
        self.done += 1
        self.mode_histogram = _add_histograms(self.mode_histogram, stats.mode_histogram)
        self.valid_pixels += stats.valid_pixels
        self.label_only_pixels += stats.label_only_pixels
        self.isolated_label_pixels += stats.isolated_label_pixels

    def merge(self, other: GenerationSummary) -> GenerationSummary:
        """Combine the summaries of two disjoint shares."""
        return GenerationSummary(
            total=self.total + other.total,
            done=self.done + other.done,
            skipped=self.skipped + other.skipped,
            failed=self.failed + other.failed,
            regenerated=self.regenerated + other.regenerated,
            seconds=max(self.seconds, other.seconds),
            mode_histogram=_add_histograms(self.mode_histogram, other.mode_histogram),
            valid_pixels=self.valid_pixels + other.valid_pixels,
            label_only_pixels=self.label_only_pixels + other.label_only_pixels,
            isolated_label_pixels=self.isolated_label_pixels + other.isolated_label_pixels,
            bytes_written=self.bytes_written + other.bytes_written,
            dry_run=self.dry_run,
            world_size=max(self.world_size, other.world_size),
            inference_seconds=self.inference_seconds + other.inference_seconds,
            target_seconds=self.target_seconds + other.target_seconds,
            write_seconds=self.write_seconds + other.write_seconds,
            overlap_seconds=self.overlap_seconds + other.overlap_seconds,
            target_device="/".join(
                dict.fromkeys(
                    d for t in (self.target_device, other.target_device) for d in t.split("/") if d
                )
            ),
            target_workers=max(self.target_workers, other.target_workers),
            peak_in_flight=max(self.peak_in_flight, other.peak_in_flight),
            target=self.target,
            claimed_elsewhere=self.claimed_elsewhere + other.claimed_elsewhere,
            left_to={
                k: self.left_to.get(k, 0) + other.left_to.get(k, 0)
                for k in dict.fromkeys([*self.left_to, *other.left_to])
            },
            wait_hints={**self.wait_hints, **other.wait_hints},
        )

    def format(self) -> str:
        """A human-readable report."""
        lines = [
            f"images: {self.total} total, {self.done} done, {self.skipped} skipped, "
            f"{len(self.failed)} failed"
            + (f", {self.claimed_elsewhere} claimed elsewhere" if self.claimed_elsewhere else "")
            + (" (dry run)" if self.dry_run else ""),
            f"time: {self.seconds:.1f} s on {self.world_size} process(es)"
            + (
                f", {self.done / self.seconds:.2f} images/s"
                if self.seconds > 0 and self.done
                else ""
            ),
        ]
        if self.target_device and self.target != "midas":
            lines.append(
                f"stages: target {self.target_seconds:.1f} s, writing {self.write_seconds:.1f} s "
                "(from the labels alone: no ensemble, no image read)"
            )
        elif self.target_device:
            workers = f", {self.target_workers} worker(s)" if self.target_workers else ""
            lines.append(
                f"stages: inference {self.inference_seconds:.1f} s, target "
                f"{self.target_seconds:.1f} s, writing {self.write_seconds:.1f} s, overlapped "
                f"{self.overlap_seconds:.1f} s (targets on {self.target_device}{workers})"
            )
        if self.regenerated:
            lines.append(f"regenerated {len(self.regenerated)} corrupt/truncated file(s)")
        if self.done:
            lines.append(
                f"written: {format_bytes(self.bytes_written)} "
                f"({format_bytes(self.bytes_written / self.done)}/image)"
            )
        if self.valid_pixels:
            v = self.valid_pixels
            hist = ", ".join(
                f"{k}: {c / v:.2%}" for k, c in enumerate(self.mode_histogram) if k > 0
            )
            lines.append(f"modes per valid pixel: {hist}")
            if self.target == "midas":
                lines.append(
                    f"label-only pixels (only slot 0 weighted): {self.label_only_pixels / v:.2%}; "
                    f"isolated label (no member mode in the label's cluster): "
                    f"{self.isolated_label_pixels / v:.2%}"
                )
            else:
                lines.append(
                    f"label-only pixels (only slot 0, the centre label's cluster, weighted): "
                    f"{self.label_only_pixels / v:.2%}"
                )
        for path, err in self.failed[:20]:
            lines.append(f"FAILED {path}: {err}")
        if len(self.failed) > 20:
            lines.append(f"... and {len(self.failed) - 20} more failures")
        if self.claimed_elsewhere:
            who = "; ".join(f"{n} to {k}" if k in self.wait_hints else f"{n} {k}" for k, n in self.left_to.items())
            hints = "; ".join(self.wait_hints.values())
            lines.append(
                f"left to other processes on this out folder: {self.claimed_elsewhere} image(s) ({who}). "
                + (f"To wait for them: {hints}; then rerun" if hints else "Rerun")
                + " this command to check: it keeps what they wrote and takes over the images "
                "of a process that has ended"
            )
        return "\n".join(lines)


def format_bytes(n: float) -> str:
    """A size in bytes with its unit: ``"1.50 MB"``, ``"512 B"`` (internal API)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.2f} {unit}"
    return f"{n:.0f} B"


def disk_estimate(size: tuple[int, int], slots: int, dtype: str, images: int) -> str:
    """The disk estimate of a run, as printed before it starts (internal API).

    Args:
        size: ``(H, W)`` of a sample image.
        slots: Slots K per file.
        dtype: Stored dtype, ``"float16"`` or ``"float32"``.
        images: Files to write.
    """
    h, w = size
    raw = slots * 3 * h * w * (2 if dtype == "float16" else 4)
    return (
        f"disk estimate (image size of a {h}x{w} sample, K={slots} slots): "
        f"{format_bytes(raw)} raw per image, ~{format_bytes(raw / _COMPRESSION_RATIO)} compressed; "
        f"total ~{format_bytes(images * raw / _COMPRESSION_RATIO)} "
        f"({format_bytes(images * raw)} uncompressed)"
    )


def image_stats(
    params: Tensor, label_weight: float | None, label_scale: float | None
) -> ImageStats:
    """The statistics of one target (internal API; see the module docstring).

    Args:
        params: The stored mode parameters, channels (w, mu, b).
        label_weight: The target's ``label_weight`` (``None``: no isolated-label count).
        label_scale: The target's ``label_scale`` (``None``: no isolated-label count).

    Returns:
        ``(mode_histogram, valid_pixels, label_only_pixels, isolated_label_pixels)``.

    Shape:
        - params: (K, 3, H, W)
    """
    w = params[:, 0].float()
    weighted = w > 0
    valid = weighted[0]
    count = weighted.sum(0)[valid]
    hist = torch.bincount(count, minlength=params.shape[0] + 1).tolist()
    others = weighted[1:].any(0) if params.shape[0] > 1 else torch.zeros_like(valid)
    label_only = int((valid & ~others).sum())
    isolated = 0
    if label_weight is not None and label_scale is not None:
        b0 = params[0, 2].float()
        iso = valid & ((w[0] - label_weight).abs() <= 1e-3 * max(1.0, abs(label_weight)))
        iso &= (b0 - label_scale).abs() <= 1e-3 * max(1.0, abs(label_scale))
        isolated = int(iso.sum())
    return ImageStats(hist, int(valid.sum()), label_only, isolated)
