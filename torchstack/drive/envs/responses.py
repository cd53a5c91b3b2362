"""The gymnasium environment's pure parts (SPEC 13): the config it takes, announcements, her responses
to them, the states a drive starts from and the driver's table; :mod:`torchstack.drive.envs.assistive` and
:mod:`torchstack.drive.envs.vector` are built on them."""
from __future__ import annotations

import os

import numpy as np
import torch

from ...config import KEEP, Config, ScenarioConfig, load_config
from ...game.fse import at_stage, composite, driver_best_response, quantal_response
from ...game.scenario import Tables, state_index
from ..planning.starts import start_states

DRIVERS = ("argmax", "sample")
RESPONSES = ("strategy", "action")


def as_config(config) -> Config:
    """A :class:`Config` from None (the defaults), a Config, a ScenarioConfig or a config file path."""
    if config is None:
        config = Config().validate()
    elif isinstance(config, ScenarioConfig):
        config = Config(scenario=config).validate()
    elif isinstance(config, (str, os.PathLike)):
        config = load_config(config)
    elif not isinstance(config, Config):
        raise ValueError(f"config: expected a Config, a ScenarioConfig, a file path or None, got "
                         f"{type(config).__name__}")
    return config


def keep_policy(tables: Tables) -> torch.Tensor:
    """``[T, S, mL]`` the announcement "keep everywhere" (what driver-only announces)."""
    S, mL, _ = tables.next_state.shape
    policy = torch.zeros(tables.config.horizon, S, mL, dtype=tables.terminal_reward.dtype)
    policy[..., KEEP] = 1.0
    return policy


def check_policy(tables: Tables, policy) -> torch.Tensor:
    """``policy`` as a float64 ``[T, S, mL]`` tensor, or ValueError if it is not an announcement."""
    T, (S, mL, _) = tables.config.horizon, tables.next_state.shape
    policy = torch.as_tensor(policy, dtype=torch.float64)
    if tuple(policy.shape) != (T, S, mL):
        raise ValueError(f"leader policy: expected shape [{T}, {S}, {mL}] (T, S, mL), got {list(policy.shape)}")
    if not bool(torch.isfinite(policy).all()) or bool((policy < 0).any()) or \
            not torch.allclose(policy.sum(-1), policy.new_ones(()), atol=1e-9):
        raise ValueError("leader policy: every row [t, x] must be a probability vector over the 6 actions")
    return policy


def response_table(tables: Tables, driver_utility: torch.Tensor, policy: torch.Tensor,
                   response: str = "strategy", alive: torch.Tensor | None = None, sigma=None) -> torch.Tensor:
    """The driver's answer at every (x, a) to an announced leader policy: ``[..., S, mL, mF]``.

    ``driver_utility [..., S, mL, mF]`` her true g^F, ``policy [T, S, mL]`` (or ``[..., T, S, mL]``)
    the announcement. With B = g^F + gamma V^F_1 (V^F: her DP against ``policy``) and u = policy[0]:

    * ``response="strategy"`` (the default): y(x, a) = softmax(lam B(x)^T u_x), her response to
      the announced strategy, for every a the strategy plays (u_x(a) > 0), bit for bit the
      ``driver_response[0, x]`` of :func:`~torchstack.drive.planning.make_plan`; for an action outside the
      announcement's support, softmax(lam B(x, a, .)), her response to the action she sees.
    * ``response="action"``: softmax(lam B(x, a, .)) for every a (SPEC 13's formula); the same as
      ``"strategy"`` wherever the announcement is pure.

    Where sigma(0) = 0 she does not decide and plays keep (``sigma``: hers, SPEC 17; default the
    scenario's). Among traffic (SPEC 14) ``driver_utility`` is
    her T per-stage utilities of the current episode step and ``alive [T, S, mL, mF]`` where a move ends it.
    """
    if response not in RESPONSES:
        raise ValueError(f"response {response!r}: expected one of {', '.join(RESPONSES)}")
    cfg = tables.config
    sigma = cfg.sigma if sigma is None else sigma
    ns, q = tables.next_state, tables.terminal_reward
    V, Y = driver_best_response(ns, driver_utility, q, policy, sigma, cfg.lam, cfg.gamma, tables.arrival_goal,
                                alive=alive)
    B0 = composite(at_stage(driver_utility, 0), V[..., 1, :], ns, cfg.gamma,
                   None if alive is None else alive[0])  # [..., S, mL, mF]
    mL = ns.shape[1]
    to_action = quantal_response(B0.unsqueeze(-3), torch.eye(mL, dtype=B0.dtype), cfg.lam)  # [..., S, mL, mF]: u = e_a
    if not sigma[0]:
        return Y[..., 0, :, :].unsqueeze(-2).expand_as(to_action).clone()  # keep, whatever a
    if response == "action":
        return to_action
    in_support = (policy[..., 0, :, :] > 0).unsqueeze(-1)  # [..., S, mL, 1]
    return torch.where(in_support, Y[..., 0, :, :].unsqueeze(-2), to_action)


def start_index(tables: Tables, start) -> int | str:
    """A start spec as a flat index, or ``"random"``; ValueError for a state no drive starts from."""
    if isinstance(start, str):
        if start != "random":
            raise ValueError(f"start {start!r}: expected 'random' or a state [p, y, v]")
        return start
    try:
        pyv = [int(c) for c in start]
    except TypeError:
        raise ValueError(f"start {start!r}: expected 'random' or a state [p, y, v]") from None
    if len(pyv) != 3:
        raise ValueError(f"start {start!r}: expected 'random' or a state [p, y, v]")
    s = state_index(tables.config, pyv)
    if s not in start_states(tables):
        raise ValueError(f"start {pyv}: a drive cannot start at the goal or in an obstacle")
    return s


def driver_table(tables: Tables, driver_type, driver_utility) -> tuple[torch.Tensor, int | None]:
    """Her ``[S, mL, mF]`` utility and her 0-based type (None for a given table)."""
    N = tables.driver_reward.shape[0]
    k = None
    if driver_type is not None:
        if isinstance(driver_type, bool) or not isinstance(driver_type, (int, np.integer)) or not 1 <= driver_type <= N:
            raise ValueError(f"driver_type {driver_type!r}: expected a type 1..{N}")
        k = int(driver_type) - 1
    if driver_utility is None:
        if k is None:
            raise ValueError("give the driver: driver_type (1..N) or driver_utility [S, mL, mF]")
        return tables.driver_reward[k], k
    g = torch.as_tensor(driver_utility, dtype=torch.float64).detach()
    if tuple(g.shape) != tuple(tables.next_state.shape):
        raise ValueError(f"driver_utility: expected shape {list(tables.next_state.shape)} (S, mL, mF), "
                         f"got {list(g.shape)}")
    if not bool(torch.isfinite(g).all()):
        raise ValueError("driver_utility: every entry must be finite")
    return g, k


def cumulative(y: np.ndarray) -> np.ndarray:
    """``[..., mF]`` cumulative probabilities for inverse-CDF sampling (b = the number of entries
    <= u): +inf from the last action with mass on, so that a draw past the rounding of the sum falls on
    that action, never on one without mass."""
    mass = y > 0
    last = mass.shape[-1] - 1 - np.argmax(mass[..., ::-1], -1)
    return np.where(np.arange(y.shape[-1]) >= last[..., None], np.inf, np.cumsum(y, -1))


