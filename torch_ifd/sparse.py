r"""Sparse least squares in pure torch: SpaRSA and debiasing.

Solves the (group) lasso

.. math::
    \min_x \; \tfrac12 \|A x - y\|_2^2 + \lambda \sum_j c_j \, \|x_{:, j}\|_2

where ``x`` is ``(n,)`` (then ``\|x_{:,j}\| = |x_j|``, the plain lasso) or ``(P, n)``: with
``group=True`` the ``P`` entries of column ``j`` form one group (joint sparsity: all members share one
support), with ``group=False`` the ``P`` rows are ``P`` independent lasso problems solved together.
``A`` is given as a pair of callables (``A`` and its adjoint), so matrix-free operators (FFT,
separable products) work; everything runs on the device and dtype of ``y``.

The solver is SpaRSA (Wright, Nowak & Figueiredo 2009): each step minimises a separable quadratic
model ``<grad, d> + alpha/2 ||d||^2 + penalty`` (a (group) soft threshold), ``alpha`` is the
Barzilai–Borwein curvature ``||A s||^2 / ||s||^2`` safeguarded by a non-monotone acceptance test
(objective below the max of the last ``M`` values minus ``sigma alpha/2 ||s||^2``), with continuation
on ``lambda`` (warm-started solves for a geometric sequence down to the target). It stops on the
relative **duality gap**: ``(P(x) - D(nu)) <= tol * P(x)`` with the dual point
``nu = s (y - A x)`` scaled to be dual feasible, a certificate that ``x`` is within ``tol`` of the
optimum in objective.

References
----------
S. J. Wright, R. D. Nowak, M. A. T. Figueiredo, "Sparse Reconstruction by Separable Approximation",
IEEE Trans. Signal Processing 57(7):2479–2493, 2009.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch

__all__ = [
    "soft_threshold",
    "group_soft_threshold",
    "operator_norm_squared",
    "SparsaResult",
    "sparsa",
    "debias",
    "debias_normal",
]

Operator = Callable[[torch.Tensor], torch.Tensor]


def soft_threshold(x: torch.Tensor, threshold) -> torch.Tensor:
    """Elementwise ``sign(x) * max(|x| - threshold, 0)`` (the prox of ``threshold * |.|``)."""
    return torch.sign(x) * torch.clamp(x.abs() - threshold, min=0.0)


def group_soft_threshold(x: torch.Tensor, threshold) -> torch.Tensor:
    """Prox of ``threshold * ||x[:, j]||_2`` summed over columns: shrink each column's L2 norm.

    ``x`` is ``(P, n)``; ``threshold`` a scalar or ``(n,)``.
    """
    norm = x.norm(dim=0, keepdim=True)
    scale = torch.clamp(1.0 - threshold / torch.clamp(norm, min=torch.finfo(x.dtype).tiny), min=0.0)
    return x * scale


def operator_norm_squared(A: Operator, AT: Operator, shape, dtype, device, iterations: int = 30, seed: int = 0):
    """Largest eigenvalue of ``A^T A`` by power iteration (a Lipschitz constant of the gradient)."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    v = torch.randn(shape, generator=gen, dtype=dtype).to(device)
    v = v / v.norm()
    value = torch.zeros((), dtype=dtype, device=device)
    for _ in range(iterations):
        w = AT(A(v))
        value = w.norm()
        if value == 0:
            return value
        v = w / value
    return value * 1.01


@dataclass
class SparsaResult:
    """Outcome of :func:`sparsa`.

    Attributes
    ----------
    x : Tensor
        Solution, same shape as ``x0`` / the adjoint's output.
    objective : float
        ``1/2 ||Ax - y||^2 + lam * penalty`` at ``x``.
    gap : float
        Relative duality gap ``(P - D) / P`` at ``x`` (a bound on the relative objective sub-optimality).
    iterations : int
        Total SpaRSA iterations over all continuation stages.
    converged : bool
        Whether the final stage met ``tol``.
    """

    x: torch.Tensor
    objective: float
    gap: float
    iterations: int
    converged: bool


def _penalty(x: torch.Tensor, weights: torch.Tensor, group: bool) -> torch.Tensor:
    if group:
        return (weights * x.norm(dim=0)).sum()
    return (weights * x.abs()).sum()


def _dual_norm(g: torch.Tensor, weights: torch.Tensor, group: bool) -> torch.Tensor:
    mags = g.norm(dim=0) if group else g.abs()
    return (mags / weights).max()


def _prox(x: torch.Tensor, threshold: torch.Tensor, group: bool) -> torch.Tensor:
    return group_soft_threshold(x, threshold) if group else soft_threshold(x, threshold)


def _solve_stage(A, AT, y, lam, x, *, weights, group, tol, max_iter, alpha_max, memory=5, sigma=1e-5):
    """One SpaRSA run at fixed ``lam`` from the warm start ``x``; returns (x, Ax, its, gap, objective)."""
    Ax = A(x)
    r = Ax - y
    grad = AT(r)
    obj = 0.5 * (r * r).sum() + lam * _penalty(x, weights, group)
    history = [obj]
    alpha = alpha_max
    # BB curvatures below this are unlikely to be accepted and each rejection costs one product
    alpha_min = alpha_max * 1e-6
    gap = float("inf")
    for it in range(1, max_iter + 1):
        # non-monotone line search on alpha (SpaRSA's acceptance test)
        reference = max(history[-memory:])
        while True:
            x_new = _prox(x - grad / alpha, lam * weights / alpha, group)
            step = x_new - x
            Ax_new = A(x_new)
            r_new = Ax_new - y
            obj_new = 0.5 * (r_new * r_new).sum() + lam * _penalty(x_new, weights, group)
            if obj_new <= reference - 0.5 * sigma * alpha * (step * step).sum() or alpha >= alpha_max * 1.5:
                break
            alpha = alpha * 4.0
        grad_new = AT(r_new)
        # Barzilai-Borwein curvature for the next step: ||A s||^2 / ||s||^2
        ss = (step * step).sum()
        As = Ax_new - Ax
        alpha = float(torch.clamp((As * As).sum() / torch.clamp(ss, min=torch.finfo(ss.dtype).tiny), alpha_min, alpha_max)) if ss > 0 else alpha_min
        x, Ax, r, grad, obj = x_new, Ax_new, r_new, grad_new, obj_new
        history.append(obj)
        # duality gap with the scaled residual as dual point
        dn = _dual_norm(grad, weights, group)
        scale = min(1.0, float(lam / dn)) if dn > 0 else 1.0
        nu = -r * scale
        dual = -0.5 * (nu * nu).sum() + (nu * y).sum()
        gap = float((obj - dual) / torch.clamp(obj, min=torch.finfo(obj.dtype).tiny))
        if gap <= tol:
            return x, it, gap, float(obj), True
    return x, max_iter, gap, float(obj), False


def sparsa(
    A: Operator,
    AT: Operator,
    y: torch.Tensor,
    lam: float,
    *,
    x0: Optional[torch.Tensor] = None,
    penalty_weights: Optional[torch.Tensor] = None,
    group: bool = False,
    tol: float = 1e-6,
    max_iter: int = 2000,
    continuation: bool = True,
    continuation_factor: float = 0.3,
    lipschitz: Optional[float] = None,
) -> SparsaResult:
    r"""Solve the (group) lasso ``min 1/2 ||A x - y||^2 + lam * sum_j c_j ||x_{:,j}||`` with SpaRSA.

    Parameters
    ----------
    A, AT : callable
        The linear operator and its adjoint: ``A(x)`` has the shape of ``y``, ``AT(r)`` the shape of ``x``.
    y : Tensor
        Data, ``(m,)`` or ``(P, m)`` (any shape ``A`` produces).
    lam : float
        Regularisation weight (>= 0).
    x0 : Tensor, optional
        Warm start; zeros of the shape of ``AT(y)`` by default.
    penalty_weights : Tensor, optional
        Positive per-coefficient (per-column when ``group``) multipliers ``c_j`` of ``lam``; ones by default.
    group : bool
        ``x`` is ``(P, n)`` and each column ``x[:, j]`` is one group (L2,1 penalty, shared support).
    tol : float
        Stop when the relative duality gap is below ``tol``.
    max_iter : int
        Iteration cap per continuation stage.
    continuation : bool
        Solve for a decreasing geometric sequence of ``lam`` (factor ``continuation_factor``) from
        ``lam_max = ||A^T y||_dual`` down to ``lam``, warm-starting each stage (SpaRSA's continuation).
    lipschitz : float, optional
        ``||A^T A||``; estimated by power iteration when omitted. Bounds the BB curvature.

    Returns
    -------
    SparsaResult
    """
    if lam < 0:
        raise ValueError(f"lam must be >= 0, got {lam}")
    Aty = AT(y)
    x = torch.zeros_like(Aty) if x0 is None else x0.clone()
    n_cols = Aty.shape[-1]
    weights = (
        torch.ones(n_cols, dtype=y.dtype, device=y.device) if penalty_weights is None else penalty_weights.to(y)
    )
    if not group:
        weights = weights.expand_as(Aty)
    if lipschitz is None:
        lipschitz = float(operator_norm_squared(A, AT, Aty.shape, y.dtype, y.device))
    if lipschitz <= 0:
        return SparsaResult(x, 0.5 * float((y * y).sum()), 0.0, 0, True)
    lam_max = float(_dual_norm(Aty, weights, group))
    stages = []
    if continuation and x0 is None:
        value = lam_max * continuation_factor
        while value > lam:
            stages.append(value)
            value *= continuation_factor
    stages.append(lam)
    total = 0
    for i, stage_lam in enumerate(stages):
        last = i == len(stages) - 1
        x, its, gap, obj, ok = _solve_stage(A, AT, y, stage_lam, x, weights=weights, group=group,
                                            tol=tol if last else max(tol, 1e-3), max_iter=max_iter,
                                            alpha_max=lipschitz)
        total += its
    return SparsaResult(x, obj, gap, total, ok)


def debias(
    columns: torch.Tensor,
    y: torch.Tensor,
    sum_vector: Optional[torch.Tensor] = None,
    sum_target: Optional[torch.Tensor] = None,
    ridge: float = 1e-10,
) -> torch.Tensor:
    r"""Least squares on a fixed support, optionally under linear equality constraints.

    Solves ``min_w ||C w - y||^2 (+ rho ||w||^2, rho = ridge * tr(C^T C)/s)`` subject to
    ``A w = t`` (when given), i.e. the KKT system

    .. math:: \begin{pmatrix} C^T C + \rho I & A^T \\ A & 0 \end{pmatrix}
              \begin{pmatrix} w \\ \mu \end{pmatrix} = \begin{pmatrix} C^T y \\ t \end{pmatrix},

    solved by the null-space method (see :func:`debias_normal`), so the constraints hold to rounding
    even when some rows of ``A`` are (nearly) dependent. Removing the shrinkage bias of the L1 fit
    this way is SpaRSA's "debiasing" phase.

    Parameters
    ----------
    columns : Tensor
        ``(m, s)`` the selected dictionary columns.
    y : Tensor
        ``(m,)`` or ``(P, m)`` targets (``P`` right-hand sides on the same support).
    sum_vector : Tensor, optional
        Constraint matrix ``A``: ``(s,)`` for one constraint (e.g. the sum of each atom, so the fit
        keeps the target's sum) or ``(r, s)`` for ``r`` constraints (e.g. moments).
    sum_target : Tensor, optional
        Constraint values ``t``: for one constraint a scalar or ``(P,)``; for ``r > 1`` an ``(r,)``
        vector shared by all right-hand sides or ``(P, r)``.
    ridge : float
        Relative Tikhonov term that keeps nearly collinear supports well conditioned.

    Returns
    -------
    Tensor
        ``(s,)`` or ``(P, s)`` weights.
    """
    squeeze = y.dim() == 1
    Y = y[None] if squeeze else y
    w = debias_normal(columns.T @ columns, columns.T @ Y.T, sum_vector, sum_target, ridge)
    return w[0] if squeeze else w


def _constraints(sum_vector, sum_target, P: int, like: torch.Tensor):
    """``(r, s)`` matrix and ``(r, P)`` values from the forms :func:`debias` accepts."""
    A = sum_vector.to(like)
    A = A[None] if A.dim() == 1 else A
    r = A.shape[0]
    t = torch.as_tensor(sum_target, dtype=like.dtype, device=like.device)
    if r == 1:
        t = t.reshape(1, -1)
    elif t.dim() == 1:
        if t.numel() != r:
            raise ValueError(f"sum_target must be ({r},) or (P, {r}) for {r} constraints, got shape {tuple(t.shape)}")
        t = t[:, None]
    else:
        t = t.T
    return A, t.expand(r, P)


def debias_normal(
    gram: torch.Tensor,
    rhs: torch.Tensor,
    sum_vector: Optional[torch.Tensor] = None,
    sum_target: Optional[torch.Tensor] = None,
    ridge: float = 1e-10,
) -> torch.Tensor:
    r""":func:`debias` from the normal equations: ``gram = C^T C`` ``(s, s)``, ``rhs = C^T Y^T`` ``(s, P)``.

    Returns ``(P, s)`` weights. Lets callers that grow a support update ``gram`` incrementally.

    Notes
    -----
    Null-space method for ``min w^T G w - 2 w^T b`` s.t. ``A w = t`` (``G`` ridge-regularised):
    with the SVD of the row-normalised ``A = U S V^T`` of numerical rank ``q``,
    ``w_0 = V_q S_q^{-1} U_q^T t`` satisfies the constraints (in the least-squares sense if they
    are inconsistent) and ``N = V_{q:}`` spans ``ker A``; then ``w = w_0 + N z`` with
    ``(N^T G N) z = N^T (b - G w_0)``. It equals the KKT solution when ``A`` has full row rank and,
    unlike the KKT matrix, stays regular when rows repeat or vanish (e.g. the ``y`` moments of
    atoms that all lie on the ``x`` axis); vanishing rows are dropped.
    """
    s = gram.shape[0]
    gram = gram + ridge * (torch.diagonal(gram).mean() + torch.finfo(gram.dtype).tiny) * torch.eye(
        s, dtype=gram.dtype, device=gram.device
    )
    if sum_vector is None:
        return torch.linalg.solve(gram, rhs).T
    A, t = _constraints(sum_vector, sum_target, rhs.shape[1], gram)
    norms = A.norm(dim=1)
    # a (numerically) zero row cannot be influenced by w: drop it rather than divide by its norm
    keep = norms > 1e-12 * norms.max().clamp(min=torch.finfo(gram.dtype).tiny)
    A, t = A[keep] / norms[keep, None], t[keep] / norms[keep, None]
    U, S, Vh = torch.linalg.svd(A, full_matrices=True)
    q = int((S > S.max() * 1e-12).sum()) if S.numel() else 0
    w0 = Vh[:q].T @ ((U[:, :q].T @ t) / S[:q, None])
    N = Vh[q:].T  # (s, s - q)
    if N.shape[1] == 0:
        return w0.T
    z = torch.linalg.solve(N.T @ gram @ N, N.T @ (rhs - gram @ w0))
    return (w0 + N @ z).T
