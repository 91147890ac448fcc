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


def extract_lights(env: torch.Tensor, count: int) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Split a map into a residual map and ``count`` point lights.

    Parameters
    ----------
    env : Tensor, shape (3, H, 2H)
        Non-negative radiance.
    count : int
        Number of lights ``K >= 0`` (at most ``H*W - 1``).

    Returns
    -------
    residual : Tensor, shape (3, H, 2H)
    directions : Tensor, shape (K, 3)
        Unit directions of the light texels' centres.
    power : Tensor, shape (K, 3)
        Excess radiance times texel solid angle (irradiance at normal incidence).
    """
    check_envmap(env)
    c, h, w = env.shape
    k = check_int(count, "lights", minimum=0, maximum=h * w - 1)
    dirs_all = envmap_directions(h, dtype=env.dtype, device=env.device).reshape(-1, 3)
    if k == 0:
        return env, dirs_all[:0], env.new_zeros(0, 3)
    flat = env.reshape(3, -1)
    lum = luminance(flat.detach(), 0)
    top = torch.topk(lum, k + 1)
    idx = top.indices[:k]
    tau = luminance(flat[:, top.indices[k]], 0)  # differentiable: the clamp level moves with that texel
    sel = flat[:, idx]  # (3, K), differentiable
    y = luminance(sel, 0)
    keep = torch.where(y > 0, tau / y.clamp_min(1e-30), torch.ones_like(y)).clamp(max=1.0)
    excess = sel * (1 - keep)
    residual = flat.index_put((torch.arange(3, device=env.device)[:, None], idx[None, :]), sel * keep).reshape(c, h, w)
    sa = envmap_solid_angles(h, dtype=env.dtype, device=env.device)[idx // w]
    return residual, dirs_all[idx], (excess * sa[None]).transpose(0, 1)
