"""``midas-loss generate``: cache MIDAS targets for a file list (:mod:`midas_loss.offline.generate`).

``--target adl`` caches ADL's target instead (:class:`~midas_loss.adl.ADLTarget`, built from
the label alone: no ``--ensemble``, ``--num-bins D`` required); the options of the other
target, given, are refused by name (they would be ignored), and so are the dense distillation
targets, which are trained online. Under ``torchrun --nproc_per_node=N -m midas_loss generate
...`` the file list is sharded over the ranks. Several runs on one ``--out`` share the work
(:mod:`midas_loss.offline.claims`); a run that left images to another exits with status 0.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from ..family import TARGET_NAMES
from ..offline.generate import generate_targets
from .options import Subcommand, add_shared_options

__all__ = [
    "ADL_OPTIONS",
    "GENERATE",
    "MIDAS_OPTIONS",
    "add_arguments",
    "add_generate_parser",
    "adl_kwargs",
    "main",
    "option_problem",
    "run_generate",
    "target_kwargs",
]

#: The targets ``generate`` caches; the others of the family are dense (trained online).
CACHED_TARGETS = ("midas", "adl")

#: Options of ``--target midas`` only (the ensemble, its members' inference, MIDAS's fusion).
MIDAS_OPTIONS = (
    "--ensemble", "--preset", "--eps", "--sigma", "--min-pts", "--label-weight", "--label-scale",
    "--max-modes", "--max-clusters", "--keep-noise", "--pad-to", "--precision", "--normalize",
    "--target-device", "--target-workers",
)
#: Options of ``--target adl`` only.
ADL_OPTIONS = ("--num-bins", "--window", "--center-weight", "--scale", "--top-k")

#: The namespace attribute that lists the options given on the command line (their dests).
_GIVEN = "given_options"


class _Given(argparse.Action):
    """Store the value and note that the option was given (so that an option left at its
    default can be told from one given with the default's value)."""

    def __call__(
        self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, values)
        setattr(namespace, _GIVEN, {*getattr(namespace, _GIVEN, ()), self.dest})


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
        "--target",
        choices=TARGET_NAMES,
        default="midas",
        help="the target to cache: 'midas' (from --ensemble, default) or 'adl' (ADL's, from "
        "the label alone: needs --num-bins, no --ensemble); the distillation targets "
        f"({', '.join(n for n in TARGET_NAMES if n not in CACHED_TARGETS)}) are dense and "
        "trained online (OnlineTarget), never cached",
    )
    g.add_argument(
        "--ensemble",
        action=_Given,
        metavar="SPEC",
        help="'path/to/file.py:fn' or 'package.module:fn' returning the list of members "
        "(required with --target midas)",
    )
    t = g.add_argument_group("MIDAS target (--target midas; defaults: those of MidasTarget)")
    t.add_argument("--preset", action=_Given, choices=("paper", "official"), default=None)
    t.add_argument("--eps", action=_Given, type=float, default=None, help="mode extraction threshold")
    t.add_argument("--sigma", action=_Given, type=float, default=None, help="mode boundary descent threshold")
    t.add_argument(
        "--radius",
        type=float,
        default=None,
        help="clustering radius (bins): MIDAS's DBSCAN radius, or ADL's window clustering radius",
    )
    t.add_argument("--min-pts", action=_Given, type=int, default=None, help="DBSCAN min_pts")
    t.add_argument("--label-weight", action=_Given, type=float, default=None)
    t.add_argument("--label-scale", action=_Given, type=float, default=None)
    t.add_argument(
        "--max-modes",
        action=_Given,
        type=_optional_int,
        default=argparse.SUPPRESS,
        help="modes per member (int or 'none')",
    )
    t.add_argument(
        "--max-clusters",
        action=_Given,
        type=_optional_int,
        default=argparse.SUPPRESS,
        help="slots K of the target (int or 'none')",
    )
    t.add_argument(
        "--keep-noise",
        action="store_true",
        help="keep DBSCAN noise points as clusters of their own (the ablation without filtering)",
    )
    a = g.add_argument_group("ADL target (--target adl; defaults: those of ADLTarget)")
    a.add_argument(
        "--num-bins",
        action=_Given,
        type=int,
        default=None,
        metavar="D",
        help="disparity bins D of the target (required with --target adl: no ensemble gives it; "
        "the training run's max disparity, 192 on SceneFlow)",
    )
    a.add_argument("--window", action=_Given, type=int, default=None, help="width of the 1 x N label window (9)")
    a.add_argument(
        "--center-weight", action=_Given, type=float, default=None, help="weight of the centre's cluster (0.8)"
    )
    a.add_argument("--scale", action=_Given, type=float, default=None, help="Laplace scale b of every mode (0.8)")
    a.add_argument(
        "--top-k",
        action=_Given,
        type=_optional_int,
        default=argparse.SUPPRESS,
        help="clusters kept by weight (int or 'none': all, the release's)",
    )
    r = g.add_argument_group("run")
    add_shared_options(r, "pad-to", "precision", action=_Given, precision="autocast of the members")
    r.add_argument(
        "--dtype", choices=("float16", "float32"), default="float16", help="stored dtype"
    )
    add_shared_options(r, "normalize", action=_Given, normalize="input normalisation")
    add_shared_options(r, "device", device="default: cuda:LOCAL_RANK if available, else cpu")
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
    r.add_argument(
        "--workers", type=int, default=2, help="image (with --target adl: disparity) reading worker processes"
    )
    r.add_argument("--compress-level", type=int, default=6, help="DEFLATE level 0-9")
    r.add_argument(
        "--target-device",
        action=_Given,
        choices=("auto", "cpu", "device"),
        default="auto",
        help="where targets are built while the members go on: 'cpu' worker processes "
        "(overlapped), 'device' (after the members, in order), or 'auto' (measured on the "
        "first image)",
    )
    r.add_argument(
        "--target-workers",
        action=_Given,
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


def adl_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The ``ADLTarget`` keyword arguments that parsed ``generate`` options set (only those
    given: the others keep ``ADLTarget``'s defaults). Internal API of :mod:`midas_loss.cli`."""
    names = ("num_bins", "window", "radius", "center_weight", "scale")
    kw = {n: getattr(args, n) for n in names if getattr(args, n) is not None}
    if hasattr(args, "top_k"):
        kw["top_k"] = args.top_k
    return kw


def _given(args: argparse.Namespace, option: str) -> bool:
    dest = option.removeprefix("--").replace("-", "_")
    if dest == "keep_noise":
        return bool(args.keep_noise)
    return dest in getattr(args, _GIVEN, ())


def option_problem(args: argparse.Namespace) -> str | None:
    """Why parsed ``generate`` options cannot run (``None``: they can): a dense target, an
    option of the other target (it would be ignored), or a missing ``--ensemble`` /
    ``--num-bins``. Internal API of :mod:`midas_loss.cli`."""
    name = args.target
    if name not in CACHED_TARGETS:
        return (
            f"--target: expected one of {', '.join(CACHED_TARGETS)}, got {name!r}: distillation "
            "targets are dense (D values per pixel: 0.4 GB per 540x960 SceneFlow image at D = 192 "
            "in float32), so generate does not cache them; train them online: "
            f"OnlineTarget(members, num_bins=D, target=DistillationTarget({name!r})) builds the "
            "target in the training step (the adapters: --midas-online; see docs/online.md)"
        )
    other, needs = (MIDAS_OPTIONS, "--num-bins") if name == "adl" else (ADL_OPTIONS, "--ensemble")
    for option in other:
        if _given(args, option):
            why = (
                "it concerns the ensemble's members or MIDAS's fusion, and ADL's target is "
                "built from the label alone"
                if name == "adl"
                else "it belongs to --target adl"
            )
            return f"{option}: not used by --target {name} ({why}): leave it out"
    if not _given(args, needs):
        return f"{needs}: expected with --target {name}, got none"
    return None


def run_generate(args: argparse.Namespace) -> int:
    """Run ``midas-loss generate`` from parsed arguments; returns the exit status
    (0 success, 1 some samples failed, 2 bad input)."""
    from ..adl import ADLTarget

    problem = option_problem(args)
    if problem is not None:
        print(f"midas-loss generate: error: {problem}", file=sys.stderr)
        return 2
    common: dict[str, Any] = {
        "root": args.root,
        "dtype": args.dtype,
        "device": args.device,
        "overwrite": args.overwrite,
        "limit": args.limit,
        "dry_run": args.dry_run,
        "verify": args.verify,
        "workers": args.workers,
        "compresslevel": args.compress_level,
        "progress": not args.no_progress,
    }
    try:
        if args.target == "adl":
            summary = generate_targets(args.filelist, args.out, None, target=ADLTarget(**adl_kwargs(args)), **common)
        else:
            summary = generate_targets(
                args.filelist,
                args.out,
                args.ensemble,
                target=target_kwargs(args),
                pad_to=args.pad_to,
                precision=args.precision,
                normalize=args.normalize,
                target_device=args.target_device,
                target_workers=args.target_workers,
                **common,
            )
    except (ValueError, TypeError, OSError) as e:
        print(f"midas-loss generate: error: {e}", file=sys.stderr)
        return 2
    return 1 if summary.failed else 0


GENERATE = Subcommand(
    "generate",
    help="generate and cache MIDAS (or ADL) targets for a file list",
    description="Run every pair of --list through the ensemble, build the MIDAS target "
    "(mode parameters (K, 3, H, W)) and cache it per image under --out; with --target adl, "
    "build ADL's target from each label alone (no ensemble, no image read). Resumable; runs "
    "on one --out share the work (each image claimed by one process, a dead process's claims "
    "taken over); shard with torchrun --nproc_per_node=N -m midas_loss generate ...",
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
