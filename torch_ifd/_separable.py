r"""Separable 2D correlation of every plane of a ``(B, C, H, W)`` tensor with a pair of 1D kernels.

:func:`separable_filter` computes what :func:`kornia.filters.filter2d_separable` computes (a
correlation, no kernel flip; the borders padded by ``'reflect'``, ``'replicate'``, ``'circular'`` or
``'constant'`` zeros) with one shared pair of kernels for all planes, on either of two paths:

* a fused numba kernel (CPU float32/float64, no gradient needed; see :mod:`torch_ifd._backends`):
  each output row is accumulated in one contiguous, vectorised pass per tap;
* otherwise kornia's ``filter2d_separable`` (differentiable, any device), given all planes as the
  channels of one image.

Why not kornia's alone: its ``filter2d`` convolves a ``(B, C, H, W)`` batch with ``groups=C``, and on
CPU oneDNN's depthwise convolution is fast only with many channels. With one channel per image (the
denoiser's planes) it measured 5-40x slower per plane than the same planes as channels, and even
then its speed jumped by 3x between neighbouring sizes; the numba kernel was 4-20x faster than
kornia on 512² and 900² planes (``2 K`` multiply-adds per pixel for ``K`` taps, whatever the layout).
"""
from __future__ import annotations

import numpy as np
import torch

from ._backends import HAVE_NUMBA, balanced, to_numpy, use_numba

__all__ = ["separable_filter", "upsample_into"]

#: border modes, as numbers for the kernel
_MODES = {"reflect": 0, "replicate": 1, "circular": 2, "constant": 3}

if HAVE_NUMBA:
    from numba import njit, prange

    @njit(inline="always")
    def _index(i, n, mode):
        # map an out-of-range index into [0, n - 1]; -1 for a zero (constant) border
        if i >= 0 and i < n:
            return i
        if mode == 0:  # reflect about the edge pixels (period 2 (n - 1))
            if n == 1:
                return 0
            period = 2 * (n - 1)
            i = abs(i) % period
            return period - i if i >= n else i
        if mode == 1:
            return 0 if i < 0 else n - 1
        if mode == 2:
            return i % n
        return -1

    @njit(parallel=True, fastmath=True, cache=True)
    def _rows(x, k, mode, out):
        # x, out (P, H, W): out[p, y, c] = sum_i k[i] x[p, y, c + i - r]
        P, H, W = x.shape
        K = k.shape[0]
        r = K // 2
        for row in prange(P * H):
            p = row // H
            y = row - p * H
            src = x[p, y]
            acc = np.zeros(W, dtype=out.dtype)
            lo = min(r, W)
            hi = max(W - (K - 1 - r), lo)
            inner = acc[lo:hi]
            for i in range(K):
                w = k[i]
                d = i - r
                # interior: contiguous slices with non-negative indices, so the loop vectorises
                shifted = src[lo + d:hi + d]
                for c in range(hi - lo):
                    inner[c] += w * shifted[c]
                for c in range(0, lo):
                    j = _index(c + d, W, mode)
                    if j >= 0:
                        acc[c] += w * src[j]
                for c in range(hi, W):
                    j = _index(c + d, W, mode)
                    if j >= 0:
                        acc[c] += w * src[j]
            out[p, y] = acc

    @njit(parallel=True, fastmath=True, cache=True)
    def _columns(x, k, mode, out):
        # x, out (P, H, W): out[p, y, :] = sum_i k[i] x[p, y + i - r, :]
        P, H, W = x.shape
        K = k.shape[0]
        r = K // 2
        for row in prange(P * H):
            p = row // H
            y = row - p * H
            acc = np.zeros(W, dtype=out.dtype)
            for i in range(K):
                j = _index(y + i - r, H, mode)
                if j < 0:
                    continue
                w = k[i]
                src = x[p, j]
                for c in range(W):
                    acc[c] += w * src[c]
            out[p, y] = acc


    @njit(parallel=True, fastmath=True, cache=True)
    def _upsample_kernel(coarse, y0, y1, ty, x0, x1, tx, out):
        # coarse (C, hc, wc) planes; out (H, W, C) channels-last: out[y, x, c] = lerp(lerp(coarse[c,
        # y0, :], coarse[c, y1, :], ty[y])[x0], ..[x1], tx[x]), the order of torch.lerp in
        # prefilter._upsample
        H, W, C = out.shape
        wc = coarse.shape[2]
        for y in prange(H):
            rows = np.empty((C, wc), dtype=out.dtype)
            t = ty[y]
            for c in range(C):
                a = coarse[c, y0[y]]
                d = coarse[c, y1[y]]
                for i in range(wc):
                    rows[c, i] = a[i] + t * (d[i] - a[i])
            for x in range(W):
                u = tx[x]
                for c in range(C):
                    lo = rows[c, x0[x]]
                    out[y, x, c] = lo + u * (rows[c, x1[x]] - lo)


def _kornia_path(x: torch.Tensor, kx: torch.Tensor, ky: torch.Tensor, border_type: str) -> torch.Tensor:
    # all planes as the channels of one image: kornia then runs one depthwise convolution per pass.
    # Imported here: the numba path (the CLI's) does not need kornia's half-second import.
    from kornia.filters import filter2d_separable

    B, C, H, W = x.shape
    planes = x.reshape(1, B * C, H, W)
    out = filter2d_separable(planes, kx.to(x)[None], ky.to(x)[None], border_type=border_type)
    return out.view(B, C, H, W)


def separable_filter(x: torch.Tensor, kernel_x: torch.Tensor, kernel_y: torch.Tensor,
                     border_type: str = "reflect", backend: str = "auto") -> torch.Tensor:
    r"""Correlate every plane of ``x`` with ``kernel_x`` along W, then ``kernel_y`` along H.

    Parameters
    ----------
    x : Tensor
        ``(B, C, H, W)`` floating tensor.
    kernel_x, kernel_y : Tensor
        1D kernels ``(Kx,)`` and ``(Ky,)`` (odd lengths centre on the pixel, as in kornia).
    border_type : {'reflect', 'replicate', 'circular', 'constant'}
        Padding (``'reflect'`` mirrors without repeating the edge pixel).
    backend : {'auto', 'torch', 'numba'}
        See :mod:`torch_ifd._backends`.

    Returns
    -------
    Tensor
        ``(B, C, H, W)``, :math:`y[p, i, j] = \sum_{a, b} k_y[a]\, k_x[b]\, x[p, i + a - r_y, j + b - r_x]`.
    """
    if border_type not in _MODES:
        raise ValueError(f"border_type must be one of {tuple(_MODES)}, got {border_type!r}")
    kx, ky = kernel_x.reshape(-1), kernel_y.reshape(-1)
    if not use_numba(backend, x.device, x.dtype, [x, kx, ky]):
        return _kornia_path(x, kx, ky, border_type)
    B, C, H, W = x.shape
    dt = np.float32 if x.dtype == torch.float32 else np.float64
    planes = to_numpy(x.reshape(B * C, H, W), dt)
    mode = _MODES[border_type]
    tmp = np.empty_like(planes)
    with balanced(B * C * H):
        _rows(planes, to_numpy(kx, dt), mode, tmp)
        out = np.empty_like(planes)
        _columns(tmp, to_numpy(ky, dt), mode, out)
    return torch.from_numpy(out).view(B, C, H, W)


def upsample_into(coarse: np.ndarray, taps_y, taps_x, out: np.ndarray) -> None:
    """Bilinear upsampling of ``coarse`` ``(C, hc, wc)`` written into ``out`` ``(H, W, C)`` (one image's
    slice of a channels-last stack, contiguous); ``taps_y``, ``taps_x``: ``(i0, i1, t)`` per output
    row / column as :func:`torch_ifd.planar.prefilter._linear_taps` gives them."""
    y0, y1, ty = taps_y
    x0, x1, tx = taps_x
    with balanced(out.shape[0]):
        _upsample_kernel(np.ascontiguousarray(coarse), y0, y1, ty.astype(out.dtype), x0, x1, tx.astype(out.dtype), out)
