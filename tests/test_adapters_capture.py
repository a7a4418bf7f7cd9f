"""The capture shim on small fake repositories that follow each upstream's conventions.

* PSMNet-like: a regression *class* built inline (its constructor calls ``.cuda()``), imported
  with ``from .submodule import *``; ``models/__init__.py`` re-exports the network class under
  the module's name.
* GwcNet-like: a free regression function imported from ``models.submodule``.
* PCWNet-like (CRLF files): five volumes regressed in one order and returned in another, plus a
  residual refinement (``warp`` calls ``x.get_device()``).

Also imported by the other adapter tests (``make_repo``, ``load``).
"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from midas_loss.adapters import capture as capture_mod
from midas_loss.adapters import capture_volumes, pcwnet
from midas_loss.adapters.compat import no_cuda
from midas_loss.adapters.upstream import import_upstream

D = 8

_COST = """
def cost_volume(feat, left, right, maxdisp):
    fl, fr = feat(left), feat(right)
    planes = []
    for d in range(maxdisp):
        shifted = F.pad(fr, (d, 0))[..., : fr.shape[-1]]
        planes.append(torch.cat([fl, shifted], 1))
    return torch.stack(planes, 2)
"""

FAKES: dict[str, dict[str, str]] = {
    "psmnet": {
        "models/__init__.py": "from .stackhourglass import PSMNet as stackhourglass\n",
        "models/submodule.py": """
import torch
import torch.nn as nn
import torch.nn.functional as F


class disparityregression(nn.Module):
    def __init__(self, maxdisp):
        super(disparityregression, self).__init__()
        self.disp = torch.arange(maxdisp, dtype=torch.float32).view(1, maxdisp, 1, 1).cuda()

    def forward(self, x):
        return torch.sum(x * self.disp.data, 1, keepdim=True)
""" + _COST,
        "models/stackhourglass.py": """
import torch
import torch.nn as nn
import torch.nn.functional as F
from .submodule import *


class PSMNet(nn.Module):
    def __init__(self, maxdisp):
        super(PSMNet, self).__init__()
        self.maxdisp = maxdisp
        self.feat = nn.Conv2d(3, 4, 3, padding=1)
        self.classif = nn.ModuleList([nn.Conv3d(8, 1, 3, padding=1) for _ in range(3)])

    def forward(self, left, right):
        cost = cost_volume(self.feat, left, right, self.maxdisp)
        cost1 = torch.squeeze(self.classif[0](cost), 1)
        cost2 = torch.squeeze(self.classif[1](cost), 1) + cost1
        cost3 = torch.squeeze(self.classif[2](cost), 1) + cost2
        if self.training:
            pred1 = F.softmax(cost1, dim=1)
            pred1 = disparityregression(self.maxdisp)(pred1)
            pred2 = F.softmax(cost2, dim=1)
            pred2 = disparityregression(self.maxdisp)(pred2)
        pred3 = F.softmax(cost3, dim=1)
        pred3 = disparityregression(self.maxdisp)(pred3)
        if self.training:
            return pred1, pred2, pred3
        return pred3
""",
    },
    "gwcnet": {
        "models/__init__.py": "from models.gwcnet import GwcNet_G\n",
        "models/submodule.py": """
import torch
import torch.nn.functional as F


def disparity_regression(x, maxdisp):
    values = torch.arange(0, maxdisp, dtype=x.dtype, device=x.device).view(1, maxdisp, 1, 1)
    return torch.sum(x * values, 1, keepdim=False)
""" + _COST,
        "models/gwcnet.py": """
import torch
import torch.nn as nn
import torch.nn.functional as F
from models.submodule import *


class GwcNet(nn.Module):
    def __init__(self, maxdisp):
        super(GwcNet, self).__init__()
        self.maxdisp = maxdisp
        self.feat = nn.Conv2d(3, 4, 3, padding=1)
        self.classif = nn.ModuleList([nn.Conv3d(8, 1, 3, padding=1) for _ in range(4)])

    def forward(self, left, right):
        cost = cost_volume(self.feat, left, right, self.maxdisp)
        if self.training:
            preds = []
            for head in self.classif:
                pred = F.softmax(torch.squeeze(head(cost), 1), dim=1)
                preds.append(disparity_regression(pred, self.maxdisp))
            return preds
        pred3 = F.softmax(torch.squeeze(self.classif[3](cost), 1), dim=1)
        return [disparity_regression(pred3, self.maxdisp)]


def GwcNet_G(d):
    return GwcNet(d)
""",
    },
    "pcwnet": {
        "models/__init__.py": "from models.pwcnet import PWCNet_G\n",
        "models/submodule.py": """
import torch
import torch.nn as nn
import torch.nn.functional as F


def disparity_regression(x, maxdisp):
    values = torch.arange(0, maxdisp, dtype=x.dtype, device=x.device).view(1, maxdisp, 1, 1)
    return torch.sum(x * values, 1, keepdim=False)


def warp(x, disp):
    B, C, H, W = x.size()
    device = x.get_device()
    xx = torch.arange(0, W, device=device).view(1, 1, 1, W).repeat(B, 1, H, 1).float()
    yy = torch.arange(0, H, device=device).view(1, 1, H, 1).repeat(B, 1, 1, W).float()
    grid = torch.cat((2.0 * (xx - disp) / max(W - 1, 1) - 1.0, 2.0 * yy / max(H - 1, 1) - 1.0), 1)
    return F.grid_sample(x, grid.permute(0, 2, 3, 1))
""" + _COST,
        "models/pwcnet.py": """
import torch
import torch.nn as nn
import torch.nn.functional as F
from models.submodule import *


class PWCNet(nn.Module):
    def __init__(self, maxdisp):
        super(PWCNet, self).__init__()
        self.maxdisp = maxdisp
        self.feat = nn.Conv2d(3, 4, 3, padding=1)
        self.classif = nn.ModuleList([nn.Conv3d(8, 1, 3, padding=1) for _ in range(5)])
        self.refine = nn.Conv2d(4, 1, 3, padding=1)

    def forward(self, left, right):
        cost = cost_volume(self.feat, left, right, self.maxdisp)
        if self.training:
            c = [torch.squeeze(h(cost), 1) for h in self.classif]
            pred0 = disparity_regression(F.softmax(c[0], dim=1), self.maxdisp)
            pred1 = disparity_regression(F.softmax(c[1], dim=1), self.maxdisp)
            pred2 = disparity_regression(F.softmax(c[2], dim=1), self.maxdisp)
            pred3 = disparity_regression(F.softmax(c[3], dim=1), self.maxdisp)
            combine = disparity_regression(F.softmax(c[4], dim=1), self.maxdisp)
            pred3 = torch.unsqueeze(pred3, 1)
            warped = warp(self.feat(right), pred3)
            disp_finetune = torch.squeeze(pred3 + self.refine(warped - self.feat(left)), 1)
            pred3 = torch.squeeze(pred3, 1)
            return [pred0, combine, pred1, pred2, pred3, disp_finetune]
        pred3 = disparity_regression(F.softmax(torch.squeeze(self.classif[3](cost), 1), dim=1), self.maxdisp)
        pred3 = torch.unsqueeze(pred3, 1)
        warped = warp(self.feat(right), pred3)
        disp_finetune = torch.squeeze(pred3 + self.refine(warped - self.feat(left)), 1)
        return [disp_finetune], [torch.squeeze(pred3, 1)]


def PWCNet_G(d):
    return PWCNet(d)
""",
    },
}

MODULES = {"psmnet": "models.stackhourglass", "gwcnet": "models.gwcnet", "pcwnet": "models.pwcnet"}
BUILDERS = {"psmnet": "PSMNet", "gwcnet": "GwcNet_G", "pcwnet": "PWCNet_G"}


def make_repo(root: Path, name: str) -> Path:
    """Write the fake repository ``name`` under ``root/name`` (PCWNet's files with CRLF)."""
    repo = root / name
    for rel, text in FAKES[name].items():
        p = repo / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        data = text.lstrip("\n")
        if name == "pcwnet":
            data = data.replace("\n", "\r\n")
        p.write_bytes(data.encode())
    return repo


def load(root: Path, name: str, maxdisp: int = D, seed: int = 0) -> tuple[nn.Module, object]:
    """(network, its model module) of a fake repository, imported in isolation."""
    mods = import_upstream(str(make_repo(root, name)))
    module = mods[MODULES[name]]
    torch.manual_seed(seed)
    return getattr(module, BUILDERS[name])(maxdisp), module


def pair(b: int = 2, h: int = 6, w: int = 10, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 3, h, w, generator=g), torch.randn(b, 3, h, w, generator=g)


@pytest.fixture()
def cpu():
    with no_cuda():
        yield


# --------------------------------------------------------------------------- basics


def test_import_upstream_isolates_the_models_packages(tmp_path: Path) -> None:
    import sys

    sentinel = object()
    sys.modules["models"] = sentinel  # type: ignore[assignment]
    try:
        a = import_upstream(str(make_repo(tmp_path, "gwcnet")))
        b = import_upstream(str(make_repo(tmp_path, "pcwnet")))
        assert sys.modules["models"] is sentinel
        assert "models.gwcnet" in a and "models.pwcnet" in b and "models.gwcnet" not in b
        assert a["models.submodule"] is not b["models.submodule"]
    finally:
        del sys.modules["models"]


def test_psmnet_reexport_shadows_module_name(tmp_path: Path) -> None:
    mods = import_upstream(str(make_repo(tmp_path, "psmnet")))
    assert isinstance(mods["models"].stackhourglass, type)  # the class, not the module
    assert hasattr(mods["models.stackhourglass"], "disparityregression")


@pytest.mark.parametrize("name", ["psmnet", "gwcnet", "pcwnet"])
def test_capture_returns_exactly_the_original_outputs(
    name: str, tmp_path: Path, cpu: None, request: pytest.FixtureRequest
) -> None:
    net, module = load(tmp_path, name)
    if name == "pcwnet":  # its warp calls x.get_device() (-1 on the CPU)
        with pytest.raises(RuntimeError, match="negative"):
            net(*pair())
        request.addfinalizer(pcwnet.cpu_compat(module=module).undo)
    net.train()
    left, right = pair()
    ref = net(left, right)
    kind = "class" if name == "psmnet" else "function"
    regression = "disparityregression" if name == "psmnet" else "disparity_regression"
    original = getattr(module, regression)
    with capture_volumes(net, module, regression, kind=kind) as cap:
        out = net(left, right)
        for a, b in zip(ref, out, strict=True):
            assert torch.equal(a, b)
        vols = cap.volumes()
        assert len(vols) == {"psmnet": 3, "gwcnet": 4, "pcwnet": 5}[name]
        for v in vols:
            assert v.shape == (2, D, 6, 10)
            torch.testing.assert_close(v.sum(1), torch.ones(2, 6, 10))
            assert v.requires_grad
    assert getattr(module, regression) is original  # restored


def test_volumes_in_call_order(tmp_path: Path) -> None:
    net, module = load(tmp_path, "gwcnet")
    net.train()
    left, right = pair()
    with capture_volumes(net, module, "disparity_regression") as cap:
        outs = net(left, right)
        for vol, out in zip(cap.volumes(), outs, strict=True):
            est = (vol * torch.arange(D).view(1, D, 1, 1)).sum(1)
            torch.testing.assert_close(est, out)


def test_records_only_with_grad_and_cleared_each_forward(tmp_path: Path) -> None:
    net, module = load(tmp_path, "gwcnet")
    net.train()
    left, right = pair()
    cap = capture_volumes(net, module, "disparity_regression")
    net(left, right)
    net(left, right)
    assert cap.count() == 4  # cleared by the pre-hook, not accumulated
    with torch.no_grad():
        net(left, right)
    assert cap.count() == 0
    with pytest.raises(RuntimeError, match="nothing was recorded"):
        cap.volumes()
    cap.remove()
    always = capture_volumes(net.eval(), module, "disparity_regression", when="always")
    with torch.inference_mode():
        net(left, right)
    assert always.count() == 1
    always.remove()


def test_calls_outside_the_watched_forward_are_ignored(tmp_path: Path) -> None:
    net, module = load(tmp_path, "gwcnet")
    cap = capture_volumes(net, module, "disparity_regression")
    module.disparity_regression(torch.softmax(torch.randn(1, D, 2, 2), 1), D)
    assert cap.count() == 0
    cap.remove()


def test_logits_capture(tmp_path: Path) -> None:
    net, module = load(tmp_path, "gwcnet")
    net.train()
    left, right = pair()
    with capture_volumes(net, module, "disparity_regression", logits=True) as cap:
        net(left, right)
        vols, logits = cap.volumes(), cap.logits()
        assert len(logits) == len(vols) == 4
        for v, z in zip(vols, logits, strict=True):
            torch.testing.assert_close(torch.softmax(z, 1), v, rtol=0, atol=0)
    assert module.F is F  # restored
    with capture_volumes(net, module, "disparity_regression") as cap:
        net(left, right)
        with pytest.raises(RuntimeError, match="without logits=True"):
            cap.logits()


def test_capture_errors(tmp_path: Path) -> None:
    net, module = load(tmp_path, "gwcnet")
    with pytest.raises(ValueError, match="has no callable 'nope'"):
        capture_volumes(net, module, "nope")
    with pytest.raises(ValueError, match="not a class"):
        capture_volumes(net, module, "disparity_regression", kind="class")
    with pytest.raises(ValueError, match="kind: expected one of"):
        capture_volumes(net, module, "disparity_regression", kind="method")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="when: expected one of"):
        capture_volumes(net, module, "disparity_regression", when="never")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"model: expected an nn\.Module"):
        capture_volumes("net", module, "disparity_regression")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="module: expected a Python module"):
        capture_volumes(net, {"a": 1}, "disparity_regression")  # type: ignore[arg-type]


# --------------------------------------------------------------------------- DataParallel


#: The fake device index of the current thread (``ThreadedReplicas`` sets it per replica).
FAKE_DEVICE = threading.local()


def fake_device_key(t: torch.Tensor) -> tuple[str, int]:
    """Stands in for the capture's ``_device_key``: the thread's fake device."""
    return "fake", getattr(FAKE_DEVICE, "index", 0)


class ThreadedReplicas(nn.Module):
    """Mimics nn.DataParallel on the CPU: one thread per (fake) device on a ``torch.chunk`` slice
    of the batch (DataParallel's split), outputs concatenated in device order. Device 0 records
    after the last device; with ``serial`` each device waits for the next one (the last runs
    first), else devices 1 .. n-1 run concurrently."""

    def __init__(self, module: nn.Module, devices: int = 2, *, serial: bool = False) -> None:
        super().__init__()
        self.module = module
        self.devices = devices
        self.serial = serial

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> list[torch.Tensor]:
        chunks = list(zip(left.chunk(self.devices), right.chunk(self.devices), strict=True))
        results: list[object] = [None] * len(chunks)
        done = [threading.Event() for _ in chunks]
        last = len(chunks) - 1

        def run(i: int) -> None:
            FAKE_DEVICE.index = i
            if self.serial and i < last:
                done[i + 1].wait(10)
            elif i == 0 and last > 0:
                done[last].wait(10)
            results[i] = self.module(*chunks[i])
            done[i].set()

        threads = [threading.Thread(target=run, args=(i,)) for i in range(len(chunks))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return [torch.cat(parts, 0) for parts in zip(*results, strict=True)]  # type: ignore[call-overload]


def test_dataparallel_records_keyed_by_device(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    net, module = load(tmp_path, "gwcnet")
    net.train()
    left, right = pair(b=4)
    with capture_volumes(net, module, "disparity_regression") as single:
        ref_out = net(left, right)
        ref = single.volumes()
    monkeypatch.setattr(capture_mod, "_device_key", fake_device_key)
    dp = ThreadedReplicas(net)
    with capture_volumes(dp, module, "disparity_regression") as cap:
        out = dp(left, right)
        with cap._lock:
            assert sorted(cap._records) == [("fake", 0), ("fake", 1)]
        vols = cap.volumes()
    assert len(vols) == 4
    for a, b in zip(vols, ref, strict=True):
        torch.testing.assert_close(a, b)  # device 0's half first, although device 1 recorded first
    for a, b in zip(out, ref_out, strict=True):
        torch.testing.assert_close(a, b)


def test_replica_hook_clears_only_its_device(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    net, module = load(tmp_path, "gwcnet")
    net.train()
    monkeypatch.setattr(capture_mod, "_device_key", fake_device_key)
    cap = capture_volumes(net, module, "disparity_regression")
    left, right = pair(b=2)
    FAKE_DEVICE.index = 1
    cap._active += 1  # as if the DataParallel wrapper's forward were running
    net(left[:1], right[:1])
    net._is_replica = True  # type: ignore[attr-defined]
    FAKE_DEVICE.index = 0
    net(left[1:], right[1:])
    with cap._lock:
        assert len(cap._records[("fake", 1)]) == 4 and len(cap._records[("fake", 0)]) == 4
    del net._is_replica
    cap.remove()


def test_replicas_that_disagree_are_reported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    net, module = load(tmp_path, "gwcnet")
    cap = capture_volumes(net, module, "disparity_regression")
    cap._records = {("cuda", 0): [torch.zeros(1, D, 2, 2)], ("cuda", 1): []}
    cap._logits = {}
    with pytest.raises(RuntimeError, match="the replicas disagree"):
        cap.volumes()
    cap.remove()


def test_threads_do_not_lose_records(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Many concurrent replicas; every one's records arrive, in device order."""
    net, module = load(tmp_path, "gwcnet")
    net.train()
    monkeypatch.setattr(capture_mod, "_device_key", fake_device_key)
    dp = ThreadedReplicas(net, devices=4)
    left, right = pair(b=4)
    with capture_volumes(dp, module, "disparity_regression") as cap:
        dp(left, right)
        assert [v.shape[0] for v in cap.volumes()] == [4, 4, 4, 4]
