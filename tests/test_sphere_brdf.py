"""Analytic BRDFs: normalisation, reciprocity, symmetries, limits and errors (by quadrature)."""
import math

import pytest
import torch

from torch_ifd.sphere import GGX, AnisotropicGGX, Lambert, Phong
from torch_ifd.sphere.quadrature import hemisphere_quadrature


def _hemisphere(n=200):
    return hemisphere_quadrature(n)


def _albedo(brdf, wo, n=200):
    d, w = _hemisphere(n)
    rho = brdf.eval(d, torch.as_tensor(wo, dtype=torch.float64).expand_as(d))
    return (rho * (d[..., 2] * w)[..., None]).sum((0, 1))


def _rand_pairs(k=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(k, 3, generator=g, dtype=torch.float64)
    b = torch.randn(k, 3, generator=g, dtype=torch.float64)
    a[:, 2] = a[:, 2].abs() + 0.05
    b[:, 2] = b[:, 2].abs() + 0.05
    return a / a.norm(dim=-1, keepdim=True), b / b.norm(dim=-1, keepdim=True)


def test_lambert_value_and_albedo():
    b = Lambert((0.2, 0.5, 1.0))
    wi, wo = _rand_pairs()
    assert torch.allclose(b.eval(wi, wo), torch.tensor([0.2, 0.5, 1.0], dtype=torch.float64).expand(64, 3) / math.pi)
    assert torch.allclose(_albedo(Lambert(), [0.3, 0.0, math.sqrt(0.91)]), torch.ones(1, dtype=torch.float64), atol=1e-10)


def test_phong_normalised_at_normal_incidence():
    for n in (1.0, 10.0, 100.0):
        assert float(_albedo(Phong(n), [0.0, 0.0, 1.0], 300)[0]) == pytest.approx(1.0, rel=1e-4)


def test_ggx_reciprocity_and_energy():
    wi, wo = _rand_pairs()
    for b in (GGX(0.3, 0.04), GGX(0.7, (0.9, 0.5, 0.2)), AnisotropicGGX(0.2, 0.5, 0.04)):
        assert torch.allclose(b.eval(wi, wo), b.eval(wo, wi), rtol=1e-12)
    # f0 = 1 conductor at normal incidence: only microfacets with theta_h < 45 deg reflect above the
    # horizon, a fraction 1/(1+alpha^2) of D cos(theta_h); Smith masking removes up to ~20% more
    for alpha in (0.1, 0.3, 0.6):
        a = float(_albedo(GGX(alpha, 1.0), [0.0, 0.0, 1.0], 150)[0])
        bound = 1.0 / (1.0 + alpha * alpha)
        assert 0.75 * bound < a <= bound


def test_ggx_distribution_normalised():
    # with f0=1 and G2 -> the Smith term, sum D(h) cos(th_h) dh = 1 is checked through a tiny alpha limit
    # directly: D(h) integrates to 1 against cos(theta_h)
    d, w = _hemisphere(400)
    for a in (0.1, 0.5):
        a2 = a * a
        ch = d[..., 2]
        D = a2 / (math.pi * (ch * ch * (a2 - 1) + 1) ** 2)
        assert float((D * ch * w).sum()) == pytest.approx(1.0, rel=1e-6)


def test_aniso_reduces_to_isotropic_and_is_symmetric():
    wi, wo = _rand_pairs()
    assert torch.allclose(AnisotropicGGX(0.3, 0.3).eval(wi, wo), GGX(0.3).eval(wi, wo), rtol=1e-12)
    b = AnisotropicGGX(0.2, 0.5)
    for s in ((-1, 1, 1), (1, -1, 1), (-1, -1, 1)):
        f = torch.tensor(s, dtype=torch.float64)
        assert torch.allclose(b.eval(wi * f, wo * f), b.eval(wi, wo), rtol=1e-12)
    # anisotropic: swapping x and y changes the value
    sw = [1, 0, 2]
    assert not torch.allclose(b.eval(wi[:, sw], wo[:, sw]), b.eval(wi, wo))


def test_below_horizon_is_zero_and_param_override():
    wi, wo = _rand_pairs()
    down = wi * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    for b in (Lambert(), Phong(20), GGX(0.3), AnisotropicGGX(0.2, 0.5)):
        assert torch.all(b.eval(down, wo) == 0) and torch.all(b.eval(wi, down) == 0)
    alpha = torch.full((64,), 0.6, dtype=torch.float64)
    assert torch.allclose(GGX(0.3).eval(wi, wo, alpha), GGX(0.6).eval(wi, wo))
    assert torch.allclose(AnisotropicGGX(0.2, 0.5).eval(wi, wo, alpha), AnisotropicGGX(0.2, 0.6).eval(wi, wo))
    assert torch.allclose(Phong(10).eval(wi, wo, alpha * 50), Phong(30).eval(wi, wo))


def test_sum_brdf():
    wi, wo = _rand_pairs()
    s = Lambert(0.5) + GGX(0.3)
    assert s.param_name == "alpha" and s.channels == 1
    assert torch.allclose(s.eval(wi, wo), Lambert(0.5).eval(wi, wo) + GGX(0.3).eval(wi, wo))


def test_errors():
    with pytest.raises(ValueError, match="alpha"):
        GGX(alpha=0.0)
    with pytest.raises(ValueError, match="f0"):
        GGX(0.3, f0=1.5)
    with pytest.raises(ValueError, match="RGB triple"):
        Lambert((0.1, 0.2))
    with pytest.raises(ValueError, match="albedo"):
        Lambert(-1.0)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        GGX().eval(torch.zeros(3, 2), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="no spatially varying"):
        Lambert().eval(torch.zeros(3), torch.zeros(3), torch.zeros(()))
    with pytest.raises(TypeError):
        GGX().eval([0, 0, 1], torch.zeros(3))


def test_cache_key_tells_brdfs_apart():
    from torch_ifd.sphere import MERL

    assert GGX(0.3).cache_key() == GGX(0.3).cache_key()
    keys = [b.cache_key() for b in (GGX(0.3), GGX(0.3, 0.05), GGX(0.31), Phong(32.0), Lambert(0.5) + GGX(0.3),
                                    AnisotropicGGX(0.2, 0.5), AnisotropicGGX(0.5, 0.2))]
    assert len(set(keys)) == len(keys)
    table = torch.rand(3, 4, 4, 8, dtype=torch.float64)
    other = table.clone()
    other[0, 1, 2, 3] += 1e-9  # measured data differing in one bin
    assert MERL(table).cache_key() == MERL(table.clone()).cache_key() != MERL(other).cache_key()

    class UserBRDF(Lambert):  # code outside the package may change without its attributes changing
        pass

    assert UserBRDF().cache_key() is None
    assert (Lambert() + UserBRDF()).cache_key() is None
