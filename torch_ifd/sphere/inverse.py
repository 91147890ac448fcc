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
from typing import Callable, List, Optional

import numpy as np
import torch

from .._backends import require
from .._checks import check_image, check_int, check_real
from .envmap import envmap_directions
from .harmonics import real_sh
from .transfer import FixedGeometryShader, splat_lights

__all__ = ["FixedGeometryShader", "LightingFit", "fit_lighting", "envmap_peaks", "splat_lights"]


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
        linalg = require("scipy.linalg", "inverse", "fit_lighting")
        cho_factor, solve_triangular = linalg.cho_factor, linalg.solve_triangular
        nnls = require("scipy.optimize", "inverse", "fit_lighting").nnls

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
    check_image(images, "images", finite=True)
    if tuple(images.shape) != tuple(shader.image_shape):
        raise ValueError(f"images must have the shader's shape {tuple(shader.image_shape)}, got {tuple(images.shape)}")
    lights = check_int(lights, "lights", minimum=0)
    steps = check_int(steps, "steps", minimum=0)
    candidates = check_int(candidates, "candidates", minimum=2)
    ridge = check_real(ridge, "ridge", minimum=0.0)
    search = _LightingSearch(shader, images, lights=lights, param_init=param_init, mask=mask, ridge=ridge,
                             candidates=candidates, callback=callback)
    dirs, _ = search.place_lights(search.p0)
    p = search.p0
    if search.fit_param:
        p, dirs = search.search_param(dirs)
    if steps and (search.fit_param or search.K):
        p, dirs = search.refine(p, dirs, steps)
    return search.final(p, dirs, positive)


class _LightingSearch:
    """The state and steps of :func:`fit_lighting`: the data, the linear solver, the record of evaluations.

    Steps: :meth:`place_lights` (greedy placement at a parameter), :meth:`search_param` (1-D search of
    the parameter, lights placed again), :meth:`refine` (L-BFGS-B on the parameter and the light
    directions), :meth:`final` (the last, optionally constrained, solve).
    """

    def __init__(self, shader: FixedGeometryShader, images: torch.Tensor, *, lights: int, param_init, mask, ridge: float,
                 candidates: int, callback):
        self.shader, self.K, self.callback = shader, lights, callback
        dtype = self.dtype = shader.normal.dtype
        y = self.y = shader.pixels(images.to(dtype))
        w = (shader.local_view[:, 2] > 0).to(dtype)  # the model is 0 at back-facing views
        if mask is not None:
            if tuple(mask.shape) != (images.shape[0], 1) + tuple(images.shape[2:]):
                raise ValueError(f"mask must have shape {(images.shape[0], 1) + tuple(images.shape[2:])}, "
                                 f"got {tuple(mask.shape)}")
            w = w * shader.pixels(mask.to(dtype).expand_as(images))[0]
        self.w = w
        if float((w * y * y).sum()) <= 0:
            raise ValueError("images are zero on every fitted pixel: nothing to fit")
        self.N2 = shader.order**2
        self.fit_param = shader.param_range is not None
        self.p0 = self._start_param(param_init)
        T0 = shader.sh_transfer(self.p0)
        sh_scale = float((w[None, :, None] * T0 * T0).sum(1).mean())
        self.solver = _LinearLighting(y, w, shader.order, sh_scale, ridge, max(4 * shader.order, 8))
        self.fit = LightingFit(sh=y.new_zeros(3, self.N2), light_dirs=y.new_zeros(0, 3), light_power=y.new_zeros(0, 3),
                               param=self.p0)
        self.cand = envmap_directions(candidates, dtype=dtype, device=y.device).reshape(-1, 3)

    def _start_param(self, param_init) -> Optional[float]:
        shader = self.shader
        if self.fit_param:
            lo, hi = shader.param_range
            mid = math.sqrt(lo * hi) if shader.param_log else 0.5 * (lo + hi)
            return check_real(mid if param_init is None else param_init, "param_init", minimum=lo, maximum=hi)
        if param_init is not None:
            raise ValueError("param_init given, but the shader was built without param_range")
        return None

    # the parameter in the search coordinate (the table's: logarithmic for param_log)
    def to_u(self, p: float) -> float:
        return math.log(p) if self.shader.param_log else p

    def from_u(self, u: float) -> float:
        return math.exp(u) if self.shader.param_log else u

    def columns(self, p, dirs: torch.Tensor) -> torch.Tensor:
        T = self.shader.sh_transfer(p)
        return T if dirs.shape[0] == 0 else torch.cat([T, self.shader.light_transfer(dirs, p)], -1)

    def record(self, loss, p, stage: str) -> None:
        fit = self.fit
        fit.losses.append(float(loss))
        fit.params.append(float(p) if self.fit_param else float("nan"))
        fit.stages.append(stage)
        if self.callback is not None:
            self.callback(len(fit.losses) - 1, fit.losses[-1], fit)

    def evaluate(self, A: torch.Tensor, p, stage: str, positive: bool = False):
        """The lighting solved for columns ``A`` (no gradient) and its loss."""
        x = self.solver.solve(A, positive)
        loss = float(self.solver.loss(A, x))
        self.record(loss, p, stage)
        return x, loss

    @torch.no_grad()
    def place_lights(self, p):
        """Greedy placement of K lights at parameter p (orthogonal matching pursuit)."""
        shader, solver, w, y, K = self.shader, self.solver, self.w, self.y, self.K
        T = shader.sh_transfer(p)
        x, loss = self.evaluate(T, p, "lights")
        if K == 0:
            return self.cand[:0], loss
        Fc = shader.light_transfer(self.cand, p)  # (C, P, M)
        # norm of each candidate's rendering orthogonal to the SH part: the score's denominator
        Tw = T * w[None, :, None]
        G = Tw.transpose(1, 2) @ T + solver.ridge * torch.eye(self.N2, dtype=self.dtype, device=y.device)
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
            x, loss = self.evaluate(torch.cat([T, Fc[:, :, chosen]], -1), p, "lights")
        return self.cand[chosen], loss

    def search_param(self, dirs: torch.Tensor):
        """Bounded 1-D search of the parameter with lights ``dirs``, then the lights placed again there."""
        minimize_scalar = require("scipy.optimize", "inverse", "fit_lighting").minimize_scalar

        lo, hi = self.shader.param_range
        with torch.no_grad():
            res = minimize_scalar(lambda u: self.evaluate(self.columns(self.from_u(u), dirs), self.from_u(u),
                                                          "search")[1],
                                  bounds=(self.to_u(lo), self.to_u(hi)), method="bounded", options={"xatol": 1e-3})
        p = self.from_u(float(res.x))
        new_dirs, new_loss = self.place_lights(p)  # sharper or wider lobes than at the start may want other lights
        return p, (new_dirs if new_loss < float(res.fun) else dirs)

    def refine(self, p, dirs: torch.Tensor, steps: int):
        """L-BFGS-B on the parameter and the light directions, the lighting held at its optimum."""
        minimize = require("scipy.optimize", "inverse", "fit_lighting").minimize

        fit_param, solver = self.fit_param, self.solver
        from_u_t = torch.exp if (fit_param and self.shader.param_log) else (lambda u: u)

        def unpack(z):
            zt = torch.from_numpy(z).to(dtype=self.dtype, device=self.y.device).requires_grad_(True)
            d = zt[1:].reshape(-1, 3)
            return zt, (from_u_t(zt[0]) if fit_param else None), d / d.norm(dim=-1, keepdim=True)

        def objective(z):
            zt, q, d = unpack(z)
            A = self.columns(q, d)
            x = solver.solve(A.detach(), False)
            value = solver.objective(A, x)  # the lighting held at its optimum: the gradient of the projected objective
            value.backward()
            with torch.no_grad():
                self.record(solver.loss(A, x), q.detach() if fit_param else None, "refine")
            return float(value.detach()), zt.grad.cpu().numpy().astype(np.float64)

        z0 = np.concatenate([[self.to_u(p) if fit_param else 0.0], dirs.cpu().numpy().reshape(-1)])
        u_bounds = tuple(self.to_u(v) for v in self.shader.param_range) if fit_param else (0.0, 0.0)
        res = minimize(objective, z0, jac=True, method="L-BFGS-B", bounds=[u_bounds] + [(None, None)] * dirs.numel(),
                       options={"maxiter": steps, "ftol": 1e-12, "gtol": 1e-10})
        _, q, d = unpack(res.x)
        return (float(q.detach()) if fit_param else None), d.detach()

    def final(self, p, dirs: torch.Tensor, positive: bool) -> LightingFit:
        """The last solve (constrained with ``positive``), stored in the fit."""
        with torch.no_grad():
            x, _ = self.evaluate(self.columns(p, dirs), p, "final", positive)
        fit, N2 = self.fit, self.N2
        fit.sh, fit.light_dirs, fit.light_power = x[:, :N2].contiguous(), dirs, x[:, N2:].T.contiguous()
        fit.param = p
        return fit
