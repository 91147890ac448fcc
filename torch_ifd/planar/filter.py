r"""Spatially varying filtering with an isotropic filter decomposition (paper Eq. 3).

A decomposition writes a filter in its canonical frame as
:math:`g(y) \approx \sum_i w_i\, G_{\sigma_{l_i}}(y - d_i)` with unit-integral Gaussians
:math:`G_\sigma`. Rotating by :math:`R_\theta` and scaling by :math:`k` (keeping the integral,
:math:`g_k(y) = g(y/k)/k^2`) only moves and widens the isotropic kernels, so the correlation of an
image with the transformed filter at every pixel ``x`` is

.. math::

    F(x) = \sum_y f(y)\, g_{k(x)}\!\left(R_{\theta(x)}^{-1}(y - x)\right)
         \approx \sum_i w_i(x)\; (f \circledast G_{k(x)\sigma_{l_i}})\big(x + k(x) R_{\theta(x)} d_i\big),

``s`` lookups into a prefiltered stack, whatever the filter's size or shape. ``w_i(x)`` is the
weight vector of a filter *family* interpolated at a per-pixel fractional index ``param(x)``.

Three lookup paths compute the same sum:

* **shift** (angle, scale and param all constant): every term is a whole-image bilinear shift of
  one prefiltered slice, so the sum is a few strided axpys on slices, no gather at all;
* **numba** (CPU, no autograd needed): a fused kernel that computes each lookup position,
  reads 8 texels (bilinear in space, linear in log-scale) and accumulates, per output value;
* **torch** (any device, differentiable w.r.t. the image, ``angle``, ``scale`` and the weights):
  one 3D ``grid_sample`` per chunk of terms on the (slice, row, column) volume.

Two interpolations (``interpolation=``):

* ``"linear"`` (default): bilinear in space, linear in the slice coordinate. A bilinear read at
  sub-pixel ``p`` returns ``x^2`` as ``x^2 + frac(p)(1 - frac(p))``, and a slice mixed linearly in
  ``log sigma`` from two neighbours has a variance off by up to ~3% (``per_octave = 3``): the applied
  filter's second moments then depend on the per-pixel transform.
* ``"quadratic"``: exact on quadratic slices. Bilinear minus the curvature correction
  :math:`\phi(p_x)\,\tfrac12\delta_{xx} s + \phi(p_y)\,\tfrac12\delta_{yy} s`
  (:math:`\phi(t) = \mathrm{frac}(t)(1 - \mathrm{frac}(t))`, :math:`\delta_{xx}, \delta_{yy}` the
  second differences of the slice, themselves read bilinearly at ``p``: the interpolant stays
  continuous); on a scale space, three neighbouring slices mixed by quadratic interpolation in the
  variance (:func:`variance_taps`), which gives the Gaussian variance of the requested scale exactly
  instead of two slices mixed linearly in ``log sigma``. The applied filter's moments of order <= 2
  are then those of the lookups at exact positions, at every angle and scale
  (:mod:`torch_ifd.planar.moments`). Costs: 3x the texel reads per slice (the two curvature planes
  are interleaved with the stack's channels), 3 slices instead of 2 on a scale space, and 3x the
  stack's memory (measured times and accuracy: ``docs/measurements.rst``).

The work is split by responsibility: :mod:`~torch_ifd.planar.stack` (the prefiltered stack and
the terms the filter reads), :mod:`~torch_ifd.planar._lookup` (the three lookup paths),
:mod:`~torch_ifd.planar._plan` and :mod:`torch_ifd._tiling` (memory planning and tiling); this
module holds the functional API and the :class:`IFDFilter2d` module.

Conventions: images ``(B, C, H, W)``; pixel centres at integer coordinates; ``x`` along ``W``,
``y`` along ``H`` (down); ``angle`` rotates the filter's +x axis toward +y. Borders reflect about
the outermost pixel centres, for any reach (images smaller than the filter work).
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Tuple, Union

import torch
from torch import nn

from .._backends import check_backend, is_compiling, needs_autograd
from .._checks import (check_filter_scale, check_finite, check_image, check_int, check_scalar_or_map, check_tensor,
                       shares_memory)
from .._state import StatefulModule, apply_to_container
from .._tiling import map_tiles
# (DEFAULT_CHUNK_BYTES, DEFAULT_MAX_MEMORY, MAX_PER_OCTAVE, variance_taps and check_interpolation lived here
# before the split and stay importable from this module)
from ._lookup import (DEFAULT_CHUNK_BYTES, LookupTerms, Transform, check_param, check_weights, lookup_terms,  # noqa: F401
                      reduced_angle, shift_taps, variance_taps)
from ._ops import lookup, shift_filter  # the lookups, through the custom ops while torch.compile traces
from ._plan import DEFAULT_MAX_MEMORY, LOOKUP_BAND_PIXELS, tile_plan  # noqa: F401
from .decomposition import INTERPOLATIONS, check_interpolation  # noqa: F401
from .stack import (COMPUTE_DTYPES, DEFAULT_PER_OCTAVE, MAX_PER_OCTAVE, FilterTerms, PrefilteredStack,  # noqa: F401
                    check_scale_in_range, compute_stack, curvature_planes, prefilter_stack, value_range)

__all__ = [
    "INTERPOLATIONS",
    "curvature_planes",
    "PrefilteredStack",
    "prefilter_stack",
    "filter_prefiltered",
    "sample_prefiltered",
    "ifd_filter2d",
    "IFDFilter2d",
]

ScalarOrMap = Union[float, torch.Tensor]


# --------------------------------------------------------------------------------------------
# public functional API
# --------------------------------------------------------------------------------------------
def filter_prefiltered(
    pre: PrefilteredStack,
    decomposition,
    angle: ScalarOrMap = 0.0,
    scale: ScalarOrMap = 1.0,
    param: Optional[ScalarOrMap] = None,
    *,
    weights: Optional[torch.Tensor] = None,
    backend: str = "auto",
    max_chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    interpolation: str = "linear",
) -> torch.Tensor:
    """Apply a decomposed filter to an already prefiltered image (see :func:`ifd_filter2d`).

    ``weights`` overrides ``decomposition.weights`` (same shape), e.g. a learnable parameter;
    ``interpolation`` is ``"linear"`` or ``"quadratic"`` (see :func:`ifd_filter2d`).
    """
    quadratic = check_interpolation(interpolation)
    return _filter_region(pre, decomposition, Transform(angle, scale, param), weights=weights,
                          backend=check_backend(backend), max_chunk_bytes=max_chunk_bytes, quadratic=quadratic)


def _filter_region(pre: PrefilteredStack, decomposition, transform: Transform, *, weights, backend: str,
                   max_chunk_bytes: int, region: Optional[Tuple[int, int, int, int]] = None,
                   quadratic: bool = False) -> torch.Tensor:
    """:func:`filter_prefiltered` on the pixels ``region = (y0, x0, h, w)`` of the stack only (all by
    default); the maps then cover the region, ``(B|1, 1, h, w)``. Returns ``(B, C, h, w)``."""
    pre = compute_stack(pre)
    stack = pre.stack
    B, C, J, H, W = stack.shape
    y0, x0, h, w = (0, 0, H, W) if region is None else region
    like = stack[:, :1, 0, y0:y0 + h, x0:x0 + w]  # (B, 1, h, w) view for validation of the maps
    terms = lookup_terms(pre, decomposition, weights, quadratic)
    angle = reduced_angle(check_scalar_or_map(transform.angle, "angle", like))
    scale = check_scalar_or_map(transform.scale, "scale", like, positive=True)
    transform = Transform(angle, scale, check_param(transform.param, terms.num_members, like))
    check_scale_in_range(scale, pre)
    if transform.is_constant:  # spatially constant transform: whole-image shifts
        out = shift_filter(pre, terms, transform, backend=backend, quadratic=quadratic)
        return pre.cast_output(out[:, :, y0:y0 + h, x0:x0 + w])
    return pre.cast_output(_filter_bands(pre, transform, terms, (y0, x0, h, w), backend=backend,
                                         max_chunk_bytes=max_chunk_bytes, quadratic=quadratic))


def _filter_bands(pre: PrefilteredStack, transform: Transform, terms: LookupTerms, region, *, backend: str,
                  max_chunk_bytes: int, quadratic: bool) -> torch.Tensor:
    """Per-pixel lookups on ``region`` in bands of about ``LOOKUP_BAND_PIXELS``: the per-pixel
    coordinates of the lookups (some 26 values a pixel) then stay bounded whatever the image size."""
    stack = pre.stack
    B, C = stack.shape[:2]
    y0, x0, h, w = region
    rows = max(16, LOOKUP_BAND_PIXELS // max(w, 1) // 16 * 16)
    out = None
    for r0 in range(0, h, rows):
        r = min(rows, h - r0)
        cx = torch.arange(x0, x0 + w, dtype=stack.dtype, device=stack.device).repeat(r).view(1, r * w)
        cy = torch.arange(y0 + r0, y0 + r0 + r, dtype=stack.dtype, device=stack.device).repeat_interleave(w).view(1, r * w)
        band = transform.crop(r0, 0, r, w)
        part = lookup(pre, cx, cy, band, terms, backend=backend, max_chunk_bytes=max_chunk_bytes,
                      grad_inputs=band.values(), tile_hw=(r, w), quadratic=quadratic,
                      origin=(y0 + r0, x0)).reshape(B, C, r, w)
        if r == h:
            return part
        if out is None:
            out = part.new_empty(B, C, h, w)
        out[:, :, r0:r0 + r] = part
    return out


def _check_points(points, B: int, device) -> torch.Tensor:
    check_tensor(points, "points")
    if not points.is_floating_point():
        raise TypeError(f"points must have a floating dtype, got {points.dtype}")
    if points.dim() != 3 or points.shape[-1] != 2 or points.shape[0] not in (1, B):
        raise ValueError(f"points must have shape ({B}, P, 2) holding (x, y) pixels, got {tuple(points.shape)}")
    if points.device != device:
        raise ValueError(f"points is on device {points.device} but the prefiltered image is on {device}")
    check_finite(points, "points")
    return points


def _point_values(v, name: str, like: torch.Tensor, positive: bool = False):
    """A float or (B, P) per-point value, validated and returned as a (B|1, 1, P, 1) map (or a float)."""
    B, Np = like.shape[0], like.shape[2]
    if isinstance(v, torch.Tensor) and v.dim() == 2:
        v = v.reshape(v.shape[0], 1, v.shape[1], 1)
    elif isinstance(v, torch.Tensor) and v.dim() != 0:
        raise ValueError(f"{name} must be a float or a tensor of shape ({B}, {Np}), got shape {tuple(v.shape)}")
    return check_scalar_or_map(v, name, like, positive=positive)


def sample_prefiltered(
    pre: PrefilteredStack,
    decomposition,
    points: torch.Tensor,
    angle: Union[float, torch.Tensor] = 0.0,
    scale: Union[float, torch.Tensor] = 1.0,
    param: Optional[Union[float, torch.Tensor]] = None,
    *,
    weights: Optional[torch.Tensor] = None,
    backend: str = "auto",
    max_chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    interpolation: str = "linear",
) -> torch.Tensor:
    """Filtered values at arbitrary points.

    Parameters
    ----------
    pre : PrefilteredStack
    decomposition : Decomposition2d
    points : Tensor, shape (B, P, 2), ``(x, y)`` pixel coordinates (any real values)
    angle, scale, param : float or Tensor of shape (B, P) (batch 1 broadcasts)
    weights, backend, max_chunk_bytes, interpolation : as in :func:`ifd_filter2d`

    Returns
    -------
    Tensor, shape (B, C, P)
    """
    backend = check_backend(backend)
    quadratic = check_interpolation(interpolation)
    pre = compute_stack(pre)
    stack = pre.stack
    points = _check_points(points, stack.shape[0], stack.device)
    # per-point values are validated as (B, 1, P, 1) maps, the layout check_scalar_or_map knows
    like = points.new_empty(stack.shape[0], 1, points.shape[1], 1)
    angle = reduced_angle(_point_values(angle, "angle", like))
    scale = _point_values(scale, "scale", like, positive=True)
    terms = lookup_terms(pre, decomposition, weights, quadratic)
    if param is not None:
        param = check_param(_point_values(param, "param", like), terms.num_members, like)
    if points.shape[1] == 0:  # nothing to sample (the lookups and range checks need points)
        return pre.cast_output(stack.new_zeros(stack.shape[0], stack.shape[1], 0))
    check_scale_in_range(scale, pre)
    cx, cy = points[..., 0].to(stack.dtype), points[..., 1].to(stack.dtype)
    out = lookup(pre, cx, cy, Transform(angle, scale, param), terms, backend=backend, max_chunk_bytes=max_chunk_bytes,
                 grad_inputs=(points, angle, scale, param), quadratic=quadratic)
    return pre.cast_output(out)


def ifd_filter2d(
    image: torch.Tensor,
    decomposition,
    angle: ScalarOrMap = 0.0,
    scale: ScalarOrMap = 1.0,
    param: Optional[ScalarOrMap] = None,
    *,
    weights: Optional[torch.Tensor] = None,
    per_octave: int = DEFAULT_PER_OCTAVE,
    backend: str = "auto",
    max_chunk_bytes: int = DEFAULT_CHUNK_BYTES,
    max_memory: Optional[int] = None,
    interpolation: str = "linear",
    out: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    r"""Filter an image with a decomposed filter, transformed differently at every pixel.

    Computes :math:`F(x) = \sum_i w_i(x)\,(f \circledast G_{k(x)\sigma_{l_i}})(x + k(x) R_{\theta(x)} d_i)`
    (paper Eq. 3): the correlation of ``image`` with the filter rotated by ``angle`` and scaled by
    ``scale`` (integral preserved) at each pixel.

    Parameters
    ----------
    image : Tensor, shape (B, C, H, W), float32 or float64
    decomposition : Decomposition2d, from :func:`decompose2d` or :func:`decompose2d_family`
    angle : float or Tensor of shape (B, 1, H, W), radians; rotates the filter's +x axis toward +y
    scale : float or Tensor of shape (B, 1, H, W), > 0; multiplies all lengths of the filter
    param : float or Tensor of shape (B, 1, H, W), optional; fractional index into a family's
        members (weights interpolated linearly), in ``[0, P - 1]``
    weights : Tensor, optional; replaces ``decomposition.weights`` (same shape), e.g. learnable
    per_octave : int, scale-space slices per octave when ``scale`` is a map (default 3, at most 64)
    backend : {"auto", "torch", "numba"}; ``auto`` uses the fused numba kernel on the CPU when no
        gradient is needed and the differentiable torch path otherwise
    max_chunk_bytes : int, bound on the temporary memory of one chunk of lookups (torch path)
    max_memory : int, optional; bound (bytes) on the working memory of one pass (default
        :data:`DEFAULT_MAX_MEMORY`, 512 MiB); an image that needs more is filtered in tiles
    interpolation : {"linear", "quadratic"}; how the stack is read between pixels and slices.
        ``"quadratic"`` is exact on quadratic slices, so a filter fitted for it
        (``decompose2d(..., interpolation="quadratic")``) keeps its moments of order <= 2, hence
        its exactness on quadratic images, at every per-pixel angle and scale; it reads 3x the
        texels and holds 3x the stack (see the module notes)
    out : Tensor, optional; where to write the result: shape (B, C, H, W), the image's dtype and
        device, any strides. It may be ``image`` itself (filtered in place) but must not otherwise
        share memory with the image or the maps. Not differentiable (like PyTorch's ``out=``)

    Returns
    -------
    Tensor, shape (B, C, H, W); ``out`` when given

    Notes
    -----
    Tiling: when the prefiltered stack, its FFT temporaries and the lookup coordinates of one pass
    would exceed ``max_memory``, the image is cut into square tiles, each prefiltered from a crop
    with a margin of the filter's reach (``k_max max|d_i|`` plus the blur reach of the widest
    slice) over the same scale range as the whole image, and looked up on its own pixels. The
    result equals one pass up to float rounding of the FFTs (about 1e-7 relative in float32);
    only the inputs, the output and one tile's working memory are held at once. ``out=image``
    saves the output's memory too: tiles are written as they are done, and the original values
    that later tiles' margins read are kept aside (a margin of rows across the image and one of
    columns beside the tile, beyond the inputs); measured peaks are in ``docs/measurements.rst``.

    Batches: samples whose scale maps span different ranges are filtered one by one, each on a
    scale space for its own range, so a sample's result does not depend on the rest of the batch.

    Cost: prefiltering ``b`` FFT/separable blurs (a constant scale) or
    ``Q (log2(sigma_max k_max / (sigma_min k_min))) + 1`` (a scale map), then ``s`` lookups per output
    value of 4 texels (constant scale on a slice) or 8 texels. Peak memory: the stack,
    ``B C J H W`` values, plus on the torch path at most ``max_chunk_bytes`` of temporaries
    (chunks of terms), plus the output; the numba path needs no temporaries beyond ``(B, H W)``
    coordinate maps and a channels-last copy of the stack.

    Gradients: with respect to the image, ``angle``, ``scale``, ``param`` and ``weights`` (torch
    path, taken automatically when one is needed). The scale space is anchored at ``min(scale)``
    and spans up to ``max(scale)``; that anchor is a discretisation choice held fixed (no gradient
    flows through it), so the gradient is that of the filter on a fixed stack,
    ``filter_prefiltered(prefilter_stack(image, dec, (min, max)), ...)``. Finite differences that
    move the extreme pixels of a scale map also move the anchor and differ by the interpolation
    error of the scale space. Forward-mode AD works for constant transforms (the shift path);
    per-pixel maps need ``grid_sample``, which has no forward derivative in PyTorch.

    Half and bfloat16 images are computed in float32 and the result cast back. Images holding
    NaN or Inf raise ``ValueError``: the Fourier-domain prefilter would spread one bad pixel over
    its whole channel (:func:`torch_ifd.planar.gaussian_stack`).
    """
    check_image(image, "image")
    backend = check_backend(backend)
    quadratic = check_interpolation(interpolation)
    per_octave = check_int(per_octave, "per_octave", minimum=1, maximum=MAX_PER_OCTAVE)
    max_memory = DEFAULT_MAX_MEMORY if max_memory is None else check_int(max_memory, "max_memory", minimum=1)
    in_place = out is not None and _check_out(out, image, angle=angle, scale=scale, param=param, weights=weights)
    scale_v = check_scalar_or_map(scale, "scale", _like(image, scale), positive=True)  # its range picks the slices
    check_filter_scale(scale_v, "scale")
    if weights is not None:  # before the prefiltering, not in the lookups after it
        check_weights(weights, decomposition.weights)
    options = dict(weights=weights, backend=backend, max_chunk_bytes=max_chunk_bytes, quadratic=quadratic)
    if isinstance(scale_v, torch.Tensor) and scale_v.shape[0] > 1 and not is_compiling():
        lo, hi = scale_v.detach().amin((1, 2, 3)), scale_v.detach().amax((1, 2, 3))
        if bool((lo != lo[0]).any() or (hi != hi[0]).any()):
            # samples with different scale ranges get their own scale space, so that a sample's
            # result does not depend on the rest of the batch
            parts = [
                ifd_filter2d(image[b:b + 1], decomposition, _sample(angle, b), scale_v[b:b + 1], _sample(param, b),
                             weights=weights, per_octave=per_octave, backend=backend, max_chunk_bytes=max_chunk_bytes,
                             max_memory=max_memory, interpolation=interpolation,
                             out=None if out is None else out[b:b + 1])
                for b in range(image.shape[0])
            ]
            return torch.cat(parts) if out is None else out
    scale_range = value_range(scale_v)
    transform = Transform(angle, scale, param)
    plan = None if is_compiling() else tile_plan(image, decomposition, scale_range, per_octave, max_memory, quadratic)
    if plan is None:
        pre = prefilter_stack(image, decomposition, scale_range, per_octave)
        result = _filter_region(pre, decomposition, transform, **options)
        return result if out is None else out.copy_(result)
    tile, halo = plan

    def filter_tile(crop: torch.Tensor, t) -> torch.Tensor:
        # each tile is prefiltered from its crop over the same scale range as the whole image and
        # looked up on its own pixels only
        pre = prefilter_stack(crop, decomposition, scale_range, per_octave)
        region = (t.y0 - t.wy0, t.x0 - t.wx0, t.h, t.w)
        return _filter_region(pre, decomposition, transform.crop(t.y0, t.x0, t.h, t.w), region=region, **options)

    return map_tiles(filter_tile, image, tile, halo, out=out, in_place=in_place)


def _check_out(out, image: torch.Tensor, **inputs) -> bool:
    """Validate ``ifd_filter2d``'s ``out``; True when it is ``image`` itself (filter in place)."""
    check_tensor(out, "out")
    if tuple(out.shape) != tuple(image.shape) or out.dtype != image.dtype or out.device != image.device:
        raise ValueError(f"out must have the image's shape {tuple(image.shape)}, dtype {image.dtype} and device "
                         f"{image.device}, got shape {tuple(out.shape)}, dtype {out.dtype}, device {out.device}")
    if needs_autograd([image, out, *inputs.values()]):
        raise ValueError("out= does not support automatic differentiation (an input requires grad, or out does); "
                         "call without out=, or under torch.no_grad()")
    for name, value in inputs.items():
        if shares_memory(out, value):
            raise ValueError(f"out must not share memory with {name}: the filter reads it while out is written")
    if not shares_memory(out, image):
        return False
    if out.data_ptr() != image.data_ptr() or out.stride() != image.stride():
        raise ValueError("out shares memory with image but is not image itself: pass out=image to filter in place, "
                         "or a tensor of its own")
    return True


def _like(image: torch.Tensor, value) -> torch.Tensor:
    """A (B, 1, H, W) stand-in for ``image`` in the dtype of the map ``value`` (no memory): the map
    is validated without a full-size cast, which a tiled pass does per tile."""
    B, _, H, W = image.shape
    dtype = value.dtype if isinstance(value, torch.Tensor) and value.is_floating_point() else image.dtype
    return torch.empty((), dtype=dtype, device=image.device).expand(B, 1, H, W)


def _sample(value, b: int):
    """Sample ``b`` of a per-pixel map (a batch-1 map or a float serves every sample)."""
    if isinstance(value, torch.Tensor) and value.dim() == 4 and value.shape[0] > 1:
        return value[b:b + 1]
    return value


# --------------------------------------------------------------------------------------------
# module
# --------------------------------------------------------------------------------------------
class IFDFilter2d(StatefulModule):
    r"""A decomposed 2D filter applied with per-pixel angle, scale and (for families) profile.

    Parameters
    ----------
    decomposition : Decomposition2d
    learnable_weights : bool, default False; make the weights an ``nn.Parameter`` so the layer
        can learn a large anisotropic kernel at O(s) cost per pixel
    per_octave : int, scale-space slices per octave for per-pixel scale maps (default 3, at most 64)
    backend : {"auto", "torch", "numba"}
    max_chunk_bytes : int, temporary-memory bound of the torch lookup path
    max_memory : int, optional; working-memory bound (bytes) of one pass of the layer, above which
        it filters in tiles (default :data:`DEFAULT_MAX_MEMORY`; see :func:`ifd_filter2d`)
    interpolation : {"linear", "quadratic"}, how the lookups read the stack (see :func:`ifd_filter2d`)

    Notes
    -----
    Calling the layer: ``layer(image, angle=0.0, scale=1.0, param=None, *, out=None)`` with ``image`` ``(B, C, H, W)``
    float and ``angle`` (radians), ``scale`` (> 0) and ``param`` each a float or a ``(B, 1, H, W)`` map;
    ``out=image`` filters in place for inference (see :func:`ifd_filter2d`).
    ``param`` selects the profile of a *family* (:func:`decompose2d_family` with ``P`` members):
    it is a fractional **member index** in ``[0, P - 1]`` (weights interpolated linearly between
    neighbouring members), not a ``[0, 1]`` fraction; a ``0..1`` map only blends the first two
    members. It is ignored for a single filter. ``prefilter`` + ``filter`` split the work;
    ``sample`` evaluates at arbitrary points. See :func:`ifd_filter2d` for the maths.

    ``.to(device)`` moves everything, the prefiltered stack included; ``.half()`` / ``.double()``
    keep the float64 tables of the decomposition (cast at use), and half/bfloat16 images are
    computed in float32 and cast back. ``state_dict()`` holds the weights and the offsets, levels
    and level sigmas that identify the decomposition; loading a state of another decomposition
    raises.

    Examples
    --------
    >>> import torch, torch_ifd as ifd
    >>> dec = ifd.decompose2d(ifd.anisotropic_gaussian(8.0, 2.0), terms=32)
    >>> layer = ifd.IFDFilter2d(dec)
    >>> img = torch.rand(1, 3, 64, 64)
    >>> layer(img, angle=0.5).shape
    torch.Size([1, 3, 64, 64])
    """

    def __init__(
        self,
        decomposition,
        learnable_weights: bool = False,
        per_octave: int = DEFAULT_PER_OCTAVE,
        backend: str = "auto",
        max_chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        max_memory: Optional[int] = None,
        interpolation: str = "linear",
    ) -> None:
        """Build the layer from a decomposition; the parameters are described in the class docstring."""
        super().__init__()
        check_interpolation(interpolation)
        self.interpolation = interpolation
        terms = FilterTerms.of(decomposition)
        w, offsets, levels, sigmas = terms.weights, terms.offsets, terms.levels, terms.level_sigmas
        self.decomposition = decomposition
        self.per_octave = check_int(per_octave, "per_octave", minimum=1, maximum=MAX_PER_OCTAVE)
        self.backend = check_backend(backend)
        self.max_chunk_bytes = check_int(max_chunk_bytes, "max_chunk_bytes", minimum=1)
        self.max_memory = None if max_memory is None else check_int(max_memory, "max_memory", minimum=1)
        self.is_family = w.shape[0] > 1
        # persistent: they identify the decomposition the weights belong to (checked on load)
        self.register_buffer("offsets", offsets.detach().clone().to(torch.float64))
        self.register_buffer("levels", levels.detach().clone())
        self.register_buffer("level_sigmas", sigmas.detach().clone().to(torch.float64))
        # the same as Python floats: the prefilter's structure depends on them, and under
        # torch.compile a value read from a buffer is data-dependent (loading a state of other
        # level sigmas raises, so they never change)
        self._sigma_values = tuple(float(v) for v in self.level_sigmas)
        w = w.detach().clone()
        if learnable_weights:
            self.weights = nn.Parameter(w.to(torch.get_default_dtype()))
        else:
            self.register_buffer("weights", w.to(torch.float64))
        # the prefiltered stack is a (non-persistent) buffer so that .to(device) moves it along;
        # the rest of its container follows in _apply
        self.register_buffer("prefiltered_stack", None, persistent=False)
        self._pre: Optional[PrefilteredStack] = None

    _float64_buffers = ("offsets", "level_sigmas", "weights")  # fixed weights too; learnable ones follow the dtype

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse)
        dec = self.decomposition  # the user's object, kept for reference: only its device follows
        if hasattr(dec, "to"):
            self.decomposition = dec.to(device=self.offsets.device)
        elif dataclasses.is_dataclass(dec):
            self.decomposition = apply_to_container(dec, fn, keep_dtype=True)
        if self._pre is not None and self.prefiltered_stack is not None:
            rest = apply_to_container(self._pre.with_stack(self.prefiltered_stack[:0]), fn, keep_dtype=True)
            out_dtype = None if self.prefiltered_stack.dtype in COMPUTE_DTYPES else self.prefiltered_stack.dtype
            self._pre = rest.with_stack(self.prefiltered_stack, output_dtype=out_dtype)
        return self

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        for name in ("offsets", "levels", "level_sigmas"):
            theirs, ours = state_dict.get(prefix + name), getattr(self, name)
            if theirs is not None and (theirs.shape != ours.shape or not torch.equal(theirs.to(ours), ours)):
                raise ValueError(
                    f"the state holds the {name} of another decomposition ({name} shape {tuple(theirs.shape)}, "
                    f"this layer's {tuple(ours.shape)}, values differ): build the layer from the decomposition "
                    f"the state was saved with"
                )
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)

    # the module's own view of the decomposition, so .to(device) moves everything
    def _dec(self) -> FilterTerms:
        return FilterTerms(self.weights, self.offsets, self.levels, self.level_sigmas,
                           getattr(self, "_sigma_values", None))

    def forward(
        self,
        image: torch.Tensor,
        angle: ScalarOrMap = 0.0,
        scale: ScalarOrMap = 1.0,
        param: Optional[ScalarOrMap] = None,
        *,
        out: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """Prefilter ``image`` and filter it; see :func:`ifd_filter2d` (``out=image`` filters in
        place, without autograd). Returns (B, C, H, W)."""
        check_image(image, "image")
        if image.device != self.offsets.device:
            raise ValueError(f"image is on device {image.device} but the layer is on {self.offsets.device}; call layer.to(device)")
        return ifd_filter2d(
            image, self._dec(), angle, scale, param, weights=self.weights,
            per_octave=self.per_octave, backend=self.backend, max_chunk_bytes=self.max_chunk_bytes,
            max_memory=self.max_memory, interpolation=self.interpolation, out=out,
        )

    def prefilter(self, image: torch.Tensor, scale_range: Union[float, Tuple[float, float]] = 1.0) -> PrefilteredStack:
        """Prefilter once for later :meth:`filter` / :meth:`sample` calls at scales in ``scale_range``."""
        check_image(image, "image")
        if image.device != self.offsets.device:
            raise ValueError(f"image is on device {image.device} but the layer is on {self.offsets.device}; call layer.to(device)")
        self._pre = prefilter_stack(image, self._dec(), scale_range, self.per_octave)
        self.prefiltered_stack = self._pre.stack
        return self._pre

    @property
    def prefiltered(self) -> Optional[PrefilteredStack]:
        """The stack stored by :meth:`prefilter` (None before)."""
        return self._need_pre() if self._pre is not None else None

    def _need_pre(self) -> PrefilteredStack:
        if self._pre is None or self.prefiltered_stack is None:
            raise RuntimeError("call layer.prefilter(image) before layer.filter(...) or layer.sample(...)")
        if self._pre.stack is not self.prefiltered_stack:  # the buffer was reassigned
            self._pre = self._pre.with_stack(self.prefiltered_stack)
        return self._pre

    def filter(self, angle: ScalarOrMap = 0.0, scale: ScalarOrMap = 1.0, param: Optional[ScalarOrMap] = None) -> torch.Tensor:
        """Filter the prefiltered image, O(s) per pixel. Returns (B, C, H, W)."""
        return filter_prefiltered(
            self._need_pre(), self._dec(), angle, scale, param, weights=self.weights,
            backend=self.backend, max_chunk_bytes=self.max_chunk_bytes, interpolation=self.interpolation,
        )

    def sample(self, points: torch.Tensor, angle=0.0, scale=1.0, param=None) -> torch.Tensor:
        """Filtered values at ``points`` (B, P, 2) as (x, y) pixels; angle/scale/param floats or (B, P). Returns (B, C, P)."""
        return sample_prefiltered(
            self._need_pre(), self._dec(), points, angle, scale, param, weights=self.weights,
            backend=self.backend, max_chunk_bytes=self.max_chunk_bytes, interpolation=self.interpolation,
        )

    def extra_repr(self) -> str:
        P, s = self.weights.shape
        return (f"terms={s}, members={P}, levels={self.level_sigmas.numel()}, backend={self.backend!r}, "
                f"interpolation={self.interpolation!r}")
