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
  stack's memory; measured (``benchmarks/bench_filter2d.py``, 64 terms, 512 x 512 RGB) 2.3x the
  time of bilinear lookups on the numba gather, 3.9x on the shift path, 7.9x on the torch path,
  and 85.5 instead of 75.8 dB against the exact filter, each with the fit made for it.

Conventions: images ``(B, C, H, W)``; pixel centres at integer coordinates; ``x`` along ``W``,
``y`` along ``H`` (down); ``angle`` rotates the filter's +x axis toward +y. Borders reflect about
the outermost pixel centres, for any reach (images smaller than the filter work).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import List, Optional, Tuple, Union

import numpy as np
import torch
from torch import nn

from .._backends import check_backend, is_compiling, needs_autograd, tile_order, to_numpy, use_numba
from .._checks import (check_filter_scale, check_finite, check_image, check_int, check_real, check_scalar_or_map,
                       check_tensor, shares_memory)
from .._state import StatefulModule, apply_to_container
from ._lookup_numba import gather_image, gather_points, shift_accumulate
from .moments import sampled_gaussian_variance
from .prefilter import gaussian_stack, reflect_pad, reflect_range, scale_space_sigmas, stack_alignment, stack_reach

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

#: default bound on the temporary memory of one chunk of lookups (torch path), bytes
DEFAULT_CHUNK_BYTES = 256 * 2**20
#: default number of scale-space slices per octave of scale (see :mod:`.prefilter`)
DEFAULT_PER_OCTAVE = 3
#: largest ``per_octave``: the interpolation error is far below any fit's beyond 8 (75 dB at 4),
#: while the stack grows linearly with it
MAX_PER_OCTAVE = 64
#: pixels per band of lookups: bounds their per-pixel coordinates (about 26 values a pixel)
LOOKUP_BAND_PIXELS = 2**20
#: default bound on the working memory of one pass of :func:`ifd_filter2d` (prefiltered stack, its
#: FFT temporaries, lookup coordinates), bytes; larger images are filtered in tiles
DEFAULT_MAX_MEMORY = 512 * 2**20
#: dtypes the lookups compute in; half and bfloat16 inputs are computed in float32 and cast back
_COMPUTE_DTYPES = (torch.float32, torch.float64)
#: lookup interpolations (see the module notes)
INTERPOLATIONS = ("linear", "quadratic")


def check_interpolation(interpolation) -> bool:
    """Validate ``interpolation``; True for ``"quadratic"``."""
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    return interpolation == "quadratic"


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


def variance_taps(slice_var: torch.Tensor, target: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    r"""Slices ``j, j + 1, j + 2`` of a scale space and their weights, mixing them into the variance ``target``.

    ``slice_var`` (J,) ascending variances of the slices; ``target`` any shape, clamped to their range.
    The weights are the Lagrange weights of quadratic interpolation in the variance on the three
    slices from the one below ``target`` (the last three at the top; two slices when ``J = 2``):
    they sum to 1 and give the variance ``target`` and the squared variance ``target^2`` exactly, so
    the mixed Gaussians have the requested second moments (quadratic lookups stay exact) and, for
    the fourth, those of a Gaussian. Measured on ``camera()``, one slice of sigma 1.5-9.5 px at
    3 slices per octave: 2-6 dB closer to the exact blur than two slices mixed linearly in
    ``log sigma``, which were 3-6 dB closer than two mixed linearly in the variance. The weights are
    continuous in ``target`` (a unit vector at each slice) and differentiable w.r.t. it.

    Returns
    -------
    j : Tensor, int64, the shape of ``target``
    weights : Tensor, ``target.shape + (3,)``
    """
    J = slice_var.numel()
    x = torch.minimum(torch.maximum(target, slice_var[0]), slice_var[-1])
    j = (torch.searchsorted(slice_var, x.detach().contiguous()) - 1).clamp(0, max(J - 3, 0))
    if J == 2:
        t = (x - slice_var[0]) / (slice_var[1] - slice_var[0])
        return j, torch.stack([1 - t, t, torch.zeros_like(t)], -1)
    va, vb, vc = slice_var[j], slice_var[j + 1], slice_var[j + 2]
    return j, torch.stack([(x - vb) * (x - vc) / ((va - vb) * (va - vc)),
                           (x - va) * (x - vc) / ((vb - va) * (vb - vc)),
                           (x - va) * (x - vb) / ((vc - va) * (vc - vb))], -1)


def _variances(pre: "PrefilteredStack", decomposition) -> Optional[Tuple[torch.Tensor, torch.Tensor]]:
    """(slice variances (J,), term variances (s,)) of the sampled prefilter Gaussians, float64 on
    the CPU, when ``pre`` is a scale space (quadratic lookups then mix slices by variance), else None."""
    if len(pre.sigmas) < 2 or pre.scale_max <= pre.scale_min * (1 + 1e-9):
        return None
    _, _, levels, level_sigmas = _terms(decomposition)
    slice_var = sampled_gaussian_variance(torch.tensor(pre.sigmas, dtype=torch.float64))
    term_var = sampled_gaussian_variance(level_sigmas.detach().cpu().to(torch.float64))[levels.cpu()]
    return slice_var, term_var


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    return dtype if dtype in _COMPUTE_DTYPES else torch.float32


# --------------------------------------------------------------------------------------------
# the decomposition's terms
# --------------------------------------------------------------------------------------------
def _terms(decomposition) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(weights (P, s), offsets (s, 2), levels (s,), level_sigmas (b,)) of a decomposition."""
    for attr in ("weights", "offsets", "levels", "level_sigmas"):
        if not hasattr(decomposition, attr):
            raise TypeError(
                f"decomposition must be a Decomposition2d (from decompose2d or decompose2d_family), "
                f"got {type(decomposition).__name__} without .{attr}"
            )
    w = decomposition.weights
    w = w.reshape(1, -1) if w.dim() == 1 else w
    return w, decomposition.offsets, decomposition.levels.long(), decomposition.level_sigmas


# --------------------------------------------------------------------------------------------
# prefiltering
# --------------------------------------------------------------------------------------------
@dataclass
class PrefilteredStack:
    r"""Gaussian responses of an image, ready for IFD lookups.

    The slice coordinate of level ``l`` at filter scale ``k`` is
    :math:`z = \text{level\_offsets}[l] + Q \log_2(k / k_\text{ref})`; lookups interpolate
    linearly between neighbouring slices.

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
    _channels_last: Optional[np.ndarray] = None
    output_dtype: Optional[torch.dtype] = None
    _quadratic_channels_last: Optional[np.ndarray] = None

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

    #: fields that cache copies of the stack (derived from it, rebuilt on first use)
    _CACHES = ("_channels_last", "_quadratic_channels_last")

    def with_stack(self, stack: torch.Tensor, **changes) -> "PrefilteredStack":
        """A copy holding ``stack`` (and the other ``changes``), without the caches of the old stack."""
        return dataclasses.replace(self, stack=stack, **dict.fromkeys(self._CACHES), **changes)

    def __getstate__(self):
        # the numpy copies of the stack are caches: pickling them (torch.save, deepcopy, DataLoader
        # workers started by spawn) would write a second copy of the stack
        return {**self.__dict__, **dict.fromkeys(self._CACHES)}


def _scale_range(scale: ScalarOrMap) -> Tuple[float, float]:
    """(min, max) of a float or map: two host syncs (and, under ``torch.compile``, a graph break)."""
    if isinstance(scale, torch.Tensor):
        return float(scale.detach().min()), float(scale.detach().max())
    return float(scale), float(scale)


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
    out_dtype = None if image.dtype in _COMPUTE_DTYPES else image.dtype  # cast outputs back to half/bfloat16
    image = image.to(_compute_dtype(image.dtype))
    _, _, _, level_sigmas = _terms(decomposition)
    per_octave = check_int(per_octave, "per_octave", minimum=1, maximum=MAX_PER_OCTAVE)
    if isinstance(scale_range, (tuple, list)):
        if len(scale_range) != 2:
            raise ValueError(f"scale_range must be a float or a (min, max) pair, got {scale_range!r}")
        kmin = check_real(scale_range[0], "scale_range[0]", minimum=0.0, strict_minimum=True)
        kmax = check_real(scale_range[1], "scale_range[1]", minimum=0.0, strict_minimum=True)
        if kmax < kmin:
            raise ValueError(f"scale_range must be (min, max) with min <= max, got {scale_range!r}")
    else:
        kmin = kmax = check_real(scale_range, "scale_range", minimum=0.0, strict_minimum=True)
    check_filter_scale(kmax, "scale_range")
    sigmas, offsets, scale_ref = _stack_sigmas(level_sigmas, kmin, kmax, per_octave)
    return PrefilteredStack(gaussian_stack(image, sigmas), sigmas, offsets, float(per_octave), scale_ref, kmin, kmax,
                            output_dtype=out_dtype)


def _stack_sigmas(level_sigmas: torch.Tensor, kmin: float, kmax: float, per_octave: int):
    """(slice sigmas, level offsets (b,) float64, scale_ref) of the stack for scales in ``[kmin, kmax]``:
    the ``b`` exact blurs for one scale, else the scale space."""
    ls = [float(s) for s in level_sigmas.detach().cpu()]
    if kmax <= kmin * (1 + 1e-9):
        return [s * kmin for s in ls], torch.arange(len(ls), dtype=torch.float64), kmin
    sigmas, offs = scale_space_sigmas(ls, kmin, kmax, per_octave)
    return sigmas, torch.tensor(offs, dtype=torch.float64), 1.0


# --------------------------------------------------------------------------------------------
# argument handling
# --------------------------------------------------------------------------------------------
def _check_scale_in_range(scale: ScalarOrMap, pre: PrefilteredStack) -> None:
    if is_compiling():  # data-dependent: skipped while dynamo traces (as kornia does)
        return
    lo, hi = _scale_range(scale)
    tol = 1e-6
    if lo < pre.scale_min * (1 - tol) or hi > pre.scale_max * (1 + tol):
        raise ValueError(
            f"scale must lie in the range the image was prefiltered for, "
            f"[{pre.scale_min:g}, {pre.scale_max:g}], got values in [{lo:g}, {hi:g}]; "
            f"pass scale_range=({lo:g}, {hi:g}) (or wider) to prefilter"
        )


def _reduced_angle(angle: ScalarOrMap) -> ScalarOrMap:
    """A float angle far outside [-pi, pi] reduced to it (the same rotation): a float32 stack's
    lookups could not even hold 1e300, and libm reduces huge arguments exactly."""
    if isinstance(angle, float) and abs(angle) > 1e4:
        return math.atan2(math.sin(angle), math.cos(angle))
    return angle


def _check_param(param, num_members: int, like: torch.Tensor) -> Optional[ScalarOrMap]:
    if param is None:
        return None
    if num_members == 1:
        raise ValueError(
            "param selects a member of a filter family, but the decomposition holds a single filter; "
            "build one with decompose2d_family([...]) or leave param=None"
        )
    p = check_scalar_or_map(param, "param", like)
    if is_compiling() or (isinstance(p, torch.Tensor) and p.numel() == 0):
        return p
    lo, hi = _scale_range(p)
    if lo < -1e-9 or hi > num_members - 1 + 1e-9:
        raise ValueError(
            f"param is a fractional index into the family's {num_members} members and must lie in "
            f"[0, {num_members - 1}], got values in [{lo:g}, {hi:g}]"
        )
    return p


def _member_weights(weights: torch.Tensor, p: float) -> torch.Tensor:
    """Weights of a family (P, s) linearly interpolated at fractional index ``p``: (s,)."""
    P = weights.shape[0]
    p0 = min(max(int(math.floor(p)), 0), P - 1)
    p1 = min(p0 + 1, P - 1)
    t = min(max(p - p0, 0.0), 1.0)
    return weights[p0] if t == 0.0 else torch.lerp(weights[p0], weights[p1], t)


# --------------------------------------------------------------------------------------------
# lookup paths
# --------------------------------------------------------------------------------------------
def _shift_filter(pre: PrefilteredStack, w: torch.Tensor, d: torch.Tensor, z: torch.Tensor, use_numba: bool,
                  quadratic: bool = False) -> torch.Tensor:
    """Spatially constant transform: a sum of bilinear whole-image shifts of stack slices.

    ``w`` (s,) weights, ``d`` (s, 2) displaced offsets in pixels (x, y), ``z`` (s,) slice
    coordinates (float64, CPU), or the ``(first slice, weights (s, 3))`` of :func:`variance_taps`.
    A fractional ``z`` splits a term over two neighbouring slices.
    ``quadratic``: the curvature planes are shifted too, as slices ``J + j`` (x) and ``2 J + j`` (y)
    weighted by ``-frac (1 - frac)`` of the term's offset, and slices mix by variance.
    """
    stack = pre.stack
    B, C, J, H, W = stack.shape
    if isinstance(z, tuple):  # (first slice, weights (s, 3)) of variance_taps
        j0, zws = z
        j = torch.cat([(j0 + d).clamp(max=J - 1) for d in range(3)])
        zw = zws.t().reshape(-1)
        term = torch.arange(w.numel()).repeat(3)
    else:
        z = z.clamp(0, J - 1)
        j0 = torch.floor(z).clamp(max=max(J - 2, 0))
        fz = z - j0
        # split each term over slices j0 and j0 + 1 (dropping empty halves)
        j = torch.cat([j0, (j0 + 1).clamp(max=J - 1)]).long()
        zw = torch.cat([1 - fz, fz])
        term = torch.arange(w.numel()).repeat(2)
    if quadratic:
        q = curvature_planes(stack).view(B, 2, C, J, H, W)
        stack = torch.cat([stack, q[:, 0], q[:, 1]], dim=2)  # (B, C, 3J, H, W)
    x0, y0 = torch.floor(d[:, 0]), torch.floor(d[:, 1])
    fx, fy = d[:, 0] - x0, d[:, 1] - y0
    bil = torch.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], 1)  # (s, 4)
    if quadratic:  # the same taps on the curvature planes, weighted by -phi_x, -phi_y
        j = torch.cat([j, j + J, j + 2 * J])
        zw = torch.cat([zw, -(fx * (1 - fx))[term] * zw, -(fy * (1 - fy))[term] * zw])
        term = term.repeat(3)
    keep = zw.abs() > 1e-12
    idx = term[keep]
    j, zw = j[keep], zw[keep]
    dy, dx = y0.long()[idx], x0.long()[idx]
    tap = bil[idx] * zw[:, None]  # (T, 4) float64, without the term weight
    if use_numba:
        st = stack.detach().contiguous().numpy()
        tw = (tap * w.detach().cpu().to(torch.float64)[idx][:, None]).numpy().astype(st.dtype)
        out = shift_accumulate(st, j.numpy(), dy.numpy(), dx.numpy(), np.ascontiguousarray(tw))
        return torch.from_numpy(out)
    # torch path (any device, differentiable w.r.t. the image and the weights)
    tw = tap.to(device=w.device, dtype=w.dtype) * w[idx.to(w.device)][:, None]
    ry = int(max(dy.abs().max(), (dy + 1).abs().max())) if dy.numel() else 0
    rx = int(max(dx.abs().max(), (dx + 1).abs().max())) if dx.numel() else 0
    used = torch.unique(j).tolist()
    slot = {jj: i for i, jj in enumerate(used)}
    # pad the used slices once when that costs at most twice their size; a long reach (a large scale:
    # at scale 1e3 the pad of a 16 x 16 image is gigabytes) instead gathers each term's reflected
    # (H + 1) x (W + 1) window, so memory stays bounded by the output
    padded = None
    if (H + 2 * ry) * (W + 2 * rx) <= 2 * H * W:
        padded = reflect_pad(stack[:, :, used], ry, rx)  # (B, C, J', H + 2 ry, W + 2 rx)
    out = torch.zeros(B, C, H, W, dtype=stack.dtype, device=stack.device)
    for t, (jj, yy, xx) in enumerate(zip(j.tolist(), dy.tolist(), dx.tolist())):
        if padded is not None:
            win = padded[:, :, slot[jj], ry + yy: ry + yy + H + 1, rx + xx: rx + xx + W + 1]
        else:
            win = stack[:, :, jj].index_select(-2, reflect_range(H, yy, H + 1, stack.device))
            win = win.index_select(-1, reflect_range(W, xx, W + 1, stack.device))
        for k, (oy, ox) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            out = out + tw[t, k].to(stack.dtype) * win[:, :, oy: oy + H, ox: ox + W]
    return out


def _torch_gather(
    pre: PrefilteredStack,
    cx: torch.Tensor,
    cy: torch.Tensor,
    ax: torch.Tensor,
    ay: torch.Tensor,
    zs: torch.Tensor,
    pmap: Optional[torch.Tensor],
    weights: torch.Tensor,
    offsets: torch.Tensor,
    term_z: torch.Tensor,
    max_chunk_bytes: int,
    quadratic: bool = False,
    variances: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
) -> torch.Tensor:
    """Differentiable lookups with one 3D ``grid_sample`` per chunk of terms -> (B, C, N).

    ``cx, cy, ax, ay, zs, pmap``: (B, N) (``pmap`` None for a constant weight vector, in which
    case ``weights`` is (s,)); otherwise ``weights`` is (P, s). ``quadratic``: the samples are read
    from the stack and its curvature planes in one ``grid_sample`` and corrected (module notes);
    ``variances`` (slice (J,), term (s,)): slices mixed by variance.
    """
    stack = pre.stack
    B, C, J, H, W = stack.shape
    if quadratic:
        stack = PrefilteredStack.quadratic_volume(stack)  # (B, 3C, J, H, W), differentiable
    N = cx.shape[1]
    S = offsets.shape[0]
    dt = stack.dtype
    # normalised coordinates for align_corners=True; a size-1 axis maps everything to its one sample
    nx = 2.0 / (W - 1) if W > 1 else 0.0
    ny = 2.0 / (H - 1) if H > 1 else 0.0
    nz = 2.0 / (J - 1) if J > 1 else 0.0
    per_term = B * N * (stack.shape[1] + 8) * stack.element_size() * (1 if variances is None else 3)
    chunk = max(1, min(S, int(max_chunk_bytes // max(per_term, 1))))
    if pmap is not None:
        P = weights.shape[0]
        p0 = pmap.floor().clamp(0, P - 1)
        tp = (pmap - p0).clamp(0, 1)
        p0 = p0.long()
        p1 = (p0 + 1).clamp(max=P - 1)
    out = None
    ox_all = offsets[:, 0].to(dt)
    oy_all = offsets[:, 1].to(dt)
    for start in range(0, S, chunk):
        sl = slice(start, min(S, start + chunk))
        ox = ox_all[sl].view(1, -1, 1)
        oy = oy_all[sl].view(1, -1, 1)
        px = cx[:, None] + ax[:, None] * ox - ay[:, None] * oy  # (B, T, N) pixels
        py = cy[:, None] + ay[:, None] * ox + ax[:, None] * oy
        if variances is None:
            z = (term_z[sl].to(dt).view(1, -1, 1) + zs[:, None]).clamp(0, J - 1)
        else:  # three slices that mix into the scaled atom's variance k^2 v(sigma_i): 3 reads a term
            slice_var, term_var = (v.to(device=stack.device, dtype=dt) for v in variances)
            j, zw = variance_taps(slice_var, (ax * ax + ay * ay)[:, None] * term_var[sl].view(1, -1, 1))
            z = torch.cat([(j + d).clamp(max=J - 1).to(dt) for d in range(3)], 1)  # (B, 3T, N) slices
            px, py = px.repeat(1, 3, 1), py.repeat(1, 3, 1)
        grid = torch.stack([px * nx - (1.0 if W > 1 else 0.0), py * ny - (1.0 if H > 1 else 0.0),
                            z * nz - (1.0 if J > 1 else 0.0)], -1).unsqueeze(3)  # (B, T, N, 1, 3)
        vals = torch.nn.functional.grid_sample(
            stack, grid, mode="bilinear", padding_mode="reflection", align_corners=True
        )[..., 0]  # (B, C or 3C, T or 3T, N)
        if quadratic:
            # frac (1 - frac) is the same for a coordinate and its reflections about pixel centres
            fx, fy = px - px.detach().floor(), py - py.detach().floor()
            vals = (vals[:, :C] - (fx * (1 - fx)).unsqueeze(1) * vals[:, C:2 * C]
                    - (fy * (1 - fy)).unsqueeze(1) * vals[:, 2 * C:])
        if variances is not None:  # the three slices' weights: back to (B, C, T, N)
            vals = (vals.unflatten(2, (3, -1)) * zw.permute(0, 3, 1, 2).unsqueeze(1)).sum(2)
        if pmap is None:
            part = torch.einsum("bctn,t->bcn", vals, weights[sl].to(dt))
        else:
            wt = weights[:, sl].to(dt)  # (P, T)
            w0 = wt[:, :].t()[:, p0]  # (T, B, N)
            w1 = wt.t()[:, p1]
            wpix = torch.lerp(w0, w1, tp.unsqueeze(0)).permute(1, 0, 2)  # (B, T, N)
            part = (vals * wpix.unsqueeze(1)).sum(2)
        out = part if out is None else out + part
    return out


def _term_tables(offsets, term_z, weights, npdt) -> list:
    """The kernels' per-term tables: offsets x, y, slice coordinates, member weights (P, s)."""
    return [to_numpy(t, npdt) for t in (offsets[:, 0], offsets[:, 1], term_z, weights.reshape(-1, weights.shape[-1]))]


def _numba_gather_block(pre, origin, size, angle, scale, param, ax, ay, zs, pmap, weights, offsets, term_z):
    """:func:`~torch_ifd.planar._lookup_numba.gather_image` on a block of pixels: the maps go in at
    their own size (a float stays one value), no coordinates and no permuted copies."""
    stack_np = pre.channels_last_numpy()
    npdt = stack_np.dtype
    h, w = size

    def block(values, varies):  # (B|1, N) -> (B|1, h, w), or (B|1, 1, 1) where the value is constant
        v = values[:, :1] if not varies else values
        return to_numpy(v.reshape(v.shape[0], h if varies else 1, w if varies else 1), npdt)

    turns = isinstance(angle, torch.Tensor) or isinstance(scale, torch.Tensor)
    maps = [block(ax, turns), block(ay, turns), block(zs, isinstance(scale, torch.Tensor)),
            block(torch.zeros_like(ax[:, :1]) if pmap is None else pmap, isinstance(param, torch.Tensor))]
    out = gather_image(stack_np, origin, size, *maps, *_term_tables(offsets, term_z, weights, npdt))
    return torch.from_numpy(out).reshape(out.shape[0], out.shape[1], h * w).to(pre.stack.device)  # (B, C, N)


def _numba_gather(pre, cx, cy, ax, ay, zs, pmap, weights, offsets, term_z, quadratic: bool = False,
                  variances=None) -> torch.Tensor:
    stack_np = pre.channels_last_numpy(quadratic)
    npdt = stack_np.dtype
    B = stack_np.shape[0]
    pm = torch.zeros_like(cx) if pmap is None else pmap
    coords = [to_numpy(t.expand(B, -1), npdt) for t in (cx, cy, ax, ay, zs, pm)]
    tables = _term_tables(offsets, term_z, weights, npdt)
    var = {} if variances is None else dict(slice_var=to_numpy(variances[0], npdt), term_var=to_numpy(variances[1], npdt))
    out = gather_points(stack_np, *coords, *tables, quadratic=quadratic, **var)
    return torch.from_numpy(out).permute(0, 2, 1).to(pre.stack.device)  # (B, C, N)


# --------------------------------------------------------------------------------------------
# the lookup core shared by filter_prefiltered and sample_prefiltered
# --------------------------------------------------------------------------------------------
def _flat_map(v: ScalarOrMap, like: torch.Tensor) -> torch.Tensor:
    """A float or (B|1, 1, H, W) map as a (B|1, N) tensor."""
    if isinstance(v, torch.Tensor):
        return v.reshape(v.shape[0], -1)
    return torch.full((1, 1), float(v), dtype=like.dtype, device=like.device)


def _check_weights(weights, decomposition_weights: torch.Tensor) -> torch.Tensor:
    """Validate a ``weights=`` override against the decomposition's own (same shape, floating)."""
    check_tensor(weights, "weights")
    if not weights.is_floating_point():
        raise TypeError(f"weights must have a floating dtype, got {weights.dtype}")
    if tuple(weights.shape) != tuple(decomposition_weights.shape):
        raise ValueError(
            f"weights must have the shape of decomposition.weights {tuple(decomposition_weights.shape)} "
            f"(one weight per term, per family member), got shape {tuple(weights.shape)}"
        )
    check_finite(weights, "weights")
    return weights


def _lookup_terms(pre: PrefilteredStack, decomposition, weights, quadratic: bool = False) -> tuple:
    """(member weights (P, s), offsets (s, 2), slice coordinates of the terms (s,)), on the stack's
    device, and, for quadratic lookups on a scale space, the variances of :func:`_variances` (else None)."""
    w_all, offsets, levels, _ = _terms(decomposition)
    if weights is not None:
        w_all = _check_weights(weights, decomposition.weights)
        w_all = w_all.reshape(1, -1) if w_all.dim() == 1 else w_all
    dev = pre.stack.device
    term_z = pre.level_offsets.to(dev)[levels.to(dev)]
    return w_all.to(dev), offsets.to(dev), term_z, _variances(pre, decomposition) if quadratic else None


def _lookup(pre: PrefilteredStack, cx, cy, angle, scale, param, terms, backend: str, max_chunk_bytes: int,
            grad_inputs, tile_hw: Optional[Tuple[int, int]] = None, quadratic: bool = False,
            origin: Optional[Tuple[int, int]] = None) -> torch.Tensor:
    """``s`` lookups per point: positions ``cx, cy`` (B|1, N), angle/scale/param flat (B|1, N) or floats -> (B, C, N).

    ``tile_hw``: the points are the pixels of an (h, w) block of the stack in row-major order, at
    ``origin = (y0, x0)``; the numba path then visits them in 16 x 16 tiles.
    """
    stack = pre.stack
    B, dt = stack.shape[0], stack.dtype
    w_all, offsets, term_z, variances = terms
    ang, sc = _flat_map(angle, cx), _flat_map(scale, cx)
    ax, ay = sc * torch.cos(ang), sc * torch.sin(ang)
    zs = pre.per_octave * torch.log2(sc / pre.scale_ref)
    N = max(cx.shape[1], ax.shape[1])
    ax, ay, zs, cx, cy = (t.to(dt).expand(B, N) for t in (ax, ay, zs, cx, cy))
    if isinstance(param, torch.Tensor):
        pmap, wts = _flat_map(param, cx).to(dt).expand(B, N), w_all
    else:
        pmap, wts = None, _member_weights(w_all, 0.0 if param is None else float(param))
    if not use_numba(backend, stack.device, stack.dtype, [stack, *grad_inputs, wts]):
        return _torch_gather(pre, cx, cy, ax, ay, zs, pmap, wts, offsets, term_z, max_chunk_bytes, quadratic, variances)
    if tile_hw is None:
        return _numba_gather(pre, cx, cy, ax, ay, zs, pmap, wts, offsets, term_z, quadratic, variances)
    if stack.shape[1] <= 2 and origin is not None and not quadratic:
        return _numba_gather_block(pre, origin, tile_hw, angle, scale, param, ax, ay, zs, pmap, wts, offsets, term_z)
    # visit pixels in 16 x 16 tiles: the texels of a tile's lookups then stay in L2, where a
    # row-major sweep streams every term's source rows again (measured 1.2x-1.4x faster, most
    # for wide filters whose terms read rows far apart)
    perm = tile_order(*tile_hw, stack.device)
    sel = [t[:, perm] for t in (cx, cy, ax, ay, zs)] + [None if pmap is None else pmap[:, perm]]
    vals = _numba_gather(pre, *sel, wts, offsets, term_z, quadratic, variances)
    out = torch.empty_like(vals)
    out[:, :, perm] = vals
    return out


def _compute_stack(pre: PrefilteredStack) -> PrefilteredStack:
    """``pre`` with a float32 stack when it holds half/bfloat16 values (cast per call)."""
    if pre.stack.dtype in _COMPUTE_DTYPES:
        return pre
    return pre.with_stack(pre.stack.float())


def _output(out: torch.Tensor, pre: PrefilteredStack) -> torch.Tensor:
    return out if pre.output_dtype is None else out.to(pre.output_dtype)


def _shift_terms(pre: PrefilteredStack, terms, angle: float, scale: float, param) -> Tuple[torch.Tensor, ...]:
    """Weights, displacements (float64, CPU) and slice coordinates of a spatially constant transform."""
    w_all, offsets, term_z, variances = terms
    w = _member_weights(w_all, 0.0 if param is None else float(param))
    c, s_ = math.cos(angle) * scale, math.sin(angle) * scale
    off64 = offsets.to(torch.float64).cpu()
    d = torch.stack([c * off64[:, 0] - s_ * off64[:, 1], s_ * off64[:, 0] + c * off64[:, 1]], 1)
    if variances is None:
        z = term_z.to(torch.float64).cpu() + pre.per_octave * math.log2(scale / pre.scale_ref)
    else:  # quadratic lookups on a scale space: the slices that mix into the variance k^2 v(sigma_i)
        z = variance_taps(variances[0], scale * scale * variances[1])
    return w, d, z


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
    return _filter_region(pre, decomposition, angle, scale, param, weights, check_backend(backend), max_chunk_bytes,
                          quadratic=quadratic)


def _filter_region(pre: PrefilteredStack, decomposition, angle, scale, param, weights, backend: str,
                   max_chunk_bytes: int, region: Optional[Tuple[int, int, int, int]] = None,
                   quadratic: bool = False) -> torch.Tensor:
    """:func:`filter_prefiltered` on the pixels ``region = (y0, x0, h, w)`` of the stack only (all by
    default); the maps then cover the region, ``(B|1, 1, h, w)``. Returns ``(B, C, h, w)``."""
    pre = _compute_stack(pre)
    stack = pre.stack
    B, C, J, H, W = stack.shape
    y0, x0, h, w = (0, 0, H, W) if region is None else region
    like = stack[:, :1, 0, y0:y0 + h, x0:x0 + w]  # (B, 1, h, w) view for validation of the maps
    terms = _lookup_terms(pre, decomposition, weights, quadratic)
    angle = _reduced_angle(check_scalar_or_map(angle, "angle", like))
    scale = check_scalar_or_map(scale, "scale", like, positive=True)
    param = _check_param(param, terms[0].shape[0], like)
    _check_scale_in_range(scale, pre)
    if not any(isinstance(v, torch.Tensor) for v in (angle, scale, param)):
        # spatially constant transform: whole-image shifts
        wt, d, z = _shift_terms(pre, terms, angle, scale, param)
        out = _shift_filter(pre, wt, d, z, use_numba(backend, stack.device, stack.dtype, [stack, wt]), quadratic)
        return _output(out[:, :, y0:y0 + h, x0:x0 + w], pre)
    # rows in bands of about LOOKUP_BAND_PIXELS: the per-pixel coordinates of the lookups (some 26
    # values a pixel) then stay bounded whatever the image size
    rows = max(16, LOOKUP_BAND_PIXELS // max(w, 1) // 16 * 16)
    out = None
    for r0 in range(0, h, rows):
        r = min(rows, h - r0)
        cx = torch.arange(x0, x0 + w, dtype=stack.dtype, device=stack.device).repeat(r).view(1, r * w)
        cy = torch.arange(y0 + r0, y0 + r0 + r, dtype=stack.dtype, device=stack.device).repeat_interleave(w).view(1, r * w)
        band = [_crop(v, r0, 0, r, w) for v in (angle, scale, param)]
        part = _lookup(pre, cx, cy, *band, terms, backend, max_chunk_bytes, band, tile_hw=(r, w),
                       quadratic=quadratic, origin=(y0 + r0, x0)).reshape(B, C, r, w)
        if r == h:
            return _output(part, pre)
        if out is None:
            out = part.new_empty(B, C, h, w)
        out[:, :, r0:r0 + r] = part
    return _output(out, pre)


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
    pre = _compute_stack(pre)
    stack = pre.stack
    points = _check_points(points, stack.shape[0], stack.device)
    # per-point values are validated as (B, 1, P, 1) maps, the layout check_scalar_or_map knows
    like = points.new_empty(stack.shape[0], 1, points.shape[1], 1)
    angle = _reduced_angle(_point_values(angle, "angle", like))
    scale = _point_values(scale, "scale", like, positive=True)
    terms = _lookup_terms(pre, decomposition, weights, quadratic)
    if param is not None:
        param = _check_param(_point_values(param, "param", like), terms[0].shape[0], like)
    if points.shape[1] == 0:  # nothing to sample (the lookups and range checks need points)
        return _output(stack.new_zeros(stack.shape[0], stack.shape[1], 0), pre)
    _check_scale_in_range(scale, pre)
    cx, cy = points[..., 0].to(stack.dtype), points[..., 1].to(stack.dtype)
    out = _lookup(pre, cx, cy, angle, scale, param, terms, backend, max_chunk_bytes, (points, angle, scale, param),
                  quadratic=quadratic)
    return _output(out, pre)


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
    columns beside the tile, beyond the inputs). A 16384² grayscale image with float32 angle and
    scale maps (3 GiB of inputs) filters in place at a peak of 4.0 GiB with the default
    ``max_memory``, or 3.6 GiB with ``max_memory=2**28`` (13% more CPU time: smaller tiles).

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
        _check_weights(weights, decomposition.weights)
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
    scale_range = _scale_range(scale_v)
    plan = None if is_compiling() else _tile_plan(image, decomposition, scale_range, per_octave, max_memory, quadratic)
    if plan is None:
        pre = prefilter_stack(image, decomposition, scale_range, per_octave)
        result = _filter_region(pre, decomposition, angle, scale, param, weights, backend, max_chunk_bytes,
                                quadratic=quadratic)
        return result if out is None else out.copy_(result)
    return _filter_tiled(image, decomposition, angle, scale, param, weights, backend, max_chunk_bytes,
                         scale_range, per_octave, *plan, quadratic=quadratic, out=out, in_place=in_place)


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


def _crop(value, y0: int, x0: int, h: int, w: int):
    """The ``(h, w)`` window of a per-pixel map at ``(y0, x0)`` (floats and 0-dim tensors pass through)."""
    if isinstance(value, torch.Tensor) and value.dim() == 4:
        return value[:, :, y0:y0 + h, x0:x0 + w]
    return value


def _pass_bytes(h: int, w: int, channels: int, slices: int, fft_pad: int, element_size: int,
                copies: int = 1) -> int:
    """Working memory of one untiled pass over an ``h x w`` region: ``copies`` stacks (3 for quadratic
    lookups: the stack and its curvature planes), the FFT temporaries of prefiltering (about three
    padded planes per channel) and the lookups' per-pixel coordinates."""
    padded = (h + 2 * fft_pad) * (w + 2 * fft_pad)
    lookups = min(h * w, LOOKUP_BAND_PIXELS + 16 * w)
    return element_size * (copies * channels * slices * h * w + 3 * channels * padded + (26 + 2 * channels) * lookups)


def _tile_plan(image: torch.Tensor, decomposition, scale_range: Tuple[float, float], per_octave: int,
               max_memory: int, quadratic: bool = False) -> Optional[Tuple[int, int]]:
    """``(tile, halo)`` in pixels when one pass over ``image`` would need more than ``max_memory``
    bytes of working memory, else None.

    The halo is the filter's reach: lookups move at most ``k_max max|d_i|`` pixels (+1 for the
    bilinear taps) and each stack value depends on the image within the stack's blur reach, so tiles
    cropped with that margin see exactly the values one pass sees. Tile and halo are multiples of
    the coarsest decimation factor of the stack, so crops sample the same coarse grids.
    """
    B, C, H, W = image.shape
    _, offsets, _, level_sigmas = _terms(decomposition)
    kmin, kmax = scale_range
    sigmas, _, _ = _stack_sigmas(level_sigmas, kmin, kmax, per_octave)
    esize = torch.empty((), dtype=_compute_dtype(image.dtype)).element_size()
    fft_pad = int(math.ceil(5.0 * max(sigmas)))
    J = len(sigmas)
    copies = 3 if quadratic else 1
    if _pass_bytes(H, W, B * C, J, fft_pad, esize, copies) <= max_memory:
        return None
    align = stack_alignment(sigmas)
    reach = int(math.ceil(kmax * float(offsets.detach().double().norm(dim=1).max()) if offsets.numel() else 0)) + 2
    halo = -(-(reach + stack_reach(sigmas)) // align) * align
    # tiles narrower than the halo would prefilter most pixels many times over: they are the floor
    tile = -(-max(64, halo) // align) * align
    if tile >= H and tile >= W:
        return None
    # the largest tile (a multiple of align) whose crop fits; the halo's share shrinks as tiles grow
    while _pass_bytes(2 * tile + 2 * halo, 2 * tile + 2 * halo, B * C, J, fft_pad, esize, copies) <= max_memory:
        tile *= 2
    step = align
    while _pass_bytes(tile + step + 2 * halo, tile + step + 2 * halo, B * C, J, fft_pad, esize, copies) <= max_memory:
        tile += step
        step *= 2
    # as many tiles as that size needs, evened out (no thin last row or column of tiles)
    n = -(-max(H, W) // tile)
    tile = max(-(-max(H, W) // n // align) * align, align)
    return tile, halo


def _filter_tiled(image, decomposition, angle, scale, param, weights, backend: str, max_chunk_bytes: int,
                  scale_range, per_octave: int, tile: int, halo: int, quadratic: bool = False,
                  out: Optional[torch.Tensor] = None, in_place: bool = False) -> torch.Tensor:
    """:func:`ifd_filter2d` tile by tile: each tile is prefiltered from a crop with ``halo`` margin over
    the same scale range as the whole image and looked up on its own pixels only.

    In place (``out`` is ``image``), tiles are written as they are done, so a crop's margin above
    and to the left of its tile may already hold results. The original values there are kept
    aside: ``above``, the rows just above the band, over the whole width, and ``left``, the
    columns just left of the tile, over the band's rows; both are taken from each crop (original
    values) before its tile is written.
    """
    B, C, H, W = image.shape
    above = None  # in place: the original rows [y0 - len, y0), all columns
    for y0 in range(0, H, tile):
        h = min(tile, H - y0)
        keep = min(halo, y0 + h) if in_place and y0 + h < H else 0  # rows above the next band its margins read
        next_above = image.new_empty(B, C, keep, W) if keep else None
        left = None  # in place: the original columns [x0 - len, x0) of rows [y0, y0 + h)
        for x0 in range(0, W, tile):
            w = min(tile, W - x0)
            cy, cx = max(0, y0 - halo), max(0, x0 - halo)
            cy1, cx1 = min(H, y0 + h + halo), min(W, x0 + w + halo)
            crop = image[:, :, cy:cy1, cx:cx1]
            if in_place and (above is not None or left is not None):
                band = image[:, :, y0:y0 + h, x0:cx1]
                if left is not None:
                    band = torch.cat([left, band], 3)
                rows = [band, image[:, :, y0 + h:cy1, cx:cx1]]
                crop = torch.cat(([above[:, :, :, cx:cx1]] if above is not None else []) + rows, 2)
            if in_place:  # the originals the next tile and the next band need, before this tile is written
                kl = min(halo, x0 + w)
                left = crop[:, :, y0 - cy:y0 - cy + h, x0 + w - kl - cx:x0 + w - cx].clone()
                if keep:
                    next_above[..., x0:x0 + w] = crop[:, :, y0 + h - keep - cy:y0 + h - cy, x0 - cx:x0 - cx + w]
            pre = prefilter_stack(crop, decomposition, scale_range, per_octave)
            part = _filter_region(pre, decomposition, _crop(angle, y0, x0, h, w), _crop(scale, y0, x0, h, w),
                                  _crop(param, y0, x0, h, w), weights, backend, max_chunk_bytes,
                                  region=(y0 - cy, x0 - cx, h, w), quadratic=quadratic)
            del pre, crop
            if out is None:
                out = part.new_empty(B, C, H, W)
            out[:, :, y0:y0 + h, x0:x0 + w] = part
        above = next_above
    return out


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
        w, offsets, levels, sigmas = _terms(decomposition)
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
            out_dtype = None if self.prefiltered_stack.dtype in _COMPUTE_DTYPES else self.prefiltered_stack.dtype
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
    def _dec(self):
        return _ModuleTerms(self.weights, self.offsets, self.levels, self.level_sigmas)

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


@dataclass
class _ModuleTerms:
    weights: torch.Tensor
    offsets: torch.Tensor
    levels: torch.Tensor
    level_sigmas: torch.Tensor
