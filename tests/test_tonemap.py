"""torch_ifd.tonemap against numpy formulas written out here and the sRGB standard's values."""
import math

import numpy as np
import pytest
import torch

from torch_ifd.tonemap import auto_exposure, srgb_to_linear, tonemap


def _radiance(seed=0, C=3, H=9, W=11):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, C, H, W, generator=g, dtype=torch.float64) * 4.0


def test_auto_exposure_puts_the_median_luminance_inside_the_mask_at_mid_grey():
    rad = _radiance()
    mask = torch.zeros(1, 1, 9, 11, dtype=torch.float64)
    mask[..., 2:7, 3:9] = 1.0
    r, g, b = (rad[0, c].numpy() for c in range(3))
    lum = (0.2126 * r + 0.7152 * g + 0.0722 * b)[mask[0, 0].numpy() > 0.5]
    stops = auto_exposure(rad, mask)
    assert stops == pytest.approx(math.log2(0.18 / float(torch.tensor(lum).median())), rel=1e-12)
    # the same through tonemap, gamma 1: the median of the mapped luminance inside is 0.18 (unclipped there)
    ldr, s = tonemap(rad * 0.01, "auto", mask=mask, gamma=1.0)
    assert s == pytest.approx(stops - math.log2(0.01), abs=1e-9)


def test_tonemap_is_exposure_then_gamma_then_clip():
    rad = _radiance(1) - 0.5  # some negative values: clipped to 0 first
    ldr, stops = tonemap(rad, 1.5, gamma=2.2)
    expected = np.clip((np.maximum(rad.numpy(), 0) * 2 ** 1.5) ** (1 / 2.2), 0, 1)
    assert stops == 1.5
    np.testing.assert_allclose(ldr.numpy(), expected, rtol=1e-12, atol=0)
    assert ldr.dtype == rad.dtype


def test_black_image_and_empty_mask_get_zero_stops():
    assert auto_exposure(torch.zeros(1, 3, 4, 4)) == 0.0
    assert auto_exposure(_radiance(), torch.zeros(1, 1, 9, 11, dtype=torch.float64)) == 0.0


def test_srgb_decoding_matches_the_standard():
    v = torch.tensor([0.0, 0.02, 0.04045, 0.5, 1.0], dtype=torch.float64)
    expected = [0.0, 0.02 / 12.92, 0.04045 / 12.92, ((0.5 + 0.055) / 1.055) ** 2.4, 1.0]
    np.testing.assert_allclose(srgb_to_linear(v).numpy(), expected, rtol=1e-12)
    assert float(srgb_to_linear(torch.tensor(0.5, dtype=torch.float64))) == pytest.approx(0.214041, abs=1e-6)


@pytest.mark.parametrize("kwargs, needle", [
    ({"exposure": "bright"}, "exposure must be a number of stops or 'auto', got 'bright'"),
    ({"exposure": math.inf}, "exposure must be a finite number"),
    ({"gamma": 0.0}, "gamma must be a finite number > 0, got 0.0"),
    ({"mask": torch.ones(1, 1, 3, 3)}, r"mask must have shape \(1 or 1, 1, 9, 11\)"),
])
def test_bad_arguments_are_named(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        tonemap(_radiance(), **kwargs)


def test_bad_radiance_is_named():
    with pytest.raises(ValueError, match="radiance must have shape"):
        tonemap(torch.rand(3, 4, 4))
    with pytest.raises(ValueError, match="radiance must have 1 \\(gray\\) or 3"):
        auto_exposure(torch.rand(1, 2, 4, 4))
    with pytest.raises(ValueError, match="radiance"):
        tonemap(torch.full((1, 3, 2, 2), math.nan))
