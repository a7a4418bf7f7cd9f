"""``midas-loss generate --target adl``: ADL's target cached from the labels alone (CPU, tiny list).

The files must be ``adl_target`` of each full label, resumable with the same settings and
refused with others, never taken for another target's cache (either way), and the options
that ADL would ignore are refused by name, as are the dense distillation targets.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("PIL")

from test_generate import cache_files, make_dataset, one_thread, write_ensemble

from midas_loss.adl import ADLTarget, adl_target
from midas_loss.cli import main as cli_main
from midas_loss.cli.generate import ADL_OPTIONS, MIDAS_OPTIONS
from midas_loss.distillation import DistillationTarget
from midas_loss.io import (
    load_target,
    read_disparity,
    read_metadata,
    save_target,
    write_pfm,
)
from midas_loss.io.cache import cached_target
from midas_loss.kernels.launches import OpCounter
from midas_loss.offline.generate import generate_targets
from midas_loss.offline.stages import WriteSettings, build_label_target, finish_target

NUM_BINS = 24  # the tiny ensemble's D (test_generate.NUM_BINS), so that both targets share the list
N_PAIRS = 5
SIZE = (20, 27)
RNG = np.random.default_rng(0)  # re-seeded per test by conftest


def adl_labels(rng: np.random.Generator, size: tuple[int, int] = SIZE) -> np.ndarray:
    """A label with depth edges (three levels, 3 to 16 bins apart, so windows hold one to three
    clusters), noise, and invalid labels of every kind (inf, nan, 0, negative, D - 1 and
    beyond), some at the image's left and right edges."""
    h, w = size
    levels = np.array([3.0, 10.0, 19.0])
    cols = np.arange(w)
    region = (cols // 5 + np.arange(h)[:, None] // 7) % 3
    d = levels[region] + rng.uniform(-1.2, 1.2, (h, w))
    spots = rng.random((h, w)) < 0.1  # lone labels anywhere in the range
    d[spots] = rng.uniform(1.0, NUM_BINS - 1.5, int(spots.sum()))
    flat = d.reshape(-1)
    bad = rng.choice(flat.size, 12, replace=False)
    flat[bad] = [np.inf, np.nan, 0.0, -2.0, NUM_BINS - 1.0, NUM_BINS - 0.5, NUM_BINS, NUM_BINS + 7.0] + [0.0] * 4
    d[0, 0], d[1, w - 1], d[2, 1] = np.inf, NUM_BINS + 3.0, 0.0
    return d.astype(np.float32)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    """The tiny list of test_generate (images for the MIDAS runs) with ADL-shaped labels."""
    root = tmp_path_factory.mktemp("adl")
    lst = make_dataset(root, n=N_PAIRS, size=SIZE)
    rng = np.random.default_rng(7)
    for line in lst.read_text().splitlines()[1:]:
        write_pfm(root / line.split()[2], adl_labels(rng))
    return root, lst, write_ensemble(root)


def adl_args(lst: Path, root: Path, out: Path, *extra: str) -> list[str]:
    return [
        "generate", "--list", str(lst), "--root", str(root), "--out", str(out),
        "--target", "adl", "--num-bins", str(NUM_BINS), "--workers", "0", "--no-progress", *extra,
    ]


def quiet(**kw: object) -> dict[str, object]:
    return {"progress": False, "log": lambda m: None, **kw}


def disparities(lst: Path) -> list[str]:
    return [line.split()[2] for line in lst.read_text().splitlines()[1:]]


def test_cli_files_are_adl_target_of_the_full_label(data, tmp_path: Path, capsys) -> None:
    root, lst, _ = data
    out = tmp_path / "adl"
    with one_thread():
        rc = cli_main(adl_args(lst, root, out, "--dtype", "float32"))
    err = capsys.readouterr().err
    assert rc == 0, err
    assert f"{N_PAIRS} done, 0 skipped, 0 failed" in err
    assert "K=9 slots" in err and "label-only pixels" in err and "isolated label" not in err
    assert "from the labels alone: no ensemble, no image read" in err
    files = cache_files(out)
    assert [f.relative_to(out).as_posix() for f in files] == sorted(
        d.replace(".pfm", ".npz") for d in disparities(lst)
    )
    multi = 0
    for dp in disparities(lst):
        label = torch.from_numpy(read_disparity(root / dp))
        expected = adl_target(label[None], NUM_BINS)[0]
        got = load_target(out / dp.replace(".pfm", ".npz"))
        torch.testing.assert_close(got, expected, rtol=0, atol=0)
        multi += int(((got[:, 0] > 0).sum(0) > 1).sum())
        meta = read_metadata(out / dp.replace(".pfm", ".npz"))
        assert meta["settings"] == {
            "target": "adl",
            "preset": None,
            "hparams": ADLTarget(NUM_BINS).hparams,
            "num_bins": NUM_BINS,
            "dtype": "float32",
        }
        assert meta["num_bins"] == NUM_BINS and meta["num_slots"] == 9 and meta["members"] == []
        assert meta["image_size"] == list(SIZE) and "padded_size" not in meta
        assert meta["source"]["disparity"] == dp
    assert multi > 50  # the labels' edges give multi-modal windows: the comparison is not trivial


def test_float16_files_and_options_reach_the_target(data, tmp_path: Path) -> None:
    root, lst, _ = data
    out = tmp_path / "adl"
    with one_thread():
        rc = cli_main(adl_args(lst, root, out, "--window", "5", "--radius", "2", "--top-k", "2", "--limit", "2"))
    assert rc == 0
    target = ADLTarget(NUM_BINS, window=5, radius=2.0, top_k=2)
    for dp in disparities(lst)[:2]:
        label = torch.from_numpy(read_disparity(root / dp))
        expected = target(None, label[None])[0].half().float()
        torch.testing.assert_close(load_target(out / dp.replace(".pfm", ".npz")), expected, rtol=0, atol=0)
        assert read_metadata(out / dp.replace(".pfm", ".npz"))["settings"]["hparams"] == target.hparams


def test_no_image_is_read(data, tmp_path: Path) -> None:
    """The label is all ADL's target needs: a list whose images do not exist generates."""
    root, lst, _ = data
    bare = tmp_path / "labels_only.txt"
    bare.write_text("".join(f"missing/{i}_L.png missing/{i}_R.png {dp}\n" for i, dp in enumerate(disparities(lst))))
    with one_thread():
        s = generate_targets(bare, tmp_path / "c", None, root=root, target=ADLTarget(NUM_BINS), **quiet())
    assert (s.done, s.failed) == (N_PAIRS, [])
    assert s.inference_seconds == 0 and s.target == "adl"
    assert "isolated label" not in s.format()


def test_resume_skips_same_settings_and_stops_on_others(data, tmp_path: Path) -> None:
    root, lst, _ = data
    out = tmp_path / "adl"
    run = quiet(root=root)
    with one_thread():
        s = generate_targets(lst, out, None, target=ADLTarget(NUM_BINS), limit=2, **run)
        assert (s.done, s.skipped) == (2, 0)
        before = {f: f.read_bytes() for f in cache_files(out)}
        s = generate_targets(lst, out, None, target=ADLTarget(NUM_BINS), **run)
        assert (s.done, s.skipped, s.failed) == (N_PAIRS - 2, 2, [])
        assert all(f.read_bytes() == b for f, b in before.items())
        s = generate_targets(lst, out, None, target=ADLTarget(NUM_BINS), **run)
        assert (s.done, s.skipped) == (0, N_PAIRS)
        for other, why in (
            ({"target": ADLTarget(NUM_BINS, window=5)}, "differ in hparams"),
            ({"target": ADLTarget(NUM_BINS, scale=0.5)}, "differ in hparams"),
            ({"target": ADLTarget(NUM_BINS + 8)}, "differ in num_bins"),
            ({"target": ADLTarget(NUM_BINS), "dtype": "float32"}, "differ in dtype"),
        ):
            with pytest.raises(ValueError, match=rf"{N_PAIRS} such as .*: {why}.*--overwrite"):
                generate_targets(lst, out, None, **other, **run)
        s = generate_targets(lst, out, None, target=ADLTarget(NUM_BINS, window=5), overwrite=True, **run)
    assert s.done == N_PAIRS
    assert all(read_metadata(f)["settings"]["hparams"]["window"] == 5 for f in cache_files(out))


def _strip_target(path: Path) -> None:
    """Rewrite a cache file as midas-loss wrote it before its settings named the target."""
    meta = read_metadata(path)
    del meta["settings"]["target"]
    save_target(path, load_target(path), meta, dtype=meta["settings"]["dtype"])


def test_a_cache_of_one_target_is_never_taken_for_another(data, tmp_path: Path) -> None:
    root, lst, spec = data
    run = quiet(root=root, limit=2)
    midas, adl = tmp_path / "midas", tmp_path / "adl"
    with one_thread():
        generate_targets(lst, midas, spec, **run)
        generate_targets(lst, adl, None, target=ADLTarget(NUM_BINS), **run)
        assert {cached_target(read_metadata(f)) for f in cache_files(midas)} == {"midas"}
        assert {cached_target(read_metadata(f)) for f in cache_files(adl)} == {"adl"}
        with pytest.raises(ValueError, match=r"2 such as .*: made for the 'midas' target, not 'adl'"):
            generate_targets(lst, midas, None, target=ADLTarget(NUM_BINS), **run)
        with pytest.raises(ValueError, match=r"2 such as .*: made for the 'adl' target, not 'midas'"):
            generate_targets(lst, adl, spec, **run)
        # files of midas-loss before the target was recorded are MIDAS's: resumed by MIDAS ...
        for f in cache_files(midas):
            _strip_target(f)
            assert cached_target(read_metadata(f)) == "midas"
        s = generate_targets(lst, midas, spec, **run)
        assert (s.done, s.skipped) == (0, 2)
        # ... and never by ADL
        with pytest.raises(ValueError, match=r"made for the 'midas' target, not 'adl'"):
            generate_targets(lst, midas, None, target=ADLTarget(NUM_BINS), **run)
    assert cached_target(None) is None and cached_target({"format": "x"}) is None


def test_dry_run_plans_from_the_labels(data, tmp_path: Path) -> None:
    root, lst, _ = data
    logs: list[str] = []
    s = generate_targets(lst, tmp_path / "c", None, root=root, target=ADLTarget(NUM_BINS), dry_run=True,
                         progress=False, log=logs.append)
    assert s.dry_run and s.done == 0 and not (tmp_path / "c").exists()
    assert any(f"{N_PAIRS} to generate" in m for m in logs)
    assert any("20x27 sample, K=9 slots" in m for m in logs)


#: A value for every option of the other target (each must be refused by name).
_VALUES = {
    "--ensemble": ["SPEC"], "--preset": ["paper"], "--eps": ["0.1"], "--sigma": ["0.1"],
    "--min-pts": ["2"], "--label-weight": ["1"], "--label-scale": ["0.8"], "--max-modes": ["none"],
    "--max-clusters": ["5"], "--keep-noise": [], "--pad-to": ["32"], "--precision": ["fp32"],
    "--normalize": ["imagenet"], "--target-device": ["auto"], "--target-workers": ["0"],
    "--num-bins": ["24"], "--window": ["9"], "--center-weight": ["0.8"], "--scale": ["0.8"],
    "--top-k": ["none"],
}


def test_every_option_of_the_other_target_has_a_refusal_case() -> None:
    assert set(_VALUES) == set(MIDAS_OPTIONS) | set(ADL_OPTIONS)
    assert not set(MIDAS_OPTIONS) & set(ADL_OPTIONS)


@pytest.mark.parametrize("option", MIDAS_OPTIONS)
def test_adl_refuses_what_only_midas_uses(data, tmp_path: Path, capsys, option: str) -> None:
    """Even given with its default value: the option would be ignored."""
    root, lst, spec = data
    value = [spec] if option == "--ensemble" else _VALUES[option]
    rc = cli_main(adl_args(lst, root, tmp_path / "o", option, *value))
    err = capsys.readouterr().err
    assert rc == 2 and f"error: {option}: not used by --target adl" in err, err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("option", ADL_OPTIONS[1:])
def test_midas_refuses_what_only_adl_uses(data, tmp_path: Path, capsys, option: str) -> None:
    root, lst, spec = data
    base = ["generate", "--list", str(lst), "--root", str(root), "--out", str(tmp_path / "o"), "--ensemble", spec]
    rc = cli_main([*base, option, *_VALUES[option]])
    err = capsys.readouterr().err
    assert rc == 2 and f"error: {option}: not used by --target midas" in err, err
    rc = cli_main([*base, "--num-bins", "24"])
    assert rc == 2 and "--num-bins: not used by --target midas" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_missing_ensemble_or_bins_and_dense_targets(data, tmp_path: Path, capsys) -> None:
    root, lst, spec = data
    base = ["generate", "--list", str(lst), "--root", str(root), "--out", str(tmp_path / "o")]
    assert cli_main(base) == 2
    assert "--ensemble: expected with --target midas" in capsys.readouterr().err
    assert cli_main([*base, "--target", "adl"]) == 2
    assert "--num-bins: expected with --target adl" in capsys.readouterr().err
    for name in ("kd", "average", "entropy", "confidence"):
        assert cli_main([*base, "--ensemble", spec, "--target", name]) == 2
        err = capsys.readouterr().err
        assert f"--target: expected one of midas, adl, got {name!r}" in err
        assert "dense" in err and f"OnlineTarget(members, num_bins=D, target=DistillationTarget({name!r}))" in err
    assert cli_main([*base, "--target", "adl", "--num-bins", "0"]) == 2
    assert "num_bins" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_library_refusals(data, tmp_path: Path) -> None:
    root, lst, spec = data
    out = tmp_path / "o"
    adl = ADLTarget(NUM_BINS)
    with pytest.raises(ValueError, match=r"ensemble: expected None, since ADLTarget is built from the label alone"):
        generate_targets(lst, out, spec, root=root, target=adl)
    with pytest.raises(ValueError, match=r"target: expected ADLTarget\(num_bins=D\).*got num_bins=None"):
        generate_targets(lst, out, None, root=root, target=ADLTarget())
    for arg, value in (("pad_to", 16), ("precision", "bf16"), ("normalize", "unit"),
                       ("target_device", "cpu"), ("target_workers", 0), ("max_in_flight", 2)):
        with pytest.raises(ValueError, match=rf"^{arg}: expected its default .*\(it would be ignored\), got {value!r}"):
            generate_targets(lst, out, None, root=root, target=adl, **{arg: value})
    with pytest.raises(ValueError, match=r"dense DistillationTarget.*0\.4 GB.*OnlineTarget\(members"):
        generate_targets(lst, out, spec, root=root, target=DistillationTarget("average"))
    with pytest.raises(ValueError, match=r"ensemble: expected the members .* for the MidasTarget target, got None"):
        generate_targets(lst, out, None, root=root)
    assert not out.exists()


def test_a_crop_differs_from_the_cached_full_image_only_at_its_border_columns() -> None:
    """What docs/generation.md states: ADL's release builds the target on the training crop
    (reflect padding at the crop's edges), the cache on the full image; the two agree except
    in the window // 2 columns at the crop's left and right edges."""
    label = torch.from_numpy(adl_labels(RNG, (12, 64)))
    full = adl_target(label[None], NUM_BINS)[0]
    for left, width in ((5, 30), (17, 40), (0, 33)):
        crop = adl_target(label[None, :, left : left + width], NUM_BINS)[0]
        cached = full[..., left : left + width]
        torch.testing.assert_close(cached[..., 4:-4], crop[..., 4:-4], rtol=0, atol=0)
        border = (cached != crop).any(0).any(0)  # (h, width): pixels whose parameters differ
        assert border[:, 4:-4].sum() == 0
        if left > 0:
            assert border.any()  # the control: edges hold other labels than their reflection


@pytest.mark.parametrize("size", [(4, 16), (24, 40)])
def test_per_image_stage_ops_do_not_grow_with_the_image(size: tuple[int, int], monkeypatch: pytest.MonkeyPatch) -> None:
    """What docs/generation.md states: under the device schedule one image's label-only stages
    cost adl_target's 621 ATen operations (tests/test_adl.py) plus 6 around it (the label to the
    device, the result back to the host) and 16 for the stored form and its statistics (two host syncs)."""
    label = torch.from_numpy(adl_labels(np.random.default_rng(3), size))
    ws = WriteSettings({}, "float16", 6, None, [], None, None, None)
    target = ADLTarget(NUM_BINS)
    with one_thread():
        cpu = build_label_target(target, label, torch.device("cpu"))
        monkeypatch.setenv("MIDAS_SCHEDULE", "device")
        with OpCounter() as build:
            params = build_label_target(target, label, torch.device("cpu"))
        with OpCounter() as finish:
            finish_target(params, ws)
    torch.testing.assert_close(params, cpu)  # the CPU may run a compiled kernel (last bits of mu)
    assert (build.total, build.syncs) == (627, 0), build.by_name
    assert (finish.total, finish.syncs) == (16, 2), finish.by_name
