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

    @njit(parallel=True, cache=True)  # no fastmath: it lets LLVM vectorise the term loop into slow gathers
    def _gather_image_kernel(stack, oy, ox, ax, ay, zs, param, term_ox, term_oy, term_z, weights, tile, out):
        # stack (B, J, H, W, C) with C in {1, 2}; out (B, C, h, w): the pixels [oy, oy + h) x
        # [ox, ox + w) of the stack, visited in tile x tile blocks (one block per parallel job) and
        # accumulated in registers; ax, ay, zs, param (Bm, hm, wm), each axis 1 (broadcast) or out's.
        B, J, H, W, C = stack.shape
        h, w = out.shape[2], out.shape[3]
        S = term_ox.shape[0]
        P = weights.shape[0]
        two = C == 2
        nty = (h + tile - 1) // tile
        ntx = (w + tile - 1) // tile
        for job in prange(B * nty * ntx):
            b = job // (nty * ntx)
            r = job - b * (nty * ntx)
            ty = r // ntx
            y0 = ty * tile
            x0 = (r - ty * ntx) * tile
            for y in range(y0, min(y0 + tile, h)):
                for x in range(x0, min(x0 + tile, w)):
                    a = ax[min(b, ax.shape[0] - 1), min(y, ax.shape[1] - 1), min(x, ax.shape[2] - 1)]
                    s_ = ay[min(b, ay.shape[0] - 1), min(y, ay.shape[1] - 1), min(x, ay.shape[2] - 1)]
                    zshift = zs[min(b, zs.shape[0] - 1), min(y, zs.shape[1] - 1), min(x, zs.shape[2] - 1)]
                    pp = param[min(b, param.shape[0] - 1), min(y, param.shape[1] - 1), min(x, param.shape[2] - 1)]
                    p0, p1, tp = _member(pp, P)
                    acc0 = 0.0
                    acc1 = 0.0
                    for i in range(S):
                        wt = weights[p0, i] + tp * (weights[p1, i] - weights[p0, i])
                        ix, iy, iz, fx, fy, fz = _term_cell(ox + x, oy + y, a, s_, term_ox[i], term_oy[i],
                                                            term_z[i] + zshift, W, H, J)
                        ix1, iy1, w00, w01, w10, w11 = _corners(ix, iy, fx, fy, W, H)
                        for slice_, wz in ((iz, wt * (1.0 - fz)), (iz + 1 if J > 1 else iz, wt * fz)):
                            if wz == 0.0:  # a constant scale reads exact levels: the upper slice is skipped
                                continue
                            acc0 += wz * _bilinear(stack, b, slice_, iy, ix, iy1, ix1, 0, w00, w01, w10, w11)
                            if two:
                                acc1 += wz * _bilinear(stack, b, slice_, iy, ix, iy1, ix1, 1, w00, w01, w10, w11)
                    out[b, 0, y, x] = acc0
                    if two:
                        out[b, 1, y, x] = acc1


def gather_image(stack, origin, size, ax, ay, zs, param, *, term_ox, term_oy, term_z, weights, tile: int = 16):
    """The lookups of the pixels of a ``size = (h, w)`` block of the images at ``origin = (y0, x0)``,
    for stacks of one or two channels: ``(B, C, h, w)``.

    ``stack`` (B, J, H, W, C) channels-last with C in {1, 2}; ``ax, ay, zs, param`` the per-pixel
    ``k cos``, ``k sin``, slice shift and member index as (Bm, hm, wm) arrays, each axis of length
    1 (broadcast) or the block's. Pixels are visited in ``tile x tile`` blocks (the texels a block
    reads stay in L2) and summed in registers: 1.2x faster than :func:`gather_points` on the
    denoiser's two-channel stacks, without the permuted copies of the coordinates.
    """
    B, J, H, W, C = stack.shape
    if C not in (1, 2):
        raise ValueError(f"gather_image handles stacks of 1 or 2 channels, got {C}")
    h, w = size
    out = np.empty((B, C, h, w), dtype=stack.dtype)
    with balanced(B * (-(-h // tile)) * (-(-w // tile))):
        _gather_image_kernel(stack, int(origin[0]), int(origin[1]), ax, ay, zs, param, term_ox, term_oy, term_z,
                             weights, tile, out)
    return out
