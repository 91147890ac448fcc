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
    def _wiener_rows(noisy, pilot, var, d, d2, step, first, stride, num, cen, den):
        # noisy, pilot, num, cen, den (N, Hp, Wp); var (N,); d (n, n) the DCT matrix (rows:
        # frequencies), d2 = d * d. Patch rows first, first + stride, ... of every plane; patch
        # (r, c) covers [r step, r step + n) x [c step, c step + n).
        # Per patch row: (1) the vertical transforms of its n-row strip, V = D S (n x Wp), shared by
        # all its patches; (2) each patch's horizontal transforms C = V[:, x0:x0+n] D^T, its gains
        # and weight, and the inverse's horizontal half, with the loops ordered so the innermost
        # runs over the row's patches (contiguous, vectorised: 8 x 8 loops per patch are too short);
        # (3) the inverse's vertical half, applied once per strip (D^T is the left factor of every
        # patch of the row, so the weighted patches are summed first).
        N, Hp, Wp = noisy.shape
        n = PATCH  # a compile-time constant: the patch loops unroll
        rows = (Hp - n) // step + 1
        cols = (Wp - n) // step + 1
        mine = (rows - first + stride - 1) // stride
        for job in prange(N * mine):
            p = job // mine
            y0 = (first + (job - p * mine) * stride) * step
            s2 = var[p]
            vy = np.zeros((n, Wp), dtype=noisy.dtype)        # D (noisy strip)
            vq = np.zeros((n, Wp), dtype=noisy.dtype)        # D (pilot strip)
            for i in range(n):
                for k in range(n):
                    dki = d[k, i]
                    for x in range(Wp):
                        vy[k, x] += dki * noisy[p, y0 + i, x]
                        vq[k, x] += dki * pilot[p, y0 + i, x]
            # the strips' columns regrouped per patch: sy[k, j, col] = vy[k, col step + j]
            sy = np.empty((n, n, cols), dtype=noisy.dtype)
            sq = np.empty((n, n, cols), dtype=noisy.dtype)
            for k in range(n):
                for j in range(n):
                    for col in range(cols):
                        sy[k, j, col] = vy[k, col * step + j]
                        sq[k, j, col] = vq[k, col * step + j]
            cy = np.zeros((n, n, cols), dtype=noisy.dtype)   # coefficients [k, l, patch]
            cq = np.zeros((n, n, cols), dtype=noisy.dtype)
            for k in range(n):
                for l in range(n):
                    for j in range(n):
                        a = d[l, j]
                        for col in range(cols):
                            cy[k, l, col] += a * sy[k, j, col]
                            cq[k, l, col] += a * sq[k, j, col]
            energy = np.zeros(cols, dtype=noisy.dtype)
            for k in range(n):
                for l in range(n):
                    for col in range(cols):
                        power = cq[k, l, col] * cq[k, l, col]
                        gain = power / (power + s2)
                        cy[k, l, col] *= gain          # g C
                        cq[k, l, col] = gain           # g
                        energy[col] += gain * gain
            for col in range(cols):
                energy[col] = 1.0 / max(energy[col], 1e-6)   # the patch's aggregation weight
            for k in range(n):
                for l in range(n):
                    for col in range(cols):
                        cy[k, l, col] *= energy[col]
                        cq[k, l, col] *= energy[col]
            # horizontal half of the inverse: (w g C) D and (w g) (D o D), per patch
            for k in range(n):
                for j in range(n):
                    for col in range(cols):
                        sy[k, j, col] = 0.0
                        sq[k, j, col] = 0.0
                    for l in range(n):
                        a = d[l, j]
                        b = d2[l, j]
                        for col in range(cols):
                            sy[k, j, col] += a * cy[k, l, col]
                            sq[k, j, col] += b * cq[k, l, col]
            # summed into the strip, then the vertical half once per strip
            for k in range(n):
                for x in range(Wp):
                    vy[k, x] = 0.0
                    vq[k, x] = 0.0
            wsum = np.zeros(Wp, dtype=noisy.dtype)
            for col in range(cols):
                for j in range(n):
                    wsum[col * step + j] += energy[col]
                    for k in range(n):
                        vy[k, col * step + j] += sy[k, j, col]
                        vq[k, col * step + j] += sq[k, j, col]
            for i in range(n):
                for k in range(n):
                    dki = d[k, i]
                    d2ki = d2[k, i]
                    for x in range(Wp):
                        num[p, y0 + i, x] += dki * vy[k, x]
                        cen[p, y0 + i, x] += d2ki * vq[k, x]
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
            _wiener_rows(noisy, pilot, var.astype(noisy.dtype), d, d * d, step, first, stride, num, cen, den)
    return num, cen, den
