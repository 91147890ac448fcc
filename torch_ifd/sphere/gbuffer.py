"""Small G-buffer helpers: a unit sphere and a height field seen by an orthographic camera.

Both return world-space unit ``normal``, ``view`` (toward the eye) and ``tangent`` maps of shape
``(1, 3, H, W)`` and a bool ``mask`` ``(1, 1, H, W)``; background pixels hold valid unit vectors
(normal = view) so that they pass validation, and should be skipped with ``mask=``.
"""
from __future__ import annotations

from typing import Dict, Sequence

import torch

from .._checks import check_image, check_int, check_real

__all__ = ["sphere_gbuffer", "heightfield_gbuffer", "camera_basis"]


def camera_basis(eye: Sequence[float], dtype=torch.float64):
    """Orthonormal camera basis for an orthographic camera looking at the origin from direction ``eye``.

    Returns ``(e, right, up)``: ``e`` unit toward the eye; ``up`` is world +z made orthogonal to ``e``
    (+x if ``e`` is vertical); ``right = up x e`` so that image columns run along ``right`` and rows
    downward along ``-up``.
    """
    e = torch.tensor(list(eye), dtype=dtype)
    if e.shape != (3,) or float(e.norm()) == 0:
        raise ValueError(f"eye must be a non-zero 3-vector, got {list(eye)}")
    e = e / e.norm()
    up = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    if abs(float(e @ up)) > 0.999:
        up = torch.tensor([1.0, 0.0, 0.0], dtype=dtype)
    up = up - (up @ e) * e
    up = up / up.norm()
    right = torch.linalg.cross(up, e)
    return e, right, up


def sphere_gbuffer(size: int, eye: Sequence[float] = (0.0, -1.0, 0.0), dtype: torch.dtype = torch.float64) -> Dict[str, torch.Tensor]:
    """G-buffer of a unit sphere filling a ``size x size`` orthographic view from direction ``eye``.

    The tangent is the direction of increasing azimuth about world +z (``z x n``; +x at the poles).
    """
    size = check_int(size, "size", minimum=1)
    e, right, up = camera_basis(eye, dtype)
    c = (torch.arange(size, dtype=dtype) + 0.5) / size * 2 - 1
    u = c[None, :].expand(size, size)
    v = -c[:, None].expand(size, size)
    r2 = u * u + v * v
    mask = r2 < 1
    w = torch.sqrt((1 - r2).clamp_min(0))
    n = u[..., None] * right + v[..., None] * up + w[..., None] * e
    n = torch.where(mask[..., None], n, e.expand_as(n))
    n = n / n.norm(dim=-1, keepdim=True)
    zaxis = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    t = torch.linalg.cross(zaxis.expand_as(n), n)
    tn = t.norm(dim=-1, keepdim=True)
    t = torch.where(tn > 1e-9, t / tn.clamp_min(1e-30), torch.tensor([1.0, 0.0, 0.0], dtype=dtype))
    t = torch.where(mask[..., None], t, right.expand_as(t))
    view = e.expand_as(n)
    perm = lambda a: a.permute(2, 0, 1)[None].contiguous()  # noqa: E731
    return {"normal": perm(n), "view": perm(view), "tangent": perm(t), "mask": mask[None, None]}


def heightfield_gbuffer(
    height: torch.Tensor, spacing: float = 1.0, eye: Sequence[float] = (0.0, 0.0, 1.0)
) -> Dict[str, torch.Tensor]:
    """G-buffer of a height field ``z = h(x, y)`` sampled on a grid (x along columns, y along rows).

    Parameters
    ----------
    height : Tensor, shape (B, 1, H, W)
    spacing : float
        Grid step in the same unit as the heights.
    eye : 3-vector
        Direction toward the (orthographic) eye, the same for every pixel.

    Returns
    -------
    dict with ``normal`` ``(B, 3, H, W)`` from central differences,
    :math:`n \\propto (-h_x, -h_y, 1)`, ``tangent`` (the surface's x direction, :math:`(1, 0, h_x)`
    normalised), ``view`` and ``mask`` (pixels facing the eye).
    """
    check_image(height, "height", finite=True)
    if height.shape[1] != 1:
        raise ValueError(f"height must have shape (B, 1, H, W), got shape {tuple(height.shape)}")
    spacing = check_real(spacing, "spacing", minimum=0.0, strict_minimum=True)
    hp = torch.nn.functional.pad(height, (1, 1, 1, 1), mode="replicate")
    hx = (hp[..., 1:-1, 2:] - hp[..., 1:-1, :-2]) / (2 * spacing)
    hy = (hp[..., 2:, 1:-1] - hp[..., :-2, 1:-1]) / (2 * spacing)
    n = torch.cat([-hx, -hy, torch.ones_like(hx)], 1)
    n = n / n.norm(dim=1, keepdim=True)
    t = torch.cat([torch.ones_like(hx), torch.zeros_like(hx), hx], 1)
    t = t / t.norm(dim=1, keepdim=True)
    e = torch.tensor(list(eye), dtype=height.dtype, device=height.device)
    if e.shape != (3,) or float(e.norm()) == 0:
        raise ValueError(f"eye must be a non-zero 3-vector, got {list(eye)}")
    e = (e / e.norm()).reshape(1, 3, 1, 1).expand_as(n).contiguous()
    mask = (n * e).sum(1, keepdim=True) > 0
    return {"normal": n, "view": e, "tangent": t, "mask": mask}
