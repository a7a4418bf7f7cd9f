"""Command line: ``midas-loss generate ...`` (also ``python -m midas_loss generate ...``).

Under torchrun (``torchrun --nproc_per_node=N -m midas_loss generate ...``) the file list is
sharded over the ranks; see :mod:`midas_loss.offline.generate`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

__all__ = ["build_parser", "main"]


def _optional_int(text: str) -> int | None:
    if text.lower() in ("none", "null"):
        return None
    try:
        return int(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected an integer or 'none', got {text!r}") from e


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``midas-loss``."""
    from .._version import __version__

    parser = argparse.ArgumentParser(
        prog="midas-loss",
        description="MIDAS: ground-truth distributions distilled from an ensemble.",
    )
    parser.add_argument("--version", action="version", version=f"midas-loss {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser(
        "generate",
        help="generate and cache MIDAS targets for a file list",
        description="Run every pair of --list through the ensemble, build the MIDAS target "
        "(mode parameters (K, 3, H, W)) and cache it per image under --out. Resumable; shard "
        "with torchrun --nproc_per_node=N -m midas_loss generate ...",
    )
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
    r.add_argument(
        "--pad-to",
        type=int,
        default=32,
        help="pad inputs (top, right) to a multiple of this (default 32)",
    )
    r.add_argument(
        "--precision",
        choices=("fp32", "bf16", "fp16"),
        default="fp32",
        help="autocast of the members",
    )
    r.add_argument(
        "--dtype", choices=("float16", "float32"), default="float16", help="stored dtype"
    )
    r.add_argument(
        "--normalize", choices=("imagenet", "unit"), default="imagenet", help="input normalisation"
    )
    r.add_argument("--device", default=None, help="default: cuda:LOCAL_RANK if available, else cpu")
    r.add_argument("--overwrite", action="store_true", help="regenerate existing files")
    r.add_argument(
        "--limit", type=int, default=None, metavar="N", help="only the first N samples of the list"
    )
    r.add_argument("--dry-run", action="store_true", help="scan and estimate only")
    r.add_argument(
        "--verify", choices=("full", "quick"), default="full", help="check of existing files"
    )
    r.add_argument("--workers", type=int, default=2, help="image reading worker processes")
    r.add_argument("--compress-level", type=int, default=6, help="DEFLATE level 0-9")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")

    from ..offline.evaluate import add_evaluate_parser

    add_evaluate_parser(sub)

    from .demo import add_arguments as add_demo_arguments

    add_demo_arguments(
        sub.add_parser(
            "demo",
            help="the CPU mini-reproduction (ensemble, targets, students, Motorcycle)",
            description="MIDAS at toy scale on a CPU; see docs/mini_pipeline.md.",
        )
    )
    return parser


def _target_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    names = ("preset", "eps", "sigma", "radius", "min_pts", "label_weight", "label_scale")
    kw = {n: getattr(args, n) for n in names if getattr(args, n) is not None}
    for n in ("max_modes", "max_clusters"):
        if hasattr(args, n):
            kw[n] = getattr(args, n)
    if getattr(args, "keep_noise", False):
        kw["drop_noise"] = False
    return kw


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``midas-loss`` console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    if args.command == "generate":
        from ..offline.generate import generate_targets

        try:
            summary = generate_targets(
                args.filelist,
                args.out,
                args.ensemble,
                root=args.root,
                target=_target_kwargs(args),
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
            )
        except (ValueError, TypeError, OSError) as e:
            print(f"midas-loss generate: error: {e}", file=sys.stderr)
            return 2
        return 1 if summary.failed else 0
    if args.command == "evaluate":
        from ..offline.evaluate import run_evaluate

        return run_evaluate(args)
    if args.command == "demo":
        from .demo import run_from_args

        return run_from_args(args)
    return 2  # pragma: no cover - argparse requires a command
