"""Test helper: the paper's own method for the leader subproblem, multi-start SLSQP on the simplex."""
import numpy as np
from scipy.optimize import minimize


def objective(u, A, B, lam):
    z = lam * (B.T @ u)
    z = z - z.max()
    y = np.exp(z) / np.exp(z).sum()
    return float(u @ A @ y)


def gradient(u, A, B, lam):
    """d/du of u^T A y(u): A y + lam B (y * (A^T u - f))."""
    z = lam * (B.T @ u)
    y = np.exp(z - z.max())
    y /= y.sum()
    w = A.T @ u
    return A @ y + lam * (B @ (y * (w - u @ A @ y)))


def slsqp_best(A, B, lam, starts=150, seed=0, exact_gradient=False):
    """Best value of `starts` random-start SLSQP solves of max u^T A y(u) over the simplex
    (with ``exact_gradient``, SLSQP is given the gradient instead of differencing: same optima, faster)."""
    rng = np.random.default_rng(seed)
    m = A.shape[0]
    cons = ({"type": "eq", "fun": lambda u: u.sum() - 1.0, "jac": lambda u: np.ones_like(u)},)
    jac = (lambda u: -gradient(u, A, B, lam)) if exact_gradient else None
    best = -np.inf
    for _ in range(starts):
        u0 = rng.uniform(0, 1, m)
        u0 /= u0.sum()
        res = minimize(lambda u: -objective(u, A, B, lam), u0, jac=jac, method="SLSQP", bounds=[(0, 1)] * m,
                       constraints=cons, options={"maxiter": 200, "ftol": 1e-10})
        u = np.clip(res.x, 0, None)
        u = u / u.sum()
        best = max(best, objective(u, A, B, lam))
    return best
