"""IFD weight tables of BRDF view slices and prefiltered band tables of environment maps.

*BRDF side* (paper Eq. 13): for each tabulated view direction ``wo`` (elevation, azimuth for
anisotropic BRDFs) and material parameter, the cosine-weighted slice
:math:`g(\\omega) = \\rho(\\omega, \\omega_o)\\max(\\omega_z, 0)` is projected on the real SH by
Gauss–Legendre (in θ over the upper hemisphere, where ``g`` is smooth) × uniform (in φ, periodic)
quadrature, and converted to IFD weights :math:`\\lambda_l = M_l^{-1} c_l`. All in float64.

*Environment side* (paper Eq. 10–11): the map's SH coefficients :math:`e_l^m` give the prefiltered
band functions :math:`f_l(\\omega) = \\sqrt{4\\pi/(2l+1)}\\sum_m e_l^m y_l^m(\\omega)`, which are
tabulated on one lat-long grid per band with ``H_l = ceil(table_scale (l+1))`` rows (resolution
matched to the band's frequency), one row past each pole and one column of circular longitude
padding (evaluated from the expansion itself, so lookups are seamless), and packed vertically into
a single atlas so that all lookups of a pixel chunk are one ``grid_sample`` call. Exact derivatives
of ``f_l`` tabulated beside it make the lookups exact for quadratics (``interpolation="quadratic"``,
the default) or bicubics (``"cubic"``) instead of bilinear functions (``"linear"``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch

from .brdf import BRDF
from .directions import sh_to_ifd_weights
from .quadrature import hemisphere_directions, hemisphere_nodes
from .harmonics import sh_latitude_basis, sh_longitude_basis, sh_project_grid, sh_synthesize_grid

__all__ = [
    "brdf_sh_slices", "WeightTable", "build_weight_table", "BandAtlas", "build_band_atlas", "band_heights", "band_scale",
]


def band_scale(order: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """:math:`\\sqrt{4\\pi/(2l+1)}` for every flat index ``k = (l, m)``, shape ``(order**2,)``."""
    s = [math.sqrt(4 * math.pi / (2 * l + 1)) for l in range(order) for _ in range(2 * l + 1)]
    return torch.tensor(s, dtype=dtype, device=device)


def _hemisphere_quadrature(n_theta: int, order: int) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Directions (nt, np, 3), latitude matrix (nt, N^2) with weights, longitude matrix (np, 2N-1) with weights."""
    theta, wt, phi, wp = hemisphere_nodes(n_theta)
    lat = sh_latitude_basis(torch.cos(theta), torch.sin(theta), order) * wt[:, None]
    lon = sh_longitude_basis(phi, order) * wp
    dirs = hemisphere_directions(theta, phi)
    return dirs, lat, lon


def quadrature_size(brdf: BRDF, order: int, param: Optional[float] = None) -> int:
    """Gauss–Legendre nodes in θ used for a slice: ``36 / lobe width`` (at least 2N+16 and 48, at most 768).

    Measured on GGX α = 0.3 at order 12 (views up to 86°): 120 nodes give SH coefficients within
    4.5e-4 (relative to the largest) of a 480-node reference, 160 nodes within 6e-5; grazing views
    are the hardest.
    """
    width = max(float(brdf.lobe_width(param)), 1e-3)
    return int(min(768, max(2 * order + 16, 48, math.ceil(36.0 / width))))


def brdf_sh_slices(
    brdf: BRDF, order: int, views: torch.Tensor, param: Optional[float] = None, n_theta: Optional[int] = None
) -> torch.Tensor:
    """SH coefficients of cosine-weighted BRDF slices ``ρ(·, wo) max(cos, 0)`` for views ``(S, 3)``.

    Returns ``(S, channels, order**2)`` float64.
    """
    nt = quadrature_size(brdf, order, param) if n_theta is None else int(n_theta)
    dirs, lat, lon = _hemisphere_quadrature(nt, order)
    cos_i = dirs[..., 2]
    out = []
    per = max(1, int(2**22 // (dirs.shape[0] * dirs.shape[1] * brdf.channels)))
    p = None if param is None else torch.tensor(float(param), dtype=torch.float64)
    for s0 in range(0, views.shape[0], per):
        wo = views[s0 : s0 + per].to(torch.float64)[:, None, None, :]
        g = brdf.eval(dirs[None], wo, p) * cos_i[None, :, :, None]  # (S, nt, np, C)
        out.append(sh_project_grid(g.permute(0, 3, 1, 2), lat, lon, order))
    return torch.cat(out, 0)


@dataclass
class WeightTable:
    """IFD weights tabulated over view elevation [, azimuth] [, parameter].

    ``table`` has shape ``(C * order**2, P, A, V)`` (float64): C BRDF channels, ``P`` parameter
    samples (1 if none), ``A`` view azimuths over ``[0, π/2]`` (1 if isotropic), ``V`` view elevations
    over ``[0, theta_max]``; all nodes include their end points (``align_corners=True`` lookups).
    """

    table: torch.Tensor
    channels: int
    order: int
    theta_max: float
    param_values: Optional[torch.Tensor]
    param_log: bool
    _numpy: Optional[np.ndarray] = None  # the kernel's copy (see shading._weight_table_numpy)


def build_weight_table(
    brdf: BRDF,
    order: int,
    view_samples: int = 64,
    azimuth_samples: int = 16,
    param_values: Optional[Sequence[float]] = None,
    n_theta: Optional[int] = None,
) -> WeightTable:
    """Tabulate the IFD weights of a BRDF (float64). See :class:`WeightTable` for the layout."""
    nv = int(view_samples)
    theta_max = math.pi / 2 * (1 - 1 / (2 * nv))  # last node half a cell before grazing
    th = torch.linspace(0, theta_max, nv, dtype=torch.float64)
    na = 1 if brdf.isotropic else int(azimuth_samples)
    ph = torch.zeros(1, dtype=torch.float64) if na == 1 else torch.linspace(0, math.pi / 2, na, dtype=torch.float64)
    views = torch.stack(
        [
            torch.sin(th)[None] * torch.cos(ph)[:, None],
            torch.sin(th)[None] * torch.sin(ph)[:, None],
            torch.cos(th)[None].expand(na, nv),
        ],
        -1,
    ).reshape(-1, 3)
    params = [None] if param_values is None else [float(p) for p in param_values]
    blocks = []
    for p in params:
        c = brdf_sh_slices(brdf, order, views, p, n_theta)  # (A*V, C, N^2)
        lam = sh_to_ifd_weights(c, order)
        blocks.append(lam.reshape(na, nv, brdf.channels, order * order))
    tab = torch.stack(blocks, 0)  # (P, A, V, C, s)
    tab = tab.permute(3, 4, 0, 1, 2).reshape(brdf.channels * order * order, len(params), na, nv).contiguous()
    pv = None if param_values is None else torch.tensor(params, dtype=torch.float64)
    return WeightTable(tab, brdf.channels, order, theta_max, pv, brdf.param_log)


@dataclass
class BandAtlas:
    """Prefiltered band tables packed in one ``(3, Ha, Wa)`` image.

    Band ``l`` occupies rows ``row0[l] .. row0[l] + H_l + 1`` and columns ``0 .. W_l + 1`` (``W_l = 2H_l``);
    its texel ``(a, b)`` holds ``f_l`` at ``θ = π (a - 0.5)/H_l``, ``φ = 2π (b - 0.5)/W_l``.

    ``derivatives`` (None for ``interpolation="linear"``), shape ``(D, 3, Ha, Wa)`` (derivative, RGB),
    in texel units (``∂/∂a``, ``∂/∂b``):

    * ``"quadratic"``: ``D = 2``, ``½∂²f/∂a²`` and ``½∂²f/∂b²`` at the centre of the cell whose
      first corner is texel ``(a, b)``;
    * ``"cubic"``: ``D = 3``, ``∂f/∂a``, ``∂f/∂b`` and ``∂²f/∂a∂b`` at texel ``(a, b)``.
    """

    atlas: torch.Tensor
    heights: List[int]
    row0: List[int]
    interpolation: str = "linear"
    derivatives: Optional[torch.Tensor] = None


#: Interpolations of the band tables (see :func:`build_band_atlas`) and the default ``table_scale`` of each.
INTERPOLATIONS = ("quadratic", "linear", "cubic")
DEFAULT_TABLE_SCALE = {"quadratic": 16.0, "linear": 16.0, "cubic": 8.0}


def band_heights(order: int, table_scale: float) -> List[int]:
    """Rows ``H_l = max(4, ceil(table_scale (l+1)))`` of each band's table (resolution ∝ the band's frequency)."""
    return [max(4, int(math.ceil(table_scale * (l + 1)))) for l in range(order)]


def _latitude_derivatives(theta: torch.Tensor, order: int, count: int) -> List[torch.Tensor]:
    """The latitude factors of :func:`~.harmonics.sh_latitude_basis` and their first ``count``
    derivatives in θ (forward-mode AD: exact, rows past the poles included)."""
    def lat(t):
        return sh_latitude_basis(torch.cos(t), torch.sin(t), order)

    def d1(t):
        return torch.func.jvp(lat, (t,), (torch.ones_like(t),))[1]

    funcs = [lat, d1, lambda t: torch.func.jvp(d1, (t,), (torch.ones_like(t),))[1]]
    return [f(theta) for f in funcs[: count + 1]]


def _longitude_derivatives(phi: torch.Tensor, order: int, count: int) -> List[torch.Tensor]:
    """The longitude factors ``T_m(φ)`` and their first ``count`` derivatives in φ (closed form)."""
    m = torch.arange(-(order - 1), order, dtype=phi.dtype, device=phi.device)
    k, kp = m.abs(), m.abs() * phi[:, None]
    t = sh_longitude_basis(phi, order)
    d1 = torch.where(m < 0, k * torch.cos(kp), -k * torch.sin(kp))  # sin(kφ)' = k cos, cos(kφ)' = -k sin
    return [t, d1, -(m * m) * t][: count + 1]


def build_band_atlas(env_sh: torch.Tensor, order: int, table_scale: Optional[float] = 16.0,
                     interpolation: str = "linear") -> BandAtlas:
    """Tabulate the prefiltered band functions ``f_l`` of SH coefficients ``(3, >= order**2)``.

    ``interpolation`` says what else is tabulated for the lookups (:class:`BandAtlas`): ``"linear"``,
    nothing (bilinear lookups, error ``O(h²)`` in the texel size ``h``); ``"quadratic"``, the halved
    second derivatives at the cell centres, which the lookup subtracts times ``t(1-t)`` along each
    axis (exact for quadratics, error ``O(h³)`` at the cost of one more read per lookup); ``"cubic"``,
    the slopes at the texels for bicubic Hermite lookups (exact for bicubics, ``O(h⁴)``, four times
    the reads). All derivatives are exact (from the SH expansion). ``table_scale`` None: the default
    of the interpolation (:data:`DEFAULT_TABLE_SCALE`).
    """
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    heights = band_heights(order, DEFAULT_TABLE_SCALE[interpolation] if table_scale is None else table_scale)
    wa = 2 * max(heights) + 2
    blocks, derivs, row0, r = [], [], [], 0
    scale = band_scale(order, env_sh.dtype, env_sh.device)
    dev = env_sh.device
    for l, h in enumerate(heights):
        w, n = 2 * h, l + 1
        coeffs = torch.zeros(env_sh.shape[0], n * n, dtype=env_sh.dtype, device=dev)
        sl = slice(l * l, n * n)
        coeffs = torch.cat([coeffs[:, : l * l], env_sh[:, sl] * scale[sl]], 1)

        def synth(lat, lon, rows, cols):  # (3, rows, cols) zero-padded to (3, h + 2, wa)
            g = sh_synthesize_grid(coeffs, lat.to(dev), lon.to(dev), n)
            return torch.nn.functional.pad(g, (0, wa - cols, 0, h + 2 - rows))

        texel = torch.arange(h + 2, dtype=torch.float64), torch.arange(w + 2, dtype=torch.float64)
        theta, phi = math.pi * (texel[0] - 0.5) / h, 2 * math.pi * (texel[1] - 0.5) / w
        blocks.append(synth(sh_latitude_basis(torch.cos(theta), torch.sin(theta), n), sh_longitude_basis(phi, n),
                            h + 2, w + 2))
        step = math.pi / h  # texel size in θ and in φ (W_l = 2 H_l)
        if interpolation == "quadratic":
            tc, pc = math.pi * texel[0][:-1] / h, 2 * math.pi * texel[1][:-1] / w  # cell centres
            (lat, _, lat2), (lon, _, lon2) = _latitude_derivatives(tc, n, 2), _longitude_derivatives(pc, n, 2)
            half = 0.5 * step * step
            derivs.append(torch.stack([synth(lat2 * half, lon, h + 1, w + 1), synth(lat, lon2 * half, h + 1, w + 1)]))
        elif interpolation == "cubic":
            (lat, lat1), (lon, lon1) = _latitude_derivatives(theta, n, 1), _longitude_derivatives(phi, n, 1)
            derivs.append(torch.stack([synth(a * sa, b * sb, h + 2, w + 2)
                                       for a, b, sa, sb in ((lat1, lon, step, 1), (lat, lon1, 1, step),
                                                            (lat1, lon1, step, step))]))
        row0.append(r)
        r += h + 2
    return BandAtlas(torch.cat(blocks, 1), heights, row0, interpolation, torch.cat(derivs, 2) if derivs else None)
