"""Fused gather-and-accumulate kernels for the CPU (numba).

Why hand-written: the IFD filtering equation is ``s`` trilinear lookups per output value. In eager
PyTorch every lookup position is a separate tensor expression (the grid arithmetic dominates, about
4x slower than a bare ``grid_sample``), and ``grid_sample`` itself re-reads the grid from memory.
Here one pass per output value computes each position, reads the 8 neighbouring texels of the
channels-last stack (all channels of a texel are contiguous) and accumulates, with nothing
materialised in between. The kernels are forward-only; the autograd path is the pure-torch one in
:mod:`torch_ifd.planar.filter`, and the two are tested to agree.

Coordinate conventions are those of ``grid_sample(..., padding_mode="reflection",
align_corners=True)``: positions are in pixels, reflected about the outermost pixel centres, and
the slice (scale) coordinate is clamped to ``[0, J - 1]``.
"""
from __future__ import annotations

import math

import numpy as np

from .._backends import balanced
from .._numba_types import as_type

try:  # numba is a core dependency, but keep the library importable without it
    from numba import njit, prange

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    HAVE_NUMBA = False

__all__ = ["HAVE_NUMBA", "gather_points", "gather_image", "shift_accumulate"]

if HAVE_NUMBA:

    @njit(inline="always", fastmath=True)
    def _reflect(p, n):
        # reflect a continuous coordinate into [0, n - 1] (period 2 (n - 1))
        if n == 1:
            return 0.0
        if p >= 0.0 and p <= n - 1:
            return p
        period = 2.0 * (n - 1)
        p = abs(p) % period
        if p > n - 1:
            p = period - p
        return p

    @njit(inline="always")
    def _term_cell(x, y, a, s_, dx, dy, z, W, H, J):
        # the cell of a term's lookup: the offset (dx, dy) turned and scaled by (a, s_) =
        # k (cos, sin) from pixel (x, y), reflected at the borders; slice coordinate z clamped
        px = _reflect(x + a * dx - s_ * dy, W)
        py = _reflect(y + s_ * dx + a * dy, H)
        return _cell(px, py, min(max(z, 0.0), J - 1.0), W, H, J)

    @njit(inline="always")
    def _corners(ix, iy, fx, fy, W, H):
        # the far corner of a cell (itself on a one-pixel axis) and the bilinear weights
        ix1 = ix + 1 if W > 1 else ix
        iy1 = iy + 1 if H > 1 else iy
        return ix1, iy1, (1.0 - fy) * (1.0 - fx), (1.0 - fy) * fx, fy * (1.0 - fx), fy * fx

    @njit(inline="always")
    def _member(pp, P):
        # the two family members a fractional member index pp mixes, and the fraction
        p0 = min(max(int(math.floor(pp)), 0), P - 1)
        p1 = p0 + 1 if p0 + 1 < P else p0
        return p0, p1, min(max(pp - p0, 0.0), 1.0)

    @njit(inline="always", fastmath=True)
    def _bilinear(stack, b, iz, iy, ix, iy1, ix1, c, w00, w01, w10, w11):
        return (w00 * stack[b, iz, iy, ix, c] + w01 * stack[b, iz, iy, ix1, c]
                + w10 * stack[b, iz, iy1, ix, c] + w11 * stack[b, iz, iy1, ix1, c])

    @njit(inline="always", fastmath=True)
    def _texel(stack, b, iz, iy, ix, iy1, ix1, c, C, w00, w01, w10, w11, phx, phy, quadratic):
        # bilinear read of channel c of slice iz; quadratic: minus the curvature correction
        # phi_x (1/2 d_xx s) + phi_y (1/2 d_yy s), the planes stored in channels C + c and 2 C + c
        v = _bilinear(stack, b, iz, iy, ix, iy1, ix1, c, w00, w01, w10, w11)
        if quadratic:
            v -= (phx * _bilinear(stack, b, iz, iy, ix, iy1, ix1, C + c, w00, w01, w10, w11)
                  + phy * _bilinear(stack, b, iz, iy, ix, iy1, ix1, 2 * C + c, w00, w01, w10, w11))
        return v

    @njit(inline="always")
    def _cell(px, py, z, W, H, J):
        # the lower corner of the 2 x 2 x 2 texels around (px, py, z) (reflected / clamped
        # coordinates) and the fractions within the cell; the last cell is used at the far edges
        ix = int(px)
        iy = int(py)
        iz = int(z)
        if ix > W - 2:
            ix = W - 2 if W > 1 else 0
        if iy > H - 2:
            iy = H - 2 if H > 1 else 0
        if iz > J - 2:
            iz = J - 2 if J > 1 else 0
        return ix, iy, iz, px - ix, py - iy, z - iz

    @njit(inline="always", fastmath=True)
    def _mixed_texel(stack, b, iz, iy, ix, iy1, ix1, c, C, w00, w01, w10, w11, phx, phy, quadratic, wz0, wz1, wz2):
        # channel c of slices iz, iz + 1, iz + 2 weighted wz0, wz1, wz2; the reads of a slice of
        # weight zero are skipped (a constant scale reads exact levels; linear mixes need only two)
        v = wz0 * _texel(stack, b, iz, iy, ix, iy1, ix1, c, C, w00, w01, w10, w11, phx, phy, quadratic)
        if wz1 != 0.0 or wz2 != 0.0:
            v += wz1 * _texel(stack, b, iz + 1, iy, ix, iy1, ix1, c, C, w00, w01, w10, w11, phx, phy, quadratic)
        if wz2 != 0.0:
            v += wz2 * _texel(stack, b, iz + 2, iy, ix, iy1, ix1, c, C, w00, w01, w10, w11, phx, phy, quadratic)
        return v

    @njit(parallel=True, fastmath=True, cache=True)
    def _gather_kernel(stack, cx, cy, ax, ay, zs, param, term_ox, term_oy, term_z, weights, out, quadratic,
                       slice_var, term_var):
        # stack (B, J, H, W, C) or, quadratic, (B, J, H, W, 3C); cx, cy, ax, ay, zs, param (B, N);
        # weights (P, S); out (B, N, C). slice_var (J,) ascending, term_var (S,): non-empty, three
        # slices are mixed by quadratic (Lagrange) interpolation in the variance at k^2 term_var[i]
        # instead of two linearly in z.
        # The channels are summed in groups of up to three, each channel in a local scalar (in a
        # register), the terms' positions computed again per group. With the sums in out[b, n, c]
        # (stored and reloaded every term: out may alias the stack for all LLVM knows) RGB per-pixel
        # filtering was 1.2x-1.45x slower with linear lookups, 1.1x-1.2x with quadratic ones, and
        # sample_prefiltered's scattered points 1.0x-1.1x (benchmarks/bench_lookup_kernels.py).
        # Dropping 'reassoc' from fastmath (as the sphere kernels do) measured no faster here.
        B, J, H, W, C = stack.shape
        if quadratic:
            C = C // 3
        N = cx.shape[1]
        S = term_ox.shape[0]
        P = weights.shape[0]
        for bn in prange(B * N):
            b = bn // N
            n = bn - b * N
            x0c = cx[b, n]
            y0c = cy[b, n]
            a = ax[b, n]
            s_ = ay[b, n]
            zshift = zs[b, n]
            p0, p1, tp = _member(param[b, n], P)
            for c0 in range(0, C, 3):
                nc = min(C - c0, 3)
                acc0 = 0.0
                acc1 = 0.0
                acc2 = 0.0
                for i in range(S):
                    w = weights[p0, i] + tp * (weights[p1, i] - weights[p0, i])
                    ix, iy, iz, fx, fy, fz = _term_cell(x0c, y0c, a, s_, term_ox[i], term_oy[i], term_z[i] + zshift,
                                                        W, H, J)
                    wz0 = w * (1.0 - fz)
                    wz1 = w * fz
                    wz2 = 0.0
                    if slice_var.shape[0] > 1:
                        # the slices whose variances bracket the scaled atom's (start from the pair z picks:
                        # at most a step or two away), then Lagrange weights in the variance on three
                        # slices from there (two when the stack has two)
                        target = (a * a + s_ * s_) * term_var[i]
                        target = min(max(target, slice_var[0]), slice_var[J - 1])
                        while iz < J - 2 and target > slice_var[iz + 1]:
                            iz += 1
                        while iz > 0 and target < slice_var[iz]:
                            iz -= 1
                        if J > 2:
                            if iz > J - 3:
                                iz = J - 3
                            va = slice_var[iz]
                            vb = slice_var[iz + 1]
                            vc = slice_var[iz + 2]
                            wz0 = w * ((target - vb) * (target - vc) / ((va - vb) * (va - vc)))
                            wz1 = w * ((target - va) * (target - vc) / ((vb - va) * (vb - vc)))
                            wz2 = w * ((target - va) * (target - vb) / ((vc - va) * (vc - vb)))
                        else:
                            t = (target - slice_var[0]) / (slice_var[1] - slice_var[0])
                            wz0 = w * (1.0 - t)
                            wz1 = w * t
                    phx = fx * (1.0 - fx)
                    phy = fy * (1.0 - fy)
                    ix1, iy1, w00, w01, w10, w11 = _corners(ix, iy, fx, fy, W, H)
                    acc0 += _mixed_texel(stack, b, iz, iy, ix, iy1, ix1, c0, C, w00, w01, w10, w11, phx, phy,
                                         quadratic, wz0, wz1, wz2)
                    if nc > 1:
                        acc1 += _mixed_texel(stack, b, iz, iy, ix, iy1, ix1, c0 + 1, C, w00, w01, w10, w11, phx, phy,
                                             quadratic, wz0, wz1, wz2)
                    if nc > 2:
                        acc2 += _mixed_texel(stack, b, iz, iy, ix, iy1, ix1, c0 + 2, C, w00, w01, w10, w11, phx, phy,
                                             quadratic, wz0, wz1, wz2)
                out[b, n, c0] = acc0
                if nc > 1:
                    out[b, n, c0 + 1] = acc1
                if nc > 2:
                    out[b, n, c0 + 2] = acc2

    @njit(inline="always")
    def _reflect_index(i, n):
        # reflect an integer index into [0, n - 1] about the edge centres (period 2 (n - 1))
        if n == 1:
            return 0
        if i >= 0 and i < n:
            return i
        period = 2 * (n - 1)
        i = abs(i) % period
        if i >= n:
            i = period - i
        return i

    @njit(parallel=True, fastmath=True, cache=True)
    def _shift_kernel(stack, term_j, term_dy, term_dx, term_w, out):
        # stack (B, C, J, H, W); per term: bilinear whole-image shift of slice term_j by the
        # integer part (dy, dx) plus one pixel, weights term_w[t] = (w00, w01, w10, w11):
        # out[y, x] += w00 s[y+dy, x+dx] + w01 s[y+dy, x+dx+1] + w10 s[y+dy+1, x+dx] + w11 s[y+dy+1, x+dx+1]
        # The four taps of a term are fused in one pass so the accumulator row is read and written
        # once per term rather than once per tap.
        B, C, J, H, W = stack.shape
        T = term_j.shape[0]
        for row in prange(B * C * H):
            bc = row // H
            y = row - bc * H
            b = bc // C
            c = bc - b * C
            acc = np.zeros(W, dtype=out.dtype)  # one row, stays in L1
            for t in range(T):
                dx = term_dx[t]
                w00 = term_w[t, 0]
                w01 = term_w[t, 1]
                w10 = term_w[t, 2]
                w11 = term_w[t, 3]
                s0 = stack[b, c, term_j[t], _reflect_index(y + term_dy[t], H)]
                s1 = stack[b, c, term_j[t], _reflect_index(y + term_dy[t] + 1, H)]
                lo = min(max(-dx, 0), W)
                hi = max(min(W - dx - 1, W), lo)
                for x in range(lo, hi):  # interior span: contiguous, vectorised
                    acc[x] += w00 * s0[x + dx] + w01 * s0[x + dx + 1] + w10 * s1[x + dx] + w11 * s1[x + dx + 1]
                for x in range(0, lo):
                    i0 = _reflect_index(x + dx, W)
                    i1 = _reflect_index(x + dx + 1, W)
                    acc[x] += w00 * s0[i0] + w01 * s0[i1] + w10 * s1[i0] + w11 * s1[i1]
                for x in range(hi, W):
                    i0 = _reflect_index(x + dx, W)
                    i1 = _reflect_index(x + dx + 1, W)
                    acc[x] += w00 * s0[i0] + w01 * s0[i1] + w10 * s1[i0] + w11 * s1[i1]
            out[b, c, y] = acc


def shift_accumulate(stack, term_j, term_dy, term_dx, term_w):
    """Sum of bilinear whole-image shifts of stack slices: ``(B, C, J, H, W) -> (B, C, H, W)``.

    ``term_j, term_dy, term_dx``: (T,) int64; ``term_w``: (T, 4) bilinear weights (w00, w01, w10, w11).
    """
    B, C, J, H, W = stack.shape
    out = np.empty((B, C, H, W), dtype=stack.dtype)
    with balanced(B * C * H):
        _shift_kernel(stack, term_j, term_dy, term_dx, term_w, out)
    return out


def gather_points(stack, cx, cy, ax, ay, zs, param, *, term_ox, term_oy, term_z, weights, quadratic=False,
                  slice_var=None, term_var=None):
    """Run the fused kernel on numpy arrays (see module docstring); returns ``(B, N, C)``.

    ``quadratic``: ``stack`` is ``(B, J, H, W, 3C)``, the curvature planes after the channels.
    ``slice_var`` (J,), ``term_var`` (S,): mix three slices of a scale space by quadratic
    interpolation in the variance (see :func:`torch_ifd.planar.filter.variance_taps`).
    """
    B, J, H, W, C = stack.shape
    out = np.empty((B, cx.shape[1], C // 3 if quadratic else C), dtype=stack.dtype)  # every value set by the kernel
    if slice_var is None:
        slice_var = term_var = np.zeros(0, dtype=stack.dtype)
    with balanced(B * cx.shape[1]):
        _gather_kernel(stack, cx, cy, ax, ay, zs, param, term_ox, term_oy, term_z, weights, out, quadratic,
                       slice_var, term_var)
    return out


if HAVE_NUMBA:

    @njit(inline="always")
    def _offset_span(lo_a, hi_a, lo_s, hi_s, dx, dy):
        # the range of a dx - s dy (x) and s dx + a dy (y) over a in [lo_a, hi_a], s in [lo_s, hi_s]
        ax0 = lo_a * dx
        ax1 = hi_a * dx
        sy0 = lo_s * dy
        sy1 = hi_s * dy
        sx0 = lo_s * dx
        sx1 = hi_s * dx
        ay0 = lo_a * dy
        ay1 = hi_a * dy
        return (min(ax0, ax1) - max(sy0, sy1), max(ax0, ax1) - min(sy0, sy1),
                min(sx0, sx1) + min(ay0, ay1), max(sx0, sx1) + max(ay0, ay1))

    @njit(inline="always", fastmath=True)
    def _reflect_typed(p, n):
        # _reflect in p's float type
        if n == 1:
            return as_type(p, 0)
        if p >= 0 and p <= n - 1:
            return p
        period = as_type(p, 2 * (n - 1))
        p = abs(p) % period
        if p > n - 1:
            p = period - p
        return p

    @njit(inline="always", fastmath=True)
    def _corner_weights(k, row, w, fx, fy, wts):
        # rows row .. row + 3 of wts: the bilinear weights of the corners (0, 0), (0, 1), (1, 0), (1, 1), times w
        gx = as_type(fx, 1) - fx
        lo = w - w * fy
        hi = w * fy
        wts[row, k] = lo * gx
        wts[row + 1, k] = lo * fx
        wts[row + 2, k] = hi * gx
        wts[row + 3, k] = hi * fx

    @njit(inline="always", fastmath=True)
    def _texel_weights(k, wt, fx, fy, fz, wts):
        # the 8 trilinear weights of lookup k, times the term weight wt: slice iz (rows 0-3), iz + 1 (4-7)
        wb = wt * fz
        _corner_weights(k, 0, wt - wb, fx, fy, wts)
        _corner_weights(k, 4, wb, fx, fy, wts)

    @njit(inline="always", fastmath=True)
    def _tile_positions(mode, n, X, Y, A, Sn, Z, WP, dx, dy, z0, W, H, J, cells, wts):
        # pass 1 of a term over a tile: the lookup cells (ix, iy, iz) and trilinear weights of its n
        # pixels. mode 0: every position inside [0, W - 1) x [0, H - 1) (no reflection); 1: within
        # one reflection of the image (branch-free |.| folds); 2: anything (the general reflection).
        # Modes 0 and 1 are branch-free loops that LLVM vectorises over the pixels.
        zero = as_type(dx, 0)
        zhi = as_type(dx, J - 1)
        xm = as_type(dx, W - 1)
        ym = as_type(dx, H - 1)
        jm2 = np.int32(max(J - 2, 0))
        wm2 = np.int32(max(W - 2, 0))
        hm2 = np.int32(max(H - 2, 0))
        if mode == 0:
            for k in range(n):
                px = X[k] + A[k] * dx - Sn[k] * dy
                py = Y[k] + Sn[k] * dx + A[k] * dy
                z = min(max(z0 + Z[k], zero), zhi)
                ix = np.int32(px)
                iy = np.int32(py)
                iz = min(np.int32(z), jm2)
                _texel_weights(k, WP[k], px - as_type(dx, ix), py - as_type(dx, iy), z - as_type(dx, iz), wts)
                cells[0, k] = ix
                cells[1, k] = iy
                cells[2, k] = iz
        elif mode == 1:
            for k in range(n):
                px = X[k] + A[k] * dx - Sn[k] * dy
                py = Y[k] + Sn[k] * dx + A[k] * dy
                px = xm - abs(xm - abs(px))
                py = ym - abs(ym - abs(py))
                z = min(max(z0 + Z[k], zero), zhi)
                ix = min(np.int32(px), wm2)
                iy = min(np.int32(py), hm2)
                iz = min(np.int32(z), jm2)
                _texel_weights(k, WP[k], px - as_type(dx, ix), py - as_type(dx, iy), z - as_type(dx, iz), wts)
                cells[0, k] = ix
                cells[1, k] = iy
                cells[2, k] = iz
        else:
            for k in range(n):
                px = _reflect_typed(X[k] + A[k] * dx - Sn[k] * dy, W)
                py = _reflect_typed(Y[k] + Sn[k] * dx + A[k] * dy, H)
                z = min(max(z0 + Z[k], zero), zhi)
                ix = max(min(np.int32(px), wm2), 0)
                iy = max(min(np.int32(py), hm2), 0)
                iz = min(np.int32(z), jm2)
                _texel_weights(k, WP[k], px - as_type(dx, ix), py - as_type(dx, iy), z - as_type(dx, iz), wts)
                cells[0, k] = ix
                cells[1, k] = iy
                cells[2, k] = iz

    @njit(inline="always", fastmath=True)
    def _tile_reads(n, b, flat, J, H, W, C, cells, wts, acc):
        # pass 2: for each pixel, the 8 texels of its cell, all channels, weighted and summed.
        # Indices are unsigned so that numba emits no negative-index wraparound per read; on a
        # one-texel axis the far texel is the near one.
        uC = np.uint64(C if W > 1 else 0)
        uR = np.uint64(W * C if H > 1 else 0)
        uS = np.uint64(H * W * C if J > 1 else 0)
        for k in range(n):
            t = np.uint64((((b * J + cells[2, k]) * H + cells[1, k]) * W + cells[0, k]) * C)
            w0 = wts[0, k]
            w1 = wts[1, k]
            w2 = wts[2, k]
            w3 = wts[3, k]
            w4 = wts[4, k]
            w5 = wts[5, k]
            w6 = wts[6, k]
            w7 = wts[7, k]
            for c in range(C):
                u = t + np.uint64(c)
                acc[c, k] += (w0 * flat[u] + w1 * flat[u + uC] + w2 * flat[u + uR] + w3 * flat[u + uR + uC]
                              + w4 * flat[u + uS] + w5 * flat[u + uS + uC] + w6 * flat[u + uS + uR]
                              + w7 * flat[u + uS + uR + uC])

    @njit(parallel=True, fastmath=True, cache=True)
    def _gather_image_kernel(stack, oy, ox, ax, ay, zs, param, term_ox, term_oy, term_z, weights, tile, out):
        # stack (B, J, H, W, C) channels-last; out (B, C, h, w): the pixels [oy, oy + h) x [ox, ox + w)
        # of the stack, one tile x tile block per parallel job. ax, ay, zs, param (Bm, hm, wm), each
        # axis 1 (broadcast) or out's; term tables in the stack's dtype. Term-major inside a tile: for
        # one term, pass 1 computes the cells and weights of all the tile's pixels (vectorised; the
        # reflection is chosen once per term from the range of the tile's positions), pass 2 reads
        # and accumulates (the tile's reads of one term are neighbouring texels).
        B, J, H, W, C = stack.shape
        h, w = out.shape[2], out.shape[3]
        S = term_ox.shape[0]
        P = weights.shape[0]
        flat = stack.reshape(-1)
        nty = (h + tile - 1) // tile
        ntx = (w + tile - 1) // tile
        for job in prange(B * nty * ntx):
            b = job // (nty * ntx)
            r = job - b * (nty * ntx)
            ty = r // ntx
            y0 = ty * tile
            x0 = (r - ty * ntx) * tile
            th = min(tile, h - y0)
            tw = min(tile, w - x0)
            n = th * tw
            dt = term_ox.dtype
            X = np.empty(n, dtype=dt)
            Y = np.empty(n, dtype=dt)
            A = np.empty(n, dtype=dt)
            Sn = np.empty(n, dtype=dt)
            Z = np.empty(n, dtype=dt)
            WP = np.empty(n, dtype=dt)
            P0 = np.zeros(n, dtype=np.int64)
            TP = np.zeros(n, dtype=dt)
            cells = np.empty((3, n), dtype=np.int32)
            wts = np.empty((8, n), dtype=dt)
            acc = np.zeros((C, n), dtype=dt)
            lo_a = hi_a = ax[min(b, ax.shape[0] - 1), 0, 0]
            lo_s = hi_s = ay[min(b, ay.shape[0] - 1), 0, 0]
            k = 0
            for yy in range(y0, y0 + th):
                for xx in range(x0, x0 + tw):
                    a = ax[min(b, ax.shape[0] - 1), min(yy, ax.shape[1] - 1), min(xx, ax.shape[2] - 1)]
                    s_ = ay[min(b, ay.shape[0] - 1), min(yy, ay.shape[1] - 1), min(xx, ay.shape[2] - 1)]
                    A[k] = a
                    Sn[k] = s_
                    Z[k] = zs[min(b, zs.shape[0] - 1), min(yy, zs.shape[1] - 1), min(xx, zs.shape[2] - 1)]
                    X[k] = as_type(a, ox + xx)
                    Y[k] = as_type(a, oy + yy)
                    if P > 1:
                        p0, p1, tp = _member(param[min(b, param.shape[0] - 1), min(yy, param.shape[1] - 1),
                                                   min(xx, param.shape[2] - 1)], P)
                        P0[k] = p0
                        TP[k] = tp
                    lo_a = min(lo_a, a)
                    hi_a = max(hi_a, a)
                    lo_s = min(lo_s, s_)
                    hi_s = max(hi_s, s_)
                    k += 1
            for i in range(S):
                dx = term_ox[i]
                dy = term_oy[i]
                for k in range(n):
                    if P > 1:
                        p1 = min(P0[k] + 1, P - 1)
                        WP[k] = weights[P0[k], i] + TP[k] * (weights[p1, i] - weights[P0[k], i])
                    else:
                        WP[k] = weights[0, i]
                lx, hx, ly, hy = _offset_span(lo_a, hi_a, lo_s, hi_s, dx, dy)
                # the tile's positions of this term lie in [xlo, xhi] x [ylo, yhi] (half a pixel of
                # margin against rounding: a cell's far corner must stay inside the row)
                xlo = ox + x0 + lx - 0.5
                xhi = ox + x0 + tw - 1 + hx + 0.5
                ylo = oy + y0 + ly - 0.5
                yhi = oy + y0 + th - 1 + hy + 0.5
                mode = 2
                if W > 1 and H > 1:
                    if xlo >= 0 and xhi < W - 1 and ylo >= 0 and yhi < H - 1:
                        mode = 0
                    elif xlo > -(W - 1) and xhi < 2 * (W - 1) and ylo > -(H - 1) and yhi < 2 * (H - 1):
                        mode = 1
                _tile_positions(mode, n, X, Y, A, Sn, Z, WP, dx, dy, term_z[i], W, H, J, cells, wts)
                _tile_reads(n, b, flat, J, H, W, C, cells, wts, acc)
            k = 0
            for yy in range(y0, y0 + th):
                for xx in range(x0, x0 + tw):
                    for c in range(C):
                        out[b, c, yy, xx] = acc[c, k]
                    k += 1


def gather_image(stack, origin, size, ax, ay, zs, param, *, term_ox, term_oy, term_z, weights, tile: int = 16):
    """The lookups of the pixels of a ``size = (h, w)`` block of the images at ``origin = (y0, x0)``: ``(B, C, h, w)``.

    ``stack`` (B, J, H, W, C) channels-last, contiguous; ``ax, ay, zs, param`` the per-pixel
    ``k cos``, ``k sin``, slice shift and member index as (Bm, hm, wm) arrays, each axis of length
    1 (broadcast) or the block's; the term tables in the stack's dtype (arithmetic is done in it).
    Pixels are visited in ``tile x tile`` blocks, one term at a time inside a block: the positions
    and weights of a term for the whole block in one vectorised pass, then the reads (neighbouring
    pixels read neighbouring texels); summed in a block-sized accumulator. Linear lookups only (the
    quadratic ones and scattered points go through :func:`gather_points`). Speed against the point
    kernel: ``benchmarks/bench_lookup_speed.py``.
    """
    B, J, H, W, C = stack.shape
    h, w = size
    out = np.empty((B, C, h, w), dtype=stack.dtype)
    with balanced(B * (-(-h // tile)) * (-(-w // tile))):
        _gather_image_kernel(np.ascontiguousarray(stack), int(origin[0]), int(origin[1]), ax, ay, zs, param,
                             term_ox, term_oy, term_z, weights, tile, out)
    return out
