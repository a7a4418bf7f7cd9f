"""Target cache formats compared: file size, write time, full read, crop read, crop peak memory.

Targets are real ``MidasTarget`` outputs (default hyper-parameters) for a synthetic scene: a
slanted background with discs in front, 4 members whose volumes are discretised Laplacians
around the (member-perturbed) disparity, with a second mode at the occluded background near
disc edges and a small noise floor. Sizes are measured at ``--size`` and also scaled to a
SceneFlow image (540×960: per-pixel content, so size and time scale with the pixel count).

Columns: MB (file size), ratio (raw / file), write (ms, incl. fsync where the writer does it),
read (full decode to float32, ms), crop (a (H/2)×(W/2) window, ms), crop peak (MB, the
largest traced allocation peak during the crop read: tracemalloc sees Python and NumPy
buffers, which is all these readers allocate). Timings: best of ``--repeat``, one thread.

    python benchmarks/cache_table.py            # 270x480, D=96
    python benchmarks/cache_table.py --size 540 960 --bins 192   # needs ~6 GB RAM
"""

from __future__ import annotations

import argparse
import bz2
import lzma
import os
import tempfile
import time
import tracemalloc
import zlib
from collections.abc import Callable

import numpy as np
import torch

from midas_loss.io import load_target, save_target
from midas_loss.target import MidasTarget


def synthetic_target(h: int, w: int, d: int, members: int = 4, seed: int = 0) -> np.ndarray:
    g = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    back = (0.15 * d + 0.1 * d * xx / w + 0.05 * d * yy / h).astype(np.float32)
    disp = back.copy()
    for _ in range(6):
        cy, cx, r = g.uniform(0, h), g.uniform(0, w), g.uniform(0.08, 0.25) * h
        m = (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
        disp[m] = g.uniform(0.3, 0.8) * d + g.uniform(-0.02, 0.02) * (xx[m] - cx)
    edge = np.zeros((h, w), bool)
    jump = np.abs(np.diff(disp, axis=1)) > 2
    edge[:, 1:] |= jump
    edge[:, :-1] |= jump
    for _ in range(3):
        edge[:, 1:] |= edge[:, :-1].copy()
    bins = torch.arange(d, dtype=torch.float32).view(1, d, 1, 1)
    vols = []
    for _m in range(members):
        mu = torch.from_numpy(disp + g.normal(0, 0.4, (h, w)).astype(np.float32))[None, None]
        b = torch.from_numpy(g.uniform(0.6, 1.6, (h, w)).astype(np.float32))[None, None]
        p = torch.exp(-(bins - mu).abs() / b)
        second = torch.exp(-(bins - torch.from_numpy(back)[None, None]).abs() / 1.0)
        wsec = torch.from_numpy((edge * g.uniform(0.1, 0.5, (h, w))).astype(np.float32))[None, None]
        p = p / p.sum(1, keepdim=True) * (1 - wsec) + second / second.sum(1, keepdim=True) * wsec
        p = p + torch.from_numpy(g.uniform(0, 2e-4, (1, d, h, w)).astype(np.float32))
        vols.append(p / p.sum(1, keepdim=True))
    with torch.inference_mode():
        params = MidasTarget()(vols, torch.from_numpy(disp)[None])
    return params[0].numpy()


def best(fn: Callable[[], object], repeat: int) -> float:
    t = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        t = min(t, time.perf_counter() - t0)
    return t


def peak_mb(fn: Callable[[], object]) -> float:
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 1e6


def shuffle(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a.view(np.uint8).reshape(-1, a.itemsize).T).tobytes()


def unshuffle(raw: bytes, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    b = np.frombuffer(raw, np.uint8).reshape(dtype.itemsize, -1)
    return np.ascontiguousarray(b.T).view(dtype).reshape(shape)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--size", type=int, nargs=2, default=(270, 480))
    ap.add_argument("--bins", type=int, default=96)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line(1))
    h, w = args.size
    t0 = time.perf_counter()
    p32 = synthetic_target(h, w, args.bins)
    a = p32.astype(np.float16)
    k = a.shape[0]
    nmodes = (a[:, 0] > 0).sum(0)
    print(
        f"target {tuple(a.shape)} float16 from MidasTarget() in {time.perf_counter() - t0:.1f} s; "
        f"modes/pixel histogram: {np.bincount(nmodes.ravel(), minlength=k + 1).tolist()}"
    )
    ch, cw, top, left = h // 2, w // 2, h // 4, w // 3
    crop = (top, left, ch, cw)
    ref_crop = a[:, :, top : top + ch, left : left + cw].astype(np.float32)
    d = tempfile.mkdtemp()
    rows = []

    def add(
        name: str,
        path: str,
        write: Callable[[], object],
        read: Callable[[], np.ndarray],
        read_crop: Callable[[], np.ndarray],
    ) -> None:
        tw = best(write, args.repeat)
        full = read()
        assert np.array_equal(np.asarray(full, np.float32), a.astype(np.float32)), name
        assert np.array_equal(np.asarray(read_crop(), np.float32), ref_crop), name
        rows.append(
            (
                name,
                os.path.getsize(path),
                tw,
                best(read, args.repeat),
                best(read_crop, args.repeat),
                peak_mb(read_crop),
            )
        )

    f = os.path.join(d, "a.npz")
    for lvl in (6, 1, 0):
        add(
            f"npz DEFLATE-{lvl} (save_target)" if lvl else "npz stored (save_target, level 0)",
            f,
            lambda lvl=lvl: save_target(f, a, {"x": 1}, compresslevel=lvl),
            lambda: load_target(f).numpy(),
            lambda: load_target(f, crop=crop).numpy(),
        )
    f2 = os.path.join(d, "b.npz")
    add(
        "np.savez_compressed (authors)",
        f2,
        lambda: np.savez_compressed(f2, arr=a),
        lambda: np.load(f2)["arr"].astype(np.float32),
        lambda: np.load(f2)["arr"][:, :, top : top + ch, left : left + cw].astype(np.float32),
    )
    f3 = os.path.join(d, "c.npy")
    add(
        "raw .npy + mmap crop",
        f3,
        lambda: np.save(f3, a),
        lambda: np.load(f3).astype(np.float32),
        lambda: np.load(f3, mmap_mode="r")[:, :, top : top + ch, left : left + cw].astype(
            np.float32
        ),
    )
    for cname, comp, dec in (
        ("byte-shuffle + DEFLATE-6", lambda b: zlib.compress(b, 6), zlib.decompress),
        ("byte-shuffle + LZMA-1", lambda b: lzma.compress(b, preset=1), lzma.decompress),
        ("byte-shuffle + bz2-9", lambda b: bz2.compress(b, 9), bz2.decompress),
    ):
        fx = os.path.join(d, cname.split()[-1] + ".bin")

        def wr(comp=comp, fx=fx) -> None:
            with open(fx, "wb") as fh:
                fh.write(comp(shuffle(a)))

        def rd(dec=dec, fx=fx) -> np.ndarray:
            with open(fx, "rb") as fh:
                return unshuffle(dec(fh.read()), a.shape, a.dtype).astype(np.float32)

        add(cname, fx, wr, rd, lambda rd=rd: rd()[:, :, top : top + ch, left : left + cw])

    scale = 540 * 960 / (h * w)
    raw = a.nbytes
    print(
        f"\nmeasured at {h}x{w} (K={k}, raw {raw / 1e6:.2f} MB); 'SF' columns scaled to 540x960 "
        f"(x{scale:.2f}); crop {ch}x{cw}; one thread, best of {args.repeat}\n"
    )
    hdr = f"{'format':36s} {'MB':>7s} {'ratio':>6s} {'write ms':>9s} {'read ms':>8s} {'crop ms':>8s} {'crop peak MB':>12s} {'SF MB':>7s} {'SF read ms':>10s}"
    print(hdr)
    print("-" * len(hdr))
    for name, size, tw, tr, tc, pk in rows:
        print(
            f"{name:36s} {size / 1e6:7.2f} {raw / size:6.2f} {tw * 1e3:9.1f} {tr * 1e3:8.1f} {tc * 1e3:8.1f} "
            f"{pk:12.2f} {size * scale / 1e6:7.2f} {tr * scale * 1e3:10.1f}"
        )


if __name__ == "__main__":
    main()
