"""Fused CPU kernel of the residual detail correction (:mod:`.residual`; no autograd).

Per pixel: the shading frame (as :func:`._shade_numba.shade_kernel`), the pixel's samples
interpolated from the sample table at its view (a contiguous blend that vectorizes), then for each
sample a rotation into the frame, the octahedral map of the direction (no ``atan2``), its mip level
from the tabulated offset (no ``log2``) and a trilinear lookup of the detail pyramid. Nothing of
size ``pixels x samples`` is stored. The torch path (:func:`.residual.detail_correction`) computes
the same thing differentiably; tests check they agree.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from ._shade_numba import local_frame

#: pixels per iteration of the parallel loop (each allocates its scratch samples once)
PIXEL_BLOCK = 64


@numba.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def detail_kernel(n, v, t, aniso, pcoord, table, log2_size, c1, c2, atlas, sizes, row0, out):
    """Add the detail correction to ``out`` ``(P, 3)``.

    ``pcoord``: ``(P,)`` parameter node coordinates (or ``(1,)`` unused); ``table``
    ``(NP, NA, NV, S, 7)`` (:func:`.residual.sample_table`); ``log2_size``: ``log2 R_0``; ``c1, c2``:
    :data:`.residual.LOG2_FIT`; ``atlas`` ``(Ha, Wa, 3)``, ``sizes, row0`` ``(L,)`` as in
    :class:`.residual.ResidualDetail`.
    """
    P = n.shape[0]
    S = table.shape[3]
    nblocks = (P + PIXEL_BLOCK - 1) // PIXEL_BLOCK
    for bi in numba.prange(nblocks):
        e = np.empty((S, 7), dtype=table.dtype)
        for p in range(bi * PIXEL_BLOCK, min(P, (bi + 1) * PIXEL_BLOCK)):
            nx, ny, nz, ax, ay, az, bx, by, bz, ox, oy, oz = local_frame(p, n, v, t, aniso)
            if oz <= 0.0:
                continue
            if table.shape[1] == 1 and oy != 0.0:  # an isotropic table: the frame turned to the view
                s = math.sqrt(ox * ox + oy * oy)
                cs, sn = ox / s, oy / s
                ax, ay, az, bx, by, bz = (cs * ax + sn * bx, cs * ay + sn * by, cs * az + sn * bz,
                                          cs * bx - sn * ax, cs * by - sn * ay, cs * bz - sn * az)
                ox, oy = s, 0.0
            _interpolate(table, pcoord[p] if pcoord.shape[0] > 1 else 0.0, ox, oy, oz, e)
            acc0, acc1, acc2 = _sum_samples(e, nx, ny, nz, ax, ay, az, bx, by, bz, log2_size, c1, c2, atlas,
                                            sizes, row0)
            out[p, 0] += acc0
            out[p, 1] += acc1
            out[p, 2] += acc2


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _node(c, size):
    """Lower node and fraction of coordinate ``c`` clamped to ``[0, size - 1]``."""
    if size == 1:
        return 0, 0, 0.0
    c = min(max(c, 0.0), size - 1.0)
    i = min(int(c), size - 2)
    return i, i + 1, c - i


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _interpolate(table, pc, ox, oy, oz, e):
    """``e`` ``(S, 7)`` = the table's entries blended multilinearly at the view (and parameter)."""
    NP, NA, NV = table.shape[0], table.shape[1], table.shape[2]
    span = math.pi / 2 - 2e-6
    iv, iv1, fv = _node((math.atan2(math.sqrt(ox * ox + oy * oy), oz) - 1e-6) * ((NV - 1) / span), NV)
    ia, ia1, fa = _node((math.atan2(oy, ox) - 1e-6) * ((NA - 1) / span), NA)
    ip, ip1, fp = _node(pc, NP)
    flat = table.reshape(NP * NA * NV, e.shape[0] * 7)
    row = e.reshape(e.shape[0] * 7)
    if NP == 1 and NA == 1:  # the common case, a blend of two contiguous rows (vectorizes)
        a = flat[iv]
        b = flat[iv1]
        for i in range(row.shape[0]):
            row[i] = a[i] + fv * (b[i] - a[i])
        return
    row[:] = 0.0
    for corner in range(8):
        jp = ip1 if corner & 4 else ip
        ja = ia1 if corner & 2 else ia
        jv = iv1 if corner & 1 else iv
        w = ((fp if corner & 4 else 1.0 - fp) * (fa if corner & 2 else 1.0 - fa)
             * (fv if corner & 1 else 1.0 - fv))
        if w == 0.0:
            continue
        src = flat[(jp * NA + ja) * NV + jv]
        for i in range(row.shape[0]):
            row[i] += w * src[i]


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _sum_samples(e, nx, ny, nz, ax, ay, az, bx, by, bz, log2_size, c1, c2, atlas, sizes, row0):
    L = sizes.shape[0]
    acc0 = 0.0
    acc1 = 0.0
    acc2 = 0.0
    for s in range(e.shape[0]):
        ix, iy, iz = e[s, 0], e[s, 1], e[s, 2]
        wx = ix * ax + iy * bx + iz * nx
        wy = ix * ay + iy * by + iz * ny
        wz = ix * az + iy * bz + iz * nz
        l1 = abs(wx) + abs(wy) + abs(wz)
        u = wx / l1
        w = wy / l1
        # the lower half folded over the diagonals, by selects (a branch here mispredicts near the horizon)
        lower = wz < 0.0
        fu = (1.0 - abs(w)) * (1.0 if u >= 0.0 else -1.0)
        fw = (1.0 - abs(u)) * (1.0 if w >= 0.0 else -1.0)
        u = fu if lower else u
        w = fw if lower else w
        tt = l1 - 1.0
        lod = min(max(e[s, 3] + log2_size - tt * (c1 + c2 * tt), 0.0), L - 1.0)
        k0 = int(lod)
        fl = lod - k0
        a0, a1, a2 = _bilinear(atlas, sizes[k0], row0[k0], u, w)
        k1 = min(k0 + 1, L - 1)  # both levels always: a test of fl costs more than the lookup it saves
        b0, b1, b2 = _bilinear(atlas, sizes[k1], row0[k1], u, w)
        a0, a1, a2 = a0 + fl * (b0 - a0), a1 + fl * (b1 - a1), a2 + fl * (b2 - a2)
        acc0 += a0 * e[s, 4]
        acc1 += a1 * e[s, 5]
        acc2 += a2 * e[s, 6]
    return acc0, acc1, acc2


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _bilinear(atlas, rk, r0k, u, w):
    """Level ``(rk, r0k)`` of the pyramid at square point ``(u, w)``; the border texels make it branch-free."""
    x = (u + 1.0) * 0.5 * rk + 0.5
    y = (w + 1.0) * 0.5 * rk + 0.5
    c = min(int(x), rk)
    r = min(int(y), rk)
    fc = x - c
    fr = y - r
    i0 = r0k + r
    i1 = i0 + 1
    out0 = atlas[i0, c, 0] + fc * (atlas[i0, c + 1, 0] - atlas[i0, c, 0])
    out0 += fr * (atlas[i1, c, 0] + fc * (atlas[i1, c + 1, 0] - atlas[i1, c, 0]) - out0)
    out1 = atlas[i0, c, 1] + fc * (atlas[i0, c + 1, 1] - atlas[i0, c, 1])
    out1 += fr * (atlas[i1, c, 1] + fc * (atlas[i1, c + 1, 1] - atlas[i1, c, 1]) - out1)
    out2 = atlas[i0, c, 2] + fc * (atlas[i0, c + 1, 2] - atlas[i0, c, 2])
    out2 += fr * (atlas[i1, c, 2] + fc * (atlas[i1, c + 1, 2] - atlas[i1, c, 2]) - out2)
    return out0, out1, out2
