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
import types

import numpy as np

from ._backends import HAVE_NUMBA, balanced

__all__ = ["shrink_accumulate", "PATCH"]

#: the patch side the kernel is compiled for (other sides take the torch path)
PATCH = 8

if HAVE_NUMBA:
    from numba import njit, prange

    @njit(fastmath=True, cache=True)
    def _forward(plane, y0, d, step, cols, out):
        # out[k, l, col] = the DCT coefficient (k, l) of patch (y0, col * step) of ``plane``:
        # the strip's vertical transforms V = D S (n x Wp), regrouped per patch so that the
        # horizontal transforms' innermost loop runs over the row's patches (contiguous)
        n = PATCH
        Wp = plane.shape[1]
        v = np.zeros((n, Wp), dtype=plane.dtype)
        for i in range(n):
            for k in range(n):
                dki = d[k, i]
                for x in range(Wp):
                    v[k, x] += dki * plane[y0 + i, x]
        s = np.empty((n, n, cols), dtype=plane.dtype)
        for k in range(n):
            for j in range(n):
                for col in range(cols):
                    s[k, j, col] = v[k, col * step + j]
        for k in range(n):
            for l in range(n):
                for col in range(cols):
                    out[k, l, col] = 0.0
                for j in range(n):
                    a = d[l, j]
                    for col in range(cols):
                        out[k, l, col] += a * s[k, j, col]

    @njit(fastmath=True, cache=True)
    def _inverse_add(coeff, d, step, y0, cols, weight, acc):
        # acc[y0:y0+n, :] += the weighted patches D^T (coeff) D of the row, summed into the strip
        # first (D^T is every patch's left factor), then its vertical half once per strip
        n = PATCH
        Wp = acc.shape[1]
        s = np.empty((n, n, cols), dtype=coeff.dtype)
        for k in range(n):
            for j in range(n):
                for col in range(cols):
                    s[k, j, col] = 0.0
                for l in range(n):
                    a = d[l, j]
                    for col in range(cols):
                        s[k, j, col] += a * coeff[k, l, col]
        v = np.zeros((n, Wp), dtype=coeff.dtype)
        for col in range(cols):
            w = weight[col]
            for k in range(n):
                for j in range(n):
                    v[k, col * step + j] += w * s[k, j, col]
        for i in range(n):
            for k in range(n):
                dki = d[k, i]
                for x in range(Wp):
                    acc[y0 + i, x] += dki * v[k, x]

    @njit(parallel=True, fastmath=True, cache=True)
    def _shrink_rows(noisy, guide, psd, level, lam2, wiener, centre, d, d2, step, first, stride, num, cen, den):
        # noisy, guide, num, den (N, Hp, Wp); cen (N, Hp, Wp) when centre else unused; psd (N, n, n);
        # level (N, rows, cols) per patch; d (n, n) the DCT matrix (rows: frequencies), d2 = d * d.
        # Patch rows first, first + stride, ... of every plane; patch (r, c) covers
        # [r step, r step + n) x [c step, c step + n).
        N, Hp, Wp = noisy.shape
        n = PATCH  # a compile-time constant: the aggregation loops below unroll
        # the gain loops run over k, l < m (= n) read from the array instead: LLVM unrolled those 8 x 8
        # loops around each vectorised column loop too, which cost 15% more compile time for no
        # measurable speed (docs/install.rst)
        m = d.shape[0]
        rows = (Hp - n) // step + 1
        cols = (Wp - n) // step + 1
        mine = (rows - first + stride - 1) // stride
        for job in prange(N * mine):
            p = job // mine
            r = first + (job - p * mine) * stride
            y0 = r * step
            cy = np.empty((n, n, cols), dtype=noisy.dtype)
            gain = np.empty((n, n, cols), dtype=noisy.dtype)
            _forward(noisy[p], y0, d, step, cols, cy)
            lv = level[p, r]
            energy = np.zeros(cols, dtype=noisy.dtype)
            if wiener:
                _forward(guide[p], y0, d, step, cols, gain)
                for k in range(m):
                    for l in range(m):
                        s = psd[p, k, l]
                        for col in range(cols):
                            v = s * lv[col]
                            power = gain[k, l, col] * gain[k, l, col]
                            g = power / max(power + v, 1e-30)
                            gain[k, l, col] = g
            else:
                for k in range(m):
                    for l in range(m):
                        s = psd[p, k, l] * lam2
                        for col in range(cols):
                            c = cy[k, l, col]
                            gain[k, l, col] = 1.0 if c * c > s * lv[col] else 0.0
            for col in range(cols):
                gain[0, 0, col] = 1.0  # the DC is kept
            for k in range(m):
                for l in range(m):
                    s = psd[p, k, l]
                    for col in range(cols):
                        g = gain[k, l, col]
                        energy[col] += g * g * s * lv[col]
                        cy[k, l, col] *= g
            for col in range(cols):
                energy[col] = 1.0 / max(energy[col], 1e-30)   # the patch's aggregation weight
            _inverse_add(cy, d, step, y0, cols, energy, num[p])
            if centre:
                _inverse_add(gain, d2, step, y0, cols, energy, cen[p])
            for col in range(cols):
                for j in range(n):
                    x = col * step + j
                    for i in range(n):
                        den[p, y0 + i, x] += energy[col]


    def _renamed(function, name):
        # numba's on-disk cache is keyed by the function's qualified name and bytecode, not by
        # ``parallel``: a serial build of the same function under the same name would load the
        # threaded one from the cache
        code = function.__code__.replace(co_name=name)
        copy = types.FunctionType(code, function.__globals__, name, function.__defaults__, function.__closure__)
        copy.__qualname__ = name
        return copy

    # the same loops compiled without threads, for processes that cannot start numba's pool
    # (:func:`torch_ifd._backends.use_serial_numba`); rows of a round are disjoint, so the result is
    # the parallel build's bit for bit
    _shrink_rows_serial = njit(fastmath=True, cache=True)(_renamed(_shrink_rows.py_func, "_shrink_rows_serial"))


def shrink_accumulate(noisy: np.ndarray, guide: np.ndarray, psd: np.ndarray, level: np.ndarray, dct: np.ndarray,
                      step: int, *, threshold: float = 0.0, wiener: bool = True, centre: bool = False,
                      parallel: bool = True):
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
    parallel : bool
        Run on numba's threads (True) or in the calling thread (the serial build; same result).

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
    args = (float(threshold) ** 2, bool(wiener), bool(centre), d, d * d, step)
    for first in range(min(stride, rows)):
        if not parallel:
            _shrink_rows_serial(noisy, guide, psd, level, *args, first, stride, num, cen, den)
            continue
        with balanced(N * ((rows - first + stride - 1) // stride)):
            _shrink_rows(noisy, guide, psd, level, *args, first, stride, num, cen, den)
    return num, (cen if centre else None), den
