"""Chunking: the one rule for splitting (B, ., H, .) work into pieces that fit a memory budget.

Every vectorized torch code path (Algorithm 1, clustering, the official preset, rendering, the
fused loss, the DME) processes its volume in pieces of at most ``budget`` elements, where
``per_row`` is the number of work-space elements one image row needs. Pieces are whole-batch
row ranges when one row of every image fits, else row ranges of one image at a time. The
budgets themselves are each caller's (they depend on how many temporaries per element it
keeps); on accelerators they are larger, to launch fewer kernels.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch

__all__ = ["budget_for", "chunk_slices", "row_ranges", "rows_per_chunk"]


def budget_for(device: torch.device, cpu: int, accelerator: int) -> int:
    """``cpu`` elements on a CPU, ``accelerator`` elsewhere."""
    return cpu if device.type == "cpu" else accelerator


def rows_per_chunk(per_row: int, budget: int, height: int) -> int:
    """Rows per piece so that ``rows * per_row <= budget`` (at least 1, at most ``height``)."""
    return max(1, min(max(height, 1), budget // max(1, per_row)))


def row_ranges(height: int, rows: int) -> list[tuple[int, int]]:
    """``[(r0, r1), ...]`` covering ``0 .. height`` in steps of ``rows``."""
    return [(r0, min(height, r0 + rows)) for r0 in range(0, height, rows)]


def chunk_slices(batch: int, height: int, per_row: int, budget: int) -> Iterator[tuple[slice, slice]]:
    """(batch, row) slices covering a (B, ., H, .) volume, each of about ``budget`` elements.

    The whole volume when it fits; else whole-batch row ranges when ``batch * per_row`` fits;
    else row ranges of one image at a time (at least one row each).
    """
    if batch * height * per_row <= budget:
        yield slice(None), slice(None)
    elif batch * per_row <= budget:
        for r0, r1 in row_ranges(height, rows_per_chunk(batch * per_row, budget, height)):
            yield slice(None), slice(r0, r1)
    else:
        rows = rows_per_chunk(per_row, budget, height)
        for image in range(batch):
            for r0, r1 in row_ranges(height, rows):
                yield slice(image, image + 1), slice(r0, r1)
