"""One cache for one SceneFlow copy, and the start-up check of a cache against a training run.

Fake caches are written with the writer ``midas-loss generate`` uses (``offline.stages.write_target``,
so the metadata has its keys), in the GwcNet/PCWNet layout (``disparity/TRAIN/...``) and in
PSMNet's (``frames_disparity``, ``driving_disparity``, ``monkaa_disparity``), and read back through
the other layout's paths.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from midas_loss.adapters import load_crop
from midas_loss.adapters.cachecheck import check_cache
from midas_loss.adapters.keys import (
    AmbiguousTargetError,
    cache_index,
    find_target,
    sample_key,
    target_file,
)
from midas_loss.adapters.patching import main
from midas_loss.io import CacheFileError, save_target, write_filelist
from midas_loss.io.algorithm import TARGET_ALGORITHM
from midas_loss.offline.stages import WriteSettings, write_target

H, W = 6, 8
# (PSMNet path, GwcNet/PCWNet path, key) of one sample per subset
SAMPLES = [
    ("frames_disparity/TRAIN/A/0000/left/0006.pfm", "disparity/TRAIN/A/0000/left/0006.pfm", "TRAIN/A/0000/left/0006"),
    (
        "driving_disparity/15mm_focallength/scene_forwards/slow/left/0001.pfm",
        "disparity/TRAIN/15mm_focallength/scene_forwards/slow/left/0001.pfm",
        "15mm_focallength/scene_forwards/slow/left/0001",
    ),
    (
        "monkaa_disparity/a_rain_of_stones_x2/left/0000.pfm",
        "disparity/TRAIN/a_rain_of_stones_x2/left/0000.pfm",
        "a_rain_of_stones_x2/left/0000",
    ),
]


def _write(cache: Path, rel: str, value: float, *, bins: int = 192, preset: str = "paper") -> Path:
    ws = WriteSettings(  # the algorithm version generate records (io.algorithm)
        settings={"preset": preset, "target_algorithm": TARGET_ALGORITHM[preset]}, dtype="float32", compresslevel=1, pad_to=32, members=["M"],
        slots=None, label_weight=None, label_scale=None,
    )
    params = torch.zeros(2, 3, H, W)
    params[0, 0], params[0, 1], params[0, 2] = 1.0, value, 0.8
    params[1, 2] = 1.0
    path = Path(target_file(cache, rel))
    write_target(str(path), params, bins, {"disparity": rel}, ws)
    return path


def test_keys_are_the_same_in_both_layouts() -> None:
    for psm, gwc, key in SAMPLES:
        assert sample_key(psm) == sample_key(gwc) == key
        assert sample_key("/data/SceneFlow/" + gwc) == key
        assert sample_key(target_file("cache", psm)) == key  # the cache file (.npz) too
    assert sample_key("disparity/TEST/A/0000/left/0006.pfm") != sample_key(SAMPLES[0][1])
    assert sample_key("disparity/TRAIN/A/0000/right/0006.pfm") != sample_key(SAMPLES[0][1])
    for other in ("training/disp_occ_0/000000_10.png", "trainingH/Adirondack/disp0GT.pfm", "a/left/0001.pfm"):
        assert sample_key(other) is None


@pytest.mark.parametrize("generated", ["gwcnet", "psmnet"])
def test_one_cache_serves_both_layouts(generated: str, tmp_path: Path) -> None:
    cache, root = tmp_path / "cache", tmp_path / "SceneFlow"
    for i, (psm, gwc, _) in enumerate(SAMPLES):
        _write(cache, gwc if generated == "gwcnet" else psm, float(i + 1))
    cache_index(cache, refresh=True)
    for i, (psm, gwc, _) in enumerate(SAMPLES):
        # PSMNet's loader: datapath + path; GwcNet's and PCWNet's: the list's relative path
        a = load_crop(cache, str(root) + "/" + psm, root=str(root) + "/", top=1, left=2, height=3, width=4)
        b = load_crop(cache, gwc, top=1, left=2, height=3, width=4)
        assert torch.equal(a, b) and float(a[0, 1, 0, 0]) == i + 1
    # without the sample key a path is found under its mirrored name only
    save_target(target_file(cache, "kitti/disp_occ_0/000000_10.png"), np.zeros((1, 3, H, W), np.float32))
    assert find_target(cache, "kitti/disp_occ_0/000000_10.png").endswith("000000_10.npz")
    with pytest.raises(CacheFileError, match=r"no such cache file for the training sample other/disp_occ_0/000000_10\.png"):
        find_target(cache, "other/disp_occ_0/000000_10.png")


def test_a_key_two_files_carry_is_an_error_not_a_guess(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    psm, gwc, key = SAMPLES[0]
    _write(cache, psm, 1.0)
    _write(cache, gwc, 2.0)
    cache_index(cache, refresh=True)
    assert float(load_crop(cache, psm, top=0, left=0, height=1, width=1)[0, 1]) == 1.0  # its own file first
    assert float(load_crop(cache, gwc, top=0, left=0, height=1, width=1)[0, 1]) == 2.0
    with pytest.raises(AmbiguousTargetError, match=f"2 files of the cache carry the sample key '{key}'"):
        find_target(cache, "other_disparity/TRAIN/A/0000/left/0006.pfm")


def test_check_names_missing_samples_bins_and_presets(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    _write(cache, SAMPLES[0][1], 1.0)
    _write(cache, SAMPLES[1][1], 1.0, bins=96)
    _write(cache, SAMPLES[2][1], 1.0, preset="official")
    missing = [f"disparity/TRAIN/B/{i:04d}/left/0006.pfm" for i in range(5)]
    psmnet_paths = [str(tmp_path) + "/" + p for p, _, _ in SAMPLES]
    report = check_cache(cache, psmnet_paths + missing, root=str(tmp_path) + "/", maxdisp=192, preset="paper")
    problems = report.problems()
    assert len(problems) == 3
    assert "5 of 8 have none" in problems[0] and ", ".join(missing[:3]) + ", ... (5 in all)" in problems[0]
    assert problems[1].startswith("--maxdisp: expected the 96 disparity bins the cache was generated for (1 file(s)")
    assert problems[1].endswith("got --maxdisp 192")
    assert problems[2].startswith("--preset: expected 'official'") and problems[2].endswith("got --preset paper")
    ok = check_cache(cache, [SAMPLES[0][1]], maxdisp=192, preset="paper")
    assert ok.problems() == [] and "1 training samples, all cached" in ok.lines()[0]


def test_check_reads_metadata_only_and_reports_bad_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import zipfile

    cache = tmp_path / "cache"
    good = _write(cache, SAMPLES[0][1], 1.0)
    bad = _write(cache, SAMPLES[1][1], 1.0)
    bad.write_bytes(bad.read_bytes()[:40])  # truncated
    save_target(target_file(cache, SAMPLES[2][1]), np.zeros((1, 3, H, W), np.float32))  # no metadata

    opened: list[str] = []
    real_open = zipfile.ZipFile.open

    def spy(self: zipfile.ZipFile, name: str, *args: object, **kwargs: object) -> object:
        opened.append(str(getattr(name, "filename", name)))
        return real_open(self, name, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(zipfile.ZipFile, "open", spy)
    report = check_cache(cache, [gwc for _, gwc, _ in SAMPLES], maxdisp=192, preset="paper")
    (problem,) = report.problems()
    assert problem.startswith("--midas-cache: 1 cache file(s) of the training samples cannot be used: " + str(bad))
    assert report.bins == {192: (str(good),)}
    assert opened and set(opened) == {"meta.npy"}  # the targets ('arr.npy') are never read
    assert "1 file(s) carry no midas-loss metadata" in report.lines()[-1]
    with pytest.raises(ValueError, match="--midas-cache: expected the folder midas-loss generate --out wrote"):
        check_cache(tmp_path / "nope", [], maxdisp=192, preset="paper")


_LISTFLOW = '''
import os

def dataloader(filepath):
    """Stand-in for PSMNet's walk: every left frame under <datapath>/*disparity*/."""
    disp = []
    for top, _, files in sorted(os.walk(filepath)):
        for f in sorted(files):
            if f.endswith(".pfm"):
                disp.append(os.path.join(top, f))
    return [], [], disp, [], [], []
'''


def test_check_command_lists_the_samples_like_each_repository(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cache, data = tmp_path / "cache", tmp_path / "SceneFlow"
    for _, gwc, _ in SAMPLES:
        _write(cache, gwc, 1.0)
    gwcnet = tmp_path / "GwcNet"
    (gwcnet / "filenames").mkdir(parents=True)
    write_filelist(gwcnet / "filenames" / "sceneflow_train.txt", [(g.replace("disparity", "frames_finalpass").replace(".pfm", ".png"),) * 2 + (g,) for _, g, _ in SAMPLES])
    assert main(["check", "gwcnet", str(gwcnet), "--midas-cache", str(cache)]) == 0
    assert "3 training samples, all cached" in capsys.readouterr().out
    assert main(["check", "pcwnet", str(gwcnet), "--midas-cache", str(cache), "--maxdisp", "96"]) == 2
    assert "got --maxdisp 96" in capsys.readouterr().out
    psmnet = tmp_path / "PSMNet"
    (psmnet / "dataloader").mkdir(parents=True)
    (psmnet / "dataloader" / "listflowfile.py").write_text(_LISTFLOW)
    for psm, _, _ in SAMPLES:
        (data / psm).parent.mkdir(parents=True, exist_ok=True)
        (data / psm).write_bytes(b"")
    (data / "frames_disparity/TRAIN/A/0001/left").mkdir(parents=True)
    (data / "frames_disparity/TRAIN/A/0001/left/0007.pfm").write_bytes(b"")
    assert main(["check", "psmnet", str(psmnet), "--midas-cache", str(cache), "--datapath", str(data)]) == 2
    out = capsys.readouterr().out
    assert "1 of 4 have none" in out and "frames_disparity/TRAIN/A/0001/left/0007.pfm" in out
    assert main(["check", "psmnet", str(psmnet), "--midas-cache", str(cache)]) == 2
    assert "--datapath: expected the SceneFlow folder PSMNet walks, got None" in capsys.readouterr().err
