"""``midas-loss generate``: cache MIDAS targets for a file list (:mod:`midas_loss.offline.generate`).

Under ``torchrun --nproc_per_node=N -m midas_loss generate ...`` the file list is sharded over
the ranks.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from ..offline.generate import generate_targets
from .options import Subcommand, add_shared_options

__all__ = ["GENERATE", "add_arguments", "add_generate_parser", "main", "run_generate", "target_kwargs"]


def _optional_int(text: str) -> int | None:
    if text.lower() in ("none", "null"):
        return None
    try:
        return int(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected an integer or 'none', got {text!r}") from e


def add_generate_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``generate`` to a ``midas-loss`` subparsers object; returns its parser."""
    return GENERATE.add_to(subparsers)


def add_arguments(g: argparse.ArgumentParser) -> None:
    """Add ``generate``'s options to its parser ``g``."""
    g.add_argument(
        "--list",
        required=True,
        dest="filelist",
        metavar="FILE",
        help="file list: 'left right disparity' per line",
    )
    g.add_argument("--root", default="", help="folder the list's paths are relative to")
    g.add_argument("--out", required=True, help="cache folder (mirrors the disparity paths, .npz)")
    g.add_argument(
        "--ensemble",
        required=True,
        metavar="SPEC",
        help="'path/to/file.py:fn' or 'package.module:fn' returning the list of members",
    )
    t = g.add_argument_group("target (defaults: those of MidasTarget)")
    t.add_argument("--preset", choices=("paper", "official"), default=None)
    t.add_argument("--eps", type=float, default=None, help="mode extraction threshold")
    t.add_argument("--sigma", type=float, default=None, help="mode boundary descent threshold")
    t.add_argument("--radius", type=float, default=None, help="DBSCAN radius (bins)")
    t.add_argument("--min-pts", type=int, default=None, help="DBSCAN min_pts")
    t.add_argument("--label-weight", type=float, default=None)
    t.add_argument("--label-scale", type=float, default=None)
    t.add_argument(
        "--max-modes",
        type=_optional_int,
        default=argparse.SUPPRESS,
        help="modes per member (int or 'none')",
    )
    t.add_argument(
        "--max-clusters",
        type=_optional_int,
        default=argparse.SUPPRESS,
        help="slots K of the target (int or 'none')",
    )
    t.add_argument(
        "--keep-noise",
        action="store_true",
        help="keep DBSCAN noise points as clusters of their own (the ablation without filtering)",
    )
    r = g.add_argument_group("run")
    add_shared_options(r, "pad-to", "precision", precision="autocast of the members")
    r.add_argument(
        "--dtype", choices=("float16", "float32"), default="float16", help="stored dtype"
    )
    add_shared_options(
        r,
        "normalize",
        "device",
        normalize="input normalisation",
        device="default: cuda:LOCAL_RANK if available, else cpu",
    )
    r.add_argument("--overwrite", action="store_true", help="regenerate existing files")
    add_shared_options(
        r,
        "limit",
        "dry-run",
        limit="only the first N samples of the list",
        dry_run="scan and estimate only",
    )
    r.add_argument(
        "--verify", choices=("full", "quick"), default="full", help="check of existing files"
    )
    r.add_argument("--workers", type=int, default=2, help="image reading worker processes")
    r.add_argument("--compress-level", type=int, default=6, help="DEFLATE level 0-9")
    r.add_argument(
        "--target-device",
        choices=("auto", "cpu", "device"),
        default="auto",
        help="where targets are built while the members go on: 'cpu' worker processes "
        "(overlapped), 'device' (after the members, in order), or 'auto' (measured on the "
        "first image)",
    )
    r.add_argument(
        "--target-workers",
        type=_optional_int,
        default=None,
        metavar="N",
        help="target worker processes for 'cpu' (default: 1 with the members on the CPU, "
        "else one per 4 cores, at most 4; 0: on the CPU in the main process)",
    )
    add_shared_options(r, "no-progress")


def target_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The ``MidasTarget`` keyword arguments that parsed ``generate`` options set (only those
    given: the others keep ``MidasTarget``'s defaults). Internal API of :mod:`midas_loss.cli`."""
    names = ("preset", "eps", "sigma", "radius", "min_pts", "label_weight", "label_scale")
    kw = {n: getattr(args, n) for n in names if getattr(args, n) is not None}
    for n in ("max_modes", "max_clusters"):
        if hasattr(args, n):
            kw[n] = getattr(args, n)
    if getattr(args, "keep_noise", False):
        kw["drop_noise"] = False
    return kw


def run_generate(args: argparse.Namespace) -> int:
    """Run ``midas-loss generate`` from parsed arguments; returns the exit status
    (0 success, 1 some samples failed, 2 bad input)."""
    try:
        summary = generate_targets(
            args.filelist,
            args.out,
            args.ensemble,
            root=args.root,
            target=target_kwargs(args),
            pad_to=args.pad_to,
            precision=args.precision,
            dtype=args.dtype,
            normalize=args.normalize,
            device=args.device,
            overwrite=args.overwrite,
            limit=args.limit,
            dry_run=args.dry_run,
            verify=args.verify,
            workers=args.workers,
            compresslevel=args.compress_level,
            progress=not args.no_progress,
            target_device=args.target_device,
            target_workers=args.target_workers,
        )
    except (ValueError, TypeError, OSError) as e:
        print(f"midas-loss generate: error: {e}", file=sys.stderr)
        return 2
    return 1 if summary.failed else 0


GENERATE = Subcommand(
    "generate",
    help="generate and cache MIDAS targets for a file list",
    description="Run every pair of --list through the ensemble, build the MIDAS target "
    "(mode parameters (K, 3, H, W)) and cache it per image under --out. Resumable; shard "
    "with torchrun --nproc_per_node=N -m midas_loss generate ...",
    add_arguments=add_arguments,
    run=run_generate,
)


def main(argv: Sequence[str] | None = None) -> int:
    """``midas-loss generate ARGV`` (what the toy pipeline runs in its own process); returns
    the exit status.

    Args:
        argv: The arguments after ``generate`` (default: this process's ``sys.argv[1:]``).
    """
    return GENERATE.main(sys.argv[1:] if argv is None else argv)
