"""Fused CPU kernel for spherical IFD shading (inference fast path, no autograd).

One pass per pixel: local frame, view-table coordinates, the ``2N-1`` rotated lobe directions and
their lat-long coordinates, ``N**2`` atlas lookups (3 channels; bicubic Hermite when the atlas
holds the derivatives of the band functions, else bilinear) and the weighted sum, with
the IFD weights interpolated (trilinearly over parameter, view azimuth, view elevation) on the fly.
Nothing of size ``pixels x lookups`` is ever stored, which is what makes it fast on a CPU.
The torch path in ``shading.py`` computes the same thing differentiably; tests check they agree.
"""
from __future__ import annotations

import math

import numba
import numpy as np

# fastmath without "reassoc": reassociation lets LLVM vectorize the lookup loops' sums, and the
# vectorized loop reads the atlas with AVX gathers, which are slow on this class of CPU (measured: the
# order-8 lookups 1.6-1.7x slower with fastmath=FASTMATH than without reassociation, on a Xeon @ 2 GHz;
# benchmarks/bench_sphere.py, section lookups). The other flags keep their speed-ups.
FASTMATH = {"nnan", "ninf", "nsz", "arcp", "contract", "afn"}
#: pixels per iteration of the shading kernel's parallel loop (each allocates its scratch once)
PIXEL_BLOCK = 128


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH, error_model="numpy")
def shade_kernel(n, v, t, aniso, pcoord, dirs, band_of, dir_of, sy, oy, sx, ox, atlas, weights, theta_max, out):
    """``atlas`` is ``(Ha, Wa, 3 + 3D)``: the values of the band tables, then the ``D`` derivatives
    of ``tables.BandAtlas`` (RGB each), which select the interpolation: ``D = 0`` bilinear,
    ``D = 2`` bilinear with the curvature correction, ``D = 3`` bicubic Hermite."""
    P = n.shape[0]
    J = dirs.shape[0]
    S = band_of.shape[0]
    C = weights.shape[3]
    block = PIXEL_BLOCK
    nblocks = (P + block - 1) // block
    for bi in numba.prange(nblocks):
        th = np.empty(J, dtype=atlas.dtype)
        ph = np.empty(J, dtype=atlas.dtype)
        g = np.empty((C, S), dtype=atlas.dtype)
        for p in range(bi * block, min(P, (bi + 1) * block)):
            _shade_pixel(p, n, v, t, aniso, pcoord, dirs, dir_of, sy, oy, sx, ox, atlas, weights, theta_max, out, th, ph, g)


@numba.njit(inline="always", error_model="numpy")
def local_frame(p, n, v, t, aniso):
    """Shading frame of pixel ``p``: normal, tangent ``a`` (from ``t``, else from the view),
    bitangent ``b = n x a``, and the view's local ``(x, y)`` and ``n . v``. For anisotropic BRDFs
    the frame is flipped so the view lies in the first quadrant (the tables cover only that)."""
    nx, ny, nz = n[p, 0], n[p, 1], n[p, 2]
    vx, vy, vz = v[p, 0], v[p, 1], v[p, 2]
    vn = vx * nx + vy * ny + vz * nz
    if aniso:
        tx, ty, tz = t[p, 0], t[p, 1], t[p, 2]
        tn = tx * nx + ty * ny + tz * nz
        ax, ay, az = tx - tn * nx, ty - tn * ny, tz - tn * nz
    else:
        ax, ay, az = vx - vn * nx, vy - vn * ny, vz - vn * nz
    an = math.sqrt(ax * ax + ay * ay + az * az)
    if an < 1e-7:
        if abs(nx) < 0.9:
            ax, ay, az = 1.0 - nx * nx, -nx * ny, -nx * nz
        else:
            ax, ay, az = -ny * nx, 1.0 - ny * ny, -ny * nz
        an = math.sqrt(ax * ax + ay * ay + az * az)
    ax, ay, az = ax / an, ay / an, az / an
    bx, by, bz = ny * az - nz * ay, nz * ax - nx * az, nx * ay - ny * ax
    wx = vx * ax + vy * ay + vz * az
    wy = vx * bx + vy * by + vz * bz
    if aniso:
        if wx < 0.0:
            ax, ay, az, wx = -ax, -ay, -az, -wx
        if wy < 0.0:
            bx, by, bz, wy = -bx, -by, -bz, -wy
    return nx, ny, nz, ax, ay, az, bx, by, bz, wx, wy, vn


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _shade_pixel(p, n, v, t, aniso, pcoord, dirs, dir_of, sy, oy, sx, ox, atlas, weights, theta_max, out, th, ph, g):
    J = dirs.shape[0]
    S = dir_of.shape[0]
    NP, NA, NV, C = weights.shape[0], weights.shape[1], weights.shape[2], weights.shape[3]
    two_pi = 2.0 * math.pi
    nx, ny, nz, ax, ay, az, bx, by, bz, wx, wy, vn = local_frame(p, n, v, t, aniso)
    if vn <= 0.0:
        out[p, 0] = 0.0
        out[p, 1] = 0.0
        out[p, 2] = 0.0
        return
    # table coordinates (index units), clamped like grid_sample's border padding
    theta_o = math.atan2(math.sqrt(wx * wx + wy * wy), vn)
    cv = min(max(theta_o / theta_max * (NV - 1), 0.0), NV - 1.0)
    iv = min(int(cv), NV - 2) if NV > 1 else 0
    fv = cv - iv if NV > 1 else 0.0
    if NA > 1:
        ca = min(max(math.atan2(wy, wx) / (0.5 * math.pi) * (NA - 1), 0.0), NA - 1.0)
        ia = min(int(ca), NA - 2)
        fa = ca - ia
    else:
        ia, fa = 0, 0.0
    if NP > 1:
        cp = min(max(pcoord[p], 0.0), NP - 1.0)
        ip = min(int(cp), NP - 2)
        fp = cp - ip
    else:
        ip, fp = 0, 0.0
    iv1 = iv + 1 if NV > 1 else iv
    ia1 = ia + 1 if NA > 1 else ia
    ip1 = ip + 1 if NP > 1 else ip
    for j in range(J):
        zx, zy, zz = dirs[j, 0], dirs[j, 1], dirs[j, 2]
        dx = zx * ax + zy * bx + zz * nx
        dy = zx * ay + zy * by + zz * ny
        dz = zx * az + zy * bz + zz * nz
        th[j] = math.atan2(math.sqrt(dx * dx + dy * dy), dz)
        f = math.atan2(dy, dx)
        ph[j] = f + two_pi if f < 0.0 else f
    # IFD weights of this pixel, interpolated from the table once
    if NP == 1 and NA == 1:
        for ch in range(C):
            for k in range(S):
                g[ch, k] = (1 - fv) * weights[0, 0, iv, ch, k] + fv * weights[0, 0, iv1, ch, k]
    else:
        for ch in range(C):
            for k in range(S):
                g[ch, k] = (
                    (1 - fp) * ((1 - fa) * ((1 - fv) * weights[ip, ia, iv, ch, k] + fv * weights[ip, ia, iv1, ch, k])
                                + fa * ((1 - fv) * weights[ip, ia1, iv, ch, k] + fv * weights[ip, ia1, iv1, ch, k]))
                    + fp * ((1 - fa) * ((1 - fv) * weights[ip1, ia, iv, ch, k] + fv * weights[ip1, ia, iv1, ch, k])
                            + fa * ((1 - fv) * weights[ip1, ia1, iv, ch, k] + fv * weights[ip1, ia1, iv1, ch, k]))
                )
    c1 = 1 if C == 3 else 0
    c2 = 2 if C == 3 else 0
    # one loop per interpolation, so that the lookup loop holds no branch
    if atlas.shape[2] == 9:
        acc0, acc1, acc2 = _sum_quadratic(atlas, th, ph, dir_of, sy, oy, sx, ox, g, c1, c2)
    elif atlas.shape[2] == 12:
        acc0, acc1, acc2 = _sum_cubic(atlas, th, ph, dir_of, sy, oy, sx, ox, g, c1, c2)
    else:
        acc0, acc1, acc2 = _sum_linear(atlas, th, ph, dir_of, sy, oy, sx, ox, g, c1, c2)
    out[p, 0] = acc0
    out[p, 1] = acc1
    out[p, 2] = acc2


# The lookup loops: r >= 0.5 and c >= 0.5 by construction of the padded atlas, and both stay one
# texel inside its far edges, so truncation is floor and no clamping is needed.
@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _cell(th, ph, dir_of, sy, oy, sx, ox, k):
    """Atlas cell ``(r0, c0)`` of lookup ``k`` and the fractions ``(fr, fc)`` inside it."""
    j = dir_of[k]
    r = th[j] * sy[k] + oy[k]
    c = ph[j] * sx[k] + ox[k]
    r0 = int(r)
    c0 = int(c)
    return r0, c0, r - r0, c - c0


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _sum_linear(atlas, th, ph, dir_of, sy, oy, sx, ox, g, c1, c2):
    acc0 = 0.0
    acc1 = 0.0
    acc2 = 0.0
    for k in range(dir_of.shape[0]):
        r0, c0, fr, fc = _cell(th, ph, dir_of, sy, oy, sx, ox, k)
        w00 = (1 - fr) * (1 - fc)
        w01 = (1 - fr) * fc
        w10 = fr * (1 - fc)
        w11 = fr * fc
        acc0 += g[0, k] * (w00 * atlas[r0, c0, 0] + w01 * atlas[r0, c0 + 1, 0] + w10 * atlas[r0 + 1, c0, 0] + w11 * atlas[r0 + 1, c0 + 1, 0])
        acc1 += g[c1, k] * (w00 * atlas[r0, c0, 1] + w01 * atlas[r0, c0 + 1, 1] + w10 * atlas[r0 + 1, c0, 1] + w11 * atlas[r0 + 1, c0 + 1, 1])
        acc2 += g[c2, k] * (w00 * atlas[r0, c0, 2] + w01 * atlas[r0, c0 + 1, 2] + w10 * atlas[r0 + 1, c0, 2] + w11 * atlas[r0 + 1, c0 + 1, 2])
    return acc0, acc1, acc2


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _sum_quadratic(atlas, th, ph, dir_of, sy, oy, sx, ox, g, c1, c2):
    """Bilinear minus ``t(1-t) f_aa/2 + u(1-u) f_bb/2`` at the cell centre (exact for quadratics)."""
    acc0 = 0.0
    acc1 = 0.0
    acc2 = 0.0
    for k in range(dir_of.shape[0]):
        r0, c0, fr, fc = _cell(th, ph, dir_of, sy, oy, sx, ox, k)
        # bilinear in lerp form (fewer operations than the four corner weights)
        qr = fr * (1 - fr)
        qc = fc * (1 - fc)
        acc0 += g[0, k] * _lerp2_corrected(atlas, r0, c0, fr, fc, qr, qc, 0)
        acc1 += g[c1, k] * _lerp2_corrected(atlas, r0, c0, fr, fc, qr, qc, 1)
        acc2 += g[c2, k] * _lerp2_corrected(atlas, r0, c0, fr, fc, qr, qc, 2)
    return acc0, acc1, acc2


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _lerp2_corrected(atlas, r0, c0, fr, fc, qr, qc, ch):
    a = atlas[r0, c0, ch]
    b = atlas[r0 + 1, c0, ch]
    a += fc * (atlas[r0, c0 + 1, ch] - a)
    b += fc * (atlas[r0 + 1, c0 + 1, ch] - b)
    return a + fr * (b - a) - qr * atlas[r0, c0, 3 + ch] - qc * atlas[r0, c0, 6 + ch]


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _sum_cubic(atlas, th, ph, dir_of, sy, oy, sx, ox, g, c1, c2):
    acc0 = 0.0
    acc1 = 0.0
    acc2 = 0.0
    for k in range(dir_of.shape[0]):
        r0, c0, fr, fc = _cell(th, ph, dir_of, sy, oy, sx, ox, k)
        s0, s1, s2 = _hermite_lookup(atlas, r0, c0, fr, fc)
        acc0 += g[0, k] * s0
        acc1 += g[c1, k] * s1
        acc2 += g[c2, k] * s2
    return acc0, acc1, acc2


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _hermite_lookup(atlas, r0, c0, fr, fc):
    """Bicubic Hermite interpolation in the cell ``[r0, r0+1] x [c0, c0+1]`` from the values and the
    derivatives stored at its corners (exact for bicubic polynomials); returns the 3 channels."""
    fr2 = fr * fr
    fc2 = fc * fc
    # 1D Hermite basis: value at 0 / at 1, slope at 0 / at 1
    ha0 = (2.0 * fr - 3.0) * fr2 + 1.0
    ha1 = 1.0 - ha0
    hb0 = (fr - 2.0) * fr2 + fr
    hb1 = (fr - 1.0) * fr2
    va0 = (2.0 * fc - 3.0) * fc2 + 1.0
    va1 = 1.0 - va0
    vb0 = (fc - 2.0) * fc2 + fc
    vb1 = (fc - 1.0) * fc2
    return (_hermite_channel(atlas, r0, c0, 0, ha0, ha1, hb0, hb1, va0, va1, vb0, vb1),
            _hermite_channel(atlas, r0, c0, 1, ha0, ha1, hb0, hb1, va0, va1, vb0, vb1),
            _hermite_channel(atlas, r0, c0, 2, ha0, ha1, hb0, hb1, va0, va1, vb0, vb1))


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _hermite_channel(atlas, r0, c0, ch, ha0, ha1, hb0, hb1, va0, va1, vb0, vb1):
    r1 = r0 + 1
    c1 = c0 + 1
    # along the columns first: the value and the row-derivative on rows r0 and r1 ...
    f0 = va0 * atlas[r0, c0, ch] + va1 * atlas[r0, c1, ch] + vb0 * atlas[r0, c0, 6 + ch] + vb1 * atlas[r0, c1, 6 + ch]
    f1 = va0 * atlas[r1, c0, ch] + va1 * atlas[r1, c1, ch] + vb0 * atlas[r1, c0, 6 + ch] + vb1 * atlas[r1, c1, 6 + ch]
    d0 = va0 * atlas[r0, c0, 3 + ch] + va1 * atlas[r0, c1, 3 + ch] + vb0 * atlas[r0, c0, 9 + ch] + vb1 * atlas[r0, c1, 9 + ch]
    d1 = va0 * atlas[r1, c0, 3 + ch] + va1 * atlas[r1, c1, 3 + ch] + vb0 * atlas[r1, c0, 9 + ch] + vb1 * atlas[r1, c1, 9 + ch]
    # ... then along the rows
    return ha0 * f0 + ha1 * f1 + hb0 * d0 + hb1 * d1


# the closed forms of the fused light kernel, by the names BRDF.fused_lights() returns
LAMBERT, PHONG, GGX_CODE, ANISO_GGX = 0, 1, 2, 3
MODEL_CODES = {"lambert": LAMBERT, "phong": PHONG, "ggx": GGX_CODE, "aniso_ggx": ANISO_GGX}


@numba.njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def lights_kernel(n, v, t, aniso, pcoord, has_param, ldirs, lpow, code, color, a1, a2, out):
    """Add ``Σ_k Φ_k ρ(ω_k, ω_o) max(n·ω_k, 0)`` to ``out`` (same frames as :func:`shade_kernel`).

    ``ldirs``, ``lpow``: ``(3, K)``, one row per component, so that the loop over the lights reads
    them with unit stride and LLVM vectorizes it (branch-free: lights below the surface are
    selected away, not skipped). The per-pixel factors (the view's masking term, the roughness of
    the pixel) are computed once per pixel, not once per light."""
    P = n.shape[0]
    for p in numba.prange(P):
        nx, ny, nz, ax, ay, az, bx, by, bz, ox, oy, oz = local_frame(p, n, v, t, aniso)
        if oz <= 0.0:
            continue
        q1 = a1
        q2 = a2
        if has_param:
            if code == ANISO_GGX:
                q2 = pcoord[p]
            else:
                q1 = pcoord[p]
        if code == LAMBERT or code == PHONG:
            acc0, acc1, acc2 = _lights_phong(ldirs, lpow, nx, ny, nz, ax, ay, az, bx, by, bz, ox, oy, oz, color, q1,
                                             code == LAMBERT)
        else:
            acc0, acc1, acc2 = _lights_ggx(ldirs, lpow, nx, ny, nz, ax, ay, az, bx, by, bz, v[p, 0], v[p, 1], v[p, 2],
                                           ox, oy, oz, color, q1, q2, code == ANISO_GGX)
        out[p, 0] += acc0
        out[p, 1] += acc1
        out[p, 2] += acc2


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _lights_phong(ldirs, lpow, nx, ny, nz, ax, ay, az, bx, by, bz, ox, oy, oz, color, q1, lambert):
    """Phong of exponent ``q1``, or (``lambert``) Lambert: the same loop without the lobe, which
    then vectorizes (no power, and lights below the surface selected away)."""
    acc0 = 0.0
    acc1 = 0.0
    acc2 = 0.0
    for k in range(ldirs.shape[1]):
        lx, ly, lz = ldirs[0, k], ldirs[1, k], ldirs[2, k]
        iz = lx * nx + ly * ny + lz * nz
        if lambert:
            w = iz if iz > 0.0 else 0.0
        else:
            if iz <= 0.0:
                continue
            c = max(-ox * (lx * ax + ly * ay + lz * az) - oy * (lx * bx + ly * by + lz * bz) + oz * iz, 0.0)
            w = c**q1 * iz
        acc0 += w * lpow[0, k]
        acc1 += w * lpow[1, k]
        acc2 += w * lpow[2, k]
    f = 1.0 / math.pi if lambert else (q1 + 2.0) / (2.0 * math.pi)
    return acc0 * color[0] * f, acc1 * color[1] * f, acc2 * color[2] * f


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _lights_ggx(ldirs, lpow, nx, ny, nz, ax, ay, az, bx, by, bz, vx, vy, vz, ox, oy, oz, color, au, av, aniso):
    """GGX (``aniso``: anisotropic, roughness ``au`` along ``a``, ``av`` along ``b``; else isotropic,
    ``au``) in the form of ``brdf._half_vector_cosines``: ``|ω_i + ω_o|² = 2 + 2 ω_i·ω_o``. The
    isotropic case needs no local frame: ``ω_i·ω_o = l·v`` in any orthonormal frame. ``aniso`` is
    the same for every light, so LLVM takes the branches out of the loop."""
    s2 = au * au
    co = max(oz, 1e-12)
    if aniso:
        lo = 0.5 * (math.sqrt(1.0 + (au * au * ox * ox + av * av * oy * oy) / (co * co)) - 1.0)
    else:
        lo = 0.5 * (math.sqrt(1.0 + s2 * (1.0 - co * co) / (co * co)) - 1.0)
    acc0 = 0.0
    acc1 = 0.0
    acc2 = 0.0
    acc_f0 = 0.0
    acc_f1 = 0.0
    acc_f2 = 0.0
    for k in range(ldirs.shape[1]):
        lx, ly, lz = ldirs[0, k], ldirs[1, k], ldirs[2, k]
        iz = lx * nx + ly * ny + lz * nz
        ix = lx * ax + ly * ay + lz * az
        iy = lx * bx + ly * by + lz * bz
        dot = ix * ox + iy * oy + iz * oz if aniso else lx * vx + ly * vy + lz * vz
        ci = max(iz, 1e-12)
        inv = 1.0 / math.sqrt(max(2.0 + 2.0 * dot, 1e-60))
        hz = (iz + oz) * inv
        if aniso:
            hx, hy = (ix + ox) * inv, (iy + oy) * inv
            e = (hx / au) ** 2 + (hy / av) ** 2 + hz * hz
            d = 1.0 / (math.pi * au * av * (e * e))
            tan2 = (au * au * ix * ix + av * av * iy * iy) / (ci * ci)
        else:
            tt = hz * hz * (s2 - 1.0) + 1.0
            d = s2 / (math.pi * (tt * tt))
            tan2 = s2 * (1.0 - ci * ci) / (ci * ci)
        li = 0.5 * (math.sqrt(1.0 + tan2) - 1.0)
        # D G2 / (4 cos_i cos_o) times the cosine cos_i: the cos_i cancels
        w = d / ((1.0 + li + lo) * 4.0 * co)
        w = w if iz > 0.0 else 0.0
        x = 1.0 - min(max((1.0 + dot) * inv, 0.0), 1.0)
        x2 = x * x
        wf = w * (x2 * x2 * x)
        # Schlick f0 + (1 - f0) (1 - ω_i·h)^5, summed as f0 Σ w Φ + (1 - f0) Σ w (1 - ω_i·h)^5 Φ
        acc0 += w * lpow[0, k]
        acc1 += w * lpow[1, k]
        acc2 += w * lpow[2, k]
        acc_f0 += wf * lpow[0, k]
        acc_f1 += wf * lpow[1, k]
        acc_f2 += wf * lpow[2, k]
    return (color[0] * acc0 + (1.0 - color[0]) * acc_f0, color[1] * acc1 + (1.0 - color[1]) * acc_f1,
            color[2] * acc2 + (1.0 - color[2]) * acc_f2)
