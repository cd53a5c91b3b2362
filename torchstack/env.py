"""The scenario as a gymnasium environment (SPEC.md section 13), and the Stackelberg assistant in it.

``import torchstack.env`` registers ``torchstack/AssistiveDriving-v0``::

    import gymnasium, torchstack.env
    env = gymnasium.make("torchstack/AssistiveDriving-v0", config=None, driver_type=3, driver="sample",
                         render_mode="rgb_array")

The agent is the assistant (the leader L); the simulated human driver (the follower F) lives inside
the env. One step at state x:

1. the agent plays its action a (``Discrete(6)``: keep, accelerate, decelerate, left, right, stop);
2. the driver answers b ~ y(x, a), her quantal response (:func:`response_table`): to the strategy
   u_{0,x} that the assistant announced at x while a is in its support (Alg. 4: exactly the
   ``plan.driver_response[0, x]`` of :func:`torchstack.planning.make_plan`), and to the action she
   sees, softmax(lam B(x, a, .)), when the assistant deviates from its announcement; B = g^F + gamma V^F_1
   with V^F from her best-response DP (:func:`torchstack.game.driver_best_response`) against the
   announced policy (keep everywhere until :meth:`AssistiveDrivingEnv.announce` is called);
3. the car moves to f(x, a, b) (``next_state[x, a, b]``);
4. the reward is her stage utility g^F(x, a, b), plus q at the goal: the assistant's aim is the
   driver's own reward. ``terminated`` at the goal, ``truncated`` at the step limit
   (``config.plan.max_steps``). ``info``: ``driver_action`` (b), ``reached`` (the goal),
   ``driver_utility`` (g^F(x, a, b), without q).

The observation is the state [p, y, v] as ``MultiDiscrete([positions, lanes, velocities])``
(int64), what off-the-shelf agents take (Stable-Baselines3 one-hot encodes it). The driver's
responses are precomputed per announced policy (one DP), so a step is a few table look-ups.

The driver is any ``[S, mL, mF]`` stage utility: a type of the scenario (``driver_type`` 1..N, her
table ``build_tables(config.scenario).driver_reward[k]``, whatever the config says she is made of:
coefficients or a utility file), or a given table ``driver_utility`` (e.g. a structured model's
g_w, ``FeatureModel.of(tables).utility(w)``).

:class:`StackelbergAssistant` is the planner of Alg. 4 as an agent of this env: it announces its
plan and plays argmax y^L_{0,x}; with the argmax driver its episodes equal
:func:`torchstack.planning.run_episode`'s step for step. :class:`AssistiveDrivingVectorEnv` steps a
batch of envs (one driver each) in numpy (``gymnasium.make_vec(..., vectorization_mode=
"vector_entry_point")``). ``docs/environment.md`` has the details and measurements.
"""
from __future__ import annotations

import bisect
import os

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from .config import ACTIONS, KEEP, Config, ScenarioConfig, load_config
from .game import LeaderSolverOptions, composite, driver_best_response, quantal_response
from .planning import Episode, make_plan, start_of
from .scenario import Tables, build_tables, state_index, state_of

ENV_ID = "torchstack/AssistiveDriving-v0"
DRIVERS = ("argmax", "sample")
RESPONSES = ("strategy", "action")

# --------------------------------------------------------------------------- pure parts


def as_config(config) -> Config:
    """A :class:`Config` from None (the defaults), a Config, a ScenarioConfig or a config file path."""
    if config is None:
        return Config().validate()
    if isinstance(config, Config):
        return config
    if isinstance(config, ScenarioConfig):
        return Config(scenario=config).validate()
    if isinstance(config, (str, os.PathLike)):
        return load_config(config)
    raise ValueError(f"config: expected a Config, a ScenarioConfig, a file path or None, got {type(config).__name__}")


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
      ``driver_response[0, x]`` of :func:`~torchstack.planning.make_plan`; for an action outside the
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
            None: her type's start state (:func:`torchstack.planning.start_of`), else random.
            ``reset(options={"start": ...})`` overrides it for one episode.
        max_steps: the step limit (default ``config.plan.max_steps``).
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
        self.max_steps = self.config.plan.max_steps if max_steps is None else int(max_steps)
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
                self._figure = _new_figure(self.config.scenario)
            return render_frame(self._figure, self.config.scenario, self._trail, self._t, self._last)
        return None

    def close(self):
        if self._figure is not None:
            import matplotlib.pyplot as plt
            plt.close(self._figure)
            self._figure = None


# --------------------------------------------------------------------------- rendering


def render_text(scenario: ScenarioConfig, trail: list, step: int, last) -> str:
    """A text road: one line per lane (the top lane first), ``#`` obstacles, ``G`` the goal, ``*``
    cells driven through, the car as its velocity ``0``/``1``/``2`` (``X`` in an obstacle)."""
    obstacles = set(map(tuple, scenario.obstacles))
    gp, gy, _ = scenario.goal
    p, y, v = state_of(scenario, trail[-1]) if trail else (None, None, None)
    seen = {state_of(scenario, s)[:2] for s in trail[:-1]}
    lines = []
    for lane in reversed(range(scenario.lanes)):
        row = []
        for pos in range(scenario.positions):
            if (pos, lane) == (p, y):
                row.append("X" if (pos, lane) in obstacles else str(v))
            elif (pos, lane) in obstacles:
                row.append("#")
            elif (pos, lane) == (gp, gy):
                row.append("G")
            else:
                row.append("*" if (pos, lane) in seen else ".")
        lines.append(f"{lane} |{' '.join(row)}|")
    head = f"step {step}: x = [{p}, {y}, {v}]"
    if last is not None:
        a, b, r = last
        head += f", assistant {ACTIONS[a]}, driver {ACTIONS[b]}, reward {r:.3f}"
    return head + "\n" + "\n".join(lines) + "\n"


def _new_figure(scenario: ScenarioConfig):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    dpi = 80
    w = 2 * round((0.75 * scenario.positions + 1.5) * dpi / 2)  # even sizes, as video codecs want
    h = 2 * round((0.75 * scenario.lanes * 0.85 + 1.3) * dpi / 2)
    return plt.figure(figsize=(w / dpi, h / dpi), dpi=dpi)


def render_frame(fig, scenario: ScenarioConfig, trail: list, step: int, last) -> np.ndarray:
    """``[H, W, 3]`` uint8: the road of :mod:`torchstack.plots` with the drive so far and the car."""
    import matplotlib.pyplot as plt

    from .plots import _road
    fig.clf()
    ax = fig.add_subplot(1, 1, 1)
    _road(ax, scenario)
    if trail:
        pts = np.array([state_of(scenario, s) for s in trail])
        ax.plot(pts[:, 0], pts[:, 1], "-", color="tab:blue", lw=2, alpha=0.5)
        p, y, v = pts[-1]
        ax.add_patch(plt.Rectangle((p - 0.35, y - 0.22), 0.7, 0.44, color="tab:blue", zorder=6))
        ax.annotate(">" * int(v) if v else "o", (p, y), ha="center", va="center", color="white", fontsize=9,
                    fontweight="bold", zorder=7)
    title = f"step {step}"
    if last is not None:
        a, b, r = last
        title += f": assistant {ACTIONS[a]}, driver {ACTIONS[b]}, reward {r:.2f}"
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


# --------------------------------------------------------------------------- the assistant


class StackelbergAssistant:
    """The planner of Alg. 4 as an agent of :class:`AssistiveDrivingEnv`.

    It plans the FSE once with its driver model ``utility [S, mL, mF]`` (as :func:`make_plan`; None:
    driver-only, keep everywhere), announces ``leader_policy [T, S, mL]`` to the env and plays
    argmax y^L_{0,x} (``action="sample"``: a draw, from its own ``generator``).
    """

    def __init__(self, tables: Tables, utility: torch.Tensor | None, action: str = "argmax",
                 options: LeaderSolverOptions = LeaderSolverOptions(), generator: torch.Generator | None = None):
        if action not in DRIVERS:
            raise ValueError(f"action {action!r}: expected one of {', '.join(DRIVERS)}")
        self.tables, self.action, self.generator = tables, action, generator
        self.utility = utility
        self.leader_policy = make_plan(tables, utility, 0, options).leader_policy  # only the announcement is used
        self.actions = self.leader_policy[0].argmax(-1).tolist()
        """argmax y^L_{0,x} at every flat state x: what it plays (``action="argmax"``)."""

    @classmethod
    def from_checkpoint(cls, path: str, driver_type: int | None = None, adapt: bool = False, data_dir: str = "data",
                        seed: int | None = None, config: Config | None = None, **kwargs) -> "StackelbergAssistant":
        """An assistant with a checkpoint's driver model (any model: ``driver_model(ck["model"], tables)
        .utility(ck["params"])``); with ``adapt``, first adapted to driver type ``driver_type`` (1..N)
        by Alg. 3 on her decision trees (from ``data_dir``, made there if missing), with
        ``seed`` (default: the scenario's). ``config``: the checkpoint's own if None (its ``solver``
        table gives the leader solver's settings unless ``options`` is passed). The result's
        ``config`` and ``tables`` are what to build the env with."""
        from .adaptation import adapt_parameters
        from .checkpoint import load_checkpoint
        from .models import driver_model
        ck = load_checkpoint(path)
        config = ck["config"] if config is None else config
        tables = build_tables(config.scenario)
        model = driver_model(ck["model"], tables, config.train)
        params = ck["params"]
        rows = 0
        if adapt:
            if driver_type is None or not 1 <= int(driver_type) <= config.scenario.num_types:
                raise ValueError(f"driver_type {driver_type!r}: adaptation needs a type 1..{config.scenario.num_types}")
            from .training import load_or_generate_data, training_pool
            records, _, _ = load_or_generate_data(config, tables, data_dir)
            pool = training_pool(config, records).of_type(int(driver_type) - 1)
            gen = torch.Generator().manual_seed(config.scenario.seed if seed is None else seed)
            rows = adaptation_rows(pool, config.adapt, gen)
            params = adapt_parameters(model, params, pool, config.adapt, gen, config.solver.options())
        kwargs.setdefault("options", config.solver.options())
        assistant = cls(tables, model.utility(params), **kwargs)
        assistant.config, assistant.params, assistant.adaptation_rows = config, params, rows
        return assistant

    def announce(self, env) -> None:
        """Announce the plan to ``env`` (any wrapper of an :class:`AssistiveDrivingEnv`)."""
        env.unwrapped.announce(self.leader_policy)

    def act(self, observation) -> int:
        """The action at observation [p, y, v]."""
        x = state_index(self.tables.config, observation)
        if self.action == "argmax":
            return self.actions[x]
        return int(torch.multinomial(self.leader_policy[0, x], 1, generator=self.generator))

    def drive(self, env, seed: int | None = None, options: dict | None = None) -> Episode:
        """Announce, reset and drive one episode; returns it as a :class:`~torchstack.planning.Episode`."""
        self.announce(env)
        obs, _ = env.reset(seed=seed, options=options)
        x = state_index(self.tables.config, obs)
        ep = Episode([x], [], [], [], reached=False)
        done = False
        while not done:
            a = self.act(obs)
            obs, r, terminated, truncated, info = env.step(a)
            ep.leader_actions.append(a)
            ep.driver_actions.append(int(info["driver_action"]))
            ep.rewards.append(float(r))
            ep.states.append(state_index(self.tables.config, obs))
            ep.reached = bool(info["reached"])
            done = terminated or truncated
        return ep


def adaptation_rows(pool, adapt, generator: torch.Generator) -> int:
    """How many of the driver's decision-tree rows Alg. 3 looks at (the distinct trees its C
    iterations draw, as :func:`~torchstack.adaptation.adapt_parameters` draws them with a generator in
    this state; the generator itself is not advanced)."""
    trees = torch.unique(pool.tree)
    gen = torch.Generator().set_state(generator.get_state())
    k = min(adapt.trees, trees.numel())
    used = set()
    for _ in range(adapt.iterations):
        used.update(trees[torch.randperm(trees.numel(), generator=gen)[:k]].tolist())
    return int(torch.isin(pool.tree, torch.tensor(sorted(used), dtype=pool.tree.dtype)).sum())


# --------------------------------------------------------------------------- the vector form


class AssistiveDrivingVectorEnv(VectorEnv):
    """``num_envs`` drives at once, one driver each, stepped together in numpy (next-step autoreset).

    ``driver_types``: a type 1..N per env (or one ``driver_type`` for all); the other arguments as
    :class:`AssistiveDrivingEnv` (``driver_utility`` here ``[S, mL, mF]`` for all or
    ``[num_envs, S, mL, mF]``). ``announce(policy)`` takes ``[T, S, mL]`` (all envs) or
    ``[num_envs, T, S, mL]``. ``infos`` hold ``driver_action``, ``reached`` and ``driver_utility`` arrays
    (``driver_action`` -1 and reward 0 for an env that was reset at this step).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 8, config=None, driver_type: int | None = None, driver_types=None,
                 driver_utility=None, driver: str = "sample", response: str = "strategy", start="random",
                 max_steps: int | None = None, tables: Tables | None = None, render_mode=None):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs {num_envs}: expected a positive number")
        if render_mode is not None:
            raise ValueError("the vector form does not render: use AssistiveDrivingEnv")
        self.num_envs = E = int(num_envs)
        self.config = as_config(config)
        self.tables = build_tables(self.config.scenario) if tables is None else tables
        if driver not in DRIVERS:
            raise ValueError(f"driver {driver!r}: expected one of {', '.join(DRIVERS)}")
        self.driver, self.response = driver, response
        self.max_steps = self.config.plan.max_steps if max_steps is None else int(max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps {max_steps}: expected a positive number")
        shape = tuple(self.tables.next_state.shape)
        if driver_utility is not None:
            g = torch.as_tensor(driver_utility, dtype=torch.float64)
            if tuple(g.shape) == shape:
                g = g.expand(E, *shape)
            if tuple(g.shape) != (E, *shape):
                raise ValueError(f"driver_utility: expected shape {list(shape)} or {[E, *shape]}, got {list(g.shape)}")
            self.driver_utility = torch.stack([_driver_table(self.tables, None, gi)[0] for gi in g])
        else:
            types = [driver_type] * E if driver_types is None else list(driver_types)
            if len(types) != E:
                raise ValueError(f"driver_types: expected {E} types (one per env), got {len(types)}")
            self.driver_utility = torch.stack([_driver_table(self.tables, t, None)[0] for t in types])
        self.start = _start_index(self.tables, start)
        self._starts = np.array(start_states(self.tables))
        sc = self.config.scenario
        self.single_observation_space = spaces.MultiDiscrete([sc.positions, sc.lanes, sc.velocities], dtype=np.int64)
        self.single_action_space = spaces.Discrete(len(ACTIONS))
        self.observation_space = spaces.MultiDiscrete(np.tile([sc.positions, sc.lanes, sc.velocities], (E, 1)),
                                                      dtype=np.int64)
        self.action_space = spaces.MultiDiscrete(np.full(E, len(ACTIONS)), dtype=np.int64)
        self._obs = self.tables.states.numpy().astype(np.int64)
        self._next = self.tables.next_state.numpy()
        self._reward = self.driver_utility.numpy()
        self._goal = self.tables.goal_index
        self._q = float(self.tables.terminal_reward[self._goal])
        self._env = np.arange(E)
        self.announce(None)
        self._x = np.zeros(E, dtype=np.int64)
        self._t = np.zeros(E, dtype=np.int64)
        self._autoreset = np.zeros(E, dtype=bool)

    def announce(self, leader_policy=None) -> None:
        """The announcement ``[T, S, mL]`` for all envs or ``[num_envs, T, S, mL]``; None: keep."""
        if leader_policy is None:
            policy = keep_policy(self.tables)
        else:
            p = torch.as_tensor(leader_policy, dtype=torch.float64)
            policy = torch.stack([check_policy(self.tables, pi) for pi in p]) if p.dim() == 4 else check_policy(self.tables, p)
            if p.dim() == 4 and p.shape[0] != self.num_envs:
                raise ValueError(f"leader policy: expected {self.num_envs} policies, got {p.shape[0]}")
        y = response_table(self.tables, self.driver_utility, policy, self.response)  # [E, S, mL, mF]
        self.responses = y
        self._argmax = y.argmax(-1).numpy()
        self._cum = _cumulative(y.numpy())

    def _draw_starts(self, n: int) -> np.ndarray:
        if self.start == "random":
            return self._starts[self.np_random.integers(len(self._starts), size=n)]
        return np.full(n, self.start, dtype=np.int64)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed, options=options)
        if options:
            raise ValueError("the vector form takes no reset options (set start at construction)")
        self._x = self._draw_starts(self.num_envs)
        self._t[:] = 0
        self._autoreset[:] = False
        return self._obs[self._x].copy(), {}

    def step(self, actions):
        a = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)
        if ((a < 0) | (a > 5)).any():
            raise ValueError(f"actions: expected values 0..5 ({', '.join(ACTIONS)})")
        e, x = self._env, self._x
        if self.driver == "argmax":
            b = self._argmax[e, x, a]
        else:
            u = self.np_random.random(self.num_envs)
            b = (self._cum[e, x, a] <= u[:, None]).sum(-1)  # the first action whose cumulative mass exceeds u
        x2 = self._next[x, a, b]
        g = self._reward[e, x, a, b]
        reached = x2 == self._goal
        t = self._t + 1
        terminated = reached
        truncated = ~reached & (t >= self.max_steps)
        reward = g + self._q * reached
        # next-step autoreset: an env that ended at the last step starts again now, its action ignored
        redo = self._autoreset
        if redo.any():
            x2 = x2.copy()
            x2[redo] = self._draw_starts(int(redo.sum()))
            t[redo] = 0
            reward[redo], g[redo] = 0.0, 0.0
            terminated[redo], truncated[redo], reached[redo] = False, False, False
            b = np.where(redo, -1, b)
        self._x, self._t = x2, t
        self._autoreset = terminated | truncated
        return (self._obs[x2].copy(), reward, terminated, truncated,
                {"driver_action": b, "reached": reached, "driver_utility": g})


# --------------------------------------------------------------------------- registration

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="torchstack.env:AssistiveDrivingEnv",
                       vector_entry_point="torchstack.env:AssistiveDrivingVectorEnv", disable_env_checker=False)
