"""SPEC 2-3: the scenario tables equal the paper's reference and obey the dynamics' invariants."""
import numpy as np
import pytest
import torch

import torchstack
from torchstack.config import KEEP, STOP


def test_tables_equal_reference(reference, paper_tables):
    t = paper_tables
    assert np.array_equal(t.states.numpy(), reference["states"])
    assert np.array_equal(t.next_state.numpy(), reference["next_state"])
    np.testing.assert_allclose(t.leader_reward.numpy(), reference["leader_reward"], rtol=0, atol=1e-12)
    assert t.driver_reward.shape == (5, 90, 6, 6)
    for k in range(5):  # type k+1
        np.testing.assert_allclose(t.driver_reward[k].numpy(), reference["driver_reward"][k], rtol=0, atol=1e-12)
    np.testing.assert_allclose(t.terminal_reward.numpy(), reference["terminal_reward"], rtol=0, atol=1e-12)


def test_shapes_and_dtypes(paper_tables):
    t = paper_tables
    assert t.next_state.dtype == torch.int64 and t.next_state.shape == (90, 6, 6)
    assert t.leader_reward.dtype == torch.float64
    assert t.terminal_reward.shape == (90,) and t.states.shape == (90, 3)


def test_flat_index_round_trip(paper_tables):
    cfg = paper_tables.config
    for s in range(cfg.num_states):
        pyv = torchstack.state_of(cfg, s)
        assert torchstack.state_index(cfg, pyv) == s
        assert list(paper_tables.states[s]) == list(pyv)
    assert torchstack.state_index(cfg, (9, 0, 0)) == 9 * 9
    with pytest.raises(ValueError, match="off the road"):
        torchstack.state_index(cfg, (10, 0, 0))
    assert [torchstack.action_name(a) for a in range(6)] == list(torchstack.ACTIONS)
    assert torchstack.action_name(5) == "stop"


def _invariants(t):
    cfg = t.config
    S = cfg.num_states
    ns = t.next_state
    assert ns.min() >= 0 and ns.max() < S  # every next state is on the road
    nxt = t.states[ns]  # [S, mL, mF, 3]
    # stop (by either player) gives velocity 0 and does not move
    assert (nxt[:, STOP, :, 2] == 0).all() and (nxt[:, :, STOP, 2] == 0).all()
    assert (nxt[:, STOP, :, :2] == t.states[:, None, :2]).all()
    # obstacle cells are absorbing: every action pair leads to [p, y, 0]
    obst = t.obstacle_mask()
    assert obst.sum() == len(cfg.obstacles) * cfg.velocities
    own = t.states[obst]
    assert (nxt[obst][..., :2] == own[:, None, None, :2]).all() and (nxt[obst][..., 2] == 0).all()
    # the car never moves backwards and lanes change by at most 2
    assert (nxt[..., 0] >= t.states[:, None, None, 0]).all()
    assert ((nxt[..., 1] - t.states[:, None, None, 1]).abs() <= 2).all()
    for r in [t.leader_reward, *t.driver_reward]:
        assert torch.isfinite(r).all()
    goal = torchstack.state_index(cfg, cfg.goal)
    assert t.terminal_reward[goal] == cfg.terminal_reward and t.terminal_reward.sum() == cfg.terminal_reward


def test_paper_scenario_invariants(paper_tables):
    _invariants(paper_tables)


def test_second_scenario_builds_without_code_changes(second_scenario):
    t = torchstack.build_tables(second_scenario)
    assert t.next_state.shape == (20 * 4 * 4, 6, 6)
    assert t.driver_reward.shape == (5, 320, 6, 6)
    _invariants(t)
    # no jump over an obstacle: from just behind (4, 1) at top speed, keeping, the car stops at (5, 1)
    cfg = second_scenario
    s = torchstack.state_index(cfg, (4, 1, 3))
    assert torchstack.state_of(cfg, t.next_state[s, KEEP, KEEP]) == (5, 1, 0)


def test_memory_is_linear_in_states():
    """Doubling the road doubles the tables: no [S, S, ...] tensor is built."""
    small = torchstack.build_tables(torchstack.ScenarioConfig(positions=10))
    big = torchstack.build_tables(torchstack.ScenarioConfig(positions=40, goal=(39, 0, 0)))
    for name in ("next_state", "leader_reward", "driver_reward", "terminal_reward", "states"):
        a, b = getattr(small, name), getattr(big, name)
        assert b.numel() == 4 * a.numel(), name
