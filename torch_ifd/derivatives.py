r"""Hessian (and structure-tensor) estimators for images.

Two estimators of the Gaussian-smoothed Hessian

.. math::

    H_\sigma f = \begin{pmatrix} \partial_{xx} & \partial_{xy} \\ \partial_{xy} & \partial_{yy}
    \end{pmatrix} (f * G_\sigma)

are provided, both returning ``(B, C, 3, H, W)`` tensors holding ``(xx, xy, yy)`` in the library's
convention (x along W, y along H pointing down, pixel centres at integer coordinates):

* :func:`hessian` — exact separable Gaussian-derivative filters applied with
  :func:`kornia.filters.filter2d_separable` at one global ``sigma``. Cost ``O(r)`` per pixel with
  ``r = ceil(truncate * sigma)``.
* :func:`ifd_hessian` — the paper's estimator (Section 5.1): the ``xx`` and ``xy`` second-derivative
  filters are decomposed once by IFD, ``yy`` is ``xx`` rotated by 90 degrees, and ``sigma`` may be a
  per-pixel map. Cost: one Gaussian stack plus ``s`` lookups per pixel and filter, independent of
  ``sigma``.

:func:`kornia.filters.spatial_gradient` with ``order=2`` is deliberately not used: its second
derivatives have wrong signs and uneven scaling (kornia PR #4683, issue #4710).
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Tuple, Union

import torch
from kornia.filters import filter2d_separable

from ._checks import check_image, check_real, check_scalar_or_map
from .decomposition_cache import FITTER_VERSIONS, cached_decomposition

__all__ = ["hessian", "ifd_hessian", "structure_tensor", "eigen2x2", "gaussian_kernels1d"]

_BORDERS = ("reflect", "replicate", "circular", "constant")


def gaussian_kernels1d(
    sigma: float, truncate: float = 6.0, dtype: torch.dtype = torch.float64
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""Sampled 1D Gaussian, first- and second-derivative *correlation* kernels.

    Parameters
    ----------
    sigma : float
        Standard deviation in pixels, ``> 0``.
    truncate : float
        Kernel radius in units of ``sigma``; the kernels have ``2 * ceil(truncate * sigma) + 1`` taps.
    dtype : torch.dtype
        Output dtype.

    Returns
    -------
    g0, g1, g2 : Tensor
        ``(K,)`` kernels such that correlating a signal ``f`` with them approximates
        ``f * G``, ``(f * G)'`` and ``(f * G)''``.

    Notes
    -----
    The kernels are point samples of :math:`G_\sigma`, :math:`-G_\sigma'(t)` (correlation flips the
    odd kernel) and :math:`G_\sigma''` whose low-order moments are then corrected so that
    polynomials up to degree 2 are differentiated exactly:
    :math:`\sum g_0 = 1`, :math:`\sum t\, g_1 = 1`, :math:`\sum g_2 = 0`, :math:`\sum t^2 g_2 = 2`.
    The correction is of the order of the truncation and aliasing errors (``< 1e-8`` for
    ``sigma >= 1``, ``truncate = 6``).
    """
    sigma = check_real(sigma, "sigma", minimum=0.0, strict_minimum=True)
    truncate = check_real(truncate, "truncate", minimum=0.0, strict_minimum=True)
    radius = max(1, int(math.ceil(truncate * sigma)))
    t = torch.arange(-radius, radius + 1, dtype=torch.float64)
    g = torch.exp(-0.5 * (t / sigma) ** 2)
    g0 = g / g.sum()
    # correlation kernel for the first derivative: k(t) = -G'(t) = t G(t) / sigma^2
    g1 = t * g0
    g1 = g1 / (t * g1).sum()
    g2 = (t**2 / sigma**4 - 1.0 / sigma**2) * g0
    g2 = g2 - g0 * g2.sum()  # zero mean, keeps symmetry
    g2 = g2 * (2.0 / (t**2 * g2).sum())
    return g0.to(dtype), g1.to(dtype), g2.to(dtype)


def _check_border(border_type: str, image: torch.Tensor, radius: int) -> str:
    if border_type not in _BORDERS:
        raise ValueError(f"border_type must be one of {_BORDERS}, got {border_type!r}")
    H, W = image.shape[-2:]
    if border_type == "reflect" and radius >= min(H, W):
        raise ValueError(
            f"sigma is too large for a {H}x{W} image with border_type='reflect': the kernel radius {radius} "
            f"must be < min(H, W) = {min(H, W)}; use a smaller sigma or border_type='replicate'"
        )
    return border_type


def hessian(
    image: torch.Tensor, sigma: float = 1.0, truncate: float = 6.0, border_type: str = "reflect"
) -> torch.Tensor:
    r"""Gaussian-derivative Hessian of an image at one scale.

    Parameters
    ----------
    image : Tensor
        ``(B, C, H, W)`` floating image.
    sigma : float
        Standard deviation (pixels) of the Gaussian the derivatives are taken of, ``> 0``.
    truncate : float
        Kernel radius in units of ``sigma`` (default 6, which keeps truncation error below 1e-7).
    border_type : {'reflect', 'replicate', 'circular', 'constant'}
        Padding, as in :func:`kornia.filters.filter2d` (``'reflect'`` mirrors without repeating the
        edge pixel, like SciPy's ``'mirror'``).

    Returns
    -------
    Tensor
        ``(B, C, 3, H, W)``: :math:`(\partial_{xx}, \partial_{xy}, \partial_{yy})(f * G_\sigma)`, x along
        W, y along H (downward). Same dtype and device as ``image``.

    Notes
    -----
    Separable: :math:`\partial_{xx} = g_2(x)\, g_0(y)`, :math:`\partial_{xy} = g_1(x)\, g_1(y)`,
    :math:`\partial_{yy} = g_0(x)\, g_2(y)` with the kernels of :func:`gaussian_kernels1d`, applied with
    :func:`kornia.filters.filter2d_separable`. Exact (to rounding) on quadratics away from the border.
    Matches ``skimage.feature.hessian_matrix(image, sigma, mode='mirror', order='xy',
    use_gaussian_derivatives=True)``.

    Examples
    --------
    >>> img = torch.rand(2, 3, 32, 32)
    >>> hessian(img, sigma=2.0).shape
    torch.Size([2, 3, 3, 32, 32])
    """
    check_image(image, "image")
    g0, g1, g2 = gaussian_kernels1d(sigma, truncate, dtype=image.dtype)
    _check_border(border_type, image, g0.numel() // 2)
    g0, g1, g2 = (k.to(image.device)[None] for k in (g0, g1, g2))
    hxx = filter2d_separable(image, g2, g0, border_type=border_type)
    hxy = filter2d_separable(image, g1, g1, border_type=border_type)
    hyy = filter2d_separable(image, g0, g2, border_type=border_type)
    return torch.stack((hxx, hxy, hyy), dim=2)


def structure_tensor(
    image: torch.Tensor,
    sigma: float = 1.0,
    rho: float = 2.0,
    truncate: float = 4.0,
    border_type: str = "reflect",
    reduce_channels: bool = True,
) -> torch.Tensor:
    r"""Structure tensor :math:`G_\rho * (\nabla f_\sigma \nabla f_\sigma^T)`.

    Parameters
    ----------
    image : Tensor
        ``(B, C, H, W)`` floating image.
    sigma : float
        Derivative (noise) scale in pixels, ``> 0``.
    rho : float
        Integration scale in pixels, ``> 0``.
    truncate : float
        Kernel radius in units of the respective sigma.
    border_type : str
        As in :func:`hessian`.
    reduce_channels : bool
        Sum the outer products over channels (one shared tensor for a colour image, Di Zenzo's
        colour structure tensor) -> ``C = 1`` in the output.

    Returns
    -------
    Tensor
        ``(B, C', 3, H, W)`` with ``(J_xx, J_xy, J_yy)``; ``C' = 1`` if ``reduce_channels``.
    """
    check_image(image, "image")
    g0, g1, _ = gaussian_kernels1d(sigma, truncate, dtype=image.dtype)
    w0, _, _ = gaussian_kernels1d(rho, truncate, dtype=image.dtype)
    _check_border(border_type, image, max(g0.numel(), w0.numel()) // 2)
    g0, g1, w0 = (k.to(image.device)[None] for k in (g0, g1, w0))
    fx = filter2d_separable(image, g1, g0, border_type=border_type)
    fy = filter2d_separable(image, g0, g1, border_type=border_type)
    J = torch.stack((fx * fx, fx * fy, fy * fy), dim=2)  # (B, C, 3, H, W)
    if reduce_channels:
        J = J.sum(dim=1, keepdim=True)
    B, C = J.shape[:2]
    J = filter2d_separable(J.flatten(1, 2), w0, w0, border_type=border_type)
    return J.view(B, C, 3, *image.shape[-2:])


def eigen2x2(tensor: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""Closed-form eigen-analysis of symmetric 2x2 fields.

    Parameters
    ----------
    tensor : Tensor
        ``(..., 3, H, W)`` holding ``(a, b, c)`` of :math:`\begin{pmatrix} a & b\\ b & c\end{pmatrix}`.

    Returns
    -------
    lam1, lam2 : Tensor
        ``(..., H, W)`` eigenvalues with ``lam1 >= lam2``.
    angle : Tensor
        ``(..., H, W)`` angle (radians, x toward y, in ``(-pi/2, pi/2]``) of the eigenvector of
        ``lam1``: :math:`\tfrac12 \operatorname{atan2}(2b, a - c)`.
    """
    a, b, c = tensor.unbind(dim=-3)
    mean = 0.5 * (a + c)
    radius = torch.sqrt((0.5 * (a - c)) ** 2 + b * b)
    angle = 0.5 * torch.atan2(2.0 * b, a - c)
    return mean + radius, mean - radius, angle


# --------------------------------------------------------------------------------------------
# IFD-based Hessian (paper Section 5.1)
# --------------------------------------------------------------------------------------------

#: sigma (pixels) at which the second-derivative filters are decomposed; per-pixel scales are
#: reached through IFD's ``scale`` (the decomposition is scale invariant).
_BASE_SIGMA = 2.0


def hessian_decomposition_specs(terms: int):
    """The (spec, fit) pairs of the xx and xy filters used by :func:`ifd_hessian`."""
    from .planar import decompose2d, gaussian_derivative

    out = []
    for order in ("xx", "xy"):
        spec = ("gaussian_derivative", _BASE_SIGMA, order, int(terms), FITTER_VERSIONS["decompose2d"])
        out.append((spec, (lambda o=order: decompose2d(gaussian_derivative(_BASE_SIGMA, order=o), terms=terms))))
    return out


@lru_cache(maxsize=8)
def _hessian_decompositions(terms: int):
    """The xx and xy second-derivative filters, decomposed once (packaged / cached on disk)."""
    return tuple(cached_decomposition(spec, fit, "hessian") for spec, fit in hessian_decomposition_specs(terms))


@lru_cache(maxsize=8)
def _hessian_modules(terms: int, dtype: torch.dtype, device: str):
    from .planar import IFDFilter2d

    dxx, dxy = _hessian_decompositions(terms)
    return IFDFilter2d(dxx).to(device=device, dtype=dtype), IFDFilter2d(dxy).to(device=device, dtype=dtype)


def ifd_hessian(image: torch.Tensor, sigma: Union[float, torch.Tensor] = 2.0, terms: int = 64) -> torch.Tensor:
    r"""Hessian at a per-pixel scale by Isotropic Filter Decomposition (paper Section 5.1).

    Parameters
    ----------
    image : Tensor
        ``(B, C, H, W)`` floating image.
    sigma : float or Tensor
        Gaussian scale in pixels, a float or a ``(B, 1, H, W)`` map (batch 1 broadcasts), ``> 0``.
    terms : int
        Number of IFD terms per filter (accuracy vs cost).

    Returns
    -------
    Tensor
        ``(B, C, 3, H, W)``: ``(xx, xy, yy)`` as in :func:`hessian`.

    Notes
    -----
    The filters :math:`\partial_{xx} G_{\sigma_0}` and :math:`\partial_{xy} G_{\sigma_0}`
    (:math:`\sigma_0 = 2` px) are decomposed once and cached; ``yy`` is the ``xx`` filter rotated by
    90 degrees. A scale :math:`k = \sigma / \sigma_0` turns the unit-integral filter :math:`g` into
    :math:`g(y/k)/k^2`; a second derivative of :math:`G_{k\sigma_0}` is :math:`1/k^2` times that, so
    the result is multiplied by :math:`k^{-2}`.
    Cost: the Gaussian stack of the image plus ``3 * terms`` lookups per pixel, whatever ``sigma``.
    """
    check_image(image, "image")
    sigma = check_scalar_or_map(sigma, "sigma", image, positive=True)
    from ._checks import check_int

    terms = check_int(terms, "terms", minimum=1)
    fxx, fxy = _hessian_modules(terms, image.dtype, str(image.device))
    k = sigma / _BASE_SIGMA
    hxx = fxx(image, angle=0.0, scale=k)
    hyy = fxx(image, angle=math.pi / 2, scale=k)
    hxy = fxy(image, angle=0.0, scale=k)
    inv_k2 = 1.0 / (k * k)
    return torch.stack((hxx, hxy, hyy), dim=2) * (inv_k2 if isinstance(k, float) else inv_k2[:, :, None])
