r"""The units a floating image is denoised in: float32 or float64, values about :math:`[0, 1]`.

:func:`torch_ifd.denoise` is tuned for images in :math:`[0, 1]` (its noise floors, intensity bins
and float32 ranges are absolute). An image given at another scale :math:`s` (raw sensor counts,
radiance in W/m², a float TIFF near 1e30, values near 1e-8) is brought into those units by an
exact power of two :math:`2^k` chosen from the image itself, denoised, and scaled back by
:math:`2^{-k}`; ``sigma`` and given noise models are scaled alike. Because the factor is a power
of two chosen from a scale-equivariant statistic (a high quantile of :math:`|x|`), the result is
scale-equivariant: ``denoise(s * x) / s`` equals ``denoise(x)`` up to rounding, at any ``s``.

float16 and bfloat16 images are denoised in float32 and the result cast back (float16's range,
65504, and its 11-bit precision do not hold the filters' squared coefficients and sums).

Images whose robust scale already lies in :data:`UNIT_BAND` and whose dtype is float32/float64
are passed through untouched (bit-for-bit as before).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Real
from typing import List, Optional

import torch

from ._checks import check_writable_out

__all__ = ["ROBUST_QUANTILE", "UNIT_BAND", "SCALE_SAMPLES", "robust_scale", "unit_exponents", "times_power_of_two",
           "UnitDenoise", "unit_denoise_call", "bilinear_double"]

#: the quantile of :math:`|x|` taken as an image's scale: a few hot pixels do not set it
ROBUST_QUANTILE = 0.99
#: robust scales left as they are: the denoiser's result is scale-equivariant to about 1e-6 relative
#: over this range by itself (measured), and unit-range images are not touched
UNIT_BAND = (2.0**-4, 2.0**4)
#: at most about this many samples per image go into the quantile (a strided, deterministic subset)
SCALE_SAMPLES = 2**16
#: floating dtypes the denoiser computes in; the others are converted to float32
_COMPUTE_DTYPES = (torch.float32, torch.float64)


def robust_scale(image: torch.Tensor) -> torch.Tensor:
    """``(B,)`` float64 :data:`ROBUST_QUANTILE` of :math:`|x|` of each image of ``(B, C, H, W)``
    (its maximum where the quantile is 0), on a strided subset of at most about
    :data:`SCALE_SAMPLES` pixels per channel. Equivariant: ``robust_scale(2**k * x) == 2**k * robust_scale(x)``."""
    B, C, H, W = image.shape
    side = math.isqrt(SCALE_SAMPLES)
    sub = image.detach()[..., :: max(1, -(-H // side)), :: max(1, -(-W // side))]
    values = sub.reshape(B, -1).abs().to(torch.float64)
    q = torch.quantile(values, ROBUST_QUANTILE, dim=1)
    return torch.where(q > 0, q, values.amax(dim=1)).cpu()


def unit_exponents(scale: torch.Tensor) -> List[int]:
    """Per image, the ``k`` such that ``scale * 2**k`` lies in :math:`[1/2, 1)`, or 0 when ``scale``
    is in :data:`UNIT_BAND` (or 0: an all-zero image)."""
    exponents = []
    for s in scale.tolist():
        if s == 0 or UNIT_BAND[0] <= s <= UNIT_BAND[1]:
            exponents.append(0)
        else:
            exponents.append(-math.frexp(s)[1])
    return exponents


def times_power_of_two(x: torch.Tensor, exponents: List[int]) -> torch.Tensor:
    """``x * 2**k`` per image (``exponents``: one ``k`` per batch item), exactly: two multiplications
    by powers of two that each fit the dtype (2**-133 or 2**200 fit no float32), so only the result
    can over- or underflow."""
    if not any(exponents):
        return x
    half = [k // 2 for k in exponents]
    for part in (half, [k - h for k, h in zip(exponents, half)]):
        factor = torch.tensor([2.0**k for k in part], dtype=torch.float64).to(device=x.device, dtype=x.dtype)
        x = x * factor.reshape(-1, *([1] * (x.dim() - 1)))
    return x


def _scaled_sigma(sigma, exponents: List[int]):
    """``sigma`` in the normalised units; left as it is when invalid (the denoiser's checks name it)."""
    if sigma is None or isinstance(sigma, bool):
        return sigma
    if isinstance(sigma, torch.Tensor) and sigma.dim() > 0:
        if sigma.shape not in ((len(exponents),), (1,)) or not sigma.is_floating_point():
            return sigma
        values = sigma.detach().to(torch.float64).cpu().expand(len(exponents))
        return values * torch.tensor([2.0**k for k in exponents], dtype=torch.float64)
    if isinstance(sigma, (Real, torch.Tensor)):
        if len(set(exponents)) == 1:
            return float(sigma) * 2.0 ** exponents[0]
        return torch.tensor([float(sigma) * 2.0**k for k in exponents], dtype=torch.float64)
    return sigma


def _scaled_noise(noise, exponents: List[int]):
    """Given noise models in the normalised units (``'auto'``/``'white'`` are estimated in them)."""
    from .noise import NoiseModel

    if isinstance(noise, NoiseModel):
        if len(set(exponents)) == 1:
            return noise.scaled(2.0 ** exponents[0]) if exponents[0] else noise
        noise = [noise] * len(exponents)
    if isinstance(noise, (list, tuple)) and len(noise) == len(exponents) and all(isinstance(m, NoiseModel) for m in noise):
        return [m.scaled(2.0**k) if k else m for m, k in zip(noise, exponents)]
    return noise


@dataclass
class UnitDenoise:
    """A :func:`~torch_ifd.denoise` call rewritten in the denoiser's units (see the module notes)."""

    image: torch.Tensor
    sigma: object
    noise: object
    exponents: List[int]
    dtype: torch.dtype
    out: Optional[torch.Tensor]

    def finish(self, result: torch.Tensor) -> torch.Tensor:
        """The normalised call's ``result`` in the caller's units and dtype, written to ``out`` if given."""
        from .denoising import store_result
        from .noise import integer_full_scale

        result = times_power_of_two(result, [-k for k in self.exponents])
        if self.out is None:
            return result.to(self.dtype)
        top = integer_full_scale(self.out, "out")
        if top is None:
            self.out.copy_(result)
        else:
            store_result(self.out, (...,), result, top)
        return self.out


def unit_denoise_call(image, sigma, noise, out) -> Optional[UnitDenoise]:
    """How to call the denoiser on ``image`` in its units, or None when the call is fine as it is.

    ``out`` is checked first (not an expanded view, no ``requires_grad``): those errors come before
    any work. Anything else that is invalid is left to the denoiser's own checks (None).
    """
    if isinstance(out, torch.Tensor):  # anything else: the denoiser's own check names it
        check_writable_out(out, "out")
    if not isinstance(image, torch.Tensor) or not image.is_floating_point() or image.dim() != 4 or image.numel() == 0:
        return None
    if image.device.type == "meta":
        return None
    lo, hi = torch.aminmax(image.detach())
    if not bool(torch.isfinite(lo) & torch.isfinite(hi)):
        return None  # named by the denoiser's finiteness check
    exponents = unit_exponents(robust_scale(image))
    if not any(exponents) and image.dtype in _COMPUTE_DTYPES:
        return None
    work = image if image.dtype in _COMPUTE_DTYPES else image.to(torch.float32)
    return UnitDenoise(image=times_power_of_two(work, exponents), sigma=_scaled_sigma(sigma, exponents),
                       noise=_scaled_noise(noise, exponents), exponents=exponents, dtype=image.dtype, out=out)


def bilinear_double(x: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """Bilinear upsampling of ``(B, C, h, w)`` by 2 (``align_corners=False``, edges replicated),
    cropped to ``H x W``: what ``F.interpolate(x, scale_factor=2, mode="bilinear")`` computes, with
    elementwise operations only, so the result has the same bits on any number of threads.

    At scale 2 every output sample is ``3/4`` of its nearest input sample plus ``1/4`` of the next
    one away from it, separably. (torch's float32 bilinear kernel rounds differently on 1 and 2
    threads, by one ulp: measured on RGB planes, and it made the denoiser's result depend on the
    thread count.)
    """
    def along(t: torch.Tensor, dim: int) -> torch.Tensor:
        n = t.shape[dim]
        before = torch.cat([t.narrow(dim, 0, 1), t.narrow(dim, 0, n - 1)], dim)
        after = torch.cat([t.narrow(dim, 1, n - 1), t.narrow(dim, n - 1, 1)], dim)
        even, odd = 0.75 * t + 0.25 * before, 0.75 * t + 0.25 * after
        return torch.stack([even, odd], dim + 1).flatten(dim, dim + 1)

    return along(along(x, 3), 2)[..., :H, :W]
