"""Inverse rendering: recover the lighting and a BRDF parameter from images of known geometry.

When the geometry is fixed (the same G-buffer pixels at every step of an optimisation), spherical
IFD is a *linear* map of the environment's SH coefficients: the band values are linear in the
coefficients and the IFD weights depend on the view and the BRDF only. :class:`FixedGeometryShader`
therefore keeps, per pixel, the *transfer vectors* at a few nodes of the BRDF's parameter,

.. math:: L_p(e, \\Phi, \\alpha) = \\sum_k T_{pk}(\\alpha)\\,e_k
          + \\sum_{j<K}\\Phi_j\\,\\rho(\\omega_j, \\omega_o; \\alpha)\\max(n_p\\cdot\\omega_j, 0),

where :math:`T_{pk}` is what :class:`~torch_ifd.sphere.SphericalIFD` with exact band lookups
(``lookup="sh"``) gives for the SH basis function :math:`k`: the IFD weights of the pixel's view
times the basis function at the pixel's rotated IFD directions (paper Eq. 11), computed in closed
form, without any table of the map. :math:`T(\\alpha)` is interpolated linearly between the nodes
in the parameter's table coordinate (logarithmic for GGX ``alpha``), as ``SphericalIFD(params=...)``
interpolates its weight table; the point lights are evaluated exactly with the BRDF's ``eval``.

:func:`fit_lighting` uses that the rendering is linear in the lighting: for a given parameter and
light directions the SH coefficients and the light powers are the solution of a small least-squares
problem (the last one constrained so that the map is non-negative and the lights emit): variable
projection (Golub and Pereyra 1973). Only the parameter and the light directions are searched, by a
greedy placement of the lights, a 1-D search of the parameter and L-BFGS-B on both.

The model is band-limited IFD plus lights, without ``SphericalIFD``'s residual detail correction
(``residual_samples``, :mod:`.residual`): that correction samples what the bands miss of a given
map, and the fitted lighting (SH coefficients up to the order, plus point lights) has nothing
beyond its bands, so the correction of its map is zero; detail of the true map beyond the order
is what the extra lights capture.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, List, Optional, Tuple

import numpy as np
import torch

from .._checks import check_image, check_int, check_real
from .brdf import BRDF
from .directions import zh_directions
from .envmap import envmap_directions, envmap_solid_angles, sh_synthesize
from .harmonics import real_sh
from .shading import ShadingTables, _check_gbuffer, _weights, local_frames
from .tables import WeightTable, band_scale, cached_weight_table

__all__ = ["FixedGeometryShader", "LightingFit", "fit_lighting", "envmap_peaks", "splat_lights"]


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
        _check_gbuffer(normal, view, None, mask, need_tangent=False)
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
                w = _weights(tabs, self.local_view[sl], None)  # (C, N^2, P)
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


@dataclass
class LightingFit:
    """Result of :func:`fit_lighting`.

    Attributes
    ----------
    sh : Tensor, shape (3, N**2), SH coefficients of the residual map
    light_dirs, light_power : Tensor, shape (K, 3), unit directions and RGB power of the lights
    param : float or None, the fitted BRDF parameter (e.g. GGX ``alpha``)
    losses : list of float, relative squared error ``sum |L - I|^2 / sum |I|^2`` of every evaluation
        (each with the lighting solved for its parameter and light directions)
    params : list of float, the parameter of every evaluation
    stages : list of str, the stage of every evaluation: ``"lights"`` (greedy placement, one
        evaluation per light added), ``"search"`` (1-D search of the parameter), ``"refine"`` (L-BFGS-B)
    """

    sh: torch.Tensor
    light_dirs: torch.Tensor
    light_power: torch.Tensor
    param: Optional[float]
    losses: List[float] = field(default_factory=list)
    params: List[float] = field(default_factory=list)
    stages: List[str] = field(default_factory=list)

    def render(self, shader: FixedGeometryShader) -> torch.Tensor:
        """Radiance of the fitted lighting and parameter through ``shader`` (another view, say)."""
        with torch.no_grad():
            return shader(self.sh, self.light_dirs, self.light_power, self.param)

    def envmap(self, height: int = 32) -> torch.Tensor:
        """The fitted environment as a lat-long map ``(3, H, 2H)`` (see :func:`splat_lights`)."""
        return splat_lights(self.sh, self.light_dirs, self.light_power, height)


def envmap_peaks(env: torch.Tensor, count: int) -> torch.Tensor:
    """Directions ``(count, 3)`` of the ``count`` brightest local maxima of a lat-long map's luminance.

    A texel is a local maximum when no texel of its 3x3 neighbourhood (longitude wrapping around)
    is brighter. Fewer maxima than ``count``: the brightest remaining texels fill up the list.
    """
    from .lights import luminance

    count = check_int(count, "count", minimum=0)
    lum = luminance(env.detach(), 0)
    padded = torch.nn.functional.pad(lum[None, None], (1, 1, 0, 0), mode="circular")
    padded = torch.nn.functional.pad(padded, (0, 0, 1, 1), mode="replicate")
    neighbours = torch.nn.functional.max_pool2d(padded, 3, stride=1)[0, 0]
    score = torch.where(lum >= neighbours, lum, lum - 2 * lum.abs().max() - 1)  # maxima first, then the rest
    order = torch.argsort(score.reshape(-1), descending=True)[:count]
    return envmap_directions(lum.shape[0], dtype=env.dtype).reshape(-1, 3)[order]


class _LinearLighting:
    """The least-squares part of :func:`fit_lighting`: SH coefficients and light powers for given columns.

    Minimises ``sum_p w_p |A_p x - y_p|^2 + ridge |x_sh|^2`` per colour channel; with ``positive``,
    subject to ``C x >= 0``: the map ``Y x_sh`` non-negative at the directions of a lat-long grid and
    the light powers non-negative. The constrained problem is solved exactly as a least-distance
    programme through non-negative least squares (Lawson and Hanson 1974, ch. 23):
    with ``H = R^T R`` and ``z = R^{-T} A^T W y`` it is ``min |u|^2`` subject to ``C R^{-1} u >=
    -C R^{-1} z``, ``x = R^{-1} (u + z)``.
    """

    def __init__(self, y: torch.Tensor, w: torch.Tensor, order: int, sh_scale: float, ridge: float, grid_height: int):
        self.y, self.w, self.N2 = y, w, order * order
        self.norm2 = float((w * y * y).sum())
        self.ridge = ridge * sh_scale
        # light powers get a tiny ridge, so that a light no pixel sees (behind every view) stays 0
        self.light_ridge = 1e-12 * sh_scale
        grid = envmap_directions(grid_height, dtype=y.dtype, device=y.device).reshape(-1, 3)
        self.grid = real_sh(grid, order).cpu().to(torch.float64).numpy()  # (G, N^2) rows of the map constraint

    def solve(self, A: torch.Tensor, positive: bool) -> torch.Tensor:
        """Coefficients ``(3, N**2 + K)`` (SH, then light powers) for columns ``A`` ``(C, P, N**2 + K)``."""
        from scipy.linalg import cho_factor, solve_triangular
        from scipy.optimize import nnls

        N2, M = self.N2, A.shape[-1]
        Aw = A * self.w[None, :, None]
        G = (Aw.transpose(1, 2) @ A).expand(3, M, M).clone()
        b = torch.einsum("cpm,dp->dm", Aw, self.y) if A.shape[0] == 1 else torch.einsum("cpm,cp->cm", Aw, self.y)
        G.diagonal(dim1=1, dim2=2).add_(self._ridge_diagonal(M, A))
        if not positive:
            return torch.linalg.solve(G, b)
        Gn, bn = G.cpu().to(torch.float64).numpy(), b.cpu().to(torch.float64).numpy()
        C = np.zeros((self.grid.shape[0] + M - N2, M))
        C[: self.grid.shape[0], :N2] = self.grid
        C[self.grid.shape[0]:, N2:] = np.eye(M - N2)
        x = np.empty((3, M))
        for c in range(3):
            R = cho_factor(Gn[c], lower=False)[0]
            R = np.triu(R)
            z = solve_triangular(R, bn[c], trans="T")
            E = solve_triangular(R, C.T, trans="T").T  # C R^{-1}
            f = -E @ z
            # LDP: min |u| s.t. E u >= f, through NNLS of [E^T; f^T] v ~ e_{n+1}
            rhs = np.zeros(M + 1)
            rhs[-1] = 1.0
            v, _ = nnls(np.vstack([E.T, f[None]]), rhs, maxiter=50 * (M + C.shape[0]))
            r = np.vstack([E.T, f[None]]) @ v - rhs
            u = -r[:M] / r[M]  # r[M] != 0: the constraints hold at x = 0, so the programme is feasible
            x[c] = solve_triangular(R, u + z)
        x[:, N2:] = np.maximum(x[:, N2:], 0.0)  # powers on the bound come back as -1e-18 and the like
        return torch.from_numpy(x).to(dtype=A.dtype, device=A.device)

    def _ridge_diagonal(self, M: int, like: torch.Tensor) -> torch.Tensor:
        d = torch.full((M,), self.light_ridge, dtype=like.dtype, device=like.device)
        d[: self.N2] = self.ridge
        return d

    def objective(self, A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The minimised objective (loss plus the ridge terms, relative): at the solution, its gradient
        with ``x`` held fixed is the derivative of its minimum over ``x`` (the envelope theorem)."""
        return self.loss(A, x) + (self._ridge_diagonal(x.shape[1], x) * x * x).sum() / self.norm2

    @staticmethod
    def predict(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The rendering ``(3, P)`` of coefficients ``x`` ``(3, M)`` through columns ``A`` ``(C, P, M)``."""
        return torch.einsum("cpm,dm->dp", A, x) if A.shape[0] == 1 else torch.einsum("cpm,cm->cp", A, x)

    def loss(self, A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Relative squared error of the rendering ``A x`` (differentiable in ``A``)."""
        return (self.w * (self.predict(A, x) - self.y) ** 2).sum() / self.norm2


def fit_lighting(
    shader: FixedGeometryShader,
    images: torch.Tensor,
    *,
    lights: int = 32,
    param_init: Optional[float] = None,
    steps: int = 40,
    mask: Optional[torch.Tensor] = None,
    positive: bool = True,
    ridge: float = 1e-6,
    candidates: int = 16,
    callback: Optional[Callable] = None,
) -> LightingFit:
    """Fit SH lighting, point lights and the BRDF parameter to ``images`` by variable projection.

    The rendering is linear in the lighting, so for a parameter value and light directions the SH
    coefficients and light powers minimising the relative squared error
    :math:`\\sum|L - I|^2/\\sum|I|^2` over the masked pixels are the solution of a small
    least-squares problem (:math:`N^2 + K` unknowns per colour channel, a small ridge on the SH
    coefficients), solved exactly at every evaluation: there is no starting map to descend from.
    Only the parameter and the light directions are searched:

    1. starting from ``param_init`` and a map of SH coefficients alone (no lights), the ``lights``
       lights are placed greedily, one at a time, at the candidate direction (a lat-long grid of
       ``candidates x 2 candidates`` texel centres) whose rendering correlates best with what the
       lighting so far leaves unexplained (orthogonal matching pursuit), the lighting re-solved after
       each;
    2. a bounded 1-D search of the parameter (Brent, in the table coordinate: logarithmic for GGX
       ``alpha``) with these lights; the lights are placed again at the parameter found;
    3. L-BFGS-B refines the parameter and the light directions together for at most ``steps``
       iterations, with the gradient (autograd through the shader) of the projected objective: the
       lighting held at its optimum, which by the envelope theorem is the gradient of the minimum;
    4. with ``positive``, the last solve is constrained: the map non-negative at the
       :math:`4N \\times 8N` directions of a lat-long grid (between them it may dip by a fraction of
       a percent of its maximum) and the light powers non-negative. The searches use the
       unconstrained solve, tens of times cheaper than this one (an NNLS-based least-distance
       programme, Lawson and Hanson 1974).

    Parameters
    ----------
    shader : FixedGeometryShader
        The G-buffers of ``images`` (with ``param_range`` to fit the parameter).
    images : Tensor, shape (B, 3, H, W)
        Observed linear radiance (the shader's image shape).
    lights : int
        Number ``K`` of point lights.
    param_init : float, optional
        Start value of the parameter (default: the middle of the range, geometric if ``param_log``).
    steps : int
        Iterations of L-BFGS-B (0: stop after the search). Each solves the lighting once per
        function evaluation (about 1.1 per iteration).
    mask : bool Tensor, shape (B, 1, H, W), optional
        Pixels that count in the loss (default: every pixel the shader shades).
    positive : bool
        Constrain the final lighting: map (on the grid) and light powers non-negative.
    ridge : float
        Tikhonov weight of the SH coefficients, relative to the mean curvature of the data term.
    candidates : int
        Rows of the lat-long grid of candidate light directions.
    callback : callable, optional
        ``callback(evaluation, loss, fit)`` after every evaluation.

    Returns
    -------
    LightingFit
    """
    from scipy.optimize import minimize, minimize_scalar

    check_image(images, "images", finite=True)
    if tuple(images.shape) != tuple(shader.image_shape):
        raise ValueError(f"images must have the shader's shape {tuple(shader.image_shape)}, got {tuple(images.shape)}")
    K = check_int(lights, "lights", minimum=0)
    steps = check_int(steps, "steps", minimum=0)
    candidates = check_int(candidates, "candidates", minimum=2)
    ridge = check_real(ridge, "ridge", minimum=0.0)
    dtype = shader.normal.dtype
    y = shader.pixels(images.to(dtype))
    w = (shader.local_view[:, 2] > 0).to(dtype)  # the model is 0 at back-facing views
    if mask is not None:
        if tuple(mask.shape) != (images.shape[0], 1) + tuple(images.shape[2:]):
            raise ValueError(f"mask must have shape {(images.shape[0], 1) + tuple(images.shape[2:])}, got {tuple(mask.shape)}")
        w = w * shader.pixels(mask.to(dtype).expand_as(images))[0]
    if float((w * y * y).sum()) <= 0:
        raise ValueError("images are zero on every fitted pixel: nothing to fit")
    N2 = shader.order**2
    fit_param = shader.param_range is not None
    if fit_param:
        lo, hi = shader.param_range
        mid = math.sqrt(lo * hi) if shader.param_log else 0.5 * (lo + hi)
        p0 = check_real(mid if param_init is None else param_init, "param_init", minimum=lo, maximum=hi)
        to_u, from_u = (math.log, math.exp) if shader.param_log else ((lambda p: p), (lambda u: u))
    elif param_init is not None:
        raise ValueError("param_init given, but the shader was built without param_range")
    T0 = shader.sh_transfer(p0 if fit_param else None)
    sh_scale = float((w[None, :, None] * T0 * T0).sum(1).mean())
    solver = _LinearLighting(y, w, shader.order, sh_scale, ridge, max(4 * shader.order, 8))
    fit = LightingFit(sh=y.new_zeros(3, N2), light_dirs=y.new_zeros(0, 3), light_power=y.new_zeros(0, 3),
                      param=p0 if fit_param else None)

    def columns(p, dirs):
        T = shader.sh_transfer(p)
        return T if dirs.shape[0] == 0 else torch.cat([T, shader.light_transfer(dirs, p)], -1)

    def record(loss, p, stage):
        fit.losses.append(float(loss))
        fit.params.append(float(p) if fit_param else float("nan"))
        fit.stages.append(stage)
        if callback is not None:
            callback(len(fit.losses) - 1, fit.losses[-1], fit)

    def evaluate(A, p, stage, positive=False):
        """The lighting solved for columns ``A`` (no gradient) and its loss."""
        x = solver.solve(A, positive)
        loss = float(solver.loss(A, x))
        record(loss, p, stage)
        return x, loss

    cand = envmap_directions(candidates, dtype=dtype, device=y.device).reshape(-1, 3)

    @torch.no_grad()
    def place_lights(p):
        """Greedy placement of K lights at parameter p (orthogonal matching pursuit)."""
        T = shader.sh_transfer(p)
        x, loss = evaluate(T, p, "lights")
        if K == 0:
            return cand[:0], loss
        Fc = shader.light_transfer(cand, p)  # (C, P, M)
        # norm of each candidate's rendering orthogonal to the SH part: the score's denominator
        Tw = T * w[None, :, None]
        G = Tw.transpose(1, 2) @ T + solver.ridge * torch.eye(N2, dtype=dtype, device=y.device)
        Q = Tw.transpose(1, 2) @ Fc  # (C, N^2, M)
        norm2 = (w[None, :, None] * Fc * Fc).sum(1) - (Q * torch.linalg.solve(G, Q)).sum(1)
        norm2 = norm2.clamp_min(1e-12 * float(norm2.max()))
        chosen: List[int] = []
        for _ in range(K):
            A = torch.cat([T, Fc[:, :, chosen]], -1)
            r = (y - solver.predict(A, x)) * w  # (3, P)
            corr = torch.einsum("cpm,dp->dm", Fc, r) if Fc.shape[0] == 1 else torch.einsum("cpm,cp->cm", Fc, r)
            score = (corr.clamp_min(0) ** 2 / norm2).sum(0)
            score[chosen] = -1
            chosen.append(int(score.argmax()))
            x, loss = evaluate(torch.cat([T, Fc[:, :, chosen]], -1), p, "lights")
        return cand[chosen], loss

    p = p0 if fit_param else None
    dirs, loss = place_lights(p)
    if fit_param:
        with torch.no_grad():
            res = minimize_scalar(lambda u: evaluate(columns(from_u(u), dirs), from_u(u), "search")[1],
                                  bounds=(to_u(lo), to_u(hi)), method="bounded", options={"xatol": 1e-3})
        p = from_u(float(res.x))
        new_dirs, new_loss = place_lights(p)  # sharper or wider lobes than at the start may want other lights
        if new_loss < float(res.fun):
            dirs = new_dirs
    if steps and (fit_param or K):
        from_u_t = torch.exp if (fit_param and shader.param_log) else (lambda u: u)

        def unpack(z):
            zt = torch.from_numpy(z).to(dtype=dtype, device=y.device).requires_grad_(True)
            d = zt[1:].reshape(-1, 3)
            return zt, (from_u_t(zt[0]) if fit_param else None), d / d.norm(dim=-1, keepdim=True)

        def objective(z):
            zt, q, d = unpack(z)
            A = columns(q, d)
            x = solver.solve(A.detach(), False)
            value = solver.objective(A, x)  # the lighting held at its optimum: the gradient of the projected objective
            value.backward()
            with torch.no_grad():
                record(solver.loss(A, x), q.detach() if fit_param else None, "refine")
            return float(value.detach()), zt.grad.cpu().numpy().astype(np.float64)

        z0 = np.concatenate([[to_u(p) if fit_param else 0.0], dirs.cpu().numpy().reshape(-1)])
        u_bounds = (to_u(lo), to_u(hi)) if fit_param else (0.0, 0.0)
        res = minimize(objective, z0, jac=True, method="L-BFGS-B", bounds=[u_bounds] + [(None, None)] * dirs.numel(),
                       options={"maxiter": steps, "ftol": 1e-12, "gtol": 1e-10})
        _, q, d = unpack(res.x)
        p, dirs = (float(q.detach()) if fit_param else None), d.detach()
    with torch.no_grad():
        x, _ = evaluate(columns(p, dirs), p, "final", positive)
    fit.sh, fit.light_dirs, fit.light_power = x[:, :N2].contiguous(), dirs, x[:, N2:].T.contiguous()
    fit.param = p
    return fit
