r"""The sliding-DCT empirical Wiener step of the denoiser as one fused CPU kernel (numba).

:func:`torch_ifd.denoising.wiener_dct` in eager PyTorch unfolds the padded image into its
``n × n`` patches (a copy ``n² / step²`` times the image, 7× at ``n = 8``, stride 3), multiplies
them by the ``(n², n²)`` 2D DCT matrix four times and folds three results back. This kernel does
the same arithmetic patch by patch, with nothing materialised:

* the 2D DCT is separable, :math:`K\,\mathrm{vec}(P) = \mathrm{vec}(D P D^\top)`, so a transform
  costs ``2 n³`` multiply-adds instead of ``n⁴`` (4× fewer at ``n = 8``), and so are the inverse
  :math:`D^\top (g \odot C) D` and the divergence's :math:`(D \circ D)^\top g\, (D \circ D)`;
* each patch's results are added straight into the three accumulators (numerator, centre weight,
  aggregation weight).

Patches overlap, so threads must not add into the same pixels at once: the patch rows are taken
in ``ceil(n / step)`` rounds, and within a round the rows are far enough apart to be disjoint
and run in parallel, handed out dynamically (:func:`torch_ifd._backends.balanced`). Forward only:
the differentiable path is the torch one, tested to agree.
"""
from __future__ import annotations

import math

import numpy as np

from ._backends import HAVE_NUMBA, balanced

__all__ = ["wiener_accumulate", "PATCH"]

#: the patch side the kernel is compiled for (other sides take the torch path)
PATCH = 8

if HAVE_NUMBA:
    from numba import njit, prange

    @njit(parallel=True, fastmath=True, cache=True)
    def _wiener_rows(noisy, pilot, var, d, dt, d2, step, first, stride, num, cen, den):
        # noisy, pilot, num, cen, den (N, Hp, Wp); var (N,); d (n, n) the DCT matrix (rows:
        # frequencies), dt its transpose, d2 = d * d. Patch rows first, first + stride, ... of every
        # plane; patch (r, c) covers [r step, r step + n) x [c step, c step + n).
        # Per patch row, the vertical transforms of its n-row strip are shared by all its patches:
        # V = D S (n x Wp) for the noisy and the pilot strip; per patch only the horizontal
        # transforms C = V[:, x0:x0+n] D^T remain. The inverse is split alike: the patches' (g C) D
        # and g (D o D) are summed, weighted, into strip buffers, and D^T, (D o D)^T are applied
        # once per strip (the left factor is the same for every patch of the row).
        N, Hp, Wp = noisy.shape
        n = PATCH  # a compile-time constant: the patch loops unroll
        rows = (Hp - n) // step + 1
        cols = (Wp - n) // step + 1
        mine = (rows - first + stride - 1) // stride
        for job in prange(N * mine):
            p = job // mine
            y0 = (first + (job - p * mine) * stride) * step
            s2 = var[p]
            vy = np.zeros((n, Wp), dtype=noisy.dtype)  # D (noisy strip)
            vq = np.zeros((n, Wp), dtype=noisy.dtype)  # D (pilot strip)
            zn = np.zeros((n, Wp), dtype=noisy.dtype)  # sum of w (g C) D
            zc = np.zeros((n, Wp), dtype=noisy.dtype)  # sum of w g (D o D)
            wsum = np.zeros(Wp, dtype=noisy.dtype)     # sum of w over the patches covering a column
            c = np.empty((n, n), dtype=noisy.dtype)
            q = np.empty((n, n), dtype=noisy.dtype)
            for i in range(n):
                for k in range(n):
                    dki = d[k, i]
                    for x in range(Wp):  # contiguous, vectorised
                        vy[k, x] += dki * noisy[p, y0 + i, x]
                        vq[k, x] += dki * pilot[p, y0 + i, x]
            for col in range(cols):
                x0 = col * step
                for k in range(n):
                    for l in range(n):
                        c[k, l] = 0.0
                        q[k, l] = 0.0
                    for j in range(n):
                        a = vy[k, x0 + j]
                        b = vq[k, x0 + j]
                        for l in range(n):
                            c[k, l] += a * dt[j, l]
                            q[k, l] += b * dt[j, l]
                energy = 0.0
                for k in range(n):
                    for l in range(n):
                        power = q[k, l] * q[k, l]
                        gain = power / (power + s2)
                        c[k, l] *= gain
                        q[k, l] = gain
                        energy += gain * gain
                w = 1.0 / max(energy, 1e-6)
                for k in range(n):
                    for l in range(n):
                        a = w * c[k, l]
                        b = w * q[k, l]
                        for j in range(n):
                            zn[k, x0 + j] += a * d[l, j]
                            zc[k, x0 + j] += b * d2[l, j]
                for j in range(n):
                    wsum[x0 + j] += w
            for k in range(n):
                for i in range(n):
                    dki = d[k, i]
                    d2ki = d2[k, i]
                    for x in range(Wp):
                        num[p, y0 + i, x] += dki * zn[k, x]
                        cen[p, y0 + i, x] += d2ki * zc[k, x]
            for i in range(n):
                for x in range(Wp):
                    den[p, y0 + i, x] += wsum[x]


def wiener_accumulate(noisy: np.ndarray, pilot: np.ndarray, var: np.ndarray, dct: np.ndarray, step: int):
    """Aggregated patch estimates of the padded planes: ``(numerator, centre, denominator)``.

    Parameters
    ----------
    noisy, pilot : numpy.ndarray
        ``(N, Hp, Wp)`` C-contiguous float32/float64, padded so the stride-``step`` grid of
        ``n × n`` patches ends on the last row and column.
    var : numpy.ndarray
        ``(N,)`` noise variance per plane.
    dct : numpy.ndarray
        ``(n, n)`` orthonormal 1D DCT-II matrix (rows: frequencies).
    step : int
        Patch-grid stride.

    Returns
    -------
    numerator, centre, denominator : numpy.ndarray
        ``(N, Hp, Wp)``: :math:`\\sum_P w_P [D^\\top (g_P \\odot C_P) D]`,
        :math:`\\sum_P w_P [(D\\circ D)^\\top g_P (D \\circ D)]` and :math:`\\sum_P w_P` over the
        patches covering each pixel.
    """
    N, Hp, Wp = noisy.shape
    n = dct.shape[0]
    if n != PATCH:
        raise ValueError(f"the kernel is compiled for {PATCH} x {PATCH} patches, got {n} x {n}")
    num, cen, den = (np.zeros((N, Hp, Wp), dtype=noisy.dtype) for _ in range(3))
    stride = math.ceil(n / step)  # patch rows this far apart do not overlap
    rows = (Hp - n) // step + 1
    d = np.ascontiguousarray(dct, dtype=noisy.dtype)
    for first in range(min(stride, rows)):
        with balanced(N * ((rows - first + stride - 1) // stride)):
            _wiener_rows(noisy, pilot, var.astype(noisy.dtype), d, np.ascontiguousarray(d.T), d * d, step, first, stride,
                         num, cen, den)
    return num, cen, den
