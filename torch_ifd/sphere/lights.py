"""Bright-source splitting: the brightest texels of a map become exact point lights.

Band-limited SH cannot reproduce the sharp terminator and highlight of a sun or a lamp thousands
of times brighter than the sky, whatever IFD does. :func:`extract_lights` clamps the map at the
luminance ``τ`` of its ``(K+1)``-th brightest texel: each of the ``K`` brightest texels keeps
``E·τ/Y`` in the (now smooth, bounded) residual map that IFD shades, and hands the excess
``E·(1-τ/Y)`` times its exact solid angle to a point light at its centre, which the shader evaluates
exactly with the BRDF's ``eval`` (``K`` evaluations per pixel). Residual + lights equals the map
exactly, and the decomposition is continuous (and differentiable almost everywhere) in the map.
"""
from __future__ import annotations

from typing import Tuple

import torch

from .._checks import check_int
from .envmap import check_envmap, envmap_directions, envmap_solid_angles

__all__ = ["extract_lights", "luminance"]

_LUMA = (0.2126, 0.7152, 0.0722)


def luminance(rgb: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """Rec. 709 luminance along ``dim``."""
    w = torch.tensor(_LUMA, dtype=rgb.dtype, device=rgb.device)
    shape = [1] * rgb.dim()
    shape[dim] = 3
    return (rgb * w.reshape(shape)).sum(dim)


def extract_lights(
    env: torch.Tensor, count: int, block: int = 1
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Split a map into a residual map and ``count`` point lights.

    Parameters
    ----------
    env : Tensor, shape (3, H, 2H)
        Non-negative radiance.
    count : int
        Number of lights ``K >= 0`` (at most the number of blocks minus one).
    block : int
        Lights are ``block x block`` texel clusters (``block`` must divide ``H``): clusters are
        ranked by their brightest texel, every texel is clamped at the luminance ``τ`` of the
        ``(K+1)``-th cluster's brightest texel (so the residual is bounded by ``τ`` everywhere), and
        the excess of each of the ``K`` first clusters becomes one light at its excess-weighted mean
        direction. ``block=1`` (single texels) is exact against texel quadrature; larger blocks cover
        ``block**2`` times more of a large bright area with the same ``K`` at the price of a
        point-light approximation of each cluster (good while the cluster is small against the
        BRDF lobe; see ``SphericalIFD(light_block="auto")``).

    Returns
    -------
    residual : Tensor, shape (3, H, 2H)
    directions : Tensor, shape (K, 3)
        Unit directions of the lights.
    power : Tensor, shape (K, 3)
        Excess radiance integrated over the light's texels (irradiance at normal incidence).
    """
    check_envmap(env)
    c, h, w = env.shape
    b = check_int(block, "block", minimum=1, maximum=h)
    if h % b:
        raise ValueError(f"block must divide the map height {h}, got {b}")
    hb, wb = h // b, w // b
    k = check_int(count, "lights", minimum=0, maximum=hb * wb - 1)
    dirs_all = envmap_directions(h, dtype=env.dtype, device=env.device)
    if k == 0:
        return env, dirs_all.reshape(-1, 3)[:0], env.new_zeros(0, 3)
    sa = envmap_solid_angles(h, dtype=env.dtype, device=env.device)[:, None].expand(h, w)
    lum = luminance(env, 0)  # (H, W)
    # clusters ranked by their brightest texel; tau = that of the (K+1)-th cluster, so that every
    # texel above tau lies in one of the K chosen clusters and the residual is bounded by tau everywhere
    peak = lum.detach().reshape(hb, b, wb, b).amax((1, 3)).reshape(-1)
    top = torch.topk(peak, k + 1)
    idx = top.indices[:k]
    kb = top.indices[k]
    rows, cols = kb // wb, kb % wb
    tau = lum[rows * b : (rows + 1) * b, cols * b : (cols + 1) * b].amax()  # differentiable clamp level
    keep = torch.where(lum > tau, tau / lum.clamp_min(1e-30), torch.ones_like(lum))
    residual = env * keep
    excess = env * (1 - keep) * sa  # (3, H, W) excess power per texel, zero outside the chosen clusters
    power = excess.reshape(3, hb, b, wb, b).sum((2, 4)).reshape(3, -1)[:, idx].transpose(0, 1)
    if b == 1:
        dirs = dirs_all.reshape(-1, 3)[idx]
    else:
        wl = luminance(excess.detach(), 0)
        d = (dirs_all * wl[..., None]).reshape(hb, b, wb, b, 3).sum((1, 3)).reshape(-1, 3)[idx]
        dirs = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    return residual, dirs, power
