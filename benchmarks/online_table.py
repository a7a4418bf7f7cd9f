"""The cost of online targets at batch scale: a toy training step with targets read from the
cache against targets built in the step (:class:`midas_loss.OnlineTarget`), what the online
target costs a GPU per step, and how far its targets are from the offline (full-image) ones.

Table 1, per batch size B in {1, 2, 4, 8}: ``TinyStereoNet`` (the toy student, D bins, Adam,
:class:`~midas_loss.MixtureLaplacianCE`) on B crops h x w of larger images, the crops at the
images' corners, borders and middle. ``cache``: each sample's target read from a float16
``.npz`` file (:func:`midas_loss.load_target` with the crop, as the data sets do);
``online, per sample``: M frozen ``TinyStereoNet`` members (width 16) run once per sample on
windows clipped at the borders (``batch_members=False, windows="clipped"``: OnlineTarget before
issue 30); ``online``: the members once per step on the stacked windows, shifted inside the
images (the default). The target is ``MidasTarget(backend="torch", max_modes=16,
max_clusters=6)`` (the device path, caps fixed: no host synchronisation). Columns: member calls,
ATen operations and host synchronisations of one ``OnlineTarget`` call (counted on the CPU
under ``MIDAS_SCHEDULE=device`` and one thread, i.e. what a GPU would launch; on a GPU, counted
there), then the training step's time, its ratio to the cache row of the same B, and the peak
memory of the timed steps above what was in use before them (resident size on the CPU,
allocated device memory on a GPU).

Table 2, online on crops against offline: M members trained briefly on toy scenes; for toy
pairs at full size, the offline target (members on the whole image, what ``midas-loss
generate`` writes) against the online one on random crops, for a few margins and for the
members on the crop alone (no window). Distances are between the rendered mixtures, per pixel:
total variation ``0.5 sum_d |p - q|`` (0: identical, 1: disjoint), the mean over all pixels
and over the crop's D leftmost columns, and the share of pixels whose target differs at all.

Table 3, the border effect, with Table 2's members and crops: shifted against clipped windows
(members run one sample at a time in both, so that only the windows differ), per margin: the
crops whose window is clipped at all, the share of pixels whose target changes, the mean and
largest TV among those, and each rule's mean TV to the offline target; then batched against
one-by-one member calls on the same (shifted) windows.

Usage::

    python benchmarks/online_table.py --threads 1   # about a minute on 2 cores (load 11)
    python benchmarks/online_table.py --quick   # seconds (the smoke test's size)
    python benchmarks/online_table.py --only batch --device cuda   # Table 1 on a GPU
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
from midas_loss.core.schedule import SCHEDULE_ENV  # noqa: E402
from midas_loss.io import load_target, save_target  # noqa: E402
from midas_loss.kernels.launches import OpCounter  # noqa: E402
from midas_loss.losses import LaplacianCE  # noqa: E402
from midas_loss.online_windows import crop_window, shifted_window  # noqa: E402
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


def _border_crops(b: int, size: tuple[int, int], crop: tuple[int, int]) -> list[tuple[int, int, int, int]]:
    """B crops cycling through the four corners, the middle and two borders' midpoints."""
    (hh, ww), (h, w) = size, crop
    ys, xs = hh - h, ww - w
    places = [(0, 0), (ys, xs), (ys // 2, xs // 2), (0, xs), (ys, 0), (ys // 2, 0), (0, xs // 2), (ys // 2, xs)]
    return [(*places[i % len(places)], h, w) for i in range(b)]


def _cut(x: torch.Tensor, crops: list[tuple[int, int, int, int]]) -> torch.Tensor:
    return torch.stack([x[i, ..., y : y + h, c : c + w] for i, (y, c, h, w) in enumerate(crops)])


def _make_step(net: torch.nn.Module, opt: torch.optim.Optimizer, loss_fn: MixtureLaplacianCE,
               online: OnlineTarget | None, paths: list[str], crops: list[tuple[int, int, int, int]],
               batch: tuple[torch.Tensor, ...]) -> Callable[[], None]:
    """One training step: the target read from the cache files (``online`` None) or built on
    windows around the crops."""
    left, right, cl, cr, cd = batch
    h, w = cd.shape[-2:]

    def step() -> None:
        if online is None:
            k = [load_target(p, crop=c) for p, c in zip(paths, crops, strict=True)]
            kmax = max(t.shape[0] for t in k)
            empty = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
            params = torch.stack([torch.cat([t.float(), empty.expand(kmax - t.shape[0], 3, h, w)]) for t in k])
            params = params.to(cd.device)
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


def _launches(online: OnlineTarget, args: tuple, calls: list[int]) -> tuple[int, int, int]:
    """(member calls, ATen operations, host syncs) of one ``online(*args)``; on the CPU under
    ``MIDAS_SCHEDULE=device`` and one thread. ``.item()`` counts as a sync (under inference
    mode it reaches the dispatcher as ``item``)."""
    env, threads = os.environ.get(SCHEDULE_ENV), torch.get_num_threads()
    on_cpu = args[0].device.type == "cpu"
    if on_cpu:
        os.environ[SCHEDULE_ENV] = "device"
        torch.set_num_threads(1)
    try:
        online(*args)  # warm-up on this schedule
        before = sum(calls)
        with OpCounter() as ops:
            online(*args)
    finally:
        if on_cpu:
            torch.set_num_threads(threads)
            if env is None:
                os.environ.pop(SCHEDULE_ENV, None)
            else:
                os.environ[SCHEDULE_ENV] = env
    return sum(calls) - before, ops.total, ops.syncs


def batch_table(d: int, size: tuple[int, int], crop: tuple[int, int], batches: list[int], n_members: int,
                steps: int, margin: int, device: torch.device) -> None:
    target = MidasTarget(backend="torch", max_modes=16, max_clusters=6)
    mem = "+RSS MiB" if device.type != "cuda" else "+mem MiB"
    where = "on the CPU, device schedule, 1 thread" if device.type == "cpu" else f"on {device}"
    print(f"\nTable 1: training step on {device}, TinyStereoNet(D={d}), B crops {crop[0]}x{crop[1]} of {size[0]}x"
          f"{size[1]} images (corners, borders, middle), {n_members} members, margin {margin}, {steps} steps per row; "
          f"calls, ops and syncs of one OnlineTarget call {where}")
    print(f"{'B':>2} {'targets':<20} {'calls':>6} {'ATen ops':>9} {'syncs':>6} {'ms/step':>9} {'ratio':>7} {mem:>9}")
    members = [TinyStereoNet(d, width=16, seed=10 + i).to(device).eval() for i in range(n_members)]
    calls = [0] * n_members
    for k, m in enumerate(members):
        m.register_forward_pre_hook(lambda *_, k=k: calls.__setitem__(k, calls[k] + 1))
    for b in batches:
        left, right, disp = (x.to(device) for x in _pairs(b, *size, seed=100, high=d - 4))
        crops = _border_crops(b, size, crop)
        cl, cr, cd = _cut(left, crops), _cut(right, crops), _cut(disp, crops)
        with tempfile.TemporaryDirectory() as tmp:  # the cache: full-image targets, float16 npz
            builder = OnlineTarget(members, num_bins=d, target=target, pad_to=8)
            paths = []
            for i in range(b):
                path = os.path.join(tmp, f"{i}.npz")
                save_target(path, builder(left[i : i + 1], right[i : i + 1], disp[i : i + 1])[0].cpu(), {"num_bins": d})
                paths.append(path)
            base_ms = None
            rows = {"cache": None,
                    "online, per sample": {"batch_members": False, "windows": "clipped"},
                    "online": {}}
            for what, kw in rows.items():
                net = TinyStereoNet(d, seed=0).to(device).train()
                opt = torch.optim.Adam(net.parameters(), lr=1e-3)
                loss_fn = MixtureLaplacianCE(d, from_logits=True)
                online = None if kw is None else OnlineTarget(members, num_bins=d, target=target, margin=margin,
                                                              pad_to=8, **kw)
                counts = "" if online is None else "{:>6} {:>9} {:>6}".format(
                    *_launches(online, (left, right, cd, crops), calls))
                step = _make_step(net, opt, loss_fn, online, paths, crops, (left, right, cl, cr, cd))
                step()  # warm-up
                t0 = time.perf_counter()
                extra = _peak_extra_mib(lambda step=step: [step() for _ in range(steps)], device)
                ms = (time.perf_counter() - t0) / steps * 1e3
                base_ms = base_ms or ms
                print(f"{b:>2} {what:<20} {counts or '-':>23} {ms:>9.0f} {ms / base_ms:>6.2f}x {extra:>9.0f}", flush=True)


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
    one_by_one = {"num_bins": d, "target": target, "pad_to": 8, "batch_members": False}
    offline = OnlineTarget(members, **one_by_one)(left, right, disp)
    want = _cut(render_mixture(offline, d), crops := _crops(pairs, full, crop, seed=7))
    cd = _cut(disp, crops)
    h, w = crop
    print(f"\nTable 2: online on {h}x{w} crops vs offline on {full[0]}x{full[1]} images, {n_members} toy members "
          f"(D={d}, {train_steps} training steps each), {pairs} crops; trained in {time.perf_counter() - t0:.0f} s")
    print(f"{'members run on':<26} {'TV mean':>9} {'TV left D':>10} {'pixels differ':>14}")
    rows = [(f"window, margin {m}", m) for m in margins] + [("the crop alone", None)]
    left_cols = min(d, w)
    dense: dict[tuple[int, str], torch.Tensor] = {}
    for label, m in rows:
        if m is None:
            got = OnlineTarget(members, **one_by_one)(_cut(left, crops), _cut(right, crops), cd)
        else:
            got = OnlineTarget(members, margin=m, **one_by_one)(left, right, cd, crops)
            dense[m, "shifted"] = render_mixture(got, d)
        tv = _tv(render_mixture(got, d), want)
        differ = (tv > 1e-6).float().mean()
        print(f"{label:<26} {float(tv.mean()):>9.4f} {float(tv[..., :left_cols].mean()):>10.4f} "
              f"{100 * float(differ):>13.1f}%", flush=True)
    print(f"\nTable 3: shifted against clipped windows on the same {pairs} crops (members one sample at a time)")
    print(f"{'margin':>6} {'clipped crops':>13} {'pixels change':>14} {'TV of those':>12} {'TV max':>7} "
          f"{'TV offline, shifted':>20} {'clipped':>8}")
    for m in margins:
        clipped = render_mixture(OnlineTarget(members, margin=m, windows="clipped", **one_by_one)(left, right, cd, crops), d)
        at_border = sum(shifted_window(c, full, d, m) != crop_window(c, full, d, m) for c in crops)
        tv = _tv(dense[m, "shifted"], clipped)
        changed = tv > 1e-6
        print(f"{m:>6} {f'{at_border}/{pairs}':>13} {100 * float(changed.float().mean()):>13.1f}% "
              f"{float(tv[changed].mean()) if changed.any() else 0.0:>12.4f} {float(tv.max()):>7.4f} "
              f"{float(_tv(dense[m, 'shifted'], want).mean()):>20.4f} {float(_tv(clipped, want).mean()):>8.4f}",
              flush=True)
    m = margins[-1]
    batched = render_mixture(OnlineTarget(members, num_bins=d, target=target, pad_to=8, margin=m)(left, right, cd, crops), d)
    tv = _tv(batched, dense[m, "shifted"])
    changed = tv > 1e-6
    print(f"batched against one-by-one member calls (margin {m}, shifted): {int(changed.sum())} of {changed.numel()} "
          f"pixels change ({100 * float(changed.float().mean()):.2f}%), TV of those "
          f"{float(tv[changed].mean()) if changed.any() else 0.0:.4f}, max {float(tv.max()):.4f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny sizes (seconds; the smoke test)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--only", choices=["batch", "windows"], help="run Table 1 (batch) or Tables 2 and 3 (windows)")
    ap.add_argument("--device", default="cpu", help="device of Table 1 (cpu, cuda, ...)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from _machine import machine_line  # benchmarks/ is sys.path[0]

    print(machine_line(torch.get_num_threads()))
    print(f"online targets, {os.cpu_count()} CPUs visible, load average {os.getloadavg()[0]:.2f} at start")
    if torch.device(args.device).type == "cuda":
        print(f"device: {torch.cuda.get_device_name(torch.device(args.device))}")
    start = time.perf_counter()
    device = torch.device(args.device)
    if args.quick:
        batch_table(8, (16, 40), (8, 16), [1, 2], 2, steps=1, margin=2, device=device)
        window_table(2, 8, 1, 2, (16, 40), (8, 16), [0, 4], target=MidasTarget(backend="torch"))
    else:
        if args.only != "windows":
            batch_table(32, (64, 192), (32, 64), [1, 2, 4, 8], 3, steps=3, margin=8, device=device)
        if args.only != "batch":
            window_table(2, 32, 40, 16, (48, 160), (32, 64), [0, 4, 8, 16], target=MidasTarget())
    print(f"\ntotal {time.perf_counter() - start:.0f} s, load average {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
