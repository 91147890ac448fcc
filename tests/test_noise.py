"""Tests of torch_ifd.noise: the white estimate, noise models and their files, and the estimator
against noise whose statistics are known in closed form."""
import json
import math

import numpy as np
import pytest
import scipy.fft
import torch
import torch.nn.functional as F

from torch_ifd.colour import opponent_matrix
from torch_ifd.noise import (NoiseModel, NoiseProfileError, channel_noise_sigma, estimate_noise, estimate_noise_sigma,
                             haar_diagonal)


def _smooth(H=128, W=128, C=1):
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    base = 0.5 + 0.3 * torch.sin(x / 15) * torch.cos(y / 20)
    return torch.stack([base * (0.8 + 0.1 * c) for c in range(C)])[None]


def _ring():
    return torch.arange(8)[:, None] + torch.arange(8)[None]


# ------------------------------------------------------------------------------------------------ white
def test_estimate_noise_sigma():
    g = torch.Generator().manual_seed(0)
    for sigma in (0.02, 0.05, 0.1):
        noisy = (_smooth()[0, 0] + sigma * torch.randn(128, 128, generator=g, dtype=torch.float64))[None, None]
        est = estimate_noise_sigma(noisy.expand(2, 3, 128, 128))
        assert est.shape == (2,) and abs(float(est[0]) / sigma - 1) < 0.1
    with pytest.raises(ValueError, match="2x2"):
        estimate_noise_sigma(torch.rand(1, 1, 1, 8))


def test_haar_diagonal_is_the_orthonormal_hh_band():
    x = torch.rand(1, 1, 6, 8, dtype=torch.float64)
    hh = haar_diagonal(x)
    # oracle: the 2x2 block's product of the 1D orthonormal Haar high-pass filters [1, -1] / sqrt 2
    k = torch.tensor([[1.0, -1.0], [-1.0, 1.0]], dtype=torch.float64) / 2
    ref = F.conv2d(x, k[None, None], stride=2)
    assert torch.allclose(hh, ref, atol=1e-15)
    assert channel_noise_sigma(x).shape == (1, 1)


# ------------------------------------------------------------------------------------------------ models
def test_level_map_interpolates_linearly_and_holds_the_ends():
    x = torch.tensor([0.1, 0.4, 0.9], dtype=torch.float64)
    var = torch.tensor([[1.0, 4.0, 2.0], [0.5, 0.5, 3.0]], dtype=torch.float64)
    m = NoiseModel(x, var, torch.ones(2, 8, 8, dtype=torch.float64))
    t = torch.linspace(-0.2, 1.2, 57, dtype=torch.float64).view(1, 1, 3, 19)
    got = m.level_map(t)
    assert got.shape == (1, 2, 3, 19)
    for c in range(2):
        ref = np.interp(t.flatten().numpy(), x.numpy(), var[c].numpy())
        assert np.allclose(got[0, c].flatten().numpy(), ref, atol=1e-14)


def test_white_model_and_std():
    m = NoiseModel.white(0.1, channels=3)
    assert m.space == "opponent" and m.method == "white"
    assert torch.allclose(m.std, torch.full((3,), 0.1, dtype=torch.float64))
    assert torch.equal(m.psd, torch.ones(3, 8, 8, dtype=torch.float64))
    assert NoiseModel.white([0.1, 0.2], channels=2).std.tolist() == pytest.approx([0.1, 0.2])
    with pytest.raises(ValueError, match="sigma"):
        NoiseModel.white(-0.1)
    with pytest.raises(ValueError, match="sigma"):
        NoiseModel.white([0.1, 0.2, 0.3], channels=2)


def test_poisson_gaussian_profile_matches_simulated_opponent_noise():
    # the profile's opponent variances against the variance of simulated independent RGB noise
    a, b = [0.01, 0.02, 0.005], [1e-4, 4e-4, 2e-4]
    m = NoiseModel.poisson_gaussian(a, b, channels=3)
    g = torch.Generator().manual_seed(0)
    level = 0.4
    std = torch.tensor([math.sqrt(ai * level + bi) for ai, bi in zip(a, b)], dtype=torch.float64)
    rgb = std[:, None] * torch.randn(3, 400_000, generator=g, dtype=torch.float64)
    opp_var = (opponent_matrix() @ rgb).var(dim=1)
    got = m.level_map(torch.full((1, 1, 1, 1), level, dtype=torch.float64))[0, :, 0, 0]
    assert torch.allclose(got, opp_var, rtol=0.02)
    with pytest.raises(ValueError, match="a must be"):
        NoiseModel.poisson_gaussian([1.0, 2.0], 0.0)


def test_model_validation_names_the_field():
    x, psd = torch.zeros(1, dtype=torch.float64), torch.ones(1, 8, 8, dtype=torch.float64)
    with pytest.raises(ValueError, match="variance must have shape"):
        NoiseModel(x, torch.ones(1, 2, dtype=torch.float64), psd)
    with pytest.raises(ValueError, match=">= 0"):
        NoiseModel(x, -torch.ones(1, 1, dtype=torch.float64), psd)
    with pytest.raises(ValueError, match="strictly increasing"):
        NoiseModel(torch.tensor([0.5, 0.5], dtype=torch.float64), torch.ones(1, 2, dtype=torch.float64), psd)
    with pytest.raises(ValueError, match="opponent"):
        NoiseModel(x, torch.ones(1, 1, dtype=torch.float64), psd, space="opponent")
    with pytest.raises(TypeError, match="floating tensor"):
        NoiseModel([0.0], torch.ones(1, 1), psd)


def test_save_load_round_trip_and_scaling(tmp_path):
    m = estimate_noise(_smooth(C=3) + 0.05 * torch.randn(1, 3, 128, 128, generator=torch.Generator().manual_seed(1),
                                                         dtype=torch.float64))
    path = tmp_path / "camera.json"
    m.save(path)
    back = NoiseModel.load(path, channels=3)
    assert back.method == "profile" and back.space == m.space and back.blocks == m.blocks
    for f in ("intensity", "variance", "psd"):
        assert torch.allclose(getattr(back, f), getattr(m, f), rtol=1e-15)
    s = m.scaled(255.0)
    assert torch.allclose(s.std, m.std * 255) and torch.allclose(s.intensity, m.intensity * 255)
    assert len(m.describe()) == 3 and "luma: std" in str(m)


@pytest.mark.parametrize("content, words", [
    (None, "no such file"),
    ("{not json", "not a JSON noise profile"),
    (json.dumps({"format": "something else"}), "not a torch_ifd noise profile"),
    (json.dumps({"format": "torch_ifd.NoiseModel", "version": 1, "space": "channels", "intensity": [0.0],
                 "variance": [[-1.0]], "psd": [[[1.0] * 8] * 8]}), ">= 0"),
    (json.dumps({"format": "torch_ifd.NoiseModel", "version": 1, "space": "channels", "intensity": [0.0],
                 "variance": [[1.0]]}), "missing field 'psd'"),
    (json.dumps({"format": "torch_ifd.NoiseModel", "version": 1, "space": "channels", "intensity": [0.0],
                 "variance": [[1.0], [2.0]], "psd": [[1.0]]}), "psd must have shape"),
    (json.dumps({"format": "torch_ifd.NoiseModel", "version": 7}), "unsupported version"),
])
def test_bad_profile_files_name_the_file(tmp_path, content, words):
    path = tmp_path / "bad.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(NoiseProfileError) as e:
        NoiseModel.load(path)
    assert "bad.json" in str(e.value) and words in str(e.value), str(e.value)
    assert "\n" not in str(e.value)


def test_profile_with_the_wrong_channel_count(tmp_path):
    path = tmp_path / "gray.json"
    NoiseModel.white(0.1, channels=1).save(path)
    with pytest.raises(NoiseProfileError, match="describes 1 channel.*image has 3"):
        NoiseModel.load(path, channels=3)


# ------------------------------------------------------------------------------------------------ estimate
def test_white_noise_gives_a_flat_model_at_its_level():
    g = torch.Generator().manual_seed(2)
    for C in (1, 3):
        noisy = _smooth(256, 256, C) + 0.05 * torch.randn(1, C, 256, 256, generator=g, dtype=torch.float64)
        m = estimate_noise(noisy)
        assert m.method == "estimated" and m.channels == C
        assert torch.allclose(m.std, torch.full((C,), 0.05, dtype=torch.float64), rtol=0.08), m.std
        # each coefficient is a mean over about 8 x 22 blocks (relative sd ~ 0.11): flat on average
        assert float((m.psd - 1).abs().mean()) < 0.12 and float((m.psd - 1).abs().max()) < 0.5, m.psd


def test_signal_dependent_noise_follows_its_level_function():
    # Poisson-Gaussian noise of variance a x + b on a ramp: the estimate's level against the closed form
    a, b = 0.004, 1e-4
    H = W = 256
    ramp = torch.linspace(0.05, 0.95, W, dtype=torch.float64).expand(1, 1, H, W)
    g = torch.Generator().manual_seed(3)
    noisy = ramp + (a * ramp + b).sqrt() * torch.randn(ramp.shape, generator=g, dtype=torch.float64)
    m = estimate_noise(noisy)
    truth = a * m.intensity + b
    assert m.intensity.numel() >= 8
    assert float((m.variance[0] / truth - 1).abs().max()) < 0.2, (m.variance[0], truth)


def test_correlated_noise_spectrum_matches_the_exact_dct_variances():
    # white noise filtered by a known 3x3 kernel h: the exact variance of DCT coefficient k of a patch
    # is k^T S k with S the patch covariance, S_ij = (h * h~)(i - j). The estimate must follow it
    # where it measures (rings i + j >= 4); a luma-like plane's rings <= 3 are documented to take the
    # mean of rings 4 and 5, so its level is compared with the exact spectrum extrapolated the same way
    h = torch.tensor([[1.0, 2.0, 1.0], [2.0, 4.0, 2.0], [1.0, 2.0, 1.0]], dtype=torch.float64) / 16
    g = torch.Generator().manual_seed(4)
    white = torch.randn(1, 1, 388, 388, generator=g, dtype=torch.float64)
    noise = 0.1 * F.conv2d(white, h[None, None])
    m = estimate_noise(_smooth(386, 386) + noise)
    acf = F.conv2d(F.pad(h[None, None], (2, 2, 2, 2)), h[None, None], padding=0)[0, 0]  # (5, 5), lags -2..2
    idx = torch.arange(64)
    dy = (idx // 8)[:, None] - (idx // 8)[None]
    dx = (idx % 8)[:, None] - (idx % 8)[None]
    inside = (dy.abs() <= 2) & (dx.abs() <= 2)
    S = torch.where(inside, acf[(dy + 2).clamp(0, 4), (dx + 2).clamp(0, 4)], torch.zeros((), dtype=torch.float64)) * 0.01
    D = torch.from_numpy(scipy.fft.dct(np.eye(8), norm="ortho", axis=0))
    K = torch.kron(D, D)
    exact = torch.diagonal(K @ S @ K.T).view(8, 8)
    ring = _ring()
    documented = torch.where(ring <= 3, exact[(ring >= 4) & (ring <= 5)].mean(), exact)
    level = float(m.variance[0].mean())
    assert abs(level / float(documented.mean()) - 1) < 0.15
    measured = ring >= 4
    assert float((m.psd[0] * level / exact)[measured].median()) == pytest.approx(1.0, abs=0.15)
    assert float(m.std[0]) < float(exact.mean()) ** 0.5  # the documented bias: low-pass luma noise reads low


def test_integer_samples_give_the_floating_estimate():
    g = torch.Generator().manual_seed(5)
    img = ((_smooth(144, 160, 3) + 0.05 * torch.randn(1, 3, 144, 160, generator=g, dtype=torch.float64)).clamp(0, 1)
           * 255).round().to(torch.uint8)
    a, b = estimate_noise(img), estimate_noise(img.to(torch.float32) / 255)
    assert a.method == b.method == "estimated"
    assert torch.allclose(a.variance, b.variance, rtol=1e-6) and torch.allclose(a.psd, b.psd, rtol=1e-6)


def test_small_images_fall_back_to_white_with_a_note():
    g = torch.Generator().manual_seed(6)
    x = 0.5 + 0.1 * torch.randn(1, 3, 16, 16, generator=g)
    m = estimate_noise(x)
    assert m.method == "white" and "too small" in m.note and "16x16" in m.note
    haar = channel_noise_sigma(torch.einsum("ij,bjhw->bihw", opponent_matrix(torch.float32), x))[0]
    assert bool((m.std.float() <= haar + 1e-7).all()) and bool((m.std.float() >= 0.5 * haar - 1e-7).all())
    # 1023 blocks still fall back, 1024 do not (four interleaved grids on a 136 x 136 image: 1089)
    assert estimate_noise(0.5 + 0.1 * torch.randn(1, 1, 136, 136, generator=g)).method == "estimated"
    assert estimate_noise(0.5 + 0.1 * torch.randn(1, 1, 120, 120, generator=g)).method == "white"


def test_small_image_fallback_takes_the_texture_out_of_the_haar_level():
    # oracle: the injected noise level. On pure noise the two-scale fallback is unbiased like the Haar
    # estimate; on a textured photo crop with little noise the Haar estimate reads the texture, the
    # fallback much less (docs/noise.rst, "Small images")
    from skimage import data

    g = torch.Generator().manual_seed(8)
    m = estimate_noise(0.5 + 0.1 * torch.randn(1, 1, 120, 120, generator=g, dtype=torch.float64))
    assert m.method == "white" and abs(float(m.std[0]) - 0.1) < 0.005
    crop = torch.from_numpy(data.astronaut()[30:130, 180:280].astype(np.float64) / 255).permute(2, 0, 1)[None]
    noisy = crop + 0.01 * torch.randn(crop.shape, generator=g, dtype=torch.float64)
    luma = torch.einsum("ij,bjhw->bihw", opponent_matrix(torch.float64), noisy)
    haar = float(channel_noise_sigma(luma)[0, 0])
    got = float(estimate_noise(noisy).std[0])
    assert haar > 0.013 and abs(got - 0.01) < 0.5 * abs(haar - 0.01), (haar, got)


def test_large_images_are_sampled():
    # a 1600 x 1300 image has more blocks than MAX_BLOCKS: the estimate samples a sub-grid and stays right
    g = torch.Generator().manual_seed(7)
    x = 0.5 + 0.04 * torch.randn(1, 1, 1300, 1600, generator=g)
    m = estimate_noise(x)
    from torch_ifd.noise import MAX_BLOCKS

    assert m.blocks <= MAX_BLOCKS
    assert float(m.std[0]) == pytest.approx(0.04, rel=0.05)


@pytest.mark.parametrize("kwargs, exc, words", [
    (dict(bins=0), ValueError, "bins"),
    (dict(fraction=0.0), ValueError, "fraction"),
    (dict(fraction=1.5), ValueError, "fraction"),
])
def test_bad_arguments(kwargs, exc, words):
    with pytest.raises(exc, match=words):
        estimate_noise(torch.rand(1, 1, 64, 64), **kwargs)


def test_bad_images():
    with pytest.raises(TypeError, match="image"):
        estimate_noise(np.zeros((1, 1, 8, 8)))
    with pytest.raises(ValueError, match="one image"):
        estimate_noise(torch.rand(2, 1, 64, 64))
    with pytest.raises(ValueError, match="finite"):
        estimate_noise(torch.full((1, 1, 64, 64), float("nan")))
    with pytest.raises(TypeError, match="uint8"):
        estimate_noise(torch.zeros(1, 1, 64, 64, dtype=torch.int32))


def test_conservative_sigma_reads_pure_noise_low_not_high_and_clean_photos_as_zero():
    # oracles: the injected level (white noise: the least of three channels' levels, biased low, never
    # above the Haar level of any channel) and the clean 8-bit photo crop (no noise: level 0)
    from skimage import data

    from torch_ifd.noise import FALLBACK_NOISE_FLOOR, conservative_sigma

    g = torch.Generator().manual_seed(9)
    noise = 0.5 + 0.05 * torch.randn(1, 3, 64, 64, generator=g, dtype=torch.float64)
    got = conservative_sigma(noise)
    assert got.shape == (1, 3) and bool((got == got[:, :1]).all())
    assert 0.04 < float(got[0, 0]) <= float(channel_noise_sigma(noise).min())
    assert bool((conservative_sigma(noise[..., :15, :15]) == 0).all())  # under 16 px: left unchanged
    assert torch.allclose(conservative_sigma(noise * 1e-6, 1e-6), got * 1e-6, rtol=1e-9)  # scale-equivariant
    for y0, x0 in ((30, 180), (200, 100), (300, 300)):
        crop = data.astronaut()[y0:y0 + 48, x0:x0 + 48].astype(np.float64) / 255
        crop = torch.from_numpy(crop).permute(2, 0, 1)[None]
        planes = torch.einsum("ij,bjhw->bihw", opponent_matrix(torch.float64), crop)
        assert bool((conservative_sigma(planes) == 0).all()), (y0, x0)
    assert FALLBACK_NOISE_FLOOR < 0.01
