"""Fused CPU kernel of the residual detail correction (:mod:`.residual`; no autograd).

Per pixel: the shading frame (as :func:`._shade_numba.shade_kernel`), the pixel's samples
interpolated from the sample table at its view (a contiguous blend that vectorizes), then two
passes over the samples: a branch-free one (vectorized) that rotates each into the frame, maps it
to the octahedral square (no ``atan2``), takes its mip level from the tabulated offset (no
``log2``) and computes the cells and trilinear weights of its two levels; and one that reads the
8 texels and sums (flat unsigned offsets: no negative-index code per read). Nothing of size
``pixels x samples`` is stored. The float arrays share one dtype, float32 or float64, and the
arithmetic is done in it. The torch path (:func:`.residual.detail_correction`) computes the same
thing differentiably; tests check they agree.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .._numba_types import as_type
from ._shade_numba import local_frame, table_node

#: pixels per iteration of the parallel loop (each allocates its scratch samples once)
PIXEL_BLOCK = 64


@numba.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def detail_kernel(n, v, t, aniso, pcoord, table, log2_size, c1, c2, atlas, sizes, row0, out):
    """Add the detail correction to ``out`` ``(P, 3)``.

    ``pcoord``: ``(P,)`` parameter node coordinates (or ``(1,)`` unused); ``table``
    ``(NP, NA, NV, 7, S)`` (:func:`.residual.sample_table`, the sample axis last so that the passes
    over the samples read with unit stride); ``log2_size``: ``log2 R_0``; ``c1, c2``:
    :data:`.residual.LOG2_FIT`; ``atlas`` ``(Ha, Wa, 3)``, ``sizes, row0`` ``(L,)`` as in
    :class:`.residual.ResidualDetail`, the pyramid of :func:`.residual.residual_detail`: the caller
    checks that ``sizes[k] = sizes[0] >> k`` and ``row0[k] = sum_(i<k) (sizes[i] + 2)
    = 2 sizes[0] - 2 sizes[k] + 2k``, which the pass over the samples computes from the level
    instead of reading them (a gather, slow on this class of CPU).
    """
    P = n.shape[0]
    S = table.shape[4]
    L = sizes.shape[0]
    flat = atlas.reshape(-1)
    step = atlas.shape[1] * 3  # between rows of the flat atlas
    nblocks = (P + PIXEL_BLOCK - 1) // PIXEL_BLOCK
    for bi in numba.prange(nblocks):
        e = np.empty((7, S), dtype=table.dtype)
        cells = np.empty((2, S), dtype=np.int32)
        wts = np.empty((8, S), dtype=table.dtype)
        for p in range(bi * PIXEL_BLOCK, min(P, (bi + 1) * PIXEL_BLOCK)):
            nx, ny, nz, ax, ay, az, bx, by, bz, ox, oy, oz = local_frame(p, n, v, t, aniso)
            zero = as_type(nx, 0.0)
            if oz <= zero:
                continue
            if table.shape[1] == 1 and oy != zero:  # an isotropic table: the frame turned to the view
                s = math.sqrt(ox * ox + oy * oy)
                cs, sn = ox / s, oy / s
                ax, ay, az, bx, by, bz = (cs * ax + sn * bx, cs * ay + sn * by, cs * az + sn * bz,
                                          cs * bx - sn * ax, cs * by - sn * ay, cs * bz - sn * az)
                ox, oy = s, zero
            _interpolate(table, pcoord[p] if pcoord.shape[0] > 1 else zero, ox, oy, oz, e)
            _octahedral_samples(e, nx, ny, nz, ax, ay, az, bx, by, bz, as_type(nx, log2_size), as_type(nx, c1),
                                as_type(nx, c2), sizes[0], L, np.int32(step), cells, wts)
            acc0, acc1, acc2 = _sum_samples(e, cells, wts, flat, step)
            out[p, 0] += acc0
            out[p, 1] += acc1
            out[p, 2] += acc2


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _interpolate(table, pc, ox, oy, oz, e):
    """``e`` ``(7, S)`` = the table's entries blended multilinearly at the view (and parameter)."""
    NP, NA, NV = table.shape[0], table.shape[1], table.shape[2]
    one = as_type(ox, 1.0)
    span = math.pi / 2 - 2e-6
    theta = math.atan2(math.sqrt(ox * ox + oy * oy), oz)
    iv, iv1, fv = table_node((theta - as_type(ox, 1e-6)) * as_type(ox, (NV - 1) / span), NV)
    ia, ia1, fa = table_node((math.atan2(oy, ox) - as_type(ox, 1e-6)) * as_type(ox, (NA - 1) / span), NA)
    ip, ip1, fp = table_node(pc, NP)
    flat = table.reshape(NP * NA * NV, e.shape[1] * 7)
    row = e.reshape(e.shape[1] * 7)
    if NP == 1 and NA == 1:  # the common case, a blend of two contiguous rows (vectorizes)
        a = flat[iv]
        b = flat[iv1]
        for i in range(row.shape[0]):
            row[i] = a[i] + fv * (b[i] - a[i])
        return
    row[:] = as_type(ox, 0.0)
    for corner in range(8):
        jp = ip1 if corner & 4 else ip
        ja = ia1 if corner & 2 else ia
        jv = iv1 if corner & 1 else iv
        w = ((fp if corner & 4 else one - fp) * (fa if corner & 2 else one - fa)
             * (fv if corner & 1 else one - fv))
        if w == as_type(ox, 0.0):
            continue
        src = flat[(jp * NA + ja) * NV + jv]
        for i in range(row.shape[0]):
            row[i] += w * src[i]


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _octahedral_samples(e, nx, ny, nz, ax, ay, az, bx, by, bz, log2_size, c1, c2, r_top, L, step, cells, wts):
    """Pass 1 over the samples (branch-free, vectorized): each sample rotated into the frame, mapped
    to the octahedral square, its mip level from the tabulated offset, and for the level below and
    the one above its cell (``cells`` ``(2, S)``, flat offsets of the cells' first texel) and the
    trilinear weights of the cells' corners (``wts`` ``(8, S)``)."""
    zero = as_type(nx, 0.0)
    one = as_type(nx, 1.0)
    half = as_type(nx, 0.5)
    top = as_type(nx, L - 1)
    two_r = np.int32(2 * r_top)
    for s in range(e.shape[1]):
        ix, iy, iz = e[0, s], e[1, s], e[2, s]
        wx = ix * ax + iy * bx + iz * nx
        wy = ix * ay + iy * by + iz * ny
        wz = ix * az + iy * bz + iz * nz
        l1 = abs(wx) + abs(wy) + abs(wz)
        u = wx / l1
        w = wy / l1
        # the lower half folded over the diagonals, by selects
        lower = wz < zero
        fu = (one - abs(w)) * (one if u >= zero else -one)
        fw = (one - abs(u)) * (one if w >= zero else -one)
        u = fu if lower else u
        w = fw if lower else w
        tt = l1 - one
        lod = min(max(e[3, s] + log2_size - tt * (c1 + c2 * tt), zero), top)
        k0 = np.int32(lod)
        fl = lod - as_type(lod, k0)
        # both levels always (the top one twice): a test of fl costs more than the lookup it saves
        k1 = min(k0 + np.int32(1), np.int32(L - 1))
        # the levels' sizes and first rows in closed form (no gather: see detail_kernel)
        r0 = np.int32(r_top) >> k0
        r1 = np.int32(r_top) >> k1
        _level_cell(u, w, as_type(u, r0) * half, (two_r - r0 - r0 + k0 + k0) * step, step, cells, wts, 0, s, one - fl)
        _level_cell(u, w, as_type(u, r1) * half, (two_r - r1 - r1 + k1 + k1) * step, step, cells, wts, 1, s, fl)


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _level_cell(u, w, hk, bk, step, cells, wts, lev, s, f):
    """Cell and bilinear weights (times ``f``) of square point ``(u, w)`` on the level of ``2 hk``
    texels whose first texel is at flat offset ``bk`` (rows ``step`` apart); the border texels make
    it branch-free (``u = 1`` reads the border column)."""
    x = u * hk + (hk + as_type(hk, 0.5))
    y = w * hk + (hk + as_type(hk, 0.5))
    c = np.int32(x)
    r = np.int32(y)
    fc = x - as_type(x, c)
    fr = y - as_type(y, r)
    cells[lev, s] = bk + r * step + c * np.int32(3)
    gr = f * fr
    hr = f - gr
    wts[4 * lev, s] = hr - hr * fc
    wts[4 * lev + 1, s] = hr * fc
    wts[4 * lev + 2, s] = gr - gr * fc
    wts[4 * lev + 3, s] = gr * fc


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _sum_samples(e, cells, wts, flat, step):
    """Pass 2: each sample's 8 texels (2 levels), all channels, weighted and summed (flat unsigned
    offsets: no negative-index code per read)."""
    ur = np.uint64(step)
    u3 = np.uint64(3)
    acc0 = acc1 = acc2 = as_type(wts[0, 0], 0.0)
    for s in range(e.shape[1]):
        a = np.uint64(cells[0, s])
        b = np.uint64(cells[1, s])
        w0, w1, w2, w3 = wts[0, s], wts[1, s], wts[2, s], wts[3, s]
        w4, w5, w6, w7 = wts[4, s], wts[5, s], wts[6, s], wts[7, s]
        v0 = (w0 * flat[a] + w1 * flat[a + u3] + w2 * flat[a + ur] + w3 * flat[a + ur + u3]
              + w4 * flat[b] + w5 * flat[b + u3] + w6 * flat[b + ur] + w7 * flat[b + ur + u3])
        a += np.uint64(1)
        b += np.uint64(1)
        v1 = (w0 * flat[a] + w1 * flat[a + u3] + w2 * flat[a + ur] + w3 * flat[a + ur + u3]
              + w4 * flat[b] + w5 * flat[b + u3] + w6 * flat[b + ur] + w7 * flat[b + ur + u3])
        a += np.uint64(1)
        b += np.uint64(1)
        v2 = (w0 * flat[a] + w1 * flat[a + u3] + w2 * flat[a + ur] + w3 * flat[a + ur + u3]
              + w4 * flat[b] + w5 * flat[b + u3] + w6 * flat[b + ur] + w7 * flat[b + ur + u3])
        acc0 += v0 * e[4, s]
        acc1 += v1 * e[5, s]
        acc2 += v2 * e[6, s]
    return acc0, acc1, acc2
