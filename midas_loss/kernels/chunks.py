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
    "CLUSTER_DEVICE_POINTS",
    "CLUSTER_POINTS",
    "DME_CPU_ELEMENTS",
    "DME_DEVICE_ELEMENTS",
    "MODES_DEVICE_ELEMENTS",
    "MODES_ELEMENTS",
    "MODES_MIN_CHUNKS",
    "OFFICIAL_DEVICE_ELEMENTS",
    "RENDER_CPU_ELEMENTS",
    "RENDER_DEVICE_ELEMENTS",
    "budget_for",
    "chunk_slices",
    "row_ranges",
    "rows_per_chunk",
]

#: Algorithm 1 (torch code): volume elements (B * D * rows * W) of one row chunk.
MODES_ELEMENTS: int = 1 << 21
#: Algorithm 1 and the paper target (torch code) on the accelerator's schedule: volume elements
#: (M * B * D * rows * W, every member's rows at once) of one row chunk. About 62 bytes of work
#: space per element at the peak (measured on CPU under MIDAS_SCHEDULE=device), so about 8.3 GB;
#: a 540x960 image of 9 members at D = 192 (0.9 G elements) takes 7 chunks. Lower it (here, at
#: run time) on a device with less free memory; each chunk costs about 320 launches.
MODES_DEVICE_ELEMENTS: int = 1 << 27
#: Algorithm 1 (torch code): at least this many row chunks per volume (caps the work space at
#: about 2.5x the input on small volumes, ~35 bytes per chunk element).
MODES_MIN_CHUNKS: int = 8
#: Clustering (torch code): point-pixels (B * (N + 1) * rows * W) of one row chunk.
CLUSTER_POINTS: int = 1 << 22
#: Clustering (torch code) on the accelerator's schedule: point-pixels of one row chunk (about
#: 100 bytes of work space each at the peak, so about 3.4 GB).
CLUSTER_DEVICE_POINTS: int = 1 << 25
#: The official preset (torch code) on the accelerator's schedule: volume elements
#: (M * B * D * rows * W, every member's rows at once) of one row chunk. About 40 bytes of work
#: space per float32 element at the peak (about 10 GiB); a 540x960 image of 9 members at
#: D = 192 (0.9 G elements) takes 4 chunks (docs/performance.md).
OFFICIAL_DEVICE_ELEMENTS: int = 1 << 28
#: Rendering and the fused mixture CE on CPU: (B, K, D, rows, W) elements per worker thread.
RENDER_CPU_ELEMENTS: int = 1 << 21
#: Rendering and the fused mixture CE on accelerators: (B, K, D, rows, W) elements; for the
#: fused CE the chunk's whole work space, (K + 2) B D rows W elements (1 GiB in float32).
#: 540x960 with D = 192 and K = 4 modes takes 5 chunks at B = 2, 3 at B = 1; 256x512 at B = 2
#: takes 2 (docs/performance.md, "Launches on the device schedule"). Each further chunk costs
#: 34 launches (three heads of logits); lower it at run time on a device with less free memory.
RENDER_DEVICE_ELEMENTS: int = 1 << 28
#: DME on CPU: volume elements of one chunk (its ~20 passes then run from cache).
DME_CPU_ELEMENTS: int = 1 << 20
#: DME on accelerators: volume elements of one chunk (caps the temporaries' memory: about 16
#: bytes per element at the peak, the float64 blur and its padded input, so about 4.3 GB; 3.2 GB
#: for 540x960 at B = 2 and D = 192, which is one chunk). Each further chunk costs about 95
#: launches; lower it at run time on a device with less free memory.
DME_DEVICE_ELEMENTS: int = 1 << 28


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
