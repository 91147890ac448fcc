"""Tests of torch_ifd.steered (the denoiser's pilot='ifd' route): each step against an independent computation."""
import math

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

import torch_ifd as ifd
from torch_ifd import steered as dn


def _psnr(a, b):
    return 10 * math.log10(1.0 / float(((a - b) ** 2).mean()))


def _camera(size=96):
    from skimage import data

    return torch.from_numpy(data.camera()[100:100 + size, 200:200 + size].astype(np.float64) / 255)[None, None]


def _noisy(clean, sigma, seed=0):
    g = torch.Generator().manual_seed(seed)
    return clean + sigma * torch.randn(clean.shape, generator=g, dtype=clean.dtype)


# ------------------------------------------------------------------------------------------------ Wiener
@pytest.mark.parametrize("step", [1, 2, 3])
def test_wiener_with_exact_pilot_and_no_noise_is_the_identity(step):
    # all gains are 1 when sigma -> 0: the sliding orthonormal DCT reconstructs every patch exactly
    y = torch.rand(2, 1, 23, 31, dtype=torch.float64)
    out, div = dn.wiener_dct(y, y, torch.full((2,), 1e-9, dtype=torch.float64), step=step)
    assert torch.allclose(out, y, atol=1e-12)
    assert torch.allclose(div, torch.ones_like(div), atol=1e-9)


@pytest.mark.parametrize("step", [1, 2, 3])
def test_wiener_divergence_equals_the_autograd_jacobian_diagonal(step):
    # at fixed pilot the filter is linear in y; its exact diagonal from autograd is the oracle
    torch.manual_seed(0)
    H = W = 20
    pilot = _camera(H)
    y = pilot + 0.05 * torch.randn_like(pilot)
    sigma = torch.tensor([0.05], dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(lambda z: dn.wiener_dct(z, pilot, sigma, step=step)[0], y)
    diag = jac.reshape(H * W, H * W).diagonal().reshape(H, W)
    _, div = dn.wiener_dct(y, pilot, sigma, step=step)
    inner = (slice(7, H - 7), slice(7, W - 7))  # reflections into the border padding are neglected there
    assert torch.allclose(div[0, 0][inner], diag[inner], atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("step", [1, 2, 3, 5])
def test_wiener_kernel_equals_the_torch_path(dtype, step):
    # the fused numba kernel (separable transforms, strip-shared passes, rows in disjoint rounds)
    # against the unfold / (64, 64) matrix / fold path
    g = torch.Generator().manual_seed(step)
    y = torch.rand(3, 1, 29, 41, generator=g, dtype=torch.float64)
    pilot = y + 0.1 * torch.randn(y.shape, generator=g, dtype=torch.float64)
    sigma = torch.tensor([0.02, 0.1, 0.3], dtype=torch.float64)
    ref = dn.wiener_dct(y, pilot, sigma, step=step, backend="torch")
    got = dn.wiener_dct(y.to(dtype), pilot.to(dtype), sigma, step=step, backend="numba")
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    for a, b in zip(got, ref):
        assert a.dtype == dtype and a.shape == b.shape
        assert float((a.double() - b).abs().max()) < tol
    with pytest.raises(ValueError, match="gradient"):
        dn.wiener_dct(y.requires_grad_(), pilot, sigma, backend="numba")
    with pytest.raises(ValueError, match="8 x 8 patches"):
        dn.wiener_dct(y.detach(), pilot, sigma, patch=4, backend="numba")


def test_wiener_shrinks_noise_toward_the_pilot():
    clean = _camera(64)
    noisy = _noisy(clean, 0.1)
    out, _ = dn.wiener_dct(noisy, clean, torch.tensor([0.1], dtype=torch.float64))
    assert _psnr(out, clean) > _psnr(noisy, clean) + 8


# ------------------------------------------------------------------------------------------------ pilot
def test_pilot_applies_one_linear_filter_to_image_and_probe():
    clean = _camera(48).float()
    noisy = _noisy(clean, 0.08)
    sigma = torch.tensor([0.08])
    probe = (torch.randint(0, 2, noisy.shape, generator=torch.Generator().manual_seed(1)) * 2 - 1).float()
    pilot, fp = dn.steered_pilot(noisy, sigma, probe)
    _, f_noisy = dn.steered_pilot(noisy, sigma, noisy)  # the image itself as the probe: F y = pilot
    _, f_mix = dn.steered_pilot(noisy, sigma, 2 * probe - 0.5 * noisy)  # linearity at fixed guidance
    assert torch.allclose(f_noisy, pilot, atol=1e-6)
    assert torch.allclose(f_mix, 2 * fp - 0.5 * pilot, atol=1e-5)
    assert _psnr(pilot, clean) > _psnr(noisy, clean) + 5


def test_pilot_keeps_a_constant_image_constant():
    const = torch.full((1, 1, 40, 40), 0.3)
    pilot, _ = dn.steered_pilot(const, torch.tensor([0.05]), torch.zeros_like(const))
    assert torch.allclose(pilot, const, atol=1e-5)


# ------------------------------------------------------------------------------------------------ SURE
def test_sure_blend_with_a_global_window_minimises_sure_over_alpha():
    # window=None makes alpha one number: it must be the minimiser of the SURE of alpha*a + (1-alpha)*b,
    # found here by brute-force search over alpha
    torch.manual_seed(2)
    clean = _camera(40)
    sigma = 0.1
    y = _noisy(clean, sigma)
    a = torch.from_numpy(gaussian_filter(y[0, 0].numpy(), 1.0, mode="reflect"))[None, None]
    b = y.clone()
    div_a = torch.full_like(y, float(gaussian_filter(np.pad([[1.0]], 20), 1.0, mode="constant")[20, 20]))
    div_b = torch.ones_like(y)
    out = dn.sure_blend(y, a, div_a, b, div_b, torch.tensor([sigma], dtype=torch.float64), window=None)
    alphas = torch.linspace(0, 1, 2001, dtype=torch.float64)
    sure = [float(((t * a + (1 - t) * b - y) ** 2).mean() + 2 * sigma**2 * (t * div_a + (1 - t) * div_b).mean())
            for t in alphas]
    best = float(alphas[int(np.argmin(sure))])
    alpha = float(((out - b) / (a - b))[0, 0, 10, 10])
    assert abs(alpha - best) < 1e-3


def test_sure_blend_prefers_the_better_estimate_locally():
    clean = _camera(64)
    sigma = torch.tensor([0.1], dtype=torch.float64)
    y = _noisy(clean, 0.1)
    good = clean.clone()
    out = dn.sure_blend(y, good, torch.zeros_like(y), y, torch.ones_like(y), sigma)
    assert _psnr(out, clean) > _psnr(y, clean) + 15


def test_rademacher_probe_is_a_function_of_the_coordinates():
    from torch_ifd.steered import rademacher_probe

    full = rademacher_probe(3, 3, (0, 96), (0, 80))
    assert full.shape == (3, 1, 96, 80) and bool((full.abs() == 1).all())
    assert abs(float(full.mean())) < 0.02  # balanced
    # windows are cut from the same pattern, channels and seeds differ
    assert torch.equal(rademacher_probe(3, 3, (37, 90), (5, 61)), full[..., 37:90, 5:61])
    assert float((full[0] == full[1]).float().mean()) < 0.55
    assert float((rademacher_probe(4, 3, (0, 96), (0, 80)) == full).float().mean()) < 0.55
    # no visible structure: neighbouring pixels are uncorrelated
    assert abs(float((full[..., 1:, :] * full[..., :-1, :]).mean())) < 0.03
    assert abs(float((full[..., :, 1:] * full[..., :, :-1]).mean())) < 0.03


def test_the_ifd_route_beats_a_blur_and_keeps_a_constant_image():
    clean = _camera(64).float()
    noisy = _noisy(clean, 0.1)
    out = ifd.denoise(noisy, sigma=0.1, pilot="ifd")
    assert _psnr(out, clean) > _psnr(noisy, clean) + 6
    const = torch.full((1, 1, 64, 64), 0.123)
    assert float((ifd.denoise(const, sigma=0.2, pilot="ifd") - 0.123).abs().max()) <= 1 / 255
