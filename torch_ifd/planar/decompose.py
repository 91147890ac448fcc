r"""Isotropic filter decomposition of 2D filters (paper §4.1): fit, store, rasterise.

A filter ``g`` (canonical frame, pixel units) is approximated by ``s`` displaced unit-integral Gaussians

.. math:: g(y) \approx \sum_{i=1}^{s} w_i \, G_{\sigma_{l_i}}(y - o_i),
          \qquad G_\sigma(y) = \frac{e^{-|y|^2 / 2\sigma^2}}{2\pi\sigma^2},

so that filtering with the filter moved by ``x``, rotated by ``angle`` and scaled by ``k`` is
``F(x) = sum_i w_i (f * G_{k sigma_{l_i}})(x + k R(angle) o_i)`` (paper Eq. 3).

Fitting (:func:`decompose2d`):

1. **Dictionary** (:mod:`torch_ifd.planar.dictionary`): Gaussian levels halving in width, the finest
   anchored at the filter's finest detail (at least ``min_sigma = 0.8`` px), centres on a grid of
   spacing ``spacing * sigma_l`` over the filter's energy box, atoms far from its energy pruned.
2. **Support** by the lasso (paper Eq. 4) on unit-norm atoms and a unit-norm target, solved with
   SpaRSA (:func:`torch_ifd.sparse.sparsa`) along a warm-started decreasing path of ``lambda``
   (ratio 1/2), refined by bisection on ``log lambda`` until the support holds about half of
   ``terms`` atoms, or earlier when the debiased fit reaches 1e-3 (or ``tol``) or stops improving.
3. **Debiasing**: least squares on the support (SpaRSA's debiasing phase).
4. **Greedy completion**: while the support is smaller than ``terms`` and the error above ``tol``
   (1e-5 without ``tol``), add the atom most correlated with the residual and re-debias
   (orthogonal matching pursuit steps with an incrementally updated Gram matrix). Measured on
   anisotropic Gaussians, "lasso to half the budget, then greedy" beat "lasso to the full budget"
   by 18-24 dB in the image domain at 64-128 terms (aspects 8-16).
5. **Final debias at full resolution**, an equality-constrained least squares: the filter *as the
   pipeline applies it* (sampled unit-sum prefilter Gaussians, bilinear lookups) gets the target's
   discrete moments of order <= ``moments`` (default 2) exactly (:mod:`torch_ifd.planar.moments`).
   Order 0 (``sum(w) = sum(g)``) keeps constant images constant under a normalised blur and sends
   them to zero under a derivative; order 2 makes Hessians and local-regression kernels exact on
   quadratic images. Bilinear lookups add ``frac(p)(1 - frac(p))`` per axis to the second moment
   of a term read at sub-pixel ``p``, a share that depends on the angle and scale: with
   ``interpolation="linear"`` it is matched at the listed ``moment_transforms`` (default the
   canonical frame; quarter turns of them hold too) and nowhere else. Matching more transforms is
   costly (the Hessian's xx filter at scales 1 and 1.5: 42.5 -> 27.6 dB): the shares vary from
   transform to transform almost independently and steering them takes large weights. A fit with
   ``interpolation="quadratic"`` is for quadratic lookups (``ifd_filter2d(...,
   interpolation="quadratic")``), which add no share: order 2 then holds at every per-pixel angle
   and scale. Measured on random quadratics at per-pixel angles and scales 0.75-1.25, 48 terms
   (relative to the curvature): ``dxx G(2)`` 2.1e-2 (linear) -> 1.5e-4 (quadratic; the sampled
   kernel's own moments differ from the ideal operator's by that), a second-order local-regression
   kernel 0.68 -> 3e-10. Orders 0 and 1 hold at every transform either way. Measured cost of the
   constraints, 32-128 terms: <= 0.4 dB of kernel fit and <= 0.4 dB of image PSNR at per-pixel
   angle and scale (Gaussians, aspect 1-16, and Gaussian derivatives;
   ``benchmarks/accuracy_filter2d.py`` cases).
   Wide kernels (finest detail and atoms >= 2 px) are fitted in steps 1-4 on a grid of every
   ``q``-th pixel (Gaussians are scale invariant), which cuts the cost by ``~q^2``; this last step
   and ``kernel_error`` use the full-resolution grid.

Families (:func:`decompose2d_family`) use the group lasso (L2,1 penalty: each atom's weights over all
members form one group), so all members share **one** support and weights interpolate linearly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral
from typing import Optional, Sequence

import torch

from .._checks import check_int, check_real
from ..sparse import debias_normal, operator_norm_squared, sparsa
from .decomposition import ATOM_FOOTPRINT, Decomposition2d, check_interpolation
from .decomposition import FITTER_VERSION, SAVE_FORMAT, SAVE_VERSION  # noqa: F401 (re-exported: they lived here)
from .dictionary import SIGNED_FACTOR, GaussianDictionary, choose_level_sigmas, detail_scale, energy_extent, is_signed
from .kernels import check_kernel
from .moments import check_moment_transforms, moment_rows

# Decomposition2d and FITTER_VERSION are defined in .decomposition and re-exported here
__all__ = ["Decomposition2d", "decompose2d", "decompose2d_family", "FITTER_VERSION"]

_DEFAULT_TRANSFORMS = ((0.0, 1.0),)  # default moment_transforms: the canonical frame

# ====================================================================== fitting
#: most dictionary levels (sigmas double per level: 20 levels span a factor of 5e5)
_MAX_LEVELS = 20


def _check_common(terms, tol, spacing, min_sigma, prune, ridge):
    terms = check_int(terms, "terms", minimum=1)
    if tol is not None:
        tol = check_real(tol, "tol", minimum=0.0, strict_minimum=True)
    spacing = check_real(spacing, "spacing", minimum=0.0, strict_minimum=True)
    min_sigma = check_real(min_sigma, "min_sigma", minimum=0.0, strict_minimum=True)
    prune = check_real(prune, "prune", minimum=0.0)
    if prune >= 1.0:  # atoms are kept when their correlation exceeds prune * max: 1 keeps none
        raise ValueError(f"prune must be in [0, 1) (a fraction of the best atom's correlation), got {prune}")
    ridge = check_real(ridge, "ridge", minimum=0.0)
    return terms, tol, spacing, min_sigma, prune, ridge


def _check_moments(preserve_sum, moments, transforms, interpolation="linear"):
    """``None`` (no constraint) or ``(order, transforms)`` for the final debias."""
    if not isinstance(preserve_sum, bool):
        raise TypeError(f"preserve_sum must be a bool, got {type(preserve_sum).__name__}")
    if moments is not None and (isinstance(moments, bool) or moments not in (0, 1, 2)):
        raise ValueError(f"moments must be None, 0, 1 or 2 (the highest moment order matched), got {moments!r}")
    transforms = check_moment_transforms(transforms)
    if check_interpolation(interpolation):
        # quadratic lookups apply the moments of lookups at exact positions, at every transform
        if transforms not in (None, _DEFAULT_TRANSFORMS):
            raise ValueError(
                f"moment_transforms only applies to interpolation='linear' (quadratic lookups hold the "
                f"moments at every transform); leave it at its default, got {transforms!r}"
            )
        transforms = None
    if not preserve_sum or moments is None:
        return None
    return int(moments), transforms


def _check_levels(levels):
    if levels is None:
        return None
    if isinstance(levels, Integral) and not isinstance(levels, bool):
        return check_int(levels, "levels", minimum=1, maximum=_MAX_LEVELS)
    if isinstance(levels, (list, tuple)) or isinstance(levels, torch.Tensor):
        vals = [check_real(v, "levels", minimum=0.0, strict_minimum=True) for v in list(levels)]
        if not vals:
            raise ValueError("levels must not be empty")
        if len(vals) > _MAX_LEVELS:
            raise ValueError(f"levels must hold at most {_MAX_LEVELS} sigmas, got {len(vals)}")
        return vals
    raise TypeError(f"levels must be None, an int (number of levels) or a sequence of sigmas, got {type(levels).__name__}")


def _pad_to(k: torch.Tensor, shape) -> torch.Tensor:
    """Zero-pad or crop (symmetrically about the centre) a (..., Ky, Kx) tensor to ``shape``."""
    Ky, Kx = k.shape[-2:]
    Hy, Hx = shape
    out = torch.zeros(*k.shape[:-2], Hy, Hx, dtype=k.dtype, device=k.device)
    cy, cx, ky, kx = Hy // 2, Hx // 2, Ky // 2, Kx // 2
    ry, rx = min(cy, ky), min(cx, kx)
    out[..., cy - ry:cy + ry + 1, cx - rx:cx + rx + 1] = k[..., ky - ry:ky + ry + 1, kx - rx:kx + rx + 1]
    return out


class _Fitter:
    """Support search + debiasing for a stack of targets ``(P, Hy, Hx)`` on one dictionary."""

    def __init__(self, dictionary: GaussianDictionary, targets: torch.Tensor, group: bool, constraint, ridge: float):
        self.D = dictionary
        self.Y = targets  # (P, Hy, Hx)
        self.P = targets.shape[0]
        self.group = group
        self.norms = dictionary.column_norms()
        self.y_norm = targets.flatten(1).norm(dim=1)  # (P,)
        # solve the lasso on unit-norm atoms and unit-norm targets (members on an equal footing)
        self.Yn = targets / self.y_norm[:, None, None]
        # support -> (rows (r, s), values (P, r)) of the equality constraints of every debias, or None
        self.constraint = constraint
        self.ridge = ridge
        self.lipschitz = float(operator_norm_squared(self.A, self.AT, (self.P, self.D.num_atoms), torch.float64,
                                                     targets.device))

    def A(self, z):
        return self.D.apply(z / self.norms)

    def AT(self, r):
        return self.D.adjoint(r) / self.norms

    def lasso(self, lam, z0=None, tol=1e-4):
        res = sparsa(self.A, self.AT, self.Yn, lam, x0=z0, group=self.group, tol=tol, max_iter=_PATH["max_iter"],
                     continuation=z0 is None, lipschitz=self.lipschitz)
        return res.x

    def support_of(self, z):
        mag = z.abs().amax(dim=0)
        return torch.nonzero(mag > 0, as_tuple=True)[0]

    def debias(self, support, state=None):
        """Debiased weights on ``support``; ``state`` = (support, C, gram, rhs) of a prefix of it
        (columns added at the end) so growing a support costs O(m s) per new atom."""
        Y = self.Y.flatten(1)
        if state is not None and len(state[0]) <= len(support):
            n_old = len(state[0])
            C_old, G_old, b_old = state[1], state[2], state[3]
            new = support[n_old:]
            C_new = self.D.columns(new)
            cross = C_old.T @ C_new
            G = torch.cat([torch.cat([G_old, cross], 1), torch.cat([cross.T, C_new.T @ C_new], 1)], 0)
            b = torch.cat([b_old, C_new.T @ Y.T], 0)
            C = torch.cat([C_old, C_new], 1)
        else:
            C = self.D.columns(support)
            G = C.T @ C
            b = C.T @ Y.T
        if self.constraint is not None:
            W = debias_normal(G, b, *self.constraint(support), ridge=self.ridge)
        else:
            W = debias_normal(G, b, ridge=self.ridge)
        # ||C w - y||^2 = w^T G w - 2 w^T b + ||y||^2, without forming the fit
        sq = torch.einsum("ps,st,pt->p", W, G, W) - 2.0 * torch.einsum("ps,sp->p", W, b) + self.y_norm**2
        err = torch.sqrt(torch.clamp(sq, min=0.0)) / self.y_norm
        return W, err, (support, C, G, b)

    def score_new(self, W, state):
        """Correlation of the (normalised) residual with every unit-norm atom, -1 on the support."""
        support, C = state[0], state[1]
        R = (self.Y.flatten(1) - W @ C.T) / self.y_norm[:, None]
        corr = self.AT(R.reshape(self.Y.shape))
        score = (corr * corr).sum(dim=0)
        score[support] = -1.0
        return score


# Without ``tol``, stop adding atoms once the relative kernel error is below this (>= ~100 dB in images).
_ERROR_FLOOR = 1e-5
# lambda path: geometric ratio, SpaRSA duality-gap tolerance and iteration cap per stage, bisection
# steps, fraction of `terms` the lasso support is pushed to, debiased error at which the greedy
# completion takes over
_PATH = dict(ratio=0.5, stage_tol=1e-3, max_bisection=6, fraction=0.5, max_iter=200, handover=1e-3)


def _fit(fitter: _Fitter, terms: int, tol: Optional[float], refine: bool = True):
    Yn = fitter.Yn
    corr0 = fitter.AT(Yn)
    lam_max = float(corr0.norm(dim=0).max() if fitter.group else corr0.abs().max())
    ratio = _PATH["ratio"]
    max_bisection = _PATH["max_bisection"]
    budget = max(1, int(round(_PATH["fraction"] * terms)))
    lam = lam_max * ratio
    z = None
    best = None  # (support, lam, z)
    lam_hi, lam_lo = lam_max, None
    z_hi = torch.zeros_like(corr0)
    errors = []
    # walk down the lambda path until the support exceeds the budget (or the fit meets tol)
    for _ in range(60):
        z = fitter.lasso(lam, z_hi, tol=_PATH["stage_tol"])
        supp = fitter.support_of(z)
        if len(supp) > budget:
            lam_lo = lam
            break
        lam_hi, z_hi = lam, z
        best = (supp, lam, z)
        if len(supp) > 0:
            _, err, _ = fitter.debias(supp)
            # accurate enough on this support: the greedy completion polishes faster than more lasso stages
            if float(err.max()) <= (_PATH["handover"] if tol is None else tol):
                break
            errors.append(float(err.max()))
        # the debiased fit has stopped improving (e.g. the kernel is exactly a few atoms, or it is as
        # good as the dictionary allows): the greedy completion takes over
        if len(errors) >= 3 and errors[-1] > 0.5 * errors[-3] or lam < 1e-9 * lam_max:
            break
        lam *= ratio
    # bisection on log(lambda) between a feasible and an infeasible value
    if lam_lo is not None and (best is None or len(best[0]) < budget):
        for _ in range(max_bisection):
            mid = math.sqrt(lam_hi * lam_lo)
            zm = fitter.lasso(mid, z_hi, tol=_PATH["stage_tol"])
            supp = fitter.support_of(zm)
            if len(supp) > budget:
                lam_lo = mid
            else:
                lam_hi, z_hi = mid, zm
                if best is None or len(supp) >= len(best[0]):
                    best = (supp, mid, zm)
                if len(supp) == budget:
                    break
    support = best[0] if best is not None and len(best[0]) > 0 else torch.argmax(corr0.abs().amax(dim=0))[None]
    W, err, state = fitter.debias(support)
    # greedy completion up to the budget (or until tol is met)
    while refine and len(support) < terms and float(err.max()) > (_ERROR_FLOOR if tol is None else tol):
        score = fitter.score_new(W, state)
        j = int(torch.argmax(score))
        if score[j] <= 0:
            break
        support = torch.cat([support, torch.tensor([j], dtype=support.dtype, device=support.device)])
        W, err, state = fitter.debias(support, state)
    return support, W, err


_COARSE_SIGMA = 1.0  # finest atom sigma (px) kept on a subsampled fitting grid


def _subsample(k: torch.Tensor, q: int, shape) -> torch.Tensor:
    """Every q-th pixel of (P, Ky, Kx) about the centre, zero padded/cropped to ``shape``."""
    P, Ky, Kx = k.shape
    cy, cx = Ky // 2, Kx // 2
    sub = k[:, cy % q::q, cx % q::q]
    return _pad_to(sub, shape)


def _atom_columns(shape, offsets: torch.Tensor, sigmas: torch.Tensor) -> torch.Tensor:
    """Dense ``(Hy * Hx, s)`` point-sampled unit-integral Gaussians centred at ``offsets`` (x, y)."""
    Hy, Hx = shape
    y = torch.arange(Hy, dtype=torch.float64) - Hy // 2
    x = torch.arange(Hx, dtype=torch.float64) - Hx // 2
    norm = math.sqrt(2 * math.pi) * sigmas
    gx = torch.exp(-0.5 * ((x[:, None] - offsets[None, :, 0]) / sigmas) ** 2) / norm
    gy = torch.exp(-0.5 * ((y[:, None] - offsets[None, :, 1]) / sigmas) ** 2) / norm
    return (gy[:, None, :] * gx[None, :, :]).reshape(Hy * Hx, -1)


class _FewThreads:
    """Run the fit single-threaded: its products are small matrices, where intra-op threading costs
    more than it gains (and is ruinous on a loaded machine); the previous setting is restored."""

    def __enter__(self):
        self.saved = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        torch.set_num_threads(self.saved)
        return False


@dataclass(frozen=True)
class _FitSettings:
    """The validated settings of one fit (see :func:`decompose2d`); ``moments`` is None (unconstrained)
    or ``(order, transforms)`` for the final debias, ``group`` the group lasso of families."""

    terms: int
    tol: Optional[float]
    levels: object
    spacing: float
    min_sigma: float
    prune: float
    moments: Optional[tuple]
    group: bool
    ridge: float
    refine: bool = True


def _build(targets: torch.Tensor, settings: _FitSettings):
    # The fit is linear in the kernel: it runs on the kernel scaled by a power of two (exact) to a
    # maximum in [1, 2), so kernels of 1e-200 or 1e200 neither underflow nor overflow the products
    # (the steps' thresholds are all relative, so nothing else changes), and the weights get the
    # scale back.
    exponent = math.frexp(float(targets.abs().max()))[1] - 1
    with _FewThreads():
        W, *rest = _build_impl(torch.ldexp(targets, torch.tensor(-exponent, dtype=torch.float64)), settings)
    W = torch.ldexp(W, torch.tensor(exponent, dtype=torch.float64))
    if not bool(torch.isfinite(W).all()):
        raise ValueError(
            f"kernel values up to {float(targets.abs().max()):g} give weights beyond float64 range; scale the kernel down"
        )
    return (W, *rest)


def _build_impl(targets: torch.Tensor, settings: _FitSettings):
    """Shared driver: targets (P, Ky, Kx) float64 -> (weights, offsets, levels, level sigmas, errors)."""
    levels, min_sigma = settings.levels, settings.min_sigma
    candidates = [choose_level_sigmas(targets, levels, min_sigma)]
    if levels is None and any(is_signed(t) for t in targets):
        other = choose_level_sigmas(targets, levels, min_sigma, signed_factor=SIGNED_FACTOR)
        if other != candidates[0]:
            candidates.append(other)
    best = None
    for sigmas in candidates:
        result = _fit_on_levels(targets, sigmas, settings)
        if best is None or float(result[-1].max()) < float(best[-1].max()):
            best = result
    return best


def _fit_on_levels(targets, sigmas, settings: _FitSettings):
    """Fit on a dictionary with the given level sigmas (coarse to fine)."""
    spacing, prune, moments, ridge = settings.spacing, settings.prune, settings.moments, settings.ridge
    P, Ky, Kx = targets.shape
    merged = targets.abs().amax(dim=0)
    ex, ey = energy_extent(merged, 1e-6)
    # atoms may sit up to one finest sigma outside the energy box (sharp edges are fitted from outside too)
    ex, ey = ex + min(sigmas), ey + min(sigmas)
    margin = int(math.ceil(ATOM_FOOTPRINT * max(sigmas)))
    # Scale invariance: a kernel whose finest detail and finest atoms are >= q px wide is fitted on
    # the grid of every q-th pixel (sigmas, offsets and extents divided by q, values times q^2 so the
    # integral is kept), which cuts the products by ~q^2. The final debias is done at full resolution.
    detail = min(detail_scale(t) for t in targets)
    q = max(1, int(math.floor(min(min(sigmas), detail) / _COARSE_SIGMA + 1e-9)))
    hx, hy = (int(ex) + margin) // q, (int(ey) + margin) // q
    grid = (2 * hy + 1, 2 * hx + 1)
    Yq = _subsample(targets, q, grid) * (q * q)
    D = GaussianDictionary(grid, [sg / q for sg in sigmas], (ex / q, ey / q), spacing=spacing)
    if prune > 0:
        D.prune(Yq.abs().amax(dim=0), prune)
    level_sigmas_px = torch.tensor(sigmas, dtype=torch.float64)
    constraint = None
    if moments is not None:
        # the support search keeps only the sum (on the fitting grid); the moments are imposed in the
        # final debias. Imposing them in every greedy step too was measured worse: twice the weights'
        # L1 norm on the Hessian's xx filter (hence larger bilinear-lookup errors at other scales),
        # and unstable on supports smaller than the number of constraints.
        sums, target_sums = D.column_sums(), Yq.flatten(1).sum(dim=1)

        def constraint(support):
            return sums[support], target_sums
    fitter = _Fitter(D, Yq, group=settings.group, constraint=constraint, ridge=ridge)
    support, W, err = _fit(fitter, settings.terms, settings.tol, refine=settings.refine)
    offsets = D.offsets[support] * q
    lev = D.levels[support]
    # final debias on the full-resolution grid (honest error, exact moment constraints)
    full = (2 * (int(ey) + margin) + 1, 2 * (int(ex) + margin) + 1)
    Y = _pad_to(targets, full).flatten(1)
    atom_sigmas = level_sigmas_px[lev]
    C = _atom_columns(full, offsets, atom_sigmas)
    G, b = C.T @ C, C.T @ Y.T
    if moments is None:
        W = debias_normal(G, b, ridge=ridge)
    else:
        # the applied filter (sampled unit-sum prefilter Gaussians, bilinear lookups) gets the
        # target's discrete moments of order <= `order` exactly (see .moments)
        rows, values = moment_rows(offsets, atom_sigmas, targets, moments[0], moments[1])
        W = debias_normal(G, b, rows, values, ridge=ridge)
    err = (W @ C.T - Y).norm(dim=1) / Y.norm(dim=1)
    used = torch.unique(lev)
    remap = torch.full((len(sigmas),), -1, dtype=torch.int64)
    remap[used] = torch.arange(len(used))
    level_sigmas = torch.tensor(sigmas, dtype=torch.float64)[used]
    # order terms coarse to fine, then by position, for readable output
    order = torch.argsort(remap[lev] * 1e8 + offsets[:, 1] * 1e4 + offsets[:, 0])
    return W[:, order], offsets[order], remap[lev][order], level_sigmas, err


def decompose2d(
    kernel: torch.Tensor, terms: int = 64, tol: Optional[float] = None, levels=None, *,
    spacing: float = 1.0, min_sigma: float = 0.8, prune: float = 1e-3, preserve_sum: bool = True,
    moments: Optional[int] = 2, moment_transforms: Optional[Sequence] = _DEFAULT_TRANSFORMS, ridge: float = 1e-10,
    interpolation: str = "linear",
) -> Decomposition2d:
    r"""Fit the isotropic filter decomposition of a 2D filter (steps 1-5 of the module notes).

    Parameters
    ----------
    kernel : Tensor
        ``(K_y, K_x)`` filter, odd sizes, canonical frame, pixel units (any floating dtype; fitted in float64).
    terms : int
        Maximum number of atoms ``s`` (lookups per output value); fewer only when ``tol`` (without it
        a relative error of 1e-5) is met earlier or the pruned dictionary runs out of atoms.
    tol : float, optional
        Stop as soon as the relative kernel error ``||fit - g|| / ||g||`` is ``<= tol`` (``terms`` stays a cap).
    levels : int or sequence of float, optional
        Number of levels (from the finest up, doubling) or the level sigmas (pixels). Default: finest =
        the filter's finest detail (>= ``min_sigma``), doubling up to half its largest spatial std.
    spacing : float
        Grid spacing of each level in units of its sigma (1 = the paper's Nyquist grid).
    min_sigma : float
        Smallest level sigma (pixels); 0.8 keeps point-sampled atoms within 4e-6 of the prefilter's.
    prune : float
        Drop atoms whose (unit-norm) correlation with ``|g|`` is below ``prune`` times the maximum
        (in ``[0, 1)``).
    preserve_sum : bool
        ``False`` turns every constraint of the final debias off (plain least squares on the support).
    moments : {2, 1, 0, None}
        The applied filter (sampled prefilter Gaussians, bilinear lookups) gets the target's discrete
        moments :math:`\sum_y g(y) y^a`, :math:`|a| \le` ``moments``, exactly (step 5): 0 keeps
        constants, 1 linear ramps, 2 quadratics. ``None``: unconstrained.
    moment_transforms : sequence of (angle, scale) or of angles, or None
        Where order 2 holds *with* the bilinear lookups' share (and at their quarter turns); default
        the canonical frame. ``None``: without that share. Orders 0, 1 hold at every transform.
        Only for ``interpolation="linear"``.
    ridge : float
        Relative Tikhonov term in debiasing (conditioning of nearly collinear supports), ``>= 0``.
    interpolation : {"linear", "quadratic"}
        The lookups the fit is for (``ifd_filter2d(..., interpolation=...)``). ``"quadratic"``
        lookups add no share to the second moments, so the constraints are those of lookups at exact
        positions and order 2 holds at every angle and scale (to ~1e-6 relative, the sampled
        Gaussians' variance); apply the result with ``interpolation="quadratic"``.

    Returns
    -------
    Decomposition2d

    Examples
    --------
    >>> from torch_ifd.planar.kernels import anisotropic_gaussian
    >>> dec = decompose2d(anisotropic_gaussian(6.0, 2.0), terms=32)
    >>> dec.num_terms, dec.offsets.shape
    (32, torch.Size([32, 2]))
    """
    g = check_kernel(kernel, "kernel").cpu()
    terms, tol, spacing, min_sigma, prune, ridge = _check_common(terms, tol, spacing, min_sigma, prune, ridge)
    levels = _check_levels(levels)
    constraint = _check_moments(preserve_sum, moments, moment_transforms, interpolation)
    W, offsets, lev, sig, err = _build(g[None], _FitSettings(terms, tol, levels, spacing, min_sigma, prune, constraint,
                                                             group=False, ridge=ridge))
    return Decomposition2d(W[0], offsets, lev, sig, float(err[0]), g, is_family=False)


def decompose2d_family(
    kernels: Sequence[torch.Tensor],
    terms: int = 64,
    tol: Optional[float] = None,
    levels=None,
    *,
    spacing: float = 1.0,
    min_sigma: float = 0.8,
    prune: float = 1e-3,
    preserve_sum: bool = True,
    moments: Optional[int] = 2,
    moment_transforms: Optional[Sequence] = _DEFAULT_TRANSFORMS,
    ridge: float = 1e-10,
    interpolation: str = "linear",
) -> Decomposition2d:
    r"""Fit a family of filters on ONE shared support (joint sparsity), weights ``(P, s)``.

    The support is chosen by the group lasso ``min 1/2 sum_p ||A z_p - g_p/||g_p|| ||^2 + lam sum_j ||z_{:, j}||_2``
    (each atom is used by all members or none), pushed to ``terms`` atoms and completed greedily by
    the atom with the largest summed squared correlation with the members' residuals; then each member
    is debiased on the shared support (with its own sum constraint). Because all members use the same
    atoms, linearly interpolating the weights of neighbouring members gives the filter for an
    intermediate parameter (e.g. a fractional aspect-ratio index).

    Parameters
    ----------
    kernels : sequence of Tensor
        ``P >= 1`` odd-sized 2D kernels (sizes may differ; they are zero padded about their centres).
    terms, tol, levels, spacing, min_sigma, prune, preserve_sum, moments, moment_transforms, ridge, interpolation
        As in :func:`decompose2d`; ``tol`` applies to the worst member, each member gets its own
        moments.

    Returns
    -------
    Decomposition2d
        ``is_family=True``, ``weights`` ``(P, s)``, ``kernel_error`` ``(P,)``.
    """
    if isinstance(kernels, torch.Tensor):
        if kernels.dim() != 3:
            raise ValueError(f"kernels given as a tensor must be (P, K, K), got shape {tuple(kernels.shape)}")
        kernels = list(kernels)
    if not isinstance(kernels, (list, tuple)):
        raise TypeError(f"kernels must be a list of 2D tensors, got {type(kernels).__name__}")
    if len(kernels) == 0:
        raise ValueError("kernels must hold at least one kernel, got an empty list")
    ks = [check_kernel(k, f"kernels[{i}]").cpu() for i, k in enumerate(kernels)]
    Ky = max(k.shape[0] for k in ks)
    Kx = max(k.shape[1] for k in ks)
    targets = torch.stack([_pad_to(k, (Ky, Kx)) for k in ks])
    terms, tol, spacing, min_sigma, prune, ridge = _check_common(terms, tol, spacing, min_sigma, prune, ridge)
    levels = _check_levels(levels)
    constraint = _check_moments(preserve_sum, moments, moment_transforms, interpolation)
    W, offsets, lev, sig, err = _build(targets, _FitSettings(terms, tol, levels, spacing, min_sigma, prune, constraint,
                                                             group=True, ridge=ridge))
    return Decomposition2d(W, offsets, lev, sig, err, targets, is_family=True)
