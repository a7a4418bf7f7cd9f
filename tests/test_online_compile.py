"""OnlineTarget(compile_members=True): the members through ``torch.compile`` (inductor, on the
CPU) give the eager members' target, within float32 rounding.

One tiny member and one window size, so one compile (a few seconds with inductor's scalar
C++ kernels and one compile thread, the settings of tests/test_compile.py)."""

from __future__ import annotations

import pytest
import torch
from _members import ConvMember
from test_compile import _COMPILERS, _inductor_settings  # noqa: F401  (the fixture, used by name)
from test_online import D
from test_online_batch import _batch, _calls

from midas_loss import DistillationTarget, MidasTarget, OnlineTarget
from midas_loss.online_windows import plan_windows

pytestmark = [
    pytest.mark.skipif(
        not any(__import__("shutil").which(cc) for cc in _COMPILERS),
        reason="torch.compile (inductor) needs a C++ compiler",
    ),
    pytest.mark.usefixtures("_inductor_settings"),
    pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning"),
    pytest.mark.filterwarnings("ignore:The distutils package is deprecated:DeprecationWarning"),
    pytest.mark.filterwarnings("ignore:Reliance on distutils from stdlib is deprecated:UserWarning"),
]


def test_compiled_members_give_the_eager_target() -> None:
    left, right, _, cd, crops = _batch(4)
    assert len(plan_windows([(28, 64)] * 4, crops, 16, 2)) == 1  # one window size: one compile
    member = ConvMember(0, D).eval()
    calls = _calls([member])
    options = {"target": DistillationTarget("average"), "num_bins": 16, "pad_to": 8, "margin": 2}
    eager = OnlineTarget([member], **options)
    compiled = OnlineTarget([member], **options, compile_members=True, compile_options={"dynamic": False})
    assert set(compiled.state_dict()) == set(eager.state_dict())  # the wrappers hold no state of their own
    want = eager(left, right, cd, crops)
    got = compiled(left, right, cd, crops)
    assert calls == [2]  # the compiled module calls the member's own forward once (hooks run)
    assert torch.allclose(got, want, rtol=0, atol=1e-6)
    # The parameter target from the same volumes: modes and clusters as the eager ones.
    params = [OnlineTarget([member], **{**options, "target": MidasTarget(backend="torch")}, compile_members=c)(
        left, right, cd, crops) for c in (False, True)]
    assert params[0].shape == params[1].shape and torch.allclose(params[0], params[1], rtol=0, atol=1e-5)
