"""Time and peak memory of the disparity estimators; prints a table.

    python benchmarks/estimators_table.py [--threads 1] [--repeats 3] [--shapes 1x192x256x512 ...]
    MIDAS_ADL=/path/to/xxxupeng/ADL python benchmarks/estimators_table.py   # adds the authors' DME

Variants, each on the same float32 multi-modal volume (three Laplacian modes per pixel):

* ``dme``: :func:`midas_loss.estimators.dme` (``check_values=False``).
* ``straightforward``: the same rule with (D+1)-wide index volumes and a grouped conv1d blur
  (``bench_estimators.straightforward_dme``), the comparison point.
* ``authors``: the ADL release's ``dominant_modal_estimator``, only when ``MIDAS_ADL`` names a
  checkout (nothing of it is stored in this repository).
* ``soft_argmin`` and ``argmax`` for scale.

Time is the minimum wall time over ``--repeats`` rounds that call every variant in turn (so a
busy machine slows all variants alike), after one warm-up call each. Peak memory is measured
in a fresh subprocess per (shape, variant) and is the growth of the process's
resident set during one call above what was resident before it (the input volume included
before): glibc's free lists are trimmed (``malloc_trim``) and the kernel's high-water mark
``VmHWM`` is reset (``/proc/self/clear_refs``) just before the call, and ``VmHWM`` is read just
after it. It counts every byte the call touches (PyTorch's temporaries and the output), on CPU
and Linux only. Ratios are against ``dme`` within the same run. ``max|diff|`` and ``px >1e-4`` compare each
DME variant's output with ``dme``'s (the volumes' constant floor makes nearly flat stretches,
where a float32 blur's rounding picks other windows: see :func:`midas_loss.estimators.dme`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path[:0] = [ROOT, HERE]  # the package and bench_estimators.py


def _variants(num_bins: int) -> dict:
    from bench_estimators import straightforward_dme

    from midas_loss.estimators import argmax_disparity, dme, soft_argmin

    fns = {
        "dme": lambda x: dme(x, check_values=False),
        "straightforward": straightforward_dme,
    }
    if os.environ.get("MIDAS_ADL"):
        import importlib.util

        path = os.path.join(
            os.environ["MIDAS_ADL"], "disparity_estimators", "disparity_estimator.py"
        )
        spec = importlib.util.spec_from_file_location("_adl_estimator", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        estimator = module.dominant_modal_estimator(num_bins)
        fns["authors"] = lambda x: estimator(x)[:, 0]
    fns["soft_argmin"] = lambda x: soft_argmin(x, check_values=False)
    fns["argmax"] = lambda x: argmax_disparity(x, check_values=False)
    return fns


def _child(variant: str, shape: tuple[int, int, int, int], threads: int) -> None:
    """Peak memory of one call of one variant, in this fresh process."""
    import torch
    from _memory import peak_extra_mib
    from bench_estimators import multimodal_volume

    torch.set_num_threads(threads)
    fn = _variants(shape[1])[variant]
    x = multimodal_volume(*shape)
    with torch.no_grad():
        fn(x)  # warm-up (one-time allocations, kernel caches)
        out, peak = peak_extra_mib(lambda: fn(x))
    del out
    print(json.dumps({"peak_mib": peak}))


def _peak(variant: str, shape: str, threads: int) -> float:
    cmd = [
        sys.executable,
        os.path.abspath(__file__),
        "--child",
        variant,
        shape,
        "--threads",
        str(threads),
    ]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"{variant} {shape}: {res.stderr.strip()[-500:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])["peak_mib"]


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--shapes", nargs="+", default=["1x192x64x128", "1x192x128x256", "1x192x256x512"]
    )
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child[0], tuple(int(s) for s in args.child[1].split("x")), args.threads)
        return
    import torch
    from bench_estimators import multimodal_volume

    torch.set_num_threads(args.threads)
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line(args.threads))
    print(
        f"torch {torch.__version__}, {args.threads} thread(s); time: min over {args.repeats} "
        "interleaved rounds; peak: resident-set growth during one call (fresh process)"
    )
    header = (
        f"{'shape (B, D, H, W)':<20} {'variant':<16} {'time s':>8} {'x dme':>7} "
        f"{'peak MiB':>9} {'x dme':>7} {'max|diff|':>10} {'px >1e-4':>9}"
    )
    print(header)
    print("-" * len(header))
    for shape in args.shapes:
        dims = tuple(int(s) for s in shape.split("x"))
        fns = _variants(dims[1])
        x = multimodal_volume(*dims)
        times: dict[str, list[float]] = {k: [] for k in fns}
        outs = {}
        with torch.no_grad():
            for k, fn in fns.items():
                outs[k] = fn(x)  # warm-up
            for _ in range(args.repeats):
                for k, fn in fns.items():
                    start = time.perf_counter()
                    fn(x)
                    times[k].append(time.perf_counter() - start)
        peaks = {k: _peak(k, shape, args.threads) for k in fns}
        t0, m0 = min(times["dme"]), peaks["dme"]
        for k in fns:
            t = min(times[k])
            if k in ("dme", "straightforward", "authors"):
                diff = (outs[k].float() - outs["dme"].float()).abs()
                err = f"{float(diff.max()):>10.2e} {int((diff > 1e-4).sum()):>9d}"
            else:
                err = f"{'-':>10} {'-':>9}"
            m_ratio = peaks[k] / m0 if m0 > 0 else float("nan")
            print(
                f"{shape:<20} {k:<16} {t:>8.3f} {t / t0:>7.2f} {peaks[k]:>9.1f} {m_ratio:>7.2f} {err}"
            )


if __name__ == "__main__":
    main()
