r"""The block statistics behind :func:`torch_ifd.noise.estimate_noise`, and the spectra of
:meth:`torch_ifd.noise.NoiseModel.downsampled`.

Internal: 8×8 DCT blocks of an image read in bands, their selection by low-frequency luma energy per
intensity bin, the separable fit of a level function and a spectrum, and the autocovariance algebra
that carries a DCT noise spectrum through 2×2 averaging. :mod:`torch_ifd.noise` documents the method.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

#: side of the DCT blocks of the spectrum (the denoiser's patch side)
BLOCK = 8
#: the fewest blocks a bin's selection may hold
MIN_SELECTED = 16
#: the low-frequency AC coefficients (by i + j) whose luma energy measures a block's texture
TEXTURE_COEFFICIENTS = 9
#: in luma-like planes, the noise of the coefficients with i + j up to this (the texture measure's rings,
#: whose selection biases them, and below) is extrapolated from the next two rings
EXTRAPOLATED_RING = 3
#: at most this many blocks enter an estimate (larger images are sampled on a regular sub-grid)
MAX_BLOCKS = 1 << 16


def spectrum_autocovariance(psd: torch.Tensor) -> torch.Tensor:
    r"""``(15, 15)`` stationary autocovariance :math:`r(d_y, d_x)`, lags -7..7, of noise whose 8×8 DCT
    coefficients have variances ``psd`` ``(8, 8)`` (and are uncorrelated): the patch covariance
    :math:`K^\top \operatorname{diag}(\mathrm{psd}) K`, averaged over the pixel pairs of each lag."""
    K, lag, count = _lag_geometry()
    S = (K.T * psd.reshape(1, -1).to(torch.float64)) @ K
    total = torch.zeros((2 * BLOCK - 1) ** 2, dtype=torch.float64).index_add_(0, lag, S.flatten())
    return (total / count).view(2 * BLOCK - 1, 2 * BLOCK - 1)


@lru_cache(maxsize=1)
def _lag_geometry():
    """The 2D DCT matrix ``(64, 64)``, the lag index (flattened 15×15) of every pixel pair of an 8×8
    patch, and the number of pairs of each lag (computed once: the spectra of a denoise call reuse them)."""
    from .shrinkage import dct_matrix

    d = dct_matrix(BLOCK)
    i = torch.arange(BLOCK * BLOCK)
    lag = (((i // BLOCK)[None] - (i // BLOCK)[:, None] + BLOCK - 1) * (2 * BLOCK - 1)
           + (i % BLOCK)[None] - (i % BLOCK)[:, None] + BLOCK - 1).flatten()
    count = torch.zeros((2 * BLOCK - 1) ** 2, dtype=torch.float64).index_add_(
        0, lag, torch.ones(lag.numel(), dtype=torch.float64))
    return torch.kron(d, d), lag, count


@lru_cache(maxsize=1)
def _box_average_matrix() -> torch.Tensor:
    """``(64, 256)``: the 8×8 means of the 2×2 blocks of a 16×16 patch (row-major pixels)."""
    coarse = torch.arange(BLOCK * BLOCK)
    cy, cx = coarse // BLOCK, coarse % BLOCK
    A = torch.zeros(BLOCK * BLOCK, 4 * BLOCK * BLOCK, dtype=torch.float64)
    for a in (0, 1):
        for b in (0, 1):
            A[coarse, (2 * cy + a) * 2 * BLOCK + 2 * cx + b] = 0.25
    return A


@lru_cache(maxsize=1)
def _fine_lag_index() -> Tuple[torch.Tensor, torch.Tensor]:
    """For the pixel pairs of a 16×16 patch: the flattened 15×15 lag index, and whether the lag is
    within ±7 (beyond, the autocovariance of 8×8-patch noise is taken as 0)."""
    n = 2 * BLOCK
    i = torch.arange(n * n)
    dy = (i // n)[None] - (i // n)[:, None]
    dx = (i % n)[None] - (i % n)[:, None]
    near = (dy.abs() < BLOCK) & (dx.abs() < BLOCK)
    index = (dy + BLOCK - 1).clamp(0, n - 2) * (2 * BLOCK - 1) + (dx + BLOCK - 1).clamp(0, n - 2)
    return index, near


def box_downsampled_spectrum(psd: torch.Tensor) -> Tuple[torch.Tensor, float]:
    """(relative spectrum (8, 8), level ratio) of noise of spectrum ``psd`` averaged over 2×2 blocks."""
    r = spectrum_autocovariance(psd).flatten()
    index, near = _fine_lag_index()
    fine = torch.where(near, r[index], torch.zeros((), dtype=torch.float64))
    A = _box_average_matrix()
    K = _lag_geometry()[0]
    coarse = ((K @ (A @ fine @ A.T)) * K).sum(dim=1).clamp_min(0.0)  # the diagonal of K C K^T
    ratio = float(coarse.mean())
    return (coarse / ratio).view(BLOCK, BLOCK), ratio


@dataclass(frozen=True)
class Blocks:
    """The blocks an estimate is measured on: squared DCT coefficients, mean intensity, texture."""

    power: torch.Tensor      # (C, L, 64) squared coefficients
    intensity: torch.Tensor  # (L,)
    texture: torch.Tensor    # (L,)


def _dct2(dtype, device) -> torch.Tensor:
    from .shrinkage import dct_matrix

    d = dct_matrix(BLOCK)
    return torch.kron(d, d).to(dtype=dtype, device=device)


def _texture_order() -> torch.Tensor:
    """Indices of the AC coefficients that measure texture: the lowest by i + j."""
    ring = (torch.arange(BLOCK)[:, None] + torch.arange(BLOCK)[None]).flatten()
    return torch.argsort(ring, stable=True)[1:1 + TEXTURE_COEFFICIENTS]


def _band_blocks(planes: torch.Tensor, intensity: torch.Tensor, every: int) -> Blocks:
    """Blocks of the stride-8 grid of a band of whole blocks; every ``every``-th block column is kept."""
    C = planes.shape[0]
    nh, nw = planes.shape[-2] // BLOCK, planes.shape[-1] // BLOCK
    K = _dct2(planes.dtype, planes.device)
    cut = (slice(None), slice(None), slice(0, nh * BLOCK), slice(0, nw * BLOCK, None))
    coeff = K @ F.unfold(planes[:, None][cut], BLOCK, stride=BLOCK)            # (C, 64, nh * nw)
    keep = torch.zeros(nh, nw, dtype=torch.bool, device=planes.device)
    keep[:, ::every] = True
    keep = keep.flatten()
    power = (coeff * coeff).transpose(1, 2)[:, keep]
    texture = power[0][:, _texture_order()].sum(-1)
    mean = F.avg_pool2d(intensity[None, None, : nh * BLOCK, : nw * BLOCK], BLOCK).flatten()
    return Blocks(power.reshape(C, -1, BLOCK * BLOCK), mean[keep], texture)


#: block rows read at once when every block row is kept (bounds the estimate's working memory)
BAND_BLOCK_ROWS = 32


def collect_blocks(read, H: int, W: int) -> Optional[Blocks]:
    """Blocks of four interleaved stride-8 grids (offsets 0 and 4 px in each direction).

    ``read(r0, r1)`` returns the ``(C, r1 - r0, W)`` floating planes and ``(r1 - r0, W)`` intensity
    of image rows ``[r0, r1)``: images are read in bands of block rows, and large ones only on a
    regular sub-grid of at most :data:`MAX_BLOCKS` blocks (every ``every``-th block row and column),
    so the working memory stays small whatever the image size.
    """
    total = 4 * (H // BLOCK) * (W // BLOCK)
    every = max(1, math.ceil(math.sqrt(total / MAX_BLOCKS)))
    if every == 1:  # at most MAX_BLOCKS / 4 pixels per grid: read the image once for the four grids
        whole = read(0, H)
        read = lambda r0, r1: (whole[0][:, r0:r1], whole[1][r0:r1])  # noqa: E731
    parts = []
    for oy in (0, 4):
        for ox in (0, 4):
            nh, nw = (H - oy) // BLOCK, (W - ox) // BLOCK
            span = BAND_BLOCK_ROWS if every == 1 else 1
            for first in range(0, nh, span * every):
                rows = range(first, min(nh, first + span * every), every)
                if every == 1:
                    planes, intensity = read(oy + first * BLOCK, oy + (rows[-1] + 1) * BLOCK)
                else:
                    planes, intensity = read(oy + first * BLOCK, oy + (first + 1) * BLOCK)
                if nw >= 1:
                    parts.append(_band_blocks(planes[:, :, ox:], intensity[:, ox:], every))
    if not parts:
        return None
    return Blocks(torch.cat([b.power for b in parts], 1), torch.cat([b.intensity for b in parts]),
                   torch.cat([b.texture for b in parts]))


def select_blocks(blocks: Blocks, bins: int, fraction: float):
    """Per equal-count intensity bin, the mean squared coefficients of its least textured blocks.

    (Choosing a chroma plane's blocks by its own mid-frequency energy as well, to drop colour edges,
    read camera chroma noise low: the blocks whose chroma JPEG zeroed are the ones chosen.)"""
    L = blocks.intensity.numel()
    order = torch.argsort(blocks.intensity)
    C = blocks.power.shape[0]
    centres = torch.empty(bins, dtype=torch.float64)
    table = torch.empty(C, bins, BLOCK * BLOCK, dtype=torch.float64)
    for b in range(bins):
        members = order[b * L // bins: (b + 1) * L // bins]
        k = max(MIN_SELECTED, int(round(fraction * members.numel())))
        pick = members[torch.argsort(blocks.texture[members])[:k]]
        centres[b] = blocks.intensity[pick].double().mean()
        table[:, b] = blocks.power[:, pick].double().mean(1)
    return centres, table


def separable_fit(table: torch.Tensor, centres: torch.Tensor, luma_planes: Sequence[int]):
    """(intensity, variance (C, K), psd (C, 8, 8)) from the per-bin spectra (C, K, 64).

    Low frequencies cannot be told from texture: in a luma-like plane (``luma_planes``) the
    coefficients with ``i + j <= EXTRAPOLATED_RING`` are given the mean of the next two rings (camera
    noise is flat at low frequencies: demosaicking and compression remove its high ones), and in the
    other (chroma) planes the DC is the mean of its two neighbours (0, 1)
    and (1, 0). Bins of equal intensity are merged.
    """
    ring = (torch.arange(BLOCK)[:, None] + torch.arange(BLOCK)[None]).flatten()
    table = table.clone()
    table[..., 0] = 0.5 * (table[..., 1] + table[..., BLOCK])
    for c in luma_planes:
        above = (ring > EXTRAPOLATED_RING) & (ring <= EXTRAPOLATED_RING + 2)
        table[c][:, ring <= EXTRAPOLATED_RING] = table[c][:, above].mean(-1, keepdim=True)
    variance = table.mean(-1)                                          # (C, K)
    rel = table / variance.clamp_min(1e-300)[..., None]
    psd = rel.mean(1)
    psd = psd / psd.mean(-1, keepdim=True).clamp_min(1e-300)
    x, inverse = torch.unique(centres, return_inverse=True)
    merged = torch.zeros(variance.shape[0], x.numel(), dtype=torch.float64).index_add_(1, inverse, variance)
    counts = torch.zeros(x.numel(), dtype=torch.float64).index_add_(0, inverse, torch.ones_like(centres))
    return x, merged / counts, psd.view(-1, BLOCK, BLOCK)
