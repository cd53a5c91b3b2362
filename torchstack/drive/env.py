"""The scenario as a gymnasium environment (SPEC.md section 13), and the Stackelberg assistant in it.

``import torchstack.drive.env`` (or the old path ``torchstack.drive.env``) registers
``torchstack/AssistiveDriving-v0``::

    import gymnasium, torchstack.drive.env
    env = gymnasium.make("torchstack/AssistiveDriving-v0", config=None, driver_type=3, driver="sample",
                         render_mode="rgb_array")

The agent is the assistant (the leader L); the simulated human driver (the follower F) lives inside
the env. One step at state x:

1. the agent plays its action a (``Discrete(6)``: keep, accelerate, decelerate, left, right, stop);
2. the driver answers b ~ y(x, a), her quantal response (:func:`response_table`): to the strategy
   u_{0,x} that the assistant announced at x while a is in its support (Alg. 4: exactly the
   ``plan.driver_response[0, x]`` of :func:`torchstack.drive.planning.make_plan`), and to the action she
   sees, softmax(lam B(x, a, .)), when the assistant deviates from its announcement; B = g^F + gamma V^F_1
   with V^F from her best-response DP (:func:`torchstack.game.fse.driver_best_response`) against the
   announced policy (keep everywhere until :meth:`AssistiveDrivingEnv.announce` is called);
3. the car moves to f(x, a, b) (``next_state[x, a, b]``);
4. the reward is her stage utility g^F(x, a, b), plus q at the goal: the assistant's aim is the
   driver's own reward. ``terminated`` at the goal, ``truncated`` at the step limit
   (``config.step_limit``). ``info``: ``driver_action`` (b), ``reached`` (the goal),
   ``driver_utility`` (g^F(x, a, b), without q).

The observation is the state [p, y, v] as ``MultiDiscrete([positions, lanes, velocities])``
(int64), what off-the-shelf agents take (Stable-Baselines3 one-hot encodes it). The driver's
responses are precomputed per announced policy (one DP), so a step is a few table look-ups.

The driver is any ``[S, mL, mF]`` stage utility: a type of the scenario (``driver_type`` 1..N, her
table ``build_tables(config.scenario).driver_reward[k]``, whatever the config says she is made of:
coefficients or a utility file), or a given table ``driver_utility`` (e.g. a structured model's
g_w, ``FeatureModel.of(tables).utility(w)``).

:class:`~torchstack.drive.assistant.StackelbergAssistant` is the planner of Alg. 4 as an agent of
this env; :class:`~torchstack.drive.vector_env.AssistiveDrivingVectorEnv` steps a batch of envs (one
driver each) in numpy (``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``); the
drawing is :mod:`torchstack.drive.render`'s. ``docs/environment.md`` has the details and measurements.
"""
from __future__ import annotations

import bisect
import os

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from ..config import ACTIONS, KEEP, Config, ScenarioConfig, load_config
from ..game.fse import composite, driver_best_response, quantal_response
from ..game.scenario import Tables, build_tables, state_index
from .planning import start_of
from .render import new_figure, render_frame, render_text

ENV_ID = "torchstack/AssistiveDriving-v0"
DRIVERS = ("argmax", "sample")
RESPONSES = ("strategy", "action")

# --------------------------------------------------------------------------- pure parts


def as_config(config) -> Config:
    """A :class:`Config` from None (the defaults), a Config, a ScenarioConfig or a config file path; a
    scenario with traffic is refused (the env does not model the vehicles yet)."""
    if config is None:
        config = Config().validate()
    elif isinstance(config, ScenarioConfig):
        config = Config(scenario=config).validate()
    elif isinstance(config, (str, os.PathLike)):
        config = load_config(config)
    elif not isinstance(config, Config):
        raise ValueError(f"config: expected a Config, a ScenarioConfig, a file path or None, got {type(config).__name__}")
    if config.scenario.traffic:
        raise ValueError("the environment does not take traffic yet (issue 26): use a scenario without vehicles")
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
                   response: str = "strategy") -> torch.Tensor:
    """The driver's answer at every (x, a) to an announced leader policy: ``[..., S, mL, mF]``.

    ``driver_utility [..., S, mL, mF]`` her true g^F, ``policy [T, S, mL]`` (or ``[..., T, S, mL]``)
    the announcement. With B = g^F + gamma V^F_1 (V^F: her DP against ``policy``) and u = policy[0]:

    * ``response="strategy"`` (the default): y(x, a) = softmax(lam B(x)^T u_x), her response to
      the announced strategy, for every a the strategy plays (u_x(a) > 0), bit for bit the
      ``driver_response[0, x]`` of :func:`~torchstack.drive.planning.make_plan`; for an action outside the
      announcement's support, softmax(lam B(x, a, .)), her response to the action she sees.
    * ``response="action"``: softmax(lam B(x, a, .)) for every a (SPEC 13's formula); the same as
      ``"strategy"`` wherever the announcement is pure.

    Where sigma(0) = 0 she does not decide and plays keep.
    """
    if response not in RESPONSES:
        raise ValueError(f"response {response!r}: expected one of {', '.join(RESPONSES)}")
    cfg = tables.config
    ns, q = tables.next_state, tables.terminal_reward
    V, Y = driver_best_response(ns, driver_utility, q, policy, cfg.sigma, cfg.lam, cfg.gamma, tables.arrival_goal)
    B0 = composite(driver_utility, V[..., 1, :], ns, cfg.gamma)  # [..., S, mL, mF]
    mL = ns.shape[1]
    to_action = quantal_response(B0.unsqueeze(-3), torch.eye(mL, dtype=B0.dtype), cfg.lam)  # [..., S, mL, mF]: u = e_a
    if not cfg.sigma[0]:
        return Y[..., 0, :, :].unsqueeze(-2).expand_as(to_action).clone()  # keep, whatever a
    if response == "action":
        return to_action
    in_support = (policy[..., 0, :, :] > 0).unsqueeze(-1)  # [..., S, mL, 1]
    return torch.where(in_support, Y[..., 0, :, :].unsqueeze(-2), to_action)


def start_states(tables: Tables) -> list[int]:
    """Every flat state a drive may start from: off the obstacles and not the goal (``evaluate.py
    --starts all``)."""
    obstacles = tables.obstacle_mask()
    return [s for s in range(tables.num_states) if not bool(obstacles[s]) and s != tables.goal_index]


def _start_index(tables: Tables, start) -> int | str:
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


def _driver_table(tables: Tables, driver_type, driver_utility) -> tuple[torch.Tensor, int | None]:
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


def _cumulative(y: np.ndarray) -> np.ndarray:
    """``[..., mF]`` cumulative probabilities for inverse-CDF sampling (b = the number of entries
    <= u): +inf from the last action with mass on, so that a draw past the rounding of the sum falls on
    that action, never on one without mass."""
    mass = y > 0
    last = mass.shape[-1] - 1 - np.argmax(mass[..., ::-1], -1)
    return np.where(np.arange(y.shape[-1]) >= last[..., None], np.inf, np.cumsum(y, -1))


# --------------------------------------------------------------------------- the environment


class AssistiveDrivingEnv(gymnasium.Env):
    """Shared-control driving with a simulated driver; the agent is the assistant (module docstring).

    Args:
        config: a :class:`~torchstack.config.Config`, a ScenarioConfig, a config file path, or None
            (the paper's scenario with the package defaults).
        driver_type: her type 1..N in the scenario (her true utility and her start state).
        driver_utility: ``[S, mL, mF]`` her stage utility, replacing the type's table.
        driver: ``"argmax"`` (her most likely action; deterministic) or ``"sample"`` (a draw from
            her quantal response, seeded by ``reset(seed=...)``).
        response: ``"strategy"`` or ``"action"``, what she answers (:func:`response_table`).
        start: ``"random"`` (uniform over :func:`start_states` at each reset), a state [p, y, v], or
            None: her type's start state (:func:`torchstack.drive.planning.start_of`), else random.
            ``reset(options={"start": ...})`` overrides it for one episode.
        max_steps: the step limit (default ``config.step_limit``).
        render_mode: None, ``"rgb_array"`` (the road, obstacles, goal and car, ``torchstack.plots``
            style) or ``"ansi"`` (a text road).
        tables: the scenario's tables, if already built (they must be ``config``'s).
    """

    metadata = {"render_modes": ["rgb_array", "ansi"], "render_fps": 2}

    def __init__(self, config=None, driver_type: int | None = None, driver_utility=None, driver: str = "sample",
                 response: str = "strategy", start=None, max_steps: int | None = None,
                 render_mode: str | None = None, tables: Tables | None = None):
        self.config = as_config(config)
        self.tables = build_tables(self.config.scenario) if tables is None else tables
        if driver not in DRIVERS:
            raise ValueError(f"driver {driver!r}: expected one of {', '.join(DRIVERS)}")
        if response not in RESPONSES:
            raise ValueError(f"response {response!r}: expected one of {', '.join(RESPONSES)}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: expected None, 'rgb_array' or 'ansi'")
        self.max_steps = self.config.step_limit if max_steps is None else int(max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps {max_steps}: expected a positive number")
        self.driver_utility, self.driver_index = _driver_table(self.tables, driver_type, driver_utility)
        self.driver, self.response, self.render_mode = driver, response, render_mode
        sc = self.config.scenario
        if start is None:
            own = start_of(sc, self.driver_index) if self.driver_index is not None else None
            start = own if own is not None else "random"
        self.start = _start_index(self.tables, start)
        self._starts = start_states(self.tables)
        self.observation_space = spaces.MultiDiscrete([sc.positions, sc.lanes, sc.velocities], dtype=np.int64)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._obs = self.tables.states.numpy().astype(np.int64)
        self._next = self.tables.next_state.tolist()
        self._reward = self.driver_utility.tolist()
        self._goal = self.tables.goal_index
        self._q = float(self.tables.terminal_reward[self._goal])
        self.announce(None)
        self._x, self._t, self._done = None, 0, True
        self._trail, self._last = [], None
        self._figure = None

    # ---------------------------------------------------------------- announcements

    def announce(self, leader_policy=None) -> None:
        """The assistant announces ``leader_policy [T, S, mL]`` (None: keep everywhere); the driver
        computes her best response to it once (one DP), and answers from it at every step."""
        policy = keep_policy(self.tables) if leader_policy is None else check_policy(self.tables, leader_policy)
        self.leader_policy = policy
        self.responses = response_table(self.tables, self.driver_utility, policy, self.response)  # [S, mL, mF]
        self._argmax = self.responses.argmax(-1).tolist()  # torch's first maximum, as run_episode's
        self._cum = _cumulative(self.responses.numpy()).tolist()  # per (x, a), for bisect (~0.2 us a draw)

    # ---------------------------------------------------------------- gymnasium API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"start"}
        if unknown:
            raise ValueError(f"reset options: unknown {sorted(unknown)} (known: start)")
        start = _start_index(self.tables, options["start"]) if "start" in options else self.start
        if start == "random":
            start = self._starts[int(self.np_random.integers(len(self._starts)))]
        self._x, self._t, self._done = start, 0, False
        self._trail, self._last = [start], None
        return self._obs[start].copy(), {"state": start}

    def step(self, action):
        if self._done:
            raise RuntimeError("step() after the episode ended: call reset() first")
        a = int(action)
        if not 0 <= a < 6:
            raise ValueError(f"action {action!r}: expected 0..5 ({', '.join(ACTIONS)})")
        x = self._x
        if self.driver == "argmax":
            b = self._argmax[x][a]
        else:
            b = bisect.bisect_right(self._cum[x][a], self.np_random.random())
        x2 = self._next[x][a][b]
        g = self._reward[x][a][b]
        reached = x2 == self._goal
        self._x, self._t = x2, self._t + 1
        terminated = reached
        truncated = not reached and self._t >= self.max_steps
        self._done = terminated or truncated
        self._trail.append(x2)
        self._last = (a, b, g + self._q * reached)
        return (self._obs[x2].copy(), g + self._q * reached, terminated, truncated,
                {"driver_action": b, "reached": reached, "driver_utility": g})

    @property
    def state(self) -> int | None:
        """The current flat state index (None before the first reset)."""
        return self._x

    def render(self):
        if self.render_mode == "ansi":
            return render_text(self.config.scenario, self._trail, self._t, self._last)
        if self.render_mode == "rgb_array":
            if self._figure is None:
                self._figure = new_figure(self.config.scenario)
            return render_frame(self._figure, self.config.scenario, self._trail, self._t, self._last)
        return None

    def close(self):
        if self._figure is not None:
            import matplotlib.pyplot as plt
            plt.close(self._figure)
            self._figure = None

# --------------------------------------------------------------------------- registration

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="torchstack.drive.env:AssistiveDrivingEnv",
                       vector_entry_point="torchstack.drive.vector_env:AssistiveDrivingVectorEnv", disable_env_checker=False)
