"""The pixels of a G-buffer as shading reads them: validation, flattening, local frames, parameters.

Shared by the IFD shader (:mod:`.shading`), the brute-force reference (:func:`.shading.shade_reference`)
and inverse rendering (:mod:`.inverse`).
"""
from __future__ import annotations

import math
from typing import Dict, Optional, Tuple, Union

import torch

from .._backends import is_compiling
from .._checks import check_finite, check_image, check_scalar_or_map
from .brdf import BRDF

__all__ = ["ParamsLike", "check_unit", "check_gbuffer", "pixels", "local_frames", "check_params", "param_map_of",
           "param_coord"]

ParamsLike = Optional[Dict[str, Union[float, torch.Tensor]]]


def check_unit(x: torch.Tensor, name: str, mask: Optional[torch.Tensor], tol: float = 1e-3) -> None:
    """Refuse ``x`` unless it holds finite unit vectors (within ``tol``) along dim 1 where ``mask`` is set."""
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


def check_gbuffer(normal, view, tangent, mask, need_tangent: bool, units: bool = True):
    """Validate a G-buffer's maps: shapes, unit normals and views, a tangent not parallel to the normal.

    ``units=False``: leave the unit-norm checks of normal and view to the caller (``shade_prefiltered``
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
        check_unit(normal, "normal", mask)
        check_unit(view, "view", mask)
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


def pixels(x: torch.Tensor) -> torch.Tensor:
    """``(B, C, H, W)`` -> ``(B H W, C)``, pixels in row-major order."""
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


def check_params(params, b: BRDF, normal: torch.Tensor, param_range) -> Tuple[Optional[torch.Tensor], object]:
    """(param map (B, 1, H, W) or None, albedo float / map or None) of ``forward(params=...)``."""
    if params is None:
        return None, None
    if not isinstance(params, dict):
        raise TypeError(f"params must be a dict of per-pixel maps, got {type(params).__name__}")
    allowed = {"albedo"} | ({b.param_name} if b.param_name else set())
    for key in params:
        if key not in allowed:
            raise ValueError(f"params keys must be among {sorted(allowed)} for {type(b).__name__}, got {key!r}")
    param_map = None
    if b.param_name in params:
        param_map = param_map_of(params[b.param_name], f"params[{b.param_name!r}]", normal,
                                 lambda m: _check_param_range(m, b.param_name, param_range))
    return param_map, (_check_albedo(params["albedo"], normal) if "albedo" in params else None)


def param_map_of(value, name: str, normal: torch.Tensor, check=None) -> torch.Tensor:
    """A BRDF parameter (float or map, > 0) as a ``(B, 1, H, W)`` map like ``normal``; ``check(value)``
    runs on the validated value before it is broadcast."""
    B, _, H, W = normal.shape
    param_map = check_scalar_or_map(value, name, normal, positive=True)
    if check is not None:
        check(param_map)
    if not isinstance(param_map, torch.Tensor):
        param_map = torch.full((1, 1, H, W), param_map, dtype=normal.dtype, device=normal.device)
    return param_map.expand(B, 1, H, W)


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


def param_coord(p: torch.Tensor, tables) -> torch.Tensor:
    """Parameter values as fractions ``[0, 1]`` of the tabulated range (geometric for ``param_log``)."""
    lo, hi = tables.param_range
    return (torch.log(p / lo) / math.log(hi / lo)) if tables.brdf.param_log else (p - lo) / (hi - lo)
