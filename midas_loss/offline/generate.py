"""Offline target generation: ensemble -> MIDAS mode parameters -> one cache file per image.

:func:`generate_targets` (and ``midas-loss generate``) runs every pair of a file list through
every ensemble member, fuses the members' modes with the label via
:class:`~midas_loss.target.MidasTarget`, and writes the parameters (K, 3, H, W) with metadata to
``out/<disparity path>.npz`` (see :mod:`midas_loss.io.cache`).

* Inputs are padded to a multiple of ``pad_to`` at the top and on the right (zeros in the
  normalised input, as the PSMNet/GwcNet test loaders do) and the members' volumes are cropped
  back to the image before the target is built, so row ``r``, column ``c`` of a cache file is
  row ``r``, column ``c`` of the image.
* Resumable: a file that exists and reads back (see ``verify``) with the same settings is
  skipped; a truncated or corrupt one is reported by name and regenerated; files written with
  other settings stop the run unless ``overwrite``. Writes are atomic.
* Under ``torchrun`` (``WORLD_SIZE`` > 1) sample ``i`` of the (limited) list goes to rank
  ``i % WORLD_SIZE``; each rank uses GPU ``LOCAL_RANK`` when CUDA is available and writes only
  its own files; rank 0 prints the combined summary. Results do not depend on the number of
  processes (one image at a time, batch size 1).

Summary statistics, over the pixels with a valid label (slot 0 has weight):

* modes-per-pixel histogram: the number of slots with weight > 0;
* *label-only* pixels: only slot 0 (the label's cluster) has weight, i.e. the target is
  uni-modal around the label;
* *isolated-label* pixels: slot 0 is the bare label point (w0 = label_weight and
  b0 = label_scale within 1e-3): no member mode fell into the label's cluster, so the label
  stood alone against the ensemble.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import importlib.util
import json
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..core.checks import check_choice, check_number, check_optional_int
from .._version import __version__
from ..io.cache import (
    CACHE_SUFFIX,
    FORMAT_NAME,
    FORMAT_VERSION,
    CacheFileError,
    save_target,
    verify_target,
)
from ..io.filelist import StereoSample, cache_path_for, read_filelist
from ..io.images import Normalize, image_to_tensor, read_disparity, read_image

__all__ = ["GenerationSummary", "generate_targets", "load_ensemble", "pad_to_multiple"]

Precision = Literal["fp32", "bf16", "fp16"]
Verify = Literal["full", "quick"]
EnsembleLike = str | Sequence[nn.Module] | Callable[[], Sequence[nn.Module]]

#: Conservative raw/compressed size ratio of float16 targets: 5.6 on noisy parameter maps, 9.9 on
#: MidasTarget output for synthetic volumes (benchmarks/cache_table.py); the estimate uses the lower.
_COMPRESSION_RATIO = 5.6


# --------------------------------------------------------------------------- ensemble


def load_ensemble(spec: str) -> list[nn.Module]:
    """Resolve an ensemble spec to its list of members.

    Args:
        spec: ``path/to/file.py:name`` or ``package.module:name``; ``name`` is a callable
            returning the members (called without arguments) or a sequence of members.

    Returns:
        The members (``nn.Module``), in order.

    Raises:
        ValueError: Malformed spec, missing file/attribute, or no members.
        TypeError: Something other than ``nn.Module`` members.
    """
    if not isinstance(spec, str) or ":" not in spec:
        raise ValueError(
            f"ensemble: expected 'path/to/file.py:fn' or 'package.module:fn', got {spec!r}"
        )
    target, name = spec.rsplit(":", 1)
    if not target or not name.isidentifier():
        raise ValueError(
            f"ensemble: expected 'path/to/file.py:fn' or 'package.module:fn', got {spec!r}"
        )
    if target.endswith(".py") or os.sep in target or "/" in target:
        path = os.path.abspath(target)
        if not os.path.isfile(path):
            raise ValueError(f"ensemble: file {target!r} of spec {spec!r} does not exist")
        mod_name = "_midas_loss_ensemble_" + str(abs(hash(path)))
        mspec = importlib.util.spec_from_file_location(mod_name, path)
        if mspec is None or mspec.loader is None:
            raise ValueError(f"ensemble: cannot import {target!r}")
        module = importlib.util.module_from_spec(mspec)
        sys.modules[mod_name] = module
        mspec.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as e:
            raise ValueError(
                f"ensemble: cannot import module {target!r} of spec {spec!r}: {e}"
            ) from e
    if not hasattr(module, name):
        raise ValueError(f"ensemble: {target!r} has no attribute {name!r}")
    obj = getattr(module, name)
    members = obj() if callable(obj) and not isinstance(obj, nn.Module) else obj
    return _check_members(members, spec)


def _check_members(members: Any, what: str) -> list[nn.Module]:
    if isinstance(members, nn.Module) and not isinstance(members, nn.ModuleList):
        raise TypeError(f"ensemble: {what} gave a single nn.Module; expected a list of members")
    try:
        out = list(members)
    except TypeError as e:
        raise TypeError(
            f"ensemble: {what} gave {type(members).__name__}, expected a list of nn.Module"
        ) from e
    if not out:
        raise ValueError(f"ensemble: {what} gave no members")
    for i, m in enumerate(out):
        if not isinstance(m, nn.Module):
            raise TypeError(
                f"ensemble: member {i} of {what} is {type(m).__name__}, expected nn.Module"
            )
    return out


def _resolve_ensemble(ensemble: EnsembleLike) -> tuple[list[nn.Module], str]:
    if isinstance(ensemble, str):
        return load_ensemble(ensemble), ensemble
    if callable(ensemble) and not isinstance(ensemble, (nn.Module, Sequence)):
        members = _check_members(ensemble(), getattr(ensemble, "__qualname__", "ensemble()"))
        return members, getattr(ensemble, "__module__", "") + ":" + getattr(
            ensemble, "__qualname__", "?"
        )
    members = _check_members(ensemble, "the ensemble")
    return members, "[" + ", ".join(type(m).__name__ for m in members) + "]"


# --------------------------------------------------------------------------- padding


def pad_to_multiple(image: Tensor, multiple: int) -> tuple[Tensor, int, int]:
    """Zero-pad an image batch at the top and on the right to a multiple of ``multiple``.

    Args:
        image: Image batch.
        multiple: Both sides become multiples of this (1: no padding).

    Returns:
        ``(padded, top, right)``; image row ``r``, column ``c`` is padded row ``r + top``,
        column ``c``.

    Shape:
        - image: (B, C, H, W)
        - padded: (B, C, H + top, W + right)
    """
    check_number("multiple", multiple, minimum=1, integer=True)
    h, w = image.shape[-2:]
    top = -h % multiple
    right = -w % multiple
    if top or right:
        image = F.pad(image, (0, right, top, 0))
    return image, top, right


# --------------------------------------------------------------------------- summary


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

    def merge(self, other: GenerationSummary) -> GenerationSummary:
        """Combine the summaries of two disjoint shares."""
        n = max(len(self.mode_histogram), len(other.mode_histogram))
        hist = [
            (self.mode_histogram[i] if i < len(self.mode_histogram) else 0)
            + (other.mode_histogram[i] if i < len(other.mode_histogram) else 0)
            for i in range(n)
        ]
        return GenerationSummary(
            total=self.total + other.total,
            done=self.done + other.done,
            skipped=self.skipped + other.skipped,
            failed=self.failed + other.failed,
            regenerated=self.regenerated + other.regenerated,
            seconds=max(self.seconds, other.seconds),
            mode_histogram=hist,
            valid_pixels=self.valid_pixels + other.valid_pixels,
            label_only_pixels=self.label_only_pixels + other.label_only_pixels,
            isolated_label_pixels=self.isolated_label_pixels + other.isolated_label_pixels,
            bytes_written=self.bytes_written + other.bytes_written,
            dry_run=self.dry_run,
            world_size=max(self.world_size, other.world_size),
        )

    def format(self) -> str:
        """A human-readable report."""
        lines = [
            f"images: {self.total} total, {self.done} done, {self.skipped} skipped, "
            f"{len(self.failed)} failed" + (" (dry run)" if self.dry_run else ""),
            f"time: {self.seconds:.1f} s on {self.world_size} process(es)"
            + (
                f", {self.done / self.seconds:.2f} images/s"
                if self.seconds > 0 and self.done
                else ""
            ),
        ]
        if self.regenerated:
            lines.append(f"regenerated {len(self.regenerated)} corrupt/truncated file(s)")
        if self.done:
            lines.append(
                f"written: {_fmt_bytes(self.bytes_written)} ({_fmt_bytes(self.bytes_written / self.done)}/image)"
            )
        if self.valid_pixels:
            v = self.valid_pixels
            hist = ", ".join(
                f"{k}: {c / v:.2%}" for k, c in enumerate(self.mode_histogram) if k > 0
            )
            lines.append(f"modes per valid pixel: {hist}")
            lines.append(
                f"label-only pixels (only slot 0 weighted): {self.label_only_pixels / v:.2%}; "
                f"isolated label (no member mode in the label's cluster): {self.isolated_label_pixels / v:.2%}"
            )
        for path, err in self.failed[:20]:
            lines.append(f"FAILED {path}: {err}")
        if len(self.failed) > 20:
            lines.append(f"... and {len(self.failed) - 20} more failures")
        return "\n".join(lines)


def _fmt_bytes(n: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.2f} {unit}"
    return f"{n:.0f} B"


def _image_stats(
    params: Tensor, label_weight: float | None, label_scale: float | None
) -> tuple[list[int], int, int, int]:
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
    return hist, int(valid.sum()), label_only, isolated


# --------------------------------------------------------------------------- distributed


class _Dist:
    def __init__(self) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.owned = False
        if self.world > 1:
            import torch.distributed as dist

            if not dist.is_initialized():
                dist.init_process_group(backend="gloo")
                self.owned = True
            self.world = dist.get_world_size()
            self.rank = dist.get_rank()

    def gather(self, obj: Any) -> list[Any]:
        if self.world == 1:
            return [obj]
        import torch.distributed as dist

        out: list[Any] = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def close(self) -> None:
        if self.owned:
            import torch.distributed as dist

            dist.destroy_process_group()


# --------------------------------------------------------------------------- main loop


def _settings(
    target: nn.Module, ensemble: str, pad_to: int, precision: str, normalize: str, dtype: str
) -> dict[str, Any]:
    hparams = dict(getattr(target, "hparams", {}))
    return json.loads(
        json.dumps(
            {
                "preset": hparams.get("preset"),
                "hparams": hparams,
                "ensemble": ensemble,
                "pad_to": pad_to,
                "precision": precision,
                "normalize": normalize,
                "dtype": dtype,
            },
            sort_keys=True,
        )
    )


def _volume(output: Any, index: int) -> Tensor:
    if isinstance(output, (list, tuple)):
        if not output:
            raise ValueError(f"ensemble member {index} returned an empty sequence")
        output = output[-1]
    if not isinstance(output, Tensor) or output.dim() != 4:
        got = tuple(output.shape) if isinstance(output, Tensor) else type(output).__name__
        raise ValueError(
            f"ensemble member {index}: expected a probability volume (B, D, H, W), got {got}"
        )
    return output


class _Loader(torch.utils.data.Dataset):
    def __init__(self, samples: list[StereoSample], normalize: Normalize) -> None:
        self.samples = samples
        self.normalize = normalize

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> tuple[Any, ...]:
        s = self.samples[i]
        try:
            left = image_to_tensor(read_image(s.resolve("left")), self.normalize)
            right = image_to_tensor(read_image(s.resolve("right")), self.normalize)
            disp = torch.from_numpy(read_disparity(s.resolve("disparity")))
            if left.shape != right.shape:
                raise ValueError(
                    f"left {tuple(left.shape[1:])} and right {tuple(right.shape[1:])} images differ in size"
                )
            if tuple(disp.shape) != tuple(left.shape[1:]):
                raise ValueError(
                    f"disparity {tuple(disp.shape)} and image {tuple(left.shape[1:])} differ in size"
                )
            return i, left, right, disp, None
        except Exception as e:  # reported per sample, the run goes on
            return i, None, None, None, f"{type(e).__name__}: {e}"


def _remove_stale_temporaries(paths: list[str]) -> None:
    """Delete ``.<name>.<random>.tmp`` files that a killed run left next to ``paths``."""
    wanted: dict[str, set[str]] = {}
    for p in paths:
        wanted.setdefault(os.path.dirname(p), set()).add(os.path.basename(p))
    for folder, names in wanted.items():
        try:
            entries = os.listdir(folder)
        except OSError:
            continue
        for e in entries:
            if e.startswith(".") and e.endswith(".tmp") and e[1:-4].rsplit(".", 1)[0] in names:
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(folder, e))


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="img", dynamic_ncols=True, desc="generate")


def _image_size(path: str) -> tuple[int, int] | None:
    try:
        from PIL import Image

        with Image.open(path) as im:
            return im.size[1], im.size[0]
    except Exception:
        return None


def generate_targets(
    filelist: str | os.PathLike[str],
    out: str | os.PathLike[str],
    ensemble: EnsembleLike,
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
) -> GenerationSummary:
    """Generate and cache MIDAS targets for every sample of a file list.

    Args:
        filelist: File list, ``left right disparity`` per line.
        out: Cache folder; each file mirrors its disparity path, extension ``.npz``.
        ensemble: Spec string (``file.py:fn`` / ``package.module:fn``), a list of members, or a
            callable returning them. A member maps (left, right) batches (B, 3, H, W) to a
            probability volume (B, D, H, W), or a list/tuple of them (the last is used).
        root: Folder the list's paths are relative to.
        target: A ``MidasTarget`` or the keyword arguments to build one (``None``: defaults).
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

    Returns:
        The summary, combined over all ranks (the same on every rank).

    Raises:
        ValueError: Existing files made with other settings (without ``overwrite``), bad
            arguments, or a bad ensemble.
    """
    from ..target import MidasTarget

    check_number("pad_to", pad_to, minimum=1, integer=True)
    check_choice("precision", precision, ("fp32", "bf16", "fp16"))
    check_choice("dtype", dtype, ("float16", "float32"))
    check_choice("normalize", normalize, ("imagenet", "unit"))
    check_choice("verify", verify, ("full", "quick"))
    limit = check_optional_int("limit", limit, minimum=0)
    check_number("workers", workers, minimum=0, integer=True)
    check_number("compresslevel", compresslevel, minimum=0, maximum=9, integer=True)
    if target is None:
        target = MidasTarget()
    elif isinstance(target, Mapping):
        target = MidasTarget(**dict(target))
    elif not isinstance(target, nn.Module):
        raise TypeError(
            f"target: expected a MidasTarget or a mapping of its arguments, got {type(target).__name__}"
        )

    dist = _Dist()
    say: Callable[[str], None] = (
        (log or (lambda m: print(m, file=sys.stderr, flush=True)))
        if dist.rank == 0
        else (lambda m: None)
    )
    try:
        return _run(
            dist,
            say,
            os.fspath(filelist),
            os.fspath(out),
            ensemble,
            os.fspath(root),
            target,
            pad_to,
            precision,
            dtype,
            normalize,
            device,
            overwrite,
            limit,
            dry_run,
            verify,
            workers,
            compresslevel,
            progress,
        )
    finally:
        dist.close()


def _run(
    dist: _Dist,
    say: Callable[[str], None],
    filelist: str,
    out: str,
    ensemble: EnsembleLike,
    root: str,
    target: nn.Module,
    pad_to: int,
    precision: str,
    dtype: str,
    normalize: Normalize,
    device: str | torch.device | None,
    overwrite: bool,
    limit: int | None,
    dry_run: bool,
    verify: str,
    workers: int,
    compresslevel: int,
    progress: bool,
) -> GenerationSummary:
    start = time.perf_counter()
    samples = read_filelist(filelist, root, require_disparity=True)
    if limit is not None:
        samples = samples[:limit]
    total = len(samples)
    mine = list(range(dist.rank, total, dist.world))
    ens_desc = ensemble if isinstance(ensemble, str) else None
    members: list[nn.Module] | None = None
    if ens_desc is None:  # modules or callables: describe them by resolving now
        members, ens_desc = _resolve_ensemble(ensemble)
    settings = _settings(target, ens_desc, pad_to, precision, normalize, dtype)

    # ---- scan
    todo: list[int] = []
    skipped = 0
    regenerated: list[str] = []
    mismatched: list[str] = []
    for i in mine:
        path = cache_path_for(out, str(samples[i].disparity), CACHE_SUFFIX)
        if overwrite or not os.path.exists(path):
            todo.append(i)
            continue
        try:
            meta = verify_target(path, full=verify == "full")
        except CacheFileError as e:
            print(
                f"[rank {dist.rank}] corrupt cache file, regenerating: {e}",
                file=sys.stderr,
                flush=True,
            )
            regenerated.append(path)
            todo.append(i)
            continue
        if meta is None or meta.get("settings") != settings:
            old = meta.get("settings") if meta is not None else None
            if isinstance(old, dict):
                keys = sorted(k for k in set(old) | set(settings) if old.get(k) != settings.get(k))
                mismatched.append(f"{path} (differs in {', '.join(keys)})")
            else:
                mismatched.append(f"{path} (no midas-loss metadata)")
        else:
            skipped += 1
    _remove_stale_temporaries(
        [cache_path_for(out, str(samples[i].disparity), CACHE_SUFFIX) for i in todo]
    )
    scans = dist.gather((len(todo), skipped, mismatched[:3], len(mismatched)))
    n_todo = sum(s[0] for s in scans)
    n_mismatch = sum(s[3] for s in scans)
    if n_mismatch:
        first = [p for s in scans for p in s[2]][:3]
        raise ValueError(
            f"out: {n_mismatch} existing cache file(s) were written with other settings or without "
            f"metadata (e.g. {', '.join(first)}); pass overwrite=True (--overwrite) or another out folder"
        )

    # ---- plan and disk estimate
    slots = getattr(target, "hparams", {}).get("max_clusters") or 5
    size = _image_size(samples[todo[0]].resolve("left")) if todo else None
    sizes = [s for s in dist.gather(size) if s is not None]
    say(
        f"midas-loss generate: {total} samples, {n_todo} to generate, {total - n_todo} already cached, "
        f"{dist.world} process(es)"
    )
    if sizes and n_todo:
        h, w = sizes[0]
        raw = slots * 3 * h * w * (2 if dtype == "float16" else 4)
        say(
            f"disk estimate (image size of a {h}x{w} sample, K={slots} slots): "
            f"{_fmt_bytes(raw)} raw per image, ~{_fmt_bytes(raw / _COMPRESSION_RATIO)} compressed; "
            f"total ~{_fmt_bytes(n_todo * raw / _COMPRESSION_RATIO)} ({_fmt_bytes(n_todo * raw)} uncompressed)"
        )
    summary = GenerationSummary(
        total=len(mine),
        skipped=skipped,
        regenerated=regenerated,
        dry_run=dry_run,
        world_size=dist.world,
    )
    if not dry_run and todo:
        _generate(
            dist,
            say,
            samples,
            todo,
            out,
            ensemble,
            members,
            ens_desc,
            target,
            settings,
            pad_to,
            precision,
            dtype,
            normalize,
            device,
            workers,
            compresslevel,
            progress,
            summary,
        )
    summary.seconds = time.perf_counter() - start
    combined = GenerationSummary(world_size=dist.world, dry_run=dry_run)
    for part in dist.gather(summary):
        combined = combined.merge(part)
    combined.dry_run = dry_run
    say(combined.format())
    return combined


def _generate(
    dist: _Dist,
    say: Callable[[str], None],
    samples: list[StereoSample],
    todo: list[int],
    out: str,
    ensemble: EnsembleLike,
    members: list[nn.Module] | None,
    ens_desc: str,
    target: nn.Module,
    settings: dict[str, Any],
    pad_to: int,
    precision: str,
    dtype: str,
    normalize: Normalize,
    device: str | torch.device | None,
    workers: int,
    compresslevel: int,
    progress: bool,
    summary: GenerationSummary,
) -> None:
    if device is None:
        device = (
            f"cuda:{dist.local_rank % max(torch.cuda.device_count(), 1)}"
            if torch.cuda.is_available()
            else "cpu"
        )
    dev = torch.device(device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if members is None:
        members, _ = _resolve_ensemble(ensemble)
    members = [m.to(dev).eval() for m in members]
    target = target.to(dev)
    hp = dict(getattr(target, "hparams", {}))
    slots = hp.get("max_clusters")
    lw, ls = hp.get("label_weight"), hp.get("label_scale")
    member_names = [type(m).__name__ for m in members]
    amp = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)

    loader = torch.utils.data.DataLoader(
        _Loader([samples[i] for i in todo], normalize),
        batch_size=None,
        num_workers=workers,
        shuffle=False,
    )
    bar = _progress(len(todo), progress and dist.rank == 0)
    pending: list[tuple[Future[int], str, tuple[list[int], int, int, int]]] = []
    last_print = time.perf_counter()
    t0 = last_print
    hist: list[int] = []

    def finish(block: bool) -> None:
        while pending and (block or pending[0][0].done()):
            fut, path, stats = pending.pop(0)
            try:
                summary.bytes_written += fut.result()
            except Exception as e:
                summary.failed.append((path, f"{type(e).__name__}: {e}"))
                continue
            summary.done += 1
            h, nv, lo, iso = stats
            for k, c in enumerate(h):
                if k >= len(hist):
                    hist.append(0)
                hist[k] += c
            summary.valid_pixels += nv
            summary.label_only_pixels += lo
            summary.isolated_label_pixels += iso

    with ThreadPoolExecutor(max_workers=1) as writer:
        for n, (j, left, right, disp, err) in enumerate(loader, start=1):
            s = samples[todo[j]]
            path = cache_path_for(out, str(s.disparity), CACHE_SUFFIX)
            try:
                if err is not None:
                    raise RuntimeError(err)
                params, num_bins = _one(members, target, left, right, disp, dev, pad_to, amp)
                if slots is not None and params.shape[0] < slots:
                    pad = params.new_zeros(slots - params.shape[0], 3, *params.shape[-2:])
                    pad[:, 2] = 1
                    params = torch.cat((params, pad), 0)
                stored = params.to(torch.float16 if dtype == "float16" else torch.float32)
                stats = _image_stats(stored, lw, ls)
                h, w = int(stored.shape[-2]), int(stored.shape[-1])
                meta = {
                    "format": FORMAT_NAME,
                    "format_version": FORMAT_VERSION,
                    "package_version": __version__,
                    "settings": settings,
                    "num_bins": num_bins,
                    "num_slots": int(stored.shape[0]),
                    "image_size": [h, w],
                    "padded_size": [h + (-h % pad_to), w + (-w % pad_to)],
                    "members": member_names,
                    "source": {"left": s.left, "right": s.right, "disparity": s.disparity},
                }
                arr = stored.numpy()
                pending.append(
                    (
                        writer.submit(
                            save_target, path, arr, meta, dtype=dtype, compresslevel=compresslevel
                        ),
                        path,
                        stats,
                    )
                )
            except Exception as e:
                print(
                    f"[rank {dist.rank}] FAILED {path}: {type(e).__name__}: {e}",
                    file=sys.stderr,
                    flush=True,
                )
                summary.failed.append((path, f"{type(e).__name__}: {e}"))
            finish(block=len(pending) > 2)
            if bar is not None:
                bar.update(1)
            elif progress and dist.rank == 0 and time.perf_counter() - last_print > 10:
                last_print = time.perf_counter()
                rate = n / (last_print - t0)
                say(
                    f"{n}/{len(todo)} images, {rate:.2f} images/s, ETA {(len(todo) - n) / rate:.0f} s"
                )
        finish(block=True)
    if bar is not None:
        bar.close()
    summary.mode_histogram = hist


def _one(
    members: list[nn.Module],
    target: nn.Module,
    left: Tensor,
    right: Tensor,
    disp: Tensor,
    dev: torch.device,
    pad_to: int,
    amp: torch.dtype | None,
) -> tuple[Tensor, int]:
    h, w = left.shape[-2:]
    left_p, top, _ = pad_to_multiple(left[None].to(dev), pad_to)
    right_p, _, _ = pad_to_multiple(right[None].to(dev), pad_to)
    ctx = (
        torch.autocast(device_type=dev.type, dtype=amp)
        if amp is not None
        else contextlib.nullcontext()
    )
    vols = []
    with torch.inference_mode():
        for k, m in enumerate(members):
            with ctx:
                v = _volume(m(left_p, right_p), k)
            if tuple(v.shape[-2:]) != tuple(left_p.shape[-2:]) or v.shape[0] != 1:
                raise ValueError(
                    f"ensemble member {k}: expected a volume (1, D, {left_p.shape[-2]}, {left_p.shape[-1]}) "
                    f"for the padded input, got {tuple(v.shape)}"
                )
            vols.append(v[:, :, top : top + h, :w].float().contiguous())
        d = vols[0].shape[1]
        for k, v in enumerate(vols[1:], start=1):
            if v.shape[1] != d:
                raise ValueError(
                    f"ensemble member {k}: expected D = {d} bins like member 0, got {v.shape[1]}"
                )
        params = target(vols, disp[None].to(dev, torch.float32))
    return params[0].float().cpu(), int(d)
