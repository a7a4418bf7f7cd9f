"""Sharding a job over ``torchrun`` processes (internal API of :mod:`midas_loss.offline`).

With ``WORLD_SIZE`` > 1 the process group is initialised (gloo) unless it already is; sample
``i`` of a list belongs to rank ``i % WORLD_SIZE``.
"""

from __future__ import annotations

import os
from typing import Any

__all__ = ["Shards"]


class Shards:
    """This process's place among the ``torchrun`` ranks (one rank without ``torchrun``).

    Attributes:
        world: Number of processes.
        rank: This process's rank.
        local_rank: Its rank on this machine (the GPU it uses).
    """

    def __init__(self) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self._owned = False
        if self.world > 1:
            import torch.distributed as dist

            if not dist.is_initialized():
                dist.init_process_group(backend="gloo")
                self._owned = True
            self.world = dist.get_world_size()
            self.rank = dist.get_rank()

    def mine(self, total: int) -> list[int]:
        """The indices of ``range(total)`` this rank handles."""
        return list(range(self.rank, total, self.world))

    def gather(self, obj: Any) -> list[Any]:
        """``obj`` of every rank, in rank order (a picklable object)."""
        if self.world == 1:
            return [obj]
        import torch.distributed as dist

        out: list[Any] = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def close(self) -> None:
        """Destroy the process group if this object created it."""
        if self._owned:
            import torch.distributed as dist

            dist.destroy_process_group()
