"""SpaRSA and debiasing against scikit-learn and closed forms."""
import numpy as np
import pytest
import scipy.linalg
import torch
from sklearn.linear_model import Lasso, MultiTaskLasso

from torch_ifd.sparse import debias, group_soft_threshold, operator_norm_squared, soft_threshold, sparsa


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def _problem(m=40, n=60, seed=0, P=None):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((m, n))
    x_true = np.zeros(n if P is None else (P, n))
    idx = rng.choice(n, 6, replace=False)
    if P is None:
        x_true[idx] = rng.standard_normal(6) * 3
        y = A @ x_true + 0.05 * rng.standard_normal(m)
    else:
        x_true[:, idx] = rng.standard_normal((P, 6)) * 3
        y = x_true @ A.T + 0.05 * rng.standard_normal((P, m))
    At = torch.from_numpy(A)
    return A, At, torch.from_numpy(y)


def _ops(At):
    return (lambda x: x @ At.T), (lambda r: r @ At)


def test_soft_thresholds_closed_form():
    x = torch.tensor([-3.0, -0.5, 0.0, 0.2, 2.0], dtype=torch.float64)
    torch.testing.assert_close(soft_threshold(x, 1.0), torch.tensor([-2.0, 0.0, 0.0, 0.0, 1.0], dtype=torch.float64))
    X = torch.tensor([[3.0, 0.1], [4.0, 0.0]], dtype=torch.float64)  # column norms 5 and 0.1
    out = group_soft_threshold(X, 1.0)
    torch.testing.assert_close(out[:, 0], X[:, 0] * 0.8)
    assert torch.all(out[:, 1] == 0)


def test_operator_norm_squared():
    _, At, _ = _problem()
    A, AT = _ops(At)
    est = operator_norm_squared(A, AT, (At.shape[1],), torch.float64, "cpu", iterations=200)
    ref = torch.linalg.matrix_norm(At, ord=2) ** 2
    assert ref <= est <= ref * 1.02


@pytest.mark.parametrize("lam_frac", [0.5, 0.1, 0.01])
def test_sparsa_matches_sklearn_lasso(lam_frac):
    A_np, At, y = _problem()
    A, AT = _ops(At)
    lam_max = float((At.T @ y).abs().max())
    lam = lam_frac * lam_max
    res = sparsa(A, AT, y, lam, tol=1e-10, max_iter=20000)
    assert res.converged and res.gap <= 1e-10
    # sklearn minimises 1/(2 m) ||y - A x||^2 + alpha ||x||_1: the same problem with alpha = lam / m
    m = A_np.shape[0]
    sk = Lasso(alpha=lam / m, fit_intercept=False, tol=1e-14, max_iter=200000).fit(A_np, y.numpy())
    np.testing.assert_allclose(res.x.numpy(), sk.coef_, atol=1e-6 * max(1.0, np.abs(sk.coef_).max()))
    obj_sk = 0.5 * np.sum((A_np @ sk.coef_ - y.numpy()) ** 2) + lam * np.abs(sk.coef_).sum()
    assert abs(res.objective - obj_sk) <= 1e-9 * obj_sk
    # the support is the same
    assert set(np.nonzero(res.x.numpy())[0]) == set(np.nonzero(np.abs(sk.coef_) > 1e-12)[0])


def test_sparsa_penalty_weights_equal_rescaled_lasso():
    A_np, At, y = _problem(seed=3)
    A, AT = _ops(At)
    c = torch.linspace(0.5, 2.0, At.shape[1], dtype=torch.float64)
    lam = 0.05 * float((At.T @ y).abs().max())
    res = sparsa(A, AT, y, lam, penalty_weights=c, tol=1e-11, max_iter=20000)
    # weighted lasso on A == plain lasso on A / c in the variable c * x
    m = A_np.shape[0]
    sk = Lasso(alpha=lam / m, fit_intercept=False, tol=1e-14, max_iter=200000).fit(A_np / c.numpy(), y.numpy())
    np.testing.assert_allclose(res.x.numpy() * c.numpy(), sk.coef_, atol=1e-6 * np.abs(sk.coef_).max())


def test_sparsa_group_matches_sklearn_multitask_lasso():
    A_np, At, Y = _problem(P=3, seed=1)
    A, AT = _ops(At)
    lam = 0.1 * float((Y @ At).norm(dim=0).max())
    res = sparsa(A, AT, Y, lam, group=True, tol=1e-11, max_iter=20000)
    m = A_np.shape[0]
    # MultiTaskLasso: 1/(2 m) ||Y - X W||_F^2 + alpha sum_j ||W[:, j]||_2, coef_ is (tasks, features)
    sk = MultiTaskLasso(alpha=lam / m, fit_intercept=False, tol=1e-14, max_iter=200000).fit(A_np, Y.numpy().T)
    np.testing.assert_allclose(res.x.numpy(), sk.coef_, atol=1e-6 * np.abs(sk.coef_).max())
    # joint sparsity: a column is zero for all members or for none
    nz = (res.x != 0)
    assert torch.all(nz.all(dim=0) | (~nz).all(dim=0))


def test_sparsa_independent_rows_and_zero_lambda_limits():
    A_np, At, Y = _problem(P=2, seed=2)
    A, AT = _ops(At)
    lam = 0.2 * float((Y @ At).abs().max())
    both = sparsa(A, AT, Y, lam, tol=1e-11, max_iter=20000).x
    for p in range(2):
        one = sparsa(A, AT, Y[p], lam, tol=1e-11, max_iter=20000).x
        torch.testing.assert_close(both[p], one, atol=1e-7, rtol=0)
    # lam above lam_max gives exactly zero
    zero = sparsa(A, AT, Y[0], 1.01 * float((Y[0] @ At).abs().max()))
    assert torch.all(zero.x == 0)
    with pytest.raises(ValueError, match="lam"):
        sparsa(A, AT, Y[0], -1.0)


def test_debias_unconstrained_is_least_squares():
    rng = np.random.default_rng(4)
    C = rng.standard_normal((50, 7))
    y = rng.standard_normal(50)
    w = debias(torch.from_numpy(C), torch.from_numpy(y), ridge=0.0)
    ref = np.linalg.lstsq(C, y, rcond=None)[0]
    np.testing.assert_allclose(w.numpy(), ref, rtol=1e-10, atol=1e-12)


def test_debias_with_sum_constraint_matches_null_space_solution():
    rng = np.random.default_rng(5)
    C = rng.standard_normal((50, 7))
    Y = rng.standard_normal((2, 50))
    c = rng.uniform(0.5, 1.5, 7)
    t = np.array([1.0, -0.3])
    W = debias(torch.from_numpy(C), torch.from_numpy(Y), torch.from_numpy(c), torch.from_numpy(t), ridge=0.0)
    # independent oracle: w = w0 + N z with c.w0 = t and N a null-space basis of c^T
    N = scipy.linalg.null_space(c[None, :])
    for p in range(2):
        w0 = c * t[p] / (c @ c)
        z = np.linalg.lstsq(C @ N, Y[p] - C @ w0, rcond=None)[0]
        np.testing.assert_allclose(W[p].numpy(), w0 + N @ z, rtol=1e-9, atol=1e-11)
        assert abs(float(W[p] @ torch.from_numpy(c)) - t[p]) < 1e-12


def test_debias_with_several_constraints_dependent_and_zero_rows():
    # oracle: scipy's null space of the independent rows, least squares inside it
    rng = np.random.default_rng(6)
    C = rng.standard_normal((60, 9))
    Y = rng.standard_normal((3, 60))
    A = rng.standard_normal((2, 9))
    A = np.vstack([A, A[0] + 2 * A[1], np.zeros(9)])  # a dependent row and a zero row
    T = rng.standard_normal((3, 2))
    T = np.hstack([T, T[:, :1] + 2 * T[:, 1:2], np.zeros((3, 1))])  # consistent values
    W = debias(torch.from_numpy(C), torch.from_numpy(Y), torch.from_numpy(A), torch.from_numpy(T), ridge=0.0)
    N = scipy.linalg.null_space(A[:2])
    for p in range(3):
        w0 = np.linalg.lstsq(A[:2], T[p, :2], rcond=None)[0]
        z = np.linalg.lstsq(C @ N, Y[p] - C @ w0, rcond=None)[0]
        np.testing.assert_allclose(W[p].numpy(), w0 + N @ z, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(A @ W[p].numpy(), T[p], atol=1e-12)
    # values shared by all right-hand sides: an (r,) vector
    W1 = debias(torch.from_numpy(C), torch.from_numpy(Y), torch.from_numpy(A), torch.from_numpy(T[0]), ridge=0.0)
    np.testing.assert_allclose(A @ W1.numpy().T, np.repeat(T[0][:, None], 3, axis=1), atol=1e-12)
    with pytest.raises(ValueError, match="sum_target"):
        debias(torch.from_numpy(C), torch.from_numpy(Y), torch.from_numpy(A), torch.zeros(3, dtype=torch.float64))
