"""The fixed-geometry transfer of spherical IFD (:class:`FixedGeometryShader`): radiance linear in the lighting.

See :mod:`torch_ifd.sphere.inverse` for the model and its use (fitting lighting and a BRDF
parameter to images); :func:`splat_lights` turns fitted lights back into a lat-long map.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch

from .._checks import check_int, check_real
from ._evaluate import ifd_weights
from .brdf import BRDF
from .directions import zh_directions
from .environment import ShadingTables
from .envmap import envmap_solid_angles, sh_synthesize
from .frames import check_gbuffer, local_frames
from .harmonics import real_sh
from .tables import WeightTable, band_scale, cached_weight_table

__all__ = ["FixedGeometryShader", "splat_lights"]


def splat_lights(sh: torch.Tensor, light_dirs: torch.Tensor, light_power: torch.Tensor, height: int) -> torch.Tensor:
    """A lat-long map ``(3, H, 2H)`` of SH coefficients ``(3, N**2)`` plus point lights ``(K, 3)``.

    Each light's power is spread over the texel containing its direction (power / solid angle),
    so that :func:`~torch_ifd.sphere.SphericalIFD.prefilter` of the result with ``lights=K``
    reproduces the lights up to the texel's size. Used to display a fitted environment.
    """
    h = check_int(height, "height", minimum=2)
    env = sh_synthesize(sh.detach().to(torch.float64), h)
    d = light_dirs.detach().to(torch.float64)
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    theta = torch.arccos(d[:, 2].clamp(-1, 1))
    phi = torch.remainder(torch.atan2(d[:, 1], d[:, 0]), 2 * math.pi)
    rows = (theta / math.pi * h).long().clamp(0, h - 1)
    cols = (phi / (2 * math.pi) * 2 * h).long().clamp(0, 2 * h - 1)
    sa = envmap_solid_angles(h)[rows]
    flat = env.reshape(3, -1)
    flat.index_add_(1, rows * 2 * h + cols, (light_power.detach().to(torch.float64) / sa[:, None]).T)
    return flat.reshape(3, h, 2 * h)


class FixedGeometryShader(torch.nn.Module):
    """Differentiable spherical-IFD shading of fixed G-buffers, as a function of the lighting and a BRDF parameter.

    Parameters
    ----------
    brdf : BRDF
        Isotropic BRDF with a varying parameter (e.g. :class:`~torch_ifd.sphere.GGX`, whose
        ``alpha`` becomes the learnable scalar), or any isotropic BRDF with ``param_range=None``.
    normal, view : Tensor, shape (B, 3, H, W)
        World-space unit normals and directions toward the eye (e.g. B views stacked).
    mask : bool Tensor, shape (B, 1, H, W), optional
        Pixels to shade; the others are 0 in the output.
    order : int
        SH bands ``N`` of the lighting.
    param_range : (float, float) or None
        Range of the BRDF parameter that :meth:`forward` accepts; ``None`` keeps the BRDF's own
        value (no parameter).
    param_nodes : int
        Parameter values at which the SH transfer is tabulated (spaced like ``SphericalIFD``'s
        parameter table: geometrically when ``brdf.param_log``); all nodes share one weight table.
    view_samples : int
        View elevations of the IFD weight table (as in :class:`~torch_ifd.sphere.SphericalIFD`).
    slice_nodes : int, optional
        Quadrature of the BRDF slices (as in :class:`~torch_ifd.sphere.SphericalIFD`).

    Notes
    -----
    At a node the result equals ``SphericalIFD(brdf with that parameter, lookup="sh")`` shading
    :class:`~torch_ifd.sphere.PrefilteredEnvironment` ``(sh, light_dirs, light_power)``, and the
    table lookups of ``SphericalIFD(..., residual_samples=0)`` to their interpolation error (about 1e-4); between
    nodes the SH part is interpolated linearly in the table coordinate of the parameter, as
    ``SphericalIFD``'s parameter table does, and the lights are exact. Building costs one weight
    table (cached on disk like ``SphericalIFD``'s) and ``O(P N^3)`` operations per node; the transfer
    takes ``P * N**2 * nodes`` floats (``C`` times that for an RGB BRDF).

    Examples
    --------
    >>> import torch
    >>> from torch_ifd.sphere import GGX, sphere_gbuffer
    >>> g = sphere_gbuffer(8)
    >>> shader = FixedGeometryShader(GGX(0.3, 0.9), g["normal"], g["view"], mask=g["mask"], order=2,
    ...                              param_range=(0.2, 0.5), param_nodes=2, view_samples=8)
    >>> sh = torch.zeros(3, 4, dtype=torch.float64); sh[:, 0] = 1.0
    >>> shader(sh, param=torch.tensor(0.3, dtype=torch.float64)).shape
    torch.Size([1, 3, 8, 8])
    """

    def __init__(self, brdf: BRDF, normal: torch.Tensor, view: torch.Tensor, *, mask: Optional[torch.Tensor] = None,
                 order: int = 8, param_range: Optional[Tuple[float, float]] = None, param_nodes: int = 4,
                 view_samples: int = 64, slice_nodes: Optional[int] = None):
        super().__init__()
        if not isinstance(brdf, BRDF):
            raise TypeError(f"brdf must be a torch_ifd.sphere BRDF (GGX, Lambert, ...), got {type(brdf).__name__}")
        if not brdf.isotropic:
            raise ValueError(f"brdf must be isotropic (FixedGeometryShader has no tangent), got {type(brdf).__name__}")
        check_gbuffer(normal, view, None, mask, need_tangent=False)
        self.brdf, self.order = brdf, check_int(order, "order", minimum=1)
        view_samples = check_int(view_samples, "view_samples", minimum=2)
        dtype = normal.dtype if normal.dtype in (torch.float32, torch.float64) else torch.float32
        B, _, H, W = normal.shape
        self.image_shape = (B, 3, H, W)
        keep = torch.ones(B, 1, H, W, dtype=torch.bool, device=normal.device) if mask is None else mask
        index = torch.nonzero(keep.permute(0, 2, 3, 1).reshape(-1), as_tuple=True)[0]
        n = normal.permute(0, 2, 3, 1).reshape(-1, 3)[index].to(dtype)
        v = view.permute(0, 2, 3, 1).reshape(-1, 3)[index].to(dtype)
        if param_range is None:
            nodes = None
            self.param_range, self.param_log = None, False
        else:
            if brdf.param_name is None:
                raise ValueError(f"param_range given, but {type(brdf).__name__} has no varying parameter")
            lo = check_real(param_range[0], "param_range[0]", minimum=0.0, strict_minimum=True)
            hi = check_real(param_range[1], "param_range[1]", minimum=lo, strict_minimum=True)
            count = check_int(param_nodes, "param_nodes", minimum=2)
            self.param_range, self.param_log = (lo, hi), brdf.param_log
            u = torch.linspace(0, 1, count, dtype=torch.float64)
            nodes = (lo * (hi / lo) ** u if brdf.param_log else lo + (hi - lo) * u).tolist()
        self.param_nodes = [None] if nodes is None else nodes
        x, y, wo = local_frames(n, v, None)
        self.register_buffer("index", index, persistent=False)
        self.register_buffer("normal", n, persistent=False)
        self.register_buffer("local_x", x, persistent=False)
        self.register_buffer("local_y", y, persistent=False)
        self.register_buffer("local_view", wo, persistent=False)
        table = cached_weight_table(brdf, self.order, view_samples, 1, nodes, n_theta=slice_nodes)
        self.register_buffer("transfer", self._transfer(table), persistent=False)

    def _transfer(self, table: WeightTable, chunk: int = 8192) -> torch.Tensor:
        """``(nodes, C, P, N**2)`` radiance of each SH basis function at each parameter node.

        IFD with exact band lookups: basis function ``k`` of band ``l`` contributes
        ``sqrt(4 pi / (2l+1)) sum_j w_{lj}(view) Y_k(R d_{lj})`` over the band's ``2l+1`` rotated
        directions ``R d_{lj}`` (what ``SphericalIFD(lookup="sh")`` evaluates for a map).
        """
        N, nodes = self.order, table.table.shape[1]
        dir_index = torch.tensor([j for l in range(N) for j in range(2 * l + 1)])
        band_of = torch.tensor([l for l in range(N) for _ in range(2 * l + 1)])
        dtype, device = self.normal.dtype, self.normal.device
        Z = zh_directions(N).to(device=device, dtype=dtype)
        scale = band_scale(N, dtype, device)
        out = torch.empty(nodes, table.channels, self.normal.shape[0], N * N, dtype=dtype, device=device)
        for s0 in range(0, self.normal.shape[0], chunk):
            sl = slice(s0, s0 + chunk)
            n, x, y = self.normal[sl], self.local_x[sl], self.local_y[sl]
            D = Z[:, 0, None, None] * x[None] + Z[:, 1, None, None] * y[None] + Z[:, 2, None, None] * n[None]
            Y = real_sh(D, N)  # (2N-1, P, N^2): the same rotated directions at every node
            for i in range(nodes):
                one = WeightTable(table.table[:, i:i + 1], table.channels, N, table.theta_max, None, False)
                tabs = ShadingTables(self.brdf, N, Z, dir_index, band_of, one, (1.0, 1.0))
                w = ifd_weights(tabs, self.local_view[sl], None)  # (C, N^2, P)
                for l in range(N):
                    band = slice(l * l, (l + 1) ** 2)
                    out[i, :, sl, band] = torch.einsum("csp,spk->cpk", w[:, band], Y[dir_index[band]][:, :, band])
        return out * scale

    def _param_weights(self, param: torch.Tensor) -> Tuple[int, torch.Tensor]:
        lo, hi = self.param_range
        u = (torch.log(param / lo) / math.log(hi / lo)) if self.param_log else (param - lo) / (hi - lo)
        u = u * (len(self.param_nodes) - 1)
        i = int(min(max(math.floor(float(u.detach())), 0), len(self.param_nodes) - 2))
        return i, u - i

    def _check_param(self, param) -> Optional[torch.Tensor]:
        dtype = self.normal.dtype
        if self.param_range is None:
            if param is not None:
                raise ValueError("param given, but the shader was built without param_range")
            return None
        if param is None:
            raise ValueError(f"param (the BRDF's {self.brdf.param_name!r}) is required: the shader has param_range")
        p = param if isinstance(param, torch.Tensor) else torch.tensor(float(param), dtype=dtype)
        p = p.to(dtype).reshape(())
        lo, hi = self.param_range
        if not (lo - 1e-9 * hi <= float(p.detach()) <= hi * (1 + 1e-9)):
            raise ValueError(f"param must lie in param_range [{lo}, {hi}], got {float(p.detach()):.6g}")
        return p

    def sh_transfer(self, param=None) -> torch.Tensor:
        """Radiance ``(C, P, N**2)`` of the shaded pixels for each SH basis function (``C`` BRDF channels).

        ``param``: the BRDF parameter (required when the shader has a ``param_range``).
        """
        p = self._check_param(param)
        if p is None:
            return self.transfer[0]
        i, t = self._param_weights(p)
        return (1 - t) * self.transfer[i] + t * self.transfer[i + 1]

    def light_transfer(self, light_dirs: torch.Tensor, param=None) -> torch.Tensor:
        """Radiance ``(C, P, K)`` of the shaded pixels for unit-power point lights at unit ``light_dirs`` ``(K, 3)``."""
        p = self._check_param(param)
        L = light_dirs.to(self.normal.dtype)
        wi = torch.stack([self.local_x @ L.T, self.local_y @ L.T, self.normal @ L.T], -1)  # (P, K, 3)
        rho = self.brdf.eval(wi, self.local_view[:, None, :], p)
        return (rho * wi[..., 2:3].clamp_min(0)).permute(2, 0, 1)

    def to_image(self, values: torch.Tensor) -> torch.Tensor:
        """Pixel values ``(3, P)`` as images ``(B, 3, H, W)`` (0 outside the mask and at back-facing views)."""
        out = torch.where((self.local_view[:, 2] > 0)[None], values, torch.zeros((), dtype=values.dtype, device=values.device))
        B, C, H, W = self.image_shape
        img = out.new_zeros(B * H * W, 3).index_put((self.index,), out.T)
        return img.reshape(B, H, W, 3).permute(0, 3, 1, 2)

    def pixels(self, images: torch.Tensor) -> torch.Tensor:
        """The shaded pixels ``(3, P)`` of images ``(B, 3, H, W)`` (the inverse of :meth:`to_image` on the mask)."""
        return images.permute(0, 2, 3, 1).reshape(-1, 3)[self.index].T

    def forward(self, sh: torch.Tensor, light_dirs: Optional[torch.Tensor] = None,
                light_power: Optional[torch.Tensor] = None, param: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Radiance ``(B, 3, H, W)`` of the G-buffers (0 outside the mask).

        Parameters
        ----------
        sh : Tensor, shape (3, N**2)
            SH coefficients of the (residual) environment.
        light_dirs, light_power : Tensor, shape (K, 3), optional
            Unit directions and RGB power of point lights.
        param : Tensor or float, optional
            The BRDF parameter, within ``param_range`` (required when a range was given).
        """
        if not isinstance(sh, torch.Tensor) or sh.shape != (3, self.order**2):
            raise ValueError(f"sh must have shape (3, {self.order ** 2}), got {tuple(getattr(sh, 'shape', ()))}")
        T = self.sh_transfer(param)
        sh = sh.to(T.dtype)
        out = torch.einsum("cpk,dk->dp", T, sh) if T.shape[0] == 1 else torch.einsum("cpk,ck->cp", T, sh)
        if light_dirs is not None and light_dirs.shape[0]:
            if light_power is None or light_power.shape != light_dirs.shape:
                raise ValueError(f"light_power must have the shape of light_dirs {tuple(light_dirs.shape)}")
            F = self.light_transfer(light_dirs, param)  # (C, P, K)
            Phi = light_power.to(T.dtype)
            out = out + (F[0] @ Phi).T if F.shape[0] == 1 else out + torch.einsum("cpk,kc->cp", F, Phi)
        return self.to_image(out)
