"""Test helper: the leader subproblem on a face of the simplex (SPEC 19's shield), by methods that share
nothing with the package: multi-start SLSQP with the forbidden coordinates bounded to 0, and the strong
Stackelberg linear programs on the face (scipy's ``linprog``)."""
import numpy as np
from scipy.optimize import linprog, minimize

from slsqp_reference import gradient, objective


def face_slsqp_best(A, B, lam, allowed, starts=150, seed=0):
    """Best value of ``starts`` SLSQP solves of max u^T A y(u) over {u in the simplex : u_a = 0 where not
    ``allowed``} (bounds (0, 0) there), each from a uniform random point of the face (exact gradient)."""
    rng = np.random.default_rng(seed)
    allowed = np.asarray(allowed, dtype=bool)
    m = A.shape[0]
    bounds = [(0.0, 1.0) if ok else (0.0, 0.0) for ok in allowed]
    cons = ({"type": "eq", "fun": lambda u: u.sum() - 1.0, "jac": lambda u: np.ones_like(u)},)
    best = -np.inf
    for _ in range(starts):
        u0 = np.where(allowed, rng.exponential(1.0, m), 0.0)  # uniform on the face
        u0 /= u0.sum()
        res = minimize(lambda u: -objective(u, A, B, lam), u0, jac=lambda u: -gradient(u, A, B, lam),
                       method="SLSQP", bounds=bounds, constraints=cons, options={"maxiter": 200, "ftol": 1e-10})
        u = np.where(allowed, np.clip(res.x, 0, None), 0.0)
        best = max(best, objective(u / u.sum(), A, B, lam))
    return best


def face_lp_value(A, B, allowed):
    """The strong Stackelberg value on the face: max over driver actions j of max u^T A e_j subject to j a best
    response at u, u on the face (Conitzer and Sandholm's programs with u_a = 0 where not ``allowed``)."""
    allowed = np.asarray(allowed, dtype=bool)
    mL, mF = A.shape
    best = -np.inf
    for j in range(mF):
        others = [k for k in range(mF) if k != j]
        res = linprog(-A[:, j], A_ub=(B[:, others] - B[:, [j]]).T, b_ub=np.zeros(len(others)),
                      A_eq=np.ones((1, mL)), b_eq=[1.0],
                      bounds=[(0, None) if ok else (0, 0) for ok in allowed], method="highs")
        if res.status == 0:
            best = max(best, float(-res.fun))
    return best
