"""Memory planning of :func:`~torch_ifd.planar.filter.ifd_filter2d`: when to tile, with what tile and halo."""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch

from .._tiling import largest_tile
from .prefilter import stack_alignment, stack_reach
from .stack import FilterTerms, compute_dtype, stack_sigmas

__all__ = ["LOOKUP_BAND_PIXELS", "DEFAULT_MAX_MEMORY", "pass_bytes", "tile_plan"]

#: pixels per band of lookups: bounds their per-pixel coordinates (about 26 values a pixel)
LOOKUP_BAND_PIXELS = 2**20
#: default bound on the working memory of one pass of :func:`ifd_filter2d` (prefiltered stack, its
#: FFT temporaries, lookup coordinates), bytes; larger images are filtered in tiles
DEFAULT_MAX_MEMORY = 512 * 2**20


def pass_bytes(h: int, w: int, channels: int, slices: int, fft_pad: int, element_size: int,
               copies: int = 1) -> int:
    """Working memory of one untiled pass over an ``h x w`` region: ``copies`` stacks (3 for quadratic
    lookups: the stack and its curvature planes), the FFT temporaries of prefiltering (about three
    padded planes per channel) and the lookups' per-pixel coordinates."""
    padded = (h + 2 * fft_pad) * (w + 2 * fft_pad)
    lookups = min(h * w, LOOKUP_BAND_PIXELS + 16 * w)
    return element_size * (copies * channels * slices * h * w + 3 * channels * padded + (26 + 2 * channels) * lookups)


def tile_plan(image: torch.Tensor, decomposition, scale_range: Tuple[float, float], per_octave: int,
              max_memory: int, quadratic: bool = False) -> Optional[Tuple[int, int]]:
    """``(tile, halo)`` in pixels when one pass over ``image`` would need more than ``max_memory``
    bytes of working memory, else None.

    The halo is the filter's reach: lookups move at most ``k_max max|d_i|`` pixels (+1 for the
    bilinear taps) and each stack value depends on the image within the stack's blur reach, so tiles
    cropped with that margin see exactly the values one pass sees. Tile and halo are multiples of
    the coarsest decimation factor of the stack, so crops sample the same coarse grids.
    """
    B, C, H, W = image.shape
    terms = FilterTerms.of(decomposition)
    kmin, kmax = scale_range
    sigmas, _, _ = stack_sigmas(terms.level_sigmas, kmin, kmax, per_octave)
    esize = torch.empty((), dtype=compute_dtype(image.dtype)).element_size()
    fft_pad = int(math.ceil(5.0 * max(sigmas)))
    J = len(sigmas)
    copies = 3 if quadratic else 1
    if pass_bytes(H, W, B * C, J, fft_pad, esize, copies) <= max_memory:
        return None
    align = stack_alignment(sigmas)
    offsets = terms.offsets
    reach = int(math.ceil(kmax * float(offsets.detach().double().norm(dim=1).max()) if offsets.numel() else 0)) + 2
    halo = -(-(reach + stack_reach(sigmas)) // align) * align

    # the largest tile (a multiple of align) whose crop fits; the halo's share shrinks as tiles grow
    def fits(n: int) -> bool:
        return pass_bytes(n, n, B * C, J, fft_pad, esize, copies) <= max_memory

    tile = largest_tile(fits, halo, align, max(H, W))
    return None if tile is None else (tile, halo)
