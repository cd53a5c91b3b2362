"""The gymnasium environment's vector form: a batch of drives, one driver each, stepped in numpy."""
from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from ...config import ACTIONS
from ...game.scenario import Tables, build_tables
from ..planning.starts import start_states
from .responses import (
    DRIVERS,
    as_config,
    check_policy,
    cumulative,
    driver_table,
    keep_policy,
    response_table,
    start_index,
)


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
        if self.config.scenario.traffic:
            raise ValueError("the vector form does not take traffic yet: use AssistiveDrivingEnv, which does")
        self.tables = build_tables(self.config.scenario) if tables is None else tables
        if driver not in DRIVERS:
            raise ValueError(f"driver {driver!r}: expected one of {', '.join(DRIVERS)}")
        self.driver, self.response = driver, response
        self.max_steps = self.config.step_limit if max_steps is None else int(max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps {max_steps}: expected a positive number")
        shape = tuple(self.tables.next_state.shape)
        if driver_utility is not None:
            g = torch.as_tensor(driver_utility, dtype=torch.float64)
            if tuple(g.shape) == shape:
                g = g.expand(E, *shape)
            if tuple(g.shape) != (E, *shape):
                raise ValueError(f"driver_utility: expected shape {list(shape)} or {[E, *shape]}, got {list(g.shape)}")
            self.driver_utility = torch.stack([driver_table(self.tables, None, gi)[0] for gi in g])
            self._sigmas = [self.config.scenario.sigma] * E
        else:
            types = [driver_type] * E if driver_types is None else list(driver_types)
            if len(types) != E:
                raise ValueError(f"driver_types: expected {E} types (one per env), got {len(types)}")
            self.driver_utility = torch.stack([driver_table(self.tables, t, None)[0] for t in types])
            self._sigmas = [self.config.scenario.driver_sigma(int(t) - 1) for t in types]  # hers (SPEC 17)
        self.start = start_index(self.tables, start)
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
        self._goal = self.tables.goal_mask.numpy()
        self._q = self.tables.arrival_reward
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
            policy = torch.stack([check_policy(self.tables,
                                               pi) for pi in p]) if p.dim() == 4 else check_policy(self.tables, p)
            if p.dim() == 4 and p.shape[0] != self.num_envs:
                raise ValueError(f"leader policy: expected {self.num_envs} policies, got {p.shape[0]}")
        if len(set(self._sigmas)) == 1:
            y = response_table(self.tables, self.driver_utility, policy, self.response, sigma=self._sigmas[0])
        else:  # drivers with their own decision indicators: each env's answers apart
            y = torch.stack([response_table(self.tables, self.driver_utility[e],
                                            policy if policy.dim() == 3 else policy[e],
                                            self.response, sigma=s) for e,
                                            s in enumerate(self._sigmas)])  # [E, S, mL, mF]
        self.responses = y
        self._argmax = y.argmax(-1).numpy()
        self._cum = cumulative(y.numpy())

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
        reached = self._goal[x2]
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
