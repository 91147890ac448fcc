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

What makes it cheap: the pyramid is octahedral (:func:`octahedral_coords`: a direction becomes a
texel by an L1 normalisation and a fold, no ``atan2``), and the samples of a lobe, which in the
local frame depend only on the view (and the roughness), are tabulated once (:func:`sample_table`)
with their level offsets, so that a pixel blends two table rows (isotropic, constant roughness)
and then costs per sample a rotation into its frame, the octahedral map, a level from the table
(the texel's solid angle ``|d|_1^3`` by a quadratic in ``|d|_1``, no ``log2``) and two bilinear
lookups.

References
----------
E. Heitz, "Sampling the GGX Distribution of Visible Normals", JCGT 7(4), 2018.
J. Křivánek, M. Colbert, "Real-time Shading with Filtered Importance Sampling", CGF 27(4), 2008.
E. Praun, H. Hoppe, "Spherical Parametrization and Remeshing", SIGGRAPH 2003 (the octahedral map).
Z. Cigolle et al., "A Survey of Efficient Representations for Independent Unit Vectors", JCGT 3(2), 2014.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from .._backends import balanced, is_compiling, to_numpy
from .._state import DropsCachesOnPickle, cache_field
from .brdf import BRDF, GGX, AnisotropicGGX, SumBRDF, rgb3
from .envmap import downsample_envmap, envmap_solid_angles, sh_synthesize

__all__ = ["ResidualDetail", "residual_detail", "detail_correction", "detail_correction_fused", "fused_dtype",
           "supports_detail", "auto_residual_samples", "AUTO_RESIDUAL_SAMPLES", "octahedral_coords",
           "octahedral_directions", "octahedral_lookup", "sample_table"]

#: Directions per pixel that ``SphericalIFD(residual_samples="auto")`` takes, by the type of the sampled
#: lobe: ``(count, alpha)``, the count for lobes at least as wide as ``alpha`` (GGX ``alpha``; the
#: smaller of anisotropic GGX's two), scaled by ``alpha / lobe alpha`` up to twice for sharper ones
#: (:func:`auto_residual_samples`). Measured (order 12, 256 lights, the five shipped maps and four
#: others, ``docs/measurements.rst``): GGX 0.3 with 128 directions (96 with the earlier lat-long
#: pyramid; 96 on the octahedral one err more on detailed maps, forest and warehouse), anisotropic GGX
#: (0.2, 0.5) with 128, whose lobe is stretched along one axis so that the same lattice covers it
#: more sparsely.
AUTO_RESIDUAL_SAMPLES = {"GGX": (128, 0.3), "AnisotropicGGX": (128, 0.2)}

@dataclass
class ResidualDetail(DropsCachesOnPickle):
    """Octahedral mip pyramid of the detail map ``H = R - R_N`` packed in one atlas (float64).

    Direction ``d`` maps to the square ``[-1, 1]^2`` by :func:`octahedral_coords` (a few multiplies
    and one division, no ``atan2``), so a lookup costs what a planar bilinear lookup costs.

    Attributes
    ----------
    atlas : Tensor, shape (3, Ha, R_0 + 2)
        Level ``k`` (``R_k = R_0 / 2**k`` texels square) at rows ``row0[k]:row0[k] + R_k + 2`` and
        columns ``0:R_k + 2``: the level with one texel of border on each side, copied from across
        the square's edges as the octahedral map folds them, so that bilinear lookups need no test.
    sizes, row0 : list of int
        Texels per side of each level and its first atlas row (the top border row).
    """

    atlas: torch.Tensor
    sizes: List[int]
    row0: List[int]
    _numpy: Optional[dict] = cache_field()  # channels-last copies for the kernel, by dtype

    def atlas_numpy(self, dtype=np.float64) -> np.ndarray:
        """``(Ha, Wa, 3)`` in ``dtype`` (the kernel's layout; cached per dtype)."""
        key = np.dtype(dtype).str
        if self._numpy is None:
            self._numpy = {}
        if key not in self._numpy:
            self._numpy[key] = to_numpy(self.atlas.detach().permute(1, 2, 0), dtype)
        return self._numpy[key]


def octahedral_coords(d: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Octahedral map of directions ``d`` ``(..., 3)`` (any length) to the square: ``(u, v)`` in ``[-1, 1]``.

    ``d / |d|_1`` on the octahedron, projected on ``z = 0``; the lower half folded over the diagonals
    (Praun & Hoppe 2003; Cigolle et al. 2014). Texel solid angle at ``d`` (unit):
    ``dω = |d|_1^3 du dv``.
    """
    inv = 1.0 / d.abs().sum(-1)
    u, v = d[..., 0] * inv, d[..., 1] * inv
    lower = d[..., 2] < 0
    fu = (1 - v.abs()) * torch.where(u < 0, -1.0, 1.0).to(d.dtype)
    fv = (1 - u.abs()) * torch.where(v < 0, -1.0, 1.0).to(d.dtype)
    return torch.where(lower, fu, u), torch.where(lower, fv, v)


def octahedral_directions(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Unit directions ``(..., 3)`` of square points ``(u, v)``: the inverse of :func:`octahedral_coords`."""
    z = 1 - u.abs() - v.abs()
    lower = z < 0
    x = torch.where(lower, (1 - v.abs()) * torch.where(u < 0, -1.0, 1.0).to(u.dtype), u)
    y = torch.where(lower, (1 - u.abs()) * torch.where(v < 0, -1.0, 1.0).to(u.dtype), v)
    d = torch.stack([x, y, z], -1)
    return d / d.norm(dim=-1, keepdim=True)


def _pad_octahedral(level: torch.Tensor) -> torch.Tensor:
    """``(3, R, R)`` -> ``(3, R + 2, R + 2)``: across each edge of the square the map continues mirrored
    (the texel beyond ``(i, 0)`` is ``(R - 1 - i, 0)``), and beyond each corner is the opposite corner."""
    rows = torch.cat([level[:, :1].flip(2), level, level[:, -1:].flip(2)], 1)  # (3, R + 2, R)
    return torch.cat([rows[:, :, :1].flip(1), rows, rows[:, :, -1:].flip(1)], 2)


def residual_detail(residual: torch.Tensor, sh: torch.Tensor, min_size: int = 4) -> ResidualDetail:
    """The :class:`ResidualDetail` of a residual map ``(3, H, 2H)`` and its SH coefficients ``(3, N**2)``.

    Level 0 has ``R_0`` = the power of two ``>= H`` texels per side, each the solid-angle weighted
    mean of 2 x 2 bilinear samples of the lat-long detail (a level of ``2 R_0`` texels, finer than
    the map at the equator, changed no result on nine maps at the default sample counts: no sample
    was sharp enough to read it, and it took 4x the memory); coarser levels are solid-angle weighted
    2 x 2 means, down to ``min_size``. Differentiable in both.
    """
    h = residual.shape[1]
    detail = residual.to(sh.dtype) - sh_synthesize(sh, h)
    size = 1 << max(int(math.ceil(math.log2(h))), 2)
    fine = 2 * size
    c = (torch.arange(fine, dtype=sh.dtype, device=sh.device) + 0.5) * (2.0 / fine) - 1
    uu, vv = torch.meshgrid(c, c, indexing="xy")  # u along columns, v along rows
    dirs = octahedral_directions(uu, vv)
    wsum = dirs.abs().sum(-1) ** 3  # texel solid angle (dω = |d|_1^3 du dv), up to a common factor
    level = _sample_latlong(detail, dirs)  # (3, fine, fine)
    levels = []
    while not levels or (levels[-1].shape[1] >= 2 * min_size and levels[-1].shape[1] % 2 == 0):
        # a 2x2 box: a [1, 3, 3, 1] tent between levels was worse (forest, GGX 0.3: rims 1.5% -> 2.0%)
        acc = F.avg_pool2d((level * wsum)[None], 2)[0]
        wsum = F.avg_pool2d(wsum[None, None], 2)[0, 0]
        level = acc / wsum
        levels.append(level)
    width = size + 2
    rows, sizes, row0, r = [], [], [], 0
    for lev in levels:
        padded = _pad_octahedral(lev)
        rows.append(F.pad(padded, (0, width - padded.shape[2])))
        sizes.append(lev.shape[1])
        row0.append(r)
        r += padded.shape[1]
    return ResidualDetail(torch.cat(rows, 1), sizes, row0)


def _sample_latlong(image: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Bilinear lookups ``(3, ...)`` of a lat-long map ``(3, H, 2H)`` at unit directions ``(..., 3)``
    (wrapped in longitude, clamped at the poles)."""
    h = image.shape[1]
    theta = torch.atan2(torch.hypot(dirs[..., 0], dirs[..., 1]), dirs[..., 2])
    phi = torch.remainder(torch.atan2(dirs[..., 1], dirs[..., 0]), 2 * math.pi)
    padded = torch.cat([image[:, :, -1:], image, image[:, :, :1]], 2)  # (3, H, 2H + 2)
    row = theta / math.pi * h - 0.5
    col = phi / (2 * math.pi) * (2 * h) + 0.5
    grid = torch.stack([col * (2 / (2 * h + 1)) - 1, row * (2 / (h - 1)) - 1 if h > 1 else row * 0], -1)
    out = F.grid_sample(padded[None], grid.reshape(1, 1, -1, 2), mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out.reshape(3, *dirs.shape[:-1])


def supports_detail(brdf: BRDF) -> bool:
    """True when ``brdf`` is a GGX, an anisotropic GGX, or a sum with one GGX-type lobe (the sampled one)."""
    return _glossy_lobe(brdf) is not None


def auto_residual_samples(brdf: BRDF) -> int:
    """The ``residual_samples`` that ``"auto"`` gives ``brdf`` when the correction applies: from
    :data:`AUTO_RESIDUAL_SAMPLES` and the width of its GGX-type lobe (0 without one, see
    :func:`supports_detail`).

    >>> from torch_ifd.sphere import GGX, AnisotropicGGX, Lambert
    >>> auto_residual_samples(GGX(0.3)), auto_residual_samples(GGX(0.15)), auto_residual_samples(GGX(0.6))
    (128, 256, 128)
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


def fibonacci_lattice(samples: int, dtype, device) -> Tuple[torch.Tensor, torch.Tensor]:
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


#: nodes of the sample tables (:func:`sample_table`): view elevations in ``[0, π/2]``, view azimuths
#: in ``[0, π/2]`` (anisotropic lobes; fewer with a per-pixel roughness, which multiplies the table by
#: ``TABLE_PARAMS``) and values of a per-pixel roughness over its table range. Measured against samples
#: drawn at each pixel's exact view (courtyard, 300 random views): GGX 0.3 0.23% of the correction
#: with 64 elevations; anisotropic GGX (0.2, 0.5) 2.0% with 9 azimuths, 0.60% with 17, 0.23% with 33.
TABLE_ELEVATIONS, TABLE_AZIMUTHS, TABLE_PARAM_AZIMUTHS, TABLE_PARAMS = 64, 33, 9, 16
#: ``1.5 log2(x) ≈ t (c1 + c2 t)``, ``t = x - 1``, on ``[1, √3]`` (error 0.0075): the octahedral
#: texel's solid angle ``|d|_1^3`` in mip levels without a ``log2`` per sample
LOG2_FIT = (2.0818227301961057, -0.639463798092078)
#: fields of a sample table entry: local direction (3), its level offset, its weights (3 channels)
FIELDS = 7


def _param_nodes(lobe: BRDF, param_range: Tuple[float, float], count: int) -> List[float]:
    lo, hi = float(param_range[0]), float(param_range[1])
    u = np.linspace(0.0, 1.0, count)
    vals = lo * (hi / lo) ** u if lobe.param_log else lo + (hi - lo) * u
    vals[0], vals[-1] = lo, hi
    return vals.tolist()


def _alphas(lobe: BRDF, value: Optional[float]) -> Tuple[float, float]:
    if isinstance(lobe, GGX):
        a = lobe.alpha if value is None else value
        return float(a), float(a)
    return float(lobe.alpha_u), float(lobe.alpha_v if value is None else value)


@functools.lru_cache(maxsize=16)
def _cached_table(kind: str, f0: Tuple[float, ...], alphas: Tuple[Tuple[float, float], ...], samples: int) -> torch.Tensor:
    aniso = kind == "aniso"
    lobe = AnisotropicGGX(alphas[0][0], alphas[0][1], f0) if aniso else GGX(alphas[0][0], f0)
    na = (TABLE_AZIMUTHS if len(alphas) == 1 else TABLE_PARAM_AZIMUTHS) if aniso else 1
    th = torch.linspace(1e-6, math.pi / 2 - 1e-6, TABLE_ELEVATIONS, dtype=torch.float64)
    az = torch.linspace(1e-6, math.pi / 2 - 1e-6, na, dtype=torch.float64) if aniso else torch.zeros(1, dtype=torch.float64)
    st, ct = th.sin()[None, :], th.cos()[None, :]
    wo = torch.stack([st * az.cos()[:, None], st * az.sin()[:, None], ct.expand(na, -1)], -1).reshape(-1, 1, 3)
    u1, u2 = fibonacci_lattice(samples, torch.float64, "cpu")
    out = []
    for ax, ay in alphas:
        a_x = torch.full((wo.shape[0], 1), ax, dtype=torch.float64)
        a_y = torch.full((wo.shape[0], 1), ay, dtype=torch.float64)
        wi, lod, weight = exact_samples(lobe, wo, a_x, a_y, u1[None], u2[None], samples)
        out.append(torch.cat([wi, lod[..., None], weight.expand(*weight.shape[:2], 3)], -1))
    return torch.stack(out).reshape(len(alphas), na, TABLE_ELEVATIONS, samples, FIELDS).contiguous()


def sample_table(brdf: BRDF, samples: int, with_param: bool = False,
                 param_range: Optional[Tuple[float, float]] = None, param_count: Optional[int] = None) -> torch.Tensor:
    """The detail samples of the BRDF's GGX-type lobe, tabulated over the local view:
    ``(NP, NA, NV, S, 7)`` float64.

    Entry ``[ip, ia, iv, s]`` is sample ``s`` for the view at elevation node ``iv``
    (:data:`TABLE_ELEVATIONS` in ``[0, π/2]``), azimuth node ``ia`` (:data:`TABLE_AZIMUTHS` in
    ``[0, π/2]``, anisotropic lobes, :data:`TABLE_PARAM_AZIMUTHS` with ``with_param``; else 1) and
    roughness node ``ip`` (``with_param``: ``param_count`` nodes, default :data:`TABLE_PARAMS`, over
    ``param_range``, geometric for ``param_log``; shading passes the count of the IFD weight table,
    so that both have the same nodes; else 1): the local direction
    ``ω_i`` (3), the mip level offset ``-½ log2(4 S p(ω_i))`` and the weights ``F G_2 / G_1(ω_o) / S``
    per channel (3; 0 below the horizon). Shading interpolates the entries (multilinearly in the node
    coordinates), so that a pixel's samples cost a rotation and a lookup each, without the BRDF.
    """
    lobe = _glossy_lobe(brdf)
    if lobe is None:
        raise ValueError(f"residual samples need a GGX or AnisotropicGGX lobe, got {brdf!r}")
    values = _param_nodes(lobe, param_range or lobe.param_range, param_count or TABLE_PARAMS) if with_param else [None]
    alphas = tuple(_alphas(lobe, a) for a in values)
    kind = "aniso" if isinstance(lobe, AnisotropicGGX) else "ggx"
    # dynamo does not look into functools' cache (it warns and traces the function): call it directly
    table = _cached_table.__wrapped__ if is_compiling() else _cached_table
    return table(kind, tuple(float(c) for c in rgb3(lobe.f0)), alphas, int(samples))


def exact_samples(lobe: BRDF, w: torch.Tensor, ax, ay, u1, u2, samples: int):
    """Directions ``(P, S, 3)``, level offsets ``(P, S)`` and weights ``(P, S, C)`` of local views ``(P, 1, 3)``."""
    h = _sample_vndf(w, ax, ay, u1, u2)  # (P, S, 3)
    wh = (w * h).sum(-1)
    wi = 2 * wh[..., None] * h - w
    # rho cos / pdf = F G2 / G1(wo) for visible-normal sampling; 0 below the horizon
    val = lobe.eval(wi, w.expand_as(wi), ax if isinstance(lobe, GGX) else ay)  # the roughness of each view
    lam = lambda v: 0.5 * (torch.sqrt(1 + ((ax * v[..., 0]) ** 2 + (ay * v[..., 1]) ** 2) / v[..., 2].clamp_min(1e-12) ** 2) - 1)  # noqa: E731
    hz = h[..., 2].clamp_min(1e-12)
    tt = (h[..., 0] / ax) ** 2 + (h[..., 1] / ay) ** 2 + hz * hz
    pdf = 1.0 / (math.pi * ax * ay * tt * tt) / (4 * w[..., 2].clamp_min(1e-12) * (1 + lam(w)))
    weight = val * (wi[..., 2].clamp_min(0) / pdf.clamp_min(1e-30))[..., None] / samples
    weight = torch.where((wi[..., 2] > 0)[..., None], weight, torch.zeros((), dtype=w.dtype))
    # level: the sample's share 1/(S pdf) of the sphere over a level-0 texel 4 |d|_1^3 / R0^2 (see lookup)
    lod = -0.5 * torch.log2(4 * samples * pdf.clamp_min(1e-30))
    return wi, lod, weight


def _table_corners(table: torch.Tensor, wo: torch.Tensor, pc: Optional[torch.Tensor]):
    """Entries ``(P, S, 7)`` of ``table`` interpolated at local views ``wo`` ``(P, 3)`` (first quadrant)
    and parameter node coordinates ``pc`` ``(P,)``."""
    NP, NA, NV = table.shape[:3]
    th = torch.atan2(torch.hypot(wo[:, 0], wo[:, 1]), wo[:, 2])
    coords = [(th - 1e-6) * ((NV - 1) / (math.pi / 2 - 2e-6))]
    sizes = [NV]
    if NA > 1:
        coords.insert(0, (torch.atan2(wo[:, 1], wo[:, 0]) - 1e-6) * ((NA - 1) / (math.pi / 2 - 2e-6)))
        sizes.insert(0, NA)
    if NP > 1:
        coords.insert(0, pc)
        sizes.insert(0, NP)
    flat = table.reshape(-1, *table.shape[3:])
    base = torch.zeros(wo.shape[0], dtype=torch.long, device=wo.device)
    terms = [(base, torch.ones_like(wo[:, 0]))]
    stride = [1]
    for sz in reversed(sizes[1:]):
        stride.insert(0, stride[0] * sz)
    for c, sz, st in zip(coords, sizes, stride):
        c = c.clamp(0, sz - 1)
        i0 = c.detach().floor().clamp(max=sz - 2).long()
        f = c - i0
        terms = [(b + i0 * st, w * (1 - f)) for b, w in terms] + [(b + (i0 + 1) * st, w * f) for b, w in terms]
    out = None
    for idx, w in terms:
        t = flat[idx] * w[:, None, None]
        out = t if out is None else out + t
    return out


def octahedral_lookup(detail: ResidualDetail, d: torch.Tensor, lod: torch.Tensor) -> torch.Tensor:
    """Trilinear lookups ``(3, ...)`` of the pyramid at directions ``d`` ``(..., 3)`` (any length) and
    levels ``lod`` ``(...)`` (clamped to the pyramid), as the fused kernel computes them."""
    u, v = octahedral_coords(d)
    L = len(detail.sizes)
    lod = lod.clamp(0, L - 1)
    k0 = lod.detach().floor().clamp(max=L - 1)
    k1 = (k0 + 1).clamp(max=L - 1)
    frac = lod - k0
    sizes = torch.tensor(detail.sizes, dtype=d.dtype, device=d.device)
    row0 = torch.tensor(detail.row0, dtype=torch.long, device=d.device)
    wa = detail.atlas.shape[2]
    plane = detail.atlas.to(d.dtype).reshape(3, -1)
    vals = []
    for k in (k0.long(), k1.long()):
        rk = sizes[k]
        x, y = (u + 1) * 0.5 * rk + 0.5, (v + 1) * 0.5 * rk + 0.5  # texel i of the level: centre i + 1 in the padded level
        c0 = torch.minimum(x.detach().floor(), rk).long()
        r0 = torch.minimum(y.detach().floor(), rk).long()
        fc, fr = x - c0, y - r0
        idx = (row0[k] + r0) * wa + c0
        g = lambda off: plane.index_select(1, (idx + off).reshape(-1)).reshape(3, *idx.shape)  # noqa: E731
        top = g(0) + fc * (g(1) - g(0))
        bottom = g(wa) + fc * (g(wa + 1) - g(wa))
        vals.append(top + fr * (bottom - top))
    return vals[0] + frac * (vals[1] - vals[0])


def level_offset(d: torch.Tensor) -> torch.Tensor:
    """``1.5 log2 |d|_1`` of unit directions (:data:`LOG2_FIT`)."""
    t = d.abs().sum(-1) - 1
    return t * (LOG2_FIT[0] + LOG2_FIT[1] * t)


def detail_correction(detail: ResidualDetail, brdf: BRDF, samples: int, n: torch.Tensor, x: torch.Tensor,
                      y: torch.Tensor, wo: torch.Tensor, param: Optional[torch.Tensor] = None, *,
                      param_range: Optional[Tuple[float, float]] = None, param_count: Optional[int] = None) -> torch.Tensor:
    """Estimate of ``∫ H ρ cos dω`` ``(P, 3)`` for pixels with frames ``n, x, y`` and local views ``wo`` ``(P, 3)``.

    ``samples`` directions per pixel from the visible normals of the BRDF's GGX lobe
    (:func:`supports_detail`), read from the :func:`sample_table` at the pixel's view (and
    ``param`` ``(P,)``, the per-pixel parameter, tabulated at ``param_count`` nodes over ``param_range``,
    as in :func:`sample_table`),
    rotated into its frame and looked up in the octahedral pyramid at the level of the sample's
    solid angle. Differentiable in the detail atlas and in ``param``.
    """
    lobe = _glossy_lobe(brdf)
    if lobe is None:
        raise ValueError(f"residual samples need a GGX or AnisotropicGGX lobe, got {brdf!r}")
    owns = param is not None and lobe is _param_owner(brdf)
    table = sample_table(brdf, samples, owns, param_range, param_count).to(device=n.device, dtype=n.dtype)
    # the table covers views in the first quadrant: flip the frame's axes (isotropic: rotate it to the view)
    if table.shape[1] == 1:
        s = torch.hypot(wo[:, 0], wo[:, 1])
        flat = s < 1e-12
        c = torch.where(flat, torch.ones_like(s), wo[:, 0] / s.clamp_min(1e-30))[:, None]
        sn = torch.where(flat, torch.zeros_like(s), wo[:, 1] / s.clamp_min(1e-30))[:, None]
        x, y = c * x + sn * y, c * y - sn * x
        wo = torch.stack([s, torch.zeros_like(s), wo[:, 2]], -1)
    else:
        sx, sy = torch.where(wo[:, :1] < 0, -1.0, 1.0).to(n.dtype), torch.where(wo[:, 1:2] < 0, -1.0, 1.0).to(n.dtype)
        x, y, wo = x * sx, y * sy, wo * torch.cat([sx, sy, torch.ones_like(sx)], 1)
    pc = None
    if owns:
        lo, hi = param_range or lobe.param_range
        pc = (torch.log(param / lo) / math.log(hi / lo) if lobe.param_log else (param - lo) / (hi - lo)) * (table.shape[0] - 1)
    e = _table_corners(table, wo, pc)  # (P, S, 7)
    world = e[..., :1] * x[:, None] + e[..., 1:2] * y[:, None] + e[..., 2:3] * n[:, None]
    lod = e[..., 3] + math.log2(detail.sizes[0]) - level_offset(world)
    hv = octahedral_lookup(detail, world, lod)  # (3, P, S)
    return (hv * e[..., 4:].permute(2, 0, 1)).sum(-1).transpose(0, 1)


def _param_owner(brdf: BRDF) -> Optional[BRDF]:
    return brdf if isinstance(brdf, (GGX, AnisotropicGGX)) else getattr(brdf, "_owner", None)


def fused_dtype(n: torch.Tensor) -> type:
    """The numpy dtype the fused CPU kernels compute in for pixels ``n``: float32 for float32
    pixels (half the memory traffic, twice the SIMD lanes), else float64."""
    return np.float32 if n.dtype == torch.float32 else np.float64


def detail_correction_fused(detail: ResidualDetail, brdf: BRDF, samples: int, n: torch.Tensor, v: torch.Tensor,
                            t: Optional[torch.Tensor] = None, param: Optional[torch.Tensor] = None, *,
                            param_range: Optional[Tuple[float, float]] = None, param_count: Optional[int] = None) -> torch.Tensor:
    """:func:`detail_correction` of pixels with normals, views (and tangents) ``(P, 3)`` by the fused CPU
    kernel (in :func:`fused_dtype`, no autograd; 0 where the view is below the surface)."""
    from ._residual_numba import PIXEL_BLOCK, detail_kernel

    lobe = _glossy_lobe(brdf)
    if lobe is None:
        raise ValueError(f"residual samples need a GGX or AnisotropicGGX lobe, got {brdf!r}")
    r = detail.sizes[0]
    if any(sz != r >> k or r0 != 2 * (r - sz + k) for k, (sz, r0) in enumerate(zip(detail.sizes, detail.row0))):
        raise ValueError(f"detail: the fused kernel needs the pyramid of residual_detail (level k of "
                         f"sizes[0] >> k texels, packed in order), got sizes {detail.sizes}, row0 {detail.row0}")
    f = fused_dtype(n)
    owns = param is not None and lobe is _param_owner(brdf)
    # the kernel's layout (NP, NA, NV, 7, S): the sample axis last, read with unit stride
    table = to_numpy(sample_table(brdf, samples, owns, param_range, param_count).transpose(3, 4), f)
    nn_, vv = to_numpy(n, f), to_numpy(v, f)
    tt = nn_ if t is None else to_numpy(t, f)
    pc = np.zeros(1, dtype=f)
    if owns:
        lo, hi = param_range or lobe.param_range
        p = to_numpy(param, np.float64)
        pc = ((np.log(p / lo) / math.log(hi / lo) if lobe.param_log else (p - lo) / (hi - lo))
              * (table.shape[0] - 1)).astype(f)
    out = np.zeros((nn_.shape[0], 3), dtype=f)
    with balanced(-(-nn_.shape[0] // PIXEL_BLOCK)):  # dynamic chunks: a thread slowed by other load does not hold up the loop
        detail_kernel(nn_, vv, tt, t is not None, pc, table, math.log2(detail.sizes[0]), LOG2_FIT[0], LOG2_FIT[1],
                      detail.atlas_numpy(f), np.asarray(detail.sizes, dtype=np.int64),
                      np.asarray(detail.row0, dtype=np.int64), out)
    return torch.from_numpy(out)
