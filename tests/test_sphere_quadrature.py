"""Quadrature rules on the hemisphere: the graded (lobe) rules against closed forms and scipy's adaptive quadrature."""
import math

import pytest
import torch
from scipy import integrate

from torch_ifd.sphere.quadrature import hemisphere_nodes, lobe_phi_nodes, lobe_theta_nodes


@pytest.mark.parametrize("center,width", [(0.0, 0.05), (0.7, 0.02), (1.55, 0.1), (math.pi / 2, 1.0)])
def test_lobe_theta_nodes_integrate_polynomials_in_cos(center, width):
    th, w = lobe_theta_nodes(64, torch.tensor([center]), torch.tensor([width]))
    assert th.shape == w.shape == (1, 64)
    assert bool((th >= 0).all() and (th <= math.pi / 2).all() and (w > 0).all())
    for k in range(0, 24, 3):  # ∫_0^{π/2} cos^k θ sin θ dθ = 1 / (k + 1)
        assert float((w * torch.cos(th) ** k).sum()) == pytest.approx(1 / (k + 1), rel=1e-11)


@pytest.mark.parametrize("center,eps", [(0.4, 0.01), (1.2, 0.03), (1.5, 0.005)])
def test_lobe_theta_nodes_resolve_a_near_pole(center, eps):
    """A Lorentzian of width eps (poles at center ± i eps, like a GGX lobe) times sin θ: the graded rule
    with 64 nodes matches scipy's adaptive quadrature; plain Gauss–Legendre with 64 nodes does not."""
    f = lambda t: eps / ((t - center) ** 2 + eps**2) * torch.cos(3 * t)  # noqa: E731
    g = lambda t: eps / ((t - center) ** 2 + eps**2) * math.cos(3 * t) * math.sin(t)  # noqa: E731
    ref, abserr = integrate.quad(g, 0, math.pi / 2, points=[center], limit=400, epsabs=1e-14, epsrel=1e-13)
    assert abserr < 1e-10
    th, w = lobe_theta_nodes(64, torch.tensor([center]), torch.tensor([eps]))
    graded = float((w * f(th)).sum())
    t0, w0, _, _ = hemisphere_nodes(64)
    plain = float((w0 * f(t0)).sum())
    assert abs(graded - ref) < 1e-9 * abs(ref)
    assert abs(plain - ref) > 1e3 * abs(graded - ref)


def test_lobe_phi_nodes_integrate_trigonometric_polynomials_and_a_sharp_peak():
    c = torch.tensor([0.3, 2.0, math.pi], dtype=torch.float64)
    k = torch.tensor([1.0, 0.05, 0.01], dtype=torch.float64)
    phi, w = lobe_phi_nodes(96, c, k)
    assert phi.shape == (3, 96) and bool((w > 0).all()) and bool((phi >= 0).all() and (phi < 2 * math.pi).all())
    assert torch.allclose(w.sum(1), torch.full((3,), 2 * math.pi, dtype=torch.float64), rtol=0, atol=1e-12)
    for m in range(1, 12):  # ∫ cos(mφ) = ∫ sin(mφ) = 0, resolved although nodes cluster around c
        assert float((w * torch.cos(m * phi)).sum(1).abs().max()) < 1e-10
        assert float((w * torch.sin(m * phi)).sum(1).abs().max()) < 1e-10
    # wrapped Cauchy peaks (integral 1) as sharp as each row's concentration, r = (1 - k)/(1 + k):
    # uniform nodes miss the sharpest one (error r**n = 14%), the graded ones do not
    r = (1 - k[1:, None]) / (1 + k[1:, None])
    peak = lambda p, cc, r: (1 - r * r) / (2 * math.pi * (1 + r * r - 2 * r * torch.cos(p - cc)))  # noqa: E731
    assert float((w[1:] * peak(phi[1:], c[1:, None], r)).sum(1).sub(1).abs().max()) < 1e-9
    uni = 2 * math.pi * (torch.arange(96, dtype=torch.float64) + 0.5) / 96
    assert abs(float((2 * math.pi / 96 * peak(uni, math.pi, r[1])).sum()) - 1) > 1e-2
