"""Environment-map shading with spherical IFD (paper Eq. 14): ``spherical_ifd`` and ``SphericalIFD``.

For a pixel with normal ``n``, view ``ω_o`` and BRDF ``ρ``, the outgoing radiance

.. math:: L = \\int_{S^2} E(\\omega)\\,\\rho(R\\omega, R\\omega_o)\\max(n\\cdot\\omega, 0)\\,d\\omega
          \\approx \\sum_{l<N}\\sum_{j\\le 2l} \\lambda_l^j(R\\omega_o)\\,f_l(R^\\top z^j)
          + \\sum_{k<K}\\Phi_k\\,\\rho(R\\omega_k, R\\omega_o)\\max(n\\cdot\\omega_k, 0)

is ``N**2`` lookups into the prefiltered band tables ``f_l`` of the residual map at the ``2N-1``
shared directions ``z^j`` rotated into the pixel's frame, weighted by IFD weights interpolated from a
table over the view direction in the local frame (and the material parameter), plus ``K`` exact
evaluations of the BRDF for the bright lights split off the map (:mod:`.lights`).

Local frame: for an isotropic BRDF the tangent is the view projected on the tangent plane, so the
weights depend on the view elevation only; for an anisotropic one it is ``tangent`` made orthogonal
to ``n``, and the frame's x and y axes are flipped (the BRDF is symmetric under ``x -> -x`` and
``y -> -y``) so that the view azimuth falls in ``[0, π/2]``, which is all the table holds.

Pixels whose view is below their surface (``n·ω_o <= 0``) get 0, like the BRDFs' ``eval``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple, Union

import torch

from .._backends import check_backend, needs_autograd, use_numba
from .._checks import check_int, check_real
from .._ops import traced_kernels
from .._state import StatefulModule, apply_to_container, without_caches
from .._tiling import chunks
from ._evaluate import cosine_weighted_sum, detail_chunks, pixel_order, shade_chunks, shade_fused
from ._ops import fused_shading
from .brdf import BRDF
from .directions import MAX_IFD_ORDER
from .environment import (PrefilteredEnvironment, ShadingTables, build_param_table, build_shading_tables,
                          environment_from_sh, prefilter_environment)
from .envmap import check_envmap, clean_envmap, envmap_directions, envmap_solid_angles
from .frames import ParamsLike, check_gbuffer, check_params, check_unit, local_frames, param_map_of, pixels
from .residual import auto_residual_samples, detail_correction_fused, supports_detail
from .tables import DEFAULT_TABLE_SCALE, INTERPOLATIONS, WeightTable

__all__ = [
    "SphericalIFD",
    "ShadingOptions",
    "spherical_ifd",
    "shade_reference",
    "local_frames",
    "PrefilteredEnvironment",
    "prefilter_environment",
    "environment_from_sh",
    "ShadingTables",
    "build_shading_tables",
    "shade_prefiltered",
]


def shade_prefiltered(
    env: PrefilteredEnvironment,
    tables: ShadingTables,
    normal: torch.Tensor,
    view: torch.Tensor,
    tangent: Optional[torch.Tensor] = None,
    params: ParamsLike = None,
    mask: Optional[torch.Tensor] = None,
    *,
    lookup: str = "table",
    backend: str = "auto",
    chunk: int = 16384,
    residual_samples: Union[int, str] = "auto",
) -> torch.Tensor:
    """Outgoing radiance ``(B, 3, H, W)`` of a G-buffer lit by a prefiltered environment (see :class:`SphericalIFD`).

    Half/bfloat16 G-buffers are shaded in float32 and the result cast back. ``residual_samples``:
    directions per pixel of the detail correction (:mod:`.residual`), ``"auto"`` or an int as in
    :class:`SphericalIFD` (with the lights of ``env``); it applies only where ``env.detail`` is
    present (``prefilter_environment(..., detail=True)``).
    """
    b = tables.brdf
    residual_samples = _resolve_residual_samples(residual_samples, b, env.light_dirs.shape[0], lookup)
    check_gbuffer(normal, view, tangent, mask, need_tangent=not b.isotropic, units=False)
    out_dtype = normal.dtype
    dtype = out_dtype if out_dtype in (torch.float32, torch.float64) else torch.float32
    normal, view = normal.to(dtype), view.to(dtype)
    param_map, albedo = check_params(params, b, normal, tables.param_range)
    if param_map is not None and tables.params is None:
        raise ValueError(f"params[{b.param_name!r}] needs the parameter table: build the tables with param_samples")
    B, _, H, W = normal.shape
    n, v = pixels(normal), pixels(view)
    # isotropic BRDFs use the view-aligned frame (their table has no azimuth): the tangent is not needed
    t = None if (tangent is None or b.isotropic) else pixels(tangent.to(dtype))
    p = None if param_map is None else pixels(param_map)[:, 0]
    idx = pixel_order(B, H, W, normal.device)
    if mask is not None:
        idx = idx[pixels(mask)[idx, 0]]
    grads = (normal, view, tangent, param_map, env.atlas, env.derivatives, env.light_power,
             None if env.detail is None else env.detail.atlas)
    # while dynamo traces the kernels run as a custom op (forward only: a gradient takes the torch path)
    traced = lookup == "table" and traced_kernels(backend, normal.device, dtype) and not needs_autograd(grads)
    fused = not traced and use_numba(backend, normal.device, dtype, grads,
                                     None if lookup == "table" else f"lookup={lookup!r}")
    sub = (n[idx], v[idx], None if t is None else t[idx], None if p is None else p[idx])
    check_unit(sub[0], "normal", None)  # (P, 3): the shaded pixels only
    check_unit(sub[1], "view", None)
    if traced:
        vals = fused_shading(env, tables, *sub, residual_samples=residual_samples)
    else:
        vals = shade_fused(env, tables, *sub) if fused else shade_chunks(env, tables, *sub, lookup, chunk)
    if residual_samples and env.detail is not None and not traced:
        nodes = tables.detail_nodes(p)
        detail = (detail_correction_fused(env.detail, b, residual_samples, *sub, **nodes) if fused
                  else detail_chunks(env, b, *sub, residual_samples, chunk, **nodes))
        vals = vals + detail.to(vals.dtype)
    img = n.new_zeros(n.shape[0], 3).index_put((idx,), vals.to(dtype)).reshape(B, H, W, 3).permute(0, 3, 1, 2)
    return (img if albedo is None else img * albedo).to(out_dtype)


@dataclass(frozen=True)
class ShadingOptions:
    """The options of :class:`SphericalIFD` and :func:`spherical_ifd` beyond ``brdf``, ``order`` and
    ``lights``, with their defaults: the one place they are written (the signatures read them from
    here) and validated (:meth:`resolve`). Their meaning is documented in :class:`SphericalIFD`."""

    view_samples: int = 64
    azimuth_samples: int = 16
    param_samples: int = 16
    table_scale: Optional[float] = None
    lookup: str = "table"
    interpolation: str = "quadratic"
    chunk: int = 16384
    backend: str = "auto"
    param_range: Optional[tuple] = None
    slice_nodes: Optional[int] = None
    light_block: Union[int, str] = "auto"
    residual_samples: Union[int, str] = "auto"

    def resolve(self, brdf: BRDF, order: int, lights: int) -> dict:
        """The validated options (``"auto"`` and None defaults resolved), with ``brdf``, ``order`` and
        ``lights``, by attribute name."""
        if not isinstance(brdf, BRDF):
            raise TypeError(f"brdf must be a torch_ifd.sphere BRDF (Lambert, GGX, ...), got {type(brdf).__name__}")
        if self.lookup not in ("table", "sh"):
            raise ValueError(f"lookup must be 'table' or 'sh', got {self.lookup!r}")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {self.interpolation!r}")
        block = self.light_block if self.light_block == "auto" else check_int(self.light_block, "light_block", minimum=1)
        lights = check_int(lights, "lights", minimum=0)
        samples = _resolve_residual_samples(self.residual_samples, brdf, lights, self.lookup)
        return dict(
            brdf=brdf,
            order=check_int(order, "order", minimum=1, maximum=MAX_IFD_ORDER),
            lights=lights,
            view_samples=check_int(self.view_samples, "view_samples", minimum=2),
            azimuth_samples=check_int(self.azimuth_samples, "azimuth_samples", minimum=2),
            param_samples=check_int(self.param_samples, "param_samples", minimum=2),
            interpolation=self.interpolation,
            table_scale=float(DEFAULT_TABLE_SCALE[self.interpolation] if self.table_scale is None
                              else check_real(self.table_scale, "table_scale", minimum=1.0)),
            lookup=self.lookup,
            backend=check_backend(self.backend),
            param_range=_check_param_range_arg(self.param_range, brdf),
            chunk=check_int(self.chunk, "chunk", minimum=1),
            light_block=block,
            slice_nodes=None if self.slice_nodes is None else check_int(self.slice_nodes, "slice_nodes", minimum=4),
            residual_samples=samples,
        )


class SphericalIFD(StatefulModule):
    """Shade G-buffers lit by an environment map with a BRDF, by spherical IFD (paper §4.2, §5.2).

    Parameters
    ----------
    brdf : BRDF
        ``Lambert``, ``Phong``, ``GGX``, ``AnisotropicGGX``, ``MERL`` or a sum of them.
    order : int
        Number of SH bands ``N`` (``1 <= N <= 32``); ``N**2`` lookups per pixel.
    lights : int
        Number ``K`` of brightest texels shaded exactly as point lights (0: plain IFD as in the paper).
    view_samples, azimuth_samples, param_samples : int
        Resolution of the weight table over view elevation, view azimuth (anisotropic BRDFs only) and
        the BRDF's varying parameter (built on the first ``forward`` that passes it). The weight
        tables are cached on disk (``$TORCH_IFD_CACHE`` or ``~/.cache/torch_ifd``, see
        :func:`~torch_ifd.sphere.tables.cached_weight_table`), so later modules with the same BRDF,
        order and settings load them in milliseconds.
    table_scale : float, optional
        Rows per band of the prefiltered tables: ``H_l = ceil(table_scale (l+1))`` (default 16, or 8
        for ``interpolation="cubic"``).
    lookup : {"table", "sh"}
        ``"table"``: lookups into the tabulated ``f_l`` (fast); ``"sh"``: evaluate the SH
        expansion of ``f_l`` at every lookup (paper Eq. 11, last line; exact, slow, for checks).
    interpolation : {"quadratic", "linear", "cubic"}
        How ``"table"`` lookups interpolate (:func:`~torch_ifd.sphere.tables.build_band_atlas`).
        ``"quadratic"`` (default): bilinear minus a curvature correction from the exact second
        derivatives of ``f_l`` at the cell centre; error ``O(table_scale**-3)``. ``"linear"``: plain
        bilinear lookups, ``O(table_scale**-2)``, the fastest. ``"cubic"``: bicubic Hermite from the
        exact slopes, ``O(table_scale**-4)``, the slowest. The tables hold 3x (quadratic) or 4x
        (cubic) the values of bilinear ones. Measured errors and times: ``docs/measurements.rst``.
    chunk : int
        Pixels per chunk (bounds peak memory to about ``chunk * (N**2 + K) * 40`` bytes).
    param_range : (float, float), optional
        Range over which the BRDF's varying parameter is tabulated (default ``brdf.param_range``);
        a narrower range is cheaper to build and more accurate.
    light_block : int or "auto"
        Size (texels) of the square clusters that become lights (:func:`~torch_ifd.sphere.extract_lights`).
        ``1``: single texels, exact against texel quadrature and exactly equivariant under rotations by
        whole texels. ``"auto"`` (default): the largest power of two dividing ``H`` whose angular size
        ``block * π / H`` is at most a third of the BRDF's lobe width (a sixth with ``residual_samples``),
        so that ``K`` lights cover more of large bright areas (measured: ``docs/measurements.rst``).
    slice_nodes : int, optional
        Gauss–Legendre nodes in θ of a uniform grid for projecting BRDF slices (see
        :func:`~torch_ifd.sphere.tables.quadrature_size`). Default: per-view grids graded toward the
        mirror direction, whose size does not grow with narrower lobes
        (:func:`~torch_ifd.sphere.tables.brdf_sh_slices`).
    backend : {"auto", "torch", "numba"}
        ``"torch"``: differentiable ``grid_sample`` path (any device). ``"numba"``: fused CPU kernel
        (no autograd; table lookups only). ``"auto"`` takes the kernel on CPU when no gradient is needed.
    residual_samples : int or "auto"
        Directions per pixel of the residual detail correction (:mod:`torch_ifd.sphere.residual`):
        what ``order`` bands miss of the residual map, sampled along the GGX lobe (0: off). It
        removes most of the error of glossy lobes at grazing views and of maps with fine detail, at a
        cost under the shading time of 0 samples (measured: ``docs/measurements.rst``), deterministic
        (the same directions for every pixel, no noise). Needs a GGX or AnisotropicGGX lobe (alone
        or summed with smooth lobes) and a map given to :meth:`prefilter` (maps given to :meth:`prefilter_sh` have no residual).
        ``"auto"`` (default): when the BRDF has such a lobe, ``lights > 0`` and ``lookup="table"``,
        128 directions for GGX with ``alpha >= 0.3`` and 128 for AnisotropicGGX with both alphas
        ``>= 0.2``, more for sharper lobes, up to twice that
        (:func:`~torch_ifd.sphere.residual.auto_residual_samples`); otherwise 0, so that Lambert,
        Phong, MERL, ``lights=0`` (plain IFD, whose residual still holds the bright sources) and
        ``lookup="sh"`` shade as without the correction. The attribute holds the resolved count.

    Examples
    --------
    >>> import torch, torch_ifd as ifd
    >>> shader = ifd.SphericalIFD(ifd.sphere.Lambert(), order=3, lights=0)
    >>> env = torch.ones(3, 8, 16)
    >>> shader = shader.prefilter(env)
    >>> n = torch.tensor([0.0, 0.0, 1.0]).reshape(1, 3, 1, 1).expand(1, 3, 2, 2)
    >>> shader(n, n).shape
    torch.Size([1, 3, 2, 2])

    Notes
    -----
    Cost: prefilter O(N n) for an ``n``-texel map (exact SH projection as matrix products, then one
    table per band); shading O(N² + K) per pixel. The error has three parts: SH truncation of the
    residual map (the only part with ``lookup="sh"`` and exact tables), interpolation of
    ``f_l`` (see ``interpolation``), and interpolation of the weights over the view
    (``view_samples``). Differentiable with respect to the map (through ``prefilter``) and to
    per-pixel parameters and albedo.
    """

    # float64 tables stay float64 under .half() / .float() (cast at use); only their device follows
    _float64_buffers = ("directions", "weights")
    _containers = ("_env", "_param_wt")
    _float64_containers = ("_env", "_param_wt")

    def __init__(
        self,
        brdf: BRDF,
        order: int = 12,
        lights: int = 256,
        *,
        view_samples: int = ShadingOptions.view_samples,
        azimuth_samples: int = ShadingOptions.azimuth_samples,
        param_samples: int = ShadingOptions.param_samples,
        table_scale: Optional[float] = ShadingOptions.table_scale,
        lookup: str = ShadingOptions.lookup,
        chunk: int = ShadingOptions.chunk,
        backend: str = ShadingOptions.backend,
        param_range: Optional[tuple] = ShadingOptions.param_range,
        slice_nodes: Optional[int] = ShadingOptions.slice_nodes,
        light_block: Union[int, str] = ShadingOptions.light_block,
        interpolation: str = ShadingOptions.interpolation,
        residual_samples: Union[int, str] = ShadingOptions.residual_samples,
    ):
        super().__init__()
        options = ShadingOptions(view_samples=view_samples, azimuth_samples=azimuth_samples,
                                 param_samples=param_samples, table_scale=table_scale, lookup=lookup,
                                 interpolation=interpolation, chunk=chunk, backend=backend, param_range=param_range,
                                 slice_nodes=slice_nodes, light_block=light_block, residual_samples=residual_samples)
        opts = options.resolve(brdf, order, lights)
        for name, value in opts.items():
            setattr(self, name, value)
        tables = build_shading_tables(brdf, self.order, self.view_samples, self.azimuth_samples,
                                      param_range=self.param_range, slice_nodes=self.slice_nodes)
        self.register_buffer("directions", tables.directions, persistent=False)
        self.register_buffer("dir_index", tables.dir_index, persistent=False)
        self.register_buffer("band_of", tables.band_of, persistent=False)
        self.register_buffer("weights", tables.views.table, persistent=False)
        self._wt = tables.views
        self._param_wt: Optional[WeightTable] = None
        self._env: Optional[PrefilteredEnvironment] = None

    def _after_apply(self) -> None:
        self._wt = without_caches(self._wt, table=self.weights)
        self.brdf = self.brdf.to_device(self.weights.device)  # e.g. a MERL table

    # ------------------------------------------------------------------ prefilter
    def prefilter(self, env: torch.Tensor) -> "SphericalIFD":
        """Split the lights off ``env`` ``(3, H, 2H)`` and tabulate its prefiltered bands. Returns ``self``.

        Negative values (lossy-compression noise) are clamped to 0. Differentiable in ``env``.
        """
        check_envmap(env)
        block = _light_block_for(self.light_block, self.brdf, env.shape[1], self.residual_samples)
        self._env = prefilter_environment(env, self.order, self.lights, block, self.lookup, self.table_scale,
                                          self.interpolation, self.residual_samples > 0)
        return self

    def prefilter_sh(self, coeffs: torch.Tensor) -> "SphericalIFD":
        """Use a band-limited environment given by SH coefficients ``(3, >= order**2)`` (no lights)."""
        if not isinstance(coeffs, torch.Tensor) or coeffs.dim() != 2 or coeffs.shape[0] != 3 or coeffs.shape[1] < self.order**2:
            raise ValueError(f"coeffs must have shape (3, >= {self.order ** 2}), got {getattr(coeffs, 'shape', None)}")
        self._env = environment_from_sh(coeffs, self.order, self.lookup, self.table_scale,
                                        interpolation=self.interpolation)
        return self

    @property
    def environment(self) -> Optional[PrefilteredEnvironment]:
        """The :class:`PrefilteredEnvironment` of the last :meth:`prefilter` (None before)."""
        return self._env

    # read-only views kept for code written against the attributes of earlier versions
    env_sh = property(lambda self: None if self._env is None else self._env.sh)
    atlas = property(lambda self: None if self._env is None else self._env.atlas)
    light_dirs = property(lambda self: None if self._env is None else self._env.light_dirs)
    light_power = property(lambda self: None if self._env is None else self._env.light_power)

    def tables(self, with_param: bool = False) -> ShadingTables:
        """The module's :class:`ShadingTables` (``with_param``: the parameter table too, built on first use)."""
        t = ShadingTables(self.brdf, self.order, self.directions, self.dir_index, self.band_of, self._wt, self.param_range)
        if with_param:
            if self._param_wt is None:
                self._param_wt = build_param_table(t, self.param_samples, self.view_samples, self.azimuth_samples,
                                                   self.slice_nodes)
                self._param_wt = apply_to_container(self._param_wt, lambda x: x.to(self.weights.device), keep_dtype=True)
            t.params = self._param_wt
        return t

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        normal: torch.Tensor,
        view: torch.Tensor,
        tangent: Optional[torch.Tensor] = None,
        params: ParamsLike = None,
        mask: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """Outgoing radiance ``(B, 3, H, W)``.

        Parameters
        ----------
        normal, view : Tensor, shape (B, 3, H, W)
            World-space unit normals and directions toward the eye.
        tangent : Tensor, shape (B, 3, H, W), optional
            Required for anisotropic BRDFs (x axis of the local frame; made orthogonal to ``normal``).
        params : dict, optional
            ``{brdf.param_name: float or (B, 1, H, W) map}`` (within ``brdf.param_range``) and/or
            ``{"albedo": float or (B, 1 or 3, H, W) map}`` multiplying the result.
        mask : bool Tensor, shape (B, 1, H, W), optional
            Pixels to shade; others are 0 and their normals are not checked.
        """
        if self._env is None:
            raise RuntimeError("call prefilter(env) before shading")
        with_param = isinstance(params, dict) and self.brdf.param_name is not None and self.brdf.param_name in params
        return shade_prefiltered(self._env, self.tables(with_param), normal, view, tangent, params, mask,
                                 lookup=self.lookup, backend=self.backend, chunk=self.chunk,
                                 residual_samples=self.residual_samples)


def _resolve_residual_samples(residual_samples, brdf: BRDF, lights: int, lookup: str) -> int:
    """The directions per pixel of the detail correction that ``residual_samples`` asks for.

    ``"auto"``: :func:`~.residual.auto_residual_samples` of the BRDF where the correction applies and
    pays: a GGX-type lobe, ``lights > 0`` (without lights the residual keeps the map's bright sources,
    whose few samples would be noisy, and ``lights=0`` is plain band-limited IFD) and table lookups
    (``lookup="sh"`` is the exact band-limited check path). Otherwise 0.
    """
    if isinstance(residual_samples, str):
        if residual_samples != "auto":
            raise ValueError(f"residual_samples must be 'auto' or an int >= 0, got {residual_samples!r}")
        return auto_residual_samples(brdf) if lights > 0 and lookup == "table" else 0
    samples = check_int(residual_samples, "residual_samples", minimum=0)
    if samples and not supports_detail(brdf):
        raise ValueError(f"residual_samples > 0 needs a GGX or AnisotropicGGX lobe (alone or in a sum with smooth "
                         f"lobes), got {brdf!r}; pass residual_samples=0")
    return samples


def _check_param_range_arg(param_range, brdf: BRDF) -> Tuple[float, float]:
    if param_range is None:
        return tuple(brdf.param_range)
    if len(param_range) != 2:
        raise ValueError(f"param_range must be (low, high), got {param_range!r}")
    lo = check_real(param_range[0], "param_range[0]", minimum=0.0, strict_minimum=brdf.param_log)
    hi = check_real(param_range[1], "param_range[1]", minimum=lo, strict_minimum=True)
    return (lo, hi)


def _light_block_for(light_block, brdf: BRDF, height: int, residual_samples: int = 0) -> int:
    """Size of the light clusters (see ``SphericalIFD(light_block=...)``)."""
    if light_block != "auto":
        if height % light_block:
            raise ValueError(f"light_block {light_block} must divide the map height {height}")
        return light_block
    # with residual samples the bands' misses are corrected, and what remains is the point-light
    # approximation of each cluster: smaller clusters (measured: courtyard, 96 samples, 0.94% -> 0.81%)
    width = float(brdf.lobe_width(brdf.default_param())) / (6 if residual_samples else 3)
    b = 1
    while height % (2 * b) == 0 and 2 * b * math.pi / height <= width:
        b *= 2
    return b


def spherical_ifd(
    env: torch.Tensor,
    normal: torch.Tensor,
    view: torch.Tensor,
    brdf: BRDF,
    order: int = 12,
    lights: int = 256,
    tangent: Optional[torch.Tensor] = None,
    params: ParamsLike = None,
    *,
    mask: Optional[torch.Tensor] = None,
    view_samples: int = ShadingOptions.view_samples,
    azimuth_samples: int = ShadingOptions.azimuth_samples,
    param_samples: int = ShadingOptions.param_samples,
    table_scale: Optional[float] = ShadingOptions.table_scale,
    lookup: str = ShadingOptions.lookup,
    chunk: int = ShadingOptions.chunk,
    backend: str = ShadingOptions.backend,
    param_range: Optional[tuple] = ShadingOptions.param_range,
    slice_nodes: Optional[int] = ShadingOptions.slice_nodes,
    light_block: Union[int, str] = ShadingOptions.light_block,
    interpolation: str = ShadingOptions.interpolation,
    residual_samples: Union[int, str] = ShadingOptions.residual_samples,
) -> torch.Tensor:
    """Functional form of :class:`SphericalIFD` (same options, :class:`ShadingOptions`): tabulates,
    prefilters and shades once (``tangent``, ``params``, ``mask`` as in :meth:`SphericalIFD.forward`).

    Builds the tables (:func:`build_shading_tables`) and the environment
    (:func:`prefilter_environment`) and calls :func:`shade_prefiltered`; keep a
    :class:`SphericalIFD` to shade many G-buffers with one BRDF and map.
    """
    options = ShadingOptions(view_samples=view_samples, azimuth_samples=azimuth_samples, param_samples=param_samples,
                             table_scale=table_scale, lookup=lookup, interpolation=interpolation, chunk=chunk,
                             backend=backend, param_range=param_range, slice_nodes=slice_nodes,
                             light_block=light_block, residual_samples=residual_samples)
    o = options.resolve(brdf, order, lights)
    with_param = isinstance(params, dict) and brdf.param_name is not None and brdf.param_name in params
    tables = build_shading_tables(brdf, o["order"], o["view_samples"], o["azimuth_samples"],
                                  o["param_samples"] if with_param else None, o["param_range"], o["slice_nodes"])
    check_envmap(env)
    block = _light_block_for(o["light_block"], brdf, env.shape[1], o["residual_samples"])
    pre = prefilter_environment(env, o["order"], o["lights"], block, o["lookup"], o["table_scale"], o["interpolation"],
                                o["residual_samples"] > 0)
    return shade_prefiltered(pre, tables, normal, view, tangent, params, mask, lookup=o["lookup"],
                             backend=o["backend"], chunk=o["chunk"], residual_samples=o["residual_samples"])


def shade_reference(
    env: torch.Tensor,
    normal: torch.Tensor,
    view: torch.Tensor,
    brdf: BRDF,
    tangent: Optional[torch.Tensor] = None,
    params: ParamsLike = None,
    mask: Optional[torch.Tensor] = None,
    budget: int = 2**21,
) -> torch.Tensor:
    """Brute-force quadrature over every texel with the BRDF's ``eval`` (the ground truth):

    .. math:: L = \\sum_{ij} E_{ij}\\,\\rho(R\\omega_{ij}, R\\omega_o)\\max(n\\cdot\\omega_{ij}, 0)\\,\\Omega_{ij}

    with exact texel solid angles :math:`\\Omega_{ij}`. Cost O(pixels × texels). Negative texels are
    clamped to 0 like in ``SphericalIFD.prefilter``.
    """
    check_envmap(env)
    b = brdf
    check_gbuffer(normal, view, tangent, mask, need_tangent=not b.isotropic)
    dtype = normal.dtype
    B, _, H, W = normal.shape
    e = clean_envmap(env).to(dtype)
    h = e.shape[1]
    dirs = envmap_directions(h, dtype=dtype, device=normal.device).reshape(-1, 3)
    rad = (e * envmap_solid_angles(h, dtype=dtype, device=normal.device)[None, :, None]).reshape(3, -1).T  # (T, 3)
    keep = rad.abs().sum(-1) > 0
    dirs, rad = dirs[keep], rad[keep]
    n, v = pixels(normal), pixels(view)
    t = None if tangent is None else pixels(tangent)
    p = None
    if params is not None and b.param_name in params:
        p = pixels(param_map_of(params[b.param_name], "param", normal))[:, 0]
    x, y, wo = local_frames(n, v, t)
    T = dirs.shape[0]
    per = max(1, budget // max(T, 1))
    out = []
    for sl in chunks(n.shape[0], per):
        wi = torch.stack([x[sl] @ dirs.T, y[sl] @ dirs.T, n[sl] @ dirs.T], -1)
        rho = b.eval(wi, wo[sl, None, :], None if p is None else p[sl, None])
        val = cosine_weighted_sum(rho, wi, rad)
        out.append(torch.where((wo[sl, 2] > 0)[:, None], val, torch.zeros((), dtype=dtype)))
    res = torch.cat(out).reshape(B, H, W, 3).permute(0, 3, 1, 2)
    if mask is not None:
        res = res * mask
    if params is not None and "albedo" in params:
        res = res * params["albedo"]
    return res
