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


def mixture_objective(u, A, B, lam, s, keep=0):
    """SPEC 17: u^T A (s y(u) + (1 - s) e_keep), her answer when she decides with probability s."""
    z = lam * (B.T @ u)
    y = np.exp(z - z.max())
    y = s * y / y.sum()
    y[keep] += 1.0 - s
    return float(u @ A @ y)


def mixture_slsqp_best(A, B, lam, s, starts=150, seed=0, keep=0):
    """Best value of ``starts`` random-start SLSQP solves of the mixture objective over the simplex
    (:func:`mixture_objective`, gradient by SLSQP's own differencing: nothing shared with the package)."""
    rng = np.random.default_rng(seed)
    m = A.shape[0]
    cons = ({"type": "eq", "fun": lambda u: u.sum() - 1.0, "jac": lambda u: np.ones_like(u)},)
    best = -np.inf
    for _ in range(starts):
        u0 = rng.uniform(0, 1, m)
        u0 /= u0.sum()
        res = minimize(lambda u: -mixture_objective(u, A, B, lam, s, keep), u0, method="SLSQP", bounds=[(0, 1)] * m,
                       constraints=cons, options={"maxiter": 200, "ftol": 1e-10})
        u = np.clip(res.x, 0, None)
        best = max(best, mixture_objective(u / u.sum(), A, B, lam, s, keep))
    return best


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


def strong_stackelberg(A, B):
    """The strong Stackelberg value of the bimatrix game (A, B) by the multiple LPs of Conitzer and
    Sandholm (2006): for each driver action j, max_u u^T A e_j over the simplex subject to j being a
    best response, u^T B e_j >= u^T B e_k for every k (one ``linprog`` per j).

    Returns ``(value, optima)``: the best of the feasible LPs, and ``[(value_j, u_j)]`` of each
    feasible one (the candidates of :func:`polish_from_optima`).
    """
    from scipy.optimize import linprog
    mL, mF = A.shape
    optima = []
    for j in range(mF):
        others = [k for k in range(mF) if k != j]
        A_ub = (B[:, others] - B[:, [j]]).T  # u^T (B e_k - B e_j) <= 0
        res = linprog(-A[:, j], A_ub=A_ub, b_ub=np.zeros(len(others)), A_eq=np.ones((1, mL)), b_eq=[1.0],
                      bounds=[(0, None)] * mL, method="highs")
        if res.status == 0:
            optima.append((float(-res.fun), np.clip(res.x, 0, None) / np.clip(res.x, 0, None).sum()))
    return max(v for v, _ in optima), optima


def polish_from_optima(A, B, lam, points, nudge=1e-3):
    """Best value of SLSQP solves of max u^T A y(u) started from each of ``points`` (strategies, e.g.
    the LP optima of :func:`strong_stackelberg`), each moved ``nudge`` toward the simplex's centre."""
    m = A.shape[0]
    cons = ({"type": "eq", "fun": lambda u: u.sum() - 1.0, "jac": lambda u: np.ones_like(u)},)
    best = -np.inf
    for p in points:
        u0 = (1 - nudge) * np.asarray(p, dtype=float) + nudge / m
        best = max(best, objective(u0, A, B, lam))
        res = minimize(lambda u: -objective(u, A, B, lam), u0, jac=lambda u: -gradient(u, A, B, lam),
                       method="SLSQP", bounds=[(0, 1)] * m, constraints=cons, options={"maxiter": 200, "ftol": 1e-12})
        u = np.clip(res.x, 0, None)
        best = max(best, objective(u / u.sum(), A, B, lam))
    return best
