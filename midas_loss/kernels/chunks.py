"""Chunking: the one rule for splitting (B, ., H, .) work into pieces that fit a memory budget.

Every vectorized torch code path (Algorithm 1, clustering, the official preset, rendering, the
fused loss, the DME) processes its volume in pieces of at most ``budget`` elements, where
``per_row`` is the number of work-space elements one image row needs. Pieces are whole-batch
row ranges when one row of every image fits, else row ranges of one image at a time. The
budgets below are the only ones (each depends on how many temporaries per element its caller
keeps); on accelerators they are larger, to launch fewer kernels. The callers read them as
``chunks.NAME`` at call time, so a test may patch them here.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch

from ..core.schedule import device_schedule

__all__ = [
    "CLUSTER_POINTS",
    "DME_CPU_ELEMENTS",
    "DME_DEVICE_ELEMENTS",
    "MODES_ELEMENTS",
    "MODES_MIN_CHUNKS",
    "RENDER_CPU_ELEMENTS",
    "RENDER_DEVICE_ELEMENTS",
    "budget_for",
    "chunk_slices",
    "row_ranges",
    "rows_per_chunk",
]

#: Algorithm 1 (torch code): volume elements (B * D * rows * W) of one row chunk.
MODES_ELEMENTS: int = 1 << 21
#: Algorithm 1 (torch code): at least this many row chunks per volume (caps the work space at
#: about 2.5x the input on small volumes, ~35 bytes per chunk element).
MODES_MIN_CHUNKS: int = 8
#: Clustering (torch code): point-pixels (B * (N + 1) * rows * W) of one row chunk.
CLUSTER_POINTS: int = 1 << 22
#: Rendering and the fused mixture CE on CPU: (B, K, D, rows, W) elements per worker thread.
RENDER_CPU_ELEMENTS: int = 1 << 21
#: Rendering and the fused mixture CE on accelerators: (B, K, D, rows, W) elements.
RENDER_DEVICE_ELEMENTS: int = 1 << 25
#: DME on CPU: volume elements of one chunk (its ~20 passes then run from cache).
DME_CPU_ELEMENTS: int = 1 << 20
#: DME on accelerators: volume elements of one chunk (caps the temporaries' memory).
DME_DEVICE_ELEMENTS: int = 1 << 26


def budget_for(device: torch.device, cpu: int, accelerator: int) -> int:
    """``cpu`` elements on a CPU, ``accelerator`` elsewhere and under ``MIDAS_SCHEDULE=device``
    (:mod:`midas_loss.core.schedule`)."""
    return accelerator if device_schedule(device) else cpu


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
