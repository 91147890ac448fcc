"""Gaussian prefiltering: separable and FFT paths against scipy, reflect padding, scale space."""
import math

import numpy as np
import pytest
import scipy.ndimage as ndi
import skimage.data
import torch

from torch_ifd.planar.prefilter import (
    TRUNCATE,
    gaussian_blur,
    gaussian_stack,
    reflect_pad,
    scale_space_sigmas,
)


def _camera(h=96, w=80):
    return skimage.data.camera()[100:100 + h, 150:150 + w].astype(np.float64) / 255


@pytest.mark.parametrize("sigma", [0.8, 1.7, 3.5, 9.0])
def test_blur_matches_scipy(sigma):
    # scipy's 'mirror' is reflection about the edge sample centres, our convention
    f = _camera()
    ref = ndi.gaussian_filter(f, sigma, mode="mirror", truncate=TRUNCATE)
    out = gaussian_blur(torch.from_numpy(f)[None, None], sigma)[0, 0].numpy()
    assert np.abs(out - ref).max() < 1e-6


def test_stack_shapes_and_paths_agree():
    img = torch.rand(2, 3, 40, 33, dtype=torch.float64)
    sig = [0.0, 1.0, 2.9, 3.1, 7.0]
    st = gaussian_stack(img, sig)
    assert st.shape == (2, 3, 5, 40, 33)
    assert torch.equal(st[:, :, 0], img)
    for j, s in enumerate(sig[1:], 1):
        ref = ndi.gaussian_filter(img[1, 2].numpy(), s, mode="mirror", truncate=TRUNCATE)
        assert np.abs(st[1, 2, j].numpy() - ref).max() < 1e-6


def test_blur_of_tiny_image_wider_than_kernel_reach():
    # torch's own reflect pad refuses pads larger than the input; ours reflects periodically
    img = torch.rand(1, 1, 3, 5, dtype=torch.float64)
    out = gaussian_blur(img, 4.0)
    ref = ndi.gaussian_filter(img[0, 0].numpy(), 4.0, mode="mirror", truncate=TRUNCATE)
    assert np.abs(out[0, 0].numpy() - ref).max() < 1e-9
    assert torch.allclose(out.mean(), img.mean(), atol=0.2)


@pytest.mark.parametrize("pad", [1, 4, 11])
def test_reflect_pad_matches_numpy(pad):
    x = torch.arange(20.0).reshape(1, 1, 4, 5)
    ref = np.pad(x[0, 0].numpy(), pad, mode="reflect")
    assert np.array_equal(reflect_pad(x, pad, pad)[0, 0].numpy(), ref)


def test_constant_image_stays_constant():
    img = torch.full((1, 2, 17, 23), 0.37, dtype=torch.float64)
    st = gaussian_stack(img, [0.5, 2.0, 6.0, 20.0])
    assert torch.allclose(st, torch.full_like(st, 0.37), atol=1e-12)


def test_scale_space_interpolation_accuracy():
    """Linear interpolation in log sigma between third-octave slices: >= 60 dB on a natural image."""
    f = torch.from_numpy(_camera(128, 128))[None, None]
    sigmas, offsets = scale_space_sigmas([1.0, 2.0], 1.0, 2.0, per_octave=3)
    assert sigmas[0] == pytest.approx(1.0) and sigmas[-1] >= 4.0 * (1 - 1e-9)
    assert offsets == pytest.approx([0.0, 3.0])
    st = gaussian_stack(f, sigmas)
    for z in [0.5, 1.25, 4.7]:
        j = int(z)
        t = z - j
        approx = (1 - t) * st[:, :, j] + t * st[:, :, j + 1]
        exact = gaussian_blur(f, 2.0 ** (z / 3))
        err = (approx - exact)[..., 16:-16, 16:-16]
        psnr = -20 * math.log10(float(err.pow(2).mean().sqrt()))
        assert psnr > 60.0


def test_stack_is_differentiable():
    img = torch.rand(1, 1, 5, 6, dtype=torch.float64, requires_grad=True)
    torch.autograd.gradcheck(lambda x: gaussian_stack(x, [1.0, 3.5]), (img,), fast_mode=True)


def test_bad_inputs():
    with pytest.raises(ValueError, match="image"):
        gaussian_blur(torch.rand(3, 8, 8), 1.0)
    with pytest.raises(TypeError, match="floating"):
        gaussian_blur(torch.ones(1, 1, 8, 8, dtype=torch.int64), 1.0)
    with pytest.raises(ValueError, match="sigmas"):
        gaussian_stack(torch.rand(1, 1, 8, 8), [-1.0])
    with pytest.raises(ValueError, match="sigmas"):
        gaussian_stack(torch.rand(1, 1, 8, 8), [])


@pytest.mark.parametrize("sigma", [12.5, 30.0])
def test_wide_slices_on_decimated_grid_are_accurate(sigma):
    f = skimage.data.camera().astype(np.float64) / 255
    ref = ndi.gaussian_filter(f, sigma, mode="mirror", truncate=TRUNCATE)
    out = gaussian_stack(torch.from_numpy(f)[None, None], [sigma])[0, 0, 0].numpy()
    exact = gaussian_stack(torch.from_numpy(f)[None, None], [sigma], exact=True)[0, 0, 0].numpy()
    assert np.abs(exact - ref).max() < 1e-6
    m = int(3 * sigma)
    err = (out - ref)[:-m, :-m]  # the far border reflects about a point up to 1 px further
    assert -20 * math.log10(float(np.sqrt((err**2).mean()))) > 70.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_decimated_slices_fused_and_differentiable_paths_agree(dtype):
    # without a gradient the numba kernel upsamples each decimated slice straight into the
    # channels-last stack; with one, torch's lerps and a copy do it: both the same interpolation
    img = torch.rand(2, 3, 70, 53, dtype=dtype, generator=torch.Generator().manual_seed(5))
    sig = [1.5, 12.0, 20.0, 26.0, 50.0]  # factors 1, 2, 2, 4, 8
    fused = gaussian_stack(img, sig)
    grad = gaussian_stack(img.clone().requires_grad_(True), sig)
    assert grad.requires_grad
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    assert float((fused - grad.detach()).abs().max()) < tol
