"""Real SH: against scipy.special.sph_harm_y, orthonormality, separable forms, gradients, errors."""
import math

import numpy as np
import pytest
import scipy.special as sp
import torch

from torch_ifd.sphere.harmonics import (
    real_sh,
    sh_latitude_basis,
    sh_longitude_basis,
    sh_m_of_index,
    sh_project_grid,
    sh_synthesize_grid,
)


def _random_dirs(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    d[0] = torch.tensor([0.0, 0.0, 1.0])
    d[1] = torch.tensor([0.0, 0.0, -1.0])
    return d.to(dtype)


def _scipy_real_sh(d, order):
    d = d.numpy()
    th = np.arccos(np.clip(d[:, 2], -1, 1))
    ph = np.arctan2(d[:, 1], d[:, 0])
    out = np.zeros((d.shape[0], order * order))
    for l in range(order):
        for m in range(-l, l + 1):
            if m > 0:
                v = math.sqrt(2) * (-1) ** m * sp.sph_harm_y(l, m, th, ph).real
            elif m < 0:
                v = math.sqrt(2) * (-1) ** m * sp.sph_harm_y(l, -m, th, ph).imag
            else:
                v = sp.sph_harm_y(l, 0, th, ph).real
            out[:, l * l + l + m] = v
    return torch.from_numpy(out)


def test_matches_scipy_to_order_33_float64():
    d = _random_dirs(300)
    ours = real_sh(d, 33)
    ref = _scipy_real_sh(d, 33)
    assert (ours - ref).abs().max() < 1e-11


def test_float32_close_to_float64():
    d = _random_dirs(200)
    y64 = real_sh(d, 32)
    y32 = real_sh(d.float(), 32)
    assert y32.dtype == torch.float32
    assert (y32.double() - y64).abs().max() < 5e-5


def test_wikipedia_signs_low_order():
    d = torch.tensor([[0.6, 0.0, 0.8], [0.0, 0.6, 0.8]], dtype=torch.float64)
    y = real_sh(d, 2)
    c = math.sqrt(3 / (4 * math.pi))
    assert torch.allclose(y[:, 0], torch.full((2,), 0.5 / math.sqrt(math.pi), dtype=torch.float64))
    assert torch.allclose(y[:, 1:], c * d[:, [1, 2, 0]])  # y_1^{-1} ~ y, y_1^0 ~ z, y_1^1 ~ x


def test_orthonormal_by_quadrature():
    order = 10
    x, w = np.polynomial.legendre.leggauss(2 * order)
    nphi = 4 * order
    z = torch.tensor(x)
    phi = 2 * math.pi * (torch.arange(nphi, dtype=torch.float64) + 0.5) / nphi
    s = torch.sqrt(1 - z * z)
    d = torch.stack([s[:, None] * torch.cos(phi), s[:, None] * torch.sin(phi), z[:, None].expand(-1, nphi)], -1).reshape(-1, 3)
    wt = (torch.tensor(w)[:, None] * (2 * math.pi / nphi)).expand(-1, nphi).reshape(-1)
    y = real_sh(d, order)
    gram = (y * wt[:, None]).T @ y
    assert (gram - torch.eye(order * order, dtype=torch.float64)).abs().max() < 1e-12


def test_batched_shapes_and_module_consistency():
    d = _random_dirs(24).reshape(2, 3, 4, 3)
    y = real_sh(d, 4)
    assert y.shape == (2, 3, 4, 16)
    assert torch.allclose(y.reshape(-1, 16), real_sh(d.reshape(-1, 3), 4))


def test_separable_forms_equal_direct_evaluation():
    order = 7
    theta = torch.linspace(-0.3, math.pi + 0.3, 11, dtype=torch.float64)  # past the poles too
    phi = torch.linspace(0, 2 * math.pi, 13, dtype=torch.float64)
    lat = sh_latitude_basis(torch.cos(theta), torch.sin(theta), order)
    lon = sh_longitude_basis(phi, order)
    mk = sh_m_of_index(order) + order - 1
    sep = lat[:, None, :] * lon[None, :, mk]
    d = torch.stack(
        [torch.sin(theta)[:, None] * torch.cos(phi), torch.sin(theta)[:, None] * torch.sin(phi), torch.cos(theta)[:, None].expand(-1, 13)],
        -1,
    )
    assert (sep - real_sh(d, order)).abs().max() < 1e-12
    c = torch.randn(2, order * order, dtype=torch.float64)
    synth = sh_synthesize_grid(c, lat, lon, order)
    assert torch.allclose(synth, (real_sh(d, order) * c[:, None, None, :]).sum(-1))
    v = torch.randn(2, 11, 13, dtype=torch.float64)
    proj = sh_project_grid(v, lat, lon, order)
    assert torch.allclose(proj, (v[..., None] * real_sh(d, order)[None]).sum((1, 2)))


def test_gradcheck():
    d = _random_dirs(5).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: real_sh(x, 4), (d,))


def test_errors():
    with pytest.raises(ValueError, match="shape"):
        real_sh(torch.zeros(4, 2), 3)
    with pytest.raises(ValueError, match="order"):
        real_sh(torch.zeros(4, 3), 0)
    with pytest.raises(TypeError, match="floating"):
        real_sh(torch.zeros(4, 3, dtype=torch.long), 2)
    with pytest.raises(TypeError, match="torch.Tensor"):
        real_sh(np.zeros((4, 3)), 2)
