r"""The lookups of IFD filtering: ``s`` reads of a prefiltered stack per output value, summed.

Three paths compute the same sum (see :mod:`torch_ifd.planar.filter` for the maths):

* :func:`shift_filter` (angle, scale and param all constant): every term is a whole-image
  bilinear shift of one slice, a few strided axpys, no gather;
* the numba gathers (CPU, no autograd needed): fused kernels of
  :mod:`~torch_ifd.planar._lookup_numba` that compute each position, read 8 texels and accumulate:
  the block kernel (``gather_image``: the pixels of an image block, linear lookups, term by term
  inside 16 x 16 tiles) and the point kernel (``gather_points``: scattered points and quadratic
  lookups);
* :func:`torch_gather` (any device, differentiable): one 3D ``grid_sample`` per chunk of terms.

:func:`lookup` picks the gather path for per-pixel transforms. The records passed between them are
frozen dataclasses: :class:`Transform` (the validated angle, scale and param), :class:`LookupTerms`
(the terms on the stack's device), :class:`PointFrames` (per-point positions and affine factors) and
:class:`ShiftTaps` (a constant transform's slice taps).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple, Union

import numpy as np
import torch

from .._backends import check_backend, is_compiling, tile_order, to_numpy, use_numba
from .._checks import check_finite, check_scalar_or_map, check_tensor
from .._tiling import chunks
from ._lookup_numba import gather_image, gather_points, shift_accumulate
from .moments import sampled_gaussian_variance
from .prefilter import reflect_pad, reflect_range
from .stack import FilterTerms, PrefilteredStack, curvature_planes, value_range

__all__ = ["DEFAULT_CHUNK_BYTES", "Transform", "LookupTerms", "PointFrames", "ShiftTaps", "SliceTaps",
           "variance_taps", "lookup_terms", "member_weights", "shift_taps", "shift_filter", "torch_gather",
           "lookup", "numba_gather", "crop_map", "point_frames", "reduced_angle", "check_param"]

ScalarOrMap = Union[float, torch.Tensor]

#: default bound on the temporary memory of one chunk of lookups (torch path), bytes
DEFAULT_CHUNK_BYTES = 256 * 2**20


def crop_map(value, y0: int, x0: int, h: int, w: int):
    """The ``(h, w)`` window of a per-pixel map at ``(y0, x0)`` (floats and 0-dim tensors pass through)."""
    if isinstance(value, torch.Tensor) and value.dim() == 4:
        return value[:, :, y0:y0 + h, x0:x0 + w]
    return value


@dataclass(frozen=True)
class Transform:
    """The per-pixel (or per-point) transform of the filter: each a float or a ``(B|1, 1, h, w)`` map.

    ``param`` is None for a single filter (or a family's first member).
    """

    angle: ScalarOrMap
    scale: ScalarOrMap
    param: Optional[ScalarOrMap] = None

    @property
    def is_constant(self) -> bool:
        """True when no value is a map (the shift path applies)."""
        return not any(isinstance(v, torch.Tensor) for v in (self.angle, self.scale, self.param))

    def crop(self, y0: int, x0: int, h: int, w: int) -> "Transform":
        """The transform on the ``(h, w)`` window at ``(y0, x0)`` of the maps."""
        return Transform(*(crop_map(v, y0, x0, h, w) for v in (self.angle, self.scale, self.param)))

    def values(self) -> tuple:
        return (self.angle, self.scale, self.param)


@dataclass(frozen=True)
class LookupTerms:
    """The terms on the stack's device, as the lookups read them.

    Attributes
    ----------
    weights : Tensor, (P, s) member weights, or (s,) those of one member
    offsets : Tensor, (s, 2)
    term_z : Tensor, (s,), slice coordinate of each term at the stack's reference scale
    variances : (slice variances (J,), term variances (s,)) float64 on the CPU, for quadratic lookups
        on a scale space (slices mixed by variance, :func:`variance_taps`); else None
    """

    weights: torch.Tensor
    offsets: torch.Tensor
    term_z: torch.Tensor
    variances: Optional[Tuple[torch.Tensor, torch.Tensor]] = None

    @property
    def num_members(self) -> int:
        return self.weights.shape[0]

    def with_weights(self, weights: torch.Tensor) -> "LookupTerms":
        return dataclasses.replace(self, weights=weights)


@dataclass(frozen=True)
class PointFrames:
    """Per-point lookup geometry, each ``(B, N)``: position ``cx, cy``, the scaled rotation
    ``ax = k cos(angle)``, ``ay = k sin(angle)``, the slice shift ``zs = Q log2(k / k_ref)`` and the
    fractional member index ``pmap`` (None for one weight vector)."""

    cx: torch.Tensor
    cy: torch.Tensor
    ax: torch.Tensor
    ay: torch.Tensor
    zs: torch.Tensor
    pmap: Optional[torch.Tensor] = None

    def take(self, perm: torch.Tensor) -> "PointFrames":
        """The frames of the points ``perm`` (in that order)."""
        return PointFrames(*(t[:, perm] for t in (self.cx, self.cy, self.ax, self.ay, self.zs)),
                           None if self.pmap is None else self.pmap[:, perm])


@dataclass(frozen=True)
class SliceTaps:
    """Slice taps of a constant transform: tap ``t`` reads slice ``j[t]`` with weight ``weight[t]``
    for term ``term[t]`` (a term spreads over 2 slices, or 3 when mixed by variance)."""

    j: torch.Tensor
    weight: torch.Tensor
    term: torch.Tensor


@dataclass(frozen=True)
class ShiftTaps:
    """A spatially constant transform: term weights ``w`` (s,), displaced offsets ``d`` (s, 2) in
    pixels (x, y), float64 on the CPU, and the terms' :class:`SliceTaps`."""

    w: torch.Tensor
    d: torch.Tensor
    slices: SliceTaps


# --------------------------------------------------------------------------------------------
# the terms
# --------------------------------------------------------------------------------------------
def variance_taps(slice_var: torch.Tensor, target: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    r"""Slices ``j, j + 1, j + 2`` of a scale space and their weights, mixing them into the variance ``target``.

    ``slice_var`` (J,) ascending variances of the slices; ``target`` any shape, clamped to their range.
    The weights are the Lagrange weights of quadratic interpolation in the variance on the three
    slices from the one below ``target`` (the last three at the top; two slices when ``J = 2``):
    they sum to 1 and give the variance ``target`` and the squared variance ``target^2`` exactly, so
    the mixed Gaussians have the requested second moments (quadratic lookups stay exact) and, for
    the fourth, those of a Gaussian. They are continuous in ``target`` (a unit vector at each
    slice) and differentiable w.r.t. it; for how they compare with two slices mixed linearly see
    ``docs/measurements.rst``.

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


def _variances(pre: PrefilteredStack, terms: FilterTerms) -> Optional[Tuple[torch.Tensor, torch.Tensor]]:
    """(slice variances (J,), term variances (s,)) of the sampled prefilter Gaussians, float64 on
    the CPU, when ``pre`` is a scale space (quadratic lookups then mix slices by variance), else None."""
    if len(pre.sigmas) < 2 or pre.scale_max <= pre.scale_min * (1 + 1e-9):
        return None
    slice_var = sampled_gaussian_variance(torch.tensor(pre.sigmas, dtype=torch.float64))
    term_var = sampled_gaussian_variance(terms.level_sigmas.detach().cpu().to(torch.float64))[terms.levels.cpu()]
    return slice_var, term_var


def check_weights(weights, decomposition_weights: torch.Tensor) -> torch.Tensor:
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


def lookup_terms(pre: PrefilteredStack, decomposition, weights=None, quadratic: bool = False) -> LookupTerms:
    """The :class:`LookupTerms` of ``decomposition`` (weights overridden by ``weights``) for ``pre``."""
    terms = FilterTerms.of(decomposition)
    w_all = terms.weights
    if weights is not None:
        w_all = check_weights(weights, decomposition.weights)
        w_all = w_all.reshape(1, -1) if w_all.dim() == 1 else w_all
    dev = pre.stack.device
    term_z = pre.level_offsets.to(dev)[terms.levels.to(dev)]
    return LookupTerms(w_all.to(dev), terms.offsets.to(dev), term_z, _variances(pre, terms) if quadratic else None)


def member_weights(weights: torch.Tensor, p: float) -> torch.Tensor:
    """Weights of a family (P, s) linearly interpolated at fractional index ``p``: (s,)."""
    P = weights.shape[0]
    p0 = min(max(int(math.floor(p)), 0), P - 1)
    p1 = min(p0 + 1, P - 1)
    t = min(max(p - p0, 0.0), 1.0)
    return weights[p0] if t == 0.0 else torch.lerp(weights[p0], weights[p1], t)


# --------------------------------------------------------------------------------------------
# constant transforms: whole-image shifts
# --------------------------------------------------------------------------------------------
def shift_taps(pre: PrefilteredStack, terms: LookupTerms, angle: float, scale: float, param) -> ShiftTaps:
    """Weights, displacements (float64, CPU) and slice taps of a spatially constant transform.

    A fractional slice coordinate splits a term over two neighbouring slices; quadratic lookups on
    a scale space mix three slices into the variance ``k^2 v(sigma_i)`` (:func:`variance_taps`).
    """
    w = member_weights(terms.weights, 0.0 if param is None else float(param))
    c, s_ = math.cos(angle) * scale, math.sin(angle) * scale
    off64 = terms.offsets.to(torch.float64).cpu()
    d = torch.stack([c * off64[:, 0] - s_ * off64[:, 1], s_ * off64[:, 0] + c * off64[:, 1]], 1)
    J = pre.stack.shape[2]
    if terms.variances is not None:
        j0, zws = variance_taps(terms.variances[0], scale * scale * terms.variances[1])
        j = torch.cat([(j0 + d).clamp(max=J - 1) for d in range(3)])
        taps = SliceTaps(j, zws.t().reshape(-1), torch.arange(w.numel()).repeat(3))
        return ShiftTaps(w, d, taps)
    z = terms.term_z.to(torch.float64).cpu() + pre.per_octave * math.log2(scale / pre.scale_ref)
    z = z.clamp(0, J - 1)
    j0 = torch.floor(z).clamp(max=max(J - 2, 0))
    fz = z - j0
    # split each term over slices j0 and j0 + 1 (dropping empty halves)
    j = torch.cat([j0, (j0 + 1).clamp(max=J - 1)]).long()
    return ShiftTaps(w, d, SliceTaps(j, torch.cat([1 - fz, fz]), torch.arange(w.numel()).repeat(2)))


def shift_filter(pre: PrefilteredStack, shift: ShiftTaps, *, numba: bool, quadratic: bool = False) -> torch.Tensor:
    """Spatially constant transform: a sum of bilinear whole-image shifts of stack slices -> (B, C, H, W).

    ``quadratic``: the curvature planes are shifted too, as slices ``J + j`` (x) and ``2 J + j`` (y)
    weighted by ``-frac (1 - frac)`` of the term's offset. ``numba``: the fused kernel (no autograd).
    """
    stack = pre.stack
    B, C, J, H, W = stack.shape
    w, d = shift.w, shift.d
    j, zw, term = shift.slices.j, shift.slices.weight, shift.slices.term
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
    if numba:
        st = stack.detach().contiguous().numpy()
        tw = (tap * w.detach().cpu().to(torch.float64)[idx][:, None]).numpy().astype(st.dtype)
        out = shift_accumulate(st, j.numpy(), dy.numpy(), dx.numpy(), np.ascontiguousarray(tw))
        return torch.from_numpy(out)
    # torch path (any device, differentiable w.r.t. the image and the weights)
    tw = tap.to(device=w.device, dtype=w.dtype) * w[idx.to(w.device)][:, None]
    return _shift_sum(stack, j, dy, dx, tw, (H, W))


def _shift_sum(stack: torch.Tensor, j, dy, dx, tw: torch.Tensor, size: Tuple[int, int]) -> torch.Tensor:
    """Differentiable sum of the bilinear taps ``tw`` (T, 4) of slices ``j`` shifted by ``(dy, dx)``."""
    H, W = size
    B, C = stack.shape[:2]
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


# --------------------------------------------------------------------------------------------
# per-pixel transforms: gathers
# --------------------------------------------------------------------------------------------
def _read_chunk(stack: torch.Tensor, f: PointFrames, terms: LookupTerms, sl: slice, C: int,
                quadratic: bool) -> torch.Tensor:
    """The ``grid_sample`` reads of the terms ``sl``, corrected and mixed over slices -> (B, C, T, N)."""
    _, _, J, H, W = stack.shape
    dt = stack.dtype
    # normalised coordinates for align_corners=True; a size-1 axis maps everything to its one sample
    nx = 2.0 / (W - 1) if W > 1 else 0.0
    ny = 2.0 / (H - 1) if H > 1 else 0.0
    nz = 2.0 / (J - 1) if J > 1 else 0.0
    ox = terms.offsets[:, 0].to(dt)[sl].view(1, -1, 1)
    oy = terms.offsets[:, 1].to(dt)[sl].view(1, -1, 1)
    px = f.cx[:, None] + f.ax[:, None] * ox - f.ay[:, None] * oy  # (B, T, N) pixels
    py = f.cy[:, None] + f.ay[:, None] * ox + f.ax[:, None] * oy
    if terms.variances is None:
        z = (terms.term_z[sl].to(dt).view(1, -1, 1) + f.zs[:, None]).clamp(0, J - 1)
    else:  # three slices that mix into the scaled atom's variance k^2 v(sigma_i): 3 reads a term
        slice_var, term_var = (v.to(device=stack.device, dtype=dt) for v in terms.variances)
        j, zw = variance_taps(slice_var, (f.ax * f.ax + f.ay * f.ay)[:, None] * term_var[sl].view(1, -1, 1))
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
    if terms.variances is not None:  # the three slices' weights: back to (B, C, T, N)
        vals = (vals.unflatten(2, (3, -1)) * zw.permute(0, 3, 1, 2).unsqueeze(1)).sum(2)
    return vals


def torch_gather(pre: PrefilteredStack, frames: PointFrames, terms: LookupTerms, *, max_chunk_bytes: int,
                 quadratic: bool = False) -> torch.Tensor:
    """Differentiable lookups with one 3D ``grid_sample`` per chunk of terms -> (B, C, N).

    ``terms.weights`` is (s,) when ``frames.pmap`` is None (one weight vector), else (P, s), mixed
    per point. ``quadratic``: the samples are read from the stack and its curvature planes in one
    ``grid_sample`` and corrected (:mod:`torch_ifd.planar.filter` notes).
    """
    stack = pre.stack
    B, C = stack.shape[:2]
    if quadratic:
        stack = PrefilteredStack.quadratic_volume(stack)  # (B, 3C, J, H, W), differentiable
    N = frames.cx.shape[1]
    S = terms.offsets.shape[0]
    dt = stack.dtype
    per_term = B * N * (stack.shape[1] + 8) * stack.element_size() * (1 if terms.variances is None else 3)
    chunk = max(1, min(S, int(max_chunk_bytes // max(per_term, 1))))
    weights, pmap = terms.weights, frames.pmap
    if pmap is not None:
        P = weights.shape[0]
        p0 = pmap.floor().clamp(0, P - 1)
        tp = (pmap - p0).clamp(0, 1)
        p0 = p0.long()
        p1 = (p0 + 1).clamp(max=P - 1)
    out = None
    for sl in chunks(S, chunk):
        vals = _read_chunk(stack, frames, terms, sl, C, quadratic)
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


def _term_tables(terms: LookupTerms, npdt) -> dict:
    """The kernels' per-term tables, by keyword: offsets x, y, slice coordinates, member weights (P, s)."""
    w = terms.weights
    tables = dict(term_ox=terms.offsets[:, 0], term_oy=terms.offsets[:, 1], term_z=terms.term_z,
                  weights=w.reshape(-1, w.shape[-1]))
    return {k: to_numpy(t, npdt) for k, t in tables.items()}


def _numba_gather_block(pre: PrefilteredStack, frames: PointFrames, terms: LookupTerms, transform: Transform, *,
                        origin: Tuple[int, int], size: Tuple[int, int]) -> torch.Tensor:
    """:func:`~torch_ifd.planar._lookup_numba.gather_image` on a block of pixels: the maps go in at
    their own size (a float stays one value), no coordinates and no permuted copies."""
    stack_np = pre.channels_last_numpy()
    npdt = stack_np.dtype
    h, w = size

    def block(values, varies):  # (B|1, N) -> (B|1, h, w), or (B|1, 1, 1) where the value is constant
        v = values[:, :1] if not varies else values
        return to_numpy(v.reshape(v.shape[0], h if varies else 1, w if varies else 1), npdt)

    angle, scale, param = transform.values()
    turns = isinstance(angle, torch.Tensor) or isinstance(scale, torch.Tensor)
    pmap = frames.pmap
    maps = [block(frames.ax, turns), block(frames.ay, turns), block(frames.zs, isinstance(scale, torch.Tensor)),
            block(torch.zeros_like(frames.ax[:, :1]) if pmap is None else pmap, isinstance(param, torch.Tensor))]
    out = gather_image(stack_np, origin, size, *maps, **_term_tables(terms, npdt))
    return torch.from_numpy(out).reshape(out.shape[0], out.shape[1], h * w).to(pre.stack.device)  # (B, C, N)


def numba_gather(pre: PrefilteredStack, frames: PointFrames, terms: LookupTerms, quadratic: bool = False,
                 tile_hw: Optional[Tuple[int, int]] = None) -> torch.Tensor:
    """:func:`~torch_ifd.planar._lookup_numba.gather_points` on arbitrary points -> (B, C, N).

    ``tile_hw``: the points are the pixels of an (h, w) block in row-major order; they are then
    visited in 16 x 16 tiles (the texels of a tile's lookups stay in L2, where a row-major sweep
    streams every term's source rows again: docs/measurements.rst).
    """
    if tile_hw is not None:
        perm = tile_order(*tile_hw, pre.stack.device)
        vals = numba_gather(pre, frames.take(perm), terms, quadratic)
        out = torch.empty_like(vals)
        out[:, :, perm] = vals
        return out
    stack_np = pre.channels_last_numpy(quadratic)
    npdt = stack_np.dtype
    B = stack_np.shape[0]
    pm = torch.zeros_like(frames.cx) if frames.pmap is None else frames.pmap
    coords = [to_numpy(t.expand(B, -1), npdt) for t in (frames.cx, frames.cy, frames.ax, frames.ay, frames.zs, pm)]
    tables = _term_tables(terms, npdt)
    v = terms.variances
    var = {} if v is None else dict(slice_var=to_numpy(v[0], npdt), term_var=to_numpy(v[1], npdt))
    out = gather_points(stack_np, *coords, **tables, quadratic=quadratic, **var)
    return torch.from_numpy(out).permute(0, 2, 1).to(pre.stack.device)  # (B, C, N)


def _flat_map(v: ScalarOrMap, like: torch.Tensor) -> torch.Tensor:
    """A float or (B|1, 1, H, W) map as a (B|1, N) tensor."""
    if isinstance(v, torch.Tensor):
        return v.reshape(v.shape[0], -1)
    return torch.full((1, 1), float(v), dtype=like.dtype, device=like.device)


def point_frames(pre: PrefilteredStack, cx: torch.Tensor, cy: torch.Tensor, transform: Transform) -> PointFrames:
    """The :class:`PointFrames` of points ``cx, cy`` (B|1, N) under ``transform`` (flat (B|1, N) or floats)."""
    stack = pre.stack
    B, dt = stack.shape[0], stack.dtype
    ang, sc = _flat_map(transform.angle, cx), _flat_map(transform.scale, cx)
    ax, ay = sc * torch.cos(ang), sc * torch.sin(ang)
    zs = pre.per_octave * torch.log2(sc / pre.scale_ref)
    N = max(cx.shape[1], ax.shape[1])
    ax, ay, zs, cx, cy = (t.to(dt).expand(B, N) for t in (ax, ay, zs, cx, cy))
    param = transform.param
    pmap = _flat_map(param, cx).to(dt).expand(B, N) if isinstance(param, torch.Tensor) else None
    return PointFrames(cx, cy, ax, ay, zs, pmap)


def lookup(pre: PrefilteredStack, cx, cy, transform: Transform, terms: LookupTerms, *, backend: str,
           max_chunk_bytes: int, grad_inputs: Sequence, tile_hw: Optional[Tuple[int, int]] = None,
           quadratic: bool = False, origin: Optional[Tuple[int, int]] = None) -> torch.Tensor:
    """``s`` lookups per point: positions ``cx, cy`` (B|1, N), ``transform`` flat (B|1, N) or floats -> (B, C, N).

    ``grad_inputs``: the tensors a gradient may be needed for (the torch path is taken then).
    ``tile_hw``: the points are the pixels of an (h, w) block of the stack in row-major order, at
    ``origin = (y0, x0)``; the numba path then visits them in 16 x 16 tiles (linear lookups: the
    block kernel; quadratic ones: the point kernel on the points in tile order).
    """
    stack = pre.stack
    frames = point_frames(pre, cx, cy, transform)
    if frames.pmap is None:
        param = transform.param
        terms = terms.with_weights(member_weights(terms.weights, 0.0 if param is None else float(param)))
    if not use_numba(check_backend(backend), stack.device, stack.dtype, [stack, *grad_inputs, terms.weights]):
        return torch_gather(pre, frames, terms, max_chunk_bytes=max_chunk_bytes, quadratic=quadratic)
    if tile_hw is not None and origin is not None and not quadratic:
        return _numba_gather_block(pre, frames, terms, transform, origin=origin, size=tile_hw)
    return numba_gather(pre, frames, terms, quadratic, tile_hw)


def reduced_angle(angle: ScalarOrMap) -> ScalarOrMap:
    """A float angle far outside [-pi, pi] reduced to it (the same rotation): a float32 stack's
    lookups could not even hold 1e300, and libm reduces huge arguments exactly."""
    if isinstance(angle, float) and abs(angle) > 1e4:
        return math.atan2(math.sin(angle), math.cos(angle))
    return angle


def check_param(param, num_members: int, like: torch.Tensor) -> Optional[ScalarOrMap]:
    """Validate ``param``, a fractional member index in ``[0, num_members - 1]`` (float or map like ``like``)."""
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
    lo, hi = value_range(p)
    if lo < -1e-9 or hi > num_members - 1 + 1e-9:
        raise ValueError(
            f"param is a fractional index into the family's {num_members} members and must lie in "
            f"[0, {num_members - 1}], got values in [{lo:g}, {hi:g}]"
        )
    return p
