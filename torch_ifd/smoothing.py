r"""Structure-guided anisotropic smoothing by IFD (the paper's Section 5.1 application).

At every pixel a local eigen-analysis — of the structure tensor (default) or of the Hessian, as in
the paper — gives the orientation of the image structure and how strongly it is oriented. An
anisotropic Gaussian, elongated *along* the structure and narrowed *across* it as the structure
gets stronger, is then applied with IFD: the Gaussians of all eccentricities form one filter family
decomposed on a shared support (:func:`torch_ifd.decompose2d_family`), so a pixel's filter is
selected by three numbers, ``angle``, ``scale`` and the fractional member index ``param``, and costs
``s`` lookups whatever its size and shape.

The edge measure is normalised by the image's noise level (estimated with
:func:`estimate_noise_sigma` unless given): in flat regions the filter is an isotropic Gaussian of
width ``sigma_along``; at an edge whose contrast is ``E`` times the noise its across-edge width
shrinks like ``sigma_along / sqrt(1 + strength * (E - 1))``; where the structure runs in both
directions (corners, texture) the result is blended back toward the input; and where the first
estimate is flat a twice wider round Gaussian (the family's first member, also by IFD) takes over.
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Optional, Tuple, Union

import torch
from torch import nn

from ._checks import check_image, check_int, check_real, check_scalar_or_map, check_tensor
from ._kernels1d import reflect_or_replicate
from ._separable import separable_filter
from ._tiling import Tile, cut_to_window
from ._tiling import map_tiles as tiled
from .decomposition_cache import FITTER_VERSIONS, cached_decomposition
from .noise import estimate_noise_sigma, haar_diagonal  # noqa: F401 (re-exported: moved to torch_ifd.noise)
from .derivatives import (eigen2x2, gaussian_average, gaussian_gradient, gaussian_kernels1d, ifd_hessian,
                          structure_tensor)

__all__ = [
    "anisotropic_smooth",
    "AnisotropicSmoothing",
    "estimate_noise_sigma",
    "smoothing_family",
    "smoothing_guidance",
    "family_filter",
    "aspect_to_param",
    "base_sigma",
]

ScalarOrMap = Union[float, torch.Tensor]

#: along-edge standard deviation (pixels) of the canonical family members (before ``scale``)
FAMILY_SIGMA = 2.0
#: the family's eccentricities: member ``p`` is a Gaussian with sigma_along / sigma_across = ASPECTS[p]
#: (geometric from 1 to 6.67, i.e. down to 0.3 px across at scale 1: a tuned prototype lost 1 dB
#: when the across-edge width could not go below 0.6 px)
ASPECTS = tuple(float((FAMILY_SIGMA / 0.3) ** (p / 5)) for p in range(6))
#: mother-Gaussian levels of the decomposition (pixels at scale 1); the finest resolves 0.3 px across
FAMILY_LEVELS = (0.3, 0.6, 1.2)
#: default along-edge sigma in pixels at noise sigma 0.05 (tuned, see benchmarks/bench_denoise.py)
BASE_SIGMA = 2.0
#: how the base sigma grows with the noise level: sigma_along = BASE_SIGMA * (noise / 0.05) ** NOISE_EXPONENT
NOISE_EXPONENT = 0.25
#: flat regions: a round Gaussian FLAT_SCALE times wider, weighted by exp(-strength E / FLAT_TAU)
#: with E the structure-tensor trace (integration scale FLAT_RHO px) of the first estimate over
#: its noise expectation (tuned on camera and astronaut; it mostly helps smooth images like moon)
FLAT_SCALE = 2.0
FLAT_TAU = 0.5
FLAT_RHO = 3.0
#: exponent of the texture weight (1 + g (E2 - 1)_+) ** -TEXTURE_EXPONENT blending back to the input
TEXTURE_EXPONENT = 0.5
#: Gaussian scales (pixels) of the structure-tensor guidance: derivatives and their averaging
GUIDE_DERIVATIVE_SIGMA = 1.0
GUIDE_INTEGRATION_SIGMA = 1.5
#: derivative scale of the flat-region structure tensor (averaged at FLAT_RHO)
FLAT_DERIVATIVE_SIGMA = 1.0
#: reach of a Gaussian kernel, in sigmas, as the tiling halo counts it
DERIVATIVE_REACH = 4.0
INTEGRATION_REACH = 6.0
_GUIDANCE = ("structure", "hessian")
#: widest along-edge sigma (pixels) anisotropic_smooth accepts: noise levels in the units of an
#: image scaled far beyond [0, 1] would otherwise ask for filters of millions of pixels
MAX_SIGMA_ALONG = 1e4


# ------------------------------------------------------------------------------------------------
# the filter family and its cached decomposition
# ------------------------------------------------------------------------------------------------
def _family_kernels():
    from .planar import anisotropic_gaussian

    size = 2 * math.ceil(4 * FAMILY_SIGMA) + 1  # 17 taps
    return [anisotropic_gaussian(FAMILY_SIGMA, FAMILY_SIGMA / a, size=size) for a in ASPECTS]


def family_spec(terms: int) -> tuple:
    """The spec (definition and fitter version) that identifies the cached family of ``terms`` terms."""
    return (FAMILY_SIGMA, ASPECTS, FAMILY_LEVELS, int(terms), FITTER_VERSIONS["decompose2d_family"])


def fit_family(terms: int):
    """Fit the family of :func:`smoothing_family` (seconds; :func:`smoothing_family` caches it)."""
    from .planar import decompose2d_family

    # a blur: only its sum is constrained (moments=0), the packaged fit's definition
    return decompose2d_family(_family_kernels(), terms=terms, levels=list(FAMILY_LEVELS), min_sigma=min(FAMILY_LEVELS),
                              moments=0)


@lru_cache(maxsize=4)
def smoothing_family(terms: int = 24):
    """The decomposed family of oriented Gaussians used by :func:`anisotropic_smooth`.

    Member ``p`` is an anisotropic Gaussian with ``sigma_u = FAMILY_SIGMA`` along the filter's +x axis
    and ``sigma_v = FAMILY_SIGMA / ASPECTS[p]`` across. Fitting costs seconds, so the result is
    cached in memory and on disk (``$TORCH_IFD_CACHE`` or ``~/.cache/torch_ifd``).

    Parameters
    ----------
    terms : int
        Lookups per pixel ``s`` (shared support of all members).

    Returns
    -------
    Decomposition2d
        ``is_family=True`` with ``len(ASPECTS)`` members.
    """
    terms = check_int(terms, "terms", minimum=1)
    return cached_decomposition(family_spec(terms), lambda: fit_family(terms), "smoothing_family")


def _unit_sum(dec):
    """Scale each member's weights to sum to 1.

    The prefilter's discrete Gaussians have unit sum, so a filter whose weights sum to 1 maps a
    constant image to itself exactly. (The fit's own sum constraint uses the atoms' point-sampled
    sums, which differ from 1 for the sub-pixel 0.3 px level.)
    """
    from .planar import Decomposition2d

    w = dec.weights / dec.weights.sum(dim=-1, keepdim=True)
    return Decomposition2d(w, dec.offsets, dec.levels, dec.level_sigmas, dec.kernel_error, dec.target, dec.is_family)


@lru_cache(maxsize=8)
def family_filter(terms: int, dtype: torch.dtype, device: str):
    """The :class:`~torch_ifd.IFDFilter2d` of :func:`smoothing_family` (unit-sum members), built once per dtype/device."""
    from .planar import IFDFilter2d

    # bilinear lookups: quadratic ones (interpolation="quadratic") took 2-3x the lookup time, and this
    # blur family constrains only its sum (moments=0), so their exactness on quadratics buys nothing here
    return IFDFilter2d(_unit_sum(smoothing_family(terms))).to(device=device, dtype=dtype)


def aspect_to_param(aspect: torch.Tensor) -> torch.Tensor:
    """Fractional member index of an aspect ratio (members are geometric in aspect)."""
    step = math.log(ASPECTS[1])
    p = torch.log(aspect.clamp(1.0, ASPECTS[-1])) / step
    return p.clamp(0.0, len(ASPECTS) - 1.0)


# ------------------------------------------------------------------------------------------------
# guidance
# ------------------------------------------------------------------------------------------------
def smoothing_guidance(
    image: torch.Tensor,
    noise_sigma: torch.Tensor,
    strength: float = 1.0,
    guidance: str = "structure",
    derivative_sigma: float = GUIDE_DERIVATIVE_SIGMA,
    integration_sigma: float = GUIDE_INTEGRATION_SIGMA,
    hessian_sigma: ScalarOrMap = 2.0,
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r"""Per-pixel filter orientation, aspect ratio and smoothing weight from local image structure.

    Parameters
    ----------
    image : Tensor
        ``(B, C, H, W)``; all channels share one guidance.
    noise_sigma : Tensor
        ``(B,)`` noise standard deviation (> 0).
    strength : float
        Gain ``g`` of the edge response (0: isotropic everywhere).
    guidance : {'structure', 'hessian'}
        Eigen-analysis of the structure tensor :math:`J_\rho` (edges) or of the Hessian (ridges and
        edges, the paper's choice).
    derivative_sigma, integration_sigma : float
        Gaussian scales (pixels) of the derivatives and of the averaging of the structure tensor.
    hessian_sigma : float or Tensor
        Scale (pixels; a float or a ``(B, 1, H, W)`` map) of the Hessian, which is estimated by IFD
        (:func:`torch_ifd.ifd_hessian`) as in the paper.

    Returns
    -------
    angle : Tensor
        ``(B, 1, H, W)``, radians, direction *along* the structure (the filter's long axis).
    aspect : Tensor
        ``(B, 1, H, W)``, :math:`\sqrt{1 + g\,(E_1 - 1)_+}` where :math:`E_1` is the eigenvalue gap
        divided by its expectation for pure noise of level ``noise_sigma``.
    weight : Tensor
        ``(B, 1, H, W)`` in ``(0, 1]``, :math:`(1 + g\,(E_2 - 1)_+)^{-1/2}` with :math:`E_2` the smaller
        eigenvalue over its noise expectation: corners and texture (structure in both directions)
        are smoothed less, the output there is blended back toward the input.
    """
    guidance = _check_guidance(guidance)
    var = noise_sigma.to(image.dtype).clamp_min(1e-8).view(-1, 1, 1) ** 2
    if guidance == "structure":
        along, energy, texture = _structure_guidance(image, var, derivative_sigma, integration_sigma)
    else:
        along, energy, texture = _hessian_guidance(image, var, hessian_sigma)
    aspect = torch.sqrt(1.0 + strength * (energy - 1.0).clamp_min(0))
    weight = (1.0 + strength * (texture - 1.0).clamp_min(0)) ** (-TEXTURE_EXPONENT)
    return along[:, None], aspect[:, None], weight[:, None]


def _structure_guidance(image, var, derivative_sigma: float, integration_sigma: float):
    """(direction along edges, edge energy E_1, texture E_2) from the structure tensor, ``(B, H, W)`` each."""
    g0, g1, _ = gaussian_kernels1d(derivative_sigma)
    J = structure_tensor(image, sigma=derivative_sigma, rho=integration_sigma,
                         border_type=reflect_or_replicate(image, 4 * max(derivative_sigma, integration_sigma)))[:, 0]
    lam1, lam2, theta = eigen2x2(J)
    # E[fx^2] of white noise after the derivative filter, summed over channels
    nu = float((g1**2).sum() * (g0**2).sum()) * image.shape[1]
    energy = (lam1 - lam2).clamp_min(0) / (nu * var) + 1.0
    texture = lam2.clamp_min(0) / (nu * var)
    return theta + math.pi / 2, energy, texture  # lam1's eigenvector is the gradient: smooth orthogonally to it


def _hessian_guidance(image, var, hessian_sigma: ScalarOrMap):
    """(direction along ridges, ridge energy E_1, texture E_2) from the IFD Hessian, ``(B, H, W)`` each."""
    Hs = ifd_hessian(image, sigma=hessian_sigma).sum(dim=1)  # IFD, shared over channels
    lam1, lam2, theta = eigen2x2(Hs)
    # the eigenvector of the eigenvalue of largest magnitude points across a ridge
    across = torch.where(lam1.abs() >= lam2.abs(), theta, theta + math.pi / 2)
    # variance of d2/dx2 (G_s * white noise) per unit noise variance: 3 / (16 pi s^6)
    s6 = hessian_sigma[:, 0] ** 6 if isinstance(hessian_sigma, torch.Tensor) else float(hessian_sigma) ** 6
    nu = 3.0 / (16 * math.pi * s6) * image.shape[1]
    big = torch.maximum(lam1.abs(), lam2.abs())
    small = torch.minimum(lam1.abs(), lam2.abs())
    return across + math.pi / 2, (big - small) ** 2 / (nu * var) + 1.0, small**2 / (nu * var)


# ------------------------------------------------------------------------------------------------
# the smoother
# ------------------------------------------------------------------------------------------------
def _check_guidance(guidance: str) -> str:
    if guidance not in _GUIDANCE:
        raise ValueError(f"guidance must be one of {_GUIDANCE}, got {guidance!r}")
    return guidance


def base_sigma(noise: torch.Tensor) -> torch.Tensor:
    """Along-edge sigma (pixels) at scale 1 for a noise level: ``BASE_SIGMA (noise / 0.05) ** NOISE_EXPONENT``."""
    return BASE_SIGMA * (noise.clamp_min(1e-4) / 0.05) ** NOISE_EXPONENT


def smooth_once(image, noise, scale, strength, guidance, terms, per_pixel_scale, extra=None):
    """One smoothing pass of :func:`anisotropic_smooth` (``noise`` ``(B,)``, ``scale`` a float or map). ``extra`` ``(B, E, H, W)``, optional, is filtered by the same linear filter
    (the guidance comes from ``image`` alone); the result then has ``C + E`` channels."""
    hessian_sigma = 2.0 * scale if guidance == "hessian" else 2.0
    angle, aspect, weight = smoothing_guidance(image, noise, strength, guidance, hessian_sigma=hessian_sigma)
    param = aspect_to_param(aspect)
    layer = family_filter(terms, image.dtype, str(image.device))
    k = (base_sigma(noise) / FAMILY_SIGMA).to(image.dtype)  # (B,)
    C = image.shape[1]
    if extra is not None:
        image = torch.cat([image, extra], dim=1)
    # one scale for the whole batch takes the constant-scale path, which keeps each image's result
    # independent of the rest of the batch (a scale map's scale space spans all images' scales)
    if not per_pixel_scale and bool((k == k[0]).all()):
        k_eff = float(k[0]) * float(scale)
    else:
        k_map = k.view(-1, 1, 1, 1) * (scale if isinstance(scale, torch.Tensor) else float(scale))
        k_eff = k_map.expand(image.shape[0], 1, *image.shape[-2:]).contiguous()
    smoothed = layer(image, angle=angle, scale=k_eff, param=param)
    out = image + weight * (smoothed - image)
    if strength > 0:
        # flat regions take a wider isotropic filter (the family's round member at FLAT_SCALE times
        # the scale), weighted by how little structure the first estimate has left there
        wide = _wide_blur(image, layer, k_eff * FLAT_SCALE)
        trace = _gradient_energy(out[:, :C], FLAT_DERIVATIVE_SIGMA, FLAT_RHO,
                                 reflect_or_replicate(image, DERIVATIVE_REACH * FLAT_RHO))
        g0, g1, _ = gaussian_kernels1d(FLAT_DERIVATIVE_SIGMA)
        nu = float((g1**2).sum() * (g0**2).sum()) * C
        energy = trace / (nu * noise.view(-1, 1, 1, 1).to(image.dtype) ** 2)
        flat = torch.exp(-energy * strength / FLAT_TAU)
        out = out + flat * (wide - out)
    return out


def _wide_blur(image: torch.Tensor, layer, scale: ScalarOrMap) -> torch.Tensor:
    """The family's round member at ``scale``: an isotropic Gaussian of ``FAMILY_SIGMA * scale`` pixels.

    A constant scale takes the exact separable Gaussian (truncated at 4 sigmas like the member's
    17 taps), which costs a third of the member's 24 IFD lookups and their prefilter; a scale map
    takes the IFD lookups.
    """
    if isinstance(scale, torch.Tensor):
        return layer(image, angle=0.0, scale=scale, param=0.0)
    g, _, _ = gaussian_kernels1d(FAMILY_SIGMA * scale, 4.0, dtype=image.dtype)
    g = g.to(image.device)
    return separable_filter(image, g, g, border_type=reflect_or_replicate(image, 4 * FAMILY_SIGMA * scale))


def _gradient_energy(image: torch.Tensor, sigma: float, rho: float, border_type: str) -> torch.Tensor:
    r"""Trace of the structure tensor, :math:`G_\rho * \sum_c |\nabla (G_\sigma * f_c)|^2`, ``(B, 1, H, W)``.

    Equals ``J_xx + J_yy`` of :func:`torch_ifd.structure_tensor` (same kernels, truncated at 4
    sigmas) without forming the off-diagonal term: one averaged plane instead of three.
    """
    fx, fy = gaussian_gradient(image, sigma, 4.0, border_type)
    return gaussian_average((fx * fx + fy * fy).sum(dim=1, keepdim=True), rho, 4.0, border_type)


def map_tiles(fn, image: torch.Tensor, maps: tuple, tile: int, halo: int) -> torch.Tensor:
    """``fn(image_window, *map_windows)`` over overlapping tiles, cores assembled into one image.

    ``maps`` are tensors with the image's ``(H, W)`` as their last dimensions (cut like the image) or
    anything else (passed unchanged). ``fn`` must return the window's shape. With ``halo`` at least
    the reach of ``fn``, the result equals ``fn(image, *maps)`` up to rounding
    (:func:`torch_ifd._tiling.map_tiles`).
    """
    shape = tuple(image.shape[-2:])

    def core(window: torch.Tensor, t: Tile) -> torch.Tensor:
        return fn(window, *(cut_to_window(m, t, shape) for m in maps))[t.core_in_window]

    return tiled(core, image, tile, halo)


def anisotropic_smooth(
    image: torch.Tensor,
    scale: ScalarOrMap = 1.0,
    strength: float = 1.0,
    passes: int = 1,
    mask: Optional[torch.Tensor] = None,
    *,
    noise_sigma: Optional[Union[float, torch.Tensor]] = None,
    guidance: str = "structure",
    terms: int = 24,
    tile_size: Optional[int] = 1024,
) -> torch.Tensor:
    r"""Edge-preserving anisotropic smoothing of an image with a Gaussian family applied by IFD.

    Parameters
    ----------
    image : Tensor
        ``(B, C, H, W)`` floating image (the noise level is in its units; values at most
        ``finfo(dtype).max ** 0.25 / 10``, 4.3e8 in float32, where the guidance would overflow).
        Colour channels share one guidance (orientation and eccentricity).
    scale : float or Tensor
        Multiplier of the filter size, a float or a ``(B, 1, H, W)`` map (``> 0``). The along-edge
        standard deviation is ``scale * 2.0 * (noise_sigma / 0.05) ** 0.25`` pixels.
    strength : float
        How strongly the filter narrows across edges (``>= 0``; 0 is a plain isotropic Gaussian).
    passes : int
        Number of smoothing passes; each recomputes the guidance from the previous result.
    mask : Tensor, optional
        ``(B, 1, H, W)`` weights in ``[0, 1]`` (the paper's brush): the result is
        ``image + mask * (smoothed - image)`` and the filter scale follows the mask,
        ``scale * (0.25 + 0.75 * mask)``.
    noise_sigma : float or Tensor, optional
        Noise standard deviation (a float or a ``(B,)`` tensor); estimated with
        :func:`estimate_noise_sigma` when omitted. Together with ``scale`` it sets the filter
        width, which must stay at most ``MAX_SIGMA_ALONG`` = 10 000 px along edges (a
        ``ValueError`` says so otherwise, e.g. for an image in units of 1e30).
    guidance : {'structure', 'hessian'}
        Source of orientation and eccentricity, see :func:`smoothing_guidance`.
    terms : int
        IFD terms ``s`` of the filter family (lookups per pixel).
    tile_size : int or None
        Process images larger than this in overlapping tiles to bound memory (None: never).
        Results do not depend on the tiling except through floating-point rounding.

    Returns
    -------
    Tensor
        ``(B, C, H, W)``, same dtype and device.

    Notes
    -----
    Cost per pass: a structure tensor (separable Gaussian filters), one Gaussian stack of the image
    (``b`` blurs for a constant scale, a scale space for a scale map), and ``terms`` bilinear
    lookups per pixel and channel. Peak memory is bounded by the tile size: roughly
    ``(J + 10) * C * tile_size**2`` values for a stack of ``J`` slices.

    Examples
    --------
    >>> noisy = torch.rand(1, 3, 64, 64)
    >>> anisotropic_smooth(noisy, noise_sigma=0.1).shape
    torch.Size([1, 3, 64, 64])
    """
    check_image(image, "image", finite=True)
    scale = check_scalar_or_map(scale, "scale", image[:, :1], positive=True)
    strength = check_real(strength, "strength", minimum=0.0)
    passes = check_int(passes, "passes", minimum=1)
    guidance = _check_guidance(guidance)
    terms = check_int(terms, "terms", minimum=1)
    if tile_size is not None:
        tile_size = check_int(tile_size, "tile_size", minimum=32)
    if mask is not None:
        mask = _check_mask(mask, image)
        scale = scale * (0.25 + 0.75 * mask)
    _check_magnitude(image)
    noise = _noise_levels(noise_sigma, image).clamp_min(1e-4)
    _check_filter_width(noise, scale, noise_sigma is None)
    per_pixel_scale = isinstance(scale, torch.Tensor)

    out = image
    for _ in range(passes):
        out = _smooth_tiled(out, noise, scale, strength, guidance, terms, per_pixel_scale, tile_size)
        # later passes see less noise: re-estimate it so the edge measure stays calibrated
        noise = torch.minimum(noise, estimate_noise_sigma(out).clamp_min(1e-4)) if passes > 1 else noise
    if mask is not None:
        out = image + mask * (out - image)
    return out


def _check_magnitude(image: torch.Tensor) -> None:
    """Refuse values whose fourth powers (the eigen-analysis squares the structure tensor, itself
    squared gradients) would overflow the dtype: the guidance would be Inf/NaN."""
    limit = torch.finfo(image.dtype).max ** 0.25 * 0.1  # headroom for the derivative and channel sums
    peak = float(image.detach().abs().max())
    if peak > limit:
        raise ValueError(
            f"image values reach {peak:.3g}, over {limit:.3g}, where the guidance (fourth powers of the "
            f"gradients) overflows {image.dtype}; rescale the image (it is expected in about [0, 1]) or use float64"
        )


def _check_filter_width(noise: torch.Tensor, scale: ScalarOrMap, estimated: bool) -> None:
    """Refuse along-edge widths over :data:`MAX_SIGMA_ALONG` (the noise level is in the image's units)."""
    widest = float(base_sigma(noise).max()) * (float(scale.max()) if isinstance(scale, torch.Tensor) else float(scale))
    if widest > MAX_SIGMA_ALONG:
        source = "estimated from the image" if estimated else "given"
        raise ValueError(
            f"the smoothing filter would be {widest:.3g} px wide along edges (scale * {BASE_SIGMA:g} * "
            f"(noise_sigma / 0.05) ** {NOISE_EXPONENT:g}, noise_sigma {source}: up to {float(noise.max()):.3g}), over "
            f"the limit of {MAX_SIGMA_ALONG:g} px; noise_sigma is in the image's units, which are expected "
            f"to be about [0, 1]: rescale the image, or pass noise_sigma and scale"
        )


def _check_mask(mask, image: torch.Tensor) -> torch.Tensor:
    check_tensor(mask, "mask")
    mask = check_scalar_or_map(mask, "mask", image[:, :1])
    if not isinstance(mask, torch.Tensor):
        raise ValueError("mask must be a (B, 1, H, W) tensor, got a number")
    if bool((mask < 0).any()) or bool((mask > 1).any()):
        raise ValueError(f"mask values must lie in [0, 1], got range [{float(mask.min()):g}, {float(mask.max()):g}]")
    return mask


def _noise_levels(noise_sigma, image: torch.Tensor, name: str = "noise_sigma", allow_zero: bool = False) -> torch.Tensor:
    """``(B,)`` noise levels: given (a float or a ``(B,)`` tensor, finite, > 0 or with ``allow_zero``
    >= 0) or, when ``None``, estimated with :func:`estimate_noise_sigma`."""
    B = image.shape[0]
    if noise_sigma is None:
        return estimate_noise_sigma(image).to(image.dtype)
    bound = ">= 0" if allow_zero else "> 0"
    if isinstance(noise_sigma, torch.Tensor) and noise_sigma.dim() > 0:
        if noise_sigma.shape not in ((B,), (1,)):
            raise ValueError(f"{name} must be a float or a ({B},) tensor, got shape {tuple(noise_sigma.shape)}")
        bad = (noise_sigma < 0) if allow_zero else (noise_sigma <= 0)
        if not bool(torch.isfinite(noise_sigma).all()) or bool(bad.any()):
            raise ValueError(f"{name} must be finite and {bound}, got {noise_sigma.tolist()}")
        return noise_sigma.to(device=image.device, dtype=image.dtype).expand(B)
    value = check_real(noise_sigma, name, minimum=0.0, strict_minimum=not allow_zero)
    return torch.full((B,), value, dtype=image.dtype, device=image.device)


def _smooth_tiled(image, noise, scale, strength, guidance, terms, per_pixel_scale, tile_size):
    """One pass of :func:`smooth_once`, in overlapping tiles of ``tile_size`` when the image is larger."""
    B, C, H, W = image.shape
    if tile_size is None or (H <= tile_size and W <= tile_size):
        return smooth_once(image, noise, scale, strength, guidance, terms, per_pixel_scale)
    kmax = float(base_sigma(noise).max()) / FAMILY_SIGMA * (float(scale.max()) if per_pixel_scale else float(scale))

    def once(tile, sc):
        return smooth_once(tile, noise, sc, strength, guidance, terms, per_pixel_scale)

    return map_tiles(once, image, (scale,), tile_size, _halo(terms, kmax))


def _halo(terms: int, kmax: float) -> int:
    """Overlap of the tiles: reach of the widest lookups + the guidance's structure tensor + the flat-region tensor."""
    guide = INTEGRATION_REACH * GUIDE_INTEGRATION_SIGMA + DERIVATIVE_REACH * GUIDE_DERIVATIVE_SIGMA
    flat = DERIVATIVE_REACH * FLAT_RHO + DERIVATIVE_REACH * FLAT_DERIVATIVE_SIGMA
    return int(math.ceil(smoothing_family(terms).reach * kmax * FLAT_SCALE + guide + flat)) + 2


class AnisotropicSmoothing(nn.Module):
    r"""Module form of :func:`anisotropic_smooth` (arguments stored, decomposition cached).

    Parameters
    ----------
    scale, strength, passes, noise_sigma, guidance, terms, tile_size
        As in :func:`anisotropic_smooth`.

    Examples
    --------
    >>> smoother = AnisotropicSmoothing(strength=1.0)
    >>> smoother(torch.rand(2, 1, 48, 48)).shape
    torch.Size([2, 1, 48, 48])
    """

    def __init__(
        self,
        scale: ScalarOrMap = 1.0,
        strength: float = 1.0,
        passes: int = 1,
        noise_sigma: Optional[float] = None,
        guidance: str = "structure",
        terms: int = 24,
        tile_size: Optional[int] = 1024,
    ) -> None:
        super().__init__()
        if isinstance(scale, torch.Tensor):  # a map: a buffer, so that .to(device) moves it
            self.register_buffer("scale", scale, persistent=False)
        else:
            self.scale = check_real(scale, "scale", minimum=0.0, strict_minimum=True)
        self.strength = check_real(strength, "strength", minimum=0.0)
        self.passes = check_int(passes, "passes", minimum=1)
        self.noise_sigma = noise_sigma
        self.guidance = _check_guidance(guidance)
        self.terms = check_int(terms, "terms", minimum=1)
        self.tile_size = tile_size

    def forward(self, image: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Smooth ``image`` ``(B, C, H, W)``, optionally under ``mask`` ``(B, 1, H, W)``."""
        return anisotropic_smooth(
            image, scale=self.scale, strength=self.strength, passes=self.passes, mask=mask,
            noise_sigma=self.noise_sigma, guidance=self.guidance, terms=self.terms, tile_size=self.tile_size,
        )

    def extra_repr(self) -> str:
        return (f"strength={self.strength}, passes={self.passes}, guidance={self.guidance!r}, terms={self.terms}, "
                f"noise_sigma={self.noise_sigma}")


# the name the steered denoiser imports (owned elsewhere, to be moved to smooth_once)
_smooth_once = smooth_once
