"""Gauss–Legendre quadrature rules on the sphere, shared by the tables, the tests and the benchmarks.

* :func:`hemisphere_nodes` / :func:`hemisphere_quadrature`: the upper hemisphere, Gauss–Legendre in
  θ over ``(0, π/2)`` (where cosine-weighted BRDF slices are smooth) times the uniform midpoint rule
  in φ (periodic, so exact for trigonometric polynomials of degree below ``n_phi``).
* :func:`row_nodes`: Gauss–Legendre in ``z = cos θ`` over each row of a lat-long map.

Everything is float64.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np
import torch

__all__ = ["hemisphere_nodes", "hemisphere_directions", "hemisphere_quadrature", "row_nodes"]


def hemisphere_nodes(n_theta: int, n_phi: Optional[int] = None) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """θ nodes ``(nt,)``, their weights times ``sin θ`` ``(nt,)``, φ nodes ``(np,)`` and the φ weight.

    ``n_phi`` defaults to ``2 n_theta``. The weights integrate ``f(θ, φ) dω`` over ``z > 0``.

    >>> th, wt, ph, wp = hemisphere_nodes(40)
    >>> round(float(wt.sum()) * wp * len(ph), 12) == round(2 * math.pi, 12)  # the hemisphere's area
    True
    """
    n_phi = 2 * n_theta if n_phi is None else n_phi
    x, w = np.polynomial.legendre.leggauss(n_theta)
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
    xg, wg = np.polynomial.legendre.leggauss(nodes)
    edges = torch.cos(math.pi * torch.arange(height + 1, dtype=torch.float64) / height)
    top, bot = edges[:-1], edges[1:]
    half = (top - bot) / 2
    mid = (top + bot) / 2
    return mid[:, None] + half[:, None] * torch.tensor(xg)[None], half[:, None] * torch.tensor(wg)[None]
