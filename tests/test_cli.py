"""The midas-loss command line (argparse; the end-to-end runs are in test_generate*.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from midas_loss import cli
from midas_loss._version import __version__
from midas_loss.cli.generate import target_kwargs

pytest.importorskip("PIL")
from test_generate import generate_args, make_dataset, run_cli, write_ensemble


def test_parser_maps_options_to_target_kwargs() -> None:
    args = cli.build_parser().parse_args(
        [
            "generate",
            "--list",
            "l",
            "--out",
            "o",
            "--ensemble",
            "e.py:f",
            "--preset",
            "official",
            "--radius",
            "2.5",
            "--min-pts",
            "3",
            "--max-modes",
            "none",
            "--max-clusters",
            "5",
            "--label-scale",
            "0.7",
        ]
    )
    assert target_kwargs(args) == {
        "preset": "official",
        "radius": 2.5,
        "min_pts": 3,
        "label_scale": 0.7,
        "max_modes": None,
        "max_clusters": 5,
    }
    assert (
        args.pad_to == 32
        and args.precision == "fp32"
        and args.dtype == "float16"
        and args.workers == 2
    )
    bare = cli.build_parser().parse_args(
        ["generate", "--list", "l", "--out", "o", "--ensemble", "e.py:f"]
    )
    assert target_kwargs(bare) == {}  # MidasTarget's own defaults


def test_parser_rejects_bad_values(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli.main(
            ["generate", "--list", "l", "--out", "o", "--ensemble", "e:f", "--max-modes", "many"]
        )
    assert "expected an integer or 'none', got 'many'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(
            ["generate", "--list", "l", "--out", "o", "--ensemble", "e:f", "--precision", "fp8"]
        )
    with pytest.raises(SystemExit):
        cli.main([])
    with pytest.raises(SystemExit):
        cli.main(["--version"])
    assert __version__ in capsys.readouterr().out


def test_errors_exit_2_with_message(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lst = make_dataset(tmp_path, n=1)
    rc = cli.main(
        generate_args(lst, tmp_path, tmp_path / "o", "no_such_module_xyz:fn", "--no-progress")
    )
    assert rc == 2 and "cannot import module 'no_such_module_xyz'" in capsys.readouterr().err
    rc = cli.main(
        ["generate", "--list", str(tmp_path / "missing.txt"), "--out", "o", "--ensemble", "a:b"]
    )
    assert rc == 2 and "missing.txt" in capsys.readouterr().err


def test_dry_run_with_progress_in_process(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lst = make_dataset(tmp_path, n=2)
    spec = write_ensemble(tmp_path)
    rc = cli.main(
        generate_args(lst, tmp_path, tmp_path / "o", spec, "--dry-run")
    )
    err = capsys.readouterr().err
    assert (
        rc == 0 and "2 to generate" in err and "(dry run)" in err and not (tmp_path / "o").exists()
    )


def test_python_dash_m_entry_point(tmp_path: Path) -> None:
    lst = make_dataset(tmp_path, n=2)
    spec = write_ensemble(tmp_path)
    r = run_cli(
        generate_args(
            lst, tmp_path, tmp_path / "o", spec, "--limit", "1", "--max-clusters", "4",
            "--workers", "0", "--target-device", "device",  # one process: the entry point is tested
        )
    )
    assert r.returncode == 0, r.stderr
    assert "1 done" in r.stderr
    files = list((tmp_path / "o").rglob("*.npz"))
    assert len(files) == 1
    from midas_loss.io import read_target_shape

    assert read_target_shape(files[0]) == (4, 3, 20, 27)  # padded to max_clusters slots


def test_keep_noise_flag_maps_to_drop_noise_false() -> None:
    from midas_loss.cli import build_parser

    base = ["generate", "--list", "l.txt", "--out", "o", "--ensemble", "e.py:f"]
    assert "drop_noise" not in target_kwargs(build_parser().parse_args(base))
    kw = target_kwargs(build_parser().parse_args([*base, "--keep-noise", "--max-modes", "none"]))
    assert kw["drop_noise"] is False and kw["max_modes"] is None
