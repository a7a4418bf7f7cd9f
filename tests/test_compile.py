"""``torch.compile(fullgraph=True)`` of the loss and the DME (inductor, on the CPU).

Under compilation the loss takes a path of plain differentiable operations
(:func:`midas_loss.kernels.mixture_ce.graph_ce`) instead of its hand-written autograd Function,
and the DME checks its values with ``torch._assert_async``; both must give the eager values.

One small compile each. Inductor's scalar C++ kernels (``cpp.vec_isa_ok=False``) and one compile
thread keep them to a few seconds on a 2-core machine (probing the vector ISAs and starting the
compile workers take about 25 s there); vectorization changes nothing that is tested.
"""

from __future__ import annotations

import importlib
import os
import shutil

import pytest
import torch

from midas_loss import DME, PSMNET_WEIGHTS, MixtureLaplacianCE

_COMPILERS = (os.environ.get("CXX", "g++"), "g++", "c++", "clang++", "cl")
pytestmark = [
    pytest.mark.skipif(
        not any(shutil.which(cc) for cc in _COMPILERS),
        reason="torch.compile (inductor) needs a C++ compiler",
    ),
    pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning"),
    pytest.mark.filterwarnings("ignore:The distutils package is deprecated:DeprecationWarning"),
    pytest.mark.filterwarnings("ignore:Reliance on distutils from stdlib is deprecated:UserWarning"),
]


def _import_setuptools(monkeypatch: pytest.MonkeyPatch) -> None:
    """Import setuptools, which inductor's C++ builder imports lazily (torch.utils.cpp_extension).

    On Python < 3.12, setuptools' distutils shim turns itself off for the rest of a process once
    anything has looked up "pip" (test_wheel.py's ``importlib.util.find_spec``); importing
    setuptools then fails ("AssertionError: .../distutils/core.py"). Only in that case, setuptools
    is imported on the standard library's distutils instead."""
    try:
        importlib.import_module("torch.utils.cpp_extension")
    except AssertionError:
        monkeypatch.setenv("SETUPTOOLS_USE_DISTUTILS", "stdlib")
        importlib.import_module("torch.utils.cpp_extension")


@pytest.fixture(autouse=True)
def _inductor_settings(monkeypatch: pytest.MonkeyPatch):
    import torch._dynamo
    import torch._inductor.config as inductor

    _import_setuptools(monkeypatch)
    torch._dynamo.reset()
    with inductor.patch({"cpp.vec_isa_ok": False, "compile_threads": 1}):
        yield
    torch._dynamo.reset()


def test_mixture_laplacian_ce_compiles_fullgraph_and_matches_eager() -> None:
    b, d, h, w, k = 2, 16, 3, 5, 3
    params = torch.stack(
        [torch.rand(b, k, h, w), torch.rand(b, k, h, w) * (d + 2) - 1, torch.rand(b, k, h, w) + 0.2], 2
    )
    params[0, 1, 0, 1, 2] = float("nan")  # an inactive slot
    disp = torch.rand(b, h, w) * d
    disp[1, 0, 0] = float("nan")  # an invalid pixel
    preds = [(torch.randn(b, d, h, w) * 3).requires_grad_() for _ in PSMNET_WEIGHTS]
    loss_fn = MixtureLaplacianCE(d, weights=PSMNET_WEIGHTS, from_logits=True)
    compiled = torch.compile(loss_fn, fullgraph=True)
    got = compiled(preds, params, disp)
    got_grads = torch.autograd.grad(got, preds)
    want = loss_fn(preds, params, disp)
    want_grads = torch.autograd.grad(want, preds)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    for g, r in zip(got_grads, want_grads, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-5, atol=1e-7)
        assert g[1, :, 0, 0].abs().max() == 0  # no gradient on the invalid pixel


def test_dme_compiles_fullgraph_and_matches_eager() -> None:
    prob = torch.softmax(torch.randn(2, 24, 4, 6) * 3, 1)
    prob[0, :, 0, 0] = 0  # a pixel without mass
    compiled = torch.compile(DME(), fullgraph=True)
    torch.testing.assert_close(compiled(prob), DME()(prob), rtol=0, atol=1e-5)
    # The value check survives compilation (an assertion in the graph, no host sync).
    with pytest.raises(RuntimeError, match=r"prob: expected finite, non-negative probabilities"):
        compiled(prob - 1)
