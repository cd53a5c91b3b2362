"""Her engagement (SPEC.md section 17): s_t, the probability that she decides at stage t, learned.

A structured model that learns it (``train.engagement = "learned"``) holds its parameters as
:class:`Engaged` ``(core, logit [T])``, s_t = sigmoid(logit_t). Where she decides with probability s_t
her answer is the mixture s_t softmax(lam B^T u) + (1 - s_t) e_keep: the DP solves it
(:func:`torchstack.game.fse.engaged_stage`), the losses take its likelihood (:func:`answer_nll`), and
the planner plans with the model's s_t (:func:`planner_sigma`).
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from ..config import KEEP

LOGIT_BOUND = 12.0
"""|logit s_t| <= 12: her engagement stays in [6e-6, 1 - 6e-6], strictly inside (0, 1) (SPEC 17)."""


class Engaged(NamedTuple):
    """A structured model's parameters with her engagement (SPEC 17)."""

    core: object
    """w ``[6]`` or the residual model's (w, r)."""
    logit: torch.Tensor
    """``[T]`` logit of s_t, the probability that she decides at stage t."""


def engagement_logit(params):
    """``[T]`` the engagement logits of a structured model's parameters, or None (s fixed at sigma)."""
    return params.logit if isinstance(params, Engaged) else None


def planner_sigma(params, sigma) -> tuple:
    """What the planner's DP takes as ``sigma``: the model's engagement s_t (floats in (0, 1)) where it
    learns one, else ``sigma`` (the scenario's decision indicator)."""
    rho = engagement_logit(params)
    return tuple(sigma) if rho is None else tuple(float(x) for x in torch.sigmoid(rho.detach()))


def answer_nll(logits: torch.Tensor, action: torch.Tensor, params, stage: torch.Tensor | None) -> torch.Tensor:
    """-log of her observed answer ``action [..., mF]`` (one-hot) under ``softmax(logits [..., mF])``, or,
    where ``params`` learn her engagement, under the mixture s y + (1 - s) e_keep with s = s_{stage}
    (``stage [...]`` each row's stage). ``[...]``."""
    logp = torch.log_softmax(logits, dim=-1)
    rho = engagement_logit(params)
    if rho is None:
        return -(action * logp).sum(-1)
    r = rho[stage]
    mix = logp + torch.nn.functional.logsigmoid(r)[..., None]
    keep = torch.logaddexp(mix[..., KEEP], torch.nn.functional.logsigmoid(-r))
    return -(action * mix).sum(-1) - action[..., KEEP] * (keep - mix[..., KEEP])


def leaves_of(params) -> list:
    """The tensors of a driver model's parameters, in order: the table, w, (w, r), or either of the last two
    :class:`Engaged` (the logits of s_t last)."""
    return [params] if isinstance(params, torch.Tensor) else [t for p in params for t in leaves_of(p)]


def params_of_leaves(leaves: list, engaged: bool):
    """:func:`leaves_of` undone (``engaged``: the last tensor is the logits of s_t)."""
    if engaged:
        return Engaged(params_of_leaves(leaves[:-1], False), leaves[-1])
    return tuple(leaves) if len(leaves) > 1 else leaves[0]
