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
import os
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from .._backends import to_numpy
from .._state import DropsCachesOnPickle, cache_field
from .brdf import BRDF
from .directions import sh_to_ifd_weights
from .quadrature import hemisphere_directions, hemisphere_nodes, lobe_phi_nodes, lobe_theta_nodes
from .harmonics import sh_azimuthal
from .harmonics import sh_latitude_basis, sh_longitude_basis, sh_project_grid, sh_synthesize_grid

__all__ = [
    "brdf_sh_slices",
    "quadrature_size",
    "lobe_quadrature_size",
    "WeightTable",
    "build_weight_table",
    "cached_weight_table",
    "WEIGHT_TABLE_VERSION",
    "BandAtlas",
    "build_band_atlas",
    "band_scale",
    "band_heights",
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
    """Gauss–Legendre nodes in θ of the ``"uniform"`` rule: ``36 / lobe width`` (at least 2N+16 and 48, at most 768).

    Measured on GGX α = 0.3 at order 12 (views up to 86°): 120 nodes give SH coefficients within
    4.5e-4 (relative to the largest) of a 480-node reference, 160 nodes within 6e-5; grazing views
    are the hardest.
    """
    width = max(float(brdf.lobe_width(param)), 1e-3)
    return int(min(768, max(2 * order + 16, 48, math.ceil(36.0 / width))))


def lobe_quadrature_size(order: int) -> Tuple[int, int]:
    """Nodes ``(θ, φ)`` per view of the ``"lobe"`` rule: ``(max(64, 4N + 16), 3/2 of that)``, whatever the lobe width.

    Measured on GGX at order 12 against the ``"uniform"`` rule with four times its nodes, over 64
    views up to 89.3°: for α = 0.1, 0.25 and 0.6 the SH coefficients agree to 1e-13 (relative to the
    largest) up to 80° and the error stays below the ``"uniform"`` rule's own at every view.
    """
    nt = max(64, 4 * int(order) + 16)
    return nt, (3 * nt) // 2


#: views whose cosine is below this get the same φ grading as this cosine (the lobe stops shrinking
#: in azimuth once the horizon cuts it)
_GRAZING_COS = 0.1


def _lobe_grid(views: torch.Tensor, widths: torch.Tensor, order: int, n_theta: int, n_phi: int, mirror: bool):
    """Per-view graded grids: directions (S, nt, np, 3), latitude (S, nt, N^2), longitude (S, np, 2N-1) matrices.

    The grid's θ nodes cluster around the mirror direction's polar angle (= the view's), its φ nodes
    around the mirror azimuth. A microfacet lobe of width α around the mirror direction spans about
    ``α`` in θ and ``α cos θ_o / sin θ_o`` in φ (an out-of-plane tilt of the half vector moves the
    reflected direction by ``2 cos θ_d`` times the tilt, and ``θ_d = θ_o`` at the peak).

    ``mirror``: the slices are even in φ (views in the x-z plane, isotropic BRDF). The φ nodes are
    symmetric about the mirror azimuth π, so only those in ``(0, π)`` are kept, with twice the weight,
    and the ``sin(mφ)`` columns are 0 (their integrals vanish): half the BRDF evaluations.
    """
    # trigonometry in numpy (small arrays; see lobe_theta_nodes), the rest in torch
    wo = views.detach().cpu().numpy().astype(np.float64)
    w = widths.detach().cpu().numpy().astype(np.float64)
    cos_o = np.clip(wo[:, 2], -1.0, 1.0)
    theta_o = np.arccos(cos_o)
    k = np.minimum(w * np.maximum(cos_o, _GRAZING_COS) / np.maximum(np.sin(theta_o), 1e-9), 1.0)
    theta, wt = lobe_theta_nodes(n_theta, torch.from_numpy(theta_o), torch.from_numpy(w))
    phi, wp = lobe_phi_nodes(n_phi, torch.from_numpy(np.arctan2(-wo[:, 1], -wo[:, 0])), torch.from_numpy(k))
    ct, st = (torch.from_numpy(f(theta.numpy())) for f in (np.cos, np.sin))
    cp, sp = (torch.from_numpy(f(phi.numpy())) for f in (np.cos, np.sin))
    lat = sh_latitude_basis(ct, st, order) * wt[..., None]
    if mirror:  # nodes j and n-1-j are φ and 2π - φ (lobe_phi_nodes is symmetric about its centre)
        half = n_phi // 2
        phi, wp, cp, sp = phi[:, :half], 2 * wp[:, :half], cp[:, :half], sp[:, :half]
        n_phi = half
    cos_m, sin_m = sh_azimuthal(cp, sp, order)  # cos(m φ), sin(m φ) by recurrence
    if mirror:
        sin_m = [torch.zeros_like(c) for c in sin_m]
    lon = torch.stack(sin_m[:0:-1] + cos_m, -1) * wp[..., None]  # columns m = -(N-1) .. N-1
    dirs = torch.stack([st[:, :, None] * cp[:, None], st[:, :, None] * sp[:, None],
                        ct[:, :, None].expand(-1, -1, n_phi)], -1)
    return dirs, lat, lon


def _slice_rule(rule: Optional[str], n_theta: Optional[int], brdf: BRDF) -> str:
    """The quadrature rule of :func:`brdf_sh_slices` (``n_theta`` given or a BRDF that is not smooth: ``"uniform"``)."""
    if rule is None:
        rule = "uniform" if (n_theta is not None or not brdf.smooth) else "lobe"
    if rule not in ("lobe", "uniform"):
        raise ValueError(f"rule must be 'lobe' or 'uniform', got {rule!r}")
    return rule


def brdf_sh_slices(
    brdf: BRDF,
    order: int,
    views: torch.Tensor,
    param: Union[None, float, Sequence[float], torch.Tensor] = None,
    n_theta: Optional[int] = None,
    rule: Optional[str] = None,
) -> torch.Tensor:
    """SH coefficients of cosine-weighted BRDF slices ``ρ(·, wo) max(cos, 0)`` for views ``(S, 3)``.

    Parameters
    ----------
    brdf : BRDF
    order : int
        Number of SH bands ``N``.
    views : Tensor, shape (S, 3)
        Unit view directions in the local frame (``z >= 0``).
    param : float or sequence or Tensor of shape (S,), optional
        The BRDF's varying parameter, one value for all views or one per view (so that the slices
        of many parameter values are projected in one batch).
    n_theta : int, optional
        Gauss–Legendre nodes in θ of the ``"uniform"`` rule (giving it selects that rule).
    rule : {"lobe", "uniform"}, optional
        ``"uniform"``: Gauss–Legendre in θ over ``(0, π/2)`` × ``2 n_theta`` uniform nodes in φ, the same
        grid for all views, ``n_theta`` from :func:`quadrature_size` (grows like ``1/width``).
        ``"lobe"`` (default unless ``n_theta`` is given or ``brdf.smooth`` is False: measured data,
        whose jumps between bins the graded grid resolves worse): a grid per view graded toward the mirror
        direction (:func:`~.quadrature.lobe_theta_nodes`, :func:`~.quadrature.lobe_phi_nodes`) with
        :func:`lobe_quadrature_size` nodes, independent of the width: 10-40x fewer BRDF evaluations
        for narrow lobes, at the same or better accuracy.

    Returns
    -------
    Tensor, shape (S, channels, order**2), float64
    """
    rule = _slice_rule(rule, n_theta, brdf)
    S = views.shape[0]
    per_view = param is not None and not isinstance(param, (int, float)) and torch.as_tensor(param).dim() > 0
    if per_view:
        p_all = torch.as_tensor(param, dtype=torch.float64).reshape(-1)
        if p_all.shape[0] != S:
            raise ValueError(f"param must be a float or hold one value per view ({S}), got {p_all.shape[0]} values")
    if rule == "uniform":
        if not per_view:
            return _uniform_slices(brdf, order, views, param, n_theta)
        out = torch.empty(S, brdf.channels, order * order, dtype=torch.float64)
        for value in torch.unique(p_all).tolist():  # one grid per value: its size depends on the lobe width
            sel = p_all == value
            out[sel] = _uniform_slices(brdf, order, views[sel], value, n_theta)
        return out
    if not per_view:
        p_all = None if param is None else torch.full((S,), float(param), dtype=torch.float64)
    if p_all is None:
        widths = torch.full((S,), float(brdf.lobe_width(None)), dtype=torch.float64)
    else:
        values, inverse = torch.unique(p_all, return_inverse=True)
        widths = torch.tensor([float(brdf.lobe_width(v)) for v in values.tolist()], dtype=torch.float64)[inverse]
    widths = widths.clamp(1e-3, 1.0)
    nt, nph = lobe_quadrature_size(order) if n_theta is None else (int(n_theta), (3 * int(n_theta)) // 2)
    nph += nph % 2
    # isotropic BRDFs here depend on |φi - φo| only, so slices of views in the x-z plane are even in φ
    mirror = brdf.isotropic and bool((views[:, 1] == 0).all())
    per = max(1, int(2**20 // (nt * nph * brdf.channels)))  # views per batch: temporaries of ~8 MB
    out = []
    for s0 in range(0, S, per):
        sl = slice(s0, s0 + per)
        dirs, lat, lon = _lobe_grid(views[sl], widths[sl], order, nt, nph, mirror)
        wo = views[sl].to(torch.float64)[:, None, None, :]
        p = None if p_all is None else p_all[sl, None, None]
        g = brdf.eval(dirs, wo, p) * dirs[..., 2:3]  # (S, nt, np, C)
        out.append(sh_project_grid(g.permute(0, 3, 1, 2), lat[:, None], lon[:, None], order))
    return torch.cat(out, 0)


def _uniform_slices(brdf: BRDF, order: int, views: torch.Tensor, param: Optional[float], n_theta: Optional[int]):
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
class WeightTable(DropsCachesOnPickle):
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
    _numpy: Optional[dict] = cache_field()  # the kernel's copies, by dtype (see kernel_table)

    def kernel_table(self, dtype=np.float64) -> np.ndarray:
        """The table in the shading kernel's layout, ``(P, A, V, C, order**2)`` in ``dtype`` (cached
        per dtype)."""
        key = np.dtype(dtype).str
        if self._numpy is None:
            self._numpy = {}
        if key not in self._numpy:
            C, S = self.channels, self.order**2
            self._numpy[key] = to_numpy(self.table.reshape(C, S, *self.table.shape[1:]).permute(2, 3, 4, 0, 1), dtype)
        return self._numpy[key]


def build_weight_table(
    brdf: BRDF,
    order: int,
    view_samples: int = 64,
    azimuth_samples: int = 16,
    param_values: Optional[Sequence[float]] = None,
    n_theta: Optional[int] = None,
    rule: Optional[str] = None,
) -> WeightTable:
    """Tabulate the IFD weights of a BRDF (float64). See :class:`WeightTable` for the layout.

    The slices of all views and parameter values are projected in one batch
    (:func:`brdf_sh_slices`; ``n_theta`` and ``rule`` choose its quadrature).
    """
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
    P = len(params)
    if param_values is None:
        c = brdf_sh_slices(brdf, order, views, None, n_theta, rule)  # (A*V, C, N^2)
    else:
        per_view = torch.tensor(params, dtype=torch.float64).repeat_interleave(views.shape[0])
        c = brdf_sh_slices(brdf, order, views.repeat(P, 1), per_view, n_theta, rule)  # (P*A*V, C, N^2)
    tab = sh_to_ifd_weights(c, order).reshape(P, na, nv, brdf.channels, order * order)
    tab = tab.permute(3, 4, 0, 1, 2).reshape(brdf.channels * order * order, P, na, nv).contiguous()
    pv = None if param_values is None else torch.tensor(params, dtype=torch.float64)
    return WeightTable(tab, brdf.channels, order, theta_max, pv, brdf.param_log)


#: version of the weight tables written to the disk cache; bump it whenever :func:`build_weight_table`
#: (its quadrature rules, node counts, view layout) or the IFD directions change, so that stale files
#: are missed instead of loaded
WEIGHT_TABLE_VERSION = "weight_table/2"


def _weight_table_spec(brdf: BRDF, order: int, view_samples: int, azimuth_samples: int,
                       param_values: Optional[Sequence[float]], n_theta: Optional[int], rule: Optional[str]):
    """The cache key of a weight table, or None if the BRDF has none (:meth:`~.brdf.BRDF.cache_key`)."""
    key = brdf.cache_key()
    if key is None:
        return None
    rule = _slice_rule(rule, n_theta, brdf)
    params = None if param_values is None else tuple(float(p).hex() for p in param_values)  # exact floats
    na = 1 if brdf.isotropic else int(azimuth_samples)
    return (WEIGHT_TABLE_VERSION, key, int(order), int(view_samples), na, params,
            None if n_theta is None else int(n_theta), rule)


def cached_weight_table(
    brdf: BRDF,
    order: int,
    view_samples: int = 64,
    azimuth_samples: int = 16,
    param_values: Optional[Sequence[float]] = None,
    n_theta: Optional[int] = None,
    rule: Optional[str] = None,
) -> WeightTable:
    """:func:`build_weight_table`, read from / written to the disk cache of :mod:`torch_ifd.decomposition_cache`.

    The folder is :func:`~torch_ifd.decomposition_cache.decomposition_cache_dir` (``$TORCH_IFD_CACHE``
    or ``~/.cache/torch_ifd``); the file name hashes the BRDF's :meth:`~.brdf.BRDF.cache_key`, the order,
    the table settings and :data:`WEIGHT_TABLE_VERSION`, and the file stores that key, checked on load.
    Files are written atomically (a temporary file renamed into place), so concurrent processes and
    interrupted runs never leave a partial table; an unreadable or mismatching file is rebuilt, an
    unwritable folder only disables the cache. BRDFs without a key (user classes) are always built.
    """
    from ..decomposition_cache import decomposition_cache_dir, decomposition_file_name

    spec = _weight_table_spec(brdf, order, view_samples, azimuth_samples, param_values, n_theta, rule)
    if spec is None:
        return build_weight_table(brdf, order, view_samples, azimuth_samples, param_values, n_theta, rule)
    path = decomposition_cache_dir() / decomposition_file_name("sphere_weights", spec)
    if path.is_file():
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            if state["spec"] == repr(spec):
                pv = state["param_values"]
                return WeightTable(state["table"], int(state["channels"]), int(state["order"]),
                                   float(state["theta_max"]), pv, bool(state["param_log"]))
        except Exception:  # corrupt or foreign file: rebuilt and overwritten below
            pass
    wt = build_weight_table(brdf, order, view_samples, azimuth_samples, param_values, n_theta, rule)
    state = dict(spec=repr(spec), table=wt.table, channels=wt.channels, order=wt.order, theta_max=wt.theta_max,
                 param_values=wt.param_values, param_log=wt.param_log)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        torch.save(state, tmp)
        os.replace(tmp, path)
    except OSError:  # read-only home: tables are still built, just not kept
        pass
    return wt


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
    derivatives in θ (exact, rows past the poles included).

    With a signed ``sin θ`` the factors of bands ``l < order`` are trigonometric polynomials of
    degree ``D = order - 1`` in θ, so their derivatives are exact combinations of their values at
    ``M = 2D + 1`` shifts ``s_j = 2πj/M``: ``f'(θ) = Σ_j f(θ + s_j) (2/M) Σ_k k sin(k s_j)`` and
    ``f''(θ) = -Σ_j f(θ + s_j) (2/M) Σ_k k² cos(k s_j)`` (``k = 1..D``). One evaluation of the
    basis on ``M`` shifted grids instead of nested forward-mode AD (measured 10x faster at order 12).
    """
    D = order - 1
    values = sh_latitude_basis(torch.cos(theta), torch.sin(theta), order)
    if count == 0 or D == 0:
        return [values] + [torch.zeros_like(values)] * count
    M = 2 * D + 1
    shift = 2 * math.pi * torch.arange(M, dtype=theta.dtype, device=theta.device) / M
    k = torch.arange(1, D + 1, dtype=theta.dtype, device=theta.device)
    ks = k[:, None] * shift[None]  # (D, M)
    weights = [(2.0 / M) * (k[:, None] * torch.sin(ks)).sum(0), (-2.0 / M) * (k[:, None] ** 2 * torch.cos(ks)).sum(0)]
    t = (theta[:, None] + shift[None]).reshape(-1)  # (len * M,)
    shifted = sh_latitude_basis(torch.cos(t), torch.sin(t), order).reshape(theta.shape[0], M, -1)
    return [values] + [torch.einsum("tjk,j->tk", shifted, w) for w in weights[:count]]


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
