"""Gauss–Legendre quadrature rules on the sphere, shared by the tables, the tests and the benchmarks.

* :func:`hemisphere_nodes` / :func:`hemisphere_quadrature`: the upper hemisphere, Gauss–Legendre in
  θ over ``(0, π/2)`` (where cosine-weighted BRDF slices are smooth) times the uniform midpoint rule
  in φ (periodic, so exact for trigonometric polynomials of degree below ``n_phi``).
* :func:`row_nodes`: Gauss–Legendre in ``z = cos θ`` over each row of a lat-long map.
* :func:`lobe_theta_nodes` / :func:`lobe_phi_nodes`: the same two rules with their nodes graded
  toward a lobe (one centre and width per row of a batch), for cosine-weighted slices of glossy
  BRDFs whose peak is much narrower than the hemisphere.

Everything is float64.

References
----------
P. R. Johnston, D. Elliott, "A sinh transformation for evaluating nearly singular boundary element
integrals", Int. J. Numer. Meth. Engng 62(4), 2005 (the θ rule).
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Optional, Tuple

import numpy as np
import torch

__all__ = [
    "hemisphere_nodes",
    "hemisphere_directions",
    "hemisphere_quadrature",
    "row_nodes",
    "lobe_theta_nodes",
    "lobe_phi_nodes",
]


@lru_cache(maxsize=64)
def _leggauss(n: int) -> Tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes and weights on ``[-1, 1]`` (cached: numpy solves an eigenproblem each call)."""
    x, w = np.polynomial.legendre.leggauss(n)
    x.flags.writeable = False
    w.flags.writeable = False
    return x, w


def hemisphere_nodes(n_theta: int, n_phi: Optional[int] = None) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """θ nodes ``(nt,)``, their weights times ``sin θ`` ``(nt,)``, φ nodes ``(np,)`` and the φ weight.

    ``n_phi`` defaults to ``2 n_theta``. The weights integrate ``f(θ, φ) dω`` over ``z > 0``.

    >>> th, wt, ph, wp = hemisphere_nodes(40)
    >>> round(float(wt.sum()) * wp * len(ph), 12) == round(2 * math.pi, 12)  # the hemisphere's area
    True
    """
    n_phi = 2 * n_theta if n_phi is None else n_phi
    x, w = _leggauss(n_theta)
    theta = torch.tensor((x + 1) * math.pi / 4)  # (0, pi/2)
    wt = torch.tensor(w * math.pi / 4) * torch.sin(theta)
    phi = 2 * math.pi * (torch.arange(n_phi, dtype=torch.float64) + 0.5) / n_phi
    return theta, wt, phi, 2 * math.pi / n_phi


def hemisphere_directions(theta: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """Unit directions ``(nt, np, 3)`` of a θ × φ grid."""
    st, ct = torch.sin(theta), torch.cos(theta)
    return torch.stack([st[:, None] * torch.cos(phi)[None], st[:, None] * torch.sin(phi)[None],
                        ct[:, None].expand(theta.shape[0], phi.shape[0])], -1)


def hemisphere_quadrature(n_theta: int, n_phi: Optional[int] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """Directions ``(nt, np, 3)`` and weights ``(nt, np)`` of the upper-hemisphere rule."""
    theta, wt, phi, wp = hemisphere_nodes(n_theta, n_phi)
    return hemisphere_directions(theta, phi), (wt[:, None] * wp).expand(-1, phi.shape[0])


def row_nodes(height: int, nodes: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """``z = cos θ`` nodes and weights ``(height, nodes)`` of Gauss–Legendre over each row of a lat-long map."""
    xg, wg = _leggauss(nodes)
    edges = torch.cos(math.pi * torch.arange(height + 1, dtype=torch.float64) / height)
    top, bot = edges[:-1], edges[1:]
    half = (top - bot) / 2
    mid = (top + bot) / 2
    return mid[:, None] + half[:, None] * torch.tensor(xg)[None], half[:, None] * torch.tensor(wg)[None]


def lobe_theta_nodes(n: int, center: torch.Tensor, width: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Gauss–Legendre in θ over ``(0, π/2)`` graded toward ``center`` with a sinh map (Johnston & Elliott 2005).

    Parameters
    ----------
    n : int
        Nodes per row.
    center, width : Tensor, shape (S,)
        Where each row's integrand peaks (radians, clamped to ``[0, π/2]``) and the peak's width
        (radians, ``> 0``): the distance of its complex poles from the real axis.

    Returns
    -------
    theta, weight : Tensor, shape (S, n)
        Nodes and weights times ``sin θ``: ``Σ_j weight[s, j] f(theta[s, j])`` approximates
        ``∫_0^{π/2} f(θ) sin θ dθ``.

    Notes
    -----
    With :math:`a = 0, b = π/2`, :math:`A = \\operatorname{asinh}((b - c)/ε)`,
    :math:`B = \\operatorname{asinh}((c - a)/ε)`, the map :math:`θ(t) = c + ε\\sinh(\\mu t + \\eta)`,
    :math:`\\mu = (A + B)/2`, :math:`\\eta = (A - B)/2`, takes ``[-1, 1]`` onto ``[a, b]``. It is
    analytic, so Gauss–Legendre in ``t`` keeps its spectral convergence, and it removes the near
    singularity of an integrand with poles at :math:`c \\pm iε` (a GGX lobe of roughness ε): the node
    spacing grows linearly with the distance from the peak instead of being uniform, so the node count
    grows like ``log(1/ε)`` instead of ``1/ε``.

    >>> th, w = lobe_theta_nodes(64, torch.tensor([0.7]), torch.tensor([0.05]))
    >>> abs(float(w.sum()) - 1.0) < 1e-12  # ∫ sin θ dθ over (0, π/2)
    True
    """
    # numpy: these are small arrays, and torch's elementwise transcendentals on them are slow when
    # its thread pool competes with other processes
    t, wt = _leggauss(int(n))
    c = np.clip(center.detach().cpu().numpy().astype(np.float64), 0.0, math.pi / 2)[:, None]
    eps = width.detach().cpu().numpy().astype(np.float64)[:, None]
    big_a = np.arcsinh((math.pi / 2 - c) / eps)
    big_b = np.arcsinh(c / eps)
    mu, eta = (big_a + big_b) / 2, (big_a - big_b) / 2
    u = mu * t + eta
    theta = np.clip(c + eps * np.sinh(u), 0.0, math.pi / 2)
    weight = eps * mu * np.cosh(u) * wt * np.sin(theta)
    return (torch.from_numpy(theta).to(center.device), torch.from_numpy(weight).to(center.device))


def lobe_phi_nodes(n: int, center: torch.Tensor, concentration: torch.Tensor,
                   uniform: float = 0.5) -> Tuple[torch.Tensor, torch.Tensor]:
    """A periodic rule in φ over ``[0, 2π)`` whose nodes are denser around ``center``.

    Parameters
    ----------
    n : int
        Nodes per row.
    center : Tensor, shape (S,)
        Azimuth of each row's peak (radians).
    concentration : Tensor, shape (S,)
        ``k`` in ``(0, 1]``: about the peak's half width in ``tan((φ - center)/2)``; ``1`` is uniform.
    uniform : float
        Fraction of the nodes spread uniformly (the rest follow the peak), so that the integrand
        away from the peak (harmonics of low degree, the lobe's tails) stays resolved.

    Returns
    -------
    phi, weight : Tensor, shape (S, n)

    Notes
    -----
    The nodes are the uniform midpoint nodes :math:`ψ_j = 2π(j + 1/2)/n` of the variable
    :math:`ψ(φ) = u\\,φ' + (1 - u)\\,(π + 2\\arctan(\\tan(φ'/2 - π/2)/k))`, :math:`φ' = φ - c + π`: a
    mixture of the uniform density and a wrapped Cauchy density of width ``k`` around ``c``. ``ψ`` is
    an analytic, increasing, periodic change of variable, so the midpoint rule in ``ψ`` (weights
    :math:`2π / (n\\,ψ'(φ_j))`) converges spectrally for smooth periodic integrands, like the uniform
    rule does. ``ψ`` is inverted by bisection (float64, to round-off).

    >>> phi, w = lobe_phi_nodes(32, torch.tensor([1.0]), torch.tensor([0.05]))
    >>> abs(float(w.sum()) - 2 * math.pi) < 1e-12, abs(float((w * torch.cos(phi)).sum())) < 1e-12
    (True, True)
    """
    k = np.clip(concentration.detach().cpu().numpy().astype(np.float64), 1e-6, 1.0)[:, None]
    target = 2 * math.pi * (np.arange(n, dtype=np.float64) + 0.5) / n

    def psi(x):  # x = φ - c + π in (0, 2π): the peak at π
        return uniform * x + (1 - uniform) * (math.pi + 2 * np.arctan(np.tan(x / 2 - math.pi / 2) / k))

    lo = np.zeros((k.shape[0], n))
    hi = np.full_like(lo, 2 * math.pi)
    for _ in range(56):  # bisection (numpy, small arrays): 2π / 2**56 < 1e-16
        mid = (lo + hi) / 2
        below = psi(mid) < target
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    x = (lo + hi) / 2
    s = np.tan(x / 2 - math.pi / 2)
    dpsi = uniform + (1 - uniform) * (1 + s * s) / (k * (1 + (s / k) ** 2))
    phi = np.remainder(x + center.detach().cpu().numpy().astype(np.float64)[:, None] - math.pi, 2 * math.pi)
    return torch.from_numpy(phi).to(center.device), torch.from_numpy(2 * math.pi / (n * dpsi)).to(center.device)
