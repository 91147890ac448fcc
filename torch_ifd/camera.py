r"""A simulated camera pipeline: the noise a photo has when it comes out of a camera or phone.

:func:`simulate_camera` takes a clean sRGB photograph and returns a pair, both through the same
pipeline: the *reference* (the pipeline without noise) and the *noisy* photo. The pipeline is

1. sRGB → linear (the IEC 61966-2-1 curve), taken as the raw sensor values;
2. an RGGB Bayer mosaic (one colour sample per pixel);
3. raw Poisson–Gaussian noise of variance :math:`a x + b` on each sample
   (:math:`y = a\,\mathcal P(x / a) + \sqrt b\,\mathcal N(0, 1)`; Foi et al. 2008),
   at one of the ISO-like presets of :data:`ISO_PRESETS` or a given ``(a, b)``;
4. demosaicking (Malvar, He, Cutler 2004, or bilinear; ``colour-demosaicing``), on the mosaic
   mirror-padded by :data:`MOSAIC_PAD` pixels so that the borders keep their colour phase;
5. clipping to ``[0, 1]``, the sRGB curve, rounding to 8 bits;
6. JPEG at the given quality with 4:2:0 chroma subsampling (Pillow), or none.

The noise that comes out is no longer white: it depends on brightness (Poisson, then the gamma
curve), demosaicking correlates it in space and across colours (chroma noisier than luma,
blotchy), and JPEG removes much of its high frequencies. ``noise='white'`` is the control case:
plain white Gaussian noise of standard deviation :data:`WHITE_SIGMA` (or a given one) added to the
sRGB image, then the same clipping, 8 bits and JPEG (the reference skips only the noise).

:func:`residual_noise_stats` measures the true noise of such a pair per opponent channel (luma and
two chroma axes of :func:`torch_ifd.colour.to_opponent`), for checking a noise estimate
(:func:`torch_ifd.noise.estimate_noise`).

The camera has no white balance, tone curve or sharpening: the raw values are the linear sRGB
values themselves. ``colour-demosaicing`` is an optional dependency (``pip install
torch-ifd[camera]``); it is imported on the first call.

References
----------
A. Foi, M. Trimeche, V. Katkovnik, K. Egiazarian, "Practical Poissonian-Gaussian noise modeling
and fitting for single-image raw-data", IEEE TIP 17(10), 2008.
H. S. Malvar, L. He, R. Cutler, "High-quality linear interpolation for demosaicing of
Bayer-patterned color images", ICASSP 2004.
IEC 61966-2-1:1999, "Multimedia systems and equipment - Colour measurement and management -
Default RGB colour space - sRGB".
"""
from __future__ import annotations

import io
import warnings
from numbers import Real
from typing import Dict, Optional, Tuple, Union

import numpy as np
import torch

from ._checks import check_int

__all__ = [
    "ISO_PRESETS",
    "WHITE_SIGMA",
    "MOSAIC_PAD",
    "simulate_camera",
    "residual_noise_stats",
    "srgb_to_linear",
    "linear_to_srgb",
    "mosaic_rggb",
    "demosaic_rggb",
    "poisson_gaussian_noise",
    "jpeg_roundtrip",
]

#: raw noise ``(a, b)`` of the ISO-like presets: variance ``a * x + b`` for a linear raw value ``x`` in
#: ``[0, 1]`` (``a``: the inverse of the photo-electrons at full scale; ``b``: read noise, squared)
ISO_PRESETS: Dict[str, Tuple[float, float]] = {
    "low": (2.0e-3, 8.0e-6),
    "mid": (6.0e-3, 2.4e-5),
    "high": (1.8e-2, 7.2e-5),
}
#: standard deviation of the sRGB-domain noise of the white control for each preset name
WHITE_SIGMA: Dict[str, float] = {"low": 0.025, "mid": 0.04, "high": 0.07}
#: mirror padding of the mosaic before demosaicking (even, and beyond Malvar's 5x5 support)
MOSAIC_PAD = 4
_DEMOSAIC = ("malvar", "bilinear")
_NOISE = ("camera", "white")


# ---------------------------------------------------------------------------------------- curves
def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    r"""The sRGB decoding curve (IEC 61966-2-1) on values in ``[0, 1]``.

    .. math:: L = \begin{cases} V / 12.92 & V \le 0.04045 \\ ((V + 0.055) / 1.055)^{2.4} & \text{else} \end{cases}
    """
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((np.maximum(x, 0.04045) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """The sRGB encoding curve, the inverse of :func:`srgb_to_linear`, on values in ``[0, 1]``."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055)


# ---------------------------------------------------------------------------------------- sensor
def mosaic_rggb(linear: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` → ``(H, W)`` RGGB Bayer mosaic: R at (even, even), G at (even, odd) and
    (odd, even), B at (odd, odd)."""
    cfa = linear[..., 1].copy()
    cfa[0::2, 0::2] = linear[0::2, 0::2, 0]
    cfa[1::2, 1::2] = linear[1::2, 1::2, 2]
    return cfa


def poisson_gaussian_noise(cfa: np.ndarray, a: float, b: float, rng: np.random.Generator) -> np.ndarray:
    r"""Raw samples with Poisson–Gaussian noise: :math:`a\,\mathcal P(x / a) + \sqrt b\,\mathcal N(0, 1)`.

    Mean :math:`x` and variance :math:`a x + b` for every sample :math:`x \ge 0` of ``cfa``;
    ``a = 0`` is pure Gaussian noise, ``a = b = 0`` leaves ``cfa`` unchanged (a copy).
    """
    out = np.array(cfa, dtype=np.float64)
    if a > 0:
        out = a * rng.poisson(np.maximum(out, 0.0) / a).astype(np.float64)
    if b > 0:
        out = out + np.sqrt(b) * rng.standard_normal(out.shape)
    return out


def demosaic_rggb(cfa: np.ndarray, method: str = "malvar") -> np.ndarray:
    """``(H, W)`` RGGB mosaic → ``(H, W, 3)`` RGB by ``colour-demosaicing`` (Malvar 2004 or bilinear).

    The mosaic is mirror-padded by :data:`MOSAIC_PAD` pixels first, without repeating the edge
    (``numpy.pad(mode='reflect')``: sample ``-k`` is sample ``k``, of the same colour), so the
    demosaicker's own border rule, which repeats the edge and swaps the colour phase, is never
    reached.
    """
    method = _check_choice(method, "demosaic", _DEMOSAIC)
    with warnings.catch_warnings():  # colour-demosaicing 0.2 imports scipy.ndimage.filters (deprecated)
        warnings.simplefilter("ignore", DeprecationWarning)
        from colour_demosaicing import demosaicing_CFA_Bayer_bilinear, demosaicing_CFA_Bayer_Malvar2004

    fn = demosaicing_CFA_Bayer_Malvar2004 if method == "malvar" else demosaicing_CFA_Bayer_bilinear
    padded = np.pad(cfa, MOSAIC_PAD, mode="reflect")
    rgb = fn(padded, pattern="RGGB")
    return np.asarray(rgb, dtype=np.float64)[MOSAIC_PAD:-MOSAIC_PAD, MOSAIC_PAD:-MOSAIC_PAD]


# ---------------------------------------------------------------------------------------- output
def quantise8(srgb: np.ndarray) -> np.ndarray:
    """Clip to ``[0, 1]`` and round to 8-bit samples (``uint8``)."""
    return np.round(np.clip(srgb, 0.0, 1.0) * 255.0).astype(np.uint8)


def jpeg_roundtrip(image: np.ndarray, quality: int) -> np.ndarray:
    """Encode an ``(H, W, 3)`` ``uint8`` image as JPEG (Pillow, 4:2:0 chroma subsampling) and decode it."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=quality, subsampling=2)
    buffer.seek(0)
    with Image.open(buffer) as decoded:
        return np.asarray(decoded.convert("RGB"), dtype=np.uint8)


# ---------------------------------------------------------------------------------------- pipeline
def simulate_camera(
    clean_srgb,
    iso: Union[str, Tuple[float, float], float] = "mid",
    demosaic: str = "malvar",
    jpeg_quality: Optional[int] = 92,
    noise: str = "camera",
    seed: int = 0,
) -> Tuple[torch.Tensor, torch.Tensor]:
    r"""A clean sRGB photo as a camera would deliver it: the noiseless reference and the noisy photo.

    Parameters
    ----------
    clean_srgb : ndarray or Tensor
        The clean photo, sRGB-encoded: a numpy ``(H, W, 3)`` array, ``uint8`` or floating in
        ``[0, 1]``, or a floating tensor ``(3, H, W)`` or ``(1, 3, H, W)`` in ``[0, 1]``;
        ``H, W >= 2``.
    iso : {'low', 'mid', 'high'} or (float, float) or float
        For ``noise='camera'``: a preset of :data:`ISO_PRESETS` or the raw noise ``(a, b)`` itself,
        ``a, b >= 0`` (variance ``a x + b`` at linear raw value ``x`` in ``[0, 1]``). For
        ``noise='white'``: a preset (its :data:`WHITE_SIGMA`) or the standard deviation itself.
    demosaic : {'malvar', 'bilinear'}
        Demosaicking of the RGGB mosaic (``noise='camera'`` only): Malvar–He–Cutler 2004 or bilinear.
    jpeg_quality : int or None
        JPEG quality in ``[1, 100]`` (4:2:0 chroma subsampling), or ``None`` for no JPEG (8-bit PNG).
    noise : {'camera', 'white'}
        ``'camera'``: raw Poisson–Gaussian noise before demosaicking (the module's pipeline);
        ``'white'``: white Gaussian noise added to the sRGB image (the control case).
    seed : int
        Seed of the noise (``numpy.random.default_rng``).

    Returns
    -------
    reference : Tensor
        ``(1, 3, H, W)`` float32 in ``[0, 1]``: the same pipeline without noise.
    noisy : Tensor
        ``(1, 3, H, W)`` float32 in ``[0, 1]``: the photo with the camera's noise.
        Both hold 8-bit values (multiples of 1/255): ``(x * 255).round().to(torch.uint8)`` is exact.

    Notes
    -----
    The noise of ``noisy - reference`` is that of the whole pipeline (Poisson–Gaussian noise after
    demosaicking, the gamma curve, clipping, rounding and JPEG), which is what a denoiser sees and
    what :func:`residual_noise_stats` measures.

    Examples
    --------
    >>> import numpy as np
    >>> clean = np.full((16, 16, 3), 0.5)
    >>> reference, noisy = simulate_camera(clean, iso="high", jpeg_quality=None, seed=1)
    >>> reference.shape, noisy.shape
    (torch.Size([1, 3, 16, 16]), torch.Size([1, 3, 16, 16]))
    >>> round(float(reference.mean()) * 255)  # a flat grey stays that grey
    128
    """
    image = _as_srgb_array(clean_srgb)
    noise = _check_choice(noise, "noise", _NOISE)
    demosaic = _check_choice(demosaic, "demosaic", _DEMOSAIC)
    if jpeg_quality is not None:
        jpeg_quality = check_int(jpeg_quality, "jpeg_quality", minimum=1, maximum=100)
    seed = check_int(seed, "seed", minimum=0)
    rng = np.random.default_rng(seed)

    def finish(srgb):
        out = quantise8(srgb)
        if jpeg_quality is not None:
            out = jpeg_roundtrip(out, jpeg_quality)
        return torch.from_numpy(out.transpose(2, 0, 1).astype(np.float32) / 255.0)[None]

    if noise == "white":
        sigma = _white_sigma(iso)
        return finish(image), finish(image + sigma * rng.standard_normal(image.shape))
    a, b = _camera_noise(iso)
    cfa = mosaic_rggb(srgb_to_linear(image))

    def develop(raw):
        return linear_to_srgb(np.clip(demosaic_rggb(raw, demosaic), 0.0, 1.0))

    return finish(develop(cfa)), finish(develop(poisson_gaussian_noise(cfa, a, b, rng)))


def residual_noise_stats(noisy, reference) -> torch.Tensor:
    r"""True noise standard deviation of a simulated pair, per opponent channel.

    Parameters
    ----------
    noisy, reference : Tensor or ndarray
        The pair of :func:`simulate_camera`: tensors ``(1, 3, H, W)`` or ``(3, H, W)``, or numpy
        ``(H, W, 3)`` arrays (``uint8`` read as fractions of 255), of the same shape.

    Returns
    -------
    Tensor
        ``(3,)`` float64: the standard deviation of ``noisy - reference`` in luma, red–blue and
        green–magenta (:func:`torch_ifd.colour.to_opponent`), each about its own mean, in the
        images' ``[0, 1]`` units; comparable with :attr:`torch_ifd.noise.NoiseModel.std`.

    Examples
    --------
    >>> g = torch.Generator().manual_seed(0)
    >>> ref = torch.full((1, 3, 64, 64), 0.5, dtype=torch.float64)
    >>> [round(s, 2) for s in residual_noise_stats(ref + 0.1 * torch.randn(ref.shape, generator=g), ref).tolist()]
    [0.1, 0.1, 0.1]
    """
    from .colour import to_opponent

    x = _as_rgb_tensor(noisy, "noisy")
    r = _as_rgb_tensor(reference, "reference")
    if x.shape != r.shape:
        raise ValueError(f"noisy and reference must have the same shape, got {tuple(x.shape)} and {tuple(r.shape)}")
    residual = to_opponent(x - r)[0].flatten(1)  # (3, H*W)
    return residual.std(dim=1, correction=0)


# ---------------------------------------------------------------------------------------- checks
def _describe(value) -> str:
    if hasattr(value, "shape") and hasattr(value, "dtype"):
        return f"{type(value).__name__} of shape {tuple(value.shape)}, dtype {value.dtype}"
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 60 else text[:57] + '...'}"


def _check_choice(value, name: str, choices) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(repr(c) for c in choices)}, got {_describe(value)}")
    return value


def _camera_noise(iso) -> Tuple[float, float]:
    if isinstance(iso, str):
        if iso not in ISO_PRESETS:
            raise ValueError(f"iso must be one of {', '.join(map(repr, ISO_PRESETS))} or a pair (a, b), got {iso!r}")
        return ISO_PRESETS[iso]
    if isinstance(iso, (tuple, list)) and len(iso) == 2 and all(
            isinstance(v, Real) and not isinstance(v, bool) for v in iso):
        a, b = float(iso[0]), float(iso[1])
        if np.isfinite(a) and np.isfinite(b) and a >= 0 and b >= 0:
            return a, b
    raise ValueError(f"iso must be one of {', '.join(map(repr, ISO_PRESETS))} or a pair (a, b) of finite numbers "
                     f">= 0 (raw variance a * x + b) for noise='camera', got {_describe(iso)}")


def _white_sigma(iso) -> float:
    if isinstance(iso, str) and iso in WHITE_SIGMA:
        return WHITE_SIGMA[iso]
    if isinstance(iso, Real) and not isinstance(iso, bool) and np.isfinite(iso) and iso >= 0:
        return float(iso)
    raise ValueError(f"iso must be one of {', '.join(map(repr, WHITE_SIGMA))} or a standard deviation >= 0 for "
                     f"noise='white', got {_describe(iso)}")


def _as_srgb_array(image) -> np.ndarray:
    """The clean photo as a float64 ``(H, W, 3)`` numpy array in ``[0, 1]``."""
    if isinstance(image, torch.Tensor):
        if not image.is_floating_point():
            raise TypeError(f"clean_srgb as a tensor must be floating in [0, 1], got dtype {image.dtype}")
        t = image[0] if image.dim() == 4 and image.shape[0] == 1 else image
        if t.dim() != 3 or t.shape[0] != 3:
            raise ValueError(f"clean_srgb as a tensor must have shape (3, H, W) or (1, 3, H, W), got {tuple(image.shape)}")
        arr = t.detach().cpu().double().numpy().transpose(1, 2, 0)
    elif isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"clean_srgb as an array must have shape (H, W, 3), got {image.shape}")
        if image.dtype == np.uint8:
            arr = image.astype(np.float64) / 255.0
        elif np.issubdtype(image.dtype, np.floating):
            arr = image.astype(np.float64)
        else:
            raise TypeError(f"clean_srgb as an array must be uint8 or floating in [0, 1], got dtype {image.dtype}")
    else:
        raise TypeError(f"clean_srgb must be a numpy array (H, W, 3) or a tensor (3, H, W), got {_describe(image)}")
    if min(arr.shape[:2]) < 2:
        raise ValueError(f"clean_srgb must be at least 2x2 pixels (one RGGB cell), got {arr.shape[1]}x{arr.shape[0]}")
    if not np.isfinite(arr).all():
        raise ValueError(f"clean_srgb must hold finite values in [0, 1], but {int((~np.isfinite(arr)).sum())} "
                         f"of its {arr.size} values are NaN or Inf")
    if arr.min() < 0 or arr.max() > 1:
        raise ValueError(f"clean_srgb must hold values in [0, 1], got range [{arr.min():.4g}, {arr.max():.4g}]")
    return np.ascontiguousarray(arr)


def _as_rgb_tensor(image, name: str) -> torch.Tensor:
    """A ``(1, 3, H, W)`` float64 tensor of an image given as a tensor or a numpy ``(H, W, 3)`` array."""
    if isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"{name} as an array must have shape (H, W, 3), got {image.shape}")
        scale = 255.0 if image.dtype == np.uint8 else 1.0
        return torch.from_numpy(image.astype(np.float64) / scale).permute(2, 0, 1)[None]
    if isinstance(image, torch.Tensor):
        t = image[None] if image.dim() == 3 else image
        if t.dim() != 4 or t.shape[:2] != (1, 3):
            raise ValueError(f"{name} must have shape (1, 3, H, W) or (3, H, W), got {tuple(image.shape)}")
        return t.double() / (255.0 if t.dtype == torch.uint8 else 1.0)
    raise TypeError(f"{name} must be a tensor or a numpy array, got {_describe(image)}")
