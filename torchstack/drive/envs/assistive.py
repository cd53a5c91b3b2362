"""The scenario as a gymnasium environment (SPEC.md section 13), and the Stackelberg assistant in it.

``import torchstack.drive.envs`` (or the old path ``torchstack.drive.envs``) registers
``torchstack/AssistiveDriving-v0``::

    import gymnasium, torchstack.drive.envs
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
(int64), what off-the-shelf agents take (Stable-Baselines3 one-hot encodes it). Among traffic (SPEC 14)
each vehicle's (q, y, v) at the current step follows (q = positions once it has left the road); her
answer and her reward are among the vehicles of the step, and a move that meets one ends the episode
(``info["crashed"]``; docs/environment.md). The driver's
responses are precomputed per announced policy (one DP), so a step is a few table look-ups.

The driver is any ``[S, mL, mF]`` stage utility: a type of the scenario (``driver_type`` 1..N, her
table ``build_tables(config.scenario).driver_reward[k]``, whatever the config says she is made of:
coefficients or a utility file), or a given table ``driver_utility`` (e.g. a structured model's
g_w, ``FeatureModel.of(tables).utility(w)``).

:class:`~torchstack.drive.envs.assistant.StackelbergAssistant` is the planner of Alg. 4 as an agent of
this env; :class:`~torchstack.drive.envs.vector.AssistiveDrivingVectorEnv` steps a batch of envs (one
driver each) in numpy (``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")``); the
drawing is :mod:`torchstack.drive.render`'s. ``docs/environment.md`` has the details and measurements.
"""
from __future__ import annotations

import bisect

import gymnasium
import numpy as np
from gymnasium import spaces

from ...config import ACTIONS
from ...game.layouts import Road, driver_coefficients, leader_coefficients
from ...game.scenario import Tables, build_tables
from ..planning.starts import (
    start_of,
    start_states,
)
from ..render import new_figure, render_frame, render_text
from .responses import (
    DRIVERS,
    RESPONSES,
    as_config,
    check_policy,
    cumulative,
    driver_table,
    keep_policy,
    response_table,
    start_index,
)

ENV_ID = "torchstack/AssistiveDriving-v0"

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
        self.driver_utility, self.driver_index = driver_table(self.tables, driver_type, driver_utility)
        self.driver, self.response, self.render_mode = driver, response, render_mode
        sc = self.config.scenario
        if start is None:
            own = start_of(sc, self.driver_index) if self.driver_index is not None else None
            start = own if own is not None else "random"
        self.road = Road(self.tables) if sc.traffic else None
        self._her = None
        if self.road is not None:  # the vehicles' part of her utility: her coefficients (a table: the leader's)
            self._w = driver_coefficients(self.tables, self.driver_index) if driver_utility is None \
                and self.driver_index is not None else leader_coefficients(self.tables)
        self.start = start_index(self.tables, start)
        inside = self._inside_vehicles() if self.road is not None else set()
        self._starts = [s for s in start_states(self.tables) if s not in inside]
        cars = [n for c in sc.traffic for n in (sc.positions + 1, sc.lanes, max(v for _, _, v in sc.traffic) + 1)]
        self.observation_space = spaces.MultiDiscrete([sc.positions, sc.lanes, sc.velocities, *cars], dtype=np.int64)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._obs = self.tables.states.numpy().astype(np.int64)
        self._next = self.tables.next_state.tolist()
        self._reward = self.driver_utility.tolist()
        self._goal = self.tables.goal_mask.tolist()
        self._q = self.tables.arrival_reward
        self.announce(None)
        self._x, self._t, self._done = None, 0, True
        self._trail, self._last = [], None
        self._figure = None

    # ---------------------------------------------------------------- announcements

    def announce(self, leader_policy=None) -> None:
        """The assistant announces ``leader_policy [T, S, mL]`` (None: keep everywhere); the driver
        computes her best response to it once (one DP), and answers from it at every step. Among traffic
        her answer depends on the episode step too: she computes it at each step for the vehicles then
        (an assistant announces a new plan at every step)."""
        policy = keep_policy(self.tables) if leader_policy is None else check_policy(self.tables, leader_policy)
        self.leader_policy = policy
        self._answered = None
        if self.road is None:
            self._answer(policy, self.driver_utility, None)

    def _answer(self, policy, utility, alive) -> None:
        sigma = None if self.driver_index is None else self.tables.config.driver_sigma(self.driver_index)
        self.responses = response_table(self.tables, utility, policy, self.response, alive, sigma)  # [S, mL, mF]
        self._argmax = self.responses.argmax(-1).tolist()  # torch's first maximum, as run_episode's
        self._cum = cumulative(self.responses.numpy()).tolist()  # per (x, a), for bisect (~0.2 us a draw)

    def her_utility(self, step: int):
        """Her per-stage utilities for a plan made at episode ``step`` among the vehicles (traffic; the last
        step's kept, as a step asks for them twice), else her ``[S, mL, mF]`` table."""
        if self.road is None:
            return self.driver_utility
        if self._her is None or self._her[0] != step:
            self._her = (step, self.road.utility(self.driver_utility, self._w, step))
        return self._her[1]

    def _inside_vehicles(self) -> set:
        st = self.tables.states
        cells = {tuple(c[:2]) for c in self.config.scenario.traffic}
        return {s for s in range(self.tables.num_states) if (int(st[s, 0]), int(st[s, 1])) in cells}

    def _observe(self, x: int) -> np.ndarray:
        """[p, y, v] of state x, then (q, y, v) of each vehicle at the current step (q = positions once
        it has left the road)."""
        if self.road is None:
            return self._obs[x].copy()
        sc = self.config.scenario
        cars = [(q if q <= sc.lane_extent(y)[1] else sc.positions, y, v)  # past its lane's end: gone
                for q, y, v in ((p + self._t * v, y, v) for p, y, v in sc.traffic)]
        return np.array([*self._obs[x], *(n for c in cars for n in c)], dtype=np.int64)

    # ---------------------------------------------------------------- gymnasium API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"start"}
        if unknown:
            raise ValueError(f"reset options: unknown {sorted(unknown)} (known: start)")
        start = start_index(self.tables, options["start"]) if "start" in options else self.start
        if start == "random":
            start = self._starts[int(self.np_random.integers(len(self._starts)))]
        self._x, self._t, self._done = start, 0, False
        self._trail, self._last = [start], None
        return self._observe(start), {"state": start}

    def step(self, action):
        if self._done:
            raise RuntimeError("step() after the episode ended: call reset() first")
        a = int(action)
        if not 0 <= a < 6:
            raise ValueError(f"action {action!r}: expected 0..5 ({', '.join(ACTIONS)})")
        x = self._x
        crashed = False
        if self.road is not None:  # her answer to the announcement among the vehicles of this step
            if self._answered != self._t:
                self._answer(self.leader_policy, self.her_utility(self._t), self.road.alive(self._t))
                self._answered = self._t
        if self.driver == "argmax":
            b = self._argmax[x][a]
        else:
            b = bisect.bisect_right(self._cum[x][a], self.np_random.random())
        x2 = self._next[x][a][b]
        if self.road is None:
            g = self._reward[x][a][b]
        else:
            g = float(self.her_utility(self._t)[0][x, a, b])
            crashed = bool(self.road.stages(self._t).collide[0, x, a, b])
        crashed = crashed or x2 in self.tables.crash_states
        reached = self._goal[x2]
        self._x, self._t = x2, self._t + 1
        terminated = reached or (crashed and self.road is not None)  # a collision with a vehicle ends the drive
        truncated = not terminated and self._t >= self.max_steps
        self._done = terminated or truncated
        self._trail.append(x2)
        self._last = (a, b, g + self._q * reached)
        return (self._observe(x2), g + self._q * reached, terminated, truncated,
                {"driver_action": b, "reached": reached, "driver_utility": g, "crashed": crashed})

    @property
    def episode_step(self) -> int:
        """Steps taken in this episode (the vehicles are where they are at this step)."""
        return self._t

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
