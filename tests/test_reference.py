"""The brute-force oracle itself, checked against scipy and the analytic kernels."""

import numpy as np
import pytest
import scipy.ndimage as ndi
import torch

import torch_ifd as ifd
from torch_ifd.planar.reference import (
    anisotropic_gaussian_fn,
    exact_filter2d,
    gaussian_derivative_fn,
    kernel_fn_from_tensor,
)


def test_untransformed_equals_scipy_correlate():
    img = torch.rand(1, 2, 20, 17, dtype=torch.float64)
    R = 12
    yy, xx = torch.meshgrid(torch.arange(-R, R + 1.0, dtype=torch.float64), torch.arange(-R, R + 1.0, dtype=torch.float64), indexing="ij")
    k = anisotropic_gaussian_fn(3.0, 1.5)(xx, yy)  # [row = y, col = x]
    out = exact_filter2d(img, anisotropic_gaussian_fn(3.0, 1.5), R)
    for c in range(2):
        ref = ndi.correlate(img[0, c].numpy(), k.numpy(), mode="mirror")
        assert np.abs(out[0, c].numpy() - ref).max() < 1e-6


@pytest.mark.parametrize("angle,scale", [(0.7, 1.0), (-2.0, 1.6)])
def test_transformed_equals_correlate_with_transformed_kernel(angle, scale):
    img = torch.rand(1, 1, 18, 18, dtype=torch.float64)
    for fn, k in [
        (anisotropic_gaussian_fn(3.0, 1.5), ifd.anisotropic_gaussian(3.0 * scale, 1.5 * scale, angle=angle)),
        # g_k(y) = g(y/k)/k^2 for a second derivative is k^2 * d2G_{k sigma}
        (gaussian_derivative_fn(2.5, 1.5, "xy"), scale**2 * ifd.gaussian_derivative(2.5 * scale, 1.5 * scale, "xy", angle=angle)),
    ]:
        R = k.shape[0] // 2
        out = exact_filter2d(img, fn, R, angle=angle, scale=scale)
        ref = ndi.correlate(img[0, 0].numpy(), k.numpy(), mode="mirror")
        # the analytic kernels are truncated at 4 sigma and renormalised: ~1e-4 relative
        assert np.abs(out[0, 0].numpy() - ref).max() < 3e-4 * np.abs(ref).max()


def test_points_subset_and_tensor_kernel():
    img = torch.rand(1, 1, 15, 15, dtype=torch.float64)
    k = ifd.anisotropic_gaussian(2.0, 2.0)
    full = exact_filter2d(img, kernel_fn_from_tensor(k), k.shape[0] // 2)
    ref = ndi.correlate(img[0, 0].numpy(), k.numpy(), mode="mirror")
    assert np.abs(full[0, 0].numpy() - ref).max() < 1e-12
    pix = torch.tensor([[0, 0], [3, 7], [14, 2]])
    sub = exact_filter2d(img, kernel_fn_from_tensor(k), k.shape[0] // 2, pixels=pix)
    assert torch.allclose(sub[0, 0], full[0, 0][pix[:, 1], pix[:, 0]])


def test_derivative_order_is_validated():
    with pytest.raises(ValueError, match="order"):
        gaussian_derivative_fn(1.0, 1.0, "xz")
