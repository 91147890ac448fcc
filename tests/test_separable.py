"""Separable correlation (torch_ifd._separable) against scipy.ndimage.correlate1d."""
import numpy as np
import pytest
import torch
from scipy import ndimage

from torch_ifd._separable import separable_filter

# torch/kornia border names -> scipy.ndimage modes (reflect about the edge pixel = scipy 'mirror')
SCIPY_MODE = {"reflect": "mirror", "replicate": "nearest", "circular": "wrap", "constant": "constant"}


def _oracle(x: np.ndarray, kx: np.ndarray, ky: np.ndarray, border: str) -> np.ndarray:
    mode = SCIPY_MODE[border]
    y = ndimage.correlate1d(x, kx, axis=-1, mode=mode, cval=0.0)
    return ndimage.correlate1d(y, ky, axis=-2, mode=mode, cval=0.0)


@pytest.mark.parametrize("backend", ["numba", "torch"])
@pytest.mark.parametrize("border", sorted(SCIPY_MODE))
@pytest.mark.parametrize("shape", [(2, 3, 23, 31), (1, 1, 9, 40), (3, 1, 40, 8)])
def test_matches_scipy(backend, border, shape):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(shape, generator=g, dtype=torch.float64)
    kx = torch.randn(7, generator=g, dtype=torch.float64)
    ky = torch.randn(5, generator=g, dtype=torch.float64)
    got = separable_filter(x, kx, ky, border, backend=backend)
    want = _oracle(x.numpy(), kx.numpy(), ky.numpy(), border)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", ["reflect", "replicate", "circular", "constant"])
def test_numba_kernel_longer_than_the_image(border):
    # several reflections/wraps: the kernel index mapping must follow scipy's periodic extension
    x = torch.randn(1, 2, 3, 4, dtype=torch.float64)
    k = torch.randn(11, dtype=torch.float64)
    got = separable_filter(x, k, k, border, backend="numba")
    np.testing.assert_allclose(got.numpy(), _oracle(x.numpy(), k.numpy(), k.numpy(), border), rtol=1e-12, atol=1e-12)


def test_float32_and_gradient_path():
    x = torch.rand(2, 2, 16, 18)
    k = torch.tensor([0.25, 0.5, 0.25])
    a = separable_filter(x, k, k, backend="numba")
    b = separable_filter(x, k, k, backend="torch")
    assert a.dtype == torch.float32 and float((a - b).abs().max()) < 1e-6
    xd = torch.rand(1, 2, 9, 10, dtype=torch.float64, requires_grad=True)
    kd = torch.tensor([0.2, 0.5, 0.3], dtype=torch.float64)
    # auto takes the differentiable path when a gradient is needed
    assert torch.autograd.gradcheck(lambda t: separable_filter(t, kd, kd.flip(0)), (xd,))


def test_bad_border():
    with pytest.raises(ValueError, match="border_type"):
        separable_filter(torch.rand(1, 1, 8, 8), torch.ones(3), torch.ones(3), "mirror")
