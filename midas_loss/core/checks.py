"""Validation of user input, in one place.

Every public function of the package validates its arguments through these helpers, so that
bad input always gets the same kind of message: the argument's name, what was expected and
what was given. Errors are ``TypeError`` for a wrong type or dtype and ``ValueError`` for a
wrong shape or value; nothing here uses ``assert``.

The helpers that inspect tensor *values* (finiteness, signs) synchronise with the device; they
are called once per public call, never inside loops, and can be skipped with ``check_values=False``
where a function offers that. :func:`assert_volume_values` checks a volume without synchronising
(for the accelerator's schedule and ``torch.compile``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

__all__: list[str] = []  # internal API: imported by module path, not re-exported

FLOATING = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def shape_of(t: Tensor) -> str:
    return "(" + ", ".join(str(s) for s in t.shape) + ")"


def check_tensor(name: str, value: Any) -> Tensor:
    """Return ``value`` if it is a tensor, else raise ``TypeError``."""
    if not isinstance(value, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
    return value


def check_floating(name: str, value: Any) -> Tensor:
    """A floating-point tensor (float16, bfloat16, float32 or float64)."""
    t = check_tensor(name, value)
    if t.dtype not in FLOATING:
        raise TypeError(
            f"{name}: expected a floating-point tensor (float16, bfloat16, float32 or float64), "
            f"got dtype {t.dtype}"
        )
    return t


def check_rank(name: str, t: Tensor, rank: int, layout: str) -> Tensor:
    """A tensor of exactly ``rank`` dimensions; ``layout`` names them, e.g. ``"(B, D, H, W)"``."""
    if t.dim() != rank:
        raise ValueError(f"{name}: expected a {rank}-D tensor {layout}, got shape {shape_of(t)}")
    return t


def check_finite(name: str, t: Tensor) -> Tensor:
    """No NaN or infinity anywhere in ``t`` (one device sync)."""
    if t.numel() and not bool(torch.isfinite(t).all()):
        bad = int((~torch.isfinite(t)).sum())
        raise ValueError(f"{name}: expected finite values, got {bad} NaN/inf entries")
    return t


def check_nonnegative_values(name: str, t: Tensor) -> Tensor:
    """No negative entry in ``t`` (one device sync)."""
    if t.numel():
        low = t.min()
        if bool(low < 0):
            raise ValueError(
                f"{name}: expected non-negative probabilities, got minimum {float(low):.6g}"
            )
    return t


def check_volume(name: str, value: Any, *, check_values: bool = True) -> Tensor:
    """A probability volume (B, D, H, W): floating, finite and non-negative, D >= 1."""
    return _check_bins(name, value, check_volume_values if check_values else None)


def _check_bins(name: str, value: Any, values: Callable[[str, Tensor], Any] | None) -> Tensor:
    """A floating (B, D, H, W) tensor with D >= 1 (volumes and logits alike), its values
    checked by ``values(name, t)`` when given."""
    t = check_rank(name, check_floating(name, value), 4, "(B, D, H, W)")
    if t.shape[1] < 1:
        raise ValueError(f"{name}: expected at least one disparity bin (D >= 1), got shape {shape_of(t)}")
    if values is not None:
        values(name, t)
    return t


def check_volume_values(name: str, t: Tensor) -> None:
    """The values of a probability volume: finite and non-negative.

    The compiled kernels test the same rule while they read a volume (``v >= 0`` and
    ``v < inf``, false for NaN) and call this only for a volume that fails, for the message.
    """
    if t.numel():
        # One read of the volume and one device sync: ``aminmax`` propagates NaN, +inf shows in
        # the maximum and -inf or a negative entry in the minimum. Only a volume that fails
        # is read again, for the detailed message.
        low, high = torch.aminmax(t)
        if not bool((low >= 0) & (high < float("inf"))):
            check_finite(name, t)
            check_nonnegative_values(name, t)


def assert_volume_values(name: str, t: Tensor) -> None:
    """:func:`check_volume_values` without a host synchronisation: ``torch._assert_async``.

    Five operations (``aminmax``, the rule, the assertion) and no wait for the device. On a
    CPU tensor (and in eager mode) a failure raises at once, the same ``ValueError`` as
    :func:`check_volume_values` (it then reads the volume again for the message). On CUDA it
    is a device-side assertion carrying the message below, reported at a later
    synchronisation, after which the CUDA context is unusable (the process must restart);
    under ``torch.compile`` the compiled assertion raises with that message.
    """
    if not t.numel():
        return
    low, high = torch.aminmax(t)
    ok = (low >= 0) & (high < float("inf"))
    message = (
        f"{name}: expected finite, non-negative probabilities, got a NaN, an infinite or a "
        "negative entry (checked on the device without a host synchronisation)"
    )
    if t.device.type != "cpu" or torch.compiler.is_compiling():
        torch._assert_async(ok, message)
        return
    try:
        torch._assert_async(ok, message)
        return
    except RuntimeError:
        pass
    check_volume_values(name, t)  # raises, with the detailed message
    raise ValueError(message)


def check_member_values(name: str, members: Sequence[Tensor]) -> None:
    """:func:`check_volume_values` of every member, named ``name[i]``, with one device sync for
    all of them (members on one device); only where one fails are they checked one by one."""
    flags = []
    for m in members:
        if m.numel():
            low, high = torch.aminmax(m)
            flags.append((low >= 0) & (high < float("inf")))
    if flags and not bool(torch.stack(flags).all()):
        for i, m in enumerate(members):
            check_volume_values(f"{name}[{i}]", m)


def check_logits(name: str, value: Any, *, check_values: bool = False) -> Tensor:
    """A logit volume (B, D, H, W): floating; finite when ``check_values``."""
    return _check_bins(name, value, check_finite if check_values else None)


def check_params(name: str, value: Any) -> Tensor:
    """Mode parameters (B, K, 3, H, W), channels (w, mu, b), floating."""
    t = check_rank(name, check_floating(name, value), 5, "(B, K, 3, H, W)")
    if t.shape[2] != 3:
        raise ValueError(
            f"{name}: expected 3 channels (w, mu, b) in dim 2 of (B, K, 3, H, W), got shape {shape_of(t)}"
        )
    return t


def check_disparity(name: str, value: Any, batch: int, height: int, width: int) -> Tensor:
    """A disparity map (B, H, W) matching the given sizes; any floating dtype; NaN/inf allowed
    (they mark invalid pixels)."""
    t = check_rank(name, check_floating(name, value), 3, "(B, H, W)")
    expected = (batch, height, width)
    if tuple(t.shape) != expected:
        raise ValueError(
            f"{name}: expected shape (B, H, W) = {expected}, got {shape_of(t)}"
        )
    return t


def check_mask(name: str, value: Any, batch: int, height: int, width: int) -> Tensor:
    """A boolean mask (B, H, W) matching the given sizes."""
    t = check_tensor(name, value)
    if t.dtype != torch.bool:
        raise TypeError(f"{name}: expected a torch.bool tensor, got dtype {t.dtype}")
    expected = (batch, height, width)
    if tuple(t.shape) != expected:
        raise ValueError(f"{name}: expected shape (B, H, W) = {expected}, got {shape_of(t)}")
    return t


def check_same_device(names: Sequence[str], tensors: Sequence[Tensor]) -> None:
    """All tensors on one device."""
    devices = {t.device for t in tensors}
    if len(devices) > 1:
        listing = ", ".join(f"{n} on {t.device}" for n, t in zip(names, tensors, strict=True))
        raise ValueError(f"expected all tensors on one device, got {listing}")


def check_number(
    name: str,
    value: Any,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    strict_min: bool = False,
    integer: bool = False,
) -> float:
    """A real (or integer) Python number within bounds; returns it."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        kind = "an integer" if integer else "a real number"
        raise TypeError(f"{name}: expected {kind}, got {type(value).__name__} {value!r}")
    if integer and not isinstance(value, int):
        raise TypeError(f"{name}: expected an integer, got {type(value).__name__} {value!r}")
    if value != value or value in (float("inf"), float("-inf")):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    if minimum is not None:
        if strict_min and not value > minimum:
            raise ValueError(f"{name}: expected a value > {minimum}, got {value!r}")
        if not strict_min and not value >= minimum:
            raise ValueError(f"{name}: expected a value >= {minimum}, got {value!r}")
    if maximum is not None and not value <= maximum:
        raise ValueError(f"{name}: expected a value <= {maximum}, got {value!r}")
    return value


def check_bool(name: str, value: Any) -> bool:
    """``True`` or ``False`` (not a number or a string that reads like one)."""
    if not isinstance(value, bool):
        raise TypeError(f"{name}: expected True or False, got {type(value).__name__} {value!r}")
    return value


def check_optional_int(name: str, value: Any, *, minimum: int = 1) -> int | None:
    """``None`` or an integer >= ``minimum``."""
    if value is None:
        return None
    return int(check_number(name, value, minimum=minimum, integer=True))


def check_choice(name: str, value: Any, choices: Sequence[str]) -> str:
    """One of the given strings."""
    if value not in choices:
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


def check_length(name: str, seq: Sequence[Any], expected: int, what: str) -> None:
    """A sequence of exactly ``expected`` items (never truncated like ``zip``)."""
    if len(seq) != expected:
        raise ValueError(f"{name}: expected {expected} entries (one per {what}), got {len(seq)}")


def check_members(name: str, value: Any, *, check_values: bool = True) -> list[Tensor]:
    """Ensemble member volumes: a non-empty sequence of (B, D, H, W) tensors of one shape, or one
    (M, B, D, H, W) tensor. Returns the list of M volumes."""
    if isinstance(value, Tensor):
        if value.dim() == 4:
            raise ValueError(
                f"{name}: expected a sequence of M volumes (B, D, H, W) or one (M, B, D, H, W) "
                f"tensor, got a single 4-D tensor of shape {shape_of(value)}; wrap it in a list"
            )
        check_rank(name, check_floating(name, value), 5, "(M, B, D, H, W)")
        members = list(value.unbind(0))
    elif isinstance(value, Sequence) and not isinstance(value, (str, bytes)):
        members = list(value)
    else:
        raise TypeError(
            f"{name}: expected a sequence of tensors or a (M, B, D, H, W) tensor, "
            f"got {type(value).__name__}"
        )
    if not members:
        raise ValueError(f"{name}: expected at least one ensemble member, got none")
    for i, m in enumerate(members):
        check_volume(f"{name}[{i}]", m, check_values=False)
    first = members[0]
    for i, m in enumerate(members[1:], start=1):
        if m.shape != first.shape:
            raise ValueError(
                f"{name}[{i}]: expected the shape of {name}[0], (B, D, H, W) = {shape_of(first)}, "
                f"got {shape_of(m)}"
            )
        if m.device != first.device:
            raise ValueError(f"{name}[{i}]: expected device {first.device}, got {m.device}")
    if check_values:
        check_member_values(name, members)
    return members


def check_image_pair(left: Any, right: Any, *, channels: int = 3) -> tuple[Tensor, Tensor]:
    """A stereo pair of image batches (B, C, H, W): floating, ``channels`` channels, equal
    shapes, dtypes and devices."""
    layout = f"(B, {channels}, H, W)"
    lt = check_rank("left", check_floating("left", left), 4, layout)
    rt = check_rank("right", check_floating("right", right), 4, layout)
    if lt.shape[1] != channels:
        raise ValueError(f"left: expected {channels} channels {layout}, got shape {shape_of(lt)}")
    if rt.shape != lt.shape:
        raise ValueError(f"right: expected the shape of left, {shape_of(lt)}, got {shape_of(rt)}")
    if rt.dtype != lt.dtype:
        raise TypeError(f"right: expected the dtype of left, {lt.dtype}, got {rt.dtype}")
    check_same_device(("left", "right"), (lt, rt))
    return lt, rt


def check_sample_sizes(left: Tensor, right: Tensor, disparity: Tensor) -> None:
    """One sample's images (C, H, W) and disparity (H, W) agree in size (ValueError naming the
    one that does not)."""
    if tuple(right.shape) != tuple(left.shape):
        raise ValueError(f"right: expected the shape of left, {tuple(left.shape)}, got {tuple(right.shape)}")
    if tuple(disparity.shape) != tuple(left.shape[1:]):
        raise ValueError(
            f"disparity: expected the images' size (H, W) = {tuple(left.shape[1:])}, got {tuple(disparity.shape)}"
        )


# ----------------------------------------------------------------- losses' inputs


def check_predictions(pred: Any, from_logits: bool, num_bins: int | None) -> list[Tensor]:
    """``pred`` as a non-empty list of volumes of one shape and device.

    Shape:
        - pred: (B, D, H, W) or a sequence of them
        - output: a list of (B, D, H, W)
    """
    if isinstance(pred, Tensor):
        items, names = [pred], ["pred"]
    elif isinstance(pred, Sequence) and not isinstance(pred, (str, bytes)):
        items = list(pred)
        names = [f"pred[{i}]" for i in range(len(items))]
        if not items:
            raise ValueError(
                "pred: expected a volume (B, D, H, W) or a non-empty sequence of them, got an empty sequence"
            )
    else:
        raise TypeError(
            f"pred: expected a torch.Tensor (B, D, H, W) or a sequence of them, got {type(pred).__name__}"
        )
    check = check_logits if from_logits else check_volume
    for name, p in zip(names, items, strict=True):
        check(name, p, check_values=False)
    first = items[0]
    if num_bins is not None and first.shape[1] != num_bins:
        raise ValueError(
            f"{names[0]}: expected D = num_bins = {num_bins} bins in dim 1 of (B, D, H, W), "
            f"got shape {shape_of(first)}"
        )
    for name, p in zip(names[1:], items[1:], strict=True):
        if p.shape != first.shape:
            raise ValueError(
                f"{name}: expected the shape of {names[0]}, (B, D, H, W) = {shape_of(first)}, got {shape_of(p)}"
            )
    check_same_device(names, items)
    return items


def check_weights(weights: Any, n: int) -> list[float]:
    """One deep-supervision weight per prediction (``None``: all 1)."""
    if weights is None:
        return [1.0] * n
    if isinstance(weights, (str, bytes)) or not isinstance(weights, Sequence):
        raise TypeError(
            f"weights: expected a sequence of numbers (one per prediction), got {type(weights).__name__}"
        )
    check_length("weights", weights, n, "prediction in pred")
    return [float(check_number(f"weights[{i}]", x)) for i, x in enumerate(weights)]


def check_target(target: Any, pred_shape: tuple[int, int, int, int]) -> Tensor:
    """Mode parameters or a dense target distribution matching the predictions' shape.

    Shape:
        - target: (B, K, 3, H, W) or (B, D, H, W)
        - pred_shape: (B, D, H, W)
    """
    b_, d, h, w = pred_shape
    target = check_floating("target", check_tensor("target", target))
    if target.dim() not in (4, 5):
        raise ValueError(
            "target: expected mode parameters (B, K, 3, H, W) or a dense distribution "
            f"(B, D, H, W), got shape {shape_of(target)}"
        )
    if target.dim() == 5:
        check_params("target", target)
        if (target.shape[0], target.shape[3], target.shape[4]) != (b_, h, w):
            raise ValueError(
                f"target: expected mode parameters (B, K, 3, H, W) with (B, H, W) = {(b_, h, w)} "
                f"as in pred, got shape {shape_of(target)}"
            )
    elif tuple(target.shape) != (b_, d, h, w):
        raise ValueError(
            f"target: expected a dense distribution of the shape of pred, (B, D, H, W) = "
            f"{(b_, d, h, w)}, got shape {shape_of(target)}"
        )
    return target
