"""Tests for torch_ifd._tiling and torch_ifd._kernels1d: tiles against one pass, in place, chunks, kernels."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.ndimage import gaussian_filter1d

from torch_ifd._kernels1d import check_border, gaussian_kernel1d, gaussian_kernels1d, reflect_or_replicate
from torch_ifd._tiling import chunks, largest_tile, map_tiles, tile_grid, tile_spans


def box_blur(x: torch.Tensor, r: int) -> torch.Tensor:
    """A (2r + 1)^2 mean with replicated borders: reach r, an operation tiles must reproduce exactly."""
    k = torch.ones(1, 1, 2 * r + 1, 2 * r + 1, dtype=x.dtype) / (2 * r + 1) ** 2
    B, C, H, W = x.shape
    padded = F.pad(x.reshape(B * C, 1, H, W), (r, r, r, r), mode="replicate")
    return F.conv2d(padded, k).reshape(B, C, H, W)


def test_spans_cover_the_axis_once_with_halos_cut_at_the_border():
    spans = tile_spans(23, 8, 3)
    assert [(a, b) for a, b, _, _ in spans] == [(0, 8), (8, 16), (16, 23)]
    assert [(ra, rb) for _, _, ra, rb in spans] == [(0, 11), (5, 19), (13, 23)]
    grid = tile_grid((10, 23), 8, 3)
    assert len(grid) == 2 and all(len(row) == 3 for row in grid)
    covered = torch.zeros(10, 23, dtype=torch.int64)
    for row in grid:
        for t in row:
            covered[t.y0:t.y1, t.x0:t.x1] += 1
    assert bool((covered == 1).all())


@pytest.mark.parametrize("in_place", [False, True])
def test_tiles_with_the_reach_as_halo_equal_one_pass(in_place):
    g = torch.Generator().manual_seed(0)
    image = torch.rand(2, 3, 37, 29, generator=g, dtype=torch.float64)
    want = box_blur(image, 3)

    def fn(window, t):
        return box_blur(window, 3)[t.core_in_window]

    src = image.clone()
    got = map_tiles(fn, src, 8, 3, out=src if in_place else None, in_place=in_place)
    # the replicated border of a window cut inside the image differs from the image's values only
    # beyond the halo, which the core never reads
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    if in_place:
        assert got.data_ptr() == src.data_ptr()


def test_chunks_cut_a_range_into_bounded_pieces():
    assert chunks(10, 4) == [slice(0, 4), slice(4, 8), slice(8, 10)]
    assert chunks(0, 4) == []
    assert [len(range(10)[s]) for s in chunks(10, 3)] == [3, 3, 3, 1]


def test_largest_tile_fits_the_bound_and_evens_out():
    def fits(n):
        return n * n <= 300 * 300

    tile = largest_tile(fits, halo=20, align=4, extent=1000)
    assert tile % 4 == 0 and fits(tile + 2 * 20)
    n = -(-1000 // tile)
    assert n * tile - 1000 < 4 * n  # no thin last tile
    assert largest_tile(fits, halo=20, align=4, extent=50) is None  # the floor tile covers it


@pytest.mark.parametrize("sigma", [0.4, 1.0, 3.7])
def test_gaussian_kernel_is_the_sampled_unit_sum_gaussian(sigma):
    k = gaussian_kernel1d(sigma, truncate=4.0)
    r = (k.numel() - 1) // 2
    impulse = np.zeros(2 * r + 1)
    impulse[r] = 1.0
    # scipy's kernel is the same normalised sampled Gaussian with radius int(truncate * sigma + 0.5)
    if r == int(4.0 * sigma + 0.5):
        np.testing.assert_allclose(k.numpy(), gaussian_filter1d(impulse, sigma, truncate=4.0, mode="constant"),
                                   rtol=1e-12, atol=1e-15)
    assert abs(float(k.sum()) - 1.0) < 1e-12
    assert torch.equal(gaussian_kernels1d(sigma, 4.0)[0], k)
    assert torch.equal(gaussian_kernel1d(0.0), torch.ones(1, dtype=torch.float64))


def test_border_rule_and_check():
    small, large = torch.zeros(1, 1, 5, 9), torch.zeros(1, 1, 20, 20)
    assert reflect_or_replicate(small, 4.2) == "replicate"
    assert reflect_or_replicate(large, 4.2) == "reflect"
    with pytest.raises(ValueError, match="border_type"):
        check_border("wrap", large, 2)
    with pytest.raises(ValueError, match="replicate"):
        check_border("reflect", small, 6)
