"""The compiled-kernel plumbing: backend choice, fork and thread safety, thread count."""

from __future__ import annotations

import multiprocessing as mp
import threading

import torch
from _backends import needs_numba

from midas_loss import find_modes
from midas_loss.kernels.runtime import use_numba

pytestmark = needs_numba


def _child(x: torch.Tensor, queue) -> None:  # runs in a forked process
    queue.put(find_modes(x, backend="numba").numpy())  # plain pickling, no shared memory


def test_forked_child_can_run_kernels_after_the_parent() -> None:
    # With GNU OpenMP as numba's threading layer, numba kills a forked child that runs a
    # parallel kernel after the parent did (as DataLoader workers would).
    x = torch.rand(1, 16, 6, 7)
    expected = find_modes(x, backend="numba")
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(x, queue))
    proc.start()
    got = queue.get(timeout=60)
    proc.join(60)
    assert proc.exitcode == 0
    assert torch.equal(torch.from_numpy(got), expected)


def test_concurrent_calls_from_threads_are_serialised_and_correct() -> None:
    xs = [torch.rand(1, 24, 9, 9, generator=torch.Generator().manual_seed(i)) for i in range(4)]
    expected = [find_modes(x, backend="torch") for x in xs]
    results: dict[int, torch.Tensor] = {}

    def work(i: int) -> None:
        for _ in range(5):
            results[i] = find_modes(xs[i], backend="numba")

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, e in enumerate(expected):
        torch.testing.assert_close(results[i], e, rtol=0, atol=1e-6)


def test_thread_count_follows_torch_and_is_restored() -> None:
    import numba

    before = numba.get_num_threads()
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        find_modes(torch.rand(1, 8, 4, 4), backend="numba")
    finally:
        torch.set_num_threads(old)
    assert numba.get_num_threads() == before


def test_auto_choice() -> None:
    f32 = torch.rand(1, 4, 2, 2)
    assert use_numba("auto", f32) and use_numba("auto", f32.double())
    assert not use_numba("auto", f32.half()) and not use_numba("torch", f32)
    assert not use_numba("auto", f32, f32.bfloat16())  # every tensor must fit
    leaf = f32.clone().requires_grad_()
    assert not use_numba("auto", leaf)  # the kernels' outputs carry no gradient
    with torch.no_grad():
        assert use_numba("auto", leaf)
    assert use_numba("numba", leaf)


def test_import_and_command_line_stay_light() -> None:
    """``import midas_loss`` and the command line's parser (every ``midas-loss`` run builds it)
    load none of numba, scipy or matplotlib: each takes seconds to import."""
    import subprocess
    import sys

    code = (
        "import sys, midas_loss, midas_loss.cli; midas_loss.cli.build_parser(); "
        "print(sorted(m for m in ('numba', 'scipy', 'matplotlib') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_typed_list_keeps_order_and_refuses_nothing() -> None:
    import numpy as np
    import pytest

    from midas_loss.kernels.runtime import typed_list

    arrays = [np.full((1, 2, 1, 1), float(i), np.float32) for i in range(3)]
    out = typed_list(arrays)
    assert len(out) == 3 and [float(a[0, 0, 0, 0]) for a in out] == [0.0, 1.0, 2.0]
    with pytest.raises(ValueError, match="arrays: expected at least one array"):
        typed_list([])
