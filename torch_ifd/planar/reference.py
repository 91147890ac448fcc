r"""Exact (brute-force) spatially varying filtering, the oracle IFD is measured against.

For every output pixel ``x`` the transformed filter is evaluated on the pixel grid around it and
correlated with the image:

.. math:: F(x) = \sum_y f(y)\, g_{T_x}(y - x), \qquad
          g_{T_x}(r) = \frac{1}{k(x)^2}\, g\!\left(\frac{R_{\theta(x)}^{-1} r}{k(x)}\right)

with ``g`` a continuous function of the canonical-frame coordinates ``(u, v)`` (pixels). This costs
the filter's area per pixel — use it on small images or on a few sample points. Borders reflect
about the outermost pixel centres, as in :mod:`torch_ifd.planar.filter`.
"""
from __future__ import annotations

import math
from typing import Callable, Optional, Union

import torch

from .._checks import check_image, check_int, check_real, check_scalar_or_map
from .prefilter import reflect_pad

__all__ = ["exact_filter2d", "anisotropic_gaussian_fn", "gaussian_derivative_fn", "kernel_fn_from_tensor"]

KernelFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def anisotropic_gaussian_fn(sigma_u: float, sigma_v: Optional[float] = None) -> KernelFn:
    """Continuous unit-integral anisotropic Gaussian ``g(u, v)`` (``sigma_u`` along the filter's +x)."""
    su = check_real(sigma_u, "sigma_u", minimum=0.0, strict_minimum=True)
    sv = su if sigma_v is None else check_real(sigma_v, "sigma_v", minimum=0.0, strict_minimum=True)

    def g(u, v):
        return torch.exp(-0.5 * ((u / su) ** 2 + (v / sv) ** 2)) / (2 * math.pi * su * sv)

    return g


def gaussian_derivative_fn(sigma_u: float, sigma_v: Optional[float] = None, order: str = "xx") -> KernelFn:
    """Continuous derivative (``order`` in x, y, xx, xy, yy, along the filter's axes) of the unit-integral Gaussian."""
    su = check_real(sigma_u, "sigma_u", minimum=0.0, strict_minimum=True)
    sv = su if sigma_v is None else check_real(sigma_v, "sigma_v", minimum=0.0, strict_minimum=True)
    G = anisotropic_gaussian_fn(su, sv)
    factors = {
        "x": lambda u, v: -u / su**2,
        "y": lambda u, v: -v / sv**2,
        "xx": lambda u, v: u**2 / su**4 - 1 / su**2,
        "xy": lambda u, v: u * v / (su**2 * sv**2),
        "yy": lambda u, v: v**2 / sv**4 - 1 / sv**2,
    }
    if order not in factors:
        raise ValueError(f"order must be one of {tuple(factors)}, got {order!r}")
    f = factors[order]
    return lambda u, v: f(u, v) * G(u, v)


def kernel_fn_from_tensor(kernel: torch.Tensor) -> KernelFn:
    """Bilinear interpolant of a sampled ``(K, K)`` kernel (zero outside), as a function of (u, v)."""
    k = kernel.to(torch.float64)
    K_y, K_x = k.shape
    cy, cx = K_y // 2, K_x // 2

    def g(u, v):
        grid = torch.stack([(u + cx) * 2 / max(K_x - 1, 1) - 1, (v + cy) * 2 / max(K_y - 1, 1) - 1], -1)
        flat = grid.reshape(1, 1, -1, 2).to(k.dtype)
        vals = torch.nn.functional.grid_sample(k[None, None], flat, align_corners=True, padding_mode="zeros")
        return vals.reshape(u.shape).to(u.dtype)

    return g


def exact_filter2d(
    image: torch.Tensor,
    kernel_fn: KernelFn,
    radius: int,
    angle: Union[float, torch.Tensor] = 0.0,
    scale: Union[float, torch.Tensor] = 1.0,
    pixels: Optional[torch.Tensor] = None,
    max_chunk_elements: int = 2**24,
) -> torch.Tensor:
    """Brute-force correlation with the filter transformed per pixel (float64 recommended).

    Parameters
    ----------
    image : Tensor, shape (B, C, H, W)
    kernel_fn : callable ``g(u, v)`` of canonical-frame pixel coordinates (vectorised)
    radius : int, half-width of the window evaluated around each pixel (at the largest scale)
    angle, scale : float or Tensor of shape (B|1, 1, H, W)
    pixels : Tensor of shape (P, 2) of integer (x, y) pixels, optional; only those are computed
    max_chunk_elements : int, memory bound (window values held at once)

    Returns
    -------
    Tensor, shape (B, C, H, W), or (B, C, P) when ``pixels`` is given
    """
    check_image(image, "image")
    radius = check_int(radius, "radius", minimum=0)
    B, C, H, W = image.shape
    like = image[:, :1]
    angle = check_scalar_or_map(angle, "angle", like)
    scale = check_scalar_or_map(scale, "scale", like, positive=True)
    dt, dev = image.dtype, image.device
    if pixels is None:
        ys, xs = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
        pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], 1)
    else:
        pix = pixels.long().to(dev)
    R = radius
    padded = reflect_pad(image, R, R)  # (B, C, H + 2R, W + 2R)
    off = torch.arange(-R, R + 1, dtype=dt, device=dev)
    ry, rx = torch.meshgrid(off, off, indexing="ij")
    rx, ry = rx.reshape(1, -1), ry.reshape(1, -1)
    win = (2 * R + 1) ** 2
    chunk = max(1, max_chunk_elements // win)
    out = torch.empty(B, C, pix.shape[0], dtype=dt, device=dev)
    iy_off = torch.arange(2 * R + 1, device=dev).view(-1, 1)
    ix_off = torch.arange(2 * R + 1, device=dev).view(1, -1)

    def per_pixel(v, b, sel):
        if isinstance(v, torch.Tensor):
            vb = v[b if v.shape[0] > 1 else 0, 0]
            return vb[sel[:, 1], sel[:, 0]].reshape(-1, 1).to(dt)
        return torch.full((sel.shape[0], 1), float(v), dtype=dt, device=dev)

    for b in range(B):
        for start in range(0, pix.shape[0], chunk):
            sel = pix[start:start + chunk]
            a, k = per_pixel(angle, b, sel), per_pixel(scale, b, sel)
            c, s = torch.cos(a), torch.sin(a)
            # canonical coordinates of the window offsets r: (u, v) = R(-a) r / k
            u = (c * rx + s * ry) / k
            v = (-s * rx + c * ry) / k
            g = kernel_fn(u, v) / (k * k)  # (n, win)
            rows = sel[:, 1].view(-1, 1, 1) + iy_off  # padded coordinates of the window
            cols = sel[:, 0].view(-1, 1, 1) + ix_off
            patch = padded[b][:, rows, cols].reshape(C, sel.shape[0], win)
            out[b, :, start:start + sel.shape[0]] = (patch * g.unsqueeze(0)).sum(-1)
    return out.reshape(B, C, H, W) if pixels is None else out
