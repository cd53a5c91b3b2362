"""Guarded warm starts of the leader solve across a sequence of DPs (issue 30, docs/solver.md).

From one meta iteration to the next a stage's composite utilities move a little, and so do the
leader subproblem's maxima. :func:`solve_leader_warm` refines two starts per instance, the previous
answer and the best grid point, instead of the cold solve's dozen (:func:`~torchstack.game.solver.solve_leader`),
and keeps the grid screen as a guard: an instance whose best grid value beats its refined previous
answer (its basin is no longer the best one the grid sees) is solved cold. Its answers are not the
cold solve's to the bit, so results move (SPEC 18); ``[solver] warm_every`` turns it on.

* :func:`solve_leader_warm` -- the pure function: composites and previous answers in, answers out.
* :class:`WarmStarts` -- the shell a training loop keeps: each solved stage's answers, and a cold DP
  every ``every`` DPs (so that an answer is never carried for long); its state goes into checkpoints.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .faces import face_rows, floor_off_face, on_face
from .grid import grid_screen
from .solver import (
    LeaderSolverOptions,
    in_chunks,
    objective_columns,
    project_simplex,
    refine_candidates,
    solve_leader,
    without_autograd,
)


def solve_leader_warm(A: torch.Tensor, B: torch.Tensor, lam: float, warm: torch.Tensor,
                      options: LeaderSolverOptions = LeaderSolverOptions(), allowed: torch.Tensor | None = None):
    """max over the simplex of u^T A y(u) (eq. 8) from the previous answers ``warm [n, mL]``.

    ``A, B [n, mL, mF]``. Refines ``warm`` (projected onto the simplex) and each instance's best grid
    point; the better of the two (the previous answer's unless the other is higher by more than
    ``options.basin_margin``, relative) is the answer, except where the best grid value exceeds the refined
    previous answer by more than 1e-12 (relative; below that they are one point, rounding apart): there, and
    at every instance from ``options.lp_from`` on (whose thin basins the grid does not see), the cold
    :func:`~torchstack.game.solver.solve_leader`. Returns ``(value [n], strategy [n, mL], cold [n] bool)``.
    ``allowed [n, mL]`` bool (optional): on the face of the allowed actions (SPEC 19, as ``solve_leader``'s).
    """
    F = face_rows(allowed, A.shape[:1], A.shape[1])
    if F is None:
        return without_autograd(in_chunks, _solve_warm, (A, B, warm), lam, options)  # chunks: small temporaries
    return without_autograd(in_chunks, _solve_warm_face, (A, B, warm, F), lam, options)


def _solve_warm_face(A, B, warm, F, lam, options):
    return _solve_warm(A, B, warm, lam, options, F)


def _solve_warm(A, B, warm, lam, options, F=None):
    n, mL = A.shape[:2]
    if lam >= options.lp_from or not n:
        value, strategy = solve_leader(A, B, lam, options, F)
        return value, strategy, torch.ones(n, dtype=torch.bool, device=A.device)
    grid, f, _, _ = grid_screen(A, B, lam, options)
    if F is not None:
        f = floor_off_face(f, on_face(grid, F))
    g_idx = f.argmax(-1)  # the first best grid point (on the face)
    starts = torch.cat([project_simplex(warm.to(A.dtype), F), grid[g_idx]])  # [2n, mL]: previous answers, grid points
    AA, BB = A.repeat(2, 1, 1), B.repeat(2, 1, 1)
    f0 = objective_columns(AA, BB, starts.unsqueeze(-1), lam).squeeze(-1)
    u, fu = refine_candidates(AA, BB, starts, f0, lam, options, groups=torch.arange(n, device=A.device).repeat(2),
                              allowed=None if F is None else F.repeat(2, 1))
    u, fu = u.view(2, n, mL), fu.view(2, n)
    take = (fu[1] > fu[0] + options.basin_margin * fu[0].abs().clamp(min=1.0)).long()
    value = fu.gather(0, take[None])[0]
    strategy = u[take, torch.arange(n, device=A.device)]
    g_best = f0[n:]  # the best grid point's value, in the inputs' precision
    cold = fu[0] < g_best - 1e-12 * g_best.abs().clamp(min=1.0)
    if bool(cold.any()):
        value[cold], strategy[cold] = solve_leader(A[cold], B[cold], lam, options, None if F is None else F[cold])
    return value, strategy, cold


@dataclass
class WarmStarts:
    """Each solved DP stage's leader strategies, the starts of the next DP's (:func:`solve_leader_warm`).

    A DP is cold (every stage solved by :func:`~torchstack.game.solver.solve_leader`) when it is the
    first, when its index is a multiple of ``every``, and where a stage has no answers of the right shape;
    :meth:`done` counts the DPs. ``state_dict`` / :meth:`from_state` keep it in a checkpoint, so that a
    resumed run solves as the uninterrupted one."""

    every: int
    """A cold DP every this many (1: every DP cold)."""
    strategies: dict = field(default_factory=dict)
    """Stage t -> ``[S, mL]`` its answers in the last DP."""
    dps: int = 0
    """DPs done."""

    def starts(self, t: int, S: int):
        """The starts of stage ``t``'s ``S`` instances in this DP, or None (a cold solve)."""
        u = self.strategies.get(t)
        if self.dps % max(self.every, 1) == 0 or u is None or u.shape[0] != S:
            return None
        return u

    def keep(self, t: int, strategy: torch.Tensor) -> None:
        """Stage ``t``'s answers ``[S, mL]`` in this DP."""
        self.strategies[t] = strategy.detach()

    def done(self) -> None:
        self.dps += 1

    def state_dict(self) -> dict:
        return {"every": self.every, "dps": self.dps, "strategies": {int(t): u.cpu() for t,
                                                                     u in self.strategies.items()}}

    @classmethod
    def from_state(cls, state: dict | None, every: int, device=None) -> "WarmStarts":
        """The warm starts of a checkpoint (``state``; None: none kept), with ``every`` from the config."""
        if not state:
            return cls(every)
        return cls(every, {int(t): u.to(device) for t, u in state["strategies"].items()}, int(state["dps"]))


class Cold(WarmStarts):
    """No warm starts: every DP cold, nothing kept (the default of the DPs that take one)."""

    def __init__(self):
        super().__init__(1)

    def starts(self, t: int, S: int):
        return None

    def keep(self, t: int, strategy: torch.Tensor) -> None:
        pass

    def done(self) -> None:
        pass


COLD = Cold()
