"""The DCT shrinkage kernel (:mod:`torch_ifd._dct_shrink`) as a ``torch.library`` custom op, for
``torch.compile``: ``torch_ifd::dct_shrink``.

The op is :func:`torch_ifd.shrinkage.dct_shrink` on the kernel, padding included (inductor's code
for the reflect pads and the patch averages was slower than ATen's): it returns the shrunk planes
and the divergence. Its autograd formula differentiates the torch twin
(:func:`torch_ifd.shrinkage.shrink_torch`) at the same inputs: gains of hard thresholding are
piecewise constant, so the gradient is that of the linear map the gains select.
"""
from __future__ import annotations

from typing import List, Optional

import numpy as np
import torch

from ._backends import to_numpy, use_numba
from ._dct_shrink import PATCH, shrink_accumulate
from ._ops import recomputed_grads

__all__ = ["dct_shrink"]


def _padded(noisy, guide, level, step: int):
    from .shrinkage import patch_grid_pad, patch_levels

    yp = patch_grid_pad(noisy, PATCH, step)
    return yp, None if guide is None else patch_grid_pad(guide, PATCH, step), patch_levels(level, PATCH, step)


@torch.library.custom_op("torch_ifd::dct_shrink", mutates_args=())
def dct_shrink(noisy: torch.Tensor, guide: Optional[torch.Tensor], psd: torch.Tensor, level: torch.Tensor, *,
               step: int, threshold: float, divergence: bool) -> List[torch.Tensor]:
    """``noisy``, ``guide``, ``level`` ``(N, 1, H, W)``, ``psd`` ``(N, 8, 8)`` (one dtype) -> [shrunk
    ``(N, 1, H, W)``, divergence (same, or ``(0,)`` unless asked for)]."""
    from .shrinkage import dct_matrix

    use_numba("numba", noisy.device, noisy.dtype)  # raises where the kernel cannot run; sets its threads
    yp, qp, plevel = _padded(noisy, guide, level, step)
    q = yp if qp is None else qp
    npdt = np.float32 if noisy.dtype == torch.float32 else np.float64
    num, cen, den = shrink_accumulate(
        to_numpy(yp[:, 0], npdt), to_numpy(q[:, 0], npdt), to_numpy(psd, npdt), to_numpy(plevel[:, 0], npdt),
        dct_matrix().numpy(), step, threshold=threshold, wiener=guide is not None, centre=divergence, parallel=True)
    H, W = noisy.shape[-2:]
    crop = (..., slice(PATCH - 1, PATCH - 1 + H), slice(PATCH - 1, PATCH - 1 + W))
    num, den = torch.from_numpy(num)[:, None], torch.from_numpy(den)[:, None]
    div = (torch.from_numpy(cen)[:, None] / den)[crop].contiguous() if divergence else noisy.new_empty(0)
    return [(num / den)[crop].contiguous(), div]


@dct_shrink.register_fake
def _dct_shrink_fake(noisy, guide, psd, level, *, step, threshold, divergence):
    return [torch.empty_like(noisy, memory_format=torch.contiguous_format),
            torch.empty_like(noisy, memory_format=torch.contiguous_format) if divergence else noisy.new_empty(0)]


def _setup(ctx, inputs, keyword_only_inputs, output):
    ctx.save_for_backward(*inputs)
    ctx.options = keyword_only_inputs


def _backward(ctx, grads):
    from .shrinkage import shrink_torch

    noisy, guide, psd, level = ctx.saved_tensors
    o = ctx.options
    H, W = noisy.shape[-2:]
    crop = (..., slice(PATCH - 1, PATCH - 1 + H), slice(PATCH - 1, PATCH - 1 + W))

    def value(noisy, guide, psd, level):
        yp, qp, plevel = _padded(noisy, guide, level, o["step"])
        out, _ = shrink_torch(yp, qp, psd, plevel, o["step"], o["threshold"], False, crop, cached=False)
        return out

    return tuple(recomputed_grads(value, grads[0], (noisy, guide, psd, level), ctx.needs_input_grad[:4]))


dct_shrink.register_autograd(_backward, setup_context=_setup)
