"""Guarded warm starts of the leader solve across meta iterations (issue 30, torchstack/game/warm.py):
never short of the cold solve along a drifting sequence, cold where the grid screen beats the previous
answer, a cold DP first and every ``warm_every``, and a resumed run that solves as the straight one."""
import dataclasses

import pytest
import torch

from torchstack.config import ConfigError, load_config
from torchstack.game.solver import LeaderSolverOptions, leader_objective, solve_leader
from torchstack.game.warm import COLD, WarmStarts, solve_leader_warm


def _drifting(n=90, steps=30, seed=0):
    """A stage's composites as meta iterations move them: A fixed, B drifting a little each step."""
    g = torch.Generator().manual_seed(seed)
    A = 3 * torch.randn(n, 6, 6, generator=g)
    B = 3 * torch.randn(n, 6, 6, generator=g)
    for _ in range(steps):
        B = B + 0.05 * torch.randn(n, 6, 6, generator=g)
        yield A, B


def _chain(instances, lam):
    """The warm answers along ``instances`` (each from the previous one's, the first cold) against the cold
    solve's: ``(the largest shortfall, the share of rows short by more than 1e-9, the share solved cold)``."""
    warm, worst, short, cold_rows, rows = None, 0.0, 0, 0, 0
    for A, B in instances:
        v_cold, u_cold = solve_leader(A, B, lam)
        if warm is None:
            warm = u_cold
            continue
        v, warm, cold = solve_leader_warm(A, B, lam, warm)
        assert torch.allclose(leader_objective(A, B, warm, lam), v, rtol=0, atol=1e-12)  # the value is its strategy's
        assert torch.allclose(warm.sum(-1), torch.ones(len(v)), atol=1e-12) and bool((warm >= 0).all())
        d = v_cold - v
        worst, short = max(worst, float(d.max())), short + int((d > 1e-9).sum())
        cold_rows, rows = cold_rows + int(cold.sum()), rows + cold.numel()
    return worst, short / rows, cold_rows / rows


@pytest.mark.slow  # 5 s: the default suite is near its budget
def test_warm_answers_along_meta_training_are_the_cold_solves(monkeypatch, tmp_path):
    """The stage-3 subproblems of 40 meta iterations of the paper preset (as meta-training sees them, one DP
    after another): the warm answers are never short of the cold solve's (-1e-9), nearly all of them warm."""
    import torchstack.game.fse as fse
    from torchstack.game.scenario import build_tables
    from torchstack.learn.data import generate_dataset
    from torchstack.training import fresh_state, train
    seen, solve = [], fse.solve_leader
    monkeypatch.setattr(fse, "solve_leader", lambda A, B, lam, o=LeaderSolverOptions(), allowed=None:
                        seen.append((A, B)) or solve(A, B, lam, o, allowed))
    cfg = _paper("train.iterations=40")
    tables = build_tables(cfg.scenario)
    train(cfg, tables, generate_dataset(tables, cfg.train.trees_per_type, cfg.scenario.seed),
          fresh_state(cfg, tables), str(tmp_path / "c.pt"), progress=False)
    monkeypatch.undo()
    assert len(seen) == 40
    worst, short, cold = _chain(seen, cfg.scenario.lam)
    assert worst <= 1e-9 and short == 0.0 and cold < 0.05


@pytest.mark.parametrize("lam", [1.0, 10.0])
def test_warm_answers_on_drifting_random_instances_are_rarely_short(lam):
    """Random 6x6 instances, B drifting: more basins than the paper's, and the warm path is short of the cold
    solve on a few rows (docs/solver.md: 0.1-0.8 % of them), where another basin overtakes between grid points."""
    worst, short, cold = _chain(_drifting(), lam)
    assert short < 0.01 and cold < 0.05
    assert worst < 0.5


def test_the_guard_solves_cold_where_the_grid_beats_the_previous_answer():
    """Previous answers at each instance's worst vertex: where their refinement stays below the best grid point
    the instance is solved cold, to the bit; elsewhere the answer is at least as good as every grid point."""
    from torchstack.game.grid import _grid_points, _grid_values
    A, B = next(_drifting(n=40))
    lam = 10.0
    vertices = torch.eye(6)
    worst = leader_objective(A[:, None], B[:, None], vertices[None], lam).argmin(-1)
    v, u, cold = solve_leader_warm(A, B, lam, vertices[worst])
    v_cold, u_cold = solve_leader(A, B, lam)
    assert 0 < int(cold.sum()) < 40
    assert torch.equal(v[cold], v_cold[cold]) and torch.equal(u[cold], u_cold[cold])
    best_grid = _grid_values(A, B, _grid_points(6, 10), lam).max(-1).values
    assert bool((v[~cold] >= best_grid[~cold] - 1e-12 * best_grid[~cold].abs()).all())


def test_from_lp_from_on_every_instance_is_solved_cold():
    A, B = next(_drifting(n=20))
    v, u, cold = solve_leader_warm(A, B, 30.0, torch.full((20, 6), 1 / 6), LeaderSolverOptions())
    assert bool(cold.all()) and torch.equal(v, solve_leader(A, B, 30.0)[0])


def test_warm_starts_cold_first_and_every_kth():
    w = WarmStarts(3)
    u = torch.full((5, 6), 1 / 6)
    starts = []
    for _ in range(7):
        starts.append(w.starts(3, 5) is not None)
        w.keep(3, u)
        w.done()
    assert starts == [False, True, True, False, True, True, False]
    assert w.starts(3, 4) is None and w.starts(1, 5) is None  # another stage's size, a stage never solved
    again = WarmStarts.from_state(w.state_dict(), 3)
    assert again.dps == 7 and torch.equal(again.strategies[3], u)
    assert COLD.starts(3, 5) is None


def _paper(*sets):
    return load_config("configs/paper.toml", ["train.iterations=6", "train.checkpoint_every=100", *sets])


def test_meta_training_with_warm_starts_resumes_bit_for_bit(tmp_path):
    """The tabular preset, six iterations with a cold DP every 4: the first iteration is the cold run's to
    the bit; the others move (the tabular training amplifies rounding, SPEC 18); stopping after 3 and resuming from the
    checkpoint
    gives the straight run's utility to the bit (the warm starts are in the checkpoint)."""
    from torchstack.checkpoint import load_checkpoint
    from torchstack.game.scenario import build_tables
    from torchstack.learn.data import generate_dataset
    from torchstack.training import fresh_state, state_from_checkpoint, train
    cfg = _paper("solver.warm_every=4")
    cold_cfg = _paper()
    tables = build_tables(cfg.scenario)
    records = generate_dataset(tables, cfg.train.trees_per_type, cfg.scenario.seed)
    one = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, iterations=1))
    first = train(one, tables, records, fresh_state(cfg, tables), str(tmp_path / "one.pt"), progress=False)
    first_cold = train(dataclasses.replace(cold_cfg, train=one.train), tables, records, fresh_state(cfg, tables),
                       str(tmp_path / "one-cold.pt"), progress=False)
    assert torch.equal(first.params, first_cold.params)
    straight = train(cfg, tables, records, fresh_state(cfg, tables), str(tmp_path / "a.pt"), progress=False)
    cold = train(cold_cfg, tables, records, fresh_state(cfg, tables), str(tmp_path / "c.pt"), progress=False)
    assert straight.warm is not None and straight.warm["dps"] == 6
    assert not torch.equal(straight.params, cold.params)
    train(cfg, tables, records, fresh_state(cfg, tables), str(tmp_path / "b.pt"), progress=False, stop_after=3)
    ck = load_checkpoint(str(tmp_path / "b.pt"))
    assert ck["warm_starts"]["dps"] == 3
    resumed = train(cfg, tables, records, state_from_checkpoint(ck, "cpu"), str(tmp_path / "b.pt"), progress=False)
    assert torch.equal(straight.params, resumed.params)


@pytest.mark.parametrize("value", ["-1", "1.5", "true"])
def test_warm_every_is_validated(value):
    with pytest.raises(ConfigError, match="solver.warm_every"):
        load_config(None, [f"solver.warm_every={value}"])
