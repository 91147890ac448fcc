"""Lobe-sharing directions of rotated zonal harmonics and the matrices :math:`M_l` (paper Eq. 7).

Band ``l`` of an order-``N`` spherical IFD is spanned by ``2l+1`` copies of the zonal harmonic
:math:`y_l^0` rotated to point along directions :math:`z^j`. With *lobe sharing*
(Nowrouzezahrai et al. 2012) band ``l`` uses the first ``2l+1`` directions of a single list of
``2N-1`` directions, so the ``N**2`` lookups of a shading point use only ``2N-1`` distinct directions.

By the SH addition theorem :math:`y_l^0(R_j\\,\\omega) = \\sqrt{4\\pi/(2l+1)}\\sum_m y_l^m(z^j)\\,y_l^m(\\omega)`,
so a band-``l`` filter with SH coefficients :math:`c_l` equals :math:`\\sum_j\\lambda_l^j\\,y_l^0(R_j\\omega)`
with :math:`c_l = M_l\\lambda_l`, :math:`(M_l)_{mj} = \\sqrt{4\\pi/(2l+1)}\\,y_l^m(z^j)`.
The Gram matrix is :math:`M_l^\\top M_l = [P_l(z^i\\cdot z^j)]_{ij}` (unit diagonal), so well-conditioned
directions make :math:`P_l(z^i\\cdot z^j)` small for ``i != j`` in every band at once. The shipped
list (``DIRECTIONS_32``, 63 directions, good up to order 32) was obtained by :func:`optimize_directions`
(minimising :math:`\\sum_l \\|M_l^\\top M_l - I\\|_F^2/(2l+1)` and then :math:`\\sum_l\\log\\kappa(M_l)` with
L-BFGS from a fixed seed); it is stored so that results never depend on an optimiser run.

References
----------
D. Nowrouzezahrai, P. Simari, E. Fiume, "Sparse Zonal Harmonic Factorization for Efficient SH
Rotation", ACM TOG 31(3), 2012.
"""
from __future__ import annotations

import math
from typing import List, Optional

import torch

from .._checks import check_int
from ._directions_table import DIRECTIONS_32
from .harmonics import real_sh

__all__ = [
    "zh_directions",
    "zh_matrices",
    "zh_inverse_matrices",
    "condition_numbers",
    "optimize_directions",
    "sh_to_ifd_weights",
    "MAX_IFD_ORDER",
]

#: Largest order for which directions are shipped.
MAX_IFD_ORDER = 32


def zh_directions(order: int, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """The ``2*order - 1`` shared lobe directions (unit vectors), shape ``(2*order-1, 3)``.

    Band ``l`` uses rows ``0 .. 2l``.
    """
    order = check_int(order, "order", minimum=1, maximum=MAX_IFD_ORDER)
    d = torch.tensor(DIRECTIONS_32[: 2 * order - 1], dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    return d.to(dtype=dtype, device=device)


def _band_matrix(dirs: torch.Tensor, l: int) -> torch.Tensor:
    y = real_sh(dirs[: 2 * l + 1], l + 1)[:, l * l :]  # (2l+1 directions, 2l+1 m)
    return math.sqrt(4.0 * math.pi / (2 * l + 1)) * y.transpose(0, 1)


def zh_matrices(order: int, directions: Optional[torch.Tensor] = None) -> List[torch.Tensor]:
    """``[M_0, ..., M_{N-1}]``, ``M_l`` of shape ``(2l+1, 2l+1)`` (rows ``m = -l..l``, columns directions), float64."""
    order = check_int(order, "order", minimum=1)
    dirs = zh_directions(order) if directions is None else directions.to(torch.float64)
    if dirs.shape[0] < 2 * order - 1:
        raise ValueError(f"directions must hold at least {2 * order - 1} rows for order {order}, got {dirs.shape[0]}")
    return [_band_matrix(dirs, l) for l in range(order)]


def zh_inverse_matrices(order: int, directions: Optional[torch.Tensor] = None) -> List[torch.Tensor]:
    """``[M_l^{-1}]`` in float64 (solved, not inverted naively: ``torch.linalg.inv`` on small blocks)."""
    return [torch.linalg.inv(m) for m in zh_matrices(order, directions)]


def condition_numbers(order: int, directions: Optional[torch.Tensor] = None) -> torch.Tensor:
    """2-norm condition numbers :math:`\\kappa(M_l)`, ``l < order``, float64 tensor of shape ``(order,)``."""
    return torch.stack([torch.linalg.cond(m) for m in zh_matrices(order, directions)])


def sh_to_ifd_weights(coeffs: torch.Tensor, order: int, directions: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Convert SH coefficients ``(..., order**2)`` of filters into IFD weights ``λ`` (same shape).

    :math:`\\lambda_l = M_l^{-1} c_l` band by band (paper Eq. 7); ``λ[..., l*l + j]`` weighs the zonal
    harmonic of band ``l`` rotated to direction ``j``.
    """
    order = check_int(order, "order", minimum=1)
    if coeffs.shape[-1] != order * order:
        raise ValueError(f"coeffs must have last dimension order**2 = {order * order}, got {coeffs.shape[-1]}")
    out = []
    for l, minv in enumerate(zh_inverse_matrices(order, directions)):
        cl = coeffs[..., l * l : (l + 1) * (l + 1)]
        out.append(cl @ minv.to(cl).transpose(0, 1))
    return torch.cat(out, dim=-1)


def _legendre(t: torch.Tensor, l: int) -> torch.Tensor:
    p0, p1 = torch.ones_like(t), t
    if l == 0:
        return p0
    for k in range(2, l + 1):
        p0, p1 = p1, ((2 * k - 1) * t * p1 - (k - 1) * p0) / k
    return p1


def optimize_directions(order: int, seed: int = 0, iterations: int = 400) -> torch.Tensor:
    """Optimise a lobe-sharing list of ``2*order-1`` directions for the conditioning of all ``M_l``.

    Two L-BFGS stages in float64: first :math:`\\sum_l \\|G_l - I\\|_F^2/(2l+1)` with
    :math:`G_l = [P_l(z^i\\cdot z^j)]_{i,j\\le 2l}` (smooth, from a seeded random start), then
    :math:`\\sum_l \\log\\kappa(M_l)`. Deterministic for a given seed and torch build.

    Returns
    -------
    Tensor, shape (2*order-1, 3), float64 unit vectors.
    """
    order = check_int(order, "order", minimum=1)
    g = torch.Generator().manual_seed(seed)
    n = 2 * order - 1
    x = torch.randn(n, 3, generator=g, dtype=torch.float64)
    x[:3] = torch.eye(3, dtype=torch.float64)  # band 1 is perfectly conditioned by 3 orthogonal axes
    x.requires_grad_(True)

    def frob() -> torch.Tensor:
        d = x / x.norm(dim=-1, keepdim=True)
        dots = (d @ d.T).clamp(-1, 1)
        loss = x.new_zeros(())
        for l in range(1, order):
            k = 2 * l + 1
            gl = _legendre(dots[:k, :k], l)
            off = gl - torch.eye(k, dtype=gl.dtype)
            loss = loss + (off**2).sum() / k
        return loss

    def logcond() -> torch.Tensor:
        d = x / x.norm(dim=-1, keepdim=True)
        loss = x.new_zeros(())
        for l in range(1, order):
            sv = torch.linalg.svdvals(_band_matrix(d, l))
            loss = loss + torch.log(sv[0] / sv[-1])
        return loss

    for objective, iters in ((frob, iterations), (logcond, iterations // 2)):
        opt = torch.optim.LBFGS([x], lr=1.0, max_iter=iters, line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-14)

        def closure():
            opt.zero_grad()
            loss = objective()
            loss.backward()
            return loss

        opt.step(closure)
    with torch.no_grad():
        return x / x.norm(dim=-1, keepdim=True)
