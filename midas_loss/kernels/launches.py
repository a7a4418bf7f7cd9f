"""Counting ATen operations: what an accelerator would launch (internal API, a diagnostic).

On a GPU in eager mode, each ATen operation is one or more kernel launches costing 5-10 µs of
host time whatever the tensor sizes, so the vectorized torch code is bound by the number of
operations it dispatches. :class:`OpCounter` counts them on any device; run the code under
``MIDAS_SCHEDULE=device`` (:mod:`midas_loss.core.schedule`) on a CPU to count what a GPU would
launch, on one thread so that nothing runs on worker threads outside the counter's view.

Host synchronisations are counted apart: ``aten._local_scalar_dense`` (``.item()``, ``int()``,
``bool()`` of a tensor) and the operations whose output shape depends on the data
(:data:`SYNC_OPS`), which must copy a value to the host before they can allocate.

Example:
    >>> with OpCounter() as ops:
    ...     _ = torch.ones(3).add(1).sum()
    >>> ops.total, ops.syncs
    (3, 0)
"""

from __future__ import annotations

from collections import Counter
from typing import Any

from torch.utils._python_dispatch import TorchDispatchMode

__all__ = ["SYNC_OPS", "OpCounter"]

#: Operations that wait for the device: a value to the host, or an output shape read from data.
SYNC_OPS: frozenset[str] = frozenset(
    {
        "_local_scalar_dense",
        "item",  # dispatched as itself (not as _local_scalar_dense) under torch.inference_mode()
        "nonzero",
        "masked_select",
        "unique",
        "_unique",
        "_unique2",
        "unique_dim",
        "unique_consecutive",
        "unique_dim_consecutive",
        "nonzero_static",
        "repeat_interleave",
        "is_nonzero",
        "equal",
    }
)


class OpCounter(TorchDispatchMode):
    """Counts the ATen operations dispatched inside its ``with`` block, on this thread.

    Attributes:
        by_name: operations by ATen name (``"add.Tensor"``, ...).
        total: all operations.
        syncs: host synchronisations (``by_name`` entries whose base name is in
            :data:`SYNC_OPS`).
    """

    def __init__(self) -> None:
        super().__init__()
        self.by_name: Counter[str] = Counter()

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        self.by_name[str(func.overloadpacket.__name__) + "." + func._overloadname] += 1
        return func(*args, **(kwargs or {}))

    @property
    def total(self) -> int:
        return sum(self.by_name.values())

    @property
    def sync_ops(self) -> dict[str, int]:
        """The synchronising operations seen, with their counts."""
        return {k: v for k, v in self.by_name.items() if k.split(".")[0] in SYNC_OPS}

    @property
    def syncs(self) -> int:
        return sum(self.sync_ops.values())

    def top(self, n: int = 10) -> list[tuple[str, int]]:
        """The ``n`` most frequent operations."""
        return self.by_name.most_common(n)
