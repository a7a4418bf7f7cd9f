"""What a patched ``main.py`` checks before its first step (internal API).

Every flag combination that cannot do what it says is refused right after the arguments are
parsed (:func:`argument_problems`): a flag the chosen ``--loss`` does not read, a network the
adapter cannot capture (PSMNet's ``basic``), a data set without cached targets, a checkpoint
folder upstream writes to after the first epoch but never creates, cached and online targets
together (``--midas-cache`` and ``--midas-online``). Once the training samples are
listed, :func:`check_run_cache` refuses a cache that does not fit the run
(:func:`~midas_loss.adapters.cachecheck.check_cache`). The messages name the flag, what was
expected and what was given; the patches hand them to ``parser.error`` (exit status 2).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Sequence
from typing import NoReturn

from .cachecheck import CacheReport, check_cache
from .online import ONLINE_OPTIONS

__all__ = ["ErrorHandler", "argument_problems", "check_run_cache", "report_error"]

#: Receives the message of a refused run (``parser.error`` in the patches; it exits).
ErrorHandler = Callable[[str], object]


def report_error(message: str, error: ErrorHandler | None) -> NoReturn:
    """Hand ``message`` to ``error``, or raise it as a ``ValueError`` (also when ``error``
    returns)."""
    if error is not None:
        error(message)
    raise ValueError(message)


def argument_problems(
    args: argparse.Namespace,
    *,
    title: str,
    unsupported_models: Sequence[tuple[str, str]] = (),
    cache_datasets: Sequence[str] = (),
    save_flag: str | None = None,
) -> list[str]:
    """The reasons to refuse the parsed arguments of a patched ``main.py`` (empty: none).

    Args:
        args: The parsed arguments (``loss``, ``midas_cache``, ``midas_online`` (optional),
            ``preset`` (None when not given), ``midas_logits``, ``estimator``; ``midas_no_finetune``, ``model``, ``dataset`` and
            the ``save_flag`` folder where the repository has them).
        title: The repository's name in the messages.
        unsupported_models: ``(--model value, reason)`` of networks the adapter cannot run.
        cache_datasets: ``--dataset`` values whose loader reads the cache (empty: no
            ``--dataset`` flag).
        save_flag: The flag of a folder upstream saves into without creating it.
    """
    loss = args.loss
    online = getattr(args, "midas_online", None)
    out: list[str] = []
    if loss == "midas" and not args.midas_cache and not online:
        out.append(
            "--loss midas: expected --midas-cache DIR (the folder `midas-loss generate --out DIR` "
            "wrote) or --midas-online ENSEMBLE_SPEC (targets built in the training step), got neither"
        )
    if args.midas_cache and online:
        out.append(
            f"--midas-online: cached and online targets exclude each other; expected --midas-cache DIR "
            f"or --midas-online ENSEMBLE_SPEC, got --midas-cache {args.midas_cache} --midas-online {online}"
        )
    for flag, (name, _) in ONLINE_OPTIONS.items():
        if getattr(args, name, None) is not None and not online:
            out.append(f"{flag}: only --midas-online uses it, got it without --midas-online")
    if loss != "midas":
        for flag, given in (("--midas-cache", args.midas_cache), ("--midas-online", online), ("--preset", args.preset)):
            if given is not None:
                out.append(f"{flag}: only --loss midas reads it, got --loss {loss} (drop {flag} or pass --loss midas)")
    if loss == "smoothl1":
        for flag, name in (("--midas-logits", "midas_logits"), ("--midas-no-finetune", "midas_no_finetune")):
            if getattr(args, name, False):
                out.append(f"{flag}: only --loss midas and --loss laplacian use it, got --loss smoothl1")
    model = getattr(args, "model", None)
    uses_volumes = loss != "smoothl1" or args.estimator != "soft_argmin"
    for name, reason in unsupported_models:
        if model == name and uses_volumes:
            out.append(
                f"--model {name}: {reason}; with --model {name} only --loss smoothl1 --estimator "
                f"soft_argmin (the upstream run) is possible, got --loss {loss} --estimator {args.estimator}"
            )
    dataset = getattr(args, "dataset", None)
    if loss == "midas" and cache_datasets and dataset not in cache_datasets:
        what = "builds online targets from" if online else "reads the cached targets in"
        out.append(
            f"--dataset: --loss midas {what} the {'/'.join(cache_datasets)} "
            f"data set only (expected --dataset {cache_datasets[0]}), got --dataset {dataset}"
        )
    if save_flag is not None:
        folder = getattr(args, save_flag)
        if not os.path.isdir(folder):
            out.append(
                f"--{save_flag}: {title} saves a checkpoint there after every epoch but does not "
                f"create the folder; expected an existing folder, got {folder!r} (mkdir -p {folder})"
            )
    return out


def check_run_cache(
    args: argparse.Namespace,
    disparities: Sequence[str],
    *,
    root: str = "",
    error: ErrorHandler | None = None,
    echo: Callable[[str], object] = print,
) -> CacheReport | None:
    """Refuse, before the first step, a ``--midas-cache`` that does not fit the run.

    Args:
        args: The parsed arguments (``midas_cache``, ``maxdisp``, ``preset``).
        disparities: The disparity path of every training sample, as the loader has them.
        root: Their root (PSMNet's ``--datapath``).
        error: Receives the message of a refused run (``parser.error``); None raises.
        echo: Where the one-line summary goes.

    Returns:
        The report, or None without ``--midas-cache``.

    Raises:
        ValueError: The cache does not fit (when ``error`` is None or returns).
    """
    if not getattr(args, "midas_cache", None):
        return None
    try:
        report = check_cache(
            args.midas_cache, disparities, root=root, maxdisp=args.maxdisp,
            preset=getattr(args, "preset", None) or "paper",
        )
    except ValueError as e:
        report_error(str(e), error)
    problems = report.problems()
    if problems:
        report_error("the cache does not fit this run (nothing was trained):\n  " + "\n  ".join(problems), error)
    for line in report.lines():
        echo("midas-loss: " + line)
    return report
