import os
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
REFERENCE = ROOT.parent / "shared" / "reference" / "paper_scenario.npz"

torch.set_default_dtype(torch.float64)
# the suite computes in this process as the commands do (torchstack.cli.set_threads): OMP_NUM_THREADS where set,
# else one thread (two threads beside another CPU job run 5-25x slower: docs/performance.md, "Threads")
_threads = os.environ.get("OMP_NUM_THREADS", "")
torch.set_num_threads(int(_threads) if _threads.isdigit() and int(_threads) >= 1 else 1)
sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture(scope="session")
def reference():
    """The paper's reference tables, read from ../shared/reference (never copied into the project)."""
    if not REFERENCE.is_file():
        pytest.skip(f"reference tables not found at {REFERENCE} (../shared/ is not beside this checkout)")
    import numpy as np
    return dict(np.load(REFERENCE))


@pytest.fixture(scope="session")
def paper_tables():
    """The paper's scenario with SPEC 3's costs as written (``crash_cost = "paper"``, as configs/paper.toml):
    the tables of ../shared/reference. The package's default differs only off the road and in a crash
    (SPEC 14; tests/game/test_long_roads.py)."""
    import torchstack
    return torchstack.build_tables(torchstack.ScenarioConfig(crash_cost="paper"))


@pytest.fixture(scope="session")
def second_scenario():
    """A larger, different road: 20 positions, 4 lanes, 4 velocity levels, other obstacles and goal."""
    import torchstack
    return torchstack.ScenarioConfig(
        positions=20, lanes=4, velocities=4, obstacles=((5, 1), (9, 3), (12, 0), (15, 2)),
        goal=(19, 1, 0), horizon=4, sigma=(1, 0, 1, 0))
