"""Real orthonormal spherical harmonics (SH) evaluated with a stable recurrence.

Convention (the Conventions page, ``docs/conventions.rst``): real SH indexed ``(l, m)``,
``m = -l..l``, flattened as ``k = l*l + l + m``; the sign convention is the one of the Wikipedia table of real spherical
harmonics, i.e. :math:`y_1^{-1} \\propto y`, :math:`y_1^0 \\propto z`, :math:`y_1^1 \\propto x`
(no Condon–Shortley phase in the real functions):

.. math::

    y_l^m = \\begin{cases}
        \\sqrt2\\,K_l^m\\,P_l^m(\\cos\\theta)\\cos(m\\phi) & m>0\\\\
        K_l^0\\,P_l^0(\\cos\\theta) & m=0\\\\
        \\sqrt2\\,K_l^{|m|}\\,P_l^{|m|}(\\cos\\theta)\\sin(|m|\\phi) & m<0
    \\end{cases}

The recurrence never forms factorials: it runs on fully normalised values of
:math:`q_l^m = K_l^m P_l^m(z)/\\sin^m\\theta` (a polynomial in ``z``) and multiplies by
:math:`\\sin^m\\theta\\,e^{im\\phi} = (x+iy)^m`, so it is stable to high order, exact at the poles and
needs no trigonometric function. Everything is a torch expression: batched, any device, float32 or
float64, differentiable.

References
----------
P.-P. Sloan, "Efficient Spherical Harmonic Evaluation", JCGT 2(2), 2013.
"""
from __future__ import annotations

import math
from typing import List, Tuple

import torch

from .._checks import check_floating, check_int, check_tensor

__all__ = ["real_sh", "sh_index", "legendre_q", "MAX_ORDER"]

#: The largest order the tests certify (the recurrence itself has no hard limit).
MAX_ORDER = 64


def sh_index(l: int, m: int) -> int:
    """Flat index ``l*l + l + m`` of the real SH ``y_l^m``."""
    return l * l + l + m


def legendre_q(z: torch.Tensor, order: int) -> List[List[torch.Tensor]]:
    """Normalised associated Legendre factors :math:`q_l^m(z) = K_l^m P_l^m(z) / \\sin^m\\theta`.

    Parameters
    ----------
    z : Tensor, any shape
        :math:`\\cos\\theta`.
    order : int
        Number of bands ``N``; returns ``q[m][l - m]`` for ``0 <= m <= l < N``.

    Notes
    -----
    Recurrences (fully normalised, stable):
    :math:`q_0^0 = 1/\\sqrt{4\\pi}`, :math:`q_m^m = \\sqrt{(2m+1)/(2m)}\\,q_{m-1}^{m-1}`,
    :math:`q_{m+1}^m = \\sqrt{2m+3}\\,z\\,q_m^m`,
    :math:`q_l^m = a_l^m (z\\,q_{l-1}^m - b_l^m q_{l-2}^m)` with
    :math:`a_l^m = \\sqrt{(4l^2-1)/(l^2-m^2)}`, :math:`b_l^m = \\sqrt{((l-1)^2-m^2)/(4(l-1)^2-1)}`.
    """
    q: List[List[torch.Tensor]] = []
    qmm = torch.full_like(z, 1.0 / math.sqrt(4.0 * math.pi))
    for m in range(order):
        if m > 0:
            qmm = qmm * math.sqrt((2.0 * m + 1.0) / (2.0 * m))
        col = [qmm]
        if m + 1 < order:
            col.append(math.sqrt(2.0 * m + 3.0) * z * qmm)
        for l in range(m + 2, order):
            a = math.sqrt((4.0 * l * l - 1.0) / (l * l - m * m))
            b = math.sqrt(((l - 1.0) ** 2 - m * m) / (4.0 * (l - 1.0) ** 2 - 1.0))
            col.append(a * (z * col[-1] - b * col[-2]))
        q.append(col)
    return q


def sh_azimuthal(x: torch.Tensor, y: torch.Tensor, order: int) -> Tuple[List[torch.Tensor], List[torch.Tensor]]:
    """``C_m + i S_m = (x + i y)^m`` for ``0 <= m < order`` (no trigonometry)."""
    c = [torch.ones_like(x)]
    s = [torch.zeros_like(x)]
    for _ in range(1, order):
        c_prev, s_prev = c[-1], s[-1]
        c.append(c_prev * x - s_prev * y)
        s.append(c_prev * y + s_prev * x)
    return c, s


def real_sh(directions: torch.Tensor, order: int) -> torch.Tensor:
    """Evaluate all real orthonormal SH of bands ``l < order`` at unit directions.

    Parameters
    ----------
    directions : Tensor, shape (..., 3)
        Unit vectors ``(x, y, z)`` (world frame, +z up). They are used as given (not renormalised),
        so the result is a polynomial in ``x, y, z``, smooth everywhere and differentiable.
    order : int
        Number of bands ``N >= 1``; ``N**2`` functions are returned.

    Returns
    -------
    Tensor, shape (..., order**2)
        ``out[..., l*l + l + m] = y_l^m(direction)``.

    Examples
    --------
    >>> import torch
    >>> from torch_ifd.sphere import real_sh
    >>> real_sh(torch.tensor([[0.0, 0.0, 1.0]]), 3).shape
    torch.Size([1, 9])
    """
    check_floating(check_tensor(directions, "directions"), "directions")
    if directions.dim() < 1 or directions.shape[-1] != 3:
        raise ValueError(f"directions must have shape (..., 3), got shape {tuple(directions.shape)}")
    order = check_int(order, "order", minimum=1)
    x, y, z = directions.unbind(-1)
    q = legendre_q(z, order)
    c, s = sh_azimuthal(x, y, order)
    out: List[torch.Tensor] = [None] * (order * order)  # type: ignore[list-item]
    sqrt2 = math.sqrt(2.0)
    for l in range(order):
        out[sh_index(l, 0)] = q[0][l]
        for m in range(1, l + 1):
            qlm = sqrt2 * q[m][l - m]
            out[sh_index(l, m)] = qlm * c[m]
            out[sh_index(l, -m)] = qlm * s[m]
    return torch.stack(out, dim=-1)


# ----------------------------------------------------------------------------------------------
# Separable (latitude x longitude) forms, used for fast projections and syntheses on grids.
# y_l^m(theta, phi) = A_k(theta) * T_m(phi) with A_k = sqrt2 q_l^|m| sin^|m| theta (m != 0), q_l^0,
# and T_m = cos(m phi) (m > 0), 1 (m = 0), sin(|m| phi) (m < 0).
# ----------------------------------------------------------------------------------------------


def sh_m_of_index(order: int) -> torch.Tensor:
    """``m`` of every flat index ``k < order**2`` as a long tensor."""
    return torch.tensor([m for l in range(order) for m in range(-l, l + 1)], dtype=torch.long)


def sh_latitude_basis(cos_theta: torch.Tensor, sin_theta: torch.Tensor, order: int) -> torch.Tensor:
    """Latitude factors ``A_k`` of shape ``(len, order**2)`` for given ``cos θ`` and (signed) ``sin θ``.

    A negative ``sin θ`` (a row past a pole) yields the value across the pole, as the direction
    ``(sinθ cosφ, sinθ sinφ, cosθ)`` does.
    """
    q = legendre_q(cos_theta, order)
    powers = [torch.ones_like(sin_theta)]
    for _ in range(1, order):
        powers.append(powers[-1] * sin_theta)
    cols = []
    sqrt2 = math.sqrt(2.0)
    for l in range(order):
        for m in range(-l, l + 1):
            am = abs(m)
            v = q[am][l - am] * powers[am]
            cols.append(v if m == 0 else sqrt2 * v)
    return torch.stack(cols, dim=-1)


def sh_longitude_basis(phi: torch.Tensor, order: int) -> torch.Tensor:
    """Longitude factors ``T_m(φ)``, shape ``(len, 2*order-1)``, column ``m + order - 1``."""
    cols = []
    for m in range(-(order - 1), order):
        if m < 0:
            cols.append(torch.sin(-m * phi))
        elif m == 0:
            cols.append(torch.ones_like(phi))
        else:
            cols.append(torch.cos(m * phi))
    return torch.stack(cols, dim=-1)


def sh_longitude_integrals(phi_edges: torch.Tensor, order: int) -> torch.Tensor:
    """Exact integrals of ``T_m`` over the cells ``[phi_edges[j], phi_edges[j+1]]``, shape ``(cells, 2*order-1)``."""
    a, b = phi_edges[:-1], phi_edges[1:]
    cols = []
    for m in range(-(order - 1), order):
        if m < 0:
            k = -m
            cols.append((torch.cos(k * a) - torch.cos(k * b)) / k)
        elif m == 0:
            cols.append(b - a)
        else:
            cols.append((torch.sin(m * b) - torch.sin(m * a)) / m)
    return torch.stack(cols, dim=-1)


def sh_project_grid(values: torch.Tensor, lat: torch.Tensor, lon: torch.Tensor, order: int) -> torch.Tensor:
    """Project values on a separable grid: ``c_k = Σ_ij v[..., i, j] lat[i, k] lon[j, m(k)]``.

    ``lat`` (rows, order**2) already holds the latitude quadrature weights (``dz``), ``lon``
    (cols, 2*order-1) the longitude weights. Returns ``(..., order**2)``.
    """
    v = values @ lon.to(values)  # (..., rows, 2N-1)
    mk = sh_m_of_index(order).to(values.device) + order - 1
    return (v[..., mk] * lat.to(values)).sum(-2)


def sh_synthesize_grid(coeffs: torch.Tensor, lat: torch.Tensor, lon: torch.Tensor, order: int) -> torch.Tensor:
    """Evaluate ``Σ_k c_k A_k(θ_i) T_m(k)(φ_j)`` on a grid: coeffs ``(..., order**2)`` -> ``(..., rows, cols)``."""
    mk = sh_m_of_index(order).to(coeffs.device) + order - 1
    b = coeffs.unsqueeze(-2) * lat.to(coeffs)  # (..., rows, N^2)
    acc = b.new_zeros(b.shape[:-1] + (2 * order - 1,))
    acc = acc.index_add(-1, mk, b)
    return acc @ lon.to(coeffs).transpose(0, 1)
