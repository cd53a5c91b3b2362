"""The leader subproblem on a face of the simplex (SPEC 19's shield, docs/safety.md).

The shield restricts the leader's strategy to the face F = {u in the simplex : u_a = 0 for every action a
not allowed}; ``allowed [n, mL]`` bool names the face of each instance (at least one action each).
:func:`~torchstack.game.solver.solve_leader` solves max_{u in F} u^T A y(u) with the same search as on the
whole simplex, and no candidate or trial point ever leaves F:

1. **grid**: the grid points on F (:func:`on_face`) keep their values; the others get a value below every
   value of the row (:func:`floor_off_face`), so they are never among the best points nor a grid local
   maximum above a point of F, and a candidate off F is never refined (its ``keep`` slot is False) nor
   chosen (:func:`floor_unused`);
2. **strong Stackelberg strategies** (from ``lp_from``): the linear programs on F (a forbidden action's
   column never enters the basis, :func:`~torchstack.game.stackelberg_lp.stackelberg_lp_optima`), nudged
   toward F's centre (:func:`nudge_on_face`);
3. **refinement**: every trial point is projected onto F (:func:`~torchstack.game.faces.project_simplex`
   with ``allowed``: a forbidden coordinate enters the projection as -inf and leaves it exactly 0); the
   face steps and the Newton steps move only the free coordinates (u_a > 0) of a point of F, so they stay
   on F; the compiled refinement projects the same way (:mod:`torchstack.game.refine_kernel`).

A row whose every action is allowed goes through the same arithmetic as without a mask (each ``where``
keeps its values), so its answer is the unrestricted solver's to the bit.
"""
from __future__ import annotations

import math

import torch


def on_face(grid: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """``[n, C]`` bool: the grid points ``grid [C, mL]`` that lie on each row's face ``allowed [n, mL]``
    (no mass on a forbidden action; grid coordinates are exact multiples of 1/r, so the test is exact)."""
    return ((~allowed).to(grid.dtype) @ (grid > 0).to(grid.dtype).T) == 0


def row_floor(f: torch.Tensor) -> torch.Tensor:
    """``[n, 1]``: a value below every value of each row of ``f [n, K]``, -(max |f|) - 1 (finite, so that the
    solver's tie keys, scaled by max |f|, stay finite)."""
    return -f.abs().amax(-1, keepdim=True) - 1.0


def floor_off_face(f: torch.Tensor, face: torch.Tensor) -> torch.Tensor:
    """The grid values ``f [n, C]`` with the points off the face (``face [n, C]`` False) at :func:`row_floor`."""
    return torch.where(face, f, row_floor(f).to(f.dtype))


def floor_unused(f: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """Candidate values ``f [n, k]`` with the unused slots (``keep`` False: off the face, or no other local
    maximum) at :func:`row_floor`, so that no answer is taken from them."""
    return torch.where(keep, f, row_floor(f))


def nudge_on_face(u: torch.Tensor, nudge: float, allowed: torch.Tensor | None) -> torch.Tensor:
    """Strategies ``u [n, P, mL]`` moved ``nudge`` toward the centre of their face (of the simplex where
    ``allowed [n, mL]`` is None): (1 - nudge) u + nudge / m' on the m' allowed actions. On a row with every
    action allowed it is the arithmetic of (1 - nudge) u + nudge / mL exactly."""
    if allowed is None:
        return (1 - nudge) * u + nudge / u.shape[-1]
    share = nudge / allowed.sum(-1, keepdim=True).to(u.dtype)  # [n, 1]
    return (1 - nudge) * u + (share * allowed.to(u.dtype)).unsqueeze(1)


def face_rows(allowed: torch.Tensor | None, batch: tuple, mL: int) -> torch.Tensor | None:
    """``allowed`` (broadcast to ``[*batch, mL]``) as ``[n, mL]`` bool rows, checked: every row allows an
    action. None where it is None or allows everything (the solver without a face, the same answers)."""
    if allowed is None:
        return None
    rows = torch.as_tensor(allowed).to(torch.bool).expand(*batch, mL).reshape(-1, mL)
    if not bool(rows.any(-1).all()):
        raise ValueError("allowed: every instance needs at least one allowed leader action (an empty face)")
    return None if bool(rows.all()) else rows


def project_simplex(v: torch.Tensor, allowed: torch.Tensor | None = None) -> torch.Tensor:
    """Euclidean projection of ``v [..., n]`` onto the probability simplex (with ``allowed [..., n]`` bool:
    onto its face of the allowed coordinates, the others entering as -inf and leaving exactly 0).

    With s = v sorted descending, theta = max over the j with s_j > (s_1 + ... + s_j - 1) / j of
    that ratio; the projection is max(v - theta, 0).
    """
    n = v.shape[-1]
    if allowed is not None:
        v = torch.where(allowed, v, torch.full_like(v, -math.inf))
    s, _ = torch.sort(v, dim=-1, descending=True)
    ratio = (s.cumsum(-1) - 1.0) / torch.arange(1, n + 1, dtype=v.dtype, device=v.device)
    ratio = torch.where(s > ratio, ratio, torch.full_like(ratio, -float("inf")))
    return (v - ratio.amax(-1, keepdim=True)).clamp(min=0.0)
