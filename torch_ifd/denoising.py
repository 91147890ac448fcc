r"""Image denoising with a noise model: DCT hard thresholding, then an empirical Wiener refinement.

The denoiser behind ``torch-ifd denoise``. For a noisy image it

1. takes a **noise model** (:mod:`torch_ifd.noise`): estimated from the image by default (level by
   intensity and spectrum by DCT frequency, per channel: camera noise is signal-dependent,
   demosaicked and JPEG-shaped), or white (one level per image), or given;
2. works on each channel of an orthonormal opponent space (:mod:`torch_ifd.colour`: luminance and
   two chroma axes) for RGB, or on each channel otherwise;
3. **basic estimate:** sliding 8×8 DCT hard thresholding at :math:`\lambda = 2.7` noise standard
   deviations of each coefficient, :math:`v_k = \ell(\mu)\,\mathrm{psd}_k`, at the patch's
   intensity :math:`\mu` (:func:`torch_ifd.shrinkage.dct_shrink`);
4. **final estimate:** the sliding-DCT empirical Wiener filter of the noisy image, with gains
   :math:`p_k^2 / (p_k^2 + v_k)` from the basic estimate's coefficients :math:`p_k` (the two steps of
   BM3D without the block matching, Dabov et al. 2007, with coloured, intensity-dependent noise).

The DC of every patch is kept (a constant image stays constant). ``pilot="ifd"`` replaces step 3 by
the IFD-steered anisotropic smoothing of :mod:`torch_ifd.steered` and blends by SURE. Measured
quality and speed against NL-means, OpenCV and BM3D are on the docs page ``denoise.rst``.

References
----------
K. Dabov, A. Foi, V. Katkovnik, K. Egiazarian, "Image denoising by sparse 3-D transform-domain
collaborative filtering", IEEE TIP 16(8), 2007. M. Lebrun, M. Colom, J.-M. Morel, "Multiscale image
blind denoising", IEEE TIP 24(10), 2015.
"""
from __future__ import annotations

import math
import warnings
from typing import List, Optional, Sequence, Union

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import check_image, check_int, check_real
from .colour import from_opponent, opponent_matrix, to_opponent
from .noise import BLOCK, NoiseModel, NoiseNotice, integer_full_scale
from .shrinkage import HARD_THRESHOLD, PATCH, dct_shrink
from .steered import STEERED_HALO, rademacher_probe, steered_denoise, steered_pilot, sure_blend, wiener_dct

__all__ = ["denoise", "Denoiser", "noise_models", "model_pyramid", "store_result", "opponent_matrix", "to_opponent", "from_opponent",
           "wiener_dct", "steered_pilot", "sure_blend", "rademacher_probe", "PILOTS", "NOISE_MODES"]

#: patch-grid strides of the hard-thresholding and Wiener steps
THRESHOLD_STEP = 2
WIENER_STEP = 2
#: the largest accepted ``strength`` (the noise standard deviation used is ``strength`` times the model's)
MAX_STRENGTH = 4.0
#: side of the tiles large images are denoised in (the halo of every scale is added around them)
DEFAULT_TILE = 1024
#: scales of the multiscale denoiser: the image and its 2x2 means, recursively (1: one scale)
SCALES = 3
#: a coarser scale is made only while the short side of the current one is at least this
MIN_SCALE_SIDE = 64
#: reach (pixels) of one scale: a Wiener patch (7 px) reads the basic estimate, whose patches (7 px)
#: and patch levels (7 px) read the noisy image; the tiles' halo is the reach of all scales
SCALE_REACH = 24
TILE_HALO = SCALE_REACH * (2**SCALES - 1) + 2**SCALES
#: smallest noise variance a patch is given (image units squared)
MIN_LEVEL = 1e-12
#: first steps of the denoiser
PILOTS = ("dct", "ifd")
#: what ``noise`` may name
NOISE_MODES = ("auto", "white")

NoiseArg = Union[str, NoiseModel, Sequence[NoiseModel]]


# ------------------------------------------------------------------------------------------------
# noise models
# ------------------------------------------------------------------------------------------------
def _white_sigma(image: torch.Tensor, top: Optional[float], rows: int = 512) -> torch.Tensor:
    """``(B,)`` :func:`~torch_ifd.noise.estimate_noise_sigma` of ``image`` (of ``image / top`` for
    integer samples, converted in blocks of rows, float32 as :func:`~torch_ifd.io.read_image` scales
    them: the same values and median, with the wavelet coefficients as the only full-size buffer)."""
    from .noise import estimate_noise_sigma, haar_diagonal

    if top is None:
        return estimate_noise_sigma(image)
    B, C, H, W = image.shape
    H2, W2 = H // 2, W // 2
    hh = torch.empty(B, C, H2, W2, dtype=torch.float32, device=image.device)
    for r in range(0, H2, rows):
        block = image[..., 2 * r: 2 * min(H2, r + rows), : 2 * W2].to(torch.float32) / top
        hh[:, :, r: r + rows] = haar_diagonal(block)
    mad = hh.abs_().flatten(2).median(dim=-1).values
    return (mad / 0.6745).mean(dim=1)


def _given_sigma(sigma, B: int) -> List[float]:
    if isinstance(sigma, torch.Tensor) and sigma.dim() > 0:
        if sigma.shape not in ((B,), (1,)):
            raise ValueError(f"sigma must be a float or a ({B},) tensor, got shape {tuple(sigma.shape)}")
        values = sigma.detach().double().cpu().expand(B)
        if not bool(torch.isfinite(values).all()) or bool((values < 0).any()):
            raise ValueError(f"sigma must be finite and >= 0, got {sigma.tolist()}")
        return values.tolist()
    return [check_real(sigma, "sigma", minimum=0.0)] * B


def noise_models(image: torch.Tensor, sigma=None, noise: NoiseArg = "auto") -> List[NoiseModel]:
    """The noise model of each image of a ``(B, C, H, W)`` batch, as :func:`denoise` uses them.

    ``sigma`` (a float or a ``(B,)`` tensor) gives white models and overrides ``noise``; otherwise
    ``noise`` is ``'auto'`` (:func:`~torch_ifd.noise.estimate_noise` per image), ``'white'``
    (:func:`~torch_ifd.noise.estimate_noise_sigma` per image), a :class:`~torch_ifd.noise.NoiseModel`
    for every image, or a sequence of ``B`` of them. Integer samples are in ``[0, 1]`` units.
    """
    from .noise import estimate_noise

    B, C = image.shape[:2]
    top = integer_full_scale(image, "image")
    if sigma is not None:
        return [NoiseModel.white(s, channels=C) for s in _given_sigma(sigma, B)]
    if isinstance(noise, NoiseModel):
        noise = [noise] * B
    if isinstance(noise, str):
        if noise not in NOISE_MODES:
            raise ValueError(f"noise must be one of {NOISE_MODES}, a NoiseModel or a sequence of them, got {noise!r}")
        if min(image.shape[-2:]) < 2:
            raise ValueError(f"image must be at least 2x2 to estimate its noise, got {tuple(image.shape[-2:])}")
        if noise == "white":
            return [NoiseModel.white(float(s), channels=C) for s in _white_sigma(image, top)]
        return [estimate_noise(image[b:b + 1]) for b in range(B)]
    if not isinstance(noise, (list, tuple)) or len(noise) != B or not all(isinstance(m, NoiseModel) for m in noise):
        raise TypeError(f"noise must be one of {NOISE_MODES}, a NoiseModel or a sequence of {B} NoiseModels, "
                        f"got {type(noise).__name__}")
    for m in noise:
        if m.channels != C:
            raise ValueError(f"noise describes {m.channels} channel(s), but the image has {C}")
    return list(noise)


# ------------------------------------------------------------------------------------------------
# the two steps on a window
# ------------------------------------------------------------------------------------------------
def _levels(models: Sequence[NoiseModel], estimate: torch.Tensor, strength: float) -> torch.Tensor:
    """``(B * C, 1, h, w)`` noise variance per pixel at the intensity of ``estimate`` ``(B, C, h, w)``."""
    B, C, h, w = estimate.shape
    intensity = estimate.mean(dim=1, keepdim=True)
    level = torch.cat([m.level_map(intensity[b:b + 1]) for b, m in enumerate(models)])
    # a floor keeps the gains defined where a model says "no noise" (a clean image's flat blocks)
    return (level * strength**2).clamp_min(MIN_LEVEL).reshape(B * C, 1, h, w)


def _shrink_window(x: torch.Tensor, models: Sequence[NoiseModel], strength: float) -> torch.Tensor:
    """Denoise one window ``(B, C, h, w)`` at one scale: hard thresholding, then Wiener (module docstring)."""
    B, C, h, w = x.shape
    planes = (to_opponent(x) if C == 3 else x).reshape(B * C, 1, h, w)
    psd = torch.cat([m.psd for m in models]).to(device=x.device, dtype=x.dtype)     # (B * C, 8, 8)
    basic, _ = dct_shrink(planes, None, psd=psd, level=_levels(models, x, strength), step=THRESHOLD_STEP,
                          threshold=HARD_THRESHOLD)
    basic_image = basic.reshape(B, C, h, w)
    basic_image = from_opponent(basic_image) if C == 3 else basic_image
    final, _ = dct_shrink(planes, basic, psd=psd, level=_levels(models, basic_image, strength), step=WIENER_STEP)
    final = final.reshape(B, C, h, w)
    return from_opponent(final) if C == 3 else final


def _half(x: torch.Tensor) -> torch.Tensor:
    """Means of 2×2 blocks (an odd last row or column is replicated first)."""
    eh, ew = x.shape[-2] % 2, x.shape[-1] % 2
    return F.avg_pool2d(F.pad(x, (0, ew, 0, eh), mode="replicate") if eh or ew else x, 2)


def _double(x: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Bilinear upsampling by 2, cropped to ``H x W`` (the same bits on any number of threads)."""
    from ._units import bilinear_double

    return bilinear_double(x, H, W)


def _multiscale(x: torch.Tensor, pyramid: Sequence[Sequence[NoiseModel]], strength: float) -> torch.Tensor:
    r"""Denoise ``x`` at its scale and, recursively, its 2×2 means with the next models of ``pyramid``:
    the coarse result replaces the fine result's low frequencies,
    :math:`\hat x = \hat x_f - U D \hat x_f + U \hat x_c` (:math:`D`: 2×2 means, :math:`U`: bilinear
    upsampling). Patches keep their DC, so noise coarser than a patch is removed only at a coarser
    scale, where a patch spans twice as many pixels (Lebrun et al. 2015; Facciolo et al. 2017)."""
    fine = _shrink_window(x, pyramid[0], strength)
    H, W = x.shape[-2:]
    if len(pyramid) == 1 or min(H, W) < MIN_SCALE_SIDE:
        return fine
    coarse = _multiscale(_half(x), pyramid[1:], strength)
    return fine - _double(_half(fine), H, W) + _double(coarse, H, W)


def model_pyramid(models: Sequence[NoiseModel], scales: int = SCALES) -> List[List[NoiseModel]]:
    """The models of each scale of the multiscale denoiser (:meth:`~torch_ifd.noise.NoiseModel.downsampled`)."""
    pyramid = [list(models)]
    for _ in range(scales - 1):
        pyramid.append([m.downsampled() for m in pyramid[-1]])
    return pyramid


def _steered_window(x: torch.Tensor, models: Sequence[NoiseModel], strength: float, probe: torch.Tensor):
    """The ``pilot='ifd'`` route on one window, with each plane's average noise level."""
    B, C, h, w = x.shape
    planes = (to_opponent(x) if C == 3 else x).reshape(B * C, 1, h, w)
    sigma = torch.cat([m.std for m in models]).to(device=x.device, dtype=x.dtype) * strength
    den = steered_denoise(planes, sigma.clamp_min(1e-6), probe).reshape(B, C, h, w)
    return from_opponent(den) if C == 3 else den


# ------------------------------------------------------------------------------------------------
# windows and outputs
# ------------------------------------------------------------------------------------------------
def store_result(out: torch.Tensor, where, value: torch.Tensor, top: Optional[float]) -> None:
    """Write ``value`` (floating, [0, 1] scale) into ``out[where]``; integer outputs are clipped and
    rounded in float64 like :func:`torch_ifd.io.write_image`."""
    if top is None:
        out[where] = value
    else:
        out[where] = value.to(torch.float64).clamp_(0.0, 1.0).mul_(top).round_().to(out.dtype)


def _tiles(n: int, tile: int, halo: int):
    """(start, stop) of the core of each tile and of its haloed read window along one axis."""
    return [(a, min(a + tile, n), max(0, a - halo), min(n, a + tile + halo)) for a in range(0, n, tile)]


def _denoise_windows(image, out, models, options: dict):
    """Denoise ``image`` into ``out`` tile by tile: each haloed window is converted (integer samples
    to ``[0, 1]``), denoised, and its core stored. Only one window is ever in floating point."""
    B, C, H, W = image.shape
    top, tile_size, pilot = options["top"], options["tile_size"], options["pilot"]
    dtype = torch.float32 if top is not None else image.dtype
    # tiles share the patch grids of every scale
    align = 3 if pilot == "ifd" else 2 ** (SCALES - 1) * math.lcm(THRESHOLD_STEP, WIENER_STEP)
    halo = STEERED_HALO if pilot == "ifd" else TILE_HALO
    if tile_size is None or (H <= tile_size and W <= tile_size):
        rows, cols = [(0, H, 0, H)], [(0, W, 0, W)]
    else:
        tile_size = -(-tile_size // align) * align
        rows, cols = _tiles(H, tile_size, halo), _tiles(W, tile_size, halo)
    for r0, r1, rr0, rr1 in rows:
        for c0, c1, cc0, cc1 in cols:
            x = image[..., rr0:rr1, cc0:cc1]
            x = x if top is None else x.to(dtype) / top
            if pilot == "ifd":
                probe = rademacher_probe(options["seed"], C, (rr0, rr1), (cc0, cc1), dtype, x.device).repeat(B, 1, 1, 1)
                den = _steered_window(x, models, options["strength"], probe)
            else:
                den = _multiscale(x, options["pyramid"], options["strength"])
            den = den[..., r0 - rr0: r1 - rr0, c0 - cc0: c1 - cc0]
            store_result(out, (..., slice(r0, r1), slice(c0, c1)), den, options["out_top"])
    return out


def _check_out(out: Optional[torch.Tensor], image: torch.Tensor) -> Optional[float]:
    """Full-scale value of ``out`` (None: floating); errors name ``out``."""
    if not isinstance(out, torch.Tensor):
        raise TypeError(f"out must be a tensor, got {type(out).__name__}")
    if tuple(out.shape) != tuple(image.shape):
        raise ValueError(f"out must have the image's shape {tuple(image.shape)}, got {tuple(out.shape)}")
    if out.device != image.device:
        raise ValueError(f"out must be on the image's device {image.device}, got {out.device}")
    return integer_full_scale(out, "out")


def _check_image(image: torch.Tensor) -> Optional[float]:
    from ._checks import check_tensor

    check_tensor(image, "image")
    top = integer_full_scale(image, "image")
    if top is None:
        check_image(image, "image", finite=True)
    elif image.dim() != 4 or min(image.shape) < 1:
        raise ValueError(f"image must have shape (B, C, H, W) and not be empty, got shape {tuple(image.shape)}")
    return top


# ------------------------------------------------------------------------------------------------
# the same under torch.compile (docs/compile.rst)
# ------------------------------------------------------------------------------------------------
def _traced_models(work: torch.Tensor, sigma, noise: NoiseArg, factor: torch.Tensor):
    """Packed noise models (:func:`torch_ifd._denoise_ops.pack_models`) of the images ``work``
    (already in the denoiser's units, by ``factor`` ``(B,)``), as :func:`noise_models` makes them."""
    from ._denoise_ops import estimated_noise, pack_models, scaled_models

    B, C = work.shape[:2]
    if sigma is not None:  # a tensor's values are not checked: that would read them back
        s = (sigma if isinstance(sigma, torch.Tensor) else check_real(sigma, "sigma", minimum=0.0))
        s = torch.as_tensor(s, dtype=torch.float64, device=work.device).reshape(-1).expand(B) * factor
        return (work.new_zeros((B, 1), dtype=torch.float64), (s**2)[:, None, None].expand(B, C, 1),
                work.new_ones((B, C, BLOCK, BLOCK), dtype=torch.float64))
    if isinstance(noise, str):
        if noise not in NOISE_MODES:
            raise ValueError(f"noise must be one of {NOISE_MODES}, a NoiseModel or a sequence of them, got {noise!r}")
        return estimated_noise(work.detach(), white=noise == "white")  # estimated in the denoiser's units
    models = [noise] * B if isinstance(noise, NoiseModel) else noise
    if not isinstance(models, (list, tuple)) or len(models) != B or not all(isinstance(m, NoiseModel) for m in models):
        raise TypeError(f"noise must be one of {NOISE_MODES}, a NoiseModel or a sequence of {B} NoiseModels, "
                        f"got {type(noise).__name__}")
    if any(m.channels != C for m in models):
        raise ValueError(f"noise describes {models[0].channels} channel(s), but the image has {C}")
    intensity, variance, psd = pack_models(models, max(m.intensity.numel() for m in models))
    return (*scaled_models(intensity, variance, factor), psd)


def _traced_units(image: torch.Tensor, top: Optional[float]):
    """(the image in the denoiser's units and compute dtype, the two power-of-two factors ``(2, B)``)
    (:mod:`torch_ifd._units`; integer images: as they are, factors 1)."""
    from ._denoise_ops import unit_factors

    if top is not None:
        return image, torch.ones(2, image.shape[0], dtype=torch.float64, device=image.device)
    work = image if image.dtype in (torch.float32, torch.float64) else image.to(torch.float32)
    factors = unit_factors(work.detach())
    for f in factors:  # two exact multiplications, as times_power_of_two
        work = work * f.to(work.dtype).view(-1, 1, 1, 1)
    return work, factors


def _traced_denoise(image, sigma, strength: float, tile_size: Optional[int], seed: int, out: Optional[torch.Tensor],
                    noise: NoiseArg) -> torch.Tensor:
    """:func:`denoise` (``pilot='dct'``) while dynamo traces it: the units, the noise models and the
    models of the coarser scales come from the custom ops of :mod:`torch_ifd._denoise_ops` as
    tensors, the pass-through of a noiseless model is a ``where``; the rest is the eager code.
    Checks that read values or addresses (finiteness, a sigma tensor's values, whether a tiled
    ``out`` overlaps the image) are skipped."""
    from ._checks import check_writable_out
    from ._denoise_ops import traced_pyramid

    if out is not None:
        check_writable_out(out, "out")
        _check_out(out, image)
    top = _check_image(image)
    strength = check_real(strength, "strength", minimum=0.0, maximum=MAX_STRENGTH)
    if tile_size is not None:
        tile_size = check_int(tile_size, "tile_size", minimum=64)
    work, factors = _traced_units(image, top)
    intensity, variance, psd = _traced_models(work, sigma, noise, factors[0] * factors[1])
    # floating images are denoised into a buffer of the compute dtype and scaled back; integer ones into out
    into = out if top is not None and out is not None else None
    result = torch.empty_like(work if into is None else into, memory_format=torch.contiguous_format)
    result_top = None if top is None else integer_full_scale(result, "out")
    if strength > 0.0:
        options = dict(top=top, out_top=result_top, tile_size=tile_size, pilot="dct", seed=check_int(seed, "seed"),
                       strength=strength, pyramid=traced_pyramid(intensity, variance, psd, SCALES))
        _denoise_windows(work, result, options["pyramid"][0], options)
    keep = work  # what a noiseless model (or strength 0) returns: the input, in the result's scale
    if result_top != top:
        keep = torch.empty_like(result)
        store_result(keep, (...,), work.to(torch.float32) / top, result_top)
    noisy = (variance > 0).any() if strength > 0.0 else torch.zeros((), dtype=torch.bool, device=work.device)
    result = torch.where(noisy, result, keep)
    if top is not None:
        return result if into is None else into.copy_(result)
    for f in factors:
        result = result / f.to(result.dtype).view(-1, 1, 1, 1)
    if out is None:
        return result.to(image.dtype)
    out_top = integer_full_scale(out, "out")
    store_result(out, (...,), result, out_top)
    return out


def denoise(
    image: torch.Tensor,
    sigma: Optional[Union[float, torch.Tensor]] = None,
    strength: float = 1.0,
    tile_size: Optional[int] = DEFAULT_TILE,
    seed: int = 0,
    out: Optional[torch.Tensor] = None,
    *,
    noise: NoiseArg = "auto",
    pilot: str = "dct",
) -> torch.Tensor:
    r"""Remove noise from an image, white or camera-shaped (DCT hard thresholding, then Wiener).

    Parameters
    ----------
    image : Tensor
        ``(B, C, H, W)`` image: floating, values nominally in ``[0, 1]`` (``sigma`` and noise
        models are in the same units), or ``uint8``/``uint16`` samples, read as fractions of
        255/65535 (and processed in float32). ``C = 3`` is taken as RGB and denoised in an opponent
        colour space; any other channel count is denoised channel by channel. Views (e.g. the
        colour channels of an ``(H, W, 4)`` array, permuted) are read without a copy.
    sigma : float or Tensor, optional
        Standard deviation of white Gaussian noise (a float, or a ``(B,)`` tensor): the noise model
        is then white with this level, whatever ``noise`` says.
    strength : float
        Multiplier of the noise standard deviation the filters assume, in ``[0, 4]``: above 1
        smooths more, below 1 keeps more detail (and more noise); 0 returns the input unchanged.
    tile_size : int or None
        Process images larger than this in overlapping tiles to bound memory (None: never). The
        noise model is estimated on the whole image.
    seed : int
        Seed of the Rademacher probe of ``pilot='ifd'``'s risk estimate (:func:`rademacher_probe`).
    out : Tensor, optional
        Where to write the result: the image's shape, floating or ``uint8``/``uint16`` (rounded,
        clipped to the full scale), any strides. It may be the image itself only when the image
        is one tile (``tile_size`` None or at least its height and width). Default: a new tensor
        of the image's dtype.
    noise : {'auto', 'white'} or NoiseModel or sequence of NoiseModel
        ``'auto'``: a model estimated from each image (:func:`torch_ifd.noise.estimate_noise`; white
        noise comes out as a flat model); ``'white'``: one white level per image
        (:func:`torch_ifd.noise.estimate_noise_sigma`); a :class:`~torch_ifd.noise.NoiseModel` (e.g. a
        camera profile, or one estimated and saved) for every image, or one per image.
    pilot : {'dct', 'ifd'}
        First step: DCT hard thresholding (default), or the IFD-steered anisotropic smoothing with a
        SURE blend (:mod:`torch_ifd.steered`, which uses each channel's average noise level).

    Returns
    -------
    Tensor
        ``(B, C, H, W)``, ``out`` or a new tensor of the image's dtype and device. Floating results
        are not clipped.

    Notes
    -----
    See the module docstring for the steps. Cost per pixel and channel: the transforms of the
    patches of two stride-2 grids (three 64-point transforms per patch). Differentiable with
    respect to a floating ``image`` (the noise model and the thresholding pattern are treated as
    fixed). Tiles are converted to floating point one at a time, so beyond the input and the output
    the peak memory is one tile's working set, whatever the image size. ``torch.compile`` traces it
    into one graph (``fullgraph=True``; ``pilot='dct'``): the decisions taken from the pixel values
    (units, noise model) run as custom ops, with the same results (``docs/compile.rst``).

    Examples
    --------
    >>> noisy = (torch.rand(1, 3, 64, 64) * 0.1 + 0.45)
    >>> denoise(noisy, sigma=0.03).shape
    torch.Size([1, 3, 64, 64])
    >>> denoise((noisy * 255).round().to(torch.uint8), sigma=0.03).dtype
    torch.uint8
    """
    from ._backends import is_compiling
    from ._checks import shares_memory
    from ._units import unit_denoise_call

    if is_compiling() and pilot == "dct":  # torch.compile: the data-dependent steps as custom ops
        return _traced_denoise(image, sigma, strength, tile_size, seed, out, noise)
    if is_compiling():  # the steered pilot reads values back and draws its probe with numpy: run it eagerly
        return _steered_denoise_eagerly(image, sigma, strength, tile_size, seed, out, noise=noise, pilot=pilot)
    unit = unit_denoise_call(image, sigma, noise, out)  # other units or dtypes: denoised in [0, 1]-like float32/64
    if unit is not None:
        if out is not None:
            _check_out(out, image)
        return unit.finish(denoise(unit.image, unit.sigma, strength, tile_size, seed, noise=unit.noise, pilot=pilot))
    top = _check_image(image)
    strength = check_real(strength, "strength", minimum=0.0, maximum=MAX_STRENGTH)
    if tile_size is not None:
        tile_size = check_int(tile_size, "tile_size", minimum=64)
    seed = check_int(seed, "seed")
    if pilot not in PILOTS:
        raise ValueError(f"pilot must be one of {PILOTS}, got {pilot!r}")
    out_top = top if out is None else _check_out(out, image)
    if out is not None and tile_size is not None and max(image.shape[-2:]) > tile_size and shares_memory(out, image):
        raise ValueError(f"out shares memory with image, which is denoised in overlapping tiles of {tile_size} px "
                         f"(a tile would read pixels its neighbour has already written): pass a separate out, "
                         f"or tile_size=None")
    models = noise_models(image, sigma, noise)
    if sigma is None and noise == "auto":
        for b, m in enumerate(models):
            if m.method == "white" and m.note:  # the estimate fell back (torch_ifd.noise.estimate_noise)
                warnings.warn(NoiseNotice(m.note if len(models) == 1 else f"image {b}: {m.note}"), stacklevel=2)
    if out is None:
        out = torch.empty_like(image, memory_format=torch.contiguous_format)
    if strength == 0.0 or not any(bool((m.variance > 0).any()) for m in models):
        if out_top == top:
            out.copy_(image)
        else:
            store_result(out, (...,), image if top is None else image.to(torch.float32) / top, out_top)
        return out
    options = dict(top=top, out_top=out_top, tile_size=tile_size, pilot=pilot, seed=seed, strength=strength,
                   pyramid=model_pyramid(models) if pilot == "dct" else None)
    return _denoise_windows(image, out, models, options)


@torch.compiler.disable(reason="denoise(pilot='ifd') does not compile (docs/compile.rst)")
def _steered_denoise_eagerly(*args, **kwargs) -> torch.Tensor:
    """:func:`denoise` with ``pilot='ifd'`` under ``torch.compile``: run eagerly (a graph break)."""
    return denoise(*args, **kwargs)


class Denoiser(nn.Module):
    r"""Module form of :func:`denoise` (arguments stored).

    Parameters
    ----------
    sigma, strength, tile_size, seed, noise, pilot
        As in :func:`denoise`.

    Examples
    --------
    >>> Denoiser(sigma=0.05)(torch.rand(2, 1, 48, 48)).shape
    torch.Size([2, 1, 48, 48])
    """

    def __init__(self, sigma: Optional[float] = None, strength: float = 1.0, tile_size: Optional[int] = DEFAULT_TILE,
                 seed: int = 0, *, noise: NoiseArg = "auto", pilot: str = "dct") -> None:
        super().__init__()
        if sigma is not None:
            check_real(sigma, "sigma", minimum=0.0)
        if pilot not in PILOTS:
            raise ValueError(f"pilot must be one of {PILOTS}, got {pilot!r}")
        if isinstance(noise, str) and noise not in NOISE_MODES:
            raise ValueError(f"noise must be one of {NOISE_MODES}, a NoiseModel or a sequence of them, got {noise!r}")
        self.sigma = sigma
        self.strength = check_real(strength, "strength", minimum=0.0, maximum=MAX_STRENGTH)
        self.tile_size = tile_size
        self.seed = check_int(seed, "seed")
        self.noise = noise
        self.pilot = pilot

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Denoise ``image`` ``(B, C, H, W)``."""
        return denoise(image, sigma=self.sigma, strength=self.strength, tile_size=self.tile_size, seed=self.seed,
                       noise=self.noise, pilot=self.pilot)

    def extra_repr(self) -> str:
        noise = self.noise if isinstance(self.noise, str) else "NoiseModel"
        return f"sigma={self.sigma}, strength={self.strength}, tile_size={self.tile_size}, noise={noise}, pilot={self.pilot}"

