r"""Image denoising: an IFD-steered pilot, a transform-domain Wiener refinement, and a SURE blend.

The denoiser behind ``torch-ifd denoise``. For an image :math:`y = x + n` with white Gaussian noise
of standard deviation :math:`\sigma` (estimated when not given) it runs three steps, each channel of
a decorrelated colour space on its own:

1. **Pilot (IFD).** Structure-guided anisotropic smoothing (:func:`torch_ifd.anisotropic_smooth`'s
   filter): at every pixel an oriented Gaussian, elongated along the local structure and narrowed
   across it, applied by IFD in ``s`` lookups whatever its shape. This is where per-pixel steering
   wins: smooth regions and long edges.
2. **Refinement (empirical Wiener).** Every 8×8 patch of the noisy image (on a grid of stride 3)
   is transformed by the 2D DCT and each coefficient :math:`c` is shrunk by the Wiener
   gain :math:`p^2 / (p^2 + \sigma^2)` computed from the pilot's coefficient :math:`p` at the same
   place and frequency. Patches are put back with the weights :math:`1 / \sum g^2` (the
   second step of BM3D without the block matching, Dabov et al. 2007). This recovers texture the
   Gaussian pilot cannot represent.
3. **Blend (SURE).** At fixed guidance both results are linear in :math:`y`, so Stein's unbiased
   risk estimate :math:`\|f(y) - y\|^2 + 2\sigma^2 \operatorname{div} f - N\sigma^2` is available
   for each. Its local average (Gaussian window) picks, per pixel, the convex combination
   :math:`\alpha\,f_\text{pilot} + (1 - \alpha)\,f_\text{Wiener}` of least estimated risk — without
   the clean image. The Wiener step's divergence is exact (the sum of its centre weights); the
   pilot's is a Monte-Carlo estimate with one Rademacher probe :math:`b`,
   :math:`\operatorname{div} f \approx b^\top F b`, pushed through the same linear filter.

Colour images are processed in an orthonormal opponent space (luminance and two chroma axes), which
keeps the noise white with the same :math:`\sigma` and lets each axis choose its own smoothing.

References
----------
H. Takeda, S. Farsiu, P. Milanfar, "Kernel regression for image processing and reconstruction",
IEEE TIP 16(2), 2007. K. Dabov, A. Foi, V. Katkovnik, K. Egiazarian, "Image denoising by sparse 3-D
transform-domain collaborative filtering", IEEE TIP 16(8), 2007. C. M. Stein, "Estimation of the mean
of a multivariate normal distribution", Ann. Statist. 9(6), 1981. F. Luisier, T. Blu, M. Unser, "A new
SURE approach to image denoising: interscale orthonormal wavelet thresholding", IEEE TIP 16(3), 2007.
S. Ramani, T. Blu, M. Unser, "Monte-Carlo SURE", IEEE TIP 17(9), 2008.
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Optional, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ._checks import check_image, check_int, check_real

__all__ = ["denoise", "Denoiser", "opponent_matrix", "to_opponent", "from_opponent", "wiener_dct", "steered_pilot",
           "sure_blend", "rademacher_probe"]

#: side of the DCT patches of the Wiener step (pixels)
PATCH = 8
#: patch-grid stride of the Wiener step (stride 2 for luminance measured 0.004 dB better over 12
#: benchmark cases at 1.2x the time of the whole denoiser)
PATCH_STRIDE = 3
#: standard deviation (pixels) of the Gaussian window that averages the local risk estimates
SURE_WINDOW = 4.0
#: IFD terms of the pilot's filter family (24 measured 0.06 dB better over 18 benchmark cases at
#: 1.2x the time of the whole denoiser)
PILOT_TERMS = 16
#: the largest accepted ``strength`` (the noise level used is ``strength * sigma``)
MAX_STRENGTH = 4.0
#: halo (pixels) of the tiles: the pilot's reach (lookups and structure tensors, about 40 px), plus a
#: patch (7 px) and the risk window (3 * SURE_WINDOW) that read the pilot
TILE_HALO = 66
#: tile origins are multiples of this (the patch stride divides it), so tiles share the patch grid
TILE_ALIGN = PATCH_STRIDE


# ------------------------------------------------------------------------------------------------
# colour space
# ------------------------------------------------------------------------------------------------
def opponent_matrix(dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    r"""Orthonormal RGB → opponent transform (rows: luminance, red–blue, green–magenta).

    .. math:: M = \begin{pmatrix} 1/\sqrt3 & 1/\sqrt3 & 1/\sqrt3 \\ 1/\sqrt2 & 0 & -1/\sqrt2 \\
              1/\sqrt6 & -2/\sqrt6 & 1/\sqrt6 \end{pmatrix}, \qquad M M^\top = I,

    so white noise of level :math:`\sigma` in RGB stays white with the same level.
    """
    m = torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, -1.0], [1.0, -2.0, 1.0]], dtype=torch.float64)
    return (m / m.norm(dim=1, keepdim=True)).to(dtype=dtype, device=device)


def to_opponent(image: torch.Tensor) -> torch.Tensor:
    """``(B, 3, H, W)`` RGB → opponent (:func:`opponent_matrix`); other channel counts pass through."""
    if image.shape[1] != 3:
        return image
    return torch.einsum("ij,bjhw->bihw", opponent_matrix(image.dtype, image.device), image)


def from_opponent(image: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_opponent` (the transpose of the orthonormal matrix)."""
    if image.shape[1] != 3:
        return image
    return torch.einsum("ji,bjhw->bihw", opponent_matrix(image.dtype, image.device), image)


# ------------------------------------------------------------------------------------------------
# step 2: sliding-DCT empirical Wiener filter
# ------------------------------------------------------------------------------------------------
def _dct_matrix(n: int) -> torch.Tensor:
    """``(n, n)`` orthonormal 1D DCT-II in float64 (rows: frequencies)."""
    k = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(n, dtype=torch.float64)[None]
    d = torch.cos(math.pi * (2 * i + 1) * k / (2 * n)) * math.sqrt(2.0 / n)
    d[0] /= math.sqrt(2.0)
    return d


@lru_cache(maxsize=8)
def _dct2_matrix(n: int, dtype: torch.dtype, device: str) -> torch.Tensor:
    """``(n², n²)`` orthonormal 2D DCT-II: coefficients = ``K @ vec(patch)`` (row-major patch)."""
    d = _dct_matrix(n)
    return torch.kron(d, d).to(dtype=dtype, device=device)


def _patch_grid_pad(image: torch.Tensor, n: int, step: int) -> torch.Tensor:
    """Reflect-pad by ``n - 1`` (every pixel lies in the same number of patches), then extend so that
    the last patch of the stride-``step`` grid ends on the last row/column."""
    p = n - 1
    mode = "reflect" if min(image.shape[-2:]) > p else "replicate"
    padded = F.pad(image, (p, p, p, p), mode=mode)
    eh, ew = (-(padded.shape[-2] - n)) % step, (-(padded.shape[-1] - n)) % step
    return F.pad(padded, (0, ew, 0, eh), mode="replicate") if eh or ew else padded


def wiener_dct(noisy: torch.Tensor, pilot: torch.Tensor, sigma: torch.Tensor, step: int = PATCH_STRIDE,
               patch: int = PATCH, backend: str = "auto") -> Tuple[torch.Tensor, torch.Tensor]:
    r"""Sliding-window DCT empirical Wiener filter of ``noisy`` guided by ``pilot``.

    Parameters
    ----------
    noisy, pilot : Tensor
        ``(N, 1, H, W)`` noisy image and an estimate of the clean one.
    sigma : Tensor
        ``(N,)`` noise standard deviation per image.
    step : int
        Stride of the patch grid (1: every patch).
    patch : int
        Patch side ``n``.
    backend : {'auto', 'torch', 'numba'}
        ``'numba'``: the fused kernel of :mod:`torch_ifd._wiener` (CPU, no gradient, ``n = 8``;
        separable transforms, about 6x fewer multiply-adds); ``'torch'``: unfold, matrix products
        and fold (differentiable, any device); ``'auto'``: numba where it can run
        (:mod:`torch_ifd._backends`).

    Returns
    -------
    estimate : Tensor
        ``(N, 1, H, W)``.
    divergence : Tensor
        ``(N, 1, H, W)`` :math:`\partial \hat x_i / \partial y_i` at fixed pilot (exact).

    Notes
    -----
    For a patch :math:`P` with DCT coefficients :math:`c = K\,\mathrm{vec}(P)`, pilot coefficients
    :math:`p` and gains :math:`g = p^2/(p^2+\sigma^2)`, the patch estimate is :math:`K^\top (g\odot c)`
    with aggregation weight :math:`w = 1/\sum_k g_k^2`; the image is
    :math:`\hat x_i = \sum_{P\ni i} w_P [K^\top (g_P \odot c_P)]_i / \sum_{P \ni i} w_P`. Its derivative
    with respect to :math:`y_i` is :math:`\sum_{P\ni i} w_P \sum_k g_{P,k} K_{k,i}^2 / \sum_{P\ni i} w_P`
    (reflections of :math:`y_i` into the border padding are neglected).
    """
    from ._backends import to_numpy, use_numba
    from ._wiener import PATCH as KERNEL_PATCH, wiener_accumulate

    N, _, H, W = noisy.shape
    n = patch
    p = n - 1
    crop = (..., slice(p, p + H), slice(p, p + W))
    yp = _patch_grid_pad(noisy, n, step)
    unsupported = None if n == KERNEL_PATCH else f"the kernel is compiled for {KERNEL_PATCH} x {KERNEL_PATCH} patches"
    if use_numba(backend, noisy.device, noisy.dtype, [noisy, pilot, sigma], unsupported=unsupported):
        npdt = np.float32 if noisy.dtype == torch.float32 else np.float64
        var = to_numpy(sigma.reshape(-1).to(noisy.dtype) ** 2, npdt)
        numerator, centre, denominator = (torch.from_numpy(a)[:, None] for a in wiener_accumulate(
            to_numpy(yp[:, 0], npdt), to_numpy(_patch_grid_pad(pilot, n, step)[:, 0], npdt), var,
            _dct_matrix(n).numpy(), step))
        return (numerator / denominator)[crop], (centre / denominator)[crop]
    K = _dct2_matrix(n, noisy.dtype, str(noisy.device))
    size = yp.shape[-2:]
    coeffs = K @ F.unfold(yp, n, stride=step)                       # (N, n², L)
    guide = K @ F.unfold(_patch_grid_pad(pilot, n, step), n, stride=step)
    power = guide * guide
    gain = power / (power + sigma.view(-1, 1, 1).to(noisy.dtype) ** 2)
    weight = 1.0 / (gain * gain).sum(dim=1, keepdim=True).clamp_min(1e-6)  # (N, 1, L)
    numerator = F.fold(K.T @ (gain * coeffs) * weight, size, n, stride=step)
    centre = F.fold((K * K).T @ gain * weight, size, n, stride=step)
    denominator = F.fold(weight.expand(-1, n * n, -1), size, n, stride=step)
    return (numerator / denominator)[crop], (centre / denominator)[crop]


# ------------------------------------------------------------------------------------------------
# step 1: the IFD-steered pilot, with a probe for its divergence
# ------------------------------------------------------------------------------------------------
def steered_pilot(noisy: torch.Tensor, sigma: torch.Tensor, probe: torch.Tensor,
                  terms: int = PILOT_TERMS) -> Tuple[torch.Tensor, torch.Tensor]:
    r"""Structure-guided anisotropic smoothing by IFD, and the filter applied to a probe.

    The filter is :func:`torch_ifd.anisotropic_smooth`'s (one pass, ``strength = 1``): guidance from
    ``noisy``; an oriented Gaussian family member per pixel by IFD; texture blended back toward the
    input; a wider round Gaussian in flat regions. With the guidance fixed, the result is a linear
    filter :math:`F` of the input, and the same :math:`F` is applied to ``probe``.

    Parameters
    ----------
    noisy, probe : Tensor
        ``(N, 1, H, W)``; each image has its own guidance.
    sigma : Tensor
        ``(N,)`` noise standard deviation.

    Returns
    -------
    pilot, filtered_probe : Tensor
        ``(N, 1, H, W)`` :math:`F y` and :math:`F b`.
    """
    from .smoothing import _smooth_once

    sigma = sigma.to(noisy.dtype)
    pilot, filtered = torch.empty_like(noisy), torch.empty_like(noisy)
    # planes of one noise level share one filter scale (the constant-scale path of the smoother)
    for level in torch.unique(sigma):
        sel = (sigma == level).nonzero().flatten()
        out = _smooth_once(noisy[sel], sigma[sel], 1.0, 1.0, "structure", terms, per_pixel_scale=False, extra=probe[sel])
        pilot[sel], filtered[sel] = out[:, :1], out[:, 1:]
    return pilot, filtered


# ------------------------------------------------------------------------------------------------
# step 3: local SURE blend
# ------------------------------------------------------------------------------------------------
def _window(x: torch.Tensor, sigma: Optional[float]) -> torch.Tensor:
    """Local average of ``(N, 1, H, W)`` over a window of standard deviation ``sigma`` pixels.

    The window is smooth and wide, so it is computed on a grid ``f = sigma // 2`` times coarser: the
    means of ``f × f`` blocks, blurred by a sampled Gaussian of ``sigma / f`` cells, interpolated back
    bilinearly (an order of magnitude cheaper than the full-resolution blur, and as smooth).
    """
    from .planar.prefilter import gaussian_kernel1d

    if sigma is None:  # one window over the whole image
        return x.mean(dim=(-2, -1), keepdim=True)
    H, W = x.shape[-2:]
    f = max(1, min(int(sigma // 2), H, W))
    eh, ew = (-H) % f, (-W) % f
    coarse = F.avg_pool2d(F.pad(x, (0, ew, 0, eh), mode="replicate") if eh or ew else x, f)
    k = gaussian_kernel1d(sigma / f, x.dtype, x.device)
    r = k.numel() // 2
    mode = "reflect" if min(coarse.shape[-2:]) > r else "replicate"
    coarse = F.conv2d(F.pad(coarse, (r, r, 0, 0), mode=mode), k.view(1, 1, 1, -1))
    coarse = F.conv2d(F.pad(coarse, (0, 0, r, r), mode=mode), k.view(1, 1, -1, 1))
    if f == 1:
        return coarse
    fine = F.interpolate(coarse, scale_factor=f, mode="bilinear", align_corners=False)
    return fine[..., :H, :W]


def sure_blend(noisy: torch.Tensor, a: torch.Tensor, div_a: torch.Tensor, b: torch.Tensor, div_b: torch.Tensor,
               sigma: torch.Tensor, window: Optional[float] = SURE_WINDOW) -> torch.Tensor:
    r"""Per-pixel convex combination of two estimates with the least local SURE.

    For :math:`f_\alpha = \alpha a + (1-\alpha) b`, the risk estimate averaged over a Gaussian window
    :math:`\langle\cdot\rangle`,
    :math:`\langle (f_\alpha - y)^2 + 2\sigma^2 (\alpha\,\mathrm{div}\,a + (1-\alpha)\,\mathrm{div}\,b)\rangle`,
    is quadratic in :math:`\alpha`; its minimiser, clipped to :math:`[0, 1]`, is

    .. math:: \alpha = \frac{\langle (y - b)(a - b) \rangle - \sigma^2 \langle \mathrm{div}\,a -
              \mathrm{div}\,b \rangle}{\langle (a - b)^2 \rangle}.

    Parameters
    ----------
    noisy, a, div_a, b, div_b : Tensor
        ``(N, 1, H, W)``.
    sigma : Tensor
        ``(N,)``.
    window : float or None
        Standard deviation of the averaging window (pixels); None: one :math:`\alpha` per image.

    Returns
    -------
    Tensor
        ``(N, 1, H, W)``.
    """
    var = sigma.view(-1, 1, 1, 1).to(noisy.dtype) ** 2
    d = a - b
    num = _window((noisy - b) * d - var * (div_a - div_b), window)
    den = _window(d * d, window)
    alpha = (num / den.clamp_min(1e-12)).clamp(0.0, 1.0)
    return b + alpha * d


# ------------------------------------------------------------------------------------------------
# the denoiser
# ------------------------------------------------------------------------------------------------
def _denoise_planes(planes: torch.Tensor, sigma: torch.Tensor, probe: torch.Tensor) -> torch.Tensor:
    """Denoise ``(N, 1, H, W)`` planes; ``probe`` ``(N, 1, H, W)`` of ±1 estimates the pilot's divergence."""
    pilot, pilot_probe = steered_pilot(planes, sigma, probe)
    div_pilot = probe * pilot_probe
    wiener, div_wiener = wiener_dct(planes, pilot, sigma)
    return sure_blend(planes, pilot, div_pilot, wiener, div_wiener, sigma)


def _mix32(h: np.ndarray) -> np.ndarray:
    """MurmurHash3's 32-bit finaliser, in place on a uint32 array (numpy's uint32 arithmetic wraps
    modulo 2**32 by definition, torch's signed int64 would need split products): every input bit
    flips each output bit with probability about 1/2."""
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(16)
    return h


def rademacher_probe(seed: int, channels: int, rows: Tuple[int, int], cols: Tuple[int, int],
                     dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    r"""A ±1 pattern ``(channels, 1, h, w)`` that is a fixed function of (seed, channel, row, column).

    The risk estimate's probe, made by hashing each pixel's coordinates (MurmurHash3's finaliser)
    rather than drawn from a generator, so any window of it costs only its own pixels: tiles of a
    huge image, or the images of a batch, see exactly the pattern an untiled pass sees.

    Parameters
    ----------
    seed : int
        Pattern seed.
    channels : int
        Number of planes (each its own pattern).
    rows, cols : (int, int)
        Half-open ranges ``[start, stop)`` of image coordinates.

    Examples
    --------
    >>> p = rademacher_probe(0, 1, (0, 64), (0, 64))
    >>> bool((p.abs() == 1).all()), abs(float(p.mean())) < 0.1
    (True, True)
    >>> bool((rademacher_probe(0, 1, (16, 32), (8, 40)) == p[..., 16:32, 8:40]).all())
    True
    """
    if min(rows[1] - rows[0], cols[1] - cols[0], channels) < 0 or min(rows[0], cols[0]) < 0:
        raise ValueError(f"rows and cols must be ranges of non-negative coordinates, got {rows} and {cols}")
    words = np.array([seed & 0xFFFFFFFF, (seed >> 32) & 0xFFFFFFFF], dtype=np.uint32)
    key = _mix32(_mix32(words[:1]) ^ words[1:])
    y = np.arange(*rows, dtype=np.uint64).astype(np.uint32)
    x = np.arange(*cols, dtype=np.uint64).astype(np.uint32)
    h = _mix32(np.arange(channels, dtype=np.uint32) ^ key)[:, None] ^ y[None, :]
    h = _mix32(_mix32(h)[:, :, None] ^ x[None, None, :])
    signs = np.subtract(1, 2 * (h & np.uint32(1)).astype(np.int8), dtype=np.int8)
    return torch.from_numpy(signs).to(dtype=dtype, device=device)[:, None]


#: integer sample types :func:`denoise` reads and writes, and their full-scale values
_INTEGER_TOPS = {torch.uint8: 255.0, torch.uint16: 65535.0}


def _integer_top(x: torch.Tensor, name: str) -> Optional[float]:
    """Full-scale value of an integer image (None for a floating one); TypeError for other types."""
    if x.is_floating_point():
        return None
    if x.dtype not in _INTEGER_TOPS:
        raise TypeError(f"{name} must be a floating, uint8 or uint16 tensor, got dtype {x.dtype}")
    return _INTEGER_TOPS[x.dtype]


def _noise_level_blocks(image: torch.Tensor, top: float, rows: int = 512) -> torch.Tensor:
    """:func:`~torch_ifd.smoothing.estimate_noise_sigma` of ``image / top`` (float32, as
    :func:`~torch_ifd.io.read_image` scales it) for an integer image, converted in blocks of rows:
    the same values and the same median, with float32 wavelet coefficients at a quarter of the
    image's size as the only full-size buffer."""
    from .smoothing import haar_diagonal

    B, C, H, W = image.shape
    H2, W2 = H // 2, W // 2
    hh = torch.empty(B, C, H2, W2, dtype=torch.float32, device=image.device)
    for r in range(0, H2, rows):
        block = image[..., 2 * r: 2 * min(H2, r + rows), : 2 * W2].to(torch.float32) / top
        hh[:, :, r: r + rows] = haar_diagonal(block)
    mad = hh.abs_().flatten(2).median(dim=-1).values
    return (mad / 0.6745).mean(dim=1)


def _noise_level(image: torch.Tensor, sigma, top: Optional[float]) -> torch.Tensor:
    from .smoothing import _noise_levels

    if sigma is None and min(image.shape[-2:]) < 2:
        raise ValueError(f"image must be at least 2x2 to estimate its noise, got {tuple(image.shape[-2:])}")
    if sigma is None and top is not None:
        return _noise_level_blocks(image, top)
    like = image if top is None else image[:1, :1, :1, :1].to(torch.float32)
    return _noise_levels(sigma, like.expand(image.shape[0], -1, -1, -1), name="sigma", allow_zero=True)


def _check_out(out: Optional[torch.Tensor], image: torch.Tensor) -> Optional[float]:
    """Full-scale value of ``out`` (None: floating); errors name ``out``."""
    if not isinstance(out, torch.Tensor):
        raise TypeError(f"out must be a tensor, got {type(out).__name__}")
    if tuple(out.shape) != tuple(image.shape):
        raise ValueError(f"out must have the image's shape {tuple(image.shape)}, got {tuple(out.shape)}")
    if out.device != image.device:
        raise ValueError(f"out must be on the image's device {image.device}, got {out.device}")
    return _integer_top(out, "out")


def _store(out: torch.Tensor, where, value: torch.Tensor, top: Optional[float]) -> None:
    """Write ``value`` (floating, [0, 1] scale) into ``out[where]``; integer outputs are clipped and
    rounded in float64 like :func:`torch_ifd.io.write_image`."""
    if top is None:
        out[where] = value
    else:
        out[where] = value.to(torch.float64).clamp_(0.0, 1.0).mul_(top).round_().to(out.dtype)


def _denoise_windows(image, out, noise, tile_size, seed, top, out_top):
    """Denoise ``image`` into ``out`` tile by tile: each haloed window is converted (integer samples
    to ``[0, 1]``, RGB to opponent), denoised with its own window of the hashed probe, converted
    back and its core stored. Only one window's planes are ever in floating point."""
    from .smoothing import _tiles

    B, C, H, W = image.shape
    dtype = torch.float32 if top is not None else image.dtype
    sigma_planes = noise.to(dtype).clamp_min(1e-6).repeat_interleave(C)
    if tile_size is None or (H <= tile_size and W <= tile_size):
        rows, cols = [(0, H, 0, H)], [(0, W, 0, W)]
    else:
        tile_size = -(-tile_size // TILE_ALIGN) * TILE_ALIGN
        rows, cols = _tiles(H, tile_size, TILE_HALO), _tiles(W, tile_size, TILE_HALO)
    for r0, r1, rr0, rr1 in rows:
        for c0, c1, cc0, cc1 in cols:
            x = image[..., rr0:rr1, cc0:cc1]
            x = x if top is None else x.to(dtype) / top
            planes = (to_opponent(x) if C == 3 else x).reshape(B * C, 1, rr1 - rr0, cc1 - cc0)
            probe = rademacher_probe(seed, C, (rr0, rr1), (cc0, cc1), dtype, x.device).repeat(B, 1, 1, 1)
            den = _denoise_planes(planes, sigma_planes, probe).reshape(B, C, rr1 - rr0, cc1 - cc0)
            den = den[..., r0 - rr0: r1 - rr0, c0 - cc0: c1 - cc0]
            _store(out, (..., slice(r0, r1), slice(c0, c1)), from_opponent(den) if C == 3 else den, out_top)
    return out


def denoise(
    image: torch.Tensor,
    sigma: Optional[Union[float, torch.Tensor]] = None,
    strength: float = 1.0,
    tile_size: Optional[int] = 768,
    seed: int = 0,
    out: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    r"""Remove white Gaussian noise from an image (IFD-steered pilot, DCT Wiener refinement, SURE blend).

    Parameters
    ----------
    image : Tensor
        ``(B, C, H, W)`` image: floating, values nominally in ``[0, 1]`` (``sigma`` is in the same
        units), or ``uint8``/``uint16`` samples, read as fractions of 255/65535 (and processed in
        float32). ``C = 3`` is taken as RGB and denoised in an opponent colour space; any other
        channel count is denoised channel by channel. Views (e.g. the colour channels of an
        ``(H, W, 4)`` array, permuted) are read without a copy.
    sigma : float or Tensor, optional
        Noise standard deviation in ``[0, 1]`` units (a float, or a ``(B,)`` tensor). Estimated per
        image from the finest diagonal wavelet coefficients
        (:func:`torch_ifd.smoothing.estimate_noise_sigma`) when omitted.
    strength : float
        Multiplier of the noise level the filters assume, in ``[0, 4]``: above 1 smooths more, below 1
        keeps more detail (and more noise); 0 returns the input unchanged.
    tile_size : int or None
        Process images larger than this in overlapping tiles to bound memory (None: never).
    seed : int
        Seed of the Rademacher probe of the risk estimate (:func:`rademacher_probe`; results are
        deterministic for a seed).
    out : Tensor, optional
        Where to write the result: the image's shape, floating or ``uint8``/``uint16`` (rounded,
        clipped to the full scale), any strides. It may be the image itself only when the image
        is one tile (``tile_size`` None or at least its height and width). Default: a new tensor
        of the image's dtype.

    Returns
    -------
    Tensor
        ``(B, C, H, W)``, ``out`` or a new tensor of the image's dtype and device. Floating results
        are not clipped.

    Notes
    -----
    See the module docstring for the three steps. Cost per pixel and channel: the pilot's ``2 × 16``
    IFD lookups on two planes (image and probe), three 64-point transforms per patch on a stride-3
    grid, and a few separable blurs. Differentiable with respect to a floating ``image``
    (the noise estimate and the guidance are treated as fixed).

    **Memory.** Tiles are converted to floating point one at a time, so beyond the input and the
    output the peak is one tile's working set (about 0.5 GB at ``tile_size = 768``, whatever the
    image size). With integer input and output, a 16384² gray image needs 0.5 GB for each of them.

    Examples
    --------
    >>> noisy = (torch.rand(1, 3, 64, 64) * 0.1 + 0.45)
    >>> denoise(noisy, sigma=0.03).shape
    torch.Size([1, 3, 64, 64])
    >>> denoise((noisy * 255).round().to(torch.uint8), sigma=0.03).dtype
    torch.uint8
    """
    from ._checks import check_tensor, shares_memory

    check_tensor(image, "image")
    top = _integer_top(image, "image")
    if top is None:
        check_image(image, "image", finite=True)
    elif image.dim() != 4 or min(image.shape) < 1:
        raise ValueError(f"image must have shape (B, C, H, W) and not be empty, got shape {tuple(image.shape)}")
    strength = check_real(strength, "strength", minimum=0.0, maximum=MAX_STRENGTH)
    if tile_size is not None:
        tile_size = check_int(tile_size, "tile_size", minimum=64)
    seed = check_int(seed, "seed")
    out_top = top if out is None else _check_out(out, image)
    if out is not None and tile_size is not None and max(image.shape[-2:]) > tile_size and shares_memory(out, image):
        raise ValueError(f"out shares memory with image, which is denoised in overlapping tiles of {tile_size} px "
                         f"(a tile would read pixels its neighbour has already written): pass a separate out, "
                         f"or tile_size=None")
    if out is None:
        out = torch.empty_like(image, memory_format=torch.contiguous_format)
    noise = _noise_level(image, sigma, top) * strength
    if strength == 0.0 or not bool((noise > 0).any()):
        if out_top == top:
            out.copy_(image)
        else:
            _store(out, (...,), image if top is None else image.to(torch.float32) / top, out_top)
        return out
    return _denoise_windows(image, out, noise, tile_size, seed, top, out_top)


class Denoiser(nn.Module):
    r"""Module form of :func:`denoise` (arguments stored).

    Parameters
    ----------
    sigma, strength, tile_size, seed
        As in :func:`denoise`.

    Examples
    --------
    >>> Denoiser(sigma=0.05)(torch.rand(2, 1, 48, 48)).shape
    torch.Size([2, 1, 48, 48])
    """

    def __init__(self, sigma: Optional[float] = None, strength: float = 1.0, tile_size: Optional[int] = 768,
                 seed: int = 0) -> None:
        super().__init__()
        if sigma is not None:
            check_real(sigma, "sigma", minimum=0.0)
        self.sigma = sigma
        self.strength = check_real(strength, "strength", minimum=0.0, maximum=MAX_STRENGTH)
        self.tile_size = tile_size
        self.seed = check_int(seed, "seed")

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Denoise ``image`` ``(B, C, H, W)``."""
        return denoise(image, sigma=self.sigma, strength=self.strength, tile_size=self.tile_size, seed=self.seed)

    def extra_repr(self) -> str:
        return f"sigma={self.sigma}, strength={self.strength}, tile_size={self.tile_size}"
