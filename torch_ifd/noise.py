r"""Noise models estimated from one image: variance by intensity and by spatial frequency, per channel.

Camera noise is not white. It starts as Poisson–Gaussian noise on the raw sensor (variance
:math:`a x + b`), demosaicking correlates it in space and across colours, the sRGB curve reshapes
its level against brightness, and JPEG removes much of its high frequencies (4:2:0 subsampling
leaves chroma noise in blotches). A :class:`NoiseModel` describes such noise, for each channel of
the space the denoiser works in (for RGB the orthonormal opponent space of
:func:`torch_ifd.colour.opponent_matrix`: luma and two chroma axes), as

.. math:: \operatorname{Var}[c_k] = \ell_c(\mu)\, \mathrm{psd}_c[k],

the variance of DCT coefficient :math:`k` of an ``8 × 8`` patch of channel :math:`c` whose mean
intensity is :math:`\mu`: a *noise level function* :math:`\ell_c(\mu)` (the pixel variance, on
intensity bins, linearly interpolated) times a *relative spectrum* :math:`\mathrm{psd}_c` (the noise
power spectrum in the DCT basis, mean 1). White Gaussian noise is the special case of a constant
level and a flat spectrum.

:func:`estimate_noise` measures the model on the low-texture blocks of the image itself (after
Ponomarenko et al. 2007 and Colom et al. 2015): 8×8 DCT blocks are binned by mean intensity
(equal-count bins), and in every bin the blocks least textured in luma are taken (a fraction of the
bin, by their low-frequency luma energy); the mean square of each
coefficient over those blocks is the estimate. Taking the blocks whose own low frequencies are
weakest biases those frequencies' estimates low; in luma they are replaced by the next ones (camera
noise is flat at low frequencies: demosaicking and compression remove its high ones), in chroma (not
used to choose the blocks) they are kept. Luma noise much stronger at its lowest frequencies than at
``i + j = 4, 5`` (noise blurred after it was added) is therefore read low.
Images too small to hold enough blocks fall back to
the white estimate of :func:`estimate_noise_sigma` (with a note in :attr:`NoiseModel.note`).

References
----------
N. Ponomarenko, V. Lukin, M. Zriakhov, A. Kaarna, J. Astola, "An automatic approach to lossy
compression of AVIRIS images", IGARSS 2007 (DCT blocks, low-frequency block selection).
M. Colom, M. Lebrun, A. Buades, J.-M. Morel, "Nonparametric multiscale blind estimation of
intensity-frequency-dependent noise", IEEE TIP 24(10), 2015. X. Liu, M. Tanaka, M. Okutomi,
"Single-image noise level estimation for blind denoising", IEEE TIP 22(12), 2013. A. Foi, M. Trimeche,
V. Katkovnik, K. Egiazarian, "Practical Poissonian-Gaussian noise modeling and fitting for
single-image raw-data", IEEE TIP 17(10), 2008. D. L. Donoho, I. M. Johnstone, "Ideal spatial
adaptation by wavelet shrinkage", Biometrika 81(3), 1994.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Tuple, Union

import torch

from ._checks import check_image, check_int, check_real
from ._noise_blocks import (BLOCK, EXTRAPOLATED_RING, MAX_BLOCKS, MIN_SELECTED, TEXTURE_COEFFICIENTS,  # noqa: F401
                            box_downsampled_spectrum, collect_blocks, select_blocks, separable_fit,
                            spectrum_autocovariance)

__all__ = [
    "NoiseModel",
    "NoiseProfileError",
    "estimate_noise",
    "estimate_noise_sigma",
    "haar_diagonal",
    "channel_noise_sigma",
    "two_scale_sigma",
    "conservative_sigma",
    "spectrum_autocovariance",
    "integer_full_scale",
    "BLOCK",
]

#: file format version of :meth:`NoiseModel.save`
PROFILE_VERSION = 1
#: intensity bins of an estimate
DEFAULT_BINS = 8
#: fraction of each bin's blocks taken as low-texture
DEFAULT_FRACTION = 0.05
#: fewer blocks than this (four interleaved grids: about 128 x 128 px) and the estimate falls back to white
#: noise (docs/denoise.rst: on 64-1024 blocks the model mistook texture for noise on small photos)
MIN_MODEL_BLOCKS = 1024
#: the fallback removes from the Haar level what persists at twice the scale (texture does, white noise
#: halves) on images at least this wide; the result stays within [FALLBACK_FLOOR, 1] x the Haar level
#: (docs/noise.rst, "Small images"; benchmarks/bench_small_images.py). Narrower images (under two 8x8
#: patches a side) are left unchanged by the fallback: their level cannot be told from texture
FALLBACK_TWO_SCALE_MIN = 16
FALLBACK_FLOOR = 0.5
#: the fallback's level floor, a fraction of the image's scale (the larger of its robust scale, the 99th
#: percentile of ``|x|``, and 255 times the step of the grid its samples lie on, so that the fallback is
#: scale-equivariant; about 8-bit rounding plus what texture leaves in the two-scale level of a clean
#: 8-bit crop): an image whose least level (over channels and quadrants) is
#: under it is left unchanged, and the level is reduced by it in quadrature (tuned on the tuning photos
#: of benchmarks/bench_small_images.py)
FALLBACK_NOISE_FLOOR = 1.2 / 255
_SPACES = ("opponent", "channels")


class NoiseNotice(UserWarning):
    """A noise model that is not what was asked for: an image too small to estimate a model from,
    which gets the white estimate instead (the reason is the model's ``note``)."""


class NoiseProfileError(ValueError):
    """A noise profile file that cannot be used (missing, malformed, wrong channels, negative variances)."""


# ------------------------------------------------------------------------------------------------
# white noise: the Haar MAD estimate
# ------------------------------------------------------------------------------------------------
def haar_diagonal(x: torch.Tensor) -> torch.Tensor:
    """Finest diagonal (HH) orthonormal Haar coefficients of ``(..., 2h, 2w)``: ``(..., h, w)``."""
    return 0.5 * (x[..., 0::2, 0::2] - x[..., 0::2, 1::2] - x[..., 1::2, 0::2] + x[..., 1::2, 1::2])


def estimate_noise_sigma(image: torch.Tensor) -> torch.Tensor:
    r"""Robust estimate of the standard deviation of additive white Gaussian noise.

    Donoho's median absolute deviation of the finest diagonal (HH) Haar wavelet coefficients,
    :math:`\hat\sigma = \operatorname{median}|HH| / 0.6745`, per channel, averaged over channels.
    It reads correlated (demosaicked, compressed) noise low: use :func:`estimate_noise` for photos.

    Parameters
    ----------
    image : Tensor
        ``(B, C, H, W)`` floating image with ``H, W >= 2``.

    Returns
    -------
    Tensor
        ``(B,)`` noise sigma in the image's units.

    References
    ----------
    D. L. Donoho, I. M. Johnstone, "Ideal spatial adaptation by wavelet shrinkage", Biometrika 81(3), 1994.
    """
    return channel_noise_sigma(image).mean(dim=1)


def channel_noise_sigma(image: torch.Tensor) -> torch.Tensor:
    """``(B, C)`` Haar MAD noise sigma of each channel of a ``(B, C, H, W)`` image (see :func:`estimate_noise_sigma`)."""
    check_image(image, "image")
    H, W = image.shape[-2:]
    if H < 2 or W < 2:
        raise ValueError(f"image must be at least 2x2 to estimate its noise, got {H}x{W}")
    hh = haar_diagonal(image[..., : H // 2 * 2, : W // 2 * 2])
    return hh.abs().flatten(2).median(dim=-1).values / 0.6745


# ------------------------------------------------------------------------------------------------
# the model
# ------------------------------------------------------------------------------------------------
def _channel_names(channels: int, space: str) -> Tuple[str, ...]:
    if space == "opponent":
        return ("luma", "red-blue", "green-magenta")
    return tuple(f"channel {c}" for c in range(channels))


@dataclass(frozen=True)
class NoiseModel:
    r"""Noise variance of each channel as a function of intensity and of DCT frequency.

    Parameters
    ----------
    intensity : Tensor
        ``(K,)`` increasing intensities (mean of the image's channels, in the image's units) at which
        the level is given; between them it is interpolated linearly, beyond them held constant.
    variance : Tensor
        ``(C, K)`` pixel noise variance of each channel at those intensities (``>= 0``).
    psd : Tensor
        ``(C, 8, 8)`` relative noise variance of each orthonormal 8×8 DCT coefficient (``>= 0``,
        mean 1 per channel; all ones for white noise).
    space : {'opponent', 'channels'}
        What the channels are: for ``'opponent'`` (``C = 3``) luma and two chroma axes of an RGB
        image (:func:`torch_ifd.colour.opponent_matrix`); for ``'channels'`` the image's own.
    method : str
        How the model was made (``'estimated'``, ``'white'``, ``'poisson-gaussian'``, ``'profile'``).
    note : str
        Why an estimate fell back to a simpler model, or ``''``.
    blocks : int
        Blocks an estimate was measured on (0 for given models).

    Examples
    --------
    >>> m = NoiseModel.white(0.05, channels=3)
    >>> [round(s, 3) for s in m.std.tolist()]
    [0.05, 0.05, 0.05]
    >>> m.level_map(torch.full((1, 1, 4, 4), 0.5)).shape
    torch.Size([1, 3, 4, 4])
    """

    intensity: torch.Tensor
    variance: torch.Tensor
    psd: torch.Tensor
    space: str = "channels"
    method: str = "estimated"
    note: str = ""
    blocks: int = 0

    def __post_init__(self) -> None:
        _validate(self.intensity, self.variance, self.psd, self.space, "NoiseModel")

    # ---- constructors -------------------------------------------------------------------------
    @classmethod
    def white(cls, sigma: Union[float, Sequence[float]], channels: int = 1, note: str = "") -> "NoiseModel":
        """White Gaussian noise of standard deviation ``sigma`` (one value, or one per channel).

        For ``channels = 3`` the model is in the opponent space, where white RGB noise of one level
        stays white with the same level."""
        channels = check_int(channels, "channels", minimum=1)
        sig = torch.as_tensor(sigma, dtype=torch.float64).reshape(-1)
        if sig.numel() not in (1, channels) or not bool(torch.isfinite(sig).all()) or bool((sig < 0).any()):
            raise ValueError(f"sigma must be one finite value >= 0 or {channels} of them, got {sig.tolist()}")
        var = (sig.expand(channels) ** 2)[:, None].clone()
        space = "opponent" if channels == 3 else "channels"
        return cls(torch.zeros(1, dtype=torch.float64), var, torch.ones(channels, BLOCK, BLOCK, dtype=torch.float64),
                   space=space, method="white", note=note)

    @classmethod
    def poisson_gaussian(cls, a: Union[float, Sequence[float]], b: Union[float, Sequence[float]], channels: int = 3,
                         peak: float = 1.0, bins: int = 32) -> "NoiseModel":
        r"""A camera profile: independent noise of variance :math:`a_c x + b_c` in each image channel.

        ``a`` and ``b`` are one value or one per channel (R, G, B for ``channels = 3``); ``x`` is the
        intensity, in ``[0, peak]``. The variance is clipped at 0 (Foi et al. 2008). For RGB the
        opponent variances are :math:`\sum_c M_{jc}^2 (a_c x + b_c)`; the spectrum is flat (noise
        straight off a sensor, before demosaicking)."""
        from .colour import opponent_matrix

        channels = check_int(channels, "channels", minimum=1)
        peak = check_real(peak, "peak", minimum=0.0, strict_minimum=True)
        coeff = []
        for name, v in (("a", a), ("b", b)):
            t = torch.as_tensor(v, dtype=torch.float64).reshape(-1)
            if t.numel() not in (1, channels) or not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} must be one finite value or {channels} of them, got {t.tolist()}")
            coeff.append(t.expand(channels))
        x = torch.linspace(0.0, peak, check_int(bins, "bins", minimum=2), dtype=torch.float64)
        var = (coeff[0][:, None] * x[None] + coeff[1][:, None]).clamp_min(0.0)  # (C, K)
        space = "channels"
        if channels == 3:
            var, space = (opponent_matrix() ** 2) @ var, "opponent"
        return cls(x, var, torch.ones(channels, BLOCK, BLOCK, dtype=torch.float64), space=space,
                   method="poisson-gaussian")

    # ---- what it says -------------------------------------------------------------------------
    @property
    def channels(self) -> int:
        return int(self.variance.shape[0])

    @property
    def std(self) -> torch.Tensor:
        """``(C,)`` standard deviation of each channel averaged over the intensity bins (float64).

        An estimate's bins hold equal numbers of blocks, so this is the image-wide noise level."""
        return self.variance.mean(dim=1).sqrt()

    def level_map(self, intensity: torch.Tensor) -> torch.Tensor:
        r"""``(B, C, H, W)`` pixel noise variance at the intensities of a ``(B, 1, H, W)`` map.

        Linear interpolation of :attr:`variance` in :attr:`intensity`, constant beyond the ends.
        """
        x = self.intensity.to(device=intensity.device, dtype=intensity.dtype)
        var = self.variance.to(device=intensity.device, dtype=intensity.dtype)
        if x.numel() == 1:
            return var[:, 0].view(1, -1, 1, 1).expand(intensity.shape[0], -1, *intensity.shape[-2:])
        t = intensity.clamp(float(x[0]), float(x[-1]))
        idx = torch.searchsorted(x, t.contiguous()).clamp(1, x.numel() - 1)        # (B, 1, H, W)
        x0, x1 = x[idx - 1], x[idx]
        w = ((t - x0) / (x1 - x0)).clamp(0.0, 1.0)
        lo, hi = var[:, idx - 1], var[:, idx]                                      # (C, B, 1, H, W)
        return (lo + w * (hi - lo))[:, :, 0].transpose(0, 1)

    def scaled(self, factor: float) -> "NoiseModel":
        """The model of the image multiplied by ``factor`` (intensities times it, variances times its square)."""
        factor = check_real(factor, "factor", minimum=0.0, strict_minimum=True)
        return NoiseModel(self.intensity * factor, self.variance * factor**2, self.psd, self.space, self.method,
                          self.note, self.blocks)

    def downsampled(self) -> "NoiseModel":
        r"""The model of the image averaged over 2×2 blocks (the next level of a multiscale denoiser).

        The noise covariance of a 16×16 patch is rebuilt from the spectrum (the stationary
        autocovariance :math:`r(d)`, :math:`|d_x|, |d_y| \le 7`, of :func:`spectrum_autocovariance`; zero
        beyond), averaged over 2×2 blocks, :math:`\Sigma_c = A \Sigma A^\top`, and transformed by the
        8×8 DCT: the diagonal gives the coarse spectrum, its mean the ratio of the coarse to the fine
        level (1/4 for white noise, more for correlated noise). Intensities are unchanged."""
        spectra, ratios = zip(*(box_downsampled_spectrum(self.psd[c]) for c in range(self.channels)))
        ratio = torch.tensor(ratios, dtype=self.variance.dtype)
        return NoiseModel(self.intensity, self.variance * ratio[:, None], torch.stack(spectra).to(self.psd.dtype),
                          self.space, self.method, self.note, self.blocks)

    def __str__(self) -> str:
        return "\n".join(self.describe())

    def describe(self) -> Tuple[str, ...]:
        """One line per channel: overall std, the std at the darkest and brightest bins, the spectrum's
        low/high-frequency ratio (rings i + j <= 2 against i + j >= 8)."""
        ring = torch.arange(BLOCK)[:, None] + torch.arange(BLOCK)[None]
        lines = []
        for c, name in enumerate(_channel_names(self.channels, self.space)):
            sd = self.variance[c].sqrt()
            low, high = float(self.psd[c][ring <= 2].mean()), float(self.psd[c][ring >= 8].mean())
            shape = "white" if self.method == "white" else f"spectrum low/high {low:.2f}/{high:.2f}"
            curve = "" if sd.numel() == 1 else (f", {float(sd[0]):.4f} at {float(self.intensity[0]):.2f} ... "
                                                f"{float(sd[-1]):.4f} at {float(self.intensity[-1]):.2f}")
            lines.append(f"{name}: std {float(self.std[c]):.4f}{curve}, {shape} ({self.method})")
        return tuple(lines)

    # ---- files --------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"format": "torch_ifd.NoiseModel", "version": PROFILE_VERSION, "space": self.space,
                "method": self.method, "note": self.note, "blocks": self.blocks,
                "intensity": self.intensity.tolist(), "variance": self.variance.tolist(),
                "psd": self.psd.tolist()}

    def save(self, path: Union[str, os.PathLike]) -> None:
        """Write the model as JSON (readable with :meth:`load`; ``torch-ifd denoise --noise-profile``).

        Written to a temporary file beside ``path`` and renamed over it, so ``path`` never holds a
        partial profile."""
        import tempfile

        path = Path(path)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "w") as f:
                f.write(json.dumps(self.to_dict(), indent=1) + "\n")
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: Union[str, os.PathLike], channels: Optional[int] = None) -> "NoiseModel":
        """Read a model written by :meth:`save`; :class:`NoiseProfileError` names the file and the problem.

        ``channels``, when given, is the channel count the model must have."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise NoiseProfileError(f"noise profile '{path}': no such file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise NoiseProfileError(f"noise profile '{path}': not a JSON noise profile ({e})") from None
        try:
            model = _from_dict(data)
        except (KeyError, TypeError, ValueError) as e:
            raise NoiseProfileError(f"noise profile '{path}': {e}") from None
        if channels is not None and model.channels != channels:
            raise NoiseProfileError(f"noise profile '{path}' describes {model.channels} channel(s), "
                                    f"but the image has {channels}")
        return model


def _from_dict(data) -> NoiseModel:
    if not isinstance(data, dict) or data.get("format") != "torch_ifd.NoiseModel":
        raise ValueError("not a torch_ifd noise profile (its 'format' is not 'torch_ifd.NoiseModel')")
    if data.get("version") != PROFILE_VERSION:
        raise ValueError(f"unsupported version {data.get('version')!r} (this torch_ifd reads {PROFILE_VERSION})")
    tensors = {}
    for key in ("intensity", "variance", "psd"):
        try:
            tensors[key] = torch.tensor(data[key], dtype=torch.float64)
        except KeyError:
            raise ValueError(f"missing field '{key}'") from None
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"field '{key}' is not a rectangular array of numbers") from None
    return NoiseModel(tensors["intensity"], tensors["variance"], tensors["psd"], space=str(data.get("space")),
                      method="profile", note=str(data.get("note", "")), blocks=int(data.get("blocks", 0)))


def _validate(intensity, variance, psd, space, name: str) -> None:
    for arg, t in (("intensity", intensity), ("variance", variance), ("psd", psd)):
        if not isinstance(t, torch.Tensor) or not t.is_floating_point():
            raise TypeError(f"{name}.{arg} must be a floating tensor, got {type(t).__name__}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}.{arg} must be finite")
    if intensity.dim() != 1 or intensity.numel() < 1:
        raise ValueError(f"{name}.intensity must have shape (K,) with K >= 1, got {tuple(intensity.shape)}")
    if intensity.numel() > 1 and not bool((intensity[1:] > intensity[:-1]).all()):
        raise ValueError(f"{name}.intensity must be strictly increasing, got {intensity.tolist()}")
    if variance.dim() != 2 or variance.shape[1] != intensity.numel() or variance.shape[0] < 1:
        raise ValueError(f"{name}.variance must have shape (C, {intensity.numel()}), got {tuple(variance.shape)}")
    C = variance.shape[0]
    if tuple(psd.shape) != (C, BLOCK, BLOCK):
        raise ValueError(f"{name}.psd must have shape ({C}, {BLOCK}, {BLOCK}), got {tuple(psd.shape)}")
    if bool((variance < 0).any()) or bool((psd < 0).any()):
        raise ValueError(f"{name}: variances must be >= 0 (variance min {float(variance.min()):g}, "
                         f"psd min {float(psd.min()):g})")
    if space not in _SPACES or (space == "opponent" and C != 3):
        raise ValueError(f"{name}.space must be 'channels', or 'opponent' with 3 channels; got {space!r} with {C}")


# ------------------------------------------------------------------------------------------------
# estimation
# ------------------------------------------------------------------------------------------------
#: integer sample types read as fractions of their full scale
INTEGER_FULL_SCALES = {torch.uint8: 255.0, torch.uint16: 65535.0}


def integer_full_scale(x: torch.Tensor, name: str) -> Optional[float]:
    """Full-scale value of an integer image (None for a floating one); TypeError for other types."""
    if x.is_floating_point():
        return None
    if x.dtype not in INTEGER_FULL_SCALES:
        raise TypeError(f"{name} must be a floating, uint8 or uint16 tensor, got dtype {x.dtype}")
    return INTEGER_FULL_SCALES[x.dtype]


def _fallback(x: torch.Tensor, top: Optional[float], usable: int) -> NoiseModel:
    """The white model of an image too small to estimate a model from: the conservative level of
    :func:`conservative_sigma` (on a few hundred blocks the low-texture selection picks texture, and the
    spectrum it reads destroys small photos; the Haar estimate reads texture too), 0 where the level
    cannot be told from texture (the image is then left unchanged, and the note says so)."""
    from ._units import robust_scale

    C = x.shape[1]
    planes, _ = float_band_reader(x, top)(0, x.shape[-2])
    samples = x.detach().double() / (top or 1.0)
    scale = max(float(robust_scale(samples)[0]), 255.0 * _sample_step(samples))
    sigma = conservative_sigma(planes[None], scale)[0] if min(x.shape[-2:]) >= 2 else torch.zeros(C)
    why = (f"{x.shape[-1]}x{x.shape[-2]} px is too small to estimate a noise model from ({usable} of "
           f"{MIN_MODEL_BLOCKS} 8x8 blocks, about 128x128 px): white noise assumed")
    floor = f"{FALLBACK_NOISE_FLOOR * 255:.1f}-{FALLBACK_NOISE_FLOOR * 255 * 2 ** 0.5:.1f}/255 of the image's scale"
    force = "pass --noise SIGMA (noise=SIGMA) to denoise at a known level"
    if bool((sigma == 0).all()):
        note = (f"{why}, but its level cannot be told from texture (under {FALLBACK_TWO_SCALE_MIN} px, or under "
                f"{floor}): left unchanged; {force}")
    else:
        note = (f"{why}, at a conservative level (the least channel's Haar wavelet level less what persists at "
                f"twice the scale and less {floor}); {force}")
    return NoiseModel.white(sigma.double().tolist(), channels=C, note=note)


def _sample_step(x: torch.Tensor) -> float:
    """The least gap between distinct sample values of ``x`` (1/255 for 8-bit samples in [0, 1];
    about 0 for continuous ones; 0 for a constant image)."""
    values = torch.unique(x.flatten())
    return float((values[1:] - values[:-1]).min()) if values.numel() > 1 else 0.0


def conservative_sigma(image: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    r"""``(B, C)`` white noise sigma of a small image, biased low where texture and noise cannot be told apart.

    White noise has one level in every channel (of the opponent space, or of a grey image) and every
    quadrant; texture does not. The level is the least channel's :func:`two_scale_sigma`,
    :math:`L = \min_c \hat\sigma_c`, reduced by the floor :math:`f` = ``scale`` × :data:`FALLBACK_NOISE_FLOOR` in
    quadrature, :math:`\sqrt{\max(L^2 - f^2, 0)}`, the same for every channel. It is 0 (leave the image
    as it is) where the least level over channels and the four quadrants (on images at least ``2 x``
    :data:`FALLBACK_TWO_SCALE_MIN` wide; below, the whole image, with :math:`f` taken :math:`\sqrt 2` times
    larger, the level having nothing to be checked against) is under :math:`f`, and on images under
    :data:`FALLBACK_TWO_SCALE_MIN` pixels wide, where a level cannot be told from texture at all.

    ``scale`` is the image's full scale (:func:`estimate_noise` passes the larger of its robust scale,
    the 99th percentile of :math:`|x|`, and 255 times the step of the grid its samples lie on), so
    that ``conservative_sigma(s * x, s * scale) = s * conservative_sigma(x, scale)``.
    """
    H, W = image.shape[-2:]
    if min(H, W) < FALLBACK_TWO_SCALE_MIN:
        return image.new_zeros(image.shape[:2])
    least = two_scale_sigma(image).amin(dim=1)                                            # (B,)
    quadrants, floor = least, scale * FALLBACK_NOISE_FLOOR * 2 ** 0.5  # no quadrants to compare: a less certain level
    if min(H, W) >= 2 * FALLBACK_TWO_SCALE_MIN:
        h, w = H // 2, W // 2
        parts = [image[..., i * h:(i + 1) * h, j * w:(j + 1) * w] for i in (0, 1) for j in (0, 1)]
        quadrants = torch.stack([two_scale_sigma(q).amin(dim=1) for q in parts]).amin(dim=0)
        floor = scale * FALLBACK_NOISE_FLOOR
    level = (least * least - floor ** 2).clamp_min(0).sqrt() * (quadrants >= floor)
    return level[:, None].expand(image.shape[:2]).clone()


def two_scale_sigma(image: torch.Tensor) -> torch.Tensor:
    r"""``(B, C)`` white noise sigma per channel with the texture the Haar estimate reads taken out.

    With :math:`h_1` the Haar MAD estimate (:func:`channel_noise_sigma`) of the image and :math:`h_2`
    that of its 2x2 means, white noise of level :math:`\sigma` gives :math:`h_1^2 = \sigma^2 + t_1^2`
    and :math:`h_2^2 = \sigma^2/4 + t_2^2` (the means halve it), while the texture of natural images
    (a :math:`1/f^2` spectrum) keeps about the same coefficient energy at both scales,
    :math:`t_2 \approx t_1`. Hence

    .. math:: \hat\sigma^2 = \frac{h_1^2 - h_2^2}{3/4}, \qquad
              \hat\sigma \in [\text{FALLBACK\_FLOOR}\; h_1,\ h_1],

    on images at least :data:`FALLBACK_TWO_SCALE_MIN` pixels wide (``h_1`` alone below).
    """
    h1 = channel_noise_sigma(image)
    if min(image.shape[-2:]) < FALLBACK_TWO_SCALE_MIN:
        return h1
    H, W = image.shape[-2:]
    means = torch.nn.functional.avg_pool2d(image[..., : H // 2 * 2, : W // 2 * 2], 2)
    h2 = channel_noise_sigma(means)
    sigma = ((h1 * h1 - h2 * h2) / 0.75).clamp_min(0).sqrt()
    return torch.minimum(torch.maximum(sigma, FALLBACK_FLOOR * h1), h1)


def float_band_reader(image: torch.Tensor, top: Optional[float] = None):
    """``read(r0, r1)`` for :func:`collect_blocks` over a ``(1, C, H, W)`` image: rows ``[r0, r1)``
    as floating planes (opponent for ``C = 3``; float64 for float64 images, float32 otherwise) and
    their mean intensity; integer samples are divided
    by ``top`` (their full-scale value), band by band."""
    from .colour import to_opponent

    def read(r0: int, r1: int):
        band = image[0, :, r0:r1].detach().to(torch.float32 if image.dtype != torch.float64 else torch.float64)
        if top is not None:
            band = band / top
        planes = to_opponent(band[None])[0] if band.shape[0] == 3 else band
        return planes, band.mean(0)

    return read


def estimate_noise(
    image: torch.Tensor,
    bins: int = DEFAULT_BINS,
    fraction: float = DEFAULT_FRACTION,
) -> NoiseModel:
    r"""Estimate the noise of one image: level by intensity and spectrum by frequency, per channel.

    Parameters
    ----------
    image : Tensor
        ``(1, C, H, W)`` or ``(C, H, W)`` floating image (any units; the model is in the same
        units), or ``uint8``/``uint16`` samples, read as fractions of 255/65535 (the model is then in
        ``[0, 1]`` units), converted band by band. ``C = 3`` is taken as RGB and modelled in the
        opponent space.
    bins : int
        Intensity bins of the noise level function (fewer on small images, at least
        ``16 / fraction`` blocks each).
    fraction : float
        Fraction of each bin's blocks taken as low-texture, in ``(0, 1]``.

    Returns
    -------
    NoiseModel
        ``method='estimated'``; or, for an image with fewer than :data:`MIN_MODEL_BLOCKS` blocks
        (about 128×128 pixels), the white model of :func:`conservative_sigma` (the least channel's
        two-scale level, reduced; 0, leave the image unchanged, where the level cannot be told from
        texture), with ``method='white'`` and the reason in ``note``: on so few blocks texture reads as noise.

    Notes
    -----
    Blocks are ``8 × 8`` on four interleaved grids (offsets 0 and 4 px); a block's texture is the
    energy of its :data:`TEXTURE_COEFFICIENTS` lowest-frequency luma coefficients. Large images are
    sampled on a regular sub-grid of at most :data:`MAX_BLOCKS` blocks. See the module docstring.

    Examples
    --------
    >>> g = torch.Generator().manual_seed(0)
    >>> clean = torch.linspace(0.1, 0.9, 160).expand(1, 3, 160, 160)
    >>> model = estimate_noise(clean + 0.05 * torch.randn(1, 3, 160, 160, generator=g))
    >>> [round(s, 2) for s in model.std.tolist()]
    [0.05, 0.05, 0.05]
    """
    from ._checks import check_finite, check_tensor

    check_tensor(image, "image")
    x = image if image.dim() == 4 else image[None]
    if x.dim() != 4 or x.shape[0] != 1 or min(x.shape) < 1:
        raise ValueError(f"image must hold one image, shape (1, C, H, W) or (C, H, W), got {tuple(image.shape)}")
    top = integer_full_scale(x, "image")
    if top is None:
        check_finite(x, "image")
    bins = check_int(bins, "bins", minimum=1)
    fraction = check_real(fraction, "fraction", minimum=0.0, maximum=1.0, strict_minimum=True)
    C = x.shape[1]
    blocks = collect_blocks(float_band_reader(x, top), *x.shape[-2:])
    usable = 0 if blocks is None else blocks.intensity.numel()
    if usable < MIN_MODEL_BLOCKS:
        return _fallback(x, top, usable)
    bins = max(1, min(bins, int(usable * fraction) // MIN_SELECTED))
    centres, table = select_blocks(blocks, bins, fraction)
    luma = (0,) if C == 3 else tuple(range(C))
    intensity, variance, psd = separable_fit(table, centres, luma)
    space = "opponent" if C == 3 else "channels"
    return NoiseModel(intensity, variance, psd, space=space, method="estimated", blocks=usable)
