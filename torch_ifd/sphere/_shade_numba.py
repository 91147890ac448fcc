"""Fused CPU kernel for spherical IFD shading (inference fast path, no autograd).

Per pixel: local frame, view-table coordinates, the ``2N-1`` rotated lobe directions and their
lat-long coordinates (a vectorized loop: float32 ``atan2`` is inlined, :func:`atan2_of`), the IFD
weights interpolated (trilinearly over parameter, view azimuth, view elevation) on the fly, then
the ``N**2`` atlas lookups in two passes: the cells and fractions of all of them (vectorized),
then the reads (3 channels; curvature-corrected bilinear by default, bicubic Hermite when the
atlas holds the derivatives of the band functions, else bilinear) from the flat atlas with
unsigned offsets, and the weighted sum. Nothing of size ``pixels x lookups`` is ever stored, which
is what makes it fast on a CPU. The float arrays share one dtype (float32 for float32 G-buffers,
else float64) and the arithmetic is done in it.
The torch path in ``shading.py`` computes the same thing differentiably; tests check they agree.
"""
from __future__ import annotations

import math

import numba
import numpy as np
from numba import types
from numba.extending import overload

from .._numba_types import as_type

# fastmath without "reassoc": reassociation lets LLVM vectorize the lookup loops' sums, and the
# vectorized loop reads the atlas with AVX gathers, which are slow on this class of CPU (measured: the
# order-8 lookups 1.6-1.7x slower with fastmath=FASTMATH than without reassociation, on a Xeon @ 2 GHz;
# benchmarks/bench_sphere.py, section lookups). The other flags keep their speed-ups.
FASTMATH = {"nnan", "ninf", "nsz", "arcp", "contract", "afn"}
#: pixels per iteration of the shading kernel's parallel loop (each allocates its scratch once)
PIXEL_BLOCK = 128


#: ``atan(a) = a P(a²)`` on ``[0, 1]``: P of degree 7, fitted (near-minimax, weighted least squares)
#: in float64; max error 3.7e-8 rad in float64 arithmetic, 1.4e-7 in float32 (a few float32 ulps)
ATAN_COEFFS = (0.9999993356019539, -0.3332986081863226, 0.1994656571257883, -0.13908628857926741,
               0.09642193827721857, -0.0559122618076678, 0.02186290374158989, -0.004054550243157387)


def atan2_of(y, x):
    """``atan2(y, x)``; in compiled code branch-free and inlined for float32 (so that a loop of
    them vectorizes: libm's ``atan2f`` is a call per element, and was about half the time of the
    shading kernel), ``math.atan2`` for float64 (whose results the torch path matches to 1e-12)."""
    return math.atan2(y, x)


@overload(atan2_of, inline="always")
def _atan2_of_impl(y, x):
    if y == types.float32 and x == types.float32:
        c0, c1, c2, c3, c4, c5, c6, c7 = (np.float32(c) for c in ATAN_COEFFS)
        zero, half_pi, pi = np.float32(0.0), np.float32(0.5 * math.pi), np.float32(math.pi)
        tiny = np.float32(1e-30)

        def impl(y, x):
            # the octant folds as arithmetic on 0/1 masks (conditional expressions in an inlined
            # overload upset numba's SSA check)
            ax, ay = abs(x), abs(y)
            a = min(ax, ay) / max(max(ax, ay), tiny)
            s = a * a
            r = a * (c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * (c5 + s * (c6 + s * c7)))))))
            r += np.float32(ay > ax) * (half_pi - r - r)
            r += np.float32(x < zero) * (pi - r - r)
            return r - np.float32(y < zero) * (r + r)
        return impl
    if isinstance(y, types.Float) and isinstance(x, types.Float):
        return lambda y, x: math.atan2(y, x)
    return None


@numba.njit(parallel=True, cache=True, fastmath=FASTMATH, error_model="numpy")
def shade_kernel(n, v, t, aniso, pcoord, dirs, band_of, dir_of, sy, oy, sx, ox, atlas, weights, theta_max, out):
    """``atlas`` is ``(Ha, Wa, 3 + 3D)``: the values of the band tables, then the ``D`` derivatives
    of ``tables.BandAtlas`` (RGB each), which select the interpolation: ``D = 0`` bilinear,
    ``D = 2`` bilinear with the curvature correction, ``D = 3`` bicubic Hermite.

    All float arrays share one dtype (float32 or float64), and the arithmetic is done in it
    (:func:`~torch_ifd._numba_types.as_type` on every literal and index)."""
    P = n.shape[0]
    J = dirs.shape[0]
    S = band_of.shape[0]
    C = weights.shape[3]
    block = PIXEL_BLOCK
    nblocks = (P + block - 1) // block
    flat = atlas.reshape(-1)
    for bi in numba.prange(nblocks):
        th = np.empty(J, dtype=atlas.dtype)
        ph = np.empty(J, dtype=atlas.dtype)
        g = np.empty((C, S), dtype=atlas.dtype)
        cells = np.empty(S, dtype=np.int32)
        fr = np.empty(S, dtype=atlas.dtype)
        fc = np.empty(S, dtype=atlas.dtype)
        for p in range(bi * block, min(P, (bi + 1) * block)):
            _shade_pixel(p, n, v, t, aniso, pcoord, dirs, dir_of, sy, oy, sx, ox, atlas, flat, weights, theta_max,
                         out, th, ph, g, cells, fr, fc)


@numba.njit(inline="always", error_model="numpy")
def local_frame(p, n, v, t, aniso):
    """Shading frame of pixel ``p``: normal, tangent ``a`` (from ``t``, else from the view),
    bitangent ``b = n x a``, and the view's local ``(x, y)`` and ``n . v``. For anisotropic BRDFs
    the frame is flipped so the view lies in the first quadrant (the tables cover only that).
    Computed in the dtype of ``n``."""
    nx, ny, nz = n[p, 0], n[p, 1], n[p, 2]
    vx, vy, vz = v[p, 0], v[p, 1], v[p, 2]
    zero = as_type(nx, 0.0)
    one = as_type(nx, 1.0)
    vn = vx * nx + vy * ny + vz * nz
    if aniso:
        tx, ty, tz = t[p, 0], t[p, 1], t[p, 2]
        tn = tx * nx + ty * ny + tz * nz
        ax, ay, az = tx - tn * nx, ty - tn * ny, tz - tn * nz
    else:
        ax, ay, az = vx - vn * nx, vy - vn * ny, vz - vn * nz
    an = math.sqrt(ax * ax + ay * ay + az * az)
    if an < as_type(nx, 1e-7):
        if abs(nx) < as_type(nx, 0.9):
            ax, ay, az = one - nx * nx, -nx * ny, -nx * nz
        else:
            ax, ay, az = -ny * nx, one - ny * ny, -ny * nz
        an = math.sqrt(ax * ax + ay * ay + az * az)
    ax, ay, az = ax / an, ay / an, az / an
    bx, by, bz = ny * az - nz * ay, nz * ax - nx * az, nx * ay - ny * ax
    wx = vx * ax + vy * ay + vz * az
    wy = vx * bx + vy * by + vz * bz
    if aniso:
        if wx < zero:
            ax, ay, az, wx = -ax, -ay, -az, -wx
        if wy < zero:
            bx, by, bz, wy = -bx, -by, -bz, -wy
    return nx, ny, nz, ax, ay, az, bx, by, bz, wx, wy, vn


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def table_node(c, size):
    """Lower node, upper node and fraction of table coordinate ``c`` (index units) clamped to
    ``[0, size - 1]`` like grid_sample's border padding; in the dtype of ``c``."""
    if size == 1:
        return 0, 0, as_type(c, 0.0)
    c = min(max(c, as_type(c, 0.0)), as_type(c, size - 1))
    i = min(int(c), size - 2)
    return i, i + 1, c - as_type(c, i)


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _shade_pixel(p, n, v, t, aniso, pcoord, dirs, dir_of, sy, oy, sx, ox, atlas, flat, weights, theta_max, out,
                 th, ph, g, cells, fr, fc):
    J = dirs.shape[0]
    S = dir_of.shape[0]
    NP, NA, NV, C = weights.shape[0], weights.shape[1], weights.shape[2], weights.shape[3]
    nx, ny, nz, ax, ay, az, bx, by, bz, wx, wy, vn = local_frame(p, n, v, t, aniso)
    zero = as_type(nx, 0.0)
    if vn <= zero:
        out[p, 0] = zero
        out[p, 1] = zero
        out[p, 2] = zero
        return
    theta_o = atan2_of(math.sqrt(wx * wx + wy * wy), vn)
    iv, iv1, fv = table_node(theta_o / as_type(nx, theta_max) * as_type(nx, NV - 1), NV)
    ia, ia1, fa = table_node(atan2_of(wy, wx) / as_type(nx, 0.5 * math.pi) * as_type(nx, NA - 1) if NA > 1 else zero, NA)
    ip, ip1, fp = table_node(pcoord[p] if NP > 1 else zero, NP)
    two_pi = as_type(nx, 2.0 * math.pi)
    for j in range(J):
        zx, zy, zz = dirs[j, 0], dirs[j, 1], dirs[j, 2]
        dx = zx * ax + zy * bx + zz * nx
        dy = zx * ay + zy * by + zz * ny
        dz = zx * az + zy * bz + zz * nz
        th[j] = atan2_of(math.sqrt(dx * dx + dy * dy), dz)
        f = atan2_of(dy, dx)
        ph[j] = f + two_pi if f < zero else f
    _pixel_weights(weights, ip, ip1, fp, ia, ia1, fa, iv, iv1, fv, g)
    # pass 1 (vectorised over the lookups): the atlas cell of each lookup and the fractions in it.
    # r >= 0.5 and c >= 0.5 by construction of the padded atlas, and both stay one texel inside its
    # far edges, so truncation is floor and no clamping is needed.
    wa = np.int32(atlas.shape[1])
    nch = np.int32(atlas.shape[2])
    for k in range(S):
        j = dir_of[k]
        r = th[j] * sy[k] + oy[k]
        c = ph[j] * sx[k] + ox[k]
        r0 = np.int32(r)
        c0 = np.int32(c)
        fr[k] = r - as_type(r, r0)
        fc[k] = c - as_type(c, c0)
        cells[k] = (r0 * wa + c0) * nch
    c1 = 1 if C == 3 else 0
    c2 = 2 if C == 3 else 0
    # pass 2: the reads, one loop per interpolation (no branch inside)
    if atlas.shape[2] == 9:
        acc0, acc1, acc2 = _sum_quadratic(flat, atlas.shape[1], cells, fr, fc, g, c1, c2)
    elif atlas.shape[2] == 12:
        acc0, acc1, acc2 = _sum_cubic(flat, atlas.shape[1], cells, fr, fc, g, c1, c2)
    else:
        acc0, acc1, acc2 = _sum_linear(flat, atlas.shape[1], cells, fr, fc, g, c1, c2)
    out[p, 0] = acc0
    out[p, 1] = acc1
    out[p, 2] = acc2


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _pixel_weights(weights, ip, ip1, fp, ia, ia1, fa, iv, iv1, fv, g):
    """``g`` ``(C, S)``: the IFD weights of a pixel, interpolated from the table once (lerps of
    contiguous rows, which vectorize)."""
    C, S = g.shape
    if weights.shape[0] == 1 and weights.shape[1] == 1:
        for ch in range(C):
            for k in range(S):
                a = weights[0, 0, iv, ch, k]
                g[ch, k] = a + fv * (weights[0, 0, iv1, ch, k] - a)
        return
    for ch in range(C):
        for k in range(S):
            a00 = weights[ip, ia, iv, ch, k]
            a01 = weights[ip, ia1, iv, ch, k]
            a10 = weights[ip1, ia, iv, ch, k]
            a11 = weights[ip1, ia1, iv, ch, k]
            a00 += fv * (weights[ip, ia, iv1, ch, k] - a00)
            a01 += fv * (weights[ip, ia1, iv1, ch, k] - a01)
            a10 += fv * (weights[ip1, ia, iv1, ch, k] - a10)
            a11 += fv * (weights[ip1, ia1, iv1, ch, k] - a11)
            a00 += fa * (a01 - a00)
            a10 += fa * (a11 - a10)
            g[ch, k] = a00 + fp * (a10 - a00)


# The read loops take the flat atlas and unsigned offsets: numba emits no negative-index
# wraparound code per read (np.uint64 operands only: mixed with int64, numba goes to float64).
@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _sum_linear(flat, wa, cells, fr, fc, g, c1, c2):
    uc = np.uint64(3)
    ur = np.uint64(wa * 3)
    acc0 = acc1 = acc2 = as_type(fr[0], 0.0)
    for k in range(cells.shape[0]):
        u = np.uint64(cells[k])
        a = fr[k]
        b = fc[k]
        acc0 += g[0, k] * _lerp2(flat, u, ur, uc, a, b)
        acc1 += g[c1, k] * _lerp2(flat, u + np.uint64(1), ur, uc, a, b)
        acc2 += g[c2, k] * _lerp2(flat, u + np.uint64(2), ur, uc, a, b)
    return acc0, acc1, acc2


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _lerp2(flat, u, ur, uc, fr, fc):
    """Bilinear lookup in lerp form (fewer operations than the four corner weights)."""
    a = flat[u]
    b = flat[u + ur]
    a += fc * (flat[u + uc] - a)
    b += fc * (flat[u + ur + uc] - b)
    return a + fr * (b - a)


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _sum_quadratic(flat, wa, cells, fr, fc, g, c1, c2):
    """Bilinear minus ``t(1-t) f_aa/2 + u(1-u) f_bb/2`` at the cell centre (exact for quadratics)."""
    uc = np.uint64(9)
    ur = np.uint64(wa * 9)
    one = as_type(fr[0], 1.0)
    acc0 = acc1 = acc2 = as_type(fr[0], 0.0)
    for k in range(cells.shape[0]):
        u = np.uint64(cells[k])
        a = fr[k]
        b = fc[k]
        qr = a * (one - a)
        qc = b * (one - b)
        acc0 += g[0, k] * _lerp2_corrected(flat, u, ur, uc, a, b, qr, qc, np.uint64(0))
        acc1 += g[c1, k] * _lerp2_corrected(flat, u, ur, uc, a, b, qr, qc, np.uint64(1))
        acc2 += g[c2, k] * _lerp2_corrected(flat, u, ur, uc, a, b, qr, qc, np.uint64(2))
    return acc0, acc1, acc2


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _lerp2_corrected(flat, u, ur, uc, fr, fc, qr, qc, ch):
    u = u + ch
    return _lerp2(flat, u, ur, uc, fr, fc) - qr * flat[u + np.uint64(3)] - qc * flat[u + np.uint64(6)]


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _sum_cubic(flat, wa, cells, fr, fc, g, c1, c2):
    ur = np.uint64(wa * 12)
    acc0 = acc1 = acc2 = as_type(fr[0], 0.0)
    for k in range(cells.shape[0]):
        s0, s1, s2 = _hermite_lookup(flat, np.uint64(cells[k]), ur, fr[k], fc[k])
        acc0 += g[0, k] * s0
        acc1 += g[c1, k] * s1
        acc2 += g[c2, k] * s2
    return acc0, acc1, acc2


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _hermite_lookup(flat, u, ur, fr, fc):
    """Bicubic Hermite interpolation in the cell at flat offset ``u`` (rows ``ur`` apart) from the
    values and the derivatives stored at its corners (exact for bicubic polynomials); returns the 3
    channels."""
    one = as_type(fr, 1.0)
    two = as_type(fr, 2.0)
    three = as_type(fr, 3.0)
    fr2 = fr * fr
    fc2 = fc * fc
    # 1D Hermite basis: value at 0 / at 1, slope at 0 / at 1
    ha0 = (two * fr - three) * fr2 + one
    ha1 = one - ha0
    hb0 = (fr - two) * fr2 + fr
    hb1 = (fr - one) * fr2
    va0 = (two * fc - three) * fc2 + one
    va1 = one - va0
    vb0 = (fc - two) * fc2 + fc
    vb1 = (fc - one) * fc2
    return (_hermite_channel(flat, u, ur, ha0, ha1, hb0, hb1, va0, va1, vb0, vb1),
            _hermite_channel(flat, u + np.uint64(1), ur, ha0, ha1, hb0, hb1, va0, va1, vb0, vb1),
            _hermite_channel(flat, u + np.uint64(2), ur, ha0, ha1, hb0, hb1, va0, va1, vb0, vb1))


@numba.njit(inline="always", fastmath=FASTMATH, error_model="numpy")
def _hermite_channel(flat, u, ur, ha0, ha1, hb0, hb1, va0, va1, vb0, vb1):
    uc = np.uint64(12)
    v = u + ur
    d3 = np.uint64(3)
    d6 = np.uint64(6)
    d9 = np.uint64(9)
    # along the columns first: the value and the row-derivative on rows r0 and r1 ...
    f0 = va0 * flat[u] + va1 * flat[u + uc] + vb0 * flat[u + d6] + vb1 * flat[u + uc + d6]
    f1 = va0 * flat[v] + va1 * flat[v + uc] + vb0 * flat[v + d6] + vb1 * flat[v + uc + d6]
    d0 = va0 * flat[u + d3] + va1 * flat[u + uc + d3] + vb0 * flat[u + d9] + vb1 * flat[u + uc + d9]
    d1 = va0 * flat[v + d3] + va1 * flat[v + uc + d3] + vb0 * flat[v + d9] + vb1 * flat[v + uc + d9]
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
    the pixel) are computed once per pixel, not once per light. The float arrays share one dtype,
    the arithmetic is done in it."""
    P = n.shape[0]
    for p in numba.prange(P):
        nx, ny, nz, ax, ay, az, bx, by, bz, ox, oy, oz = local_frame(p, n, v, t, aniso)
        if oz <= as_type(oz, 0.0):
            continue
        q1 = as_type(oz, a1)
        q2 = as_type(oz, a2)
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
    zero = as_type(nx, 0.0)
    acc0 = acc1 = acc2 = zero
    for k in range(ldirs.shape[1]):
        lx, ly, lz = ldirs[0, k], ldirs[1, k], ldirs[2, k]
        iz = lx * nx + ly * ny + lz * nz
        if lambert:
            w = iz if iz > zero else zero
        else:
            if iz <= zero:
                continue
            c = max(-ox * (lx * ax + ly * ay + lz * az) - oy * (lx * bx + ly * by + lz * bz) + oz * iz, zero)
            w = c**q1 * iz
        acc0 += w * lpow[0, k]
        acc1 += w * lpow[1, k]
        acc2 += w * lpow[2, k]
    f = as_type(nx, 1.0 / math.pi) if lambert else (q1 + as_type(nx, 2.0)) * as_type(nx, 0.5 / math.pi)
    return acc0 * color[0] * f, acc1 * color[1] * f, acc2 * color[2] * f


@numba.njit(inline="always", fastmath=True, error_model="numpy")
def _lights_ggx(ldirs, lpow, nx, ny, nz, ax, ay, az, bx, by, bz, vx, vy, vz, ox, oy, oz, color, au, av, aniso):
    """GGX (``aniso``: anisotropic, roughness ``au`` along ``a``, ``av`` along ``b``; else isotropic,
    ``au``) in the form of ``brdf._half_vector_cosines``: ``|ω_i + ω_o|² = 2 + 2 ω_i·ω_o``. The
    isotropic case needs no local frame: ``ω_i·ω_o = l·v`` in any orthonormal frame. ``aniso`` is
    the same for every light, so LLVM takes the branches out of the loop."""
    zero = as_type(nx, 0.0)
    one = as_type(nx, 1.0)
    two = as_type(nx, 2.0)
    half = as_type(nx, 0.5)
    tiny = as_type(nx, 1e-12)
    tiny2 = as_type(nx, 1e-30)  # |ω_i + ω_o|² floor (representable in float32)
    s2 = au * au
    co = max(oz, tiny)
    if aniso:
        lo = half * (math.sqrt(one + (au * au * ox * ox + av * av * oy * oy) / (co * co)) - one)
        dn = as_type(nx, math.pi) * au * av
    else:
        lo = half * (math.sqrt(one + s2 * (one - co * co) / (co * co)) - one)
        dn = as_type(nx, 1.0 / math.pi) * s2
    iau = one / au
    iav = one / av
    # D G2 / (4 cos_i cos_o) times the cosine cos_i: the cos_i cancels; 1/(4 cos_o) is taken out of
    # the loop. With Λ_i = (sqrt(q)/cos_i - 1)/2, q = cos_i² + tan²θ_i cos_i², 1 + Λ_i + Λ_o =
    # (sqrt(q)/2 + m cos_i) / cos_i with m = 1/2 + Λ_o: one division and one root per light.
    m = half + lo
    acc0 = acc1 = acc2 = acc_f0 = acc_f1 = acc_f2 = zero
    for k in range(ldirs.shape[1]):
        lx, ly, lz = ldirs[0, k], ldirs[1, k], ldirs[2, k]
        iz = lx * nx + ly * ny + lz * nz
        ix = lx * ax + ly * ay + lz * az
        iy = lx * bx + ly * by + lz * bz
        dot = ix * ox + iy * oy + iz * oz if aniso else lx * vx + ly * vy + lz * vz
        ci = max(iz, tiny)
        inv = one / math.sqrt(max(two + two * dot, tiny2))
        hz = (iz + oz) * inv
        if aniso:
            hx, hy = (ix + ox) * inv * iau, (iy + oy) * inv * iav
            e = hx * hx + hy * hy + hz * hz
            q = ci * ci + au * au * ix * ix + av * av * iy * iy
            w = ci / (dn * (e * e) * (half * math.sqrt(q) + m * ci))
        else:
            tt = hz * hz * (s2 - one) + one
            q = s2 + (one - s2) * (ci * ci)
            w = dn * ci / ((tt * tt) * (half * math.sqrt(q) + m * ci))
        w = w if iz > zero else zero
        x = one - min(max((one + dot) * inv, zero), one)
        x2 = x * x
        wf = w * (x2 * x2 * x)
        # Schlick f0 + (1 - f0) (1 - ω_i·h)^5, summed as f0 Σ w Φ + (1 - f0) Σ w (1 - ω_i·h)^5 Φ
        acc0 += w * lpow[0, k]
        acc1 += w * lpow[1, k]
        acc2 += w * lpow[2, k]
        acc_f0 += wf * lpow[0, k]
        acc_f1 += wf * lpow[1, k]
        acc_f2 += wf * lpow[2, k]
    f = one / (as_type(nx, 4.0) * co)
    return ((color[0] * acc0 + (one - color[0]) * acc_f0) * f, (color[1] * acc1 + (one - color[1]) * acc_f1) * f,
            (color[2] * acc2 + (one - color[2]) * acc_f2) * f)
