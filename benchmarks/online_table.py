"""The cost of online targets: a toy training step with targets read from the cache against
targets built in the step (:class:`midas_loss.OnlineTarget`), and how far the online target on
crops is from the offline (full-image) one.

Table 1, step time and peak memory, on the CPU: ``TinyStereoNet`` (the toy student, D bins,
Adam, :class:`~midas_loss.MixtureLaplacianCE`) on batches of B crops h x w. ``cache``: each
sample's target read from a float16 ``.npz`` file (:func:`midas_loss.load_target` with the
crop, as the data sets do); ``online M``: the target built by ``OnlineTarget`` from M frozen
``TinyStereoNet`` members (width 16) on windows around the crops (margin 16, wider to the left
by D) of uncropped images; ``online M, crop``: the members on the crops themselves (no window,
what ``MIDAS.ONLINE_WINDOWS: false`` does in OpenStereo). ``ratio``: step time over the cache row of the same size, this run.
``+RSS``: peak resident memory of the timed steps above the resident size before them.

Table 2, online on crops against offline: M members trained briefly on toy scenes; for toy
pairs at full size, the offline target (members on the whole image, what ``midas-loss
generate`` writes) against the online one on random crops, for a few margins and for the
members on the crop alone (no window). Distances are between the rendered mixtures, per pixel:
total variation ``0.5 sum_d |p - q|`` (0: identical, 1: disjoint), the mean over all pixels
and over the crop's D leftmost columns, and the share of pixels whose target differs at all.

Usage::

    python benchmarks/online_table.py           # about 35 s on 2 idle cores (more when loaded)
    python benchmarks/online_table.py --quick   # seconds (the smoke test's size)
    python benchmarks/online_table.py --only steps --device cuda   # Table 1 on a GPU
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Callable

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)  # the working tree's package, even if another copy is installed
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # _machine, _memory (also under runpy)

import torch  # noqa: E402

from midas_loss import MidasTarget, MixtureLaplacianCE, OnlineTarget, render_mixture  # noqa: E402
from midas_loss.io import load_target, save_target  # noqa: E402
from midas_loss.losses import LaplacianCE  # noqa: E402
from midas_loss.toy import SceneConfig, TinyStereoNet, make_pair  # noqa: E402


def _pairs(n: int, height: int, width: int, seed: int, high: float) -> tuple[torch.Tensor, ...]:
    cfg = SceneConfig(height=height, width=width, disp_range=(2.0, high))
    ps = [make_pair(seed + i, cfg, occlusion=False) for i in range(n)]
    return (torch.stack([p.left for p in ps]), torch.stack([p.right for p in ps]),
            torch.stack([torch.as_tensor(p.disparity) for p in ps]))


def _crops(b: int, size: tuple[int, int], crop: tuple[int, int], seed: int) -> list[tuple[int, int, int, int]]:
    g = torch.Generator().manual_seed(seed)
    (hh, ww), (h, w) = size, crop
    return [(int(torch.randint(0, hh - h + 1, (1,), generator=g)), int(torch.randint(0, ww - w + 1, (1,), generator=g)),
             h, w) for _ in range(b)]


def _cut(x: torch.Tensor, crops: list[tuple[int, int, int, int]]) -> torch.Tensor:
    return torch.stack([x[i, ..., y : y + h, c : c + w] for i, (y, c, h, w) in enumerate(crops)])


def _make_step(net: torch.nn.Module, opt: torch.optim.Optimizer, loss_fn: MixtureLaplacianCE,
               online: OnlineTarget | None, paths: list[str], crops: list[tuple[int, int, int, int]] | None,
               batch: tuple[torch.Tensor, ...]) -> Callable[[], None]:
    """One training step: the target read from the cache files (``online`` None) or built, on
    windows around the crops (``crops``) or on the crops themselves (None)."""
    left, right, cl, cr, cd = batch
    h, w = cd.shape[-2:]

    def step() -> None:
        if online is None:
            assert crops is not None
            k = [load_target(p, crop=c) for p, c in zip(paths, crops, strict=True)]
            kmax = max(t.shape[0] for t in k)
            empty = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
            params = torch.stack([torch.cat([t.float(), empty.expand(kmax - t.shape[0], 3, h, w)]) for t in k])
            params = params.to(cd.device)
        elif crops is None:
            params = online(cl, cr, cd)
        else:
            params = online(left, right, cd, crops)
        _, logits = net(cl, cr, return_logits=True)
        loss = loss_fn(logits, params, cd)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if cd.device.type == "cuda":
            torch.cuda.synchronize(cd.device)

    return step


def _peak_extra_mib(fn: Callable[[], object], device: torch.device) -> float:
    """Peak memory of ``fn`` above what was in use before it: resident size on the CPU,
    allocated device memory on CUDA."""
    if device.type != "cuda":
        from _memory import peak_extra_mib

        return peak_extra_mib(fn)[1]
    torch.cuda.synchronize(device)
    base = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    return (torch.cuda.max_memory_allocated(device) - base) / 2**20


def step_table(d: int, sizes: list[tuple[int, int, int]], members: list[int], steps: int, margin: int,
               target: MidasTarget, device: torch.device) -> None:
    mem = "+RSS MiB" if device.type != "cuda" else "+mem MiB"
    print(f"\nTable 1: training step on {device}, TinyStereoNet(D={d}), cache vs online (margin {margin}), "
          f"{steps} steps per row")
    print(f"{'B x h x w':<12} {'targets':<16} {'ms/step':>9} {'ratio':>7} {mem:>9}")
    for b, h, w in sizes:
        full = (h + 2 * margin, w + d + 2 * margin)
        left, right, disp = (x.to(device) for x in _pairs(b, *full, seed=100, high=d - 4))
        crops = _crops(b, full, (h, w), seed=1)
        cl, cr, cd = _cut(left, crops), _cut(right, crops), _cut(disp, crops)
        ref_members = [TinyStereoNet(d, width=16, seed=10 + i).to(device).eval() for i in range(max(members))]
        with tempfile.TemporaryDirectory() as tmp:  # the cache: full-image targets, float16 npz
            builder = OnlineTarget(ref_members[:2], num_bins=d, target=target, pad_to=8)
            paths = []
            for i in range(b):
                path = os.path.join(tmp, f"{i}.npz")
                save_target(path, builder(left[i : i + 1], right[i : i + 1], disp[i : i + 1])[0].cpu(), {"num_bins": d})
                paths.append(path)
            base_ms = None
            rows = ["cache", f"online {members[0]}, crop", *[f"online {m}" for m in members]]
            for what in rows:
                net = TinyStereoNet(d, seed=0).to(device).train()
                opt = torch.optim.Adam(net.parameters(), lr=1e-3)
                loss_fn = MixtureLaplacianCE(d, from_logits=True)
                online = None if what == "cache" else OnlineTarget(
                    ref_members[: int(what.split()[1].rstrip(","))], num_bins=d, target=target, margin=margin,
                    pad_to=8)

                step = _make_step(net, opt, loss_fn, online, paths, None if what.endswith("crop") else crops,
                                  (left, right, cl, cr, cd))
                step()  # warm-up
                t0 = time.perf_counter()
                extra = _peak_extra_mib(lambda step=step: [step() for _ in range(steps)], device)
                ms = (time.perf_counter() - t0) / steps * 1e3
                base_ms = base_ms or ms
                print(f"{f'{b} x {h} x {w}':<12} {what:<16} {ms:>9.0f} {ms / base_ms:>6.2f}x {extra:>9.0f}", flush=True)


def _train_members(n: int, d: int, steps: int, size: tuple[int, int]) -> list[torch.nn.Module]:
    out = []
    ce = LaplacianCE(d, from_logits=True)
    for i in range(n):
        net = TinyStereoNet(d, width=16, seed=i).train()
        opt = torch.optim.Adam(net.parameters(), lr=2e-3)
        for s in range(steps):
            left, right, disp = _pairs(4, *size, seed=1000 * (i + 1) + 4 * s, high=d - 4)
            _, logits = net(left, right, return_logits=True)
            loss = ce(logits, disp)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        out.append(net.eval())
    return out


def _tv(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    return 0.5 * (p - q).abs().sum(1)  # (B, h, w)


def window_table(n_members: int, d: int, train_steps: int, pairs: int, full: tuple[int, int],
                 crop: tuple[int, int], margins: list[int], target: MidasTarget) -> None:
    t0 = time.perf_counter()
    members = _train_members(n_members, d, train_steps, (full[0] // 2 + 8, full[1] // 2 + 16))
    left, right, disp = _pairs(pairs, *full, seed=50_000, high=d - 4)
    offline = OnlineTarget(members, num_bins=d, target=target, pad_to=8)(left, right, disp)
    dense = render_mixture(offline, d)
    crops = _crops(pairs, full, crop, seed=7)
    want = _cut(dense, crops)
    cd = _cut(disp, crops)
    h, w = crop
    print(f"\nTable 2: online on {h}x{w} crops vs offline on {full[0]}x{full[1]} images, {n_members} toy members "
          f"(D={d}, {train_steps} training steps each), {pairs} crops; trained in {time.perf_counter() - t0:.0f} s")
    print(f"{'members run on':<26} {'TV mean':>9} {'TV left D':>10} {'pixels differ':>14}")
    rows = [(f"window, margin {m}", m) for m in margins] + [("the crop alone", None)]
    left_cols = min(d, w)
    for label, m in rows:
        if m is None:
            got = OnlineTarget(members, num_bins=d, target=target, pad_to=8)(_cut(left, crops), _cut(right, crops), cd)
        else:
            got = OnlineTarget(members, num_bins=d, target=target, margin=m, pad_to=8)(left, right, cd, crops)
        tv = _tv(render_mixture(got, d), want)
        differ = (tv > 1e-6).float().mean()
        print(f"{label:<26} {float(tv.mean()):>9.4f} {float(tv[..., :left_cols].mean()):>10.4f} "
              f"{100 * float(differ):>13.1f}%", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny sizes (seconds; the smoke test)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--only", choices=["steps", "windows"], help="run one table")
    ap.add_argument("--device", default="cpu", help="device of the step table (cpu, cuda, ...)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line(torch.get_num_threads()))
    print(f"online targets, {os.cpu_count()} CPUs visible, load average {os.getloadavg()[0]:.2f} at start")
    start = time.perf_counter()
    target = MidasTarget(backend="torch" if args.quick else "auto")  # quick: no kernel compilation
    if args.quick:
        step_table(8, [(1, 8, 16)], [2], steps=1, margin=2, target=target, device=torch.device(args.device))
        window_table(2, 8, 1, 1, (16, 40), (8, 16), [0, 4], target=target)
    else:
        if args.only != "windows":
            step_table(32, [(4, 32, 64), (4, 48, 96), (2, 96, 192)], [2, 4], steps=10, margin=16, target=target,
                       device=torch.device(args.device))
        if args.only != "steps":
            window_table(2, 32, 40, 4, (48, 160), (32, 64), [0, 4, 8, 16], target=target)
    print(f"\ntotal {time.perf_counter() - start:.0f} s, load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
