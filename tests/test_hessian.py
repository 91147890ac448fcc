"""Tests for torch_ifd.derivatives: quadratics (closed form), skimage reference, signs, errors, autograd."""
import math

import numpy as np
import pytest
import torch
from skimage.feature import hessian_matrix

from torch_ifd.derivatives import eigen2x2, gaussian_kernels1d, hessian, structure_tensor


def _grid(H, W, dtype=torch.float64):
    y, x = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    return x, y


def _smooth_random(H, W, seed=0):
    rng = np.random.default_rng(seed)
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(rng.standard_normal((H, W)), 1.0)


def test_shape_dtype_device():
    img = torch.rand(2, 3, 20, 24)
    out = hessian(img, sigma=1.5)
    assert out.shape == (2, 3, 3, 20, 24)
    assert out.dtype == torch.float32
    assert hessian(img.double(), 1.5).dtype == torch.float64


def test_kernel_moments():
    g0, g1, g2 = gaussian_kernels1d(1.3)
    t = torch.arange(g0.numel(), dtype=torch.float64) - g0.numel() // 2
    assert abs(float(g0.sum()) - 1) < 1e-14
    assert abs(float((t * g1).sum()) - 1) < 1e-14 and abs(float(g1.sum())) < 1e-14
    assert abs(float(g2.sum())) < 1e-14 and abs(float((t**2 * g2).sum()) - 2) < 1e-13
    # the moment correction is tiny: the kernels are still the analytic Gaussian derivatives
    s = 1.3
    g2_exact = (t**2 / s**4 - 1 / s**2) * torch.exp(-0.5 * (t / s) ** 2) / (math.sqrt(2 * math.pi) * s)
    assert float((g2 - g2_exact).abs().max()) < 1e-6


@pytest.mark.parametrize("sigma", [0.8, 2.0, 3.5])
def test_exact_on_quadratics(sigma):
    H, W = 48, 56
    x, y = _grid(H, W)
    a, b, c, d, e = 0.3, -0.7, 1.1, 2.0, -3.0
    f = a * x**2 + b * x * y + c * y**2 + d * x + e * y + 5.0
    img = torch.stack([f, -2 * f])[None]  # (1, 2, H, W)
    out = hessian(img, sigma=sigma)
    r = int(math.ceil(6 * sigma))
    inner = out[..., r:-r, r:-r]
    expected = torch.tensor([2 * a, b, 2 * c], dtype=torch.float64)
    assert torch.allclose(inner[0, 0], expected[:, None, None].expand_as(inner[0, 0]), atol=1e-9)
    assert torch.allclose(inner[0, 1], -2 * expected[:, None, None].expand_as(inner[0, 1]), atol=1e-9)


def test_signs_follow_conventions():
    # f = x*y with y pointing down (row index) and x along columns: f_xy = +1.
    x, y = _grid(40, 40)
    out = hessian((x * y)[None, None], sigma=1.0)[0, 0, :, 20, 20]
    assert torch.allclose(out, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-10)
    # a bright horizontal ridge (constant along x) has a strongly negative yy and ~0 xx
    ridge = torch.exp(-0.5 * ((y - 20) / 2) ** 2)
    h = hessian(ridge[None, None], sigma=1.5)[0, 0, :, 20, 20]
    assert h[2] < -0.05 and abs(float(h[0])) < 1e-10 and abs(float(h[1])) < 1e-10


@pytest.mark.parametrize("sigma", [1.5, 2.5, 4.0])
def test_matches_skimage(sigma):
    img = _smooth_random(64, 72, seed=int(sigma * 10))
    ref = np.stack(hessian_matrix(img, sigma=sigma, mode="mirror", order="xy", use_gaussian_derivatives=True))
    ours = hessian(torch.from_numpy(img)[None, None], sigma=sigma)[0, 0].numpy()
    r = int(math.ceil(6 * sigma))
    inner = (slice(None), slice(r, -r), slice(r, -r))
    rel_inner = np.abs(ours[inner] - ref[inner]).max() / np.abs(ref[inner]).max()
    assert rel_inner <= 1e-4, rel_inner
    # (near the border skimage's two successive first-derivative passes mirror the first derivative
    # evenly, which is not the mirrored signal's derivative, so only interior pixels are compared)


def test_border_types_run_and_agree_inside():
    img = torch.rand(1, 1, 40, 40, dtype=torch.float64)
    outs = [hessian(img, 1.5, border_type=b) for b in ("reflect", "replicate", "circular", "constant")]
    for o in outs[1:]:
        assert torch.allclose(o[..., 10:-10, 10:-10], outs[0][..., 10:-10, 10:-10], atol=1e-12)


def test_structure_tensor_on_linear_ramp():
    x, y = _grid(40, 44)
    img = torch.stack([2 * x - y, x + 3 * y])[None]
    J = structure_tensor(img, sigma=1.0, rho=1.5)
    assert J.shape == (1, 1, 3, 40, 44)
    # sum over channels of (fx^2, fx fy, fy^2) = (4+1, -2+3, 1+9)
    expected = torch.tensor([5.0, 1.0, 10.0], dtype=torch.float64)
    assert torch.allclose(J[0, 0, :, 12, 12], expected, atol=1e-9)
    Jc = structure_tensor(img, sigma=1.0, rho=1.5, reduce_channels=False)
    assert Jc.shape == (1, 2, 3, 40, 44)
    assert torch.allclose(Jc[0, 1, :, 12, 12], torch.tensor([1.0, 3.0, 9.0], dtype=torch.float64), atol=1e-9)


def test_eigen2x2_vs_eigh():
    t = torch.randn(5, 3, 4, 6, dtype=torch.float64)
    lam1, lam2, ang = eigen2x2(t)
    M = torch.stack([torch.stack([t[:, 0], t[:, 1]], -1), torch.stack([t[:, 1], t[:, 2]], -1)], -2)
    ev = torch.linalg.eigvalsh(M)  # ascending
    assert torch.allclose(lam1, ev[..., 1], atol=1e-12) and torch.allclose(lam2, ev[..., 0], atol=1e-12)
    v = torch.stack([torch.cos(ang), torch.sin(ang)], -1)
    Mv = (M @ v[..., None])[..., 0]
    assert torch.allclose(Mv, lam1[..., None] * v, atol=1e-10)


def test_gradcheck():
    img = torch.rand(1, 1, 6, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: hessian(t, 0.7, truncate=2.0), (img,), fast_mode=True)


def test_errors():
    with pytest.raises(TypeError, match="image"):
        hessian(np.zeros((1, 1, 8, 8)), 1.0)
    with pytest.raises(TypeError, match="floating"):
        hessian(torch.zeros(1, 1, 8, 8, dtype=torch.int64), 1.0)
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        hessian(torch.zeros(8, 8), 1.0)
    with pytest.raises(ValueError, match="sigma"):
        hessian(torch.zeros(1, 1, 8, 8), 0.0)
    with pytest.raises(TypeError, match="sigma"):
        hessian(torch.zeros(1, 1, 8, 8), "1")
    with pytest.raises(ValueError, match="border_type"):
        hessian(torch.zeros(1, 1, 8, 8), 1.0, border_type="wrap")
    with pytest.raises(ValueError, match="too large"):
        hessian(torch.zeros(1, 1, 8, 8), 3.0)
    with pytest.raises(ValueError, match="truncate"):
        hessian(torch.zeros(1, 1, 8, 8), 1.0, truncate=-1)


# ------------------------------------------------------------------ IFD-based estimator
def _rel(a, b):
    return float((a - b).norm() / b.norm())


@pytest.mark.parametrize("sigma", [2.0, 3.0])
def test_ifd_hessian_agrees_with_kornia_estimator(sigma):
    from torch_ifd.derivatives import ifd_hessian

    img = torch.from_numpy(_smooth_random(80, 88, seed=3))[None, None]
    ref = hessian(img, sigma)
    ours = ifd_hessian(img, sigma)
    assert ours.shape == ref.shape == (1, 1, 3, 80, 88)
    r = int(math.ceil(6 * sigma))
    for c in range(3):  # xx, xy, yy (yy from the xx filter rotated by 90 degrees)
        assert _rel(ours[0, 0, c, r:-r, r:-r], ref[0, 0, c, r:-r, r:-r]) < 0.06, c


def test_ifd_hessian_scale_map_and_quadratic():
    from torch_ifd.derivatives import ifd_hessian

    img = torch.from_numpy(_smooth_random(80, 80, seed=4))[None, None].expand(2, 2, 80, 80)
    sigma = torch.full((1, 1, 80, 80), 2.0, dtype=torch.float64)
    sigma[..., 40:] = 3.0
    ours = ifd_hessian(img, sigma)
    assert ours.shape == (2, 2, 3, 80, 80)
    left, right = hessian(img, 2.0), hessian(img, 3.0)
    assert _rel(ours[..., 16:64, 14:30], left[..., 16:64, 14:30]) < 0.06
    assert _rel(ours[..., 16:64, 52:66], right[..., 16:64, 52:66]) < 0.06
    # quadratic: the scale-normalised filters must still give (2a, b, 2c)
    x, y = _grid(64, 64)
    f = (0.2 * x**2 - 0.5 * x * y + 0.3 * y**2)[None, None]
    h = ifd_hessian(f, 2.5)[0, 0, :, 24:40, 24:40].mean(dim=(-1, -2))
    assert torch.allclose(h, torch.tensor([0.4, -0.5, 0.6], dtype=torch.float64), atol=0.02)


def test_ifd_hessian_errors():
    from torch_ifd.derivatives import ifd_hessian

    with pytest.raises(ValueError, match="sigma"):
        ifd_hessian(torch.zeros(1, 1, 16, 16), -1.0)
    with pytest.raises(ValueError, match="sigma"):
        ifd_hessian(torch.zeros(1, 1, 16, 16), torch.ones(1, 1, 8, 8))
    with pytest.raises(ValueError, match="terms"):
        ifd_hessian(torch.zeros(1, 1, 16, 16), 2.0, terms=0)


def _random_quadratic(H, W, seed):
    """f = c + b.y + y^T A y / 2 about the image centre, random coefficients; returns (f, (A_xx, A_xy, A_yy))."""
    rng = np.random.default_rng(seed)
    a = torch.from_numpy(rng.standard_normal(6))
    x, y = _grid(H, W)
    x, y = x - W / 2, y - H / 2
    f = 0.5 * a[0] * x**2 + a[1] * x * y + 0.5 * a[2] * y**2 + a[3] * x + a[4] * y + a[5]
    return f, a[:3]


def _ifd_margin(sigma: float) -> int:
    """Pixels from the border where ifd_hessian's lookups and prefilter taps stay inside the image:
    the packaged 64-term fits reach 19.5 px (max |offset| + 5 level sigmas) at sigma = 2."""
    return int(math.ceil(sigma / 2.0 * 20.0)) + 2


@pytest.mark.parametrize("sigma", [2.0, 1.5, 3.0])
def test_ifd_hessian_exact_on_random_quadratics(sigma):
    # oracle: the closed-form Hessian of the quadratic. Before the moment-constrained fits the relative
    # error was 7.8e-2 (sigma 2), 9.3e-2 (1.5), 4.5e-2 (3) on 110 px images; the issue target is 1e-3.
    from torch_ifd.derivatives import ifd_hessian

    r = _ifd_margin(sigma)
    n = 2 * r + 12
    for seed in range(3):
        f, A = _random_quadratic(n, n + 6, seed)
        h = ifd_hessian(f[None, None], sigma)[0, 0, :, r:-r, r:-r]
        err = float((h - A[:, None, None]).abs().max() / A.norm())
        assert err < 1e-8, (seed, err)


def test_ifd_hessian_sigma_map_exact_where_sigma_is_the_fitted_scale():
    from torch_ifd.derivatives import ifd_hessian

    r = _ifd_margin(3.0)
    f, A = _random_quadratic(2 * r + 40, 2 * r + 40, seed=7)
    sigma = torch.full((1, 1, *f.shape), 2.0, dtype=torch.float64)
    h = ifd_hessian(f[None, None], sigma)[0, 0, :, r:-r, r:-r]  # a constant map: the exact-scale path
    assert float((h - A[:, None, None]).abs().max() / A.norm()) < 1e-8
    sigma[..., f.shape[-1] // 2:] = 3.0  # two scales: a scale space, interpolated in log sigma
    h = ifd_hessian(f[None, None], sigma)[0, 0]
    # each output pixel depends on its own sigma only (the scale space is global): no margin at the step
    left = h[:, r:-r, r:f.shape[-1] // 2]
    right = h[:, r:-r, f.shape[-1] // 2:-r]
    assert float((left - A[:, None, None]).abs().max() / A.norm()) < 1e-8
    # where the map is not 2 too: quadratic lookups add no share to the second moment (bilinear ones
    # missed it by up to 1e-2 there)
    assert float((right - A[:, None, None]).abs().max() / A.norm()) < 1e-8


@pytest.mark.parametrize("lo, hi", [(1.1, 2.9), (0.6, 6.0)])
def test_ifd_hessian_exact_on_random_quadratics_at_per_pixel_sigma(lo, hi):
    # oracle: the closed-form Hessian of the quadratic; the issue asks <= 1e-3 relative on interior
    # pixels. Bilinear lookups gave 6e-2 for a map in [1.1, 2.9] (their share of the second moment and
    # the variance of slices mixed linearly in log sigma both depend on the scale)
    from torch_ifd.derivatives import ifd_hessian

    r = _ifd_margin(hi)
    n = 2 * r + 10
    y, x = torch.meshgrid(torch.arange(n, dtype=torch.float64), torch.arange(n + 4, dtype=torch.float64), indexing="ij")
    sigma = (lo + (hi - lo) * (0.5 + 0.5 * torch.sin(x / 9.0) * torch.cos(y / 6.0)))[None, None]
    for seed in range(2):
        f, A = _random_quadratic(n, n + 4, seed)
        h = ifd_hessian(f[None, None], sigma)[0, 0, :, r:-r, r:-r]
        err = float((h - A[:, None, None]).abs().max() / A.norm())
        assert err < 1e-8, (seed, err)
