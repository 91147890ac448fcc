"""The data-dependent decisions of :func:`torch_ifd.denoise` as ``torch.library`` custom ops, so that
``torch.compile(denoise, fullgraph=True)`` traces the denoiser into one graph.

Eager :func:`~torch_ifd.denoise` decides from the pixel values, in Python: the power of two that
brings the image into the denoiser's units (:mod:`torch_ifd._units`), the noise model
(:func:`~torch_ifd.noise.estimate_noise`: block selection, bins, fallbacks), the models of the
coarser scales (:meth:`~torch_ifd.noise.NoiseModel.downsampled`). Under ``torch.compile`` those
steps run eagerly inside three opaque ops whose outputs have shapes fixed by the input's shape:

``torch_ifd::unit_factors``
    ``(2, B)`` the two power-of-two factors per image (their product :math:`2^k`; 1 where the image
    is left as it is).
``torch_ifd::estimated_noise``
    a noise model per image as tensors: intensities ``(B, K)``, variances ``(B, C, K)``, spectra
    ``(B, C, 8, 8)``, with ``K`` fixed (:data:`ESTIMATED_POINTS`; a model with fewer points is
    padded with points beyond its last, of its last variance, which leaves its level function
    unchanged).
``torch_ifd::downsampled_spectra``
    the spectra and level ratios of the coarser scales.

The ops return the same models as the eager code (they call it); :class:`TracedNoiseModel` is
their level function with tensor bounds. The ops are not differentiable, and need not be: the
denoiser treats the noise model as fixed, so they read a detached image.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import List, Sequence

import torch

from .noise import DEFAULT_BINS

__all__ = ["ESTIMATED_POINTS", "unit_factors", "estimated_noise", "downsampled_spectra", "pack_models",
           "TracedNoiseModel", "traced_pyramid", "scaled_models"]

#: intensity points of an estimated model under ``torch.compile`` (the most an estimate has: its bins)
ESTIMATED_POINTS = DEFAULT_BINS


@torch.library.custom_op("torch_ifd::unit_factors", mutates_args=())
def unit_factors(image: torch.Tensor) -> torch.Tensor:
    """``(2, B)`` float64: per image of ``(B, C, H, W)`` the two factors :func:`~torch_ifd._units.times_power_of_two`
    multiplies by (1 and 1 for an image in the denoiser's units)."""
    from ._units import robust_scale, unit_exponents

    exponents = unit_exponents(robust_scale(image))
    halves = [k // 2 for k in exponents]
    factors = [[2.0**h for h in halves], [2.0 ** (k - h) for k, h in zip(exponents, halves)]]
    return torch.tensor(factors, dtype=torch.float64, device=image.device)


@unit_factors.register_fake
def _unit_factors_fake(image):
    return image.new_empty((2, image.shape[0]), dtype=torch.float64)


def pack_models(models, points: int) -> List[torch.Tensor]:
    """[intensity ``(B, points)``, variance ``(B, C, points)``, psd ``(B, C, 8, 8)``] (float64) of
    the :class:`~torch_ifd.noise.NoiseModel` s ``models``; one with fewer points gets points beyond
    its last (spaced by ``max(1, |x|)``), of its last variance."""
    intensity, variance = [], []
    for m in models:
        x, v = m.intensity.to(torch.float64), m.variance.to(torch.float64)
        extra = points - x.numel()
        steps = torch.arange(1, extra + 1, dtype=torch.float64, device=x.device)
        intensity.append(torch.cat([x, x[-1] + steps * x[-1].abs().clamp_min(1.0)]))
        variance.append(torch.cat([v, v[:, -1:].expand(-1, extra)], dim=1))
    return [torch.stack(intensity), torch.stack(variance), torch.stack([m.psd.to(torch.float64) for m in models])]


@torch.library.custom_op("torch_ifd::estimated_noise", mutates_args=())
def estimated_noise(image: torch.Tensor, *, white: bool) -> List[torch.Tensor]:
    """The models :func:`~torch_ifd.denoising.noise_models` estimates for ``image`` ``(B, C, H, W)``
    (``noise='white'`` or ``'auto'``), packed (:func:`pack_models`; :data:`ESTIMATED_POINTS` points,
    1 for white models). A fallback warns as the eager denoiser does (:class:`~torch_ifd.noise.NoiseNotice`)."""
    from .denoising import noise_models
    from .noise import NoiseNotice

    models = noise_models(image, None, "white" if white else "auto")
    for b, m in enumerate(models):
        if not white and m.method == "white" and m.note:  # the estimate fell back (torch_ifd.noise.estimate_noise)
            warnings.warn(NoiseNotice(m.note if len(models) == 1 else f"image {b}: {m.note}"), stacklevel=2)
    return [t.to(image.device) for t in pack_models(models, 1 if white else ESTIMATED_POINTS)]


@estimated_noise.register_fake
def _estimated_noise_fake(image, *, white):
    B, C = image.shape[:2]
    K = 1 if white else ESTIMATED_POINTS
    return [image.new_empty(shape, dtype=torch.float64) for shape in ((B, K), (B, C, K), (B, C, 8, 8))]


@torch.library.custom_op("torch_ifd::downsampled_spectra", mutates_args=())
def downsampled_spectra(psd: torch.Tensor, *, scales: int) -> List[torch.Tensor]:
    """For ``psd`` ``(N, 8, 8)`` float64, the spectra ``(scales - 1, N, 8, 8)`` and level ratios
    ``(scales - 1, N)`` of the noise averaged over 2×2 blocks, again and again
    (:func:`~torch_ifd._noise_blocks.box_downsampled_spectrum`, as :meth:`~torch_ifd.noise.NoiseModel.downsampled`)."""
    from ._noise_blocks import box_downsampled_spectrum

    spectra, ratios = [], []
    current = list(psd.cpu())
    for _ in range(scales - 1):
        step = [box_downsampled_spectrum(p) for p in current]
        current = [s.to(torch.float64) for s, _ in step]
        spectra.append(torch.stack(current))
        ratios.append(torch.tensor([r for _, r in step], dtype=torch.float64))
    return [torch.stack(spectra).to(psd.device), torch.stack(ratios).to(psd.device)]


@downsampled_spectra.register_fake
def _downsampled_spectra_fake(psd, *, scales):
    return [psd.new_empty((scales - 1, *psd.shape)), psd.new_empty((scales - 1, psd.shape[0]))]


@dataclass(frozen=True)
class TracedNoiseModel:
    """The part of a :class:`~torch_ifd.noise.NoiseModel` the denoiser's steps read, traceable:
    ``intensity`` ``(K,)``, ``variance`` ``(C, K)``, ``psd`` ``(C, 8, 8)``."""

    intensity: torch.Tensor
    variance: torch.Tensor
    psd: torch.Tensor

    def level_map(self, intensity: torch.Tensor) -> torch.Tensor:
        """:meth:`~torch_ifd.noise.NoiseModel.level_map`, with the clamp's bounds as tensors (no host sync)."""
        x = self.intensity.to(device=intensity.device, dtype=intensity.dtype)
        var = self.variance.to(device=intensity.device, dtype=intensity.dtype)
        if x.numel() == 1:
            return var[:, 0].view(1, -1, 1, 1).expand(intensity.shape[0], -1, *intensity.shape[-2:])
        t = torch.clamp(intensity, x[0], x[-1])
        idx = torch.searchsorted(x, t.contiguous()).clamp(1, x.numel() - 1)
        x0, x1 = x[idx - 1], x[idx]
        w = ((t - x0) / (x1 - x0)).clamp(0.0, 1.0)
        lo, hi = var[:, idx - 1], var[:, idx]
        return (lo + w * (hi - lo))[:, :, 0].transpose(0, 1)


def traced_pyramid(intensity: torch.Tensor, variance: torch.Tensor, psd: torch.Tensor,
                   scales: int) -> List[List[TracedNoiseModel]]:
    """:func:`~torch_ifd.denoising.model_pyramid` of packed models (:func:`pack_models`): per scale,
    one :class:`TracedNoiseModel` per image."""
    B, C = variance.shape[:2]
    levels = [(variance, psd)]
    if scales > 1:
        spectra, ratios = downsampled_spectra(psd.reshape(B * C, 8, 8), scales=scales)
        for s in range(scales - 1):
            levels.append((levels[-1][0] * ratios[s].view(B, C, 1), spectra[s].view(B, C, 8, 8)))
    return [[TracedNoiseModel(intensity[b], v[b], p[b]) for b in range(B)] for v, p in levels]


def scaled_models(intensity: torch.Tensor, variance: torch.Tensor, factor: torch.Tensor) -> Sequence[torch.Tensor]:
    """Packed models of the images multiplied by ``factor`` ``(B,)`` (:meth:`~torch_ifd.noise.NoiseModel.scaled`)."""
    return intensity * factor[:, None], variance * (factor * factor)[:, None, None]
