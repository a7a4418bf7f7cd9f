"""End-to-end tests of offline target generation (CPU, tiny ensemble, a dozen tiny pairs)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

pytest.importorskip("PIL")
from PIL import Image

from midas_loss.cli import main as cli_main
from midas_loss.io import (
    CacheFileError,
    image_to_tensor,
    load_target,
    read_disparity,
    read_image,
    read_metadata,
    write_pfm,
)
from midas_loss.offline.ensemble import load_ensemble
from midas_loss.offline.generate import generate_targets
from midas_loss.offline.inference import pad_to_multiple
from midas_loss.offline.summary import GenerationSummary
from midas_loss.target import MidasTarget

REPO = Path(__file__).resolve().parents[1]
NUM_BINS = 24
N_PAIRS = 12

# The tiny ensemble, written to a file so that the 'path/to/file.py:fn' spec is exercised.
# - ConvMember: a fixed random 3x3 convolution of both images -> softmax over D bins (multi-modal
#   volumes whose values depend on the padding near the borders, like real networks).
# - CoordMember: decodes the left image's red channel (which the alignment test sets to a
#   pixel-coordinate code) and puts all mass in that bin: a per-pixel member that proves rows
#   and columns of the cache are those of the image.
# Test hooks (environment): MIDAS_TEST_DIE_AFTER=n kills the process (os._exit) at the n-th
# image; MIDAS_TEST_LOG=folder appends "rank digest" per image seen, to check sharding.
ENSEMBLE_SOURCE = textwrap.dedent(
    """
    import hashlib, os
    import torch
    from torch import nn

    MEAN, STD = 0.485, 0.229
    _calls = [0]

    class ConvMember(nn.Module):
        def __init__(self, seed, num_bins, temperature):
            super().__init__()
            g = torch.Generator().manual_seed(seed)
            self.conv = nn.Conv2d(6, num_bins, 3, padding=1)
            with torch.no_grad():
                self.conv.weight.copy_(torch.randn(self.conv.weight.shape, generator=g))
                self.conv.bias.copy_(torch.randn(num_bins, generator=g))
            self.temperature = temperature

        def forward(self, left, right):
            x = self.conv(torch.cat((left, right), 1)) * self.temperature
            return [x.softmax(1) * 0.5, x.softmax(1)]  # a list: the last one is used

    class CoordMember(nn.Module):
        def __init__(self, num_bins):
            super().__init__()
            self.num_bins = num_bins

        def forward(self, left, right):
            _calls[0] += 1
            die = os.environ.get("MIDAS_TEST_DIE_AFTER")
            if die and _calls[0] >= int(die):
                os._exit(17)
            log = os.environ.get("MIDAS_TEST_LOG")
            if log:
                digest = hashlib.sha1(left.cpu().numpy().tobytes()).hexdigest()
                with open(os.path.join(log, "rank%s.txt" % os.environ.get("RANK", "0")), "a") as f:
                    f.write(digest + "\\n")
            red = torch.round((left[:, 0] * STD + MEAN) * 255).long().clamp(0, self.num_bins - 1)
            return nn.functional.one_hot(red, self.num_bins).permute(0, 3, 1, 2).to(left.dtype)

    def ensemble():
        return [ConvMember(1, NB, 1.5), ConvMember(2, NB, 2.0), CoordMember(NB), CoordMember(NB)]

    def coord_ensemble():
        return [CoordMember(NB), CoordMember(NB)]
    """
).replace("NB", str(NUM_BINS))


def coord_code(h: int, w: int) -> np.ndarray:
    """The bin the CoordMember finds at pixel (y, x): 1 + (x + 3 y) mod 17 (bins 1..17)."""
    y, x = np.mgrid[0:h, 0:w]
    return 1 + (x + 3 * y) % 17


def make_dataset(
    root: Path, n: int = N_PAIRS, size: tuple[int, int] = (20, 27), seed: int = 0
) -> Path:
    """n random pairs with PFM disparities; red channel of the left image = coord_code.

    Returns the file list path. The label disparity is 21.5 + noise (bins 20..23), so it never
    joins the CoordMember modes (bins 1..17) and, for a few pixels, lies outside [0, D)."""
    rng = np.random.default_rng(seed)
    h, w = size
    lines = []
    for i in range(n):
        sub = root / "frames" / f"scene{i % 3}"
        dsub = root / "disparity" / f"scene{i % 3}"
        sub.mkdir(parents=True, exist_ok=True)
        dsub.mkdir(parents=True, exist_ok=True)
        left = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        left[..., 0] = coord_code(h, w)
        right = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        Image.fromarray(left).save(sub / f"{i:04d}_L.png")
        Image.fromarray(right).save(sub / f"{i:04d}_R.png")
        disp = (21.5 + rng.uniform(-1.5, 1.5, (h, w))).astype(np.float32)
        disp[0, 0] = np.inf  # one invalid pixel
        write_pfm(dsub / f"{i:04d}.pfm", disp, byteorder="little" if i % 2 else "big")
        lines.append(
            f"frames/scene{i % 3}/{i:04d}_L.png frames/scene{i % 3}/{i:04d}_R.png disparity/scene{i % 3}/{i:04d}.pfm"
        )
    lst = root / "list.txt"
    lst.write_text("# tiny test list\n" + "\n".join(lines) + "\n")
    return lst


def write_ensemble(folder: Path) -> str:
    path = folder / "tiny_ensemble.py"
    path.write_text(ENSEMBLE_SOURCE)
    return f"{path}:ensemble"


def cache_files(out: Path) -> list[Path]:
    return sorted(p for p in out.rglob("*") if p.is_file())


def generate_args(lst: Path, root: Path, out: Path, spec: str, *extra: str) -> list[str]:
    """``midas-loss generate`` arguments for a data set of :func:`make_dataset`."""
    return [
        "generate",
        "--list",
        str(lst),
        "--root",
        str(root),
        "--out",
        str(out),
        "--ensemble",
        spec,
        *extra,
    ]


def run_cli(
    args: list[str], env_extra: dict[str, str] | None = None, **kw
) -> subprocess.CompletedProcess:
    env = dict(
        os.environ,
        OMP_NUM_THREADS="1",
        PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
    )
    env.update(env_extra or {})
    return subprocess.run(
        [sys.executable, "-m", "midas_loss", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        **kw,
    )


class one_thread:
    """Run torch single-threaded (the subprocess runs use OMP_NUM_THREADS=1)."""

    def __enter__(self) -> None:
        self.n = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc: object) -> None:
        torch.set_num_threads(self.n)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    root = tmp_path_factory.mktemp("data")
    lst = make_dataset(root)
    return root, lst, write_ensemble(root)


@pytest.fixture(scope="module")
def reference(data: tuple[Path, Path, str], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A clean single-process run, in-process."""
    root, lst, spec = data
    out = tmp_path_factory.mktemp("ref")
    with one_thread():
        s = generate_targets(lst, out, spec, root=root, progress=False, log=lambda m: None)
    assert s.done == N_PAIRS and not s.failed
    return out


def test_cli_run_matches_direct_midas_target(data, tmp_path: Path, capsys) -> None:
    root, lst, spec = data
    out = tmp_path / "cache"
    with one_thread():
        rc = cli_main(generate_args(lst, root, out, spec, "--workers", "0", "--no-progress"))
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "12 done, 0 skipped, 0 failed" in err
    assert "disk estimate" in err and "modes per valid pixel" in err
    files = cache_files(out)
    assert [f.relative_to(out).as_posix() for f in files] == sorted(
        f"disparity/scene{i % 3}/{i:04d}.npz" for i in range(N_PAIRS)
    )
    # Independent recomputation: pad (top, right) by hand, run the members, crop, MidasTarget.
    members = load_ensemble(spec)
    target = MidasTarget()
    for line in lst.read_text().splitlines()[1:4]:
        lp, rp, dp = line.split()
        left = image_to_tensor(read_image(root / lp))[None]
        right = image_to_tensor(read_image(root / rp))[None]
        h, w = left.shape[-2:]
        top, rgt = (-h) % 32, (-w) % 32
        lpad = F.pad(left, (0, rgt, top, 0))
        rpad = F.pad(right, (0, rgt, top, 0))
        with torch.no_grad():
            vols = []
            for m in members:
                v = m.eval()(lpad, rpad)
                v = v[-1] if isinstance(v, list) else v
                vols.append(v[:, :, top:, :w])
            disp = torch.from_numpy(read_disparity(root / dp))[None]
            expected = target(vols, disp)[0].to(torch.float16).float()
        got = load_target(out / dp.replace(".pfm", ".npz"))
        assert got.shape == expected.shape
        torch.testing.assert_close(got, expected, rtol=0, atol=0)
        meta = read_metadata(out / dp.replace(".pfm", ".npz"))
        assert meta["num_bins"] == NUM_BINS and meta["image_size"] == [20, 27]
        assert meta["padded_size"] == [32, 32] and meta["settings"]["pad_to"] == 32
        assert meta["settings"]["hparams"] == target.hparams
        assert meta["settings"]["target_algorithm"] == 2  # the paper preset's, see io/algorithm.py
        assert meta["members"] == ["ConvMember", "ConvMember", "CoordMember", "CoordMember"]
        assert meta["source"]["disparity"] == dp and meta["format_version"] == 1


def test_cache_is_aligned_with_the_image(data, tmp_path: Path) -> None:
    """Two CoordMembers put their (agreeing) mode at the pixel's own code; the label (bins
    20..23) stays alone in slot 0. A row or column shift from the padding (top 12, right 5)
    would move the codes."""
    root, lst, spec = data
    out = tmp_path / "c"
    generate_targets(
        lst,
        out,
        spec.replace(":ensemble", ":coord_ensemble"),
        root=root,
        progress=False,
        log=lambda m: None,
    )
    code = torch.from_numpy(coord_code(20, 27)).float()
    for line in lst.read_text().splitlines()[1:]:
        dp = line.split()[2]
        p = load_target(out / dp.replace(".pfm", ".npz"))
        disp = torch.from_numpy(read_disparity(root / dp))
        assert p.shape[0] == 2
        valid = torch.isfinite(disp) & (disp > 0) & (disp < NUM_BINS)
        assert int((~valid).sum()) == 1  # pixel (0, 0) is inf: empty everywhere
        torch.testing.assert_close(
            p[1, 1][valid], code[valid], rtol=0, atol=0
        )  # the members' cluster
        assert bool((p[1, 0][valid] == 1).all() and (p[1, 2][valid] == 0).all())
        # the label cluster (slot 0) is centred on the label where the label is valid
        valid = torch.isfinite(disp) & (disp > 0) & (disp < NUM_BINS)
        torch.testing.assert_close(p[0, 1][valid], disp[valid].half().float(), rtol=0, atol=0)
        assert bool((p[0, 0][~valid] == 0).all())


def test_misaligned_padding_would_be_caught(data) -> None:
    """Control for the alignment test: cropping the bottom rows (the release's mistake when its
    padding differs from its crop) gives a different code map."""
    code = coord_code(20, 27)
    shifted = coord_code(32, 27)[-20:]
    assert (code != shifted).mean() > 0.5
    _, top, right = pad_to_multiple(torch.zeros(1, 3, 20, 27), 32)
    assert (top, right) == (12, 5)


def test_resume_after_killed_run(data, reference: Path, tmp_path: Path) -> None:
    root, lst, spec = data
    out = tmp_path / "cache"
    # In order (no target workers): each image is written before the next one is read.
    base = generate_args(lst, root, out, spec, "--workers", "0", "--no-progress", "--target-device", "device")
    r = run_cli(base, {"MIDAS_TEST_DIE_AFTER": "20"})  # killed at the 20th member call (10th image)
    assert r.returncode == 17, r.stderr
    partial = [f for f in cache_files(out) if f.suffix == ".npz"]
    assert 0 < len(partial) < N_PAIRS
    for f in partial:  # whatever exists is complete
        load_target(f)
    with one_thread():  # resumed (in this process: what matters is what the killed run left)
        s = generate_targets(lst, out, spec, root=root, progress=False, log=lambda m: None)
    assert (s.done, s.skipped, s.failed) == (N_PAIRS - len(partial), len(partial), [])
    files = cache_files(out)
    ref = cache_files(reference)
    assert [f.relative_to(out) for f in files] == [
        f.relative_to(reference) for f in ref
    ]  # no temp leftovers
    for a, b in zip(files, ref, strict=True):
        assert a.read_bytes() == b.read_bytes()
    with one_thread():  # a third run has nothing to do
        s = generate_targets(lst, out, spec, root=root, progress=False, log=lambda m: None)
    assert (s.done, s.skipped, s.failed) == (0, N_PAIRS, [])


def test_truncated_and_corrupt_files_are_regenerated(data, reference: Path, tmp_path: Path) -> None:
    root, lst, spec = data
    out = tmp_path / "cache"
    with one_thread():
        generate_targets(lst, out, spec, root=root, progress=False, log=lambda m: None, limit=4)
        files = cache_files(out)
        assert len(files) == 4
        data0 = files[0].read_bytes()
        files[0].write_bytes(data0[: len(data0) // 2])  # truncated
        data1 = bytearray(files[1].read_bytes())
        data1[len(data1) // 3] ^= 0xFF  # one flipped byte inside the compressed data
        files[1].write_bytes(bytes(data1))
        with pytest.raises(CacheFileError, match=files[0].name):
            load_target(files[0])
        logs: list[str] = []
        s = generate_targets(lst, out, spec, root=root, progress=False, log=logs.append)
    assert sorted(s.regenerated) == sorted([str(files[0]), str(files[1])])
    assert s.done == N_PAIRS - 2 and s.skipped == 2 and not s.failed
    for a, b in zip(cache_files(out), cache_files(reference), strict=True):
        assert a.read_bytes() == b.read_bytes()


def test_dry_run_limit_settings_mismatch_and_overwrite(data, tmp_path: Path) -> None:
    root, lst, spec = data
    out = tmp_path / "cache"
    logs: list[str] = []
    s = generate_targets(lst, out, spec, root=root, progress=False, log=logs.append, dry_run=True)
    assert s.dry_run and s.done == 0 and not out.exists()
    assert any("12 to generate" in m for m in logs)
    assert any("disk estimate" in m and "20x27" in m for m in logs)
    with one_thread():
        s = generate_targets(lst, out, spec, root=root, progress=False, log=lambda m: None, limit=2)
        assert s.total == 2 and s.done == 2
        assert sum(s.mode_histogram) == s.valid_pixels == 2 * (20 * 27 - 1)  # (0, 0) is invalid
        assert s.mode_histogram[0] == 0
        assert 0 <= s.label_only_pixels <= s.valid_pixels
        other = {"root": root, "progress": False, "log": lambda m: None, "target": {"radius": 2.0}}
        with pytest.raises(ValueError, match=r"other settings.*2 such as .*: differ in hparams"):
            generate_targets(lst, out, spec, **other)
        s = generate_targets(lst, out, spec, **other, limit=2, overwrite=True)
    assert s.done == 2
    assert read_metadata(cache_files(out)[0])["settings"]["hparams"]["radius"] == 2.0


def test_failed_sample_is_reported_and_run_goes_on(data, tmp_path: Path) -> None:
    root, lst, spec = data
    bad = tmp_path / "list.txt"
    lines = lst.read_text().splitlines()[1:4]
    lines.insert(1, "missing_L.png missing_R.png disparity/missing.pfm")
    bad.write_text("\n".join(lines) + "\n")
    with one_thread():
        s = generate_targets(
            bad, tmp_path / "c", spec, root=root, progress=False, log=lambda m: None
        )
    assert s.done == 3 and len(s.failed) == 1 and "missing.npz" in s.failed[0][0]
    assert isinstance(s, GenerationSummary) and "FAILED" in s.format()


def test_stats_definitions() -> None:
    from midas_loss.offline.summary import image_stats

    p = torch.zeros(3, 3, 1, 4)
    p[:, 2] = 1
    p[0, :, 0, 0] = torch.tensor([1.0, 5.0, 0.8])  # bare label point: label-only and isolated
    p[0, :, 0, 1] = torch.tensor([0.7, 5.0, 0.9])  # label with members, no other mode
    p[0, :, 0, 2] = torch.tensor([0.5, 5.0, 0.9])  # label + another mode
    p[1, :, 0, 2] = torch.tensor([0.3, 9.0, 1.0])
    hist, valid, label_only, isolated = image_stats(p, 1.0, 0.8)  # pixel 3: invalid (empty)
    assert hist == [0, 2, 1, 0] and valid == 3 and label_only == 2 and isolated == 1


def test_bad_arguments(data, tmp_path: Path) -> None:
    root, lst, spec = data
    with pytest.raises(ValueError, match="pad_to"):
        generate_targets(lst, tmp_path, spec, root=root, pad_to=0)
    with pytest.raises(ValueError, match="precision"):
        generate_targets(lst, tmp_path, spec, root=root, precision="fp8")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="ensemble"):
        load_ensemble("no_colon")
    with pytest.raises(ValueError, match="does not exist"):
        load_ensemble(str(tmp_path / "nope.py") + ":fn")
    with pytest.raises(ValueError, match="no attribute"):
        load_ensemble(spec.rsplit(":", 1)[0] + ":missing")
    with pytest.raises(TypeError, match=r"single nn\.Module"):
        generate_targets(lst, tmp_path, lambda: torch.nn.Linear(1, 1), root=root)
    with pytest.raises(TypeError, match="target"):
        generate_targets(lst, tmp_path, spec, root=root, target=3)  # type: ignore[arg-type]


def test_module_spec_and_member_list(data, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root, lst, _spec = data
    monkeypatch.syspath_prepend(str(root))
    members = load_ensemble("tiny_ensemble:ensemble")
    assert [type(m).__name__ for m in members][-1] == "CoordMember"
    with one_thread():
        s = generate_targets(
            lst,
            tmp_path / "c",
            members,
            root=root,
            limit=1,
            progress=False,
            log=lambda m: None,
            precision="bf16",
            dtype="float32",
        )
    assert s.done == 1
    meta = read_metadata(cache_files(tmp_path / "c")[0])
    assert meta["settings"]["precision"] == "bf16" and meta["settings"]["dtype"] == "float32"
    assert meta["settings"]["ensemble"] == "[ConvMember, ConvMember, CoordMember, CoordMember]"


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_device_gives_the_cpu_bytes(data, tmp_path: Path) -> None:
    """With one-hot members (no floating-point sensitivity) a GPU run writes the CPU bytes."""
    root, lst, spec = data
    spec = spec.replace(":ensemble", ":coord_ensemble")
    for dev in ("cpu", "cuda"):
        s = generate_targets(
            lst,
            tmp_path / dev,
            spec,
            root=root,
            device=dev,
            limit=3,
            progress=False,
            log=lambda m: None,
        )
        assert s.done == 3
    for a, b in zip(cache_files(tmp_path / "cpu"), cache_files(tmp_path / "cuda"), strict=True):
        assert a.read_bytes() == b.read_bytes()
