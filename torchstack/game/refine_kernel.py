"""The leader solver's refinement compiled: one loop per candidate in machine code (issue 30).

:func:`torchstack.game.solver.refine_candidates` runs about 110 batched tensor operations per
iteration, and on a DP stage's few hundred 6x6 candidates eager dispatch, not arithmetic, sets its
time (docs/performance.md). Here each candidate runs the same monotone search -- the same trial
points (projected gradient steps, steps within the face, shifted Newton steps within the face),
the same acceptance rule -- as scalar loops compiled by Numba, candidates in parallel, in float64
(float32 inputs too). Sums run in another order (and Gaussian elimination stands for LAPACK's
solve), so answers differ from the tensor path's by rounding, and where a shifted Newton system is
near-singular a candidate can climb elsewhere; the solver's bars (SPEC 18) are what it is held to
(docs/solver.md, "The compiled refinement"). Optional: ``pip install -e .[fast]`` and ``[solver] kernel = "numba"``.
The compiled code is cached on disk beside this file (or in Numba's user-wide cache directory).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .repeats import drop_repeats
from .solver import FACE_ZERO  # coordinates at or below it are on the face's boundary, as in the tensor path

try:  # an optional extra: the tensor path needs nothing of it
    import numba
except ImportError:  # pragma: no cover - exercised where numba is not installed
    numba = None


def available() -> bool:
    """Whether Numba is installed (``[solver] kernel = "numba"`` needs it)."""
    return numba is not None


def _jit(**kw):
    return numba.njit(cache=True, error_model="numpy", **kw) if numba is not None else (lambda f: f)


@_jit()
def _objective(A, B, u, lam, z, y):
    """u^T A y(u), y(u) = softmax(lam B^T u), for one instance ``A, B [mL, mF]``; ``y`` is filled."""
    mL, mF = A.shape
    zmax = -np.inf
    for b in range(mF):
        s = 0.0
        for a in range(mL):
            s += B[a, b] * u[a]
        z[b] = lam * s
        if z[b] > zmax:
            zmax = z[b]
    tot = 0.0
    for b in range(mF):
        y[b] = math.exp(z[b] - zmax)
        tot += y[b]
    f = 0.0
    for b in range(mF):
        y[b] /= tot
        w = 0.0
        for a in range(mL):
            w += A[a, b] * u[a]
        f += w * y[b]
    return f


@_jit()
def _project(v, out, s, face):
    """Euclidean projection of ``v [n]`` onto the simplex into ``out``, coordinates <= FACE_ZERO set to 0
    (as :func:`torchstack.game.faces.project_simplex` then the refinement's clean-up); onto the face of
    the coordinates where ``face`` is True (the others enter as -inf and leave 0, SPEC 19's shield)."""
    n = v.shape[0]
    for i in range(n):  # insertion sort, descending
        x = v[i] if face[i] else -np.inf
        j = i
        while j > 0 and s[j - 1] < x:
            s[j] = s[j - 1]
            j -= 1
        s[j] = x
    cum = 0.0
    theta = -np.inf
    for j in range(n):
        cum += s[j]
        r = (cum - 1.0) / (j + 1)
        if s[j] > r and r > theta:
            theta = r
    for i in range(n):
        x = v[i] - theta if face[i] else 0.0
        out[i] = x if x > FACE_ZERO else 0.0


@_jit()
def _product(X, Y, out, transposed):
    """``out = X @ Y`` (``transposed``: ``X @ Y^T``), sums in the order of the shared index."""
    for a in range(out.shape[0]):
        for c in range(out.shape[1]):
            acc = 0.0
            for b in range(X.shape[1]):
                acc += X[a, b] * (Y[c, b] if transposed else Y[b, c])
            out[a, c] = acc


@_jit()
def _solve_linear(K, rhs, x):
    """Solve ``K x = rhs`` (``K [n, n]`` overwritten) by Gaussian elimination with partial pivoting;
    False where a pivot is exactly 0 (singular, as LAPACK's info != 0)."""
    n = K.shape[0]
    for c in range(n):
        p = c
        big = abs(K[c, c])
        for r in range(c + 1, n):
            if abs(K[r, c]) > big:
                big = abs(K[r, c])
                p = r
        if big == 0.0:
            return False
        if p != c:
            for j in range(n):
                K[c, j], K[p, j] = K[p, j], K[c, j]
            rhs[c], rhs[p] = rhs[p], rhs[c]
        for r in range(c + 1, n):
            m = K[r, c] / K[c, c]
            if m != 0.0:
                for j in range(c, n):
                    K[r, j] -= m * K[c, j]
                rhs[r] -= m * rhs[c]
    for c in range(n - 1, -1, -1):
        s = rhs[c]
        for j in range(c + 1, n):
            s -= K[c, j] * x[j]
        x[c] = s / K[c, c]
    return True


@_jit()
def _try(A, B, v, lam, t, p, s, z, y, best, best_f, face):
    """Project trial ``v`` onto the simplex (into ``p``); keep it in ``best`` if it beats ``best_f``.
    ``t`` holds the previous trial of this iteration (NaN before the first): a trial equal to it (about
    30 % of them: from a vertex or an edge, nearby steps project to the same point) has its value,
    already compared, and is not evaluated again."""
    _project(v, p, s, face)
    same = True
    for i in range(v.shape[0]):
        if p[i] != t[i]:
            same = False
        t[i] = p[i]
    if same:
        return best_f
    f = _objective(A, B, t, lam, z, y)
    if f > best_f:  # strictly: the first of equal trials, as the tensor path's argmax
        best[:] = t
        return f
    return best_f


@_jit()
def _refine_one(A, B, u, fu, face, lam, steps, fractions, shifts, factors, tol, iterations, work, H, K, mats):
    """The monotone search of one candidate ``u [mL]`` (value ``fu``) on the face of ``face [mL]`` (bool) in place;
    returns its value.
    ``work [18, max(mL, mF) + 1]``, ``H [mL, mL]``, ``K [mL + 1, mL + 1]`` and ``mats [5, m, m]``
    (m = max(mL, mF)) are scratch space."""
    mL, mF = A.shape
    D, M, AD, BM, ADB = mats[0, :mF, :mF], mats[1, :mF, :mF], mats[2, :mL, :mF], mats[3, :mL, :mF], mats[4, :mL, :mL]
    z, y, r, w = work[0, :mF], work[1, :mF], work[2, :mF], work[3, :mF]
    Ay, By, grad, gface, free = work[4, :mL], work[5, :mL], work[7, :mL], work[8, :mL], work[9, :mL]
    rhs, sol = work[10, :mL + 1], work[11, :mL + 1]
    d, v, t, s, best, p = work[12, :mL], work[13, :mL], work[14, :mL], work[15, :mL], work[16, :mL], work[17, :mL]
    for _ in range(iterations):
        # f, its gradient and Hessian at u (as leader_derivatives)
        f = _objective(A, B, u, lam, z, y)
        for b in range(mF):
            acc = 0.0
            for a in range(mL):
                acc += A[a, b] * u[a]
            w[b] = acc
            r[b] = y[b] * (acc - f)
        for a in range(mL):
            ay, by, br = 0.0, 0.0, 0.0
            for b in range(mF):
                ay += A[a, b] * y[b]
                by += B[a, b] * y[b]
                br += B[a, b] * r[b]
            Ay[a], By[a] = ay, by
            grad[a] = ay + lam * br
        # Hess = lam (A D B^T + B D A^T) + lam^2 B M B^T, in the tensor path's order: D = diag(y) - y y^T
        # and M = diag(r) - r y^T - y r^T first (exactly 0 where y is one-hot), then (A D) B^T and (B M) B^T
        for b in range(mF):
            for e in range(mF):
                D[b, e] = (y[b] if b == e else 0.0) - y[b] * y[e]
                M[b, e] = (r[b] if b == e else 0.0) - r[b] * y[e] - y[b] * r[e]
        _product(A, D, AD, False)
        _product(B, M, BM, False)
        _product(AD, B, H, True)  # A D B^T
        _product(BM, B, ADB, True)  # B M B^T
        lam2 = lam * lam
        for a in range(mL):
            for c in range(a, mL):
                h_ac = lam * H[a, c] + lam * H[c, a] + lam2 * ADB[a, c]
                h_ca = lam * H[c, a] + lam * H[a, c] + lam2 * ADB[c, a]
                H[a, c], H[c, a] = h_ac, h_ca
        nfree, gsum = 0.0, 0.0
        for a in range(mL):
            free[a] = 1.0 if u[a] > FACE_ZERO else 0.0
            nfree += free[a]
            gsum += grad[a] * free[a]
        t_max = np.inf
        for a in range(mL):
            gface[a] = (grad[a] - gsum / nfree) * free[a]
            if gface[a] < 0:
                reach = u[a] / max(-gface[a], 1e-300)
                if reach < t_max:
                    t_max = reach
        if not np.isfinite(t_max):
            t_max = 0.0
        best_f = -np.inf
        t[:] = np.nan  # no previous trial
        for st in steps:  # projected gradient steps
            for a in range(mL):
                v[a] = u[a] + grad[a] * st
            best_f = _try(A, B, v, lam, t, p, s, z, y, best, best_f, face)
        for fr in fractions:  # along the gradient within the face
            for a in range(mL):
                v[a] = u[a] + gface[a] * (t_max * fr)
            best_f = _try(A, B, v, lam, t, p, s, z, y, best, best_f, face)
        hmax = 0.0  # mu = shift * max|H| on the face
        if shifts.shape[0]:
            for a in range(mL):
                for c in range(mL):
                    hmax = max(hmax, abs(H[a, c] * free[a] * free[c]))
        hmax = max(hmax, 1e-12)
        for sh in shifts:  # Newton within the face, the Hessian shifted by -mu I
            mu = hmax * sh
            for a in range(mL):
                for c in range(mL):
                    K[a, c] = H[a, c] * free[a] * free[c]
                K[a, a] += (1.0 - free[a]) - mu * free[a]
                K[a, mL] = free[a]
                K[mL, a] = free[a]
                rhs[a] = -grad[a] * free[a]
            K[mL, mL] = 0.0
            rhs[mL] = 0.0
            ok = _solve_linear(K, rhs, sol)
            dmax = 0.0
            for a in range(mL):
                d[a] = sol[a] * free[a] if ok else 0.0
                if not np.isfinite(d[a]):
                    ok = False
                dmax = max(dmax, abs(d[a]))
            scale = max(dmax, 1.0)
            for fa in factors:
                for a in range(mL):
                    v[a] = u[a] + (d[a] / scale if ok else 0.0) * fa
                best_f = _try(A, B, v, lam, t, p, s, z, y, best, best_f, face)
        if best_f > fu + tol * max(abs(fu), 1.0):
            u[:] = best
            fu = best_f
        else:
            break
    return fu


@_jit(parallel=True)
def _refine_rows(A, B, U, F, OK, lam, steps, fractions, shifts, factors, tol, iterations, chunks):
    """:func:`_refine_one` for every row, in ``chunks`` contiguous blocks run in parallel (each with its
    own scratch space, allocated once: allocations inside the parallel loop serialize it)."""
    N, mL, mF = A.shape
    size = (N + chunks - 1) // chunks
    for c in numba.prange(chunks):
        work = np.empty((18, max(mL, mF) + 1))
        H = np.empty((mL, mL))
        K = np.empty((mL + 1, mL + 1))
        mats = np.empty((5, max(mL, mF), max(mL, mF)))
        for i in range(c * size, min(N, (c + 1) * size)):
            F[i] = _refine_one(A[i], B[i], U[i], F[i], OK[i], lam, steps, fractions, shifts, factors, tol,
                               iterations, work, H, K, mats)


def refine_compiled(A: torch.Tensor, B: torch.Tensor, u: torch.Tensor, fu: torch.Tensor, lam: float, options,
                    groups: torch.Tensor | None = None, allowed: torch.Tensor | None = None):
    """:func:`torchstack.game.solver.refine_candidates` by the compiled loop: ``A, B [N, mL, mF]``,
    starts ``u [N, mL]`` with values ``fu [N]``, ``groups [N]`` (optional) the rows of one instance
    -> the refined ``(u [N, mL], fu [N])`` (new tensors, in the inputs' dtype and device).

    As the tensor path, a row whose first step lands exactly where an earlier row of its group's
    first step landed stops there and takes that row's result. ``allowed [N, mL]`` bool (optional): each
    row on the face of its allowed actions. Rows run on
    ``torch.get_num_threads()`` threads; each row's arithmetic is its own, so the result does not
    depend on how many."""
    if numba is None:
        raise RuntimeError("solver.kernel = 'numba' needs Numba: pip install -e .[fast]")

    def host(x):
        return np.ascontiguousarray(x.detach().to("cpu", torch.float64).numpy())

    N = u.shape[0]
    A_, B_, U, F = host(A), host(B), host(u).copy(), host(fu).copy()
    OK = np.ones(U.shape, dtype=np.bool_) if allowed is None else np.ascontiguousarray(allowed.cpu().numpy(), np.bool_)
    if N:
        consts = [np.asarray(c, dtype=np.float64) for c in
                  (options.steps, options.face_fractions, options.newton_shifts, options.newton_factors)]
        threads = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
        numba.set_num_threads(threads)

        def run(rows, iterations):
            a, b, uu, ff = A_[rows], B_[rows], U[rows], F[rows]
            _refine_rows(a, b, uu, ff, OK[rows], float(lam), *consts, float(options.tolerance), iterations,
                         min(len(rows), 4 * threads))
            U[rows], F[rows] = uu, ff

        if groups is None or options.iterations < 2:
            run(np.arange(N), int(options.iterations))
        else:  # one step for all, then the rows that gained and are not repeats
            before = F.copy()
            run(np.arange(N), 1)
            alias = torch.arange(N)
            active = torch.from_numpy(F > before).nonzero().squeeze(-1)
            if active.numel():
                active = drop_repeats(active, groups.cpu(), torch.from_numpy(U), alias)
                run(active.numpy(), int(options.iterations) - 1)
            U, F = U[alias.numpy()], F[alias.numpy()]
    return torch.from_numpy(U).to(u.device, u.dtype), torch.from_numpy(F).to(fu.device, fu.dtype)
