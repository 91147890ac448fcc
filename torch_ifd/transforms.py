"""Transforms for training pipelines: picklable callables for ``Dataset`` code and ``DataLoader`` workers.

Three callables wrap the filters for use inside ``Dataset.__getitem__`` (or a ``collate_fn``):

* :class:`IFDTransform` filters an image with a decomposed filter at a fixed or a randomly drawn
  angle, scale and profile (e.g. anisotropic blur or motion-blur augmentation);
* :class:`DenoiseTransform` denoises an image (:func:`torch_ifd.denoise`), e.g. to build pseudo-clean
  targets or to clean inputs on the fly;
* :class:`PrefilteredLookup` holds **one** prefiltered image and returns its filtered values at
  points, angles and scales chosen per item (training data for a model of the filtered image,
  patches of a huge image without filtering it again).

All three take and return CPU or GPU tensors, hold no open files or threads, and pickle, so they
work with every ``DataLoader`` start method (``fork``, ``spawn``, ``forkserver``). Random draws use
torch's global generator, which ``DataLoader`` seeds differently in every worker (``base_seed +
worker_id``), so workers do not repeat each other's draws and a run is reproducible from
``torch.manual_seed``. Inside workers torch uses one thread each, and so do the numba kernels
(:mod:`torch_ifd._backends`).

Memory of :class:`PrefilteredLookup`: the prefiltered stack is stored once. Pickling it (what a
``spawn`` worker receives) carries the stack only, never the channels-last copy the CPU kernels
read, which each process builds once, on its first call, and keeps; under ``fork`` a copy built in
the parent before the workers start is shared by all of them without copying. The ``spawn`` start
method sends tensors through shared memory (:mod:`torch.multiprocessing`), so the stack itself is
not copied per worker either.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple, Union

import torch

from ._checks import check_filter_scale, check_image, check_int, check_real
from .denoising import DEFAULT_TILE, Denoiser
from .planar.filter import DEFAULT_PER_OCTAVE, PrefilteredStack, ifd_filter2d, prefilter_stack, sample_prefiltered

__all__ = ["IFDTransform", "DenoiseTransform", "PrefilteredLookup"]

Range = Union[float, Tuple[float, float]]


def _check_range(value, name: str, positive: bool = False, optional: bool = False) -> Optional[Tuple[float, float]]:
    """A float or a ``(low, high)`` pair as ``(low, high)`` (equal for a float); None when optional and None."""
    if value is None and optional:
        return None
    if isinstance(value, (tuple, list)):
        if len(value) != 2:
            raise ValueError(f"{name} must be a number or a (low, high) pair, got {value!r}")
        low = check_real(value[0], f"{name}[0]", strict_minimum=positive, minimum=0.0 if positive else None)
        high = check_real(value[1], f"{name}[1]", minimum=low)
        return (low, high)
    v = check_real(value, name, strict_minimum=positive, minimum=0.0 if positive else None)
    return (v, v)


def _draw(bounds: Tuple[float, float], log: bool = False) -> float:
    """A uniform draw in ``bounds`` (log-uniform when ``log``) from torch's global generator."""
    low, high = bounds
    if low == high:
        return low
    u = float(torch.rand(()))
    if log:
        return math.exp(math.log(low) + u * (math.log(high) - math.log(low)))
    return low + u * (high - low)


def _as_batch(image: torch.Tensor, name: str = "image") -> Tuple[torch.Tensor, bool]:
    """``image`` as ``(B, C, H, W)``, and whether it was a single ``(C, H, W)`` image."""
    if isinstance(image, torch.Tensor) and image.dim() == 3:
        return image[None], True
    if isinstance(image, torch.Tensor) and image.dim() != 4:
        raise ValueError(f"{name} must have shape (C, H, W) or (B, C, H, W), got {tuple(image.shape)}")
    return image, False


class IFDTransform:
    r"""Filter images with a decomposed filter at a fixed or a randomly drawn angle, scale and profile.

    Parameters
    ----------
    decomposition : Decomposition2d
        From :func:`~torch_ifd.decompose2d` or :func:`~torch_ifd.decompose2d_family`.
    angle : float or (float, float)
        Rotation in radians, or a ``(low, high)`` range drawn uniformly at every call.
    scale : float or (float, float)
        Size multiplier ``> 0``, or a range drawn log-uniformly (as many halvings as doublings).
    param : float or (float, float), optional
        Member index of a family (see :class:`~torch_ifd.IFDFilter2d`), or a range drawn uniformly.
    per_octave, backend
        As in :func:`~torch_ifd.ifd_filter2d`.
    return_params : bool
        Also return the values drawn, ``{"angle": a, "scale": s, "param": p}`` (e.g. as a label).

    Notes
    -----
    Call with a floating image ``(C, H, W)`` (one sample) or ``(B, C, H, W)``; the result has the
    same shape and dtype. One angle, scale and profile are drawn per call, so a ``(B, C, H, W)``
    batch is filtered with one transform. Gradients flow through to the image (torch path).

    Examples
    --------
    >>> import torch, torch_ifd as ifd
    >>> from torch_ifd.transforms import IFDTransform
    >>> blur = IFDTransform(ifd.decompose2d(ifd.motion_line(9.0), terms=16), angle=(0.0, 3.1416))
    >>> blur(torch.rand(3, 32, 32)).shape
    torch.Size([3, 32, 32])
    """

    def __init__(self, decomposition, angle: Range = 0.0, scale: Range = 1.0, param: Optional[Range] = None, *,
                 per_octave: int = DEFAULT_PER_OCTAVE, backend: str = "auto", return_params: bool = False) -> None:
        from ._backends import check_backend

        self.decomposition = decomposition
        self.angle = _check_range(angle, "angle")
        self.scale = check_filter_scale(_check_range(scale, "scale", positive=True), "scale")
        self.param = _check_range(param, "param", optional=True)
        self.per_octave = check_int(per_octave, "per_octave", minimum=1)
        self.backend = check_backend(backend)
        self.return_params = bool(return_params)

    def draw(self) -> dict:
        """The angle, scale and profile of one call (fixed values, or fresh draws)."""
        return {"angle": _draw(self.angle), "scale": _draw(self.scale, log=True),
                "param": None if self.param is None else _draw(self.param)}

    def __call__(self, image: torch.Tensor):
        batch, single = _as_batch(image)
        values = self.draw()
        out = ifd_filter2d(batch, self.decomposition, values["angle"], values["scale"], values["param"],
                           per_octave=self.per_octave, backend=self.backend)
        out = out[0] if single else out
        return (out, values) if self.return_params else out

    def __repr__(self) -> str:
        return f"IFDTransform(angle={self.angle}, scale={self.scale}, param={self.param}, backend={self.backend!r})"


class DenoiseTransform:
    r"""Denoise images with :func:`torch_ifd.denoise` (no gradient; the arguments of :class:`~torch_ifd.Denoiser`).

    Parameters
    ----------
    sigma : float, optional
        Noise standard deviation (image units); estimated per image when omitted.
    strength, tile_size, seed
        As in :func:`torch_ifd.denoise`.

    Notes
    -----
    Call with a floating image ``(C, H, W)`` or ``(B, C, H, W)``, values nominally in ``[0, 1]``;
    the result has the same shape and dtype and is not clipped.

    Examples
    --------
    >>> import torch
    >>> from torch_ifd.transforms import DenoiseTransform
    >>> DenoiseTransform(sigma=0.05)(torch.rand(1, 48, 48)).shape
    torch.Size([1, 48, 48])
    """

    def __init__(self, sigma: Optional[float] = None, strength: float = 1.0, tile_size: Optional[int] = DEFAULT_TILE,
                 seed: int = 0) -> None:
        self.denoiser = Denoiser(sigma=sigma, strength=strength, tile_size=tile_size, seed=seed)

    def __call__(self, image: torch.Tensor) -> torch.Tensor:
        batch, single = _as_batch(image)
        with torch.no_grad():
            out = self.denoiser(batch)
        return out[0] if single else out

    def __repr__(self) -> str:
        return f"DenoiseTransform({self.denoiser.extra_repr()})"


class PrefilteredLookup:
    r"""Filtered values of one image at points, angles and scales chosen per call, prefiltered once.

    Parameters
    ----------
    decomposition : Decomposition2d
        The filter (a family: pass ``param`` per call).
    image : Tensor
        ``(C, H, W)`` or ``(1, C, H, W)`` floating image, prefiltered at construction.
    scale_range : float or (float, float)
        Scales the calls may ask for (``scale`` outside it raises); a float is a single scale.
    per_octave, backend
        As in :func:`~torch_ifd.ifd_filter2d`.

    Notes
    -----
    Call as ``lookup(points, angle=0.0, scale=None, param=None)`` with ``points`` ``(P, 2)`` holding
    ``(x, y)`` pixel coordinates (any real values; pixel centres at integers) and each of
    ``angle``, ``scale`` (default: the low end of ``scale_range``) and ``param`` a float or a
    ``(P,)`` tensor. Returns ``(C, P)``: the filter centred at each point, as
    :func:`~torch_ifd.planar.filter.sample_prefiltered`. Cost ``O(terms)`` per point, whatever the
    filter's size.

    The stack (``nbytes``) is held once; see the module notes for what a ``DataLoader`` worker
    copies. :meth:`prepare` builds the CPU kernels' channels-last copy now, e.g. in the parent before
    ``fork`` workers start, so that they share it.

    Examples
    --------
    >>> import torch, torch_ifd as ifd
    >>> from torch_ifd.transforms import PrefilteredLookup
    >>> dec = ifd.decompose2d(ifd.anisotropic_gaussian(6.0, 2.0), terms=16)
    >>> lookup = PrefilteredLookup(dec, torch.rand(3, 64, 64), scale_range=(0.5, 2.0))
    >>> lookup(torch.tensor([[10.0, 20.5], [31.0, 2.0]]), angle=0.3, scale=torch.tensor([0.5, 2.0])).shape
    torch.Size([3, 2])
    """

    def __init__(self, decomposition, image: torch.Tensor, scale_range: Range = 1.0, *,
                 per_octave: int = DEFAULT_PER_OCTAVE, backend: str = "auto") -> None:
        from ._backends import check_backend

        batch, _ = _as_batch(image)
        check_image(batch, "image")
        if batch.shape[0] != 1:
            raise ValueError(f"image must be one image, (C, H, W) or (1, C, H, W), got {tuple(image.shape)}")
        low, high = _check_range(scale_range, "scale_range", positive=True)
        self.decomposition = decomposition
        self.backend = check_backend(backend)
        with torch.no_grad():
            self.prefiltered: PrefilteredStack = prefilter_stack(batch, decomposition, (low, high),
                                                                 check_int(per_octave, "per_octave", minimum=1))
        self.default_scale = low

    @property
    def nbytes(self) -> int:
        """Bytes of the prefiltered stack."""
        return self.prefiltered.nbytes

    def prepare(self) -> "PrefilteredLookup":
        """Build the channels-last copy the CPU kernels read (done on first use otherwise). Returns ``self``."""
        if self.prefiltered.stack.device.type == "cpu":
            self.prefiltered.channels_last_numpy()
        return self

    def __call__(self, points: torch.Tensor, angle: Union[float, torch.Tensor] = 0.0,
                 scale: Optional[Union[float, torch.Tensor]] = None,
                 param: Optional[Union[float, torch.Tensor]] = None) -> torch.Tensor:
        if not isinstance(points, torch.Tensor) or points.dim() != 2 or points.shape[-1] != 2:
            raise ValueError(f"points must be a tensor of shape (P, 2) holding (x, y) pixels, "
                             f"got {getattr(points, 'shape', type(points).__name__)}")
        scale = self.default_scale if scale is None else scale
        per_point = [v[None] if isinstance(v, torch.Tensor) and v.dim() == 1 else v for v in (angle, scale, param)]
        with torch.no_grad():
            out = sample_prefiltered(self.prefiltered, self.decomposition, points[None], *per_point,
                                     backend=self.backend)
        return out[0]

    def __repr__(self) -> str:
        C, J, H, W = self.prefiltered.stack.shape[1:]
        return (f"PrefilteredLookup(channels={C}, size={W}x{H}, slices={J}, "
                f"scales=[{self.prefiltered.scale_min:g}, {self.prefiltered.scale_max:g}], backend={self.backend!r})")
