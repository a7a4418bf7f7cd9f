"""Offline target generation: ensemble -> MIDAS mode parameters -> one cache file per image.

:func:`generate_targets` (and ``midas-loss generate``) runs every pair of a file list through
every ensemble member, fuses the members' modes with the label via
:class:`~midas_loss.target.MidasTarget`, and writes the parameters (K, 3, H, W) with metadata to
``out/<disparity path>.npz`` (see :mod:`midas_loss.io.cache`).

* Targets built from the label alone (``uses_members`` False: :class:`~midas_loss.adl.ADLTarget`,
  given with its ``num_bins``) run no ensemble and read no image: only the disparities (see
  :mod:`._labels`); the arguments that only concern the members are refused. Dense targets
  (``output_kind == "dense"``: :class:`~midas_loss.distillation.DistillationTarget`, D values per
  pixel, 0.4 GB per SceneFlow image in float32) are refused: they are trained online
  (:class:`~midas_loss.online.OnlineTarget`).
* Every file's settings name its target (``"target"``: ``"midas"``, ``"adl"``; files written
  before the field existed are MIDAS's), so that a cache of one target is never resumed, or
  read, as another's.
* Inputs are padded to a multiple of ``pad_to`` at the top and on the right (zeros in the
  normalised input, as the PSMNet/GwcNet test loaders do) and the members' volumes are cropped
  back to the image before the target is built, so row ``r``, column ``c`` of a cache file is
  row ``r``, column ``c`` of the image (see :mod:`.inference`).
* Resumable: a file that exists and reads back (see ``verify``) with the same settings is
  skipped; a truncated or corrupt one is reported by name and regenerated; files written with
  other settings, or by another version of the preset's target algorithm (the settings record
  it, see :mod:`midas_loss.io.algorithm`), stop the run unless ``overwrite``. Writes are atomic.
* Under ``torchrun`` (``WORLD_SIZE`` > 1) sample ``i`` of the (limited) list goes to rank
  ``i % WORLD_SIZE``; each rank uses GPU ``LOCAL_RANK`` when CUDA is available and writes only
  its own files; rank 0 prints the combined summary. Results do not depend on the number of
  processes (one image at a time, batch size 1).
* Runs on one ``out`` share the work: each image is claimed by one process (a claim whose
  process ended is taken over), the others leave it and say to whom (see :mod:`.claims`).
* ``target_device`` (``--target-device``): targets are built and written either right after
  the members on their device, or by CPU worker processes while the members run on the next
  image (at most ``max_in_flight`` images handed over; see :mod:`.pipeline`); ``"auto"``
  measures the first image and chooses. With the members on the CPU the files are the same
  either way.

The summary's statistics (and each stage's time, and their overlap) are described in
:mod:`.summary`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any, Literal

import torch
from torch import nn

from ..core.checks import check_choice, check_number, check_optional_int
from ..core.progress import Progress
from ..io.algorithm import ALGORITHM_KEY, current_algorithm
from ..io.cache import CACHE_SUFFIX, DEFAULT_TARGET, TARGET_KEY
from ..io.filelist import StereoSample, cache_path_for, read_filelist
from ..io.images import Normalize
from ._labels import check_label_only, run_label_targets
from ._loop import TargetLoop, print_failure
from .claims import ClaimBook, ClaimedSamples
from .dist import Shards
from .ensemble import EnsembleLike, resolve_ensemble
from .inference import PRECISIONS, Precision, autocast_dtype
from .resume import scan_cache, written_meanwhile
from .samples import PairReader, disparity_size, image_size
from .stages import WriteSettings
from .summary import GenerationSummary, disk_estimate

__all__ = ["generate_targets"]

Verify = Literal["full", "quick"]
TargetDevice = Literal["auto", "cpu", "device"]

#: The ``target_device`` choices (see :func:`generate_targets`).
TARGET_DEVICES: tuple[str, ...] = ("auto", "cpu", "device")

@dataclasses.dataclass(frozen=True)
class _Job:
    """The validated arguments of one :func:`generate_targets` call."""

    filelist: str
    out: str
    ensemble: EnsembleLike | None
    root: str
    target: nn.Module
    pad_to: int
    precision: str
    dtype: str
    normalize: Normalize
    device: str | torch.device | None
    overwrite: bool
    limit: int | None
    dry_run: bool
    verify: str
    workers: int
    compresslevel: int
    progress: bool
    target_device: str
    target_workers: int | None
    max_in_flight: int | None
    num_bins: int | None = None  # the label-only target's D (None: from the members)

    @property
    def label_only(self) -> bool:
        """The target is built from the label alone (no ensemble, no image)."""
        return self.num_bins is not None

    def metadata(self, ensemble: str | None) -> dict[str, Any]:
        """The settings stored in (and compared with) every cache file, JSON-normalised, with
        the preset's target-algorithm version (see :mod:`midas_loss.io.algorithm`). A
        label-only target records its D instead of the members' settings."""
        hparams = dict(getattr(self.target, "hparams", {}))
        settings: dict[str, Any] = {
            TARGET_KEY: hparams.get(TARGET_KEY, DEFAULT_TARGET),
            "preset": hparams.get("preset"),
            "hparams": hparams,
            "dtype": self.dtype,
        }
        if self.label_only:
            settings["num_bins"] = self.num_bins
        else:
            settings.update(
                ensemble=ensemble,
                pad_to=self.pad_to,
                precision=self.precision,
                normalize=self.normalize,
            )
        algorithm = current_algorithm(hparams.get("preset"))
        if algorithm is not None:
            settings[ALGORITHM_KEY] = algorithm
        return json.loads(json.dumps(settings, sort_keys=True))

    def cache_path(self, sample: StereoSample) -> str:
        """Where ``sample``'s target goes."""
        return cache_path_for(self.out, str(sample.disparity), CACHE_SUFFIX)


def generate_targets(
    filelist: str | os.PathLike[str],
    out: str | os.PathLike[str],
    ensemble: EnsembleLike | None,
    *,
    root: str | os.PathLike[str] = "",
    target: nn.Module | Mapping[str, Any] | None = None,
    pad_to: int = 32,
    precision: Precision = "fp32",
    dtype: Literal["float16", "float32"] = "float16",
    normalize: Normalize = "imagenet",
    device: str | torch.device | None = None,
    overwrite: bool = False,
    limit: int | None = None,
    dry_run: bool = False,
    verify: Verify = "full",
    workers: int = 0,
    compresslevel: int = 6,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    target_device: TargetDevice = "auto",
    target_workers: int | None = None,
    max_in_flight: int | None = None,
) -> GenerationSummary:
    """Generate and cache MIDAS (or ADL) targets for every sample of a file list.

    Args:
        filelist: File list, ``left right disparity`` per line.
        out: Cache folder; each file mirrors its disparity path, extension ``.npz``.
        ensemble: Spec string (``file.py:fn`` / ``package.module:fn``), a list of members, or a
            callable returning them. A member maps (left, right) batches (B, 3, H, W) to a
            probability volume (B, D, H, W), or a list/tuple of them (the last is used).
            ``None`` for a target built from the label alone (and only then).
        root: Folder the list's paths are relative to.
        target: A ``MidasTarget`` or the keyword arguments to build one (``None``: defaults),
            or a parameter target built from the label alone, such as
            ``ADLTarget(num_bins=D)`` (its D is required: there are no members to give it).
            Its run reads only the disparities; ``pad_to``, ``precision``, ``normalize``,
            ``target_device``, ``target_workers`` and ``max_in_flight`` must keep their
            defaults. Dense targets (``DistillationTarget``) are refused: train them online
            with ``OnlineTarget``.
        pad_to: Pad inputs (top and right) to a multiple of this.
        precision: ``"fp32"``, or autocast to ``"bf16"``/``"fp16"`` for the members.
        dtype: Stored dtype.
        normalize: Input normalisation, ``"imagenet"`` or ``"unit"`` (see
            :func:`~midas_loss.io.image_to_tensor`).
        device: Device; default ``cuda:LOCAL_RANK`` when CUDA is available, else CPU.
        overwrite: Regenerate every file.
        limit: Only the first ``limit`` samples of the list.
        dry_run: Scan and print the plan and size estimate; generate nothing.
        verify: How existing files are checked: ``"full"`` decodes them (catches corruption),
            ``"quick"`` checks the zip directory and headers (catches truncation).
        workers: DataLoader worker processes for reading images.
        compresslevel: DEFLATE level of the cache files.
        progress: Progress bar (tqdm, when installed) on rank 0.
        log: Where rank 0's messages go (default: ``print`` to stderr).
        target_device: Where targets are built and written while the members go on:
            ``"device"``: right after the members, on their device (writing in a thread);
            ``"cpu"``: in ``target_workers`` CPU worker processes, overlapped with the
            members; ``"auto"``: measured on the first image (see
            :func:`~midas_loss.offline.pipeline.choose_target_device`). The files are the
            same either way when the device is the CPU.
        target_workers: Worker processes for ``"cpu"`` (``None``: one when the members run
            on the CPU, else one per four cores, at most four; 0: build on the CPU in this
            process, in order).
        max_in_flight: Images handed to the workers and not yet written, at most (``None``:
            twice the workers); bounds the memory the volumes take.

    Returns:
        The summary, combined over all ranks (the same on every rank).

    Raises:
        ValueError: Existing files made with other settings, for another target, or by
            another version of the preset's target algorithm (without ``overwrite``), bad
            arguments, a bad ensemble, an ensemble or a member-only argument with a label-only
            target, or a dense target.
        RuntimeError: The target worker processes could not be started
            (``midas_loss.offline.pipeline.WorkerStartError``; its cause is chained).
    """
    from ..target import MidasTarget

    check_number("pad_to", pad_to, minimum=1, integer=True)
    check_choice("precision", precision, PRECISIONS)
    check_choice("dtype", dtype, ("float16", "float32"))
    check_choice("normalize", normalize, ("imagenet", "unit"))
    check_choice("verify", verify, ("full", "quick"))
    limit = check_optional_int("limit", limit, minimum=0)
    check_number("workers", workers, minimum=0, integer=True)
    check_number("compresslevel", compresslevel, minimum=0, maximum=9, integer=True)
    check_choice("target_device", target_device, TARGET_DEVICES)
    target_workers = check_optional_int("target_workers", target_workers, minimum=0)
    max_in_flight = check_optional_int("max_in_flight", max_in_flight, minimum=1)
    if max_in_flight is not None and target_workers and max_in_flight < target_workers:
        raise ValueError(
            f"max_in_flight: expected at least target_workers = {target_workers}, "
            f"got {max_in_flight}"
        )
    if target is None:
        target = MidasTarget()
    elif isinstance(target, Mapping):
        target = MidasTarget(**dict(target))
    elif not isinstance(target, nn.Module):
        raise TypeError(
            f"target: expected a MidasTarget or a mapping of its arguments, got {type(target).__name__}"
        )
    num_bins = check_label_only(
        target,
        ensemble,
        pad_to=pad_to,
        precision=precision,
        normalize=normalize,
        target_device=target_device,
        target_workers=target_workers,
        max_in_flight=max_in_flight,
    )
    if num_bins is None and ensemble is None:
        raise ValueError(
            f"ensemble: expected the members (a spec, a list or a callable) for the "
            f"{type(target).__name__} target, got None"
        )
    job = _Job(
        filelist=os.fspath(filelist),
        out=os.fspath(out),
        ensemble=ensemble,
        root=os.fspath(root),
        target=target,
        pad_to=pad_to,
        precision=precision,
        dtype=dtype,
        normalize=normalize,
        device=device,
        overwrite=overwrite,
        limit=limit,
        dry_run=dry_run,
        verify=verify,
        workers=workers,
        compresslevel=compresslevel,
        progress=progress,
        target_device=target_device,
        target_workers=target_workers,
        max_in_flight=max_in_flight,
        num_bins=num_bins,
    )

    shards = Shards()
    say: Callable[[str], None] = (
        (log or (lambda m: print(m, file=sys.stderr, flush=True)))
        if shards.rank == 0
        else (lambda m: None)
    )
    try:
        return _run(job, shards, say)
    finally:
        shards.close()


def _run(job: _Job, shards: Shards, say: Callable[[str], None]) -> GenerationSummary:
    start = time.perf_counter()
    samples = read_filelist(job.filelist, job.root, require_disparity=True)
    if job.limit is not None:
        samples = samples[: job.limit]
    total = len(samples)
    mine = shards.mine(total)
    ens_desc = job.ensemble if isinstance(job.ensemble, str) else None
    members: list[nn.Module] | None = None
    if ens_desc is None and job.ensemble is not None:  # modules or callables: resolve now
        members, ens_desc = resolve_ensemble(job.ensemble)
    settings = job.metadata(ens_desc)
    claims = ClaimBook(settings, say)
    scan = scan_cache(
        [(i, job.cache_path(samples[i])) for i in mine],
        settings,
        shards,
        overwrite=job.overwrite,
        verify=job.verify,
        claims=claims,
    )
    todo, skipped, regenerated, n_todo = scan[:4]

    # ---- plan and disk estimate
    hp0 = getattr(job.target, "hparams", {})
    slots = hp0.get("max_clusters") or hp0.get("cluster_rounds") or hp0.get("window") or 5
    size = None
    if todo:
        first = samples[todo[0]]
        size = disparity_size(first.resolve("disparity")) if job.label_only else image_size(first.resolve("left"))
    sizes = [s for s in shards.gather(size) if s is not None]
    say(
        f"midas-loss generate: {total} samples, {n_todo} to generate, {total - n_todo} already cached, "
        f"{shards.world} process(es)"
    )
    if sizes and n_todo:
        say(disk_estimate(sizes[0], slots, job.dtype, n_todo))
    summary = GenerationSummary(
        total=len(mine),
        skipped=skipped,
        regenerated=regenerated,
        dry_run=job.dry_run,
        world_size=shards.world,
        target=settings[TARGET_KEY],
    )
    if not job.dry_run and todo:
        try:
            recheck = written_meanwhile(settings, job.verify, scan.before)
            _generate(job, shards, [samples[i] for i in todo], members, settings, summary, claims, recheck)
        finally:
            claims.release_all()
            summary.claimed_elsewhere, summary.left_to = sum(claims.elsewhere.values()), dict(claims.elsewhere)
            summary.wait_hints = {k: o.wait_hint() for k, o in claims.owners.items()}
    summary.seconds = time.perf_counter() - start
    combined = GenerationSummary(world_size=shards.world, dry_run=job.dry_run, target=settings[TARGET_KEY])
    for part in shards.gather(summary):
        combined = combined.merge(part)
    combined.dry_run = job.dry_run
    say(combined.format())
    return combined


def _generate(
    job: _Job,
    shards: Shards,
    todo: list[StereoSample],
    members: list[nn.Module] | None,
    settings: dict[str, Any],
    summary: GenerationSummary,
    claims: ClaimBook,
    recheck: Callable[[str], bool],
) -> None:
    """Generate and write the targets of ``todo`` (this rank's share) that this process claims
    (``recheck``: whether a claimed file was written meanwhile), counting into ``summary``."""
    cuda = f"cuda:{shards.local_rank % max(torch.cuda.device_count(), 1)}"
    dev = torch.device(job.device or (cuda if torch.cuda.is_available() else "cpu"))
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    bar = Progress(
        len(todo), "generate", unit="img", enabled=job.progress and shards.rank == 0, every=10.0
    )
    paths = [job.cache_path(s) for s in todo]
    claimed = ClaimedSamples(claims, paths, recheck, lambda: bar.update(1))
    if job.label_only:
        with bar:
            run_label_targets(
                job.target, dev, settings, todo, paths, bar, dtype=job.dtype,
                compresslevel=job.compresslevel, workers=job.workers, summary=summary,
                fail=print_failure(shards.rank), claimed=claimed,
            )
        return
    if members is None:
        members, _ = resolve_ensemble(job.ensemble)
    members = [m.to(dev).eval() for m in members]
    target = job.target.to(dev)
    hp = dict(getattr(target, "hparams", {}))
    ws = WriteSettings(
        settings=settings, dtype=job.dtype, compresslevel=job.compresslevel, pad_to=job.pad_to,
        members=[type(m).__name__ for m in members], slots=hp.get("max_clusters"),
        label_weight=hp.get("label_weight"), label_scale=hp.get("label_scale"),
    )
    loader = torch.utils.data.DataLoader(
        PairReader(todo, job.normalize), batch_size=None, sampler=claimed, num_workers=job.workers
    )
    loop = TargetLoop(
        members,
        target,
        dev,
        ws,
        target_device=job.target_device,
        target_workers=job.target_workers,
        max_in_flight=job.max_in_flight,
        pad_to=job.pad_to,
        cast=autocast_dtype(job.precision),
        summary=summary,
        fail=print_failure(shards.rank),
        claims=claims,
    )
    with bar:
        loop.run(loader, todo, paths, bar)
