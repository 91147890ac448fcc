"""The numba lookups of planar filtering as ``torch.library`` custom ops, for ``torch.compile``.

Two ops, each the fused kernel of one lookup path of :mod:`torch_ifd.planar._lookup`:

* ``torch_ifd::planar_gather`` (:func:`gather`): per-point lookups (per-pixel maps, or points);
* ``torch_ifd::planar_shift`` (:func:`shift`): a spatially constant transform, whole-image shifts.

Their arguments are the tensors the kernels read, packed: ``frames`` ``(6, B, N)`` holds the
:class:`~torch_ifd.planar._lookup.PointFrames` rows ``cx, cy, ax, ay, zs, pmap``; ``tables``
``(3, s)`` float64 the term offsets ``x, y`` and slice coordinates. The autograd formulas
differentiate the torch path (:func:`~torch_ifd.planar._lookup.torch_gather`), which computes the
same sum: the shift op's gradient too, with the constant transform written as per-pixel frames
(the torch shift path reads its taps as Python integers, which a traced backward cannot).
:func:`lookup` and :func:`shift_filter` are the drop-in callers :mod:`torch_ifd.planar.filter` uses.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import torch

from .._backends import use_numba
from .._ops import recomputed_grads, traced_kernels
from ._lookup import (DEFAULT_CHUNK_BYTES, LookupTerms, PointFrames, Transform, lookup as eager_lookup, member_weights,
                      numba_gather, point_frames, shift_filter as eager_shift_filter, shift_taps, torch_gather)
from .stack import PrefilteredStack

__all__ = ["gather", "shift", "lookup", "shift_filter"]

Tensor = torch.Tensor


def _stack_only(stack: Tensor, per_octave: float = 1.0, scale_ref: float = 1.0) -> PrefilteredStack:
    """A :class:`PrefilteredStack` around ``stack``: the lookups read the stack, ``per_octave`` and
    ``scale_ref`` only (the rest records how it was made)."""
    return PrefilteredStack(stack, [], torch.zeros(0, dtype=torch.float64), per_octave, scale_ref, 1.0, 1.0)


def _terms(tables: Tensor, weights: Tensor, slice_var: Optional[Tensor], term_var: Optional[Tensor]) -> LookupTerms:
    variances = None if slice_var is None else (slice_var, term_var)
    return LookupTerms(weights, tables[:2].t(), tables[2], variances)


def _frames(frames: Tensor, weights: Tensor) -> PointFrames:
    # one weight vector (s,): no per-point member index
    return PointFrames(*frames[:5].unbind(0), frames[5] if weights.dim() == 2 else None)


# --------------------------------------------------------------------------------------------
# per-point lookups
# --------------------------------------------------------------------------------------------
@torch.library.custom_op("torch_ifd::planar_gather", mutates_args=())
def gather(stack: Tensor, frames: Tensor, tables: Tensor, weights: Tensor, slice_var: Optional[Tensor],
           term_var: Optional[Tensor], *, quadratic: bool, tile_h: int, tile_w: int) -> Tensor:
    """:func:`~torch_ifd.planar._lookup.numba_gather` -> (B, C, N); ``tile_h, tile_w``: the points
    are an (h, w) block of pixels, visited in tiles (0, 0: arbitrary points)."""
    use_numba("numba", stack.device, stack.dtype)  # raises where the kernels cannot run; sets their threads
    tile = (tile_h, tile_w) if tile_h > 0 else None
    out = numba_gather(_stack_only(stack), _frames(frames, weights), _terms(tables, weights, slice_var, term_var),
                       quadratic, tile)
    return out.contiguous()


@gather.register_fake
def _gather_fake(stack, frames, tables, weights, slice_var, term_var, *, quadratic, tile_h, tile_w):
    return stack.new_empty(stack.shape[0], stack.shape[1], frames.shape[2])


def _gather_setup(ctx, inputs, keyword_only_inputs, output):
    ctx.save_for_backward(*inputs)
    ctx.quadratic = keyword_only_inputs["quadratic"]


def _gather_backward(ctx, grad):
    stack, frames, tables, weights, slice_var, term_var = ctx.saved_tensors

    def value(stack, frames, tables, weights):
        return torch_gather(_stack_only(stack), _frames(frames, weights), _terms(tables, weights, slice_var, term_var),
                            max_chunk_bytes=DEFAULT_CHUNK_BYTES, quadratic=ctx.quadratic)

    grads = recomputed_grads(value, grad, (stack, frames, tables, weights), ctx.needs_input_grad[:4])
    return (*grads, None, None)


gather.register_autograd(_gather_backward, setup_context=_gather_setup)


def lookup(pre: PrefilteredStack, cx, cy, transform: Transform, terms: LookupTerms, *, backend: str,
           max_chunk_bytes: int, grad_inputs: Sequence, tile_hw: Optional[Tuple[int, int]] = None,
           quadratic: bool = False, origin: Optional[Tuple[int, int]] = None) -> Tensor:
    """:func:`torch_ifd.planar._lookup.lookup`, through :func:`gather` while dynamo traces."""
    stack = pre.stack
    if not traced_kernels(backend, stack.device, stack.dtype):
        return eager_lookup(pre, cx, cy, transform, terms, backend=backend, max_chunk_bytes=max_chunk_bytes,
                            grad_inputs=grad_inputs, tile_hw=tile_hw, quadratic=quadratic, origin=origin)
    f = point_frames(pre, cx, cy, transform)
    weights = terms.weights
    if f.pmap is None:
        param = transform.param
        weights = member_weights(weights, 0.0 if param is None else float(param))
    rows = (f.cx, f.cy, f.ax, f.ay, f.zs, torch.zeros_like(f.cx) if f.pmap is None else f.pmap)
    frames = torch.stack(rows)
    tables = torch.stack([terms.offsets[:, 0].double(), terms.offsets[:, 1].double(), terms.term_z.double()])
    sv, tv = (None, None) if terms.variances is None else terms.variances
    h, w = (0, 0) if tile_hw is None else tile_hw
    return gather(stack, frames, tables, weights, sv, tv, quadratic=quadratic, tile_h=h, tile_w=w)


# --------------------------------------------------------------------------------------------
# constant transforms
# --------------------------------------------------------------------------------------------
@torch.library.custom_op("torch_ifd::planar_shift", mutates_args=())
def shift(stack: Tensor, tables: Tensor, weights: Tensor, slice_var: Optional[Tensor], term_var: Optional[Tensor], *,
          angle: float, scale: float, per_octave: float, scale_ref: float, quadratic: bool) -> Tensor:
    """The whole-image shifts of a constant transform (weights ``(1, s)``) -> (B, C, H, W)."""
    use_numba("numba", stack.device, stack.dtype)
    pre = _stack_only(stack, per_octave, scale_ref)
    taps = shift_taps(pre, _terms(tables, weights, slice_var, term_var), angle, scale, None)
    return eager_shift_filter(pre, taps, numba=True, quadratic=quadratic).contiguous()


@shift.register_fake
def _shift_fake(stack, tables, weights, slice_var, term_var, *, angle, scale, per_octave, scale_ref, quadratic):
    B, C, _, H, W = stack.shape
    return stack.new_empty(B, C, H, W)


def _shift_setup(ctx, inputs, keyword_only_inputs, output):
    ctx.save_for_backward(*inputs)
    ctx.options = keyword_only_inputs


def _shift_backward(ctx, grad):
    stack, tables, weights, slice_var, term_var = ctx.saved_tensors
    o = ctx.options
    B, C, _, H, W = stack.shape

    def value(stack, tables, weights):  # the constant transform as per-pixel frames of the gather path
        pre = _stack_only(stack, o["per_octave"], o["scale_ref"])
        cx = torch.arange(W, dtype=stack.dtype, device=stack.device).repeat(H).view(1, H * W)
        cy = torch.arange(H, dtype=stack.dtype, device=stack.device).repeat_interleave(W).view(1, H * W)
        f = point_frames(pre, cx, cy, Transform(o["angle"], o["scale"]))
        out = torch_gather(pre, f, _terms(tables, weights[0], slice_var, term_var),
                           max_chunk_bytes=DEFAULT_CHUNK_BYTES, quadratic=o["quadratic"])
        return out.reshape(B, C, H, W)

    grads = recomputed_grads(value, grad, (stack, tables, weights), ctx.needs_input_grad[:3])
    return (*grads, None, None)


shift.register_autograd(_shift_backward, setup_context=_shift_setup)


def shift_filter(pre: PrefilteredStack, terms: LookupTerms, transform: Transform, *, backend: str,
                 quadratic: bool) -> Tensor:
    """A constant transform's filter -> (B, C, H, W): :func:`shift` while dynamo traces, else the
    eager shift path (numba where :func:`~torch_ifd._backends.use_numba` allows)."""
    stack = pre.stack
    angle, scale, param = transform.values()
    if not traced_kernels(backend, stack.device, stack.dtype):
        taps = shift_taps(pre, terms, angle, scale, param)
        numba = use_numba(backend, stack.device, stack.dtype, [stack, taps.w])
        return eager_shift_filter(pre, taps, numba=numba, quadratic=quadratic)
    w = member_weights(terms.weights, 0.0 if param is None else float(param))[None]
    tables = torch.stack([terms.offsets[:, 0].double(), terms.offsets[:, 1].double(), terms.term_z.double()])
    sv, tv = (None, None) if terms.variances is None else terms.variances
    return shift(stack, tables, w, sv, tv, angle=float(angle), scale=float(scale), per_octave=float(pre.per_octave),
                 scale_ref=float(pre.scale_ref), quadratic=quadratic)
