"""The DCT shrinkage kernel (:mod:`torch_ifd._dct_shrink`) as a ``torch.library`` custom op, for
``torch.compile``: ``torch_ifd::dct_shrink``.

The op takes the padded planes the kernel reads and returns the shrunk planes ``numerator /
denominator`` and the divergence ``centre / denominator`` at full padded size (the caller crops).
Its autograd formula differentiates the torch twin (:func:`torch_ifd.shrinkage.shrink_torch`) at
the same inputs: gains of hard thresholding are piecewise constant, so the gradient is that of the
linear map the gains select.
"""
from __future__ import annotations

from typing import List, Optional

import numpy as np
import torch

from ._backends import to_numpy, use_numba
from ._dct_shrink import shrink_accumulate
from ._ops import recomputed_grads

__all__ = ["dct_shrink"]


@torch.library.custom_op("torch_ifd::dct_shrink", mutates_args=())
def dct_shrink(noisy: torch.Tensor, guide: Optional[torch.Tensor], psd: torch.Tensor, level: torch.Tensor, *,
               step: int, threshold: float, divergence: bool) -> List[torch.Tensor]:
    """``noisy``, ``guide`` ``(N, 1, Hp, Wp)`` padded planes, ``psd`` ``(N, 8, 8)``, ``level`` the
    patch levels ``(N, 1, rows, cols)`` -> [shrunk ``(N, 1, Hp, Wp)``, divergence (same, or ``(0,)``)]."""
    from .shrinkage import dct_matrix

    use_numba("numba", noisy.device, noisy.dtype)  # raises where the kernel cannot run; sets its threads
    npdt = np.float32 if noisy.dtype == torch.float32 else np.float64
    q = noisy if guide is None else guide
    num, cen, den = shrink_accumulate(
        to_numpy(noisy[:, 0], npdt), to_numpy(q[:, 0], npdt), to_numpy(psd, npdt), to_numpy(level[:, 0], npdt),
        dct_matrix().numpy(), step, threshold=threshold, wiener=guide is not None, centre=divergence, parallel=True)
    num, den = torch.from_numpy(num)[:, None], torch.from_numpy(den)[:, None]
    div = torch.from_numpy(cen)[:, None] / den if divergence else noisy.new_empty(0)
    return [num / den, div]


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
    full = (..., slice(None), slice(None))

    def value(noisy, guide, psd, level):
        out, _ = shrink_torch(noisy, guide, psd, level, o["step"], o["threshold"], False, full, cached=False)
        return out

    g = recomputed_grads(value, grads[0], (noisy, guide, psd, level), ctx.needs_input_grad[:4])
    return tuple(g)


dct_shrink.register_autograd(_backward, setup_context=_setup)
