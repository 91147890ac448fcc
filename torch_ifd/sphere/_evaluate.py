"""The shading evaluators of spherical IFD: per-pixel sums over band lookups and lights.

Two paths compute the same radiance of pixels ``(P, 3)``: :func:`shade_fused` (the numba kernels
of :mod:`._shade_numba`, CPU, no autograd) and :func:`shade_chunks` (torch, any device,
differentiable). :func:`ifd_weights` interpolates the IFD weight tables over the local view (and
the BRDF parameter); :func:`cosine_weighted_sum` is the ``rho cos`` contraction that point lights and
the brute-force reference share.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

from .._backends import balanced, tile_order, to_numpy
from .._tiling import chunks
from .brdf import BRDF
from .environment import PrefilteredEnvironment, ShadingTables
from .frames import local_frames, param_coord
from .harmonics import real_sh
from .residual import detail_correction, fused_dtype
from .tables import band_scale

__all__ = ["PIXEL_TILE", "pixel_order", "shade_chunks", "detail_chunks", "shade_fused", "ifd_weights",
           "shade_lights", "cosine_weighted_sum"]


#: side of the pixel tiles in which pixels are shaded (see :func:`pixel_order`)
PIXEL_TILE = 16


def pixel_order(B: int, H: int, W: int, device) -> torch.Tensor:
    """Flat indices of a ``(B, H, W)`` image in ``PIXEL_TILE``-square tiles, row by row inside each tile.

    Neighbouring pixels have nearby normals, so their lookups fall on nearby texels: in tiles, each
    lookup's texels stay in cache from one pixel to the next (measured 5-7% faster than scanlines
    at 512², order 8, where a scanline's lookups no longer fit the L2 cache). Per-pixel results do
    not depend on the order.
    """
    per_image = tile_order(H, W, device, PIXEL_TILE)
    return (per_image + H * W * torch.arange(B, device=device)[:, None]).flatten()


def shade_chunks(env, tables, n, v, t, p, lookup: str, chunk: int) -> torch.Tensor:
    """Differentiable shading of pixels ``(P, 3)`` in chunks of ``chunk`` pixels."""
    pieces = [_shade(env, tables, n[sl], v[sl], None if t is None else t[sl], None if p is None else p[sl], lookup)
              for sl in chunks(n.shape[0], chunk)]
    return torch.cat(pieces) if pieces else n.new_zeros(0, 3)


def detail_chunks(env, brdf, n, v, t, p, samples: int, chunk: int, *, param_range=None,
                  param_count=None) -> torch.Tensor:
    """The residual detail correction of pixels ``(P, 3)`` (0 where the view is below the surface;
    ``param_range``, ``param_count``: the nodes the per-pixel parameter ``p`` is tabulated at)."""
    per = max(1, chunk // max(1, samples // 8))  # the correction holds (P, samples) intermediates
    pieces = []
    for sl in chunks(n.shape[0], per):
        x, y, wo = local_frames(n[sl], v[sl], None if t is None else t[sl])
        c = detail_correction(env.detail, brdf, samples, n[sl], x, y, wo, None if p is None else p[sl],
                              param_range=param_range, param_count=param_count)
        pieces.append(torch.where((wo[:, 2] > 0)[:, None], c, torch.zeros((), dtype=n.dtype, device=n.device)))
    return torch.cat(pieces) if pieces else n.new_zeros(0, 3)


def shade_fused(env: PrefilteredEnvironment, tables: ShadingTables, n, v, t, p) -> torch.Tensor:
    """The fused CPU kernels, computing in float32 for float32 pixels, else in float64 (one compiled
    signature each; the caller casts back)."""
    from ._shade_numba import MODEL_CODES, PIXEL_BLOCK, lights_kernel, shade_kernel

    f = fused_dtype(n)
    wt = tables.views if p is None else tables.params
    weights = wt.kernel_table(f)
    nn_, vv = to_numpy(n, f), to_numpy(v, f)
    tt = nn_ if t is None else to_numpy(t, f)
    pc = np.zeros(1, dtype=f) if p is None else to_numpy(param_coord(p, tables) * (weights.shape[0] - 1), f)
    geo = [to_numpy(g, f) for g in env.texel_geometry(tables.band_of.cpu())]
    out = np.empty((nn_.shape[0], 3), dtype=f)
    with balanced(-(-nn_.shape[0] // PIXEL_BLOCK)):
        shade_kernel(nn_, vv, tt, t is not None, pc, to_numpy(tables.directions, f),
                     to_numpy(tables.band_of, np.int64), to_numpy(tables.dir_index, np.int64), *geo,
                     env.atlas_numpy(f), weights, wt.theta_max, out)
    spec = tables.brdf.fused_lights()
    if env.light_dirs.shape[0] and spec is not None:
        model, color, a1, a2 = spec
        pv = np.zeros(1, dtype=f) if p is None else to_numpy(p, f)
        with balanced(nn_.shape[0]):  # lights as (3, K) rows: see lights_kernel
            lights_kernel(nn_, vv, tt, t is not None, pv, p is not None, to_numpy(env.light_dirs.T, f),
                          to_numpy(env.light_power.T, f), MODEL_CODES[model], np.asarray(color, dtype=f),
                          float(a1), float(a2), out)
    res = torch.from_numpy(out)
    if env.light_dirs.shape[0] and spec is None:  # a BRDF without a fused form: its lights through eval
        res = res + _chunked_lights(env, tables, n, v, t, p).to(res.dtype)
    return res


def _chunked_lights(env, tables, n, v, t, p, chunk: int = 16384) -> torch.Tensor:
    """The lights of ``env`` through the BRDF's ``eval`` (a BRDF without a fused form), in chunks."""
    lit = []
    for sl in chunks(n.shape[0], chunk):
        x, y, wo = local_frames(n[sl], v[sl], None if t is None else t[sl])
        val = shade_lights(env, tables.brdf, n[sl], x, y, wo, None if p is None else p[sl])
        lit.append(torch.where((wo[:, 2] > 0)[:, None], val, torch.zeros((), dtype=n.dtype)))
    return torch.cat(lit) if lit else n.new_zeros(0, 3)


def ifd_weights(tables: ShadingTables, wo: torch.Tensor, p: Optional[torch.Tensor]) -> torch.Tensor:
    """Interpolated IFD weights ``(C, s, P)`` for local views ``(P, 3)``."""
    wt = tables.views if p is None else tables.params
    table = wt.table.to(device=wo.device, dtype=wo.dtype)
    gx = torch.atan2(torch.hypot(wo[:, 0], wo[:, 1]), wo[:, 2]) * (2 / wt.theta_max) - 1
    P = wo.shape[0]
    has_az = not tables.brdf.isotropic
    gaz = torch.atan2(wo[:, 1].abs(), wo[:, 0].abs()) * (4 / math.pi) - 1 if has_az else None
    gp = None if p is None else param_coord(p, tables) * 2 - 1
    if p is not None and has_az:
        grid = torch.stack([gx, gaz, gp], -1).reshape(1, 1, 1, P, 3)
        w = F.grid_sample(table[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    else:
        gy = gaz if has_az else (gp if p is not None else torch.zeros_like(gx))
        tab = table[:, 0] if p is None else table[:, :, 0]
        grid = torch.stack([gx, gy], -1).reshape(1, 1, P, 2)
        w = F.grid_sample(tab[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    return w.reshape(wt.channels, tables.order**2, P)


def _band_values(env: PrefilteredEnvironment, tables: ShadingTables, D: torch.Tensor, lookup: str) -> torch.Tensor:
    """Prefiltered band values ``(3, s, P)`` at the rotated directions ``D`` ``(2N-1, P, 3)``."""
    dtype = D.dtype
    if lookup == "table":
        theta = torch.atan2(torch.hypot(D[..., 0], D[..., 1]), D[..., 2])  # (J, P)
        phi = torch.atan2(D[..., 1], D[..., 0])
        phi = torch.where(phi < 0, phi + 2 * math.pi, phi)
        th, ph = theta[tables.dir_index], phi[tables.dir_index]  # (s, P)
        if env.interpolation == "cubic":
            return _hermite_values(env, tables.band_of, th, ph)
        sy, oy, sx, ox = env.grid_geometry(tables.band_of).to(dtype)[..., None]
        grid = torch.stack([ph * sx + ox, th * sy + oy], -1)[None]
        out = F.grid_sample(env.atlas.to(dtype)[None], grid, mode="bilinear", padding_mode="border", align_corners=True)[0]
        if env.interpolation == "quadratic":
            out = out - _curvature_correction(env, tables.band_of, th, ph)
        return out
    N = tables.order
    Y = real_sh(D, N)  # (J, P, N^2)
    e = (env.sh * band_scale(N, env.sh.dtype, env.sh.device)).to(dtype)
    parts = [torch.einsum("jpm,cm->cjp", Y[: 2 * l + 1, :, l * l:(l + 1) ** 2], e[:, l * l:(l + 1) ** 2]) for l in range(N)]
    return torch.cat(parts, 1)  # (3, s, P)


def _cells(env: PrefilteredEnvironment, band_of: torch.Tensor, th: torch.Tensor, ph: torch.Tensor):
    """Flat atlas index of the first corner of each lookup's cell ``(s, P)`` and the fractions
    ``(fr, fc)`` inside it (differentiable in ``θ, φ``), as the numba kernel computes them."""
    sy, oy, sx, ox = env.texel_geometry(band_of.to(th.device)).to(th.dtype)[..., None]
    r, c = th * sy + oy, ph * sx + ox
    ha, wa = env.atlas.shape[1:]
    r0 = r.detach().floor().clamp(0, ha - 2)
    c0 = c.detach().floor().clamp(0, wa - 2)
    return r0.long() * wa + c0.long(), r - r0, c - c0


def _gather(plane: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``plane`` ``(3, Ha, Wa)`` at flat indices ``idx`` ``(s, P)``: ``(3, s, P)``."""
    return plane.reshape(3, -1).index_select(1, idx.reshape(-1)).reshape(3, *idx.shape)


def _curvature_correction(env: PrefilteredEnvironment, band_of, th, ph) -> torch.Tensor:
    """``t(1-t) ½f_aa + u(1-u) ½f_bb`` at the cell centres: bilinear minus this is exact for quadratics."""
    idx, fr, fc = _cells(env, band_of, th, ph)
    d = env.derivatives.to(th.dtype)
    return fr * (1 - fr) * _gather(d[0], idx) + fc * (1 - fc) * _gather(d[1], idx)


def _hermite_values(env: PrefilteredEnvironment, band_of, th, ph) -> torch.Tensor:
    """Bicubic Hermite lookups ``(3, s, P)`` of the atlas at ``(θ, φ)`` ``(s, P)`` (as the numba kernel).

    Four gathers per corner (value, the two slopes, the mixed slope), each ``(3, s, P)``, so that
    peak memory stays that of a few lookup results; differentiable in the atlas and in ``(θ, φ)``.
    """
    idx, fr, fc = _cells(env, band_of, th, ph)
    wa = env.atlas.shape[2]

    def basis(t):  # 1D Hermite basis: (value weights at 0, 1), (slope weights at 0, 1)
        t2 = t * t
        h0 = (2 * t - 3) * t2 + 1
        return (h0, 1 - h0), ((t - 2) * t2 + t, (t - 1) * t2)

    (hr, gr), (hc, gc) = basis(fr), basis(fc)
    d = env.derivatives.to(th.dtype)
    planes = (env.atlas.to(th.dtype), d[0], d[1], d[2])  # value, d/drow, d/dcol, mixed
    out = None
    for i in (0, 1):
        for j in (0, 1):
            val, d_row, d_col, mixed = (_gather(pl, idx + (i * wa + j)) for pl in planes)
            term = hr[i] * (hc[j] * val + gc[j] * d_col) + gr[i] * (hc[j] * d_row + gc[j] * mixed)
            out = term if out is None else out + term
    return out


def _shade(env: PrefilteredEnvironment, tables: ShadingTables, n, v, t, p, lookup: str) -> torch.Tensor:
    """Differentiable shading of pixels ``(P, 3)`` (torch, any device)."""
    dtype = n.dtype
    x, y, wo = local_frames(n, v, t)
    # IFD part: rotate the 2N-1 shared directions into each pixel's frame
    Z = tables.directions.to(device=n.device, dtype=dtype)
    D = Z[:, 0, None, None] * x[None] + Z[:, 1, None, None] * y[None] + Z[:, 2, None, None] * n[None]  # (J, P, 3)
    out = (_band_values(env, tables, D, lookup) * ifd_weights(tables, wo, p)).sum(1).transpose(0, 1)  # (P, 3)
    if env.light_dirs.shape[0]:
        out = out + shade_lights(env, tables.brdf, n, x, y, wo, p)
    return torch.where((wo[:, 2] > 0)[:, None], out, torch.zeros((), dtype=dtype, device=n.device))


def shade_lights(env: PrefilteredEnvironment, brdf: BRDF, n, x, y, wo, p) -> torch.Tensor:
    """The point lights of ``env`` at pixels with normals ``n`` and local frames ``x, y, wo`` -> (P, 3)."""
    L = env.light_dirs.to(n.dtype)
    Phi = env.light_power.to(n.dtype)
    wi = torch.stack([x @ L.T, y @ L.T, n @ L.T], -1)  # (P, K, 3)
    rho = brdf.eval(wi, wo[:, None, :], None if p is None else p[:, None])  # (P, K, C)
    return cosine_weighted_sum(rho, wi, Phi)


def cosine_weighted_sum(rho: torch.Tensor, wi: torch.Tensor, radiance: torch.Tensor) -> torch.Tensor:
    """``sum_k rho_k max(wi_k,z, 0) radiance_k`` per pixel: ``rho`` (P, K, C), local ``wi`` (P, K, 3),
    ``radiance`` (K, 3) -> (P, 3) (a one-channel BRDF weights all three colours alike)."""
    rc = rho * wi[..., 2:3].clamp_min(0)
    return rc[..., 0] @ radiance if rc.shape[-1] == 1 else torch.einsum("pkc,kc->pc", rc, radiance)
