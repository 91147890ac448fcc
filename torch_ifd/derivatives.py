r"""Hessian (and structure-tensor) estimators for images.

Two estimators of the Gaussian-smoothed Hessian

.. math::

    H_\sigma f = \begin{pmatrix} \partial_{xx} & \partial_{xy} \\ \partial_{xy} & \partial_{yy}
    \end{pmatrix} (f * G_\sigma)

are provided, both returning ``(B, C, 3, H, W)`` tensors holding ``(xx, xy, yy)`` in the library's
convention (x along W, y along H pointing down, pixel centres at integer coordinates):

* :func:`hessian` — exact separable Gaussian-derivative filters applied with
  :func:`kornia.filters.filter2d_separable` (or, on the CPU without autograd, a fused numba kernel
  computing the same correlation) at one global ``sigma``. Cost ``O(r)`` per pixel with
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

from ._backends import is_compiling
from ._checks import check_image, check_scalar_or_map
from ._kernels1d import check_border, gaussian_kernels1d  # gaussian_kernels1d: public here too
from ._separable import separable_filter
from .decomposition_cache import FITTER_VERSIONS, cached_decomposition

__all__ = ["hessian", "ifd_hessian", "structure_tensor", "eigen2x2", "gaussian_kernels1d"]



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
    :func:`kornia.filters.filter2d_separable` (a numba kernel on the CPU when no gradient is needed).
    Exact (to rounding) on quadratics away from the border.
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
    check_border(border_type, image, g0.numel() // 2)
    g0, g1, g2 = (k.to(image.device) for k in (g0, g1, g2))
    hxx = separable_filter(image, g2, g0, border_type=border_type)
    hxy = separable_filter(image, g1, g1, border_type=border_type)
    hyy = separable_filter(image, g0, g2, border_type=border_type)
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
    # the kernels validate sigma, rho and truncate; their radius decides whether the border fits
    g0 = gaussian_kernels1d(sigma, truncate, dtype=image.dtype)[0]
    w0 = gaussian_kernels1d(rho, truncate, dtype=image.dtype)[0]
    check_border(border_type, image, max(g0.numel(), w0.numel()) // 2)
    fx, fy = gaussian_gradient(image, sigma, truncate, border_type)
    J = torch.stack((fx * fx, fx * fy, fy * fy), dim=2)  # (B, C, 3, H, W)
    if reduce_channels:
        J = J.sum(dim=1, keepdim=True)
    B, C = J.shape[:2]
    J = gaussian_average(J.flatten(1, 2), rho, truncate, border_type)
    return J.view(B, C, 3, *image.shape[-2:])


def gaussian_gradient(image: torch.Tensor, sigma: float, truncate: float,
                      border_type: str) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(f_x, f_y)`` of ``G_sigma * f`` for every plane of ``(B, C, H, W)`` (the kernels of
    :func:`gaussian_kernels1d`); the derivative step of :func:`structure_tensor`."""
    g0, g1, _ = (k.to(image.device) for k in gaussian_kernels1d(sigma, truncate, dtype=image.dtype))
    return (separable_filter(image, g1, g0, border_type=border_type),
            separable_filter(image, g0, g1, border_type=border_type))


def gaussian_average(x: torch.Tensor, rho: float, truncate: float, border_type: str) -> torch.Tensor:
    """``G_rho * x`` for every plane of ``(B, C, H, W)``; the integration step of :func:`structure_tensor`."""
    w0 = gaussian_kernels1d(rho, truncate, dtype=x.dtype)[0].to(x.device)
    return separable_filter(x, w0, w0, border_type=border_type)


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
#: smallest sigma of :func:`ifd_hessian`: the result divides lookup differences by (sigma / 2)**2,
#: so its rounding error grows like eps / sigma**2 (4e-14 at 0.1 px in float64, 2e-4 at 0.05 in float32)
IFD_HESSIAN_MIN_SIGMA = 0.05
#: largest sigma of :func:`ifd_hessian` (a 10 000 px Gaussian; its second moments overflow long before 1e300)
IFD_HESSIAN_MAX_SIGMA = 1e4


def _hessian_kernel(order: str) -> "torch.Tensor":
    """``xx`` or ``xy`` 2D kernel at ``_BASE_SIGMA`` with exactly the moments of a second derivative.

    Outer products of :func:`gaussian_kernels1d` (the kernels of :func:`hessian`): their discrete
    moments of order <= 2 are exactly those of the ideal operator (``xx``: 2 for ``x^2``, 0 for the
    others; ``xy``: 1 for ``xy``), which the moment-constrained fit then carries over.
    """
    g0, g1, g2 = gaussian_kernels1d(_BASE_SIGMA)
    return torch.outer(g0, g2) if order == "xx" else torch.outer(g1, g1)


def hessian_decomposition_specs(terms: int):
    """The (spec, fit) pairs of the xx and xy filters used by :func:`ifd_hessian`."""
    from .planar import decompose2d

    # exact at scale 1 (sigma = 2) and at quarter turns; other float sigmas: see _quadratic_response.
    # The atoms sit on pixel centres, so these rows carry no bilinear share: they are also the rows of
    # quadratic lookups (decompose2d(..., interpolation="quadratic")), which sigma maps use.
    # Constraining more scales was measured far too costly (xx fit 42.5 -> 27.6 dB for scales 1, 1.5):
    # the bilinear terms frac(p)(1 - frac(p)) vary from scale to scale almost independently.
    transforms = ((0.0, 1.0),)
    # Levels of 2 and 1 px put every atom (grid spacing = sigma) on a pixel centre: at sigma = 2 the
    # lookups then read texels without interpolation. Measured against `hessian` on smoothed noise
    # (relative L2, xx / xy): 0.29% / 0.25% at sigma = 2, 1.5% / 2.2% at sigma = 3, where the default
    # levels (2.5, 1.25 / 1.62 px; kernel fits 42.5 / 45.9 dB instead of 36.4 / 40.1 dB) gave
    # 3.2% / 7.7% and 1.4% / 4.1%: the bilinear lookups, not the kernel fit, dominate the error.
    levels = {"xx": [2.0, 1.0], "xy": [1.0]}
    out = []
    for order in ("xx", "xy"):
        # the fitter version is part of the spec (and so of the file name): refits never meet stale files
        spec = ("gaussian_kernels1d", _BASE_SIGMA, order, int(terms), transforms, levels[order],
                FITTER_VERSIONS["decompose2d"])
        out.append((spec, (lambda o=order: decompose2d(_hessian_kernel(o), terms=terms, levels=levels[o], moments=2,
                                                       moment_transforms=transforms))))
    return out


@lru_cache(maxsize=8)
def _hessian_decompositions(terms: int):
    """The xx and xy second-derivative filters, decomposed once (packaged / cached on disk)."""
    return tuple(cached_decomposition(spec, fit, "hessian") for spec, fit in hessian_decomposition_specs(terms))


@lru_cache(maxsize=8)
def _hessian_modules(terms: int, dtype: torch.dtype, device: str, interpolation: str = "linear"):
    from .planar import IFDFilter2d

    dxx, dxy = _hessian_decompositions(terms)
    return tuple(IFDFilter2d(d, interpolation=interpolation).to(device=device, dtype=dtype) for d in (dxx, dxy))


def ifd_hessian(image: torch.Tensor, sigma: Union[float, torch.Tensor] = 2.0, terms: int = 64) -> torch.Tensor:
    r"""Hessian at a per-pixel scale by Isotropic Filter Decomposition (paper Section 5.1).

    Parameters
    ----------
    image : Tensor
        ``(B, C, H, W)`` floating image.
    sigma : float or Tensor
        Gaussian scale in pixels, a float or a ``(B, 1, H, W)`` map (batch 1 broadcasts),
        in ``[IFD_HESSIAN_MIN_SIGMA, IFD_HESSIAN_MAX_SIGMA]`` = ``[0.05, 1e4]``.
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

    Exact on quadratic images (interior pixels): the fits keep the filters' discrete moments of
    order <= 2 exactly as the prefilter and the lookups at exact positions apply them
    (:mod:`torch_ifd.planar.moments`). For a float ``sigma`` the bilinear lookups' share of the
    second moment is undone by inverting the 3 x 3 map they apply to ``(xx, xy, yy)``
    (:func:`_quadratic_response`; 1e-8 relative or better). A per-pixel ``sigma`` map is read with
    quadratic lookups (``interpolation="quadratic"`` of :func:`~torch_ifd.ifd_filter2d`), which add
    no share and mix scale-space slices by variance, so the moments hold at every pixel's scale:
    measured <= 1e-5 relative on random quadratics for sigma maps in [1.1, 2.9] (before: up to 6e-2).
    Cost: the Gaussian stack of the image plus ``3 * terms`` lookups per pixel, whatever ``sigma``
    (a map: its scale space, with the two curvature planes of every slice, and 3x the texel reads).
    """
    check_image(image, "image", finite=True)  # NaN/Inf (the FFT prefilter refuses them) and meta tensors
    sigma = check_scalar_or_map(sigma, "sigma", image, positive=True)
    smallest = float(sigma.detach().min()) if isinstance(sigma, torch.Tensor) and not is_compiling() else sigma
    largest = float(sigma.detach().max()) if isinstance(sigma, torch.Tensor) and not is_compiling() else sigma
    if isinstance(largest, float) and largest > IFD_HESSIAN_MAX_SIGMA:
        raise ValueError(f"sigma must be <= {IFD_HESSIAN_MAX_SIGMA:g} px for ifd_hessian, got {largest:g}")
    if isinstance(smallest, float) and smallest < IFD_HESSIAN_MIN_SIGMA:
        raise ValueError(
            f"sigma must be >= {IFD_HESSIAN_MIN_SIGMA} px for ifd_hessian, got {smallest:g}: the lookups then sit "
            f"{smallest / _BASE_SIGMA:.2g} x their offsets from the pixel and their differences, divided by "
            f"(sigma / 2)**2, are rounding error; use hessian() for tiny scales"
        )
    from ._checks import check_int

    terms = check_int(terms, "terms", minimum=1)
    if isinstance(sigma, torch.Tensor) and isinstance(smallest, float) and smallest == largest:
        sigma = smallest  # a constant map: the float path (the same values, exact at any float sigma)
    k = sigma / _BASE_SIGMA
    # a map: quadratic lookups keep the moments at every scale; a float: the cheaper bilinear lookups
    # and the exact 3 x 3 correction of their share below
    fxx, fxy = _hessian_modules(terms, image.dtype, str(image.device),
                                "quadratic" if isinstance(k, torch.Tensor) else "linear")
    hxx = fxx(image, angle=0.0, scale=k)
    hyy = fxx(image, angle=math.pi / 2, scale=k)
    hxy = fxy(image, angle=0.0, scale=k)
    inv_k2 = 1.0 / (k * k)
    out = torch.stack((hxx, hxy, hyy), dim=2) * (inv_k2 if isinstance(k, float) else inv_k2[:, :, None])
    if isinstance(k, float) and k != 1.0:
        # exact on quadratics at this scale too: undo the 3 x 3 map the lookups apply to (xx, xy, yy)
        fix = torch.linalg.inv(_quadratic_response(terms, k)).to(dtype=out.dtype, device=out.device)
        out = torch.einsum("ij,bcjhw->bcihw", fix, out)
    return out


@lru_cache(maxsize=32)
def _quadratic_response(terms: int, k: float) -> torch.Tensor:
    r"""``(3, 3)`` matrix ``M`` with ``ifd_hessian(f) = M (f_xx, f_xy, f_yy)`` on quadratic images ``f``.

    On ``f = c + b.y + y^T H y / 2`` a filter returns ``m_0 f + m_1 . grad f + (H_xx m_xx + 2 H_xy m_xy
    + H_yy m_yy) / 2`` from the moments of the filter *as applied* (sampled prefilter Gaussians,
    bilinear lookups; :func:`torch_ifd.planar.moments.applied_moments`). The fits make them exact
    (``m_0 = m_1 = 0`` at every scale, ``M = I`` at ``k = 1``); at another scale ``k`` the bilinear
    lookups add :math:`\sum_i w_i \mathrm{frac}(p)(1 - \mathrm{frac}(p)) / k^2` to ``m_xx`` and
    ``m_yy`` (``p`` the lookup offsets), which ``M^{-1}`` undoes exactly (``M - I``: 4e-2 at k = 0.5,
    4e-3 at 1.5, 1.5e-3 at 2.5, 0 where the pixel-aligned lookups stay on pixel centres: k = 1, 2).
    """
    from .planar.moments import applied_moments

    dxx, dxy = _hessian_decompositions(terms)
    rows = []
    for dec, angle in ((dxx, 0.0), (dxy, 0.0), (dxx, math.pi / 2)):
        m = applied_moments(dec.offsets, dec.term_sigmas, angle, k) @ dec.weights.to(torch.float64)
        rows.append(torch.stack([0.5 * m[3], m[4], 0.5 * m[5]]))
    return torch.stack(rows)
