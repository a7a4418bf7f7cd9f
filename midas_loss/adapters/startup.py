"""What a patched ``main.py`` checks before its first step (internal API).

Every flag combination that cannot do what it says is refused right after the arguments are
parsed (:func:`argument_problems`): a flag the chosen ``--loss`` does not read, a network the
adapter cannot capture (PSMNet's ``basic``), a data set without cached targets, a checkpoint
folder upstream writes to after the first epoch but never creates, cached and online targets
together (``--midas-cache`` and ``--midas-online``), a baseline without what its target is built
from or with what it cannot use (:func:`baseline_problems`: ``--loss adl`` with a cache or
members, ``--loss distill`` without ``--midas-online`` or ``--distill-method``). Once the training samples are
listed, :func:`check_run_cache` refuses a cache that does not fit the run
(:func:`~midas_loss.adapters.cachecheck.check_cache`). The messages name the flag, what was
expected and what was given; the patches hand them to ``parser.error`` (exit status 2).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Sequence
from typing import NoReturn

from .baselines import (
    BASELINE_KINDS,
    DISTILLATION_METHODS,
    ONLINE_LOSSES,
    dense_target_bytes,
)
from .cachecheck import CacheReport, check_cache
from .heads import LOSSES
from .online import ONLINE_OPTIONS

__all__ = ["ErrorHandler", "argument_problems", "baseline_problems", "check_run_cache", "report_error"]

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
        args: The parsed arguments (``loss``, ``midas_cache``, ``midas_online`` and
            ``distill_method`` (optional), ``preset`` (None when not given), ``midas_logits``,
            ``estimator``, ``maxdisp``; ``midas_no_finetune``, ``model``, ``dataset`` and the
            ``save_flag`` folder where the repository has them).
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
    out += baseline_problems(args)
    if loss != "midas":
        given = [("--preset", args.preset)]
        if loss not in BASELINE_KINDS:  # the baselines say why in baseline_problems
            given = [("--midas-cache", args.midas_cache), *given]
        for flag, value in given:
            if value is not None:
                out.append(f"{flag}: only --loss midas reads it, got --loss {loss} (drop {flag} or pass --loss midas)")
        if online is not None and loss not in (*ONLINE_LOSSES, *BASELINE_KINDS):
            out.append(
                f"--midas-online: only --loss midas and --loss distill read it, got --loss {loss} "
                "(drop --midas-online or pass --loss midas or --loss distill)"
            )
    if loss == "smoothl1":
        for flag, name in (("--midas-logits", "midas_logits"), ("--midas-no-finetune", "midas_no_finetune")):
            if getattr(args, name, False):
                out.append(
                    f"{flag}: only the distribution losses (--loss {', '.join(LOSSES)}) use it, got --loss smoothl1"
                )
    model = getattr(args, "model", None)
    uses_volumes = loss != "smoothl1" or args.estimator != "soft_argmin"
    for name, reason in unsupported_models:
        if model == name and uses_volumes:
            out.append(
                f"--model {name}: {reason}; with --model {name} only --loss smoothl1 --estimator "
                f"soft_argmin (the upstream run) is possible, got --loss {loss} --estimator {args.estimator}"
            )
    dataset = getattr(args, "dataset", None)
    if loss in ONLINE_LOSSES and cache_datasets and dataset not in cache_datasets:
        what = "builds online targets from" if online or loss == "distill" else "reads the cached targets in"
        out.append(
            f"--dataset: --loss {loss} {what} the {'/'.join(cache_datasets)} "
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


def baseline_problems(args: argparse.Namespace) -> list[str]:
    """The reasons to refuse the flags of the paper's baselines (``--loss adl``, ``--loss
    distill``, ``--distill-method``; see :mod:`~midas_loss.adapters.baselines`): ADL's target
    comes from the label alone (no cache, no members, as the ADL release builds it), the dense
    distillation targets only from the members in the training step (no cache can hold them).
    """
    loss, cache = args.loss, args.midas_cache
    online, method = getattr(args, "midas_online", None), getattr(args, "distill_method", None)
    out: list[str] = []
    if loss == "adl":
        for flag, value, why in (
            ("--midas-cache", cache, "reads no cache"),
            ("--midas-online", online, "runs no ensemble member"),
        ):
            if value is not None:
                out.append(
                    f"{flag}: --loss adl builds its target from each crop's label in the loss, as the "
                    f"ADL release does, and {why}; expected no {flag}, got {flag} {value}"
                )
    if loss == "distill":
        size = dense_target_bytes(int(getattr(args, "maxdisp", 192))) / 1e6
        why = (
            f"dense targets (B, D, H, W), D values per pixel ({size:.0f} MB in float32 for one 540x960 "
            f"SceneFlow image at D = {getattr(args, 'maxdisp', 192)}), which no cache holds: the members "
            "build them in the training step"
        )
        if cache is not None:
            out.append(
                f"--midas-cache: --loss distill trains on {why}; expected --midas-online ENSEMBLE_SPEC "
                f"instead, got --midas-cache {cache}"
            )
        elif not online:
            out.append(f"--loss distill: expected --midas-online ENSEMBLE_SPEC (it trains on {why}), got no --midas-online")
        if method is None:
            out.append(
                f"--loss distill: expected --distill-method {{{','.join(DISTILLATION_METHODS)}}} (how the "
                "members' distributions are fused), got no --distill-method"
            )
    if method is not None and method not in DISTILLATION_METHODS:
        out.append(f"--distill-method: expected one of {', '.join(DISTILLATION_METHODS)}, got {method!r}")
    elif method is not None and loss != "distill":
        out.append(
            f"--distill-method: only --loss distill uses it, got --loss {loss} "
            "(drop --distill-method or pass --loss distill)"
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
            preset=getattr(args, "preset", None) or "paper", target="midas",
        )
    except ValueError as e:
        report_error(str(e), error)
    problems = report.problems()
    if problems:
        report_error("the cache does not fit this run (nothing was trained):\n  " + "\n  ".join(problems), error)
    for line in report.lines():
        echo("midas-loss: " + line)
    return report
