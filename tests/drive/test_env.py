"""The gymnasium environment (SPEC 13, torchstack/drive/env.py): API, semantics, the assistant's drives."""
import dataclasses

import gymnasium  # noqa: E402  (a pinned requirement)
import numpy as np
import pytest
import torch

from torchstack import Config, ScenarioConfig, build_tables, state_index  # noqa: E402
from torchstack.assistants import load_assistant  # noqa: E402
from torchstack.drive.envs.assistant import StackelbergAssistant  # noqa: E402
from torchstack.drive.envs.assistive import ENV_ID, AssistiveDrivingEnv
from torchstack.drive.envs.responses import keep_policy, response_table
from torchstack.drive.envs.vector import AssistiveDrivingVectorEnv  # noqa: E402
from torchstack.drive.planning.drives import run_episode  # noqa: E402
from torchstack.drive.planning.plans import make_plan
from torchstack.drive.planning.starts import start_states  # noqa: E402
from torchstack.learn.features import FeatureModel  # noqa: E402

W_MODEL = torch.tensor([0.41, 0.07, 0.43, 0.68, 1.82, 0.5])
"""A structured model's w (about what features meta-training gives), a planner model unlike every type."""


@pytest.fixture(scope="module")
def tables():
    return build_tables()


def test_check_env_passes_for_every_mode(tables):
    """check_env, with its warnings as errors."""
    import warnings

    from gymnasium.utils.env_checker import check_env
    for driver in ("argmax", "sample"):
        for mode in ("ansi", "rgb_array"):
            env = gymnasium.make(ENV_ID, driver_type=3, driver=driver, render_mode=mode, start="random")
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                check_env(env.unwrapped)
            env.close()


def test_make_after_import_and_spaces(tables):
    env = gymnasium.make(ENV_ID, config=Config(), driver_type=3, driver="sample", render_mode="ansi")
    assert env.observation_space == gymnasium.spaces.MultiDiscrete([10, 3, 3])
    assert env.action_space == gymnasium.spaces.Discrete(6)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.int64 and list(obs) == [0, 0, 0]  # type 3's paper start
    assert info["state"] == 0


def test_step_follows_the_tables(tables):
    """Each step: her answer is from the response table, the next state is next_state[x, a, b], the
    reward her g^F(x, a, b) (+ q at the goal)."""
    env = AssistiveDrivingEnv(driver_type=2, driver="argmax", start=(2, 1, 1), tables=tables)
    obs, _ = env.reset(seed=0)
    g = tables.driver_reward[1]
    x = state_index(tables.config, obs)
    for a in (1, 3, 0, 4, 2):
        obs, r, term, trunc, info = env.step(a)
        b = info["driver_action"]
        assert b == int(env.unwrapped.responses[x, a].argmax())
        x2 = int(tables.next_state[x, a, b])
        assert state_index(tables.config, obs) == x2
        assert info["driver_utility"] == float(g[x, a, b])
        assert r == float(g[x, a, b]) + (5.0 if tables.goal_mask[x2] else 0.0)
        x = x2
        if term or trunc:
            break


def test_response_is_her_quantal_response_to_the_action_or_strategy(tables):
    """SPEC 13: softmax(lam B(x, a, .)) with B = g^F + gamma V^F_1; with a pure announcement it is
    the same under both response modes; with a mixed one, "strategy" answers the strategy."""
    from torchstack.game.fse import composite, driver_best_response
    cfg = tables.config
    g = tables.driver_reward[4]
    policy = keep_policy(tables)
    V, _ = driver_best_response(tables.next_state, g, tables.terminal_reward, policy, cfg.sigma, cfg.lam, cfg.gamma,
                                tables.arrival_goal)
    B = composite(g, V[1], tables.next_state, cfg.gamma)
    want = torch.softmax(cfg.lam * B, -1)
    for mode in ("strategy", "action"):
        assert torch.allclose(response_table(tables, g, policy, mode), want, atol=1e-14)
    mixed = torch.full_like(policy, 1 / 6)
    y = response_table(tables, g, mixed, "strategy")
    plan_y = driver_best_response(tables.next_state, g, tables.terminal_reward, mixed, cfg.sigma, cfg.lam, cfg.gamma,
                                  tables.arrival_goal)[1][0]
    assert torch.equal(y, plan_y.unsqueeze(1).expand_as(y))
    assert not torch.allclose(response_table(tables, g, mixed, "action"), y)


@pytest.mark.parametrize("goal_reward", [pytest.param("terminal", marks=pytest.mark.slow), "arrival"])  # 15 s each
def test_assistant_episodes_equal_run_episode_for_every_type(tables, goal_reward):
    """With the argmax driver the assistant's drives in the env are evaluate.py's drives (run_episode
    on make_plan), step for step, for every type, every start, a structured model and the oracle."""
    t = tables if goal_reward == "terminal" else build_tables(dataclasses.replace(tables.config, goal_reward="arrival"))
    starts = start_states(t)
    meta = FeatureModel.of(t).utility(W_MODEL)
    assistant_meta = StackelbergAssistant(t, meta)
    mixed_steps = 0
    for k in range(t.config.num_types):
        for g_hat, assistant in ((meta, assistant_meta), (t.driver_reward[k], StackelbergAssistant(t,
                                                                                                   t.driver_reward[k]))):
            plan = make_plan(t, g_hat, k)
            assert torch.equal(assistant.leader_policy, plan.leader_policy)
            env = AssistiveDrivingEnv(Config(scenario=t.config), driver_type=k + 1, driver="argmax", tables=t)
            for s in starts:
                want = run_episode(t, plan, k, s, 15)
                got = assistant.drive(env, options={"start": tuple(t.states[s].tolist())})
                assert (got.states, got.leader_actions, got.driver_actions, got.rewards, got.reached) == \
                    (want.states, want.leader_actions, want.driver_actions, want.rewards, want.reached), (k, s)
                mixed_steps += sum(bool(plan.leader_policy[0, x].max() < 1) for x in want.states[:-1])
    assert mixed_steps > 0  # the drives pass states where the announcement is mixed


def test_assistant_from_checkpoint_uses_the_models_utility(tables, tmp_path):
    from torchstack.checkpoint import model_checkpoint, save_atomic
    from torchstack.learn.models import driver_model
    model = driver_model("features", tables)
    path = str(tmp_path / "f.pt")
    save_atomic(model_checkpoint("meta", Config(), model, W_MODEL), path)
    assistant = load_assistant(path)
    assert torch.equal(assistant.utility, model.utility(W_MODEL))
    from torchstack.game.layouts import Road
    shielded = make_plan(tables, model.utility(W_MODEL), 0, allowed=Road(tables).shield(0))  # plan.shield: keep
    assert torch.equal(assistant.leader_policy, shielded.leader_policy)
    with pytest.raises(ValueError, match="driver_type"):
        load_assistant(path, adapt=True)


def test_driver_utility_replaces_the_table(tables):
    g = FeatureModel.of(tables).utility(torch.tensor([1.5, 0.1, 1.5, 2.5, 1.5, 0.0]))  # type 3's coefficients
    a = AssistiveDrivingEnv(driver_utility=g, driver="argmax", start=(0, 0, 0), tables=tables)
    b = AssistiveDrivingEnv(driver_type=3, driver="argmax", tables=tables)
    other = AssistiveDrivingEnv(driver_utility=tables.driver_reward[4], driver="argmax", start=(0, 0, 0), tables=tables)
    assert torch.allclose(a.responses, b.responses, atol=1e-12)
    assert not torch.allclose(a.responses, other.responses)
    with pytest.raises(ValueError, match="driver_utility: expected shape"):
        AssistiveDrivingEnv(driver_utility=torch.zeros(3, 6, 6), tables=tables)


def test_seeding_reproduces_a_sampled_episode(tables):
    def episode(seed):
        env = gymnasium.make(ENV_ID, driver_type=5, driver="sample", start="random")
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        out = [tuple(obs)]
        done = False
        while not done:
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            out.append((tuple(obs), r, info["driver_action"]))
            done = term or trunc
        return out
    assert episode(7) == episode(7)
    assert len({tuple(map(str, episode(s))) for s in range(6)}) > 1


def test_sampled_answers_follow_the_response(tables):
    """Her sampled actions at one (x, a) have the response's frequencies (a mixed response)."""
    env = AssistiveDrivingEnv(driver_utility=tables.driver_reward[0] / 20, driver="sample", start=(5, 2, 1),
                              tables=tables)
    x = state_index(tables.config, (5, 2, 1))
    env.reset(seed=3)
    counts = np.zeros(6)
    for _ in range(4000):
        env.reset()
        counts[env.step(0)[4]["driver_action"]] += 1
    p = env.responses[x, 0].numpy()
    assert p.max() < 0.9
    assert np.abs(counts / 4000 - p).max() < 0.03


def test_terminated_at_goal_and_truncated_at_the_limit(tables):
    env = AssistiveDrivingEnv(driver_type=1, driver="argmax", start=(0, 0, 0), tables=tables)
    oracle = StackelbergAssistant(tables, tables.driver_reward[0])
    oracle.announce(env)
    obs, _ = env.reset()
    flags = []
    term = trunc = False
    while not (term or trunc):
        obs, r, term, trunc, info = env.step(oracle.act(obs))
        flags.append((term, trunc, info["reached"]))
    assert flags == [(False, False, False)] * (len(flags) - 1) + [(True, False, True)] and len(flags) < 15
    assert list(obs) == [9, 0, 0] and r == info["driver_utility"] + 5.0
    stop = AssistiveDrivingEnv(driver_type=1, driver="argmax", start=(0, 2, 0), max_steps=4, tables=tables)
    stop.reset()
    flags = [stop.step(5)[2:4] for _ in range(4)]  # stop forever: never the goal
    assert flags == [(False, False)] * 3 + [(False, True)]
    with pytest.raises(RuntimeError, match="reset"):
        stop.step(0)


def test_renders(tables):
    env = AssistiveDrivingEnv(driver_type=3, driver="argmax", render_mode="rgb_array", tables=tables)
    env.reset()
    env.step(1)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[0] % 2 == 0 and frame.shape[1] % 2 == 0 and frame.std() > 10
    env.close()
    text = AssistiveDrivingEnv(driver_type=3, driver="argmax", render_mode="ansi", tables=tables)
    text.reset()
    lines = text.render().splitlines()
    assert lines[0].startswith("step 0: x = [0, 0, 0]")
    assert lines[3] == "0 |0 . . # . . . . . G|" and lines[2] == "1 |. . . . # . . . # .|"


def test_record_video(tables, tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo
    env = RecordVideo(gymnasium.make(ENV_ID, driver_type=3, driver="argmax", render_mode="rgb_array"),
                      str(tmp_path / "videos"), episode_trigger=lambda e: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(1)
        done = term or trunc
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_bad_arguments_are_one_line_errors(tables):
    for kwargs, match in (({"driver_type": 6}, "driver_type 6"), ({}, "give the driver"),
                          ({"driver_type": 1, "driver": "greedy"}, "driver 'greedy'"),
                          ({"driver_type": 1, "start": (3, 0, 0)}, "obstacle"),
                          ({"driver_type": 1, "start": (9, 0, 0)}, "goal"),
                          ({"driver_type": 1, "render_mode": "human"}, "render_mode"),
                          ({"driver_type": 1, "response": "x"}, "response")):
        with pytest.raises(ValueError, match=match):
            AssistiveDrivingEnv(tables=tables, **kwargs)
    env = AssistiveDrivingEnv(driver_type=1, tables=tables)
    env.reset()
    with pytest.raises(ValueError, match="action 6"):
        env.step(6)
    with pytest.raises(ValueError, match="leader policy: expected shape"):
        env.announce(torch.zeros(3, 90, 6))


def test_vector_env_matches_single_envs(tables):
    """The vector form, one driver per env, gives the single env's argmax drives, with next-step autoreset."""
    types = [1, 2, 3, 4, 5]
    venv = gymnasium.make_vec(ENV_ID, num_envs=5, vectorization_mode="vector_entry_point", driver_types=types,
                              driver="argmax", start=(0, 1, 0))
    obs, _ = venv.reset(seed=0)
    singles = [AssistiveDrivingEnv(driver_type=k, driver="argmax", start=(0, 1, 0), tables=tables) for k in types]
    for s in singles:
        s.reset()
    actions = [1, 3, 0, 1, 4, 2, 0, 0, 1, 0, 2, 2, 0, 0, 5]
    for a in actions:
        obs, r, term, trunc, info = venv.step(np.full(5, a))
        for i, s in enumerate(singles):
            o, rr, te, tr, inf = s.step(a)
            assert list(obs[i]) == list(o) and r[i] == rr and (term[i], trunc[i]) == (te, tr)
            assert info["driver_action"][i] == inf["driver_action"]
    assert trunc.any() or term.any()
    done = term | trunc
    obs, r, term, trunc, info = venv.step(np.zeros(5, dtype=np.int64))  # the ended envs start again
    assert (obs[done] == [0, 1, 0]).all() and (r[done] == 0).all()
    sampled = AssistiveDrivingVectorEnv(num_envs=64, driver_type=2, driver="sample", tables=tables)
    o1, _ = sampled.reset(seed=4)
    a = np.random.default_rng(0).integers(6, size=64)
    first = sampled.step(a)
    sampled.reset(seed=4)
    assert np.array_equal(sampled.step(a)[0], first[0])


def test_where_she_does_not_decide_she_keeps(tables):
    """sigma(0) = 0: the driver plays keep whatever the assistant does (SPEC 4); with the paper's
    sigma(0) = 1 the same loop sees her other actions."""
    def answers(t):
        env = AssistiveDrivingEnv(Config(scenario=t.config), driver_type=2, driver="sample", start="random", tables=t)
        env.reset(seed=1)
        seen = set()
        for i in range(300):
            _, _, term, trunc, info = env.step(i % 6)
            seen.add(info["driver_action"])
            if term or trunc:
                env.reset()
        return seen
    assert answers(build_tables(ScenarioConfig(sigma=(0, 1, 0, 1, 0)))) == {0}
    assert len(answers(tables)) > 1


def test_assistant_adapts_to_her_trees(tmp_path):
    """load_assistant(adapt=True) is Alg. 3 on her training trees, and counts the rows it looked at."""
    from torchstack.checkpoint import model_checkpoint, save_atomic
    from torchstack.config import AdaptConfig, TrainConfig
    from torchstack.learn.adaptation import adapt_parameters
    from torchstack.learn.data import generate_dataset
    from torchstack.learn.models import driver_model
    from torchstack.training import training_pool
    config = Config(train=dataclasses.replace(TrainConfig(), trees_per_type=16),
                    adapt=dataclasses.replace(AdaptConfig(), held_out_trees=2, trees=3, iterations=2)).validate()
    tables = build_tables(config.scenario)
    model = driver_model("features", tables)
    path = str(tmp_path / "f.pt")
    save_atomic(model_checkpoint("meta", config, model, W_MODEL), path)
    assistant = load_assistant(path, driver_type=3, adapt=True, data_dir=str(tmp_path / "data"))
    records = generate_dataset(tables, 16, config.scenario.seed, config.train.driver_action)
    pool = training_pool(config, records).of_type(2)
    gen = torch.Generator().manual_seed(config.scenario.seed)
    trees = torch.unique(pool.tree)
    chosen = set()
    for _ in range(2):
        chosen.update(trees[torch.randperm(trees.numel(), generator=gen)[:3]].tolist())
    want = adapt_parameters(model, W_MODEL, pool, config.adapt, torch.Generator().manual_seed(config.scenario.seed))
    assert torch.equal(assistant.params, want) and not torch.equal(want, W_MODEL)
    assert assistant.adaptation_rows == sum(int((pool.tree == t).sum()) for t in chosen)
    assert 0 < assistant.adaptation_rows < pool.tree.numel()


def test_any_scenario_from_a_config_file():
    """Another scenario (configs/four_lanes.toml: 12 x 4 road, four types): spaces, her table, check_env."""
    import warnings
    from pathlib import Path

    from gymnasium.utils.env_checker import check_env

    from torchstack import load_config
    path = str(Path(__file__).resolve().parents[2] / "configs" / "four_lanes.toml")
    env = gymnasium.make(ENV_ID, config=path, driver_type=4, driver="sample", render_mode="ansi")
    sc = load_config(path).scenario
    assert env.observation_space == gymnasium.spaces.MultiDiscrete([sc.positions, sc.lanes, sc.velocities])
    assert torch.equal(env.unwrapped.driver_utility, build_tables(sc).driver_reward[3])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.reset(seed=0)
    assert len(env.render().splitlines()) == 1 + sc.lanes
    with pytest.raises(ValueError, match="driver_type 5: expected a type 1..4"):
        gymnasium.make(ENV_ID, config=path, driver_type=5)
