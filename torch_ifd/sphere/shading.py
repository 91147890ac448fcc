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
from typing import Dict, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F

from .._checks import check_finite, check_image, check_int, check_real, check_scalar_or_map
from .brdf import BRDF
from .directions import MAX_IFD_ORDER, zh_directions
from .envmap import check_envmap, clean_envmap, envmap_directions, envmap_solid_angles, sh_project
from .harmonics import real_sh
from .lights import extract_lights
from .tables import band_scale, build_band_atlas, build_weight_table

__all__ = ["SphericalIFD", "spherical_ifd", "shade_reference", "local_frames"]

ParamsLike = Optional[Dict[str, Union[float, torch.Tensor]]]


# ---------------------------------------------------------------------------------------------- validation
def _check_unit(x: torch.Tensor, name: str, mask: Optional[torch.Tensor], tol: float = 1e-3) -> None:
    # one pass: |x|^2 is NaN/Inf whenever a component is, so this also checks finiteness
    sq = (x.detach() * x.detach()).sum(1, keepdim=True)
    bad = ~((sq - 1).abs() <= 2 * tol)
    if mask is not None:
        bad = bad & mask
    if bool(bad.any()):
        vals = sq[bad].sqrt()
        raise ValueError(
            f"{name} must hold finite unit vectors (|{name}| = 1 within {tol:g}) at every pixel; {int(bad.sum())} "
            f"pixels are not (norms in [{float(vals.min()):.4g}, {float(vals.max()):.4g}], NaN/Inf count as bad); "
            f"normalise it, or pass mask= to skip background pixels"
        )


def _check_gbuffer(normal, view, tangent, mask, need_tangent: bool):
    check_image(normal, "normal")  # finiteness is checked with the unit norm below
    if normal.shape[1] != 3:
        raise ValueError(f"normal must have shape (B, 3, H, W), got shape {tuple(normal.shape)}")
    check_image(view, "view")
    if view.shape != normal.shape:
        raise ValueError(f"view must have the shape of normal {tuple(normal.shape)}, got {tuple(view.shape)}")
    if mask is not None:
        if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
            raise TypeError(f"mask must be a bool tensor of shape (B, 1, H, W), got {type(mask).__name__}")
        if mask.shape != (normal.shape[0], 1) + tuple(normal.shape[2:]):
            raise ValueError(
                f"mask must have shape {(normal.shape[0], 1) + tuple(normal.shape[2:])}, got {tuple(mask.shape)}"
            )
    _check_unit(normal, "normal", mask)
    _check_unit(view, "view", mask)
    if need_tangent and tangent is None:
        raise ValueError("tangent is required for an anisotropic BRDF: pass a (B, 3, H, W) tangent map")
    if tangent is not None:
        check_image(tangent, "tangent", finite=True)
        if tangent.shape != normal.shape:
            raise ValueError(f"tangent must have the shape of normal {tuple(normal.shape)}, got {tuple(tangent.shape)}")
        perp = tangent - (tangent * normal).sum(1, keepdim=True) * normal
        pn = perp.detach().norm(dim=1)
        if mask is not None:
            pn = pn[mask[:, 0]]
        if pn.numel() and bool((pn < 1e-6).any()):
            raise ValueError("tangent must not be parallel to normal (or zero) at any shaded pixel")


def _pixels(x: torch.Tensor) -> torch.Tensor:
    return x.permute(0, 2, 3, 1).reshape(-1, x.shape[1])


def local_frames(n: torch.Tensor, v: torch.Tensor, t: Optional[torch.Tensor]):
    """Local shading frames of pixels ``(P, 3)``: returns x, y axes and the local view ``(P, 3)``.

    Isotropic (``t is None``): x is the view projected on the tangent plane (any perpendicular at
    normal incidence), so the local view is ``(sin θo, 0, cos θo)``. Anisotropic: x is ``t`` made
    orthogonal to ``n``; x and y are flipped per pixel so that the local view has ``x, y >= 0``.
    """
    vn = (v * n).sum(-1, keepdim=True)
    if t is None:
        xv = v - vn * n
        alt = torch.where(
            n[:, :1].abs() < 0.9,
            torch.tensor([1.0, 0.0, 0.0], dtype=n.dtype, device=n.device),
            torch.tensor([0.0, 1.0, 0.0], dtype=n.dtype, device=n.device),
        )
        alt = alt - (alt * n).sum(-1, keepdim=True) * n
        small = xv.norm(dim=-1, keepdim=True) < 1e-7
        x = torch.where(small, alt, xv)
        x = x / x.norm(dim=-1, keepdim=True)
        y = torch.cross(n, x, dim=-1)
    else:
        x = t - (t * n).sum(-1, keepdim=True) * n
        x = x / x.norm(dim=-1, keepdim=True)
        y = torch.cross(n, x, dim=-1)
        sx = torch.where((v * x).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(n.dtype)
        sy = torch.where((v * y).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(n.dtype)
        x, y = x * sx, y * sy
    wo = torch.stack([(v * x).sum(-1), (v * y).sum(-1), vn[:, 0]], -1)
    return x, y, wo


# ---------------------------------------------------------------------------------------------- module
class SphericalIFD(torch.nn.Module):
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
        the BRDF's varying parameter (built on the first ``forward`` that passes it).
    table_scale : float
        Rows per band of the prefiltered tables: ``H_l = ceil(table_scale (l+1))``.
    lookup : {"table", "sh"}
        ``"table"``: bilinear lookups into the tabulated ``f_l`` (fast); ``"sh"``: evaluate the SH
        expansion of ``f_l`` at every lookup (paper Eq. 11, last line; exact, slow, for checks).
    chunk : int
        Pixels per chunk (bounds peak memory to about ``chunk * (N**2 + K) * 40`` bytes).
    param_range : (float, float), optional
        Range over which the BRDF's varying parameter is tabulated (default ``brdf.param_range``);
        a narrower range is cheaper to build and more accurate.
    light_block : int or "auto"
        Size (texels) of the square clusters that become lights (:func:`~torch_ifd.sphere.extract_lights`).
        ``1``: single texels, exact against texel quadrature and exactly equivariant under rotations by
        whole texels. ``"auto"`` (default): the largest power of two dividing ``H`` whose angular size
        ``block * π / H`` is at most a third of the BRDF's lobe width, so that ``K`` lights cover more
        of large bright areas (measured: GGX 0.3 order 12, courtyard 128x256, 2.9% -> 1.0%).
    slice_nodes : int, optional
        Gauss–Legendre nodes in θ for projecting BRDF slices (default: from the lobe width, see
        :func:`~torch_ifd.sphere.tables.quadrature_size`).
    backend : {"auto", "torch", "numba"}
        ``"torch"``: differentiable ``grid_sample`` path (any device). ``"numba"``: fused CPU kernel
        (no autograd; table lookups only). ``"auto"`` takes the kernel on CPU when no gradient is needed.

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
    residual map (the only part with ``lookup="sh"`` and exact tables), bilinear interpolation of
    ``f_l`` (shrinks as ``table_scale**-2``), and interpolation of the weights over the view
    (``view_samples``). Differentiable with respect to the map (through ``prefilter``) and to
    per-pixel parameters and albedo.
    """

    def __init__(
        self,
        brdf: BRDF,
        order: int = 12,
        lights: int = 256,
        *,
        view_samples: int = 64,
        azimuth_samples: int = 16,
        param_samples: int = 16,
        table_scale: float = 16.0,
        lookup: str = "table",
        chunk: int = 16384,
        backend: str = "auto",
        param_range: Optional[tuple] = None,
        slice_nodes: Optional[int] = None,
        light_block: Union[int, str] = "auto",
    ):
        super().__init__()
        if not isinstance(brdf, BRDF):
            raise TypeError(f"brdf must be a torch_ifd.sphere BRDF (Lambert, GGX, ...), got {type(brdf).__name__}")
        self.brdf = brdf
        self.order = check_int(order, "order", minimum=1, maximum=MAX_IFD_ORDER)
        self.lights = check_int(lights, "lights", minimum=0)
        self.view_samples = check_int(view_samples, "view_samples", minimum=2)
        self.azimuth_samples = check_int(azimuth_samples, "azimuth_samples", minimum=2)
        self.param_samples = check_int(param_samples, "param_samples", minimum=2)
        self.table_scale = check_real(table_scale, "table_scale", minimum=1.0)
        if lookup not in ("table", "sh"):
            raise ValueError(f"lookup must be 'table' or 'sh', got {lookup!r}")
        self.lookup = lookup
        if backend not in ("auto", "torch", "numba"):
            raise ValueError(f"backend must be 'auto', 'torch' or 'numba', got {backend!r}")
        self.backend = backend
        if param_range is None:
            self.param_range = tuple(brdf.param_range)
        else:
            if len(param_range) != 2:
                raise ValueError(f"param_range must be (low, high), got {param_range!r}")
            lo = check_real(param_range[0], "param_range[0]", minimum=0.0, strict_minimum=brdf.param_log)
            hi = check_real(param_range[1], "param_range[1]", minimum=lo, strict_minimum=True)
            self.param_range = (lo, hi)
        self._numba_cache = {}
        self.chunk = check_int(chunk, "chunk", minimum=1)
        N = self.order
        dirs = zh_directions(N)
        self.register_buffer("directions", dirs, persistent=False)
        self.register_buffer("dir_index", torch.tensor([j for l in range(N) for j in range(2 * l + 1)]), persistent=False)
        self.register_buffer("band_of", torch.tensor([l for l in range(N) for _ in range(2 * l + 1)]), persistent=False)
        if light_block != "auto":
            light_block = check_int(light_block, "light_block", minimum=1)
        self.light_block = light_block
        self.slice_nodes = None if slice_nodes is None else check_int(slice_nodes, "slice_nodes", minimum=4)
        wt = build_weight_table(brdf, N, self.view_samples, self.azimuth_samples, n_theta=self.slice_nodes)
        self.table_seconds = wt.seconds
        self._wt = wt
        self.register_buffer("weights", wt.table, persistent=False)
        self._param_wt = None
        self.prefilter_seconds = None
        # filled by prefilter(); buffers so that .to(device) moves them (rebuildable: not persistent)
        for name in ("env_sh", "atlas", "light_dirs", "light_power"):
            self.register_buffer(name, None, persistent=False)

    # ------------------------------------------------------------------ prefilter
    def prefilter(self, env: torch.Tensor) -> "SphericalIFD":
        """Split the lights off ``env`` ``(3, H, 2H)`` and tabulate its prefiltered bands. Returns ``self``.

        Negative values (lossy-compression noise) are clamped to 0. Differentiable in ``env``.
        """
        import time

        t0 = time.perf_counter()
        check_envmap(env)
        e = clean_envmap(env.to(torch.float64))
        h = e.shape[1]
        block = self._block_for(h)
        k = min(self.lights, (h // block) * (e.shape[2] // block) - 1)
        if block == 1:
            residual, ldirs, lpow = extract_lights(e, k, 1)
        else:
            # half the lights on single texels (compact, intense sources stay exact), half on clusters
            # of the residual (large bright areas)
            k1 = k // 2
            r1, d1, p1 = extract_lights(e, k1, 1)
            residual, d2, p2 = extract_lights(r1, k - k1, block)
            ldirs, lpow = torch.cat([d1, d2]), torch.cat([p1, p2])
        sh = sh_project(residual, self.order)
        self.env_sh = sh
        self.light_dirs, self.light_power = ldirs, lpow
        if self.lookup == "table":
            atlas = build_band_atlas(sh, self.order, self.table_scale)
            self.atlas = atlas.atlas
            self._atlas_geometry(atlas)
        self._numba_cache = {}
        self.prefilter_seconds = time.perf_counter() - t0
        return self

    def _block_for(self, height: int) -> int:
        if self.light_block != "auto":
            b = self.light_block
            if height % b:
                raise ValueError(f"light_block {b} must divide the map height {height}")
            return b
        width = float(self.brdf.lobe_width(self.brdf.default_param()))
        b = 1
        while height % (2 * b) == 0 and 2 * b * math.pi / height <= width / 3:
            b *= 2
        return b

    def prefilter_sh(self, coeffs: torch.Tensor) -> "SphericalIFD":
        """Use a band-limited environment given by SH coefficients ``(3, >= order**2)`` (no lights)."""
        if not isinstance(coeffs, torch.Tensor) or coeffs.dim() != 2 or coeffs.shape[0] != 3 or coeffs.shape[1] < self.order**2:
            raise ValueError(f"coeffs must have shape (3, >= {self.order ** 2}), got {getattr(coeffs, 'shape', None)}")
        sh = coeffs[:, : self.order**2].to(torch.float64)
        self.env_sh = sh
        self.light_dirs = sh.new_zeros(0, 3)
        self.light_power = sh.new_zeros(0, 3)
        if self.lookup == "table":
            atlas = build_band_atlas(sh, self.order, self.table_scale)
            self.atlas = atlas.atlas
            self._atlas_geometry(atlas)
        self._numba_cache = {}
        return self

    def _atlas_geometry(self, atlas) -> None:
        ha, wa = atlas.atlas.shape[1:]
        h = torch.tensor(atlas.heights, dtype=torch.float64)[self.band_of]
        r0 = torch.tensor(atlas.row0, dtype=torch.float64)[self.band_of]
        # texel row a <-> theta = pi (a - 0.5) / H_l; atlas row = r0 + a; normalised for align_corners=True
        self._sy = (h / math.pi) * 2 / (ha - 1)
        self._oy = (r0 + 0.5) * 2 / (ha - 1) - 1
        self._sx = (2 * h / (2 * math.pi)) * 2 / (wa - 1)
        self._ox = torch.full_like(h, 0.5 * 2 / (wa - 1) - 1)
        # the same map in texel units, for the fused kernel
        self._texel_geometry = (h / math.pi, r0 + 0.5, h / math.pi, torch.full_like(h, 0.5))

    # ------------------------------------------------------------------ parameter tables
    def _param_table(self):
        if self._param_wt is None:
            b = self.brdf
            lo, hi = self.param_range
            u = torch.linspace(0, 1, self.param_samples, dtype=torch.float64)
            vals = lo * (hi / lo) ** u if b.param_log else lo + (hi - lo) * u
            self._param_wt = build_weight_table(b, self.order, self.view_samples, self.azimuth_samples, vals.tolist(), n_theta=self.slice_nodes)
            self.param_table_seconds = self._param_wt.seconds
        return self._param_wt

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
        if self.env_sh is None:
            raise RuntimeError("call prefilter(env) before shading")
        b = self.brdf
        _check_gbuffer(normal, view, tangent, mask, need_tangent=not b.isotropic)
        dtype, dev = normal.dtype, normal.device
        B, _, H, W = normal.shape
        param_map, albedo = None, None
        if params is not None:
            if not isinstance(params, dict):
                raise TypeError(f"params must be a dict of per-pixel maps, got {type(params).__name__}")
            allowed = {"albedo"} | ({b.param_name} if b.param_name else set())
            for key in params:
                if key not in allowed:
                    raise ValueError(f"params keys must be among {sorted(allowed)} for {type(b).__name__}, got {key!r}")
            if b.param_name in params:
                param_map = check_scalar_or_map(params[b.param_name], f"params[{b.param_name!r}]", normal, positive=True)
                lo, hi = self.param_range
                pmin = float(param_map.detach().min()) if isinstance(param_map, torch.Tensor) else param_map
                pmax = float(param_map.detach().max()) if isinstance(param_map, torch.Tensor) else param_map
                slack = 1e-5 * hi  # float32 rounding of values on the boundary
                if pmin < lo - slack or pmax > hi + slack:
                    raise ValueError(
                        f"params[{b.param_name!r}] must lie in the tabulated range [{lo}, {hi}], got [{pmin:.4g}, {pmax:.4g}]"
                    )
                if not isinstance(param_map, torch.Tensor):
                    param_map = torch.full((1, 1, H, W), param_map, dtype=dtype, device=dev)
                param_map = param_map.expand(B, 1, H, W)
            if "albedo" in params:
                a = params["albedo"]
                if isinstance(a, torch.Tensor) and a.dim() == 4 and a.shape[1] == 3:
                    check_finite(a, "params['albedo']")
                    if a.shape[0] not in (1, B) or tuple(a.shape[2:]) != (H, W):
                        raise ValueError(f"params['albedo'] must have shape ({B}, 1 or 3, {H}, {W}), got {tuple(a.shape)}")
                    albedo = a.to(dtype)
                else:
                    albedo = check_scalar_or_map(a, "params['albedo']", normal)
        n, v = _pixels(normal), _pixels(view)
        # isotropic BRDFs use the view-aligned frame (their table has no azimuth): the tangent is not needed
        t = None if (tangent is None or b.isotropic) else _pixels(tangent.to(dtype))
        p = None if param_map is None else _pixels(param_map)[:, 0]
        sel = None if mask is None else _pixels(mask)[:, 0]
        out = normal.new_zeros(n.shape[0], 3)
        idx_all = torch.arange(n.shape[0], device=dev)
        if sel is not None:
            idx_all = idx_all[sel]
        pieces = []
        if self._use_numba(normal, view, tangent, param_map):
            if idx_all.numel():
                pieces.append((idx_all, self._shade_numba(n[idx_all], v[idx_all], None if t is None else t[idx_all],
                                                          None if p is None else p[idx_all])))
            idx_all = idx_all[:0]
        for s0 in range(0, idx_all.numel(), self.chunk):
            idx = idx_all[s0 : s0 + self.chunk]
            pieces.append((idx, self._shade(n[idx], v[idx], None if t is None else t[idx], None if p is None else p[idx])))
        if pieces:
            idx = torch.cat([q[0] for q in pieces])
            out = out.index_put((idx,), torch.cat([q[1] for q in pieces]))
        img = out.reshape(B, H, W, 3).permute(0, 3, 1, 2)
        if albedo is not None:
            img = img * albedo
        return img

    def _use_numba(self, *tensors) -> bool:
        if self.lookup != "table" or self.backend == "torch":
            return False
        on_cpu = all(x is None or not isinstance(x, torch.Tensor) or x.device.type == "cpu" for x in tensors)
        needs_grad = torch.is_grad_enabled() and (
            any(isinstance(x, torch.Tensor) and x.requires_grad for x in tensors)
            or (self.atlas is not None and self.atlas.requires_grad) or self.light_power.requires_grad
        )
        if self.backend == "numba":
            if not on_cpu or needs_grad:
                raise ValueError("backend='numba' needs CPU tensors and no autograd; use backend='torch' or 'auto'")
            return True
        return on_cpu and not needs_grad and self.atlas is not None

    def _numba_arrays(self, dtype, with_param: bool):
        key = (torch.float64, with_param)
        if key not in self._numba_cache:
            wt = self._param_table() if with_param else self._wt
            C, S = wt.channels, self.order**2
            tab = wt.table.reshape(C, S, *wt.table.shape[1:]).permute(2, 3, 4, 0, 1).contiguous()
            npd = np.float64  # one compiled signature per kernel; results are cast back to the input dtype
            geo = [g.numpy().astype(npd) for g in self._texel_geometry]
            self._numba_cache[key] = dict(
                dirs=self.directions.numpy().astype(npd),
                band_of=self.band_of.numpy().astype(np.int64),
                dir_of=self.dir_index.numpy().astype(np.int64),
                geo=geo,
                atlas=np.ascontiguousarray(self.atlas.detach().permute(1, 2, 0).numpy().astype(npd)),
                weights=tab.numpy().astype(npd),
                theta_max=wt.theta_max,
                np_=tab.shape[0],
            )
        return self._numba_cache[key]

    def _shade_numba(self, n, v, t, p) -> torch.Tensor:
        from ._shade_numba import shade_kernel

        dtype = n.dtype
        arr = self._numba_arrays(dtype, p is not None)
        npd = np.float64  # one compiled signature per kernel; results are cast back to the input dtype
        nn = np.ascontiguousarray(n.detach().numpy().astype(npd))
        vv = np.ascontiguousarray(v.detach().numpy().astype(npd))
        tt = nn if t is None else np.ascontiguousarray(t.detach().numpy().astype(npd))
        if p is not None:
            lo, hi = self.param_range
            u = (torch.log(p / lo) / math.log(hi / lo)) if self.brdf.param_log else (p - lo) / (hi - lo)
            pc = np.ascontiguousarray((u * (arr["np_"] - 1)).detach().numpy().astype(npd))
        else:
            pc = np.zeros(1, dtype=npd)
        out = np.empty((nn.shape[0], 3), dtype=npd)
        sy, oy, sx, ox = arr["geo"]
        shade_kernel(nn, vv, tt, t is not None, pc, arr["dirs"], arr["band_of"], arr["dir_of"], sy, oy, sx, ox,
                     arr["atlas"], arr["weights"], arr["theta_max"], out)
        res = torch.from_numpy(out)
        spec = self._light_kernel_spec()
        if self.light_dirs.shape[0] and spec is not None:
            from ._shade_numba import lights_kernel

            code, color, a1, a2 = spec
            if p is not None:
                pv = np.ascontiguousarray(p.detach().numpy().astype(npd))
            else:
                pv = np.zeros(1, dtype=npd)
            lights_kernel(nn, vv, tt, t is not None, pv, p is not None,
                          np.ascontiguousarray(self.light_dirs.detach().numpy().astype(npd)),
                          np.ascontiguousarray(self.light_power.detach().numpy().astype(npd)),
                          code, np.asarray(color, dtype=npd), float(a1), float(a2), out)
            return torch.from_numpy(out).to(dtype)
        if self.light_dirs.shape[0]:
            lit = []
            for s0 in range(0, n.shape[0], self.chunk):
                sl = slice(s0, s0 + self.chunk)
                x, y, wo = local_frames(n[sl], v[sl], None if t is None else t[sl])
                val = self._shade_lights(n[sl], x, y, wo, None if p is None else p[sl])
                lit.append(torch.where((wo[:, 2] > 0)[:, None], val, torch.zeros((), dtype=dtype)))
            res = res + torch.cat(lit).to(res.dtype)
        return res.to(dtype)

    def _light_kernel_spec(self):
        """(code, RGB colour, a1, a2) of an analytic BRDF for the fused light kernel, else None."""
        from . import brdf as B
        from ._shade_numba import ANISO_GGX, GGX_CODE, LAMBERT, PHONG

        b = self.brdf
        rgb = lambda c: tuple(c) * 3 if len(c) == 1 else tuple(c)  # noqa: E731
        if type(b) is B.Lambert:
            return LAMBERT, rgb(b.albedo), 0.0, 0.0
        if type(b) is B.Phong:
            return PHONG, rgb(b.albedo), b.exponent, 0.0
        if type(b) is B.GGX:
            return GGX_CODE, rgb(b.f0), b.alpha, 0.0
        if type(b) is B.AnisotropicGGX:
            return ANISO_GGX, rgb(b.f0), b.alpha_u, b.alpha_v
        return None

    def _weights(self, wo: torch.Tensor, p: Optional[torch.Tensor]) -> torch.Tensor:
        """Interpolated IFD weights ``(C, s, P)`` for local views ``(P, 3)``."""
        dtype = wo.dtype
        wt = self._wt if p is None else self._param_table()
        table = (self.weights if p is None else wt.table.to(wo.device)).to(dtype)
        theta_o = torch.atan2(torch.hypot(wo[:, 0], wo[:, 1]), wo[:, 2])
        gx = theta_o * (2 / wt.theta_max) - 1
        P = wo.shape[0]
        has_az = not self.brdf.isotropic
        if has_az:
            gaz = torch.atan2(wo[:, 1].abs(), wo[:, 0].abs()) * (4 / math.pi) - 1
        if p is not None:
            lo, hi = self.param_range
            u = (torch.log(p / lo) / math.log(hi / lo)) if self.brdf.param_log else (p - lo) / (hi - lo)
            gp = u * 2 - 1
        if p is not None and has_az:
            grid = torch.stack([gx, gaz, gp], -1).reshape(1, 1, 1, P, 3)
            w = F.grid_sample(table[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
        else:
            gy = gaz if has_az else (gp if p is not None else torch.zeros_like(gx))
            tab = table[:, 0] if p is None or has_az else table[:, :, 0]
            if p is None and has_az:
                tab = table[:, 0]
            grid = torch.stack([gx, gy], -1).reshape(1, 1, P, 2)
            w = F.grid_sample(tab[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
        return w.reshape(wt.channels, self.order**2, P)

    def _shade(self, n, v, t, p) -> torch.Tensor:
        dtype = n.dtype
        x, y, wo = local_frames(n, v, t)
        front = wo[:, 2] > 0
        out = n.new_zeros(n.shape[0], 3)
        # IFD part: rotate the 2N-1 shared directions into each pixel's frame
        Z = self.directions.to(dtype)
        D = Z[:, 0, None, None] * x[None] + Z[:, 1, None, None] * y[None] + Z[:, 2, None, None] * n[None]  # (J, P, 3)
        w = self._weights(wo, p)  # (C, s, P)
        if self.lookup == "table":
            theta = torch.atan2(torch.hypot(D[..., 0], D[..., 1]), D[..., 2])  # (J, P)
            phi = torch.atan2(D[..., 1], D[..., 0])
            phi = torch.where(phi < 0, phi + 2 * math.pi, phi)
            th, ph = theta[self.dir_index], phi[self.dir_index]  # (s, P)
            gy = th * self._sy.to(dtype)[:, None] + self._oy.to(dtype)[:, None]
            gx = ph * self._sx.to(dtype)[:, None] + self._ox.to(dtype)[:, None]
            grid = torch.stack([gx, gy], -1)[None]
            f = F.grid_sample(self.atlas.to(dtype)[None], grid, mode="bilinear", padding_mode="border", align_corners=True)[0]
        else:
            N = self.order
            Y = real_sh(D, N)  # (J, P, N^2)
            e = (self.env_sh * band_scale(N, self.env_sh.dtype, self.env_sh.device)).to(dtype)
            parts = []
            for l in range(N):
                sl = slice(l * l, (l + 1) ** 2)
                parts.append(torch.einsum("jpm,cm->cjp", Y[: 2 * l + 1, :, sl], e[:, sl]))
            f = torch.cat(parts, 1)  # (3, s, P)
        out = (f * w).sum(1).transpose(0, 1)  # (P, 3)
        if self.light_dirs.shape[0]:
            out = out + self._shade_lights(n, x, y, wo, p)
        return torch.where(front[:, None], out, torch.zeros((), dtype=dtype, device=n.device))

    def _shade_lights(self, n, x, y, wo, p) -> torch.Tensor:
        dtype = n.dtype
        L = self.light_dirs.to(dtype)
        Phi = self.light_power.to(dtype)
        K = L.shape[0]
        wi = torch.stack([x @ L.T, y @ L.T, n @ L.T], -1)  # (P, K, 3)
        rho = self.brdf.eval(wi, wo[:, None, :], None if p is None else p[:, None])  # (P, K, C)
        rc = rho * wi[..., 2:3].clamp_min(0)
        if rc.shape[-1] == 1:
            return rc[..., 0] @ Phi
        return torch.einsum("pkc,kc->pc", rc, Phi)


def spherical_ifd(
    env: torch.Tensor,
    normal: torch.Tensor,
    view: torch.Tensor,
    brdf: BRDF,
    order: int = 12,
    lights: int = 256,
    tangent: Optional[torch.Tensor] = None,
    params: ParamsLike = None,
    mask: Optional[torch.Tensor] = None,
    **kwargs,
) -> torch.Tensor:
    """Functional form: ``SphericalIFD(brdf, order, lights, **kwargs).prefilter(env)(normal, view, tangent, params, mask)``."""
    return SphericalIFD(brdf, order, lights, **kwargs).prefilter(env)(normal, view, tangent, params, mask)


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
    _check_gbuffer(normal, view, tangent, mask, need_tangent=not b.isotropic)
    dtype = normal.dtype
    B, _, H, W = normal.shape
    e = clean_envmap(env).to(dtype)
    h = e.shape[1]
    dirs = envmap_directions(h, dtype=dtype, device=normal.device).reshape(-1, 3)
    rad = (e * envmap_solid_angles(h, dtype=dtype, device=normal.device)[None, :, None]).reshape(3, -1).T  # (T, 3)
    keep = rad.abs().sum(-1) > 0
    dirs, rad = dirs[keep], rad[keep]
    n, v = _pixels(normal), _pixels(view)
    t = None if tangent is None else _pixels(tangent)
    p = None
    if params is not None and b.param_name in params:
        pm = check_scalar_or_map(params[b.param_name], "param", normal, positive=True)
        if not isinstance(pm, torch.Tensor):
            pm = torch.full((1, 1, H, W), pm, dtype=dtype, device=normal.device)
        p = _pixels(pm.expand(B, 1, H, W))[:, 0]
    x, y, wo = local_frames(n, v, t)
    T = dirs.shape[0]
    per = max(1, budget // max(T, 1))
    out = []
    for s0 in range(0, n.shape[0], per):
        sl = slice(s0, s0 + per)
        wi = torch.stack([x[sl] @ dirs.T, y[sl] @ dirs.T, n[sl] @ dirs.T], -1)
        rho = b.eval(wi, wo[sl, None, :], None if p is None else p[sl, None])
        rc = rho * wi[..., 2:3].clamp_min(0)
        val = rc[..., 0] @ rad if rc.shape[-1] == 1 else torch.einsum("pkc,kc->pc", rc, rad)
        out.append(torch.where((wo[sl, 2] > 0)[:, None], val, torch.zeros((), dtype=dtype)))
    res = torch.cat(out).reshape(B, H, W, 3).permute(0, 3, 1, 2)
    if mask is not None:
        res = res * mask
    if params is not None and "albedo" in params:
        res = res * params["albedo"]
    return res
