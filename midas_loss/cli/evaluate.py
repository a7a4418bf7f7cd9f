"""``midas-loss evaluate``: cross-domain evaluation (:mod:`midas_loss.offline.evaluate`)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from torch import nn

from ..datasets import DATASETS, REGIONS
from ..offline.ensemble import load_models
from ..offline.evaluate import evaluate
from ..offline.inference import ESTIMATORS
from .options import Subcommand, add_shared_options

__all__ = ["EVALUATE", "add_arguments", "add_evaluate_parser", "run_evaluate"]


def add_evaluate_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``evaluate`` to a ``midas-loss`` subparsers object; returns its parser."""
    return EVALUATE.add_to(subparsers)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``evaluate``'s options to its parser ``p``."""
    p.add_argument(
        "--model",
        action="append",
        required=True,
        dest="models",
        metavar="[NAME=]SPEC",
        help="'path/to/file.py:fn' or 'package.module:fn' returning a list of models "
        "(generate's --ensemble convention); repeatable; every model returned is a row",
    )
    p.add_argument(
        "--dataset",
        action="append",
        dest="datasets",
        choices=(*DATASETS, "all"),
        default=None,
        help="data set to evaluate (repeatable; default all four)",
    )
    roots = p.add_argument_group("data set folders (default: the environment variables)")
    for name, cls in DATASETS.items():
        roots.add_argument(
            f"--{name}-root", default=None, metavar="DIR", help=f"default ${cls.env_var}"
        )
    roots.add_argument(
        "--eth3d-gt-root",
        default=None,
        metavar="DIR",
        help="ETH3D ground-truth scenes, when not next to the images",
    )
    roots.add_argument(
        "--middlebury-resolution",
        choices=("H", "F", "Q"),
        default="H",
        help="MiddEval3 training set to read (default H, the paper's)",
    )
    roots.add_argument(
        "--middlebury-from-full",
        action="store_true",
        help="halve trainingF instead of reading trainingH (see docs)",
    )
    e = p.add_argument_group("protocol")
    e.add_argument(
        "--estimator",
        choices=tuple(ESTIMATORS),
        default="dme",
        help="disparity estimator (default dme)",
    )
    e.add_argument(
        "--max-disp",
        type=float,
        default=None,
        help="exclusive bound on the ground truth (default: the volume's D)",
    )
    add_shared_options(e, "pad-to")
    e.add_argument(
        "--region",
        choices=REGIONS,
        default=None,
        help="occ or noc for every data set (default: KITTI occ, others noc)",
    )
    e.add_argument(
        "--average",
        choices=("images", "pixels"),
        default="images",
        help="weigh every image (default) or every pixel the same",
    )
    r = p.add_argument_group("run")
    add_shared_options(r, "normalize", "precision")
    add_shared_options(
        r,
        "device",
        "limit",
        device="default cuda if available, else cpu",
        limit="only the first N pairs of each data set",
    )
    r.add_argument("--decimals", type=int, default=2, help="table precision (default 2)")
    r.add_argument(
        "--json", default=None, metavar="FILE", help="also write JSON here ('-': stdout)"
    )
    add_shared_options(r, "no-progress")


def run_evaluate(args: argparse.Namespace) -> int:
    """Run ``midas-loss evaluate`` from parsed arguments; returns the exit status
    (0 success, 2 bad input)."""
    try:
        named: dict[str, nn.Module] = {}
        for spec in args.models:
            for name, model in load_models(spec):
                if name in named:
                    raise ValueError(f"model: name {name!r} given twice; use NAME=SPEC")
                named[name] = model
        chosen = args.datasets or ["all"]
        datasets = list(DATASETS) if "all" in chosen else list(dict.fromkeys(chosen))
        roots = {n: getattr(args, f"{n}_root") for n in DATASETS if getattr(args, f"{n}_root")}
        options: dict[str, dict[str, Any]] = {
            "middlebury": {
                "resolution": args.middlebury_resolution,
                "half_from_full": args.middlebury_from_full,
            },
            "eth3d": {"gt_root": args.eth3d_gt_root},
        }
        report = evaluate(
            named,
            datasets,
            roots=roots,
            region=args.region,
            dataset_options=options,
            estimator=args.estimator,
            max_disp=args.max_disp,
            pad_to=args.pad_to,
            normalize=args.normalize,
            average=args.average,
            precision=args.precision,
            device=args.device,
            limit=args.limit,
            decimals=args.decimals,
            progress=not args.no_progress,
        )
    except (ValueError, TypeError, OSError) as e:
        print(f"midas-loss evaluate: error: {e}", file=sys.stderr)
        return 2
    text = json.dumps(report.to_json(), indent=2)
    if args.json == "-":
        print(text)
    else:
        print(report.format())
        if args.json:
            with open(args.json, "w", encoding="utf-8") as f:
                f.write(text + "\n")
    return 0


EVALUATE = Subcommand(
    "evaluate",
    help="cross-domain evaluation on KITTI 2015/2012, Middlebury and ETH3D",
    description="Evaluate models on the training sets of the cross-domain benchmarks "
    "(the paper's Table 1): EPE, the data set's bad-pixel rate (KITTI >3px, Middlebury "
    ">2px at half resolution, ETH3D >1px) and D1 for KITTI; a mean-rank column with "
    "several models.",
    add_arguments=add_arguments,
    run=run_evaluate,
)
