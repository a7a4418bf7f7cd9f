"""Does a target cache fit a training run? Checked from the metadata before the first step.

:func:`check_cache` finds the cache file of every training sample
(:func:`~midas_loss.adapters.keys.find_target`) and reads each file's metadata
(:func:`~midas_loss.io.read_metadata`: the zip directory and the small ``meta`` entry; the targets
are not decoded). A run is refused when a training sample has no file, when files were generated
for another number of disparity bins than ``--maxdisp``, or with another preset than ``--preset``,
or by another version of their preset's target algorithm than this package's
(:func:`~midas_loss.io.algorithm.algorithm_problem`), or hold another target than the run's (an
ADL cache of ``midas-loss generate --target adl`` under ``--loss midas``, whose loss would render
ADL's weights normalised: ``--loss adl`` builds ADL's target from each crop's label instead), or
cannot be read. Files without metadata
(the authors' release) cannot be checked; the report says how many there are. The patched
``main.py`` runs it at start-up with ``--loss midas``; ``python -m midas_loss.adapters check
NAME PATH --midas-cache DIR`` runs it alone, on the training samples the repository's own loader
lists (:func:`training_disparities`).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from ..io.algorithm import algorithm_problem
from ..io.cache import CacheFileError, read_metadata
from ..io.filelist import read_filelist
from .keys import AmbiguousTargetError, cache_index, find_target

__all__ = ["ADAPTER_NAMES", "CacheNames", "CacheReport", "check_cache", "training_disparities"]

_SHOWN = 3


def _some(items: Sequence[str]) -> str:
    more = f", ... ({len(items)} in all)" if len(items) > _SHOWN else ""
    return ", ".join(items[:_SHOWN]) + more


@dataclasses.dataclass(frozen=True)
class CacheNames:
    """How a training front end names what :class:`CacheReport`'s messages refer to.

    Attributes:
        cache: The cache folder's setting.
        maxdisp: The number of bins' setting.
        preset: The preset's setting.
        generate: The ``midas-loss generate`` command line that writes the cache (its ``--out``
            is the cache folder).
    """

    cache: str = "--midas-cache"
    maxdisp: str = "--maxdisp"
    preset: str = "--preset"
    generate: str = "midas-loss generate --list LIST --root DATAPATH"


#: The patched repositories' flags (the default).
ADAPTER_NAMES = CacheNames()


@dataclasses.dataclass(frozen=True)
class CacheReport:
    """What :func:`check_cache` found.

    Attributes:
        cache: The cache folder.
        samples: Number of training samples.
        files: Number of cache files in the folder.
        missing: Training samples (their disparity paths) without a cache file.
        unreadable: Messages of the files that cannot be read (or share a sample key).
        bins: Number of disparity bins -> the files generated for it.
        presets: Preset -> the files generated with it.
        no_metadata: Files without metadata (not checked).
        maxdisp: The run's ``--maxdisp``.
        preset: The run's ``--preset``.
        stale: Why files were built by another target algorithm than this package's (see
            :func:`~midas_loss.io.algorithm.algorithm_problem`) -> those files.
        names: How the messages name the settings (the adapters' flags by default).
        targets: The target a file's settings name (``"midas"`` when they name none, as before
            other targets could be cached) -> those files.
        target: The target the run trains on (None: not checked).
    """

    cache: str
    samples: int
    files: int
    missing: tuple[str, ...]
    unreadable: tuple[str, ...]
    bins: dict[int, tuple[str, ...]]
    presets: dict[str, tuple[str, ...]]
    no_metadata: tuple[str, ...]
    maxdisp: int
    preset: str
    stale: dict[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)
    names: CacheNames = ADAPTER_NAMES
    targets: dict[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)
    target: str | None = None

    def problems(self) -> list[str]:
        """One line per reason to refuse the run (empty when the cache fits)."""
        n = self.names
        out: list[str] = []
        if self.missing:
            out.append(
                f"{n.cache}: expected a cache file for every training sample, but "
                f"{len(self.missing)} of {self.samples} have none in {self.cache}, e.g. "
                f"{_some(self.missing)} (generate them: {n.generate} --out {self.cache})"
            )
        if self.unreadable:
            out.append(
                f"{n.cache}: {len(self.unreadable)} cache file(s) of the training samples "
                f"cannot be used: {_some(self.unreadable)}"
            )
        for bins, files in sorted(self.bins.items()):
            if bins != self.maxdisp:
                out.append(
                    f"{n.maxdisp}: expected the {bins} disparity bins the cache was generated "
                    f"for ({len(files)} file(s), e.g. {files[0]}), got {n.maxdisp} {self.maxdisp}"
                )
        for preset, files in sorted(self.presets.items()):
            if preset != self.preset:
                out.append(
                    f"{n.preset}: expected {preset!r}, the preset of the cached targets "
                    f"({len(files)} file(s), e.g. {files[0]}), got {n.preset} {self.preset}"
                )
        for name, files in sorted(self.targets.items()):
            if self.target is not None and name != self.target:
                out.append(
                    f"{n.cache}: expected cached {self.target!r} targets, but {len(files)} file(s) hold "
                    f"{name!r} targets (written by {n.generate} --target {name}, e.g. {_some(files)})"
                )
        for why, files in sorted(self.stale.items()):
            out.append(
                f"{n.cache}: expected targets of this midas-loss's target algorithm, but "
                f"{len(files)} cache file(s) were {why} (e.g. {_some(files)}); regenerate them: "
                f"{n.generate} --out {self.cache} --overwrite"
            )
        return out

    def lines(self) -> list[str]:
        """The summary ``check`` prints: the problems, or what was checked."""
        out = self.problems()
        if not out:
            bins = ", ".join(str(b) for b in sorted(self.bins)) or "-"
            presets = ", ".join(sorted(self.presets)) or "-"
            out.append(
                f"{self.cache}: {self.samples} training samples, all cached "
                f"({self.files} files; bins {bins}, preset {presets}; metadata only, no target decoded)"
            )
        if self.no_metadata:
            out.append(
                f"note: {len(self.no_metadata)} file(s) carry no midas-loss metadata (the "
                f"authors' release?), so their bins and preset were not checked, e.g. "
                f"{_some(self.no_metadata)}"
            )
        return out


def _metadata(path: str) -> tuple[str, dict[str, Any] | CacheFileError | None]:
    try:
        return path, read_metadata(path)
    except CacheFileError as e:
        return path, e


def check_cache(
    cache: str | os.PathLike[str],
    disparities: Sequence[str],
    *,
    root: str = "",
    maxdisp: int,
    preset: str,
    threads: int = 8,
    names: CacheNames = ADAPTER_NAMES,
    target: str | None = None,
) -> CacheReport:
    """Check the metadata of the cache files of a run's training samples (no target decoded).

    Args:
        cache: The cache folder (``--midas-cache``).
        disparities: The disparity path of every training sample, as the loader has them.
        root: Their root (PSMNet's ``--datapath``; the GwcNet/PCWNet lists are relative).
        maxdisp: The run's ``--maxdisp`` (the number of bins the targets must have).
        preset: The run's ``--preset``.
        threads: Threads reading the metadata.
        names: How the report's messages name the settings.
        target: The target the run trains on (``"midas"`` for the adapters' ``--loss midas``);
            files that hold another are refused. None: not checked.

    Returns:
        The :class:`CacheReport`; :meth:`CacheReport.problems` is empty when the cache fits.

    Raises:
        ValueError: ``cache`` is not a folder.
    """
    folder = os.fspath(cache)
    if not os.path.isdir(folder):
        raise ValueError(f"{names.cache}: expected the folder midas-loss generate --out wrote, got {folder!r}")
    index = cache_index(folder, refresh=True)
    missing: list[str] = []
    unreadable: list[str] = []
    files: dict[str, None] = {}
    for d in disparities:
        try:
            files[find_target(folder, d, root)] = None
        except AmbiguousTargetError as e:
            unreadable.append(str(e))
        except CacheFileError:
            missing.append(d)
    bins: dict[int, list[str]] = {}
    presets: dict[str, list[str]] = {}
    stale: dict[str, list[str]] = {}
    targets: dict[str, list[str]] = {}
    bare: list[str] = []
    with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
        for path, meta in pool.map(_metadata, files):
            if isinstance(meta, CacheFileError):
                unreadable.append(str(meta))
            elif meta is None or meta.get("num_bins") is None:
                bare.append(path)
            else:
                bins.setdefault(int(meta["num_bins"]), []).append(path)
                settings = meta.get("settings") or {}
                if settings.get("preset") is not None:  # files of hand-made caches may not say
                    presets.setdefault(str(settings["preset"]), []).append(path)
                if isinstance(settings, dict) and settings:  # no target named: MIDAS's (older files)
                    targets.setdefault(str(settings.get("target", "midas")), []).append(path)
                why = algorithm_problem(meta)
                if why is not None:
                    stale.setdefault(why, []).append(path)
    return CacheReport(
        cache=folder, samples=len(disparities), files=index.count, missing=tuple(missing),
        unreadable=tuple(unreadable), bins={k: tuple(v) for k, v in bins.items()},
        presets={k: tuple(v) for k, v in presets.items()}, no_metadata=tuple(bare),
        maxdisp=int(maxdisp), preset=preset, stale={k: tuple(v) for k, v in stale.items()}, names=names,
        targets={k: tuple(v) for k, v in targets.items()}, target=target,
    )


def training_disparities(
    kind: str, checkout: str, *, datapath: str | None = None, trainlist: str | None = None
) -> tuple[list[str], str]:
    """The training samples' disparity paths as the repository's own training loader lists
    them, and their root.

    Args:
        kind: ``"walk"`` (PSMNet: ``dataloader/listflowfile.py`` of the checkout walks
            ``datapath``) or ``"list"`` (GwcNet, PCWNet: the ``left right disparity`` file list).
        checkout: The upstream checkout.
        datapath: The ``--datapath`` of the training run (needed by ``"walk"``).
        trainlist: The ``--trainlist`` (default ``filenames/sceneflow_train.txt`` of the
            checkout).

    Raises:
        ValueError: A missing argument, folder or file.
    """
    if kind == "walk":
        if not datapath or not os.path.isdir(datapath):
            raise ValueError(f"--datapath: expected the SceneFlow folder PSMNet walks, got {datapath!r}")
        source = os.path.join(checkout, "dataloader", "listflowfile.py")
        if not os.path.isfile(source):
            raise ValueError(f"path: expected a PSMNet checkout with {source}, found no such file")
        spec = importlib.util.spec_from_file_location("_midas_listflowfile", source)
        module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
        spec.loader.exec_module(module)  # type: ignore[union-attr]
        root = os.path.join(datapath, "")  # PSMNet concatenates: the trailing separator matters
        return list(module.dataloader(root)[2]), root
    path = trainlist or os.path.join(checkout, "filenames", "sceneflow_train.txt")
    if not os.path.isfile(path):
        raise ValueError(f"--trainlist: expected the training file list, got {path!r} (no such file)")
    samples = read_filelist(path, require_disparity=True)
    return [str(s.disparity) for s in samples], datapath or ""
