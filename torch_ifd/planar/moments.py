r"""Discrete low-order moments of 2D filters, as the IFD pipeline actually applies them.

A filter ``g`` reproduces a polynomial image of degree ``n`` exactly (up to the polynomial's own
filtered value) iff its discrete moments

.. math:: m_a(g) = \sum_y g(y)\, y^a, \qquad y^a = y_x^{a_x} y_y^{a_y},\quad |a| = a_x + a_y \le n

are right: correlating ``f(y) = sum_a c_a y^a`` with ``g`` at pixel ``x`` gives
``sum_a c_a sum_y g(y - x) y^a``, a combination of the ``m_a`` with ``|a| <= n`` only. So a Hessian
or a local-regression kernel that is to be exact on quadratics must have the target's moments of
order ``<= 2`` *as applied*, not just approximately in the fitting norm.

**The applied atom.** An IFD term ``w_i G_{sigma_i}(y - o_i)`` is applied by (1) convolving the
image with the prefilter's unit-sum *sampled* Gaussian ``h_sigma``
(:func:`~torch_ifd.planar.prefilter.gaussian_kernel1d`, separable, truncated), then (2) reading the
result **bilinearly** at ``x + p_i`` with ``p_i = k R(theta) o_i``. Step (2) is correlation with
the tent weights ``(1 - |t_x|)(1 - |t_y|)`` of the four texels around ``p_i``; their discrete
moments about ``p_i`` are ``1``, ``0`` and, per axis, ``phi(p) = frac(p) (1 - frac(p))`` (bilinear
interpolation is exact for ``1, x, y, xy`` but reads ``x^2`` as ``x^2 + phi(x)``). Moments of a
convolution add like those of independent variables, so the applied atom has

.. math::
    m_0 = 1,\quad m_x = p_x,\quad m_y = p_y,\quad
    m_{xx} = p_x^2 + v(k\sigma_i) + \phi(p_x),\quad m_{xy} = p_x p_y,\quad
    m_{yy} = p_y^2 + v(k\sigma_i) + \phi(p_y),

with ``v(s) = sum_t t^2 h_s(t)`` the variance of the sampled Gaussian (``h_s`` has unit sum and
zero mean). The ``phi`` terms depend on the transform ``(theta, k)``: a set of fixed weights can
be exact at the transforms it was constrained for (and, for moments of order ``<= 1``, at all of
them). The filter scaled by ``k`` (integral kept) has moments ``k^{|a|} R`` -rotated ones, so
each transform's order-2 rows are divided by ``k^2`` and compared with ``R T_2 R^T``.

**Quadratic lookups** (``interpolation="quadratic"`` of :func:`~torch_ifd.ifd_filter2d`) subtract
``phi(p_x) d_xx/2 + phi(p_y) d_yy/2`` (second differences of the slice), which is exact on
quadratic slices: the applied atom's moments lose the ``phi`` terms. On a scale space they also
mix the two slices around ``k sigma_i`` to the variance ``k^2 v(sigma_i)`` exactly, where slices
mixed linearly in ``log sigma`` have a convex combination of neighbouring ``v`` (up to ~3% off
at 3 slices per octave). The rows without ``phi`` (``bilinear=False``, :func:`moment_rows` with
``transforms=None``) then hold at every angle and at every scale a scale space serves; for one
constant scale the stack holds the exact blurs ``h_{k sigma_i}``, off by
``sum_i w_i (v(k sigma_i) / k^2 - v(sigma_i))`` (~1e-6 relative where ``k sigma_i >= 0.8`` px).
Measured on random quadratics at per-pixel angles and scales 0.75-1.25 (48 terms,
``tests/test_decompose.py``): ``dxx G(2)`` 2.1e-2 of the curvature with bilinear lookups and the
canonical-frame fit, 1.5e-4 with quadratic ones (the sampled kernel's own moments: to rounding
against those), a second-order local-regression kernel 0.68 -> 3e-10.

Not covered: slices with ``sigma >= 12`` px come from a decimated grid (their upsampling is
bilinear), which fixed weights cannot match.
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Optional, Sequence, Tuple

import torch

from .prefilter import gaussian_kernel1d

__all__ = ["bilinear_variance", "sampled_gaussian_variance", "kernel_moments", "applied_moments",
           "moment_rows", "check_moment_transforms"]

#: index ``a = (a_x, a_y)`` of each moment row, in the order used throughout: 1, x, y, xx, xy, yy
_ORDERS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))


def bilinear_variance(p: torch.Tensor) -> torch.Tensor:
    r"""Second central moment of the bilinear (tent) weights at coordinate ``p``: ``frac(p) (1 - frac(p))``."""
    frac = p - torch.floor(p)
    return frac * (1.0 - frac)


@lru_cache(maxsize=256)
def _variance(sigma: float) -> float:
    k = gaussian_kernel1d(sigma, torch.float64)
    t = torch.arange(k.numel(), dtype=torch.float64) - k.numel() // 2
    return float((t * t * k).sum())


def sampled_gaussian_variance(sigmas: torch.Tensor) -> torch.Tensor:
    r"""``v(sigma) = sum_t t^2 h_sigma(t)`` of the prefilter's unit-sum sampled Gaussians, elementwise."""
    return torch.tensor([_variance(float(s)) for s in sigmas.flatten()], dtype=torch.float64).reshape(sigmas.shape)


def check_moment_transforms(transforms) -> Optional[Tuple[Tuple[float, float], ...]]:
    """Validate ``None`` or ``(angle, scale)`` pairs (or bare angles, scale 1) at which moments are matched."""
    if transforms is None:
        return None
    if isinstance(transforms, (str, bytes)) or not hasattr(transforms, "__iter__"):
        raise TypeError(f"moment_transforms must be None or a sequence of (angle, scale) pairs, got {transforms!r}")
    out = []
    for t in transforms:
        angle, scale = (t, 1.0) if isinstance(t, (int, float)) else tuple(t)
        if not (math.isfinite(angle) and math.isfinite(scale) and scale > 0):
            raise ValueError(f"moment_transforms must hold (angle, scale > 0) pairs or angles, got {t!r}")
        out.append((float(angle), float(scale)))
    if not out:
        raise ValueError("moment_transforms must hold at least one (angle, scale) pair")
    return tuple(out)


def kernel_moments(kernels: torch.Tensor, order: int) -> torch.Tensor:
    r"""Discrete moments ``m_a = sum_y g(y) y^a`` (``|a| <= order``) of ``(P, Ky, Kx)`` kernels.

    ``y = (x, y)`` is the pixel offset from the centre. Returns ``(P, n_a)`` in the order
    ``1, x, y, xx, xy, yy`` truncated to ``order`` (1, 3 or 6 columns).
    """
    P, Ky, Kx = kernels.shape
    y = (torch.arange(Ky, dtype=torch.float64) - Ky // 2)[:, None]
    x = (torch.arange(Kx, dtype=torch.float64) - Kx // 2)[None, :]
    rows = [(x**ax * y**ay) for ax, ay in _ORDERS if ax + ay <= order]
    return torch.stack([(kernels.to(torch.float64) * r).sum(dim=(-2, -1)) for r in rows], dim=1)


def applied_moments(offsets: torch.Tensor, sigmas: torch.Tensor, angle: float = 0.0, scale: float = 1.0,
                    order: int = 2, bilinear: bool = True) -> torch.Tensor:
    r"""``(n_a, s)`` discrete moments of each atom as prefilter + bilinear lookup apply it.

    Atom ``i`` (canonical offset ``o_i``, level sigma ``sigma_i``) at transform ``(angle, scale=k)``
    is looked up at ``p_i = k R o_i`` in the image blurred by ``h_{k sigma_i}``; see the module notes
    for its moments. Order-1 rows are divided by ``k``, order-2 rows by ``k^2``, so that they compare
    with the canonical filter's moments rotated by ``R`` (:func:`moment_rows`). ``bilinear=False``
    leaves out the lookups' ``phi`` terms (the moments of lookups at exact positions, and of
    quadratic lookups).
    """
    c, s = math.cos(angle), math.sin(angle)
    o = offsets.to(torch.float64)
    px = scale * (c * o[:, 0] - s * o[:, 1])
    py = scale * (s * o[:, 0] + c * o[:, 1])
    rows = [torch.ones_like(px)]
    if order >= 1:
        rows += [px / scale, py / scale]
    if order >= 2:
        v = sampled_gaussian_variance(scale * sigmas.to(torch.float64))
        k2 = scale * scale
        bx, by = (bilinear_variance(px), bilinear_variance(py)) if bilinear else (0.0, 0.0)
        rows += [(px * px + v + bx) / k2, px * py / k2, (py * py + v + by) / k2]
    return torch.stack(rows)


def _rotate_targets(t: torch.Tensor, angle: float, order: int) -> torch.Tensor:
    """Moments ``(P, n_a)`` of the canonical filter rotated by ``angle`` (first: ``R m``, second: ``R M R^T``)."""
    c, s = math.cos(angle), math.sin(angle)
    cols = [t[:, 0]]
    if order >= 1:
        cols += [c * t[:, 1] - s * t[:, 2], s * t[:, 1] + c * t[:, 2]]
    if order >= 2:
        xx, xy, yy = t[:, 3], t[:, 4], t[:, 5]
        cols += [c * c * xx - 2 * c * s * xy + s * s * yy,
                 c * s * (xx - yy) + (c * c - s * s) * xy,
                 s * s * xx + 2 * c * s * xy + c * c * yy]
    return torch.stack(cols, dim=1)


def moment_rows(offsets: torch.Tensor, sigmas: torch.Tensor, kernels: torch.Tensor, order: int,
                transforms: Optional[Sequence[Tuple[float, float]]] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    r"""Equality constraints ``A w_p = t_p`` that give the applied filter the kernels' moments.

    For every transform ``(theta, k)`` the rows of :func:`applied_moments` are stacked with the
    targets ``R(theta)``-rotated kernel moments (:func:`kernel_moments`); rows that repeat across
    transforms (the zeroth and first moments, which do not depend on ``phi`` or ``v``) are kept once.
    ``transforms=None``: one set of rows without the bilinear ``phi`` terms, i.e. the moments the
    filter has at any angle (scale 1) where the lookups fall on pixel centres, and at every angle and
    scale with quadratic lookups (see the module notes): the rows of
    ``decompose2d(..., interpolation="quadratic")``.

    Returns
    -------
    A : Tensor
        ``(r, s)`` constraint matrix.
    t : Tensor
        ``(P, r)`` constraint values, one row per kernel.
    """
    base = kernel_moments(kernels, order)
    if transforms is None:
        return applied_moments(offsets, sigmas, 0.0, 1.0, order, bilinear=False), base
    mats, vals = [], []
    for i, (angle, scale) in enumerate(transforms):
        first = 0 if i == 0 else min(3, base.shape[1])  # orders 0 and 1 once
        mats.append(applied_moments(offsets, sigmas, angle, scale, order)[first:])
        vals.append(_rotate_targets(base, angle, order)[:, first:])
    return torch.cat(mats, dim=0), torch.cat(vals, dim=1)
