"""Tests of torch_ifd.planar.kernels against closed forms and independent rasterisations."""
import math

import numpy as np
import pytest
import torch

from torch_ifd.planar.kernels import anisotropic_gaussian, box, check_kernel, disk, gaussian_derivative, motion_line


def _coords(K):
    r = np.arange(K) - K // 2
    y, x = np.meshgrid(r, r, indexing="ij")
    return x.astype(np.float64), y.astype(np.float64)


def _gauss(x, y, su, sv, angle=0.0):
    c, s = math.cos(angle), math.sin(angle)
    u, v = c * x + s * y, -s * x + c * y
    return np.exp(-0.5 * ((u / su) ** 2 + (v / sv) ** 2)) / (2 * math.pi * su * sv)


# ------------------------------------------------------------------------- Gaussian
def test_anisotropic_gaussian_closed_form_and_moments():
    g = anisotropic_gaussian(3.0, 1.5)
    assert g.dtype == torch.float64 and g.shape == (25, 25)  # 2 * ceil(4 * 3) + 1
    x, y = _coords(25)
    ref = _gauss(x, y, 3.0, 1.5)
    np.testing.assert_allclose(g.numpy(), ref / ref.sum(), rtol=1e-12, atol=0)
    assert abs(float(g.sum()) - 1.0) < 1e-12
    # second moments of a sampled Gaussian equal sigma^2 up to truncation at 4 sigma
    gx = float((g.numpy() * x**2).sum())
    gy = float((g.numpy() * y**2).sum())
    assert abs(gx - 9.0) / 9.0 < 5e-3 and abs(gy - 2.25) / 2.25 < 5e-3
    assert abs(float((g.numpy() * x * y).sum())) < 1e-12


def test_anisotropic_gaussian_isotropic_default_size_dtype_angle():
    g = anisotropic_gaussian(2.0)
    torch.testing.assert_close(g, g.T)
    g32 = anisotropic_gaussian(2.0, 1.0, size=11, dtype=torch.float32)
    assert g32.dtype == torch.float32 and g32.shape == (11, 11)
    # a quarter turn swaps the axes: the +x axis goes to +y
    a = anisotropic_gaussian(4.0, 1.0, size=33)
    b = anisotropic_gaussian(4.0, 1.0, size=33, angle=math.pi / 2)
    torch.testing.assert_close(b, a.T, atol=1e-15, rtol=0)
    # a general angle matches the rotated closed form
    c = anisotropic_gaussian(4.0, 1.0, size=33, angle=0.4)
    x, y = _coords(33)
    ref = _gauss(x, y, 4.0, 1.0, 0.4)
    np.testing.assert_allclose(c.numpy(), ref / ref.sum(), rtol=1e-12)
    # rotating by +0.4 rad points the long axis along (cos 0.4, sin 0.4): pixel (x=8, y=3.4) is large
    assert c[16 + 3, 16 + 8] > c[16 - 3, 16 + 8]


@pytest.mark.parametrize("order", ["x", "y", "xx", "xy", "yy"])
def test_gaussian_derivative_matches_finite_differences(order):
    su, sv = 3.0, 2.0
    g = gaussian_derivative(su, sv, order=order, size=31)
    x, y = _coords(31)
    h = 1e-4
    G = lambda xx, yy: _gauss(xx, yy, su, sv)  # noqa: E731
    fd = {
        "x": (G(x + h, y) - G(x - h, y)) / (2 * h),
        "y": (G(x, y + h) - G(x, y - h)) / (2 * h),
        "xx": (G(x + h, y) - 2 * G(x, y) + G(x - h, y)) / h**2,
        "yy": (G(x, y + h) - 2 * G(x, y) + G(x, y - h)) / h**2,
        "xy": (G(x + h, y + h) - G(x + h, y - h) - G(x - h, y + h) + G(x - h, y - h)) / (4 * h * h),
    }[order]
    # the kernel uses the unit-sum sampled Gaussian (sum = 1 + O(1e-13) here) times the analytic factor
    np.testing.assert_allclose(g.numpy(), fd, atol=1e-6 * np.abs(fd).max(), rtol=1e-5)


def test_gaussian_derivative_correlation_sign_on_ramps():
    # correlation sum_t f(x + t) g(t) with f = linear / quadratic ramps
    g = gaussian_derivative(2.5, order="x").numpy()
    x, y = _coords(g.shape[0])
    assert abs((g * x).sum() + 1.0) < 1e-5  # d/dx-of-G kernel gives -1 on f = x (5 sigma truncation)
    gxx = gaussian_derivative(2.5, order="xx").numpy()
    assert abs((gxx * x**2).sum() - 2.0) < 1e-4  # second derivative of x^2 is 2
    gxy = gaussian_derivative(2.5, 1.5, order="xy").numpy()
    assert abs((gxy * x * y).sum() - 1.0) < 1e-4
    assert abs(gxx.sum()) < 1e-4 and abs(gxy.sum()) < 1e-12


def test_gaussian_bad_input():
    with pytest.raises(ValueError, match="sigma_u"):
        anisotropic_gaussian(0.0)
    with pytest.raises(ValueError, match="sigma_v"):
        anisotropic_gaussian(1.0, -2.0)
    with pytest.raises(TypeError, match="sigma_u"):
        anisotropic_gaussian("3")
    with pytest.raises(ValueError, match="size must be odd"):
        anisotropic_gaussian(1.0, size=10)
    with pytest.raises(ValueError, match="order"):
        gaussian_derivative(1.0, order="xxx")


# ------------------------------------------------------------------------- area kernels
def _supersampled(K, inside, n=64):
    sub = (np.arange(n) + 0.5) / n - 0.5
    x, y = _coords(K)
    xs = x[..., None, None] + sub[None, None, None, :]
    ys = y[..., None, None] + sub[None, None, :, None]
    return inside(xs, ys).mean(axis=(-1, -2))


def test_disk_area_coverage():
    k = disk(3.3)
    K = k.shape[0]
    ref = _supersampled(K, lambda x, y: x * x + y * y <= 3.3**2)
    # 32x32 vs 64x64 supersampling: boundary pixels agree to ~1/64 of a pixel's area
    np.testing.assert_allclose(k.numpy(), ref / ref.sum(), atol=1.5e-2 / ref.sum())
    assert abs(float(k.sum()) - 1.0) < 1e-12
    torch.testing.assert_close(k, k.T)
    torch.testing.assert_close(k, k.flip(0))


def test_box_exact():
    torch.testing.assert_close(box(3.0), torch.full((3, 3), 1 / 9, dtype=torch.float64))
    b = box(2.0)  # covers [-1, 1]^2: edge pixels half covered
    w = torch.tensor([0.5, 1.0, 0.5], dtype=torch.float64)
    torch.testing.assert_close(b, torch.outer(w, w) / 4.0)
    r = box(4.0, 2.0)  # width along x (columns)
    assert r.shape == (5, 5)
    assert float(r[2, 0]) > 0 and float(r[0, 2]) == 0.0


def test_motion_line():
    m = motion_line(5.0)
    c = m.shape[0] // 2
    torch.testing.assert_close(m[c, c - 2:c + 3], torch.full((5,), 0.2, dtype=torch.float64))
    assert float(m.sum() - m[c].sum()) < 1e-12
    v = motion_line(5.0, angle=math.pi / 2)
    torch.testing.assert_close(v, m.T, atol=1e-12, rtol=0)
    d = motion_line(8.0, angle=math.pi / 4, thickness=2.0)
    ref = _supersampled(d.shape[0], lambda x, y: (np.abs((x + y) / math.sqrt(2)) <= 4) & (np.abs((y - x) / math.sqrt(2)) <= 1))
    np.testing.assert_allclose(d.numpy(), ref / ref.sum(), atol=1.5e-2 / ref.sum())


def test_area_kernel_bad_input():
    with pytest.raises(ValueError, match="radius"):
        disk(-1.0)
    with pytest.raises(ValueError, match="width"):
        box(0.0)
    with pytest.raises(ValueError, match="thickness"):
        motion_line(3.0, thickness=0.0)
    with pytest.raises(ValueError, match="size"):
        disk(2.0, size=4)


# ------------------------------------------------------------------------- check_kernel
def test_check_kernel_accepts_and_converts():
    k = torch.ones(3, 5, dtype=torch.float32)
    out = check_kernel(k)
    assert out.dtype == torch.float64 and out.shape == (3, 5)
    out[0, 0] = 7.0
    assert k[0, 0] == 1.0  # a copy


@pytest.mark.parametrize(
    "bad, exc, match",
    [
        (np.ones((3, 3)), TypeError, "my_filter must be a torch.Tensor"),
        (torch.ones(3, 3, dtype=torch.int64), TypeError, "floating"),
        (torch.ones(3, 3, dtype=torch.complex64), TypeError, "real"),
        (torch.ones(3, 3, 3), ValueError, "2D"),
        (torch.ones(4, 3), ValueError, "odd"),
        (torch.tensor([[0.0, float("nan"), 0.0]]), ValueError, "finite"),
        (torch.zeros(3, 3), ValueError, "all zeros"),
    ],
)
def test_check_kernel_errors(bad, exc, match):
    with pytest.raises(exc, match=match):
        check_kernel(bad, "my_filter")
