"""Residual detail: importance-sampled correction for what ``order`` SH bands of the residual map miss.

IFD at order ``N`` integrates the band-limited part ``R_N`` of the residual map ``R`` (the map less its
lights) exactly, so its error is the integral of the *detail* ``H = R - R_N`` against the BRDF slice:

.. math:: L - L_{IFD} \\approx \\int_{S^2} H(\\omega)\\,\\rho(\\omega, \\omega_o)\\max(n\\cdot\\omega, 0)\\,d\\omega .

It matters where the slice is sharper than ``N`` bands resolve: glossy lobes at grazing views (the
rims of objects, where the lobe is stretched and cut by the horizon) and maps whose residual keeps
much fine structure (foliage, windows). :func:`detail_correction` estimates it per pixel with ``S``
directions drawn from the GGX distribution of visible normals (Heitz 2018), for which
``ρ cos / pdf = F G_2 / G_1(ω_o)`` is bounded by 1, at the nodes of a 2D Fibonacci lattice (the same
for every pixel, so the estimate is deterministic and smooth across pixels, not noisy). ``H`` is the
control variate of plain residual sampling: the band-limited part it removes is what IFD already
integrates, so only the small high-frequency remainder is sampled. Each direction reads ``H`` from
a mip pyramid at the level whose texels match the direction's share ``1/(S p)`` of the sphere
(filtered importance sampling, Křivánek & Colbert 2008), so that few directions do not alias.

References
----------
E. Heitz, "Sampling the GGX Distribution of Visible Normals", JCGT 7(4), 2018.
J. Křivánek, M. Colbert, "Real-time Shading with Filtered Importance Sampling", CGF 27(4), 2008.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from .._backends import balanced, to_numpy
from .._state import DropsCachesOnPickle, cache_field
from .brdf import BRDF, GGX, AnisotropicGGX, SumBRDF, rgb3
from .envmap import downsample_envmap, envmap_solid_angles, sh_synthesize

__all__ = ["ResidualDetail", "residual_detail", "detail_correction", "detail_correction_fused", "supports_detail",
           "auto_residual_samples", "AUTO_RESIDUAL_SAMPLES"]

#: Directions per pixel that ``SphericalIFD(residual_samples="auto")`` takes, by the type of the sampled
#: lobe: ``(count, alpha)``, the count for lobes at least as wide as ``alpha`` (GGX ``alpha``; the
#: smaller of anisotropic GGX's two), scaled by ``alpha / lobe alpha`` up to twice for sharper ones
#: (:func:`auto_residual_samples`). Measured (``benchmarks/bench_sphere.py``, section ``rims``; order
#: 12, 256 lights, the five shipped maps): GGX 0.3 with 96 and GGX 0.15 with 192 directions, and
#: anisotropic GGX (0.2, 0.5) with 128, whose lobe is stretched along one axis so that the same
#: lattice covers it more sparsely.
AUTO_RESIDUAL_SAMPLES = {"GGX": (96, 0.3), "AnisotropicGGX": (128, 0.2)}

@dataclass
class ResidualDetail(DropsCachesOnPickle):
    """Mip pyramid of the detail map ``H = R - R_N`` packed in one atlas (float64).

    Attributes
    ----------
    atlas : Tensor, shape (3, Ha, 2H + 2)
        Level ``k`` (``H/2**k`` rows) at rows ``row0[k]:row0[k] + H/2**k``, with one wrapped column on
        each side so that bilinear lookups wrap in longitude.
    heights, row0 : list of int
        Rows of each level and its first atlas row.
    """

    atlas: torch.Tensor
    heights: List[int]
    row0: List[int]
    _numpy: Optional[np.ndarray] = cache_field()  # channels-last float64 copy for the kernel

    def atlas_numpy(self) -> np.ndarray:
        """``(Ha, Wa, 3)`` float64 (the kernel's layout)."""
        if self._numpy is None:
            self._numpy = to_numpy(self.atlas.detach().permute(1, 2, 0), np.float64)
        return self._numpy


def residual_detail(residual: torch.Tensor, sh: torch.Tensor, min_height: int = 4) -> ResidualDetail:
    """The :class:`ResidualDetail` of a residual map ``(3, H, 2H)`` and its SH coefficients ``(3, N**2)``.

    Levels are halved with solid-angle weights (:func:`~torch_ifd.sphere.envmap.downsample_envmap`)
    while the height is even and at least ``2 * min_height``. Differentiable in both.
    """
    h = residual.shape[1]
    detail = residual.to(sh.dtype) - sh_synthesize(sh, h)
    levels = [detail]
    while levels[-1].shape[1] % 2 == 0 and levels[-1].shape[1] >= 2 * min_height:
        levels.append(downsample_envmap(levels[-1], 2))
    width = 2 * h + 2
    rows, heights, row0 = [], [], []
    r = 0
    for lev in levels:
        hk = lev.shape[1]
        padded = torch.cat([lev[:, :, -1:], lev, lev[:, :, :1]], 2)
        rows.append(F.pad(padded, (0, width - padded.shape[2])))
        heights.append(hk)
        row0.append(r)
        r += hk
    return ResidualDetail(torch.cat(rows, 1), heights, row0)


def supports_detail(brdf: BRDF) -> bool:
    """True when ``brdf`` is a GGX, an anisotropic GGX, or a sum with one GGX-type lobe (the sampled one)."""
    return _glossy_lobe(brdf) is not None


def auto_residual_samples(brdf: BRDF) -> int:
    """The ``residual_samples`` that ``"auto"`` gives ``brdf`` when the correction applies: from
    :data:`AUTO_RESIDUAL_SAMPLES` and the width of its GGX-type lobe (0 without one, see
    :func:`supports_detail`).

    >>> from torch_ifd.sphere import GGX, AnisotropicGGX, Lambert
    >>> auto_residual_samples(GGX(0.3)), auto_residual_samples(GGX(0.15)), auto_residual_samples(GGX(0.6))
    (96, 192, 96)
    >>> auto_residual_samples(AnisotropicGGX(0.2, 0.5)), auto_residual_samples(Lambert())
    (128, 0)
    """
    lobe = _glossy_lobe(brdf)
    if lobe is None:
        return 0
    aniso = isinstance(lobe, AnisotropicGGX)
    count, wide = AUTO_RESIDUAL_SAMPLES["AnisotropicGGX" if aniso else "GGX"]
    alpha = min(lobe.alpha_u, lobe.alpha_v) if aniso else lobe.alpha
    # sharper lobes: more directions (the band-limited part resolves less of them), in steps of 16
    return 16 * round(count * min(max(wide / alpha, 1.0), 2.0) / 16)


def _glossy_lobe(brdf: BRDF) -> Optional[BRDF]:
    """The lobe that is sampled: the BRDF itself (GGX types) or the one GGX-type component of a sum.

    The other components of a sum (Lambert, wide Phong) are smooth, so ``N`` bands resolve them.
    """
    if isinstance(brdf, (GGX, AnisotropicGGX)):
        return brdf
    if isinstance(brdf, SumBRDF):
        found = [b for b in (_glossy_lobe(brdf.first), _glossy_lobe(brdf.second)) if b is not None]
        return found[0] if len(found) == 1 else None
    return None


def _lattice(samples: int, dtype, device) -> Tuple[torch.Tensor, torch.Tensor]:
    """A 2D Fibonacci lattice ``(u1, u2)`` in ``[0, 1)^2`` of ``samples`` points (stratified in both)."""
    i = torch.arange(samples, dtype=torch.float64)
    u1 = (i + 0.5) / samples
    u2 = torch.remainder(i * ((math.sqrt(5.0) - 1) / 2) + 0.5 / samples, 1.0)
    return u1.to(dtype=dtype, device=device), u2.to(dtype=dtype, device=device)


def _roughness(lobe: BRDF, param, brdf: BRDF, like: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel ``(alpha_x, alpha_y)`` ``(P, 1)`` of the sampled lobe (``param`` overrides its parameter)."""
    owns = param is not None and (brdf is lobe or getattr(brdf, "_owner", None) is lobe)
    if isinstance(lobe, GGX):
        a = param[:, None] if owns else like.new_full((like.shape[0], 1), lobe.alpha)
        return a, a
    av = param[:, None] if owns else like.new_full((like.shape[0], 1), lobe.alpha_v)
    return like.new_full((like.shape[0], 1), lobe.alpha_u), av


def _sample_vndf(wo: torch.Tensor, ax: torch.Tensor, ay: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor):
    """Heitz (2018): visible normals ``h`` ``(P, S, 3)`` of local views ``wo`` ``(P, 1, 3)``."""
    vh = torch.stack([ax * wo[..., 0], ay * wo[..., 1], wo[..., 2]], -1)
    vh = vh / vh.norm(dim=-1, keepdim=True)
    lensq = vh[..., 0] ** 2 + vh[..., 1] ** 2
    inv = torch.rsqrt(lensq.clamp_min(1e-30))
    flat = lensq > 1e-14  # normal incidence: any orthonormal pair
    t1 = torch.stack([torch.where(flat, -vh[..., 1] * inv, torch.ones_like(inv)),
                      torch.where(flat, vh[..., 0] * inv, torch.zeros_like(inv)), torch.zeros_like(inv)], -1)
    t2 = torch.linalg.cross(vh, t1, dim=-1)
    r = torch.sqrt(u1)
    p1 = r * torch.cos(2 * math.pi * u2)
    p2 = r * torch.sin(2 * math.pi * u2)
    s = 0.5 * (1.0 + vh[..., 2])
    p2 = (1.0 - s) * torch.sqrt((1.0 - p1 * p1).clamp_min(0)) + s * p2
    nh = p1[..., None] * t1 + p2[..., None] * t2 + torch.sqrt((1 - p1 * p1 - p2 * p2).clamp_min(0))[..., None] * vh
    ne = torch.stack([ax * nh[..., 0], ay * nh[..., 1], nh[..., 2].clamp_min(0)], -1)
    return ne / ne.norm(dim=-1, keepdim=True).clamp_min(1e-30)


def _lookup(detail: ResidualDetail, d: torch.Tensor, lod: torch.Tensor) -> torch.Tensor:
    """Trilinear lookups ``(3, P, S)`` of the pyramid at world directions ``d`` ``(P, S, 3)``."""
    dtype = d.dtype
    theta = torch.atan2(torch.hypot(d[..., 0], d[..., 1]), d[..., 2])
    phi = torch.remainder(torch.atan2(d[..., 1], d[..., 0]), 2 * math.pi)
    nlev = len(detail.heights)
    lod = lod.clamp(0, nlev - 1)
    k0 = lod.detach().floor().clamp(max=nlev - 1)
    k1 = (k0 + 1).clamp(max=nlev - 1)
    frac = lod - k0
    hk_all = torch.tensor(detail.heights, dtype=dtype, device=d.device)
    r0_all = torch.tensor(detail.row0, dtype=dtype, device=d.device)
    ha, wa = detail.atlas.shape[1:]
    pts = []
    for k in (k0, k1):
        hk, r0 = hk_all[k.long()], r0_all[k.long()]
        row = (theta / math.pi * hk - 0.5).clamp(min=0.0)
        row = torch.minimum(row, hk - 1) + r0
        col = phi / (2 * math.pi) * (2 * hk) + 0.5  # texel j centre at phi = 2 pi (j + 0.5) / (2 h), plus the pad
        pts.append(torch.stack([col * (2 / (wa - 1)) - 1, row * (2 / (ha - 1)) - 1], -1))
    grid = torch.stack(pts)  # (2, P, S, 2)
    vals = F.grid_sample(detail.atlas.to(dtype)[None], grid.reshape(1, 2, -1, 2), mode="bilinear",
                         padding_mode="border", align_corners=True)[0].reshape(3, 2, *d.shape[:2])
    return vals[:, 0] * (1 - frac) + vals[:, 1] * frac


def detail_correction(detail: ResidualDetail, brdf: BRDF, samples: int, n: torch.Tensor, x: torch.Tensor,
                      y: torch.Tensor, wo: torch.Tensor, param: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Estimate of ``∫ H ρ cos dω`` ``(P, 3)`` for pixels with frames ``n, x, y`` and local views ``wo`` ``(P, 3)``.

    ``samples`` directions per pixel from the visible normals of the BRDF's GGX lobe
    (:func:`supports_detail`); ``param`` ``(P,)``: the per-pixel parameter. Differentiable in the
    detail atlas and in ``param``.
    """
    lobe = _glossy_lobe(brdf)
    if lobe is None:
        raise ValueError(f"residual samples need a GGX or AnisotropicGGX lobe, got {brdf!r}")
    dtype = n.dtype
    ax, ay = _roughness(lobe, param, brdf, n)
    ax, ay = ax.to(dtype), ay.to(dtype)
    u1, u2 = _lattice(samples, dtype, n.device)
    w = wo[:, None, :]
    h = _sample_vndf(w, ax, ay, u1[None], u2[None])  # (P, S, 3)
    wh = (w * h).sum(-1)
    wi = 2 * wh[..., None] * h - w
    # rho cos / pdf = F G2 / G1(wo) for visible-normal sampling; 0 below the horizon
    val = lobe.eval(wi, w.expand_as(wi), None if param is None or lobe is not _param_owner(brdf) else param[:, None])
    lam = lambda v: 0.5 * (torch.sqrt(1 + ((ax * v[..., 0]) ** 2 + (ay * v[..., 1]) ** 2) / v[..., 2].clamp_min(1e-12) ** 2) - 1)  # noqa: E731
    lam_o, lam_i = lam(w), lam(wi)
    hz = h[..., 2].clamp_min(1e-12)
    tt = (h[..., 0] / ax) ** 2 + (h[..., 1] / ay) ** 2 + hz * hz
    dist = 1.0 / (math.pi * ax * ay * tt * tt)
    pdf = dist / (4 * w[..., 2].clamp_min(1e-12) * (1 + lam_o))
    weight = val * (wi[..., 2].clamp_min(0) / pdf.clamp_min(1e-30))[..., None]  # (P, S, C) = F G2 / G1
    # level: texels of the sample's solid angle 1/(S pdf); level-0 texels cover (pi/H0)^2 sin(theta)
    world = wi[..., :1] * x[:, None] + wi[..., 1:2] * y[:, None] + wi[..., 2:3] * n[:, None]
    h0 = detail.heights[0]
    sin_t = torch.hypot(world[..., 0], world[..., 1]).clamp_min(math.pi / h0)
    texel = (math.pi / h0) ** 2 * sin_t
    lod = 0.5 * torch.log2((1.0 / (samples * pdf.clamp_min(1e-30)) / texel).clamp_min(1.0))
    hv = _lookup(detail, world, lod)  # (3, P, S)
    if weight.shape[-1] == 1:
        return (hv * weight[..., 0][None]).mean(-1).transpose(0, 1)
    return (hv * weight.permute(2, 0, 1)).mean(-1).transpose(0, 1)


def _param_owner(brdf: BRDF) -> Optional[BRDF]:
    return brdf if isinstance(brdf, (GGX, AnisotropicGGX)) else getattr(brdf, "_owner", None)


def detail_correction_fused(detail: ResidualDetail, brdf: BRDF, samples: int, n: torch.Tensor, v: torch.Tensor,
                            t: Optional[torch.Tensor] = None, param: Optional[torch.Tensor] = None) -> torch.Tensor:
    """:func:`detail_correction` of pixels with normals, views (and tangents) ``(P, 3)`` by the fused CPU
    kernel (float64, no autograd; 0 where the view is below the surface)."""
    from ._residual_numba import detail_kernel, lattice_disc

    lobe = _glossy_lobe(brdf)
    if lobe is None:
        raise ValueError(f"residual samples need a GGX or AnisotropicGGX lobe, got {brdf!r}")
    f64 = np.float64
    nn_, vv = to_numpy(n, f64), to_numpy(v, f64)
    tt = nn_ if t is None else to_numpy(t, f64)
    ax, ay = _roughness(lobe, param, brdf, n[:1] if param is None else n)
    u1, u2 = _lattice(samples, torch.float64, "cpu")
    d1, d2 = lattice_disc(u1.numpy(), u2.numpy())
    out = np.zeros((nn_.shape[0], 3), dtype=f64)
    with balanced(nn_.shape[0]):  # dynamic chunks: a thread slowed by other load does not hold up the loop
        detail_kernel(nn_, vv, tt, t is not None, to_numpy(ax[:, 0], f64), to_numpy(ay[:, 0], f64),
                      np.asarray(rgb3(lobe.f0), dtype=f64), d1, d2, detail.atlas_numpy(),
                      np.asarray(detail.heights, dtype=np.int64), np.asarray(detail.row0, dtype=np.int64), out)
    return torch.from_numpy(out)
