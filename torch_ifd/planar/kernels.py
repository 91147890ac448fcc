"""Analytic 2D filter kernels in the canonical frame, and validation of user kernels.

Every kernel is returned as an odd-sized ``(K, K)`` tensor indexed ``[row = y, col = x]`` with its centre
at ``(K // 2, K // 2)``; pixel centres sit at integer coordinates, ``x`` runs along columns and ``y``
down the rows (see the Conventions page, ``docs/conventions.rst``). ``sigma_u`` is the extent along
the filter's ``+x`` axis, ``sigma_v`` along ``+y``; the optional ``angle`` (radians) rotates the
filter's ``+x`` axis toward ``+y`` exactly as the ``angle`` of :func:`torch_ifd.planar.ifd_filter2d`
does, so ``anisotropic_gaussian(su, sv, angle=a)`` is the oracle for filtering with ``anisotropic_gaussian(su, sv)`` at angle ``a``.

How each kernel is computed:

* Gaussians and their derivatives are **point sampled** at pixel centres. The Gaussian is then
  normalised to unit sum; a derivative is the analytic polynomial factor times that unit-sum sampled
  Gaussian (so it is exactly the derivative of the continuous unit-integral Gaussian up to the
  sampling normalisation, which is ``1 + O(exp(-2 pi^2 sigma^2))``).
* ``disk``, ``box`` and ``motion_line`` are **area averaged**: each pixel holds the fraction of its
  unit square covered by the shape (exact for the axis-aligned box, 32 x 32 supersampling for the
  others), then the kernel is normalised to unit sum.
"""
from __future__ import annotations

import math
from typing import Optional

import torch

from .._checks import check_dtype, check_finite, check_floating, check_int, check_real, check_tensor

__all__ = [
    "anisotropic_gaussian",
    "gaussian_derivative",
    "disk",
    "box",
    "motion_line",
    "check_kernel",
]

_DERIVATIVE_ORDERS = ("x", "y", "xx", "xy", "yy")
_SUPERSAMPLE = 32
#: largest kernel side: a 4095 x 4095 float64 kernel takes 128 MiB, its construction a few times that
MAX_KERNEL_SIZE = 4095
#: pixels supersampled at once by the area-averaged kernels (bounds their temporaries to ~64 MiB)
_COVERAGE_CHUNK = 2048


def _size(size: Optional[int], radius: float, name: str = "size", what: str = "the kernel's extent") -> int:
    """Odd kernel size: the given one (validated) or ``2 * ceil(radius) + 1``, at most :data:`MAX_KERNEL_SIZE`."""
    if size is None:
        if not radius <= (MAX_KERNEL_SIZE - 1) // 2:
            raise ValueError(
                f"{what} needs a {2 * math.ceil(radius) + 1:.0f}-pixel kernel, over the largest supported size "
                f"{MAX_KERNEL_SIZE}; pass a smaller value or an explicit size"
            )
        return 2 * int(math.ceil(radius - 1e-9)) + 1
    size = check_int(size, name, minimum=1, maximum=MAX_KERNEL_SIZE)
    if size % 2 == 0:
        raise ValueError(f"{name} must be odd so the kernel has a centre pixel, got {size}")
    return size


def _grid(size: int, dtype: torch.dtype) -> tuple:
    """Pixel-centre coordinates (x, y), each (K, K), centred on the middle pixel."""
    r = torch.arange(size, dtype=torch.float64) - size // 2
    y, x = torch.meshgrid(r, r, indexing="ij")
    return x, y


def _canonical(x: torch.Tensor, y: torch.Tensor, angle: float) -> tuple:
    """Coordinates in the filter's canonical frame: (u, v) = R(angle)^T (x, y)."""
    if angle == 0.0:
        return x, y
    c, s = math.cos(angle), math.sin(angle)
    return c * x + s * y, -s * x + c * y


def _sigmas(sigma_u, sigma_v) -> tuple:
    sigma_u = check_real(sigma_u, "sigma_u", minimum=0.0, strict_minimum=True)
    sigma_v = sigma_u if sigma_v is None else check_real(sigma_v, "sigma_v", minimum=0.0, strict_minimum=True)
    return sigma_u, sigma_v


def _rotated_radius(half_u: float, half_v: float, angle: float) -> float:
    """Half-width of the axis-aligned box that holds a (half_u, half_v) box rotated by angle."""
    c, s = abs(math.cos(angle)), abs(math.sin(angle))
    return max(c * half_u + s * half_v, s * half_u + c * half_v)


def anisotropic_gaussian(
    sigma_u: float,
    sigma_v: Optional[float] = None,
    size: Optional[int] = None,
    dtype: torch.dtype = torch.float64,
    angle: float = 0.0,
) -> torch.Tensor:
    r"""Anisotropic Gaussian, point sampled and normalised to unit sum.

    .. math:: g(x, y) \propto \exp\!\left(-\frac{u^2}{2\sigma_u^2} - \frac{v^2}{2\sigma_v^2}\right),
              \quad (u, v) = R(\theta)^T (x, y)

    Parameters
    ----------
    sigma_u : float
        Standard deviation along the filter's ``+x`` axis, pixels (> 0).
    sigma_v : float, optional
        Standard deviation along ``+y``, pixels (> 0); ``sigma_u`` when omitted (isotropic).
    size : int, optional
        Odd kernel size ``K``; default ``2 * ceil(4 * max(sigma_u, sigma_v)) + 1``.
    dtype : torch.dtype
        Floating dtype of the result (float64 by default).
    angle : float
        Rotation of the filter's ``+x`` axis toward ``+y``, radians (0: canonical frame).

    Returns
    -------
    Tensor
        ``(K, K)`` kernel with unit sum.

    Examples
    --------
    >>> anisotropic_gaussian(8.0, 2.0).shape
    torch.Size([65, 65])
    """
    sigma_u, sigma_v = _sigmas(sigma_u, sigma_v)
    angle = check_real(angle, "angle")
    dtype = check_dtype(dtype)
    K = _size(size, _rotated_radius(4.0 * sigma_u, 4.0 * sigma_v, angle), what=f"sigma {max(sigma_u, sigma_v):g}")
    u, v = _canonical(*_grid(K, torch.float64), angle)
    g = torch.exp(-0.5 * ((u / sigma_u) ** 2 + (v / sigma_v) ** 2))
    return (g / g.sum()).to(dtype)


def gaussian_derivative(
    sigma_u: float,
    sigma_v: Optional[float] = None,
    order: str = "xx",
    size: Optional[int] = None,
    dtype: torch.dtype = torch.float64,
    angle: float = 0.0,
) -> torch.Tensor:
    r"""Analytic first or second derivative of the unit-integral anisotropic Gaussian.

    The derivative is taken along the filter's own axes (``x`` = ``u``, ``y`` = ``v``):

    .. math::
        \partial_u G = -\frac{u}{\sigma_u^2} G,\quad
        \partial_{uu} G = \left(\frac{u^2}{\sigma_u^4} - \frac{1}{\sigma_u^2}\right) G,\quad
        \partial_{uv} G = \frac{u v}{\sigma_u^2 \sigma_v^2} G

    with ``G`` the point-sampled unit-sum Gaussian of :func:`anisotropic_gaussian`.

    Parameters
    ----------
    sigma_u, sigma_v : float
        Standard deviations along ``+x`` and ``+y`` (pixels, > 0; ``sigma_v`` defaults to ``sigma_u``).
    order : {"x", "y", "xx", "xy", "yy"}
        Which derivative.
    size : int, optional
        Odd kernel size; default ``2 * ceil(5 * max(sigma_u, sigma_v)) + 1`` (derivatives have
        heavier tails than the Gaussian).
    dtype : torch.dtype
        Floating dtype of the result.
    angle : float
        Rotation of the filter's ``+x`` axis toward ``+y`` (radians).

    Returns
    -------
    Tensor
        ``(K, K)`` kernel. Correlating an image with it estimates the derivative of the
        Gaussian-smoothed image (for ``order="x"``: ``d/dx (f * G)`` up to sign convention of
        correlation, i.e. ``sum_y f(y) g(y - x) = -d/dx (f * G)(x)``).

    Raises
    ------
    ValueError
        When a sigma is so small that the sampled derivative (``~ 1 / sigma**2``) overflows the
        requested dtype.

    Examples
    --------
    >>> gaussian_derivative(3.0, order="xy").shape
    torch.Size([31, 31])
    """
    sigma_u, sigma_v = _sigmas(sigma_u, sigma_v)
    if not isinstance(order, str) or order not in _DERIVATIVE_ORDERS:
        raise ValueError(f"order must be one of {_DERIVATIVE_ORDERS}, got {order!r}")
    angle = check_real(angle, "angle")
    dtype = check_dtype(dtype)
    K = _size(size, _rotated_radius(5.0 * sigma_u, 5.0 * sigma_v, angle), what=f"sigma {max(sigma_u, sigma_v):g}")
    u, v = _canonical(*_grid(K, torch.float64), angle)
    # normalised coordinates first: sigma**4 underflows to 0 for sigma < 1e-81 (NaN from 0 / 0)
    un, vn = u / sigma_u, v / sigma_v
    g = torch.exp(-0.5 * (un**2 + vn**2))
    g = g / g.sum()
    factor = {
        "x": -un / sigma_u,
        "y": -vn / sigma_v,
        "xx": (un**2 - 1.0) / sigma_u / sigma_u,
        "yy": (vn**2 - 1.0) / sigma_v / sigma_v,
        "xy": (un / sigma_u) * (vn / sigma_v),
    }[order]
    # 0 * inf where the Gaussian underflows far from a tiny sigma's centre: the product is 0
    out = torch.where(g == 0, torch.zeros_like(g), factor * g).to(dtype)
    if not bool(torch.isfinite(out).all()):
        raise ValueError(
            f"sigma_u={sigma_u:g}, sigma_v={sigma_v:g} is too small for a sampled derivative in {dtype}: "
            f"its values (~1 / sigma**2) overflow; use sigma >= {math.sqrt(1.0 / torch.finfo(dtype).max):.3g}"
        )
    return out


def _coverage(size: int, inside, angle: float = 0.0) -> torch.Tensor:
    """Fraction of each pixel's unit square where ``inside(u, v, 0)`` holds (supersampled).

    ``inside(u, v, pad)`` tests the shape grown by ``pad`` (shrunk for ``pad < 0``). A pixel whose
    centre lies in the shape shrunk by the half diagonal is covered entirely, one outside the shape
    grown by it not at all; only the pixels on the outline are supersampled, ``_COVERAGE_CHUNK`` at
    a time, so the temporaries stay bounded whatever the kernel size.
    """
    n = _SUPERSAMPLE
    sub = (torch.arange(n, dtype=torch.float64) + 0.5) / n - 0.5
    x, y = _grid(size, torch.float64)
    uc, vc = _canonical(x, y, angle)
    half_diagonal = math.sqrt(0.5) + 1e-9
    out = inside(uc, vc, -half_diagonal).to(torch.float64)
    edge = torch.nonzero((~inside(uc, vc, -half_diagonal) & inside(uc, vc, half_diagonal)).flatten(), as_tuple=True)[0]
    flat = out.view(-1)
    for start in range(0, edge.numel(), _COVERAGE_CHUNK):
        idx = edge[start:start + _COVERAGE_CHUNK]
        xs = x.reshape(-1)[idx][:, None, None] + sub[None, None, :]
        ys = y.reshape(-1)[idx][:, None, None] + sub[None, :, None]
        u, v = _canonical(xs.expand(-1, n, n), ys.expand(-1, n, n), angle)
        flat[idx] = inside(u, v, 0.0).to(torch.float64).mean(dim=(-1, -2))
    return out


def _unit_sum(k: torch.Tensor, what: str, dtype: torch.dtype) -> torch.Tensor:
    total = k.sum()
    if total <= 0:
        raise ValueError(f"{what} covers no pixel centre area; increase its size")
    return (k / total).to(dtype)


def disk(radius: float, size: Optional[int] = None, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Uniform disk of the given radius (pixels), area averaged, unit sum.

    Parameters
    ----------
    radius : float
        Disk radius in pixels (> 0).
    size : int, optional
        Odd kernel size; default ``2 * ceil(radius + 1) + 1``.

    Examples
    --------
    >>> disk(4.0).shape
    torch.Size([11, 11])
    """
    radius = check_real(radius, "radius", minimum=0.0, strict_minimum=True)
    dtype = check_dtype(dtype)
    K = _size(size, radius + 1.0, what=f"radius {radius:g}")

    def inside(u, v, pad):
        r = max(radius + pad, 0.0)
        return u * u + v * v <= r * r if radius + pad >= 0 else torch.zeros_like(u, dtype=torch.bool)

    return _unit_sum(_coverage(K, inside), "disk", dtype)


def box(
    width: float,
    height: Optional[float] = None,
    size: Optional[int] = None,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """Axis-aligned box ``width`` (along x) by ``height`` (along y) pixels, exact area average, unit sum.

    The box covers ``[-width/2, width/2] x [-height/2, height/2]``; each pixel holds the exact area of
    its unit square inside the box (so ``box(3)`` is the 3 x 3 mean filter).

    Examples
    --------
    >>> box(3.0)
    tensor([[0.1111, 0.1111, 0.1111],
            [0.1111, 0.1111, 0.1111],
            [0.1111, 0.1111, 0.1111]], dtype=torch.float64)
    """
    width = check_real(width, "width", minimum=0.0, strict_minimum=True)
    height = width if height is None else check_real(height, "height", minimum=0.0, strict_minimum=True)
    dtype = check_dtype(dtype)
    K = _size(size, max(max(width, height) / 2.0 - 0.5, 0.0), what=f"a {width:g} x {height:g} box")
    c = torch.arange(K, dtype=torch.float64) - K // 2

    def overlap(half: float) -> torch.Tensor:
        return (torch.clamp(c + 0.5, max=half) - torch.clamp(c - 0.5, min=-half)).clamp(min=0.0)

    return _unit_sum(torch.outer(overlap(height / 2.0), overlap(width / 2.0)), "box", dtype)


def motion_line(
    length: float,
    angle: float = 0.0,
    thickness: float = 1.0,
    size: Optional[int] = None,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """Motion-blur line: a centred segment of ``length`` x ``thickness`` pixels, area averaged, unit sum.

    Parameters
    ----------
    length : float
        Segment length in pixels (> 0), along the direction ``angle``.
    angle : float
        Direction of the segment, radians, rotating ``+x`` toward ``+y``.
    thickness : float
        Width of the segment across its direction (pixels, > 0).
    size : int, optional
        Odd kernel size; default holds the rotated segment plus a one-pixel margin.

    Examples
    --------
    >>> motion_line(9.0).shape
    torch.Size([13, 13])
    """
    length = check_real(length, "length", minimum=0.0, strict_minimum=True)
    angle = check_real(angle, "angle")
    thickness = check_real(thickness, "thickness", minimum=0.0, strict_minimum=True)
    dtype = check_dtype(dtype)
    K = _size(size, _rotated_radius(length / 2.0, thickness / 2.0, angle) + 1.0, what=f"length {length:g}")
    hl, ht = length / 2.0, thickness / 2.0

    def inside(u, v, pad):  # the rectangle grown or shrunk by pad along both of its axes
        return (u.abs() <= hl + pad) & (v.abs() <= ht + pad)

    return _unit_sum(_coverage(K, inside, angle), "motion_line", dtype)


def check_kernel(kernel: object, name: str = "kernel") -> torch.Tensor:
    """Validate a user filter and return it as a float64 tensor (same device, detached copy).

    A kernel must be a floating 2D tensor with odd height and width (so it has a centre pixel,
    which sits at ``(H // 2, W // 2)``), finite and not identically zero.

    Raises
    ------
    TypeError
        Not a tensor, or an integer/bool/complex dtype.
    ValueError
        Not 2D, an even or zero size, NaN/Inf values, or all zeros.
    """
    check_tensor(kernel, name)
    if kernel.is_complex():
        raise TypeError(f"{name} must be real with a floating dtype, got {kernel.dtype}")
    check_floating(kernel, name)
    if kernel.dim() != 2:
        raise ValueError(f"{name} must be a 2D tensor (K_y, K_x), got shape {tuple(kernel.shape)}")
    if kernel.shape[0] % 2 == 0 or kernel.shape[1] % 2 == 0:
        raise ValueError(
            f"{name} must have odd height and width so it has a centre pixel, got shape {tuple(kernel.shape)}"
        )
    check_finite(kernel, name)
    k = kernel.detach().to(torch.float64).clone()
    if not bool((k != 0).any()):
        raise ValueError(f"{name} is all zeros; there is nothing to decompose")
    return k
