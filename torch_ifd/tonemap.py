"""Display encodings of linear radiance: exposure, gamma, and the sRGB transfer curve.

What the ``torch-ifd shade`` command writes to PNG/JPEG (a rendered sphere or a relit normal map),
available to scripts that shade with :class:`torch_ifd.SphericalIFD` and want the same picture:

.. math::

    \\text{ldr} = \\operatorname{clip}\\big((2^{s}\\, L)^{1/\\gamma},\\ 0,\\ 1\\big),

with exposure ``s`` in stops and ``gamma`` 2.2 by default. ``exposure="auto"`` picks ``s`` so that
the median luminance (Rec. 709 weights) of the pixels inside ``mask`` becomes mid-grey 0.18, the
photographic convention of an 18 % grey card [Reinhard2002]_.

References
----------
.. [Reinhard2002] E. Reinhard, M. Stark, P. Shirley, J. Ferwerda, "Photographic tone reproduction
   for digital images", ACM Transactions on Graphics 21(3), 2002.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple, Union

import torch

from ._checks import check_image

__all__ = ["auto_exposure", "tonemap", "srgb_to_linear", "MID_GREY", "REC709_LUMA"]

#: the luminance ``exposure="auto"`` maps the median to
MID_GREY = 0.18
#: Rec. 709 / sRGB luminance weights of linear R, G, B
REC709_LUMA = (0.2126, 0.7152, 0.0722)


def _luminance(radiance: torch.Tensor) -> torch.Tensor:
    if radiance.shape[1] == 1:
        return radiance[:, 0]
    r, g, b = REC709_LUMA
    return r * radiance[:, 0] + g * radiance[:, 1] + b * radiance[:, 2]


def _check_mask(mask: Optional[torch.Tensor], radiance: torch.Tensor) -> Optional[torch.Tensor]:
    if mask is None:
        return None
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"mask must be a tensor or None, got {type(mask).__name__}")
    B, _, H, W = radiance.shape
    if mask.dim() != 4 or mask.shape[1] != 1 or tuple(mask.shape[-2:]) != (H, W) or mask.shape[0] not in (1, B):
        raise ValueError(f"mask must have shape ({B} or 1, 1, {H}, {W}) like radiance, got {tuple(mask.shape)}")
    return mask


def auto_exposure(radiance: torch.Tensor, mask: Optional[torch.Tensor] = None) -> float:
    """Stops ``s`` that map the median luminance of ``radiance`` (inside ``mask``) to :data:`MID_GREY`.

    Parameters
    ----------
    radiance : Tensor
        ``(B, C, H, W)`` linear radiance, ``C`` = 1 (gray) or 3 (RGB), finite and >= 0.
    mask : Tensor, optional
        ``(B or 1, 1, H, W)``: the pixels that count are those above 0.5 (e.g. the sphere's inside).

    Returns
    -------
    float
        ``log2(0.18 / median)``; 0 when no pixel counts or the median is 0 (a black image).
    """
    check_image(radiance, "radiance", finite=True)
    if radiance.shape[1] not in (1, 3):
        raise ValueError(f"radiance must have 1 (gray) or 3 (RGB) channels, got shape {tuple(radiance.shape)}")
    mask = _check_mask(mask, radiance)
    lum = _luminance(radiance.detach())
    values = lum[(mask[:, 0] > 0.5).expand_as(lum)] if mask is not None else lum.reshape(-1)
    median = float(values.median()) if values.numel() else 0.0
    return math.log2(MID_GREY / median) if median > 0 else 0.0


def tonemap(radiance: torch.Tensor, exposure: Union[float, str] = "auto", mask: Optional[torch.Tensor] = None,
            gamma: float = 2.2) -> Tuple[torch.Tensor, float]:
    """Linear radiance to display values in ``[0, 1]``: exposure in stops, then the ``1/gamma`` power.

    Parameters
    ----------
    radiance : Tensor
        ``(B, C, H, W)`` linear radiance (``C`` = 1 or 3), finite; negative values are clipped to 0.
    exposure : float or "auto"
        Stops (the radiance is multiplied by ``2**exposure``), or ``"auto"`` (:func:`auto_exposure`).
    mask : Tensor, optional
        ``(B or 1, 1, H, W)``, for ``"auto"``: the pixels whose median is mid-grey.
    gamma : float
        Display gamma (> 0).

    Returns
    -------
    ldr : Tensor
        ``(B, C, H, W)`` in ``[0, 1]``, the dtype of ``radiance``.
    stops : float
        The exposure used.
    """
    check_image(radiance, "radiance", finite=True)
    if not (isinstance(gamma, (int, float)) and math.isfinite(gamma) and gamma > 0):
        raise ValueError(f"gamma must be a finite number > 0, got {gamma!r}")
    if isinstance(exposure, str):
        if exposure != "auto":
            raise ValueError(f"exposure must be a number of stops or 'auto', got {exposure!r}")
        stops = auto_exposure(radiance.clamp_min(0), mask)
    elif isinstance(exposure, (int, float)) and math.isfinite(exposure):
        stops = float(exposure)
    else:
        raise ValueError(f"exposure must be a finite number of stops or 'auto', got {exposure!r}")
    ldr = (radiance.clamp_min(0) * 2.0**stops) ** (1.0 / gamma)
    return ldr.clamp(0, 1), stops


def srgb_to_linear(encoded: torch.Tensor) -> torch.Tensor:
    """Decode sRGB-encoded values in ``[0, 1]`` to linear (IEC 61966-2-1), e.g. an 8-bit albedo texture.

    .. math:: L = \\begin{cases} V / 12.92 & V \\le 0.04045 \\\\ ((V + 0.055) / 1.055)^{2.4} & \\text{else} \\end{cases}
    """
    return torch.where(encoded <= 0.04045, encoded / 12.92, ((encoded.clamp_min(0.04045) + 0.055) / 1.055) ** 2.4)
