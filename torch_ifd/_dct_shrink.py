r"""Sliding-window 8×8 DCT shrinkage (hard thresholding or empirical Wiener) as one fused CPU kernel.

The denoiser's two transform-domain steps (:mod:`torch_ifd.denoising`) are the same computation
with two gain rules, so they share this kernel. Every ``n × n`` patch of a padded plane on a grid of
stride ``step`` is transformed by the orthonormal 2D DCT, its coefficients :math:`c_k` are
multiplied by gains :math:`g_k`, and the patch is transformed back and added into the image with an
aggregation weight :math:`w`:

* **hard thresholding** (``wiener=False``): :math:`g_k = [c_k^2 > \lambda^2 v_k]`, the DC always
  kept, :math:`w = 1 / \sum_k g_k v_k` (the inverse variance of the patch estimate; with white
  noise BM3D's :math:`1 / (\sigma^2 N_{kept})`);
* **empirical Wiener** (``wiener=True``): with the guide's coefficients :math:`q_k`,
  :math:`g_k = q_k^2 / (q_k^2 + v_k)` for :math:`k \ne 0`, :math:`g_0 = 1`, and
  :math:`w = 1 / \sum_k g_k^2 v_k`.

The noise variance of coefficient :math:`k` of a patch is :math:`v_k = \mathrm{psd}_k \cdot \ell`,
the product of the plane's relative noise spectrum (``psd``, one ``n × n`` table per plane) and the
patch's noise level :math:`\ell` (``level``, one value per patch: the variance at the patch's
intensity). The DC gain is 1 in both rules, so a constant patch is returned unchanged.

Structure: the 2D DCT is separable, :math:`\mathrm{vec}^{-1}(K\,\mathrm{vec}\,P) = D P D^\top`, so a
transform costs ``2 n³`` multiply-adds instead of ``n⁴``; the vertical half is shared by all the
patches of a patch row (computed once per ``n``-row strip), and the loops over a row's patches are
innermost, so they vectorise. Patches overlap: the patch rows are taken in ``ceil(n / step)``
rounds, and within a round rows are far enough apart to be disjoint and run in parallel, handed out
dynamically (:func:`torch_ifd._backends.balanced`). Forward only: the differentiable path is
:func:`torch_ifd.denoising.dct_shrink`'s torch branch, tested to agree.
"""
from __future__ import annotations

import math

import numpy as np

from ._backends import HAVE_NUMBA, balanced

__all__ = ["shrink_accumulate", "PATCH"]

#: the patch side the kernel is compiled for (other sides take the torch path)
PATCH = 8

if HAVE_NUMBA:
    from numba import njit, prange

    @njit(parallel=True, fastmath=True, cache=True)
    def _shrink_rows(noisy, guide, psd, level, lam2, wiener, centre, d, d2, step, first, stride, num, cen, den):
        # noisy, guide, num, den (N, Hp, Wp); cen (N, Hp, Wp) when centre else unused; psd (N, n, n);
        # level (N, rows, cols) per patch; d (n, n) the DCT matrix (rows: frequencies), d2 = d * d.
        # Patch rows first, first + stride, ... of every plane; patch (r, c) covers
        # [r step, r step + n) x [c step, c step + n).
        N, Hp, Wp = noisy.shape
        n = PATCH  # a compile-time constant: the patch loops unroll
        rows = (Hp - n) // step + 1
        cols = (Wp - n) // step + 1
        mine = (rows - first + stride - 1) // stride
        for job in prange(N * mine):
            p = job // mine
            r = first + (job - p * mine) * stride
            y0 = r * step
            # (1) vertical transforms of the strip, V = D S (n x Wp), shared by the row's patches
            vy = np.zeros((n, Wp), dtype=noisy.dtype)
            vq = np.zeros((n, Wp), dtype=noisy.dtype)
            for i in range(n):
                for k in range(n):
                    dki = d[k, i]
                    for x in range(Wp):
                        vy[k, x] += dki * noisy[p, y0 + i, x]
                if wiener:
                    for k in range(n):
                        dki = d[k, i]
                        for x in range(Wp):
                            vq[k, x] += dki * guide[p, y0 + i, x]
            # (2) horizontal transforms of each patch, C = V[:, x0:x0+n] D^T: coefficients [k, l, patch]
            cy = np.zeros((n, n, cols), dtype=noisy.dtype)
            cq = np.zeros((n, n, cols), dtype=noisy.dtype)
            for k in range(n):
                for l in range(n):
                    for j in range(n):
                        a = d[l, j]
                        for col in range(cols):
                            cy[k, l, col] += a * vy[k, col * step + j]
                    if wiener:
                        for j in range(n):
                            a = d[l, j]
                            for col in range(cols):
                                cq[k, l, col] += a * vq[k, col * step + j]
            # (3) gains (cq is reused for them) and the patches' aggregation weights
            energy = np.zeros(cols, dtype=noisy.dtype)
            for k in range(n):
                for l in range(n):
                    s = psd[p, k, l]
                    for col in range(cols):
                        v = s * level[p, r, col]
                        if k == 0 and l == 0:
                            g = 1.0
                        elif wiener:
                            power = cq[k, l, col] * cq[k, l, col]
                            g = power / max(power + v, 1e-30)
                        else:
                            g = 1.0 if cy[k, l, col] * cy[k, l, col] > lam2 * v else 0.0
                        cy[k, l, col] *= g
                        cq[k, l, col] = g
                        energy[col] += g * g * v
            for col in range(cols):
                energy[col] = 1.0 / max(energy[col], 1e-30)
            for k in range(n):
                for l in range(n):
                    for col in range(cols):
                        cy[k, l, col] *= energy[col]
                        cq[k, l, col] *= energy[col]
            # (4) horizontal half of the inverse, (w g C) D, and of the divergence, (w g) (D o D),
            # summed into the strip; (5) the vertical half once per strip
            for k in range(n):
                for x in range(Wp):
                    vy[k, x] = 0.0
                    vq[k, x] = 0.0
            wsum = np.zeros(Wp, dtype=noisy.dtype)
            for col in range(cols):
                for j in range(n):
                    wsum[col * step + j] += energy[col]
            for k in range(n):
                for j in range(n):
                    for l in range(n):
                        a = d[l, j]
                        for col in range(cols):
                            vy[k, col * step + j] += a * cy[k, l, col]
                    if centre:
                        for l in range(n):
                            b = d2[l, j]
                            for col in range(cols):
                                vq[k, col * step + j] += b * cq[k, l, col]
            for i in range(n):
                for k in range(n):
                    dki = d[k, i]
                    for x in range(Wp):
                        num[p, y0 + i, x] += dki * vy[k, x]
                if centre:
                    for k in range(n):
                        d2ki = d2[k, i]
                        for x in range(Wp):
                            cen[p, y0 + i, x] += d2ki * vq[k, x]
                for x in range(Wp):
                    den[p, y0 + i, x] += wsum[x]


def shrink_accumulate(noisy: np.ndarray, guide: np.ndarray, psd: np.ndarray, level: np.ndarray, dct: np.ndarray,
                      step: int, *, threshold: float = 0.0, wiener: bool = True, centre: bool = False):
    r"""Aggregated shrunk patches of padded planes: ``(numerator, centre, denominator)``.

    Parameters
    ----------
    noisy, guide : numpy.ndarray
        ``(N, Hp, Wp)`` C-contiguous float32/float64, padded so that the stride-``step`` grid of
        ``n × n`` patches ends on the last row and column. ``guide`` is read only by the Wiener rule.
    psd : numpy.ndarray
        ``(N, n, n)`` relative noise variance of each DCT coefficient, per plane.
    level : numpy.ndarray
        ``(N, rows, cols)`` noise level (variance) of each patch of the grid, ``rows = (Hp - n) //
        step + 1`` and likewise ``cols``.
    dct : numpy.ndarray
        ``(n, n)`` orthonormal 1D DCT-II matrix (rows: frequencies).
    step : int
        Patch-grid stride.
    threshold : float
        :math:`\lambda` of the hard-thresholding rule (coefficients below :math:`\lambda` noise
        standard deviations are zeroed).
    wiener : bool
        Wiener gains from ``guide`` (True) or hard thresholding (False).
    centre : bool
        Also accumulate the divergence weights :math:`\sum_P w_P [(D\circ D)^\top g_P (D\circ D)]`.

    Returns
    -------
    numerator, centre, denominator : numpy.ndarray
        ``(N, Hp, Wp)``; ``centre`` is None unless asked for.
    """
    N, Hp, Wp = noisy.shape
    n = dct.shape[0]
    if n != PATCH:
        raise ValueError(f"the kernel is compiled for {PATCH} x {PATCH} patches, got {n} x {n}")
    num, den = np.zeros((N, Hp, Wp), dtype=noisy.dtype), np.zeros((N, Hp, Wp), dtype=noisy.dtype)
    cen = np.zeros((N, Hp, Wp) if centre else (1, 1, 1), dtype=noisy.dtype)
    stride = math.ceil(n / step)  # patch rows this far apart do not overlap
    rows = (Hp - n) // step + 1
    d = np.ascontiguousarray(dct, dtype=noisy.dtype)
    psd = np.ascontiguousarray(psd, dtype=noisy.dtype)
    level = np.ascontiguousarray(level, dtype=noisy.dtype)
    for first in range(min(stride, rows)):
        with balanced(N * ((rows - first + stride - 1) // stride)):
            _shrink_rows(noisy, guide, psd, level, float(threshold) ** 2, bool(wiener), bool(centre), d, d * d,
                         step, first, stride, num, cen, den)
    return num, (cen if centre else None), den
