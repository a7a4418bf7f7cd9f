"""The fused cross-entropy behind the losses (internal API).

:func:`mixture_ce` computes, for N predictions of one shape and one target, the per-pixel map
``-sum_i w_i sum_d t_d log p_id`` (B, H, W), zero on invalid pixels. The target is either mode
coefficients (B, K, H, W) x 3, rendered row chunk by row chunk, or a dense (B, D, H, W) tensor
held by the caller.

Memory: the autograd Function :class:`MixtureCE` works in chunks of rows in forward and again in
backward, so the dense target is never kept. The context saves only the coefficients
(3 x B*K*H*W), the invalid mask (B*H*W) and the inputs themselves (the predictions, which the
caller holds anyway); backward re-renders the target.

Schedules (:mod:`midas_loss.core.schedule`): on a CPU the row chunks fill the caches
(``chunk_elements`` counts the (B, K, D, rows, W) rendering scratch) and are spread over
worker threads (:func:`midas_loss.kernels.render.for_chunks`). On the accelerator's schedule a
chunk is the whole work space that ``chunk_elements`` allows ((K + 2) B D rows W elements: the
scratch, the target rows and one prediction's temporaries), the operands are split into chunks
once, and each chunk costs a fixed number of operations (kernel launches): six to render it,
three per prediction in forward, four in backward (logits; one more each for probabilities),
whatever H, W, D and K. Both schedules do the same arithmetic: with the same rows per chunk
their values agree to the bit (other chunkings move the last bits, as CPU kernels round the tail
of a vectorized row their own way).
Under ``torch.compile`` (:func:`torch.compiler.is_compiling`) the map is written with plain
differentiable operations instead (:func:`graph_ce`), which the compiler fuses.

Numerics: everything is computed in ``cdtype`` (float32, or float64 for float64 input).
Probabilities are clamped at ``torch.finfo(pred.dtype).tiny`` before the log, so exact zeros (and
fp16/bf16 underflow) give finite losses and gradients; the gradient is the clamp's, i.e. zero for
entries below the floor. Logits go through ``log_softmax``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from ..core.schedule import device_schedule
from . import chunks
from .render import (
    Workspace,
    bin_grid,
    exp_floor,
    for_chunks,
    render_chunk,
    render_rows,
    render_rows_per_chunk,
)

__all__ = ["MixtureCE", "graph_ce", "mixture_ce"]

Coeffs = tuple[Tensor, Tensor, Tensor]


def mixture_ce(
    coeffs: Coeffs | None,
    dense: Tensor | None,
    valid: Tensor,
    weights: Sequence[float],
    from_logits: bool,
    chunk_elements: int,
    num_bins: int,
    cdtype: torch.dtype,
    preds: Sequence[Tensor],
) -> Tensor:
    """The weighted per-pixel CE map (B, H, W) of ``preds`` against the target.

    Either ``coeffs`` (mu_c, inv_b, log_c), each (B, K, H, W), or ``dense`` (B, D, H, W) is given.
    Eager calls go through :class:`MixtureCE`; under ``torch.compile``, :func:`graph_ce`.

    Shape:
        - valid: (B, H, W)
        - preds: N x (B, D, H, W)
        - output: (B, H, W)
    """
    weights = tuple(float(x) for x in weights)
    if torch.compiler.is_compiling():
        return graph_ce(coeffs, dense, ~valid, weights, from_logits, num_bins, cdtype, preds)
    mu_c, inv_b, log_c = coeffs if coeffs is not None else (None, None, None)
    return MixtureCE.apply(
        mu_c, inv_b, log_c, dense, valid, weights, from_logits, chunk_elements, num_bins, cdtype,
        *preds,
    )


def combine(sums: Sequence[Tensor], weights: Sequence[float], invalid: Tensor) -> Tensor:
    """``-sum_i w_i sums_i``, zero where ``invalid``, with the weights as Python numbers (no
    host-to-device copy): at most 2N operations (one fewer per unit weight after the first).

    Shape:
        - sums: N x (B, H, W), ``sum_d t_d log p_id``
        - invalid: (B, H, W)
        - output: (B, H, W)
    """
    out = sums[0] * -weights[0]
    for s, w in zip(sums[1:], weights[1:], strict=True):
        out = out - s if w == 1.0 else out + s * -w  # the same to the bit
    return out.masked_fill_(invalid, 0.0)


def _scaled(g: Tensor, factor: float) -> Tensor:
    """``g * factor`` (``g`` itself for a factor of 1)."""
    return g if factor == 1.0 else g * factor


def _log_prob(p: Tensor, from_logits: bool, cdtype: torch.dtype) -> Tensor:
    """A fresh (writable) tensor of log-probabilities in ``cdtype``."""
    if from_logits:
        return torch.log_softmax(p.to(cdtype), dim=1)
    tiny = torch.finfo(p.dtype).tiny
    return torch.clamp_min(p.to(cdtype), tiny).log_()


def graph_ce(
    coeffs: Coeffs | None,
    dense: Tensor | None,
    invalid: Tensor,
    weights: Sequence[float],
    from_logits: bool,
    num_bins: int,
    cdtype: torch.dtype,
    preds: Sequence[Tensor],
) -> Tensor:
    """:func:`mixture_ce` as one differentiable expression of whole volumes, for
    ``torch.compile``: the compiler fuses the rendering into the sums (no (B, K, D, H, W)
    tensor) and derives the same gradients as :class:`MixtureCE`'s hand-written ones.

    Shape:
        - coeffs: 3 x (B, K, H, W), or dense: (B, D, H, W)
        - invalid: (B, H, W)
        - preds: N x (B, D, H, W)
        - output: (B, H, W)
    """
    if dense is None:
        mu_c, inv_b, log_c = (c.unsqueeze(2) for c in coeffs)
        grid = bin_grid(num_bins, cdtype, mu_c.device)
        t = (log_c - (grid - mu_c).abs() * inv_b).clamp_min(exp_floor(cdtype)).exp().sum(1)
    else:
        t = dense.to(cdtype)
    sums = []
    for p in preds:
        if from_logits:
            logp = torch.log_softmax(p.to(cdtype), dim=1)
        else:
            logp = torch.clamp_min(p.to(cdtype), torch.finfo(p.dtype).tiny).log()
        sums.append((logp * t).sum(1))
    return combine(sums, weights, invalid)


def _rows(preds: Sequence[Tensor], coeffs: Coeffs | None, chunk_elements: int, device: bool) -> int:
    """Rows per chunk such that ``chunk_elements`` bounds the (B, K, D, rows, W) scratch on a
    CPU, the whole (K + 2) B D rows W work space on the accelerator's schedule."""
    b_, d, h, w = preds[0].shape
    k = coeffs[0].shape[1] if coeffs is not None else 0
    if device:
        return chunks.rows_per_chunk(b_ * (k + 2) * d * w, chunk_elements, h)
    return render_rows_per_chunk(b_, max(k, 1), d, w, h, chunk_elements)


def _parts(x: Tensor, rows: int, dim: int) -> Sequence[Tensor]:
    """Row chunks of ``x`` along ``dim`` (views; ``x`` itself when one chunk covers it)."""
    return (x,) if rows >= x.shape[dim] else x.split(rows, dim)


class _TargetRows:
    """The target (B, D, rows, W) in ``cdtype`` for a row range, rendered or sliced.

    On a CPU one instance per thread (it owns the rendering work space), called with row
    ranges; on the accelerator's schedule one instance, called with chunk numbers, holding the
    coefficients split into chunks once."""

    def __init__(
        self, coeffs: Coeffs | None, dense: Tensor | None, like: Tensor, rows: int,
        cdtype: torch.dtype, device: bool,
    ) -> None:
        self.coeffs, self.dense, self.cdtype, self.ws = coeffs, dense, cdtype, None
        b_, d, h, w = like.shape
        if device:
            self.parts = _parts(dense, rows, 2) if dense is not None else None
            if coeffs is not None:
                self.parts = list(zip(*(_parts(c.unsqueeze(2), rows, 3) for c in coeffs), strict=True))
                self.grid = bin_grid(d, cdtype, like.device)
        elif coeffs is not None:
            self.ws = Workspace(b_, coeffs[0].shape[1], d, min(rows, max(h, 1)), w, cdtype, like.device)

    def chunk(self, c: int) -> Tensor:
        """Chunk ``c`` of the accelerator's schedule (a fresh tensor, or a view of ``dense``)."""
        if self.coeffs is None:
            return self.parts[c].to(self.cdtype)
        return render_chunk(*self.parts[c], self.grid)

    def __call__(self, r0: int, r1: int) -> Tensor:
        """The target rows; read-only for the caller (a view of ``dense`` or a reused buffer)."""
        if self.dense is not None:
            return self.dense[:, :, r0:r1].to(self.cdtype)
        scratch, out = self.ws.buffers(r1 - r0)
        mu_c, inv_b, log_c = (c[:, :, r0:r1] for c in self.coeffs)
        return render_rows(mu_c, inv_b, log_c, out, scratch, self.ws.grid)


def _pred_grad(
    t: Tensor, t_sum: Tensor | None, p: Tensor, gi: Tensor, dst: Tensor, from_logits: bool,
    cdtype: torch.dtype,
) -> None:
    """Write one chunk of one prediction's gradient into ``dst``: ``gi * (sum_d t) softmax(z)
    - gi * t`` for logits, ``gi * t / p`` (``gi`` negated by the caller) where ``p >= tiny``
    and 0 below (the clamp's gradient: dividing by inf) for probabilities."""
    direct = dst.dtype == cdtype  # else compute in cdtype, then round once
    if from_logits:
        sm = torch.softmax(p.to(cdtype), dim=1)
        g = torch.mul(sm, gi * t_sum, out=dst if direct else sm)
        g.addcmul_(t, gi, value=-1.0)
    else:
        pf = p.to(cdtype)
        denom = pf.masked_fill(pf < torch.finfo(p.dtype).tiny, float("inf"))
        g = torch.mul(t, gi, out=dst if direct else torch.empty_like(denom))
        g.div_(denom)
    if not direct:
        dst.copy_(g)


class MixtureCE(torch.autograd.Function):
    """The weighted per-pixel CE map (B, H, W) of N predictions against one target.

    ``forward(ctx, mu_c, inv_b, log_c, dense, valid, weights, from_logits, chunk_elements,
    num_bins, cdtype, *preds) -> (B, H, W)``; either the three coefficient tensors (B, K, H, W)
    or ``dense`` (B, D, H, W) is given (the others None). No gradient flows to the
    coefficients; ``dense`` gets one if it requires it.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx, mu_c: Tensor | None, inv_b: Tensor | None, log_c: Tensor | None,
        dense: Tensor | None, valid: Tensor, weights: tuple[float, ...], from_logits: bool,
        chunk_elements: int, num_bins: int, cdtype: torch.dtype, *preds: Tensor,
    ) -> Tensor:
        first = preds[0]
        b_, _, h, w = first.shape
        coeffs = None if dense is not None else (mu_c, inv_b, log_c)
        device = device_schedule(first.device)
        rows = _rows(preds, coeffs, chunk_elements, device)
        target, parts = None, None
        with torch.no_grad():
            if device:
                target = _TargetRows(coeffs, dense, first, rows, cdtype, True)
                parts = [_parts(p, rows, 2) for p in preds]
                sums: list[list[Tensor]] = [[] for _ in preds]
                for c in range(len(parts[0])):
                    t = target.chunk(c)
                    for i, p in enumerate(parts):
                        sums[i].append(_log_prob(p[c], from_logits, cdtype).mul_(t).sum(1))
                maps = [s[0] if len(s) == 1 else torch.cat(s, 1) for s in sums]
            else:
                out = torch.empty((len(preds), b_, h, w), dtype=cdtype, device=first.device)

                def work(target: _TargetRows, r0: int, r1: int) -> None:
                    t = target(r0, r1)
                    for i, p in enumerate(preds):
                        out[i, :, r0:r1] = _log_prob(p[:, :, r0:r1], from_logits, cdtype).mul_(t).sum(1)

                for_chunks(h, rows, first.device, lambda: _TargetRows(coeffs, dense, first, rows, cdtype, False), work)
                maps = list(out.unbind(0))
            invalid = ~valid
            result = combine(maps, weights, invalid)
        ctx.weights, ctx.from_logits, ctx.cdtype, ctx.rows = weights, from_logits, cdtype, rows
        # The accelerator's chunks of the coefficients and predictions (views of saved tensors,
        # whose version checks backward runs first), for backward.
        ctx.target, ctx.parts = target, parts
        ctx.save_for_backward(mu_c, inv_b, log_c, dense, invalid, *preds)
        return result

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        saved = ctx.saved_tensors
        mu_c, inv_b, log_c, dense, invalid = saved[:5]
        preds: Sequence[Tensor] = saved[5:]
        n_fixed = 10
        need_pred = ctx.needs_input_grad[n_fixed:]
        need_dense = dense is not None and ctx.needs_input_grad[3]
        cdtype, from_logits, rows, first = ctx.cdtype, ctx.from_logits, ctx.rows, preds[0]
        coeffs = None if dense is not None else (mu_c, inv_b, log_c)
        # The factor of each prediction's gradient per pixel, (B, 1, H, W): w_i g for logits,
        # -w_i g for probabilities (whose gradient is -t / p).
        g = grad_out.to(cdtype).masked_fill(invalid, 0.0).unsqueeze(1)
        sign = 1.0 if from_logits else -1.0
        gs = [_scaled(g, sign * w) for w in ctx.weights]
        grads: list[Tensor | None] = [
            torch.empty_like(p, memory_format=torch.contiguous_format) if need else None
            for p, need in zip(preds, need_pred, strict=True)
        ]
        grad_dense = torch.empty_like(dense) if need_dense else None

        def rows_of(t: Tensor, chunk: list[Tensor], gis: list[Tensor],
                    dsts: list[Tensor | None], dense_dst: Tensor | None) -> None:
            """One chunk: the target rows ``t``, the predictions' rows and their outputs."""
            t_sum = t.sum(1, keepdim=True) if from_logits else None
            gd = None
            for pc, gi, dst in zip(chunk, gis, dsts, strict=True):
                if dense_dst is not None:
                    term = _log_prob(pc, from_logits, cdtype).mul_(gi)
                    gd = term if gd is None else gd.add_(term)
                if dst is not None:
                    _pred_grad(t, t_sum, pc, gi, dst, from_logits, cdtype)
            if dense_dst is not None and gd is not None:
                dense_dst.copy_(gd.neg_() if from_logits else gd)

        if ctx.target is not None:
            target, pparts = ctx.target, ctx.parts
            gparts = [_parts(gi, rows, 2) for gi in gs]
            dparts = [_parts(gp, rows, 2) if gp is not None else None for gp in grads]
            ddense = _parts(grad_dense, rows, 2) if grad_dense is not None else None
            for c in range(len(pparts[0])):
                rows_of(
                    target.chunk(c), [p[c] for p in pparts], [gp[c] for gp in gparts],
                    [d[c] if d is not None else None for d in dparts],
                    ddense[c] if ddense is not None else None,
                )
        else:

            def work(target: _TargetRows, r0: int, r1: int) -> None:
                rows_of(
                    target(r0, r1), [p[:, :, r0:r1] for p in preds],
                    [gi[:, :, r0:r1] for gi in gs],
                    [gp[:, :, r0:r1] if gp is not None else None for gp in grads],
                    grad_dense[:, :, r0:r1] if grad_dense is not None else None,
                )

            for_chunks(first.shape[2], rows, first.device,
                       lambda: _TargetRows(coeffs, dense, first, rows, cdtype, False), work)
        return (None, None, None, grad_dense, None, None, None, None, None, None, *grads)
