"""Opt-in integration tests against real upstream checkouts.

Skipped unless ``MIDAS_PSMNET``, ``MIDAS_GWCNET`` and/or ``MIDAS_PCWNET`` name checkouts of
JiaRenChang/PSMNet, xy-guo/GwcNet, gallenszl/PCWNet at the pinned commits. Each test copies the
checkout to a temporary folder (the original is never touched), writes a tiny synthetic
SceneFlow-layout data set (540x960 PNG pairs and PFMs), generates cached targets with
``midas-loss generate``, applies the patch with ``python -m midas_loss.adapters apply`` and runs
the repository's own training step (``train`` / ``train_sample`` of its ``main.py``) on the CPU:

* ``--loss smoothl1`` (the default) gives exactly the loss of the unpatched code on the same
  batch and initialisation;
* ``--loss midas`` gives a finite loss that decreases over a few steps on a fixed batch;
* ``--loss laplacian`` gives a finite loss;
* ``--loss adl`` (ADL's target from the crop's label, in the loss) gives a finite loss that
  decreases over a few steps on the plain batch.

The data set holds both layouts of the same samples (PSMNet's ``frames_cleanpass`` +
``frames_disparity``, GwcNet's and PCWNet's ``frames_finalpass`` + ``disparity/``); the one cache
is generated from the GwcNet-layout list and serves all three repositories (PSMNet finds its
files by their layout-independent sample keys). Refused flag combinations and caches that do not
fit the run end ``main.py`` with exit status 2 before its first step, and
``python -m midas_loss.adapters check`` gives the same verdict without training.

Packages the upstream code imports but this environment lacks (``torchvision`` beside a CPU
torch wheel it cannot load, ``tensorboardX``, ``chardet``, ``cv2``) are replaced, for the
training subprocesses only, by small stand-ins written into a temporary folder on their
``PYTHONPATH`` (never in the package); the same stand-ins serve the unpatched and the patched
run, so the comparison is exact. ``maxdisp`` is 64 to keep the CPU steps short.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

import midas_loss
from midas_loss.io import read_pfm, write_filelist, write_pfm

ROOT = Path(midas_loss.__file__).resolve().parents[1]
MAXDISP = 64
STEPS = 3

pytestmark = pytest.mark.filterwarnings("ignore")


def _checkout(env: str) -> Path:
    path = os.environ.get(env)
    if not path:
        pytest.skip(f"{env} is not set (path of an upstream checkout)")
    if not (Path(path) / ".git").exists():
        pytest.skip(f"{env}={path} is not a git checkout")
    return Path(path)


# --------------------------------------------------------------------------- stand-ins

_STUBS = {
    "torchvision/__init__.py": "from . import transforms, utils\n",
    "torchvision/utils.py": textwrap.dedent(
        """
        import torch
        def make_grid(tensor, *args, **kwargs):
            return torch.as_tensor(tensor)[0]
        """
    ),
    "torchvision/transforms/__init__.py": textwrap.dedent(
        """
        # Minimal stand-ins of the transforms the upstream loaders use (test-only).
        import numpy as np
        import torch
        from . import functional

        class Compose:
            def __init__(self, transforms):
                self.transforms = transforms
            def __call__(self, x):
                for t in self.transforms:
                    x = t(x)
                return x

        class ToTensor:
            def __call__(self, pic):
                a = np.array(pic, dtype=np.float32, copy=True)
                if a.ndim == 2:
                    a = a[:, :, None]
                return torch.from_numpy(a.transpose(2, 0, 1).copy()).div(255.0)

        class Normalize:
            def __init__(self, mean, std):
                self.mean = torch.tensor(mean).view(-1, 1, 1)
                self.std = torch.tensor(std).view(-1, 1, 1)
            def __call__(self, t):
                return (t - self.mean) / self.std
        """
    ),
    "torchvision/transforms/functional.py": textwrap.dedent(
        """
        from PIL import Image, ImageEnhance

        def adjust_brightness(img, factor):
            return ImageEnhance.Brightness(img).enhance(factor)

        def adjust_contrast(img, factor):
            return ImageEnhance.Contrast(img).enhance(factor)

        def adjust_gamma(img, gamma, gain=1):
            table = [min(255, int(255 * gain * (i / 255.0) ** gamma + 0.5)) for i in range(256)]
            return img.point(table * len(img.getbands()))
        """
    ),
    "tensorboardX/__init__.py": textwrap.dedent(
        """
        class SummaryWriter:
            def __init__(self, *args, **kwargs):
                pass
            def __getattr__(self, name):
                return lambda *args, **kwargs: None
        """
    ),
    "chardet/__init__.py": "def detect(data):\n    return {'encoding': 'ascii'}\n",
    "cv2/__init__.py": "INTER_NEAREST, INTER_LINEAR, INTER_CUBIC = 0, 1, 2\n",
}


def _write_stubs(folder: Path) -> Path:
    for rel, text in _STUBS.items():
        top = rel.split("/")[0]
        if importlib.util.find_spec(top) is not None and top != "torchvision":
            continue
        p = folder / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return folder


# --------------------------------------------------------------------------- data

_SAMPLES = [
    (
        "frames_cleanpass/TRAIN/A/0000/left/0006.png",
        "frames_cleanpass/TRAIN/A/0000/right/0006.png",
        "frames_disparity/TRAIN/A/0000/left/0006.pfm",
    ),
]
_TEST = [
    (
        "frames_cleanpass/TEST/A/0000/left/0006.png",
        "frames_cleanpass/TEST/A/0000/right/0006.png",
        "frames_disparity/TEST/A/0000/left/0006.pfm",
    ),
]


def _gwc(path: str) -> str:
    """The GwcNet/PCWNet-layout spelling of a PSMNet-layout path (FlyingThings3D)."""
    return path.replace("frames_cleanpass/", "frames_finalpass/").replace("frames_disparity/", "disparity/")


def _scene(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured 540x960 pair: a slanted background plane and a nearer rectangle; left pixel
    (r, c) shows right pixel (r, c - disp)."""
    rng = np.random.default_rng(seed)
    h, w = 540, 960
    tex = rng.integers(0, 256, (h, w + 64, 3)).astype(np.float32)
    tex = (tex + np.roll(tex, 1, 1) + np.roll(tex, 1, 0)) / 3
    cols = np.arange(w)
    disp = np.tile(10.0 + 12.0 * cols / w, (h, 1)).astype(np.float32)
    disp[150:400, 300:650] = 36.0
    right = tex[:, 64:]
    src = np.rint(cols[None, :] - disp).astype(int) + 64
    left = tex[np.arange(h)[:, None], src]
    return left.astype(np.uint8), right.astype(np.uint8), disp


def _write_data(root: Path) -> None:
    from PIL import Image

    for i, (lft, r, d) in enumerate(_SAMPLES + _TEST):
        left, right, disp = _scene(i)
        for layout in (str, _gwc):  # the same sample in both layouts
            for rel, img in ((layout(lft), left), (layout(r), right)):
                (root / rel).parent.mkdir(parents=True, exist_ok=True)
                Image.fromarray(img).save(root / rel)
            (root / layout(d)).parent.mkdir(parents=True, exist_ok=True)
            write_pfm(root / layout(d), disp)
    # the rest of the layout PSMNet's listflowfile walks (empty folders)
    for sub in ("B", "C"):
        for split in ("TRAIN", "TEST"):
            (root / "frames_cleanpass" / split / sub).mkdir(parents=True, exist_ok=True)
    (root / "monkaa_frames_cleanpass").mkdir(exist_ok=True)
    (root / "monkaa_disparity").mkdir(exist_ok=True)
    for f in ("35mm_focallength", "15mm_focallength"):
        for s in ("scene_backwards", "scene_forwards"):
            for v in ("fast", "slow"):
                (root / "driving_frames_cleanpass" / f / s / v / "left").mkdir(
                    parents=True, exist_ok=True
                )
    (root / "driving_disparity").mkdir(exist_ok=True)
    write_filelist(root / "train.txt", [tuple(map(_gwc, x)) for x in _SAMPLES])
    write_filelist(root / "test.txt", [tuple(map(_gwc, x)) for x in _TEST])


_ENSEMBLE = textwrap.dedent(
    """
    # Two cheap block-matching members (windowed absolute differences -> softmax over D).
    import torch
    import torch.nn.functional as F
    from torch import nn

    class BlockMatch(nn.Module):
        def __init__(self, maxdisp, window, temperature):
            super().__init__()
            self.maxdisp, self.window, self.t = maxdisp, window, temperature

        def forward(self, left, right):
            costs = []
            for d in range(self.maxdisp):
                shifted = F.pad(right, (d, 0))[..., : right.shape[-1]]
                costs.append((left - shifted).abs().mean(1, keepdim=True))
            cost = torch.cat(costs, 1)
            cost = F.avg_pool2d(cost, self.window, 1, self.window // 2)
            return torch.softmax(-cost / self.t, 1)

    def ensemble():
        return [BlockMatch(MAXDISP, 5, 0.05), BlockMatch(MAXDISP, 9, 0.08)]
    """
).replace("MAXDISP", str(MAXDISP))


def _generate(data: Path, cache: Path, tmp: Path) -> None:
    (tmp / "ensemble.py").write_text(_ENSEMBLE)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "2"}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "midas_loss",
            "generate",
            "--list",
            str(data / "train.txt"),
            "--root",
            str(data),
            "--out",
            str(cache),
            "--ensemble",
            f"{tmp / 'ensemble.py'}:ensemble",
            "--workers",
            "0",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr


# --------------------------------------------------------------------------- driver

_DRIVER = textwrap.dedent(
    r"""
    # Runs the repository's own main.py (module level: arguments, data, model, optimizer) and
    # its training step on a fixed batch.
    import json, os, random, sys
    import numpy as np
    import torch
    repo, mode, batch_file, steps = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    flags = json.loads(sys.argv[5])
    pristine = sys.argv[6] == "pristine"
    os.chdir(repo)
    sys.path.insert(0, repo)
    if pristine:  # the unpatched code on the CPU, helped from outside
        from midas_loss.adapters.compat import no_cuda
        no_cuda()
        if os.path.exists(os.path.join(repo, "models", "pwcnet.py")):
            import models.pwcnet
            from midas_loss.adapters import pcwnet
            pcwnet.cpu_compat(module=models.pwcnet)
    random.seed(0); np.random.seed(0); torch.manual_seed(0)
    sys.argv = ["main.py"] + flags
    path = os.path.join(repo, "main.py")
    with open(path, newline="") as f:
        src = f.read()
    if pristine and os.path.exists(os.path.join(repo, "models", "stackhourglass.py")):
        # PSMNet's CPU path leaves disp_true unbound; bind it (nothing else changes)
        cuda_line = "        if args.cuda:\n            imgL, imgR, disp_true = imgL.cuda(), imgR.cuda(), disp_L.cuda()"
        assert src.count(cuda_line) == 1
        src = src.replace(cuda_line, "        disp_true = disp_L\n" + cuda_line)
    g = {"__name__": "upstream_main", "__file__": path}
    exec(compile(src, path, "exec"), g)
    loader = g["TrainImgLoader"]
    if mode == "batch":
        random.seed(1); np.random.seed(1); torch.manual_seed(1)
        items = [loader.dataset[i] for i in range(len(loader.dataset))]
        torch.save(loader.collate_fn(items), batch_file)
        print(json.dumps({"ok": True}))
        sys.exit(0)
    batch = torch.load(batch_file, weights_only=False)
    losses = []
    for _ in range(steps):
        if "train_sample" in g:
            loss = g["train_sample"](batch, compute_metrics=False)[0]
        else:
            loss = g["train"](*batch)
        losses.append(float(loss))
    print(json.dumps({"losses": losses}))
    """
)


def _run(
    tmp: Path,
    repo: Path,
    mode: str,
    flags: list[str],
    *,
    steps: int = 1,
    pristine: bool = False,
    batch: str = "batch.pt",
) -> dict:
    driver = tmp / "driver.py"
    driver.write_text(_DRIVER)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(tmp / "stubs"), str(ROOT)]),
        "OMP_NUM_THREADS": "2",
    }
    r = subprocess.run(
        [
            sys.executable,
            str(driver),
            str(repo),
            mode,
            str(tmp / batch),
            str(steps),
            json.dumps(flags),
            "pristine" if pristine else "patched",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=1200,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _apply(name: str, repo: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "midas_loss.adapters", "apply", name, str(repo)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "--loss {smoothl1,midas,laplacian,adl,distill}" in r.stdout


def _flags(name: str, data: Path, tmp: Path) -> list[str]:
    if name == "psmnet":
        return ["--maxdisp", str(MAXDISP), "--datapath", str(data) + "/", "--savemodel", str(tmp)]
    return [
        "--maxdisp",
        str(MAXDISP),
        "--dataset",
        "sceneflow",
        "--datapath",
        str(data),
        "--trainlist",
        str(data / "train.txt"),
        "--testlist",
        str(data / "test.txt"),
        "--epochs",
        "1",
        "--lrepochs",
        "10:2",
        "--logdir",
        str(tmp / "log"),
        "--batch_size",
        "1",
        # PCWNet's default variant gwcnet-g does not run at the pinned commit; its scripts train -gc
        *(["--model", "gwcnet-gc"] if name == "pcwnet" else []),
    ]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The synthetic data set and its cached targets (generated once per module)."""
    return make_dataset(tmp_path_factory)


def make_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Write the data set (both layouts) and generate its one cache from the GwcNet-layout list."""
    if not any(os.environ.get(e) for e in ("MIDAS_PSMNET", "MIDAS_GWCNET", "MIDAS_PCWNET")):
        pytest.skip("no upstream checkout given (MIDAS_PSMNET / MIDAS_GWCNET / MIDAS_PCWNET)")
    tmp = tmp_path_factory.mktemp("midas_data")
    data, cache = tmp / "data", tmp / "cache"
    _write_data(data)
    _generate(data, cache, tmp)
    return data, cache


def _integration(name: str, env: str, tmp_path: Path, data: Path, cache: Path) -> dict:
    src = _checkout(env)
    repo = tmp_path / name
    shutil.copytree(src, repo, symlinks=True)
    _write_stubs(tmp_path / "stubs")
    base = _flags(name, data, tmp_path)
    results: dict = {}

    # the unpatched code (PSMNet/GwcNet: its own dataset; PCWNet's cannot run on numpy >= 2)
    can_load = name != "pcwnet" or int(np.__version__.split(".")[0]) < 2
    if can_load:
        _run(tmp_path, repo, "batch", base, pristine=True, batch="pristine_batch.pt")
    _apply(name, repo)
    _run(
        tmp_path,
        repo,
        "batch",
        [*base, "--cpu", "--midas-cache", str(cache), "--loss", "midas"],
        batch="midas_batch.pt",
    )
    _run(tmp_path, repo, "batch", [*base, "--cpu"], batch="batch.pt")
    plain = torch.load(tmp_path / "batch.pt", weights_only=False)
    with_target = torch.load(tmp_path / "midas_batch.pt", weights_only=False)
    if can_load:  # the patched data set without --midas-cache is the upstream one
        pristine = torch.load(tmp_path / "pristine_batch.pt", weights_only=False)
        _assert_same(pristine, plain)
    # the target rides along with the crop: its label slot sits on the cropped disparity
    _check_alignment(with_target)

    upstream = _run(tmp_path, repo, "step", base, pristine=True, steps=1, batch="batch.pt")
    default = _run(tmp_path, repo, "step", [*base, "--cpu"], steps=1, batch="batch.pt")
    results["upstream"], results["smoothl1"] = upstream["losses"], default["losses"]
    assert default["losses"] == upstream["losses"]  # bit for bit
    midas = _run(
        tmp_path,
        repo,
        "step",
        [*base, "--cpu", "--loss", "midas", "--midas-cache", str(cache)],
        steps=STEPS,
        batch="midas_batch.pt",
    )
    results["midas"] = midas["losses"]
    assert all(np.isfinite(midas["losses"]))
    assert midas["losses"][-1] < midas["losses"][0]
    lap = _run(
        tmp_path, repo, "step", [*base, "--cpu", "--loss", "laplacian"], steps=1, batch="batch.pt"
    )
    results["laplacian"] = lap["losses"]
    assert all(np.isfinite(lap["losses"]))
    # ADL's target from the crop's label, in the loss: the plain batch, no cache
    adl = _run(tmp_path, repo, "step", [*base, "--cpu", "--loss", "adl"], steps=STEPS, batch="batch.pt")
    results["adl"] = adl["losses"]
    assert all(np.isfinite(adl["losses"])) and adl["losses"][-1] < adl["losses"][0]
    print(name, json.dumps(results))
    return results


def _assert_same(a: object, b: object) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    else:
        assert a == b


def _check_alignment(batch: object) -> None:
    if isinstance(batch, dict):
        disp, target = batch["disparity"], batch["midas_target"]
    else:
        disp, target = batch[2], batch[3]
    assert target.shape[-2:] == disp.shape[-2:]
    mu0 = target[:, 0, 1]
    valid = (target[:, 0, 0] > 0) & (disp > 0) & (disp < MAXDISP)
    assert valid.float().mean() > 0.9
    # the label cluster's centre stays within a few bins of the label (it fuses member modes)
    err = (mu0 - disp).abs()[valid]
    assert float(err.median()) < 1.0


def test_pfm_rows_match_upstream_reader(tmp_path: Path) -> None:
    """Our PFM writer and the upstream readers agree on the row order (image order)."""
    src = None
    for env in ("MIDAS_GWCNET", "MIDAS_PCWNET"):
        if os.environ.get(env):
            src = Path(os.environ[env])
            break
    if src is None:
        pytest.skip("neither MIDAS_GWCNET nor MIDAS_PCWNET is set")
    spec = importlib.util.spec_from_file_location("_up_data_io", src / "datasets" / "data_io.py")
    _write_stubs(tmp_path / "stubs")
    sys.path.insert(0, str(tmp_path / "stubs"))
    try:
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)  # type: ignore[union-attr]
    finally:
        sys.path.remove(str(tmp_path / "stubs"))
        for k in [k for k in sys.modules if k.split(".")[0] == "torchvision"]:
            del sys.modules[k]
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_pfm(tmp_path / "a.pfm", a)
    up, _ = mod.pfm_imread(str(tmp_path / "a.pfm"))
    np.testing.assert_array_equal(np.asarray(up), a)
    np.testing.assert_array_equal(read_pfm(tmp_path / "a.pfm"), a)


@pytest.mark.parametrize(
    ("name", "env"),
    [("psmnet", "MIDAS_PSMNET"), ("gwcnet", "MIDAS_GWCNET"), ("pcwnet", "MIDAS_PCWNET")],
)
def test_training_step(name: str, env: str, tmp_path: Path, dataset: tuple[Path, Path]) -> None:
    _integration(name, env, tmp_path, *dataset)


@pytest.mark.parametrize(
    ("name", "env"),
    [("psmnet", "MIDAS_PSMNET"), ("gwcnet", "MIDAS_GWCNET"), ("pcwnet", "MIDAS_PCWNET")],
)
def test_member_matches_upstream_eval(name: str, env: str, tmp_path: Path) -> None:
    """member() loads a checkpoint (DataParallel 'module.' prefixes) on the CPU and returns the
    volume whose soft-argmin is the upstream eval disparity."""
    src = _checkout(env)
    from midas_loss.adapters import gwcnet, pcwnet, psmnet
    from midas_loss.estimators import soft_argmin

    glue = {"psmnet": psmnet, "gwcnet": gwcnet, "pcwnet": pcwnet}[name]
    torch.manual_seed(0)
    first = glue.member(None, repo=src, maxdisp=MAXDISP)
    key = "state_dict" if name == "psmnet" else "model"
    sd = {"module." + k: v for k, v in first.net.state_dict().items()}
    torch.save({key: sd, "epoch": 0}, tmp_path / "ckpt.tar")
    m = glue.member(tmp_path / "ckpt.tar", repo=src, maxdisp=MAXDISP)
    if name == "pcwnet":
        m._align = False  # compare with the upstream code as it runs today
    for a, b in zip(first.net.state_dict().values(), m.net.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    h, w = (256, 512) if name == "psmnet" else (64, 128)
    left, right = torch.randn(1, 3, h - 5, w - 7), torch.randn(1, 3, h - 5, w - 7)
    with torch.inference_mode():
        vol = m(left, right)
    assert vol.shape == (1, MAXDISP, h - 5, w - 7)
    torch.testing.assert_close(vol.sum(1), torch.ones(1, h - 5, w - 7))
    # the upstream eval output on the padded input, cropped like the member crops
    from midas_loss.adapters.compat import no_cuda

    lp = torch.nn.functional.pad(left, (0, 7, 5, 0))
    rp = torch.nn.functional.pad(right, (0, 7, 5, 0))
    with no_cuda(), torch.no_grad():
        if name == "pcwnet":
            with pcwnet.cpu_compat(module=m.module):
                out = m.net(lp, rp)[1][0]
        else:
            out = m.net(lp, rp)
            out = out[-1] if isinstance(out, list) else out
    out = out.reshape(1, h, w)[:, 5:, : w - 7]
    torch.testing.assert_close(soft_argmin(vol), out, atol=1e-3, rtol=1e-4)
