"""Environment-map shading with spherical IFD (paper Eq. 14): ``spherical_ifd`` and ``SphericalIFD``.

For a pixel with normal ``n``, view ``ω_o`` and BRDF ``ρ``, the outgoing radiance

.. math:: L = \\int_{S^2} E(\\omega)\\,\\rho(R\\omega, R\\omega_o)\\max(n\\cdot\\omega, 0)\\,d\\omega
          \\approx \\sum_{l<N}\\sum_{j\\le 2l} \\lambda_l^j(R\\omega_o)\\,f_l(R^\\top z^j)
          + \\sum_{k<K}\\Phi_k\\,\\rho(R\\omega_k, R\\omega_o)\\max(n\\cdot\\omega_k, 0)

is ``N**2`` lookups into the prefiltered band tables ``f_l`` of the residual map at the ``2N-1``
shared directions ``z^j`` rotated into the pixel's frame, weighted by IFD weights interpolated from a
table over the view direction in the local frame (and the material parameter), plus ``K`` exact
evaluations of the BRDF for the bright lights split off the map (:mod:`.lights`).

Local frame: for an isotropic BRDF the tangent is the view projected on the tangent plane, so the
weights depend on the view elevation only; for an anisotropic one it is ``tangent`` made orthogonal
to ``n``, and the frame's x and y axes are flipped (the BRDF is symmetric under ``x -> -x`` and
``y -> -y``) so that the view azimuth falls in ``[0, π/2]``, which is all the table holds.

Pixels whose view is below their surface (``n·ω_o <= 0``) get 0, like the BRDFs' ``eval``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F

from .._backends import balanced, check_backend, is_compiling, tile_order, to_numpy, use_numba
from .._checks import check_finite, check_image, check_int, check_real, check_scalar_or_map
from .._state import DropsCachesOnPickle, StatefulModule, apply_to_container, cache_field, without_caches
from .brdf import BRDF
from .directions import MAX_IFD_ORDER, zh_directions
from .envmap import check_envmap, clean_envmap, envmap_directions, envmap_solid_angles, sh_project
from .harmonics import real_sh
from .lights import extract_lights
from .residual import (ResidualDetail, auto_residual_samples, detail_correction, detail_correction_fused, residual_detail,
                       supports_detail)
from .tables import (DEFAULT_TABLE_SCALE, INTERPOLATIONS, WeightTable, band_scale, build_band_atlas, build_weight_table,
                     cached_weight_table)

__all__ = [
    "SphericalIFD",
    "spherical_ifd",
    "shade_reference",
    "local_frames",
    "PrefilteredEnvironment",
    "prefilter_environment",
    "environment_from_sh",
    "ShadingTables",
    "build_shading_tables",
    "shade_prefiltered",
]

ParamsLike = Optional[Dict[str, Union[float, torch.Tensor]]]


# ---------------------------------------------------------------------------------------------- validation
def _check_unit(x: torch.Tensor, name: str, mask: Optional[torch.Tensor], tol: float = 1e-3) -> None:
    if is_compiling():  # data-dependent checks are host syncs: skipped while dynamo traces
        return
    # one pass: |x|^2 is NaN/Inf whenever a component is, so this also checks finiteness
    sq = (x.detach() * x.detach()).sum(1, keepdim=True)
    bad = ~((sq - 1).abs() <= 2 * tol)
    if mask is not None:
        bad = bad & mask
    if bool(bad.any()):
        vals = sq[bad].sqrt()
        raise ValueError(
            f"{name} must hold finite unit vectors (|{name}| = 1 within {tol:g}) at every pixel; {int(bad.sum())} "
            f"pixels are not (norms in [{float(vals.min()):.4g}, {float(vals.max()):.4g}], NaN/Inf count as bad); "
            f"normalise it, or pass mask= to skip background pixels"
        )


def _check_gbuffer(normal, view, tangent, mask, need_tangent: bool, units: bool = True):
    """``units=False``: leave the unit-norm checks of normal and view to the caller (``shade_prefiltered``
    checks the gathered pixels instead: no pass over the background, no mask)."""
    check_image(normal, "normal")  # finiteness is checked with the unit norm below
    if normal.shape[1] != 3:
        raise ValueError(f"normal must have shape (B, 3, H, W), got shape {tuple(normal.shape)}")
    check_image(view, "view")
    if view.shape != normal.shape:
        raise ValueError(f"view must have the shape of normal {tuple(normal.shape)}, got {tuple(view.shape)}")
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
            raise TypeError(f"mask must be a bool tensor of shape (B, 1, H, W), got {type(mask).__name__}")
        if mask.shape != (normal.shape[0], 1) + tuple(normal.shape[2:]):
            raise ValueError(
                f"mask must have shape {(normal.shape[0], 1) + tuple(normal.shape[2:])}, got {tuple(mask.shape)}"
            )
    if units:
        _check_unit(normal, "normal", mask)
        _check_unit(view, "view", mask)
    if need_tangent and tangent is None:
        raise ValueError("tangent is required for an anisotropic BRDF: pass a (B, 3, H, W) tangent map")
    if tangent is not None:
        check_image(tangent, "tangent", finite=True)
        if tangent.shape != normal.shape:
            raise ValueError(f"tangent must have the shape of normal {tuple(normal.shape)}, got {tuple(tangent.shape)}")
        perp = tangent - (tangent * normal).sum(1, keepdim=True) * normal
        pn = perp.detach().norm(dim=1)
        if mask is not None:
            pn = pn[mask[:, 0]]
        if pn.numel() and not is_compiling() and bool((pn < 1e-6).any()):
            raise ValueError("tangent must not be parallel to normal (or zero) at any shaded pixel")


def _pixels(x: torch.Tensor) -> torch.Tensor:
    return x.permute(0, 2, 3, 1).reshape(-1, x.shape[1])


def local_frames(n: torch.Tensor, v: torch.Tensor, t: Optional[torch.Tensor]):
    """Local shading frames of pixels ``(P, 3)``: returns x, y axes and the local view ``(P, 3)``.

    Isotropic (``t is None``): x is the view projected on the tangent plane (any perpendicular at
    normal incidence), so the local view is ``(sin θo, 0, cos θo)``. Anisotropic: x is ``t`` made
    orthogonal to ``n``; x and y are flipped per pixel so that the local view has ``x, y >= 0``.
    """
    vn = (v * n).sum(-1, keepdim=True)
    if t is None:
        xv = v - vn * n
        alt = torch.where(
            n[:, :1].abs() < 0.9,
            torch.tensor([1.0, 0.0, 0.0], dtype=n.dtype, device=n.device),
            torch.tensor([0.0, 1.0, 0.0], dtype=n.dtype, device=n.device),
        )
        alt = alt - (alt * n).sum(-1, keepdim=True) * n
        small = xv.norm(dim=-1, keepdim=True) < 1e-7
        x = torch.where(small, alt, xv)
        x = x / x.norm(dim=-1, keepdim=True)
        y = torch.cross(n, x, dim=-1)
    else:
        x = t - (t * n).sum(-1, keepdim=True) * n
        x = x / x.norm(dim=-1, keepdim=True)
        y = torch.cross(n, x, dim=-1)
        sx = torch.where((v * x).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(n.dtype)
        sy = torch.where((v * y).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(n.dtype)
        x, y = x * sx, y * sy
    wo = torch.stack([(v * x).sum(-1), (v * y).sum(-1), vn[:, 0]], -1)
    return x, y, wo


# ---------------------------------------------------------------------------------------------- containers
@dataclass
class PrefilteredEnvironment(DropsCachesOnPickle):
    """An environment map ready for shading (all float64; moves with ``SphericalIFD.to``).

    Attributes
    ----------
    sh : Tensor, shape (3, N**2), SH coefficients of the residual map (lights removed)
    light_dirs, light_power : Tensor, shape (K, 3), the extracted lights (unit directions, RGB power)
    atlas : Tensor, shape (3, Ha, Wa), or None; the band tables of :func:`~.tables.build_band_atlas`
    heights, row0 : list of int, rows of each band's table and its first atlas row
    interpolation : str, how lookups interpolate the band tables (:func:`~.tables.build_band_atlas`)
    derivatives : Tensor, shape (D, 3, Ha, Wa), or None; the derivatives of the band tables that
        ``interpolation`` uses (:class:`~.tables.BandAtlas`)
    detail : ResidualDetail or None; what the SH bands of the residual miss, for ``residual_samples``
        (:func:`~.residual.residual_detail`)
    """

    sh: torch.Tensor
    light_dirs: torch.Tensor
    light_power: torch.Tensor
    atlas: Optional[torch.Tensor] = None
    heights: Optional[List[int]] = None
    row0: Optional[List[int]] = None
    interpolation: str = "linear"
    derivatives: Optional[torch.Tensor] = None
    _numpy: Optional[np.ndarray] = cache_field()  # channels-last float64 copy of atlas and derivatives for the kernel
    detail: Optional[ResidualDetail] = None

    def texel_geometry(self, band_of: torch.Tensor) -> torch.Tensor:
        """Per lookup ``(4, s)`` float64: atlas row = ``θ a_y + b_y``, column = ``φ a_x + b_x`` (texel units)."""
        h = torch.tensor(self.heights, dtype=torch.float64, device=band_of.device)[band_of]
        r0 = torch.tensor(self.row0, dtype=torch.float64, device=band_of.device)[band_of]
        # texel row a <-> theta = pi (a - 0.5) / H_l, column b <-> phi = 2 pi (b - 0.5) / (2 H_l)
        return torch.stack([h / math.pi, r0 + 0.5, h / math.pi, torch.full_like(h, 0.5)])

    def grid_geometry(self, band_of: torch.Tensor) -> torch.Tensor:
        """:meth:`texel_geometry` in ``grid_sample`` coordinates (``align_corners=True``)."""
        ay, by, ax, bx = self.texel_geometry(band_of)
        ha, wa = self.atlas.shape[1:]
        return torch.stack([ay * 2 / (ha - 1), by * 2 / (ha - 1) - 1, ax * 2 / (wa - 1), bx * 2 / (wa - 1) - 1])

    def atlas_numpy(self) -> np.ndarray:
        """``(Ha, Wa, 3 + 3D)``: the values, then the ``D`` derivatives (the kernel's layout)."""
        if self._numpy is None:
            d = self.derivatives
            planes = self.atlas if d is None else torch.cat([self.atlas, d.flatten(0, 1)])
            self._numpy = to_numpy(planes.permute(1, 2, 0), np.float64)
        return self._numpy


def prefilter_environment(env: torch.Tensor, order: int, lights: int = 0, light_block: int = 1,
                          lookup: str = "table", table_scale: Optional[float] = None,
                          interpolation: str = "quadratic", detail: bool = False) -> PrefilteredEnvironment:
    """Split ``lights`` bright lights off ``env`` ``(3, H, 2H)``, project the rest on ``order`` SH bands
    and (``lookup="table"``) tabulate its prefiltered bands. Differentiable in ``env``.

    ``table_scale`` None: the default of the ``interpolation`` (``tables.DEFAULT_TABLE_SCALE``).
    ``detail``: also keep what the bands miss of the residual (:func:`~.residual.residual_detail`)."""
    check_envmap(env)
    e = clean_envmap(env.to(torch.float64))
    h = e.shape[1]
    k = min(lights, (h // light_block) * (e.shape[2] // light_block) - 1)
    if light_block == 1:
        residual, ldirs, lpow = extract_lights(e, k, 1)
    else:
        # half the lights on single texels (compact, intense sources stay exact), half on clusters
        # of the residual (large bright areas)
        k1 = k // 2
        r1, d1, p1 = extract_lights(e, k1, 1)
        residual, d2, p2 = extract_lights(r1, k - k1, light_block)
        ldirs, lpow = torch.cat([d1, d2]), torch.cat([p1, p2])
    pre = environment_from_sh(sh_project(residual, order), order, lookup, table_scale, ldirs, lpow, interpolation)
    if detail:
        pre.detail = residual_detail(residual, pre.sh)
    return pre


def environment_from_sh(sh: torch.Tensor, order: int, lookup: str = "table", table_scale: Optional[float] = None,
                        light_dirs: Optional[torch.Tensor] = None, light_power: Optional[torch.Tensor] = None,
                        interpolation: str = "quadratic") -> PrefilteredEnvironment:
    """A :class:`PrefilteredEnvironment` of SH coefficients ``(3, >= order**2)`` (and optional lights)."""
    sh = sh[:, : order**2].to(torch.float64)
    ldirs = sh.new_zeros(0, 3) if light_dirs is None else light_dirs
    lpow = sh.new_zeros(0, 3) if light_power is None else light_power
    if lookup != "table":
        return PrefilteredEnvironment(sh, ldirs, lpow)
    atlas = build_band_atlas(sh, order, table_scale, interpolation)
    return PrefilteredEnvironment(sh, ldirs, lpow, atlas.atlas, list(atlas.heights), list(atlas.row0),
                                  atlas.interpolation, atlas.derivatives)


@dataclass
class ShadingTables:
    """What a BRDF at an order contributes to shading: the lookup directions and the IFD weight tables.

    ``views``: weights over the view (:class:`~.tables.WeightTable`); ``params``: over view and the
    BRDF's parameter (None until a parameter map is shaded), tabulated over ``param_range``.
    """

    brdf: BRDF
    order: int
    directions: torch.Tensor  # (2N-1, 3) shared rotated-ZH directions
    dir_index: torch.Tensor  # (N**2,) direction of each lookup
    band_of: torch.Tensor  # (N**2,) band of each lookup
    views: WeightTable
    param_range: Tuple[float, float]
    params: Optional[WeightTable] = None


def build_shading_tables(brdf: BRDF, order: int, view_samples: int = 64, azimuth_samples: int = 16,
                         param_samples: Optional[int] = None, param_range: Optional[tuple] = None,
                         slice_nodes: Optional[int] = None, cache: bool = True) -> ShadingTables:
    """Tabulate :class:`ShadingTables` (``param_samples``: also the parameter table).

    ``cache``: read the weight tables from / write them to the disk cache
    (:func:`~.tables.cached_weight_table`) instead of always building them.
    """
    N = order
    make = cached_weight_table if cache else build_weight_table
    wt = make(brdf, N, view_samples, azimuth_samples, n_theta=slice_nodes)
    tables = ShadingTables(
        brdf, N, zh_directions(N), torch.tensor([j for l in range(N) for j in range(2 * l + 1)]),
        torch.tensor([l for l in range(N) for _ in range(2 * l + 1)]), wt,
        tuple(brdf.param_range if param_range is None else param_range),
    )
    if param_samples is not None:
        tables.params = build_param_table(tables, param_samples, view_samples, azimuth_samples, slice_nodes, cache)
    return tables


def build_param_table(tables: ShadingTables, param_samples: int, view_samples: int, azimuth_samples: int,
                      slice_nodes: Optional[int] = None, cache: bool = True) -> WeightTable:
    """The weight table over view and parameter, ``param_samples`` nodes over ``tables.param_range``.

    All ``param_samples x views`` slices are projected in one batch (:func:`~.tables.build_weight_table`);
    ``cache`` as in :func:`build_shading_tables`.
    """
    b, (lo, hi) = tables.brdf, tables.param_range
    u = torch.linspace(0, 1, param_samples, dtype=torch.float64)
    vals = lo * (hi / lo) ** u if b.param_log else lo + (hi - lo) * u
    make = cached_weight_table if cache else build_weight_table
    return make(b, tables.order, view_samples, azimuth_samples, vals.tolist(), n_theta=slice_nodes)


def _param_coord(p: torch.Tensor, tables: ShadingTables) -> torch.Tensor:
    """Parameter values as fractions ``[0, 1]`` of the tabulated range (geometric for ``param_log``)."""
    lo, hi = tables.param_range
    return (torch.log(p / lo) / math.log(hi / lo)) if tables.brdf.param_log else (p - lo) / (hi - lo)


# ---------------------------------------------------------------------------------------------- parameters
def _check_params(params, b: BRDF, normal: torch.Tensor, param_range) -> Tuple[Optional[torch.Tensor], object]:
    """(param map (B, 1, H, W) or None, albedo float / map or None) of ``forward(params=...)``."""
    if params is None:
        return None, None
    if not isinstance(params, dict):
        raise TypeError(f"params must be a dict of per-pixel maps, got {type(params).__name__}")
    allowed = {"albedo"} | ({b.param_name} if b.param_name else set())
    for key in params:
        if key not in allowed:
            raise ValueError(f"params keys must be among {sorted(allowed)} for {type(b).__name__}, got {key!r}")
    B, _, H, W = normal.shape
    param_map = None
    if b.param_name in params:
        param_map = check_scalar_or_map(params[b.param_name], f"params[{b.param_name!r}]", normal, positive=True)
        _check_param_range(param_map, b.param_name, param_range)
        if not isinstance(param_map, torch.Tensor):
            param_map = torch.full((1, 1, H, W), param_map, dtype=normal.dtype, device=normal.device)
        param_map = param_map.expand(B, 1, H, W)
    return param_map, (_check_albedo(params["albedo"], normal) if "albedo" in params else None)


def _check_param_range(param_map, name: str, param_range) -> None:
    if is_compiling():  # data-dependent (a host sync)
        return
    lo, hi = param_range
    pmin = float(param_map.detach().min()) if isinstance(param_map, torch.Tensor) else param_map
    pmax = float(param_map.detach().max()) if isinstance(param_map, torch.Tensor) else param_map
    slack = 1e-5 * hi  # float32 rounding of values on the boundary
    if pmin < lo - slack or pmax > hi + slack:
        raise ValueError(f"params[{name!r}] must lie in the tabulated range [{lo}, {hi}], got [{pmin:.4g}, {pmax:.4g}]")


def _check_albedo(a, normal: torch.Tensor):
    B, _, H, W = normal.shape
    if isinstance(a, torch.Tensor) and a.dim() == 4 and a.shape[1] == 3:
        check_finite(a, "params['albedo']")
        if a.shape[0] not in (1, B) or tuple(a.shape[2:]) != (H, W):
            raise ValueError(f"params['albedo'] must have shape ({B}, 1 or 3, {H}, {W}), got {tuple(a.shape)}")
        return a.to(normal.dtype)
    return check_scalar_or_map(a, "params['albedo']", normal)


# ---------------------------------------------------------------------------------------------- evaluators
def shade_prefiltered(
    env: PrefilteredEnvironment,
    tables: ShadingTables,
    normal: torch.Tensor,
    view: torch.Tensor,
    tangent: Optional[torch.Tensor] = None,
    params: ParamsLike = None,
    mask: Optional[torch.Tensor] = None,
    *,
    lookup: str = "table",
    backend: str = "auto",
    chunk: int = 16384,
    residual_samples: Union[int, str] = "auto",
) -> torch.Tensor:
    """Outgoing radiance ``(B, 3, H, W)`` of a G-buffer lit by a prefiltered environment (see :class:`SphericalIFD`).

    Half/bfloat16 G-buffers are shaded in float32 and the result cast back. ``residual_samples``:
    directions per pixel of the detail correction (:mod:`.residual`), ``"auto"`` or an int as in
    :class:`SphericalIFD` (with the lights of ``env``); it applies only where ``env.detail`` is
    present (``prefilter_environment(..., detail=True)``).
    """
    b = tables.brdf
    residual_samples = _resolve_residual_samples(residual_samples, b, env.light_dirs.shape[0], lookup)
    _check_gbuffer(normal, view, tangent, mask, need_tangent=not b.isotropic, units=False)
    out_dtype = normal.dtype
    dtype = out_dtype if out_dtype in (torch.float32, torch.float64) else torch.float32
    normal, view = normal.to(dtype), view.to(dtype)
    param_map, albedo = _check_params(params, b, normal, tables.param_range)
    if param_map is not None and tables.params is None:
        raise ValueError(f"params[{b.param_name!r}] needs the parameter table: build the tables with param_samples")
    B, _, H, W = normal.shape
    n, v = _pixels(normal), _pixels(view)
    # isotropic BRDFs use the view-aligned frame (their table has no azimuth): the tangent is not needed
    t = None if (tangent is None or b.isotropic) else _pixels(tangent.to(dtype))
    p = None if param_map is None else _pixels(param_map)[:, 0]
    idx = _tile_order(B, H, W, normal.device)
    if mask is not None:
        idx = idx[_pixels(mask)[idx, 0]]
    grads = (normal, view, tangent, param_map, env.atlas, env.derivatives, env.light_power,
             None if env.detail is None else env.detail.atlas)
    fused = use_numba(backend, normal.device, dtype, grads, None if lookup == "table" else f"lookup={lookup!r}")
    sub = (n[idx], v[idx], None if t is None else t[idx], None if p is None else p[idx])
    _check_unit(sub[0], "normal", None)  # (P, 3): the shaded pixels only
    _check_unit(sub[1], "view", None)
    vals = _shade_numba(env, tables, *sub) if fused else _shade_chunks(env, tables, *sub, lookup, chunk)
    if residual_samples and env.detail is not None:
        detail = (detail_correction_fused(env.detail, b, residual_samples, *sub) if fused
                  else _detail_chunks(env, b, *sub, residual_samples, chunk))
        vals = vals + detail.to(vals.dtype)
    img = n.new_zeros(n.shape[0], 3).index_put((idx,), vals.to(dtype)).reshape(B, H, W, 3).permute(0, 3, 1, 2)
    return (img if albedo is None else img * albedo).to(out_dtype)


#: side of the pixel tiles in which pixels are shaded (see :func:`_tile_order`)
PIXEL_TILE = 16


def _tile_order(B: int, H: int, W: int, device) -> torch.Tensor:
    """Flat indices of a ``(B, H, W)`` image in ``PIXEL_TILE``-square tiles, row by row inside each tile.

    Neighbouring pixels have nearby normals, so their lookups fall on nearby texels: in tiles, each
    lookup's texels stay in cache from one pixel to the next (measured 5-7% faster than scanlines
    at 512², order 8, where a scanline's lookups no longer fit the L2 cache). Per-pixel results do
    not depend on the order.
    """
    per_image = tile_order(H, W, device, PIXEL_TILE)
    return (per_image + H * W * torch.arange(B, device=device)[:, None]).flatten()


def _shade_chunks(env, tables, n, v, t, p, lookup: str, chunk: int) -> torch.Tensor:
    pieces = [_shade(env, tables, n[s0:s0 + chunk], v[s0:s0 + chunk], None if t is None else t[s0:s0 + chunk],
                     None if p is None else p[s0:s0 + chunk], lookup) for s0 in range(0, n.shape[0], chunk)]
    return torch.cat(pieces) if pieces else n.new_zeros(0, 3)


def _detail_chunks(env, brdf, n, v, t, p, samples: int, chunk: int) -> torch.Tensor:
    """The residual detail correction of pixels ``(P, 3)`` (0 where the view is below the surface)."""
    per = max(1, chunk // max(1, samples // 8))  # the correction holds (P, samples) intermediates
    pieces = []
    for s0 in range(0, n.shape[0], per):
        sl = slice(s0, s0 + per)
        x, y, wo = local_frames(n[sl], v[sl], None if t is None else t[sl])
        c = detail_correction(env.detail, brdf, samples, n[sl], x, y, wo, None if p is None else p[sl])
        pieces.append(torch.where((wo[:, 2] > 0)[:, None], c, torch.zeros((), dtype=n.dtype, device=n.device)))
    return torch.cat(pieces) if pieces else n.new_zeros(0, 3)


def _shade_numba(env: PrefilteredEnvironment, tables: ShadingTables, n, v, t, p) -> torch.Tensor:
    """The fused CPU kernels (one compiled float64 signature; the caller casts back)."""
    from ._shade_numba import MODEL_CODES, PIXEL_BLOCK, lights_kernel, shade_kernel

    f64 = np.float64
    wt = tables.views if p is None else tables.params
    weights = wt.kernel_table()
    nn_, vv = to_numpy(n, f64), to_numpy(v, f64)
    tt = nn_ if t is None else to_numpy(t, f64)
    pc = np.zeros(1, dtype=f64) if p is None else to_numpy(_param_coord(p, tables) * (weights.shape[0] - 1), f64)
    geo = [to_numpy(g, f64) for g in env.texel_geometry(tables.band_of.cpu())]
    out = np.empty((nn_.shape[0], 3), dtype=f64)
    with balanced(-(-nn_.shape[0] // PIXEL_BLOCK)):
        shade_kernel(nn_, vv, tt, t is not None, pc, to_numpy(tables.directions, f64),
                     to_numpy(tables.band_of, np.int64), to_numpy(tables.dir_index, np.int64), *geo,
                     env.atlas_numpy(), weights, wt.theta_max, out)
    spec = tables.brdf.fused_lights()
    if env.light_dirs.shape[0] and spec is not None:
        model, color, a1, a2 = spec
        pv = np.zeros(1, dtype=f64) if p is None else to_numpy(p, f64)
        with balanced(nn_.shape[0]):  # lights as (3, K) rows: see lights_kernel
            lights_kernel(nn_, vv, tt, t is not None, pv, p is not None, to_numpy(env.light_dirs.T, f64),
                          to_numpy(env.light_power.T, f64), MODEL_CODES[model], np.asarray(color, dtype=f64),
                          float(a1), float(a2), out)
    res = torch.from_numpy(out)
    if env.light_dirs.shape[0] and spec is None:  # a BRDF without a fused form: its lights through eval
        res = res + _chunked_lights(env, tables, n, v, t, p).to(res.dtype)
    return res


def _chunked_lights(env, tables, n, v, t, p, chunk: int = 16384) -> torch.Tensor:
    lit = []
    for s0 in range(0, n.shape[0], chunk):
        sl = slice(s0, s0 + chunk)
        x, y, wo = local_frames(n[sl], v[sl], None if t is None else t[sl])
        val = _shade_lights(env, tables.brdf, n[sl], x, y, wo, None if p is None else p[sl])
        lit.append(torch.where((wo[:, 2] > 0)[:, None], val, torch.zeros((), dtype=n.dtype)))
    return torch.cat(lit) if lit else n.new_zeros(0, 3)


def _weights(tables: ShadingTables, wo: torch.Tensor, p: Optional[torch.Tensor]) -> torch.Tensor:
    """Interpolated IFD weights ``(C, s, P)`` for local views ``(P, 3)``."""
    wt = tables.views if p is None else tables.params
    table = wt.table.to(device=wo.device, dtype=wo.dtype)
    gx = torch.atan2(torch.hypot(wo[:, 0], wo[:, 1]), wo[:, 2]) * (2 / wt.theta_max) - 1
    P = wo.shape[0]
    has_az = not tables.brdf.isotropic
    gaz = torch.atan2(wo[:, 1].abs(), wo[:, 0].abs()) * (4 / math.pi) - 1 if has_az else None
    gp = None if p is None else _param_coord(p, tables) * 2 - 1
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
    out = (_band_values(env, tables, D, lookup) * _weights(tables, wo, p)).sum(1).transpose(0, 1)  # (P, 3)
    if env.light_dirs.shape[0]:
        out = out + _shade_lights(env, tables.brdf, n, x, y, wo, p)
    return torch.where((wo[:, 2] > 0)[:, None], out, torch.zeros((), dtype=dtype, device=n.device))


def _shade_lights(env: PrefilteredEnvironment, brdf: BRDF, n, x, y, wo, p) -> torch.Tensor:
    L = env.light_dirs.to(n.dtype)
    Phi = env.light_power.to(n.dtype)
    wi = torch.stack([x @ L.T, y @ L.T, n @ L.T], -1)  # (P, K, 3)
    rho = brdf.eval(wi, wo[:, None, :], None if p is None else p[:, None])  # (P, K, C)
    rc = rho * wi[..., 2:3].clamp_min(0)
    return rc[..., 0] @ Phi if rc.shape[-1] == 1 else torch.einsum("pkc,kc->pc", rc, Phi)


# ---------------------------------------------------------------------------------------------- module
class SphericalIFD(StatefulModule):
    """Shade G-buffers lit by an environment map with a BRDF, by spherical IFD (paper §4.2, §5.2).

    Parameters
    ----------
    brdf : BRDF
        ``Lambert``, ``Phong``, ``GGX``, ``AnisotropicGGX``, ``MERL`` or a sum of them.
    order : int
        Number of SH bands ``N`` (``1 <= N <= 32``); ``N**2`` lookups per pixel.
    lights : int
        Number ``K`` of brightest texels shaded exactly as point lights (0: plain IFD as in the paper).
    view_samples, azimuth_samples, param_samples : int
        Resolution of the weight table over view elevation, view azimuth (anisotropic BRDFs only) and
        the BRDF's varying parameter (built on the first ``forward`` that passes it). The weight
        tables are cached on disk (``$TORCH_IFD_CACHE`` or ``~/.cache/torch_ifd``, see
        :func:`~torch_ifd.sphere.tables.cached_weight_table`), so later modules with the same BRDF,
        order and settings load them in milliseconds.
    table_scale : float, optional
        Rows per band of the prefiltered tables: ``H_l = ceil(table_scale (l+1))`` (default 16, or 8
        for ``interpolation="cubic"``).
    lookup : {"table", "sh"}
        ``"table"``: lookups into the tabulated ``f_l`` (fast); ``"sh"``: evaluate the SH
        expansion of ``f_l`` at every lookup (paper Eq. 11, last line; exact, slow, for checks).
    interpolation : {"quadratic", "linear", "cubic"}
        How ``"table"`` lookups interpolate (:func:`~torch_ifd.sphere.tables.build_band_atlas`).
        ``"quadratic"`` (default): bilinear minus a curvature correction from the exact second
        derivatives of ``f_l`` at the cell centre; error ``O(table_scale**-3)``, measured 2e-5
        (Lambert order 3 against Ramamoorthi–Hanrahan) and 1e-4 (GGX against exact band lookups) on
        a map with a compact sun, about 1.3x the time of ``"linear"``, plain bilinear lookups
        (``O(table_scale**-2)``, 1e-3 and 4e-3 on the same map). ``"cubic"``: bicubic Hermite from the
        exact slopes, ``O(table_scale**-4)`` (2e-5 at ``table_scale=8``) at about 2x the time of
        ``"linear"``. The tables hold 3x (quadratic) or 4x (cubic) the values of bilinear ones.
    chunk : int
        Pixels per chunk (bounds peak memory to about ``chunk * (N**2 + K) * 40`` bytes).
    param_range : (float, float), optional
        Range over which the BRDF's varying parameter is tabulated (default ``brdf.param_range``);
        a narrower range is cheaper to build and more accurate.
    light_block : int or "auto"
        Size (texels) of the square clusters that become lights (:func:`~torch_ifd.sphere.extract_lights`).
        ``1``: single texels, exact against texel quadrature and exactly equivariant under rotations by
        whole texels. ``"auto"`` (default): the largest power of two dividing ``H`` whose angular size
        ``block * π / H`` is at most a third of the BRDF's lobe width (a sixth with ``residual_samples``),
        so that ``K`` lights cover more of large bright areas (measured: GGX 0.3 order 12, courtyard
        128x256, 2.9% -> 1.0%).
    slice_nodes : int, optional
        Gauss–Legendre nodes in θ of a uniform grid for projecting BRDF slices (see
        :func:`~torch_ifd.sphere.tables.quadrature_size`). Default: per-view grids graded toward the
        mirror direction, whose size does not grow with narrower lobes
        (:func:`~torch_ifd.sphere.tables.brdf_sh_slices`).
    backend : {"auto", "torch", "numba"}
        ``"torch"``: differentiable ``grid_sample`` path (any device). ``"numba"``: fused CPU kernel
        (no autograd; table lookups only). ``"auto"`` takes the kernel on CPU when no gradient is needed.
    residual_samples : int or "auto"
        Directions per pixel of the residual detail correction (:mod:`torch_ifd.sphere.residual`):
        what ``order`` bands miss of the residual map, sampled along the GGX lobe (0: off). It
        removes most of the error of glossy lobes at grazing views and of maps with fine detail
        (measured, GGX 0.3, order 12, 256 lights, forest 128x256: 3.2% -> 0.6% with 96 samples, rims
        12% -> 1%, at 2.0-3.0x the shading time of 0 samples), deterministic (the same directions for every
        pixel, no noise). Needs a GGX or AnisotropicGGX lobe (alone or summed with smooth lobes) and a
        map given to :meth:`prefilter` (maps given to :meth:`prefilter_sh` have no residual).
        ``"auto"`` (default): when the BRDF has such a lobe, ``lights > 0`` and ``lookup="table"``,
        96 directions for GGX with ``alpha >= 0.3`` and 128 for AnisotropicGGX with both alphas
        ``>= 0.2``, more for sharper lobes, up to twice that
        (:func:`~torch_ifd.sphere.residual.auto_residual_samples`); otherwise 0, so that Lambert,
        Phong, MERL, ``lights=0`` (plain IFD, whose residual still holds the bright sources) and
        ``lookup="sh"`` shade as without the correction. The attribute holds the resolved count.

    Examples
    --------
    >>> import torch, torch_ifd as ifd
    >>> shader = ifd.SphericalIFD(ifd.sphere.Lambert(), order=3, lights=0)
    >>> env = torch.ones(3, 8, 16)
    >>> shader = shader.prefilter(env)
    >>> n = torch.tensor([0.0, 0.0, 1.0]).reshape(1, 3, 1, 1).expand(1, 3, 2, 2)
    >>> shader(n, n).shape
    torch.Size([1, 3, 2, 2])

    Notes
    -----
    Cost: prefilter O(N n) for an ``n``-texel map (exact SH projection as matrix products, then one
    table per band); shading O(N² + K) per pixel. The error has three parts: SH truncation of the
    residual map (the only part with ``lookup="sh"`` and exact tables), interpolation of
    ``f_l`` (see ``interpolation``), and interpolation of the weights over the view
    (``view_samples``). Differentiable with respect to the map (through ``prefilter``) and to
    per-pixel parameters and albedo.
    """

    # float64 tables stay float64 under .half() / .float() (cast at use); only their device follows
    _float64_buffers = ("directions", "weights")
    _containers = ("_env", "_param_wt")
    _float64_containers = ("_env", "_param_wt")

    def __init__(
        self,
        brdf: BRDF,
        order: int = 12,
        lights: int = 256,
        *,
        view_samples: int = 64,
        azimuth_samples: int = 16,
        param_samples: int = 16,
        table_scale: Optional[float] = None,
        lookup: str = "table",
        chunk: int = 16384,
        backend: str = "auto",
        param_range: Optional[tuple] = None,
        slice_nodes: Optional[int] = None,
        light_block: Union[int, str] = "auto",
        interpolation: str = "quadratic",
        residual_samples: Union[int, str] = "auto",
    ):
        super().__init__()
        opts = _check_options(brdf, order, lights, view_samples=view_samples, azimuth_samples=azimuth_samples,
                              param_samples=param_samples, table_scale=table_scale, lookup=lookup, chunk=chunk,
                              backend=backend, param_range=param_range, slice_nodes=slice_nodes, light_block=light_block,
                              interpolation=interpolation, residual_samples=residual_samples)
        for name, value in opts.items():
            setattr(self, name, value)
        tables = build_shading_tables(brdf, self.order, self.view_samples, self.azimuth_samples,
                                      param_range=self.param_range, slice_nodes=self.slice_nodes)
        self.register_buffer("directions", tables.directions, persistent=False)
        self.register_buffer("dir_index", tables.dir_index, persistent=False)
        self.register_buffer("band_of", tables.band_of, persistent=False)
        self.register_buffer("weights", tables.views.table, persistent=False)
        self._wt = tables.views
        self._param_wt: Optional[WeightTable] = None
        self._env: Optional[PrefilteredEnvironment] = None

    def _after_apply(self) -> None:
        self._wt = without_caches(self._wt, table=self.weights)
        self.brdf = self.brdf.to_device(self.weights.device)  # e.g. a MERL table

    # ------------------------------------------------------------------ prefilter
    def prefilter(self, env: torch.Tensor) -> "SphericalIFD":
        """Split the lights off ``env`` ``(3, H, 2H)`` and tabulate its prefiltered bands. Returns ``self``.

        Negative values (lossy-compression noise) are clamped to 0. Differentiable in ``env``.
        """
        check_envmap(env)
        block = _light_block_for(self.light_block, self.brdf, env.shape[1], self.residual_samples)
        self._env = prefilter_environment(env, self.order, self.lights, block, self.lookup, self.table_scale,
                                          self.interpolation, self.residual_samples > 0)
        return self

    def prefilter_sh(self, coeffs: torch.Tensor) -> "SphericalIFD":
        """Use a band-limited environment given by SH coefficients ``(3, >= order**2)`` (no lights)."""
        if not isinstance(coeffs, torch.Tensor) or coeffs.dim() != 2 or coeffs.shape[0] != 3 or coeffs.shape[1] < self.order**2:
            raise ValueError(f"coeffs must have shape (3, >= {self.order ** 2}), got {getattr(coeffs, 'shape', None)}")
        self._env = environment_from_sh(coeffs, self.order, self.lookup, self.table_scale,
                                        interpolation=self.interpolation)
        return self

    @property
    def environment(self) -> Optional[PrefilteredEnvironment]:
        """The :class:`PrefilteredEnvironment` of the last :meth:`prefilter` (None before)."""
        return self._env

    # read-only views kept for code written against the attributes of earlier versions
    env_sh = property(lambda self: None if self._env is None else self._env.sh)
    atlas = property(lambda self: None if self._env is None else self._env.atlas)
    light_dirs = property(lambda self: None if self._env is None else self._env.light_dirs)
    light_power = property(lambda self: None if self._env is None else self._env.light_power)

    def tables(self, with_param: bool = False) -> ShadingTables:
        """The module's :class:`ShadingTables` (``with_param``: the parameter table too, built on first use)."""
        t = ShadingTables(self.brdf, self.order, self.directions, self.dir_index, self.band_of, self._wt, self.param_range)
        if with_param:
            if self._param_wt is None:
                self._param_wt = build_param_table(t, self.param_samples, self.view_samples, self.azimuth_samples,
                                                   self.slice_nodes)
                self._param_wt = apply_to_container(self._param_wt, lambda x: x.to(self.weights.device), keep_dtype=True)
            t.params = self._param_wt
        return t

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        normal: torch.Tensor,
        view: torch.Tensor,
        tangent: Optional[torch.Tensor] = None,
        params: ParamsLike = None,
        mask: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """Outgoing radiance ``(B, 3, H, W)``.

        Parameters
        ----------
        normal, view : Tensor, shape (B, 3, H, W)
            World-space unit normals and directions toward the eye.
        tangent : Tensor, shape (B, 3, H, W), optional
            Required for anisotropic BRDFs (x axis of the local frame; made orthogonal to ``normal``).
        params : dict, optional
            ``{brdf.param_name: float or (B, 1, H, W) map}`` (within ``brdf.param_range``) and/or
            ``{"albedo": float or (B, 1 or 3, H, W) map}`` multiplying the result.
        mask : bool Tensor, shape (B, 1, H, W), optional
            Pixels to shade; others are 0 and their normals are not checked.
        """
        if self._env is None:
            raise RuntimeError("call prefilter(env) before shading")
        with_param = isinstance(params, dict) and self.brdf.param_name is not None and self.brdf.param_name in params
        return shade_prefiltered(self._env, self.tables(with_param), normal, view, tangent, params, mask,
                                 lookup=self.lookup, backend=self.backend, chunk=self.chunk,
                                 residual_samples=self.residual_samples)


_DEFAULTS = dict(view_samples=64, azimuth_samples=16, param_samples=16, table_scale=None, lookup="table",
                 interpolation="quadratic",
                 chunk=16384, backend="auto", param_range=None, slice_nodes=None, light_block="auto",
                 residual_samples="auto")


def _check_options(brdf: BRDF, order: int, lights: int, **opts) -> dict:
    """The validated arguments of :class:`SphericalIFD` / :func:`spherical_ifd`, by attribute name."""
    unknown = set(opts) - set(_DEFAULTS)
    if unknown:
        raise TypeError(f"unexpected keyword arguments {sorted(unknown)}; known: {sorted(_DEFAULTS)}")
    o = {**_DEFAULTS, **opts}
    if not isinstance(brdf, BRDF):
        raise TypeError(f"brdf must be a torch_ifd.sphere BRDF (Lambert, GGX, ...), got {type(brdf).__name__}")
    if o["lookup"] not in ("table", "sh"):
        raise ValueError(f"lookup must be 'table' or 'sh', got {o['lookup']!r}")
    if o["interpolation"] not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {o['interpolation']!r}")
    block = o["light_block"] if o["light_block"] == "auto" else check_int(o["light_block"], "light_block", minimum=1)
    lights = check_int(lights, "lights", minimum=0)
    samples = _resolve_residual_samples(o["residual_samples"], brdf, lights, o["lookup"])
    return dict(
        brdf=brdf,
        order=check_int(order, "order", minimum=1, maximum=MAX_IFD_ORDER),
        lights=lights,
        view_samples=check_int(o["view_samples"], "view_samples", minimum=2),
        azimuth_samples=check_int(o["azimuth_samples"], "azimuth_samples", minimum=2),
        param_samples=check_int(o["param_samples"], "param_samples", minimum=2),
        interpolation=o["interpolation"],
        table_scale=float(DEFAULT_TABLE_SCALE[o["interpolation"]] if o["table_scale"] is None
                          else check_real(o["table_scale"], "table_scale", minimum=1.0)),
        lookup=o["lookup"],
        backend=check_backend(o["backend"]),
        param_range=_check_param_range_arg(o["param_range"], brdf),
        chunk=check_int(o["chunk"], "chunk", minimum=1),
        light_block=block,
        slice_nodes=None if o["slice_nodes"] is None else check_int(o["slice_nodes"], "slice_nodes", minimum=4),
        residual_samples=samples,
    )


def _resolve_residual_samples(residual_samples, brdf: BRDF, lights: int, lookup: str) -> int:
    """The directions per pixel of the detail correction that ``residual_samples`` asks for.

    ``"auto"``: :func:`~.residual.auto_residual_samples` of the BRDF where the correction applies and
    pays: a GGX-type lobe, ``lights > 0`` (without lights the residual keeps the map's bright sources,
    whose few samples would be noisy, and ``lights=0`` is plain band-limited IFD) and table lookups
    (``lookup="sh"`` is the exact band-limited check path). Otherwise 0.
    """
    if isinstance(residual_samples, str):
        if residual_samples != "auto":
            raise ValueError(f"residual_samples must be 'auto' or an int >= 0, got {residual_samples!r}")
        return auto_residual_samples(brdf) if lights > 0 and lookup == "table" else 0
    samples = check_int(residual_samples, "residual_samples", minimum=0)
    if samples and not supports_detail(brdf):
        raise ValueError(f"residual_samples > 0 needs a GGX or AnisotropicGGX lobe (alone or in a sum with smooth "
                         f"lobes), got {brdf!r}; pass residual_samples=0")
    return samples


def _check_param_range_arg(param_range, brdf: BRDF) -> Tuple[float, float]:
    if param_range is None:
        return tuple(brdf.param_range)
    if len(param_range) != 2:
        raise ValueError(f"param_range must be (low, high), got {param_range!r}")
    lo = check_real(param_range[0], "param_range[0]", minimum=0.0, strict_minimum=brdf.param_log)
    hi = check_real(param_range[1], "param_range[1]", minimum=lo, strict_minimum=True)
    return (lo, hi)


def _light_block_for(light_block, brdf: BRDF, height: int, residual_samples: int = 0) -> int:
    """Size of the light clusters (see ``SphericalIFD(light_block=...)``)."""
    if light_block != "auto":
        if height % light_block:
            raise ValueError(f"light_block {light_block} must divide the map height {height}")
        return light_block
    # with residual samples the bands' misses are corrected, and what remains is the point-light
    # approximation of each cluster: smaller clusters (measured: courtyard, 96 samples, 0.94% -> 0.81%)
    width = float(brdf.lobe_width(brdf.default_param())) / (6 if residual_samples else 3)
    b = 1
    while height % (2 * b) == 0 and 2 * b * math.pi / height <= width:
        b *= 2
    return b


def spherical_ifd(
    env: torch.Tensor,
    normal: torch.Tensor,
    view: torch.Tensor,
    brdf: BRDF,
    order: int = 12,
    lights: int = 256,
    tangent: Optional[torch.Tensor] = None,
    params: ParamsLike = None,
    mask: Optional[torch.Tensor] = None,
    **kwargs,
) -> torch.Tensor:
    """Functional form of :class:`SphericalIFD` (same arguments): tabulates, prefilters and shades once.

    Builds the tables (:func:`build_shading_tables`) and the environment
    (:func:`prefilter_environment`) and calls :func:`shade_prefiltered`; keep a
    :class:`SphericalIFD` to shade many G-buffers with one BRDF and map.
    """
    o = _check_options(brdf, order, lights, **kwargs)
    with_param = isinstance(params, dict) and brdf.param_name is not None and brdf.param_name in params
    tables = build_shading_tables(brdf, o["order"], o["view_samples"], o["azimuth_samples"],
                                  o["param_samples"] if with_param else None, o["param_range"], o["slice_nodes"])
    check_envmap(env)
    block = _light_block_for(o["light_block"], brdf, env.shape[1], o["residual_samples"])
    pre = prefilter_environment(env, o["order"], o["lights"], block, o["lookup"], o["table_scale"], o["interpolation"],
                                o["residual_samples"] > 0)
    return shade_prefiltered(pre, tables, normal, view, tangent, params, mask, lookup=o["lookup"],
                             backend=o["backend"], chunk=o["chunk"], residual_samples=o["residual_samples"])


def shade_reference(
    env: torch.Tensor,
    normal: torch.Tensor,
    view: torch.Tensor,
    brdf: BRDF,
    tangent: Optional[torch.Tensor] = None,
    params: ParamsLike = None,
    mask: Optional[torch.Tensor] = None,
    budget: int = 2**21,
) -> torch.Tensor:
    """Brute-force quadrature over every texel with the BRDF's ``eval`` (the ground truth):

    .. math:: L = \\sum_{ij} E_{ij}\\,\\rho(R\\omega_{ij}, R\\omega_o)\\max(n\\cdot\\omega_{ij}, 0)\\,\\Omega_{ij}

    with exact texel solid angles :math:`\\Omega_{ij}`. Cost O(pixels × texels). Negative texels are
    clamped to 0 like in ``SphericalIFD.prefilter``.
    """
    check_envmap(env)
    b = brdf
    _check_gbuffer(normal, view, tangent, mask, need_tangent=not b.isotropic)
    dtype = normal.dtype
    B, _, H, W = normal.shape
    e = clean_envmap(env).to(dtype)
    h = e.shape[1]
    dirs = envmap_directions(h, dtype=dtype, device=normal.device).reshape(-1, 3)
    rad = (e * envmap_solid_angles(h, dtype=dtype, device=normal.device)[None, :, None]).reshape(3, -1).T  # (T, 3)
    keep = rad.abs().sum(-1) > 0
    dirs, rad = dirs[keep], rad[keep]
    n, v = _pixels(normal), _pixels(view)
    t = None if tangent is None else _pixels(tangent)
    p = None
    if params is not None and b.param_name in params:
        pm = check_scalar_or_map(params[b.param_name], "param", normal, positive=True)
        if not isinstance(pm, torch.Tensor):
            pm = torch.full((1, 1, H, W), pm, dtype=dtype, device=normal.device)
        p = _pixels(pm.expand(B, 1, H, W))[:, 0]
    x, y, wo = local_frames(n, v, t)
    T = dirs.shape[0]
    per = max(1, budget // max(T, 1))
    out = []
    for s0 in range(0, n.shape[0], per):
        sl = slice(s0, s0 + per)
        wi = torch.stack([x[sl] @ dirs.T, y[sl] @ dirs.T, n[sl] @ dirs.T], -1)
        rho = b.eval(wi, wo[sl, None, :], None if p is None else p[sl, None])
        rc = rho * wi[..., 2:3].clamp_min(0)
        val = rc[..., 0] @ rad if rc.shape[-1] == 1 else torch.einsum("pkc,kc->pc", rc, rad)
        out.append(torch.where((wo[sl, 2] > 0)[:, None], val, torch.zeros((), dtype=dtype)))
    res = torch.cat(out).reshape(B, H, W, 3).permute(0, 3, 1, 2)
    if mask is not None:
        res = res * mask
    if params is not None and "albedo" in params:
        res = res * params["albedo"]
    return res
