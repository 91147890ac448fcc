"""1D Gaussian kernels and the borders they are applied with: the one builder of both.

:func:`gaussian_kernel1d` is the sampled unit-sum Gaussian of the prefilter (truncated at
:data:`PREFILTER_TRUNCATE` sigmas) and of the smoother (at its own truncation);
:func:`gaussian_kernels1d` adds the first- and second-derivative kernels of the Hessian and the
structure tensor (truncated at 6 sigmas by default, where their moment corrections are below
1e-8). :func:`reflect_or_replicate` is the border rule of kernels applied to small images and
:func:`check_border` validates a user's ``border_type``.
"""
from __future__ import annotations

import math
from typing import Tuple

import torch

from ._checks import check_dtype, check_real

__all__ = ["PREFILTER_TRUNCATE", "MAX_RADIUS", "BORDERS", "gaussian_kernel1d", "gaussian_kernels1d", "check_border",
           "reflect_or_replicate"]

#: Gaussian kernels of the prefilter are truncated at ``PREFILTER_TRUNCATE * sigma`` (tail mass per
#: axis below 6e-7)
PREFILTER_TRUNCATE = 5.0
#: border types of the separable filters (:func:`torch_ifd._separable.separable_filter`)
BORDERS = ("reflect", "replicate", "circular", "constant")
#: largest 1D kernel radius (taps = 2 r + 1) of :func:`gaussian_kernels1d`
MAX_RADIUS = 2**20


def _unit_sum_gaussian(sigma: float, radius: int) -> torch.Tensor:
    """Samples of ``exp(-t^2 / 2 sigma^2)`` at ``t = -radius..radius``, divided by their sum (float64)."""
    t = torch.arange(-radius, radius + 1, dtype=torch.float64)
    g = torch.exp(-0.5 * (t / sigma) ** 2)
    return g / g.sum()


def gaussian_kernel1d(sigma: float, dtype: torch.dtype = torch.float64, device=None,
                      truncate: float = PREFILTER_TRUNCATE) -> torch.Tensor:
    r"""Sampled, unit-sum 1D Gaussian of standard deviation ``sigma`` pixels.

    Returns a tensor of length ``2 r + 1`` with ``r = max(1, ceil(truncate * sigma))``; ``sigma = 0``
    gives the identity ``[1]``.
    """
    if sigma <= 0:
        return torch.ones(1, dtype=dtype, device=device)
    radius = max(1, int(math.ceil(truncate * sigma)))
    return _unit_sum_gaussian(sigma, radius).to(dtype=dtype, device=device)


def reflect_or_replicate(image: torch.Tensor, radius: float) -> str:
    """'reflect' borders, or 'replicate' for images too small to mirror a kernel of this radius."""
    return "reflect" if min(image.shape[-2:]) > math.ceil(radius) else "replicate"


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
    dtype = check_dtype(dtype)
    radius = max(1, int(math.ceil(truncate * sigma)))
    if radius > MAX_RADIUS:
        raise ValueError(
            f"sigma={sigma:g} with truncate={truncate:g} needs a kernel of {2 * radius + 1} taps, over the "
            f"largest supported {2 * MAX_RADIUS + 1}"
        )
    t = torch.arange(-radius, radius + 1, dtype=torch.float64)
    g0 = _unit_sum_gaussian(sigma, radius)
    # The derivative kernels are built from the off-centre samples relative to the samples at
    # t = +-1, so that a tiny sigma, whose tails underflow, still gives their limits (central
    # differences [-1/2, 0, 1/2] and [1, -2, 1]) instead of 0 / 0. The forms are those of the moment
    # conditions: g1 = t G / sum t^2 G (sum t g1 = 1), and g2 = G (t^2 - m2) with m2 = sum t^2 G / sum G
    # (the zero-mean projection of G'' = (t^2 - sigma^2) G / sigma^4, which has no sigma left to
    # cancel), scaled so that sum t^2 g2 = 2; its centre tap is minus the sum of the others.
    rel = torch.exp(-0.5 * ((t.abs() - 1.0) / sigma) * ((t.abs() + 1.0) / sigma))  # G(t) / G(1)
    rel[radius] = 0.0  # the centre enters g1 with a factor t = 0 and g2 through its zero sum only
    rel[radius - 1] = rel[radius + 1] = 1.0  # exactly, also where (t - 1) / sigma is 0 / 0
    g1 = t * rel
    g1 = g1 / (t * g1).sum()
    t2 = t * t
    m2 = float((t2 * rel).sum()) / (float(torch.exp(torch.tensor(0.5 / sigma / sigma, dtype=torch.float64)))
                                    + float(rel.sum()))  # sum t^2 G / sum G, with G(0) / G(1) = exp(1 / 2 sigma^2)
    g2 = rel * (t2 - m2)
    g2[radius] = -g2.sum()
    g2 = g2 * (2.0 / (t2 * g2).sum())
    return g0.to(dtype), g1.to(dtype), g2.to(dtype)


def check_border(border_type: str, image: torch.Tensor, radius: int) -> str:
    """Validate ``border_type`` for a kernel of ``radius`` taps each side on ``image``."""
    if border_type not in BORDERS:
        raise ValueError(f"border_type must be one of {BORDERS}, got {border_type!r}")
    H, W = image.shape[-2:]
    if border_type == "reflect" and radius >= min(H, W):
        raise ValueError(
            f"sigma is too large for a {H}x{W} image with border_type='reflect': the kernel radius {radius} "
            f"must be < min(H, W) = {min(H, W)}; use a smaller sigma or border_type='replicate'"
        )
    if radius > 4 * max(H, W) + 64:  # the padded image, (H + 2r) x (W + 2r), would dwarf the image
        raise ValueError(
            f"sigma is too large for a {H}x{W} image: the kernel radius {radius} is over 4 * max(H, W) + 64 = "
            f"{4 * max(H, W) + 64}, and padding the image by it would allocate {(H + 2 * radius) * (W + 2 * radius):,} "
            f"values per channel; use a smaller sigma"
        )
    return border_type
