"""Fused CPU kernel of the residual detail correction (:mod:`.residual`; no autograd).

Per pixel: the shading frame (as :func:`._shade_numba.shade_kernel`), then for each of the ``S``
lattice points a visible normal of the GGX lobe (Heitz 2018), the reflected direction, its weight
``F G_2 / G_1(ω_o)``, its mip level and a trilinear lookup of the detail pyramid. Nothing of size
``pixels x samples`` is stored. The torch path (:func:`.residual.detail_correction`) computes the
same thing differentiably; tests check they agree.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from ._shade_numba import local_frame


@numba.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def detail_kernel(n, v, t, aniso, alpha_x, alpha_y, f0, d1, d2, atlas, heights, row0, out):
    """Add the detail correction to ``out`` ``(P, 3)``.

    ``alpha_x, alpha_y``: ``(P,)`` or ``(1,)`` roughness along the frame's x and y; ``f0`` ``(3,)``;
    ``d1, d2`` ``(S,)``: the lattice mapped to the unit disc (``sqrt(u1) cos 2πu2``, ``sqrt(u1) sin 2πu2``);
    ``atlas`` ``(Ha, Wa, 3)``, ``heights, row0`` ``(L,)`` as in :class:`.residual.ResidualDetail`.
    """
    P = n.shape[0]
    S = d1.shape[0]
    L = heights.shape[0]
    h0 = heights[0]
    texel0 = (math.pi / h0) ** 2
    two_pi = 2.0 * math.pi
    for p in numba.prange(P):
        nx, ny, nz, ax, ay, az, bx, by, bz, ox, oy, oz = local_frame(p, n, v, t, aniso)
        if oz <= 0.0:
            continue
        qx = alpha_x[p] if alpha_x.shape[0] > 1 else alpha_x[0]
        qy = alpha_y[p] if alpha_y.shape[0] > 1 else alpha_y[0]
        co = max(oz, 1e-12)
        lam_o = 0.5 * (math.sqrt(1.0 + (qx * qx * ox * ox + qy * qy * oy * oy) / (co * co)) - 1.0)
        # the view in the hemisphere configuration (roughness 1) and a frame around it
        vhx, vhy, vhz = qx * ox, qy * oy, oz
        vl = math.sqrt(vhx * vhx + vhy * vhy + vhz * vhz)
        vhx, vhy, vhz = vhx / vl, vhy / vl, vhz / vl
        lensq = vhx * vhx + vhy * vhy
        if lensq > 1e-14:
            il = 1.0 / math.sqrt(lensq)
            t1x, t1y, t1z = -vhy * il, vhx * il, 0.0
        else:
            t1x, t1y, t1z = 1.0, 0.0, 0.0
        t2x, t2y, t2z = vhy * t1z - vhz * t1y, vhz * t1x - vhx * t1z, vhx * t1y - vhy * t1x
        blend = 0.5 * (1.0 + vhz)
        acc0 = 0.0
        acc1 = 0.0
        acc2 = 0.0
        for s in range(S):
            p1 = d1[s]
            p2 = (1.0 - blend) * math.sqrt(max(1.0 - p1 * p1, 0.0)) + blend * d2[s]
            p3 = math.sqrt(max(1.0 - p1 * p1 - p2 * p2, 0.0))
            hx = p1 * t1x + p2 * t2x + p3 * vhx
            hy = p1 * t1y + p2 * t2y + p3 * vhy
            hz = p1 * t1z + p2 * t2z + p3 * vhz
            hx, hy, hz = qx * hx, qy * hy, max(hz, 0.0)
            hl = max(math.sqrt(hx * hx + hy * hy + hz * hz), 1e-30)
            hx, hy, hz = hx / hl, hy / hl, hz / hl
            wh = ox * hx + oy * hy + oz * hz
            ix, iy, iz = 2.0 * wh * hx - ox, 2.0 * wh * hy - oy, 2.0 * wh * hz - oz
            if iz <= 0.0:
                continue
            ci = max(iz, 1e-12)
            lam_i = 0.5 * (math.sqrt(1.0 + (qx * qx * ix * ix + qy * qy * iy * iy) / (ci * ci)) - 1.0)
            weight = (1.0 + lam_o) / (1.0 + lam_i + lam_o)
            m1 = 1.0 - min(max(wh, 0.0), 1.0)
            m2 = m1 * m1
            f5 = m2 * m2 * m1  # (1 - w.h)^5 by products: a pow call per sample cost more
            e = (hx / qx) ** 2 + (hy / qy) ** 2 + max(hz, 1e-12) ** 2
            pdf = 1.0 / (math.pi * qx * qy * e * e) / (4.0 * co * (1.0 + lam_o))
            wx = ix * ax + iy * bx + iz * nx
            wy = ix * ay + iy * by + iz * ny
            wz = ix * az + iy * bz + iz * nz
            st = math.sqrt(wx * wx + wy * wy)
            theta = math.atan2(st, wz)
            phi = math.atan2(wy, wx)
            if phi < 0.0:
                phi += two_pi
            ratio = 1.0 / (S * max(pdf, 1e-30)) / (texel0 * max(st, math.pi / h0))
            lod = 0.5 * math.log2(max(ratio, 1.0))
            lod = min(lod, L - 1.0)
            k0 = min(int(math.floor(lod)), L - 1)
            k1 = min(k0 + 1, L - 1)
            fl = lod - k0
            a0, a1, a2 = _bilinear(atlas, heights[k0], row0[k0], theta, phi)
            if fl > 0.0 and k1 != k0:  # the finer level only (lod clamped to a level): one lookup
                b0, b1, b2 = _bilinear(atlas, heights[k1], row0[k1], theta, phi)
                a0, a1, a2 = a0 + fl * (b0 - a0), a1 + fl * (b1 - a1), a2 + fl * (b2 - a2)
            w = weight / S
            acc0 += a0 * w * (f0[0] + (1.0 - f0[0]) * f5)
            acc1 += a1 * w * (f0[1] + (1.0 - f0[1]) * f5)
            acc2 += a2 * w * (f0[2] + (1.0 - f0[2]) * f5)
        out[p, 0] += acc0
        out[p, 1] += acc1
        out[p, 2] += acc2


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _bilinear(atlas, hk, r0k, theta, phi):
    """Level ``(hk, r0k)`` of the pyramid at ``(θ, φ)``: rows clamped to the level, columns wrapped by the pad."""
    row = min(max(theta / math.pi * hk - 0.5, 0.0), hk - 1.0)
    col = phi / (2.0 * math.pi) * (2 * hk) + 0.5
    r = min(int(math.floor(row)), max(hk - 2, 0))
    c = min(int(math.floor(col)), 2 * hk)
    fr = row - r
    fc = col - c
    r2 = min(r + 1, hk - 1)
    i0, i1 = r0k + r, r0k + r2
    out0 = ((1 - fr) * ((1 - fc) * atlas[i0, c, 0] + fc * atlas[i0, c + 1, 0])
            + fr * ((1 - fc) * atlas[i1, c, 0] + fc * atlas[i1, c + 1, 0]))
    out1 = ((1 - fr) * ((1 - fc) * atlas[i0, c, 1] + fc * atlas[i0, c + 1, 1])
            + fr * ((1 - fc) * atlas[i1, c, 1] + fc * atlas[i1, c + 1, 1]))
    out2 = ((1 - fr) * ((1 - fc) * atlas[i0, c, 2] + fc * atlas[i0, c + 1, 2])
            + fr * ((1 - fc) * atlas[i1, c, 2] + fc * atlas[i1, c + 1, 2]))
    return out0, out1, out2


def lattice_disc(u1: np.ndarray, u2: np.ndarray):
    """The lattice on the unit disc (the kernel's ``d1, d2``)."""
    r = np.sqrt(u1)
    return r * np.cos(2 * math.pi * u2), r * np.sin(2 * math.pi * u2)
