r"""The prefiltered stack that IFD lookups read (:class:`PrefilteredStack`), and the terms they sum.

Filtering with a decomposition (:mod:`torch_ifd.planar.filter`) is two steps: prefilter the image
with the decomposition's isotropic Gaussians once (this module: :func:`prefilter_stack`), then sum
``s`` lookups per output value (:mod:`torch_ifd.planar._lookup`). A constant scale ``k`` needs the
``b`` exact blurs :math:`f \circledast G_{k\sigma_l}`; a scale map needs a Gaussian scale space
(:mod:`torch_ifd.planar.prefilter`) whose slice coordinate of level ``l`` at scale ``k`` is
:math:`z = \text{level\_offsets}[l] + Q \log_2(k / k_\text{ref})`.

:class:`FilterTerms` is the one view of a decomposition that the filter reads (weights, offsets,
levels, level sigmas); a :class:`~torch_ifd.planar.decomposition.Decomposition2d` and the buffers
of :class:`~torch_ifd.planar.filter.IFDFilter2d` both become one.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple, Union

import numpy as np
import torch

from .._backends import is_compiling
from .._checks import check_filter_scale, check_image, check_int, check_real
from .._state import DropsCachesOnPickle, cache_field, without_caches
from .decomposition import Decomposition2d
from .prefilter import gaussian_stack, scale_space_sigmas

__all__ = [
    "DEFAULT_PER_OCTAVE",
    "MAX_PER_OCTAVE",
    "COMPUTE_DTYPES",
    "FilterTerms",
    "PrefilteredStack",
    "prefilter_stack",
    "stack_sigmas",
    "curvature_planes",
    "compute_dtype",
    "compute_stack",
    "value_range",
    "check_scale_in_range",
]

ScalarOrMap = Union[float, torch.Tensor]

#: default number of scale-space slices per octave of scale (see :mod:`.prefilter`)
DEFAULT_PER_OCTAVE = 3
#: largest ``per_octave``: the interpolation error is far below any fit's beyond 8 (75 dB at 4),
#: while the stack grows linearly with it
MAX_PER_OCTAVE = 64
#: dtypes the lookups compute in; half and bfloat16 inputs are computed in float32 and cast back
COMPUTE_DTYPES = (torch.float32, torch.float64)


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype lookups on a ``dtype`` image compute in (float32 for half and bfloat16)."""
    return dtype if dtype in COMPUTE_DTYPES else torch.float32


@dataclass(frozen=True)
class FilterTerms:
    """The terms of a decomposition as the filter reads them.

    Attributes
    ----------
    weights : Tensor, shape (P, s), one row per family member (``P = 1`` for a single filter)
    offsets : Tensor, shape (s, 2), term offsets ``(x, y)`` in pixels, canonical frame
    levels : Tensor, shape (s,), int64, each term's level into ``level_sigmas``
    level_sigmas : Tensor, shape (b,), the levels' Gaussian sigmas (pixels)
    sigma_values : tuple of float, optional; ``level_sigmas`` as Python floats, when the owner
        knows them (:class:`~torch_ifd.planar.filter.IFDFilter2d`): the prefilter's structure
        (which blurs, which FFTs) depends on them, so under ``torch.compile`` they must be
        constants, not values read from a tensor
    """

    weights: torch.Tensor
    offsets: torch.Tensor
    levels: torch.Tensor
    level_sigmas: torch.Tensor
    sigma_values: Optional[Tuple[float, ...]] = None

    @classmethod
    def of(cls, decomposition) -> "FilterTerms":
        """The terms of a :class:`Decomposition2d` (or ``decomposition`` itself when it is FilterTerms)."""
        if isinstance(decomposition, FilterTerms):
            return decomposition
        if not isinstance(decomposition, Decomposition2d):  # any object with the four tensors serves
            for attr in ("weights", "offsets", "levels", "level_sigmas"):
                if not hasattr(decomposition, attr):
                    raise TypeError(
                        f"decomposition must be a Decomposition2d (from decompose2d or decompose2d_family), "
                        f"got {type(decomposition).__name__} without .{attr}"
                    )
        w = decomposition.weights
        w = w.reshape(1, -1) if w.dim() == 1 else w
        return cls(w, decomposition.offsets, decomposition.levels.long(), decomposition.level_sigmas)


def curvature_planes(stack: torch.Tensor) -> torch.Tensor:
    r"""Half second differences of every slice along x and y: ``(B, C, J, H, W) -> (B, 2C, J, H, W)``.

    Channels ``[0, C)`` hold :math:`\tfrac12 (s_{x-1} - 2 s_x + s_{x+1})`, channels ``[C, 2C)`` the same
    along y, with the borders reflected about the outermost pixel centres (as the lookups reflect).
    On a quadratic slice they are its constant :math:`\tfrac12 \partial_{xx}`, :math:`\tfrac12 \partial_{yy}`.
    Differentiable (a linear map of ``stack``).
    """
    def half_second_difference(x: torch.Tensor, dim: int) -> torch.Tensor:
        n = x.shape[dim]
        if n == 1:
            return torch.zeros_like(x)
        prev = torch.cat([x.narrow(dim, 1, 1), x.narrow(dim, 0, n - 1)], dim)  # x[i - 1], reflected at 0
        nxt = torch.cat([x.narrow(dim, 1, n - 1), x.narrow(dim, n - 2, 1)], dim)  # x[i + 1], reflected at n - 1
        return 0.5 * (prev + nxt) - x

    return torch.cat([half_second_difference(stack, -1), half_second_difference(stack, -2)], dim=1)


@dataclass
class PrefilteredStack(DropsCachesOnPickle):
    r"""Gaussian responses of an image, ready for IFD lookups.

    The slice coordinate of level ``l`` at filter scale ``k`` is
    :math:`z = \text{level\_offsets}[l] + Q \log_2(k / k_\text{ref})`; lookups interpolate
    between neighbouring slices.

    Attributes
    ----------
    stack : Tensor, shape (B, C, J, H, W)
    sigmas : list of float, the ``J`` Gaussian sigmas (pixels)
    level_offsets : Tensor, shape (b,), float64
    per_octave : float, ``Q``
    scale_ref, scale_min, scale_max : float, the scales the stack serves
    output_dtype : torch.dtype or None, dtype of filtered outputs (the input image's; the stack
        itself is float32 for half/bfloat16 images)
    """

    stack: torch.Tensor
    sigmas: List[float]
    level_offsets: torch.Tensor
    per_octave: float
    scale_ref: float
    scale_min: float
    scale_max: float
    _channels_last: Optional[np.ndarray] = cache_field()
    output_dtype: Optional[torch.dtype] = None
    _quadratic_channels_last: Optional[np.ndarray] = cache_field()

    def channels_last_numpy(self, quadratic: bool = False) -> np.ndarray:
        """The stack as a contiguous ``(B, J, H, W, C)`` numpy array (cached), for the numba path;
        ``quadratic``: ``(B, J, H, W, 3C)`` with the :func:`curvature_planes` after the channels."""
        if quadratic:
            if self._quadratic_channels_last is None:
                vol = self.quadratic_volume(self.stack.detach())
                self._quadratic_channels_last = vol.permute(0, 2, 3, 4, 1).contiguous().cpu().numpy()
            return self._quadratic_channels_last
        if self._channels_last is None:
            self._channels_last = self.stack.detach().permute(0, 2, 3, 4, 1).contiguous().cpu().numpy()
        return self._channels_last

    @staticmethod
    def quadratic_volume(stack: torch.Tensor) -> torch.Tensor:
        """``(B, 3C, J, H, W)``: the stack followed by its :func:`curvature_planes` (what quadratic lookups read)."""
        return torch.cat([stack, curvature_planes(stack)], dim=1)

    @property
    def nbytes(self) -> int:
        return self.stack.numel() * self.stack.element_size()

    def with_stack(self, stack: torch.Tensor, **changes) -> "PrefilteredStack":
        """A copy holding ``stack`` (and the other ``changes``), without the caches of the old stack."""
        return without_caches(self, stack=stack, **changes)

    def cast_output(self, out: torch.Tensor) -> torch.Tensor:
        """``out`` in the dtype of the prefiltered image (half/bfloat16 images are computed in float32)."""
        return out if self.output_dtype is None else out.to(self.output_dtype)


def compute_stack(pre: PrefilteredStack) -> PrefilteredStack:
    """``pre`` with a float32 stack when it holds half/bfloat16 values (cast per call)."""
    if pre.stack.dtype in COMPUTE_DTYPES:
        return pre
    return pre.with_stack(pre.stack.float())


def value_range(value: ScalarOrMap) -> Tuple[float, float]:
    """(min, max) of a float or map: two host syncs (and, under ``torch.compile``, a graph break)."""
    if isinstance(value, torch.Tensor):
        return float(value.detach().min()), float(value.detach().max())
    return float(value), float(value)


def _check_scale_range(scale_range) -> Tuple[float, float]:
    if isinstance(scale_range, (tuple, list)):
        if len(scale_range) != 2:
            raise ValueError(f"scale_range must be a float or a (min, max) pair, got {scale_range!r}")
        kmin = check_real(scale_range[0], "scale_range[0]", minimum=0.0, strict_minimum=True)
        kmax = check_real(scale_range[1], "scale_range[1]", minimum=0.0, strict_minimum=True)
        if kmax < kmin:
            raise ValueError(f"scale_range must be (min, max) with min <= max, got {scale_range!r}")
        return kmin, kmax
    kmin = check_real(scale_range, "scale_range", minimum=0.0, strict_minimum=True)
    return kmin, kmin


def prefilter_stack(
    image: torch.Tensor,
    decomposition,
    scale_range: Union[float, Tuple[float, float]] = 1.0,
    per_octave: int = DEFAULT_PER_OCTAVE,
) -> PrefilteredStack:
    r"""Prefilter ``image`` for a decomposition and a range of filter scales.

    A single scale ``k`` gives the ``b`` exact blurs :math:`f \circledast G_{k\sigma_l}`; a range
    :math:`[k_{\min}, k_{\max}]` gives a scale space with ``per_octave`` slices per octave of
    sigma, covering every level at every scale of the range.

    Parameters
    ----------
    image : Tensor, shape (B, C, H, W), floating
    decomposition : Decomposition2d
    scale_range : float or (float, float), filter scales to serve (> 0)
    per_octave : int in [1, MAX_PER_OCTAVE = 64], scale-space density ``Q``

    Returns
    -------
    PrefilteredStack
    """
    check_image(image, "image")
    out_dtype = None if image.dtype in COMPUTE_DTYPES else image.dtype  # cast outputs back to half/bfloat16
    image = image.to(compute_dtype(image.dtype))
    terms = FilterTerms.of(decomposition)
    level_sigmas = terms.level_sigmas if terms.sigma_values is None else terms.sigma_values
    per_octave = check_int(per_octave, "per_octave", minimum=1, maximum=MAX_PER_OCTAVE)
    kmin, kmax = _check_scale_range(scale_range)
    check_filter_scale(kmax, "scale_range")
    sigmas, offsets, scale_ref = stack_sigmas(level_sigmas, kmin, kmax, per_octave)
    return PrefilteredStack(gaussian_stack(image, sigmas), sigmas, offsets, float(per_octave), scale_ref, kmin, kmax,
                            output_dtype=out_dtype)


def stack_sigmas(level_sigmas, kmin: float, kmax: float, per_octave: int):
    """(slice sigmas, level offsets (b,) float64, scale_ref) of the stack for scales in ``[kmin, kmax]``:
    the ``b`` exact blurs for one scale, else the scale space. ``level_sigmas``: a tensor or floats."""
    if isinstance(level_sigmas, torch.Tensor):
        ls = [float(s) for s in level_sigmas.detach().cpu()]
    else:
        ls = [float(s) for s in level_sigmas]
    if kmax <= kmin * (1 + 1e-9):
        return [s * kmin for s in ls], torch.arange(len(ls), dtype=torch.float64), kmin
    sigmas, offs = scale_space_sigmas(ls, kmin, kmax, per_octave)
    return sigmas, torch.tensor(offs, dtype=torch.float64), 1.0


def check_scale_in_range(scale: ScalarOrMap, pre: PrefilteredStack) -> None:
    """Refuse scales outside the range ``pre`` was prefiltered for (skipped while dynamo traces)."""
    if is_compiling():  # data-dependent: skipped while dynamo traces (as kornia does)
        return
    lo, hi = value_range(scale)
    tol = 1e-6
    if lo < pre.scale_min * (1 - tol) or hi > pre.scale_max * (1 + tol):
        raise ValueError(
            f"scale must lie in the range the image was prefiltered for, "
            f"[{pre.scale_min:g}, {pre.scale_max:g}], got values in [{lo:g}, {hi:g}]; "
            f"pass scale_range=({lo:g}, {hi:g}) (or wider) to prefilter"
        )
