r"""Gaussian prefiltering: the stack of isotropic-kernel responses that IFD looks up.

For a decomposition with level sigmas :math:`\sigma_l` the filtering equation (paper Eq. 3) needs
the prefiltered images :math:`f_l = f \circledast G_{k\sigma_l}` where :math:`k` is the filter's
scale. For a spatially constant scale these are ``len(sigmas)`` blurs; for a per-pixel scale map
they are sampled from a *Gaussian scale space*: blurs at :math:`\sigma_j = \sigma_0 2^{j/Q}`
(``Q`` levels per octave) between which lookups interpolate linearly in :math:`\log\sigma`.

Linear interpolation in :math:`\log\sigma` is closer to the exact blur than interpolation in
:math:`\sigma^2`, and the default ``Q = 3`` adds an error far below the fitting error of a 64-term
decomposition (figures per ``Q`` on :doc:`/measurements`, "Scale-space interpolation").

Borders are reflected about the outermost pixel centres (``numpy``'s ``'reflect'``, torch's
``padding_mode='reflection'`` with ``align_corners=True``) for any pad width, including pads
wider than the image, which ``torch.nn.functional.pad`` refuses.
"""
from __future__ import annotations

import math
from typing import Iterator, List, Sequence, Tuple

import torch

from .._backends import is_compiling, use_numba
from .._checks import check_image, check_real
from .._kernels1d import PREFILTER_TRUNCATE, gaussian_kernel1d  # gaussian_kernel1d: public here too
from .._separable import separable_filter, upsample_into
from ._fft_ops import fft_blurs, fft_transfer

__all__ = [
    "TRUNCATE",
    "gaussian_kernel1d",
    "reflect_indices",
    "reflect_range",
    "reflect_pad",
    "gaussian_blur",
    "gaussian_stack",
    "scale_space_sigmas",
    "stack_alignment",
    "stack_reach",
]

#: Gaussian kernels are truncated at ``TRUNCATE * sigma`` (tail mass per axis below 6e-7).
TRUNCATE = PREFILTER_TRUNCATE
#: Below this sigma (pixels) the separable spatial path is used, above it the FFT path: with the
#: numba separable kernel (torch_ifd._separable) one blur of a 1024^2 RGB image took less time than
#: an FFT blur up to sigma ~10 (docs/measurements.rst, "Prefilter").
FFT_MIN_SIGMA = 6.0
#: Slices wider than ``DECIMATE_MIN_SIGMA_EFF * f`` are blurred on a grid decimated by ``f`` (a power
#: of two) and upsampled bilinearly; with at least 6 coarse samples per sigma the upsampling error is
#: below -77 dB on natural images (measured on skimage's camera), far under the fitting error (3
#: samples, tried for speed, measured 65-67 dB per slice: docs/measurements.rst, "Prefilter").
DECIMATE_MIN_SIGMA_EFF = 6.0


def reflect_indices(n: int, pad: int, device=None) -> torch.Tensor:
    """Indices ``0..n-1`` extended by ``pad`` on each side with reflection about the edge centres.

    Works for any ``pad`` (period ``2 (n - 1)``); ``n = 1`` repeats the single sample.
    """
    return reflect_range(n, -pad, n + 2 * pad, device)


def reflect_range(n: int, start: int, count: int, device=None) -> torch.Tensor:
    """The ``count`` indices from ``start`` on, into an axis of ``n`` samples, reflected about the edge centres."""
    idx = torch.arange(start, start + count, device=device)
    if n == 1:
        return torch.zeros_like(idx)
    period = 2 * (n - 1)
    idx = torch.remainder(idx, period)
    return torch.where(idx >= n, period - idx, idx)


def reflect_pad(image: torch.Tensor, pad_h: int, pad_w: int) -> torch.Tensor:
    """Reflect-pad the last two dimensions by ``pad_h`` rows and ``pad_w`` columns on each side."""
    if pad_h:
        image = image.index_select(-2, reflect_indices(image.shape[-2], pad_h, image.device))
    if pad_w:
        image = image.index_select(-1, reflect_indices(image.shape[-1], pad_w, image.device))
    return image


def _separable_blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """Blur ``(N, H, W)`` by a sampled Gaussian with two 1D correlations (reflect borders)."""
    k = gaussian_kernel1d(sigma, image.dtype, image.device)
    r = k.numel() // 2
    if r >= min(image.shape[-2:]):  # torch's reflect padding needs the kernel inside the image
        image = reflect_pad(image, r, r)
        return separable_filter(image.unsqueeze(1), k, k)[:, 0, r:-r, r:-r]
    return separable_filter(image.unsqueeze(1), k, k)[:, 0]


def _smooth_size(n: int) -> int:
    """Smallest 2^a 3^b 5^c >= n (FFT sizes with small prime factors are several times faster)."""
    best = 1 << max(0, (n - 1).bit_length())
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            m = p35
            while m < n:
                m *= 2
            best = min(best, m)
            p35 *= 3
        p5 *= 5
    return best


def _iter_fft_blurs(image: torch.Tensor, sigmas: Sequence[float]) -> Iterator[torch.Tensor]:
    """Blurs of ``(N, H, W)`` by several wide Gaussians from one forward FFT of the padded image, one
    at a time (a consumer that copies each away keeps one padded plane alive, not ``len(sigmas)``).

    The image is reflect-padded by at least the widest kernel radius, up to FFT-friendly sizes, so
    the circular convolution equals the linear one on the kept region.
    """
    N, H, W = image.shape
    rmax = max(int(math.ceil(TRUNCATE * s)) for s in sigmas)
    Hp, Wp = _smooth_size(H + 2 * rmax), _smooth_size(W + 2 * rmax)
    x = reflect_pad(image, rmax, rmax)
    # zeros beyond the reflected border: the kept region is more than a kernel radius away from
    # them and from the wrap-around, so the circular convolution equals the linear one there
    x = torch.nn.functional.pad(x, (0, Wp - x.shape[-1], 0, Hp - x.shape[-2]))
    headroom = _fft_headroom(x, Hp * Wp)
    if headroom != 1.0:
        x = x * (1.0 / headroom)
    if is_compiling():  # inductor sees no complex tensor (torch_ifd.planar._fft_ops)
        for y in fft_blurs(x, [float(s) for s in sigmas]).unbind(0):
            yield y[:, rmax:rmax + H, rmax:rmax + W]
        return
    spec = torch.fft.rfft2(x)
    del x
    real = image.dtype
    for s in sigmas:
        ty = fft_transfer(s, Hp, real, image.device)
        tx = fft_transfer(s, Wp, real, image.device)[: Wp // 2 + 1]
        y = torch.fft.irfft2(spec * (ty[:, None] * tx[None, :]), s=(Hp, Wp))
        y = y[:, rmax:rmax + H, rmax:rmax + W]
        yield y if headroom == 1.0 else y * headroom


def _iter_blurs(image: torch.Tensor, sigmas: Sequence[float]) -> Iterator[torch.Tensor]:
    """``(N, H, W)`` blurred by each of ``sigmas`` in turn: separable below ``FFT_MIN_SIGMA``, the rest
    from one shared forward FFT (the same sampled, truncated kernels on both paths)."""
    wide = [s for s in sigmas if s >= FFT_MIN_SIGMA]
    ffts = _iter_fft_blurs(image, wide) if wide else iter(())
    for s in sigmas:
        if s >= FFT_MIN_SIGMA:
            yield next(ffts)
        else:
            yield image if s == 0 else _separable_blur(image, s)


def _fft_headroom(x: torch.Tensor, n: int) -> float:
    """A power of two to divide ``x`` by before an ``n``-point FFT so that no sum overflows, else 1.

    A DFT coefficient sums up to ``n`` values (the unnormalised inverse as many again), so values
    near the top of the dtype's range (1e38 in float32) overflow to Inf and the result turns NaN.
    Dividing by a power of two is exact; the blurs, unit-sum averages, are bounded by ``max |x|``
    and are multiplied back without overflow.
    """
    if is_compiling() or x.numel() == 0:
        return 1.0
    peak = float(x.detach().abs().max())
    limit = torch.finfo(x.dtype).max / 16.0
    if not peak * n * n > limit:  # also for NaN (checked by the caller)
        return 1.0
    return 2.0 ** math.ceil(math.log2(peak * n * n / limit))


def _decimation(sigma: float) -> int:
    f = 1
    while sigma >= DECIMATE_MIN_SIGMA_EFF * 2 * f:
        f *= 2
    return f


def _decimate2(x: torch.Tensor) -> torch.Tensor:
    """Every other sample of ``(N, h, w)``, reflected past the end so the last sample is kept."""
    h, w = x.shape[-2:]
    hc, wc = -(-(h - 1) // 2) + 1, -(-(w - 1) // 2) + 1
    hf, wf = 2 * (hc - 1) + 1, 2 * (wc - 1) + 1
    iy = reflect_indices(h, hf, x.device)[hf:2 * hf:2]
    ix = reflect_indices(w, wf, x.device)[wf:2 * wf:2]
    return x.index_select(-2, iy).index_select(-1, ix)


def _linear_taps(n: int, f: int, size: int, device) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Indices ``i0, i1`` into a coarse axis of ``size`` samples and weights ``t`` of pixels ``0..n-1``
    (coarse sample ``i`` on pixel ``f i``): pixel ``p`` is ``(1 - t) c[i0] + t c[i1]``."""
    p = torch.arange(n, device=device)
    i0 = torch.div(p, f, rounding_mode="floor").clamp(max=size - 1)
    t = (p - i0 * f).to(torch.float64) / f
    return i0, (i0 + 1).clamp(max=size - 1), t


def _upsample(coarse: torch.Tensor, f: int, H: int, W: int) -> torch.Tensor:
    """Bilinear interpolation of a grid whose sample ``i`` sits on pixel ``f i``, on pixels ``(H, W)``.

    Only the ``H x W`` output is formed (interpolating to the whole ``((hc - 1) f + 1)`` grid and
    cropping would allocate ``f^2`` times the coarse grid: gigabytes for a small image and a huge sigma).
    """
    hc, wc = coarse.shape[-2:]
    y0, y1, ty = _linear_taps(H, f, hc, coarse.device)
    x0, x1, tx = _linear_taps(W, f, wc, coarse.device)
    ty, tx = ty.to(coarse.dtype)[:, None], tx.to(coarse.dtype)
    rows = torch.lerp(coarse.index_select(-2, y0), coarse.index_select(-2, y1), ty)  # (N, H, wc)
    return torch.lerp(rows.index_select(-1, x0), rows.index_select(-1, x1), tx)


def _decimated_blurs(base: torch.Tensor, groups) -> Iterator[Tuple[int, int, torch.Tensor]]:
    """Wide blurs computed on decimated grids, for each decimation factor ``f`` in ``groups``.

    ``base`` is the image blurred by ``sigma_b = 4`` at full resolution. The grid of factor 2 takes
    every other sample of it (the blur leaves nothing measurable above the new Nyquist rate); the
    grid of factor ``2 f`` is the grid of factor ``f`` blurred to ``sigma_b = 4 f`` and decimated
    again, so every level costs a quarter of the one before. A slice of sigma ``s`` on the grid of
    factor ``f`` (blurred to ``2 f``) gets the remaining ``sqrt(s^2 - (2 f)^2) / f`` coarse pixels,
    and bilinear interpolation (``align_corners=True``, :func:`_upsample`) maps coarse sample ``i``
    back to pixel ``f i``. Within ``s`` of the bottom/right border the reflection is about a point
    up to ``f - 1`` pixels beyond the last pixel.

    ``groups`` maps factor -> list of sigmas; yields ``(f, k, coarse)``: the ``k``-th sigma of group
    ``f`` on its coarse grid, ``(N, hc, wc)``, one at a time.
    """
    coarse, f = _decimate2(base), 2  # blurred to sigma 2 f = 4 at factor 2
    top = max(groups)
    while f <= top:
        if f in groups:
            rest = [math.sqrt(max(s * s - (2.0 * f) ** 2, 0.0)) / f for s in groups[f]]
            for k, y in enumerate(_iter_blurs(coarse, rest)):
                yield f, k, y
        if 2 * f <= top:  # blur from 2 f to 4 f (coarse units: divide by f), then decimate
            coarse = _decimate2(next(_iter_blurs(coarse, [math.sqrt((4.0 * f) ** 2 - (2.0 * f) ** 2) / f])))
        f *= 2


def _put_upsampled(store: torch.Tensor, i: int, coarse: torch.Tensor, f: int, fused: bool) -> None:
    """Slice ``i`` of the channels-last ``store`` (B, J, H, W, C) = ``coarse`` (B C, hc, wc) upsampled by
    ``f``: by the numba kernel straight into the slice (``fused``) or by :func:`_upsample` and a copy."""
    B, J, H, W, C = store.shape
    if not fused:
        store[:, i] = _upsample(coarse, f, H, W).reshape(B, C, H, W).permute(0, 2, 3, 1)
        return
    hc, wc = coarse.shape[-2:]
    taps = [tuple(t.numpy() for t in _linear_taps(n, f, size, coarse.device)) for n, size in ((H, hc), (W, wc))]
    planes, slices = coarse.detach().numpy(), store.detach().numpy()
    for b in range(B):
        upsample_into(planes[b * C:(b + 1) * C], taps[0], taps[1], slices[b, i])


def gaussian_blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """Blur a ``(B, C, H, W)`` image with a sampled unit-sum Gaussian, reflect borders.

    Parameters
    ----------
    image : Tensor, shape (B, C, H, W), floating
    sigma : float >= 0, pixels

    Returns
    -------
    Tensor, shape (B, C, H, W)
    """
    return gaussian_stack(image, [sigma], exact=True)[:, :, 0].contiguous()


def gaussian_stack(image: torch.Tensor, sigmas: Sequence[float], exact: bool = False) -> torch.Tensor:
    r"""Prefilter an image with several unit-sum Gaussians: :math:`f_j = f \circledast G_{\sigma_j}`.

    Narrow Gaussians (``sigma < 4`` px) use separable convolution, wider ones share one
    forward FFT of the reflect-padded image; both apply exactly the same sampled, truncated kernel.
    Unless ``exact``, Gaussians with ``sigma >= 12`` px are computed on a decimated grid and
    upsampled (see :func:`_decimated_blurs`; error below -77 dB), which makes the cost of very wide
    filters nearly that of narrow ones.

    Parameters
    ----------
    image : Tensor, shape (B, C, H, W), floating
    sigmas : sequence of float >= 0, pixels (0 means no blur)
    exact : bool, compute every slice at full resolution

    Returns
    -------
    Tensor, shape (B, C, J, H, W) with ``J = len(sigmas)``, held in channels-last memory
    ``(B, J, H, W, C)``; differentiable w.r.t. ``image``. Peak memory: the stack plus about three
    reflect-padded planes per channel (the FFT input, its spectrum, one blurred plane).

    Raises
    ------
    ValueError
        When ``image`` holds NaN or Inf: a Fourier-domain blur would turn its whole channel into
        NaN, not just the neighbourhood of the bad pixel, so non-finite images are refused (the
        filters built on this stack, :func:`torch_ifd.ifd_filter2d` and the modules, refuse them too).
        Finite values up to the dtype's maximum are fine (the FFT works on a rescaled copy).
    """
    check_image(image, "image", finite=True)  # the FFT would spread one NaN or Inf over its whole channel
    sigmas = [check_real(s, "sigmas", minimum=0.0) for s in sigmas]
    if not sigmas:
        raise ValueError("sigmas must hold at least one value, got an empty sequence")
    B, C, H, W = image.shape
    J = len(sigmas)
    flat = image.reshape(B * C, H, W)
    # the stack is (B, C, J, H, W) over channels-last memory (B, J, H, W, C): the numba lookups read
    # all channels of a texel at once without a second copy, and grid_sample reads it as fast;
    # slices are written in as they are made, so no list of J full-size temporaries piles up
    store = torch.empty(B, J, H, W, C, dtype=image.dtype, device=image.device)
    stack = store.permute(0, 4, 1, 2, 3)

    def put(i: int, y: torch.Tensor) -> None:
        stack[:, :, i] = y.reshape(B, C, H, W)

    wide = [i for i, s in enumerate(sigmas) if s >= FFT_MIN_SIGMA]
    for i, s in enumerate(sigmas):
        if s < FFT_MIN_SIGMA:
            put(i, flat if s == 0 else _separable_blur(flat, s))
    groups = {}
    for i in wide:
        groups.setdefault(1 if exact else _decimation(sigmas[i]), []).append(i)
    full = groups.pop(1, [])
    # one forward FFT at full resolution serves the full-resolution slices and, when some slices
    # are decimated, the sigma-4 base of the decimated grids (separable when that is cheaper)
    base_sigma = [4.0] if groups else []
    base = None
    for k, y in enumerate(_iter_blurs(flat, [sigmas[i] for i in full] + base_sigma)):
        if k < len(full):
            put(full[k], y)
        else:
            base = y
    if groups:
        # the numba kernel writes each upsampled slice in place (no full-size temporaries), when
        # no gradient is needed; else the differentiable torch path
        fused = use_numba("auto", image.device, image.dtype, [image])
        for f, k, y in _decimated_blurs(base, {f: [sigmas[i] for i in idx] for f, idx in groups.items()}):
            _put_upsampled(store, groups[f][k], y, f, fused)
    return stack


def scale_space_sigmas(
    level_sigmas: Sequence[float], scale_min: float, scale_max: float, per_octave: int
) -> Tuple[List[float], List[float]]:
    r"""Scale-space sigmas covering ``level_sigmas`` scaled by any ``k`` in ``[scale_min, scale_max]``.

    The grid is :math:`\sigma_j = \sigma_{\min} k_{\min} 2^{j/Q}`; a lookup for level ``l`` at
    scale ``k`` reads the fractional slice
    :math:`j = Q \log_2(\sigma_l k / (\sigma_{\min} k_{\min}))`.

    Returns
    -------
    sigmas : list of float, the scale-space sigmas (ascending)
    level_offsets : list of float, ``Q log2(sigma_l / (sigma_min k_min))`` per level, so that the
        slice index of level ``l`` at scale ``k`` is ``level_offsets[l] + Q log2(k)``.
    """
    smin = min(level_sigmas) * scale_min
    Q = per_octave
    top = Q * math.log2(max(level_sigmas) * scale_max / smin)
    count = int(math.ceil(top - 1e-9)) + 1
    sigmas = [smin * 2.0 ** (j / Q) for j in range(count)]
    offsets = [Q * math.log2(s / smin) for s in level_sigmas]
    return sigmas, offsets


def stack_reach(sigmas: Sequence[float], exact: bool = False) -> int:
    """How far (pixels) the slices of :func:`gaussian_stack` reach: a slice value at a pixel depends
    on no image pixel farther away (per axis), so a crop with this margin gives the same values inside.

    Full-resolution slices reach their kernel radius; decimated ones (``exact=False``) add up the
    radii of their cascade (the sigma-4 base, one sigma-``sqrt(12)`` blur per halving, the rest blur)
    plus the bilinear upsampling and a sample of reflection per halving.
    """
    reach = 0
    for s in sigmas:
        s = float(s)
        f = 1 if exact or s < FFT_MIN_SIGMA else _decimation(s)
        if f == 1:
            r = 0 if s == 0 else max(1, int(math.ceil(TRUNCATE * s)))
        else:
            stages = int(math.ceil(TRUNCATE * math.sqrt(12.0)))  # coarse radius of the 2f -> 4f blurs
            rest = math.sqrt(max(s * s - (2.0 * f) ** 2, 0.0)) / f
            r = (int(math.ceil(TRUNCATE * 4.0)) + stages * (f - 2) + f * max(1, int(math.ceil(TRUNCATE * rest)))
                 + f + 2 * f)
        reach = max(reach, r)
    return reach


def stack_alignment(sigmas: Sequence[float], exact: bool = False) -> int:
    """The coarsest decimation factor of the slices: crops whose origin is a multiple of it sample
    the same coarse grids as the whole image (1 when no slice is decimated)."""
    if exact:
        return 1
    return max([_decimation(float(s)) for s in sigmas if s >= FFT_MIN_SIGMA] or [1])
