"""Small G-buffer helpers: a unit sphere and a height field seen by an orthographic camera.

Both return world-space unit ``normal``, ``view`` (toward the eye) and ``tangent`` maps of shape
``(1, 3, H, W)`` and a bool ``mask`` ``(1, 1, H, W)``; background pixels hold valid unit vectors
(normal = view) so that they pass validation, and should be skipped with ``mask=``.
"""
from __future__ import annotations

import math
from typing import Dict, Optional, Sequence

import torch

from .._checks import check_image, check_int, check_real

__all__ = ["sphere_gbuffer", "heightfield_gbuffer", "camera_basis", "eye_direction", "decode_normal_map", "normal_map_gbuffer"]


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


def eye_direction(azimuth: float, elevation: float) -> tuple:
    """Unit direction toward an eye at ``azimuth`` (degrees about +z from +x) and ``elevation`` (degrees above the horizon).

    >>> [round(c, 6) for c in eye_direction(90, 0)]
    [0.0, 1.0, 0.0]
    """
    a, e = math.radians(check_real(azimuth, "azimuth")), math.radians(check_real(elevation, "elevation", -90.0, 90.0))
    return (math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e))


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


def decode_normal_map(image: torch.Tensor, convention: str = "opengl", encoded: Optional[bool] = None,
                      tolerance: float = 0.25, name: str = "normal map") -> torch.Tensor:
    """Unit tangent-space normals ``(B, 3, H, W)`` of a normal-map image.

    Parameters
    ----------
    image : Tensor, shape (B, C, H, W), C >= 3
        RGB(A) normal map as read by :func:`torch_ifd.io.read_image` (alpha ignored). Channels are
        x (right), y and z (out of the surface).
    convention : {"opengl", "directx"}
        Green channel direction: ``"opengl"`` (+y up: Blender, glTF, Substance "OpenGL") or
        ``"directx"`` (+y down: Unreal, 3ds Max); ``"directx"`` flips y.
    encoded : bool, optional
        True: the values are ``(n + 1) / 2`` in ``[0, 1]`` (8/16-bit files), decoded as ``2 v - 1``.
        False: the values are ``n`` itself (float files in ``[-1, 1]``). Default: False when the
        image has a negative value, True otherwise.
    tolerance : float
        Decoded vectors must have length ``1 +- tolerance`` (quantisation and resampling leave
        them a little off); they are then normalised.

    Raises
    ------
    ValueError
        Fewer than 3 channels, NaN/Inf, an unknown ``convention``, or a pixel whose decoded length
        is off by more than ``tolerance`` (not a normal map, or float values in the wrong range).

    Examples
    --------
    >>> flat = torch.tensor([0.5, 0.5, 1.0]).reshape(1, 3, 1, 1)
    >>> decode_normal_map(flat).flatten().tolist()
    [0.0, 0.0, 1.0]
    """
    check_image(image, name, finite=True)
    if image.shape[1] < 3:
        raise ValueError(f"{name} must have RGB channels (x, y, z), got {image.shape[1]} channel(s)")
    if convention not in ("opengl", "directx"):
        raise ValueError(f"convention must be 'opengl' or 'directx', got {convention!r}")
    tolerance = check_real(tolerance, "tolerance", minimum=0.0)
    rgb = image[:, :3]
    if encoded is None:
        encoded = not bool((rgb < 0).any())
    n = 2 * rgb - 1 if encoded else rgb
    if convention == "directx":
        n = n * torch.tensor([1.0, -1.0, 1.0], dtype=n.dtype, device=n.device).reshape(1, 3, 1, 1)
    length = n.norm(dim=1, keepdim=True)
    bad = (length - 1).abs() > tolerance
    if bool(bad.any()):
        count = int(bad.sum())
        raise ValueError(
            f"{name}: {count} of {bad.numel()} pixels do not decode to unit vectors (lengths in "
            f"[{float(length[bad].min()):.3g}, {float(length[bad].max()):.3g}], allowed 1 +- {tolerance:g}; decoded as "
            f"{'2 v - 1' if encoded else 'stored values'}): is it a normal map (not a height, bump or colour map)?"
        )
    return n / length


def normal_map_gbuffer(normals: torch.Tensor, eye: Sequence[float] = (0.0, -1.0, 0.0)) -> Dict[str, torch.Tensor]:
    """G-buffer of a flat surface with tangent-space ``normals`` ``(B, 3, H, W)`` seen straight on.

    The surface faces the orthographic eye in direction ``eye``; image columns run along the
    camera's ``right`` and rows down its ``up`` (:func:`camera_basis`), so tangent x is right, y is
    up and z toward the eye: the world normal is ``x right + y up + z eye``. With the default eye
    this is the camera of :func:`sphere_gbuffer`, so a flat map shades like the sphere's centre
    and the normal map of a sphere like the sphere.

    Returns
    -------
    dict with ``normal``, ``view`` (``eye``), ``tangent`` (``right``), each ``(B, 3, H, W)``, and
    ``mask`` (pixels whose normal faces the eye).
    """
    check_image(normals, "normals", finite=True)
    if normals.shape[1] != 3:
        raise ValueError(f"normals must have shape (B, 3, H, W), got shape {tuple(normals.shape)}")
    e, right, up = camera_basis(eye, normals.dtype)
    basis = torch.stack([right, up, e], 1).to(normals.device)  # columns: world images of tangent x, y, z
    n = torch.einsum("ij,bjhw->bihw", basis, normals)
    n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-30)
    view = e.to(normals.device).reshape(1, 3, 1, 1).expand_as(n).contiguous()
    tangent = right.to(normals.device).reshape(1, 3, 1, 1).expand_as(n).contiguous()
    mask = (n * view).sum(1, keepdim=True) > 0
    return {"normal": n, "view": view, "tangent": tangent, "mask": mask}
