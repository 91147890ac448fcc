r"""Sliding-window DCT shrinkage with a noise model: hard thresholding and empirical Wiener filtering.

The transform-domain steps of :func:`torch_ifd.denoise`. Every ``8 × 8`` patch of a plane, on a
grid of stride ``step``, is transformed by the orthonormal 2D DCT; each coefficient :math:`c_k` is
multiplied by a gain :math:`g_k`; the patches are transformed back and averaged with weights
:math:`w` (Dabov et al. 2007, without the block matching; Yaroslavsky's sliding-window DCT).

The noise may be coloured and signal-dependent: coefficient :math:`k` of a patch has noise variance

.. math:: v_k = \mathrm{psd}_k \; \bar\ell, \qquad \bar\ell = \text{mean of the level map over the patch},

with ``psd`` the plane's relative DCT noise spectrum (:attr:`torch_ifd.noise.NoiseModel.psd`) and
``level`` a per-pixel noise variance map (from :meth:`torch_ifd.noise.NoiseModel.level_map`).

Gain rules (the DC gain is always 1, so a constant patch is returned unchanged):

* hard thresholding (``guide=None``): :math:`g_k = [c_k^2 > \lambda^2 v_k]`,
  :math:`w = 1 / \sum_k g_k v_k`;
* empirical Wiener (a ``guide`` with coefficients :math:`q_k`): :math:`g_k = q_k^2 / (q_k^2 + v_k)`,
  :math:`w = 1 / \sum_k g_k^2 v_k`.

The weights are the inverse variances of the patch estimates, which reduce to BM3D's
:math:`1/(\sigma^2 N_{kept})` and :math:`1/(\sigma^2 \|g\|^2)` for white noise.

References
----------
K. Dabov, A. Foi, V. Katkovnik, K. Egiazarian, "Image denoising by sparse 3-D transform-domain
collaborative filtering", IEEE TIP 16(8), 2007. L. Yaroslavsky, K. Egiazarian, J. Astola, "Transform
domain image restoration methods: review, comparison and interpretation", Proc. SPIE 4304, 2001.
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["dct_shrink", "dct_matrix", "PATCH", "HARD_THRESHOLD"]

#: side of the DCT patches (pixels)
PATCH = 8
#: hard-thresholding factor lambda (BM3D's 2.7 standard deviations)
HARD_THRESHOLD = 2.7


def dct_matrix(n: int = PATCH, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """``(n, n)`` orthonormal 1D DCT-II matrix (rows: frequencies), built in float64."""
    k = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(n, dtype=torch.float64)[None]
    d = torch.cos(math.pi * (2 * i + 1) * k / (2 * n)) * math.sqrt(2.0 / n)
    d[0] /= math.sqrt(2.0)
    return d.to(dtype=dtype, device=device)


@lru_cache(maxsize=8)
def _dct2_matrix(n: int, dtype: torch.dtype, device: str) -> torch.Tensor:
    """``(n², n²)`` orthonormal 2D DCT-II: coefficients = ``K @ vec(patch)`` (row-major patch)."""
    d = dct_matrix(n)
    return torch.kron(d, d).to(dtype=dtype, device=device)


def patch_grid_pad(image: torch.Tensor, n: int, step: int) -> torch.Tensor:
    """Reflect-pad by ``n - 1`` (every pixel lies in the same number of patches), then extend so that
    the last patch of the stride-``step`` grid ends on the last row/column."""
    p = n - 1
    mode = "reflect" if min(image.shape[-2:]) > p else "replicate"
    padded = F.pad(image, (p, p, p, p), mode=mode)
    eh, ew = (-(padded.shape[-2] - n)) % step, (-(padded.shape[-1] - n)) % step
    return F.pad(padded, (0, ew, 0, eh), mode="replicate") if eh or ew else padded


def patch_levels(level: torch.Tensor, n: int, step: int) -> torch.Tensor:
    """``(N, 1, rows, cols)`` mean of the padded level map over each patch of the grid."""
    return F.avg_pool2d(patch_grid_pad(level, n, step), n, stride=step)


def _check_planes(noisy, guide, psd, level):
    from ._checks import check_tensor

    check_tensor(noisy, "noisy")
    if noisy.dim() != 4 or noisy.shape[1] != 1:
        raise ValueError(f"noisy must have shape (N, 1, H, W), got {tuple(noisy.shape)}")
    N = noisy.shape[0]
    if guide is not None and tuple(guide.shape) != tuple(noisy.shape):
        raise ValueError(f"guide must have noisy's shape {tuple(noisy.shape)}, got {tuple(guide.shape)}")
    if tuple(psd.shape) != (N, PATCH, PATCH):
        raise ValueError(f"psd must have shape ({N}, {PATCH}, {PATCH}), got {tuple(psd.shape)}")
    if tuple(level.shape) != tuple(noisy.shape):
        raise ValueError(f"level must have noisy's shape {tuple(noisy.shape)}, got {tuple(level.shape)}")


def dct_shrink(
    noisy: torch.Tensor,
    guide: Optional[torch.Tensor] = None,
    *,
    psd: torch.Tensor,
    level: torch.Tensor,
    step: int = 3,
    threshold: float = HARD_THRESHOLD,
    divergence: bool = False,
    backend: str = "auto",
) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    r"""Sliding-window 8×8 DCT hard thresholding (no ``guide``) or empirical Wiener filter (a ``guide``).

    Parameters
    ----------
    noisy : Tensor
        ``(N, 1, H, W)`` noisy planes.
    guide : Tensor, optional
        ``(N, 1, H, W)`` an estimate of the clean planes (the Wiener rule's signal powers); None:
        hard thresholding.
    psd : Tensor
        ``(N, 8, 8)`` relative noise variance of each DCT coefficient (mean 1 for a level map of
        pixel variances; all ones for white noise).
    level : Tensor
        ``(N, 1, H, W)`` noise variance per pixel (a patch uses its mean over the patch).
    step : int
        Stride of the patch grid (1: every patch; larger is faster and slightly worse).
    threshold : float
        Hard-thresholding factor :math:`\lambda` (in noise standard deviations).
    divergence : bool
        Also return :math:`\partial \hat x_i / \partial y_i` at fixed gains (exact for the Wiener
        rule at a fixed guide; reflections into the border padding neglected).
    backend : {'auto', 'torch', 'numba'}
        ``'numba'``: the fused kernel of :mod:`torch_ifd._dct_shrink` (CPU, forward only);
        ``'torch'``: unfold, matrix products and fold (differentiable, any device); ``'auto'``:
        numba where it can run (:mod:`torch_ifd._backends`).

    Returns
    -------
    estimate : Tensor
        ``(N, 1, H, W)``.
    divergence : Tensor or None
        ``(N, 1, H, W)`` when asked for.

    Notes
    -----
    For a patch :math:`P` with coefficients :math:`c = K\,\mathrm{vec}(P)`, gains :math:`g` and
    weight :math:`w`, the image is :math:`\hat x_i = \sum_{P\ni i} w_P [K^\top (g_P \odot c_P)]_i /
    \sum_{P \ni i} w_P`, and the divergence :math:`\sum_{P\ni i} w_P \sum_k g_{P,k} K_{k,i}^2 /
    \sum_{P\ni i} w_P`. See the module docstring for the gains and weights.

    Examples
    --------
    >>> y = 0.5 + 0.1 * torch.randn(1, 1, 32, 32, generator=torch.Generator().manual_seed(0))
    >>> flat, level = torch.ones(1, 8, 8), torch.full_like(y, 0.01)
    >>> basic, _ = dct_shrink(y, psd=flat, level=level)
    >>> final, _ = dct_shrink(y, basic, psd=flat, level=level)
    >>> bool(((final - 0.5).std() < 0.5 * (y - 0.5).std()).item())
    True
    """
    from ._backends import check_backend, to_numpy, use_numba, use_serial_numba
    from ._dct_shrink import PATCH as KERNEL_PATCH, shrink_accumulate
    from ._ops import traced_kernels
    from ._shrink_ops import dct_shrink as dct_shrink_op

    backend = check_backend(backend)
    _check_planes(noisy, guide, psd, level)
    N, _, H, W = noisy.shape
    n, p = PATCH, PATCH - 1
    crop = (..., slice(p, p + H), slice(p, p + W))
    if n == KERNEL_PATCH and traced_kernels(backend, noisy.device, noisy.dtype):  # under torch.compile
        g = None if guide is None else guide.to(noisy.dtype)
        out, div = dct_shrink_op(noisy, g, psd.to(noisy), level.to(noisy.dtype), step=step, threshold=float(threshold),
                                 divergence=divergence)
        return out, (div if divergence else None)
    yp = patch_grid_pad(noisy, n, step)
    qp = yp if guide is None else patch_grid_pad(guide.to(noisy.dtype), n, step)
    plevel = patch_levels(level.to(noisy.dtype), n, step)            # (N, 1, rows, cols)
    psd = psd.to(device=noisy.device, dtype=noisy.dtype)
    tensors = [t for t in (noisy, guide, psd, level) if t is not None]
    unsupported = None if n == KERNEL_PATCH else f"the kernel is compiled for {KERNEL_PATCH} x {KERNEL_PATCH} patches"
    parallel = use_numba(backend, noisy.device, noisy.dtype, tensors, unsupported=unsupported)
    # a forked worker that cannot start numba's threads runs the serial build rather than the torch
    # twin: hard thresholding turns a rounding difference into a flipped coefficient
    if parallel or use_serial_numba(backend, noisy.device, noisy.dtype, tensors, unsupported=unsupported):
        npdt = np.float32 if noisy.dtype == torch.float32 else np.float64
        numerator, centre, denominator = shrink_accumulate(
            to_numpy(yp[:, 0], npdt), to_numpy(qp[:, 0], npdt), to_numpy(psd, npdt), to_numpy(plevel[:, 0], npdt),
            dct_matrix(n).numpy(), step, threshold=threshold, wiener=guide is not None, centre=divergence,
            parallel=parallel)
        num, den = torch.from_numpy(numerator)[:, None], torch.from_numpy(denominator)[:, None]
        div = (torch.from_numpy(centre)[:, None] / den)[crop] if divergence else None
        return (num / den)[crop], div
    return shrink_torch(yp, None if guide is None else qp, psd, plevel, step, threshold, divergence, crop)


def shrink_torch(yp, qp, psd, plevel, step: int, threshold: float, divergence: bool, crop, *, cached: bool = True):
    """The differentiable twin of the kernel (unfold, matrix products, fold); ``cached=False``
    builds the DCT matrix afresh (a traced backward cannot read a cached tensor)."""
    n = PATCH
    N = yp.shape[0]
    K = _dct2_matrix(n, yp.dtype, str(yp.device)) if cached else torch.kron(*[dct_matrix(n)] * 2).to(yp)
    size = yp.shape[-2:]
    coeffs = K @ F.unfold(yp, n, stride=step)                          # (N, n², L)
    var = psd.reshape(N, n * n, 1) * plevel.reshape(N, 1, -1)
    if qp is None:
        gain = (coeffs * coeffs > threshold**2 * var).to(yp.dtype)
    else:
        guide = K @ F.unfold(qp, n, stride=step)
        power = guide * guide
        gain = power / (power + var).clamp_min(1e-30)
    gain = torch.cat([torch.ones_like(gain[:, :1]), gain[:, 1:]], dim=1)   # the DC is kept
    weight = 1.0 / (gain * gain * var).sum(dim=1, keepdim=True).clamp_min(1e-30)  # (N, 1, L)
    numerator = F.fold(K.T @ (gain * coeffs) * weight, size, n, stride=step)
    denominator = F.fold(weight.expand(-1, n * n, -1), size, n, stride=step)
    div = None
    if divergence:
        div = (F.fold((K * K).T @ gain * weight, size, n, stride=step) / denominator)[crop]
    return (numerator / denominator)[crop], div
