"""The benchmark's scaling mode keeps working (no timing is asserted)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # end to end, among the slowest of the default suite (10 min on a fresh clone today; target 5)
def test_scaling_mode_runs_on_a_small_generated_scenario():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench.py"), "--scale", "--scale-points",
                        "90,3;180,4", "--scale-iters", "2"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert [row["states"] for row in out["scale"]] == [90, 180]
    assert [row["types"] for row in out["scale"]] == [3, 4]
    for row in out["scale"]:
        assert row["meta_iteration_ms"] > 0 and row["peak_memory_mb"] > 0


def test_generated_scenarios_are_valid():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench import generated_scenario

    import torchstack
    for s, t in ((90, 5), (300, 10), (600, 25), (1200, 50)):
        sc = generated_scenario(s, t)
        assert sc.num_states == s and sc.num_types == t
        tables = torchstack.build_tables(sc)
        assert tables.next_state.shape == (s, 6, 6) and tables.driver_reward.shape == (t, s, 6, 6)


def test_profile_mode_accounts_for_the_meta_iteration():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench.py"), "--profile", "--repeat", "2"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout.strip().splitlines()[-1])["profile_ms_per_iteration"]
    whole = rows["meta iteration (all of it)"]
    solve = rows["  leader subproblem, stage t = 3 (solve_leader)"]
    # the parts are inside the whole, and the leader subproblem's parts inside it
    assert 0 < solve < whole and rows["  MAML step at t = 3 and t = 0 (maml_update, torch.func)"] < whole
    assert rows["    grid values, 3003 points x 90 states"] + rows[
        "    refinement: trial points (gradient, Hessian, Newton solves, projection)"] < solve


@pytest.mark.slow  # end to end, among the slowest of the default suite (10 min on a fresh clone today; target 5)
def test_distributed_column_shards_planning_and_adaptation_exactly():
    """Two gloo processes: the sharded planner DP and adaptation equal one process's, bit for bit."""
    from launch import run_launch  # tests/ is on sys.path
    r = run_launch([sys.executable, str(ROOT / "benchmarks" / "bench.py"), "--scale", "--distributed",
                    "--dist-points", "180,4", "--scale-iters", "1"], timeout=600)
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout.strip().splitlines()[-1])["distributed"]
    assert [row["processes"] for row in rows] == [1, 2]
    assert rows[1]["sharded_equals_one_process"] is True
    assert len(rows[1]["peak_memory_mb_per_rank"]) == 2 and rows[0]["comm_ms_per_iteration"] == 0.0
