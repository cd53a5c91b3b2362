"""The strong Stackelberg strategies of a bimatrix game by linear programming (Conitzer and Sandholm 2006).

At large lambda the leader subproblem's maximum can sit in a basin next to one of them, thinner
than the grid spacing, so :func:`torchstack.game.solver.solve_leader` refines them too (docs/solver.md).
"""
from __future__ import annotations

import math

import torch


def stackelberg_lp_optima(A: torch.Tensor, B: torch.Tensor, iterations: int = 20, allowed: torch.Tensor | None = None):
    """The strong Stackelberg strategies of the bimatrix game (A, B), batched: for each driver
    action j the linear program of Conitzer and Sandholm, max u^T A e_j over the simplex subject
    to j being a best response (u^T (B e_k - B e_j) <= 0 for every k).

    ``A, B [n, mL, mF]`` -> ``(u [n, mF, mL], value [n, mF], feasible [n, mF])``. A dense-tableau
    simplex method, all ``n * mF`` programs at once in a fixed shape: slacks s_k for the k != j
    rows, an artificial variable for 1^T u = 1 (big M: u = 0, s = 0 is the first basis), Dantzig's
    entering rule and ``iterations`` pivots (20 reach the optimum on the 600 instances of the
    reference set at other lambdas; a program not finished gives a feasible vertex, a candidate
    still). ``feasible`` is False where j is a best response nowhere (or not reached). ``allowed [n, m]``
    bool (optional): the programs on the face u_a = 0 for the actions not allowed (SPEC 19's shield): their
    columns never enter the basis.
    """
    n, m, k = A.shape
    N, R, C = n * k, k, m + k + 1  # programs; rows: k - 1 best-response rows, the sum row; columns: u, s, a, rhs
    dev, dt = A.device, A.dtype
    j = torch.arange(k, device=dev).repeat(n)
    Bn = B.repeat_interleave(k, 0)  # [N, m, k]
    c = A.transpose(1, 2).reshape(N, m)  # the objective u^T A e_j of each program
    G = (Bn - Bn.gather(2, j.view(N, 1, 1).expand(N, m, 1))).transpose(1, 2)  # [N, k, m]: rows B e_k - B e_j
    G = G[torch.arange(k, device=dev) != j.unsqueeze(1)].view(N, k - 1, m)
    T = torch.zeros(N, R, C, dtype=dt, device=dev)
    T[:, :k - 1, :m] = G
    T[:, :k - 1, m:m + k - 1] = torch.eye(k - 1, dtype=dt, device=dev)
    T[:, k - 1, :m] = 1.0
    T[:, k - 1, m + k - 1:] = 1.0  # the artificial variable and the right-hand side 1
    big = 1e3 * (1.0 + c.abs().amax(-1, keepdim=True))  # [N, 1]
    cost = torch.cat([c, c.new_zeros(N, k - 1), -big, torch.zeros_like(big)], 1)  # [N, C] (k - 1 slacks, any m)
    z = -big * T[:, k - 1] - cost  # reduced costs (last entry: the objective)
    z[:, m + k - 1] = 0.0
    basis = torch.arange(m, m + k, device=dev).repeat(N, 1)
    rows = torch.arange(N, device=dev)
    blocked = None
    if allowed is not None:  # a forbidden action's column stays out of the basis (u_a = 0)
        blocked = torch.zeros(N, C - 1, dtype=torch.bool, device=dev)
        blocked[:, :m] = ~allowed.to(torch.bool).repeat_interleave(k, 0)
    for _ in range(iterations):
        zc = z[:, :-1] if blocked is None else torch.where(blocked, torch.full_like(z[:, :-1], math.inf), z[:, :-1])
        e = zc.argmin(-1)  # entering column: the most negative reduced cost
        col = T.gather(2, e.view(N, 1, 1).expand(N, R, 1)).squeeze(2)  # [N, R]
        pos = col > 1e-9
        ratio = torch.where(pos, T[:, :, -1] / col.clamp(min=1e-9), torch.full_like(col, math.inf))
        leave = ratio.argmin(-1)  # the first row of the minimum ratio
        go = (z[rows, e] < -1e-12 * big.squeeze(1)) & pos.any(-1)
        pivot = T[rows, leave] / torch.where(go, col[rows, leave], torch.ones_like(z[:, 0])).unsqueeze(-1)
        Tn = T - col.unsqueeze(-1) * pivot.unsqueeze(1)
        Tn[rows, leave] = pivot
        T = torch.where(go.view(N, 1, 1), Tn, T)
        z = torch.where(go.view(N, 1), z - z[rows, e].unsqueeze(-1) * pivot, z)
        basis = torch.where(go.view(N, 1) & (torch.arange(R, device=dev) == leave.unsqueeze(1)), e.unsqueeze(1), basis)
    rhs = T[:, :, -1]
    x = torch.zeros(N, C - 1, dtype=dt, device=dev).scatter(1, basis, rhs)
    u = x[:, :m].clamp(min=0.0)
    total = u.sum(-1, keepdim=True)
    u = u / total.clamp(min=1e-300)
    z_br = torch.bmm(u.unsqueeze(1), Bn).squeeze(1)  # [N, k]: is j a best response at u?
    feasible = (x[:, m + k - 1] < 1e-9) & (total.squeeze(-1) > 0.5) & (z_br[rows, j] >= z_br.amax(-1) - 1e-7)
    return u.view(n, k, m), (u * c).sum(-1).view(n, k), feasible.view(n, k)
