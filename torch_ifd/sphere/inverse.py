"""Inverse rendering: recover the lighting and a BRDF parameter from images of known geometry.

When the geometry is fixed (the same G-buffer pixels at every step of an optimisation), spherical
IFD is a *linear* map of the environment's SH coefficients: the prefiltered band values are linear
in the coefficients and the IFD weights depend on the view and the BRDF only. :class:`FixedGeometryShader`
therefore shades the SH basis once with :class:`~torch_ifd.sphere.SphericalIFD` (its fused kernel,
no autograd) at a few nodes of the BRDF's parameter and keeps, per pixel, the *transfer vectors*

.. math:: L_p(e, \\alpha) = \\sum_k T_{pk}(\\alpha)\\,e_k
          + \\sum_{j<K}\\Phi_j\\,\\rho(\\omega_j, \\omega_o; \\alpha)\\max(n_p\\cdot\\omega_j, 0),

with :math:`T(\\alpha)` interpolated linearly between the nodes in the parameter's table coordinate
(logarithmic for GGX ``alpha``), which is how ``SphericalIFD(params=...)`` interpolates its weight
table; the point lights are evaluated exactly with the BRDF's ``eval``, as in ``SphericalIFD``. A
forward and backward pass then costs one ``(P, N^2)`` product and ``P K`` BRDF evaluations instead
of ``N^2`` table lookups per pixel, which makes gradient descent on a CPU practical.

:func:`fit_lighting` runs that gradient descent (Adam) from a constant grey map: SH coefficients of
the residual map, ``K`` point lights (direction and RGB power) and the scalar BRDF parameter, fitted
to images of the same G-buffers by the relative squared error.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import torch

from .._checks import check_image, check_int, check_real
from .brdf import BRDF, SumBRDF
from .envmap import envmap_directions, envmap_solid_angles, sh_synthesize
from .harmonics import real_sh
from .shading import SphericalIFD, _check_gbuffer, local_frames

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


def _with_param(brdf: BRDF, value: float) -> BRDF:
    """A copy of ``brdf`` whose varying parameter (``brdf.param_name``) is ``value``."""
    if isinstance(brdf, SumBRDF):
        out = copy.copy(brdf)
        if brdf._owner is brdf.first:
            out.first = _with_param(brdf.first, value)
            out._owner = out.first
        else:
            out.second = _with_param(brdf.second, value)
            out._owner = out.second
        return out
    out = copy.copy(brdf)
    setattr(out, brdf.param_name, float(value))
    return out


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
        parameter table: geometrically when ``brdf.param_log``); each costs one weight table and
        ``ceil(N**2 / 3)`` shading passes (``N**2`` for an RGB BRDF).
    **ifd_options
        Passed to :class:`~torch_ifd.sphere.SphericalIFD` (``view_samples``, ``table_scale``, ...).

    Notes
    -----
    At a node the result equals ``SphericalIFD(brdf with that parameter)`` shading
    :class:`~torch_ifd.sphere.PrefilteredEnvironment` ``(sh, light_dirs, light_power)``; between
    nodes the SH part is interpolated linearly in the table coordinate of the parameter, as
    ``SphericalIFD``'s parameter table does, and the lights are exact. The transfer takes
    ``P * N**2 * nodes`` floats (``C`` times that for an RGB BRDF).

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
                 **ifd_options):
        super().__init__()
        if not isinstance(brdf, BRDF):
            raise TypeError(f"brdf must be a torch_ifd.sphere BRDF (GGX, Lambert, ...), got {type(brdf).__name__}")
        if not brdf.isotropic:
            raise ValueError(f"brdf must be isotropic (FixedGeometryShader has no tangent), got {type(brdf).__name__}")
        _check_gbuffer(normal, view, None, mask, need_tangent=False)
        self.brdf, self.order = brdf, check_int(order, "order", minimum=1)
        dtype = normal.dtype if normal.dtype in (torch.float32, torch.float64) else torch.float32
        B, _, H, W = normal.shape
        self.image_shape = (B, 3, H, W)
        keep = torch.ones(B, 1, H, W, dtype=torch.bool, device=normal.device) if mask is None else mask
        index = torch.nonzero(keep.permute(0, 2, 3, 1).reshape(-1), as_tuple=True)[0]
        n = normal.permute(0, 2, 3, 1).reshape(-1, 3)[index].to(dtype)
        v = view.permute(0, 2, 3, 1).reshape(-1, 3)[index].to(dtype)
        if param_range is None:
            nodes = [None]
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
        self.param_nodes = nodes
        frame = local_frames(n, v, None)
        self.register_buffer("index", index, persistent=False)
        self.register_buffer("normal", n, persistent=False)
        self.register_buffer("local_x", frame[0], persistent=False)
        self.register_buffer("local_y", frame[1], persistent=False)
        self.register_buffer("local_view", frame[2], persistent=False)
        self.register_buffer("transfer", torch.stack([self._transfer(brdf if p is None else _with_param(brdf, p),
                                                                     n, v, ifd_options) for p in nodes]),
                             persistent=False)

    def _transfer(self, brdf: BRDF, n: torch.Tensor, v: torch.Tensor, ifd_options: dict) -> torch.Tensor:
        """``(C, P, N**2)`` radiance of each SH basis function (shaded with ``SphericalIFD``)."""
        N2 = self.order**2
        shader = SphericalIFD(brdf, self.order, lights=0, **ifd_options).to(n.device)
        P = n.shape[0]
        img_n, img_v = n.T.reshape(1, 3, 1, P).contiguous(), v.T.reshape(1, 3, 1, P).contiguous()
        # a grey BRDF shades the three colour channels alike: three basis functions per pass
        per = 3 if brdf.channels == 1 else 1
        out = n.new_empty(brdf.channels, P, N2)
        with torch.no_grad():
            for k0 in range(0, N2, per):
                ks = list(range(k0, min(k0 + per, N2)))
                coeffs = torch.zeros(3, N2, dtype=torch.float64, device=n.device)
                for c in range(3):  # channel c shades basis ks[c] (grey BRDF) or every channel basis k0
                    coeffs[c, ks[min(c, len(ks) - 1)]] = 1.0
                rad = shader.prefilter_sh(coeffs)(img_n, img_v)[0, :, 0]  # (3, P)
                if per == 3:
                    for c, k in enumerate(ks):
                        out[0, :, k] = rad[c]
                else:
                    out[:, :, k0] = rad
        return out

    def _param_weights(self, param: torch.Tensor) -> Tuple[int, torch.Tensor]:
        lo, hi = self.param_range
        u = (torch.log(param / lo) / math.log(hi / lo)) if self.param_log else (param - lo) / (hi - lo)
        u = u * (len(self.param_nodes) - 1)
        i = int(min(max(math.floor(float(u.detach())), 0), len(self.param_nodes) - 2))
        return i, u - i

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
        dtype = self.normal.dtype
        sh = sh.to(dtype)
        if self.param_range is None:
            if param is not None:
                raise ValueError("param given, but the shader was built without param_range")
            T, p = self.transfer[0], None
        else:
            if param is None:
                raise ValueError(f"param (the BRDF's {self.brdf.param_name!r}) is required: the shader has param_range")
            p = param if isinstance(param, torch.Tensor) else torch.tensor(float(param), dtype=dtype)
            p = p.to(dtype).reshape(())
            lo, hi = self.param_range
            if not (lo - 1e-9 * hi <= float(p.detach()) <= hi * (1 + 1e-9)):
                raise ValueError(f"param must lie in param_range [{lo}, {hi}], got {float(p.detach()):.6g}")
            i, t = self._param_weights(p)
            T = (1 - t) * self.transfer[i] + t * self.transfer[i + 1]
        out = torch.einsum("cpk,dk->dp", T, sh) if T.shape[0] == 1 else torch.einsum("cpk,ck->cp", T, sh)
        if light_dirs is not None and light_dirs.shape[0]:
            if light_power is None or light_power.shape != light_dirs.shape:
                raise ValueError(f"light_power must have the shape of light_dirs {tuple(light_dirs.shape)}")
            L, Phi = light_dirs.to(dtype), light_power.to(dtype)
            wi = torch.stack([self.local_x @ L.T, self.local_y @ L.T, self.normal @ L.T], -1)  # (P, K, 3)
            rho = self.brdf.eval(wi, self.local_view[:, None, :], None if p is None else p)
            rc = rho * wi[..., 2:3].clamp_min(0)
            lit = rc[..., 0] @ Phi if rc.shape[-1] == 1 else torch.einsum("pkc,kc->pc", rc, Phi)
            out = out + lit.T
        out = torch.where((self.local_view[:, 2] > 0)[None], out, torch.zeros((), dtype=dtype, device=out.device))
        B, C, H, W = self.image_shape
        img = out.new_zeros(B * H * W, 3).index_put((self.index,), out.T)
        return img.reshape(B, H, W, 3).permute(0, 3, 1, 2)


@dataclass
class LightingFit:
    """Result of :func:`fit_lighting`.

    Attributes
    ----------
    sh : Tensor, shape (3, N**2), SH coefficients of the residual map
    light_dirs, light_power : Tensor, shape (K, 3), unit directions and RGB power of the lights
    param : float or None, the fitted BRDF parameter (e.g. GGX ``alpha``)
    losses : list of float, relative squared error ``sum |L - I|^2 / sum |I|^2`` at every step
    params : list of float, the parameter at every step
    """

    sh: torch.Tensor
    light_dirs: torch.Tensor
    light_power: torch.Tensor
    param: Optional[float]
    losses: List[float] = field(default_factory=list)
    params: List[float] = field(default_factory=list)

    def render(self, shader: FixedGeometryShader) -> torch.Tensor:
        """Radiance of the fitted lighting and parameter through ``shader`` (another view, say)."""
        with torch.no_grad():
            return shader(self.sh, self.light_dirs, self.light_power, self.param)

    def envmap(self, height: int = 32) -> torch.Tensor:
        """The fitted environment as a lat-long map ``(3, H, 2H)`` (see :func:`splat_lights`)."""
        return splat_lights(self.sh, self.light_dirs, self.light_power, height)


def sh_synthesize_at(sh: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Values ``(K, C)`` of an SH expansion ``(C, N**2)`` at unit ``directions`` ``(K, 3)``."""
    order = int(round(math.sqrt(sh.shape[-1])))
    return real_sh(directions.to(sh.dtype), order) @ sh.T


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


def fit_lighting(
    shader: FixedGeometryShader,
    images: torch.Tensor,
    *,
    lights: int = 16,
    param_init: Optional[float] = None,
    steps: int = 300,
    warmup: Optional[int] = None,
    lr: float = 0.05,
    mask: Optional[torch.Tensor] = None,
    callback=None,
) -> LightingFit:
    """Fit SH lighting, point lights and the BRDF parameter to ``images`` by gradient descent.

    Starts from a constant grey map (its level fitted to the images in closed form) and
    ``param_init``, and minimises the relative squared error :math:`\\sum|L - I|^2/\\sum|I|^2` over
    the masked pixels with Adam (step size decaying geometrically to a tenth over the run):

    1. ``warmup`` steps fit the SH coefficients and the parameter alone;
    2. then ``lights`` point lights are placed at the brightest local maxima of the SH map fitted
       so far (:func:`envmap_peaks`; a band-limited map shows a bright source as a blurred peak),
       each with half the excess of its peak over the map's median times :math:`4\\pi/N^2`, and
       everything is fitted jointly: the lights take over the sharp part of the lighting,
       their directions refined by the gradient.

    Light powers are kept positive (``exp`` of the variable) and directions unit (normalised); the
    parameter is optimised in the shader's table coordinate (log for GGX ``alpha``) and clamped to
    its range.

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
        Adam steps in all.
    warmup : int, optional
        Steps before the lights are placed (default ``steps // 5``).
    lr : float
        Step size of the SH coefficients (in units of the grey level); the light directions
        (radians) and the parameter (table coordinate) take ``0.4 lr``, the log light powers ``4 lr``.
    mask : bool Tensor, shape (B, 1, H, W), optional
        Pixels that count in the loss (default: every pixel; those outside the shader's mask are
        0 in the rendering).
    callback : callable, optional
        ``callback(step, loss, fit)`` after every step.

    Returns
    -------
    LightingFit
    """
    check_image(images, "images", finite=True)
    if tuple(images.shape) != tuple(shader.image_shape):
        raise ValueError(f"images must have the shader's shape {tuple(shader.image_shape)}, got {tuple(images.shape)}")
    K = check_int(lights, "lights", minimum=0)
    steps = check_int(steps, "steps", minimum=0)
    warmup = steps // 5 if warmup is None else check_int(warmup, "warmup", minimum=0, maximum=steps)
    lr = check_real(lr, "lr", minimum=0.0, strict_minimum=True)
    dtype = shader.normal.dtype
    y = images.to(dtype)
    w = torch.ones_like(y[:, :1]) if mask is None else mask.to(dtype)
    norm2 = float((w * y * y).sum())
    if norm2 <= 0:
        raise ValueError("images are zero on every fitted pixel: nothing to fit")
    N2 = shader.order**2
    fit_param = shader.param_range is not None
    to_u, from_u = (lambda p: p), (lambda u: u)
    if fit_param:
        lo, hi = shader.param_range
        mid = math.sqrt(lo * hi) if shader.param_log else 0.5 * (lo + hi)
        p0 = check_real(mid if param_init is None else param_init, "param_init", minimum=lo, maximum=hi)
        if shader.param_log:
            to_u, from_u = math.log, torch.exp
        u = torch.tensor(to_u(p0), dtype=dtype, requires_grad=True)
        u_lo, u_hi = to_u(lo), to_u(hi)
    # constant grey map: e_00 = g sqrt(4 pi); g from a least-squares fit of its rendering to the images
    unit = torch.zeros(3, N2, dtype=dtype)
    unit[:, 0] = math.sqrt(4 * math.pi)
    with torch.no_grad():
        ref = shader(unit, param=from_u(u) if fit_param else None)
    grey = float((w * ref * y).sum() / (w * ref * ref).sum().clamp_min(1e-30))
    grey = grey if grey > 0 else float(y.abs().mean()) + 1e-12
    sh_var = unit.clone().requires_grad_(True)  # in units of the grey level
    groups = [{"params": [sh_var], "lr": lr}]
    if fit_param:
        groups.append({"params": [u], "lr": 0.4 * lr})
    opt = torch.optim.Adam(groups)
    gamma = 0.1 ** (1 / max(steps, 1))
    dir_var = log_power = None

    def current():
        p = from_u(u.clamp(u_lo, u_hi)) if fit_param else None
        if dir_var is None:
            return sh_var * grey, None, None, p
        d = dir_var / dir_var.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        return sh_var * grey, d, log_power.exp() * grey, p

    fit = LightingFit(sh=unit * grey, light_dirs=unit.new_zeros(0, 3), light_power=unit.new_zeros(0, 3),
                      param=p0 if fit_param else None)
    for step in range(steps):
        if step == warmup and K:
            # lights at the peaks of the SH map so far, each taking half of its peak's excess over the
            # median, spread over the solid angle 4 pi / N^2 that N bands resolve (the SH keeps the rest)
            sh_map = sh_synthesize(sh_var.detach(), 32)
            peaks = envmap_peaks(sh_map, K).to(dtype)
            dir_var = peaks.clone().requires_grad_(True)
            values = sh_synthesize_at(sh_var.detach(), peaks)  # (K, 3)
            excess = (values - sh_map.reshape(3, -1).median(1).values).clamp_min(1e-3) * (2 * math.pi / N2)
            log_power = excess.log().requires_grad_(True)
            scale = gamma**step
            opt.add_param_group({"params": [dir_var], "lr": 0.4 * lr * scale, "initial_lr": 0.4 * lr})
            opt.add_param_group({"params": [log_power], "lr": 4 * lr * scale, "initial_lr": 4 * lr})
        opt.zero_grad()
        sh, d, power, p = current()
        loss = (w * (shader(sh, d, power, p) - y) ** 2).sum() / norm2
        loss.backward()
        opt.step()
        for group in opt.param_groups:
            group["lr"] *= gamma
        fit.losses.append(float(loss.detach()))
        if fit_param:
            fit.params.append(float(p.detach()))
        if callback is not None:
            callback(step, fit.losses[-1], fit)
    with torch.no_grad():
        sh, d, power, p = current()
    fit.sh = sh.detach()
    if d is not None:
        fit.light_dirs, fit.light_power = d.detach(), power.detach()
    fit.param = float(p) if fit_param else None
    return fit
