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


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("f, H, W", [(2, 17, 30), (4, 40, 9), (8, 33, 33)])
def test_upsample_into_matches_separable_linear_interpolation(dtype, f, H, W):
    # coarse sample i sits on pixel f i; each output pixel is the linear interpolation along both
    # axes (numpy's interp per row, then per column: an independent implementation), written in
    # place into a channels-last (H, W, C) slice
    from torch_ifd._separable import upsample_into
    from torch_ifd.planar.prefilter import _linear_taps

    rng = np.random.default_rng(f + H + W)
    C = 3
    hc, wc = -(-(H - 1) // f) + 1, -(-(W - 1) // f) + 1
    coarse = rng.random((C, hc, wc)).astype(dtype)
    out = np.full((H, W, C), np.nan, dtype=dtype)
    taps = [tuple(t.numpy() for t in _linear_taps(n, f, size, None)) for n, size in ((H, hc), (W, wc))]
    upsample_into(coarse, taps[0], taps[1], out)
    pos_y, pos_x = np.arange(H) / f, np.arange(W) / f
    rows = np.stack([[np.interp(pos_y, np.arange(hc), coarse[c, :, j]) for j in range(wc)] for c in range(C)])  # (C, wc, H)
    ref = np.stack([[np.interp(pos_x, np.arange(wc), rows[c, :, y]) for y in range(H)] for c in range(C)])  # (C, H, W)
    tol = 1e-6 if dtype == np.float32 else 1e-13
    assert np.abs(out - ref.transpose(1, 2, 0)).max() < tol
