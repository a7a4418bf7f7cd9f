"""The autograd Function behind the cross-entropy losses (internal API).

It computes, for N predictions of one shape and one target, the per-pixel cross-entropy maps
``-sum_d t_d log p_d`` (N, B, H, W), zero on invalid pixels. The target is either mode
coefficients (B, K, H, W) x 3, rendered row chunk by row chunk with
:func:`midas_loss.kernels.render.render_rows`, or a dense (B, D, H, W) tensor held by the caller.

Memory: forward and backward both work in chunks of rows, so the dense target is never kept.
The context saves only the coefficients (3 x B*K*H*W), the valid mask (B*H*W) and the inputs
themselves (the predictions, which the caller holds anyway); backward re-renders the target.

Threads: on CPU the row chunks are spread over worker threads
(:func:`midas_loss.kernels.render.for_chunks`); accelerators run them in order.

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

from .render import Workspace, for_chunks, render_rows, render_rows_per_chunk

__all__ = ["MixtureCE"]


class _TargetRows:
    """Yields the target (B, D, rows, W) in ``cdtype`` for a row range, rendered or sliced.

    One instance per thread (it owns the rendering workspace)."""

    def __init__(
        self,
        coeffs: tuple[Tensor, Tensor, Tensor] | None,
        dense: Tensor | None,
        like: Tensor,
        rows: int,
        cdtype: torch.dtype,
    ) -> None:
        self.coeffs = coeffs
        self.dense = dense
        self.cdtype = cdtype
        self.ws = None
        if coeffs is not None:
            b_, d, h, w = like.shape
            k = coeffs[0].shape[1]
            self.ws = Workspace(b_, k, d, min(rows, max(h, 1)), w, cdtype, like.device)

    def __call__(self, r0: int, r1: int) -> Tensor:
        """The target rows; read-only for the caller (a view of ``dense`` or a reused buffer)."""
        if self.dense is not None:
            return self.dense[:, :, r0:r1].to(self.cdtype)
        scratch, out = self.ws.buffers(r1 - r0)
        mu_c, inv_b, log_c = (c[:, :, r0:r1] for c in self.coeffs)
        return render_rows(mu_c, inv_b, log_c, out, scratch, self.ws.grid)


def _chunk_rows(preds, coeffs, chunk_elements: int) -> int:
    b_, d, h, w = preds[0].shape
    k = coeffs[0].shape[1] if coeffs is not None else 1
    return render_rows_per_chunk(b_, k, d, w, h, chunk_elements)


def _log_prob(p: Tensor, from_logits: bool, cdtype: torch.dtype) -> Tensor:
    """A fresh (writable) tensor of log-probabilities in ``cdtype``."""
    if from_logits:
        return torch.log_softmax(p.to(cdtype), dim=1)
    tiny = torch.finfo(p.dtype).tiny
    return torch.clamp_min(p.to(cdtype), tiny).log_()


class MixtureCE(torch.autograd.Function):
    """Per-pixel CE maps of N predictions against one (rendered or dense) target.

    ``forward(ctx, mu_c, inv_b, log_c, dense, valid, from_logits, chunk_elements, num_bins,
    cdtype, *preds) -> (N, B, H, W)``; either the three coefficient tensors (B, K, H, W) or
    ``dense`` (B, D, H, W) is given (the others None). No gradient flows to the coefficients;
    ``dense`` gets one if it requires it.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx,
        mu_c: Tensor | None,
        inv_b: Tensor | None,
        log_c: Tensor | None,
        dense: Tensor | None,
        valid: Tensor,
        from_logits: bool,
        chunk_elements: int,
        num_bins: int,
        cdtype: torch.dtype,
        *preds: Tensor,
    ) -> Tensor:
        first = preds[0]
        b_, _, h, w = first.shape
        coeffs = None if dense is not None else (mu_c, inv_b, log_c)
        rows = _chunk_rows(preds, coeffs, chunk_elements)
        out = torch.zeros((len(preds), b_, h, w), dtype=cdtype, device=first.device)
        zero = torch.zeros((), dtype=cdtype, device=first.device)

        def work(target: _TargetRows, r0: int, r1: int) -> None:
            t = target(r0, r1)
            v = valid[:, r0:r1]
            for i, p in enumerate(preds):
                logp = _log_prob(p[:, :, r0:r1], from_logits, cdtype)
                ce = logp.mul_(t).sum(1).neg_()
                out[i, :, r0:r1] = torch.where(v, ce, zero)

        def make_target() -> _TargetRows:
            return _TargetRows(coeffs, dense, first, rows, cdtype)

        with torch.no_grad():
            for_chunks(h, rows, first.device, make_target, work)
        ctx.from_logits = from_logits
        ctx.chunk_elements = chunk_elements
        ctx.cdtype = cdtype
        ctx.save_for_backward(mu_c, inv_b, log_c, dense, valid, *preds)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        saved = ctx.saved_tensors
        mu_c, inv_b, log_c, dense, valid = saved[:5]
        preds: Sequence[Tensor] = saved[5:]
        cdtype = ctx.cdtype
        from_logits = ctx.from_logits
        n_fixed = 9
        need_pred = ctx.needs_input_grad[n_fixed:]
        need_dense = dense is not None and ctx.needs_input_grad[3]
        first = preds[0]
        h = first.shape[2]
        coeffs = None if dense is not None else (mu_c, inv_b, log_c)
        rows = _chunk_rows(preds, coeffs, ctx.chunk_elements)
        zero = torch.zeros((), dtype=cdtype, device=grad_out.device)
        g_all = torch.where(valid.unsqueeze(0), grad_out.to(cdtype), zero)
        grads: list[Tensor | None] = [
            torch.empty_like(p, memory_format=torch.contiguous_format) if need else None
            for p, need in zip(preds, need_pred, strict=True)
        ]
        grad_dense = torch.empty_like(dense) if need_dense else None

        def work(target: _TargetRows, r0: int, r1: int) -> None:
            t = target(r0, r1)
            t_sum = t.sum(1, keepdim=True) if from_logits else None
            gd = None
            for i, p in enumerate(preds):
                gi = g_all[i, :, r0:r1].unsqueeze(1)
                pc = p[:, :, r0:r1]
                if need_dense:
                    term = _log_prob(pc, from_logits, cdtype).mul_(gi)
                    gd = term if gd is None else gd.add_(term)
                gp = grads[i]
                if gp is None:
                    continue
                dst = gp[:, :, r0:r1]
                direct = gp.dtype == cdtype  # else compute in cdtype, then round once
                if from_logits:
                    # d/dz [-sum t (z - lse z)] = (sum t) softmax(z) - t, times g
                    sm = torch.softmax(pc.to(cdtype), dim=1)
                    g = torch.mul(sm, gi * t_sum, out=dst if direct else sm)
                    g.addcmul_(t, gi, value=-1.0)
                else:
                    # d/dp [-t log max(p, tiny)] = -t / p where p >= tiny, else 0 (clamp's
                    # gradient): dividing by inf gives that 0.
                    pf = pc.to(cdtype)
                    tiny = torch.finfo(p.dtype).tiny
                    denom = pf.masked_fill(pf < tiny, float("inf"))
                    g = torch.mul(t, -gi, out=dst if direct else denom.new_empty(denom.shape))
                    g.div_(denom)
                if not direct:
                    dst.copy_(g)
            if grad_dense is not None and gd is not None:
                grad_dense[:, :, r0:r1].copy_(gd.neg_())

        def make_target() -> _TargetRows:
            return _TargetRows(coeffs, dense, first, rows, cdtype)

        for_chunks(h, rows, first.device, make_target, work)
        return (None, None, None, grad_dense, None, None, None, None, None, *grads)
