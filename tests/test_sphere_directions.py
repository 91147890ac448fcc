"""Lobe-sharing directions, M_l, conditioning and SH -> IFD weight conversion."""
import math

import pytest
import torch

from torch_ifd.sphere import real_sh
from torch_ifd.sphere.directions import (
    condition_numbers,
    optimize_directions,
    sh_to_ifd_weights,
    zh_directions,
    zh_matrices,
)


def test_shipped_directions_are_unit_and_lobe_shared():
    d = zh_directions(32)
    assert d.shape == (63, 3)
    assert torch.allclose(d.norm(dim=-1), torch.ones(63, dtype=torch.float64))
    assert torch.equal(zh_directions(5), d[:9])


def test_conditioning_of_every_band():
    kappa = condition_numbers(32)
    assert kappa.shape == (32,)
    assert float(kappa[0]) == pytest.approx(1.0)
    assert float(kappa.max()) < 60.0  # measured max 48.4 (band 22); random directions give 1e3+


def test_gram_is_legendre_of_dots():
    # addition theorem: (M_l^T M_l)_ij = P_l(z_i . z_j)
    d = zh_directions(8)
    for l, m in enumerate(zh_matrices(8)):
        k = 2 * l + 1
        dots = (d[:k] @ d[:k].T).clamp(-1, 1).numpy()
        import numpy as np
        from scipy.special import eval_legendre

        assert torch.allclose(m.T @ m, torch.from_numpy(eval_legendre(l, dots)), atol=1e-12)


def test_weights_reproduce_band_limited_function():
    order = 6
    g = torch.Generator().manual_seed(1)
    c = torch.randn(order * order, dtype=torch.float64, generator=g)
    lam = sh_to_ifd_weights(c, order)
    pts = torch.randn(50, 3, dtype=torch.float64, generator=g)
    pts = pts / pts.norm(dim=-1, keepdim=True)
    ref = real_sh(pts, order) @ c
    dirs = zh_directions(order)
    recon = torch.zeros(50, dtype=torch.float64)
    for l in range(order):
        # rotated zonal harmonic y_l^0(R_j w) = sqrt(4pi/(2l+1)) y_l^0(0,0,1) P_l(z_j . w) ... via the addition theorem
        yl = real_sh(pts, l + 1)[:, l * l :]
        yz = real_sh(dirs[: 2 * l + 1], l + 1)[:, l * l :]
        zh = math.sqrt(4 * math.pi / (2 * l + 1)) * yl @ yz.T  # (50, 2l+1)
        recon = recon + zh @ lam[l * l : (l + 1) ** 2]
    assert (recon - ref).abs().max() < 1e-10


def test_optimizer_is_deterministic_and_conditions_well():
    a = optimize_directions(3, seed=3, iterations=4)
    b = optimize_directions(3, seed=3, iterations=4)
    assert torch.equal(a, b)
    assert float(condition_numbers(3, a).max()) < 10


def test_errors():
    with pytest.raises(ValueError, match="order"):
        zh_directions(33)
    with pytest.raises(ValueError, match="order"):
        zh_directions(0)
    with pytest.raises(ValueError, match="last dimension"):
        sh_to_ifd_weights(torch.zeros(10, dtype=torch.float64), 3)
