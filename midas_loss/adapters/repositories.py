"""The upstream repositories the adapters support: one table of constants, one implementation.

Each :class:`Repository` entry holds everything that differs between PSMNet, GwcNet and PCWNet
(pinned commit, model module, regression, checkout variable, head layout, network classes,
checkpoint key, padding multiple, CPU quirks, the flags the patch adds); its methods are the
glue a patched training script and ``midas-loss generate --ensemble`` call. The modules
:mod:`~midas_loss.adapters.psmnet`, :mod:`~midas_loss.adapters.gwcnet` and
:mod:`~midas_loss.adapters.pcwnet` bind one entry each (the names the patches import).
"""

from __future__ import annotations

import dataclasses
import os
import types
from collections.abc import Callable, Sequence
from typing import Any, Literal

from torch import nn

from .baselines import ONLINE_LOSSES, loss_target
from .cachecheck import CacheReport
from .capture import VolumeCapture, capture_volumes
from .compat import Undo, no_cuda, warp_with
from .heads import GWCNET_LAYOUT, PCWNET_LAYOUT, PSMNET_LAYOUT, HeadLayout
from .member import MemberCompat, UpstreamMember
from .online import build_online, online_options
from .startup import ErrorHandler, argument_problems, check_run_cache, report_error
from .training import TrainingAdapter
from .upstream import import_upstream, load_weights, resolve_module, upstream_path

__all__ = ["REPOSITORIES", "Repository"]

_COMMON_FLAGS = (
    "--loss {smoothl1,midas,laplacian,adl,distill}  training loss (default smoothl1 = upstream, unchanged)",
    "--midas-cache DIR                  cached targets of `midas-loss generate --root DATAPATH --out DIR`",
    "--midas-online ENSEMBLE_SPEC       build the targets in the training step (file.py:fn, as generate --ensemble)",
    "--distill-method {kd,average,entropy,confidence}  --loss distill: how the members' distributions are fused",
    "--midas-online-margin PX           the members' window around each crop (default 16)",
    "--midas-online-precision {fp32,bf16,fp16}  the members' autocast (default fp32)",
    "--midas-online-target-batch N      samples per target call (default: the batch)",
    "--preset {paper,official}          valid-pixel rule of --loss midas (default paper); must match the cache",
    "--midas-logits                     use the captured logits (log_softmax) in the loss",
    "--estimator {soft_argmin,dme}      disparity estimator at evaluation (default soft_argmin)",
    "--cpu                              opt-in CPU compatibility (no .cuda())",
)


@dataclasses.dataclass(frozen=True)
class Repository:
    """An upstream repository: its constants and its glue.

    Attributes:
        name: Short name (``"psmnet"``), the folder of its patches under ``adapters/``.
        title: Display name (``"PSMNet"``).
        github: ``owner/name`` on GitHub.
        commit: The pinned commit the patches apply to.
        flags: Help lines of the ``main.py`` flags the patch adds.
        module: The model module whose namespace holds the regression.
        regression: The regression's name in :attr:`module`.
        kind: ``"class"`` (built inline, called on the volume) or ``"function"``.
        env: Environment variable naming a checkout (default ``repo=`` of :meth:`member`).
        layout: The supervised heads.
        networks: ``member(model=...)`` names -> network class in :attr:`module`.
        default_network: The default ``model=``.
        checkpoint_key: Entry of the upstream checkpoint holding the weights.
        multiple: Members pad their input to a multiple of this.
        member_compat: When a member runs under :meth:`cpu_compat` (see
            :data:`~midas_loss.adapters.member.MEMBER_COMPAT`).
        rebinds_warp: :meth:`cpu_compat` also rebinds ``warp`` in :attr:`module` (PCWNet).
        samples: How the training loader lists its samples: ``"walk"`` (PSMNet walks the
            ``--datapath`` folders) or ``"list"`` (a ``--trainlist`` file).
        unsupported_models: ``(--model value, reason)`` of networks the adapter refuses.
        cache_datasets: ``--dataset`` values whose loader reads the cache or gives the online
            target its inputs (empty: no flag).
        save_flag: Flag of the checkpoint folder upstream writes to without creating it.
    """

    name: str
    title: str
    github: str
    commit: str
    flags: tuple[str, ...]
    module: str
    regression: str
    kind: Literal["class", "function"]
    env: str
    layout: HeadLayout
    networks: tuple[tuple[str, str], ...]
    default_network: str
    checkpoint_key: str = "model"
    multiple: int = 16
    member_compat: MemberCompat = "never"
    rebinds_warp: bool = False
    samples: Literal["walk", "list"] = "list"
    unsupported_models: tuple[tuple[str, str], ...] = ()
    cache_datasets: tuple[str, ...] = ()
    save_flag: str | None = None

    def exports(self) -> tuple[Any, ...]:
        """What a per-repository module binds: ``(commit, layout, module, regression, capture,
        cpu_compat, setup, member, check_args, check_cache)`` (the names ``PINNED_COMMIT``,
        ``LAYOUT``, ``MODULE``, ``REGRESSION``, ``capture``, ``cpu_compat``, ``setup``,
        ``member``, ``check_args``, ``check_cache``)."""
        return (
            self.commit, self.layout, self.module, self.regression, self.capture,
            self.cpu_compat, self.setup, self.member, self.check_args, self.check_cache,
        )

    def check_args(self, args: Any, error: ErrorHandler | None = None) -> None:
        """Refuse, right after parsing, the flag combinations of a patched ``main.py`` that
        cannot do what they say (:func:`~midas_loss.adapters.startup.argument_problems`), then
        resolve ``args.preset`` (None when not given) to ``"paper"``.

        Args:
            args: The parsed arguments.
            error: Receives the message (``parser.error``, which exits); None raises.

        Raises:
            ValueError: A refused combination (when ``error`` is None or returns).
        """
        problems = argument_problems(
            args, title=self.title, unsupported_models=self.unsupported_models,
            cache_datasets=self.cache_datasets, save_flag=self.save_flag,
        )
        if problems:
            report_error("\n  ".join(problems), error)
        args.preset = args.preset or "paper"

    def check_cache(
        self,
        args: Any,
        disparities: Sequence[str],
        *,
        root: str = "",
        error: ErrorHandler | None = None,
        echo: Callable[[str], object] = print,
    ) -> CacheReport | None:
        """Refuse, before the first step, a ``--midas-cache`` that does not fit the run
        (:func:`~midas_loss.adapters.startup.check_run_cache`); None without a cache."""
        return check_run_cache(args, disparities, root=root, error=error, echo=echo)

    def resolve(self, module: types.ModuleType | None = None) -> types.ModuleType:
        """``module``, or the imported :attr:`module` of the training script."""
        return resolve_module(module, self.module, self.title)

    def capture(
        self,
        model: nn.Module,
        *,
        module: types.ModuleType | None = None,
        when: str = "grad",
        logits: bool = False,
    ) -> VolumeCapture:
        """Record the volumes of ``model``'s forward in regression call order
        (:func:`~midas_loss.adapters.heads.pair_volumes` with :attr:`layout` puts them in
        returned order)."""
        return capture_volumes(
            model, self.resolve(module), self.regression, kind=self.kind,  # type: ignore[arg-type]
            when=when, logits=logits,  # type: ignore[arg-type]
        )

    def cpu_compat(
        self, *, module: types.ModuleType | None = None, align_corners: bool = False
    ) -> Undo:
        """Opt-in: run the upstream code on the CPU. ``.cuda()`` becomes a no-op process-wide;
        PCWNet's ``warp`` in :attr:`module` is rebound to a device-agnostic
        :func:`~midas_loss.adapters.compat.warp` with ``align_corners``. Returns the handle whose
        ``undo()`` restores everything (``module`` and ``align_corners`` matter only to PCWNet).
        """
        undo = no_cuda()
        if self.rebinds_warp:
            undo.set(self.resolve(module), "warp", warp_with(align_corners))
        return undo

    def setup(
        self,
        model: nn.Module,
        args: Any,
        *,
        module: types.ModuleType | None = None,
        error: ErrorHandler | None = None,
    ) -> TrainingAdapter:
        """The :class:`~midas_loss.adapters.training.TrainingAdapter` of a patched ``main.py``
        from its parsed ``args`` (``loss``, ``estimator``, ``preset``, ``midas_logits``; for a
        layout with residual outputs, ``midas_no_finetune`` drops their smooth-L1 terms; with
        ``midas_online``, the ensemble spec, the members are loaded here and build the targets
        in the training step, :func:`~midas_loss.adapters.online.build_online` with
        ``maxdisp``; the target of ``--loss adl`` and ``--loss distill --distill-method`` is
        :func:`~midas_loss.adapters.baselines.loss_target`'s).

        Raises:
            ValueError: An ensemble spec that does not resolve to members, or ``--loss distill``
                without members or a method (handed to ``error`` first, e.g. ``parser.error``).
        """
        layout = self.layout
        drop = bool(layout.residual) and bool(getattr(args, "midas_no_finetune", False))
        preset = getattr(args, "preset", None) or "paper"
        spec = getattr(args, "midas_online", None) if args.loss in ONLINE_LOSSES else None
        if args.loss == "distill" and not spec:
            report_error("--loss distill: expected --midas-online ENSEMBLE_SPEC (the members build "
                         "the dense targets in the training step), got no --midas-online", error)
        try:
            target = loss_target(args)
        except ValueError as e:
            report_error(str(e), error)
        online = None
        if spec:
            try:
                options = online_options(args)
            except ValueError as e:
                report_error(str(e), error)
            try:
                online = build_online(spec, maxdisp=int(args.maxdisp), target=target, **options)
            except (ValueError, TypeError) as e:
                report_error(f"--midas-online: {e}", error)
        return TrainingAdapter(
            model, layout, self.resolve(module), self.regression, self.kind,
            loss=args.loss, estimator=args.estimator, preset=preset,
            from_logits=getattr(args, "midas_logits", False), residual=not drop, online=online,
            label_target=target if args.loss == "adl" else None,
        )

    def member(
        self,
        checkpoint: str | os.PathLike[str] | None,
        *,
        repo: str | os.PathLike[str] | None = None,
        maxdisp: int = 192,
        model: str | None = None,
        align_corners: bool = True,
    ) -> UpstreamMember:
        """A pretrained network as an ensemble member for ``midas-loss generate``.

        Args:
            checkpoint: Upstream checkpoint, as the upstream and the patched training scripts
                save it (weights under :attr:`checkpoint_key` or another of
                :data:`~midas_loss.adapters.upstream.CHECKPOINT_KEYS`, or a state dict itself),
                loaded on the CPU with ``torch.load(..., weights_only=True)`` and ``module.``
                prefixes stripped; None keeps the random initialisation.
            repo: The checkout (default: the environment variable :attr:`env`).
            maxdisp: D of the checkpoint (192 for the released ones).
            model: One of :attr:`networks` (None: :attr:`default_network`).
            align_corners: PCWNet: ``grid_sample`` corner alignment inside ``warp`` (True
                restores the pre-1.3 behaviour the released checkpoints were trained with).

        Returns:
            A module mapping ImageNet-normalised (left, right) to the final probability volume
            (B, maxdisp, H, W).

        Raises:
            ValueError: Unknown ``model``, no checkout, or a checkpoint that cannot be loaded
                safely, holds no state dict or does not fit the network (see
                :func:`~midas_loss.adapters.upstream.load_weights`).
        """
        names = dict(self.networks)
        model = self.default_network if model is None else model
        if model not in names:
            raise ValueError(f"model: expected one of {', '.join(map(repr, names))}, got {model!r}")
        module = import_upstream(upstream_path(repo, self.env))[self.module]
        net = getattr(module, names[model])(maxdisp)
        if checkpoint is not None:
            load_weights(net, checkpoint, self.checkpoint_key, self.title)
        align = bool(align_corners)
        return UpstreamMember(
            net, module, self.regression, self.kind, multiple=self.multiple,
            compat=lambda: self.cpu_compat(module=module, align_corners=align),
            when=self.member_compat,
        )


_PSMNET_BASIC = (
    "the adapter captures the stacked-hourglass network (models/stackhourglass.py) only; "
    "models/basic.py has one head, and at the pinned commit its forward does not run on "
    "Python 3 (it sizes the cost volume with maxdisp/4, a float); use --model stackhourglass"
)

REPOSITORIES: dict[str, Repository] = {
    # The regression is a class built inline, imported into models/stackhourglass.py from
    # models/submodule.py (its constructor calls .cuda(), so members run on the input's device).
    # models/__init__.py re-exports the class PSMNet under the module's name, so the module is
    # taken from sys.modules.
    "psmnet": Repository(
        "psmnet", "PSMNet", "JiaRenChang/PSMNet", "87ac9093afbf6545c093bd9d26c5ffd66e49a7b8",
        (*_COMMON_FLAGS,
         "--batch-size N                     training batch (default 12, what upstream hard-codes)"),
        module="models.stackhourglass", regression="disparityregression",
        kind="class", env="MIDAS_PSMNET", layout=PSMNET_LAYOUT,
        networks=(("psmnet", "PSMNet"),), default_network="psmnet",
        checkpoint_key="state_dict", multiple=16, member_compat="cpu", samples="walk",
        unsupported_models=(("basic", _PSMNET_BASIC),), save_flag="savemodel",
    ),
    # Device-agnostic model files; only main.py calls .cuda().
    "gwcnet": Repository(
        "gwcnet", "GwcNet", "xy-guo/GwcNet", "0987074f48b098c6e975a58ca5aacf233b0fb0eb",
        _COMMON_FLAGS, module="models.gwcnet", regression="disparity_regression",
        kind="function", env="MIDAS_GWCNET", layout=GWCNET_LAYOUT,
        networks=(("gwcnet-g", "GwcNet_G"), ("gwcnet-gc", "GwcNet_GC")),
        default_network="gwcnet-gc", multiple=16, cache_datasets=("sceneflow",),
    ),
    # warp builds its grid with x.get_device() (-1 on the CPU): members always run with the
    # device-agnostic warp.
    "pcwnet": Repository(
        "pcwnet", "PCWNet", "gallenszl/PCWNet", "b404b4e3e5e850781ee78c7733881b3b06cffecc",
        (*_COMMON_FLAGS,
         "--midas-no-finetune                drop the smooth-L1 term of disp_finetune (weight 1.3)"),
        module="models.pwcnet", regression="disparity_regression", kind="function",
        env="MIDAS_PCWNET",
        layout=PCWNET_LAYOUT, networks=(("gwcnet-g", "PWCNet_G"), ("gwcnet-gc", "PWCNet_GC")),
        default_network="gwcnet-gc", multiple=32, member_compat="always", rebinds_warp=True,
        cache_datasets=("sceneflow",),
    ),
}
