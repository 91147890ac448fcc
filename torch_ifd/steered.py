r"""The IFD-steered route of the denoiser (``denoise(..., pilot="ifd")``): a steered pilot and a SURE blend.

:func:`torch_ifd.denoise` removes noise by two transform-domain steps (:mod:`torch_ifd.shrinkage`).
With ``pilot="ifd"`` its first step is instead an IFD-steered anisotropic smoothing
(:func:`steered_pilot`), and the result is a per-pixel blend of that pilot and the Wiener step
chosen by Stein's unbiased risk estimate (:func:`sure_blend`):

1. **Pilot (IFD).** Structure-guided anisotropic smoothing (:func:`torch_ifd.anisotropic_smooth`'s
   filter): at every pixel an oriented Gaussian, elongated along the local structure and narrowed
   across it, applied by IFD in ``s`` lookups whatever its shape.
2. **Refinement (empirical Wiener)** guided by the pilot (:func:`wiener_dct`).
3. **Blend (SURE).** At fixed guidance both results are linear in :math:`y`, so
   :math:`\|f(y) - y\|^2 + 2\sigma^2 \operatorname{div} f - N\sigma^2` is available for each; its local
   average picks, per pixel, the convex combination of least estimated risk. The Wiener step's
   divergence is exact at fixed gains; the pilot's is a Monte-Carlo estimate with one Rademacher
   probe :math:`b` (:func:`rademacher_probe`), :math:`\operatorname{div} f \approx b^\top F b`.

The risk estimate treats the noise as white with one level per plane (the noise model's average)
and ignores that the Wiener gains depend on :math:`y` through the pilot; on camera noise this route
is measurably worse than the default (``docs/denoise.rst``).

References
----------
H. Takeda, S. Farsiu, P. Milanfar, "Kernel regression for image processing and reconstruction",
IEEE TIP 16(2), 2007. C. M. Stein, "Estimation of the mean of a multivariate normal distribution",
Ann. Statist. 9(6), 1981. F. Luisier, T. Blu, M. Unser, "A new SURE approach to image denoising:
interscale orthonormal wavelet thresholding", IEEE TIP 16(3), 2007. S. Ramani, T. Blu, M. Unser,
"Monte-Carlo SURE", IEEE TIP 17(9), 2008.
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from .shrinkage import PATCH, dct_shrink

__all__ = ["steered_pilot", "wiener_dct", "sure_blend", "rademacher_probe", "steered_denoise", "PILOT_TERMS",
           "SURE_WINDOW", "STEERED_HALO"]

#: IFD terms of the pilot's filter family
PILOT_TERMS = 16
#: standard deviation (pixels) of the Gaussian window that averages the local risk estimates
SURE_WINDOW = 4.0
#: patch-grid stride of the route's Wiener step
WIENER_STEP = 3
#: reach of the route (tiles' halo): the pilot's lookups and structure tensors (about 40 px), a
#: patch (7 px) and the risk window (3 * SURE_WINDOW) that read the pilot
STEERED_HALO = 66


def wiener_dct(noisy: torch.Tensor, pilot: torch.Tensor, sigma: torch.Tensor, step: int = WIENER_STEP,
               patch: int = PATCH, backend: str = "auto") -> Tuple[torch.Tensor, torch.Tensor]:
    r"""Sliding-window DCT empirical Wiener filter of white noise guided by ``pilot``, with its divergence.

    :func:`torch_ifd.shrinkage.dct_shrink` with a flat spectrum and one level per plane.

    Parameters
    ----------
    noisy, pilot : Tensor
        ``(N, 1, H, W)`` noisy image and an estimate of the clean one.
    sigma : Tensor
        ``(N,)`` noise standard deviation per image.
    step : int
        Stride of the patch grid (1: every patch).
    patch : int
        Patch side (8: the only one).
    backend : {'auto', 'torch', 'numba'}
        As in :func:`~torch_ifd.shrinkage.dct_shrink`.

    Returns
    -------
    estimate, divergence : Tensor
        ``(N, 1, H, W)``: the estimate and :math:`\partial \hat x_i / \partial y_i` at fixed pilot.
    """
    if patch != PATCH:
        raise ValueError(f"the kernel is compiled for {PATCH} x {PATCH} patches, got {patch} x {patch}")
    N = noisy.shape[0]
    var = (sigma.reshape(-1).to(device=noisy.device, dtype=noisy.dtype) ** 2).view(-1, 1, 1, 1)
    flat = torch.ones(N, PATCH, PATCH, dtype=noisy.dtype, device=noisy.device)
    return dct_shrink(noisy, pilot, psd=flat, level=var.expand_as(noisy), step=step, divergence=True,
                      backend=backend)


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
    from .smoothing import smooth_once

    sigma = sigma.to(noisy.dtype)
    pilot, filtered = torch.empty_like(noisy), torch.empty_like(noisy)
    # planes of one noise level share one filter scale (the constant-scale path of the smoother)
    for level in torch.unique(sigma):
        sel = (sigma == level).nonzero().flatten()
        out = smooth_once(noisy[sel], sigma[sel], 1.0, 1.0, "structure", terms, per_pixel_scale=False, extra=probe[sel])
        pilot[sel], filtered[sel] = out[:, :1], out[:, 1:]
    return pilot, filtered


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




def steered_denoise(planes: torch.Tensor, sigma: torch.Tensor, probe: torch.Tensor) -> torch.Tensor:
    """Denoise ``(N, 1, H, W)`` planes of white noise ``sigma`` ``(N,)``; ``probe`` ``(N, 1, H, W)`` of
    ±1 estimates the pilot's divergence."""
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
